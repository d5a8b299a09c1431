"""What the container runs, without Docker: ``credloc serve`` with the map mounted
read-only but for ``error_models/`` and ``records/`` (the compose file's mounts, made
with bind mounts in a private mount namespace, so even root gets EROFS). It serves,
localizes, and an admin rebuild writes a new error-model version; nothing else in the
map changes. (The image's non-root user is checked in test_docker_files.py.)"""

from __future__ import annotations

import hashlib
import os
import shlex
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx
import pytest

from tests.loopback import free_port, wait_for_port

REPO = Path(__file__).resolve().parents[2]
WRITABLE = ("error_models", "records")


def _digest(root: Path) -> dict[str, str]:
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file() and p.relative_to(root).parts[0] not in WRITABLE
    }


def _mounts(map_dir: Path, rw: Path) -> str:
    steps = [f"mount --bind {map_dir} {map_dir}", f"mount -o remount,bind,ro {map_dir}"]
    steps += [f"mount --bind {rw / d} {map_dir / d}" for d in WRITABLE]
    return " && ".join(steps)


@pytest.mark.slow
def test_serving_on_a_read_only_map_rebuilds_into_error_models(sim_tiny_map: Path) -> None:
    probe = subprocess.run(
        ["unshare", "-m", "sh", "-c", "mount --bind / /mnt"], capture_output=True
    )
    if shutil.which("unshare") is None or probe.returncode != 0:
        pytest.skip(f"no private mount namespace here: {probe.stderr[-200:]!r}")
    base = Path(tempfile.mkdtemp(prefix="credloc-ro-"))
    try:
        map_dir, rw = base / "map", base / "rw"
        shutil.copytree(sim_tiny_map, map_dir)
        rw.mkdir()
        for d in WRITABLE:  # the writable parts live outside the read-only mount
            if (map_dir / d).exists():
                shutil.move(map_dir / d, rw / d)
            (rw / d).mkdir(exist_ok=True)
            (map_dir / d).mkdir()
        before = _digest(map_dir)
        port = free_port()
        serve = [
            sys.executable,
            "-m",
            "app.cli",
            "serve",
            "--host",
            "127.0.0.1",
            "--port",
            str(port),
        ]
        script = f"{_mounts(map_dir, rw)} && exec {shlex.join(serve)}"
        env = dict(os.environ, CREDLOC_MAP_DIR=str(map_dir), CREDLOC_ADMIN_TOKEN="t",
                   PYTHONDONTWRITEBYTECODE="1", PYTHONPATH=str(REPO))  # fmt: skip
        proc = subprocess.Popen(["unshare", "-m", "sh", "-c", script], cwd=REPO, env=env,
                                stdout=subprocess.PIPE, stderr=subprocess.STDOUT)  # fmt: skip
        try:
            wait_for_port(port, timeout=180, proc=proc)
            auth = {"Authorization": "Bearer t"}
            with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=120) as c:
                assert c.get("/readyz").status_code == 200
                image = next(map_dir.glob("traversals/q_night/images/*")).read_bytes()
                r = c.post("/v1/localize", files={"image": ("q.jpg", image, "image/jpeg")})
                assert r.status_code == 200, r.text
                old = c.get("/v1/admin/error-models", headers=auth).json()["current"]
                job = c.post("/v1/admin/error-models/rebuild", headers=auth).json()
                deadline = time.monotonic() + 600
                while (state := c.get(job["status_url"], headers=auth).json())["state"] in (
                    "queued", "running"
                ) and time.monotonic() < deadline:  # fmt: skip
                    time.sleep(1)
                assert state["state"] == "succeeded", (state["error"], state["log_tail"])
                new = c.get("/v1/admin/error-models", headers=auth).json()["current"]
                assert new != old
        finally:
            proc.terminate()
            out, _ = proc.communicate(timeout=30)
        assert before == _digest(map_dir), out[-2000:]
        assert (rw / "error_models" / new / "meta.json").is_file()  # written where it may be
    finally:
        shutil.rmtree(base, ignore_errors=True)
