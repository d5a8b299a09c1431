"""Benchmark of the sensor error models: fit time, query latency and held-out calibration.

Synthetic cross-validation records (``error_model.synthetic``): T traversals in
sunny / night / snow conditions, every ordered pair, N records per pair. Prints
markdown tables; ``--plot`` also writes a reliability diagram to bench/out/.

Run: ``.venv/bin/python bench/error_model.py [--traversals 9] [--per-pair 1500]``.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from app.domain.calibration.metrics import (
    coverage_at,
    expected_calibration_error,
    observed_confidence,
    sharpness,
)
from app.domain.calibration.plots import ece_table_markdown, reliability_diagram
from app.domain.error_model.config import ErrorModelConfig
from app.domain.error_model.evaluate import score_records
from app.domain.error_model.fit import fit_error_models
from app.domain.error_model.gmm import GmmConfig
from app.domain.error_model.groups import CROSS_CONDITION, SAME_CONDITION
from app.domain.error_model.records import ErrorRecords
from app.domain.error_model.synthetic import synthetic_records
from app.domain.error_model.traversal import TraversalErrorModel

CONDITIONS = ("sunny", "night", "snow")


def traversals(n: int) -> dict[str, str]:
    return {f"t{i}_{CONDITIONS[i % 3]}": CONDITIONS[i % 3] for i in range(n)}


def time_fit(
    records: ErrorRecords, config: ErrorModelConfig
) -> tuple[dict[str, TraversalErrorModel], float]:
    t0 = time.perf_counter()
    models = fit_error_models(records, config, fitted_at="bench")
    return models, time.perf_counter() - t0


def predict_latency(
    models: dict[str, TraversalErrorModel], kind: str, n: int, seed: int = 0
) -> tuple[float, float]:
    rng = np.random.default_rng(seed)
    names = list(models)
    groups = [None, SAME_CONDITION, CROSS_CONDITION]
    queries = [
        (
            models[names[rng.integers(len(names))]],
            float(rng.integers(0, 1500)),
            float(rng.uniform(-np.pi, np.pi)),
            groups[i % 3],
        )
        for i in range(n)
    ]
    for m, k, h, g in queries[:200]:  # warm-up
        m.predict(k, h, kind=kind, radius=5.0, group=g)
    samples = np.empty(n)
    for i, (m, k, h, g) in enumerate(queries):
        t0 = time.perf_counter_ns()
        m.predict(k, h, kind=kind, radius=5.0, group=g)
        samples[i] = (time.perf_counter_ns() - t0) / 1e3
    return float(np.median(samples)), float(np.percentile(samples, 95))


def calibration_rows(
    models: dict[str, TraversalErrorModel], test: ErrorRecords
) -> tuple[dict, dict, list[str]]:
    """ECE per query condition for each variant, plus reliability curves and a detail table."""
    variants = {
        "Gaussian": ("gaussian", None),
        "GMM (raw HDR)": ("gmm", "raw"),
        "GMM (conformal HDR)": ("gmm", "conformal"),
    }
    ok = test.only_ok()
    ece: dict[str, dict[str, float]] = {}
    curves: dict[str, dict] = {}
    detail = [
        "| variant | condition | ECE | tie-aware ECE | cov@0.68 | cov@0.95 | cov@0.997 | r@0.68 (m) | r@0.95 (m) |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for name, (kind, mode) in variants.items():
        scores = score_records(models, test, kind=kind, hdr_mode=mode)
        ece[name], curves[name] = {}, {}
        for cond in CONDITIONS:
            s = scores.subset(ok.query_condition == cond)
            ece[name][cond] = expected_calibration_error(s)
            curves[name][cond] = (s.levels, observed_confidence(s))
            cov, sh = coverage_at(s), sharpness(s)
            detail.append(
                f"| {name} | {cond} | {100 * ece[name][cond]:.2f}% | {100 * expected_calibration_error(s, tie_aware=True):.2f}% "
                f"| {cov[0.68]:.3f} | {cov[0.95]:.3f} | {cov[0.997]:.3f} | {sh[0.68]:.2f} | {sh[0.95]:.1f} |"
            )
    return ece, curves, detail


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--traversals", type=int, default=9)
    ap.add_argument("--per-pair", type=int, default=1500)
    ap.add_argument("--queries", type=int, default=5000)
    ap.add_argument(
        "--plot", action="store_true", help="write bench/out/error_model_reliability.png"
    )
    args = ap.parse_args()

    trav = traversals(args.traversals)
    train = synthetic_records(np.random.default_rng(0), trav, args.per_pair)
    test = synthetic_records(np.random.default_rng(1), trav, max(args.per_pair // 3, 100))
    print(
        f"{len(trav)} traversals x {len(trav) - 1} others x {args.per_pair} records = {len(train)} records\n"
    )

    rows = ["| configuration | fit time (s) |", "|---|---:|"]
    _, t = time_fit(train, ErrorModelConfig(gmm=None))
    rows.append(f"| Gaussian only, pair_kind groups | {t:.2f} |")
    models, t = time_fit(train, ErrorModelConfig())
    rows.append(f"| Gaussian + GMM (K=3), pair_kind groups | {t:.2f} |")
    _, t = time_fit(train, ErrorModelConfig(gmm=GmmConfig(select="bic")))
    rows.append(f"| Gaussian + GMM (BIC 1..3), pair_kind groups | {t:.2f} |")
    print("\n".join(rows) + "\n")

    rows = ["| predict | median (µs) | p95 (µs) |", "|---|---:|---:|"]
    for kind in ("gaussian", "gmm"):
        med, p95 = predict_latency(models, kind, args.queries)
        rows.append(f"| {kind} (all 21 levels, P(r <= 5 m), group) | {med:.1f} | {p95:.1f} |")
    print("\n".join(rows) + "\n")

    ece, curves, detail = calibration_rows(models, test)
    print("Held-out calibration (fresh synthetic records, models of the db traversal):\n")
    print(ece_table_markdown(ece, list(CONDITIONS)))
    print("\n".join(detail))
    if args.plot:
        out = reliability_diagram(curves, Path("bench/out/error_model_reliability.png"), ece=ece)
        print(f"\nreliability diagram: {out}")


if __name__ == "__main__":
    main()
