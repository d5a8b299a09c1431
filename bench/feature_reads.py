"""Per-candidate feature reads: the serving layout (pread) against numpy.memmap and HDF5.

    .venv/bin/python bench/feature_reads.py BUNDLE [--traversal T] [--images 2000] [--reads 3000]

Reads random records of one traversal of a built bundle three ways and prints, per
read, CPU and wall time with the page cache warm and cold (the files evicted with
``posix_fadvise`` before the cold pass), and how much the process's RSS grew:

* ``pread``: :meth:`app.storage.features.FeatureStore.read` (what the localizer does);
* ``memmap``: the same ``<gen>.bin`` opened with ``numpy.memmap``, slices copied out;
* ``hdf5``: hloc's ``features.h5`` (one group per image), exported for the first
  ``--images`` images of the traversal with :func:`export_hloc` (the former layout).

Each read yields the keypoints and descriptors of one image as numpy arrays.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path

import h5py
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from app.storage.bundle import open_bundle  # noqa: E402
from app.storage.hloc_features import write_hloc  # noqa: E402


def rss_mb() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def evict(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)
    finally:
        os.close(fd)


def timed(read: Callable[[int], object], rows: np.ndarray) -> tuple[float, float]:
    cpu, wall = time.process_time(), time.perf_counter()
    for r in rows:
        read(int(r))
    n = len(rows)
    return (time.process_time() - cpu) * 1e3 / n, (time.perf_counter() - wall) * 1e3 / n


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("bundle", type=Path)
    ap.add_argument("--traversal")
    ap.add_argument("--images", type=int, default=2000, help="first N images are read")
    ap.add_argument("--reads", type=int, default=3000)
    args = ap.parse_args()
    bundle = open_bundle(args.bundle, require=("features",))
    t = args.traversal or bundle.traversal_names("database")[0]
    store = bundle.feature_store(t)
    n = min(args.images, len(store))
    h5 = Path(os.environ.get("TMPDIR", "/tmp")) / f"feature_reads_{os.getpid()}.h5"
    write_hloc(h5, store.preset, store.iter(range(n)))
    ids = [str(i) for i in store.image_ids[:n]]
    mm = np.memmap(store.data_path, dtype=np.uint8, mode="r")
    f = h5py.File(h5, "r")
    d = store.dim * store.dtype.itemsize

    def by_memmap(r: int) -> tuple[np.ndarray, np.ndarray]:
        o, k = int(store.offsets[r]), int(store.counts[r])
        kp = np.array(mm[o : o + 8 * k]).view(np.float32).reshape(k, 2)
        return kp, np.array(mm[o + 8 * k : o + (8 + d) * k]).view(store.dtype).reshape(k, -1)

    def by_hdf5(r: int) -> tuple[np.ndarray, np.ndarray]:
        g = f[ids[r]]
        return g["keypoints"][()], g["descriptors"][()]

    ways: dict[str, tuple[Callable[[int], object], Path]] = {
        "pread (serving layout)": (lambda r: store.read(r), store.data_path),
        "numpy.memmap, slices copied": (by_memmap, store.data_path),
        "HDF5 group per image (features.h5)": (by_hdf5, h5),
    }
    rng = np.random.default_rng(0)
    print(f"\n{bundle.root.name}/{t}: {n} images, {args.reads} random reads each; load average "
          f"{os.getloadavg()[0]:.1f}\n")  # fmt: skip
    print("| read | warm: CPU / wall ms | cold: CPU / wall ms | RSS growth MB |")
    print("|---|---:|---:|---:|")
    for name, (read, path) in ways.items():
        rows = rng.integers(0, n, args.reads)
        evict(path)
        before = rss_mb()
        cold = timed(read, rows)
        warm = timed(read, rows)
        print(f"| {name} | {warm[0]:.3f} / {warm[1]:.3f} | {cold[0]:.3f} / {cold[1]:.3f} | "
              f"{rss_mb() - before:.0f} |")  # fmt: skip
    per_image = {"serving layout": store.data_path.stat().st_size / len(store),
                 "features.h5": h5.stat().st_size / n}  # fmt: skip
    print("\nbytes per image: " + ", ".join(f"{k} {v / 1000:.1f} KB" for k, v in per_image.items()))
    f.close()
    h5.unlink()


if __name__ == "__main__":
    main()
