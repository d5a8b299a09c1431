"""Exactly-once session updates over HTTP and WebSocket (Idempotency-Key) and the
session history, through the real app; two app instances on one real Redis."""

from __future__ import annotations

import json
import threading
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from app.config import SessionSettings, Settings
from app.main import create_app
from tests.faults import RedisCutter, at_once


def _fix(t: float, x: float) -> dict:
    return {"timestamp": t, "position": {"x": x, "y": 0.0},
            "covariance": [[1.0, 0.0], [0.0, 1.0]], "heading": 0.0}  # fmt: skip


def _images(map_dir: Path, n: int) -> list[bytes]:
    return [p.read_bytes() for p in sorted(map_dir.glob("traversals/q_night/images/*"))[:n]]


def _metric(client: TestClient, name: str) -> float:
    """The sum of a metric's samples (every label set)."""
    lines = client.get("/metrics").text.splitlines()
    return sum(float(ln.rsplit(" ", 1)[1]) for ln in lines if ln.split("{")[0].split()[0] == name)


@pytest.fixture
def client(sim_tiny_map: Path):
    settings = Settings(map_dir=sim_tiny_map, sessions=SessionSettings(history_length=4))
    with TestClient(create_app(settings)) as c:
        yield c


def _session(c: TestClient) -> str:
    return c.post("/v1/sessions", json={"vehicle_id": "car-1"}).json()["id"]


def test_a_resent_fix_returns_the_first_answer_and_changes_nothing(client: TestClient) -> None:
    sid = _session(client)
    first = client.post(f"/v1/sessions/{sid}/fixes", json=_fix(0.0, 0.0),
                        headers={"Idempotency-Key": "fix-0"})  # fmt: skip
    again = client.post(f"/v1/sessions/{sid}/fixes", json=_fix(0.0, 0.0),
                        headers={"Idempotency-Key": "fix-0"})  # fmt: skip
    assert first.status_code == again.status_code == 200, again.text
    assert again.json() == first.json() and first.json()["revision"] == 1
    assert again.headers["Idempotent-Replayed"] == "true"
    assert "Idempotent-Replayed" not in first.headers
    assert client.get(f"/v1/sessions/{sid}").json()["revision"] == 1
    # the same fix without a key is a new update (the behaviour before keys)
    assert client.post(f"/v1/sessions/{sid}/fixes", json=_fix(0.0, 0.0)).json()["revision"] == 2
    assert _metric(client, "credloc_idempotent_replays_total") == 1.0


def test_the_same_key_with_another_body_is_422(client: TestClient) -> None:
    sid = _session(client)
    h = {"Idempotency-Key": "k"}
    assert client.post(f"/v1/sessions/{sid}/fixes", json=_fix(0.0, 0.0), headers=h).is_success
    r = client.post(f"/v1/sessions/{sid}/fixes", json=_fix(0.0, 1.0), headers=h)
    assert r.status_code == 422 and r.json()["error"]["code"] == "idempotency_key_reused"
    assert r.json()["error"]["detail"] == {"idempotency_key": "k", "revision": 1}
    assert client.get(f"/v1/sessions/{sid}").json()["revision"] == 1


@pytest.mark.parametrize(
    "key", ["", "has space", "x" * 256, "ünï"], ids=["empty", "space", "long", "non-ascii"]
)
def test_a_malformed_key_is_422(client: TestClient, key: str) -> None:
    sid = _session(client)
    r = client.post(f"/v1/sessions/{sid}/fixes", json=_fix(0.0, 0.0),
                    headers={"Idempotency-Key": key.encode()})  # fmt: skip
    assert r.status_code == 422 and r.json()["error"]["code"] == "invalid_parameters"
    assert client.get(f"/v1/sessions/{sid}").json()["revision"] == 0


