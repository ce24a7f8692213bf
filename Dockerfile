# autoragdoll: one image for the API and the worker (docker-compose.yml picks the command).
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    AUTORAGDOLL_DATA_DIR=/data \
    AUTORAGDOLL_HOST=0.0.0.0 \
    AUTORAGDOLL_PORT=8000

# libgl/libglib for trimesh's optional image paths, libspatialindex for rtree.
RUN apt-get update \
    && apt-get install -y --no-install-recommends libspatialindex-dev libglib2.0-0 \
    && rm -rf /var/lib/apt/lists/*

WORKDIR /app
COPY pyproject.toml README.md ./
COPY pipeline ./pipeline
COPY service ./service
COPY worker ./worker
COPY openapi ./openapi
RUN pip install --no-cache-dir .

RUN useradd --create-home --uid 1000 autoragdoll && mkdir -p /data && chown autoragdoll /data
USER autoragdoll
VOLUME ["/data"]
EXPOSE 8000

# Default: the API only; workers run as separate containers sharing Redis and /data.
CMD ["autoragdoll", "serve", "--no-worker"]
