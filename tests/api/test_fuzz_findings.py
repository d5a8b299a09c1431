"""Regression tests for what schema fuzzing (``test_schema_fuzz.py``) found, each with
the request it sent. The app runs on the tiny simulated map."""

from __future__ import annotations

from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from app.config import Settings
from app.main import create_app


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


def test_a_wrong_method_is_405_with_allow(client: TestClient) -> None:
    """A 405 lost starlette's Allow header in our JSON error handler."""
    r = client.put("/v1/sessions")
    assert r.status_code == 405 and r.json()["error"]["code"] == "method_not_allowed"
    assert set(r.headers["allow"].replace(" ", "").split(",")) == {"POST"}


@pytest.mark.parametrize("query", ["=false", "limt=5"], ids=["empty-name", "typo"])
def test_an_unknown_query_parameter_is_refused(client: TestClient, query: str) -> None:
    """GET /v1/sessions?=false was answered 200: a parameter the route does not take
    passed silently (a typo would have run with the default)."""
    auth = {"Authorization": "Bearer t"}
    r = client.get(f"/v1/sessions?{query}", headers=auth)
    assert r.status_code == 422 and r.json()["error"]["code"] == "unknown_query_parameter"
    assert r.json()["error"]["detail"]["declared"] == ["limit"]
    assert client.get("/v1/sessions?limit=5", headers=auth).status_code == 200
