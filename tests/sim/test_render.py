"""Column ray casting against an oracle scene, and frames that are pure functions of seeds."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from app.domain.types import Pose2
from app.sim.camera import GROUND, SKY, SURFACE, Camera
from app.sim.conditions import CONDITIONS
from app.sim.geometry import Primitives, segment
from app.sim.presets import SIM_PRESETS, plan_preset
from app.sim.render import render_gbuffer
from app.sim.traversal import encode, render_frame, render_pose
from app.sim.world import World

CAMERA = Camera()


def test_wall_ahead_covers_the_predicted_rows_and_columns(tiny_world: World) -> None:
    # a 4 m wide, 4 m tall wall 10 m ahead: rows cy - fy (z - h) / t, columns |y / t| fx
    wall = Primitives.from_rows([segment((10.0, 2.0), (10.0, -2.0), 0.0, 4.0, tex=0)])
    world = replace(tiny_world, prims=wall)
    g = render_gbuffer(world, CAMERA, Pose2(0.0, 0.0, 0.0))
    rows, cols = np.nonzero(g.kind == SURFACE)
    assert (rows.min(), rows.max() + 1) == (115, 315)
    assert (cols.min(), cols.max() + 1) == (220, 420)
    np.testing.assert_allclose(g.depth[g.kind == SURFACE], 10.0, rtol=1e-6)
    np.testing.assert_allclose(
        g.z[115:315, 320], 1.5 - (np.arange(115, 315) + 0.5 - 240) / 50, atol=1e-4
    )
    ground_rows = np.nonzero(g.kind[:, 10] == GROUND)[0]
    assert ground_rows.min() == 241 and ground_rows.max() == 479
    expected = np.minimum(750.0 / (ground_rows + 0.5 - 240), 400.0)  # h fy / (v - cy), capped
    np.testing.assert_allclose(g.depth[ground_rows, 10], expected, rtol=1e-5)
    assert np.all(g.kind[:240, :220] == SKY)


def test_nearer_surfaces_hide_farther_ones(tiny_world: World) -> None:
    near = segment((5.0, 1.0), (5.0, -1.0), 0.0, 2.0, tex=0)
    far = segment((12.0, 4.0), (12.0, -4.0), 0.0, 6.0, tex=1)
    g = render_gbuffer(
        replace(tiny_world, prims=Primitives.from_rows([far, near])), CAMERA, Pose2(0.0, 0.0, 0.0)
    )
    assert g.depth[300, 320] == pytest.approx(5.0)  # both cover it; the near wall wins
    assert g.depth[100, 320] == pytest.approx(12.0)  # above the near wall


@pytest.mark.parametrize("k", [0, 1, 2], ids=["sunny", "snow", "q_night"])
def test_frames_are_pure_functions_of_the_seed(tiny_world: World, k: int) -> None:
    sim = SIM_PRESETS["tiny"]
    plan = plan_preset(sim, 0)[k]
    first = [encode(render_frame(tiny_world, sim.camera, plan, i)) for i in (0, 3, 5)]
    again = [encode(render_frame(tiny_world, sim.camera, plan, i)) for i in (0, 3, 5)]
    assert first == again
    assert len(set(first)) == 3


def test_another_seed_gives_other_frames(tiny_world: World) -> None:
    sim = SIM_PRESETS["tiny"]
    a = render_frame(tiny_world, sim.camera, plan_preset(sim, 0)[0], 2)
    b = render_frame(tiny_world, sim.camera, plan_preset(sim, 1)[0], 2)
    assert np.mean(np.abs(a.astype(int) - b)) > 5


def test_night_is_dark_and_snow_is_bright(demo_world: World) -> None:
    pose = demo_world.route.camera_pose(30.0, -2.0)  # looking down a street
    mean = {
        name: render_pose(demo_world, CAMERA, pose, cond, np.random.default_rng(0)).mean()
        for name, cond in CONDITIONS.items()
    }
    assert mean["night"] < 0.5 * mean["sunny"]
    assert mean["snow"] > mean["sunny"] > mean["rain"]
