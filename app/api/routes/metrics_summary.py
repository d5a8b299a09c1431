"""``/metrics`` as JSON for dashboards (the console's Health page): the same registry,
counters as totals and histograms as count, sum and bucket quantiles."""

from __future__ import annotations

import math
import time
from typing import Any

from fastapi import APIRouter, Request
from starlette.concurrency import run_in_threadpool

from app.api.query_params import QueryCheckedRoute
from app.api.replies import MetricsSummaryOut

router = APIRouter(tags=["health"], route_class=QueryCheckedRoute)


def bucket_quantile(q: float, buckets: list[tuple[float, float]]) -> float | None:
    """Prometheus' ``histogram_quantile``: linear within the bucket holding rank q * n.

    ``buckets``: (upper bound, cumulative count), ascending, ending with +Inf."""
    if not buckets or buckets[-1][1] <= 0:
        return None
    rank, prev_le, prev_n = q * buckets[-1][1], 0.0, 0.0
    for le, n in buckets:
        if n >= rank:
            if math.isinf(le):
                return prev_le  # the highest finite bound, as Prometheus answers
            return prev_le + (le - prev_le) * (rank - prev_n) / max(n - prev_n, 1e-12)
        prev_le, prev_n = le, n
    return prev_le


def _histograms(family: Any, label: str) -> list[dict[str, Any]]:
    by: dict[str, dict[str, Any]] = {}
    for s in family.samples:
        key = s.labels.get(label, "")
        h = by.setdefault(key, {"name": key, "count": 0.0, "sum_seconds": 0.0, "buckets": []})
        if s.name.endswith("_bucket"):
            h["buckets"].append((float(s.labels["le"]), float(s.value)))
        elif s.name.endswith("_count"):
            h["count"] = float(s.value)
        elif s.name.endswith("_sum"):
            h["sum_seconds"] = float(s.value)
    out = []
    for h in by.values():
        b = sorted(h.pop("buckets"))
        out.append({**h, "p50_seconds": bucket_quantile(0.5, b),
                    "p95_seconds": bucket_quantile(0.95, b)})  # fmt: skip
    return sorted(out, key=lambda h: h["name"])


def summarize(metrics: Any, live_sessions: int | None) -> dict[str, Any]:
    fams = {f.name: f for f in metrics.registry.collect()}
    req = [
        {"route": s.labels["route"], "method": s.labels["method"], "status": s.labels["status"],
         "count": float(s.value)}
        for s in fams["credloc_requests"].samples if s.name == "credloc_requests_total"
    ]  # fmt: skip
    loc = {s.labels["status"]: float(s.value) for s in fams["credloc_localizations"].samples
           if s.name == "credloc_localizations_total"}  # fmt: skip
    ws = sum(float(s.value) for s in fams["credloc_ws_overflow"].samples
             if s.name == "credloc_ws_overflow_total")  # fmt: skip
    return {
        "uptime_seconds": time.monotonic() - metrics.started,
        "requests": sorted(req, key=lambda r: (r["route"], r["method"], r["status"])),
        "request_latency": _histograms(fams["credloc_request_seconds"], "route"),
        "stage_latency": _histograms(fams["credloc_stage_seconds"], "stage"),
        "localizations": loc,
        "live_sessions": None if live_sessions is None else float(live_sessions),
        "ws_overflow": ws,
    }


@router.get("/v1/metrics/summary", response_model=MetricsSummaryOut)
async def metrics_summary(request: Request) -> Any:
    """The Prometheus registry of this replica as JSON (totals since start, bucket quantiles)."""
    sessions = getattr(request.app.state, "sessions", None)
    live = await run_in_threadpool(sessions.count) if sessions is not None else None
    return summarize(request.app.state.metrics, live)
