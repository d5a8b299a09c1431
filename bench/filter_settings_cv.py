"""Cross-validate the session filters' product settings over held-out traversals.

For each held-out traversal (a fold) every candidate setting (chi-square gate on or
off x restart after K fixes in a row failing it x the preset's process-noise scale) runs the two model methods
(Gaussian+SPF, GMM+GSF) in product mode. A fold's setting is the one with the lowest
mean relative d_err (d_err / the raw fixes' mean error) over the *other* folds; its
held-out figures are then read on the fold itself. Prints the per-fold choices and
the grid.

    .venv/bin/python bench/filter_settings_cv.py BUNDLE:QUERY [BUNDLE:QUERY ...]
        [--out docs/results/filter_settings_cv.json]

Gardens Point folds are the held-out copies ``bench/report_gardens_point.py`` builds
(``--work``/heldout_<traversal>, one query each); the simulated ``paper`` preset's
are its query traversals (``/data/paper:q_sunny`` ...). Cached query runs make a
rerun cheap.
"""

from __future__ import annotations

import argparse
import itertools
import json
from pathlib import Path
from typing import Any

import numpy as np

from app.domain.error_model.config import ErrorModelConfig
from app.domain.error_model.gaussian import GaussianConfig
from app.evaluation.filters import FilterEvaluation, filter_settings, motion_preset_name, run_filter

METHODS = ("gaussian+spf", "gmm+gsf")
# (reject_outliers, K, process-noise scale of the preset, far_factor of the Gaussian model)
FAR_FACTORS = (10.0, 5.0, 3.0)
GRID = tuple(itertools.product((False, True), (10,), (1.0, 2.0, 4.0), FAR_FACTORS))
Setting = tuple[bool, int, float, float]


def key_of(method: str, setting: Setting) -> str:
    reject, k, scale, far = setting
    far = far if method == "gaussian+spf" else FAR_FACTORS[0]  # the GMM does not use it
    return f"{method}|reject={int(reject)}|K={k}|noise={scale:g}|far={far:g}"


def label(setting: Setting) -> str:
    reject, k, scale, far = setting
    return f"gate {'on' if reject else 'off'}, K = {k}, noise x{scale:g}, far {far:g}x median"


def fold_grid(bundle: Path, query: str) -> dict[str, Any]:
    """Every setting's d_err (and credibility) for one held-out query in product mode."""
    out: dict[str, Any] = {"grid": {}}
    for far in FAR_FACTORS:
        config = ErrorModelConfig(gaussian=GaussianConfig(far_factor=far))
        ev = FilterEvaluation.open(bundle, [query], config=config)
        run, est = ev.query(query)
        ok = run.ok
        out["fixes_m"] = float(np.mean(np.linalg.norm(run.fix_xy[ok] - run.true_xy[ok], axis=1)))
        out["preset"] = motion_preset_name(run)
        for setting in (s for s in GRID if s[3] == far):
            _run_setting(ev, query, run, est, setting, out["grid"], far == FAR_FACTORS[0])
            print(f"{bundle.name}:{query} {label(setting)} done", flush=True)
    return out


def _run_setting(ev: Any, query: str, run: Any, est: Any, setting: Setting,
                 grid: dict[str, Any], with_gsf: bool) -> None:  # fmt: skip
    reject, k, scale, _ = setting
    cfg = filter_settings(run, False, reject, k, scale)
    methods = METHODS if with_gsf else METHODS[:1]
    for noise, gsf, name in ev.specs(query, run, est, cfg, methods):
        r = run_filter(run, noise, cfg, gsf, name)
        grid[key_of(name, setting)] = {
            "d_err_m": r.d_err(run.true_xy),
            "credibility": r.credibility(),
            "n_rejected": r.n_rejected,
            "n_restarts": r.n_restarts,
        }


def choose(folds: dict[str, Any], method: str, held: str) -> Setting:
    """The setting with the lowest mean relative d_err over the folds other than ``held``."""
    others = [f for name, f in folds.items() if name != held]

    def score(setting: Setting) -> float:
        key = key_of(method, setting)
        return float(np.mean([f["grid"][key]["d_err_m"] / f["fixes_m"] for f in others]))

    grid = GRID if method == "gaussian+spf" else [s for s in GRID if s[3] == FAR_FACTORS[0]]
    return min(grid, key=score)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("folds", nargs="+", help="BUNDLE:QUERY, one per held-out traversal")
    p.add_argument("--out", type=Path)
    args = p.parse_args()
    folds: dict[str, Any] = {}
    for spec in args.folds:
        root, query = spec.rsplit(":", 1)
        folds[query] = fold_grid(Path(root), query)
    lines = ["| held out | preset | method | chosen on the other folds | held-out d_err (m) | fixes (m) | cred 68 / 95 / 99.7 |",
             "|---|---|---|---|---:|---:|---|"]  # fmt: skip
    choices: dict[str, Any] = {}
    for held, f in folds.items():
        for method in METHODS:
            setting = choose(folds, method, held)
            r = f["grid"][key_of(method, setting)]
            cred = " / ".join(f"{100 * v:.0f}" for v in r["credibility"].values())
            lines.append(f"| {held} | {f['preset']} | {method} | {label(setting)} "
                         f"| {r['d_err_m']:.2f} | {f['fixes_m']:.2f} | {cred} |")  # fmt: skip
            choices[f"{held}|{method}"] = dict(zip(("reject_outliers", "restart_after",
                                                    "noise_scale", "far_factor"), setting,
                                                   strict=True))  # fmt: skip
    print("\n".join(lines))
    print("\n| setting | " + " | ".join(f"{q} {m}" for q in folds for m in METHODS) + " |")
    print("|---|" + "---:|" * (len(folds) * len(METHODS)))
    for setting in GRID:
        cells = [f"{folds[q]['grid'][key_of(m, setting)]['d_err_m']:.2f}"
                 for q in folds for m in METHODS]  # fmt: skip
        print(f"| {label(setting)} | " + " | ".join(cells) + " |")
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps({"folds": folds, "choices": choices}, indent=1) + "\n")


if __name__ == "__main__":
    main()
