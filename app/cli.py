"""The command line: ``credloc <command>``. Run ``credloc --help`` for the list."""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import math
import os
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

log = logging.getLogger("credloc.cli")


def _csv_list(text: str) -> list[str]:
    items = [t.strip() for t in text.split(",") if t.strip()]
    if not items:
        raise argparse.ArgumentTypeError("expected a comma-separated list")
    return items


def _origin(text: str) -> tuple[float, float, float]:
    try:
        parts = [float(p) for p in text.split(",")]
    except ValueError:
        parts = []
    if len(parts) not in (2, 3) or not all(math.isfinite(p) for p in parts):
        raise argparse.ArgumentTypeError(
            f"origin is LAT,LON[,ALT] in degrees (and m), got {text!r}"
        )
    return (parts[0], parts[1], parts[2] if len(parts) == 3 else 0.0)


def _positive_float(text: str) -> float:
    """An argparse type: a finite number > 0 (nan, inf, 0 and negatives refused)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"invalid number: {text!r}") from None
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {text}")
    return value


def _print_json(obj: Any) -> None:
    json.dump(obj, sys.stdout, indent=2)
    sys.stdout.write("\n")


# -- commands -------------------------------------------------------------------------
def cmd_simulate(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from app.sim.presets import fleet_preset, resolve_preset, simulate_bundle, with_query_drives

    preset = resolve_preset(args.preset)
    if args.query_drives is not None:
        preset = (
            fleet_preset(args.query_drives)
            if args.preset == "fleet"
            else with_query_drives(preset, args.query_drives)
        )
    if args.max_frames is not None:
        preset = replace(preset, max_frames=args.max_frames)
    t0 = time.perf_counter()
    bundle = simulate_bundle(
        preset,
        Path(args.bundle),
        seed=args.seed,
        overwrite=args.overwrite,
        workers=args.workers,
        append=args.append,
        only=args.only,
        reuse=None if args.reuse is None else Path(args.reuse),
    )
    n = sum(t.n_images for t in bundle.manifest.traversals)
    print(f"simulated {n} images in {len(bundle.manifest.traversals)} traversals "
          f"into {args.bundle} in {time.perf_counter() - t0:.1f} s")  # fmt: skip
    return 0


def cmd_import(args: argparse.Namespace) -> int:
    from app.storage.importers import import_csv, import_gardens_point

    if args.layout == "csv":
        bundle = import_csv(
            args.src,
            args.bundle,
            origin=args.origin,
            condition=args.condition,
            query_traversals=args.queries or (),
            nominal_speed=args.nominal_speed,
            overwrite=args.overwrite,
        )
    else:
        bundle = import_gardens_point(args.src, args.bundle, overwrite=args.overwrite)
    for t in bundle.manifest.traversals:
        print(f"{t.name}: {t.n_images} images ({t.condition}, {t.role})")
    return 0


def cmd_build_map(args: argparse.Namespace) -> int:
    from app.pipeline.mapbuild import IndexSettings, build_map

    settings = IndexSettings(index_kind=args.index_kind)
    summary = build_map(Path(args.bundle), preset=args.preset, settings=settings,
                        progress=not args.quiet, keep_vocabulary=args.keep_vocabulary,
                        scheduler=args.scheduler, n_workers=args.workers)  # fmt: skip
    for t, fit in summary.get("vocabulary_fit", {}).items():
        print(f"{t}: {fit['message']}", file=sys.stderr)
    return 0


def cmd_export_features(args: argparse.Namespace) -> int:
    from app.storage.bundle import open_bundle
    from app.storage.hloc_features import export_hloc

    bundle = open_bundle(args.bundle, require=("features",))
    names = args.traversals or bundle.traversal_names()
    unknown = [t for t in names if t not in bundle.traversal_names()]
    if unknown:
        raise KeyError(f"traversals {unknown} not in {bundle.traversal_names()}")
    out = Path(args.out) if args.out else bundle.root / "export"
    for t in names:
        path = out / t / "features.h5"
        with bundle.feature_store(t) as store:
            n = export_hloc(store, path)
        print(f"{t}: {n} images -> {path} ({path.stat().st_size / max(n, 1) / 1000:.1f} KB/image)")
    return 0


def cmd_localize(args: argparse.Namespace) -> int:
    from app.services.localizer import Localizer, result_to_dict
    from app.storage.bundle import open_bundle

    localizer = Localizer.from_bundle(open_bundle(args.bundle, require=("features", "index")))
    result = localizer.localize_bytes(Path(args.image).read_bytes())
    out = result_to_dict(result)
    if args.json:
        _print_json(out)
    else:
        print(f"{out['status']}: {out.get('position')} n_kpm={out.get('n_kpm')}")
    return 0


def _progress_printer(json_lines: bool, what: str) -> Callable[[int, int, str], None]:
    """Progress as JSON lines on stdout (for the rebuild job) or a bar on stderr."""
    if json_lines:

        def emit(done: int, total: int, item: str) -> None:
            print(json.dumps({"event": "progress", "stage": what, "done": done, "total": total, "item": item}),
                  flush=True)  # fmt: skip

        return emit
    from tqdm import tqdm

    bar: dict[str, Any] = {}

    def show(done: int, total: int, item: str) -> None:
        if "bar" not in bar:
            bar["bar"] = tqdm(total=total, desc=what, unit="task", file=sys.stderr)
        bar["bar"].set_postfix_str(item)
        bar["bar"].update(done - bar["bar"].n)
        if done >= total:
            bar["bar"].close()

    return show


def _error_model_config(args: argparse.Namespace) -> Any:
    from dataclasses import replace

    from app.domain.error_model.config import ErrorModelConfig

    cfg = ErrorModelConfig()
    grouping = None if args.grouping == "none" else args.grouping
    return replace(
        cfg, fit_on=args.fit_on, grouping=grouping, records=args.records,
        pair_correlation=args.pair_correlation,
    )  # fmt: skip


def _report_build(result: dict[str, Any], progress_json: bool) -> None:
    """The build's summary line (stdout) and its self-check warnings (stderr), or one
    JSON ``done`` event carrying both."""
    warnings = (result.get("calibration") or {}).get("warnings", [])
    if progress_json:
        print(json.dumps({"event": "done", "version": result["version"],
                          "map_version": result.get("map_version"), "warnings": warnings}),
              flush=True)  # fmt: skip
    else:
        print(f"error models {result['version']}: {len(result['traversals'])} traversals, "
              f"{result['n_fixed_records']} fixes of {result['n_records']} records, "
              f"{result['build_seconds']} s, map version {result.get('map_version')}")  # fmt: skip
        if warnings:
            print(f"self-check: {len(warnings)} coverage warning(s) (the version is committed; "
                  "see docs/error_models.md):", file=sys.stderr)  # fmt: skip
            folds: dict[tuple[str, str], list[str]] = {}
            for w in warnings:  # one line per fold and model
                folds.setdefault((w["traversal"], w["model"]), []).append(
                    f"{100 * w['observed']:.0f} % of fixes extrapolated (served widened)"
                    if w["model"] == "support"
                    else f"{w['verdict']} at {w['level']:g} ({w['observed']:.3f} inside)"
                )
            for (t, kind), parts in folds.items():
                print(f"  {t} held out ({kind}): {', '.join(parts)}", file=sys.stderr)


def cmd_build_error_models(args: argparse.Namespace) -> int:
    from app.pipeline.modelbuild import build_error_models

    result = build_error_models(
        Path(args.bundle),
        config=_error_model_config(args),
        progress=_progress_printer(args.progress_json, "cross-validation"),
        self_check=not args.no_self_check,
        pair_stride=args.pair_stride,
        scheduler=args.scheduler,
        n_workers=args.workers,
        pair_chunk=args.pair_chunk,
    )
    _report_build(result, args.progress_json)
    return 0


def _stage_printer(json_lines: bool) -> Callable[[str], Callable[[int, int, str], None]]:
    return lambda stage: _progress_printer(json_lines, stage)


def _report_change(result: dict[str, Any], progress_json: bool, what: str) -> None:
    models = result["error_models"]
    if progress_json:
        print(json.dumps({"event": "done", "version": models["version"],
                          "map_version": result["map_version"], "traversal": result["traversal"],
                          "warnings": (models.get("calibration") or {}).get("warnings", []),
                          "vocabulary_fit": (result.get("map") or {}).get("vocabulary_fit", {}),
                          "seconds": result["seconds"]}), flush=True)  # fmt: skip
        return
    print(f"{what} {result['traversal']}: map version {result['map_version']}, error models "
          f"{models['version']} ({len(models['traversals'])} traversals), "
          f"{result['seconds']['total']} s")  # fmt: skip
    for t, fit in (result.get("map") or {}).get("vocabulary_fit", {}).items():
        print(f"{t}: {fit['message']}", file=sys.stderr)


def cmd_add_traversal(args: argparse.Namespace) -> int:
    from app.pipeline.traversals import add_traversal

    result = add_traversal(
        Path(args.bundle), Path(args.src), args.name, condition=args.condition,
        nominal_speed=args.nominal_speed, config=_error_model_config(args),
        self_check=not args.no_self_check, scheduler=args.scheduler, n_workers=args.workers,
        progress=_stage_printer(args.progress_json),
    )  # fmt: skip
    _report_change(result, args.progress_json, "added")
    return 0


def cmd_retire_traversal(args: argparse.Namespace) -> int:
    from app.pipeline.traversals import retire_traversal

    result = retire_traversal(
        Path(args.bundle), args.name, config=_error_model_config(args),
        self_check=not args.no_self_check, scheduler=args.scheduler, n_workers=args.workers,
        progress=_stage_printer(args.progress_json),
    )  # fmt: skip
    _report_change(result, args.progress_json, "retired")
    return 0


def cmd_evaluate(args: argparse.Namespace) -> int:
    if args.out and args.what != "retrieval":  # fail before the run, not after it
        Path(args.out).mkdir(parents=True, exist_ok=True)
    if args.what == "retrieval":
        from app.evaluation.retrieval import evaluate_retrieval

        report = evaluate_retrieval(Path(args.bundle), args.queries, mode=args.mode, n=args.top_n)
    elif args.what == "calibration":
        from app.evaluation.calibration import evaluate_calibration

        report = evaluate_calibration(
            Path(args.bundle), args.queries, config=_error_model_config(args),
            out_dir=Path(args.out) if args.out else None,
            progress=None if args.json else _progress_printer(False, "cross-validation"),
            pair_stride=args.pair_stride, reference_draws=args.reference_draws,
        )  # fmt: skip
    else:
        from app.evaluation.filters import evaluate_filters

        report = evaluate_filters(
            Path(args.bundle), args.queries, corrupt=args.corrupt,
            out_dir=Path(args.out) if args.out else None, pair_stride=args.pair_stride,
            reject_outliers=True if args.reject_outliers else None,
            restart_after=args.restart_after, paper=args.paper,
        )  # fmt: skip
    _print_json(report) if args.json else print(json.dumps(report, indent=1))
    return 0


def cmd_serve(args: argparse.Namespace) -> int:
    import uvicorn

    from app.config import Settings
    from app.main import create_app
    from app.storage.sessions import make_session_store

    settings = Settings()
    if settings.is_default_map:
        ensure_demo_map(settings.map_dir)
    else:  # a clear error here, not uvicorn's traceback of a failed startup
        from app.storage.bundle import open_bundle

        open_bundle(settings.map_dir, require=("features", "index"))
    make_session_store(settings.session_store, settings.sessions.ttl_seconds).close()
    # a WebSocket message over an image and its header is closed by uvicorn (1009); the
    # stream refuses smaller ones over the limits itself, with an error reply
    ws_max = settings.limits.max_upload_bytes + settings.limits.max_ws_text_bytes
    uvicorn.run(create_app(settings), host=args.host, port=args.port,
                log_level=settings.log_level, ws_max_size=ws_max)  # fmt: skip
    return 0


def ensure_demo_map(map_dir: Path, preset: str = "demo") -> None:
    """Make the built-in demo map servable: simulate, build, fit, each only if missing.

    Every step is resumable, so an interrupted first start picks up where it stopped.
    """
    from app.pipeline.mapbuild import build_map
    from app.pipeline.modelbuild import build_error_models
    from app.storage.bundle import BundleError, BundleNotFound, open_bundle
    from app.storage.model_versions import ErrorModelStore

    try:
        bundle = open_bundle(map_dir)
    except BundleNotFound:
        bundle = None
    except BundleError as exc:  # partial simulation: start it again
        log.warning("demo map at %s unusable (%s): simulating it again", map_dir, exc)
        bundle = None
    if bundle is None:
        from app.sim.presets import simulate_bundle

        log.warning("no demo map at %s: simulating one (under a minute)", map_dir)
        simulate_bundle(preset, map_dir, seed=0, overwrite=True)
    try:
        open_bundle(map_dir, require=("features", "index"))
    except BundleError:
        log.warning("demo map: extracting features and building indexes")
        build_map(map_dir, progress=True)
    bundle = open_bundle(map_dir, require=("features", "index"))
    if ErrorModelStore(bundle.error_models_dir).current() is None:
        log.warning("demo map: fitting error models (cross-validation of its traversals)")
        build_error_models(
            map_dir, progress=_progress_printer(False, "cross-validation"), self_check=True
        )


# -- parser ---------------------------------------------------------------------------
def _error_model_args(s: argparse.ArgumentParser) -> None:
    s.add_argument("--fit-on", choices=["db", "query"], default="db",
                   help="db: model of m from pairs where m is the database; query: the paper's literal reading")  # fmt: skip
    s.add_argument("--grouping", choices=["pair_kind", "query_condition", "condition_pair", "none"],
                   default="pair_kind", help="what besides n_kpm the models condition on")  # fmt: skip
    s.add_argument("--records", choices=["winners", "pairs"], default="winners",
                   help="winners: each frame's best pair among all other traversals (as served); pairs: every pair")  # fmt: skip
    s.add_argument("--pair-correlation", type=_fraction_or_auto, default=None, metavar="RHO|auto",
                   help="share of the error shared by a traversal pair's records, for the shrinkage (auto: estimated; 0: records independent)")  # fmt: skip
    s.add_argument("--pair-stride", type=_int_at_least(1), default=1,
                   help="record every N-th frame of each query traversal (long traversals)")  # fmt: skip


def _batch_args(s: argparse.ArgumentParser) -> None:
    s.add_argument("--scheduler", default=os.environ.get("CREDLOC_DASK_SCHEDULER") or None,
                   metavar="tcp://HOST:PORT",
                   help="run the batch tasks on this Dask scheduler's workers (they must see "
                   "the bundle at the same path); default: $CREDLOC_DASK_SCHEDULER, else an "
                   "embedded LocalCluster")  # fmt: skip
    s.add_argument("--workers", type=_int_at_least(1), default=None,
                   help="embedded LocalCluster: worker processes (default: one per core)")  # fmt: skip


def _fraction_or_auto(text: str) -> float | None:
    """An argparse type: "auto" (None) or a number in [0, 1]."""
    if text == "auto":
        return None
    value = float(text)
    if not 0.0 <= value <= 1.0:
        raise argparse.ArgumentTypeError(f"must be 'auto' or in [0, 1], got {text}")
    return value


def _int_at_least(low: int) -> Callable[[str], int]:
    """An argparse type: an int >= ``low``."""

    def parse(text: str) -> int:
        value = int(text)
        if value < low:
            raise argparse.ArgumentTypeError(f"must be >= {low}, got {value}")
        return value

    parse.__name__ = "int"  # argparse names the type in "invalid int value: ..."
    return parse


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="credloc", description=__doc__)
    p.add_argument("-v", "--verbose", action="store_true")
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("simulate", help="write a simulated multi-traversal map bundle")
    s.add_argument("bundle")
    s.add_argument("--preset", default="demo")
    s.add_argument("--seed", type=_int_at_least(0), default=0)
    s.add_argument("--workers", type=_int_at_least(1), default=2)
    s.add_argument("--query-drives", type=_int_at_least(0), metavar="N",
                   help="held-out query drives per condition to append (fleet: default 4)")  # fmt: skip
    s.add_argument("--max-frames", type=_int_at_least(1), metavar="N",
                   help="frames per traversal (the first N of each full drive)")  # fmt: skip
    s.add_argument("--overwrite", action="store_true")
    s.add_argument("--append", action="store_true",
                   help="add only the traversals the bundle lacks (more drives, or resume)")  # fmt: skip
    s.add_argument("--only", type=_csv_list, metavar="PATTERN[,...]",
                   help="simulate only the traversals whose names match (shell patterns)")  # fmt: skip
    s.add_argument("--reuse", metavar="BUNDLE",
                   help="copy traversals this longer bundle of the same seed holds complete")  # fmt: skip
    s.set_defaults(func=cmd_simulate)

    s = sub.add_parser("import", help="import traversals (images + positions) into a bundle")
    s.add_argument("layout", choices=["csv", "gardens-point"])
    s.add_argument("src")
    s.add_argument("bundle")
    s.add_argument("--origin", type=_origin, help="LAT,LON[,ALT] of the local frame (csv)")
    s.add_argument("--condition", help="condition label when the CSV has none (csv)")
    s.add_argument("--queries", type=_csv_list, help="traversals to mark as query-only (csv)")
    s.add_argument("--nominal-speed", type=_positive_float, default=1.0,
                   help="m/s for missing timestamps")  # fmt: skip
    s.add_argument("--overwrite", action="store_true")
    s.set_defaults(func=cmd_import)

    s = sub.add_parser("build-map", help="extract features, learn the vocabulary, build indexes")
    s.add_argument("bundle")
    s.add_argument(
        "--preset", default=None, help="feature preset (default: the bundle's or xfeat-1024)"
    )
    s.add_argument(
        "--index-kind",
        default="flat",
        choices=("flat", "ivf", "hnsw", "auto"),  # app.domain.retrieval.faiss_index.INDEX_KINDS
        help="per-traversal FAISS index: exact flat (default), ivf, hnsw, or auto (flat up to "
        "4096 images per traversal, hnsw above: ~3 ms for 127k images in 9 traversals)",
    )
    s.add_argument("--keep-vocabulary", action="store_true",
                   help="keep the vocabulary and PCA: extract and index only traversals without "
                   "global descriptors from it (the others' indexes and records stay valid)")  # fmt: skip
    s.add_argument("--quiet", action="store_true")
    _batch_args(s)
    s.set_defaults(func=cmd_build_map)

    s = sub.add_parser("export-features",
                       help="write the map's local features as hloc-style features.h5 files")  # fmt: skip
    s.add_argument("bundle")
    s.add_argument("--traversals", type=_csv_list, default=None, help="default: all")
    s.add_argument("--out", default=None, help="folder (default: BUNDLE/export); writes "
                   "OUT/<traversal>/features.h5")  # fmt: skip
    s.set_defaults(func=cmd_export_features)

    s = sub.add_parser("build-error-models", help="cross-validate traversals and fit error models")
    s.add_argument("bundle")
    _error_model_args(s)
    s.add_argument("--no-self-check", action="store_true", help="skip leave-one-out calibration")
    s.add_argument("--progress-json", action="store_true", help="progress as JSON lines on stdout")
    _batch_args(s)
    s.add_argument("--pair-chunk", type=_int_at_least(1), default=256, metavar="ROWS",
                   help="query frames per cross-validation task (default 256)")  # fmt: skip
    s.set_defaults(func=cmd_build_error_models)

    s = sub.add_parser("add-traversal", help="add a traversal to a built map: extract it, "
                       "match its 2L new pairs, refit, publish a new map version")  # fmt: skip
    s.add_argument("bundle")
    s.add_argument(
        "src", help="the traversal's folder: its images and a poses.csv (import csv layout)"
    )
    s.add_argument("--name", help="traversal name (default: the folder's name)")
    s.add_argument("--condition", help="condition label when poses.csv has none")
    s.add_argument("--nominal-speed", type=_positive_float, default=1.0,
                   help="m/s for missing timestamps")  # fmt: skip
    _error_model_args(s)
    s.add_argument("--no-self-check", action="store_true", help="skip leave-one-out calibration")
    s.add_argument("--progress-json", action="store_true", help="progress as JSON lines on stdout")
    _batch_args(s)
    s.set_defaults(func=cmd_add_traversal)

    s = sub.add_parser("retire-traversal", help="stop serving a traversal: refit without it, "
                       "publish a new map version (its files stay)")  # fmt: skip
    s.add_argument("bundle")
    s.add_argument("name")
    _error_model_args(s)
    s.add_argument("--no-self-check", action="store_true", help="skip leave-one-out calibration")
    s.add_argument("--progress-json", action="store_true", help="progress as JSON lines on stdout")
    _batch_args(s)
    s.set_defaults(func=cmd_retire_traversal)

    s = sub.add_parser("localize", help="localize one image against a built map")
    s.add_argument("bundle")
    s.add_argument("image")
    s.add_argument("--json", action="store_true")
    s.set_defaults(func=cmd_localize)

    s = sub.add_parser("evaluate", help="evaluate retrieval, calibration or filters")
    s.add_argument("what", choices=["retrieval", "calibration", "filters"])
    s.add_argument("bundle")
    s.add_argument("--queries", type=_csv_list, required=True)
    s.add_argument("--mode", choices=["per-traversal", "pooled"], default="per-traversal")
    s.add_argument("--top-n", type=_int_at_least(1), default=3)
    s.add_argument(
        "--corrupt", choices=["blur", "saltpepper"], help="filters: corrupt ~5%% of frames"
    )
    s.add_argument("--out", help="folder for PNG / markdown reports")
    s.add_argument(
        "--paper", action="store_true",
        help="filters: the paper's Table II settings (every fix fused, an R that covers "
        "wrong places) instead of the product defaults a session gets",
    )  # fmt: skip
    s.add_argument(
        "--reject-outliers", action="store_true",
        help="filters: do not fuse fixes that fail the chi-square gate (off in both "
        "modes by default: cross-validation chose no gate, docs/filters.md)",
    )  # fmt: skip
    s.add_argument(
        "--restart-after", type=_int_at_least(0), default=None, metavar="K",
        help="filters: restart from the fix that makes K in a row fail the gate (default: "
        "the motion preset's product default, or RESTART_AFTER with --paper; 0: never)",
    )  # fmt: skip
    s.add_argument(
        "--reference-draws", type=_int_at_least(0), default=0, metavar="N",
        help="calibration: the finite-map reference from N redrawn maps (>= 200 for the "
        "fleet tables; refits the models N times)",
    )  # fmt: skip
    _error_model_args(s)
    s.add_argument("--json", action="store_true")
    s.set_defaults(func=cmd_evaluate)

    s = sub.add_parser("serve", help="serve the REST API (CREDLOC_MAP_DIR, default: demo map)")
    s.add_argument("--host", default="127.0.0.1")
    s.add_argument("--port", type=int, default=8000)
    s.set_defaults(func=cmd_serve)
    return p


def _die_with_parent() -> None:
    """A job's child (CREDLOC_DIE_WITH_PARENT=1) is killed with the replica that started it:
    a replica's death must not leave a map change running that nobody reports on."""
    import ctypes
    import signal

    parent = os.getppid()
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    if os.getppid() != parent:  # the parent died before the call: follow it now
        os._exit(1)


