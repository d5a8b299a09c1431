"""A session's live feed as server-sent events, through real uvicorns: history first,
then each committed update, across two replicas sharing a real Redis (pub/sub), and a
reconnect with Last-Event-ID that misses nothing."""

from __future__ import annotations

import json
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from tests.api.console.conftest import TOKEN, Server

AUTH = {"Authorization": f"Bearer {TOKEN}"}


def fix(t: float, x: float) -> dict[str, Any]:
    return {"timestamp": t, "position": {"x": x, "y": 0.5 * x}, "covariance": [[1.0, 0.0], [0.0, 1.0]],
            "heading": 0.4}  # fmt: skip


class Reader(threading.Thread):
    """Reads ``n`` update events from a stream in the background."""

    def __init__(self, url: str, n: int, headers: dict[str, str] | None = None) -> None:
        super().__init__(daemon=True)
        self.url, self.n, self.headers = url, n, headers or {}
        self.events: list[tuple[int, dict[str, Any]]] = []
        self.ready = threading.Event()

    def run(self) -> None:
        with httpx.stream("GET", self.url, headers=self.headers, timeout=60) as r:
            assert r.status_code == 200 and r.headers["content-type"].startswith(
                "text/event-stream"
            )
            self.ready.set()
            event, eid = None, None
            for line in r.iter_lines():
                if line.startswith("event: "):
                    event = line[7:]
                elif line.startswith("id: "):
                    eid = int(line[4:])
                elif line.startswith("data: ") and event == "update":
                    self.events.append((eid, json.loads(line[6:])))
                    if len(self.events) >= self.n:
                        return


@pytest.fixture(scope="module")
def replicas(console_map: Path, redis_server: Any) -> Iterator[tuple[Server, Server]]:
    env = {"CREDLOC_SESSION_STORE": redis_server.url}
    a, b = Server(console_map, env), Server(console_map, env)
    yield a, b
    a.stop()
    b.stop()


@pytest.mark.redis
def test_updates_committed_on_one_replica_stream_from_the_other(
    replicas: tuple[Server, Server],
) -> None:
    a, b = replicas
    sid = httpx.post(f"{a.base}/v1/sessions", json={"vehicle_id": "feed", "filter": "spf"}).json()[
        "id"
    ]
    for i in range(3):  # before the stream opens: it starts with the history
        assert (
            httpx.post(
                f"{a.base}/v1/sessions/{sid}/fixes", json=fix(float(i), float(i))
            ).status_code
            == 200
        )
    reader = Reader(f"{b.base}/v1/sessions/{sid}/events", n=8)
    reader.start()
    assert reader.ready.wait(30)
    for i in range(3, 8):  # live, committed on A, streamed by B through Redis
        assert (
            httpx.post(
                f"{a.base}/v1/sessions/{sid}/fixes", json=fix(float(i), float(i))
            ).status_code
            == 200
        )
    reader.join(60)
    history = httpx.get(f"{a.base}/v1/sessions/{sid}/history").json()["entries"]
    gate = reader.events[-1][1]["chi2_threshold"]  # live: the filter's own threshold
    assert gate is not None and gate > 0
    expected = [{**h, "session_id": sid, "chi2_threshold": None if h["nis"] is None else gate}
                for h in history]  # fmt: skip
    assert [e for _, e in reader.events] == expected
    assert [eid for eid, _ in reader.events] == list(range(1, 9))
    # a reconnect after revision 5 (EventSource's Last-Event-ID) gets 6.. and nothing twice
    again = Reader(f"{a.base}/v1/sessions/{sid}/events", n=3, headers={"Last-Event-ID": "5"})
    again.start()
    again.join(30)
    assert [eid for eid, _ in again.events] == [6, 7, 8]
    listed = httpx.get(f"{b.base}/v1/sessions", headers=AUTH).json()["sessions"]
    assert sid in {s["id"] for s in listed}
    assert httpx.get(f"{b.base}/v1/sessions").status_code == 401
    assert httpx.get(f"{b.base}/v1/sessions/nope/events").status_code == 404
