# Two credloc replicas sharing one Redis (sessions, admin jobs) and one map volume, and a
# Dask scheduler with two workers, from the same image, for the replicas' admin jobs
# (error-model rebuilds, adding and retiring traversals).
# The map volume is mounted read-write at the same path (/data/map) everywhere: a Dask
# task receives the bundle's path, not its contents, and the replicas follow CURRENT on it.
# Build the map first (credloc simulate / import + build-map + build-error-models) into ./map;
# drives to add go under ./incoming (read-only here), named relative to it in the API.
x-credloc: &credloc
  build:
    context: ..
    dockerfile: docker/Dockerfile
  volumes:
    - ./map:/data/map
    - ./incoming:/data/incoming:ro

services:
  redis:
    image: redis:7-alpine
    command: ["redis-server", "--appendonly", "yes"]
    volumes:
      - redis-data:/data
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 10s
      timeout: 3s
      retries: 5

  dask-scheduler:
    <<: *credloc
    command: ["dask", "scheduler", "--host", "0.0.0.0", "--port", "8786", "--no-dashboard"]
    healthcheck:
      test: ["CMD", "python", "-c", "import socket; socket.create_connection(('127.0.0.1', 8786), 2)"]
      interval: 10s
      timeout: 3s
      retries: 5

  dask-worker-1: &dask-worker
    <<: *credloc
    # one thread per worker: each task runs torch and BLAS on one thread, parallelism
    # comes from workers (add workers, not threads)
    command: ["dask", "worker", "tcp://dask-scheduler:8786", "--nthreads", "1",
              "--memory-limit", "6GiB", "--local-directory", "/tmp/dask-worker", "--no-dashboard"]
    healthcheck:
      disable: true
    depends_on:
      dask-scheduler:
        condition: service_healthy

  dask-worker-2: *dask-worker

  credloc-1: &replica
    <<: *credloc
    environment:
      CREDLOC_MAP_DIR: /data/map
      CREDLOC_SESSION_STORE: redis://redis:6379/0
      CREDLOC_ADMIN_TOKEN: ${CREDLOC_ADMIN_TOKEN:?set an admin token}
      CREDLOC_DASK_SCHEDULER: tcp://dask-scheduler:8786
      CREDLOC_IMPORT_ROOT: /data/incoming
    ports:
      - "8001:8000"
    depends_on:
      redis:
        condition: service_healthy
      dask-scheduler:
        condition: service_healthy

  credloc-2:
    <<: *replica
    ports:
      - "8002:8000"

volumes:
  redis-data:
