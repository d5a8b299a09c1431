"""One traversal: its lane, alignment error, condition, trajectory, movers, and its frames.

A :class:`TraversalPlan` is a pure function of (world, spec, seed, index), and a frame
is a pure function of (world, plan, frame index): every random draw comes from a
generator seeded with those numbers, so frames can be rendered in any order, in any
process, and the bytes come out the same.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from app.domain.types import FloatArray, Pose2
from app.sim.camera import Camera
from app.sim.conditions import CONDITIONS, Condition, shade, vary
from app.sim.movers import MoverPlan, movers_at, plan_movers
from app.sim.render import render_gbuffer
from app.sim.route import Route
from app.sim.trajectory import DriveStyle, Trajectory, drive
from app.sim.world import World

_PLAN, _FRAME = 100, 200


@dataclass(frozen=True, slots=True)
class TraversalSpec:
    """A traversal to simulate: its name, condition (a key of ``CONDITIONS``) and role."""

    name: str
    condition: str
    role: str = "database"


@dataclass(frozen=True)
class TraversalPlan:
    """Everything that fixes a traversal's frames.

    ``offset`` (2,) is the traversal's alignment error: recorded positions are the
    true render positions plus this constant (the paper's misaligned databases).
    """

    spec: TraversalSpec
    index: int
    seed: int
    lateral_m: float
    offset: FloatArray
    condition: Condition
    trajectory: Trajectory
    movers: MoverPlan


def plan_traversal(
    route: Route,
    spec: TraversalSpec,
    seed: int,
    index: int,
    spacing_m: float = 1.0,
    max_frames: int | None = None,
) -> TraversalPlan:
    """Draw a traversal's lane (1.5-3 m either side), misalignment (0.1-1 m), light."""
    if spec.condition not in CONDITIONS:
        raise ValueError(f"unknown condition {spec.condition!r}; known: {sorted(CONDITIONS)}")
    rng = np.random.default_rng([seed, _PLAN, index])
    side = 1.0 if index % 2 else -1.0
    lateral = side * float(rng.uniform(1.5, 3.0))
    mag, ang = rng.uniform(0.1, 1.0), rng.uniform(-np.pi, np.pi)
    offset = np.array([mag * np.cos(ang), mag * np.sin(ang)])
    condition = vary(CONDITIONS[spec.condition], rng)
    style = DriveStyle(lateral_m=lateral, spacing_m=spacing_m)
    trajectory = drive(route, style, rng, max_frames=max_frames)
    movers = plan_movers(route, rng, lateral)
    return TraversalPlan(spec, index, seed, lateral, offset, condition, trajectory, movers)


def frame_pose(plan: TraversalPlan, i: int) -> Pose2:
    """The true camera pose of frame ``i`` (where it was rendered, not where it is recorded)."""
    tr = plan.trajectory
    return Pose2(float(tr.x[i]), float(tr.y[i]), float(tr.heading[i]))


def render_pose(
    world: World,
    camera: Camera,
    pose: Pose2,
    condition: Condition,
    rng: np.random.Generator,
    movers: MoverPlan | None = None,
    time: float = 0.0,
) -> np.ndarray:
    """The (h, w, 3) uint8 RGB image at any pose, for tests and contact sheets."""
    prims = None
    if movers is not None:
        prims = movers_at(world, movers, time, np.array([pose.x, pose.y]), camera.max_range)
    g = render_gbuffer(world, camera, pose, prims)
    return shade(g, condition, rng, world.lamps)


def render_frame(world: World, camera: Camera, plan: TraversalPlan, i: int) -> np.ndarray:
    """Frame ``i`` of a traversal: (h, w, 3) uint8 RGB."""
    rng = np.random.default_rng([plan.seed, _FRAME, plan.index, i])
    time = float(plan.trajectory.timestamp[i])
    pose = frame_pose(plan, i)
    return render_pose(world, camera, pose, plan.condition, rng, plan.movers, time)


def encode(image: np.ndarray, fmt: str = "jpg", quality: int = 90) -> bytes:
    """Encode RGB ``image`` as JPEG (``quality``) or PNG bytes."""
    bgr = cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
    params = (
        [cv2.IMWRITE_JPEG_QUALITY, quality] if fmt == "jpg" else [cv2.IMWRITE_PNG_COMPRESSION, 3]
    )
    ok, buf = cv2.imencode("." + fmt, bgr, params)
    if not ok:
        raise RuntimeError(f"could not encode a frame as {fmt}")
    return buf.tobytes()
