"""Retrieval on places it was not tuned on: Gardens Point cross-validated over blocks.

The 120 places are cut into blocks of 30 consecutive places. For each block, every
candidate setting of the verification parameters that were chosen on these images
(MNN cosine floor, MAGSAC++ threshold, candidates verified) is scored by recall@+-2
places on the *other* blocks (all three held-out traversals); the block's recall is
then read with the setting those blocks chose. Prints per-block recall, the worst block
and the spread, and the whole grid.

    .venv/bin/python bench/retrieval_blocks.py [--work /work/data/gp] [--out FILE.json]

``--work`` is ``bench/report_gardens_point.py``'s work folder: its held-out copies
(``heldout_<traversal>``, the VLAD vocabulary and PCA relearned without the query) are
reused, and each setting's answers are cached there (``retrieval_blocks/``).
"""

from __future__ import annotations

import argparse
import itertools
import json
from pathlib import Path
from typing import Any

import numpy as np

from app.evaluation.retrieval import database_for, localize_traversal, place_errors
from app.services.localizer import Localizer, LocalizerConfig
from app.storage.bundle import open_bundle

BLOCK = 30
DEFAULT = (0.82, 1.0, 5)  # (match_threshold, ransac_threshold_px, n_verify): the defaults
GRID = tuple(itertools.product((0.78, 0.82, 0.86), (1.0, 2.0), (5,))) + (
    (0.82, 1.0, 3),
    (0.82, 1.0, 8),
)
# --quick: the MNN floor alone (the parameter the place metric moves most), 3 settings
QUICK = ((0.78, 1.0, 5), DEFAULT, (0.86, 1.0, 5))
TRAVERSALS = ("day_left", "day_right", "night_right")


def place_error_of(work: Path, query: str, setting: tuple[float, float, int]) -> np.ndarray:
    """Place error (120,) of every query image of ``query`` under ``setting`` (cached)."""
    thr, px, n_verify = setting
    cache = work / "retrieval_blocks" / f"{query}__mnn{thr}__px{px}__v{n_verify}.npy"
    if cache.is_file():
        return np.load(cache)
    root = work / f"heldout_{query}"
    bundle = open_bundle(root, require=("features", "index"))
    database = database_for(bundle, [query])
    cfg = LocalizerConfig(match_threshold=thr, ransac_threshold_px=px, n_verify=n_verify)
    localizer = Localizer.from_bundle(bundle, traversals=database, config=cfg)
    results = localize_traversal(localizer, bundle, query, database)
    table = bundle.table(query)
    answers = np.array(
        [[a.pose.x, a.pose.y] if (a := r.winner or (r.candidates[0] if r.candidates else None))
         else [np.nan, np.nan] for r in results], np.float64,
    )  # fmt: skip
    err = place_errors(table.positions, np.arange(len(table)), answers)
    cache.parent.mkdir(parents=True, exist_ok=True)
    np.save(cache, err)
    return err


def recall(err: dict[str, np.ndarray], places: np.ndarray) -> float:
    """recall@+-2 places over the queries of ``places``, every held-out traversal."""
    return float(np.mean(np.concatenate([e[places] <= 2 for e in err.values()])))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--work", type=Path, default=Path("/tmp/credloc-gp-report"))
    p.add_argument("--out", type=Path)
    p.add_argument("--quick", action="store_true", help="3 MNN floors instead of the grid")
    args = p.parse_args()
    grid = QUICK if args.quick else GRID
    errs = {s: {q: place_error_of(args.work, q, s) for q in TRAVERSALS} for s in grid}
    n = len(next(iter(errs[DEFAULT].values())))
    blocks = [np.arange(b, min(b + BLOCK, n)) for b in range(0, n, BLOCK)]
    rows: list[dict[str, Any]] = []
    for i, held in enumerate(blocks):
        rest = np.concatenate([b for j, b in enumerate(blocks) if j != i])
        chosen = max(grid, key=lambda s: (recall(errs[s], rest), s == DEFAULT))
        rows.append({
            "block": f"{held[0]}-{held[-1]}", "chosen": chosen,
            "recall": recall(errs[chosen], held), "recall_default": recall(errs[DEFAULT], held),
            "per_traversal": {q: float(np.mean(errs[chosen][q][held] <= 2)) for q in TRAVERSALS},
        })  # fmt: skip
    print("| places | chosen on the other blocks (MNN floor, MAGSAC px, verified) | recall@+-2 | "
          + " | ".join(TRAVERSALS) + " | with the defaults |")  # fmt: skip
    print("|---|---|---:|" + "---:|" * (len(TRAVERSALS) + 1))
    for r in rows:
        per = " | ".join(f"{100 * r['per_traversal'][q]:.1f}" for q in TRAVERSALS)
        print(f"| {r['block']} | {r['chosen']} | {100 * r['recall']:.1f} | {per} "
              f"| {100 * r['recall_default']:.1f} |")  # fmt: skip
    vals = np.array([r["recall"] for r in rows])
    print(f"\nworst block {100 * vals.min():.1f} %, spread (max - min) {100 * np.ptp(vals):.1f} "
          f"points, mean {100 * vals.mean():.1f} %")  # fmt: skip
    print("\n| setting | all places | " + " | ".join(r["block"] for r in rows) + " |")
    print("|---|---:|" + "---:|" * len(rows))
    for s in grid:
        cells = " | ".join(f"{100 * recall(errs[s], b):.1f}" for b in blocks)
        print(f"| {s} | {100 * recall(errs[s], np.arange(n)):.1f} | {cells} |")
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        table = {str(s): {q: e.tolist() for q, e in errs[s].items()} for s in grid}
        args.out.write_text(json.dumps({"blocks": rows, "place_errors": table}, indent=1) + "\n")


if __name__ == "__main__":
    main()
