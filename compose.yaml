# A distributed scarf: Redis (append-only persistence), the API, and GPU workers sharing one data volume.
#   mkdir -p secrets && echo "fleet:change-me" > secrets/api-keys.txt && chmod 644 secrets/api-keys.txt
#   docker compose up --build                    # Redis, the API, one worker on GPU 0
#   docker compose --profile gpu1 up --build     # ... and a second worker on GPU 1
# One worker service per GPU, each pinned with `device_ids`: `--scale worker=N` would give every replica the
# same GPU (Compose reserves devices per service, not per replica). For more GPUs copy `worker-gpu1` with the
# next device id (and its own profile). Every worker serves Prometheus /metrics on port 9100 (its healthcheck).
name: scarf

x-worker: &worker
  build:
    context: .
    args:
      VARIANT: cuda
  image: scarf:cuda
  command: ["worker"]
  environment:
    SCARF_REDIS_URL: redis://redis:6379/0
    SCARF_DATA_DIR: /data
    SCARF_HOST: 0.0.0.0
    SCARF_DEVICE: cuda
    SCARF_DA3_VARIANT: ${SCARF_DA3_VARIANT:-da3-large}
    SCARF_DA3_WEIGHTS: /weights/da3
    SCARF_LIGHTGLUE_WEIGHTS: /weights/lightglue
    SCARF_LOG_FORMAT: json
    SCARF_WORKER_METRICS_PORT: "9100"
  expose:
    - "9100"
  volumes:
    - scarf-data:/data
    - ${SCARF_WEIGHTS_DIR:-./weights}:/weights:ro
  depends_on:
    redis:
      condition: service_healthy
  healthcheck:
    # the worker itself: its metrics endpoint answers once it consumes jobs (reconciled, queue joined), and
    # scarf_worker_up is 1 while its consumer threads are alive and Redis answers
    test: ["CMD-SHELL", "curl -fsS http://127.0.0.1:9100/metrics | grep -q '^scarf_worker_up 1'"]
    interval: 30s
    timeout: 5s
    retries: 3
    start_period: 120s
  restart: unless-stopped

services:
  redis:
    image: redis:7-alpine
    command: ["redis-server", "--appendonly", "yes", "--appendfsync", "everysec"]
    volumes:
      - redis-data:/data
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      timeout: 3s
      retries: 10
    restart: unless-stopped

  api:
    build:
      context: .
      args:
        VARIANT: cpu
    image: scarf:cpu
    command: ["serve"]
    environment:
      SCARF_REDIS_URL: redis://redis:6379/0
      SCARF_DATA_DIR: /data
      SCARF_HOST: 0.0.0.0
      SCARF_PORT: "8000"
      SCARF_API_KEYS_FILE: /run/secrets/scarf_api_keys
      SCARF_LOG_FORMAT: json
    secrets:
      - scarf_api_keys
    ports:
      - "8000:8000"
    volumes:
      - scarf-data:/data
    depends_on:
      redis:
        condition: service_healthy
    healthcheck:
      # readiness, not liveness: storage writable with room, Redis reachable, a live worker, weights present
      test: ["CMD", "curl", "-fsS", "-o", "/dev/null", "http://127.0.0.1:8000/readyz"]
      interval: 15s
      timeout: 3s
      retries: 3
      start_period: 120s
    restart: unless-stopped

  worker:
    <<: *worker
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              device_ids: ["0"]
              capabilities: [gpu]

  worker-gpu1:
    <<: *worker
    profiles: ["gpu1"]
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              device_ids: ["1"]
              capabilities: [gpu]

secrets:
  scarf_api_keys:
    file: ./secrets/api-keys.txt

volumes:
  redis-data:
  scarf-data:
