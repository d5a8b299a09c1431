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
import sys
import time
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from app.domain.error_model.config import ErrorModelConfig
from app.domain.error_model.evaluate import score_records
from app.domain.error_model.support import (
    DEFAULT_INLIER_ALPHA,
    DEFAULT_OFFSET_SPREAD_M,
    DEFAULT_SUPPORT_LEVEL,
    DEFAULT_VOTE_WEIGHT,
    DEFAULT_WINNER_SHARE,
)
from app.pipeline.modelbuild import Workspace, fit_condition_classifier, fit_models
from app.pipeline.support import RunSupport, run_support, served_scores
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
    widenings: Sequence[tuple[float, float, float]] = (
        (DEFAULT_VOTE_WEIGHT, DEFAULT_OFFSET_SPREAD_M, DEFAULT_WINNER_SHARE),
    ),
) -> list[dict[str, Any]]:
    models, clf = _fitted(ws, tuple(rest), config)
    recs = ws.heldout_records(held, rest, clf, from_pairs=True)
    pairs = ws.pair_runs(held, rest)
    out = []
    bases = {kind: score_records(models, recs, kind=kind) for kind in ("gaussian", "gmm")}
    for level, alpha in itertools.product(levels, alphas):
        sup0 = run_support(models, pairs, ws.conditions, recs.query_condition.tolist(), level,
                           alpha)  # fmt: skip
        memo: dict[tuple[object, ...], Any] = {}
        for vote_weight, spread, keep in widenings:
            sup = RunSupport(tuple(replace(s, vote_weight=vote_weight, offset_spread_m=spread,
                                           winner_share=keep) for s in sup0.supports))  # fmt: skip
            out.append(_row(ws, held, rest, models, recs, bases, sup, memo,
                            {"level": level, "alpha": alpha, "vote_weight": vote_weight,
                             "offset_spread_m": spread, "winner_share": keep}))  # fmt: skip
    return out


def _row(
    ws: Workspace,
    held: str,
    rest: Sequence[str],
    models: Any,
    recs: Any,
    bases: dict[str, Any],
    sup: RunSupport,
    memo: dict[tuple[object, ...], Any],
    params: dict[str, Any],
) -> dict[str, Any]:
    flags = sup.extrapolated
    row: dict[str, Any] = {"traversal": held, **params,
                           "n": int(flags.size), "flagged": sup.extrapolated_fraction,
                           "partner": has_partner(ws.bundle, held, rest)}  # fmt: skip
    for kind in ("gaussian", "gmm"):
        base = bases[kind]
        served = served_scores(models, recs, base, sup, kind, memo)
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
    return row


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


def ratio(row: dict[str, Any], kind: str) -> float | None:
    """The flagged fixes' median 95 % bound widened over the same fixes' unwidened one."""
    g = row[kind]
    if not g["bound_flagged"] or not g["bound_flagged_unwidened"]:
        return None
    return float(g["bound_flagged"] / g["bound_flagged_unwidened"])


KINDS = ("gaussian", "gmm")
MAX_RATIO, MIN_COVERAGE = 2.0, 0.80  # the targets for the widening


def design(row: dict[str, Any]) -> tuple[float, float, float]:
    """(vote weight, offset spread m, winner share) of a row (rows from before the winner
    share: 0)."""
    return (row["vote_weight"], row["offset_spread_m"], row.get("winner_share", 0.0))


def widening_summary(rows: Sequence[dict[str, Any]], folds: Sequence[str]) -> tuple[float, float]:
    """(max flagged-fix ratio over ``folds`` and both models, min coverage at 0.95 of the
    no-partner ones among them, both models) for rows of one widening."""
    sel = [r for r in rows if r["traversal"] in folds]
    ratios = [x for r in sel for k in KINDS if (x := ratio(r, k)) is not None]
    covs = [r[k]["cov95"] for r in sel if r["partner"] is False for k in KINDS]
    return max(ratios, default=1.0), min(covs, default=1.0)


def choose_widening(
    rows: Sequence[dict[str, Any]], folds: Sequence[str]
) -> tuple[float, float, float]:
    """The (vote weight, offset spread, winner share) the ``folds`` choose, a rule fixed before any run:
    of the widenings whose no-partner folds reach coverage >= 0.80 at 0.95 (both models),
    the one whose flagged fixes widen least (the largest median ratio over the folds);
    the ratio <= 2 target is reported, not traded for coverage. If none reaches 0.80: the
    highest coverage. Ties: the smaller parameters."""
    grid = sorted({design(r) for r in rows})
    scored = []
    for w in grid:
        mine = [r for r in rows if design(r) == w]
        top, low = widening_summary(mine, folds)
        scored.append((w, top, low))
    ok = [x for x in scored if x[2] >= MIN_COVERAGE]
    if ok:
        return min(ok, key=lambda x: (x[1], x[0]))[0]
    return min(scored, key=lambda x: (-x[2], x[0]))[0]


def _alpha(v: str) -> float | None:
    return None if v.lower() == "none" else float(v)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("bundle", type=Path)
    p.add_argument("--queries", default="", help="held-out drives (models on the whole database)")
    p.add_argument("--levels", default=f"{DEFAULT_SUPPORT_LEVEL:g}")
    p.add_argument("--alphas", default=f"{DEFAULT_INLIER_ALPHA:g}",
                   help="inlier-cue alphas, 'none' for votes only")  # fmt: skip
    p.add_argument("--vote-weights", default=f"{DEFAULT_VOTE_WEIGHT:g}",
                   help="the widening's vote weights to sweep (crossed with --offset-spreads)")  # fmt: skip
    p.add_argument("--offset-spreads", default=f"{DEFAULT_OFFSET_SPREAD_M:g}",
                   help="the widening's pair-offset spreads (m) to sweep")  # fmt: skip
    p.add_argument("--winner-shares", default=f"{DEFAULT_WINNER_SHARE:g}",
                   help="the inlier-flagged fix's own cell's kept shares to sweep")  # fmt: skip
    p.add_argument("--json", type=Path, default=None, help="write the rows here too")
    p.add_argument("--from-json", type=Path, default=None,
                   help="print the tables of the rows an earlier --json run wrote")  # fmt: skip
    p.add_argument("--show", default=None,
                   help="the widening 'vote_weight,spread,winner_share' whose table is printed")  # fmt: skip
    args = p.parse_args()
    widenings = [(float(k), float(h), float(w)) for k in args.vote_weights.split(",")
                 for h in args.offset_spreads.split(",")
                 for w in args.winner_shares.split(",")]  # fmt: skip
    shown = (DEFAULT_VOTE_WEIGHT, DEFAULT_OFFSET_SPREAD_M, DEFAULT_WINNER_SHARE)
    if args.show:
        k, h, w = (float(v) for v in args.show.split(","))
        shown = (k, h, w)
    if shown not in widenings:
        shown = widenings[0]
    queries = [q for q in args.queries.split(",") if q]
    levels = [float(v) for v in args.levels.split(",")]
    alphas = [_alpha(v) for v in args.alphas.split(",")]
    bundle = open_bundle(args.bundle, require=("features", "index"))
    database = [t for t in bundle.traversal_names("database") if t not in queries]
    ws = Workspace.open(bundle, database + queries)
    config = ErrorModelConfig()
    t0 = time.perf_counter()
    rows: list[dict[str, Any]] = []
    if args.from_json is not None:  # the tables of an earlier run, nothing computed
        rows = json.loads(args.from_json.read_text())
    for held in database if args.from_json is None else []:
        rows += fold_row(ws, held, [t for t in database if t != held], config, levels, alphas,
                         widenings)  # fmt: skip
        print(f"# {held} done, {time.perf_counter() - t0:.0f} s", file=sys.stderr, flush=True)
    for q in queries if args.from_json is None else []:
        rows += fold_row(ws, q, database, config, levels, alphas, widenings)
        print(f"# {q} done, {time.perf_counter() - t0:.0f} s", file=sys.stderr, flush=True)
    if args.json is not None:
        args.json.write_text(json.dumps(rows, indent=1))
    swept = rows
    rows = [r for r in rows if design(r) == shown]
    head = ("| held out | partner left | fixes | flagged % | Gaussian cov 0.95 (unwidened -> "
            "served) | GMM cov 0.95 | Gaussian flagged 95 % bound m | GMM flagged 95 % "
            "region radius m | Gaussian all fixes' 95 % bound m |")  # fmt: skip
    for level, alpha in itertools.product(levels, alphas):
        mine = [r for r in rows if r["level"] == level and r["alpha"] == alpha]
        print(f"\nlevel {level:g}, inlier alpha {alpha}, vote weight {shown[0]:g}, offset "
              f"spread {shown[1]:g} m, winner share {shown[2]:g}\n\n{head}\n|" + "---|" * 9)  # fmt: skip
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
            hit = next((r for r in lv if r["traversal"] == held and r["alpha"] == a), None)
            f = "-" if hit is None else f"{100 * hit['flagged']:.1f}"
            print(f"| {held} | {a} | {f} |")
        print(f"all 9 folds choose alpha {choose_alpha(lv, database)}")
    if len(levels) > 1:
        print("\nleave-one-fold-out choice of the level (alpha "
              f"{alphas[0]}): | held-out fold | level the other 8 choose | its flagged % |")  # fmt: skip
        la = [r for r in rows if r["alpha"] == alphas[0]]
        for held in database:
            lv_ = choose_alpha(la, [t for t in database if t != held], key="level")
            hit = next((r for r in la if r["traversal"] == held and r["level"] == lv_), None)
            f = "-" if hit is None else f"{100 * hit['flagged']:.1f}"
            print(f"| {held} | {lv_} | {f} |")
        print(f"all 9 folds choose level {choose_alpha(la, database, key='level')}")
    if len(widenings) > 1:
        _print_widenings(swept, database, queries, levels[0], alphas[0])
    print(f"\n{time.perf_counter() - t0:.0f} s")


