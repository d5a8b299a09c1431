"""evaluate calibration over several held-out drives: the across_drives block, end to end."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from app.evaluation.calibration import evaluate_calibration
from app.pipeline.mapbuild import build_map
from app.sim.presets import SIM_PRESETS, simulate_bundle, with_query_drives


@pytest.fixture(scope="module")
def tiny_fleet(sim_tiny_map: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The built tiny map with two more held-out drives per condition appended."""
    out = tmp_path_factory.mktemp("tinyfleet") / "tiny"
    shutil.copytree(sim_tiny_map, out)
    preset = with_query_drives(SIM_PRESETS["tiny"], 1)
    simulate_bundle(preset, out, append=True, progress=False, workers=1)
    build_map(out, progress=False)
    return out


def test_across_drives_keeps_per_traversal_keys_and_adds_the_fleet(
    tiny_fleet: Path, tmp_path: Path
) -> None:
    queries = ["q_night", "fleet_sunny_01", "fleet_snow_01"]
    report = evaluate_calibration(tiny_fleet, queries, out_dir=tmp_path, reference_draws=3)
    for q in queries:  # today's per-traversal keys
        assert {"n", "condition", "gaussian", "gmm"} <= set(report[q])
    across = report["across_drives"]
    assert set(across) == {"night", "sunny", "snow", "all"}
    figs = across["all"]["gaussian"]
    assert figs["drives"] == sum(1 for q in queries if report[q]["n"] > 0)
    assert {"ece", "floor_ece", "reference_ece_p80", "coverage", "drives"} <= set(figs)
    assert set(figs["coverage"]) == {"0.68", "0.95", "0.997"}
    assert 0.0 <= figs["floor_ece"] <= 0.5 and figs["reference"]["draws"] == 3
    lo, hi = figs["drive_bootstrap"]["ece"]
    assert lo <= hi
    saved = json.loads((tmp_path / "calibration.json").read_text())
    assert saved["across_drives"]["all"]["gmm"]["ece"] == across["all"]["gmm"]["ece"]
    assert "Across drives" in (tmp_path / "calibration.md").read_text()
    assert (tmp_path / "reliability_fleet.png").stat().st_size > 1000
