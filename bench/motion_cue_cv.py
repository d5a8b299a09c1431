"""Cross-validate the motion cues of the product filters over held-out folds.

For each held-out query (BUNDLE:QUERY, one fold each) every setting of the grid runs the
two model methods (Gaussian+SPF, GMM+GSF) in product mode, as ``evaluate filters``
runs them (the frames' support widening, the preset's centring): the matched image's
heading as a measurement (``SpfConfig.heading_std``: off or a std in rad), the yaw
rate's decay in gaps (``SpfConfig.yaw_rate_time_constant``: off or tau in s) and the
preset's process-noise scale; and for the SPF how an extrapolated fix's widened
Gaussian is used: as its hypotheses (``Measurement.error_hypotheses``, the product's)
or as one R of their second moment (``gaussian+spf:R``). A session of a preset runs
one ``SpfConfig`` whichever filter it asks for, so a fold's choice is the (setting,
SPF widening) with the lowest mean of d_err / the raw fixes' mean error over the
*other* folds, summed over the two filters; its held-out figures are then read on the
fold itself. Prints the per-fold choices and the whole grid (markdown), writes it all
with ``--out``; ``--methods`` runs a subset, ``--merge`` joins grids run apart.

    .venv/bin/python bench/motion_cue_cv.py BUNDLE:QUERY [BUNDLE:QUERY ...] [--out cv.json]
        [--methods gaussian+spf,gaussian+spf:R,gmm+gsf] [--merge A.json B.json]

Gardens Point folds are the held-out copies ``bench/report_gardens_point.py`` builds
(``--work``/heldout_<traversal>); cached query runs make a rerun take about a minute.
"""

from __future__ import annotations

import argparse
import itertools
import json
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from app.domain.filters import PRODUCT_DEFAULTS, product_config
from app.evaluation.filters import FilterEvaluation, frame_support, motion_preset_name, run_filter

METHODS = ("gaussian+spf", "gaussian+spf:R", "gmm+gsf")
SPF_WAYS = ("gaussian+spf", "gaussian+spf:R")
HEADING_STDS = (None, 0.3, 0.6)
YAW_TAUS = (None, 3.0)
SPEED_TAUS = (None, 3.0, 10.0)
NOISE_SCALES = (1.0, 2.0, 4.0)
GRID = tuple(itertools.product(HEADING_STDS, YAW_TAUS, NOISE_SCALES, SPEED_TAUS))
Setting = tuple[float | None, float | None, float, float | None]
NAMES = ("heading_std", "yaw_rate_time_constant", "noise_scale", "speed_time_constant")


def label(s: Setting) -> str:
    h, tau, scale, v_tau = s
    heading = "heading off" if h is None else f"heading {h:g} rad"
    decay = "no yaw decay" if tau is None else f"yaw decay {tau:g} s"
    speed = "" if v_tau is None else f", speed to the preset's in {v_tau:g} s"
    return f"{heading}, {decay}, noise x{scale:g}{speed}"


def key_of(method: str, s: Setting) -> str:
    return f"{method}|{label(s)}"


def fold_grid(bundle: Path, query: str, methods: tuple[str, ...] = METHODS,
              grid: tuple[Setting, ...] = GRID) -> dict[str, Any]:  # fmt: skip
    """Every setting's d_err and credibility for one held-out query in product mode."""
    ev = FilterEvaluation.open(bundle, [query])
    run, est = ev.query(query)
    ok = run.ok
    preset = motion_preset_name(run)
    support = frame_support(ev.ws, run, ev.models, query, ev.database, list(est))
    out: dict[str, Any] = {"preset": preset, "grid": {},
                           "fixes_m": float(np.mean(np.linalg.norm(run.fix_xy[ok] - run.true_xy[ok],
                                                                   axis=1)))}  # fmt: skip
    base = PRODUCT_DEFAULTS[preset]
    for s in grid:
        h, tau, scale, v_tau = s
        defaults = replace(base, heading_std=h, yaw_rate_time_constant=tau, noise_scale=scale,
                           speed_time_constant=v_tau)  # fmt: skip
        cfg = product_config(preset, defaults=defaults)
        kinds = tuple(dict.fromkeys(m.split(":")[0] for m in methods))
        for noise, gsf, name in ev.specs(query, run, est, cfg, kinds, support=support):
            for m in (m for m in methods if m.split(":")[0] == name):
                fn = noise if not m.endswith(":R") else _one_r(noise)
                r = run_filter(run, fn, cfg, gsf, m, centre_mixture=base.centre_mixture)
                out["grid"][key_of(m, s)] = {"d_err_m": r.d_err(run.true_xy),
                                             "credibility": r.credibility()}  # fmt: skip
    print(f"{bundle.name}:{query} grid done", flush=True)
    return out


