"""A smaller map from a bundle: the first N frames of every traversal (images and tables).

    .venv/bin/python bench/crop_bundle.py SRC OUT --frames 700 [--traversals a,b,c]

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


def crop(src: Path, out: Path, frames: int, only: list[str] | None = None) -> MapBundle:
    s = open_bundle(src)
    source = {**s.manifest.source, "cropped_from": str(src), "frames_per_traversal": frames}
    bundle = MapBundle.create(out, f"{s.manifest.name}-first{frames}", source=source,
                              camera=s.manifest.camera, geodetic_origin=s.manifest.geodetic_origin)  # fmt: skip
    for info in s.manifest.traversals:
        if only is not None and info.name not in only:
            continue
        table = s.table(info.name)
        table = table.subset(np.arange(min(frames, len(table))))
        files = ((str(f), (s.traversal_dir(info.name) / "images" / str(f)).read_bytes())
                 for f in table.file)  # fmt: skip
        bundle.add_traversal(table, files, role=info.role)
    return bundle


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("src", type=Path)
    p.add_argument("out", type=Path)
    p.add_argument("--frames", type=int, default=700)
    p.add_argument("--traversals", help="comma-separated names to keep (default: all)")
    args = p.parse_args()
    only = args.traversals.split(",") if args.traversals else None
    b = crop(args.src, args.out, args.frames, only)
    print(f"{b.root}: {len(b.traversal_names())} traversals x <= {args.frames} frames")


if __name__ == "__main__":
    main()
