"""Occluders that differ per traversal: parked cars, traffic in the other lane, pedestrians.

A :class:`MoverPlan` fixes, for one traversal, where each mover starts (arc length
along the route), its lateral offset, speed and texture; :func:`movers_at` places them
at a timestamp and returns their primitives (cars as textured boxes, people as
textured cylinders).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from app.domain.types import FloatArray
from app.sim.geometry import Primitives, Row, box, cylinder
from app.sim.ground import EDGE_LINE, PAVEMENT, ROAD_HALF
from app.sim.route import Route
from app.sim.world import CAR_SIZE, CAR_Z0, N_CARS, N_PEOPLE, PERSON_SIZE, World

CAR, PERSON = 0, 1


@dataclass(frozen=True)
class MoverPlan:
    """Movers of one traversal, (n,) each: kind, start arc length, lateral offset (m),
    speed along the route (m/s, negative walks against it) and wardrobe index."""

    kind: npt.NDArray[np.int64]
    s0: FloatArray
    lateral: FloatArray
    speed: FloatArray
    look: npt.NDArray[np.int64]

    def __len__(self) -> int:
        return int(self.kind.shape[0])


def plan_movers(
    route: Route,
    rng: np.random.Generator,
    ego_lateral: float,
    parked_p: float = 0.3,
    traffic_per_km: float = 12.0,
    people_per_km: float = 40.0,
) -> MoverPlan:
    """Draw this traversal's movers: which parking bays are taken, who walks where.

    Traffic keeps to the lane the ego vehicle is not in, at 6-13 m/s; people walk the
    pavements either way at 0.8-1.6 m/s.
    """
    length = route.length
    parked_s, parked_lat = _parked(rng, length, parked_p)
    n_traffic = rng.poisson(traffic_per_km * length / 1000.0)
    n_people = rng.poisson(people_per_km * length / 1000.0)
    walk_side = rng.choice([-1.0, 1.0], n_people)
    start = rng.uniform(0, length, n_traffic + n_people)
    walk_lat = walk_side * rng.uniform(ROAD_HALF + 0.8, PAVEMENT - 0.4, n_people)
    traffic_v = rng.uniform(6.0, 13.0, n_traffic)
    walk_v = rng.choice([-1.0, 1.0], n_people) * rng.uniform(0.8, 1.6, n_people)
    n_cars = len(parked_s) + n_traffic
    other_lane = np.full(n_traffic, -np.sign(ego_lateral) * 2.25)
    look = np.concatenate([rng.integers(0, N_CARS, n_cars), rng.integers(0, N_PEOPLE, n_people)])
    return MoverPlan(
        kind=np.concatenate([np.full(n_cars, CAR), np.full(n_people, PERSON)]).astype(np.int64),
        s0=np.concatenate([parked_s, start]),
        lateral=np.concatenate([parked_lat, other_lane, walk_lat]),
        speed=np.concatenate([np.zeros(len(parked_s)), traffic_v, walk_v]),
        look=look.astype(np.int64),
    )


def _parked(rng: np.random.Generator, length: float, p: float) -> tuple[FloatArray, FloatArray]:
    """Arc lengths and lateral offsets of parked cars: each 6 m bay taken with probability p."""
    bays = np.arange(rng.uniform(0, 6.0), length, 6.0)
    s, lateral = [], []
    for side in (-1.0, 1.0):
        taken = bays[rng.random(bays.shape) < p]
        s.append(taken)
        lateral.append(np.full(taken.shape, side * 0.5 * (EDGE_LINE + ROAD_HALF)))
    return np.concatenate(s), np.concatenate(lateral)


def movers_at(
    world: World, plan: MoverPlan, time: float, near: FloatArray, reach: float
) -> Primitives:
    """The movers at ``time`` within ``reach`` metres of the point ``near``, as primitives."""
    if len(plan) == 0:
        return Primitives.empty()
    s = np.mod(plan.s0 + plan.speed * time, world.route.length)
    x, y, heading, _ = world.route.pose_at(s)
    px = x - plan.lateral * np.sin(heading)
    py = y + plan.lateral * np.cos(heading)
    close = np.flatnonzero(np.hypot(px - near[0], py - near[1]) < reach)
    rows: list[Row] = []
    length, width, height = CAR_SIZE
    radius, tall = PERSON_SIZE
    for i in close:
        centre = (px[i], py[i])
        if plan.kind[i] == CAR:
            side, front, back, parked = world.car_textures[plan.look[i]]
            back = parked if plan.speed[i] == 0 else back
            rows += box(centre, heading[i], length, width, CAR_Z0, height, side, front, back)
        else:
            rows.append(cylinder(centre, radius, 0.0, tall, world.person_textures[plan.look[i]]))
    return Primitives.from_rows(rows)
