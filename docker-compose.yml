# Production layout: API, scalable workers, Redis (AOF, noeviction) and an S3-compatible
# store (SeaweedFS). The api and worker containers are stateless (read-only root, /tmp only):
# inputs and artifacts live in the bucket, so workers on other machines need no shared disk.
#   docker compose up -d                      # api, 2 workers, redis, s3
#   docker compose up -d --scale worker=4     # any number of workers
# Set S3_ACCESS_KEY / S3_SECRET_KEY in the environment (or .env) for real credentials.
# The api binds 0.0.0.0, so it refuses to start until an API key exists (keys live in Redis):
#   docker compose run --rm api autoragdoll keys create --tenant ops --admin
# tests/service/test_compose.py checks the properties below; keep them in step.
x-env: &env
  AUTORAGDOLL_REDIS_URL: redis://redis:6379/0
  AUTORAGDOLL_ARTIFACT_STORE: s3://autoragdoll/jobs
  AUTORAGDOLL_S3_ENDPOINT_URL: http://s3:8333
  AWS_ACCESS_KEY_ID: ${S3_ACCESS_KEY:-autoragdoll}
  AWS_SECRET_ACCESS_KEY: ${S3_SECRET_KEY:-change-me-autoragdoll}
  AWS_DEFAULT_REGION: us-east-1
  AUTORAGDOLL_DATA_DIR: /tmp/autoragdoll
  AUTORAGDOLL_QUEUE: autoragdoll
  AUTORAGDOLL_RETENTION_S: "86400"
  AUTORAGDOLL_MAX_UPLOAD_BYTES: "268435456"
  AUTORAGDOLL_SOFT_TIME_LIMIT_S: "300"
  AUTORAGDOLL_HARD_TIME_LIMIT_S: "330"
  AUTORAGDOLL_VISIBILITY_TIMEOUT_S: "3600"
  AUTORAGDOLL_MAX_ATTEMPTS: "3"
  AUTORAGDOLL_MAX_TASKS_PER_CHILD: "100"
  AUTORAGDOLL_CORS_ORIGINS: '[]'

services:
  redis:
    image: redis:7-alpine
    # appendfsync always: an accepted job is on disk before the API answers 202.
    command: ["redis-server", "--appendonly", "yes", "--appendfsync", "always",
              "--maxmemory-policy", "noeviction"]
    volumes:
      - redis-data:/data
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      timeout: 3s
      retries: 10
    restart: unless-stopped

  s3:
    image: chrislusf/seaweedfs:4.48
    # master + volume + filer + S3 gateway in one process; the admin identity comes from
    # AWS_ACCESS_KEY_ID / AWS_SECRET_ACCESS_KEY.
    command: ["server", "-dir=/data", "-s3", "-s3.port=8333", "-s3.port.iceberg=0",
              "-s3.port.lance=0", "-master.volumeSizeLimitMB=1024"]
    environment:
      AWS_ACCESS_KEY_ID: ${S3_ACCESS_KEY:-autoragdoll}
      AWS_SECRET_ACCESS_KEY: ${S3_SECRET_KEY:-change-me-autoragdoll}
    volumes:
      - s3-data:/data
    healthcheck:  # the S3 gateway's own health endpoint
      test: ["CMD", "wget", "-q", "-O", "/dev/null", "http://127.0.0.1:8333/healthz"]
      interval: 5s
      timeout: 3s
      retries: 20
    restart: unless-stopped

  api:
    build: .
    image: autoragdoll:latest
    command: ["autoragdoll", "serve", "--no-worker", "--host", "0.0.0.0", "--port", "8000"]
    environment: *env
    ports:
      - "8000:8000"
    read_only: true
    tmpfs:
      - /tmp
    depends_on:
      redis:
        condition: service_healthy
      s3:
        condition: service_healthy
    healthcheck:  # /readyz: broker, job store and storage reachable (503 otherwise)
      test: ["CMD", "python", "-c",
             "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/readyz', timeout=4)"]
      interval: 10s
      timeout: 5s
      retries: 5
      start_period: 20s
    restart: unless-stopped

  worker:
    build: .  # the same image as the api (so `up` never tries to pull it)
    image: autoragdoll:latest
    command: ["celery", "-A", "autoragdoll.worker.celery_app", "worker", "--pool=prefork",
              "--concurrency=1", "-Q", "autoragdoll", "--without-mingle", "--without-gossip",
              "--loglevel=INFO"]
    environment: *env
    read_only: true
    tmpfs:
      - /tmp
    depends_on:
      redis:
        condition: service_healthy
      s3:
        condition: service_healthy
    deploy:
      replicas: 2
    healthcheck:  # the worker's own node answers a remote-control ping over Redis
      test: ["CMD-SHELL", "celery -A autoragdoll.worker.celery_app inspect ping -d celery@$$HOSTNAME --timeout 5"]
      interval: 30s
      timeout: 15s
      retries: 3
      start_period: 30s
    stop_grace_period: 360s  # longer than the hard time limit: warm shutdown finishes the job
    restart: unless-stopped

volumes:
  redis-data:
  s3-data:
