# One image for every EgoSteer service (CPU). The GPU services use docker/Dockerfile.gpu.
FROM python:3.11-slim-bookworm

ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1 \
    MUJOCO_GL=egl PYOPENGL_PLATFORM=egl
# EGL/Mesa for headless MuJoCo rendering; ffmpeg libs for video decoding.
RUN apt-get update && apt-get install -y --no-install-recommends \
        libegl1 libgl1 libgles2 libglib2.0-0 libgomp1 ca-certificates \
    && rm -rf /var/lib/apt/lists/*

WORKDIR /app
# torch: the CPU wheel. Point TORCH_INDEX_URL at a CPU wheel index to avoid the CUDA build.
ARG TORCH_INDEX_URL=""
COPY requirements.txt requirements-mediapipe.txt ./
RUN if [ -n "$TORCH_INDEX_URL" ]; then pip install --index-url "$TORCH_INDEX_URL" torch==2.13.0; fi \
    && pip install -r requirements.txt \
    && pip install --no-deps -r requirements-mediapipe.txt

COPY pyproject.toml README.md ./
COPY shared ./shared
COPY services ./services
COPY models ./models
RUN pip install --no-deps -e .

VOLUME ["/data", "/checkpoints"]
USER 1000:1000
ENTRYPOINT []
CMD ["egosteer", "--help"]
