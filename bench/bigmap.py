"""Fleet-scale serving: one replica on a 127,225-image map, against the small map it tiles.

    .venv/bin/python bench/bigmap.py --from BUILT --out BIG [--images 127225]
        [--traversals 9] [--n 60] [--queries TRAVERSAL]

Makes ``BIG`` (once; a rerun reuses it) by tiling the built map ``BUILT`` and then
serves it and the small reference map with ``credloc serve`` (uvicorn, loopback),
each query sent to one then the other (same machine load for both), and prints:
start-up to ``/readyz``, peak RSS (VmHWM), ``/v1/localize`` p50 / p95 with the
page cache cold (the map's feature files evicted with ``posix_fadvise``) and warm
(the same queries again), the retrieve and read stages per query from the replies'
``timings_ms``, and bytes on disk per image.

What is synthetic: only the size. Every local feature, global descriptor, error
model and vocabulary is the built map's own (real XFeat features of its images);
big traversal k repeats database traversal k mod L of ``BUILT`` as many times as
it takes (``<image_id>~<tile>``, positions moved 2 km further per tile, global
descriptors with a little noise so the tiles are not exact ties). Big traversals
past the L real ones (named ``<base>-tile<k>``: traversal names are plain) get a copy of
their base's error model. Image files are not
copied (a replica never reads map images). The answers are not an accuracy figure:
they are timed on a map 127k images large whose records have real sizes.

The small reference is ``BUILT`` itself when it has as many database traversals as
the big map; otherwise ``BIG-small``, the same tiling with each traversal as long as
its base, so both maps give a query the same number of candidates (top-n of each
traversal) and differ only in how many images each traversal holds.

Both maps are served with ``CREDLOC_LOCALIZER__FEATURE_CACHE_MB=0`` so every
candidate is read from the feature files (the cache would otherwise serve the
repeated queries), and with ``--index-kind auto`` for the big map's indexes (HNSW
above 4,096 images per traversal, as ``credloc build-map --index-kind auto`` does).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import httpx
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from app.domain.retrieval.faiss_index import build_index  # noqa: E402
from app.storage.bundle import MapBundle, TraversalInfo, open_bundle  # noqa: E402
from app.storage.feature_writer import FeatureStoreWriter  # noqa: E402
from app.storage.globals import (  # noqa: E402
    load_global_descriptors,
    save_global_descriptors,
    save_index,  # noqa: E402
)
from app.storage.model_versions import ErrorModelStore  # noqa: E402
from app.storage.tables import OPTIONAL_COLUMNS, TraversalTable  # noqa: E402
from bench.api import wait_ready  # noqa: E402
from bench.localize import query_bytes  # noqa: E402
from tests.loopback import free_port  # noqa: E402

TILE_SHIFT_M = 2000.0
CHUNK = 512


def plan(src: MapBundle, images: int | None, traversals: int) -> list[tuple[str, str, int]]:
    """(name, base traversal, n_images) per traversal; sizes sum to ``images``.

    ``images`` None: each traversal as long as its base (the small reference map).
    """
    bases = src.traversal_names("database")
    if images is None:
        sizes = [len(src.table(bases[k % len(bases)])) for k in range(traversals)]
    else:
        sizes = [images // traversals + (k < images % traversals) for k in range(traversals)]
    return [(b if k < len(bases) else f"{b}-tile{k}", b, n)
            for k, n in enumerate(sizes) for b in [bases[k % len(bases)]]]  # fmt: skip


def make_big(src_root: Path, out: Path, images: int | None, traversals: int) -> MapBundle:
    src = open_bundle(src_root, require=("features", "index"))
    if (out / "READY").is_file():
        return open_bundle(out, require=("features", "index"))
    big = MapBundle.create(out, f"{src.manifest.name}-x{images or 'base'}", overwrite=True,
                           source={"kind": "bigmap-tiled", "from": str(src_root), "images": images},
                           camera=src.manifest.camera, geodetic_origin=src.manifest.geodetic_origin)  # fmt: skip
    big.update_manifest(feature_preset=src.manifest.feature_preset)
    infos = []
    for k, (name, base, n) in enumerate(plan(src, images, traversals)):
        t0 = time.perf_counter()
        _tile_traversal(src, big, name, base, n, seed=k)
        infos.append(TraversalInfo(name, src.info(base).condition, "database", n))
        print(f"  {name}: {n} images from {base} ({time.perf_counter() - t0:.0f} s)", flush=True)
    shutil.copytree(src.vocabulary_dir, big.vocabulary_dir)
    stages = {s: {**v, "n_images": {i.name: i.n_images for i in infos}}
              for s, v in src.manifest.stages.items() if s in ("features", "index")}  # fmt: skip
    big.update_manifest(traversals=tuple(infos), stages=stages)
    _copy_error_models(src, big, plan(src, images, traversals))
    (out / "READY").write_text("tiled\n")
    return open_bundle(out, require=("features", "index"))


def _tile_traversal(
    src: MapBundle, big: MapBundle, name: str, base: str, n: int, seed: int
) -> None:
    table = src.table(base)
    m = len(table)
    idx = np.arange(n) % m
    tile = np.arange(n) // m
    ids = np.array([f"{i}~{j}" for i, j in zip(table.image_id[idx], tile, strict=True)])
    opt = {c: (None if getattr(table, c) is None else getattr(table, c)[idx])
           for c in OPTIONAL_COLUMNS}  # fmt: skip
    tiled = TraversalTable(name, table.condition, ids, table.file[idx],
                           table.timestamp[idx] + tile * (np.ptp(table.timestamp) + 1.0),
                           table.x[idx], table.y[idx] + TILE_SHIFT_M * tile, table.heading[idx],
                           **opt)  # fmt: skip
    big.traversal_dir(name).mkdir(parents=True, exist_ok=True)
    tiled.write_csv(big.traversal_dir(name) / "images.csv")
    with src.feature_store(base) as store:
        writer = FeatureStoreWriter(big.features_dir(name), store.preset, store.dtype, ids)
        for rows in writer.chunks(writer.todo_rows(), CHUNK):
            writer.write_chunk(rows, [store.read(int(idx[r])) for r in rows])
    writer.publish()
    g = load_global_descriptors(src.global_path(base))[idx]
    rng = np.random.default_rng(seed)
    g = g + rng.normal(0.0, 0.01 / np.sqrt(g.shape[1]), g.shape).astype(np.float32)
    g /= np.linalg.norm(g, axis=1, keepdims=True)
    save_global_descriptors(big.global_path(name), g)
    save_index(big.index_path(name), build_index(g, "auto"))


def _copy_error_models(src: MapBundle, big: MapBundle, layout: list[tuple[str, str, int]]) -> None:
    store = ErrorModelStore(src.error_models_dir)
    version = store.current()
    if version is None:
        raise SystemExit(f"{src.root}: no error models; run `credloc build-error-models` first")
    dst = big.error_models_dir / version
    shutil.copytree(store.path(version), dst)
    meta = json.loads((dst / "meta.json").read_text())
    for name, base, _ in layout:
        if name != base:  # synthetic traversal: its base's model under its own name
            shutil.copy(dst / f"{base}.json", dst / f"{name}.json")
    meta["traversals"] = [name for name, _, _ in layout]
    (dst / "meta.json").write_text(json.dumps(meta, indent=2))
    ErrorModelStore(big.error_models_dir).set_current(version)


# -- measuring ------------------------------------------------------------------------
def evict(bundle: MapBundle) -> None:
    """Drop the map's feature files from the page cache (this map only, no root needed)."""
    for t in bundle.traversal_names():
        for p in bundle.features_dir(t).glob("*.bin"):
            fd = os.open(p, os.O_RDONLY)
            try:
                os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)
            finally:
                os.close(fd)


