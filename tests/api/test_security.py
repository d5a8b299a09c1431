"""Security review, one test per finding: the admin token, names that become paths,
upload and WebSocket limits, per-client rate limits, CORS, and what error bodies say.
The app runs on the tiny simulated map."""

from __future__ import annotations

import asyncio
import json
import logging
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from app.api.ratelimit import Limit, RateLimiter, RateLimitMiddleware
from app.config import LimitSettings, RateLimitSettings, Settings
from app.main import create_app
from app.storage.bundle import open_bundle
from app.storage.model_versions import ErrorModelStore, ErrorModelStoreError
from app.storage.names import UnsafeName, checked_name

TOKEN = "s3cret-admin-token-4f0e"


def _app(map_dir: Path, **settings):
    return create_app(Settings(map_dir=map_dir, admin_token=TOKEN, **settings))


# -- the admin token --------------------------------------------------------------------


def test_the_admin_token_is_in_no_log_line_body_or_settings_dump(
    sim_tiny_map: Path, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.DEBUG)
    settings = Settings(map_dir=sim_tiny_map, admin_token=TOKEN)
    assert TOKEN not in repr(settings) and TOKEN not in settings.model_dump_json()
    with TestClient(create_app(settings)) as c:
        bodies = [
            c.get("/v1/admin/error-models", headers={"Authorization": f"Bearer {TOKEN}"}).text,
            c.get("/v1/admin/error-models", headers={"Authorization": f"Bearer {TOKEN}x"}).text,
            c.get("/v1/admin/jobs/nope", headers={"Authorization": f"Bearer {TOKEN}"}).text,
            c.get("/v1/admin/error-models", headers={"Authorization": TOKEN}).text,
        ]
    assert all(TOKEN not in b for b in bodies)
    assert TOKEN not in caplog.text


