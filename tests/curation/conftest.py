"""Curation fixtures: the real clips (skipped when ../shared is absent) and a per-session cache."""

from __future__ import annotations

from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
CLIPS = REPO.parent / "shared" / "data" / "egocentric"


def clip_path(name: str) -> Path:
    p = CLIPS / name
    if not p.is_file():
        pytest.skip(f"real clip {name} not found under ../shared/data/egocentric/ (a fresh clone has no ../shared)")
    return p


class _Cache:
    def __init__(self) -> None:
        self.results: dict = {}
        self.comps = None

    def curate(self, name: str, use_native: bool = False, **kw):
        from services.curation.pipeline import Components, PipelineConfig, curate_clip

        key = (name, use_native, tuple(sorted(kw.items())))
        if key not in self.results:
            if self.comps is None:
                self.comps = Components()
            cfg = PipelineConfig(dataset="test", use_native=use_native, **kw)
            self.results[key] = curate_clip(str(clip_path(name)), cfg, self.comps, encode_rgb=False)
        return self.results[key]


@pytest.fixture(scope="session")
def clip_cache() -> _Cache:
    return _Cache()
