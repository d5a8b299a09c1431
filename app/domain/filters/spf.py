"""Sigma-point (unscented) filter on the CTRV state, built on filterpy's UKF.

One ``UnscentedKalmanFilter`` with ``MerweScaledSigmaPoints`` is built per filter
configuration and reused for every session: each call loads the belief's x / P into
it, runs filterpy's predict or update, and reads the result back into a new,
immutable belief. The heading wraps in the residual, the mean and the state addition;
P is re-symmetrised and floored after every step.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from filterpy.kalman import MerweScaledSigmaPoints, UnscentedKalmanFilter

from app.domain.error_model.contours import log_sum_exp
from app.domain.filters.config import SpfConfig
from app.domain.filters.integrity import gate_update, innovation_stats
from app.domain.filters.motion import (
    HEADING,
    SPEED,
    STATE_DIM,
    YAW_RATE,
    Odometry,
    ctrv_transition,
    position_of,
    select_states,
    state_add,
    state_mean,
    state_residual,
)
from app.domain.filters.reduction import moment_match
from app.domain.filters.start import StartMotion
from app.domain.filters.state import OutOfOrderMeasurement, SpfBelief, Update
from app.domain.types import FloatArray, Gaussian, Measurement, wrap_angle

Transition = Callable[[FloatArray, float], FloatArray]
ProcessNoiseFn = Callable[[float, FloatArray], FloatArray]
MeasurementFn = Callable[[FloatArray], FloatArray]


def unscented_transform(
    sigmas: FloatArray,
    Wm: FloatArray,
    Wc: FloatArray,
    noise_cov: FloatArray | None = None,
    mean_fn: Callable[[FloatArray, FloatArray], FloatArray] | None = None,
    residual_fn: Callable[[FloatArray, FloatArray], FloatArray] | None = None,
) -> tuple[FloatArray, FloatArray]:
    """filterpy's ``unscented_transform`` with the residual applied to all rows at once.

    ``x = mean_fn(sigmas, Wm)``, ``P = sum_i Wc_i r_i r_i^T + noise_cov`` with
    ``r_i = residual_fn(sigmas_i, x)``; ``residual_fn`` must broadcast over rows.

    Parameters
    ----------
    sigmas : (N, n), Wm : (N,), Wc : (N,), noise_cov : (n, n) or None

    Returns
    -------
    x : (n,), P : (n, n)
    """
    x = Wm @ sigmas if mean_fn is None else mean_fn(sigmas, Wm)
    r = sigmas - x[None, :] if residual_fn is None else residual_fn(sigmas, x[None, :])
    P = (Wc[:, None] * r).T @ r
    if noise_cov is not None:
        P = P + noise_cov
    return x, P


def condition_covariance(P: FloatArray, min_eigenvalue: float) -> FloatArray:
    """Symmetrise P and raise eigenvalues below ``min_eigenvalue`` to it.

    Round-off in ``P - K S K^T`` makes P drift asymmetric and, for near-singular
    priors, indefinite; both break the next Cholesky.
    """
    P = 0.5 * (P + P.T)
    try:
        # cheap common case: already at least min_eigenvalue away from singular
        np.linalg.cholesky(P - min_eigenvalue * np.eye(P.shape[0]))
        return P
    except np.linalg.LinAlgError:
        vals, vecs = np.linalg.eigh(P)
        P = (vecs * np.maximum(vals, min_eigenvalue)) @ vecs.T
        return 0.5 * (P + P.T)


def sigma_sqrt(A: FloatArray) -> FloatArray:
    """U with U^T U = A, whose rows are the sigma-point offsets (filterpy's convention).

    numpy's Cholesky is several times cheaper than scipy's for 5 x 5; an eigen
    square root covers a merely semi-definite A (e.g. a predicted P before flooring).
    """
    try:
        return np.asarray(np.linalg.cholesky(A).T)
    except np.linalg.LinAlgError:
        vals, vecs = np.linalg.eigh(0.5 * (A + A.T))
        return np.asarray((vecs * np.sqrt(np.maximum(vals, 0.0))).T)


class _VectorisedUKF(UnscentedKalmanFilter):
    """filterpy's UKF with fx and the cross covariance applied to all sigma points at once."""

    def compute_process_sigmas(self, dt: float, fx: Any = None, **fx_args: Any) -> None:
        fx = self.fx if fx is None else fx
        self.sigmas_f = fx(self.points_fn.sigma_points(self.x, self.P), dt, **fx_args)

    def cross_variance(self, x: Any, z: Any, sigmas_f: Any, sigmas_h: Any) -> FloatArray:
        dx = self.residual_x(sigmas_f, x)
        dz = self.residual_z(sigmas_h, z)
        return np.asarray((self.Wc[:, None] * dx).T @ dz)


@dataclass(frozen=True, slots=True)
class Correction:
    """One prior (x, P) updated against L measurements: the batched raw results.

    means (L, 5), covs (L, 5, 5), innovations (L, k), S (L, k, k), nis (L,),
    log_likelihood (L,) = log N(innovation; 0, S).
    """

    means: FloatArray
    covs: FloatArray
    innovations: FloatArray
    S: FloatArray
    nis: FloatArray
    log_likelihood: FloatArray


class SigmaPointFilter:
    """Sigma-point filter (SPF) on s = [x, y, theta, v, theta_dot].

    ``transition`` and ``process_noise(dt, x) -> Q`` default to CTRV with
    ``config.noise``; tests swap in a linear model. Thread-safe: the one filterpy
    object is guarded by a lock.
    """

    def __init__(
        self,
        config: SpfConfig | None = None,
        transition: Transition = ctrv_transition,
        process_noise: ProcessNoiseFn | None = None,
    ) -> None:
        self.config = config if config is not None else SpfConfig()
        c = self.config
        if c.yaw_rate_time_constant is not None or c.speed_time_constant is not None:
            transition = reverting_motion(transition, c.yaw_rate_time_constant,
                                          c.speed_time_constant, c.prior.speed_mean)  # fmt: skip
        self._points = MerweScaledSigmaPoints(
            STATE_DIM, c.alpha, c.beta, c.kappa, sqrt_method=sigma_sqrt
        )
        self._ukf = _VectorisedUKF(
            dim_x=STATE_DIM,
            dim_z=2,
            dt=0.0,
            hx=position_of,
            fx=transition,
            points=self._points,
            x_mean_fn=state_mean,
            residual_x=state_residual,
            state_add=state_add,
        )
        self._process_noise = process_noise or self._ctrv_noise
        self._lock = threading.Lock()

    def _ctrv_noise(self, dt: float, x: FloatArray) -> FloatArray:
        return self.config.noise.Q(dt, float(x[HEADING]))

    # ---- beliefs in, beliefs out -------------------------------------------------

    def initialize(
        self,
        measurement: Measurement,
        heading: float | None = None,
        start: StartMotion | None = None,
    ) -> SpfBelief:
        """Belief from a first fix and the heading of its matched map image
        (``heading``, else ``measurement.heading``, else 0) with the preset's spread and
        speed prior, or the heading and speed of ``start`` (``filters/start.py``)."""
        heading = start_heading(measurement, heading)
        white = measurement.white()
        z = white.position - white.error.mean
        x, P = self.initial_moments(z, white.error.cov, heading, start)
        return SpfBelief(Gaussian(x, P), measurement.timestamp, measurement.persistent_cov())

    def predict(self, belief: SpfBelief, timestamp: float) -> SpfBelief:
        """Belief at ``timestamp`` >= belief.timestamp (equal: unchanged)."""
        dt = time_step(belief.timestamp, timestamp)
        if dt == 0.0:
            return belief
        x, P = self.predict_moments(belief.state.mean, belief.state.cov, dt)
        return belief.with_state(Gaussian(x, P), timestamp)

    def update(self, belief: SpfBelief, measurement: Measurement) -> Update:
        """Predict to the fix's time, then correct with z = position - error.mean and R the
        white part of error.cov; the persistent part becomes the posterior's bias_cov.

        A fix with ``wrong_place_prob`` epsilon > 0 has a two-component likelihood,
        ``(1 - eps) N(z; h(x), R) + eps N(z; h(x), R_wp)``: the posterior is the moment
        match of the two corrections weighted by how well each explains z
        (:func:`two_component_posterior`), so a fix the right-place noise cannot explain
        moves the state as little as a wrong place would. The gate tests the
        right-place innovation.
        """
        prior = self.predict(belief, measurement.timestamp)
        white = measurement.white()
        z = white.position - white.error.mean
        x, P = prior.state.mean, prior.state.cov
        eps, R_wp = white.wrong_place_prob, white.wrong_place_cov
        if white.error_hypotheses is not None:
            c, p_wrong = self._hypotheses_update(x, P, white)
            return self._record(prior, c, measurement.source, measurement.persistent_cov(),
                                measurement, p_wrong)  # fmt: skip
        if eps <= 0.0 or R_wp is None:
            c = self.with_heading(self.correct(x, P, z[None], white.error.cov[None]),
                                  measurement.heading)  # fmt: skip
            return self._record(prior, c, measurement.source, measurement.persistent_cov(),
                                measurement)  # fmt: skip
        both = self.correct(x, P, np.stack([z, z]), np.stack([white.error.cov, R_wp]))
        # at a wrong place the matched image's heading says nothing (uniform on the circle)
        both = self.with_heading(both, measurement.heading, informative=np.array([True, False]))
        c, p_wrong = two_component_posterior(both, eps)
        return self._record(prior, c, measurement.source, measurement.persistent_cov(),
                            measurement, p_wrong)  # fmt: skip

    def _hypotheses_update(self, x: FloatArray, P: FloatArray,
                           white: Measurement) -> tuple[Correction, float]:  # fmt: skip
        """The update against an extrapolated fix's hypotheses (``error_hypotheses``:
        components ``(gamma_k, mu_k, C_k)``) and, with ``eps`` > 0, the wrong place:
        each corrects the prior with ``z = position - mu_k`` and ``C_k``, the corrections
        are weighted by ``gamma_k (1 - eps) N(y_k; 0, S_k)`` (the wrong place by
        ``eps N(y; 0, S_wp)``) and moment-matched: the PDA update of a mixture
        likelihood, which the two-component one is with a single hypothesis. The
        innovation and NIS reported (what the gate tests) are the second-moment R's."""
        hyp = white.error_hypotheses
        assert hyp is not None
        eps, R_wp = white.wrong_place_prob, white.wrong_place_cov
        wrong = eps > 0.0 and R_wp is not None
        zs = white.position[None, :] - hyp.means
        Rs = hyp.covs
        log_prior = np.log(hyp.weights) + (math.log1p(-eps) if wrong else 0.0)
        if wrong:
            assert R_wp is not None
            zs, Rs = np.vstack([zs, white.position]), np.concatenate([Rs, R_wp[None]])
            log_prior = np.append(log_prior, math.log(eps))
        rows = self.correct(x, P, zs, Rs)
        informative = np.ones(len(zs), bool)
        informative[-1] = not wrong
        rows = self.with_heading(rows, white.heading, informative)
        log_w = log_prior + rows.log_likelihood
        log_evidence = log_sum_exp(log_w)
        w = np.exp(log_w - log_evidence)
        xm, Pm = moment_match(w, rows.means, rows.covs, state_residual, state_mean)
        z = white.position - white.error.mean
        second = self.correct(x, P, z[None], white.error.cov[None])
        c = Correction(xm[None], condition_covariance(Pm, self.config.min_eigenvalue)[None],
                       second.innovations, second.S, second.nis, np.array([log_evidence]))  # fmt: skip
        return c, float(w[-1]) if wrong else 0.0

    def with_heading(
        self, c: Correction, heading: float | None, informative: FloatArray | None = None
    ) -> Correction:
        """Each row of ``c`` further corrected by the matched image's ``heading`` when
        ``config.heading_std`` is set (:func:`heading_correction`); a row not
        ``informative`` (a wrong-place hypothesis) only gains the uniform density
        ``1 / 2 pi``. Innovations, S and NIS stay the position's (what the gate tests)."""
        cfg = self.config
        if cfg.heading_std is None or heading is None:
            return c
        means, covs, loglik = c.means.copy(), c.covs.copy(), c.log_likelihood.copy()
        for i in range(len(means)):
            if informative is not None and not informative[i]:
                loglik[i] += -math.log(2.0 * math.pi)
                continue
            means[i], covs[i], dl = heading_correction(
                means[i], covs[i], heading, cfg.heading_std**2, cfg.heading_outlier_prob
            )
            covs[i] = condition_covariance(covs[i], cfg.min_eigenvalue)
            loglik[i] += dl
        if cfg.max_yaw_rate is not None:
            means[:, YAW_RATE] = np.clip(means[:, YAW_RATE], -cfg.max_yaw_rate, cfg.max_yaw_rate)
        return Correction(means, covs, c.innovations, c.S, c.nis, loglik)

    def update_odometry(self, belief: SpfBelief, odometry: Odometry) -> Update:
        """Predict to the reading's time, then correct with measured speed / yaw rate."""
        prior = self.predict(belief, odometry.timestamp)
        hx = select_states(odometry.indices)
        c = self.correct(
            prior.state.mean, prior.state.cov, odometry.z()[None], odometry.R()[None], hx
        )
        return self._record(prior, c, {"kind": "odometry"}, prior.bias_cov, None)

    def _record(
        self,
        prior: SpfBelief,
        c: Correction,
        source: dict[str, Any],
        bias_cov: FloatArray | None,
        fix: Measurement | None,
        wrong_place_prob: float = 0.0,
    ) -> Update:
        """The Update of one correction; ``fix`` None (odometry) or a vague fix never
        counts toward or triggers a restart."""
        nis = float(c.nis[0])
        cfg = self.config
        g = gate_update(nis, c.innovations.shape[1], cfg, prior.failed_run,
                        None if fix is None else fix.error.cov, prior.state.cov[:2, :2])  # fmt: skip
        if g.restart:
            assert fix is not None
            # without the matched image's heading, the lost track's beats a constant 0
            posterior = self.initialize(fix, restart_heading(fix, prior.state.mean))
        elif g.rejected:
            posterior = SpfBelief(prior.state, prior.timestamp, prior.bias_cov, g.failed_run)
        else:
            posterior = SpfBelief(Gaussian(c.means[0], c.covs[0]), prior.timestamp, bias_cov,
                                  g.failed_run)  # fmt: skip
        return Update(
            posterior=posterior,
            prior=prior,
            innovation=c.innovations[0],
            S=c.S[0],
            nis=nis,
            chi2_threshold=g.threshold,
            passed=g.passed,
            rejected=g.rejected,
            source=dict(source),
            log_likelihood=float(c.log_likelihood[0]),
            restarted=g.restart,
            wrong_place_prob=wrong_place_prob,
        )

    # ---- raw moments (shared with the Gaussian-sum filter) -----------------------

    def initial_moments(
        self,
        position: FloatArray,
        position_cov: FloatArray,
        heading: float,
        start: StartMotion | None = None,
    ) -> tuple[FloatArray, FloatArray]:
        """Initial x (5,), P (5, 5) from a position (2,) with covariance (2, 2) and a
        heading with the prior's spread and speed, or ``start``'s heading and speed."""
        prior = self.config.prior
        if start is None:
            start = StartMotion(heading, prior.heading_std, prior.speed_mean, prior.speed_std)
        x = np.array(
            [position[0], position[1], wrap_angle(start.heading), start.speed, prior.yaw_rate_mean]
        )
        P = np.zeros((STATE_DIM, STATE_DIM))
        P[:2, :2] = position_cov
        P[HEADING, HEADING] = start.heading_std**2
        P[SPEED, SPEED] = start.speed_std**2
        P[YAW_RATE, YAW_RATE] = prior.yaw_rate_std**2
        return x, condition_covariance(P, self.config.min_eigenvalue)

    def predict_moments(
        self, x: FloatArray, P: FloatArray, dt: float
    ) -> tuple[FloatArray, FloatArray]:
        """filterpy predict of (x (5,), P (5, 5)) over dt > 0; returns the prior x, P."""
        with self._lock:
            ukf = self._ukf
            # filterpy rebinds x and P (never writes into them), so no copies needed
            ukf.x, ukf.P = x, P
            ukf.Q = self._process_noise(dt, x)
            ukf.predict(dt=dt, UT=unscented_transform)
            x_prior, P_prior = ukf.x, ukf.P
        return x_prior, condition_covariance(P_prior, self.config.min_eigenvalue)

    def correct(
        self,
        x: FloatArray,
        P: FloatArray,
        zs: FloatArray,
        Rs: FloatArray,
        hx: MeasurementFn = position_of,
    ) -> Correction:
        """filterpy update of one prior against each of L measurements z_l with noise R_l.

        Parameters
        ----------
        x : (5,), P : (5, 5) the prior
        zs : (L, k), Rs : (L, k, k)
        hx : measurement function, (5,) -> (k,)
        """
        n_meas = zs.shape[0]
        means = np.empty((n_meas, STATE_DIM))
        covs = np.empty((n_meas, STATE_DIM, STATE_DIM))
        ys = np.empty(zs.shape)
        Ss = np.empty(Rs.shape)
        with self._lock:
            ukf = self._ukf
            # filterpy's update reuses the sigma points of the last predict, which
            # may belong to another session: regenerate them from this prior
            ukf.sigmas_f = self._points.sigma_points(x, P)
            for i in range(n_meas):
                ukf.x, ukf.P = x, P
                ukf.update(zs[i], R=Rs[i], UT=unscented_transform, hx=hx)
                means[i], covs[i], ys[i], Ss[i] = ukf.x, ukf.P, ukf.y, ukf.S
        for i in range(n_meas):
            covs[i] = condition_covariance(covs[i], self.config.min_eigenvalue)
        if self.config.max_yaw_rate is not None:
            # estimate projection onto |theta_dot| <= max (the mean only; P unchanged)
            bound = self.config.max_yaw_rate
            means[:, YAW_RATE] = np.clip(means[:, YAW_RATE], -bound, bound)
        nis, log_likelihood = innovation_stats(ys, Ss)
        return Correction(means, covs, ys, Ss, nis, log_likelihood)


def heading_correction(
    x: FloatArray, P: FloatArray, heading: float, var: float, outlier_prob: float
) -> tuple[FloatArray, FloatArray, float]:
    """(x, P) corrected by a measured heading with the robust likelihood
    ``(1 - e) N(wrap(heading - theta); 0, P_tt + var) + e / (2 pi)``.

    The heading is a state component, so its Kalman update is linear and exact
    (innovation wrapped): ``K = P[:, theta] / S``, ``x + K y``, ``P - K K^T S``. The
    posterior is the moment match of that update (weight ``(1 - e) N(y; 0, S)``) and
    the prior (weight ``e / 2 pi``), the exact mixture posterior's mean and covariance.
    Returns x (5,), P (5, 5) and the log of the heading's likelihood.
    """
    y = float(wrap_angle(heading - x[HEADING]))
    S = float(P[HEADING, HEADING]) + var
    K = P[:, HEADING] / S
    x_upd = state_add(x, K * y)
    P_upd = P - np.outer(K, K) * S
    log_in = math.log1p(-outlier_prob) - 0.5 * (y * y / S + math.log(2.0 * math.pi * S))
    log_out = math.log(outlier_prob) - math.log(2.0 * math.pi)
    top = max(log_in, log_out)
    log_lik = top + math.log(math.exp(log_in - top) + math.exp(log_out - top))
    w = np.array([math.exp(log_in - log_lik), math.exp(log_out - log_lik)])
    xm, Pm = moment_match(w, np.stack([x_upd, x]), np.stack([P_upd, P]), state_residual,
                          state_mean)  # fmt: skip
    return xm, Pm, log_lik


def reverting_motion(
    transition: Transition, yaw_tau: float | None, speed_tau: float | None, speed_mean: float
) -> Transition:
    """``transition`` followed by the yaw rate's decay to 0 (``exp(-dt / yaw_tau)``) and
    the speed's to ``speed_mean`` (``exp(-dt / speed_tau)``); None leaves either as it is
    (``SpfConfig``): a turn rate or speed no fix renews fades to what the platform
    typically does, so a coasting track runs straight at its usual pace."""

    def fx(states: FloatArray, dt: float) -> FloatArray:
        out = transition(states, dt)
        if yaw_tau is not None:
            out[..., YAW_RATE] *= math.exp(-abs(dt) / yaw_tau)
        if speed_tau is not None:
            a = math.exp(-abs(dt) / speed_tau)
            out[..., SPEED] = speed_mean + a * (out[..., SPEED] - speed_mean)
        return out

    return fx


def two_component_posterior(both: Correction, eps: float) -> tuple[Correction, float]:
    """One correction from the right-place (row 0) and wrong-place (row 1) corrections
    of a two-component likelihood with wrong-place prior ``eps``.

    The component weights are ``(1 - eps) N(y_0; 0, S_0)`` and ``eps N(y_1; 0, S_1)``
    normalised (log space); the state is their moment match (heading wrapped), which
    is the exact posterior's mean and covariance up to the unscented approximation of
    each term. Innovation, S and NIS stay the right-place ones (what the gate tests);
    the log-likelihood is the mixture's. Returns the correction and the posterior
    probability of a wrong place.
    """
    log_w = np.log([1.0 - eps, eps]) + both.log_likelihood
    log_evidence = log_sum_exp(log_w)
    w = np.exp(log_w - log_evidence)
    x, P = moment_match(w, both.means, both.covs, state_residual, state_mean)
    c = Correction(x[None], P[None], both.innovations[:1], both.S[:1], both.nis[:1],
                   np.array([log_evidence]))  # fmt: skip
    return c, float(w[1])


def start_heading(measurement: Measurement, heading: float | None) -> float:
    """The heading a filter starts from: given, else the fix's matched image's, else 0."""
    if heading is not None:
        return float(heading)
    return measurement.heading if measurement.heading is not None else 0.0


def restart_heading(fix: Measurement, lost_state: FloatArray) -> float | None:
    """Heading for a track-loss restart: the fix's own (None: initialize takes it),
    else the lost track's estimate."""
    return None if fix.heading is not None else float(lost_state[HEADING])


def time_step(t_belief: float, t_new: float) -> float:
    """dt = t_new - t_belief >= 0; raises OutOfOrderMeasurement when negative."""
    dt = float(t_new) - float(t_belief)
    if not math.isfinite(dt):
        raise ValueError(f"timestamps must be finite, got {t_belief!r} -> {t_new!r}")
    if dt < 0.0:
        raise OutOfOrderMeasurement(
            f"time {t_new!r} is {-dt:.6g} s before the belief's time {t_belief!r}",
            detail={"belief_timestamp": float(t_belief), "timestamp": float(t_new)},
        )
    return dt
