"""The console in a real browser (Debian's chromium through Playwright) against a real
uvicorn on the test map: what it draws is where and as large as the API's numbers say,
no request leaves the origin, no console errors, every JSON field it reads is declared
in the OpenAPI schema."""

from __future__ import annotations

import math
import os
import re
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest

from app.domain.error_model.contours import mixture_logpdf
from app.domain.types import GaussianMixture
from tests.api.console.conftest import Server, wait_until
from tests.api.console.report import FIGURES
from tests.api.console.schema_paths import path_in_schema, response_schema

LEVELS = ("0.5", "0.68", "0.95")  # bounded on a map of a few dozen frames (0.997 is not)
AUDIT = "window.__credlocAudit = {};"
NUM = r"(-?\d+(?:\.\d+)?(?:e-?\d+)?)"


class Watch:
    """A page with its console errors, off-origin requests and read-field audit."""

    def __init__(self, context: Any, base: str) -> None:
        self.base, self.errors, self.foreign = base, [], []
        self.page = context.new_page()
        self.page.add_init_script(AUDIT)
        self.page.on("console", lambda m: m.type == "error" and self.errors.append(m.text))
        self.page.on("pageerror", lambda e: self.errors.append(str(e)))
        self.page.on("request", self._request)

    def _request(self, r: Any) -> None:
        if not (r.url.startswith(self.base + "/") or r.url.startswith(("blob:", "data:"))):
            self.foreign.append(r.url)

    def audit(self) -> dict[str, list[list[str]]]:
        raw = self.page.evaluate(
            "Object.fromEntries(Object.entries(window.__credlocAudit).map(([k, s]) => [k, [...s]]))"
        )
        import json

        return {k: [json.loads(p) for p in v] for k, v in raw.items()}

    def close(self, doc: dict, allowed_errors: tuple[str, ...] = ()) -> None:
        """The checks every page gets: origin, console, fields read."""
        assert not self.foreign, f"requests left the origin: {self.foreign}"
        errors = [e for e in self.errors if not any(a in e for a in allowed_errors)]
        assert not errors, f"console errors: {errors}"
        reads = self.audit()
        assert reads, "the audit recorded no API reads"
        for key, paths in reads.items():
            method, template, status = key.split(" ")
            schema = response_schema(doc, method, template, int(status))
            assert schema is not None, f"{key}: not in the OpenAPI schema"
            missing = [p for p in paths if not path_in_schema(schema, p, doc)]
            assert not missing, f"{key}: the console reads undeclared fields {missing[:5]}"
        self.page.close()


@pytest.fixture(scope="module")
def doc(server: Server) -> dict:
    # generous: a loaded machine takes seconds to build the schema (httpx waits 5 s)
    return httpx.get(f"{server.base}/openapi.json", timeout=120).json()


@pytest.fixture
def watch(browser: Any, server: Server) -> Iterator[Watch]:
    w = Watch(browser, server.base)
    yield w
    if not w.page.is_closed():
        w.page.close()


def query_file(console_map: Path, i: int) -> Path:
    return next((console_map / "traversals" / "q_sunny" / "images").glob(f"*{i:05d}.*"))


def svg_paths(page: Any, cls: str) -> list[str]:
    return page.eval_on_selector_all(f"path.{cls}", "els => els.map(e => e.getAttribute('d'))")


def to_map(page: Any, pts: list[list[float]]) -> np.ndarray:
    """Layer pixels -> map metres with Leaflet's own inverse projection."""
    out = page.evaluate(
        "pts => pts.map(([x, y]) => { const ll = credloc.state.map.layerPointToLatLng(L.point(x, y)); return [ll.lng, ll.lat]; })",
        pts,
    )
    return np.asarray(out, dtype=float)


def polyline_points(d: str) -> list[list[float]]:
    return [[float(x), float(y)] for x, y in re.findall(rf"[ML]{NUM} {NUM}", d)]


def circle(d: str) -> tuple[list[float], float]:
    """Leaflet's SVG circle: ``M cx-r,cy a r,r 0 1,0 2r,0 ...``."""
    m = re.match(rf"M{NUM},{NUM}a{NUM},{NUM}", d)
    assert m, d
    x, y, r = float(m[1]), float(m[2]), float(m[3])
    return [x + r, y], r


