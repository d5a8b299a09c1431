from __future__ import annotations

import numpy as np
import pytest

from app.domain.errors import SessionConflict
from app.domain.filters.config import InitialPrior, SpfConfig
from app.domain.filters.credibility import DEFAULT_LEVELS, credible_level, position_marginal
from app.domain.filters.integrity import chi2_threshold
from app.domain.filters.motion import Odometry, ProcessNoise, state_residual
from app.domain.filters.spf import SigmaPointFilter, condition_covariance
from app.domain.filters.state import OutOfOrderMeasurement, SpfBelief
from app.domain.types import Gaussian, Measurement

from ._sim import gaussian_fix, initial_truth, random_spd, step_truth


def linear_F(dt: float) -> np.ndarray:
    F = np.eye(5)
    F[0, 3] = dt  # x += v dt
    F[1, 2] = 0.5 * dt  # y += theta dt / 2
    F[2, 4] = dt  # theta += theta_dot dt
    return F


def linear_Q(dt: float) -> np.ndarray:
    base = np.array(
        [
            [0.2, 0.05, 0.0, 0.02, 0.0],
            [0.05, 0.3, 0.01, 0.0, 0.0],
            [0.0, 0.01, 0.01, 0.0, 0.002],
            [0.02, 0.0, 0.0, 0.5, 0.0],
            [0.0, 0.0, 0.002, 0.0, 0.004],
        ]
    )
    return dt * base


def linear_spf(config: SpfConfig | None = None) -> SigmaPointFilter:
    return SigmaPointFilter(
        config,
        transition=lambda s, dt: s @ linear_F(dt).T,
        process_noise=lambda dt, x: linear_Q(dt),
    )


def kf_predict(x, P, dt):
    F = linear_F(dt)
    return F @ x, F @ P @ F.T + linear_Q(dt)


def kf_update(x, P, z, R, H):
    S = H @ P @ H.T + R
    K = P @ H.T @ np.linalg.inv(S)
    y = z - H @ x
    return x + K @ y, P - K @ S @ K.T, y, S


def start_belief() -> SpfBelief:
    x0 = np.array([1.0, -2.0, 0.1, 5.0, 0.02])
    P0 = np.diag([4.0, 3.0, 0.01, 1.0, 0.001])
    P0[0, 1] = P0[1, 0] = 0.5
    return SpfBelief(Gaussian(x0, P0), 0.0)


@pytest.mark.parametrize(
    "alpha,beta,kappa",
    [(1.0, 2.0, 0.0), (0.5, 2.0, 1.0), (1e-1, 2.0, 0.0)],
    ids=["a1", "a.5k1", "a.1"],
)
def test_linear_model_equals_kalman_filter(rng, alpha, beta, kappa) -> None:
    spf = linear_spf(SpfConfig(alpha=alpha, beta=beta, kappa=kappa))
    belief = start_belief()
    x, P = belief.state.mean, belief.state.cov
    H = np.eye(2, 5)
    t = 0.0
    for dt in [0.5, 1.0, 0.2, 2.0, 0.7, 0.1]:
        t += dt
        R = random_spd(rng, 2, scale=2.0)
        z = H @ x + rng.normal(scale=2.0, size=2)
        upd = spf.update(belief, Measurement(t, z, Gaussian(np.zeros(2), R)))
        x, P = kf_predict(x, P, dt)
        np.testing.assert_allclose(upd.prior.state.mean, x, atol=1e-8)
        np.testing.assert_allclose(upd.prior.state.cov, P, atol=1e-8)
        x, P, y, S = kf_update(x, P, z, R, H)
        np.testing.assert_allclose(upd.posterior.state.mean, x, atol=1e-8)
        np.testing.assert_allclose(upd.posterior.state.cov, P, atol=1e-8)
        np.testing.assert_allclose(upd.innovation, y, atol=1e-8)
        np.testing.assert_allclose(upd.S, S, atol=1e-8)
        assert upd.nis == pytest.approx(y @ np.linalg.solve(S, y), abs=1e-8)
        belief = upd.posterior