def test_a_frame_resent_over_http_or_the_stream_is_applied_once(
    client: TestClient, sim_tiny_map: Path
) -> None:
    """A frame is one update whether it comes by /frames or the WebSocket: re-sent by
    either, with its key, it is answered from the store without localizing again."""
    sid = _session(client)
    img = _images(sim_tiny_map, 1)[0]
    form = {"timestamp": "1.0", "speed": "2.0"}
    files = {"image": ("f.jpg", img, "image/jpeg")}
    h = {"Idempotency-Key": "frame-1"}
    first = client.post(f"/v1/sessions/{sid}/frames", data=form, files=files, headers=h)
    assert first.status_code == 200, first.text
    again = client.post(f"/v1/sessions/{sid}/frames", data=form, files=files, headers=h)
    assert again.json() == first.json() and again.headers["Idempotent-Replayed"] == "true"
    with client.websocket_connect(f"/v1/sessions/{sid}/stream") as ws:
        head = {"timestamp": 1.0, "odometry": {"speed": 2.0}, "idempotency_key": "frame-1"}
        ws.send_text(json.dumps(head))
        ws.send_bytes(img)
        replay = ws.receive_json()
        ws.send_text(json.dumps({**head, "timestamp": 1.5}))  # same key, another frame
        ws.send_bytes(img)
        reused = ws.receive_json()
        ws.send_text(json.dumps({**head, "idempotency_key": "bad key"}))
        ws.send_bytes(img)
        bad = ws.receive_json()
    assert replay["type"] == "posterior" and replay["replayed"] is True
    assert replay["revision"] == first.json()["revision"] == 1
    assert replay["posterior"] == first.json()["posterior"]
    assert reused["type"] == "error" and reused["error"]["code"] == "idempotency_key_reused"
    assert bad["error"]["code"] == "invalid_frame" and "idempotency_key" in bad["error"]["message"]
    assert client.get(f"/v1/sessions/{sid}").json()["n_frames"] == 1
    # a replay is not a localization: only the first frame is counted
    assert _metric(client, "credloc_localizations_total") == 1.0
    assert _metric(client, "credloc_idempotent_replays_total") == 2.0


def test_history_lists_each_update_capped_by_the_setting(client: TestClient) -> None:
    sid = _session(client)
    posted = []
    for k in range(6):
        h = {"Idempotency-Key": f"k{k}"} if k % 2 else {}
        r = client.post(f"/v1/sessions/{sid}/fixes", json=_fix(0.5 * k, 2.0 * k), headers=h)
        posted.append(r.json())
    h = client.get(f"/v1/sessions/{sid}/history")
    assert h.status_code == 200, h.text
    body = h.json()
    assert (body["session_id"], body["revision"], body["capacity"]) == (sid, 6, 4)
    entries = body["entries"]
    assert [e["revision"] for e in entries] == [3, 4, 5, 6]  # the last 4 (history_length)
    assert [e["idempotency_key"] for e in entries] == [None, "k3", None, "k5"]
    for e, reply in zip(entries, posted[2:], strict=True):
        assert e["kind"] == "fix" and e["timestamp"] == reply["timestamp"]
        assert e["fix_position"] == reply["fix"]["position"]
        assert e["posterior"]["mean"] == reply["posterior"]["mean"]
        assert e["posterior"]["covariance"] == reply["posterior"]["covariance"]
        assert e["nis"] == reply["update"]["nis"] and e["accepted"] is True
        assert e["status"] == ("fused" if reply["update"]["passed"] else "fused_failing_gate")
    paged = client.get(f"/v1/sessions/{sid}/history", params={"after_revision": 3, "limit": 2})
    assert [e["revision"] for e in paged.json()["entries"]] == [4, 5] and paged.json()["more"]
    assert client.get("/v1/sessions/nope/history").status_code == 404
    bad = client.get(f"/v1/sessions/{sid}/history", params={"after_revision": -1})
    assert bad.status_code == 422


# -- two app instances on one Redis -----------------------------------------------------


@pytest.fixture
def replicas(sim_tiny_map: Path, redis_server):
    """Replica A reaches Redis through a proxy that can cut its connection; B directly."""
    cutter = RedisCutter(redis_server.port)
    a = TestClient(create_app(Settings(map_dir=sim_tiny_map, session_store=cutter.url)))
    b = TestClient(create_app(Settings(map_dir=sim_tiny_map, session_store=redis_server.url)))
    with a, b:
        yield a, b, cutter
    cutter.close()


@pytest.mark.redis
def test_one_key_sent_to_both_replicas_at_once_applies_once(replicas) -> None:
    a, b, _ = replicas
    sid = _session(a)
    for k in range(5):

        def send(j: int, k: int = k) -> tuple[int, int]:
            r = (a, b)[j % 2].post(f"/v1/sessions/{sid}/fixes", json=_fix(0.5 * k, 2.0 * k),
                                   headers={"Idempotency-Key": f"fix-{k}"})  # fmt: skip
            return r.status_code, r.json()["revision"]

        assert at_once(6, send) == [(200, k + 1)] * 6
    history = b.get(f"/v1/sessions/{sid}/history").json()["entries"]
    assert [e["idempotency_key"] for e in history] == [f"fix-{k}" for k in range(5)]
    assert a.get(f"/v1/sessions/{sid}").json()["revision"] == 5