def _print_widenings(
    rows: Sequence[dict[str, Any]],
    database: Sequence[str],
    queries: Sequence[str],
    level: float,
    alpha: float | None,
) -> None:
    """The trade-off curve over the widenings and their leave-one-fold-out choice."""
    rows = [r for r in rows if r["level"] == level and r["alpha"] == alpha]
    grid = sorted({design(r) for r in rows})
    no = [t for t in database if any(r["traversal"] == t and r["partner"] is False for r in rows)]

    def pair(x: float | None, y: float | None, f: str = ".2f") -> str:
        return " / ".join("-" if v is None else format(v, f) for v in (x, y))

    print(f"\nthe widening's trade-off (level {level:g}, alpha {alpha}): per no-partner fold, "
          "coverage at 0.95 Gaussian / GMM and the flagged fixes' median 95 % bound "
          "widened / unwidened, Gaussian / GMM; the partner folds' and the drives' largest "
          "such ratio\n")  # fmt: skip
    cols = " | ".join(f"{t} coverage | {t} ratio" for t in no)
    print(f"| vote weight | offset spread m | winner share | {cols} | partner folds: max ratio | "
          "drives: max ratio | drives: median ratio |\n|" + "---|" * (6 + 2 * len(no)))  # fmt: skip
    for w in grid:
        mine = {r["traversal"]: r for r in rows if design(r) == w}
        cells = []
        for t in no:
            r = mine[t]
            cells.append(pair(r["gaussian"]["cov95"], r["gmm"]["cov95"], ".3f"))
            cells.append(pair(ratio(r, "gaussian"), ratio(r, "gmm")))
        yes = [t for t in database if t not in no]

        def top(names: Sequence[str], f: Any = max, mine: dict[str, Any] = mine) -> str:
            v = {k: [x for t in names if t in mine and (x := ratio(mine[t], k)) is not None]
                 for k in KINDS}  # fmt: skip
            g, m = (float(f(v[k])) if v[k] else None for k in KINDS)
            return pair(g, m)

        print(f"| {w[0]:g} | {w[1]:g} | {w[2]:g} | " + " | ".join(cells)
              + f" | {top(yes)} | {top(queries)} | {top(queries, np.median)} |")  # fmt: skip
    print("\nleave-one-fold-out choice of the widening (choose_widening): | held-out fold | "
          "(vote weight, spread m, winner share) the other 8 choose | its coverage at 0.95 Gaussian / GMM "
          "| its ratio Gaussian / GMM |")  # fmt: skip
    for held in database:
        w = choose_widening(rows, [t for t in database if t != held])
        r = next(r for r in rows if r["traversal"] == held and design(r) == w)
        print(
            f"| {held} | {w} | {pair(r['gaussian']['cov95'], r['gmm']['cov95'], '.3f')} "
            f"| {pair(ratio(r, 'gaussian'), ratio(r, 'gmm'))} |"
        )
    print(f"all 9 folds choose {choose_widening(rows, database)}")


if __name__ == "__main__":
    main()
