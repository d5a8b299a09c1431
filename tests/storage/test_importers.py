from __future__ import annotations

import csv
from pathlib import Path

import cv2
import numpy as np
import pytest

from app.domain.geo import geodetic_to_enu
from app.storage.bundle import open_bundle
from app.storage.importers import ImportErrorDetail, import_csv, import_gardens_point


def _write_traversal(root: Path, name: str, rows: list[dict], n_images: int = 3) -> Path:
    folder = root / name
    folder.mkdir(parents=True)
    for i in range(n_images):
        img = np.full((24, 32, 3), 40 * i, np.uint8)
        cv2.imwrite(str(folder / f"im{i}.jpg"), img)
    with (folder / "poses.csv").open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    return folder


def _rows_xy(n: int = 3) -> list[dict]:
    return [{"image": f"im{i}.jpg", "x": 2.0 * i, "y": 0.0, "condition": "sunny"} for i in range(n)]


def test_generic_xy_derives_heading_and_time(tmp_path: Path) -> None:
    _write_traversal(tmp_path / "src", "t1", _rows_xy())
    b = import_csv(tmp_path / "src", tmp_path / "out", nominal_speed=2.0)
    t = open_bundle(tmp_path / "out").table("t1")
    np.testing.assert_allclose(t.heading, 0.0)
    np.testing.assert_allclose(t.timestamp, [0.0, 1.0, 2.0])
    assert list(t.image_id) == ["im0", "im1", "im2"]
    assert b.manifest.geodetic_origin is None


def test_generic_latlon_to_local_metres(tmp_path: Path) -> None:
    lat0, lon0 = 42.44, -76.50
    rows = [
        {"image": f"im{i}.jpg", "lat": lat0 + 1e-4 * i, "lon": lon0, "heading": 1.5, "timestamp": i}
        for i in range(3)
    ]
    _write_traversal(tmp_path / "src", "t1", rows)
    b = import_csv(tmp_path / "src", tmp_path / "out", condition="night")
    t = b.table("t1")
    assert b.manifest.geodetic_origin == {"lat": lat0, "lon": lon0, "alt": 0.0}
    # 1e-4 deg of latitude is ~11.1 m north at this latitude
    np.testing.assert_allclose(t.y, [0.0, 11.1, 22.2], atol=0.05)
    np.testing.assert_allclose(t.x, 0.0, atol=1e-3)
    np.testing.assert_allclose(t.heading, 1.5)
    assert t.condition == "night"


def test_stated_origin_is_used(tmp_path: Path) -> None:
    rows = [{"image": f"im{i}.jpg", "lat": 10.0, "lon": 20.0 + 1e-4 * i} for i in range(3)]
    _write_traversal(tmp_path / "src", "t1", rows)
    b = import_csv(tmp_path / "src", tmp_path / "out", origin=(10.0, 19.999, 0.0))
    want = geodetic_to_enu(np.full(3, 10.0), 20.0 + 1e-4 * np.arange(3), (10.0, 19.999, 0.0))
    np.testing.assert_allclose(b.table("t1").positions, want)


def _expect(tmp_path: Path, rows: list[dict], match: str, n_images: int = 3) -> None:
    _write_traversal(tmp_path / "src", "t1", rows, n_images=n_images)
    with pytest.raises(ImportErrorDetail, match=match):
        import_csv(tmp_path / "src", tmp_path / "out")


def test_missing_columns(tmp_path: Path) -> None:
    _expect(tmp_path, [{"image": "im0.jpg", "x": 1.0}], r"poses.csv: missing columns \['y'\]")


def test_unknown_image(tmp_path: Path) -> None:
    rows = _rows_xy() + [{"image": "ghost.jpg", "x": 9.0, "y": 0.0, "condition": "sunny"}]
    _expect(tmp_path, rows, r"poses.csv, row 5: unknown image 'ghost.jpg'")


def test_undecodable_image(tmp_path: Path) -> None:
    _write_traversal(tmp_path / "src", "t1", _rows_xy())
    (tmp_path / "src" / "t1" / "im1.jpg").write_bytes(b"this is not a jpeg")
    with pytest.raises(ImportErrorDetail, match=r"row 3: image 'im1.jpg' cannot be decoded"):
        import_csv(tmp_path / "src", tmp_path / "out")


def test_duplicate_ids(tmp_path: Path) -> None:
    rows = _rows_xy()
    rows[2]["image"] = "im0.jpg"
    _expect(tmp_path, rows, r"row 4: duplicate image id 'im0' \(first at row 2\)")


@pytest.mark.parametrize("bad", ["nan", "inf", "", "north"], ids=["nan", "inf", "empty", "text"])
def test_bad_positions(tmp_path: Path, bad: str) -> None:
    rows = _rows_xy()
    rows[1]["y"] = bad
    _expect(tmp_path, rows, r"poses.csv, row 3: column 'y'")


def test_timestamps_must_not_go_back(tmp_path: Path) -> None:
    rows = [dict(r, timestamp=t) for r, t in zip(_rows_xy(), [0.0, 2.0, 1.0], strict=True)]
    _expect(tmp_path, rows, "row 4: timestamp goes backwards")


def test_unknown_query_traversal(tmp_path: Path) -> None:
    _write_traversal(tmp_path / "src", "t1", _rows_xy())
    with pytest.raises(ImportErrorDetail, match="unknown traversals"):
        import_csv(tmp_path / "src", tmp_path / "out", query_traversals=["t9"])


def test_gardens_point_missing_columns(tmp_path: Path) -> None:
    (tmp_path / "poses.csv").write_text("traversal,image,x_m\nday,a.jpg,1\n")
    with pytest.raises(ImportErrorDetail, match="missing columns"):
        import_gardens_point(tmp_path, tmp_path / "out")


@pytest.mark.realdata
def test_gardens_point_import(gardens_point_dir: Path, tmp_path: Path) -> None:
    b = import_gardens_point(gardens_point_dir, tmp_path / "gp")
    assert b.traversal_names() == ["day_left", "day_right", "night_right"]
    assert {b.info(n).condition for n in b.traversal_names()} == {"day", "night"}
    t = b.table("night_right")
    assert len(t) == 120 and t.image_id[7] == "Image007"
    # same place, same position in every traversal (the dataset's ground truth)
    np.testing.assert_array_equal(t.positions, b.table("day_left").positions)
    assert np.all(np.diff(t.timestamp) > 0)


def test_generic_keeps_ground_truth_kinematics(tmp_path: Path) -> None:
    rows = [dict(r, speed=2.0 + i, yaw_rate=0.1 * i) for i, r in enumerate(_rows_xy())]
    _write_traversal(tmp_path / "src", "t1", rows)
    import_csv(tmp_path / "src", tmp_path / "out")
    t = open_bundle(tmp_path / "out").table("t1")  # read back from the stored table
    np.testing.assert_allclose(t.speed, [2.0, 3.0, 4.0])
    np.testing.assert_allclose(t.yaw_rate, [0.0, 0.1, 0.2])
    _write_traversal(tmp_path / "plain", "t1", _rows_xy())
    plain = import_csv(tmp_path / "plain", tmp_path / "out2").table("t1")
    assert plain.speed is None and plain.yaw_rate is None


def test_a_kinematics_column_must_be_filled(tmp_path: Path) -> None:
    rows = [dict(r, speed="" if i == 1 else 1.0) for i, r in enumerate(_rows_xy())]
    _write_traversal(tmp_path / "src", "t1", rows)
    with pytest.raises(ImportErrorDetail, match=r"row 3: column 'speed' is empty"):
        import_csv(tmp_path / "src", tmp_path / "out")