@pytest.mark.redis
def test_a_resend_after_a_cut_connection_applies_once(replicas) -> None:
    """Replica A's connection to Redis is cut after its commit ran and Redis stays
    unreachable from A: A answers 503 outcome unknown. The client re-sends to B with
    the same key: the first commit's answer, nothing applied twice."""
    a, b, cutter = replicas
    sid = _session(b)
    assert b.post(f"/v1/sessions/{sid}/fixes", json=_fix(0.0, 0.0)).status_code == 200
    assert a.get(f"/v1/sessions/{sid}").status_code == 200  # A holds a pooled connection
    cutter.cut_after_exec()
    cutter.refuse(1.0)
    h = {"Idempotency-Key": "after-cut"}
    lost = a.post(f"/v1/sessions/{sid}/fixes", json=_fix(0.5, 1.0), headers=h)
    assert lost.status_code == 503, lost.text
    assert lost.json()["error"]["detail"]["outcome"] == "unknown"
    again = b.post(f"/v1/sessions/{sid}/fixes", json=_fix(0.5, 1.0), headers=h)
    assert again.status_code == 200 and again.headers["Idempotent-Replayed"] == "true"
    assert again.json()["revision"] == lost.json()["error"]["detail"]["revision_if_applied"] == 2
    history = b.get(f"/v1/sessions/{sid}/history").json()["entries"]
    assert [(e["revision"], e["idempotency_key"]) for e in history] == [(1, None), (2, "after-cut")]


@pytest.mark.redis
def test_a_frame_resent_while_it_is_localizing_is_409_in_progress_not_localized_twice(
    sim_tiny_map: Path, redis_server, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Replica A is localizing a keyed frame (held at the start of its real localization)
    when the client re-sends it to replica B: B answers 409 idempotency_key_in_progress
    with Retry-After and a JSON error body, and does not localize it. The same key with
    another body is 422; over the WebSocket the re-send is an error message with that
    code. Once A has answered, the re-send to B is A's answer replayed."""
    apps = [create_app(Settings(map_dir=sim_tiny_map, session_store=redis_server.url))
            for _ in range(2)]  # fmt: skip
    with TestClient(apps[0]) as a, TestClient(apps[1]) as b:
        sid = _session(a)
        img = _images(sim_tiny_map, 1)[0]
        h = {"Idempotency-Key": "slow-frame"}

        def post(c: TestClient, t: str = "1.0"):  # type: ignore[no-untyped-def]
            return c.post(f"/v1/sessions/{sid}/frames", data={"timestamp": t}, headers=h,
                          files={"image": ("f.jpg", img, "image/jpeg")})  # fmt: skip

        service = apps[0].state.runtime.locate
        started, go = threading.Event(), threading.Event()

        def held(*args, **kwargs):  # type: ignore[no-untyped-def]
            started.set()
            assert go.wait(120)
            return type(service).locate(service, *args, **kwargs)

        monkeypatch.setattr(service, "locate", held)
        first: dict = {}
        worker = threading.Thread(target=lambda: first.update(r=post(a)))
        worker.start()
        try:
            assert started.wait(120)
            busy = post(b)
            other = post(b, "2.0")
            with b.websocket_connect(f"/v1/sessions/{sid}/stream") as ws:
                ws.send_text(json.dumps({"timestamp": 1.0, "idempotency_key": "slow-frame"}))
                ws.send_bytes(img)
                streamed = ws.receive_json()
        finally:
            go.set()
            worker.join(300)
        assert busy.status_code == 409, busy.text
        assert busy.headers["Retry-After"] == "1"
        assert busy.headers["content-type"] == "application/json"
        err = busy.json()["error"]
        assert err["code"] == "idempotency_key_in_progress"
        assert err["detail"]["idempotency_key"] == "slow-frame"
        assert 0 < err["detail"]["lease_remaining_s"] <= 10
        assert (
            other.status_code == 422 and other.json()["error"]["code"] == "idempotency_key_reused"
        )
        assert streamed["type"] == "error"  # the same answer over the WebSocket
        assert streamed["error"]["code"] == "idempotency_key_in_progress"
        assert first["r"].status_code == 200, first["r"].text
        again = post(b)
        assert again.status_code == 200 and again.headers["Idempotent-Replayed"] == "true"
        assert again.json() == first["r"].json()
        assert b.get(f"/v1/sessions/{sid}").json()["n_frames"] == 1
        assert _metric(a, "credloc_localizations_total") == 1.0
        assert _metric(b, "credloc_localizations_total") == 0.0  # B never localized it
