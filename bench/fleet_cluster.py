"""A real two-replica deployment on loopback, for the fleet load and throughput benches:
one ``redis-server`` (append-only file on), two ``credloc serve`` replicas on it and an
``nginx`` in front, each a child process that can be killed and restarted.

nginx routes a session's requests to one replica (``hash`` on the session id) and
retries a request on the other replica when the one it chose refuses or drops the
connection (``proxy_next_upstream error timeout non_idempotent``): safe for session
updates only because they carry an ``Idempotency-Key`` (the re-sent update is a replay),
and what lets a fleet ride through a replica's death without seeing it.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tests.loopback import free_port, wait_for_port  # noqa: E402

NGINX_CONF = """
{user}
worker_processes 1;
pid {dir}/nginx.pid;
error_log {dir}/nginx-error.log warn;
events {{ worker_connections 4096; }}
http {{
    access_log off;
    client_body_temp_path {dir}/client_body;
    proxy_temp_path {dir}/proxy;
    fastcgi_temp_path {dir}/fastcgi;
    uwsgi_temp_path {dir}/uwsgi;
    scgi_temp_path {dir}/scgi;
    client_max_body_size 16m;
    client_body_buffer_size 16m;  # bodies stay in memory: a retry to the other replica re-sends them
    # a session's requests go to one replica (hash of its id; other requests spread by
    # their request id), so the replica's last write of the session is the stored one and
    # its update skips a read; a dead replica's sessions move to the other. Not
    # ``consistent``: with two replicas it moves no fewer sessions, and the plain hash
    # splits many sessions evenly (ketama's arcs need not)
    map $uri $credloc_route {{
        ~^/v1/sessions/(?<session>[^/]+) $session;
        default $request_id;
    }}
    upstream credloc {{
        hash $credloc_route;
        server 127.0.0.1:{port_a} max_fails=1 fail_timeout=2s;
        server 127.0.0.1:{port_b} max_fails=1 fail_timeout=2s;
        keepalive 64;
    }}
    # WebSocket upgrades pass through; other requests reuse upstream keep-alive connections
    map $http_upgrade $connection_upgrade {{ default upgrade; "" ""; }}
    server {{
        listen 127.0.0.1:{port};
        location / {{
            proxy_pass http://credloc;
            proxy_http_version 1.1;
            proxy_set_header Upgrade $http_upgrade;
            proxy_set_header Connection $connection_upgrade;
            proxy_set_header X-Forwarded-For $remote_addr;
            proxy_connect_timeout 1s;
            proxy_read_timeout 30s;
            # a replica that died mid-request: the same request (same Idempotency-Key)
            # goes to the other one
            proxy_next_upstream error timeout non_idempotent;
            proxy_next_upstream_tries 2;
        }}
    }}
}}
"""


class Cluster:
    """redis-server + two replicas + nginx under ``workdir``; ``url`` is the proxy's."""

    def __init__(
        self,
        map_dir: Path,
        workdir: Path,
        appendfsync: str = "everysec",
        env: dict[str, str] | None = None,
    ) -> None:
        self.map_dir, self.workdir, self.appendfsync = map_dir, workdir, appendfsync
        self.extra_env = env or {}
        self.redis_port = free_port()
        self.replica_ports = [free_port(), free_port()]
        self.port = free_port()
        self.redis: subprocess.Popen | None = None
        self.replicas: list[subprocess.Popen | None] = [None, None]
        self.nginx: subprocess.Popen | None = None

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def replica_url(self, k: int) -> str:
        return f"http://127.0.0.1:{self.replica_ports[k]}"

    # -- lifecycle --------------------------------------------------------------------
    def start(self) -> None:
        self.workdir.mkdir(parents=True, exist_ok=True)
        try:
            self.start_redis()
            for k in (0, 1):
                self.start_replica(k)
            for k in (0, 1):
                self.wait_ready(k)
            self.start_nginx()
        except BaseException:  # a replica that never got ready must not outlive the bench
            self.stop()
            raise

    def stop(self) -> None:
        for proc in (self.nginx, *self.replicas, self.redis):
            if proc is not None and proc.poll() is None:
                proc.terminate()
                try:
                    proc.wait(15)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait(5)

    # -- redis ------------------------------------------------------------------------
    def start_redis(self) -> None:
        binary = shutil.which("redis-server")
        if binary is None:
            raise RuntimeError("redis-server is not installed (apt-get install redis-server)")
        data = self.workdir / "redis"
        data.mkdir(exist_ok=True)
        self.redis = subprocess.Popen(
            [binary, "--port", str(self.redis_port), "--bind", "127.0.0.1", "--dir", str(data),
             "--save", "", "--appendonly", "yes", "--appendfsync", self.appendfsync,
             "--protected-mode", "no"],
            stdout=(self.workdir / "redis.log").open("ab"), stderr=subprocess.STDOUT,
        )  # fmt: skip
        wait_for_port(self.redis_port, 30, self.redis)
        self._wait_redis_loaded()

    def _wait_redis_loaded(self) -> None:
        """Redis answers LOADING while it replays the append-only file."""
        import redis

        client = redis.Redis(port=self.redis_port, socket_timeout=2)
        deadline = time.monotonic() + 60
        while True:
            try:
                client.ping()
                return
            except redis.BusyLoadingError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.05)
            finally:
                client.close()

    def signal_redis(self, sig: int) -> None:
        assert self.redis is not None
        self.redis.send_signal(sig)
        self.redis.wait(60)
        self.redis = None

    # -- replicas ---------------------------------------------------------------------
    def start_replica(self, k: int) -> None:
        env = dict(os.environ, PYTHONPATH=str(ROOT), CREDLOC_MAP_DIR=str(self.map_dir),
                   CREDLOC_SESSION_STORE=f"redis://127.0.0.1:{self.redis_port}/0",
                   CREDLOC_LOG_LEVEL="warning", **self.extra_env)  # fmt: skip
        self.replicas[k] = subprocess.Popen(
            [sys.executable, "-m", "app.cli", "serve", "--host", "127.0.0.1",
             "--port", str(self.replica_ports[k])],
            cwd=ROOT, env=env,
            stdout=(self.workdir / f"replica{k}.log").open("ab"), stderr=subprocess.STDOUT,
        )  # fmt: skip

    def wait_ready(self, k: int, timeout: float = 900) -> None:
        proc = self.replicas[k]
        wait_for_port(self.replica_ports[k], timeout, proc)
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            try:
                if httpx.get(f"{self.replica_url(k)}/readyz", timeout=2).status_code == 200:
                    return
            except httpx.HTTPError:
                pass
            time.sleep(0.1)
        raise TimeoutError(f"replica {k} not ready after {timeout} s")

    def kill_replica(self, k: int) -> None:
        proc = self.replicas[k]
        assert proc is not None
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
        self.replicas[k] = None

    # -- nginx ------------------------------------------------------------------------
    def start_nginx(self) -> None:
        binary = shutil.which("nginx") or "/usr/sbin/nginx"
        if not Path(binary).exists():
            raise RuntimeError("nginx is not installed (apt-get install nginx)")
        conf_dir = self.workdir / "nginx"
        conf_dir.mkdir(exist_ok=True)
        conf = conf_dir / "nginx.conf"
        # started by root, nginx would run its workers as nobody, who cannot use the
        # temp paths under workdir: keep them the invoking user's
        user = "user root;" if os.geteuid() == 0 else ""
        conf.write_text(NGINX_CONF.format(user=user, dir=conf_dir, port=self.port,
                                          port_a=self.replica_ports[0], port_b=self.replica_ports[1]))  # fmt: skip
        self.nginx = subprocess.Popen(
            [binary, "-p", str(conf_dir), "-c", str(conf), "-e", str(conf_dir / "nginx-error.log"),
             "-g", "daemon off;"],
            stdout=(self.workdir / "nginx.log").open("ab"), stderr=subprocess.STDOUT,
        )  # fmt: skip
        wait_for_port(self.port, 30, self.nginx)
