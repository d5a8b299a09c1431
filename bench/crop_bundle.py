"""A smaller map from a bundle: the first N frames of every traversal (images and tables).

    .venv/bin/python bench/crop_bundle.py SRC OUT --frames 700 [--query-stride K]

``--query-stride K`` also keeps only every K-th of those frames of the query-role
traversals (the database ones stay whole): held-out drives at a lower frame rate, for
fleet evaluations whose cost is mostly the drives' feature extraction and matching.

Frames of a simulated traversal are pure functions of (preset, seed, traversal,
frame) and every traversal starts at the route's start, so the first N frames of each
cover the same stretch of road: the crop equals a shorter drive of the same preset
(same conditions, cameras, misalignments). Used to run the `paper` preset's
evaluation within one working session on 2 cores; features are built afresh
(`credloc build-map OUT`).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from app.storage.bundle import MapBundle, open_bundle


def crop(src: Path, out: Path, frames: int, query_stride: int = 1) -> MapBundle:
    s = open_bundle(src)
    source = {**s.manifest.source, "cropped_from": str(src), "frames_per_traversal": frames,
              "query_stride": query_stride}  # fmt: skip
    bundle = MapBundle.create(out, f"{s.manifest.name}-first{frames}", source=source,
                              camera=s.manifest.camera, geodetic_origin=s.manifest.geodetic_origin)  # fmt: skip
    for info in s.manifest.traversals:
        table = s.table(info.name)
        step = query_stride if info.role == "query" else 1
        table = table.subset(np.arange(0, min(frames, len(table)), step))
        files = ((str(f), (s.traversal_dir(info.name) / "images" / str(f)).read_bytes())
                 for f in table.file)  # fmt: skip
        bundle.add_traversal(table, files, role=info.role)
    return bundle


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("src", type=Path)
    p.add_argument("out", type=Path)
    p.add_argument("--frames", type=int, default=700)
    p.add_argument("--query-stride", type=int, default=1)
    args = p.parse_args()
    b = crop(args.src, args.out, args.frames, args.query_stride)
    print(f"{b.root}: {len(b.traversal_names())} traversals x <= {args.frames} frames")


if __name__ == "__main__":
    main()
