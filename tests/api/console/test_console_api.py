"""The API the console reads: every call is an OpenAPI route, every reply validates
against its schema; the new read routes; the static files, their hashes and weight."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient

from app.api.routes.ui import UI_DIR
from app.config import Settings, UiSettings
from app.main import create_app
from app.services.served_models import load_current
from app.storage.bundle import open_bundle
from tests.api.console.conftest import TOKEN
from tests.api.console.schema_paths import (
    console_calls,
    console_paths,
    response_schema,
    validator,
)

AUTH = {"Authorization": f"Bearer {TOKEN}"}
PAGE_WEIGHT_LIMIT = 500 * 1024


@pytest.fixture(scope="module")
def client(console_map: Path):
    with TestClient(create_app(Settings(map_dir=console_map, admin_token=TOKEN))) as c:
        yield c


@pytest.fixture(scope="module")
def doc(client: TestClient) -> dict:
    return client.get("/openapi.json").json()


def console_js() -> str:
    return "\n".join(p.read_text() for p in sorted((UI_DIR / "js").glob("*.js")))


def query_image(console_map: Path, i: int = 10) -> bytes:
    return next(
        (console_map / "traversals" / "q_sunny" / "images").glob(f"*{i:05d}.*")
    ).read_bytes()


def check(doc: dict, method: str, template: str, r) -> dict:
    schema = response_schema(doc, method, template, r.status_code)
    assert schema is not None, f"{method} {template} {r.status_code} is not in the OpenAPI schema"
    body = r.json()
    errors = [e.message for e in validator(doc, schema).iter_errors(body)]
    assert not errors, f"{method} {template} {r.status_code}: {errors[:3]}"
    return body


def test_every_console_call_is_an_openapi_route(doc: dict) -> None:
    js = console_js()
    calls = console_calls(js)
    assert len(calls) >= 10
    for method, template in calls:
        assert method in doc["paths"].get(template, {}), f"{method} {template} not in OpenAPI"
    # no API path is used without going through api.* (which names the template)
    assert console_paths(js) <= {t for _, t in calls}, console_paths(js) - {t for _, t in calls}


def test_console_replies_validate_against_the_schema(
    client: TestClient, doc: dict, console_map: Path
) -> None:
    image = query_image(console_map)
    r = client.post("/v1/localize", files={"image": ("q.jpg", image, "image/jpeg")},
                    data={"levels": "0.5,0.68,0.95", "matches": "true"})  # fmt: skip
    fix = check(doc, "post", "/v1/localize", r)
    assert fix["status"] == "ok"
    tracks = check(doc, "get", "/v1/map/tracks", client.get("/v1/map/tracks"))
    params = {"traversal": fix["traversal"], "image_id": fix["image_id"]}
    kp_url = "/v1/map/traversals/{traversal}/images/{image_id}/keypoints"
    kp = check(doc, "get", kp_url, client.get(kp_url.format(**params)))
    versions = check(doc, "get", "/v1/error-models", client.get("/v1/error-models"))
    served = versions["served"]
    detail = check(
        doc, "get", "/v1/error-models/{version}", client.get(f"/v1/error-models/{served}")
    )
    check(doc, "get", "/v1/map", client.get("/v1/map"))
    check(doc, "get", "/readyz", client.get("/readyz"))
    check(doc, "get", "/v1/metrics/summary", client.get("/v1/metrics/summary"))
    for bad in (client.post("/v1/error-models/rebuild"),):
        assert bad.status_code == 405
    refused = client.post("/v1/admin/error-models/rebuild")
    assert (
        check(doc, "post", "/v1/admin/error-models/rebuild", refused)["error"]["code"]
        == "unauthorized"
    )
    missing = client.get("/v1/map/traversals/q_sunny/images/nope/keypoints")
    assert check(doc, "get", kp_url, missing)["error"]["code"] == "unknown_image"
    nokp = client.get("/v1/map/traversals/nope/images/x/keypoints")
    assert check(doc, "get", kp_url, nokp)["error"]["code"] == "unknown_traversal"
    gone = client.get("/v1/error-models/v0")
    assert (
        check(doc, "get", "/v1/error-models/{version}", gone)["error"]["code"] == "unknown_version"
    )
    # the replies say what the console draws
    assert {t["name"] for t in tracks["traversals"]} == {"sunny_1", "sunny_2", "night_1", "q_sunny"}
    assert len(kp["keypoints"]) > 100 and len(kp["image_size"]) == 2
    assert detail["served"] and set(detail["bounds"]) == {"sunny_1", "sunny_2", "night_1"}
    assert set(detail["reliability"]) == {"sunny_1", "sunny_2", "night_1"}


def test_localize_carries_the_hdr_thresholds_and_inlier_matches(
    client: TestClient, console_map: Path
) -> None:
    r = client.post("/v1/localize", files={"image": ("q.jpg", query_image(console_map, 12), "image/jpeg")},
                    data={"matches": "true"})  # fmt: skip
    d = r.json()
    unc = d["uncertainty"]
    thresholds = unc["gmm_model"]["hdr_log_thresholds"]
    assert (
        set(thresholds) == set(unc["bounds_m"])
        and unc["gaussian_model"].get("hdr_log_thresholds") is None
    )
    # the thresholds are the served GMM's own for this fix's traversal, n_kpm and condition
    served = load_current(open_bundle(console_map))
    assert served is not None
    levels = [float(c) for c in thresholds]
    u = served.predict(d["traversal"], d["n_kpm"], d["heading"], d["condition"]["estimated"],
                       "gmm", levels)  # fmt: skip
    assert u.log_thresholds is not None
    for c, t in zip(levels, u.log_thresholds, strict=True):
        assert thresholds[str(c)] == (float(t) if np.isfinite(t) else None)
    assert np.allclose([c["weight"] for c in unc["gmm"]], u.mixture.weights)
    m = d["inlier_matches"]
    assert len(m["query_xy"]) == len(m["map_xy"]) == d["n_kpm"]
    q, p = np.array(m["query_xy"]), np.array(m["map_xy"])
    assert np.all((q >= 0) & (q <= np.array(m["query_size"]))) and np.all(
        p <= np.array(m["map_size"])
    )
    assert (
        "inlier_matches"
        not in client.post(
            "/v1/localize", files={"image": ("q.jpg", query_image(console_map, 12), "image/jpeg")}
        ).json()
    )


@pytest.mark.parametrize(
    "form",
    [{"model": "gaussian"}, {"model": "gmm", "radius": "3"}, {"levels": "0.95", "radius": "2"},
     {"heading": "3.0", "matches": "true"}, {"heading": "0.0", "matches": "true"}],
    ids=["gaussian", "gmm-radius", "one-level", "heading-away-no-fix", "heading-along"],
)  # fmt: skip
def test_every_localize_reply_shape_is_the_schemas(
    client: TestClient, doc: dict, console_map: Path, form: dict
) -> None:
    files = {"image": ("q.jpg", query_image(console_map, 8), "image/jpeg")}
    d = check(doc, "post", "/v1/localize", client.post("/v1/localize", files=files, data=form))
    if d["status"] == "no_fix":  # facing away from every map image of the loop
        assert d["uncertainty"] is None and "n_kpm_bin" not in d and d["inlier_matches"] is None
    else:
        assert d["uncertainty"]["model"] == form.get("model", "gaussian")


def test_tracks_are_the_tables(client: TestClient, console_map: Path) -> None:
    from app.storage.bundle import open_bundle

    bundle = open_bundle(console_map)
    for t in client.get("/v1/map/tracks").json()["traversals"]:
        table = bundle.table(t["name"])
        assert t["image_id"] == [str(i) for i in table.image_id]
        assert np.allclose(t["x"], table.x, atol=0.006) and np.allclose(t["y"], table.y, atol=0.006)
    img = client.get("/v1/map/traversals/q_sunny/images/" + t["image_id"][0])
    assert img.status_code == 200 and img.headers["content-type"] == "image/jpeg"
    assert img.content == bundle.image_path("q_sunny", 0).read_bytes()


def test_metrics_summary_is_the_prometheus_registry(client: TestClient, console_map: Path) -> None:
    client.post(
        "/v1/localize", files={"image": ("q.jpg", query_image(console_map, 3), "image/jpeg")}
    )
    text = client.get("/metrics").text
    s = client.get("/v1/metrics/summary").json()
    ok = [
        line
        for line in text.splitlines()
        if line.startswith('credloc_localizations_total{status="ok"}')
    ]
    assert s["localizations"]["ok"] == float(ok[0].split()[-1]) >= 1
    extract = next(h for h in s["stage_latency"] if h["name"] == "extract")
    count = next(
        line
        for line in text.splitlines()
        if line.startswith('credloc_stage_seconds_count{stage="extract"}')
    )
    assert extract["count"] == float(count.split()[-1])
    assert 0 < extract["p50_seconds"] <= extract["p95_seconds"]


def test_the_console_is_served_and_can_be_turned_off(client: TestClient, console_map: Path) -> None:
    r = client.get("/ui")
    assert r.status_code == 200 and "text/html" in r.headers["content-type"]
    assert "default-src 'self'" in r.headers["content-security-policy"]
    assert client.get("/ui/js/localize.js").status_code == 200
    assert client.get("/", follow_redirects=False).headers["location"] == "/ui"
    off = Settings(map_dir=console_map, ui=UiSettings(enabled=False))
    with TestClient(create_app(off)) as c:
        assert c.get("/ui").status_code == 404 and c.get("/ui/index.html").status_code == 404
        assert c.get("/v1/map/tracks").status_code == 200  # the API stays


def test_vendored_libraries_are_the_published_files() -> None:
    vendor = UI_DIR / "vendor"
    manifest = json.loads((vendor / "vendor.json").read_text())
    assert set(manifest) == {"leaflet", "uplot"}
    for pkg in manifest.values():
        assert pkg["integrity"].startswith("sha512-")
        for rel, f in pkg["files"].items():
            assert hashlib.sha256((vendor / rel).read_bytes()).hexdigest() == f["sha256"], rel
        assert any(rel.endswith("LICENSE") for rel in pkg["files"])


def test_page_weight() -> None:
    """Every page's HTML + the JS and CSS it loads, uncompressed, within 500 KB."""
    import re

    for page in sorted(UI_DIR.glob("*.html")):
        html = page.read_text()
        assets = re.findall(r'(?:src|href)="/ui/([^"]+\.(?:js|css))"', html)
        weight = len(html.encode()) + sum((UI_DIR / a).stat().st_size for a in assets)
        assert weight <= PAGE_WEIGHT_LIMIT, (page.name, weight)
        assert not re.search(r'(?:src|href)="(?:https?:)?//', html), page.name


def test_the_session_list_needs_the_token_and_is_newest_first(
    client: TestClient, doc: dict
) -> None:
    ids = [client.post("/v1/sessions", json={"vehicle_id": f"v{i}"}).json()["id"] for i in range(2)]
    fix = {"timestamp": 1.0, "position": {"x": 1.0, "y": 2.0}, "covariance": [[1, 0], [0, 1]]}
    assert client.post(f"/v1/sessions/{ids[0]}/fixes", json=fix).status_code == 200
    listed = check(doc, "get", "/v1/sessions", client.get("/v1/sessions", headers=AUTH))
    order = [s["id"] for s in listed["sessions"]]
    assert order.index(ids[0]) < order.index(ids[1]) and not listed["truncated"]
    assert (
        check(doc, "get", "/v1/sessions", client.get("/v1/sessions"))["error"]["code"]
        == "unauthorized"
    )
    one = client.get("/v1/sessions", headers=AUTH, params={"limit": 1}).json()
    assert len(one["sessions"]) == 1 and one["truncated"]
