"""bench/bigmap.py's tiled map is a servable bundle: every image has its base's features,
every traversal an error model, and a stored image localizes to one of its tile copies."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def bigmap():  # type: ignore[no-untyped-def]
    sys.path.insert(0, str(ROOT))
    spec = importlib.util.spec_from_file_location("bigmap", ROOT / "bench" / "bigmap.py")
    module = importlib.util.module_from_spec(spec)  # type: ignore[arg-type]
    spec.loader.exec_module(module)  # type: ignore[union-attr]
    return module


def test_tiled_map_serves_with_real_records(bigmap, sim_tiny_map: Path, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    from app.services.localizer import Localizer
    from app.services.served_models import load_current
    from app.storage.bundle import open_bundle

    src = open_bundle(sim_tiny_map)
    big = bigmap.make_big(sim_tiny_map, tmp_path / "big", images=40, traversals=3)
    names = big.traversal_names()
    assert len(names) == 3 and sum(len(big.table(t)) for t in names) == 40
    models = load_current(big)
    assert models is not None and sorted(models.models) == sorted(names)
    base = src.traversal_names("database")[0]
    m = len(src.table(base))
    with src.feature_store(base) as a, big.feature_store(names[0]) as b:
        for r in range(len(b)):  # row r repeats base row r mod m, record for record
            np.testing.assert_array_equal(b.read(r).descriptors, a.read(r % m).descriptors)
    assert np.ptp(big.table(names[0]).y) >= bigmap.TILE_SHIFT_M  # tiles are placed apart
    loc = Localizer.from_bundle(big)
    image_id = str(src.table(base).image_id[1])
    with src.feature_store(base) as store:
        f = store.read(1)
    r = loc.localize_features(f.keypoints, f.descriptors, f.image_size,
                              global_descriptor=np.load(src.global_path(base))[1])  # fmt: skip
    assert r.winner is not None and r.winner.image_id.split("~")[0] == image_id
    assert bigmap.make_big(sim_tiny_map, tmp_path / "big", 40, 3).root == big.root  # reused
