from __future__ import annotations

import json

import numpy as np
import pytest

from app.domain.filters.config import FILTER_PRESETS, FilterStateError, GsfConfig, SpfConfig
from app.domain.filters.gsf import GaussianSumFilter
from app.domain.filters.spf import SigmaPointFilter
from app.domain.filters.state import (
    FORMAT_VERSION,
    GsfBelief,
    SpfBelief,
    filter_state_from_dict,
    filter_state_to_dict,
)
from app.domain.types import GaussianMixture

from ._sim import initial_truth, mixture_fix, step_truth

ERROR_MIXTURE = GaussianMixture(
    np.array([0.5, 0.3, 0.2]),
    np.array([[0.0, 0.0], [3.0, 1.0], [-2.0, 2.5]]),
    np.stack([np.eye(2) * 2.0, np.eye(2) * 5.0, np.array([[9.0, 2.0], [2.0, 4.0]])]),
)


def run_filter(rng, filt, config: SpfConfig, n: int = 7):
    truth, heading = initial_truth(rng, config)
    b = filt.initialize(mixture_fix(rng, 0.1, truth[:2], ERROR_MIXTURE), heading)
    for k in range(1, n):
        truth = step_truth(rng, truth, 0.37, config)
        b = filt.update(b, mixture_fix(rng, 0.1 + 0.37 * k, truth[:2], ERROR_MIXTURE)).posterior
    return b


def through_json(d: dict) -> dict:
    return json.loads(json.dumps(d))


def assert_bit_identical(a: np.ndarray, b: np.ndarray) -> None:
    assert a.dtype == b.dtype and a.shape == b.shape
    assert a.tobytes() == b.tobytes()


def test_spf_belief_json_round_trip_is_exact(rng) -> None:
    spf = SigmaPointFilter()
    b = run_filter(rng, spf, spf.config)
    back = SpfBelief.from_dict(through_json(b.to_dict()))
    assert_bit_identical(back.state.mean, b.state.mean)
    assert_bit_identical(back.state.cov, b.state.cov)
    assert back.timestamp == b.timestamp


def test_gsf_belief_json_round_trip_is_exact(rng) -> None:
    gsf = GaussianSumFilter()
    for _ in range(5):  # several runs: weights that do not sum to exactly 1.0 must survive too
        b = run_filter(rng, gsf, gsf.config.spf)
        back = GsfBelief.from_dict(through_json(b.to_dict()))
        for name in ("weights", "means", "covs"):
            assert_bit_identical(getattr(back.mixture, name), getattr(b.mixture, name))
        assert back.timestamp == b.timestamp


@pytest.mark.parametrize(
    "config",
    [SpfConfig(), FILTER_PRESETS["pedestrian"], GsfConfig(max_components=3, prune_threshold=1e-3)],
    ids=["spf-default", "spf-pedestrian", "gsf"],
)
def test_filter_state_round_trip(rng, config) -> None:
    if isinstance(config, SpfConfig):
        filt, spf_cfg = SigmaPointFilter(config), config
    else:
        filt, spf_cfg = GaussianSumFilter(config), config.spf
    b = run_filter(rng, filt, spf_cfg)
    cfg2, b2 = filter_state_from_dict(through_json(filter_state_to_dict(config, b)))
    assert cfg2 == config
    assert type(b2) is type(b)
    assert b2.to_dict() == b.to_dict()
    # the restored state continues exactly like the original
    m = mixture_fix(
        np.random.default_rng(5), b.timestamp + 0.5, b.summary().mean[:2], ERROR_MIXTURE
    )
    u1, u2 = filt.update(b, m), type(filt)(cfg2).update(b2, m)
    assert_bit_identical(u1.posterior.summary().mean, u2.posterior.summary().mean)


def test_newer_format_version_is_refused(rng) -> None:
    spf = SigmaPointFilter()
    d = run_filter(rng, spf, spf.config).to_dict()
    d["format_version"] = FORMAT_VERSION + 1
    with pytest.raises(FilterStateError, match="newer than this credloc supports"):
        SpfBelief.from_dict(d)
    state = filter_state_to_dict(spf.config, run_filter(rng, spf, spf.config))
    state["format_version"] = 99
    with pytest.raises(FilterStateError, match="format_version 99"):
        filter_state_from_dict(state)


@pytest.mark.parametrize(
    "breakage",
    [
        "no-version",
        "wrong-kind",
        "missing-state",
        "bad-shape",
        "nan",
        "bad-timestamp",
        "not-a-dict",
    ],
    ids=str,
)
def test_broken_belief_dict_fails_clearly(rng, breakage: str) -> None:
    spf = SigmaPointFilter()
    d = through_json(run_filter(rng, spf, spf.config).to_dict())
    if breakage == "no-version":
        del d["format_version"]
    elif breakage == "wrong-kind":
        d["kind"] = "gsf_belief"
    elif breakage == "missing-state":
        del d["state"]
    elif breakage == "bad-shape":
        d["state"]["cov"] = d["state"]["cov"][:3]
    elif breakage == "nan":
        d["state"]["mean"][0] = float("nan")
    elif breakage == "bad-timestamp":
        d["timestamp"] = "yesterday"
    else:
        d = [d]
    with pytest.raises(FilterStateError):
        SpfBelief.from_dict(d)


def test_broken_config_fails_clearly() -> None:
    d = GsfConfig().to_dict()
    d["spf"]["noise"]["jerk_std"] = 1.0
    with pytest.raises(FilterStateError, match="unknown keys"):
        GsfConfig.from_dict(d)
    d = SpfConfig().to_dict()
    d["gate_level"] = 1.5
    with pytest.raises(FilterStateError, match="gate_level"):
        SpfConfig.from_dict(d)
    with pytest.raises(FilterStateError, match="not a filter state"):
        filter_state_from_dict({"kind": "something"})


def test_gsf_belief_cannot_go_with_spf_config(rng) -> None:
    gsf = GaussianSumFilter()
    with pytest.raises(TypeError):
        filter_state_to_dict(SpfConfig(), run_filter(rng, gsf, gsf.config.spf))


def test_gsf_round_trip_exact_even_when_renormalising_would_move_weights(rng) -> None:
    # GaussianMixture divides by the weight sum; find weights where that moves an ulp
    for _ in range(1000):
        w = rng.dirichlet(np.ones(4))
        w = GaussianMixture(w, np.zeros((4, 5)), np.stack([np.eye(5)] * 4)).weights
        if (w / w.sum()).tobytes() != w.tobytes():
            break
    else:
        pytest.fail("no ulp-sensitive weights found")
    b = GsfBelief(GaussianMixture(w, rng.normal(size=(4, 5)), np.stack([np.eye(5)] * 4)), 1.5)
    back = GsfBelief.from_dict(through_json(b.to_dict()))
    assert_bit_identical(back.mixture.weights, w)