def test_localize_draws_the_replys_regions(
    watch: Watch, server: Server, console_map: Path, doc: dict
) -> None:
    page = watch.page
    page.goto(f"{server.base}/ui?levels={','.join(LEVELS)}")
    wait_until(page, "window.credloc && credloc.firstRenderMs !== undefined")
    first_render = page.evaluate("credloc.firstRenderMs")
    FIGURES.append(
        f"first render of /ui on the test map (navigation -> tracks drawn): {first_render:.0f} ms"
        f" (load {os.getloadavg()[0]:.1f})"
    )
    assert page.eval_on_selector_all("path.cl-track", "els => els.length") == 3  # database only
    with page.expect_response(lambda r: r.url.endswith("/v1/localize")) as resp:
        page.set_input_files("#file", str(query_file(console_map, 14)))
    reply = resp.value.json()
    wait_until(page, "window.credloc && credloc.drawn && credloc.drawnMatches !== undefined")
    assert reply["status"] == "ok"
    zoom = page.evaluate("credloc.state.map.getZoom()")
    px = 1.0 / 2.0**zoom  # metres per layer pixel (CRS.Simple: 2^zoom pixels per metre)
    fix = np.array([reply["position"]["x"], reply["position"]["y"]])
    unc = reply["uncertainty"]

    # the fix marker and the three bound discs: centred on the fix, radius bounds_m
    (marker,) = [circle(d) for d in svg_paths(page, "cl-fix")]
    assert np.linalg.norm(to_map(page, [marker[0]])[0] - fix) <= 1.5 * px
    for c in LEVELS:
        (d,) = svg_paths(page, f"cl-bound-{c.replace('.', '_')}")
        centre, r = circle(d)
        assert np.linalg.norm(to_map(page, [centre])[0] - fix) <= 1.5 * px, c
        assert abs(r * px - unc["bounds_m"][c]) <= 1.5 * px, (c, r * px, unc["bounds_m"][c])

    # the covariance ellipse: every vertex on d^T S^-1 d = chi2_2(0.95)
    (d,) = svg_paths(page, "cl-cov")
    ring = to_map(page, polyline_points(d)) - fix
    cov = np.asarray(unc["covariance"])
    maha = np.sqrt(np.einsum("ni,ij,nj->n", ring, np.linalg.inv(cov), ring))
    tol = 1.5 * px / math.sqrt(np.linalg.eigvalsh(cov)[0])
    assert len(ring) >= 60 and np.all(np.abs(maha - math.sqrt(-2 * math.log(0.05))) <= tol)

    # the GMM contours: every vertex where the error mixture's log density is the
    # reply's threshold, to within a pixel and the grid's cell (checked with gradients)
    comps = unc["gmm"]
    mix = GaussianMixture(np.array([c["weight"] for c in comps]), np.array([c["mean"] for c in comps]),
                          np.array([c["covariance"] for c in comps]))  # fmt: skip
    drawn = page.evaluate("credloc.drawn.hdr")
    thresholds = unc["gmm_model"]["hdr_log_thresholds"]
    assert set(drawn) == {c for c in LEVELS if thresholds[c] is not None} and drawn
    for c, info in drawn.items():
        assert info["threshold"] == thresholds[c]
        (d,) = svg_paths(page, f"cl-hdr-{c.replace('.', '_')}")
        pts = to_map(page, polyline_points(d))
        assert len(pts) >= 20, c
        delta = fix - pts  # the region is over the truth: delta = fix - truth
        logp = mixture_logpdf(mix, delta)
        h = 1e-4
        grad = np.stack([(mixture_logpdf(mix, delta + [h, 0]) - mixture_logpdf(mix, delta - [h, 0])) / (2 * h),
                         (mixture_logpdf(mix, delta + [0, h]) - mixture_logpdf(mix, delta - [0, h])) / (2 * h)], axis=1)  # fmt: skip
        dist = np.abs(logp - thresholds[c]) / np.linalg.norm(grad, axis=1)
        assert np.all(dist <= 1.5 * px + 0.5 * info["cell"]), (
            c,
            float(dist.max()),
            px,
            info["cell"],
        )

    # the matched image with the inlier matches, n_kpm and its bin, the timings bar
    assert page.evaluate("credloc.drawnMatches") == reply["n_kpm"]
    text = page.inner_text("#fix")
    assert f"{reply['n_kpm']} inliers" in text and f"bin {reply['n_kpm_bin']['index']}" in text
    assert page.eval_on_selector_all("#timings span", "els => els.length") >= 5
    watch.close(doc)


