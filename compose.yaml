# A distributed scarf: Redis (append-only persistence), the API, and GPU workers sharing one data volume.
#   SCARF_API_KEYS="fleet:change-me" docker compose up --build --scale worker=2
name: scarf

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
      SCARF_API_KEYS: ${SCARF_API_KEYS:?set SCARF_API_KEYS=tenant:key}
      SCARF_LOG_FORMAT: json
    ports:
      - "8000:8000"
    volumes:
      - scarf-data:/data
    depends_on:
      redis:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "curl", "-fsS", "http://127.0.0.1:8000/healthz"]
      interval: 15s
      timeout: 3s
      retries: 3
    restart: unless-stopped

  worker:
    build:
      context: .
      args:
        VARIANT: cuda
    image: scarf:cuda
    command: ["worker"]
    environment:
      SCARF_REDIS_URL: redis://redis:6379/0
      SCARF_DATA_DIR: /data
      SCARF_DEVICE: cuda
      SCARF_DA3_VARIANT: ${SCARF_DA3_VARIANT:-da3-large}
      SCARF_DA3_WEIGHTS: /weights/da3
      SCARF_LIGHTGLUE_WEIGHTS: /weights/lightglue
      SCARF_LOG_FORMAT: json
    volumes:
      - scarf-data:/data
      - ${SCARF_WEIGHTS_DIR:-./weights}:/weights:ro
    depends_on:
      redis:
        condition: service_healthy
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]
    healthcheck:
      test: ["CMD", "python", "-c", "import redis, os; redis.Redis.from_url(os.environ['SCARF_REDIS_URL']).ping()"]
      interval: 30s
      timeout: 5s
      retries: 3
    restart: unless-stopped

volumes:
  redis-data:
  scarf-data:
