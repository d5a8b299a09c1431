"""A read-only summary of an error-model store for clients: the versions with their
self-check calibration and warnings, and per version the reliability curves and the
Gaussian sigma_c bounds by n_kpm bin. The admin routes stay for admin actions."""

from __future__ import annotations

import json
import math
from typing import Any

from app.domain.error_model.base import POOLED
from app.domain.error_model.traversal import TraversalErrorModel
from app.domain.errors import CredlocError
from app.storage.model_versions import ErrorModelStore


class UnknownVersion(CredlocError):
    code = "unknown_version"


def finite(x: Any) -> Any:
    """JSON with non-finite floats (the self-check writes Infinity) as null."""
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {str(k): finite(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [finite(v) for v in x]
    return x


def _model_calibration(d: dict[str, Any] | None) -> dict[str, Any] | None:
    if d is None:
        return None
    return {"ece": d.get("ece"), "ece_tie_aware": d.get("ece_tie_aware"),
            "coverage": d.get("coverage", {})}  # fmt: skip


def _calibration(cal: dict[str, Any] | None) -> dict[str, Any] | None:
    if not cal:
        return None
    per = {
        t: {"condition": v.get("condition"), "n": int(v.get("n", 0)),
            "gaussian": _model_calibration(v.get("gaussian")),
            "gmm": _model_calibration(v.get("gmm"))}
        for t, v in cal.get("per_traversal", {}).items()
    }  # fmt: skip
    return {"method": cal.get("method"), "per_traversal": per,
            "warnings": cal.get("warnings", [])}  # fmt: skip


def version_summary(store: ErrorModelStore, version: str) -> dict[str, Any]:
    meta = store.meta(version)
    return finite({
        "version": version, "created_at": meta.get("created_at"),
        "traversals": list(meta.get("traversals", [])), "n_records": meta.get("n_records"),
        "build_seconds": meta.get("build_seconds"),
        "calibration": _calibration(meta.get("calibration")),
    })  # fmt: skip


def summary(store: ErrorModelStore, served: str | None) -> dict[str, Any]:
    """Every committed version, newest first, and which one CURRENT names / is served."""
    versions = [version_summary(store, v) for v in reversed(store.versions())]
    return {"current": store.current(), "served": served, "versions": versions}


def _curves(store: ErrorModelStore, version: str) -> dict[str, Any]:
    path = store.path(version) / "calibration.json"
    if not path.is_file():
        return {}
    raw = json.loads(path.read_text())
    out = {}
    for t, v in raw.items():
        row: dict[str, Any] = {"condition": v.get("condition"), "n": int(v.get("n", 0))}
        for kind in ("gaussian", "gmm"):
            m = v.get(kind)
            row[kind] = None if m is None else {
                "levels": m["curve"]["levels"], "observed": m["curve"]["observed"],
                "ece": m.get("ece"), "ece_ci": m.get("ece_ci"),
            }  # fmt: skip
        out[t] = row
    return finite(out)


def _bounds(model: TraversalErrorModel) -> dict[str, Any]:
    g = model.gaussian
    cells = g.cells[POOLED] if POOLED in g.cells else next(iter(g.cells.values()))
    levels = [str(c) for c in g.levels.tolist()]
    bins = [
        {"index": b, "n_kpm_range": list(g.binning.edges(b)), "n_samples": int(c.n_samples),
         "n_effective": float(c.n_effective),
         "bounds_m": dict(zip(levels, c.bounds.tolist(), strict=True))}
        for b, c in enumerate(cells)
    ]  # fmt: skip
    return finite({"condition": model.data.get("condition"),
                   "n_records": model.data.get("n_records"), "bins": bins})  # fmt: skip


def detail(
    store: ErrorModelStore, version: str, served: str | None,
    loaded: dict[str, TraversalErrorModel] | None = None,
) -> dict[str, Any]:  # fmt: skip
    """One version: its summary, reliability curves and per-traversal bounds by bin.

    ``loaded``: the served set's models (so the served version is not read again)."""
    if version not in store.versions():
        raise UnknownVersion(f"no error-model version {version!r}")
    summ = version_summary(store, version)
    models = loaded or {
        t: TraversalErrorModel.from_dict(store.read_json(version, f"{t}.json"))
        for t in summ["traversals"]
    }
    return {
        "version": version, "summary": summ, "served": version == served,
        "reliability": _curves(store, version),
        "bounds": {t: _bounds(m) for t, m in models.items()},
    }  # fmt: skip
