# CPU image by default; for CUDA: --build-arg BASE=pytorch/pytorch:2.5.1-cuda12.4-cudnn9-runtime
# --build-arg TORCH_INDEX=https://download.pytorch.org/whl/cu124
ARG BASE=python:3.11-slim
FROM ${BASE}

ARG TORCH_VERSION=2.13.0
ARG TORCH_INDEX=https://download.pytorch.org/whl/cpu

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    IPP_DATA_DIR=/data \
    IPP_HOST=0.0.0.0 \
    IPP_PORT=8000

WORKDIR /app
RUN pip install --index-url "${TORCH_INDEX}" "torch==${TORCH_VERSION}"
COPY pyproject.toml README.md ./
COPY service ./service
COPY labeling_api ./labeling_api
COPY mission_sim ./mission_sim
COPY migrations ./migrations
# The project itself, at the version of this checkout (its own dependencies carry bounds).
# hadolint ignore=DL3013
RUN pip install ".[postgres]"

RUN useradd --create-home --uid 1000 ipp && mkdir -p /data && chown ipp /data
USER 1000
VOLUME ["/data"]
EXPOSE 8000
HEALTHCHECK --interval=30s --timeout=5s \
    CMD ["python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/health')"]
CMD ["ipp", "serve", "--no-worker"]
