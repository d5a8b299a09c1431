"""How build-error-models' cross-validation scales with Dask workers, and what a 127k-image
rebuild would take.

Runs the pair tasks of a built bundle (all ordered database pairs, or the first
``--pairs``, spread over the database traversals) on an embedded LocalCluster of 1, 2,
... workers, each time into a fresh records folder under ``--out`` (the bundle itself is
only read), and prints per worker count: wall time, localizations, core-seconds per
localization, the per-pair cost at this map's traversal size, and the speed-up.
Extraction is timed on ``--extract-images`` images of one traversal (one thread, as a
build-map task runs it). The projection prices a map of 127,225 images in 9 traversals
(the paper's Ithaca365-sized map) from those per-item costs: 72 ordered pairs of
14,136 query frames each, 127,225 extractions, on 8 and 64 workers, assuming the
measured per-worker efficiency holds (tasks are independent; the client only joins
files).

    .venv/bin/python bench/cluster_scaling.py /work/data/paper --workers 1,2 --pairs 8
"""

from __future__ import annotations

import argparse
import os
import shutil
import time
from pathlib import Path

import numpy as np

from app.pipeline.cluster import BatchCluster
from app.pipeline.crossval import records_key
from app.pipeline.pairs import PAIR_CHUNK_ROWS, compute_pairs
from app.services.localizer import LocalizerConfig
from app.storage.bundle import open_bundle

BIG_IMAGES, BIG_TRAVERSALS = 127_225, 9


def pick_pairs(database: list[str], n: int | None) -> list[tuple[str, str]]:
    pairs = [(q, m) for q in database for m in database if q != m]
    if n is None or n >= len(pairs):
        return pairs
    step = len(pairs) / n  # spread: every database traversal gets some
    return [pairs[int(i * step)] for i in range(n)]


def time_pairs(bundle_dir: Path, pairs: list[tuple[str, str]], workers: int, out: Path,
               chunk: int) -> dict[str, float]:  # fmt: skip
    bundle = open_bundle(bundle_dir, require=("features", "index"))
    cache = out / f"records_w{workers}"
    shutil.rmtree(cache, ignore_errors=True)
    key = records_key(bundle, LocalizerConfig())
    with BatchCluster(n_workers=workers) as cluster:
        t0 = time.perf_counter()
        cluster.client.wait_for_workers(workers)
        started = time.perf_counter() - t0
        cpu0 = worker_cpu(cluster)
        t0 = time.perf_counter()
        compute_pairs(cluster, bundle, pairs, cache, key, chunk_rows=chunk)
        wall = time.perf_counter() - t0
        cpu = worker_cpu(cluster) - cpu0
    n = sum(len(bundle.table(q)) for q, _ in pairs)
    return {"workers": workers, "start_s": started, "wall_s": wall, "localizations": n,
            "core_s_per_loc": wall * workers / n, "cpu_s_per_loc": cpu / n,
            "load": os.getloadavg()[0]}  # fmt: skip


def worker_cpu(cluster: BatchCluster) -> float:
    """CPU seconds the workers' processes have used: the per-item cost a loaded machine
    does not inflate (wall time on a shared machine counts other people's work)."""
    return float(sum(cluster.client.run(time.process_time).values()))