@pytest.mark.parametrize(
    "reading",
    [
        Odometry(1.0, speed=6.0, speed_std=0.3),
        Odometry(1.0, yaw_rate=0.05, yaw_rate_std=0.01),
        Odometry(1.0, speed=4.0, yaw_rate=-0.02),
    ],
    ids=["speed", "yaw-rate", "both"],
)
def test_odometry_update_equals_kalman_filter(reading: Odometry) -> None:
    spf = linear_spf()
    belief = start_belief()
    upd = spf.update_odometry(belief, reading)
    x, P = kf_predict(belief.state.mean, belief.state.cov, 1.0)
    H = np.eye(5)[list(reading.indices)]
    x, P, y, _ = kf_update(x, P, reading.z(), reading.R(), H)
    np.testing.assert_allclose(upd.posterior.state.mean, x, atol=1e-8)
    np.testing.assert_allclose(upd.posterior.state.cov, P, atol=1e-8)
    assert upd.innovation.shape == (len(reading.indices),)
    assert upd.chi2_threshold == pytest.approx(chi2_threshold(0.99, len(reading.indices)))
    assert upd.source == {"kind": "odometry"}


def test_sigma_weights_sum_to_one() -> None:
    spf = SigmaPointFilter()
    assert spf._points.Wm.sum() == pytest.approx(1.0)
    assert spf._points.Wc.sum() == pytest.approx(1.0 + 2.0)  # + (1 - alpha^2 + beta)
    assert np.all(spf._points.Wc >= 0.0)


def test_initialize_from_first_fix() -> None:
    cfg = SpfConfig(
        prior=InitialPrior(heading_std=0.2, speed_mean=3.0, speed_std=7.0, yaw_rate_std=0.1)
    )
    R = np.array([[4.0, 1.0], [1.0, 9.0]])
    m = Measurement(12.5, np.array([10.0, 20.0]), Gaussian(np.array([1.0, -1.0]), R))
    b = SigmaPointFilter(cfg).initialize(m, heading=3.5)
    np.testing.assert_allclose(b.state.mean, [9.0, 21.0, 3.5 - 2 * np.pi, 3.0, 0.0])
    np.testing.assert_allclose(b.state.cov[:2, :2], R)
    np.testing.assert_allclose(np.diag(b.state.cov)[2:], [0.04, 49.0, 0.01])
    assert b.timestamp == 12.5


def test_nonzero_error_mean_is_subtracted() -> None:
    spf = SigmaPointFilter()
    b = spf.initialize(Measurement(0.0, np.zeros(2), Gaussian(np.zeros(2), np.eye(2))), 0.0)
    R = np.eye(2)
    biased = spf.update(
        b, Measurement(1.0, np.array([13.0, 4.0]), Gaussian(np.array([3.0, 4.0]), R))
    )
    plain = spf.update(b, Measurement(1.0, np.array([10.0, 0.0]), Gaussian(np.zeros(2), R)))
    np.testing.assert_allclose(biased.posterior.state.mean, plain.posterior.state.mean, atol=1e-12)
    assert biased.nis == pytest.approx(plain.nis)


def test_out_of_order_raises_domain_error() -> None:
    spf = SigmaPointFilter()
    b = spf.initialize(Measurement(5.0, np.zeros(2), Gaussian(np.zeros(2), np.eye(2))), 0.0)
    late = Measurement(4.0, np.zeros(2), Gaussian(np.zeros(2), np.eye(2)))
    with pytest.raises(OutOfOrderMeasurement, match="before the belief"):
        spf.update(b, late)
    with pytest.raises(ValueError):
        spf.predict(b, 4.999)
    assert issubclass(OutOfOrderMeasurement, SessionConflict)


def test_equal_timestamps_mean_no_motion() -> None:
    spf = SigmaPointFilter()
    b = spf.initialize(Measurement(5.0, np.zeros(2), Gaussian(np.zeros(2), np.eye(2))), 0.0)
    assert spf.predict(b, 5.0) is b
    upd = spf.update(b, Measurement(5.0, np.ones(2), Gaussian(np.zeros(2), np.eye(2))))
    assert upd.prior is b
    assert upd.posterior.timestamp == 5.0


