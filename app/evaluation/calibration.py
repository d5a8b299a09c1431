"""The held-out calibration evaluation behind ``credloc evaluate calibration``.

Query traversals are held out of the map, the error models refitted on the rest
(``app/pipeline/modelbuild.py``'s held-out scoring, the same the build's self-check
uses), and each query's fixes scored as the service answers them: reliability curve,
ECE, coverage, sharpness. Each query's run is built from its pair runs against every
database traversal (the winner is the run with the most inliers), which also give
every fix its support flag (``app/pipeline/support.py``); extrapolated fixes are
scored with their widened regions, and ``extrapolated_fraction`` and the figures
without the widening are reported beside.
Over several query drives the report adds ``across_drives`` (``app/evaluation/
fleet.py``): pooled and per-drive figures per condition and over all drives, with the
perfect-model floor and, when asked for, the finite-map reference.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from app.domain.calibration.plots import reliability_diagram
from app.domain.error_model.config import ErrorModelConfig
from app.evaluation.fleet import across_drives, fleet_table_markdown
from app.pipeline.crossval import Progress
from app.pipeline.modelbuild import (
    Workspace,
    evaluate_heldout,
    heldout_scores,
    write_calibration_artifacts,
)
from app.services.served_models import KINDS
from app.storage.atomic import atomic_write_json
from app.storage.bundle import open_bundle


def evaluate_calibration(
    bundle_root: Path,
    queries: Sequence[str],
    config: ErrorModelConfig | None = None,
    out_dir: Path | None = None,
    progress: Progress | None = None,
    paper_literal: bool = True,
    pair_stride: int = 1,
    reference_draws: int = 0,
) -> dict[str, Any]:
    """``credloc evaluate calibration``: held-out queries, models refitted without them.

    ``reference_draws`` > 0 also computes the finite-map reference with that many
    redrawn maps (``app/evaluation/reference.py``; minutes per hundred draws).
    """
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
    _, runs = heldout_scores(ws, queries, database, config, progress, from_pairs=True)
    report = evaluate_heldout(ws, queries, database, config, runs=runs)
    if paper_literal:  # the same held-out queries scored with the paper's records
        readings = {
            "paper_literal": replace(config, fit_on="query", records="pairs"),
            "all_pairs": replace(config, fit_on="db", records="pairs"),
        }
        for name, cfg in readings.items():
            if cfg == config:
                continue
            other = evaluate_heldout(ws, queries, database, cfg, from_pairs=True)
            for q in queries:
                report[q][name] = {k: other[q][k] for k in KINDS if k in other[q]}
    conditions = {q: bundle.info(q).condition for q in queries}
    reference = None
    if reference_draws > 0:
        from app.evaluation.reference import finite_map_reference

        reference = finite_map_reference(ws, runs, database, config, conditions, reference_draws)
    across = across_drives(runs, conditions, config.grouping, reference)
    if out_dir is not None:
        title = f"{bundle.manifest.name}: held out {', '.join(queries)}"
        write_calibration_artifacts(report, Path(out_dir), title=title)
        _write_fleet_artifacts(across, Path(out_dir), bundle.manifest.name)
    report["across_drives"] = across
    if out_dir is not None:
        atomic_write_json(Path(out_dir) / "calibration.json", report)
    return report


def _write_fleet_artifacts(across: dict[str, Any], out_dir: Path, name: str) -> None:
    """The fleet rows: appended to calibration.md, pooled curves in reliability_fleet.png."""
    md = out_dir / "calibration.md"
    text = md.read_text() if md.is_file() else ""
    md.write_text(text + "\nAcross drives (pooled over each group's held-out drives):\n\n"
                  + fleet_table_markdown(across))  # fmt: skip
    kinds = {k for g in across.values() for k in g}
    curves = {
        ("Gaussian" if k == "gaussian" else "GMM"): {
            f"{g} ({f[k]['drives']} drives)": (
                np.array(f[k]["curve"]["levels"]),
                np.array(f[k]["curve"]["observed"]),
            )
            for g, f in across.items()
            if k in f
        }
        for k in KINDS
        if k in kinds
    }
    ece = {m: {c: across[c.split(" (")[0]][k]["ece"] for c in curves[m]}
           for m, k in zip(curves, [k for k in KINDS if k in kinds], strict=True)}  # fmt: skip
    reliability_diagram(curves, out_dir / "reliability_fleet.png",
                        title=f"{name}: pooled over held-out drives", ece=ece)  # fmt: skip
