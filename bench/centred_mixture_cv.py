"""Cross-validate the product GSF's centred mixture over held-out traversals.

For each fold (a held-out query traversal) GMM+GSF runs in product mode twice: with
the error mixture's components as offset hypotheses (the paper's GSF) and centred
(``GsfConfig.centre_mixture``: the means' spread carried as persistent error). A
fold's choice is the one with the lower mean relative d_err (d_err / the raw fixes'
mean error) over the *other* folds; its held-out figures are then read on the fold.

    .venv/bin/python bench/centred_mixture_cv.py BUNDLE:QUERY [BUNDLE:QUERY ...]
        [--out cv.json]

Gardens Point folds are the held-out copies ``bench/report_gardens_point.py`` builds
(``--work``/heldout_<traversal>); the simulated ``paper`` crop's are its query
traversals (``BUNDLE:q_sunny`` ...), one bundle with several queries.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np

from app.evaluation.filters import (
    FilterEvaluation,
    filter_settings,
    frame_support,
    motion_preset_name,
    run_filter,
)

CHOICES = (False, True)  # centre_mixture


def fold(ev: FilterEvaluation, query: str) -> dict[str, Any]:
    """GMM+GSF's d_err and credibility on one held-out query, uncentred and centred."""
    run, est = ev.query(query)
    ok = run.ok
    cfg = filter_settings(run, False, None, None)
    # each fix's support flag, as evaluate_filters gives it (extrapolated fixes widened)
    support = frame_support(ev.ws, run, ev.models, query, ev.database, list(est))
    [(noise, gsf, name)] = ev.specs(query, run, est, cfg, ("gmm+gsf",), support=support)
    out: dict[str, Any] = {
        "fixes_m": float(np.mean(np.linalg.norm(run.fix_xy[ok] - run.true_xy[ok], axis=1))),
        "preset": motion_preset_name(run),
    }
    for centre in CHOICES:
        r = run_filter(run, noise, cfg, gsf, name, centre_mixture=centre)
        out[str(centre)] = {"d_err_m": r.d_err(run.true_xy), "credibility": r.credibility()}
        print(f"{query} centre={centre} d_err {out[str(centre)]['d_err_m']:.2f}", flush=True)
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("folds", nargs="+", help="BUNDLE:QUERY, one per held-out traversal")
    p.add_argument("--out", type=Path)
    args = p.parse_args()
    by_bundle: dict[str, list[str]] = {}
    for spec in args.folds:
        root, query = spec.rsplit(":", 1)
        by_bundle.setdefault(root, []).append(query)
    folds: dict[str, Any] = {}
    for root, queries in by_bundle.items():  # the bundle's queries all held out of its database
        ev = FilterEvaluation.open(Path(root), queries)
        for q in queries:
            folds[q] = fold(ev, q)

    def score(centre: bool, held: str) -> float:
        return float(np.mean([f[str(centre)]["d_err_m"] / f["fixes_m"]
                              for q, f in folds.items() if q != held]))  # fmt: skip

    print("\n| held out | preset | chosen on the other folds | held-out d_err (m) "
          "| fixes (m) | credibility 68 / 95 / 99.7 | other choice's d_err (m) |")  # fmt: skip
    print("|---|---|---|---:|---:|---|---:|")
    choices = {}
    for held, f in folds.items():
        centre = min(CHOICES, key=lambda c: score(c, held))
        r, other = f[str(centre)], f[str(not centre)]
        cred = " / ".join(f"{100 * v:.0f}" for v in r["credibility"].values())
        print(f"| {held} | {f['preset']} | {'centred' if centre else 'offset hypotheses'} "
              f"| {r['d_err_m']:.2f} | {f['fixes_m']:.2f} | {cred} | {other['d_err_m']:.2f} |")  # fmt: skip
        choices[held] = centre
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps({"folds": folds, "choices": choices}, indent=1) + "\n")


if __name__ == "__main__":
    main()
