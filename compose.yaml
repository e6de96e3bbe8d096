# tgvo on one Docker host: Redis (broker + job indexes), the API, CPU workers, and an optional GPU worker.
#   docker compose up -d --build                 # API on http://localhost:8000
#   docker compose --profile gpu up -d --build   # also one GPU worker per host GPU (NVIDIA runtime)
#   docker compose run --rm api tgvo token create --tenant NAME
#   docker compose up -d --scale worker=3        # more CPU workers
# Inputs on shared storage go in ${TGVO_INPUTS:-./inputs} (read-only, submitted as input_uri=/inputs/...).
# Scaling out to more machines: docs/deployment.md.
name: tgvo

x-tgvo-env: &tgvo-env
  TGVO_REDIS_URL: redis://redis:6379/0
  TGVO_DATA_DIR: /data
  TGVO_INPUT_ROOTS: /inputs
  TGVO_AUTH_ENABLED: "true"
  TGVO_JOB_TIME_LIMIT_S: "21600"

x-tgvo-volumes: &tgvo-volumes
  - tgvo-data:/data
  - ${TGVO_INPUTS:-./inputs}:/inputs:ro

services:
  redis:
    image: redis:7.2-alpine
    # AOF so queued jobs and indexes survive a restart; noeviction so Redis never drops a queued job
    command: ["redis-server", "--appendonly", "yes", "--appendfsync", "everysec", "--save", "",
              "--maxmemory-policy", "noeviction"]
    volumes:
      - redis-data:/data
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      timeout: 3s
      retries: 12
    restart: unless-stopped

  api:
    build:
      context: .
      dockerfile: docker/Dockerfile.api
    image: tgvo-api:latest
    environment:
      <<: *tgvo-env
      WEB_CONCURRENCY: "2"
    volumes: *tgvo-volumes
    ports:
      - "8000:8000"
    depends_on:
      redis:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "python", "-c",
             "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=4)"]
      interval: 15s
      timeout: 5s
      retries: 3
      start_period: 10s
    restart: unless-stopped

  worker:
    build:
      context: .
      dockerfile: docker/Dockerfile.worker
    image: tgvo-worker:latest
    environment: *tgvo-env
    volumes: *tgvo-volumes
    command: ["--concurrency", "2"]
    depends_on:
      redis:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "python", "-m", "services.worker.healthcheck"]
      interval: 30s
      timeout: 10s
      retries: 3
      start_period: 60s
    # a stopped worker finishes its job within the grace period; otherwise the job resumes on another worker
    stop_grace_period: 60s
    restart: unless-stopped

  worker-gpu:
    profiles: ["gpu"]
    build:
      context: .
      dockerfile: docker/Dockerfile.worker
      args:
        TORCH_INDEX_URL: https://download.pytorch.org/whl/cu128
    image: tgvo-worker-gpu:latest
    environment: *tgvo-env
    volumes: *tgvo-volumes
    # one GPU worker per GPU, one job at a time (the model is loaded lazily in the job's process)
    command: ["--concurrency", "1", "--hostname", "gpu@%h"]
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
      test: ["CMD", "python", "-m", "services.worker.healthcheck"]
      interval: 30s
      timeout: 10s
      retries: 3
      start_period: 120s
    stop_grace_period: 60s
    restart: unless-stopped

volumes:
  redis-data: {}
  tgvo-data: {}