def test_error_models_page_shows_the_served_versions_diagrams(
    watch: Watch, server: Server, doc: dict
) -> None:
    page = watch.page
    page.goto(f"{server.base}/ui/models.html")
    wait_until(page, "window.credloc && credloc.modelsShown")
    served = httpx.get(f"{server.base}/v1/error-models").json()["served"]
    assert page.evaluate("credloc.modelsShown") == served
    detail = httpx.get(f"{server.base}/v1/error-models/{served}").json()
    for kind in ("gaussian", "gmm"):
        plot = page.evaluate(
            f"(() => {{ const p = credloc.plots['a:reliability:{kind}']; return {{names: p.names, data: p.data}}; }})()"
        )
        for i, t in enumerate(plot["names"]):
            assert plot["data"][2 + i] == detail["reliability"][t][kind]["observed"], (kind, t)
        assert set(plot["names"]) == set(detail["reliability"])
    for t, b in detail["bounds"].items():
        data = page.evaluate(f"credloc.plots['a:bounds:{t}'].data")
        assert data[0] == [bin_["n_kpm_range"][0] for bin_ in b["bins"]]
        assert data[-1] == [bin_["n_samples"] for bin_ in b["bins"]]
    # drawn: a canvas per plot with ink on it
    inked = page.eval_on_selector_all(
        ".uplot canvas",
        "cs => cs.map(c => { const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data; let n = 0; for (let i = 3; i < d.length; i += 4) n += d[i] > 0; return n; })",
    )
    assert len(inked) == 2 + len(detail["bounds"]) and min(inked) > 500
    watch.close(doc)


def test_the_admin_button_without_a_token_is_refused(
    watch: Watch, server: Server, doc: dict
) -> None:
    page = watch.page
    page.goto(f"{server.base}/ui/models.html")
    wait_until(page, "window.credloc && credloc.modelsShown")
    page.click("#rebuild")
    page.wait_for_selector("#rebuild-msg .msg.error")
    msg = page.inner_text("#rebuild-msg")
    assert "Rebuild refused" in msg and "401" in msg and "admin token" in msg
    page.fill("#admin-token", "wrong")
    page.dispatch_event("#admin-token", "change")
    page.click("#rebuild")
    wait_until(page, "document.querySelector('#rebuild-msg').innerText.includes('403')")
    assert "refused" in page.inner_text("#rebuild-msg")
    # the refusals are the API's own answers, logged by the browser as failed loads
    watch.close(doc, allowed_errors=("status of 401", "status of 403"))


def test_health_page_reads_readiness_and_metrics(watch: Watch, server: Server, doc: dict) -> None:
    page = watch.page
    page.goto(f"{server.base}/ui/health.html")
    wait_until(page, "window.credloc && credloc.healthShown")
    assert "ready" in page.inner_text("#ready")
    served = httpx.get(f"{server.base}/v1/map").json()["error_model_version"]
    assert served in page.inner_text("#served")
    assert "extract" in page.inner_text("#stages")  # the localize test's stages
    watch.close(doc)


def ellipse_of(page: Any) -> np.ndarray:
    (d,) = svg_paths(page, "cl-post-ellipse")
    return to_map(page, polyline_points(d))


def test_replay_moves_the_vehicle_live(watch: Watch, server: Server, doc: dict) -> None:
    page = watch.page
    page.goto(f"{server.base}/ui/sessions.html")
    wait_until(page, "window.credloc && credloc.sessionsReady")
    t0 = time.perf_counter()
    page.click("#replay")
    wait_until(page, "credloc.rendered && credloc.rendered.means >= 3", 120)
    early = page.evaluate("credloc.rendered")
    ring_early = ellipse_of(page)
    wait_until(page, "credloc.replayed === 24 && credloc.rendered.revision === 24", 240)
    late = page.evaluate("credloc.rendered")
    FIGURES.append(
        f"replay on the test map: 24 frames localized, fused and drawn from the feed in "
        f"{time.perf_counter() - t0:.1f} s (load {os.getloadavg()[0]:.1f})"
    )
    assert late["points"] > early["points"] and late["means"] > early["means"]
    ring = ellipse_of(page)
    moved = np.linalg.norm(ring.mean(axis=0) - ring_early.mean(axis=0))
    assert moved > 2.0, moved  # the vehicle drove on (24 frames of ~1 m)
    # the ellipse is the latest posterior's, as the API has it, at the chi-square 0.95 level
    sid = page.evaluate("credloc.watching")
    last = httpx.get(f"{server.base}/v1/sessions/{sid}/history").json()["entries"][-1]
    mean = np.array([last["posterior"]["mean"]["x"], last["posterior"]["mean"]["y"]])
    cov = np.asarray(last["posterior"]["covariance"])[:2, :2]
    d = ring - mean
    maha = np.sqrt(np.einsum("ni,ij,nj->n", d, np.linalg.inv(cov), d))
    px = 1.0 / 2.0 ** page.evaluate("credloc.state.map.getZoom()")
    tol = 1.5 * px / math.sqrt(np.linalg.eigvalsh(cov)[0])
    assert np.all(np.abs(maha - math.sqrt(-2 * math.log(0.05))) <= tol)
    # the NIS plot is the history's NIS, the gate the updates' chi-square threshold
    nis = page.evaluate("credloc.nisData")
    entries = httpx.get(f"{server.base}/v1/sessions/{sid}/history").json()["entries"]
    assert nis[1] == [e["nis"] for e in entries if e["nis"] is not None]
    assert len(set(nis[2])) == 1 and nis[2][0] > 0
    watch.close(doc)
