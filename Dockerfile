# syntax=docker/dockerfile:1.7
# scarf: CPU image by default; `--build-arg VARIANT=cuda` builds the CUDA image for GPU workers.
#   docker build -t scarf:cpu .
#   docker build -t scarf:cuda --build-arg VARIANT=cuda .
# No model weights are baked in: mount them (see compose.yaml) and point SCARF_DA3_WEIGHTS at them.
ARG VARIANT=cpu
ARG PYTHON_VERSION=3.11

# ---- builder: a venv with scarf and its dependencies -------------------------------------------------
FROM python:${PYTHON_VERSION}-slim-bookworm AS builder
ARG VARIANT
ARG TORCH_VERSION=2.13.0
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
RUN apt-get update && apt-get install -y --no-install-recommends build-essential && rm -rf /var/lib/apt/lists/*
RUN python -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH
WORKDIR /src
COPY pyproject.toml README.md ./
COPY scarf_service ./scarf_service
RUN if [ "$VARIANT" = "cuda" ]; then \
      pip install "torch==${TORCH_VERSION}" --index-url https://download.pytorch.org/whl/cu128 && \
      pip install ".[gpu]"; \
    else \
      pip install "torch==${TORCH_VERSION}" --index-url https://download.pytorch.org/whl/cpu && \
      pip install ".[cpu]"; \
    fi \
 && pip install --no-deps "depth-anything-3==0.1.1"

# ---- runtime -----------------------------------------------------------------------------------------
FROM python:${PYTHON_VERSION}-slim-bookworm AS runtime
RUN apt-get update && apt-get install -y --no-install-recommends libusb-1.0-0 libgl1 libgomp1 curl \
 && rm -rf /var/lib/apt/lists/* \
 && useradd --create-home --uid 10001 scarf \
 && mkdir -p /data /weights && chown scarf:scarf /data /weights
COPY --from=builder /opt/venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    SCARF_DATA_DIR=/data \
    SCARF_HOST=0.0.0.0 \
    SCARF_PORT=8000 \
    SCARF_LOG_FORMAT=json \
    SCARF_WORKER_METRICS_PORT=9100 \
    NUMPY_MADVISE_HUGEPAGE=0
USER scarf
WORKDIR /home/scarf
VOLUME ["/data"]
EXPOSE 8000
EXPOSE 9100
# liveness of either command: `scarf serve` answers /healthz, `scarf worker` its metrics port once it consumes
HEALTHCHECK --interval=15s --timeout=3s --start-period=60s --retries=3 \
  CMD curl -fsS -o /dev/null "http://127.0.0.1:${SCARF_PORT}/healthz" \
   || curl -fsS -o /dev/null "http://127.0.0.1:${SCARF_WORKER_METRICS_PORT}/metrics" || exit 1
ENTRYPOINT ["scarf"]
CMD ["serve"]
