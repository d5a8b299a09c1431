"""The error-model pipeline end to end on the simulator's tiny map (no shared data needed).

Cross-validation records (with and without a frame stride), a committed version, and
the two evaluation commands through the real CLI with the JSON shapes the issues fix.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from app.pipeline.crossval import QueryRun, pair_path, pair_run, winner_run
from app.pipeline.modelbuild import Workspace, build_error_models, self_check_warnings
from app.services.served_models import load_current
from app.storage.bundle import open_bundle

pytestmark = pytest.mark.slow


@pytest.fixture
def tiny(sim_tiny_map: Path, tmp_path: Path) -> Path:
    out = tmp_path / "tiny"
    shutil.copytree(sim_tiny_map, out)
    return out


def credloc(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "app.cli", *args], capture_output=True, text=True, timeout=600
    )


def test_a_strided_pair_run_keeps_every_nth_frame_aligned_with_its_table(tiny: Path) -> None:
    bundle = open_bundle(tiny, require=("features", "index"))
    db = bundle.traversal_names("database")
    ws = Workspace.open(bundle, db, stride=2)
    full = pair_run(ws.localizer, ws.cache_dir, db[0], db[1], workers=1)
    half = pair_run(ws.localizer, ws.cache_dir, db[0], db[1], workers=1, stride=2)
    table = bundle.table(db[0])
    assert len(full.status) == len(table)
    assert len(half.status) == len(range(0, len(table), 2))
    np.testing.assert_array_equal(half.timestamp, table.timestamp[::2])
    np.testing.assert_array_equal(half.true_xy, full.true_xy[::2])
    assert pair_path(ws.cache_dir, bundle, db[0], db[1], 2).is_file()
    with pytest.raises(ValueError, match="stride"):
        pair_run(ws.localizer, ws.cache_dir, db[0], db[1], stride=0)


def test_a_strided_build_commits_a_version_that_says_so(tiny: Path) -> None:
    before = load_current(open_bundle(tiny))
    result = build_error_models(tiny, pair_stride=2, self_check=False)
    assert result["pair_stride"] == 2
    now = load_current(open_bundle(tiny))
    assert now is not None and before is not None and now.version != before.version
    assert now.meta["pair_stride"] == 2 and now.meta["n_records"] > 0
    assert now.meta["config"]["records"] == "winners"  # the default
    assert now.meta["config"]["pair_correlation"] is None  # estimated ...
    rho = now.meta["pair_correlation"]  # ... and the estimate recorded
    assert 0.0 <= rho <= 1.0
    assert all(m.config.pair_correlation == rho for m in now.models.values())


def test_evaluate_calibration_cli_prints_the_documented_shape(tiny: Path) -> None:
    query = open_bundle(tiny).traversal_names("query")
    proc = credloc("evaluate", "calibration", str(tiny), "--queries", ",".join(query), "--json")
    assert proc.returncode == 0, proc.stderr
    report = json.loads(proc.stdout)
    assert set(report) == set(query) | {"across_drives"}  # per traversal, then the fleet
    assert set(report["across_drives"]["all"]) == {"gaussian", "gmm"}
    for r in (report[q] for q in query):
        assert r["n"] >= 0
        for kind in ("gaussian", "gmm"):
            assert 0.0 <= r[kind]["ece"] <= 1.0
            assert set(r[kind]["coverage"]) == {"0.68", "0.95", "0.997"}
            assert all(0.0 <= v <= 1.0 for v in r[kind]["coverage"].values())
            lo, hi = r[kind]["ece_ci"]
            assert r[kind]["bootstrap_block"] >= 1 and lo <= hi


METHOD_NAMES = ("baseline+spf", "gaussian+spf", "baseline+gsf", "gmm+gsf")


def test_evaluate_filters_cli_prints_the_four_methods(tiny: Path, tmp_path: Path) -> None:
    query = open_bundle(tiny).traversal_names("query")
    out = tmp_path / "filters"
    proc = credloc("evaluate", "filters", str(tiny), "--queries", query[0], "--json",
                   "--out", str(out))  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    report = json.loads(proc.stdout)
    methods = report[query[0]]
    assert set(methods) >= {"baseline+spf", "gaussian+spf", "baseline+gsf", "gmm+gsf"}
    for name in ("baseline+spf", "gaussian+spf", "baseline+gsf", "gmm+gsf"):
        m = methods[name]
        assert m["d_err_m"] >= 0.0
        assert set(m["credibility"]) == {"0.68", "0.95", "0.997"}
        assert all(0.0 <= v <= 1.0 for v in m["credibility"].values())
        lo, hi = m["d_err_ci_m"]  # block-bootstrap intervals around the figures
        assert lo <= m["d_err_m"] <= hi and m["bootstrap_block"] >= 1
        for c, (lo, hi) in m["credibility_ci"].items():
            assert 0.0 <= lo <= m["credibility"][c] <= hi <= 1.0
    assert any(p.suffix == ".png" for p in out.rglob("*"))
    table = next(out.glob("*.md")).read_text()
    assert "95 % intervals: circular block bootstrap" in table
    assert "| Raw fixes (mean error) | " in table
    # the default is what a session gets: the motion preset's product defaults
    settings = methods["settings"]
    assert settings["mode"] == "product" and settings["preset"] in ("car", "pedestrian")
    # the fixes below the localizer's floor the product mode fused (weak fixes)
    assert 0 <= methods["measurement"]["weak_fixes"] <= methods["measurement"]["n_frames"]
    assert settings == {"mode": "product", "preset": settings["preset"],
                        **_product(settings["preset"])}  # fmt: skip


def _product(preset: str) -> dict[str, object]:
    from app.domain.filters import PRODUCT_DEFAULTS, product_config
    from app.services.localizer import FUSION_MIN_INLIERS

    c = product_config(preset)
    return {"gate_level": c.gate_level, "reject_outliers": c.reject_outliers,
            "restart_after": c.restart_after,
            "noise_scale": PRODUCT_DEFAULTS[preset].noise_scale,
            "gsf_centre_mixture": PRODUCT_DEFAULTS[preset].centre_mixture,
            "heading_std": c.heading_std, "yaw_rate_time_constant": c.yaw_rate_time_constant,
            "speed_time_constant": c.speed_time_constant,
            "fusion_min_inliers": FUSION_MIN_INLIERS}  # fmt: skip


def test_evaluate_filters_paper_mode_fuses_every_fix(tiny: Path) -> None:
    from app.evaluation.filters import evaluate_filters

    query = open_bundle(tiny).traversal_names("query")[0]
    paper = evaluate_filters(tiny, [query], paper=True)[query]
    gated = evaluate_filters(tiny, [query], paper=True, reject_outliers=True)[query]
    assert "settings" not in paper  # the paper's output keeps today's keys only
    assert "extrapolated_fraction" not in paper["measurement"]  # no support flag there
    assert "weak_fixes" not in paper["measurement"]  # nor fixes below the localizer's floor
    for name in METHOD_NAMES:
        assert paper[name]["n_rejected"] == 0
        assert 0 <= gated[name]["n_rejected"] < gated["measurement"]["n_frames"]
        assert gated[name]["n_scored"] == paper[name]["n_scored"]


def test_evaluate_refuses_an_unknown_query_traversal(tiny: Path) -> None:
    proc = credloc("evaluate", "calibration", str(tiny), "--queries", "nope", "--json")
    assert proc.returncode != 0
    assert "nope" in proc.stderr and "Traceback" not in proc.stderr


def _run(db: str, n_kpm: list[int], ok: list[bool], x: float) -> QueryRun:
    n = len(n_kpm)
    status = np.array(["ok" if o else "no_fix" for o in ok])
    fix = np.where(np.array(ok)[:, None], np.c_[np.full(n, x), np.zeros(n)], np.nan)
    return QueryRun("q", "day", (db,), np.arange(n, dtype=float), np.zeros((n, 2)),
                    np.zeros(n), status, fix, np.where(ok, db, "").astype(np.str_),
                    np.zeros(n), np.array(n_kpm), np.zeros(n, bool))  # fmt: skip


def test_winner_run_picks_the_most_inliers_among_fixes_per_frame() -> None:
    a = _run("a", [50, 10, 90, 5], [True, False, True, False], 1.0)
    b = _run("b", [40, 30, 95, 8], [True, True, False, False], 2.0)
    w = winner_run([a, b])
    assert w.match_traversal.tolist() == ["a", "b", "a", ""]
    assert w.n_kpm.tolist() == [50, 30, 90, 8]  # frame 2: b's 95 is no fix; frame 3: best no-fix
    assert w.status.tolist() == ["ok", "ok", "ok", "no_fix"]
    assert w.fix_xy[:3, 0].tolist() == [1.0, 2.0, 1.0] and np.isnan(w.fix_xy[3]).all()
    assert set(w.database) == {"a", "b"}


def test_a_traversal_that_never_wins_borrows_everyone_s_records() -> None:
    from app.domain.error_model.config import ErrorModelConfig
    from app.domain.error_model.records import ErrorRecords
    from app.pipeline.modelbuild import MIN_OWN_FIXES, fit_models

    rng = np.random.default_rng(0)
    n = 4 * MIN_OWN_FIXES
    recs = ErrorRecords(
        n_kpm=rng.integers(30, 500, n), err_ego=rng.normal(0, 1, (n, 2)),
        db_traversal=np.array(["a"] * (n - 3) + ["c"] * 3), query_traversal=np.full(n, "b"),
        db_condition=np.full(n, "day"), query_condition=np.full(n, "day"), status=np.full(n, "ok"),
    )  # fmt: skip
    models = fit_models(recs, ErrorModelConfig(grouping=None), ["a", "c", "d"])
    assert set(models) == {"a", "c", "d"}
    assert "borrowed" not in models["a"].data
    assert "borrowed" in models["c"].data and "borrowed" in models["d"].data
    assert models["d"].data["n_fix"] == n


def test_the_demo_bootstrap_builds_a_servable_map_and_resumes(tmp_path: Path) -> None:
    """What `make serve` does on a fresh clone (with the tiny preset for speed)."""
    from app.cli import ensure_demo_map

    root = tmp_path / "demo"
    ensure_demo_map(root, preset="tiny")
    bundle = open_bundle(root, require=("features", "index"))
    first = load_current(bundle)
    assert first is not None and set(first.models) == set(bundle.traversal_names("database"))
    (root / "error_models" / "CURRENT").unlink()  # an interrupted first start
    ensure_demo_map(root, preset="tiny")  # keeps the map, fits the models again
    again = load_current(open_bundle(root))
    assert again is not None and again.version != first.version


@pytest.mark.parametrize("kind", ["blur", "saltpepper"])
def test_evaluate_filters_with_corrupted_frames(tiny: Path, kind: str) -> None:
    from app.evaluation.filters import evaluate_filters

    query = open_bundle(tiny).traversal_names("query")[0]
    report = evaluate_filters(tiny, [query], corrupt=kind, out_dir=tiny / "out")[query]
    json.loads(json.dumps(report, allow_nan=False))  # valid JSON: no NaN even without fixes
    assert 0.0 < report["measurement"]["corrupted_fraction"] <= 0.5
    for name in ("baseline+spf", "gaussian+spf", "baseline+gsf", "gmm+gsf"):
        m = report[name]
        # the tiny night query has 1 fix in 6 frames: corrupting half can leave none
        if m["n_scored"] == 0:
            assert m["d_err_m"] is None and set(m["credibility"].values()) == {None}
        else:
            assert m["d_err_m"] >= 0.0
    with pytest.raises(ValueError, match="unknown corruption"):
        evaluate_filters(tiny, [query], corrupt="fog")


def test_self_check_warnings_name_the_fold_model_and_side() -> None:
    folds = {
        "night_2": {"condition": "night", "n": 1801,
                    "gaussian": {"coverage": {"0.68": 0.05, "0.95": 0.91, "0.997": 0.99}},
                    "gmm": {"coverage": {"0.68": 0.0, "0.95": 0.84, "0.997": 0.98}}},
        "snow_2": {"condition": "snow", "n": 1771,
                   "gaussian": {"coverage": {"0.68": 0.73, "0.95": 0.99, "0.997": 1.0}}},
    }  # fmt: skip
    warnings = self_check_warnings(folds)
    got = [(w["traversal"], w["model"], w["level"], w["verdict"]) for w in warnings]
    assert got == [
        ("night_2", "gaussian", 0.68, "overconfident"),
        ("night_2", "gmm", 0.68, "overconfident"),
        ("night_2", "gmm", 0.95, "overconfident"),
    ]
    assert warnings[2]["message"].startswith("night_2 held out (gmm): overconfident at 0.95, 0.840")
    assert all(w["condition"] == "night" for w in warnings)


def test_the_build_command_prints_its_self_check_warnings(
    capsys: pytest.CaptureFixture[str],
) -> None:
    from app.cli import _report_build

    folds = {"night_2": {"condition": "night", "n": 9,
                         "gaussian": {"coverage": {"0.68": 0.05, "0.95": 0.95}}}}  # fmt: skip
    result = {"version": "v1", "traversals": ["a", "b", "c"], "n_fixed_records": 9,
              "n_records": 10, "build_seconds": 1.0,
              "calibration": {"warnings": self_check_warnings(folds)}}  # fmt: skip
    _report_build(result, progress_json=False)
    out, err = capsys.readouterr()
    assert out.startswith("error models v1: 3 traversals")
    assert "1 coverage warning" in err
    assert "night_2 held out (gaussian): overconfident at 0.68 (0.050 inside)" in err
    _report_build(result, progress_json=True)
    done = json.loads(capsys.readouterr().out)
    assert done["event"] == "done" and done["warnings"][0]["traversal"] == "night_2"
    _report_build({**result, "calibration": {}}, progress_json=False)  # no self-check ran
    assert capsys.readouterr().err == ""
