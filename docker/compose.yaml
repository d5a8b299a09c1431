# Two credloc replicas sharing one Redis session store and one map volume (read-write:
# admin rebuilds write new error-model versions into it, and both replicas follow CURRENT).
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
    volumes:
      - ./map:/data/map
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
    volumes:
      - ./map:/data/map
    ports:
      - "8002:8000"
    depends_on:
      redis:
        condition: service_healthy

volumes:
  redis-data:
