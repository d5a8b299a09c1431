"""Schema fuzzing: Schemathesis against the real app (lifespan run, tiny map built, admin
token set), every operation, then stateful sequences along the schema's OpenAPI links
(create a session -> fixes / frames -> get / history -> delete).

Checks on every answer: no 5xx, the status is one the schema declares, the body and
content type are what it declares, a request that breaks the schema is refused (4xx),
and a deleted session stays gone. The last test asserts the volume: at least
``MIN_REQUESTS`` requests went through the app, none answered 5xx (counted from the
app's own ``credloc_requests_total``).

Every finding of this fuzzer is fixed and has a regression test of its own (the bodies
it found are in ``tests/api/test_fuzz_findings.py``).
"""

from __future__ import annotations

import shutil
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import schemathesis
from fastapi import FastAPI
from fastapi.testclient import TestClient
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st
from hypothesis.errors import Unsatisfiable
from schemathesis import GenerationMode
from schemathesis.checks import not_a_server_error
from schemathesis.core.failures import FailureGroup
from schemathesis.core.parameters import ParameterLocation
from schemathesis.specs.openapi.checks import (
    allow_header_conformance,
    content_type_conformance,
    ignored_auth,
    negative_data_rejection,
    response_headers_conformance,
    response_schema_conformance,
    status_code_conformance,
    unsupported_method,
    use_after_free,
)

from app.config import RateLimitSettings, Settings
from app.main import create_app
from tests.figures import FIGURES, report

pytestmark = pytest.mark.fuzz

TOKEN = "fuzz-admin-token"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
CHECKS = [
    not_a_server_error,
    status_code_conformance,
    content_type_conformance,
    response_headers_conformance,
    response_schema_conformance,
    negative_data_rejection,
    use_after_free,
    ignored_auth,
    unsupported_method,
    allow_header_conformance,
]
EXAMPLES = 110  # per operation and mode (many are cut short: few distinct inputs)
REBUILD_EXAMPLES = 4  # each starts a real rebuild (a child process) when none runs
MIN_REQUESTS = 2000
FUZZ = settings(
    max_examples=EXAMPLES,
    deadline=None,
    derandomize=True,  # the same cases on every run; a finding is reproducible
    database=None,
    suppress_health_check=list(HealthCheck),
    phases=[Phase.explicit, Phase.generate],
)


