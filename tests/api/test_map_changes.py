"""Map changes under load, through real replicas: ``credloc serve`` processes on loopback
sharing one map folder and one real redis-server.

* adding a traversal over the admin API while requests run: no 5xx, every reply names
  one published (map version, error-model version) pair, and the replica ends on the new;
* rebuild under fire: a rebuild SIGKILLed mid-run leaves the old version serving and the
  next one succeeds; two rebuilds requested at once on two replicas give one new
  version; unpinned replicas all move to it, a pinned one stays, its own rebuild
  included; any replica answers for any replica's job.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from app.storage.model_versions import ErrorModelStore
from tests.conftest import RedisServer
from tests.loopback import free_port, wait_for_port

pytestmark = pytest.mark.slow

TOKEN = "map-change-token"
AUTH = {"Authorization": f"Bearer {TOKEN}"}


class Replica:
    """One ``credloc serve`` process."""

    def __init__(self, map_dir: Path, redis: RedisServer, log: Path, **env: str) -> None:
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.log = log
        self.env = {**os.environ, "CREDLOC_MAP_DIR": str(map_dir), "CREDLOC_ADMIN_TOKEN": TOKEN,
                    "CREDLOC_SESSION_STORE": redis.url, **env}  # fmt: skip
        self.proc: subprocess.Popen[bytes] | None = None

    def start(self) -> None:
        with self.log.open("ab") as out:
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "app.cli", "serve", "--port", str(self.port)],
                env=self.env, stdout=out, stderr=subprocess.STDOUT,
            )  # fmt: skip
        wait_for_port(self.port, 180, self.proc)

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(30)
            except subprocess.TimeoutExpired:
                self.proc.kill()

    def get(self, path: str) -> httpx.Response:
        return httpx.get(self.url + path, headers=AUTH, timeout=30)

    def post(self, path: str, **kw: object) -> httpx.Response:
        return httpx.post(self.url + path, headers=AUTH, timeout=60, **kw)  # type: ignore[arg-type]

    def served(self) -> tuple[str, str]:
        ready = httpx.get(self.url + "/readyz", timeout=30).json()
        return ready["map_version"], ready["error_models"]


def wait_job(replica: Replica, job_id: str, timeout: float = 600) -> dict:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        job = replica.get(f"/v1/admin/jobs/{job_id}").json()
        if job["state"] in ("succeeded", "failed"):
            return job
        time.sleep(0.3)
    raise TimeoutError(f"job {job_id} still running: {job}")


def wait_serving(replica: Replica, error_models: str, timeout: float = 120) -> None:
    """Until the replica's /readyz (which follows CURRENT, every 5 s) names the version."""
    deadline = time.monotonic() + timeout
    while replica.served()[1] != error_models:
        assert time.monotonic() < deadline, f"{replica.url} still on {replica.served()}"
        time.sleep(0.5)


@pytest.fixture
def redis(tmp_path: Path) -> Iterator[RedisServer]:
    if shutil.which("redis-server") is None:
        if os.environ.get("CI"):
            pytest.fail("redis-server missing in CI: .ci/run must install it")
        pytest.skip("redis-server not installed (CI installs it)")
    server = RedisServer(tmp_path)
    server.start()
    yield server
    server.stop()


@pytest.fixture
def tiny(sim_tiny_map: Path, tmp_path: Path) -> Path:
    out = tmp_path / "map"
    shutil.copytree(sim_tiny_map, out)
    return out


def _images(folder: Path) -> list[bytes]:
    return [p.read_bytes() for p in sorted(folder.glob("*.jpg"))]


def test_the_service_answers_throughout_an_add(
    tiny: Path, sim_tiny_drive: Path, redis: RedisServer, tmp_path: Path
) -> None:
    replica = Replica(tiny, redis, tmp_path / "replica.log",
                      CREDLOC_IMPORT_ROOT=str(sim_tiny_drive.parent))  # fmt: skip
    replica.start()
    try:
        before = replica.served()
        images = (
            _images(tiny / "traversals" / "sunny_1" / "images")[:3] + _images(sim_tiny_drive)[:3]
        )
        replies: list[tuple[int, dict]] = []
        done = threading.Event()

        def load() -> None:
            with httpx.Client(base_url=replica.url, timeout=60) as client:
                while not done.is_set():
                    for img in images:
                        r = client.post(
                            "/v1/localize", files={"image": ("q.jpg", img, "image/jpeg")}
                        )
                        replies.append((r.status_code, r.json()))

        worker = threading.Thread(target=load, daemon=True)
        worker.start()
        r = replica.post("/v1/admin/traversals", json={"src": sim_tiny_drive.name})
        assert r.status_code == 202, r.text
        job = wait_job(replica, r.json()["job_id"])
        assert job["state"] == "succeeded", job
        after = (job["result"]["map_version"], job["result"]["version"])
        wait_serving(replica, after[1])
        n = len(replies)
        while len(replies) < n + len(images):  # a full round on the new version
            time.sleep(0.2)
        done.set()
        worker.join(120)
    finally:
        replica.stop()
    assert {s for s, _ in replies} == {200}, [b for s, b in replies if s != 200][:3]
    pairs = [(b["map_version"], b["error_model_version"]) for _, b in replies]
    assert set(pairs) == {before, after}  # never new models on the old map, or the reverse
    first_new = pairs.index(after)
    assert set(pairs[first_new:]) == {after}  # one replica: it never goes back
    served_new = {b["traversal"] for _, b in replies[first_new:] if b["status"] == "ok"}
    served_old = {b["traversal"] for _, b in replies[:first_new] if b["status"] == "ok"}
    assert "sunny_2" not in served_old and "sunny_2" in served_new
    assert (
        job["progress"]["stage"] == "cross-validation" and job["result"]["traversal"] == "sunny_2"
    )


