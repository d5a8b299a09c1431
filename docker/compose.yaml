# Two credloc replicas sharing one Redis session store and one map volume. The map is
# mounted read-only except error_models/ and records/ (admin rebuilds write new
# error-model versions there, and both replicas follow CURRENT); the containers run as
# a non-root user on a read-only root filesystem.
# Build the map first (credloc simulate / import + build-map + build-error-models) into ./map.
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

  credloc-1:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    environment:
      CREDLOC_MAP_DIR: /data/map
      CREDLOC_SESSION_STORE: redis://redis:6379/0
      CREDLOC_ADMIN_TOKEN: ${CREDLOC_ADMIN_TOKEN:?set an admin token}
      # two replicas on one host: keep replicas x torch threads <= cores (docs/service.md)
      CREDLOC_LOCALIZER__TORCH_THREADS: ${CREDLOC_TORCH_THREADS_PER_REPLICA:-1}
    # the map (images, features, indexes) read-only; only what a rebuild writes is not:
    # error-model versions and the cross-validation records it caches
    volumes:
      - ./map:/data/map:ro
      - ./map/error_models:/data/map/error_models
      - ./map/records:/data/map/records
    read_only: true
    tmpfs:
      - /tmp
    cap_drop: [ALL]
    security_opt: ["no-new-privileges:true"]
    ports:
      - "8001:8000"
    depends_on:
      redis:
        condition: service_healthy

  credloc-2:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    environment:
      CREDLOC_MAP_DIR: /data/map
      CREDLOC_SESSION_STORE: redis://redis:6379/0
      CREDLOC_ADMIN_TOKEN: ${CREDLOC_ADMIN_TOKEN:?set an admin token}
      # two replicas on one host: keep replicas x torch threads <= cores (docs/service.md)
      CREDLOC_LOCALIZER__TORCH_THREADS: ${CREDLOC_TORCH_THREADS_PER_REPLICA:-1}
    # the map (images, features, indexes) read-only; only what a rebuild writes is not:
    # error-model versions and the cross-validation records it caches
    volumes:
      - ./map:/data/map:ro
      - ./map/error_models:/data/map/error_models
      - ./map/records:/data/map/records
    read_only: true
    tmpfs:
      - /tmp
    cap_drop: [ALL]
    security_opt: ["no-new-privileges:true"]
    ports:
      - "8002:8000"
    depends_on:
      redis:
        condition: service_healthy

volumes:
  redis-data:
