"""How well the matches measure the lateral offset between a query and a map image.

    .venv/bin/python bench/lane_offset.py BUNDLE --pairs q_sunny:sunny_2,q_sunny:sunny_3 [--frames 150]

For evenly spaced frames of each query traversal, the map image of the other
traversal nearest by position is matched (mutual NN + MAGSAC++, as the service does),
and ``app.domain.matching.parallax.relative_offset`` estimates the query camera's
offset from the inliers (essential matrix, scale from the points below the horizon). It is compared with the offset of
the two images' stored positions in the map image's frame (left positive). The stored
positions include each traversal's map misalignment, which no image shows, so the two
differ by it; a lane apart they differ by metres. Prints one row per pair.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from app.domain.features.presets import DEFAULT_PRESET, get_preset  # noqa: E402
from app.domain.matching.mutual_nn import match_pair  # noqa: E402
from app.domain.matching.parallax import GroundCamera, relative_offset  # noqa: E402
from app.domain.matching.verify import MagsacVerifier  # noqa: E402
from app.services.localizer import LocalizerConfig  # noqa: E402
from app.storage.bundle import MapBundle, open_bundle  # noqa: E402

MIN_INLIERS = 24  # the localizer's no-fix floor


def measure(bundle: MapBundle, query: str, db: str, frames: int, cam: GroundCamera) -> dict:
    qt, mt = bundle.table(query), bundle.table(db)
    # the localizer's matcher threshold (the bundle's feature preset) and verifier settings
    threshold = get_preset(bundle.manifest.feature_preset or DEFAULT_PRESET).match_threshold
    cfg = LocalizerConfig()
    verifier = MagsacVerifier(cfg.ransac_threshold_px, cfg.ransac_confidence, cfg.ransac_max_iters)
    est, table, inliers, ground = [], [], [], []
    q_store, m_store = bundle.feature_store(query), bundle.feature_store(db)
    for i in np.linspace(0, len(qt.x) - 1, frames).astype(int):
        j = int(np.argmin((mt.x - qt.x[i]) ** 2 + (mt.y - qt.y[i]) ** 2))
        fq, fm = q_store.read(int(i)), m_store.read(j)
        pm = match_pair(fq.descriptors, fm.descriptors, threshold)
        if len(pm.query_idx) < 8:
            continue
        pq, pmap = fq.keypoints[pm.query_idx], fm.keypoints[pm.map_idx]
        v = verifier.verify(pq, pmap)
        if v.n_inliers < MIN_INLIERS:
            continue
        off = relative_offset(pq[v.inlier_mask], pmap[v.inlier_mask], cam)
        if off is None:
            continue
        h = mt.heading[j]
        d = np.array([qt.x[i] - mt.x[j], qt.y[i] - mt.y[j]])
        est.append(off.lateral)
        table.append(float(d @ np.array([-np.sin(h), np.cos(h)])))
        inliers.append(v.n_inliers)
        ground.append(off.n_ground)
    e, t = np.asarray(est), np.asarray(table)
    return {
        "n": len(e),
        "inliers": float(np.median(inliers)) if inliers else 0.0,
        "ground": float(np.median(ground)) if ground else 0.0,
        "table": t,
        "est": e,
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("bundle", type=Path)
    p.add_argument("--pairs", required=True, help="query:db[,query:db...]")
    p.add_argument("--frames", type=int, default=150)
    args = p.parse_args()
    bundle = open_bundle(args.bundle, require=("features",))
    cam = GroundCamera.from_manifest(bundle.manifest.camera)
    if cam is None:
        sys.exit("the bundle has no camera (fx, cx, cy, height_m): nothing to measure")
    print(
        "| query -> map | frames | median inliers / ground points | stored lateral, median [10 %, 90 %] | estimated, median [10 %, 90 %] | median abs(est - stored) |"
    )
    print("|---|---:|---|---|---|---:|")
    q10 = lambda a: f"{np.median(a):+.2f} [{np.quantile(a, 0.1):+.2f}, {np.quantile(a, 0.9):+.2f}]"  # noqa: E731
    for pair in args.pairs.split(","):
        query, db = pair.split(":")
        r = measure(bundle, query, db, args.frames, cam)
        if r["n"] == 0:
            print(f"| {query} -> {db} | 0 | | | | |")
            continue
        gap = float(np.median(np.abs(r["est"] - r["table"])))
        print(f"| {query} -> {db} | {r['n']} | {r['inliers']:.0f} / {r['ground']:.0f} "
              f"| {q10(r['table'])} | {q10(r['est'])} | {gap:.2f} |")  # fmt: skip


if __name__ == "__main__":
    main()
