#!/usr/bin/env bash
# Create .venv (if missing or stale) with the pinned requirements and the project installed editable.
# Idempotent: a stamp file records the hash of the requirement files.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${VENV:-.venv}
PY=${PYTHON:-python3}
stamp="$VENV/.egosteer-stamp"
want=$(cat requirements.txt requirements-mediapipe.txt pyproject.toml | sha256sum | cut -d' ' -f1)
if [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want" ] && [ -x "$VENV/bin/egosteer" ]; then
  exit 0
fi
echo "[setup] creating $VENV with pinned requirements (first run takes a few minutes)" >&2
[ -x "$VENV/bin/python" ] || "$PY" -m venv "$VENV"
"$VENV/bin/python" -m pip install -q --upgrade pip
"$VENV/bin/python" -m pip install -q -r requirements.txt
"$VENV/bin/python" -m pip install -q --no-deps -r requirements-mediapipe.txt
"$VENV/bin/python" -m pip install -q --no-deps --no-build-isolation -e .
echo "$want" > "$stamp"
echo "[setup] done" >&2
