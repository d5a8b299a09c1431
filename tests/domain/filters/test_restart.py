"""Track-loss restart: K fixes in a row failing the chi-square gate restart the filter."""

from __future__ import annotations

import json

import numpy as np
import pytest

from app.domain.filters.config import FilterStateError, GsfConfig, SpfConfig
from app.domain.filters.gsf import GaussianSumFilter
from app.domain.filters.integrity import chi2_threshold, gate
from app.domain.filters.motion import HEADING, Odometry
from app.domain.filters.spf import SigmaPointFilter
from app.domain.filters.state import SpfBelief, filter_state_from_dict, filter_state_to_dict
from app.domain.types import Gaussian, GaussianMixture, Measurement

R = Gaussian(np.zeros(2), np.eye(2) * 4.0)
MIX = GaussianMixture(
    np.array([0.7, 0.3]), np.array([[0.0, 0.0], [1.0, 0.0]]), np.array([np.eye(2) * 4.0] * 2)
)


def _fix(t: float, x: float, y: float = 0.0, heading: float | None = 0.0) -> Measurement:
    return Measurement(t, np.array([x, y]), R, MIX, heading=heading)


def _driving(flt, n: int = 6):
    """A belief driving along +x at 10 m/s, every fix consistent."""
    b = flt.initialize(_fix(0.0, 0.0))
    for k in range(1, n):
        u = flt.update(b, _fix(float(k), 10.0 * k))
        assert u.passed and not u.restarted
        b = u.posterior
    assert b.failed_run == 0
    return b


def test_gate_counts_failures_in_a_row_and_restarts_at_k() -> None:
    thr = chi2_threshold(0.99, 2)
    run = 0
    outcomes = []
    for nis in (1.0, 50.0, 50.0, 2.0, 50.0, 50.0, 50.0):
        g = gate(nis, 2, 0.99, reject=True, failed_run=run, restart_after=3)
        outcomes.append((g.passed, g.rejected, g.failed_run, g.restart))
        run = g.failed_run
        assert g.threshold == thr
    assert outcomes == [
        (True, False, 0, False),
        (False, True, 1, False),
        (False, True, 2, False),
        (True, False, 0, False),  # a passing fix resets the run
        (False, True, 1, False),
        (False, True, 2, False),
        (False, False, 0, True),  # the third in a row restarts instead of being rejected
    ]


def test_gate_never_restarts_when_off_or_for_odometry() -> None:
    g = gate(1e6, 2, 0.99, reject=False, failed_run=99, restart_after=0)
    assert not g.restart and g.failed_run == 100
    g = gate(1e6, 1, 0.99, reject=True, failed_run=4, restart_after=5, counts=False)
    assert not g.restart and g.rejected and g.failed_run == 4


@pytest.mark.parametrize("kind", ["spf", "gsf"])
@pytest.mark.parametrize("reject", [False, True], ids=["fuse", "reject"])
def test_k_fixes_in_a_row_off_the_track_restart_the_filter(kind: str, reject: bool) -> None:
    k = 3
    spf_cfg = SpfConfig(reject_outliers=reject, restart_after=k)
    flt = SigmaPointFilter(spf_cfg) if kind == "spf" else GaussianSumFilter(GsfConfig(spf=spf_cfg))
    b = _driving(flt)
    # fixes far from the track and from each other (each fails even after the one
    # before was fused), the last one 200 m north-east, heading north
    far = [(-800.0, -900.0), (1500.0, -2000.0), (500.0, 220.0)]
    fixes = [_fix(6.0 + i, x, y, heading=np.pi / 2) for i, (x, y) in enumerate(far)]
    for i, fix in enumerate(fixes):
        u = flt.update(b, fix)
        assert not u.passed
        assert u.restarted is (i == k - 1)
        assert u.rejected is (reject and i < k - 1)
        b = u.posterior
        assert b.failed_run == (0 if i == k - 1 else i + 1)
    # the restart is a fresh start from the k-th fix: its position and its image's heading
    post, fresh = b.summary(), flt.initialize(fixes[-1]).summary()
    np.testing.assert_array_equal(post.mean, fresh.mean)
    np.testing.assert_array_equal(post.cov, fresh.cov)
    assert post.mean[HEADING] == pytest.approx(np.pi / 2)
    assert abs(post.mean[1] - 220.0) < 1e-9
    # and the new track continues without further restarts
    u = flt.update(b, _fix(9.0, 500.0, 221.0, heading=np.pi / 2))
    assert u.passed and not u.restarted and u.posterior.failed_run == 0


