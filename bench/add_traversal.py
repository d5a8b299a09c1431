"""add-traversal against a full rebuild of the same L+1 map.

From a built bundle, makes two work copies under ``--out`` (the bundle is only read):

* **add**: the bundle without ``--traversal`` (its folder, manifest entry, pair records
  and condition statistics removed, its images exported in the ``import csv`` layout),
  then ``credloc add-traversal`` of it back: extraction of its images only, its 2L pairs
  (computed afresh: no record of it is left), the refit from the stored and new records;
* **full** (``--full``): the L+1 map from its images (what ``credloc import`` leaves):
  every feature, the vocabulary and every index (``build-map``) and all (L+1)L pairs
  (``build-error-models``), in a fresh bundle, so nothing is cached.

``--full-traversals a,b,c`` measures the full rebuild on those traversals only (every
frame; the same stages and code) and *computes* the full L+1 rebuild from its measured
costs: the client-side part of build-map (pilot k-means on at most ``kmeans_images``
images, PCA, indexes), the workers' extraction CPU per image x all images, the workers'
CPU per pair x (L+1)L pairs, and the refit of the add (same records, same fit). Use it
when the full rebuild from images is too long to run.

Both run the CLI's code in this process with the embedded LocalCluster (``--workers``)
and no self-check. Prints wall time and CPU time per stage, split into this process
(client: pilot, vocabulary, PCA, indexes, fit, scheduler) and the workers (extraction,
pair tasks): the core-seconds, which a loaded machine does not inflate, are the
comparable figure. ``--project-*`` prices a larger map of the same kind (the full
`paper` preset: 21,435 images, 9 database traversals of ~1,790 frames) from the
measured per-image and per-pair costs.

    .venv/bin/python bench/add_traversal.py BUNDLE --traversal snow_3 --full-traversals sunny_1,night_1,snow_1
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import time
from pathlib import Path
from typing import Any

import numpy as np
import psutil

from app.pipeline.cluster import BatchCluster, Progress
from app.pipeline.mapbuild import build_map
from app.pipeline.modelbuild import build_error_models
from app.pipeline.traversals import add_traversal
from app.storage.bundle import open_bundle
from app.storage.model_versions import ErrorModelStore


def cpu_split() -> tuple[float, float]:
    """(this process, every other process it started) CPU seconds so far: the workers and
    nannies of the embedded cluster while they run (psutil) plus those it has waited for."""
    own, kids = (
        resource.getrusage(resource.RUSAGE_SELF),
        resource.getrusage(resource.RUSAGE_CHILDREN),
    )
    others = kids.ru_utime + kids.ru_stime
    for child in psutil.Process().children(recursive=True):
        try:
            t = child.cpu_times()
        except psutil.Error:  # gone between the listing and the read
            continue
        others += t.user + t.system + t.children_user + t.children_system
    return own.ru_utime + own.ru_stime, others


class Stages:
    """Wall and CPU (client, workers) between named marks."""

    def __init__(self) -> None:
        self.marks: list[tuple[str, float, float, float]] = []
        self.mark("start")

    def mark(self, name: str) -> None:
        self.marks.append((name, time.perf_counter(), *cpu_split()))

    def spans(self) -> dict[str, dict[str, float]]:
        out = {}
        for (_, w0, c0, k0), (name, w1, c1, k1) in zip(self.marks, self.marks[1:], strict=False):
            out[name] = {"wall": w1 - w0, "client": c1 - c0, "workers": k1 - k0}
        return out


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


def from_images(bundle_dir: Path, out: Path, only: list[str] | None = None) -> Path:
    """A copy with the manifest, images and tables only (what `credloc import` leaves), of
    every traversal or of ``only``."""
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    names = only or open_bundle(bundle_dir).traversal_names()
    manifest = json.loads((bundle_dir / "manifest.json").read_text())
    manifest["traversals"] = [t for t in manifest["traversals"] if t["name"] in names]
    (out / "manifest.json").write_text(json.dumps(manifest, indent=2))
    for t in names:
        src, dst = bundle_dir / "traversals" / t, out / "traversals" / t
        shutil.copytree(src / "images", dst / "images")
        shutil.copy(src / "images.csv", dst / "images.csv")
    bundle = open_bundle(out)
    bundle.update_manifest(stages={}, feature_preset=None)
    return out


def _import_task_modules() -> None:
    import app.pipeline.extraction
    import app.pipeline.pairs  # noqa: F401


def startup_cpu(workers: int | None) -> dict[str, float]:
    """Wall and CPU of starting an embedded cluster and importing what its tasks import
    (torch, the extractor, the localizer): paid once per build command, not per item."""
    st = Stages()
    with BatchCluster(n_workers=workers) as cluster:
        cluster.client.wait_for_workers(cluster.n_workers)
        cluster.client.run(_import_task_modules)
        st.mark("startup")
    return st.spans()["startup"]


def _models(bundle_dir: Path) -> tuple[dict[str, Any], str]:
    """CURRENT's model files (fitting timestamps dropped) and its map version."""
    store = ErrorModelStore(bundle_dir / "error_models")
    version = store.current()
    if version is None:
        raise SystemExit(f"{bundle_dir}: no error models to compare with")
    files = {}
    for path in sorted(store.path(version).glob("*.json")):
        if path.name != "meta.json":
            files[path.name] = json.loads(path.read_text())
            files[path.name].pop("fitted_at", None)
    return files, store.meta(version)["map_version"]


