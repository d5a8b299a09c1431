from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from app.storage.bundle import (
    BUNDLE_FORMAT_VERSION,
    BundleError,
    BundleFormatError,
    BundleIncomplete,
    BundleNotFound,
    MapBundle,
    open_bundle,
)
from app.storage.tables import TraversalTable


def _table(name: str, n: int = 4, condition: str = "sunny") -> TraversalTable:
    rng = np.random.default_rng(len(name))
    return TraversalTable(
        name=name,
        condition=condition,
        image_id=np.array([f"{name}_{i:03d}" for i in range(n)]),
        file=np.array([f"{i:03d}.png" for i in range(n)]),
        timestamp=np.arange(n) * 0.1 + 1e9 / 7,  # awkward floats must survive the CSV
        x=rng.normal(size=n) * 100,
        y=rng.normal(size=n) * 100,
        heading=rng.uniform(-np.pi, np.pi, n),
        speed=rng.uniform(5, 15, n),
        yaw_rate=rng.normal(size=n) * 0.1,
    )


def _png(seed: int) -> bytes:
    img = np.random.default_rng(seed).integers(0, 255, (8, 8), dtype=np.uint8)
    return cv2.imencode(".png", img)[1].tobytes()


def _make(root: Path) -> MapBundle:
    b = MapBundle.create(
        root, "t", source={"kind": "test"}, geodetic_origin={"lat": 1.0, "lon": 2.0, "alt": 0.0}
    )
    for k, (name, role) in enumerate([("a", "database"), ("b", "database"), ("q", "query")]):
        t = _table(name, condition=["sunny", "night", "snow"][k])
        b.add_traversal(t, ((f, _png(i)) for i, f in enumerate(t.file)), role=role)
    return b


def test_round_trip_is_exact(tmp_path: Path) -> None:
    made = _make(tmp_path / "b")
    loaded = open_bundle(tmp_path / "b")
    assert loaded.manifest == made.manifest
    assert loaded.traversal_names(role="database") == ["a", "b"]
    assert loaded.traversal_names(role="query") == ["q"]
    for name in ["a", "b", "q"]:
        want, got = made.table(name), loaded.table(name)
        for col in ["image_id", "file", "timestamp", "x", "y", "heading", "speed", "yaw_rate"]:
            np.testing.assert_array_equal(getattr(got, col), getattr(want, col), err_msg=col)
        assert got.condition == want.condition
        assert loaded.image_path(name, 2).read_bytes() == _png(2)


def test_missing_bundle(tmp_path: Path) -> None:
    with pytest.raises(BundleNotFound, match="no such map bundle"):
        open_bundle(tmp_path / "nope")


def test_partial_bundle_names_the_missing_file(tmp_path: Path) -> None:
    _make(tmp_path / "b")
    (tmp_path / "b" / "traversals" / "b" / "images.csv").unlink()
    with pytest.raises(BundleIncomplete, match=r"traversals/b/images.csv"):
        open_bundle(tmp_path / "b")
    (tmp_path / "b" / "manifest.json").unlink()
    with pytest.raises(BundleIncomplete, match="manifest missing"):
        open_bundle(tmp_path / "b")


def test_unbuilt_stage_is_reported(tmp_path: Path) -> None:
    _make(tmp_path / "b")
    with pytest.raises(BundleIncomplete, match="build-map"):
        open_bundle(tmp_path / "b", require=("features",))


@pytest.mark.parametrize(
    "edit, match",
    [
        (lambda m: m.update(format_version=BUNDLE_FORMAT_VERSION + 1), "newer than this credloc"),
        (lambda m: m.update(format="something-else"), "not a credloc map bundle"),
        (lambda m: m.pop("traversals"), "malformed manifest"),
    ],
    ids=["newer", "foreign", "malformed"],
)
def test_bad_manifest(tmp_path: Path, edit, match: str) -> None:
    _make(tmp_path / "b")
    path = tmp_path / "b" / "manifest.json"
    m = json.loads(path.read_text())
    edit(m)
    path.write_text(json.dumps(m))
    with pytest.raises(BundleFormatError, match=match):
        open_bundle(tmp_path / "b")


def test_garbage_manifest(tmp_path: Path) -> None:
    _make(tmp_path / "b")
    (tmp_path / "b" / "manifest.json").write_text("{not json")
    with pytest.raises(BundleFormatError, match="unreadable manifest"):
        open_bundle(tmp_path / "b")


def test_create_refuses_to_clobber(tmp_path: Path) -> None:
    _make(tmp_path / "b")
    with pytest.raises(BundleError, match="already exists"):
        MapBundle.create(tmp_path / "b", "t", source={})
    MapBundle.create(tmp_path / "b", "t", source={}, overwrite=True)


def test_duplicate_traversal_refused(tmp_path: Path) -> None:
    b = _make(tmp_path / "b")
    t = _table("a")
    with pytest.raises(BundleError, match="already in the bundle"):
        b.add_traversal(t, ((f, _png(0)) for f in t.file))