def main(argv: Sequence[str] | None = None) -> int:
    if os.environ.pop("CREDLOC_DIE_WITH_PARENT", None) == "1":
        _die_with_parent()
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )
    if not args.verbose:  # faiss's loader logs which CPU build it tried, at INFO, on import
        logging.getLogger("faiss").setLevel(logging.WARNING)
        # Dask logs every worker's start and stop at INFO (and an embedded worker that is
        # slow to stop at WARNING); read when distributed is imported, here and in the
        # embedded cluster's worker processes
        os.environ.setdefault("DASK_LOGGING__DISTRIBUTED", "error")
    func: Callable[[argparse.Namespace], int] = args.func
    try:
        return func(args)
    except KeyboardInterrupt:
        return 130
    except Exception as exc:  # one clear line for expected failures, trace with -v
        from app.domain.errors import CredlocError
        from app.pipeline.cluster import BatchError
        from app.storage.bundle import BundleError
        from app.storage.features import FeatureFileError
        from app.storage.importers import ImportErrorDetail
        from app.storage.model_versions import ErrorModelStoreError
        from app.storage.tables import TableError

        expected = (
            CredlocError | BundleError | ImportErrorDetail | TableError | FeatureFileError
            | ErrorModelStoreError | BatchError | OSError | ValueError | KeyError
        )  # fmt: skip
        if isinstance(exc, expected) and not args.verbose:
            message: object = exc
            if isinstance(exc, KeyError) and exc.args:
                message = exc.args[0]
            elif isinstance(exc, OSError) and exc.filename is not None:  # file and reason
                message = f"{exc.filename}: {exc.strerror or exc}"
            print(f"credloc {args.command}: error: {message}", file=sys.stderr)
            return 2
        raise


if __name__ == "__main__":
    raise SystemExit(main())
