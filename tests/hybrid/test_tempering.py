"""The likelihood temperature from the residuals' autocorrelation, against AR(1) series with known correlation."""

import jax
import numpy as np
import pytest

from hybrid.core.tempering import ar1_temperature, residual_temperature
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


def test_fit_stores_the_temperature_of_its_training_residuals():
    """``fit`` estimates the temperature and ``posterior`` uses it: about 1 on the model's own samples, clearly
    above 1 once the motion is averaged over 5 frames (successive residuals then share noise); 1 without
    ``fit_temperature``.
    The mode dynamics' means stay at the truth (only the guard and the noise levels are fitted): a few steps of a
    full fit leave biased means, whose residuals are correlated too."""
    truth = true_model()
    states, modes, pos, vel, present = simulate_episodes(truth, 4, 400, seed=7)
    kernel = np.ones(5) / 5
    smoothed = np.apply_along_axis(lambda s: np.convolve(np.pad(s, 2, mode="edge"), kernel, "valid"), 1, states)
    mask = jax.tree_util.tree_map(lambda _: False, truth.params)
    mask = mask._replace(guard=jax.tree_util.tree_map(lambda _: True, mask.guard),
                         dynamics=mask.dynamics._replace(log_noise_std=True))
    options = dict(n_steps=5, batch_size=4, polish_steps=0, mask=mask)
    fitted = {}
    for name, x in (("raw", states), ("smoothed", smoothed)):
        model = true_model()
        episodes = model.episodes(x, pos, vel, present, labels=modes)
        model.fit(episodes, **options)
        assert model.likelihood_temperature == pytest.approx(residual_temperature(model, episodes), rel=1e-6)
        fitted[name] = model, episodes
    assert fitted["raw"][0].likelihood_temperature == pytest.approx(1.0, abs=0.2)
    model, episodes = fitted["smoothed"]
    assert model.likelihood_temperature > 1.5
    np.testing.assert_array_equal(model.posterior(episodes).filtered,
                                  model.posterior(episodes, model.likelihood_temperature).filtered)
    assert model.stream().likelihood_temperature == model.likelihood_temperature
    assert model.fit(episodes, fit_temperature=False, **options).likelihood_temperature == 1.0
    # without labels to go by, the residuals are taken under the fitted model's most probable path
    model.fit(episodes, objective="latent", **options)
    path = np.asarray(model.posterior(episodes, 1.0).viterbi)
    assert model.likelihood_temperature == pytest.approx(residual_temperature(model, episodes, path), rel=1e-6)
    with pytest.raises(ValueError, match=r"modes must have shape \[E=4, T - 1=399\]"):
        residual_temperature(model, episodes, path[:, :-1])
    with pytest.raises(ValueError, match=r"the modes must lie in 0\.\.2"):
        residual_temperature(model, episodes, path + 3)
