"""Shared fixtures: the (cached) tiny and demo worlds."""

from __future__ import annotations

import pytest

from app.sim.presets import SIM_PRESETS
from app.sim.world import World, build_world


@pytest.fixture(scope="session")
def tiny_world() -> World:
    return build_world(SIM_PRESETS["tiny"].world, 0)


@pytest.fixture(scope="session")
def demo_world() -> World:
    return build_world(SIM_PRESETS["demo"].world, 0)
