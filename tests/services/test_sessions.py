from __future__ import annotations

import numpy as np
import pytest

from app.domain.errors import InvalidInput, SessionConflict
from app.domain.types import Gaussian, GaussianMixture, Measurement
from app.services.sessions import SessionService
from app.storage.sessions import Committed, MemorySessionStore, SessionRecord


def _fix(t: float, x: float, y: float = 0.0, mixture: bool = False) -> Measurement:
    err = Gaussian(np.zeros(2), np.diag([1.0, 0.5]))
    mix = None
    if mixture:
        mix = GaussianMixture(
            np.array([0.7, 0.2, 0.1]),
            np.array([[0.0, 0.0], [1.0, 0.0], [-5.0, 2.0]]),
            np.array([np.eye(2) * 0.5, np.eye(2), np.eye(2) * 20]),
        )
    return Measurement(t, np.array([x, y]), err, mix, source={"traversal": "a"})


def _both(done: Committed) -> tuple[SessionRecord, dict]:
    assert done.record is not None
    return done.record, done.reply


@pytest.mark.parametrize("kind", ["spf", "gsf"], ids=["spf", "gsf"])
def test_session_tracks_a_straight_drive(kind: str) -> None:
    svc = SessionService(MemorySessionStore())
    rec = svc.create("car-7", kind, {"preset": "car"})
    rng = np.random.default_rng(0)
    out = {}
    for k in range(30):
        t = 0.1 * k
        done = svc.apply_fix(
            rec.id, _fix(t, 10.0 * t + rng.normal(0, 0.5), rng.normal(0, 0.5), kind == "gsf"), 0.0
        )
        rec, out = done.record, done.reply
    post = out["posterior"]
    assert abs(post["mean"]["speed"] - 10.0) < 3.0
    assert abs(post["mean"]["x"] - 29.0) < 2.0
    assert out["update"]["nis"] >= 0 and isinstance(out["update"]["passed"], bool)
    a68, a95, a997 = (post["credible_area_m2"][k] for k in ("0.68", "0.95", "0.997"))
    assert 0 < a68 < a95 < a997
    assert (post["components"] is None) == (kind == "spf")
    assert rec.n_frames == 30 and rec.last_timestamp == pytest.approx(2.9)
    assert svc.get(rec.id).state == rec.state


def test_older_frame_is_refused_and_changes_nothing() -> None:
    svc = SessionService(MemorySessionStore())
    rec = svc.create("car", "spf", {})
    rec = svc.apply_fix(rec.id, _fix(1.0, 0.0), 0.0).record
    rec = svc.apply_fix(rec.id, _fix(2.0, 10.0), 0.0).record
    with pytest.raises(SessionConflict, match="older than the session's last"):
        svc.apply_fix(rec.id, _fix(1.5, 5.0), 0.0)
    assert svc.get(rec.id) == rec


def test_no_fix_frames_predict() -> None:
    svc = SessionService(MemorySessionStore())
    rec = svc.create("car", "spf", {})
    rec, out = _both(svc.apply_no_fix(rec.id, 0.5))
    assert out["posterior"] is None and rec.state is None
    for k in range(10):
        rec = svc.apply_fix(rec.id, _fix(1.0 + 0.1 * k, 1.0 * k), 0.0).record
    rec, out = _both(svc.apply_no_fix(rec.id, 3.0))
    assert out["update"] is None and out["posterior"]["mean"]["x"] > 9.0


def test_long_gap_restarts_the_filter() -> None:
    svc = SessionService(MemorySessionStore())
    rec = svc.create("car", "spf", {})
    rec = svc.apply_fix(rec.id, _fix(0.0, 0.0), 0.0).record
    rec, out = _both(svc.apply_fix(rec.id, _fix(100.0, 500.0), 0.0))
    assert out["restarted"] and out["posterior"]["mean"]["x"] == pytest.approx(500.0)


@pytest.mark.parametrize(
    "kind, options, match",
    [("ekf", {}, "spf' or 'gsf"), ("spf", {"preset": "boat"}, "unknown filter preset")],
    ids=["kind", "preset"],
)
def test_bad_options(kind: str, options: dict, match: str) -> None:
    with pytest.raises(InvalidInput, match=match):
        SessionService(MemorySessionStore()).create("car", kind, options)


@pytest.mark.parametrize("preset", ["car", "pedestrian"])
def test_sessions_default_to_the_presets_product_settings(preset: str) -> None:
    from app.domain.filters import PRODUCT_DEFAULTS
    from app.domain.filters.config import SpfConfig
    from app.services.sessions import SessionDefaults, build_config

    cfg = build_config("spf", {"preset": preset}, SessionDefaults())
    assert isinstance(cfg, SpfConfig)
    d = PRODUCT_DEFAULTS[preset]
    assert (cfg.reject_outliers, cfg.restart_after, cfg.gate_level) == (
        d.reject_outliers, d.restart_after, d.gate_level,
    )  # fmt: skip
    # the service's defaults, then the session's options, override the preset's
    svc = SessionDefaults(reject_outliers=not d.reject_outliers, restart_after=7)
    cfg = build_config("gsf", {"preset": preset, "restart_after": 4}, svc)
    assert cfg.spf.reject_outliers is (not d.reject_outliers)  # type: ignore[union-attr]
    assert cfg.spf.restart_after == 4  # type: ignore[union-attr]
    # a GSF session centres its error mixture where the preset's default says so
    assert cfg.centre_mixture is d.centre_mixture  # type: ignore[union-attr]


def _persistent(t: float, x: float, y: float = 0.0) -> Measurement:
    err = Gaussian(np.zeros(2), np.diag([1.0, 0.5]))
    return Measurement(t, np.array([x, y]), err, persistent_fraction=0.4,
                       wrong_place_prob=0.05, wrong_place_cov=1e4 * np.eye(2))  # fmt: skip


@pytest.mark.parametrize("kind", ["spf", "gsf"])
def test_the_reported_posterior_always_holds_the_persistent_part(kind: str) -> None:
    """Start, update, a rejected fix, a no-fix frame and a restart all report the state's
    position covariance plus the persistent 0.4 R of the latest fused fix."""
    svc = SessionService(MemorySessionStore())
    rec = svc.create("v", kind, {"reject_outliers": True, "restart_after": 3})
    bias = 0.4 * np.diag([1.0, 0.5])
    frames = [(k * 0.5, 5.0 * k, 0.0) for k in range(6)] + [
        (3.0, 900.0, 700.0), (3.5, -800.0, 900.0), (4.0, 400.0, -600.0),  # rejected, restart
    ]  # fmt: skip
    for t, x, y in frames:
        rec, out = _both(svc.apply_fix(rec.id, _persistent(t, x, y), 0.0))
        _check_holds_bias(svc, rec, out, bias)
    assert out["restarted"] is True
    rec, out = _both(svc.apply_no_fix(rec.id, 5.0))
    _check_holds_bias(svc, rec, out, bias)


def _check_holds_bias(svc: SessionService, rec, out: dict, bias: np.ndarray) -> None:
    from app.domain.filters import GsfBelief, filter_state_from_dict

    _, belief = filter_state_from_dict(rec.state)
    reported = np.asarray(out["posterior"]["position_covariance"])
    if isinstance(belief, GsfBelief):  # what the filter propagates, without the bias
        state = belief.mixture.moment_matched().cov[:2, :2]
    else:
        state = belief.state.cov[:2, :2]
    np.testing.assert_allclose(belief.bias_cov, bias)
    np.testing.assert_allclose(reported - state, bias, atol=1e-6)
