"""The serve command really starts: a uvicorn process on a free loopback port."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import httpx
import pytest

from tests.loopback import free_port, wait_for_port


@pytest.mark.realdata
def test_serve_answers_health(gardens_point_map: Path) -> None:
    port = free_port()
    env = dict(os.environ, CREDLOC_MAP_DIR=str(gardens_point_map))
    proc = subprocess.Popen(
        [sys.executable, "-m", "app.cli", "serve", "--host", "127.0.0.1", "--port", str(port)],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
    )
    try:
        wait_for_port(port, timeout=120, proc=proc)
        base = f"http://127.0.0.1:{port}"
        assert httpx.get(f"{base}/healthz").json() == {"status": "ok"}
        info = httpx.get(f"{base}/v1/map").json()
        assert [t["name"] for t in info["traversals"]] == ["day_left", "day_right", "night_right"]
    finally:
        proc.terminate()
        out, _ = proc.communicate(timeout=30)
    # uvicorn re-raises SIGTERM after a graceful shutdown
    assert proc.returncode in (0, -signal.SIGTERM), out.decode(errors="replace")[-2000:]
