"""The likelihood temperature from the residuals' autocorrelation, against AR(1) series with known correlation."""

import numpy as np
import pytest

from hybrid.tempering import ar1_temperature, residual_temperature
from tests.hybrid.scenarios import simulate_episodes, true_model


def _ar1(rho, shape, seed):
    rng = np.random.default_rng(seed)
    e = rng.standard_normal(shape)
    r = np.empty(shape)
    r[:, 0] = e[:, 0]
    for t in range(1, shape[1]):
        r[:, t] = rho * r[:, t - 1] + np.sqrt(1 - rho**2) * e[:, t]
    return r


@pytest.mark.parametrize("rho", [0.5, 0.9, 0.96])
def test_ar1_series_give_their_effective_sample_factor(rho):
    r = _ar1(rho, (40, 3000, 2), seed=int(rho * 100))
    assert ar1_temperature(r) == pytest.approx((1 + rho) / (1 - rho), rel=0.08)


def test_white_noise_gives_one_and_padding_is_left_out():
    r = np.random.default_rng(0).standard_normal((20, 2000, 3))
    assert ar1_temperature(r) == pytest.approx(1.0, abs=0.05)
    # padding: constant junk after step 1000 of every series would make rho ~ 1 if it counted
    padded = np.concatenate([r[:, :1000], np.full((20, 1000, 3), 5.0)], axis=1)
    weights = np.r_[np.ones(1000), np.zeros(1000)][None].repeat(20, 0)
    assert ar1_temperature(padded, weights) == pytest.approx(1.0, abs=0.07)
    assert ar1_temperature(padded) > 10
    assert ar1_temperature(_ar1(-0.5, (4, 2000, 1), 1)) == 1.0  # negative correlation: no temperature below 1


def test_bad_residuals_are_named():
    with pytest.raises(ValueError, match=r"residuals must have shape \[E, T, O\]"):
        ar1_temperature(np.zeros(5))
    with pytest.raises(ValueError, match="no pair of counted"):
        ar1_temperature(np.zeros((2, 10, 1)))


def test_a_model_on_its_own_samples_needs_no_temperature():
    """Episodes sampled from the model carry white noise: the temperature is about 1."""
    model = true_model()
    states, modes, pos, vel, present = simulate_episodes(model, 6, 400, seed=3)
    episodes = model.episodes(states, pos, vel, present, labels=modes)
    assert residual_temperature(model, episodes) == pytest.approx(1.0, abs=0.15)
    with pytest.raises(ValueError, match="leading axis"):
        residual_temperature(model, model.episode(states[0], pos[0], vel[0], present[0], labels=modes[0]))
