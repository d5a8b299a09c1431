"""/metrics counts WebSocket frames (by reply), idempotent replays and session-store
errors, through the real app on the tiny map (and a real Redis for the store errors)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from app.config import Settings
from app.main import create_app


def _samples(client: TestClient, name: str) -> dict[str, float]:
    out = {}
    for line in client.get("/metrics").text.splitlines():
        if line.startswith(name + "{") or line.startswith(name + " "):
            key, value = line.rsplit(" ", 1)
            out[key[len(name) :]] = float(value)
    return out


def test_websocket_frames_are_counted_by_reply(sim_tiny_map: Path) -> None:
    image = next(sim_tiny_map.glob("traversals/q_night/images/*")).read_bytes()
    with TestClient(create_app(Settings(map_dir=sim_tiny_map))) as c:
        sid = c.post("/v1/sessions", json={"vehicle_id": "v"}).json()["id"]
        with c.websocket_connect(f"/v1/sessions/{sid}/stream") as ws:
            for head in ({"timestamp": 1.0, "idempotency_key": "a"}, {"timestamp": 1.0, "idempotency_key": "a"},
                         {"timestamp": "x"}):  # fmt: skip
                ws.send_text(json.dumps(head))
                ws.send_bytes(image)
                ws.receive_json()
        frames = _samples(c, "credloc_ws_frames_total")
        assert frames == {'{reply="posterior"}': 2.0, '{reply="error"}': 1.0}
        assert _samples(c, "credloc_idempotent_replays_total") == {"": 1.0}


@pytest.mark.redis
def test_session_store_errors_are_counted(sim_tiny_map: Path, tmp_path: Path) -> None:
    from tests.conftest import RedisServer

    if not shutil.which("redis-server"):
        pytest.skip("redis-server not installed (CI installs it)")
    server = RedisServer(tmp_path)
    server.start()
    try:
        with TestClient(create_app(Settings(map_dir=sim_tiny_map, session_store=server.url))) as c:
            sid = c.post("/v1/sessions", json={"vehicle_id": "v"}).json()["id"]
            server.stop()
            assert c.get(f"/v1/sessions/{sid}").status_code == 503
            assert c.post("/v1/sessions", json={"vehicle_id": "w"}).status_code == 503
            assert c.get("/readyz").status_code == 503
            errors = _samples(c, "credloc_session_store_errors_total")
            # the scrape's own session count failed too: a probe, like the readiness ping
            assert errors == {'{outcome="not_applied"}': 2.0, '{outcome="probe"}': 2.0}
    finally:
        server.stop()
