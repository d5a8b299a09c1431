"""Leave-one-traversal-out report on the real Gardens Point images (docs/results/).

For each traversal q in turn: a copy of the built map with q as the only query-role
traversal (so the VLAD vocabulary and PCA are relearned without it; features are
reused), then the three evaluations with q held out of the database and of the error
models' data: retrieval (per-traversal and pooled), calibration (Gaussian and GMM,
both fitting readings, bootstrap intervals) and the four filters.

    .venv/bin/python bench/report_gardens_point.py [--src ../shared/data/gardens_point]
        [--work /tmp/credloc-gp-report] [--out docs/results/gardens_point]

Expensive steps are cached under --work (features once, records per held-out copy),
so a rerun only redoes what changed. Prints markdown tables; writes JSON, PNGs and
markdown per held-out traversal under --out.
"""

from __future__ import annotations

import argparse
import json
import shutil
from dataclasses import replace
from pathlib import Path
from typing import Any

from app.evaluation.calibration import evaluate_calibration
from app.evaluation.filters import evaluate_filters
from app.evaluation.retrieval import evaluate_retrieval
from app.pipeline.mapbuild import build_map
from app.storage.bundle import BundleError, open_bundle
from app.storage.importers import import_gardens_point

REPO = Path(__file__).resolve().parents[1]


def built_map(src: Path, work: Path) -> Path:
    root = work / "all"
    try:
        open_bundle(root, require=("features", "index"))
    except BundleError:
        if not (root / "manifest.json").is_file():
            import_gardens_point(src, root)
        build_map(root, progress=True)
    return root


def held_out(built: Path, query: str, work: Path) -> Path:
    """A copy of ``built`` with ``query`` as the only query traversal (index relearned)."""
    out = work / f"heldout_{query}"
    if not out.is_dir():
        shutil.copytree(built, out, ignore=shutil.ignore_patterns("records", "error_models"))
        bundle = open_bundle(out)
        roles = tuple(replace(t, role="query" if t.name == query else "database")
                      for t in bundle.manifest.traversals)  # fmt: skip
        bundle.update_manifest(traversals=roles)
    build_map(out, progress=False)  # no-op when the index is already relearned
    return out


def pct(x: float) -> str:
    return f"{100 * x:.1f}"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--src", type=Path, default=REPO.parent / "shared/data/gardens_point")
    p.add_argument("--work", type=Path, default=Path("/tmp/credloc-gp-report"))
    p.add_argument("--out", type=Path, default=REPO / "docs/results/gardens_point")
    p.add_argument("--filters-only", action="store_true",
                   help="only the filter evaluations (product and paper mode)")  # fmt: skip
    args = p.parse_args()
    args.work.mkdir(parents=True, exist_ok=True)
    built = built_map(args.src, args.work)
    names = open_bundle(built).traversal_names()
    summary: dict[str, Any] = {}
    for q in names:
        root = held_out(built, q, args.work)
        out = args.out / q
        filters = evaluate_filters(root, [q], out_dir=out / "filters")[q]
        paper = evaluate_filters(root, [q], out_dir=out / "filters_paper", paper=True)[q]
        summary[q] = {"filters": filters, "filters_paper": paper}
        if not args.filters_only:
            summary[q]["retrieval"] = {m: evaluate_retrieval(root, [q], mode=m, n=3)[q]
                                       for m in ("per-traversal", "pooled")}  # fmt: skip
            summary[q]["calibration"] = evaluate_calibration(
                root, [q], out_dir=out / "calibration"
            )[q]
        print(f"done {q}", flush=True)
    args.out.mkdir(parents=True, exist_ok=True)
    name = "summary_filters.json" if args.filters_only else "summary.json"
    (args.out / name).write_text(json.dumps(summary, indent=1, default=float) + "\n")
    print(tables(summary) if not args.filters_only else filter_table(summary))


def tables(summary: dict[str, Any]) -> str:
    lines = ["| held out | per-traversal ±0/±1/±2/±5 places | pooled ±2 | median n_kpm right / wrong |",
             "|---|---|---|---|"]  # fmt: skip
    for q, s in summary.items():
        per, pooled = s["retrieval"]["per-traversal"], s["retrieval"]["pooled"]
        rp = per["recall_places"]
        lines.append(
            f"| {q} | {' / '.join(pct(rp[k]) for k in ('0', '1', '2', '5'))} "
            f"| {pct(pooled['recall_places']['2'])} "
            f"| {per['n_kpm']['right'].get('median')} / {per['n_kpm']['wrong'].get('median')} |"
        )
    lines += ["", "| held out | model | fit on | ECE % [95% CI] | tie-aware ECE % [95% CI] | cov 0.68 / 0.95 / 0.997 |",
              "|---|---|---|---|---|---|"]  # fmt: skip
    for q, s in summary.items():
        c = s["calibration"]
        for reading, block in (("db", c), ("query (paper)", c.get("paper_literal", {}))):
            for kind in ("gaussian", "gmm"):
                if kind not in block:
                    continue
                m = block[kind]
                ci, ci_t = m.get("ece_ci", [None, None]), m.get("ece_tie_aware_ci", [None, None])
                cov = " / ".join(f"{m['coverage'][k]:.3f}" for k in ("0.68", "0.95", "0.997"))
                lines.append(
                    f"| {q} | {kind} | {reading} | {pct(m['ece'])} [{_ci(ci)}] "
                    f"| {pct(m['ece_tie_aware'])} [{_ci(ci_t)}] | {cov} |"
                )
    return "\n".join(lines) + "\n\n" + filter_table(summary)


def filter_table(summary: dict[str, Any]) -> str:
    lines = ["| held out | mode | method | d_err m [95% CI] | credibility % 68 / 95 / 99.7 [95% CIs] |",
             "|---|---|---|---|---|"]  # fmt: skip
    for q, s in summary.items():
        for mode, key in (("product", "filters"), ("paper", "filters_paper")):
            block = s.get(key, {})
            fixes = block.get("measurement", {}).get("mean_error_m")
            if fixes is not None:
                lines.append(f"| {q} | {mode} | raw fixes | {fixes:.2f} | |")
            for method, m in block.items():
                if isinstance(m, dict) and "d_err_m" in m:
                    lines.append(f"| {q} | {mode} | {method} | {_filter_cells(m)} |")
    return "\n".join(lines)


def _filter_cells(m: dict[str, Any]) -> str:
    """d_err [CI] | each level's credibility [CI], in %."""
    d_ci = m.get("d_err_ci_m") or [None, None]
    d_txt = "n/a" if d_ci[0] is None else f"{d_ci[0]:.2f}, {d_ci[1]:.2f}"
    cis = m.get("credibility_ci") or {}
    cred = " / ".join(f"{pct(m['credibility'][k])} [{_ci(cis.get(k))}]"
                      for k in ("0.68", "0.95", "0.997"))  # fmt: skip
    return f"{m['d_err_m']:.2f} [{d_txt}] | {cred}"


def _ci(ci: Any) -> str:
    if not ci or ci[0] is None:
        return "n/a"
    return f"{pct(ci[0])}, {pct(ci[1])}"


if __name__ == "__main__":
    main()
