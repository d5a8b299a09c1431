"""Adding and retiring a traversal: the same map and models as a rebuild that keeps the
vocabulary, only the 2L new pairs matched, a new map version published with its models."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from app.pipeline.mapbuild import build_map
from app.pipeline.modelbuild import build_error_models
from app.pipeline.traversals import TraversalChangeError, add_traversal, retire_traversal
from app.services.runtime import MapRuntime
from app.storage.bundle import open_bundle
from app.storage.importers import read_traversal
from app.storage.map_versions import list_map_versions, load_map_version
from app.storage.model_versions import ErrorModelStore
from tests.pipeline.test_cluster import assert_runs_equal, current_models, pair_files

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def added(
    sim_tiny_map: Path, sim_tiny_drive: Path, tmp_path_factory: pytest.TempPathFactory
) -> tuple[Path, dict]:
    """The tiny map (L = 2) with sunny_2 added by add-traversal."""
    out = tmp_path_factory.mktemp("added") / "tiny"
    shutil.copytree(sim_tiny_map, out)
    return out, add_traversal(out, sim_tiny_drive, self_check=False)


def test_add_traversal_equals_a_keep_vocabulary_rebuild(
    added: tuple[Path, dict], sim_tiny_map: Path, sim_tiny_drive: Path, tmp_path: Path
) -> None:
    bundle_dir, result = added
    # the L+1 map from images: import the drive, build-map --keep-vocabulary, build-error-models
    rebuilt = tmp_path / "rebuilt"
    shutil.copytree(sim_tiny_map, rebuilt, ignore=shutil.ignore_patterns("records"))
    table, images = read_traversal(sim_tiny_drive)
    open_bundle(rebuilt).add_traversal(table, images)
    build_map(rebuilt, progress=False, keep_vocabulary=True)
    reference = build_error_models(rebuilt, self_check=False)

    # bit-identical: descriptors, index inputs, every pair run, every model
    for t in ("sunny_1", "snow_1", "sunny_2"):
        a = np.load(bundle_dir / "traversals" / t / "global.npy")
        np.testing.assert_array_equal(a, np.load(rebuilt / "traversals" / t / "global.npy"))
    runs, ref_runs = pair_files(bundle_dir), pair_files(rebuilt)
    assert runs.keys() == ref_runs.keys() and len(runs) == 3 * 2
    for name in runs:
        assert_runs_equal(runs[name], ref_runs[name])
    assert current_models(bundle_dir) == current_models(rebuilt)
    assert result["map_version"] == reference["map_version"]  # same map, same name

    # only the 2L pairs involving the new traversal were matched; the vocabulary was kept
    assert result["error_models"]["batch"]["tasks"] == 2 * 2
    assert result["map"]["extracted"] == {"sunny_1": 0, "snow_1": 0, "q_night": 0, "sunny_2": 6}
    fit = result["map"]["vocabulary_fit"]["sunny_2"]
    assert 0 < fit["retained_energy"] <= 1 and fit["ratio"] > 0 and "relearn" in fit


def test_the_new_map_version_is_published_with_its_models(
    added: tuple[Path, dict], sim_tiny_map: Path
) -> None:
    bundle_dir, result = added
    bundle = open_bundle(bundle_dir)
    store = ErrorModelStore(bundle.error_models_dir)
    meta = store.meta(store.current())
    assert meta["map_version"] == result["map_version"]
    mv = load_map_version(bundle, result["map_version"])
    assert mv.traversals == ("sunny_1", "snow_1", "sunny_2")
    assert mv.change == {"kind": "add", "traversal": "sunny_2"}
    old = MapRuntime.load(sim_tiny_map).map_version
    assert mv.parent == old and [v.version for v in list_map_versions(bundle)] == [old, mv.version]
    runtime = MapRuntime.load(bundle_dir)
    assert runtime.map_version == mv.version and "sunny_2" in runtime.locate.localizer.traversals


def test_retiring_the_traversal_gives_back_the_original_map_and_models(
    added: tuple[Path, dict], sim_tiny_map: Path, tmp_path: Path
) -> None:
    bundle_dir = tmp_path / "retire"
    shutil.copytree(added[0], bundle_dir)
    result = retire_traversal(bundle_dir, "sunny_2", self_check=False)
    assert result["error_models"]["batch"]["tasks"] == 0  # a refit from stored records only
    assert result["map_version"] == MapRuntime.load(sim_tiny_map).map_version
    assert current_models(bundle_dir) == current_models(sim_tiny_map)
    bundle = open_bundle(bundle_dir)
    assert bundle.info("sunny_2").role == "retired"
    assert (bundle.traversal_dir("sunny_2") / "global.npy").is_file()  # kept for old versions
    with pytest.raises(TraversalChangeError, match="fewer than 2"):
        retire_traversal(bundle_dir, "snow_1", self_check=False)


@pytest.mark.parametrize(
    "name, match",
    [("../evil", "traversal name"), ("sunny_1", "already served"), ("q_night", "query traversal")],
    ids=["path", "served", "taken"],
)
def test_add_traversal_refuses_bad_names(
    sim_tiny_map: Path, sim_tiny_drive: Path, tmp_path: Path, name: str, match: str
) -> None:
    bundle_dir = tmp_path / "tiny"
    shutil.copytree(sim_tiny_map, bundle_dir, ignore=shutil.ignore_patterns("records"))
    before = json.loads((bundle_dir / "manifest.json").read_text())
    with pytest.raises(TraversalChangeError, match=match):
        add_traversal(bundle_dir, sim_tiny_drive, name, self_check=False)
    assert json.loads((bundle_dir / "manifest.json").read_text()) == before
