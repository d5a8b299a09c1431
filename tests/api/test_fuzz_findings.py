"""Regression tests for what schema fuzzing (``test_schema_fuzz.py``) found, each with
the request it sent. The app runs on the tiny simulated map."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from app.api.routes.session_events import sse
from app.config import Settings
from app.main import create_app
from tests.api.console.schema_paths import validator


@pytest.fixture(scope="module")
def client(sim_tiny_map: Path):
    with TestClient(create_app(Settings(map_dir=sim_tiny_map, admin_token="t"))) as c:
        yield c


def _fix(**extra) -> dict:
    return {"timestamp": 0.0, "position": {"x": 0.0, "y": 0.0},
            "covariance": [[1.0, 0.0], [0.0, 1.0]], **extra}  # fmt: skip


@pytest.mark.parametrize(
    "body",
    [
        {"vehicle_id": "0", "options": {"restart_after": "0"}},
        {"vehicle_id": "0", "options": {"chi2_level": "0.5"}},
        {"vehicle_id": "0", "options": {"gsf_components": 2.0}, "filter": "gsf"},
    ],
    ids=["int-as-string", "float-as-string", "int-as-float"],
)
def test_numbers_sent_as_strings_are_refused(client: TestClient, body: dict) -> None:
    """ST201: ``{"restart_after": "0"}`` was accepted (pydantic's lax mode read the
    string as 0) although the schema says integer; JSON bodies are now strict."""
    r = client.post("/v1/sessions", json=body)
    assert r.status_code == 422, r.text
    assert r.json()["error"]["code"] == "invalid_parameters"


@pytest.mark.parametrize(
    "fix",
    [_fix(timestamp="1.0"), _fix(position={"x": "1", "y": 0.0}), _fix(heading="0.5")],
    ids=["timestamp", "position", "heading"],
)
def test_a_fix_with_numbers_as_strings_is_refused(client: TestClient, fix: dict) -> None:
    sid = client.post("/v1/sessions", json={"vehicle_id": "v"}).json()["id"]
    r = client.post(f"/v1/sessions/{sid}/fixes", json=fix)
    assert r.status_code == 422, r.text
    assert client.get(f"/v1/sessions/{sid}").json()["revision"] == 0
    # integers where the schema says number stay accepted (JSON has one number type)
    ok = client.post(f"/v1/sessions/{sid}/fixes", json=_fix(timestamp=1, position={"x": 1, "y": 2}))
    assert ok.status_code == 200, ok.text


@pytest.mark.parametrize(
    ("method", "path", "allowed"),
    [("PUT", "/v1/sessions", {"GET", "POST"}), ("PATCH", "/v1/sessions/abc", {"GET", "DELETE"}),
     ("PUT", "/v1/sessions/abc/fixes", {"POST"}), ("POST", "/healthz", {"GET"})],
)  # fmt: skip
def test_a_wrong_method_is_405_with_allow(
    client: TestClient, method: str, path: str, allowed: set[str]
) -> None:
    """A 405 lost starlette's Allow header in our JSON error handler; then it named only
    the first route whose path matched (PUT /v1/sessions: POST, though GET lists them)."""
    r = client.request(method, path)
    assert r.status_code == 405 and r.json()["error"]["code"] == "method_not_allowed"
    assert set(r.headers["allow"].replace(" ", "").split(",")) == allowed
    assert set(r.json()["error"]["detail"]["allowed"]) == allowed


def _parse_sse(text: str) -> list[dict[str, str]]:
    """Events of a text/event-stream body as a client reads them (fields by name)."""
    events = []
    for block in text.strip().split("\n\n"):
        fields = dict(line.split(": ", 1) for line in block.splitlines() if ": " in line)
        if "data" in fields:
            events.append(fields)
    return events


def test_the_event_stream_schema_describes_each_event(client: TestClient) -> None:
    """ST108: the stream was declared ``{"type": "string"}``, which Schemathesis reads as
    each event's schema (OpenAPI before 3.2), so every event violated it. It is declared
    per event now (itemSchema): an update's data is a SessionEvent, a closed one's the
    reason; the events the route sends validate against it."""
    doc = client.get("/openapi.json").json()
    content = doc["paths"]["/v1/sessions/{session_id}/events"]["get"]["responses"]["200"]
    item = content["content"]["text/event-stream"]["itemSchema"]
    sid = client.post("/v1/sessions", json={"vehicle_id": "sse"}).json()["id"]
    assert client.post(f"/v1/sessions/{sid}/fixes", json=_fix()).status_code == 200
    update = client.app.state.sessions.events(sid)[0]  # type: ignore[attr-defined]
    body = sse("update", update, update["revision"]) + sse("closed", {"code": "c", "message": "m"})
    events = _parse_sse("retry: 2000\n\n" + body)
    assert [e["event"] for e in events] == ["update", "closed"]
    item_validator = validator(doc, item)
    for event, branch in zip(events, item["oneOf"], strict=True):
        assert item_validator.is_valid(event), event
        data = validator(doc, branch["properties"]["data"]["contentSchema"])
        assert data.is_valid(json.loads(event["data"])), event["data"]
    assert not validator(doc, item["oneOf"][1]["properties"]["data"]["contentSchema"]).is_valid(
        {"revision": 1}
    )


@pytest.mark.parametrize(
    ("path", "query", "unknown"),
    [("/v1/sessions", "?=false", [""]), ("/v1/sessions", "?limt=5", ["limt"]),
     ("/v1/sessions", "?limit=5&x=1", ["x"]),
     ("/v1/sessions/{sid}/history", "?after_revison=1", ["after_revison"])],
    ids=["empty-name", "typo", "extra", "other-route"],
)  # fmt: skip
def test_an_unknown_query_parameter_is_refused(
    client: TestClient, path: str, query: str, unknown: list[str]
) -> None:
    """ST201: ``GET /v1/sessions?=false`` was answered 200 (FastAPI ignores query
    parameters it does not declare) although the schema allows only ``limit``: a typo
    would run with the default. One app-wide check (``api/query_params.py``) refuses
    them on every route that takes query parameters, with the parameter errors' code."""
    auth = {"Authorization": "Bearer t"}
    sid = client.post("/v1/sessions", json={"vehicle_id": "q"}).json()["id"]
    r = client.get(path.format(sid=sid) + query, headers=auth)
    assert r.status_code == 422, (query, r.text)
    err = r.json()["error"]
    assert err["code"] == "invalid_parameters"
    assert [d["loc"] for d in err["detail"]] == [["query", u] for u in unknown]
    ok = "?limit=5" if path == "/v1/sessions" else "?after_revision=0"
    assert client.get(path.format(sid=sid) + ok, headers=auth).status_code == 200


def test_every_route_with_query_parameters_checks_them(client: TestClient) -> None:
    """The check is the route class's (``QueryCheckedRoute``), not a dependency: every
    route that declares query parameters, on any router, must be one."""
    from fastapi.routing import APIRoute

    from app.api.query_params import QueryCheckedRoute, query_names

    def routes(rs: list) -> list:
        out = []
        for r in rs:
            inner = getattr(r, "original_router", None)
            out += routes(inner.routes) if inner is not None else [r]
        return out

    api = [r for r in routes(client.app.routes) if isinstance(r, APIRoute)]  # type: ignore[attr-defined]
    with_query = [r for r in api if query_names(r.dependant)]
    assert len(with_query) >= 3  # sessions list, history, events
    assert all(isinstance(r, QueryCheckedRoute) for r in with_query), [
        r.path for r in with_query if not isinstance(r, QueryCheckedRoute)
    ]
