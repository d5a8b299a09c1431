"""Weak fixes: a no-fix frame's turned-down best candidate as a fix from the fusion floor.

The localizer's floor (``DEFAULT_MIN_INLIERS``) keeps chance matches out of an answer
that stands alone; the product's filters take the candidates it turns down from
``FUSION_MIN_INLIERS`` on, with the error model fitted on the same fixes.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from app.pipeline.crossval import QueryRun, WeakCandidates, with_weak_fixes
from app.pipeline.modelbuild import Workspace
from app.services.localizer import (
    DEFAULT_MIN_INLIERS,
    FUSION_MIN_INLIERS,
    Localizer,
    LocalizerConfig,
)
from app.storage.bundle import open_bundle


def _run(n_kpm: list[int], ok: list[bool]) -> QueryRun:
    n = len(n_kpm)
    okv = np.array(ok)
    status = np.array(["ok" if o else "no_fix" for o in ok])
    fix = np.where(okv[:, None], np.c_[np.arange(n, dtype=float), np.zeros(n)], np.nan)
    return QueryRun("q", "day", ("a",), np.arange(n, dtype=float), np.zeros((n, 2)),
                    np.zeros(n), status, fix, np.where(okv, "a", "").astype(np.str_),
                    np.full(n, 0.5), np.array(n_kpm), np.zeros(n, bool))  # fmt: skip


def _weak(run: QueryRun, min_kpm: int = 1) -> WeakCandidates:
    n = len(run.status)
    xy = np.where(run.ok[:, None], np.nan, np.c_[np.full(n, 7.0), np.full(n, -3.0)])
    xy[run.n_kpm == 0] = np.nan  # nothing verified: no candidate at all
    heading = np.where(run.ok, np.nan, 1.25)
    trav = np.where(run.ok | (run.n_kpm == 0), "", "b").astype(np.str_)
    return WeakCandidates(xy, heading, trav, run.n_kpm.copy(), min_kpm)


def test_no_fix_frames_from_the_floor_on_become_fixes_and_nothing_else_changes() -> None:
    run = _run([60, 20, 13, 0, 30, 14], [True, False, False, False, True, False])
    out = with_weak_fixes(run, _weak(run), floor=14)
    np.testing.assert_array_equal(out.ok, [True, True, False, False, True, True])
    for i in (1, 5):  # the turned-down candidate, with its heading and traversal
        np.testing.assert_array_equal(out.fix_xy[i], [7.0, -3.0])
        assert out.match_heading[i] == 1.25 and out.match_traversal[i] == "b"
    for i in (0, 4):  # fixes keep theirs
        np.testing.assert_array_equal(out.fix_xy[i], run.fix_xy[i])
        assert out.match_traversal[i] == "a" and out.match_heading[i] == 0.5
    assert np.isnan(out.fix_xy[[2, 3]]).all() and set(out.status[[2, 3]]) == {"no_fix"}
    np.testing.assert_array_equal(out.n_kpm, run.n_kpm)
    # a floor at or above every no-fix's n_kpm is the run as it was
    assert with_weak_fixes(run, _weak(run), floor=DEFAULT_MIN_INLIERS) is run


def test_a_floor_below_what_the_cache_matched_is_refused() -> None:
    run = _run([20, 15], [False, False])
    with pytest.raises(ValueError, match="n_kpm >= 16"):
        with_weak_fixes(run, _weak(run, min_kpm=16), floor=14)


def test_weak_candidates_round_trip(tmp_path: Path) -> None:
    run = _run([60, 20, 0], [True, False, False])
    weak = _weak(run, min_kpm=14)
    weak.save(tmp_path / "w.npz")
    back = WeakCandidates.load(tmp_path / "w.npz")
    assert back.min_kpm == 14
    np.testing.assert_array_equal(back.fix_xy, weak.fix_xy)
    np.testing.assert_array_equal(back.match_traversal, weak.match_traversal)


@pytest.fixture(scope="module")
def gp_pairs(gardens_point_map: Path, tmp_path_factory: pytest.TempPathFactory) -> Workspace:
    """A workspace over the Gardens Point map's cached pair runs, its cache a copy (the
    weak candidates are written beside the pair runs)."""
    bundle = open_bundle(gardens_point_map, require=("features", "index"))
    names = bundle.traversal_names()
    ws = Workspace.open(bundle, names)
    cache = tmp_path_factory.mktemp("gp_weak") / ws.cache_dir.name
    if ws.cache_dir.is_dir():
        shutil.copytree(ws.cache_dir, cache)
    else:  # a map built without its pair runs: they are matched here
        cache.mkdir(parents=True)
    ws.cache_dir = cache
    ws.fusion_floor = FUSION_MIN_INLIERS
    return ws


@pytest.mark.slow
def test_gardens_point_weak_fixes_are_what_a_floor_0_localizer_answers(gp_pairs: Workspace) -> None:
    ws = gp_pairs
    names = ws.traversals
    loc = Localizer.from_bundle(ws.bundle, traversals=names, config=LocalizerConfig(min_inliers=0))
    a, b = names[0], names[1]
    ws.fusion_floor = None
    plain = ws.pair(a, b)
    ws.fusion_floor = FUSION_MIN_INLIERS
    weak = ws.pair(a, b)
    turned = np.flatnonzero(weak.ok & ~plain.ok)
    assert len(turned) >= 1
    assert (weak.n_kpm[turned] >= FUSION_MIN_INLIERS).all()
    assert (weak.n_kpm[turned] < DEFAULT_MIN_INLIERS).all()
    ids = ws.bundle.table(a).image_id
    for i in turned[:5]:
        r = loc.localize_stored(a, str(ids[i]), [b])
        assert r.winner is not None and r.winner.n_kpm == weak.n_kpm[i]
        np.testing.assert_allclose(weak.fix_xy[i], r.winner.pose.xy)
    # every no-fix left from the floor on would need a candidate a floor-0 localizer lacks
    assert not (~weak.ok & (weak.n_kpm >= FUSION_MIN_INLIERS)).any()


@pytest.mark.slow
def test_gardens_point_turned_down_candidates_are_mostly_the_right_place(
    gp_pairs: Workspace,
) -> None:
    """Why the filters take them: measured over the three held-out folds' pair runs, 167
    of 215 (78 %) turned-down candidates with 14 <= n_kpm < 24 were within 10 m of the
    truth (docs/filters.md, "Weak fixes"). Over this map's six pair runs the share must
    stay above 0.6, 4 standard errors (~0.04 at n ~ 100) under it; the rest
    is what the error model's wrong-place probability in those bins carries."""
    ws = gp_pairs
    right = n = 0
    for a in ws.traversals:
        for b in ws.traversals:
            if a == b:
                continue
            ws.fusion_floor = None
            plain = ws.pair(a, b)
            ws.fusion_floor = FUSION_MIN_INLIERS
            run = ws.pair(a, b)
            turned = run.ok & ~plain.ok
            err = np.linalg.norm(run.fix_xy[turned] - run.true_xy[turned], axis=1)
            n += int(turned.sum())
            right += int((err <= 10.0).sum())
    print(f"\nturned-down candidates from n_kpm {FUSION_MIN_INLIERS}: {n}, right place {right}")
    assert n >= 40
    assert right / n >= 0.6
