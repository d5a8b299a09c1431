from __future__ import annotations

import numpy as np
import pytest

from app.domain.filters.motion import (
    PROCESS_NOISE_PRESETS,
    Odometry,
    ProcessNoise,
    ctrv_transition,
    select_states,
    state_add,
    state_mean,
    state_residual,
)


def textbook_ctrv(s: np.ndarray, dt: float) -> np.ndarray:
    x, y, th, v, w = s
    return np.array(
        [
            x + v / w * (np.sin(th + w * dt) - np.sin(th)),
            y + v / w * (np.cos(th) - np.cos(th + w * dt)),
            th + w * dt,
            v,
            w,
        ]
    )


def test_ctrv_matches_textbook_arc() -> None:
    s = np.array([3.0, -2.0, 0.7, 12.0, 0.35])
    out = ctrv_transition(s, 0.8)
    np.testing.assert_allclose(out, textbook_ctrv(s, 0.8), atol=1e-12)


@pytest.mark.parametrize(
    "omega", [0.0, 1e-300, 1e-12, -1e-12, 1e-7, -1e-7], ids=lambda w: f"w={w:g}"
)
def test_ctrv_straight_line_limit_is_continuous(omega: float) -> None:
    s = np.array([1.0, 2.0, 0.4, 10.0, omega])
    dt = 1.5
    straight = np.array([1.0 + 15.0 * np.cos(0.4), 2.0 + 15.0 * np.sin(0.4), 0.4, 10.0, omega])
    out = ctrv_transition(s, dt)
    assert np.all(np.isfinite(out))
    # the arc deviates from the chord by ~ v dt^2 |w| / 2
    np.testing.assert_allclose(out[:4], straight[:4], atol=10.0 * dt**2 * abs(omega) + 1e-12)


def test_ctrv_continuous_across_small_turn_rates() -> None:
    omegas = np.linspace(-1e-4, 1e-4, 2001)
    states = np.column_stack([np.zeros((2001, 2)), np.full(2001, 0.3), np.full(2001, 8.0), omegas])
    out = ctrv_transition(states, 2.0)
    assert np.max(np.abs(np.diff(out[:, :2], axis=0))) < 1e-5


@pytest.mark.parametrize("n_steps", [1, 7, 100], ids=["one-step", "7-steps", "100-steps"])
def test_ctrv_full_circle_returns_to_start(n_steps: int) -> None:
    omega = 0.25
    period = 2 * np.pi / omega
    s0 = np.array([5.0, -3.0, 2.9, 9.0, omega])
    s = s0.copy()
    for _ in range(n_steps):
        s = ctrv_transition(s, period / n_steps)
    np.testing.assert_allclose(s[[0, 1, 3, 4]], s0[[0, 1, 3, 4]], atol=1e-9)
    assert abs(state_residual(s, s0)[2]) < 1e-9


def test_ctrv_vectorised_equals_rowwise(rng: np.random.Generator) -> None:
    states = rng.normal(size=(11, 5)) * [10, 10, 3, 10, 0.5]
    batch = ctrv_transition(states, 0.3)
    rows = np.stack([ctrv_transition(s, 0.3) for s in states])
    np.testing.assert_array_equal(batch, rows)
    assert np.all((batch[:, 2] >= -np.pi) & (batch[:, 2] < np.pi))


@pytest.mark.parametrize("name", sorted(PROCESS_NOISE_PRESETS), ids=str)
@pytest.mark.parametrize("dt", [0.05, 1.0, 10.0], ids=["dt=0.05", "dt=1", "dt=10"])
def test_process_noise_is_symmetric_psd(name: str, dt: float) -> None:
    Q = PROCESS_NOISE_PRESETS[name].Q(dt, heading=1.1)
    np.testing.assert_array_equal(Q, Q.T)
    assert np.linalg.eigvalsh(Q).min() > -1e-12 * np.abs(Q).max()


def test_process_noise_form_and_rotation() -> None:
    noise = ProcessNoise(accel_std=2.0, yaw_accel_std=0.5, lateral_accel_std=0.0)
    dt = 0.5
    Q = noise.Q(dt, heading=0.0)
    # discrete white-noise acceleration: sigma^2 [[dt^4/4, dt^3/2], [dt^3/2, dt^2]]
    np.testing.assert_allclose(
        Q[np.ix_([0, 3], [0, 3])], 4.0 * np.array([[dt**4 / 4, dt**3 / 2], [dt**3 / 2, dt**2]])
    )
    np.testing.assert_allclose(
        Q[np.ix_([2, 4], [2, 4])], 0.25 * np.array([[dt**4 / 4, dt**3 / 2], [dt**3 / 2, dt**2]])
    )
    assert Q[1, 1] == 0.0
    Q90 = noise.Q(dt, heading=np.pi / 2)
    assert Q90[0, 0] == pytest.approx(0.0, abs=1e-18) and Q90[1, 1] == pytest.approx(Q[0, 0])
    np.testing.assert_array_equal(noise.Q(0.0), np.zeros((5, 5)))


def test_process_noise_rejects_negative_std() -> None:
    with pytest.raises(ValueError, match="accel_std"):
        ProcessNoise(accel_std=-1.0)


@pytest.mark.parametrize("eps", [1e-3, 0.1, 0.5], ids=lambda e: f"eps={e}")
def test_residual_wraps_across_pi(eps: float) -> None:
    a = np.array([0, 0, np.pi - eps, 0, 0])
    b = np.array([0, 0, -np.pi + eps, 0, 0])
    assert state_residual(a, b)[2] == pytest.approx(-2 * eps, abs=1e-12)
    assert state_residual(b, a)[2] == pytest.approx(2 * eps, abs=1e-12)
    batch = state_residual(np.stack([a, b]), b[None, :])
    np.testing.assert_allclose(batch[:, 2], [-2 * eps, 0.0], atol=1e-12)


def test_circular_sigma_mean() -> None:
    sig = np.zeros((4, 5))
    sig[:, 0] = [1.0, 2.0, 3.0, 4.0]
    sig[:, 2] = [np.pi - 0.1, -np.pi + 0.1, np.pi - 0.2, -np.pi + 0.2]
    x = state_mean(sig, np.full(4, 0.25))
    assert x[0] == pytest.approx(2.5)
    assert abs(state_residual(x, np.array([0, 0, np.pi, 0, 0]))[2]) < 1e-12
    # unequal weights pull toward the heavier side, still near pi
    y = state_mean(sig[:2], np.array([0.75, 0.25]))
    assert state_residual(y, np.array([0, 0, np.pi, 0, 0]))[2] == pytest.approx(-0.05, abs=2e-3)


def test_state_add_wraps() -> None:
    out = state_add(np.array([0, 0, 3.0, 0, 0]), np.array([1, 0, 0.5, 0, 0]))
    assert out[2] == pytest.approx(3.5 - 2 * np.pi)


def test_odometry_measurement() -> None:
    both = Odometry(1.0, speed=9.5, speed_std=0.2, yaw_rate=0.1, yaw_rate_std=0.01)
    assert both.indices == (3, 4)
    np.testing.assert_array_equal(both.z(), [9.5, 0.1])
    np.testing.assert_allclose(both.R(), np.diag([0.04, 0.0001]))
    yaw = Odometry(1.0, yaw_rate=-0.2)
    assert yaw.indices == (4,) and yaw.R().shape == (1, 1)
    s = np.arange(10.0).reshape(2, 5)
    np.testing.assert_array_equal(select_states(yaw.indices)(s), [[4.0], [9.0]])
    with pytest.raises(ValueError, match="speed or a yaw rate"):
        Odometry(1.0)