def peak_rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def disk_per_image(bundle: MapBundle) -> dict[str, float]:
    names = bundle.traversal_names()
    n = sum(len(bundle.table(t)) for t in names)

    def size(paths: list[Path]) -> float:
        return sum(p.stat().st_size for p in paths if p.is_file()) / n / 1000

    return {
        "features": size([p for t in names for p in bundle.features_dir(t).rglob("*")]),
        "global": size([bundle.global_path(t) for t in names]),
        "index": size([bundle.index_path(t) for t in names]),
        "table": size([bundle.traversal_dir(t) / "images.csv" for t in names]),
    }


def start(bundle: MapBundle) -> tuple[subprocess.Popen, str, float]:
    """``credloc serve`` on ``bundle`` (feature cache off); returns it, its URL, start-up s."""
    port = free_port()
    env = dict(os.environ, CREDLOC_MAP_DIR=str(bundle.root.resolve()),
               CREDLOC_LOCALIZER__FEATURE_CACHE_MB="0", PYTHONPATH=str(ROOT))  # fmt: skip
    t0 = time.perf_counter()
    proc = subprocess.Popen([sys.executable, "-m", "app.cli", "serve", "--port", str(port)],
                            env=env, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)  # fmt: skip
    url = f"http://127.0.0.1:{port}"
    try:
        wait_ready(url)
    except BaseException:
        proc.terminate()
        raise
    return proc, url, time.perf_counter() - t0


def cpu_s(pid: int) -> float:
    """CPU seconds (user + system, all threads) a process has used so far."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def post(c: httpx.Client, url: str, data: bytes, pid: int) -> dict:
    """One request: wall ms, the server's CPU ms for it (robust to machine load), stages."""
    cpu, t = cpu_s(pid), time.perf_counter()
    r = c.post(f"{url}/v1/localize", files={"image": ("q.jpg", data, "image/jpeg")})
    wall = (time.perf_counter() - t) * 1000
    r.raise_for_status()
    return {"wall": wall, "cpu": (cpu_s(pid) - cpu) * 1000, **r.json().get("timings_ms", {})}


