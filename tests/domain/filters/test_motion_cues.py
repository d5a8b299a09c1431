"""The product filters' motion cues: the matched image's heading as a measurement, and a
yaw rate that decays when no fix renews it (``SpfConfig.heading_std`` /
``yaw_rate_time_constant``)."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from app.domain.filters import (
    FILTER_PRESETS,
    PRODUCT_DEFAULTS,
    GaussianSumFilter,
    GsfConfig,
    SigmaPointFilter,
    SpfConfig,
    paper_config,
    product_config,
)
from app.domain.filters.motion import HEADING, YAW_RATE
from app.domain.filters.spf import heading_correction
from app.domain.types import Gaussian, GaussianMixture, Measurement, wrap_angle

P0 = np.diag([1.0, 1.0, 0.5, 0.4, 0.3])
P0[HEADING, YAW_RATE] = P0[YAW_RATE, HEADING] = 0.2


def test_heading_correction_is_the_linear_kalman_update_when_the_heading_agrees() -> None:
    x = np.array([0.0, 0.0, 0.3, 1.0, 0.1])
    z, var = 0.5, 0.04
    xm, Pm, _ = heading_correction(x, P0, z, var, 1e-12)
    H = np.zeros((1, 5))
    H[0, HEADING] = 1.0
    S = H @ P0 @ H.T + var
    K = P0 @ H.T / S
    np.testing.assert_allclose(xm, x + (K * (z - x[HEADING])).ravel(), atol=1e-9)
    np.testing.assert_allclose(Pm, P0 - K @ S @ K.T, atol=1e-9)


def test_heading_correction_wraps_across_pi() -> None:
    x = np.array([0.0, 0.0, math.pi - 0.05, 1.0, 0.0])
    xm, _, _ = heading_correction(x, P0, -math.pi + 0.05, 0.01, 0.1)
    # the measurement is 0.1 rad further on, across the wrap: the estimate moves forward
    assert wrap_angle(xm[HEADING] - x[HEADING]) == pytest.approx(0.1 * 0.5 / 0.51, abs=0.01)


def test_a_heading_opposite_the_state_is_an_outlier_and_leaves_the_state() -> None:
    x = np.array([0.0, 0.0, 0.0, 1.0, 0.0])
    P = np.diag([1.0, 1.0, 0.01, 0.4, 0.3])
    xm, Pm, log_lik = heading_correction(x, P, math.pi, 0.01, 0.1)
    np.testing.assert_allclose(xm, x, atol=1e-9)
    np.testing.assert_allclose(Pm, P, atol=1e-9)
    assert log_lik == pytest.approx(math.log(0.1 / (2 * math.pi)), rel=1e-6)


def walk(seed: int, heading_std: float | None, n: int = 24) -> float:
    """A walker turning left by 90 degrees between two fixes every 1.8 s; fixes with
    1 m of noise and the matched heading within 0.15 rad. Mean heading error after the
    turn (rad)."""
    rng = np.random.default_rng(seed)
    cfg = replace(product_config("pedestrian"), heading_std=heading_std)
    spf = SigmaPointFilter(cfg)
    dt, v = 1.8, 1.4
    pos, th = np.zeros(2), 0.0
    errs = []
    belief = None
    for k in range(n):
        if k == n // 2:
            th = math.pi / 2
        pos = pos + v * dt * np.array([math.cos(th), math.sin(th)])
        m = Measurement(k * dt, pos + rng.normal(0.0, 1.0, 2), Gaussian(np.zeros(2), np.eye(2)),
                        heading=th + rng.normal(0.0, 0.15))  # fmt: skip
        belief = spf.initialize(m) if belief is None else spf.update(belief, m).posterior
        if k > n // 2:
            errs.append(abs(wrap_angle(belief.state.mean[HEADING] - th)))
    return float(np.mean(errs))


def test_the_matched_heading_keeps_the_heading_after_a_right_angle_turn() -> None:
    # five seeds each: with the heading measured, the post-turn heading error is a
    # fraction of what positions alone give
    with_h = np.mean([walk(s, 0.3) for s in range(5)])
    without = np.mean([walk(s, None) for s in range(5)])
    assert with_h < 0.25
    assert with_h < 0.5 * without


def test_a_fix_without_a_heading_and_the_paper_config_do_not_measure_it() -> None:
    spf = SigmaPointFilter(replace(SpfConfig(), heading_std=0.2))
    b = spf.initialize(Measurement(0.0, np.zeros(2), Gaussian(np.zeros(2), np.eye(2))), 0.0)
    m = Measurement(1.0, np.array([1.0, 0.0]), Gaussian(np.zeros(2), np.eye(2)))
    plain = SigmaPointFilter(SpfConfig()).update(b, m)
    np.testing.assert_array_equal(spf.update(b, m).posterior.state.mean, plain.posterior.state.mean)
    for preset in FILTER_PRESETS:
        assert paper_config(preset).heading_std is None
        assert paper_config(preset).yaw_rate_time_constant is None
        assert paper_config(preset).speed_time_constant is None


def test_the_gsf_corrects_every_mixand_with_the_heading() -> None:
    cfg = replace(SpfConfig(), heading_std=0.1)
    mix = GaussianMixture(np.array([0.5, 0.5]), np.array([[0.5, 0.0], [-0.5, 0.0]]),
                          np.stack([np.eye(2), np.eye(2)]))  # fmt: skip
    first = Measurement(0.0, np.zeros(2), Gaussian(np.zeros(2), np.eye(2)), mix, heading=0.0)
    nxt = replace(first, timestamp=1.0, position=np.array([1.0, 0.0]), heading=0.4)
    g = GaussianSumFilter(GsfConfig(spf=cfg, max_components=2))
    u = g.update(g.initialize(first), nxt)
    plain = GaussianSumFilter(GsfConfig(max_components=2))
    p = plain.update(plain.initialize(first), nxt)
    assert np.all(
        u.posterior.mixture.means[:, HEADING] > p.posterior.mixture.means[:, HEADING] + 0.1
    )


def test_the_yaw_rate_decays_over_a_gap_and_the_track_straightens() -> None:
    tau = 2.0
    spf = SigmaPointFilter(replace(SpfConfig(), yaw_rate_time_constant=tau))
    const = SigmaPointFilter(SpfConfig())
    x = np.array([0.0, 0.0, 0.0, 1.4, 1.0])
    P = np.diag([0.1, 0.1, 0.01, 0.01, 0.01])
    xd, _ = spf.predict_moments(x, P, 1.0)
    xc, _ = const.predict_moments(x, P, 1.0)
    assert xd[YAW_RATE] == pytest.approx(math.exp(-1.0 / tau), rel=0.02)
    assert xc[YAW_RATE] == pytest.approx(1.0, rel=0.02)
    # over a 10 s gap the constant turn rate circles back; the decaying one runs on
    b_d, b_c = (x, P), (x, P)
    for _ in range(10):
        b_d = spf.predict_moments(*b_d, 1.0)
        b_c = const.predict_moments(*b_c, 1.0)
    assert np.linalg.norm(b_d[0][:2]) > 2.0 * np.linalg.norm(b_c[0][:2])


def test_product_defaults_carry_the_cues_and_configs_round_trip() -> None:
    for preset, d in PRODUCT_DEFAULTS.items():
        cfg = product_config(preset)
        assert cfg.heading_std == d.heading_std
        assert cfg.yaw_rate_time_constant == d.yaw_rate_time_constant
        assert cfg.speed_time_constant == d.speed_time_constant
        assert SpfConfig.from_dict(cfg.to_dict()) == cfg
    old = SpfConfig().to_dict()
    for key in (
        "heading_std",
        "heading_outlier_prob",
        "yaw_rate_time_constant",
        "speed_time_constant",
    ):
        old.pop(key)  # a session stored before the cues continues without them
    assert SpfConfig.from_dict(old).heading_std is None
    with pytest.raises(ValueError):
        SpfConfig(heading_std=0.0)
    with pytest.raises(ValueError):
        SpfConfig(heading_outlier_prob=1.0)


def test_the_speed_reverts_to_the_presets_pace_over_a_gap() -> None:
    base = FILTER_PRESETS["pedestrian"]
    spf = SigmaPointFilter(replace(base, speed_time_constant=3.0))
    x = np.array([0.0, 0.0, 0.0, 4.0, 0.0])
    P = np.diag([0.1, 0.1, 0.01, 0.01, 0.01])
    for _ in range(10):
        x, P = spf.predict_moments(x, P, 1.8)
    assert x[3] == pytest.approx(base.prior.speed_mean, abs=0.05)
    const = SigmaPointFilter(base)
    assert const.predict_moments(np.array([0.0, 0.0, 0.0, 4.0, 0.0]), P, 1.8)[0][3] == 4.0
