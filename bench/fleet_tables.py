"""The fleet tables of docs/error_models.md from the committed JSON of a fleet run.

    .venv/bin/python bench/fleet_tables.py docs/results/fleet

Reads ``calibration.json`` (``evaluate calibration --json``: ``across_drives``) and
``filters.json`` (``evaluate filters --json``: ``across_drives``) and prints the
calibration table (``app.evaluation.fleet.fleet_table_markdown``) and the filters
table: per condition and over all drives, each method's pooled credibility at
68 / 95 / 99.7 % beside the band a perfect filter shows on drives like these, and
its pooled d_err (the per-drive spread in brackets). Nothing is computed again.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from app.evaluation.fleet import fleet_table_markdown  # noqa: E402

METHODS = {
    "baseline+spf": "Baseline+SPF (constant covariance)",
    "gaussian+spf": "Gaussian+SPF",
    "baseline+gsf": "Baseline+GSF (constant covariance)",
    "gmm+gsf": "GMM+GSF",
}
LEVELS = ("0.68", "0.95", "0.997")


def _pct(level: str, v: float) -> str:
    """A credibility or band edge in %: two decimals at 99.7 %, where the band is a few
    tenths of a point wide and one decimal would print 99.97 and 99.96 both as 100.0."""
    return f"{100 * v:.2f}" if level == "0.997" else f"{100 * v:.1f}"


def filters_table(across: dict[str, Any]) -> str:
    head = ("| drives | method | d_err m [per-drive min-max] | credibility 68 / 95 / 99.7 % "
            "| perfect filter's band 68 / 95 / 99.7 % | inside the band |")  # fmt: skip
    lines = [head, "|" + "---|" * 6]
    for g, methods in across.items():
        for key, name in METHODS.items():
            f = methods.get(key)
            if f is None:
                continue
            cred, band = f["credibility"], f["perfect_band"]
            inside = [band[c][0] <= cred[c] <= band[c][1] for c in LEVELS]
            per = f["d_err_per_drive_m"]
            lines.append(
                f"| {g} ({f['drives']}) | {name} | {f['d_err_m']:.2f} [{min(per):.2f}-{max(per):.2f}] "
                f"| {' / '.join(_pct(c, cred[c]) for c in LEVELS)} "
                f"| {' / '.join(f'{_pct(c, band[c][0])}-{_pct(c, band[c][1])}' for c in LEVELS)} "
                f"| {' / '.join('yes' if x else '**no**' for x in inside)} |"
            )
    return "\n".join(lines) + "\n"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("results", type=Path, help="folder with calibration.json / filters.json")
    args = p.parse_args()
    cal, fil = args.results / "calibration.json", args.results / "filters.json"
    if cal.is_file():
        print("calibration over the fleet drives\n")
        print(fleet_table_markdown(json.loads(cal.read_text())["across_drives"]))
    if fil.is_file():
        print("filters over the fleet drives\n")
        print(filters_table(json.loads(fil.read_text())["across_drives"]))


if __name__ == "__main__":
    main()
