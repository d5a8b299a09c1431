"""Named simulation presets and :func:`simulate_bundle`, which writes one as a map bundle.

``paper`` is the paper's layout: 9 database traversals (3 sunny, 3 night, 3 snow)
and one query traversal per condition on a 1.75 km route. ``fleet`` is ``paper`` cut to
its first 700 frames with held-out query drives appended (:func:`with_query_drives`):
the 12 ``paper`` traversals are byte for byte the first 700 frames of the full ones,
and each new drive draws its lane, misalignment, light and movers from the same
distributions. ``demo`` is a 300 m loop with five database and two query traversals
that simulates in well under a minute; ``tiny`` is a few frames for tests.

Frames are rendered in worker processes (``workers``) and streamed, in order, into
the bundle. Every frame is a pure function of (preset, seed, traversal, frame), so
the bundle's images and tables are byte-identical whatever the number of workers.
"""

from __future__ import annotations

import multiprocessing as mp
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import asdict, dataclass, replace
from fnmatch import fnmatch
from functools import lru_cache
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from tqdm import tqdm

from app.sim.camera import Camera
from app.sim.traversal import TraversalPlan, TraversalSpec, encode, plan_traversal, render_frame
from app.sim.world import WorldSpec, build_route, build_world
from app.storage.bundle import MANIFEST, BundleError, MapBundle, open_bundle
from app.storage.tables import TraversalTable

SIM_VERSION = 1
CHUNK = 8  # frames per worker task: big enough to amortise IPC, small enough to balance
Frames = Iterator[tuple[str, bytes]]  # (file name, encoded image), in frame order
FrameSource = Callable[[TraversalPlan], Frames]


@dataclass(frozen=True, slots=True)
class SimPreset:
    """A simulated map: world, traversals, frame spacing and image format."""

    name: str
    world: WorldSpec
    traversals: tuple[TraversalSpec, ...]
    spacing_m: float = 1.0
    max_frames: int | None = None  # per traversal; None drives the whole loop
    image_format: str = "jpg"
    jpeg_quality: int = 90
    camera: Camera = Camera()


def _db(*conditions: tuple[str, int]) -> tuple[TraversalSpec, ...]:
    return tuple(TraversalSpec(f"{c}_{i}", c) for c, n in conditions for i in range(1, n + 1))


def _queries(*conditions: str) -> tuple[TraversalSpec, ...]:
    return tuple(TraversalSpec(f"q_{c}", c, role="query") for c in conditions)


PAPER_ROUTE = WorldSpec(
    corners=(
        (0, 0),
        (420, 0),
        (520, 80),
        (520, 300),
        (300, 300),
        (300, 200),
        (150, 200),
        (150, 320),
        (0, 320),
    ),
    radii=(12, 60, 40, 12, 12, 12, 12, 12, 12),
)
DEMO_ROUTE = WorldSpec(corners=((0, 0), (115, 0), (115, 45), (0, 45)), radii=(10, 10, 10, 10))
TINY_ROUTE = WorldSpec(corners=((0, 0), (40, 0), (40, 16), (0, 16)), radii=(6, 6, 6, 6))

SIM_PRESETS: dict[str, SimPreset] = {
    "paper": SimPreset(
        "paper",
        PAPER_ROUTE,
        _db(("sunny", 3), ("night", 3), ("snow", 3)) + _queries("sunny", "night", "snow"),
    ),
    "demo": SimPreset(
        "demo",
        DEMO_ROUTE,
        _db(("sunny", 2), ("night", 1), ("snow", 1), ("rain", 1)) + _queries("sunny", "night"),
    ),
    "tiny": SimPreset(
        "tiny", TINY_ROUTE, _db(("sunny", 1), ("snow", 1)) + _queries("night"), max_frames=6
    ),
}


FLEET_FRAMES = 700  # the crop docs/ uses: the route's first ~700 m
FLEET_DRIVES = 4  # per database condition; both lanes in every condition


def with_query_drives(preset: SimPreset, per_condition: int) -> SimPreset:
    """``preset`` with ``per_condition`` held-out drives per database condition appended.

    Drive ``r`` of the c-th condition is traversal index ``len(traversals) + 3 r + c``
    (for three conditions): its plan, like every traversal's, is a pure function of
    (seed, index), so earlier traversals and drives are unchanged when more are added,
    and the lane side (index parity) alternates within each condition. The drives are
    named ``fleet_<condition>_<r + 1:02d>``.
    """
    if per_condition < 0:
        raise ValueError(f"query drives per condition must be >= 0, got {per_condition}")
    conditions = list(dict.fromkeys(t.condition for t in preset.traversals if t.role == "database"))
    drives = tuple(
        TraversalSpec(f"fleet_{c}_{r + 1:02d}", c, role="query")
        for r in range(per_condition)
        for c in conditions
    )
    return replace(preset, traversals=preset.traversals + drives)


def fleet_preset(per_condition: int = FLEET_DRIVES, max_frames: int = FLEET_FRAMES) -> SimPreset:
    """The ``paper`` preset at ``max_frames`` frames with held-out query drives appended."""
    paper = replace(SIM_PRESETS["paper"], name="fleet", max_frames=max_frames)
    return with_query_drives(paper, per_condition)


