"""End-to-end localisation latency: decode -> extract -> retrieve -> match -> verify.

    .venv/bin/python bench/localize.py BUNDLE [--queries TRAVERSAL] [--traversals a,b]
        [--size 640x480] [--n 60] [--mode per-traversal|pooled] [--top-n 3]

Queries are the image files of ``--queries`` (default: the bundle's first query-role
traversal, else its first traversal), re-encoded as JPEG at ``--size`` so every query
is the same size; the map is ``--traversals`` (default: role == "database" minus the
query traversal). Prints a markdown table of p50 / p95 ms per stage and end to end
(wall clock around ``localize_bytes``), and the fraction of queries with a fix.

``--make-gp9 OUT --from BUILT_GP`` writes a 9-traversal timing bundle from a built
Gardens Point bundle: day_right and night_right features copied under 9 names
(5 + 4) plus day_left as the query traversal. It is a *timing* map (repeated
traversals), not an accuracy benchmark.
"""

from __future__ import annotations

import argparse
import shutil
import time
from pathlib import Path

import cv2
import numpy as np

from app.pipeline.mapbuild import build_map
from app.services.localizer import Localizer, LocalizerConfig
from app.storage.bundle import MapBundle, open_bundle

STAGES = ("decode", "extract", "retrieve", "read", "match", "verify", "total")


def make_gp9(out: Path, built: Path) -> Path:
    """9 map traversals (5x day_right, 4x night_right) + day_left queries, features copied."""
    src = open_bundle(built, require=("features",))
    bundle = MapBundle.create(out, "gp9-timing", source={"kind": "timing", "from": str(built)},
                              overwrite=True)  # fmt: skip
    plan = [(f"{base}_{k}", base, "database") for k, base in
            enumerate(["day_right"] * 5 + ["night_right"] * 4)] + [("day_left", "day_left", "query")]  # fmt: skip
    for name, base, role in plan:
        table = src.table(base)
        renamed = type(table)(name, table.condition, table.image_id, table.file, table.timestamp,
                              table.x, table.y, table.heading)  # fmt: skip
        files = (
            (str(f), (src.traversal_dir(base) / "images" / str(f)).read_bytes()) for f in table.file
        )
        bundle.add_traversal(renamed, files, role=role)
        shutil.copytree(src.features_dir(base), bundle.features_dir(name))
    bundle.update_manifest(feature_preset=src.manifest.feature_preset)
    build_map(out, progress=False)
    return out


def query_bytes(bundle: MapBundle, traversal: str, size: tuple[int, int], n: int) -> list[bytes]:
    table = bundle.table(traversal)
    rows = np.linspace(0, len(table) - 1, min(n, len(table))).round().astype(int)
    out = []
    for r in rows:
        img = cv2.imread(str(bundle.image_path(traversal, int(r))), cv2.IMREAD_COLOR)
        img = cv2.resize(img, size, interpolation=cv2.INTER_AREA)
        out.append(cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 90])[1].tobytes())
    return out


def run(args: argparse.Namespace) -> None:
    bundle = open_bundle(args.bundle, require=("features", "index"))
    query = args.queries or (bundle.traversal_names("query") or bundle.traversal_names())[0]
    db = args.traversals.split(",") if args.traversals else [
        t for t in bundle.traversal_names("database") if t != query]  # fmt: skip
    cfg = LocalizerConfig(mode=args.mode, top_n=args.top_n, query_keypoints=args.query_keypoints)
    t0 = time.perf_counter()
    loc = Localizer.from_bundle(bundle, traversals=db, config=cfg)
    load_s = time.perf_counter() - t0
    w, h = (int(v) for v in args.size.split("x"))
    data = query_bytes(bundle, query, (w, h), args.n)
    for d in data[:5]:
        loc.localize_bytes(d)  # warm-up: oneDNN kernels, caches
    stages: dict[str, list[float]] = {s: [] for s in STAGES}
    wall, fixes = [], 0
    for d in data:
        t = time.perf_counter()
        r = loc.localize_bytes(d)
        wall.append((time.perf_counter() - t) * 1000.0)
        fixes += r.status == "ok"
        for s in STAGES:
            stages[s].append(r.timings_ms.get(s, 0.0))
    n_cand = args.top_n * len(db)
    print(f"\n{bundle.root.name}: {len(data)} queries of {query} at {w}x{h} against {len(db)} "
          f"traversals ({sum(len(bundle.table(t)) for t in db)} images), {args.mode}, "
          f"top-{args.top_n} -> {n_cand} candidates; preset {loc.preset.name}, "
          f"{loc.query_keypoints} query keypoints; load {load_s:.1f} s; fixes {fixes}/{len(data)}\n")  # fmt: skip
    print("| stage | p50 ms | p95 ms |")
    print("|---|---:|---:|")
    for s in STAGES:
        print(f"| {s} | {np.percentile(stages[s], 50):.1f} | {np.percentile(stages[s], 95):.1f} |")
    print(f"| end to end (wall) | {np.percentile(wall, 50):.1f} | {np.percentile(wall, 95):.1f} |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("bundle", type=Path, nargs="?")
    ap.add_argument("--queries", help="query traversal (its image files are the queries)")
    ap.add_argument("--traversals", help="map traversals, comma-separated")
    ap.add_argument("--size", default="640x480", help="query size WxH after re-encoding")
    ap.add_argument("--n", type=int, default=60, help="number of queries")
    ap.add_argument("--mode", default="per-traversal", choices=["per-traversal", "pooled"])
    ap.add_argument("--top-n", type=int, default=3)
    ap.add_argument("--query-keypoints", type=int, default=None)
    ap.add_argument("--make-gp9", type=Path, help="write the 9-traversal timing bundle here")
    ap.add_argument("--from", dest="built", type=Path, help="built Gardens Point bundle")
    args = ap.parse_args()
    if args.make_gp9:
        if not args.built:
            ap.error("--make-gp9 needs --from BUILT_GARDENS_POINT_BUNDLE")
        args.bundle = make_gp9(args.make_gp9, args.built)
    if args.bundle is None:
        ap.error("give a built BUNDLE (or --make-gp9 OUT --from BUILT_GP)")
    run(args)


if __name__ == "__main__":
    main()
