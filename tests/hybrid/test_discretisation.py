"""Exact discretisation of linear SDEs, against independent references: scipy's zero-order hold, the closed-form
variances of the Ornstein-Uhlenbeck and Wiener-velocity models, the semigroup property, finite differences."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.signal import cont2discrete

from hybrid.core.discretisation import discretise_linear_sde


def _oscillator():
    drift = np.array([[0.0, 1.0, 0.0], [-0.8, -0.6, 1.0], [0.0, 0.0, -1.5]])
    noise = np.array([[0.0], [0.3], [1.0]])
    return drift, noise, np.array([[0.4]]), np.array([0.2, -0.5, 0.1])


@pytest.mark.parametrize("dt", [0.01, 0.04, 0.5])
def test_transition_and_input_match_scipy_zero_order_hold(x64, dt):
    drift, noise, density, offset = _oscillator()
    step = discretise_linear_sde(drift, noise, density, dt, offset)
    f, g, *_ = cont2discrete((drift, np.eye(3), np.eye(3), np.zeros((3, 3))), dt, method="zoh")
    np.testing.assert_allclose(step.transition_matrix, f, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(step.input_matrix, g, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(step.offset, g @ offset, rtol=1e-12, atol=1e-14)


@pytest.mark.parametrize("dt", [0.01, 0.3, 2.0])
def test_ornstein_uhlenbeck_variance_is_exact(x64, dt):
    theta, sigma = 1.7, 0.6
    step = discretise_linear_sde([[-theta]], [[1.0]], [[sigma**2]], dt)
    np.testing.assert_allclose(step.transition_matrix, [[np.exp(-theta * dt)]], rtol=1e-13)
    expected = sigma**2 / (2 * theta) * (1 - np.exp(-2 * theta * dt))
    np.testing.assert_allclose(step.transition_cov, [[expected]], rtol=1e-12)


@pytest.mark.parametrize("dt", [1 / 60, 0.04, 1.0])
def test_wiener_velocity_covariance_is_the_closed_form(x64, dt):
    q = 0.35
    step = discretise_linear_sde([[0.0, 1.0], [0.0, 0.0]], [[0.0], [1.0]], [[q]], dt)
    expected = q * np.array([[dt**3 / 3, dt**2 / 2], [dt**2 / 2, dt]])
    np.testing.assert_allclose(step.transition_cov, expected, rtol=1e-12, atol=1e-18)
    np.testing.assert_allclose(step.transition_matrix, [[1.0, dt], [0.0, 1.0]], rtol=1e-14)


def test_two_steps_compose_to_one_of_twice_the_length(x64):
    drift, noise, density, offset = _oscillator()
    one = discretise_linear_sde(drift, noise, density, 0.05, offset)
    two = discretise_linear_sde(drift, noise, density, 0.1, offset)
    f, q, c = one.transition_matrix, one.transition_cov, one.offset
    np.testing.assert_allclose(two.transition_matrix, f @ f, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(two.transition_cov, f @ q @ f.T + q, rtol=1e-11, atol=1e-16)
    np.testing.assert_allclose(two.offset, f @ c + c, rtol=1e-12, atol=1e-14)


def test_gradients_match_central_differences(x64):
    _, noise, density, offset = _oscillator()

    def summary(theta):
        stiffness, damping, rate = theta[0], theta[1], theta[2]
        drift = jnp.array([[0.0, 1.0, 0.0], [-stiffness, -damping, 1.0], [0.0, 0.0, -rate]])
        step = discretise_linear_sde(drift, noise, density * theta[3], 0.2, offset)
        weights = jnp.arange(1.0, 10.0).reshape(3, 3)
        return (jnp.sum(weights * step.transition_matrix) + jnp.sum(weights.T * step.transition_cov)
                + jnp.sum(step.offset * jnp.array([1.0, -2.0, 3.0])))

    theta = jnp.array([0.8, 0.6, 1.5, 1.0])
    grad = np.asarray(jax.grad(summary)(theta))
    assert np.all(np.isfinite(grad))
    h = 1e-6
    numeric = [(summary(theta.at[i].add(h)) - summary(theta.at[i].add(-h))) / (2 * h) for i in range(4)]
    np.testing.assert_allclose(grad, numeric, rtol=1e-6, atol=1e-8)


def test_float32_jit_and_vmap():
    drift, noise, density, offset = (np.asarray(a, np.float32) for a in _oscillator())
    step = discretise_linear_sde(drift, noise, density, np.float32(0.04), offset)
    assert step.transition_cov.dtype == jnp.float32
    batched = jax.jit(jax.vmap(lambda dt: discretise_linear_sde(drift, noise, density, dt, offset)))(
        jnp.array([0.02, 0.04], jnp.float32))
    np.testing.assert_allclose(batched.transition_cov[1], step.transition_cov, rtol=1e-5, atol=1e-9)
    assert np.all(np.linalg.eigvalsh(np.asarray(step.transition_cov, np.float64)) > -1e-9)


@pytest.mark.parametrize(("kwargs", "name"), [
    ({"dt": 0.0}, "dt"),
    ({"dt": -0.1}, "dt"),
    ({"dt": float("nan")}, "dt"),
    ({"drift_matrix": np.ones((3, 2))}, "drift_matrix"),
    ({"drift_matrix": np.full((3, 3), np.inf)}, "drift_matrix"),
    ({"noise_matrix": np.ones((2, 1))}, "noise_matrix"),
    ({"noise_density": np.ones((2, 2))}, "noise_density"),
    ({"noise_density": np.array([[-1.0]])}, "noise_density"),
    ({"drift_offset": np.ones(2)}, "drift_offset"),
])
def test_bad_sde_inputs_name_the_argument(kwargs, name):
    drift, noise, density, offset = _oscillator()
    args = {"drift_matrix": drift, "noise_matrix": noise, "noise_density": density, "dt": 0.1,
            "drift_offset": offset} | kwargs
    with pytest.raises(ValueError, match=name):
        discretise_linear_sde(**args)
