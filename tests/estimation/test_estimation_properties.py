"""Properties in float32 (the default): positive definite covariances over long tracks, posteriors
that sum to 1, finite values and gradients for extreme but finite inputs, batched equals looped."""

import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from estimation import (
    IMMParams,
    LinearGaussianSSM,
    constant_velocity,
    hmm_filter,
    hmm_smoother,
    hmm_viterbi,
    imm_filter,
    kalman_filter,
    position_sensor,
    rts_smoother,
)


def _assert_spd(covs):
    covs = np.asarray(covs)
    assert covs.dtype == np.float32
    np.testing.assert_array_equal(covs, np.swapaxes(covs, -1, -2))
    assert np.all(np.linalg.eigvalsh(covs.astype(np.float64)) > 0)


@settings(max_examples=4, deadline=None, derandomize=True)
@given(dt=st.sampled_from([1 / 60, 0.1, 0.5]), log_q=st.floats(-6.0, 3.0),
       log_r=st.floats(-4.0, 2.0), miss=st.floats(0.0, 0.9), seed=st.integers(0, 2**16))
def test_covariances_stay_positive_definite_over_1e5_float32_steps(dt, log_q, log_r, miss, seed):
    steps = 100_000
    rng = np.random.default_rng(seed)
    motion = constant_velocity(dt, 10.0**log_q)
    sensor = position_sensor(10.0**log_r)
    params = LinearGaussianSSM(jnp.zeros(4), 1e4 * jnp.eye(4), motion.transition_matrix,
                               motion.transition_cov, sensor.emission_matrix, sensor.noise_cov)
    ys = np.cumsum(rng.normal(size=(steps, 2)), axis=0).astype(np.float32)
    observed = rng.uniform(size=steps) >= miss
    result = rts_smoother(params, ys, observed)
    _assert_spd(result.filtered_covs)
    _assert_spd(result.smoothed_covs)
    assert np.isfinite(float(result.log_likelihood))
    assert np.all(np.isfinite(np.asarray(result.smoothed_means)))


@st.composite
def _hmm_problems(draw, extreme=1e6):
    # Few distinct shapes, so that few compilations are needed.
    num_modes = draw(st.sampled_from([2, 3]))
    num_steps = draw(st.sampled_from([1, 16]))
    seed = draw(st.integers(0, 2**16))
    scale = draw(st.sampled_from([1.0, 1e2, extreme]))
    rng = np.random.default_rng(seed)
    logits = rng.normal(size=(num_steps - 1, num_modes, num_modes)) * min(scale, 1e3)
    forbidden = rng.uniform(size=logits.shape) < 0.4
    allowed = rng.integers(num_modes, size=(num_steps - 1, num_modes))
    forbidden[np.arange(num_steps - 1)[:, None], np.arange(num_modes)[None, :], allowed] = False
    mask = np.where(forbidden, -np.inf, 0.0).astype(np.float32)
    log_lik = (rng.normal(size=(num_steps, num_modes)) * scale).astype(np.float32)
    log_init = np.full(num_modes, -np.inf, np.float32)
    log_init[rng.integers(num_modes)] = 0.0
    return log_init, logits.astype(np.float32), mask, log_lik


@settings(max_examples=40, deadline=None, derandomize=True)
@given(problem=_hmm_problems())
def test_posteriors_sum_to_one_and_stay_finite_for_extreme_inputs(problem):
    log_init, logits, mask, log_lik = problem
    log_trans = jax.nn.log_softmax(logits + mask, axis=-1)
    filtered = hmm_filter(log_init, log_trans, log_lik)
    smoothed = hmm_smoother(log_init, log_trans, log_lik)
    viterbi = hmm_viterbi(log_init, log_trans, log_lik)
    for probs in (filtered.filtered_probs, filtered.predicted_probs, smoothed.smoothed_probs):
        probs = np.asarray(probs)
        assert np.all(np.isfinite(probs)) and np.all(probs >= 0)
        np.testing.assert_allclose(probs.sum(axis=1), 1.0, atol=1e-5)
    assert np.isfinite(float(filtered.marginal_log_likelihood))
    assert np.isfinite(float(viterbi.log_joint_prob))
    # The Viterbi path takes allowed transitions only and starts where the prior allows.
    path = np.asarray(viterbi.path)
    assert np.isfinite(log_init[path[0]])
    assert np.all(np.isfinite(mask[np.arange(len(path) - 1), path[:-1], path[1:]]))

    def objective(logits, log_lik):
        log_trans = jax.nn.log_softmax(logits + mask, axis=-1)
        return hmm_filter(log_init, log_trans, log_lik).marginal_log_likelihood

    grads = jax.grad(objective, argnums=(0, 1))(jnp.asarray(logits), jnp.asarray(log_lik))
    for grad in grads:
        assert np.all(np.isfinite(np.asarray(grad)))

    def smoothed_objective(log_lik):
        result = hmm_smoother(log_init, jax.nn.log_softmax(jnp.asarray(logits) + mask, -1), log_lik)
        return jnp.sum(result.smoothed_probs[:, 0])

    assert np.all(np.isfinite(np.asarray(jax.grad(smoothed_objective)(jnp.asarray(log_lik)))))


