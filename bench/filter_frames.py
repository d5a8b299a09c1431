"""Where a filter's error exceeds the fixes': d_err split by the kind of frame.

For each held-out query (BUNDLE:QUERY) the two model methods (Gaussian+SPF, GMM+GSF)
run in product mode (or ``--paper``); their posterior mean's error is split over the
frames with a right-place fix (fix error <= ``--far`` m), with a wrong-place fix
(> ``--far`` m) and without a fix (the filter coasts), beside the fixes' own error on
the same frames. ``--trace`` prints every frame: the fix's and the posterior's error,
the true and estimated heading, whether it coasted.

    .venv/bin/python bench/filter_frames.py BUNDLE:QUERY [...] [--far 10] [--paper] [--trace]
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np

from app.domain.filters import PRODUCT_DEFAULTS, GaussianSumFilter, GsfConfig, SigmaPointFilter
from app.domain.filters.credibility import belief_position
from app.domain.types import Gaussian
from app.evaluation.filters import (
    FilterEvaluation,
    filter_settings,
    frame_support,
    motion_preset_name,
)

METHODS = ("gaussian+spf", "gmm+gsf")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("folds", nargs="+", help="BUNDLE:QUERY")
    p.add_argument("--far", type=float, default=10.0, help="wrong-place fix error (m)")
    p.add_argument("--paper", action="store_true")
    p.add_argument("--trace", action="store_true")
    args = p.parse_args()
    print("| held out | method | d_err | fixes | right-place frames: filter / fix (n) "
          "| wrong-place frames: filter / fix (n) | no-fix frames: filter (n) |")  # fmt: skip
    print("|---|---|---:|---:|---|---|---|")
    for spec in args.folds:
        root, q = spec.rsplit(":", 1)
        ev = FilterEvaluation.open(Path(root), [q], paper=args.paper)
        run, est = ev.query(q)
        cfg = filter_settings(run, args.paper, None, None)
        centre = not args.paper and PRODUCT_DEFAULTS[motion_preset_name(run)].centre_mixture
        fix_err = np.linalg.norm(run.fix_xy - run.true_xy, axis=1)
        support = frame_support(ev.ws, run, ev.models, q, ev.database, list(est))
        for noise, gsf, name in ev.specs(q, run, est, cfg, METHODS, support=support):
            flt = (GaussianSumFilter(GsfConfig(spf=cfg, centre_mixture=centre)) if gsf
                   else SigmaPointFilter(cfg))  # fmt: skip
            err = np.full(len(run.ok), np.nan)
            belief = None
            for i in range(len(run.ok)):
                t = float(run.timestamp[i])
                if run.ok[i]:
                    m = noise(i).measurement(run, i, gsf)
                    belief = (flt.initialize(m) if belief is None
                              else flt.update(belief, m).posterior)  # type: ignore[arg-type]  # fmt: skip
                elif belief is not None:
                    belief = flt.predict(belief, t)  # type: ignore[arg-type]
                if belief is None:
                    continue
                pos = belief_position(belief)
                mean = pos.mean if isinstance(pos, Gaussian) else pos.moment_matched().mean
                err[i] = float(np.linalg.norm(mean - run.true_xy[i]))
                if args.trace:
                    heading = math.degrees(float(belief.summary().mean[2]))
                    step = run.true_xy[i] - run.true_xy[max(i - 1, 0)]
                    true_heading = math.degrees(math.atan2(step[1], step[0]))
                    fix = f"{fix_err[i]:6.1f}" if run.ok[i] else "  none"
                    print(f"{q} {name} {i:4d} fix {fix} filter {err[i]:6.1f} "
                          f"heading true {true_heading:5.0f} est {heading:5.0f}")  # fmt: skip
            s = ~np.isnan(err)
            ok = run.ok & s
            right, wrong, none = ok & (fix_err <= args.far), ok & (fix_err > args.far), s & ~run.ok
            print(f"| {q} | {name} | {np.mean(err[s]):.2f} | {np.mean(fix_err[ok]):.2f} "
                  f"| {_pair(err, fix_err, right)} | {_pair(err, fix_err, wrong)} "
                  f"| {_one(err, none)} |")  # fmt: skip


def _pair(err: np.ndarray, fix: np.ndarray, sel: np.ndarray) -> str:
    if not sel.any():
        return "- (0)"
    return f"{np.mean(err[sel]):.2f} / {np.mean(fix[sel]):.2f} ({int(sel.sum())})"


def _one(err: np.ndarray, sel: np.ndarray) -> str:
    return f"{np.mean(err[sel]):.2f} ({int(sel.sum())})" if sel.any() else "- (0)"


if __name__ == "__main__":
    main()
