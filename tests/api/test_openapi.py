"""The OpenAPI schema is complete enough to hold the service to: every route says what it
answers (a typed model, never an untyped object) and every error status it can give.

Generic on purpose: a route added later is held to the same rules without a change
here. Schema fuzzing (``tests/api/test_schema_fuzz.py``) then checks the answers against
what this schema says.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from app.config import Settings
from app.main import create_app


@pytest.fixture(scope="module")
def schema() -> dict[str, Any]:
    # the schema does not need the lifespan (no map is loaded to build it)
    return create_app(Settings(map_dir=Path("/nonexistent"))).openapi()


def _operations(schema: dict[str, Any]) -> list[tuple[str, str, dict[str, Any]]]:
    return [(m.upper(), p, op) for p, ops in schema["paths"].items() for m, op in ops.items()]


def _typed(schema: dict[str, Any], node: dict[str, Any]) -> bool:
    """A $ref to a model with declared properties, or an array of such."""
    if node.get("type") == "array":
        return _typed(schema, node.get("items", {}))
    ref = node.get("$ref", "")
    target = schema["components"]["schemas"].get(ref.rsplit("/", 1)[-1], {})
    return bool(ref) and bool(target.get("properties"))


def test_every_success_reply_is_a_typed_model(schema: dict[str, Any]) -> None:
    untyped = []
    for method, path, op in _operations(schema):
        for status, resp in op["responses"].items():
            if not status.startswith("2"):
                continue
            content = resp.get("content", {})
            if status == "204":
                assert not content, f"{method} {path}: 204 declares a body"
                continue
            json_schema = content.get("application/json", {}).get("schema")
            other = set(content) - {"application/json"}
            if json_schema is None and other:
                continue  # an image, a page or an event stream, declared as such
            if json_schema is None or not _typed(schema, json_schema):
                untyped.append(f"{method} {path} {status}: {json_schema or content}")
    assert not untyped, (
        "routes answering an untyped object: give them response_model=<a pydantic model "
        "in app/api/replies.py> (or declare their non-JSON media type):\n" + "\n".join(untyped)
    )


def test_every_error_status_has_the_error_body(schema: dict[str, Any]) -> None:
    wrong = []
    for method, path, op in _operations(schema):
        for status, resp in op["responses"].items():
            if status[0] not in "45":
                continue
            node = resp.get("content", {}).get("application/json", {}).get("schema", {})
            if not _typed(schema, node):
                wrong.append(f"{method} {path} {status}: {node}")
            elif path != "/readyz":  # its 503 is the readiness body, documented
                assert node["$ref"].endswith("/ErrorOut"), f"{method} {path} {status}"
    assert not wrong, "error statuses without a typed body:\n" + "\n".join(wrong)


def test_edge_statuses_are_declared_where_they_can_happen(schema: dict[str, Any]) -> None:
    for method, path, op in _operations(schema):
        statuses = set(op["responses"])
        if "requestBody" in op:
            assert {"400", "413", "415", "422"} <= statuses, f"{method} {path}"
        if op.get("parameters"):
            assert "422" in statuses, f"{method} {path}"
        if path.startswith("/v1/admin/"):
            assert {"401", "403"} <= statuses, f"{method} {path}"
        if path.startswith("/v1/sessions/{session_id}"):
            assert {"404", "503"} <= statuses, f"{method} {path}"
    assert "HTTPValidationError" not in schema["components"]["schemas"]


def test_the_input_constraints_the_server_enforces_are_in_the_schema(
    schema: dict[str, Any],
) -> None:
    comps = schema["components"]["schemas"]
    fix = comps["FixIn"]
    assert [b["required"] for b in fix["anyOf"]] == [["covariance"], ["gmm"]]
    cov = fix["properties"]["covariance"]["anyOf"][0]
    assert (cov["minItems"], cov["maxItems"], cov["items"]["maxItems"]) == (2, 2, 2)
    assert fix["properties"]["timestamp"]["maximum"] == 1e10
    for body in (
        "Body_localize_v1_localize_post",
        "Body_post_frame_v1_sessions__session_id__frames_post",
    ):
        assert "at least 16 px per side" in comps[body]["properties"]["image"]["description"]
    header = [p for p in schema["paths"]["/v1/sessions/{session_id}/fixes"]["post"]["parameters"]
              if p["name"] == "Idempotency-Key"]  # fmt: skip
    assert header and header[0]["in"] == "header"
    assert header[0]["schema"]["anyOf"][0]["maxLength"] == 255
