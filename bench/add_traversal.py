"""add-traversal against a full rebuild of the same L+1 map.

From a built bundle, makes two work copies under ``--out`` (the bundle is only read):

* **add**: the bundle without ``--traversal`` (its folder and manifest entry removed,
  its images exported in the ``import csv`` layout), then ``credloc add-traversal`` of
  it back: extraction of its images only, its 2L pairs, the refit;
* **full** (``--full``): the L+1 map from its images: every feature, the vocabulary
  and every index (``build-map``) and all (L+1)L pairs (``build-error-models``).

Both run the CLI's code in this process with the embedded LocalCluster (``--workers``)
and no self-check. Prints wall time and CPU time (this process and its finished worker
processes: the core-seconds, which a loaded machine does not inflate) per stage, the
images extracted and the pair tasks run, and both ratios. ``--project-images`` / ``--project-traversals`` price a
larger map of the same kind (e.g. the paper preset: 21,435 images, 9 database
traversals of ~1,790 plus 3 query traversals) from the measured per-image extraction
and per-localization costs.

    .venv/bin/python bench/add_traversal.py /work/data/paper --traversal sunny_3 --full
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import time
from pathlib import Path

from app.pipeline.mapbuild import build_map
from app.pipeline.modelbuild import build_error_models
from app.pipeline.traversals import add_traversal
from app.storage.bundle import open_bundle


def cpu_s() -> float:
    """CPU seconds of this process and of every child it has waited for (the embedded
    cluster's nannies, which wait for their workers): read after the cluster closed."""
    own, kids = (
        resource.getrusage(resource.RUSAGE_SELF),
        resource.getrusage(resource.RUSAGE_CHILDREN),
    )
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def export_csv(bundle_dir: Path, name: str, out: Path) -> Path:
    bundle = open_bundle(bundle_dir)
    table = bundle.table(name)
    out.mkdir(parents=True, exist_ok=True)
    rows = ["image,image_id,x,y,heading,timestamp,condition"]
    for i in range(len(table)):
        shutil.copy(bundle.image_path(name, i), out / str(table.file[i]))
        rows.append(f"{table.file[i]},{table.image_id[i]},{float(table.x[i])!r},"
                    f"{float(table.y[i])!r},{float(table.heading[i])!r},"
                    f"{float(table.timestamp[i])!r},{table.condition}")  # fmt: skip
    (out / "poses.csv").write_text("\n".join(rows) + "\n")
    return out


def without(bundle_dir: Path, name: str, out: Path) -> Path:
    """A copy of the bundle as it was before ``name`` was driven (the other pairs' records
    kept)."""
    shutil.rmtree(out, ignore_errors=True)
    shutil.copytree(bundle_dir, out, ignore=shutil.ignore_patterns(name))
    for f in out.glob("records/*/**/*.np[yz]"):  # its pair runs and statistics: redone
        if f"__{name}__" in f.name or f.name.startswith((f"pair__{name}__", f"{name}__")):
            f.unlink()
    manifest = json.loads((out / "manifest.json").read_text())  # unopenable until it goes
    manifest["traversals"] = [t for t in manifest["traversals"] if t["name"] != name]
    (out / "manifest.json").write_text(json.dumps(manifest, indent=2))
    # the models and map version of the L+1 map go too (the add publishes them again);
    # the L-map's own models are not needed: add-traversal refits from the records
    shutil.rmtree(out / "error_models", ignore_errors=True)
    for mv in (out / "maps").glob("*.json"):
        if name in json.loads(mv.read_text())["traversals"]:
            mv.unlink()
    return out


def from_images(bundle_dir: Path, out: Path) -> Path:
    """A copy with the manifest, images and tables only (what `credloc import` leaves)."""
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    shutil.copy(bundle_dir / "manifest.json", out / "manifest.json")
    for t in open_bundle(bundle_dir).traversal_names():
        src, dst = bundle_dir / "traversals" / t, out / "traversals" / t
        shutil.copytree(src / "images", dst / "images")
        shutil.copy(src / "images.csv", dst / "images.csv")
    bundle = open_bundle(out)
    bundle.update_manifest(stages={}, feature_preset=None)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("bundle", type=Path)
    ap.add_argument("--traversal", required=True, help="the database traversal to add back")
    ap.add_argument("--full", action="store_true", help="also time the full rebuild")
    ap.add_argument("--workers", type=int, default=None)
    ap.add_argument("--out", type=Path, default=Path("/tmp/credloc-add-bench"))
    ap.add_argument("--project-images", type=int, default=21_435)
    ap.add_argument("--project-traversals", type=int, default=9)
    ap.add_argument("--project-per-traversal", type=int, default=1_790)
    args = ap.parse_args()
    src = open_bundle(args.bundle, require=("features", "index"))
    L = len(src.traversal_names("database")) - 1
    n_new = len(src.table(args.traversal))
    drive = export_csv(args.bundle, args.traversal, args.out / "drive" / args.traversal)
    base = without(args.bundle, args.traversal, args.out / "add")
    t0, c0 = time.perf_counter(), cpu_s()
    added = add_traversal(base, drive, self_check=False, n_workers=args.workers)
    add_s, add_cpu = time.perf_counter() - t0, cpu_s() - c0
    sec = added["seconds"]
    print(f"add-traversal {args.traversal} ({n_new} images) to a map of L = {L}: {add_s:.1f} s, "
          f"{add_cpu:.1f} CPU-s "
          f"(import {sec['import']} s, map {sec['map']} s, models {sec['models']} s; "
          f"{added['error_models']['batch']['tasks']} pair tasks; load {os.getloadavg()[0]:.1f})")  # fmt: skip
    print(f"vocabulary fit: {added['map'].get('vocabulary_fit')}")
    if not args.full:
        return
    full_dir = from_images(args.bundle, args.out / "full")
    t0, c0 = time.perf_counter(), cpu_s()
    build_map(full_dir, progress=False, n_workers=args.workers)
    map_s, map_cpu = time.perf_counter() - t0, cpu_s() - c0
    t0, c0 = time.perf_counter(), cpu_s()
    build_error_models(full_dir, self_check=False, n_workers=args.workers)
    models_s, models_cpu = time.perf_counter() - t0, cpu_s() - c0
    full_s, full_cpu = map_s + models_s, map_cpu + models_cpu
    n_all = sum(len(src.table(t)) for t in src.traversal_names())
    print(f"full rebuild of the L+1 map ({n_all} images): {full_s:.1f} s, {full_cpu:.1f} CPU-s "
          f"(build-map {map_s:.1f} s / {map_cpu:.1f} CPU-s, build-error-models {models_s:.1f} s / "
          f"{models_cpu:.1f} CPU-s; load {os.getloadavg()[0]:.1f})")  # fmt: skip
    print(
        f"add-traversal / full rebuild: {add_s / full_s:.1%} of the wall time, "
        f"{add_cpu / full_cpu:.1%} of the CPU time"
    )
    # per-item CPU costs from the full run: extraction per image, localization per pair frame
    per_image = map_cpu / n_all
    per_loc = models_cpu / ((L + 1) * L * (n_all / (L + 1 + len(src.traversal_names("query")))))
    big_l, per_t, n_big = args.project_traversals, args.project_per_traversal, args.project_images
    add_big = per_t * per_image + 2 * (big_l - 1) * per_t * per_loc
    full_big = n_big * per_image + big_l * (big_l - 1) * per_t * per_loc
    print(
        f"projected for {n_big:,} images, {big_l} database traversals of {per_t:,}: add "
        f"{add_big / 60:.0f} min, full {full_big / 60:.0f} min, ratio {add_big / full_big:.1%}"
    )


if __name__ == "__main__":
    main()