SIM_PRESETS["fleet"] = fleet_preset()


def resolve_preset(preset: str | SimPreset) -> SimPreset:
    if isinstance(preset, SimPreset):
        return preset
    if preset not in SIM_PRESETS:
        raise ValueError(f"unknown simulation preset {preset!r}; known: {sorted(SIM_PRESETS)}")
    return SIM_PRESETS[preset]


@lru_cache(maxsize=4)
def plan_preset(preset: SimPreset, seed: int) -> tuple[TraversalPlan, ...]:
    """The plans of all traversals of ``preset`` for ``seed`` (cached)."""
    route = build_route(preset.world)
    return tuple(
        plan_traversal(route, spec, seed, k, preset.spacing_m, preset.max_frames)
        for k, spec in enumerate(preset.traversals)
    )


def traversal_table(plan: TraversalPlan, image_format: str = "jpg") -> TraversalTable:
    """The image table as recorded: positions carry the traversal's alignment error."""
    tr, n = plan.trajectory, len(plan.trajectory)
    name = plan.spec.name
    return TraversalTable(
        name=name,
        condition=plan.spec.condition,
        image_id=np.array([f"{name}_{i:05d}" for i in range(n)], dtype=np.str_),
        file=np.array([_file_name(i, image_format) for i in range(n)], dtype=np.str_),
        timestamp=tr.timestamp.copy(),
        x=tr.x + plan.offset[0],
        y=tr.y + plan.offset[1],
        heading=tr.heading.copy(),
        speed=tr.speed.copy(),
        yaw_rate=tr.yaw_rate.copy(),
    )


def _file_name(i: int, image_format: str) -> str:
    return f"{i:05d}.{image_format}"


def _source(preset: SimPreset, seed: int, plans: tuple[TraversalPlan, ...]) -> dict[str, Any]:
    """Provenance for the manifest, including each traversal's misalignment (ground truth)."""
    return {
        "generator": "app.sim",
        "sim_version": SIM_VERSION,
        "preset": preset.name,
        "seed": seed,
        "route": {
            "corners": [list(c) for c in preset.world.corners],
            "radii": list(preset.world.radii),
            "length_m": build_route(preset.world).length,
        },
        "spacing_m": preset.spacing_m,
        "image_format": preset.image_format,
        "misalignment_m": {p.spec.name: [float(v) for v in p.offset] for p in plans},
        "lateral_offset_m": {p.spec.name: p.lateral_m for p in plans},
        "conditions": {p.spec.name: asdict(p.condition) for p in plans},
        "note": "recorded x, y = true render position + misalignment_m[traversal]",
    }


def simulate_bundle(
    preset: str | SimPreset,
    out_dir: Path,
    seed: int = 0,
    overwrite: bool = False,
    progress: bool = True,
    workers: int = 2,
    append: bool = False,
    only: Sequence[str] | None = None,
    reuse: Path | None = None,
) -> MapBundle:
    """Simulate ``preset`` with ``seed`` and write it as a map bundle at ``out_dir``.

    Same preset and seed give byte-identical images and tables for any ``workers``.
    With ``workers > 1`` frames are rendered in a ``spawn`` process pool, so a calling
    script needs the usual ``if __name__ == "__main__":`` guard. Raises
    :class:`~app.storage.bundle.BundleError` if ``out_dir`` is not empty and not
    ``overwrite`` or ``append``. ``append`` adds only the preset's traversals the
    bundle lacks (after checking that those it holds are this preset's and seed's),
    so query drives can be added to a built map and a killed run resumed.
    """
    sim = resolve_preset(preset)
    plans = plan_preset(sim, seed)
    source = _source(sim, seed, plans)
    if append and (Path(out_dir) / MANIFEST).is_file():
        bundle = open_bundle(out_dir)
        _check_same_world(bundle, sim, plans)
        bundle.update_manifest(source={**bundle.manifest.source, **source})
    else:
        bundle = MapBundle.create(
            out_dir,
            name=f"sim-{sim.name}",
            source=source,
            camera=sim.camera.manifest(),
            overwrite=overwrite,
        )
    have = set(bundle.traversal_names())
    todo = [
        k
        for k, p in enumerate(plans)
        if p.spec.name not in have
        and (only is None or any(fnmatch(p.spec.name, pat) for pat in only))
    ]
    if reuse is not None:
        todo = _copy_reusable(bundle, sim, plans, todo, open_bundle(reuse))
    total = sum(len(plans[k].trajectory) for k in todo)
    with (
        _frames(sim, seed, workers, todo) as frames,
        tqdm(total=total, disable=not progress, desc=f"simulate {sim.name}", unit="frame") as bar,
    ):
        for k in todo:
            bundle.add_traversal(
                traversal_table(plans[k], sim.image_format),
                _ticking(frames(plans[k]), bar),
                role=plans[k].spec.role,
            )
    order = {p.spec.name: k for k, p in enumerate(plans)}  # preset order, however written
    listed = sorted(bundle.manifest.traversals, key=lambda t: order.get(t.name, len(order)))
    if listed != list(bundle.manifest.traversals):
        bundle.update_manifest(traversals=tuple(listed))
    return bundle


