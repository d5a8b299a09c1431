# credloc service image: CPU torch, non-root user, health check. Caches go to /tmp: compose
# runs it on a read-only root filesystem with the map read-only but for error_models/, records/.
# Build from the repository root:  docker build -f docker/Dockerfile -t credloc .
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1 \
    CREDLOC_MAP_DIR=/data/map \
    MPLCONFIGDIR=/tmp/matplotlib XDG_CACHE_HOME=/tmp/cache
RUN apt-get update && apt-get install -y --no-install-recommends libgl1 libglib2.0-0 curl \
    && rm -rf /var/lib/apt/lists/*

WORKDIR /srv/credloc
COPY requirements.lock pyproject.toml README.md ./
# the CPU wheel index keeps pip from resolving torch to a CUDA build
RUN pip install --extra-index-url https://download.pytorch.org/whl/cpu -r requirements.lock
COPY app ./app
RUN pip install --no-deps . && useradd --create-home --uid 10001 credloc
USER credloc

EXPOSE 8000
# healthy = ready to serve: map and error models loaded and the session store answering
# (/readyz, 503 otherwise); /healthz only says the process is up
HEALTHCHECK --interval=15s --timeout=3s --start-period=120s --retries=3 \
    CMD curl -fsS http://127.0.0.1:8000/readyz || exit 1
CMD ["credloc", "serve", "--host", "0.0.0.0", "--port", "8000"]