def _show(v: float | None) -> str:
    return "none" if v is None else f"{v:g}"


def _value(text: str) -> float | None:
    return None if text.strip().lower() == "none" else float(text)


def _one_r(noise: Any) -> Any:
    """The noise with an extrapolated fix's hypotheses dropped: its widened R alone."""
    return lambda i: replace(noise(i), hypotheses=None)


Choice = tuple[Setting, str]


def rel(folds: list[dict[str, Any]], m: str, s: Setting) -> float:
    return float(np.mean([f["grid"][key_of(m, s)]["d_err_m"] / f["fixes_m"] for f in folds]))


def score(folds: list[dict[str, Any]], c: Choice) -> float:
    """The SPF's (used its way) plus the GSF's mean relative d_err over ``folds``."""
    s, spf = c
    return rel(folds, spf, s) + rel(folds, "gmm+gsf", s)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("folds", nargs="*", help="BUNDLE:QUERY, one per held-out traversal")
    p.add_argument("--out", type=Path)
    p.add_argument("--methods", default=",".join(METHODS))
    p.add_argument("--merge", nargs="+", type=Path, default=[], help="grids run apart")
    for name, values in zip(NAMES, (HEADING_STDS, YAW_TAUS, NOISE_SCALES, SPEED_TAUS), strict=True):
        p.add_argument(f"--{name.replace('_', '-')}", default=",".join(map(_show, values)),
                       help=f"comma-separated values, 'none' for off (default {values})")  # fmt: skip
    args = p.parse_args()
    grid = tuple(itertools.product(*(tuple(_value(v) for v in getattr(args, n).split(","))
                                     for n in NAMES)))  # fmt: skip
    folds: dict[str, Any] = {}
    for path in args.merge:
        for q, f in json.loads(path.read_text())["folds"].items():
            folds.setdefault(q, {**f, "grid": {}})["grid"].update(f["grid"])
    for spec in args.folds:
        root, query = spec.rsplit(":", 1)
        f = fold_grid(Path(root), query, tuple(args.methods.split(",")), grid)
        folds.setdefault(query, {**f, "grid": {}})["grid"].update(f["grid"])
    have = set.intersection(*({k.split("|")[0] for k in f["grid"]} for f in folds.values()))
    keys = set.intersection(*(set(f["grid"]) for f in folds.values()))
    choices_all = [(s, w) for s in dict.fromkeys((*GRID, *grid)) for w in SPF_WAYS
                   if key_of(w, s) in keys and key_of("gmm+gsf", s) in keys]  # fmt: skip
    lines = ["| held out | chosen on the other folds | method | held-out d_err (m) | fixes (m) "
             "| credibility 68 / 95 / 99.7 |", "|---|---|---|---:|---:|---|"]  # fmt: skip
    choices: dict[str, Any] = {}
    for held, f in folds.items():
        others = [g for q, g in folds.items() if q != held]
        best, spf = min(choices_all, key=lambda c: score(others, c))
        choices[held] = {**dict(zip(NAMES, best, strict=True)),
                         "spf_widened": "one R" if spf.endswith(":R") else "hypotheses"}  # fmt: skip
        for m in (spf, "gmm+gsf"):
            r = f["grid"][key_of(m, best)]
            cred = " / ".join(f"{100 * v:.0f}" for v in r["credibility"].values())
            lines.append(f"| {held} | {label(best)} | {m} | {r['d_err_m']:.2f} "
                         f"| {f['fixes_m']:.2f} | {cred} |")  # fmt: skip
    print("\n".join(lines))
    shown = [m for m in METHODS if m in have]
    print("\n| setting | SPF widened | score (all folds) | "
          + " | ".join(f"{q} {m}" for q in folds for m in shown) + " |")  # fmt: skip
    print("|---|---|---:|" + "---:|" * (len(folds) * len(shown)))
    every = list(folds.values())
    for c in sorted(choices_all, key=lambda c: score(every, c)):
        s, spf = c
        cells = [f"{folds[q]['grid'][key_of(m, s)]['d_err_m']:.2f}" for q in folds for m in shown]
        print(f"| {label(s)} | {'one R' if spf.endswith(':R') else 'hypotheses'} "
              f"| {score(every, c):.3f} | " + " | ".join(cells) + " |")  # fmt: skip
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps({"folds": folds, "choices": choices}, indent=1) + "\n")


if __name__ == "__main__":
    main()