@pytest.fixture(scope="module")
def fuzz_app(sim_tiny_map: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[FastAPI]:
    map_dir = tmp_path_factory.mktemp("fuzz") / "tiny"  # rebuilds write into the map
    shutil.copytree(sim_tiny_map, map_dir)
    # one client sending thousands of requests: rate limits off (tests/api/test_security.py)
    settings = Settings(map_dir=map_dir, admin_token=TOKEN,
                        rate_limit=RateLimitSettings(requests_per_s=0))  # fmt: skip
    app = create_app(settings)
    with TestClient(app):  # runs the lifespan: the map and the session store stay up
        yield app


@pytest.fixture(scope="module")
def api_schema(fuzz_app: FastAPI, sim_tiny_map: Path) -> schemathesis.BaseSchema:
    loaded = schemathesis.openapi.from_asgi("/openapi.json", fuzz_app)
    images = [p.read_bytes() for p in sorted(sim_tiny_map.glob("traversals/*/images/*"))[::4]]

    @loaded.hook
    def flatmap_case(context: Any, case: schemathesis.Case) -> st.SearchStrategy:
        """Valid-looking requests also pass the checks the schema cannot state: half the
        fixes get a positive-definite covariance and weights that sum to 1, a quarter of
        the images are real ones (so fusion and localization run, not only refusals)."""
        if case.meta is None or case.meta.generation.mode.is_negative:
            return st.just(case)
        if case.operation.path.endswith("/fixes") and isinstance(case.body, dict):
            return st.booleans().map(lambda fix: _repaired_fix(case) if fix else case)
        if case.operation.method == "post" and isinstance(case.body, dict) and "image" in case.body:
            return st.sampled_from([None, None, None, *images[:4]]).map(
                lambda img: case if img is None else _with_image(case, img)
            )
        return st.just(case)

    return loaded


REPAIRED: set[str] = set()  # ids of cases made valid here: not checked as negative data


def _checks(case: schemathesis.Case) -> list[Any]:
    if case.id in REPAIRED:
        return [c for c in CHECKS if c is not negative_data_rejection]
    return CHECKS


def _repaired_fix(case: schemathesis.Case) -> schemathesis.Case:
    REPAIRED.add(case.id)
    body = dict(case.body)
    if isinstance(body.get("covariance"), list):
        body["covariance"] = _pd(body["covariance"])
    gmm = body.get("gmm")
    if isinstance(gmm, list) and gmm:
        total = sum(abs(c.get("weight", 1.0)) or 1.0 for c in gmm)
        body["gmm"] = [{**c, "weight": (abs(c.get("weight", 1.0)) or 1.0) / total,
                        "covariance": _pd(c.get("covariance")), "wrong_place": i > 0 and c.get("wrong_place", False)}
                       for i, c in enumerate(gmm)]  # fmt: skip
    case.body = body
    return case


def _pd(cov: Any) -> list[list[float]]:
    """A positive-definite 2x2 from whatever numbers were generated."""
    try:
        a, d = abs(float(cov[0][0])), abs(float(cov[1][1]))
    except (TypeError, ValueError, IndexError):
        a = d = 1.0
    a, d = min(a, 1e12) + 0.01, min(d, 1e12) + 0.01
    return [[a, 0.0], [0.0, d]]


def _with_image(case: schemathesis.Case, image: bytes) -> schemathesis.Case:
    REPAIRED.add(case.id)
    case.body = {**case.body, "image": image}
    return case


def _auth(case: schemathesis.Case) -> dict[str, str]:
    """The admin token, unless the case's headers are the invalid part: the bearer scheme
    is a required Authorization header to Schemathesis, and sending the token over a case
    that left it out would make a refused request look accepted."""
    headers = case.meta.components.get(ParameterLocation.HEADER) if case.meta else None
    return {} if headers is not None and headers.mode.is_negative else AUTH


def _fuzz(operation: Any, mode: GenerationMode, n: int) -> None:
    @settings(FUZZ, max_examples=n)
    @given(case=operation.as_strategy(generation_mode=mode))
    def run(case: schemathesis.Case) -> None:
        case.call_and_validate(headers=_auth(case), checks=_checks(case))

    run()


def _requests(app: FastAPI) -> int:
    """Requests the app has answered so far (its own ``credloc_requests_total``)."""
    return int(sum(s.value for m in app.state.metrics.requests.collect() for s in m.samples
                   if s.name == "credloc_requests_total"))  # fmt: skip


def test_every_operation(api_schema: schemathesis.BaseSchema, fuzz_app: FastAPI) -> None:
    """Valid and invalid requests to each operation; every failure is reported."""
    before, t0 = _requests(fuzz_app), time.perf_counter()
    failures = []
    labels = []
    for result in api_schema.get_all_operations():
        operation = result.ok()
        labels.append(operation.label)
        n = REBUILD_EXAMPLES if operation.path.endswith("/rebuild") else EXAMPLES
        for mode in (GenerationMode.POSITIVE, GenerationMode.NEGATIVE):
            try:
                _fuzz(operation, mode, n)
            except Unsatisfiable:
                pass  # no invalid request exists (no parameters, or only free strings)
            except (Exception, FailureGroup) as exc:  # noqa: BLE001 - collect them all, then fail
                failures.append(f"{operation.label} ({mode.value}): {exc}"[:3000])
    report(f"schema fuzzing, every operation: {_requests(fuzz_app) - before} requests to "
           f"{len(labels)} operations in {time.perf_counter() - t0:.0f} s")  # fmt: skip
    assert len(labels) >= 14, labels
    assert not failures, "\n\n".join(failures)


def test_stateful_sequences(api_schema: schemathesis.BaseSchema, fuzz_app: FastAPI) -> None:
    before, t0 = _requests(fuzz_app), time.perf_counter()
    machine = api_schema.exclude(path_regex="/rebuild$").as_state_machine()

    class Sequences(machine):  # type: ignore[misc, valid-type]
        def get_call_kwargs(self, case: schemathesis.Case) -> dict:
            return {"headers": _auth(case)}

        def validate_response(self, response, case, **kwargs) -> None:  # type: ignore[no-untyped-def]
            case.validate_response(response, checks=_checks(case))

    Sequences.run(settings=settings(FUZZ, max_examples=50, stateful_step_count=8))
    report(
        f"schema fuzzing, stateful sequences along the links: "
        f"{_requests(fuzz_app) - before} requests in {time.perf_counter() - t0:.0f} s"
    )


def test_the_fuzzing_sent_enough_requests_and_no_server_error(fuzz_app: FastAPI) -> None:
    counts: dict[str, float] = {}
    routes: dict[str, dict[str, int]] = {}
    for metric in fuzz_app.state.metrics.requests.collect():
        for sample in metric.samples:
            if sample.name == "credloc_requests_total":
                status = sample.labels["status"]
                counts[status] = counts.get(status, 0.0) + sample.value
                by = routes.setdefault(f"{sample.labels['method']} {sample.labels['route']}", {})
                by[status] = by.get(status, 0) + int(sample.value)
    total = sum(counts.values())
    report(f"schema fuzzing: {total:.0f} requests, by status {dict(sorted(counts.items()))}")
    for route, by in sorted(routes.items()):
        FIGURES.append(f"  {route}: {dict(sorted(by.items()))}")
    assert total >= MIN_REQUESTS
    assert not any(s.startswith("5") for s in counts), counts
