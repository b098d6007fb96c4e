"""The mock's EKF2-like estimate error: a Gauss-Markov position bias with the configured spread and time constant."""

from __future__ import annotations

import numpy as np
import pytest

from bridge.mavlink.estimator import EstimatorConfig, GroundTruthEstimator


def _biases(std, tau_s, n, dt_us=10_000, seed=0):
    est = GroundTruthEstimator(EstimatorConfig(position_bias_std_m=std, position_bias_tau_s=tau_s),
                               np.random.default_rng(seed))
    return np.array([est._position_bias(k * dt_us).copy() for k in range(n)])


def test_the_bias_has_the_configured_spread_and_correlation_time():
    runs = np.array([_biases((0.06, 0.08, 0.1), 2.0, 400, seed=s)[[0, 100, 399]] for s in range(300)])
    # stationary: the same spread at the first sample and later
    assert np.std(runs[:, 0, :], axis=0) == pytest.approx([0.06, 0.08, 0.1], rel=0.15)
    assert np.std(runs[:, 2, :], axis=0) == pytest.approx([0.06, 0.08, 0.1], rel=0.15)
    # correlation between samples 1 s apart: exp(-1 / 2) = 0.61
    r = np.corrcoef(runs[:, 0, 2], runs[:, 1, 2])[0, 1]
    assert r == pytest.approx(np.exp(-0.5), abs=0.1)


def test_no_bias_unless_asked_and_the_same_seed_gives_the_same_bias():
    assert not np.any(_biases((0.0, 0.0, 0.0), 30.0, 50))
    assert np.array_equal(_biases((0.1, 0.1, 0.1), 30.0, 50, seed=3), _biases((0.1, 0.1, 0.1), 30.0, 50, seed=3))


def test_a_bad_bias_setting_is_refused():
    with pytest.raises(ValueError, match="position_bias_std_m"):
        EstimatorConfig(position_bias_std_m=(0.1, float("nan"), 0.1))
    with pytest.raises(ValueError, match="position_bias_tau_s"):
        EstimatorConfig(position_bias_tau_s=0.0)