def _driving_belief(spf: SigmaPointFilter) -> SpfBelief:
    b = spf.initialize(Measurement(0.0, np.zeros(2), Gaussian(np.zeros(2), np.eye(2) * 4)), 0.0)
    for k in range(1, 6):
        b = spf.update(
            b,
            Measurement(float(k), np.array([10.0 * k, 0.0]), Gaussian(np.zeros(2), np.eye(2) * 4)),
        ).posterior
    return b


@pytest.mark.parametrize("reject", [False, True], ids=["reject-off", "reject-on"])
def test_outlier_rejection(reject: bool) -> None:
    spf = SigmaPointFilter(SpfConfig(reject_outliers=reject))
    b = _driving_belief(spf)
    outlier = Measurement(
        6.0, np.array([60.0, 100.0]), Gaussian(np.zeros(2), np.eye(2) * 4), source={"bin": 7}
    )
    upd = spf.update(b, outlier)
    assert not upd.passed and upd.nis > upd.chi2_threshold
    assert upd.chi2_threshold == pytest.approx(9.2103, abs=1e-4)
    assert upd.rejected is reject
    assert upd.source == {"bin": 7}
    assert upd.posterior.failed_run == upd.prior.failed_run + 1 == 1
    if reject:
        assert upd.posterior.state is upd.prior.state
    else:
        assert upd.posterior.state.mean[1] > 10.0


def test_rejection_off_by_default() -> None:
    assert SpfConfig().reject_outliers is False
    assert SpfConfig().gate_level == 0.99


def test_filter_object_is_reusable_across_sessions(rng) -> None:
    spf = SigmaPointFilter()
    cfg = spf.config
    runs = []
    for _ in range(2):
        truth, heading = initial_truth(rng, cfg)
        fixes = []
        for k in range(8):
            truth = step_truth(rng, truth, 0.5, cfg) if k else truth
            fixes.append(gaussian_fix(rng, 0.5 * k, truth[:2], np.eye(2) * 4))
        runs.append((heading, fixes))
    alone = []
    for heading, fixes in runs:
        b = spf.initialize(fixes[0], heading)
        for m in fixes[1:]:
            b = spf.update(b, m).posterior
        alone.append(b)
    fresh = SigmaPointFilter()
    beliefs = [fresh.initialize(f[0], h) for h, f in runs]
    for k in range(1, 8):  # interleave the two sessions on one filter
        for s in (0, 1):
            beliefs[s] = fresh.update(beliefs[s], runs[s][1][k]).posterior
    for a, b in zip(alone, beliefs, strict=True):
        np.testing.assert_array_equal(a.state.mean, b.state.mean)
        np.testing.assert_array_equal(a.state.cov, b.state.cov)


def test_heading_continuous_through_pi(rng) -> None:
    cfg = SpfConfig(
        noise=ProcessNoise(0.3, 0.05, 0.1),
        prior=InitialPrior(heading_std=0.1, speed_mean=10.0, speed_std=1.0, yaw_rate_std=0.05),
    )
    spf = SigmaPointFilter(cfg)
    truth = np.array([0.0, 0.0, np.pi - 0.4, 10.0, 0.1])
    R = np.eye(2)
    b = spf.initialize(gaussian_fix(rng, 0.0, truth[:2], R), truth[2])
    headings, variances = [b.state.mean[2]], [b.state.cov[2, 2]]
    for k in range(1, 30):
        truth = step_truth(rng, truth, 0.5, cfg)
        b = spf.update(b, gaussian_fix(rng, 0.5 * k, truth[:2], R)).posterior
        headings.append(b.state.mean[2])
        variances.append(b.state.cov[2, 2])
        error = state_residual(b.state.mean, truth)[2]
        assert abs(error) < 4.0 * np.sqrt(b.state.cov[2, 2])
    h = np.array(headings)
    assert np.any(h > 2.5) and np.any(h < -2.5)  # it did cross +-pi
    states = np.column_stack([np.zeros((30, 2)), h, np.zeros((30, 2))])
    steps = np.abs(state_residual(states[1:], states[:-1])[:, 2])
    assert steps.max() < 0.2  # the wrapped step; the raw one jumps by ~2 pi at the crossing
    assert max(variances) < 0.02 and np.all((h >= -np.pi) & (h < np.pi))