def measure(bundles: dict[str, MapBundle], images: list[bytes], warmup: list[bytes]) -> dict:
    """Start each replica alone (start-up), then alternate every query between them.

    Alternating puts both maps under the same machine load at every moment, which a
    shared machine needs for the ratio of their latencies to mean anything.
    """
    procs: dict[str, tuple[subprocess.Popen, str, float]] = {}
    out: dict[str, dict] = {k: {"cold": [], "warm": []} for k in bundles}
    try:
        for key, b in bundles.items():
            procs[key] = start(b)
            out[key]["startup_s"] = procs[key][2]
            out[key]["rss_ready_mb"] = peak_rss_mb(procs[key][0].pid)
            out[key]["startup_cpu_s"] = cpu_s(procs[key][0].pid)
        with httpx.Client(timeout=300) as c:
            for data in warmup:  # torch / oneDNN kernels
                for proc, url, _ in procs.values():
                    post(c, url, data, proc.pid)
            for name in ("cold", "warm"):
                if name == "cold":
                    for b in bundles.values():
                        evict(b)
                for data in images:
                    for key, (proc, url, _) in procs.items():
                        out[key][name].append(post(c, url, data, proc.pid))
        for key, (proc, _, _) in procs.items():
            out[key]["rss_peak_mb"] = peak_rss_mb(proc.pid)
    finally:
        for proc, _, _ in procs.values():
            proc.terminate()
            proc.wait(60)
    return out


def p(rows: list[dict], key: str, q: float) -> float:
    return float(np.percentile([r.get(key, 0.0) for r in rows], q))


def report(results: dict[str, dict], bundles: dict[str, MapBundle], n: int, query: str,
           load: tuple[float, float, float]) -> None:  # fmt: skip
    print(f"\nqueries: {n} images of {query}, 1 client, feature cache off, alternating maps; "
          f"load average before {load[0]:.1f}, after {os.getloadavg()[0]:.1f}\n")  # fmt: skip
    print("| map | images | start-up to /readyz s (server CPU s) | peak RSS MB | "
          "localize p50 / p95 ms, warm | cold | server CPU ms per request p50, warm | "
          "retrieve p50 ms | read p50 ms, warm / cold | disk KB/image: features + global + index |")  # fmt: skip
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for key, r in results.items():
        b = bundles[key]
        n_img = sum(len(b.table(t)) for t in b.traversal_names("database"))
        d = disk_per_image(b)
        w, c = r["warm"], r["cold"]
        print(f"| {key} | {n_img:,} | {r['startup_s']:.1f} ({r['startup_cpu_s']:.1f}) | "
              f"{r['rss_peak_mb']:.0f} | {p(w, 'wall', 50):.0f} / {p(w, 'wall', 95):.0f} | "
              f"{p(c, 'wall', 50):.0f} / {p(c, 'wall', 95):.0f} | {p(w, 'cpu', 50):.0f} | "
              f"{p(w, 'retrieve', 50):.1f} | {p(w, 'read', 50):.1f} / {p(c, 'read', 50):.1f} | "
              f"{d['features']:.1f} + {d['global']:.1f} + {d['index']:.1f} = "
              f"{d['features'] + d['global'] + d['index']:.1f} |")  # fmt: skip
    for what in ("wall", "cpu"):
        ratio = p(results["big"]["warm"], what, 50) / p(results["small"]["warm"], what, 50)
        print(f"big / small localize p50 ({what}, warm): {ratio:.2f}x")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--from", dest="src", type=Path, required=True, help="a built map with models")
    ap.add_argument("--out", type=Path, required=True, help="where the big map is made (reused)")
    ap.add_argument("--images", type=int, default=127_225)
    ap.add_argument("--traversals", type=int, default=9)
    ap.add_argument("--n", type=int, default=60, help="measured queries per pass")
    ap.add_argument("--queries", help="query traversal of --from (default: its first query one)")
    args = ap.parse_args()
    t0 = time.perf_counter()
    big = make_big(args.src, args.out, args.images, args.traversals)
    print(f"big map ready at {big.root} ({time.perf_counter() - t0:.0f} s)", flush=True)
    src = open_bundle(args.src, require=("features", "index"))
    small = src  # the reference: the built map itself, or as many traversals as the big one
    if len(src.traversal_names("database")) != args.traversals:
        small = make_big(args.src, args.out.with_name(args.out.name + "-small"), None,
                         args.traversals)  # fmt: skip
    query = args.queries or (src.traversal_names("query") or src.traversal_names())[0]
    images = query_bytes(src, query, (640, 480), args.n)
    warmup = images[:5]  # the cold pass evicts the feature files after it
    bundles = {"small": small, "big": big}
    load = os.getloadavg()
    results = measure(bundles, images, warmup)
    report(results, bundles, len(images), query, load)


if __name__ == "__main__":
    main()
