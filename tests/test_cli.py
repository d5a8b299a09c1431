"""The command line's failures: one line on stderr naming what is wrong, exit code 2,
never a traceback (``app.cli.main`` in-process)."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from app.cli import main


def _fails(argv: list[str], capsys: pytest.CaptureFixture[str], *expected: str) -> str:
    rc = main(argv)
    err = capsys.readouterr().err
    assert rc == 2, err
    assert "Traceback" not in err
    line = err.strip().splitlines()[-1]
    assert line.startswith(f"credloc {argv[0]}: error: "), err
    for text in expected:
        assert text in line, line
    return line


@pytest.fixture
def a_file(tmp_path: Path) -> Path:
    path = tmp_path / "a_file"
    path.write_text("not a folder")
    return path


def test_writing_a_bundle_under_a_file_names_the_path(
    a_file: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # was: NotADirectoryError traceback, exit 1
    _fails(["simulate", str(a_file / "sub"), "--preset", "tiny"], capsys,
           str(a_file / "sub"), "Not a directory")  # fmt: skip


@pytest.mark.parametrize(("name", "reason"), [("missing.jpg", "No such file"), (".", "Is a directory")])  # fmt: skip
def test_localize_an_image_that_cannot_be_read(
    sim_tiny_map: Path, tmp_path: Path, name: str, reason: str,
    capsys: pytest.CaptureFixture[str],
) -> None:  # fmt: skip
    # was: FileNotFoundError / IsADirectoryError traceback, exit 1
    image = tmp_path / name
    _fails(["localize", str(sim_tiny_map), str(image)], capsys, reason)


def test_a_corrupt_features_file_is_named(
    sim_tiny_map: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # was: FeatureFileError traceback, exit 1 (localize, build-error-models, evaluate)
    bundle = tmp_path / "map"
    shutil.copytree(sim_tiny_map, bundle)
    layout = next(bundle.glob("traversals/*/features/layout.json"))
    data = next(layout.parent.glob("*.bin"))
    data.write_bytes(data.read_bytes()[:-16])
    image = next(sim_tiny_map.glob("traversals/q_night/images/*"))
    _fails(["localize", str(bundle), str(image)], capsys, str(layout), "truncated")
    layout.write_text("{")
    _fails(["localize", str(bundle), str(image)], capsys, str(layout), "unreadable")


def test_an_unconverted_bundle_is_told_to_convert_and_build_map_converts_it(
    sim_tiny_map: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:  # fmt: skip
    from app.storage.bundle import open_bundle

    bundle = tmp_path / "map"
    shutil.copytree(sim_tiny_map, bundle)
    assert main(["export-features", str(bundle), "--out", str(tmp_path / "x")]) == 0
    for t in open_bundle(bundle).traversal_names():  # a bundle from before the serving layout
        shutil.move(tmp_path / "x" / t / "features.h5", bundle / "traversals" / t)
        shutil.rmtree(bundle / "traversals" / t / "features")
    monkeypatch.setenv("CREDLOC_MAP_DIR", str(bundle))
    _fails(["serve"], capsys, "stored as features.h5 only", f"credloc build-map {bundle}")
    assert main(["build-map", str(bundle), "--quiet"]) == 0
    b = open_bundle(bundle, require=("features", "index"))
    assert not list(bundle.glob("traversals/*/features.h5"))  # one stored copy
    with b.feature_store("q_night") as store:
        assert len(store) == len(b.table("q_night"))


def test_evaluate_out_under_a_file_fails_before_the_run(
    sim_tiny_map: Path, a_file: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # was: the whole evaluation ran, then a NotADirectoryError traceback, exit 1
    out = a_file / "report"
    _fails(["evaluate", "filters", str(sim_tiny_map), "--queries", "q_night", "--out", str(out)],
           capsys, str(out), "Not a directory")  # fmt: skip


def test_serve_refuses_a_bad_map_or_store_before_starting(
    sim_tiny_map: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:  # fmt: skip
    # was: uvicorn's "Application startup failed" with the lifespan's traceback, exit 3
    monkeypatch.setenv("CREDLOC_MAP_DIR", str(tmp_path / "nope"))
    _fails(["serve"], capsys, str(tmp_path / "nope"), "no such map bundle")
    (tmp_path / "empty").mkdir()
    monkeypatch.setenv("CREDLOC_MAP_DIR", str(tmp_path / "empty"))
    _fails(["serve"], capsys, "manifest missing")
    monkeypatch.setenv("CREDLOC_MAP_DIR", str(sim_tiny_map))
    monkeypatch.setenv("CREDLOC_SESSION_STORE", "postgres://db")
    _fails(["serve"], capsys, "CREDLOC_SESSION_STORE")


@pytest.mark.parametrize(
    ("argv", "option"),
    [
        # was accepted: a bundle with inf / nan timestamps, exit 0 (negative: a row error)
        (["import", "csv", "src", "b", "--nominal-speed", "0"], "--nominal-speed"),
        (["import", "csv", "src", "b", "--nominal-speed", "nan"], "--nominal-speed"),
        (["import", "csv", "src", "b", "--nominal-speed", "-1"], "--nominal-speed"),
        # was: "invalid _origin value"
        (["import", "csv", "src", "b", "--origin", "a,b"], "--origin"),
        (["import", "csv", "src", "b", "--origin", "nan,1"], "--origin"),
        # was: "expected non-negative integer" without the option's name
        (["simulate", "b", "--seed", "-1"], "--seed"),
        (["simulate", "b", "--workers", "0"], "--workers"),
        # was: "top_n and n_verify must be >= 1" after loading the map
        (["evaluate", "retrieval", "b", "--queries", "q", "--top-n", "0"], "--top-n"),
    ],
)
def test_bad_numbers_are_refused_naming_the_option(
    argv: list[str], option: str, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as exit_:
        main(argv)
    assert exit_.value.code == 2
    assert f"argument {option}: " in capsys.readouterr().err
