"""Calibration across many held-out drives: the ``across_drives`` block of the evaluation.

Per condition and over all drives, for each model kind: the pooled ECE, coverage and
sharpness (all held-out fixes of the drives in one reliability diagram), the per-drive
spread, an interval that resamples drives (``app/domain/calibration/fleet.py``), and two
yardsticks on the same drives:

- ``floor_ece``: the perfect-model floor, the median pooled ECE a model that knows the
  drives' offset population exactly scores on fleets of this size
  (``app/domain/calibration/floor.py``; radial regions for the Gaussian, highest-density
  regions for the GMM);
- ``reference_ece_p80``: the 80th percentile of the same pooled ECE for our fitting
  procedure learned from redrawn maps of the same size (``app/evaluation/reference.py``;
  None unless asked for, it refits the models hundreds of times).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from app.domain.calibration.fleet import fleet_figures
from app.domain.calibration.floor import DrivePopulation, floor_distribution
from app.domain.error_model.groups import group_labels
from app.pipeline.modelbuild import HeldoutRun

REGION_OF = {"gaussian": "radial", "gmm": "hdr"}
FLOOR_WORLDS = 400
ALL = "all"


def drive_groups(conditions: Mapping[str, str]) -> dict[str, list[str]]:
    """Drives per condition (in the order given) and ``"all"``."""
    groups: dict[str, list[str]] = {}
    for q, c in conditions.items():
        groups.setdefault(c, []).append(q)
    groups[ALL] = list(conditions)
    return groups


def population(
    runs: Mapping[str, HeldoutRun], drives: Sequence[str], grouping: str | None
) -> DrivePopulation:
    """The drives' fixes as offsets and residuals per (drive, matched traversal), in
    strata of the models' grouping (the pair kind by default)."""
    parts = [runs[q].records.only_ok() for q in drives]
    err = np.concatenate([p.err_ego for p in parts])
    drive = np.concatenate([np.full(len(p), q) for p, q in zip(parts, drives, strict=True)])
    pair = np.concatenate([p.db_traversal for p in parts])
    stratum = np.concatenate([group_labels(p, grouping) for p in parts])
    return DrivePopulation.from_errors(drive, pair, stratum, err)


def across_drives(
    runs: Mapping[str, HeldoutRun],
    conditions: Mapping[str, str],
    grouping: str | None,
    reference: Mapping[str, Mapping[str, Mapping[str, Any]]] | None = None,
    worlds: int = FLOOR_WORLDS,
    n_boot: int = 2000,
    seed: int = 0,
) -> dict[str, Any]:
    """``{group: {kind: figures}}`` for every condition and ``"all"``.

    ``reference`` (``{group: {kind: {"p80", ...}}}``, from
    :func:`app.evaluation.reference.finite_map_reference`) fills ``reference_ece_p80``.
    """
    out: dict[str, Any] = {}
    for g, drives in drive_groups(conditions).items():
        drives = [q for q in drives if runs[q].records.ok.any()]
        if not drives:
            continue
        pop = population(runs, drives, grouping)
        pair = np.concatenate([runs[q].records.only_ok().db_traversal for q in drives])
        out[g] = {}
        for kind in next(iter(runs.values())).scores:
            figs = fleet_figures(
                {q: runs[q].scores[kind] for q in drives}, n_boot=n_boot, seed=seed
            )
            levels = runs[drives[0]].scores[kind].levels.tolist()
            fd = floor_distribution(pop, pair, levels, REGION_OF[kind], n_drives=len(drives),
                                    worlds=worlds, seed=seed)  # fmt: skip
            floor = fd.summary()
            figs["floor_ece"] = floor["pooled_ece"]["median"]
            figs["floor"] = floor
            ref = (reference or {}).get(g, {}).get(kind)
            figs["reference_ece_p80"] = None if ref is None else ref["p80"]
            figs["reference"] = ref
            out[g][kind] = figs
    return out


def fleet_table_markdown(across: Mapping[str, Any]) -> str:
    """The fleet table: per group, pooled ECE beside its floor and reference, coverage,
    per-drive ECE spread, share of drives covered below 0.90 at 0.95, sharpness."""
    head = ("| drives | model | pooled ECE % [drive bootstrap 95 %] | floor % | reference p80 % "
            "| coverage 0.68 / 0.95 / 0.997 | per-drive ECE % median [10-90 %] (floor median) "
            "| drives below 0.90 at 0.95 [90 % CI] (perfect model) | median 95 % bound m |")  # fmt: skip
    lines = [head, "|" + "---|" * 9]
    for g, kinds in across.items():
        for kind, f in kinds.items():
            lo, hi = f["drive_bootstrap"]["ece"]
            cov = " / ".join(f"{f['coverage'][k]:.3f}" for k in ("0.68", "0.95", "0.997"))
            pd = f["per_drive"]["ece"]
            below = f["per_drive"]["below"]["0.9"]
            exp = f["floor"]["expected_share_below"]["0.9"]
            ref = "-" if f["reference_ece_p80"] is None else f"{100 * f['reference_ece_p80']:.1f}"
            lines.append(
                f"| {g} ({f['drives']}) | {'Gaussian' if kind == 'gaussian' else 'GMM'} "
                f"| {100 * f['ece']:.1f} [{100 * lo:.1f}, {100 * hi:.1f}] "
                f"| {100 * f['floor_ece']:.1f} | {ref} | {cov} "
                f"| {100 * pd['median']:.1f} [{100 * pd['p10']:.1f}, {100 * pd['p90']:.1f}] "
                f"({100 * f['floor']['per_drive_ece']['median']:.1f}) "
                f"| {below['count']}/{below['n']} [{below['interval'][0]:.2f}, "
                f"{below['interval'][1]:.2f}] ({exp:.2f}) "
                f"| {f['sharpness_m'].get('0.95', float('nan')):.2f} |"
            )
    return "\n".join(lines) + "\n"
