"""Admin API: auth, background rebuild with a real child process, versions, hot swap."""

from __future__ import annotations

import shutil
import time
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from app.config import Settings
from app.main import create_app
from app.storage.model_versions import ErrorModelStore

TOKEN = "s3cret-admin-token"
AUTH = {"Authorization": f"Bearer {TOKEN}"}


@pytest.fixture(scope="module")
def map_copy(gardens_point_map: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("admin") / "map"
    shutil.copytree(gardens_point_map, out)
    return out


@pytest.fixture(scope="module")
def client(map_copy: Path):
    with TestClient(create_app(Settings(map_dir=map_copy, admin_token=TOKEN))) as c:
        yield c


@pytest.mark.parametrize(
    "headers, status",
    [({}, 401), ({"Authorization": "Basic abc"}, 401), ({"Authorization": "Bearer wrong"}, 403)],
    ids=["none", "not-bearer", "wrong-token"],
)
@pytest.mark.parametrize(
    "method, path",
    [
        ("post", "/v1/admin/error-models/rebuild"),
        ("get", "/v1/admin/error-models"),
        ("get", "/v1/admin/jobs/x"),
    ],
    ids=["rebuild", "versions", "job"],
)
def test_auth(client: TestClient, method: str, path: str, headers: dict, status: int) -> None:
    r = getattr(client, method)(path, headers=headers)
    assert r.status_code == status
    assert r.json()["error"]["code"] == ("unauthorized" if status == 401 else "forbidden")


def test_admin_disabled_without_a_token(gardens_point_map: Path) -> None:
    with TestClient(create_app(Settings(map_dir=gardens_point_map))) as c:
        r = c.get("/v1/admin/error-models", headers=AUTH)
        assert r.status_code == 403 and "CREDLOC_ADMIN_TOKEN" in r.json()["error"]["message"]


def test_unknown_job_and_version(client: TestClient) -> None:
    assert client.get("/v1/admin/jobs/nope", headers=AUTH).status_code == 404
    assert client.get("/v1/admin/error-models/v0/reliability.png", headers=AUTH).status_code == 404


@pytest.mark.slow
def test_rebuild_refused_while_another_replica_holds_the_lock(
    client: TestClient, map_copy: Path
) -> None:
    from app.storage.model_versions import ErrorModelStore

    store = ErrorModelStore(map_copy / "error_models")
    with store.writer_lock():  # what a rebuild child of another replica holds
        r = client.post("/v1/admin/error-models/rebuild", headers=AUTH)
    assert r.status_code == 409 and r.json()["error"]["code"] == "rebuild_in_progress"
    assert "replica" in r.json()["error"]["message"]
    assert not store.is_locked()


def test_rebuild_swaps_models_while_serving(client: TestClient, map_copy: Path) -> None:
    before = client.get("/v1/admin/error-models", headers=AUTH).json()
    old = before["served"]
    assert old == before["current"]
    r = client.post("/v1/admin/error-models/rebuild", headers=AUTH)
    assert r.status_code == 202, r.text
    job_id = r.json()["job_id"]
    busy = client.post("/v1/admin/error-models/rebuild", headers=AUTH)
    assert busy.status_code == 409 and busy.json()["error"]["code"] == "rebuild_in_progress"
    img = (map_copy / "traversals" / "day_right" / "images" / "Image030.jpg").read_bytes()
    served_during = client.post("/v1/localize", files={"image": ("q.jpg", img, "image/jpeg")})
    assert served_during.status_code == 200 and served_during.json()["error_model_version"] == old
    job = _wait(client, job_id)
    assert job["state"] == "succeeded", job
    assert job["result"]["served_here"] is True
    after = client.get("/v1/admin/error-models", headers=AUTH).json()
    new = after["current"]
    assert new != old and after["served"] == new
    assert [v["version"] for v in after["versions"]][:2] == [new, old]
    listed = after["versions"][0]
    assert listed["calibration"]["per_traversal"]["day_left"]["gaussian"]["ece"] >= 0
    # a warning for exactly the folds and levels whose coverage left its band
    judged = {(w["traversal"], w["model"], w["level"]) for w in listed["calibration"]["warnings"]}
    bands = {0.68: (0.58, 0.78), 0.95: (0.90, 0.99)}
    expected = {
        (t, kind, level)
        for t, fold in listed["calibration"]["per_traversal"].items()
        for kind in ("gaussian", "gmm")
        for level, (lo, hi) in bands.items()
        if kind in fold and not lo <= fold[kind]["coverage"][str(level)] <= hi
    }
    assert judged == expected
    png = client.get(listed["reliability_diagram"], headers=AUTH)
    assert png.status_code == 200 and png.content[:4] == b"\x89PNG"
    r = client.post("/v1/localize", files={"image": ("q.jpg", img, "image/jpeg")})
    assert r.json()["error_model_version"] == new


@pytest.mark.slow
def test_a_pinned_replica_keeps_its_version_after_a_rebuild(map_copy: Path) -> None:
    # runs after the swap test: map_copy holds two versions, CURRENT is the newer
    store = ErrorModelStore(map_copy / "error_models")
    new, old = store.current(), [v for v in store.versions() if v != store.current()][0]
    settings = Settings(map_dir=map_copy, admin_token=TOKEN, error_model_version=old)
    with TestClient(create_app(settings)) as pinned:
        runtime = pinned.app.state.runtime
        assert runtime.adopt_rebuild(new) is False
        assert pinned.get("/readyz").json()["error_models"] == old
    with TestClient(create_app(Settings(map_dir=map_copy, admin_token=TOKEN))) as free:
        runtime = free.app.state.runtime
        assert runtime.adopt_rebuild(new) is True and runtime.models.version == new


@pytest.mark.slow
def test_killed_rebuild_leaves_the_old_version(client: TestClient, map_copy: Path) -> None:
    store = ErrorModelStore(map_copy / "error_models")
    current = store.current()
    job_id = client.post("/v1/admin/error-models/rebuild", headers=AUTH).json()["job_id"]
    manager = client.app.state.jobs
    deadline = time.monotonic() + 60
    while manager.local(job_id).pid is None and time.monotonic() < deadline:
        time.sleep(0.05)
    manager.kill(job_id)
    job = _wait(client, job_id)
    assert job["state"] == "failed" and "the served version is unchanged" in job["error"]
    assert store.current() == current
    assert client.get("/readyz").json()["error_models"] == current


def _wait(client: TestClient, job_id: str, timeout: float = 600) -> dict:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        job = client.get(f"/v1/admin/jobs/{job_id}", headers=AUTH).json()
        if job["state"] in ("succeeded", "failed"):
            return job
        time.sleep(0.5)
    raise TimeoutError(f"job {job_id} still running")