def _numbers(d: Any, at: str = "") -> dict[str, Any]:
    if isinstance(d, dict):
        return {k: v for key, x in d.items() for k, v in _numbers(x, f"{at}/{key}").items()}
    if isinstance(d, list):
        return {k: v for i, x in enumerate(d) for k, v in _numbers(x, f"{at}[{i}]").items()}
    return {at: d}


def _npz_equal(a: Path, b: Path) -> bool:
    def same(u: np.ndarray, v: np.ndarray) -> bool:  # NaN (no fix) equals NaN
        return np.array_equal(u, v, equal_nan=u.dtype.kind in "fc" and v.dtype.kind in "fc")

    with np.load(a) as x, np.load(b) as y:
        return x.files == y.files and all(same(x[k], y[k]) for k in x.files)


def compare(source: Path, added: Path, name: str) -> None:
    """The add's ``name`` (features, descriptors, its 2L pair runs) and models against the
    source's, which build-map + build-error-models made for the same L+1 map."""
    ta, tr = added / "traversals" / name, source / "traversals" / name
    la, lr = (json.loads((t / "features" / "layout.json").read_text()) for t in (ta, tr))
    same = {
        "local features": (ta / "features" / la["data"]).read_bytes()
        == (tr / "features" / lr["data"]).read_bytes(),
        "their table": _npz_equal(ta / "features" / la["table"], tr / "features" / lr["table"]),
        "global descriptors": np.array_equal(
            np.load(ta / "global.npy"), np.load(tr / "global.npy")
        ),
        "index": (ta / "index.faiss").read_bytes() == (tr / "index.faiss").read_bytes(),
    }
    print(f"{name} against the full build's: " + ", ".join(
        f"{k} {'identical' if v else 'DIFFER'}" for k, v in same.items()))  # fmt: skip
    mine = sorted(p for p in added.glob("records/*/pair__*.npz") if f"__{name}__" in p.name)
    worst = []
    for p in mine:  # the same pair under the source's table fingerprint
        ref = next(p.parent.relative_to(added).joinpath(r.name) for r in
                   (source / p.parent.relative_to(added)).glob(p.name.rsplit("__", 1)[0] + "__*"))  # fmt: skip
        if not _npz_equal(p, source / ref):
            worst.append(p.name)
    print(f"{len(mine)} new pair runs against the full build's: "
          f"{'every array identical' if not worst else 'differ in ' + ', '.join(worst[:6])}")  # fmt: skip
    (ma, va), (mr, vr) = _models(added), _models(source)
    if ma == mr:
        print(f"models: bit-identical ({len(ma)} files); map version {va} and {vr}")
        return
    rel = 0.0
    for f in ma.keys() | mr.keys():
        na, nr = _numbers(ma.get(f, {})), _numbers(mr.get(f, {}))
        for k in na.keys() | nr.keys():
            x, y = na.get(k), nr.get(k)
            if isinstance(x, float | int) and isinstance(y, float | int):
                rel = max(rel, abs(x - y) / max(abs(y), 1e-300))
            elif x != y:
                print(f"  models differ: {f}{k}: {x!r:.60} against {y!r:.60}")
    print(f"models: largest relative difference of a number {rel:.3g}; map version {va} and {vr}")


