"""Prometheus metrics: one registry per app (tests build many apps in one process)."""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Mapping
from typing import Any

from fastapi import FastAPI, Response
from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, generate_latest
from prometheus_client.exposition import CONTENT_TYPE_LATEST
from starlette.types import ASGIApp, Message, Receive, Scope, Send

STAGES = ("decode", "extract", "retrieve", "read", "match", "verify", "uncertainty", "filter")
_LATENCY_BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.075, 0.1, 0.15, 0.25, 0.5, 1, 2.5, 5)
SUPPORT_WINDOW = 500  # fixes behind the extrapolated-fraction gauge
_NKPM_BUCKETS = (5, 10, 15, 20, 30, 50, 75, 100, 150, 200, 300, 400, 600, 800, 1000)


class Metrics:
    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        self._probes_seen = 0
        self.started = time.monotonic()  # for the JSON summary's uptime
        r = self.registry
        self.requests = Counter(
            "credloc_requests_total", "HTTP requests", ["route", "method", "status"], registry=r
        )
        self.latency = Histogram(
            "credloc_request_seconds",
            "HTTP latency by route",
            ["route"],
            buckets=_LATENCY_BUCKETS,
            registry=r,
        )
        self.stage = Histogram(
            "credloc_stage_seconds",
            "pipeline stage latency",
            ["stage"],
            buckets=_LATENCY_BUCKETS,
            registry=r,
        )
        self.n_kpm = Histogram(
            "credloc_n_kpm",
            "verified keypoint matches of the winning candidate",
            buckets=_NKPM_BUCKETS,
            registry=r,
        )
        self.localizations = Counter(
            "credloc_localizations_total",
            "localization outcomes (ok / no_fix)",
            ["status"],
            registry=r,
        )
        self.support = Counter(
            "credloc_fix_support_total",
            "fixes by support flag (supported / extrapolated: a kind the map has not seen); "
            "the rate of extrapolated fixes is rate(...{status='extrapolated'}) / rate(...)",
            ["status"],
            registry=r,
        )
        self.extrapolated_recent = Gauge(
            "credloc_extrapolated_fraction",
            f"share of the last {SUPPORT_WINDOW} fixes flagged extrapolated",
            registry=r,
        )
        self._recent: deque[bool] = deque(maxlen=SUPPORT_WINDOW)
        self.sessions = Gauge("credloc_live_sessions", "sessions in the session store", registry=r)
        self.feature_cache = Gauge(
            "credloc_feature_cache",
            "map-feature cache of the served localizer: hits and misses since it was built, "
            "entries, bytes and max_bytes (CREDLOC_LOCALIZER__FEATURE_CACHE_MB)",
            ["kind"],
            registry=r,
        )
        self.ws_overflow = Counter(
            "credloc_ws_overflow_total",
            "WebSocket frames refused because the queue was full",
            registry=r,
        )
        self.ws_frames = Counter(
            "credloc_ws_frames_total",
            "WebSocket frames answered, by reply type (posterior, error, overflow)",
            ["reply"],
            registry=r,
        )
        self.store_errors = Counter(
            "credloc_session_store_errors_total",
            "session-store failures answered 503 (outcome not_applied / unknown) or met by a "
            "readiness or session-count probe (probe)",
            ["outcome"],
            registry=r,
        )
        self.idempotent_replays = Counter(
            "credloc_idempotent_replays_total",
            "session updates re-sent with an applied Idempotency-Key, answered from the store",
            registry=r,
        )

    def observe_store_error(self, exc: Exception) -> None:
        detail = getattr(exc, "detail", None)
        outcome = detail.get("outcome", "not_applied") if isinstance(detail, dict) else "probe"
        self.store_errors.labels(outcome).inc()

    def observe_stages(self, timings_ms: Mapping[str, float]) -> None:
        for stage, ms in timings_ms.items():
            if stage in STAGES:
                self.stage.labels(stage).observe(ms / 1000.0)

    def observe_localization(self, status: str, n_kpm: int | None) -> None:
        self.localizations.labels(status).inc()
        if n_kpm is not None:
            self.n_kpm.observe(n_kpm)

    def observe_located(self, located: Any) -> None:
        """Stage timings, status and n_kpm of one localised image (any route)."""
        self.observe_stages(located.timings_ms)
        winner = located.result.winner
        self.observe_localization(located.result.status, winner.n_kpm if winner else None)
        support = getattr(located, "support", None)
        if support is not None:  # also a fix withheld as a no-fix (on_extrapolated=no_fix)
            self.observe_support(support.status)

    def observe_support(self, status: str) -> None:
        self.support.labels(status).inc()
        self._recent.append(status == "extrapolated")
        self.extrapolated_recent.set(sum(self._recent) / len(self._recent))

    def render(
        self, live_sessions: int | None, feature_cache: Any = None, probe_failures: int = 0
    ) -> Response:
        if live_sessions is not None:
            self.sessions.set(live_sessions)
        if feature_cache is not None:  # a storage.features.CacheStats
            for kind in ("hits", "misses", "entries", "bytes", "max_bytes"):
                self.feature_cache.labels(kind).set(getattr(feature_cache, kind))
        if probe_failures > self._probes_seen:  # the session service counts them
            self.store_errors.labels("probe").inc(probe_failures - self._probes_seen)
            self._probes_seen = probe_failures
        return Response(generate_latest(self.registry), media_type=CONTENT_TYPE_LATEST)


def install_metrics(app: FastAPI, metrics: Metrics) -> None:
    app.add_middleware(MetricsMiddleware, metrics=metrics)


class MetricsMiddleware:
    """Counts and times every HTTP request by route template, method and status.

    Pure ASGI (not ``@app.middleware``, whose per-request task group and streams cost
    about a tenth of a fix's CPU): the status is read from the response start, the route
    from the scope the router filled in; an exception escaping the app counts as 500.
    """

    def __init__(self, app: ASGIApp, metrics: Metrics) -> None:
        self.app, self.metrics = app, metrics

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        t0 = time.perf_counter()
        status = 500

        async def send_status(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = message["status"]
            await send(message)

        try:
            await self.app(scope, receive, send_status)
        finally:
            path = getattr(scope.get("route"), "path", "unmatched")
            self.metrics.requests.labels(path, scope["method"], str(status)).inc()
            self.metrics.latency.labels(path).observe(time.perf_counter() - t0)
