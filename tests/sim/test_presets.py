"""simulate_bundle: deterministic bundles the storage layer opens, with sane ground truth."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from app.sim.presets import SIM_PRESETS, SimPreset, plan_preset, simulate_bundle, with_query_drives
from app.sim.world import build_route
from app.storage.bundle import BundleError, open_bundle


def _contents(root: Path) -> dict[str, bytes]:
    return {
        str(p.relative_to(root)): p.read_bytes()
        for p in sorted(root.rglob("*"))
        if p.is_file() and p.name != "manifest.json"
    }


@pytest.fixture(scope="module")
def tiny_bundle(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("tiny") / "bundle"
    simulate_bundle("tiny", root, seed=0, progress=False, workers=1)
    return root


def test_same_seed_same_bytes_for_any_number_of_workers(tiny_bundle: Path, tmp_path: Path) -> None:
    simulate_bundle("tiny", tmp_path / "again", seed=0, progress=False, workers=2)
    first, again = _contents(tiny_bundle), _contents(tmp_path / "again")
    assert first.keys() == again.keys()
    assert len([k for k in first if k.endswith(".jpg")]) == 18
    assert all(first[k] == again[k] for k in first)


def test_other_seed_other_bytes(tiny_bundle: Path, tmp_path: Path) -> None:
    simulate_bundle("tiny", tmp_path / "other", seed=1, progress=False, workers=1)
    first, other = _contents(tiny_bundle), _contents(tmp_path / "other")
    assert sum(first[k] != other.get(k) for k in first) == len(first)


def test_bundle_opens_with_manifest_and_ground_truth(tiny_bundle: Path) -> None:
    bundle = open_bundle(tiny_bundle)
    m = bundle.manifest
    assert [(t.name, t.condition, t.role) for t in m.traversals] == [
        ("sunny_1", "sunny", "database"),
        ("snow_1", "snow", "database"),
        ("q_night", "night", "query"),
    ]
    assert m.camera is not None and m.camera["fx"] == 500.0 and m.camera["width"] == 640.0
    for name, offset in m.source["misalignment_m"].items():
        assert 0.1 <= np.hypot(*offset) <= 1.0, name
    table = bundle.table("q_night")
    assert len(table) == 6 and table.speed is not None and table.yaw_rate is not None
    assert bundle.image_path("q_night", 0).read_bytes()[:2] == b"\xff\xd8"  # JPEG


def test_existing_bundle_is_not_overwritten_by_accident(tiny_bundle: Path) -> None:
    with pytest.raises(BundleError, match="already exists"):
        simulate_bundle("tiny", tiny_bundle, progress=False, workers=1)


def _check_follows_route(root: Path, preset: SimPreset, roles: tuple[int, int] = (5, 2)) -> None:
    bundle = open_bundle(root)
    src = bundle.manifest.source
    route = build_route(preset.world)
    assert len(bundle.traversal_names("database")) == roles[0]
    assert len(bundle.traversal_names("query")) == roles[1]
    for table in bundle.tables():
        lane = src["lateral_offset_m"][table.name]
        true_xy = table.positions - np.asarray(src["misalignment_m"][table.name])
        _, lateral = route.project(true_xy, step=0.1)
        assert np.max(np.abs(lateral - lane)) < 0.3  # the lane, give or take the wander
        _, recorded = route.project(table.positions, step=0.1)
        assert np.max(np.abs(recorded - lane)) < 1.3  # plus the alignment error
        step = np.hypot(*np.diff(table.positions, axis=0).T)
        assert 0.95 < np.mean(step) < 1.05 and step.max() < 1.7


def test_demo_start_follows_the_route(tmp_path: Path) -> None:
    preset = replace(SIM_PRESETS["demo"], max_frames=12)
    simulate_bundle(preset, tmp_path / "demo", progress=False, workers=1)
    _check_follows_route(tmp_path / "demo", preset)


@pytest.mark.slow
def test_whole_demo_loop(tmp_path: Path) -> None:
    """Two of the demo's traversals over the whole loop, one per lane side (the lane
    alternates with the traversal's index) and a day and a night one: each traversal's
    plan is a pure function of (seed, index), so the other five follow the same code
    (the whole bundle's time, ~50 s on two cores, is bench/simulate.py's)."""
    simulate_bundle("demo", tmp_path / "demo", only=["sunny_2", "q_night"], progress=False,
                    workers=2)  # fmt: skip
    _check_follows_route(tmp_path / "demo", SIM_PRESETS["demo"], roles=(1, 1))
    bundle = open_bundle(tmp_path / "demo")
    lanes = bundle.manifest.source["lateral_offset_m"]
    assert np.sign(lanes["sunny_2"]) != np.sign(lanes["q_night"])
    assert all(len(t) > 280 for t in bundle.tables())


def test_fleet_keeps_paper_traversals_and_balances_lanes() -> None:
    fleet, paper = SIM_PRESETS["fleet"], replace(SIM_PRESETS["paper"], max_frames=700)
    fp, pp = plan_preset(fleet, 0), plan_preset(paper, 0)
    assert [p.spec for p in fp[: len(pp)]] == [p.spec for p in pp]
    for a, b in zip(fp, pp, strict=False):  # same plans: lane, misalignment, frames
        assert a.lateral_m == b.lateral_m and np.array_equal(a.offset, b.offset)
        assert np.array_equal(a.trajectory.x, b.trajectory.x)
    drives = fp[len(pp) :]
    assert all(p.spec.role == "query" and len(p.trajectory) == 700 for p in drives)
    for c in ("sunny", "night", "snow"):
        sides = [np.sign(p.lateral_m) for p in drives if p.spec.condition == c]
        assert len(sides) == 4 and sides.count(1.0) == 2  # both lanes, every condition


def test_appended_drives_are_the_bytes_of_a_fresh_simulation(
    tiny_bundle: Path, tmp_path: Path
) -> None:
    more = with_query_drives(replace(SIM_PRESETS["tiny"], max_frames=4), 1)
    grown = tmp_path / "grown"
    simulate_bundle(more, grown, only=["fleet_*"], progress=False, workers=1)
    simulate_bundle(more, grown, append=True, reuse=tiny_bundle, progress=False, workers=1)
    simulate_bundle(more, tmp_path / "fresh", progress=False, workers=1)
    assert _contents(grown) == _contents(tmp_path / "fresh")
    names = [t.name for t in open_bundle(grown).manifest.traversals]
    assert names == ["sunny_1", "snow_1", "q_night", "fleet_sunny_01", "fleet_snow_01"]
    with pytest.raises(BundleError, match="cannot append"):
        simulate_bundle("tiny", grown, append=True, progress=False, workers=1)
