# rayfarm on one Docker host: Redis with AOF persistence, one scheduler, N workers.
#
#   export RAYFARM_REDIS_PASSWORD=$(openssl rand -hex 16)
#   docker compose -f deploy/docker-compose.yml up -d --scale worker=4
#   docker compose -f deploy/docker-compose.yml run --rm -v "$PWD/examples:/jobs:ro" \
#       submit /jobs/orbit.toml
#   docker compose -f deploy/docker-compose.yml run --rm status
#
# Frames land in ./out (the scheduler's --out-root). Workers on other machines join by
# pointing `rayfarm worker --redis` at this Redis (port 6379, same password).
name: rayfarm

x-rayfarm: &rayfarm
  build:
    context: ..
    dockerfile: deploy/Dockerfile
  image: rayfarm:latest
  environment:
    RAYFARM_REDIS: "redis://:${RAYFARM_REDIS_PASSWORD:?set RAYFARM_REDIS_PASSWORD}@redis:6379/0"
  depends_on:
    redis:
      condition: service_healthy

services:
  redis:
    image: redis:7
    # appendonly: every queue change is logged, so a restart loses at most 1 s of it
    # (appendfsync everysec); leases and heartbeats pick up where they were.
    command: ["redis-server", "--appendonly", "yes", "--appendfsync", "everysec",
              "--requirepass", "${RAYFARM_REDIS_PASSWORD:?set RAYFARM_REDIS_PASSWORD}"]
    ports: ["6379:6379"]
    volumes: ["redis-data:/data"]
    healthcheck:
      test: ["CMD-SHELL", "redis-cli -a \"$$REDIS_PASSWORD\" --no-auth-warning ping | grep -q PONG"]
      interval: 5s
      retries: 10
    environment:
      REDIS_PASSWORD: "${RAYFARM_REDIS_PASSWORD:?set RAYFARM_REDIS_PASSWORD}"
    restart: unless-stopped

  scheduler:
    <<: *rayfarm
    command: ["scheduler", "--out-root", "/out"]
    volumes: ["./out:/out"]
    restart: unless-stopped

  worker:
    <<: *rayfarm
    command: ["worker", "--cache-dir", "/cache"]
    # SIGTERM: the worker finishes (or hands back) its tile, then exits.
    stop_grace_period: 5m
    restart: unless-stopped
    deploy:
      replicas: 2

  # One-shot helpers (`docker compose run --rm submit JOB.toml`, `... run --rm status`).
  submit:
    <<: *rayfarm
    entrypoint: ["rayfarm", "submit", "--out-root", "/out"]
    profiles: ["tools"]
  status:
    <<: *rayfarm
    entrypoint: ["rayfarm", "status"]
    profiles: ["tools"]

volumes:
  redis-data:
