"""WebSocket frame stream and Redis-backed sessions across app instances."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import httpx
import pytest
from fastapi.testclient import TestClient

from app.config import SessionSettings, Settings
from app.main import create_app
from tests.loopback import free_port, wait_for_port


def _frames(map_dir: Path, traversal: str, n: int) -> list[tuple[float, bytes]]:
    from app.storage.bundle import open_bundle

    b = open_bundle(map_dir)
    t = b.table(traversal)
    return [(float(t.timestamp[i]), b.image_path(traversal, i).read_bytes()) for i in range(n)]


def test_stream_answers_every_frame_in_order(gardens_point_map: Path) -> None:
    frames = _frames(gardens_point_map, "night_right", 12)
    with TestClient(create_app(Settings(map_dir=gardens_point_map))) as c:
        sid = c.post(
            "/v1/sessions",
            json={"vehicle_id": "walker", "filter": "gsf", "options": {"preset": "pedestrian"}},
        ).json()["id"]
        with c.websocket_connect(f"/v1/sessions/{sid}/stream") as ws:
            replies = []
            for k, (t, img) in enumerate(frames):
                ws.send_text(json.dumps({"timestamp": t}))
                ws.send_bytes(img)
                if k >= 3:  # keep at most 4 frames in flight, well inside the queue
                    replies.append(ws.receive_json())
            replies += [ws.receive_json() for _ in range(len(frames) - len(replies))]
        assert [r["type"] for r in replies] == ["posterior"] * len(frames)
        assert [r["seq"] for r in replies] == list(range(1, len(frames) + 1))
        assert [r["revision"] for r in replies] == list(range(1, len(frames) + 1))
        assert all(
            r["timestamp"] == pytest.approx(t) for r, (t, _) in zip(replies, frames, strict=True)
        )
        assert c.get(f"/v1/sessions/{sid}").json()["n_frames"] == len(frames)
        # streamed frames count in the localisation metrics like any other image
        counted = sum(
            float(line.rsplit(" ", 1)[1])
            for line in c.get("/metrics").text.splitlines()
            if line.startswith("credloc_localizations_total{")
        )
        assert counted == len(frames)


def test_stream_reports_bad_frames_and_overflow(gardens_point_map: Path) -> None:
    frames = _frames(gardens_point_map, "day_left", 6)
    settings = Settings(map_dir=gardens_point_map, sessions=SessionSettings(ws_queue=1))
    with TestClient(create_app(settings)) as c:
        sid = c.post("/v1/sessions", json={"vehicle_id": "v"}).json()["id"]
        with c.websocket_connect(f"/v1/sessions/{sid}/stream") as ws:
            ws.send_text("not json")
            assert ws.receive_json()["error"]["code"] == "invalid_frame"
            ws.send_text(json.dumps({"timestamp": 5.0}))
            ws.send_bytes(b"garbage")
            assert ws.receive_json()["error"]["code"] == "image_decode_error"
            ws.send_text(json.dumps({"timestamp": 1.0}))  # older than nothing yet: fine
            ws.send_bytes(frames[0][1])
            assert ws.receive_json()["type"] == "posterior"
            ws.send_text(json.dumps({"timestamp": 0.5}))  # older than the last frame
            ws.send_bytes(frames[1][1])
            assert ws.receive_json()["error"]["code"] == "session_conflict"
            # a burst beyond the queue: every frame is answered, some with "overflow"
            for k in range(5):
                ws.send_text(json.dumps({"timestamp": 10.0 + k}))
                ws.send_bytes(frames[k][1])
            kinds = [ws.receive_json()["type"] for _ in range(5)]
        assert "overflow" in kinds and "posterior" in kinds and len(kinds) == 5


def test_stream_answers_every_malformed_frame_once_and_in_order(gardens_point_map: Path) -> None:
    frames = _frames(gardens_point_map, "day_left", 2)
    with TestClient(create_app(Settings(map_dir=gardens_point_map))) as c:
        sid = c.post("/v1/sessions", json={"vehicle_id": "v"}).json()["id"]
        with c.websocket_connect(f"/v1/sessions/{sid}/stream") as ws:
            ws.send_text(json.dumps({"timestamp": 1.0}))
            ws.send_bytes(frames[0][1])  # seq 1: a good frame, still being processed
            ws.send_text("{bad")  # seq 2: bad header; its image is skipped
            ws.send_bytes(frames[1][1])
            ws.send_text(json.dumps({"timestamp": 2.0}))  # seq 3: header, no image
            ws.send_text(json.dumps({"timestamp": 3.0}))  # seq 4
            ws.send_bytes(frames[1][1])
            ws.send_bytes(frames[1][1])  # seq 5: image without a header
            replies = [ws.receive_json() for _ in range(5)]
        assert [r["seq"] for r in replies] == [1, 2, 3, 4, 5]
        assert [r["type"] for r in replies] == ["posterior", "error", "error", "posterior", "error"]
        assert "image" in replies[2]["error"]["message"]
        assert "header" in replies[4]["error"]["message"]


def test_a_header_of_the_wrong_shape_is_answered_and_the_stream_goes_on(
    gardens_point_map: Path,
) -> None:
    """A null/list timestamp or a non-object odometry used to raise TypeError in the
    receive loop and drop the connection; absurd values were fused into the session."""
    import numpy as np

    from tests.helpers import encode

    frames = _frames(gardens_point_map, "day_left", 1)
    with TestClient(create_app(Settings(map_dir=gardens_point_map))) as c:
        sid = c.post("/v1/sessions", json={"vehicle_id": "v"}).json()["id"]
        bad = [
            ({"timestamp": None}, "timestamp"),
            ({"timestamp": [1.0]}, "timestamp"),
            ({"timestamp": 1.0, "odometry": 5}, "odometry"),
            ({"timestamp": 1.0, "odometry": {"speed": 1e308}}, "odometry.speed"),
            ({"timestamp": 1e308}, "timestamp"),
        ]
        with c.websocket_connect(f"/v1/sessions/{sid}/stream") as ws:
            for head, where in bad:
                ws.send_text(json.dumps(head))
                ws.send_bytes(frames[0][1])
                reply = ws.receive_json()
                assert reply["type"] == "error", reply
                assert reply["error"]["code"] == "invalid_frame"
                assert where in reply["error"]["message"]
            ws.send_text(json.dumps({"timestamp": 1.0}))
            ws.send_bytes(encode(np.zeros((1, 1), np.uint8)))  # was invalid_frame + numpy text
            assert ws.receive_json()["error"]["code"] == "image_too_small"
            ws.send_text(json.dumps({"timestamp": 1.0}))
            ws.send_bytes(frames[0][1])
            last = ws.receive_json()
        assert last["type"] == "posterior" and last["seq"] == len(bad) + 2
        assert last["revision"] == 1  # nothing before it was written
        assert c.get(f"/v1/sessions/{sid}").json()["last_timestamp"] == 1.0


def test_stream_unknown_session(gardens_point_map: Path) -> None:
    with TestClient(create_app(Settings(map_dir=gardens_point_map))) as c:
        with c.websocket_connect("/v1/sessions/nope/stream") as ws:
            assert ws.receive_json()["error"]["code"] == "unknown_session"


def _serve(map_dir: Path, redis_url: str) -> tuple[subprocess.Popen, str]:
    port = free_port()
    env = dict(os.environ, CREDLOC_MAP_DIR=str(map_dir), CREDLOC_SESSION_STORE=redis_url)
    proc = subprocess.Popen([sys.executable, "-m", "app.cli", "serve", "--port", str(port)], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)  # fmt: skip
    wait_for_port(port, timeout=180, proc=proc)
    return proc, f"http://127.0.0.1:{port}"


@pytest.mark.redis
@pytest.mark.slow
def test_two_replicas_share_a_session_and_a_killed_one_loses_nothing(
    gardens_point_map: Path, redis_server
) -> None:
    a, url_a = _serve(gardens_point_map, redis_server.url)
    b, url_b = _serve(gardens_point_map, redis_server.url)
    try:
        sid = httpx.post(
            f"{url_a}/v1/sessions", json={"vehicle_id": "car", "filter": "spf"}
        ).json()["id"]
        fix = {"position": {"x": 0.0, "y": 0.0}, "covariance": [[1, 0], [0, 1]], "heading": 0.0}
        for k, url in enumerate([url_a, url_b, url_a, url_b]):
            r = httpx.post(
                f"{url}/v1/sessions/{sid}/fixes",
                json={**fix, "timestamp": float(k), "position": {"x": 2.0 * k, "y": 0}},
            )
            assert r.status_code == 200 and r.json()["revision"] == k + 1
        a.send_signal(signal.SIGKILL)  # replica A dies without a goodbye
        a.wait(10)
        got = httpx.get(f"{url_b}/v1/sessions/{sid}").json()
        assert got["n_frames"] == 4 and got["revision"] == 4
        a, url_a = _serve(gardens_point_map, redis_server.url)  # and comes back
        r = httpx.post(
            f"{url_a}/v1/sessions/{sid}/fixes",
            json={**fix, "timestamp": 4.0, "position": {"x": 8.0, "y": 0}},
        )
        assert r.status_code == 200 and r.json()["revision"] == 5
        stale = httpx.post(f"{url_b}/v1/sessions/{sid}/fixes", json={**fix, "timestamp": 3.5})
        assert stale.status_code == 409
    finally:
        for p in (a, b):
            p.terminate()
            p.wait(30)


def test_replay_a_simulated_query_traversal(sim_tiny_map: Path) -> None:
    """The simulator's held-out query traversal streamed frame by frame: one posterior each."""
    frames = _frames(sim_tiny_map, "q_night", 6)
    with TestClient(create_app(Settings(map_dir=sim_tiny_map))) as c:
        sid = c.post("/v1/sessions", json={"vehicle_id": "sim-car", "filter": "spf"}).json()["id"]
        with c.websocket_connect(f"/v1/sessions/{sid}/stream") as ws:
            replies = []
            for t, img in frames:
                ws.send_text(json.dumps({"timestamp": t, "odometry": {"speed": 10.0}}))
                ws.send_bytes(img)
                replies.append(ws.receive_json())
    assert [r["type"] for r in replies] == ["posterior"] * len(frames)
    assert [r["seq"] for r in replies] == list(range(1, len(frames) + 1))
    assert [r["timestamp"] for r in replies] == pytest.approx([t for t, _ in frames])
    assert all(r["fix"]["status"] in ("ok", "no_fix") for r in replies)


@pytest.mark.redis
def test_readyz_follows_the_session_store(gardens_point_map: Path, tmp_path: Path) -> None:
    # a replica whose Redis is gone must leave the load balancer, and come back with it
    from tests.conftest import RedisServer

    if not shutil.which("redis-server"):
        pytest.skip("redis-server not installed (CI installs it)")
    server = RedisServer(tmp_path)
    server.start()
    try:
        with TestClient(create_app(Settings(map_dir=gardens_point_map,
                                            session_store=server.url))) as c:  # fmt: skip
            ok = c.get("/readyz")
            assert ok.status_code == 200 and ok.json()["session_store"] == "ok"
            server.stop()
            down = c.get("/readyz")
            assert down.status_code == 503
            assert down.json()["session_store"] == "unavailable"
            assert down.json()["error_models"] is not None  # the map is still loaded
            server.start()
            assert c.get("/readyz").status_code == 200
    finally:
        server.stop()


@pytest.mark.redis
def test_a_dead_session_store_gives_json_503_and_the_session_resumes(
    sim_tiny_map: Path, tmp_path: Path
) -> None:
    """Redis killed under a live session: fixes, reads, creates and deletes were 500
    (redis.ConnectionError unhandled) and /metrics too. Now each is a JSON 503 that says
    nothing was changed; after Redis restarts on its data the session continues from
    its revision, the refused fix not applied."""
    from tests.conftest import RedisServer

    if not shutil.which("redis-server"):
        pytest.skip("redis-server not installed (CI installs it)")
    server = RedisServer(tmp_path, appendfsync="always")  # SIGKILL right after the writes
    server.start()
    fix = {"covariance": [[1, 0], [0, 1]], "heading": 0.0}
    try:
        settings = Settings(map_dir=sim_tiny_map, session_store=server.url)
        with TestClient(create_app(settings)) as c:
            sid = c.post("/v1/sessions", json={"vehicle_id": "car"}).json()["id"]
            for k in range(2):
                r = c.post(f"/v1/sessions/{sid}/fixes",
                           json={**fix, "timestamp": float(k), "position": {"x": 2.0 * k, "y": 0}})  # fmt: skip
                assert r.status_code == 200
            server.proc.kill()  # type: ignore[union-attr]
            server.proc.wait(10)  # type: ignore[union-attr]
            server.proc = None
            refused = [
                c.post(f"/v1/sessions/{sid}/fixes",
                       json={**fix, "timestamp": 2.0, "position": {"x": 4.0, "y": 0}}),
                c.get(f"/v1/sessions/{sid}"),
                c.post("/v1/sessions", json={"vehicle_id": "other"}),
                c.delete(f"/v1/sessions/{sid}"),
            ]  # fmt: skip
            for r in refused:
                assert r.status_code == 503, r.text
                assert r.json()["error"]["code"] == "session_store_unavailable"
                assert r.json()["error"]["detail"]["outcome"] == "not_applied"
            assert c.get("/readyz").json()["session_store"] == "unavailable"
            assert c.get("/metrics").status_code == 200  # scraping goes on without Redis
            server.start()  # same port and append-only file
            got = c.get(f"/v1/sessions/{sid}").json()
            assert (got["revision"], got["n_frames"], got["last_timestamp"]) == (2, 2, 1.0)
            r = c.post(f"/v1/sessions/{sid}/fixes",
                       json={**fix, "timestamp": 2.0, "position": {"x": 4.0, "y": 0}})  # fmt: skip
            assert r.status_code == 200 and r.json()["revision"] == 3
            assert c.get(f"/v1/sessions/{sid}").json()["n_frames"] == 3
    finally:
        server.stop()