@pytest.mark.parametrize("kind", ["spf", "gsf"])
def test_restart_off_keeps_fusing_the_failing_fixes(kind: str) -> None:
    spf_cfg = SpfConfig(restart_after=0)
    flt = SigmaPointFilter(spf_cfg) if kind == "spf" else GaussianSumFilter(GsfConfig(spf=spf_cfg))
    b = _driving(flt)
    sign = 1.0
    for i in range(10):
        sign = -sign  # alternating 1 km apart: every one fails
        u = flt.update(b, _fix(6.0 + i, 500.0 * sign, 500.0 * sign))
        assert not u.passed and not u.restarted
        b = u.posterior
        assert b.failed_run == i + 1  # counted, never acted on
    assert SpfConfig().restart_after == 0


def test_odometry_neither_counts_nor_resets_the_run() -> None:
    spf = SigmaPointFilter(SpfConfig(restart_after=3))
    b = _driving(spf)
    b = spf.update(b, _fix(6.0, 500.0, 200.0)).posterior
    assert b.failed_run == 1
    u = spf.update_odometry(b, Odometry(6.5, speed=10.0, speed_std=0.5))
    assert u.posterior.failed_run == 1 and not u.restarted


@pytest.mark.parametrize("kind", ["spf", "gsf"])
def test_restart_without_a_heading_keeps_the_lost_tracks(kind: str) -> None:
    spf_cfg = SpfConfig(restart_after=1)
    flt = SigmaPointFilter(spf_cfg) if kind == "spf" else GaussianSumFilter(GsfConfig(spf=spf_cfg))
    b = flt.initialize(_fix(0.0, 0.0, heading=1.2))
    for k in range(1, 6):  # along the 1.2 rad direction at 10 m/s
        xy = 10.0 * k * np.array([np.cos(1.2), np.sin(1.2)])
        b = flt.update(b, _fix(float(k), *xy, heading=1.2)).posterior
    u = flt.update(b, _fix(6.0, 500.0, 200.0, heading=None))
    lost = u.prior.summary().mean[HEADING]  # the lost track's, predicted to the fix
    assert u.restarted
    assert u.posterior.summary().mean[HEADING] == pytest.approx(lost, abs=1e-9)
    assert abs(lost - 1.2) < 0.1


def test_failed_run_round_trips_and_old_states_read_as_zero() -> None:
    spf = SigmaPointFilter(SpfConfig(restart_after=4))
    b = _driving(spf)
    b = spf.update(b, _fix(6.0, 500.0, 200.0)).posterior
    b = spf.update(b, _fix(7.0, 500.0, 210.0)).posterior
    assert b.failed_run == 2
    cfg, back = filter_state_from_dict(json.loads(json.dumps(filter_state_to_dict(spf.config, b))))
    assert cfg.restart_after == 4 and back.failed_run == 2
    old = b.to_dict()
    del old["failed_run"]  # a state written before the field existed
    assert SpfBelief.from_dict(old).failed_run == 0


@pytest.mark.parametrize("bad", [-1, 1.5, "3", True])
def test_broken_failed_run_or_restart_after_fails_clearly(bad) -> None:
    spf = SigmaPointFilter()
    d = _driving(spf).to_dict()
    d["failed_run"] = bad
    with pytest.raises(FilterStateError, match="failed_run"):
        SpfBelief.from_dict(d)
    cfg = SpfConfig().to_dict()
    cfg["restart_after"] = bad
    with pytest.raises(FilterStateError, match="restart_after"):
        SpfConfig.from_dict(cfg)


@pytest.mark.parametrize("kind", ["spf", "gsf"])
def test_vague_fixes_never_declare_the_track_lost(kind: str) -> None:
    # +-400 m fixes 3 km off fail the gate in a row (e.g. noise images verifying at one
    # wrong map image) but know far less than a track known to a few metres
    spf_cfg = SpfConfig(restart_after=3, reject_outliers=True)
    flt = SigmaPointFilter(spf_cfg) if kind == "spf" else GaussianSumFilter(GsfConfig(spf=spf_cfg))
    b = _driving(flt)
    vague = Gaussian(np.zeros(2), np.eye(2) * 400.0**2)
    for i in range(6):
        fix = Measurement(6.0 + 0.2 * i, np.array([60.0, 3000.0]), vague, heading=0.0)
        u = flt.update(b, fix)
        assert not u.passed and u.rejected and not u.restarted
        b = u.posterior
    assert b.failed_run == 0
    # a sharp fix still counts
    u = flt.update(b, _fix(7.5, 120.0, 300.0))
    assert not u.passed and u.posterior.failed_run == 1


def test_informative_fix_compares_rms_radii() -> None:
    from app.domain.filters.integrity import informative_fix

    prior = np.diag([4.0, 5.0])  # rms radius 3 m
    assert informative_fix(np.eye(2) * 450.0, prior, 10.0)  # 30 m: exactly 10x
    assert not informative_fix(np.eye(2) * 451.0, prior, 10.0)