def test_the_token_comparison_takes_the_same_time_whatever_is_sent(
    sim_tiny_map: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """hmac.compare_digest is constant-time only between equal lengths: the token and
    what was sent are compared as SHA-256 digests, so a guess's length leaks nothing."""
    import app.api.auth as auth

    seen: list[tuple[int, int]] = []
    real = auth.hmac.compare_digest

    def recording(a: bytes, b: bytes) -> bool:
        seen.append((len(a), len(b)))
        return real(a, b)

    monkeypatch.setattr(auth.hmac, "compare_digest", recording)
    with TestClient(_app(sim_tiny_map)) as c:
        for guess in ("x", "y" * 500, TOKEN):
            c.get("/v1/admin/error-models", headers={"Authorization": f"Bearer {guess}"})
    assert seen == [(32, 32)] * 3


# -- names that become paths ------------------------------------------------------------


@pytest.mark.parametrize(
    "name",
    ["../CURRENT", "..", "a/b", ".staging-x", "/etc/passwd", "v1\\..\\x", "", "x" * 200],
    ids=["dotdot", "dotdot-only", "slash", "hidden", "absolute", "backslash", "empty", "long"],
)
def test_names_that_would_leave_their_directory_are_refused(name: str) -> None:
    with pytest.raises(UnsafeName):
        checked_name(name, "traversal")


def test_version_and_traversal_names_stay_inside_the_map(sim_tiny_map: Path) -> None:
    store = ErrorModelStore(sim_tiny_map / "error_models")
    with pytest.raises(ErrorModelStoreError, match="not a plain name"):
        store.path("../traversals")
    with pytest.raises(UnsafeName):
        open_bundle(sim_tiny_map).traversal_dir("../../etc")
    assert checked_name(store.versions()[0], "version") == store.versions()[0]


@pytest.mark.parametrize(
    "version",
    ["..%2F..%2Fmanifest.json", "%2E%2E", "..%5Cmanifest.json", ".staging-v1", "CURRENT"],
    ids=["encoded-slashes", "encoded-dots", "encoded-backslash", "staging", "marker"],
)
def test_the_diagram_route_serves_only_committed_versions(sim_tiny_map: Path, version: str) -> None:
    with TestClient(_app(sim_tiny_map)) as c:
        r = c.get(f"/v1/admin/error-models/{version}/reliability.png",
                  headers={"Authorization": f"Bearer {TOKEN}"})  # fmt: skip
    assert r.status_code == 404, r.text
    assert r.headers["content-type"].startswith("application/json")


def test_a_pinned_version_that_is_a_path_is_refused_at_start(sim_tiny_map: Path) -> None:
    with pytest.raises(Exception, match="not a plain name"):
        with TestClient(create_app(Settings(map_dir=sim_tiny_map, error_model_version="../x"))):
            pass


# -- WebSocket message limits -----------------------------------------------------------


def test_websocket_messages_over_the_limits_are_answered_and_skipped(sim_tiny_map: Path) -> None:
    limits = LimitSettings(max_upload_bytes=50_000, max_ws_text_bytes=1_000)
    with TestClient(_app(sim_tiny_map, limits=limits)) as c:
        sid = c.post("/v1/sessions", json={"vehicle_id": "v"}).json()["id"]
        with c.websocket_connect(f"/v1/sessions/{sid}/stream") as ws:
            ws.send_text(json.dumps({"timestamp": 1.0, "pad": "x" * 2_000}))
            ws.send_bytes(b"\xff" * 10)  # the image of the refused header: skipped
            big_header = ws.receive_json()
            ws.send_text(json.dumps({"timestamp": 2.0}))
            ws.send_bytes(b"\xff" * 60_000)
            big_image = ws.receive_json()
        assert big_header["error"]["code"] == "invalid_frame"
        assert "over 1000 bytes" in big_header["error"]["message"]
        assert big_image["error"]["code"] == "payload_too_large" and big_image["seq"] == 2
        assert c.get(f"/v1/sessions/{sid}").json()["revision"] == 0


# -- rate limits ------------------------------------------------------------------------


def _fix(t: float) -> dict:
    return {"timestamp": t, "position": {"x": t, "y": 0.0},
            "covariance": [[1.0, 0.0], [0.0, 1.0]], "heading": 0.0}  # fmt: skip


def test_a_client_over_its_rate_gets_429_with_retry_after(sim_tiny_map: Path) -> None:
    limit = RateLimitSettings(requests_per_s=0.001, burst=3)  # no refill during the test
    with TestClient(_app(sim_tiny_map, rate_limit=limit)) as c:
        sid = c.post("/v1/sessions", json={"vehicle_id": "v"}).json()["id"]
        answers = [c.post(f"/v1/sessions/{sid}/fixes", json=_fix(k)) for k in range(3)]
        assert [r.status_code for r in answers] == [200, 200, 429]
        refused = answers[-1]
        assert refused.json()["error"]["code"] == "rate_limited"
        assert (
            int(refused.headers["retry-after"])
            == refused.json()["error"]["detail"]["retry_after_s"]
            >= 1
        )
        assert c.get(f"/v1/sessions/{sid}/history").status_code == 429
        assert c.get(f"/v1/sessions/{sid}", headers={"X-API-Key": "car-2"}).status_code == 200
        assert all(c.get("/healthz").status_code == 200 for _ in range(5))  # probes: never
        assert c.get("/readyz").status_code == 200 and c.get("/metrics").status_code == 200
    unlimited = RateLimitSettings(requests_per_s=0)
    with TestClient(_app(sim_tiny_map, rate_limit=unlimited)) as c:
        assert all(c.get("/v1/map").status_code == 200 for _ in range(20))


def test_websocket_frames_spend_the_same_budget(sim_tiny_map: Path) -> None:
    limit = RateLimitSettings(requests_per_s=0.001, burst=3)
    images = sorted(sim_tiny_map.glob("traversals/q_night/images/*"))
    with TestClient(_app(sim_tiny_map, rate_limit=limit)) as c:
        sid = c.post("/v1/sessions", json={"vehicle_id": "v"}, headers={"X-API-Key": "ws"}).json()[
            "id"
        ]
        with c.websocket_connect(f"/v1/sessions/{sid}/stream", headers={"X-API-Key": "ws"}) as ws:
            replies = []
            for k in range(3):
                ws.send_text(json.dumps({"timestamp": float(k)}))
                ws.send_bytes(images[k].read_bytes())
                replies.append(ws.receive_json())
    # the create and the connection took 2 of the 3 tokens
    assert [r["type"] for r in replies] == ["posterior", "error", "error"]
    assert replies[1]["error"]["code"] == "rate_limited"
    assert replies[1]["error"]["detail"]["retry_after_s"] >= 1


def test_the_client_key_trusts_forwarded_for_only_from_trusted_proxies() -> None:
    limiter = RateLimiter(Limit(10, 10, trusted_proxies=("127.0.0.1", "10.0.0.0/8")))
    xff = [(b"x-forwarded-for", b"6.6.6.6, 203.0.113.7, 10.1.2.3")]
    # through two trusted proxies: the first untrusted hop from the right
    assert limiter.client_of("127.0.0.1", xff) == "ip:203.0.113.7"
    # an untrusted peer cannot choose its key by sending the header
    assert limiter.client_of("198.51.100.9", xff) == "ip:198.51.100.9"
    key = [(b"x-api-key", b"car-17"), *xff]
    assert limiter.client_of("198.51.100.9", key).startswith("key:")
    assert "car-17" not in limiter.client_of("198.51.100.9", key)  # hashed
    by_ip = RateLimiter(Limit(10, 10, key="ip"))
    assert by_ip.client_of("198.51.100.9", key) == "ip:198.51.100.9"


def test_the_bucket_refills_at_the_rate() -> None:
    now = [0.0]
    limiter = RateLimiter(Limit(per_s=2.0, burst=2), clock=lambda: now[0])
    assert [limiter.take("c") for _ in range(2)] == [0.0, 0.0]
    assert limiter.take("c") == pytest.approx(0.5)
    now[0] = 0.5
    assert limiter.take("c") == 0.0 and limiter.take("other") == 0.0


@pytest.mark.parametrize("per_s", [0.0, 50.0], ids=["limits-off", "limits-on"])
def test_the_lifespan_passes_through_the_rate_limiter(per_s: float) -> None:
    """A lifespan scope has no path: reading one broke every start-up (uvicorn then serves
    with the lifespan skipped, so /readyz stays 503 and no map is loaded)."""
    seen: list[str] = []

    async def app(scope: dict, receive: object, send: object) -> None:
        seen.append(scope["type"])

    middleware = RateLimitMiddleware(app, RateLimiter(Limit(per_s, 10)))  # type: ignore[arg-type]
    asyncio.run(middleware({"type": "lifespan", "state": {}}, None, None))  # type: ignore[arg-type]
    assert seen == ["lifespan"]


# -- CORS -------------------------------------------------------------------------------


def test_cors_is_off_unless_origins_are_set(sim_tiny_map: Path) -> None:
    pre = {"Origin": "https://evil.example", "Access-Control-Request-Method": "POST"}
    with TestClient(_app(sim_tiny_map)) as c:
        assert "access-control-allow-origin" not in c.options("/v1/sessions", headers=pre).headers
        assert "access-control-allow-origin" not in c.get("/v1/map", headers=pre).headers
    with TestClient(_app(sim_tiny_map, cors_origins=("https://console.example",))) as c:
        ok = c.options("/v1/sessions", headers={**pre, "Origin": "https://console.example"})
        assert ok.headers["access-control-allow-origin"] == "https://console.example"
        assert "access-control-allow-origin" not in c.get("/v1/map", headers=pre).headers


# -- error bodies -----------------------------------------------------------------------


def test_error_bodies_name_no_server_path_and_hold_no_traceback(
    sim_tiny_map: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """An internal error whose message quotes a map path (a broken index file, a bundle
    problem) is logged; the client gets a code and a message without the path."""
    from app.storage.bundle import BundleError

    app = _app(sim_tiny_map)
    with TestClient(app, raise_server_exceptions=False) as c:
        locate = app.state.runtime.locate
        image = next(sim_tiny_map.glob("traversals/q_night/images/*")).read_bytes()
        files = {"image": ("q.jpg", image, "image/jpeg")}
        bodies = []
        for exc in (ValueError(f"{sim_tiny_map}/index.faiss: not a readable FAISS index"),
                    BundleError(f"{sim_tiny_map.resolve()}/manifest.json: unreadable")):  # fmt: skip

            def broken(*args, exc=exc):
                raise exc

            monkeypatch.setattr(locate, "locate", broken)
            bodies.append(c.post("/v1/localize", files=files))
            sid = c.post("/v1/sessions", json={"vehicle_id": "v"}).json()["id"]
            with c.websocket_connect(f"/v1/sessions/{sid}/stream") as ws:
                ws.send_text(json.dumps({"timestamp": 1.0}))
                ws.send_bytes(image)
                bodies.append(ws.receive_json())
    texts = [b.text if hasattr(b, "text") else json.dumps(b) for b in bodies]
    assert [b.status_code for b in bodies[::2]] == [500, 503]
    for text in texts:
        assert str(sim_tiny_map) not in text and str(sim_tiny_map.resolve()) not in text
        assert "Traceback" not in text and "index.faiss" not in text


def test_a_message_that_quotes_the_map_directory_is_redacted() -> None:
    from app.api.errors import error_body, redact_paths_under

    root = Path("/srv/maps/city-7")
    redact_paths_under(root, "<map>")
    body = error_body("x", f"{root}/traversals/a/images.csv: bad", {"file": f"{root}/a"})
    assert body["error"]["message"] == "<map>/traversals/a/images.csv: bad"
    assert body["error"]["detail"] == {"file": "<map>/a"}