def row(stage: str, span: dict[str, float], items: str) -> str:
    total = span["client"] + span["workers"]
    return (f"| {stage} | {span['wall']:.1f} s | {span['client']:.1f} | {span['workers']:.1f} "
            f"| {total:.1f} | {items} |")  # fmt: skip


def full_rebuild(
    bundle_dir: Path, out: Path, only: list[str] | None, workers: int | None
) -> tuple[dict[str, dict[str, float]], int, int]:
    """build-map + build-error-models from images (of ``only``): stage spans, images,
    pairs."""
    full_dir = from_images(bundle_dir, out, only)
    bundle = open_bundle(full_dir)
    n_img = sum(len(bundle.table(t)) for t in bundle.traversal_names())
    n_db = len(bundle.traversal_names("database"))
    st = Stages()
    build_map(full_dir, progress=False, n_workers=workers)
    st.mark("build-map")
    build_error_models(full_dir, self_check=False, n_workers=workers)
    st.mark("build-error-models")
    return st.spans(), n_img, n_db * (n_db - 1)


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("bundle", type=Path)
    ap.add_argument("--traversal", required=True, help="the database traversal to add back")
    ap.add_argument("--full", action="store_true", help="also time the full rebuild")
    ap.add_argument("--full-traversals", help="measure the full rebuild on these (a,b,c) only "
                    "and compute the full one from their per-image and per-pair costs")  # fmt: skip
    ap.add_argument("--compare", action="store_true", help="compare the add's pair runs and "
                    "models with the bundle's own (its build-error-models of the same map)")  # fmt: skip
    ap.add_argument("--workers", type=int, default=None)
    ap.add_argument("--out", type=Path, default=Path("/tmp/credloc-add-bench"))
    ap.add_argument("--project-images", type=int, default=21_435)
    ap.add_argument("--project-traversals", type=int, default=9)
    ap.add_argument("--project-per-traversal", type=int, default=1_790)
    args = ap.parse_args()
    src = open_bundle(args.bundle, require=("features", "index"))
    database = src.traversal_names("database")
    L, n_new = len(database) - 1, len(src.table(args.traversal))
    n_all = sum(len(src.table(t)) for t in src.traversal_names())
    print(f"{args.bundle}: {len(src.traversal_names())} traversals, {n_all} images; adding "
          f"{args.traversal} ({n_new} images) to the other L = {L}; load {os.getloadavg()}")  # fmt: skip
    drive = export_csv(args.bundle, args.traversal, args.out / "drive" / args.traversal)
    base = without(args.bundle, args.traversal, args.out / "add")
    st = Stages()

    def stage(name: str) -> Progress | None:  # add_traversal calls it as each stage starts
        st.mark({"features": "import", "cross-validation": "map"}.get(name, name))
        return None

    added = add_traversal(base, drive, self_check=False, n_workers=args.workers, progress=stage)
    st.mark("models")
    add = st.spans()
    add_total = {k: sum(s[k] for s in add.values()) for k in ("wall", "client", "workers")}
    tasks = added["error_models"]["batch"]["tasks"]
    fresh = added["error_models"]["batch"]
    print(f"vocabulary fit: {added['map'].get('vocabulary_fit')}; pair batch: {fresh}")
    print(f"load after the add: {os.getloadavg()}")
    print("\n| stage | wall | CPU client (s) | CPU workers (s) | CPU total (s) | work |")
    print("|---|---:|---:|---:|---:|---|")
    print(row("add: cluster start + import", add["import"], f"{n_new} images copied in"))
    print(row("add: build-map --keep-vocabulary", add["map"], f"{n_new} images extracted"))
    print(row("add: pairs + refit", add["models"], f"{tasks} pair tasks, refit on all "
              f"{(L + 1) * L} pairs"))  # fmt: skip
    print(row("**add-traversal**", add_total, ""))
    add_cpu = add_total["client"] + add_total["workers"]
    if args.compare:
        compare(args.bundle, base, args.traversal)
    if not (args.full or args.full_traversals):
        return
    only = args.full_traversals.split(",") if args.full_traversals else None
    full, n_img, n_pairs = full_rebuild(args.bundle, args.out / "full", only, args.workers)
    start = startup_cpu(args.workers)
    print(f"load after the full rebuild: {os.getloadavg()}")
    label = "full rebuild" if only is None else f"full rebuild of {','.join(only)}"
    print(row(f"{label}: build-map", full["build-map"], f"{n_img} images"))
    print(row(f"{label}: build-error-models", full["build-error-models"], f"{n_pairs} pairs"))
    print(row("cluster start + task imports", start, "once per build command"))
    per_image = (full["build-map"]["workers"] - start["workers"]) / n_img
    per_pair = (full["build-error-models"]["workers"] - start["workers"]) / n_pairs
    add_per_pair = add["models"]["workers"] / (2 * L)  # its cluster started in the map stage
    add_per_image = (add["map"]["workers"] - start["workers"]) / n_new
    print(f"\nmeasured CPU (workers, less one cluster start): extraction {per_image:.3f} s / "
          f"image in the full build-map (the add's: {add_per_image:.3f}), {per_pair:.1f} s / pair "
          f"in the full build-error-models (the add's {2 * L} pairs: {add_per_pair:.1f})")  # fmt: skip
    if only is None:
        full_cpu = sum(s["client"] + s["workers"] for s in full.values())
        full_wall = sum(s["wall"] for s in full.values())
        print(f"add-traversal / full rebuild: {add_total['wall'] / full_wall:.1%} of the wall "
              f"time, {add_cpu / full_cpu:.1%} of the CPU time")  # fmt: skip
    else:  # the full L+1 rebuild from the subset's measured costs
        n_other = (L + 1) * L - 2 * L  # the full rebuild's pairs the add did not run
        fixed_map = full["build-map"]["client"]
        refit = add["models"]["client"]
        starts = 2 * start["workers"]  # build-map and build-error-models each start one
        new_pairs = add["models"]["workers"]  # the 2L pairs of the new one, as measured
        full_cpu = fixed_map + per_image * n_all + new_pairs + per_pair * n_other + refit + starts
        print(f"computed full rebuild of the L+1 = {L + 1} map: {fixed_map:.0f} (client side of "
              f"build-map, measured on the subset) + {per_image:.3f} x {n_all} images + "
              f"{new_pairs:.0f} ({args.traversal}'s {2 * L} pairs as the add measured them) + "
              f"{per_pair:.1f} x {n_other} other pairs + {refit:.0f} (the add's refit on the "
              f"same records) + {starts:.0f} (two cluster starts) = {full_cpu:.0f} CPU-s")  # fmt: skip
        print(f"add-traversal / full rebuild: {add_cpu:.0f} / {full_cpu:.0f} CPU-s = "
              f"{add_cpu / full_cpu:.1%} (add measured, full computed); "
              f"{add_cpu / (full_cpu - per_pair * n_other + add_per_pair * n_other):.1%} if the "
              f"other pairs cost what {args.traversal}'s did")  # fmt: skip
    big_l, per_t, n_big = args.project_traversals, args.project_per_traversal, args.project_images
    per_loc = per_pair / (n_all / len(src.traversal_names()))
    add_big = per_t * per_image + 2 * (big_l - 1) * per_t * per_loc
    full_big = n_big * per_image + big_l * (big_l - 1) * per_t * per_loc
    print(f"projected for {n_big:,} images, {big_l} database traversals of {per_t:,} (per-image "
          f"and per-localization CPU as measured): add {add_big / 3600:.2f} core-h, full "
          f"{full_big / 3600:.2f} core-h, ratio {add_big / full_big:.1%}")  # fmt: skip


if __name__ == "__main__":
    main()
