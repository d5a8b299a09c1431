"""Check JSON field paths and replies against the app's OpenAPI schema.

A path is a list of keys, ``"[]"`` standing for any array element. It is *in* the
schema when every step is a declared property, an element of a declared array, or a
key of a declared dictionary (``additionalProperties`` with a schema). Models that only
*allow* extra keys (``additionalProperties: true``) do not count: a field the console
reads must be declared.
"""

from __future__ import annotations

import re
from typing import Any

import jsonschema_rs

Schema = dict[str, Any]


def resolve(schema: Schema, doc: Schema) -> Schema:
    while "$ref" in schema:
        node: Any = doc
        for part in schema["$ref"].lstrip("#/").split("/"):
            node = node[part]
        schema = node
    return schema


def _alternatives(schema: Schema, doc: Schema) -> list[Schema]:
    schema = resolve(schema, doc)
    for key in ("anyOf", "oneOf", "allOf"):
        if key in schema:
            return [a for s in schema[key] for a in _alternatives(s, doc)]
    return [schema]


def _is_any(schema: Schema) -> bool:
    return not any(k in schema for k in ("type", "properties", "items", "enum", "const"))


def step(schema: Schema, key: str, doc: Schema) -> list[Schema]:
    out: list[Schema] = []
    for s in _alternatives(schema, doc):
        if _is_any(s):
            out.append({})
        elif key == "[]":
            if s.get("type") == "array":
                out.append(s.get("items", {}))
        elif key in s.get("properties", {}):
            out.append(s["properties"][key])
        elif isinstance(s.get("additionalProperties"), dict):
            out.append(s["additionalProperties"])
    return out


def path_in_schema(schema: Schema, path: list[str], doc: Schema) -> bool:
    frontier = [schema]
    for key in path:
        frontier = [n for s in frontier for n in step(s, key, doc)]
        if not frontier:
            return False
    return True


def response_schema(doc: Schema, method: str, template: str, status: int) -> Schema | None:
    op = doc["paths"].get(template, {}).get(method.lower())
    if op is None:
        return None
    resp = op.get("responses", {}).get(str(status))
    if resp is None:
        return None
    content = resp.get("content", {})
    if "text/event-stream" in content:  # each event's data (see routes/session_events.py)
        return content["text/event-stream"].get("x-sse-data")
    return content.get("application/json", {}).get("schema")


def validator(doc: Schema, schema: Schema) -> Any:
    """A JSON-schema validator for one response schema, its $refs resolved in ``doc``."""
    # OpenAPI 3.1 schemas are JSON Schema 2020-12; refs point into components
    return jsonschema_rs.Draft202012Validator({**schema, "components": doc["components"]})


CALL = re.compile(r"""api\.(get|post|del|url|stream)\(\s*["'`]([^"'`]+)["'`]""")
ANY_API_PATH = re.compile(r"""["'`](/(?:v1/[^"'`?]*|readyz|healthz|metrics))["'`]""")
METHODS = {"get": "get", "post": "post", "del": "delete", "url": "get", "stream": "get"}


def console_calls(js: str) -> set[tuple[str, str]]:
    """(method, route template) of every API call in the console's scripts."""
    return {(METHODS[m], t) for m, t in CALL.findall(js)}


def console_paths(js: str) -> set[str]:
    """Every API-looking path literal in the scripts (to catch calls made without api.*)."""
    return set(ANY_API_PATH.findall(js))
