"""IMM filter against filterpy's IMMEstimator (fixed transition matrix) and special cases, float64."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from filterpy.kalman import IMMEstimator, KalmanFilter

from estimation import IMMParams, LinearGaussianSSM, imm_filter, kalman_filter


@pytest.fixture(autouse=True, scope="module")
def _float64():
    with jax.enable_x64(True):
        yield


def _modes(lgssm, rng, num_modes, d, m):
    """Mode models that share H (as filterpy's IMM needs one state) and differ in F, Q, R."""
    base = lgssm.random_stable_system(rng, d, m)
    systems = [lgssm.random_stable_system(rng, d, m) for _ in range(num_modes)]
    return [(base[0], base[1], s[2], s[3], base[4], s[5]) for s in systems]


def _transition(rng, num_modes):
    matrix = rng.dirichlet(np.ones(num_modes) * 2, size=num_modes) + np.eye(num_modes) * 2
    return matrix / matrix.sum(axis=1, keepdims=True)


@pytest.mark.parametrize(("num_modes", "seed"), [(2, 0), (3, 1), (3, 2)])
def test_imm_matches_filterpy(lgssm, num_modes, seed):
    rng = np.random.default_rng(seed)
    d, m, steps = 4, 2, 40
    modes = _modes(lgssm, rng, num_modes, d, m)
    transition = _transition(rng, num_modes)
    mu = rng.dirichlet(np.ones(num_modes))
    ys = lgssm.simulate(rng, modes[0], steps)

    filters = []
    for m0, p0, f, q, h, r in modes:
        kf = KalmanFilter(dim_x=d, dim_z=m)
        kf.x, kf.P, kf.F, kf.Q, kf.H, kf.R = m0.reshape(-1, 1), p0.copy(), f, q, h, r
        filters.append(kf)
    imm = IMMEstimator(filters, mu, transition)
    imm.predict()
    # filterpy mixes and predicts before the first measurement: its state now is our prior of y_0.
    params = IMMParams(
        log_initial_mode_probs=jnp.log(jnp.asarray(imm.cbar)),
        initial_means=jnp.asarray(np.stack([np.ravel(f.x) for f in filters])),
        initial_covs=jnp.asarray(np.stack([f.P for f in filters])),
        transition_matrices=jnp.asarray(np.stack([s[2] for s in modes])),
        transition_covs=jnp.asarray(np.stack([s[3] for s in modes])),
        emission_matrices=jnp.asarray(np.stack([s[4] for s in modes])),
        emission_covs=jnp.asarray(np.stack([s[5] for s in modes])))
    expected = {"mu": [], "x": [], "P": [], "xs": [], "Ps": []}
    for t, y in enumerate(ys):
        if t > 0:
            imm.predict()
        imm.update(y)
        expected["mu"].append(imm.mu.copy())
        expected["x"].append(np.ravel(imm.x).copy())
        expected["P"].append(imm.P.copy())
        expected["xs"].append(np.stack([np.ravel(f.x) for f in filters]))
        expected["Ps"].append(np.stack([f.P for f in filters]))

    ours = imm_filter(params, np.log(transition), ys)
    np.testing.assert_allclose(ours.mode_probs, np.array(expected["mu"]), rtol=0, atol=1e-9)
    np.testing.assert_allclose(ours.means, np.array(expected["x"]), rtol=0, atol=1e-9)
    np.testing.assert_allclose(ours.covs, np.array(expected["P"]), rtol=0, atol=1e-9)
    np.testing.assert_allclose(ours.mode_means, np.array(expected["xs"]), rtol=0, atol=1e-9)
    np.testing.assert_allclose(ours.mode_covs, np.array(expected["Ps"]), rtol=0, atol=1e-9)


def test_one_mode_imm_is_the_kalman_filter(lgssm):
    rng = np.random.default_rng(5)
    system = lgssm.random_stable_system(rng, 4, 2)
    ys = lgssm.simulate(rng, system, 30)
    observed = rng.uniform(size=ys.shape) > 0.3
    m0, p0, f, q, h, r = (jnp.asarray(a) for a in system)
    params = IMMParams(jnp.zeros(1), m0[None], p0[None], f[None], q[None], h[None], r[None])
    ours = imm_filter(params, jnp.zeros((1, 1)), ys, observed)
    kalman = kalman_filter(LinearGaussianSSM(m0, p0, f, q, h, r), ys, observed)
    np.testing.assert_allclose(ours.means, kalman.filtered_means, rtol=0, atol=1e-12)
    np.testing.assert_allclose(ours.covs, kalman.filtered_covs, rtol=0, atol=1e-12)
    np.testing.assert_allclose(ours.log_likelihood, kalman.log_likelihood, rtol=0, atol=1e-12)


def test_missing_steps_leave_mode_probabilities_at_their_prediction(lgssm):
    rng = np.random.default_rng(6)
    modes = _modes(lgssm, rng, 3, 4, 2)
    transition = _transition(rng, 3)
    ys = lgssm.simulate(rng, modes[0], 12)
    ys[5] = np.nan
    params = IMMParams(jnp.log(jnp.ones(3) / 3), *(jnp.asarray(np.stack([s[i] for s in modes]))
                                                   for i in range(6)))
    result = imm_filter(params, np.log(transition), ys)
    np.testing.assert_allclose(result.mode_probs[5], transition.T @ np.asarray(result.mode_probs[4]),
                               rtol=0, atol=1e-12)
    assert np.all(np.isfinite(result.means))


def test_time_varying_transitions_with_forbidden_modes_stay_finite(lgssm):
    rng = np.random.default_rng(7)
    modes = _modes(lgssm, rng, 3, 4, 2)
    ys = lgssm.simulate(rng, modes[0], 20)
    logits = jnp.asarray(rng.normal(size=(19, 3, 3)))
    forbidden = np.zeros((3, 3))
    forbidden[0, 2] = forbidden[2, 0] = -np.inf  # e.g. KEEP -> CHANGE and back
    log_trans = jax.nn.log_softmax(logits + forbidden, axis=-1)
    params = IMMParams(jnp.asarray([0.0, -jnp.inf, -jnp.inf]),
                       *(jnp.asarray(np.stack([s[i] for s in modes])) for i in range(6)))
    result = imm_filter(params, log_trans, ys)
    assert float(result.mode_probs[0, 2]) == 0.0
    for leaf in result:
        assert np.all(np.isfinite(np.asarray(leaf)))
    np.testing.assert_allclose(np.sum(result.mode_probs, axis=1), 1.0, atol=1e-12)
    def log_lik(scale):
        return imm_filter(params, jax.nn.log_softmax(scale * logits + forbidden, axis=-1),
                          ys).log_likelihood

    grad = jax.grad(log_lik)(1.0)
    assert np.isfinite(grad)
