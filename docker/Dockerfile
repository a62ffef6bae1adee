# CPU image by default; for CUDA: --build-arg BASE=nvidia/cuda:12.4.1-runtime-ubuntu22.04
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

RUN apt-get update \
    && apt-get install -y --no-install-recommends libgl1 libglib2.0-0 \
    && rm -rf /var/lib/apt/lists/*

WORKDIR /app
RUN pip install --index-url "${TORCH_INDEX}" "torch==${TORCH_VERSION}"
COPY pyproject.toml README.md ./
COPY service ./service
COPY labeling_api ./labeling_api
COPY mission_sim ./mission_sim
COPY migrations ./migrations
RUN pip install ".[postgres]"

RUN useradd --create-home --uid 1000 ipp && mkdir -p /data && chown ipp /data
USER ipp
VOLUME ["/data"]
EXPOSE 8000
HEALTHCHECK --interval=30s --timeout=5s CMD python -c "import urllib.request,sys; urllib.request.urlopen('http://127.0.0.1:8000/health'); sys.exit(0)"
CMD ["ipp", "serve", "--no-worker"]
