"""How low a held-out traversal's ECE can go when its fixes share one offset.

A fix's error against one map traversal is mostly a per-pair offset (lane and map
misalignment of the two traversals) plus per-frame scatter. A held-out query
traversal draws *one* offset, so even a model that knows the exact distribution of
offsets and scatter (but not which offset this traversal has) scores a non-zero ECE
on it. This script estimates that floor from a bundle's cached cross-validation
records (no matching):

- pairs: each (query traversal, winning database traversal) with at least
  ``--min-frames`` fixes; offset o_p = median ego-frame error, residuals r = delta - o_p;
- oracle for pair p: the radial bounds of ``o + r`` with o drawn from the *other*
  pairs' offsets and r from the other pairs' residuals (both exactly as observed);
- its ECE on pair p's own errors, over the ECE grid 0.05 ... 0.95; a second oracle
  also knows pair p's own scatter exactly (only its offset is unknown).

The mean over pairs is what an exact model of the offset population scores per
held-out traversal; compare it with the ECE targets. ``--queries`` also scores the
held-out query traversals' runs (built from their cached pair runs) against the
oracle of all training pairs.

    .venv/bin/python bench/calibration_floor.py /work/runs/paper700 --queries q_sunny,q_night,q_snow
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import numpy.typing as npt

from app.domain.calibration.metrics import ECE_LEVELS
from app.domain.error_model.records import ErrorRecords
from app.pipeline.modelbuild import Workspace
from app.storage.bundle import open_bundle

LEVELS = np.asarray(ECE_LEVELS)


def pair_errors(records: ErrorRecords, min_frames: int) -> dict[tuple[str, str], npt.NDArray]:
    ok = records.only_ok()
    out: dict[tuple[str, str], npt.NDArray] = {}
    for q in np.unique(ok.query_traversal):
        for m in np.unique(ok.db_traversal[ok.query_traversal == q]):
            rows = (ok.query_traversal == q) & (ok.db_traversal == m)
            if rows.sum() >= min_frames:
                out[(str(q), str(m))] = ok.err_ego[rows]
    return out


def oracle_bounds(
    offsets_from: list[npt.NDArray], residuals_from: list[npt.NDArray],
    rng: np.random.Generator, draws: int,
) -> npt.NDArray[np.float64]:  # fmt: skip
    """Radial quantiles at LEVELS of offset + residual: offsets (pair medians) resampled
    from ``offsets_from``, residuals from ``residuals_from``."""
    offsets = np.array([np.median(e, axis=0) for e in offsets_from])
    residuals = np.concatenate([e - np.median(e, axis=0) for e in residuals_from])
    sample = offsets[rng.integers(len(offsets), size=draws)]
    sample = sample + residuals[rng.integers(len(residuals), size=draws)]
    return np.quantile(np.linalg.norm(sample, axis=1), LEVELS)


def ece(errors: npt.NDArray, bounds: npt.NDArray) -> float:
    inside = np.linalg.norm(errors, axis=1)[:, None] <= bounds[None, :]
    return float(np.mean(np.abs(inside.mean(axis=0) - LEVELS)))


def gaussian_expectation(
    pairs: list[npt.NDArray], rng: np.random.Generator, draws: int, worlds: int = 400
) -> tuple[npt.NDArray, npt.NDArray, npt.NDArray]:
    """Between-pair covariance S (of the pair offsets), within-pair covariance W (of the
    residuals, frames pooled, the 5 % largest - fixes at a wrong place - left out), and
    the ECE of the exact predictive N(0, S + W) on ``worlds`` simulated held-out
    traversals of 700 fixes, each with one offset ~ N(0, S): the ECE one held-out
    traversal is expected to show under a perfect Gaussian model."""
    offsets = np.array([np.median(e, axis=0) for e in pairs])
    S = offsets.T @ offsets / len(offsets)
    resid = np.concatenate([e - np.median(e, axis=0) for e in pairs])
    norm = np.linalg.norm(resid, axis=1)
    W = np.cov(resid[norm <= np.quantile(norm, 0.95)].T)
    Ls, Lw = np.linalg.cholesky(S + 1e-9 * np.eye(2)), np.linalg.cholesky(W)
    pop = rng.normal(size=(draws, 2)) @ Ls.T + rng.normal(size=(draws, 2)) @ Lw.T
    bounds = np.quantile(np.linalg.norm(pop, axis=1), LEVELS)
    values = [
        ece(Ls @ rng.normal(size=2) + rng.normal(size=(700, 2)) @ Lw.T, bounds)
        for _ in range(worlds)
    ]  # fmt: skip
    return S, W, np.quantile(values, [0.1, 0.5, 0.9])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("bundle", type=Path)
    p.add_argument("--queries", default="", help="held-out query traversals to score too")
    p.add_argument("--records", default="winners", choices=("winners", "pairs"))
    p.add_argument("--min-frames", type=int, default=50)
    p.add_argument("--draws", type=int, default=200_000)
    p.add_argument(
        "--max-offset",
        type=float,
        default=None,
        help="leave out pairs whose offset exceeds this (m), e.g. across lanes",
    )
    args = p.parse_args()
    queries = [q for q in args.queries.split(",") if q]
    bundle = open_bundle(args.bundle, require=("features", "index"))
    database = [t for t in bundle.traversal_names("database") if t not in queries]
    ws = Workspace.open(bundle, database + queries)
    pairs = pair_errors(ws.pair_records(database, source=args.records), args.min_frames)
    if args.max_offset is not None:
        pairs = {k: e for k, e in pairs.items()
                 if np.linalg.norm(np.median(e, axis=0)) <= args.max_offset}  # fmt: skip
    if len(pairs) < 2:
        raise SystemExit(f"need at least 2 pairs with >= {args.min_frames} fixes, got {len(pairs)}")
    rng = np.random.default_rng(0)
    keys = list(pairs)
    print("| pair (query -> matched) | fixes | offset (m) | residual rms (m) "
          "| oracle ECE %, own scatter | oracle ECE %, pooled |")  # fmt: skip
    print("|---|---:|---:|---:|---:|---:|")
    own_eces, pooled_eces = [], []
    for k in keys:
        others = [pairs[j] for j in keys if j != k]
        e = pairs[k]
        o = np.median(e, axis=0)
        own_eces.append(ece(e, oracle_bounds(others, [e], rng, args.draws)))
        pooled_eces.append(ece(e, oracle_bounds(others, others, rng, args.draws)))
        rms = float(np.sqrt(np.mean(np.sum((e - o) ** 2, axis=1))))
        print(f"| {k[0]} -> {k[1]} | {len(e)} | {np.linalg.norm(o):.2f} | {rms:.2f} "
              f"| {100 * own_eces[-1]:.1f} | {100 * pooled_eces[-1]:.1f} |")  # fmt: skip
    print(f"\npairs {len(keys)}")
    for name, v in (("own scatter", own_eces), ("pooled", pooled_eces)):
        print(f"oracle ECE ({name}) over pairs: mean {100 * np.mean(v):.1f} %, "
              f"median {100 * np.median(v):.1f} %, max {100 * np.max(v):.1f} %")  # fmt: skip
    S, W, q = gaussian_expectation(list(pairs.values()), rng, args.draws)
    print(f"\nGaussian idealisation: offsets S = {np.round(S, 3).tolist()}, scatter W = "
          f"{np.round(W, 3).tolist()} (m^2); a perfect model's ECE on one held-out traversal: "
          f"median {100 * q[1]:.1f} %, 10-90 % range {100 * q[0]:.1f}-{100 * q[2]:.1f} %")  # fmt: skip
    if queries:
        train = list(pairs.values())
        pooled = oracle_bounds(train, train, rng, args.draws)
        print("\n| held-out query | fixes | oracle ECE %, own scatter | oracle ECE %, pooled |")
        print("|---|---:|---:|---:|")
        for q in queries:
            e = ws.heldout_records(q, database, None, from_pairs=True).only_ok().err_ego
            own = ece(e, oracle_bounds(train, [e], rng, args.draws))
            print(f"| {q} | {len(e)} | {100 * own:.1f} | {100 * ece(e, pooled):.1f} |")


if __name__ == "__main__":
    main()