@settings(max_examples=10, deadline=None, derandomize=True)
@given(scale=st.sampled_from([1e-3, 1.0, 1e3]), offset=st.floats(-1e4, 1e4),
       seed=st.integers(0, 2**16))
def test_kalman_values_and_gradients_are_finite_for_extreme_inputs(scale, offset, seed):
    rng = np.random.default_rng(seed)
    motion = constant_velocity(0.1, 1.0)
    ys = (offset + scale * rng.normal(size=(50, 2))).astype(np.float32)
    ys[rng.uniform(size=50) < 0.3] = np.nan

    def log_lik(log_q, log_r):
        params = LinearGaussianSSM(jnp.zeros(4), 1e6 * jnp.eye(4), motion.transition_matrix,
                                   motion.transition_cov * jnp.exp(log_q), jnp.eye(2, 4),
                                   jnp.exp(log_r) * jnp.eye(2))
        return kalman_filter(params, ys).log_likelihood

    value, grads = jax.value_and_grad(log_lik, argnums=(0, 1))(0.0, jnp.log(scale))
    assert np.isfinite(float(value))
    assert all(np.isfinite(float(g)) for g in grads)


def test_transitions_too_unlikely_for_float32_probabilities_still_count():
    # exp(-200) is 0 in float32; the data then demand the unlikely switch to mode 1.
    log_trans = np.array([[np.log1p(-np.exp(-200.0)), -200.0], [-np.inf, 0.0]], np.float32)
    log_lik = np.array([[0.0, -50.0], [-1000.0, 0.0], [-1000.0, 0.0]], np.float32)
    log_init = np.array([0.0, -np.inf], np.float32)
    result = hmm_filter(log_init, log_trans, log_lik)
    # Paths 0-0-0 (log -2000) and 0-1-1 (log -200): the second dominates.
    expected = np.logaddexp(-2000.0, -200.0)
    np.testing.assert_allclose(float(result.marginal_log_likelihood), expected, rtol=1e-6)
    np.testing.assert_allclose(result.filtered_probs[1:], [[0.0, 1.0], [0.0, 1.0]], atol=1e-6)
    assert np.array_equal(np.asarray(hmm_viterbi(log_init, log_trans, log_lik).path), [0, 1, 1])


def test_batched_equals_looped():
    rng = np.random.default_rng(0)
    num_seq, steps, k = 6, 30, 3
    log_trans = jax.nn.log_softmax(jnp.asarray(rng.normal(size=(num_seq, steps - 1, k, k))), -1)
    log_lik = jnp.asarray(rng.normal(size=(num_seq, steps, k)), jnp.float32)
    log_init = jnp.log(jnp.ones(k) / k)
    batched = jax.vmap(lambda a, b: hmm_smoother(log_init, a, b))(log_trans, log_lik)
    for i in range(num_seq):
        single = hmm_smoother(log_init, log_trans[i], log_lik[i])
        np.testing.assert_allclose(batched.smoothed_probs[i], single.smoothed_probs, atol=1e-6)

    motion = constant_velocity(0.1, 1.0)
    modes = [motion.transition_cov * s for s in (0.1, 1.0, 10.0)]
    params = IMMParams(log_init, jnp.zeros((k, 4)), jnp.tile(10 * jnp.eye(4), (k, 1, 1)),
                       jnp.stack([motion.transition_matrix] * k), jnp.stack(modes),
                       jnp.stack([jnp.eye(2, 4)] * k), jnp.stack([0.3 * jnp.eye(2)] * k))
    ys = jnp.asarray(np.cumsum(rng.normal(size=(num_seq, steps, 2)), axis=1), jnp.float32)
    batched = jax.jit(jax.vmap(lambda a, y: imm_filter(params, a, y)))(log_trans, ys)
    for i in range(num_seq):
        single = imm_filter(params, log_trans[i], ys[i])
        np.testing.assert_allclose(batched.mode_probs[i], single.mode_probs, atol=1e-5)
        np.testing.assert_allclose(batched.means[i], single.means, atol=1e-4)
