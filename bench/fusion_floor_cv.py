"""Cross-validate the product's fusion floor (``FUSION_MIN_INLIERS``) over held-out folds.

Below the localizer's floor (``DEFAULT_MIN_INLIERS``, a single answer's) a frame is a
no-fix; from the fusion floor on, its best verified candidate is a fix for the filters
(and for the error models' records, so the bins of such n_kpm carry their wrong-place
rate). For each held-out query (BUNDLE:QUERY, one fold each) ``evaluate filters`` runs
in product mode at every floor of the grid; a fold's floor is the one with the lowest
sum of the two model methods' d_err (Gaussian+SPF, GMM+GSF) over the *other* folds.
d_err scores the same frames at every floor (from the first fix on; checked), whereas
the raw fixes' mean does not (it takes in the weak fixes), so the ratio to the fixes
would reward a floor for worse fixes: the score is d_err itself. The default is the
floor with the lowest score over all folds. Prints the grid and the choices
(markdown); ``--out`` writes them as JSON.

``--place-blocks N`` also leaves places out: the frames of each fold are cut into
blocks of N consecutive places, and for each (fold, block) the floor is chosen on the
frames of the *other* folds' *other* blocks (mean per-frame error of the two model
filters), then read on the held-out (fold, block) beside its fixes' mean there.

    .venv/bin/python bench/fusion_floor_cv.py BUNDLE:QUERY [BUNDLE:QUERY ...] \
        [--floors 24,22,20,18,16,14,12,10] [--place-blocks 30] [--out cv.json]

Gardens Point folds are the held-out copies ``bench/report_gardens_point.py`` builds
(``--work``/heldout_<traversal>); the first run matches the no-fix frames again (their
turned-down candidates, cached beside the pair runs), about 10 s per fold.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np

from app.domain.filters import PRODUCT_DEFAULTS
from app.evaluation.filters import (
    FilterEvaluation,
    evaluate_filters,
    filter_settings,
    frame_support,
    motion_preset_name,
    run_filter,
)
from app.services.localizer import DEFAULT_MIN_INLIERS

METHODS = ("baseline+spf", "gaussian+spf", "baseline+gsf", "gmm+gsf")
MODEL_METHODS = ("gaussian+spf", "gmm+gsf")


def fold_grid(bundle: Path, query: str, floors: list[int]) -> dict[str, Any]:
    """``evaluate filters`` (product mode) on one fold at every floor."""
    out: dict[str, Any] = {}
    for floor in floors:
        r = evaluate_filters(bundle, [query], fusion_floor=floor)[query]
        out[str(floor)] = {
            "fixes_m": r["measurement"]["mean_error_m"],
            "fix_rate": r["measurement"]["fix_rate"],
            "weak_fixes": r["measurement"]["weak_fixes"],
            "n_scored": r["gaussian+spf"]["n_scored"],
            **{m: {"d_err_m": r[m]["d_err_m"], "d_err_ci_m": r[m]["d_err_ci_m"],
                   "credibility": r[m]["credibility"],
                   "credibility_ci": r[m]["credibility_ci"]} for m in METHODS},
        }  # fmt: skip
        print(f"{query} floor {floor}: fixes {out[str(floor)]['fixes_m']:.3f}, "
              + ", ".join(f"{m} {r[m]['d_err_m']:.3f}" for m in METHODS), flush=True)  # fmt: skip
    return out


def frame_errors(bundle: Path, query: str, floor: int) -> dict[str, Any]:
    """Per frame, the two model filters' posterior error and the fix's (NaN: no fix or
    not scored), as ``evaluate filters`` runs them in product mode at ``floor``."""
    ev = FilterEvaluation.open(bundle, [query], fusion_floor=floor)
    run, est = ev.query(query)
    support = frame_support(ev.ws, run, ev.models, query, ev.database, list(est))
    cfg = filter_settings(run, False, None, None)
    centre = PRODUCT_DEFAULTS[motion_preset_name(run)].centre_mixture
    out: dict[str, Any] = {}
    for noise, gsf, name in ev.specs(query, run, est, cfg, MODEL_METHODS, support=support):
        r = run_filter(run, noise, cfg, gsf, name, centre_mixture=centre)
        out[name] = np.linalg.norm(r.mean_xy - run.true_xy, axis=1)
    fix = np.linalg.norm(run.fix_xy - run.true_xy, axis=1)
    out["fixes"] = np.where(run.ok, fix, np.nan)
    return out


def place_block_cv(folds: list[tuple[Path, str]], floors: list[int], size: int) -> dict[str, Any]:
    """Leave one (fold, block of ``size`` places) out; choose on the other folds' other
    blocks. A frame's place is its row (Gardens Point: one frame per place)."""
    errs = {q: {f: frame_errors(root, q, f) for f in floors} for root, q in folds}
    rows: list[dict[str, Any]] = []
    for q in errs:
        n = len(errs[q][floors[0]]["fixes"])
        for b in range(0, n, size):
            block = (b, b + size)
            others = [o for o in errs if o != q]

            def train(f: int, block: tuple[int, int] = block, others: list[str] = others) -> float:
                return sum(_mean_error(errs[o][f], block, inside=False) for o in others)

            best = min(floors, key=lambda f: (train(f), -f))
            e = errs[q][best]
            sel = slice(b, b + size)
            rows.append({"fold": q, "places": f"{b}-{min(b + size, n) - 1}", "floor": best,
                         **{m: float(np.nanmean(e[m][sel])) for m in MODEL_METHODS},
                         "at_24": {m: float(np.nanmean(errs[q][max(floors)][m][sel]))
                                   for m in MODEL_METHODS},
                         "fixes": float(np.nanmean(e["fixes"][sel]))})  # fmt: skip
    print(f"\n| held out | places | floor chosen on the other folds' other blocks | "
          f"Gaussian+SPF (m) | GMM+GSF (m) | fixes (m) | at floor {max(floors)}: "
          "Gaussian+SPF / GMM+GSF |")  # fmt: skip
    print("|---|---|---:|---:|---:|---:|---|")
    for r in rows:
        print(f"| {r['fold']} | {r['places']} | {r['floor']} | {r['gaussian+spf']:.2f} | "
              f"{r['gmm+gsf']:.2f} | {r['fixes']:.2f} | {r['at_24']['gaussian+spf']:.2f} / "
              f"{r['at_24']['gmm+gsf']:.2f} |")  # fmt: skip
    return {"blocks": rows}