def _copy_reusable(
    bundle: MapBundle,
    sim: SimPreset,
    plans: tuple[TraversalPlan, ...],
    todo: list[int],
    source: MapBundle,
) -> list[int]:
    """Copy the traversals of ``todo`` that ``source`` holds complete; return the rest."""
    src = source.manifest.source
    have = {t.name: t for t in source.manifest.traversals}
    left = []
    for k in todo:
        plan, name = plans[k], plans[k].spec.name
        info = have.get(name)
        recorded = src.get("misalignment_m", {}).get(name)
        if (
            info is None
            or src.get("seed") != plan.seed
            or src.get("route", {}).get("corners") != [list(c) for c in sim.world.corners]
            or recorded is None
            or not np.allclose(recorded, plan.offset, rtol=0, atol=0)
            or info.n_images < len(plan.trajectory)
        ):
            left.append(k)
            continue
        table = source.table(name).subset(np.arange(len(plan.trajectory)))
        first = source.traversal_dir(name) / "images" / str(table.file[0])
        world = build_world(sim.world, plan.seed)
        again = encode(render_frame(world, sim.camera, plan, 0), sim.image_format, sim.jpeg_quality)
        if first.read_bytes() != again:
            raise BundleError(f"{source.root}: {name} frame 0 differs from this code's render")
        files = (
            (str(f), (source.traversal_dir(name) / "images" / str(f)).read_bytes())
            for f in table.file
        )
        bundle.add_traversal(table, files, role=plan.spec.role)
    return left


def _check_same_world(bundle: MapBundle, sim: SimPreset, plans: tuple[TraversalPlan, ...]) -> None:
    """Refuse to append to a bundle whose traversals are not ``plans``' (other seed, size)."""
    src = bundle.manifest.source
    if src.get("generator") != "app.sim" or src.get("seed") != plans[0].seed:
        raise BundleError(f"{bundle.root}: not simulated with this seed; cannot append")
    by_name = {p.spec.name: p for p in plans}
    for info in bundle.manifest.traversals:
        plan = by_name.get(info.name)
        recorded = src.get("misalignment_m", {}).get(info.name)
        if (
            plan is None
            or info.n_images != len(plan.trajectory)
            or recorded is None
            or not np.allclose(recorded, plan.offset)
        ):
            raise BundleError(
                f"{bundle.root}: traversal {info.name!r} is not preset {sim.name!r}'s "
                "(other preset, seed or frame count); cannot append"
            )


def _ticking(items: Frames, bar: tqdm) -> Frames:
    for item in items:
        bar.update(1)
        yield item


# -- frame production, in this process or in a pool ------------------------------------
_WORKER: dict[str, Any] = {}


def _init_worker(preset: SimPreset, seed: int) -> None:
    cv2.setNumThreads(1)  # one process per core already
    _WORKER.update(preset=preset, seed=seed)
    build_world(preset.world, seed)


def _render_chunk(task: tuple[int, int, int]) -> list[tuple[str, bytes]]:
    """Render and encode frames ``start:stop`` of traversal ``k`` (in a worker)."""
    k, start, stop = task
    sim, seed = _WORKER["preset"], _WORKER["seed"]
    world, plan = build_world(sim.world, seed), plan_preset(sim, seed)[k]
    return [
        (
            _file_name(i, sim.image_format),
            encode(render_frame(world, sim.camera, plan, i), sim.image_format, sim.jpeg_quality),
        )
        for i in range(start, stop)
    ]


@contextmanager
def _frames(
    sim: SimPreset, seed: int, workers: int, which: list[int] | None = None
) -> Iterator[FrameSource]:
    """Yield ``frames(plan)``: an iterator of (file name, bytes) in frame order.

    ``which`` (default all) are the traversal indices to render, taken in that order.
    """
    plans = plan_preset(sim, seed)
    ks = range(len(plans)) if which is None else which
    tasks = [
        (k, a, min(a + CHUNK, len(plans[k].trajectory)))
        for k in ks
        for a in range(0, len(plans[k].trajectory), CHUNK)
    ]
    if workers <= 1:
        _WORKER.update(preset=sim, seed=seed)
        results: Iterator[list[tuple[str, bytes]]] = map(_render_chunk, tasks)
        yield _per_traversal(results)
        return
    # spawn, not fork: a forked OpenCV thread pool can deadlock the children, and each
    # worker rebuilds the (deterministic) world itself anyway
    with mp.get_context("spawn").Pool(workers, _init_worker, (sim, seed)) as pool:
        yield _per_traversal(pool.imap(_render_chunk, tasks))


def _per_traversal(results: Iterator[list[tuple[str, bytes]]]) -> FrameSource:
    """Split the ordered stream of chunks into one iterator per traversal, taken in turn."""
    stream = iter(results)

    def frames(plan: TraversalPlan) -> Frames:
        n_chunks = -(-len(plan.trajectory) // CHUNK)
        for _ in range(n_chunks):
            yield from next(stream)

    return frames
