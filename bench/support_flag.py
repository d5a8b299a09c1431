"""Does the support flag fire where the map lacks the fix's kind, and only there?

For each level of the disagreement test (``--levels``) this prints, from the cached pair
runs (nothing is matched again):

- the **self-check folds**: each database traversal held out, models refitted on the
  rest; the share of its fixes flagged extrapolated, its coverage at 0.95 with and
  without the widening, and the flagged fixes' median 95 % bound widened / unwidened;
  whether the rest still holds a traversal of its lane and condition (the simulator's
  recorded lateral offsets: ground truth, used for this table only, never by the flag);
- the **held-out drives** (``--queries``): the same with the models fitted on the whole
  database (each of them has its lane and condition in the map).

The flag has two parameters: the votes' level (``--levels``) and the inlier cue's alpha
(``--alphas``, its false-flag rate where the map has the kind). Both are chosen here
over the folds, never on the held-out drives: the targets are >= 80 % flagged where no
partner is left and <= 10 % where one is. Several ``--alphas`` (or ``--levels``) print a
leave-one-fold-out choice: for each fold, the value the other eight choose (the largest
mean flagged over their no-partner folds with at most 10 % on every partner fold, the
smaller value on a tie) and the fold's own flag rate at it.

    .venv/bin/python bench/support_flag.py /work/data/issue15/fleet --queries fleet_sunny_01,...
"""

from __future__ import annotations

import argparse
import itertools
import json
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from app.domain.error_model.config import ErrorModelConfig
from app.domain.error_model.evaluate import score_records
from app.domain.error_model.support import DEFAULT_INLIER_ALPHA, DEFAULT_SUPPORT_LEVEL
from app.pipeline.modelbuild import Workspace, fit_condition_classifier, fit_models
from app.pipeline.support import run_support, served_scores
from app.storage.bundle import MapBundle, open_bundle

I95 = 0.95


def has_partner(bundle: MapBundle, held: str, rest: Sequence[str]) -> bool | None:
    """Whether ``rest`` holds a traversal of ``held``'s condition and lane side."""
    lat = bundle.manifest.source.get("lateral_offset_m") or {}
    if held not in lat:
        return None
    side = np.sign(lat[held])
    cond = bundle.info(held).condition
    return any(bundle.info(t).condition == cond and np.sign(lat.get(t, 0)) == side for t in rest)


_FITS: dict[tuple[str, ...], tuple[Any, Any]] = {}


def _fitted(ws: Workspace, rest: tuple[str, ...], config: ErrorModelConfig) -> tuple[Any, Any]:
    """Models and condition classifier fitted on ``rest`` (once: the drives share them)."""
    if rest not in _FITS:
        models = fit_models(ws.pair_records(rest, source=config.records), config, rest,
                            pairs=ws.pair_records(rest, source="pairs"))  # fmt: skip
        _FITS[rest] = (models, fit_condition_classifier(ws.bundle, rest, ws.cache_dir))
    return _FITS[rest]


def fold_row(
    ws: Workspace,
    held: str,
    rest: Sequence[str],
    config: ErrorModelConfig,
    levels: Sequence[float],
    alphas: Sequence[float | None] = (DEFAULT_INLIER_ALPHA,),
) -> list[dict[str, Any]]:
    models, clf = _fitted(ws, tuple(rest), config)
    recs = ws.heldout_records(held, rest, clf, from_pairs=True)
    pairs = ws.pair_runs(held, rest)
    out = []
    for level, alpha in itertools.product(levels, alphas):
        sup = run_support(models, pairs, ws.conditions, recs.query_condition.tolist(), level,
                          alpha)  # fmt: skip
        flags = sup.extrapolated
        row: dict[str, Any] = {"traversal": held, "level": level, "alpha": alpha,
                               "n": int(flags.size), "flagged": sup.extrapolated_fraction,
                               "partner": has_partner(ws.bundle, held, rest)}  # fmt: skip
        for kind in ("gaussian", "gmm"):
            base = score_records(models, recs, kind=kind)
            served = served_scores(models, recs, base, sup, kind)
            i = int(np.flatnonzero(np.isclose(base.levels, I95))[0])
            row[kind] = {
                "cov95": float(served.inside[:, i].mean() + served.tie[:, i].mean()),
                "cov95_unwidened": float(base.inside[:, i].mean() + base.tie[:, i].mean()),
                "bound_flagged": float(np.median(served.radius[flags, i])) if flags.any() else None,
                "bound_flagged_unwidened": (
                    float(np.median(base.radius[flags, i])) if flags.any() else None
                ),
                "bound_all": float(np.median(served.radius[:, i])),
                "bound_all_unwidened": float(np.median(base.radius[:, i])),
            }
        out.append(row)
    return out


def _fmt(row: dict[str, Any]) -> str:
    def b(x: float | None) -> str:
        return "-" if x is None else f"{x:.2f}"

    g, m = row["gaussian"], row["gmm"]
    partner = {True: "yes", False: "**no**", None: "?"}[row["partner"]]
    return (
        f"| {row['traversal']} | {partner} | {row['n']} | {100 * row['flagged']:.1f} "
        f"| {g['cov95_unwidened']:.3f} -> {g['cov95']:.3f} | {m['cov95_unwidened']:.3f} -> "
        f"{m['cov95']:.3f} | {b(g['bound_flagged_unwidened'])} -> {b(g['bound_flagged'])} "
        f"| {b(m['bound_flagged_unwidened'])} -> {b(m['bound_flagged'])} "
        f"| {b(g['bound_all_unwidened'])} -> {b(g['bound_all'])} |"
    )


def choose_alpha(
    rows: Sequence[dict[str, Any]], folds: Sequence[str], key: str = "alpha"
) -> float | None:
    """The alpha (or ``key="level"``: the level) the ``folds`` choose (module doc); None if
    none keeps partner folds <= 10 %."""
    best: tuple[float, float] | None = None
    for a in sorted({r[key] for r in rows if r[key] is not None}):
        sel = [r for r in rows if r[key] == a and r["traversal"] in folds]
        if any(r["flagged"] > 0.10 for r in sel if r["partner"] is True):
            continue
        no = [r["flagged"] for r in sel if r["partner"] is False]
        score = float(np.mean(no)) if no else 0.0
        if best is None or score > best[0]:
            best = (score, a)
    return None if best is None else best[1]


def _alpha(v: str) -> float | None:
    return None if v.lower() == "none" else float(v)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("bundle", type=Path)
    p.add_argument("--queries", default="", help="held-out drives (models on the whole database)")
    p.add_argument("--levels", default=f"{DEFAULT_SUPPORT_LEVEL:g}")
    p.add_argument("--alphas", default=f"{DEFAULT_INLIER_ALPHA:g}",
                   help="inlier-cue alphas, 'none' for votes only")  # fmt: skip
    p.add_argument("--json", type=Path, default=None, help="write the rows here too")
    args = p.parse_args()
    queries = [q for q in args.queries.split(",") if q]
    levels = [float(v) for v in args.levels.split(",")]
    alphas = [_alpha(v) for v in args.alphas.split(",")]
    bundle = open_bundle(args.bundle, require=("features", "index"))
    database = [t for t in bundle.traversal_names("database") if t not in queries]
    ws = Workspace.open(bundle, database + queries)
    config = ErrorModelConfig()
    t0 = time.perf_counter()
    rows = []
    for held in database:
        rows += fold_row(ws, held, [t for t in database if t != held], config, levels, alphas)
    for q in queries:
        rows += fold_row(ws, q, database, config, levels, alphas)
    head = ("| held out | partner left | fixes | flagged % | Gaussian cov 0.95 (unwidened -> "
            "served) | GMM cov 0.95 | Gaussian flagged 95 % bound m | GMM flagged 95 % "
            "region radius m | Gaussian all fixes' 95 % bound m |")  # fmt: skip
    for level, alpha in itertools.product(levels, alphas):
        mine = [r for r in rows if r["level"] == level and r["alpha"] == alpha]
        print(f"\nlevel {level:g}, inlier alpha {alpha}\n\n{head}\n|" + "---|" * 9)
        for r in mine:
            print(_fmt(r))
        sel = [r for r in mine if r["traversal"] in database]
        no = [r["flagged"] for r in sel if r["partner"] is False]
        yes = [r["flagged"] for r in sel if r["partner"] is True]
        drives = [r["flagged"] for r in mine if r["traversal"] in queries]
        print(f"\nfolds without a partner: min flagged {100 * min(no, default=np.nan):.1f} % "
              f"(target >= 80); folds with one: max {100 * max(yes, default=np.nan):.1f} %; "
              f"held-out drives: max {100 * max(drives, default=np.nan):.1f} % (target <= 10)")  # fmt: skip
    if len([a for a in alphas if a is not None]) > 1:
        print("\nleave-one-fold-out choice of alpha (level "
              f"{levels[0]:g}): | held-out fold | alpha the other 8 choose | its flagged % |")  # fmt: skip
        lv = [r for r in rows if r["level"] == levels[0]]
        for held in database:
            a = choose_alpha(lv, [t for t in database if t != held])
            r = next((r for r in lv if r["traversal"] == held and r["alpha"] == a), None)
            f = "-" if r is None else f"{100 * r['flagged']:.1f}"
            print(f"| {held} | {a} | {f} |")
        print(f"all 9 folds choose alpha {choose_alpha(lv, database)}")
    if len(levels) > 1:
        print("\nleave-one-fold-out choice of the level (alpha "
              f"{alphas[0]}): | held-out fold | level the other 8 choose | its flagged % |")  # fmt: skip
        la = [r for r in rows if r["alpha"] == alphas[0]]
        for held in database:
            lv_ = choose_alpha(la, [t for t in database if t != held], key="level")
            r = next((r for r in la if r["traversal"] == held and r["level"] == lv_), None)
            f = "-" if r is None else f"{100 * r['flagged']:.1f}"
            print(f"| {held} | {lv_} | {f} |")
        print(f"all 9 folds choose level {choose_alpha(la, database, key='level')}")
    if args.json is not None:
        args.json.write_text(json.dumps(rows, indent=1))
    print(f"\n{time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