def time_extraction(bundle_dir: Path, n_images: int) -> float:
    """CPU seconds per image to extract (decode + XFeat + dense VLAD), one thread."""
    from app.domain.features.presets import get_preset, make_extractor
    from app.domain.features.vlad import vlad
    from app.domain.imageio import load_image
    from app.domain.threads import single_threaded
    from app.storage.globals import load_vocabulary

    single_threaded()
    bundle = open_bundle(bundle_dir)
    preset = get_preset(bundle.manifest.feature_preset or "xfeat-1024")
    extractor = make_extractor(preset)
    centroids = load_vocabulary(bundle.vocabulary_dir).centroids
    t = bundle.traversal_names("database")[0]
    rows = np.linspace(0, len(bundle.table(t)) - 1, n_images).round().astype(int)
    extractor.extract(load_image(bundle.image_path(t, 0).read_bytes(), preset.long_side), 16, True)
    t0 = time.process_time()  # one thread: CPU time is the core-seconds, load or not
    for i in rows:
        img = load_image(bundle.image_path(t, int(i)).read_bytes(), preset.long_side)
        feats = extractor.extract(img, preset.max_keypoints, True)
        if feats.dense is not None:
            vlad(feats.dense, centroids)
    return (time.process_time() - t0) / len(rows)


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("bundle", type=Path)
    ap.add_argument("--workers", default="1,2", help="comma-separated worker counts")
    ap.add_argument("--pairs", type=int, default=None, help="ordered pairs to time (default: all)")
    ap.add_argument("--pair-chunk", type=int, default=PAIR_CHUNK_ROWS)
    ap.add_argument("--extract-images", type=int, default=40)
    ap.add_argument("--out", type=Path, default=Path("/tmp/credloc-cluster-bench"))
    args = ap.parse_args()
    bundle = open_bundle(args.bundle, require=("features", "index"))
    database = bundle.traversal_names("database")
    pairs = pick_pairs(database, args.pairs)
    per_trav = np.mean([len(bundle.table(t)) for t in database])
    print(f"{args.bundle}: {len(database)} database traversals, ~{per_trav:.0f} images each; "
          f"timing {len(pairs)} of {len(database) * (len(database) - 1)} ordered pairs")  # fmt: skip
    rows = [time_pairs(args.bundle, pairs, int(w), args.out, args.pair_chunk)
            for w in args.workers.split(",")]  # fmt: skip
    base = rows[0]["wall_s"] * rows[0]["workers"]
    print(
        "\n| workers | cluster start | wall | localizations | core-s / localization | "
        "worker CPU / localization | per pair (this map, CPU) | speed-up | load (1 min) |"
    )
    print("|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        print(f"| {r['workers']} | {r['start_s']:.1f} s | {r['wall_s']:.1f} s | {r['localizations']} "
              f"| {r['core_s_per_loc'] * 1000:.1f} ms | {r['cpu_s_per_loc'] * 1000:.1f} ms "
              f"| {r['cpu_s_per_loc'] * per_trav:.1f} core-s "
              f"| {base / r['wall_s']:.2f}x | {r['load']:.1f} |")  # fmt: skip
    ext = time_extraction(args.bundle, args.extract_images)
    loc = rows[0]["cpu_s_per_loc"]  # CPU, one worker: the least contended figure
    # per-worker efficiency from CPU per item (a worker beside others pays for shared
    # memory bandwidth and caches); the wall-time speed-up above also pays for the load
    e = min(1.0, min(loc / r["cpu_s_per_loc"] for r in rows))
    big_per_trav = BIG_IMAGES / BIG_TRAVERSALS
    locs = BIG_TRAVERSALS * (BIG_TRAVERSALS - 1) * big_per_trav
    print(
        f"\nextraction: {ext * 1000:.0f} ms per image on one thread ({args.extract_images} images)"
    )
    print(f"projection for {BIG_IMAGES:,} images in {BIG_TRAVERSALS} traversals: {locs:,.0f} "
          f"localizations ({loc * big_per_trav / 60:.1f} core-min per pair), "
          f"{BIG_IMAGES:,} extractions; per-worker CPU efficiency {e:.2f} (worst measured), "
          f"every worker on its own core\n")  # fmt: skip
    print("| workers | build-map extraction | build-error-models pairs | rebuild |")
    print("|---:|---:|---:|---:|")
    for w in (8, 64):
        x, p = BIG_IMAGES * ext / (w * e), locs * loc / (w * e)
        print(f"| {w} | {x / 3600:.2f} h | {p / 3600:.2f} h | {(x + p) / 3600:.2f} h |")


if __name__ == "__main__":
    main()