def test_covariance_stays_symmetric_pd(rng) -> None:
    spf = SigmaPointFilter()
    cfg = spf.config
    truth, heading = initial_truth(rng, cfg)
    b = spf.initialize(gaussian_fix(rng, 0.0, truth[:2], np.eye(2) * 0.01), heading)
    for k in range(1, 60):
        truth = step_truth(rng, truth, 0.1, cfg)
        b = spf.update(b, gaussian_fix(rng, 0.1 * k, truth[:2], np.eye(2) * 0.01)).posterior
        P = b.state.cov
        np.testing.assert_array_equal(P, P.T)
        assert np.linalg.eigvalsh(P).min() >= cfg.min_eigenvalue * (1 - 1e-6)


def test_condition_covariance_floors_eigenvalues() -> None:
    P = np.diag([1.0, -1e-3, 0.0])
    P[0, 1] += 1e-12
    out = condition_covariance(P, 1e-9)
    np.testing.assert_array_equal(out, out.T)
    assert np.linalg.eigvalsh(out).min() == pytest.approx(1e-9, rel=1e-3)
    good = np.diag([1.0, 2.0])
    assert condition_covariance(good, 1e-9) is not good
    np.testing.assert_array_equal(condition_covariance(good, 1e-9), good)


def test_nis_and_credibility_consistent_on_simulated_ctrv(rng) -> None:
    cfg = SpfConfig(
        prior=InitialPrior(heading_std=0.1, speed_mean=10.0, speed_std=2.0, yaw_rate_std=0.05)
    )
    spf = SigmaPointFilter(cfg)
    R = np.array([[4.0, 1.0], [1.0, 2.25]])
    nis, passed, levels = [], [], []
    for _ in range(40):
        truth, heading = initial_truth(rng, cfg)
        b = spf.initialize(gaussian_fix(rng, 0.0, truth[:2], R), heading)
        for k in range(1, 41):
            truth = step_truth(rng, truth, 0.5, cfg)
            upd = spf.update(b, gaussian_fix(rng, 0.5 * k, truth[:2], R))
            b = upd.posterior
            nis.append(upd.nis)
            passed.append(upd.passed)
            levels.append(credible_level(position_marginal(b.state), truth[:2])[0])
    levels_arr = np.array(levels)
    # over seeds 0-18 (mean, sd): NIS 2.021, 0.045; passed 0.9889, 0.0026; credibility
    # 0.679, 0.016 / 0.947, 0.007 / 0.996, 0.003: each bound is >= 3 sd from the mean
    # (the 68 % one was 0.04, 2.5 sd, and 0.95's 0.025 3.0)
    assert np.mean(nis) == pytest.approx(2.0, abs=0.2)
    assert np.mean(passed) == pytest.approx(0.99, abs=0.01)
    observed = [np.mean(levels_arr <= c) for c in DEFAULT_LEVELS]
    assert np.all(np.abs(np.subtract(observed, DEFAULT_LEVELS)) <= [0.05, 0.03, 0.01])


@pytest.mark.parametrize("bound", [None, 1.0], ids=["unbounded", "car-bound"])
def test_max_yaw_rate_keeps_a_wild_fix_from_spinning_the_filter(bound) -> None:
    from dataclasses import replace

    from app.domain.filters.config import FILTER_PRESETS

    cfg = replace(FILTER_PRESETS["car"], max_yaw_rate=bound)
    assert FILTER_PRESETS["car"].max_yaw_rate == 1.0
    spf = SigmaPointFilter(cfg)
    b = spf.initialize(Measurement(0.0, np.zeros(2), Gaussian(np.zeros(2), np.eye(2))), 0.0)
    for k in range(1, 20):  # 10 m/s along +x, fixes every 0.1 s
        b = spf.update(b, Measurement(0.1 * k, np.array([1.0 * k, 0.0]),
                                      Gaussian(np.zeros(2), np.eye(2)))).posterior  # fmt: skip
    # a fix 370 m to the side with a +-2 m model, as wrong-place fixes on the paper route
    wild = Measurement(2.0, np.array([20.0, 370.0]), Gaussian(np.zeros(2), np.eye(2) * 4.0))
    w = spf.update(b, wild).posterior.state.mean[4]
    if bound is None:
        assert abs(w) > 1.0  # what the bound exists for
    else:
        assert abs(w) <= 1.0