def _mean_error(e: dict[str, Any], block: tuple[int, int], inside: bool) -> float:
    """The two model filters' mean per-frame error summed, over the frames inside (or
    outside) ``block`` (scored frames only)."""
    idx = np.arange(len(e["fixes"]))
    sel = ((idx >= block[0]) & (idx < block[1])) == inside
    return float(sum(np.nanmean(e[m][sel]) for m in MODEL_METHODS))


def score(grid: dict[str, Any], floor: int) -> float:
    return float(sum(grid[str(floor)][m]["d_err_m"] for m in MODEL_METHODS))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("folds", nargs="+", help="BUNDLE:QUERY")
    p.add_argument("--floors", default="24,22,20,18,16,14,12,10")
    p.add_argument("--place-blocks", type=int, default=0,
                   help="also leave blocks of this many places out (0: off)")  # fmt: skip
    p.add_argument("--out", type=Path)
    args = p.parse_args()
    floors = [int(f) for f in args.floors.split(",")]
    folds: dict[str, dict[str, Any]] = {}
    for spec in args.folds:
        root, q = spec.rsplit(":", 1)
        folds[q] = fold_grid(Path(root), q, floors)
        scored = {g["n_scored"] for g in folds[q].values()}
        if len(scored) > 1:
            raise SystemExit(f"{q}: d_err scores different frames at different floors {scored}")
    print("\n| held out | floor | weak fixes | fixes (m) | " + " | ".join(METHODS) + " |")
    print("|---|---:|---:|---:|" + "---|" * len(METHODS))
    for q, grid in folds.items():
        for f in floors:
            g = grid[str(f)]
            cells = [f"{g[m]['d_err_m']:.2f}; {100 * g[m]['credibility']['0.68']:.0f} / "
                     f"{100 * g[m]['credibility']['0.95']:.0f} / "
                     f"{100 * g[m]['credibility']['0.997']:.0f}" for m in METHODS]  # fmt: skip
            print(f"| {q} | {f}{' (localizer)' if f >= DEFAULT_MIN_INLIERS else ''} "
                  f"| {g['weak_fixes']} | {g['fixes_m']:.2f} | " + " | ".join(cells) + " |")  # fmt: skip
    choices = {}
    print("\n| held out | chosen on the other folds | Gaussian+SPF d_err (m) | GMM+GSF d_err (m) "
          "| fixes (m) | other folds' score by floor |")  # fmt: skip
    print("|---|---:|---:|---:|---:|---|")
    for held in folds:
        others = [g for q, g in folds.items() if q != held]
        scores = {f: sum(score(g, f) for g in others) for f in floors}
        best = min(floors, key=lambda f: (scores[f], -f))  # a tie keeps the higher floor
        choices[held] = best
        g = folds[held][str(best)]
        print(f"| {held} | {best} | {g['gaussian+spf']['d_err_m']:.2f} | "
              f"{g['gmm+gsf']['d_err_m']:.2f} | {g['fixes_m']:.2f} | "
              + ", ".join(f"{f}: {s:.3f}" for f, s in scores.items()) + " |")  # fmt: skip
    total = {f: sum(score(g, f) for g in folds.values()) for f in floors}
    default = min(floors, key=lambda f: (total[f], -f))
    print(f"\ndefault (lowest score over all folds): {default}; "
          + ", ".join(f"{f}: {s:.3f}" for f, s in total.items()))  # fmt: skip
    blocks: dict[str, Any] = {}
    if args.place_blocks > 0:
        specs = [(Path(s.rsplit(":", 1)[0]), s.rsplit(":", 1)[1]) for s in args.folds]
        blocks = place_block_cv(specs, floors, args.place_blocks)
    if args.out is not None:
        args.out.write_text(json.dumps({"folds": folds, "choices": choices, "default": default,
                                        "total": total, **blocks}, indent=1))  # fmt: skip


if __name__ == "__main__":
    main()
