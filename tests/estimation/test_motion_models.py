"""Motion models against Van Loan's matrix-exponential discretisation (scipy), float64."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg
from hypothesis import given, settings
from hypothesis import strategies as st

from estimation import constant_acceleration, constant_velocity


@pytest.fixture(autouse=True, scope="module")
def _float64():
    with jax.enable_x64(True):
        yield


def _van_loan(order, dt, q):
    """Exact F and Q of `order` integrators per axis (2 axes), white noise on the last derivative."""
    n = 2 * order
    a = np.zeros((n, n))
    for i in range(order - 1):
        a[2 * i:2 * i + 2, 2 * i + 2:2 * i + 4] = np.eye(2)
    g = np.zeros((n, 2))
    g[-2:] = np.eye(2)
    block = np.zeros((2 * n, 2 * n))
    block[:n, :n] = -a
    block[:n, n:] = g @ (q * np.eye(2)) @ g.T
    block[n:, n:] = a.T
    exp = scipy.linalg.expm(block * dt)
    f = exp[n:, n:].T
    return f, f @ exp[:n, n:]


@settings(max_examples=25, deadline=None, derandomize=True)
@given(dt=st.floats(1e-3, 5.0), q=st.floats(1e-3, 1e3))
def test_constant_velocity_and_acceleration_are_exact(dt, q):
    for order, model in ((2, constant_velocity), (3, constant_acceleration)):
        f, cov = _van_loan(order, dt, q)
        ours = model(dt, q)
        np.testing.assert_allclose(ours.transition_matrix, f, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(ours.transition_cov, cov, rtol=1e-8, atol=1e-12 * q)


def test_noise_covariance_is_differentiable_in_dt_and_intensity():
    def total(dt, q):
        return jnp.sum(constant_velocity(dt, q).transition_cov)

    d_dt, d_q = jax.grad(total, argnums=(0, 1))(0.1, 2.0)
    # sum of Q = 2 q (dt^3/3 + dt^2 + dt)
    np.testing.assert_allclose(d_dt, 2 * 2.0 * (0.1**2 + 2 * 0.1 + 1), rtol=1e-12)
    np.testing.assert_allclose(d_q, 2 * (0.1**3 / 3 + 0.1**2 + 0.1), rtol=1e-12)


@pytest.mark.parametrize(("dt", "q"), [(0.0, 1.0), (-0.1, 1.0), (0.1, -1.0), (np.nan, 1.0)])
def test_bad_arguments_are_refused(dt, q):
    with pytest.raises(ValueError, match=r"dt|noise_intensity"):
        constant_velocity(dt, q)