@pytest.fixture
def replicas(tiny: Path, redis: RedisServer, tmp_path: Path) -> Iterator[list[Replica]]:
    """Replicas a and b (unpinned) and c (pinned to the map's first error-model version)."""
    pinned = ErrorModelStore(tiny / "error_models").current()
    assert pinned is not None
    group = [Replica(tiny, redis, tmp_path / f"{n}.log") for n in ("a", "b")]
    group.append(Replica(tiny, redis, tmp_path / "c.log", CREDLOC_ERROR_MODEL_VERSION=pinned))
    starters = [threading.Thread(target=r.start) for r in group]
    for t in starters:
        t.start()
    for t in starters:
        t.join()
    yield group
    for r in group:
        r.stop()


def test_rebuild_under_fire(replicas: list[Replica], tiny: Path) -> None:
    a, b, c = replicas
    store = ErrorModelStore(tiny / "error_models")
    first = store.current()
    assert {r.served()[1] for r in replicas} == {first}

    # 1. a rebuild SIGKILLed mid-run (while cross-validating): nothing changes
    shutil.rmtree(tiny / "records")  # so that the rebuild has work to be killed in
    job_id = a.post("/v1/admin/error-models/rebuild").json()["job_id"]
    deadline = time.monotonic() + 300
    while (job := b.get(f"/v1/admin/jobs/{job_id}").json())["progress"].get("stage") is None:
        assert job["state"] in ("queued", "running") and time.monotonic() < deadline, job
        time.sleep(0.1)
    assert job["pid"] is not None and job["replica"] != ""  # read on b: a's job, live
    os.kill(job["pid"], signal.SIGKILL)
    killed = wait_job(b, job_id)
    assert killed["state"] == "failed" and "signal 9" in killed["error"]
    assert store.current() == first and store.versions() == [first]
    assert {r.served()[1] for r in replicas} == {first}

    # 2. two rebuilds requested at once on two replicas: one runs, one is refused
    gate = threading.Barrier(2)
    answers: dict[str, httpx.Response] = {}

    def ask(r: Replica, key: str) -> None:
        gate.wait()
        answers[key] = r.post("/v1/admin/error-models/rebuild")

    askers = [threading.Thread(target=ask, args=(r, k)) for r, k in ((a, "a"), (b, "b"))]
    for t in askers:
        t.start()
    for t in askers:
        t.join()
    codes = sorted(r.status_code for r in answers.values())
    assert codes == [202, 409], {k: r.text for k, r in answers.items()}
    refused = next(r for r in answers.values() if r.status_code == 409).json()["error"]
    accepted = next(r for r in answers.values() if r.status_code == 202).json()
    assert (
        refused["code"] == "rebuild_in_progress" and refused["detail"]["id"] == accepted["job_id"]
    )
    runner = a if answers["a"].status_code == 202 else b
    job = wait_job(b if runner is a else a, accepted["job_id"])  # asked on the other replica
    assert job["state"] == "succeeded", job
    second = job["result"]["version"]
    assert store.versions() == sorted([first, second]) and store.current() == second

    # 3. unpinned replicas all end on it; the pinned one stays
    for r in (a, b):
        wait_serving(r, second)
    time.sleep(6)  # past the follow interval: c has had its chance to (wrongly) follow
    assert c.served()[1] == first

    # 4. the pinned replica's own rebuild: published for the others, not served by it
    own = c.post("/v1/admin/error-models/rebuild")
    assert own.status_code == 202, own.text
    job = wait_job(a, own.json()["job_id"])
    assert job["state"] == "succeeded" and job["result"]["served_here"] is False
    third = job["result"]["version"]
    for r in (a, b):
        wait_serving(r, third)
    assert c.served()[1] == first
    listed = [j["id"] for j in b.get("/v1/admin/jobs").json()["jobs"]]
    assert listed[:1] == [own.json()["job_id"]] and job_id in listed
