# Two credloc replicas sharing one Redis (sessions, admin jobs) and one map volume, and a
# Dask scheduler with two workers, from the same image, that run the replicas' admin jobs
# (error-model rebuilds; adding and retiring traversals). Every container sees the map at
# the same path (/data/map): a Dask task receives the bundle's path, not its contents.
# The replicas mount the map read-only except what an error-model rebuild writes (error-
# model versions, the cross-validation records it caches, map versions), and run as a
# non-root user on a read-only root filesystem. Adding or retiring a traversal also writes
# the manifest and the new traversal's folder, so run it where the map is writable, e.g.
#   docker compose exec dask-worker-1 credloc add-traversal /data/map /data/incoming/DRIVE \
#     --scheduler tcp://dask-scheduler:8786
# (the replicas then follow CURRENT onto the new map version), or mount ./map read-write
# on the replicas to use POST /v1/admin/traversals.
# Build the map first (credloc simulate / import + build-map + build-error-models) into
# ./map; drives to add go under ./incoming (read-only), named relative to it in the API.
x-image: &image
  build:
    context: ..
    dockerfile: docker/Dockerfile

x-hardened: &hardened
  read_only: true
  tmpfs:
    - /tmp
  cap_drop: [ALL]
  security_opt: ["no-new-privileges:true"]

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
    <<: [*image, *hardened]
    command: ["dask", "scheduler", "--host", "0.0.0.0", "--port", "8786", "--no-dashboard"]
    healthcheck:
      test: ["CMD", "python", "-c", "import socket; socket.create_connection(('127.0.0.1', 8786), 2)"]
      interval: 10s
      timeout: 3s
      retries: 5

  dask-worker-1: &dask-worker
    <<: [*image, *hardened]
    # one thread per worker: each task runs torch and BLAS on one thread, parallelism
    # comes from workers (add workers, not threads)
    command: ["dask", "worker", "tcp://dask-scheduler:8786", "--nthreads", "1",
              "--memory-limit", "6GiB", "--local-directory", "/tmp/dask-worker", "--no-dashboard"]
    environment:
      OMP_NUM_THREADS: "1"
      MKL_NUM_THREADS: "1"
      OPENBLAS_NUM_THREADS: "1"
    # workers write features, records and models into the bundle: read-write
    volumes:
      - ./map:/data/map
      - ./incoming:/data/incoming:ro
    healthcheck:
      disable: true
    depends_on:
      dask-scheduler:
        condition: service_healthy

  dask-worker-2: *dask-worker

  credloc-1: &replica
    <<: [*image, *hardened]
    environment:
      CREDLOC_MAP_DIR: /data/map
      CREDLOC_SESSION_STORE: redis://redis:6379/0
      CREDLOC_ADMIN_TOKEN: ${CREDLOC_ADMIN_TOKEN:?set an admin token}
      CREDLOC_DASK_SCHEDULER: tcp://dask-scheduler:8786
      CREDLOC_IMPORT_ROOT: /data/incoming
      # two replicas on one host: keep replicas x torch threads <= cores (docs/service.md)
      CREDLOC_LOCALIZER__TORCH_THREADS: ${CREDLOC_TORCH_THREADS_PER_REPLICA:-1}
    # the map (images, features, indexes) read-only; only what a rebuild writes is not
    volumes:
      - ./map:/data/map:ro
      - ./map/error_models:/data/map/error_models
      - ./map/records:/data/map/records
      - ./map/maps:/data/map/maps
      - ./incoming:/data/incoming:ro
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
