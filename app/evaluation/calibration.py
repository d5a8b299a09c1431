"""The held-out calibration evaluation behind ``credloc evaluate calibration``.

Query traversals are held out of the map, the error models refitted on the rest
(``app/pipeline/modelbuild.py``'s held-out scoring, the same the build's self-check
uses), and each query's fixes scored: reliability curve, ECE, coverage, sharpness.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

from app.domain.error_model.config import ErrorModelConfig
from app.pipeline.crossval import Progress
from app.pipeline.modelbuild import Workspace, evaluate_heldout, write_calibration_artifacts
from app.services.served_models import KINDS
from app.storage.bundle import open_bundle


def evaluate_calibration(
    bundle_root: Path,
    queries: Sequence[str],
    config: ErrorModelConfig | None = None,
    out_dir: Path | None = None,
    progress: Progress | None = None,
    paper_literal: bool = True,
    pair_stride: int = 1,
) -> dict[str, Any]:
    """``credloc evaluate calibration``: held-out queries, models refitted without them."""
    bundle = open_bundle(bundle_root, require=("features", "index"))
    unknown = [q for q in queries if q not in bundle.traversal_names()]
    if unknown:
        raise KeyError(f"unknown query traversals {unknown}; bundle has {bundle.traversal_names()}")
    database = [t for t in bundle.traversal_names("database") if t not in queries]
    if len(database) < 2:
        raise ValueError(
            "need at least two database traversals besides the queries to fit error models"
        )
    config = config or ErrorModelConfig()
    ws = Workspace.open(bundle, list(database) + list(queries), stride=pair_stride)
    report = evaluate_heldout(ws, queries, database, config, progress)
    if paper_literal:  # the same held-out queries scored with the paper's records
        readings = {
            "paper_literal": replace(config, fit_on="query", records="pairs"),
            "all_pairs": replace(config, fit_on="db", records="pairs"),
        }
        for name, cfg in readings.items():
            if cfg == config:
                continue
            other = evaluate_heldout(ws, queries, database, cfg)
            for q in queries:
                report[q][name] = {k: other[q][k] for k in KINDS if k in other[q]}
    if out_dir is not None:
        write_calibration_artifacts(
            report, Path(out_dir), title=f"{bundle.manifest.name}: held out {', '.join(queries)}"
        )
    return report
