"""Bad input gets a clear ValueError/TypeError at the public boundary; jit/vmap/grad still work."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from estimation import (
    HMMOnlineState,
    IMMParams,
    LinearGaussianSSM,
    TrackerParams,
    hmm_filter,
    hmm_online_start,
    hmm_online_step,
    hmm_sample,
    hmm_smoother,
    hmm_viterbi,
    imm_filter,
    kalman_filter,
    rts_smoother,
    track,
    track_identities,
)


def _ssm(**changes):
    params = LinearGaussianSSM(jnp.zeros(4), jnp.eye(4), jnp.eye(4), 0.1 * jnp.eye(4),
                               jnp.eye(2, 4), jnp.eye(2))
    return params._replace(**changes)


@pytest.mark.parametrize(("changes", "message"), [
    ({"initial_mean": jnp.zeros(3)}, r"initial_cov: expected shape \[3, 3\]"),
    ({"transition_matrix": jnp.eye(3)}, r"transition_matrix: expected shape \[4, 4\]"),
    ({"emission_cov": jnp.eye(3)}, r"emission_cov: expected shape \[2, 2\]"),
    ({"emission_matrix": jnp.eye(2, 5)}, r"emission_matrix: expected shape \[2, 4\]"),
    ({"initial_cov": -jnp.eye(4)}, "initial_cov: expected a positive definite"),
    ({"emission_cov": jnp.array([[1.0, 0.5], [0.0, 1.0]])}, "emission_cov: expected a symmetric"),
    ({"transition_cov": jnp.diag(jnp.array([1.0, -1.0, 1.0, 1.0]))},
     "transition_cov: expected a positive semi-definite"),
    ({"transition_matrix": jnp.full((4, 4), jnp.nan)}, "transition_matrix: expected finite"),
    ({"initial_mean": jnp.zeros((4, 1))}, "initial_mean: expected 1 dimensions"),
])
def test_bad_kalman_parameters(changes, message):
    with pytest.raises(ValueError, match=message):
        kalman_filter(_ssm(**changes), jnp.zeros((5, 2)))
    with pytest.raises(ValueError, match=message):
        rts_smoother(_ssm(**changes), jnp.zeros((5, 2)))


def test_bad_kalman_measurements_and_masks():
    with pytest.raises(ValueError, match=r"measurements: expected shape \[T, 2\]"):
        kalman_filter(_ssm(), jnp.zeros((5, 3)))
    with pytest.raises(ValueError, match="measurements: expected 2 dimensions"):
        kalman_filter(_ssm(), jnp.zeros(5))
    with pytest.raises(ValueError, match="at least one step"):
        kalman_filter(_ssm(), jnp.zeros((0, 2)))
    with pytest.raises(ValueError, match="got infinity"):
        kalman_filter(_ssm(), jnp.full((5, 2), jnp.inf))
    with pytest.raises(ValueError, match=r"mask: expected shape \[5\] or \[5, 2\]"):
        kalman_filter(_ssm(), jnp.zeros((5, 2)), jnp.ones(4, bool))
    with pytest.raises(ValueError, match="mask: expected a boolean"):
        kalman_filter(_ssm(), jnp.zeros((5, 2)), jnp.full(5, 2))
    with pytest.raises(ValueError, match="nan_is_missing=False"):
        kalman_filter(_ssm(), jnp.full((5, 2), jnp.nan), nan_is_missing=False)
    with pytest.raises(TypeError, match="LinearGaussianSSM"):
        kalman_filter(tuple(_ssm()), jnp.zeros((5, 2)))
    with pytest.raises(TypeError, match="measurements: expected a numeric array"):
        kalman_filter(_ssm(), "not an array")


def _hmm_inputs(num_steps=5, num_modes=3):
    log_init = jnp.log(jnp.ones(num_modes) / num_modes)
    log_trans = jnp.log(jnp.full((num_steps - 1, num_modes, num_modes), 1.0 / num_modes))
    return log_init, log_trans, jnp.zeros((num_steps, num_modes))


@pytest.mark.parametrize("function", [hmm_filter, hmm_smoother, hmm_viterbi])
def test_bad_hmm_inputs(function):
    log_init, log_trans, log_lik = _hmm_inputs()
    with pytest.raises(ValueError, match=r"log_transition_matrices: expected shape \[4, 3, 3\]"):
        function(log_init, log_trans[1:], log_lik)
    with pytest.raises(ValueError, match=r"log_initial_probs: expected shape \[3\]"):
        function(log_init[:2], log_trans, log_lik)
    with pytest.raises(ValueError, match="log_likelihoods: expected 2 dimensions"):
        function(log_init, log_trans, log_lik[0])
    forbidden_row = log_trans.at[2, 1].set(-jnp.inf)
    with pytest.raises(ValueError, match=r"row at index \[2, 1\] is all -inf"):
        function(log_init, forbidden_row, log_lik)
    with pytest.raises(ValueError, match="log_initial_probs: every row must allow"):
        function(jnp.full(3, -jnp.inf), log_trans, log_lik)
    with pytest.raises(ValueError, match="log_likelihoods: expected finite values or -inf"):
        function(log_init, log_trans, log_lik.at[0, 0].set(jnp.nan))
    with pytest.raises(ValueError, match="log_transition_matrices: expected log probabilities"):
        function(log_init, log_trans.at[0, 0, 0].set(jnp.inf), log_lik)


def test_bad_online_and_sampling_inputs():
    log_init, log_trans, log_lik = _hmm_inputs()
    state = hmm_online_start(log_init, log_lik[0])
    with pytest.raises(ValueError, match=r"log_transition_matrix: expected shape \[3, 3\]"):
        hmm_online_step(state, log_trans[0, :2], log_lik[1])
    with pytest.raises(ValueError, match="row at index"):
        hmm_online_step(state, log_trans[0].at[0].set(-jnp.inf), log_lik[1])
    with pytest.raises(TypeError, match="HMMOnlineState"):
        hmm_online_step(tuple(state), log_trans[0], log_lik[1])
    with pytest.raises(ValueError, match=r"log_likelihood: expected shape \[3\]"):
        hmm_online_start(log_init, log_lik[0, :2])
    with pytest.raises(ValueError, match="row at index"):
        hmm_sample(jax.random.key(0), log_init, log_trans.at[0, 0].set(-jnp.inf), log_lik)
    assert isinstance(state, HMMOnlineState)


def test_bad_imm_and_track_inputs():
    k = 2
    params = IMMParams(jnp.log(jnp.ones(k) / k), jnp.zeros((k, 4)), jnp.tile(jnp.eye(4), (k, 1, 1)),
                       jnp.tile(jnp.eye(4), (k, 1, 1)), jnp.tile(0.1 * jnp.eye(4), (k, 1, 1)),
                       jnp.tile(jnp.eye(2, 4), (k, 1, 1)), jnp.tile(jnp.eye(2), (k, 1, 1)))
    ys = jnp.zeros((6, 2))
    with pytest.raises(ValueError, match=r"initial_covs: expected shape \[2, 3, 3\]"):
        imm_filter(params._replace(initial_means=jnp.zeros((2, 3))), jnp.zeros((k, k)), ys)
    with pytest.raises(ValueError, match=r"log_transition_matrices: expected shape \[5, 2, 2\]"):
        imm_filter(params, jnp.zeros((4, k, k)), ys)
    with pytest.raises(ValueError, match="emission_covs: expected a positive definite"):
        imm_filter(params._replace(emission_covs=-params.emission_covs), jnp.zeros((k, k)), ys)
    with pytest.raises(ValueError, match="allows nothing"):
        imm_filter(params, jnp.array([[0.0, 0.0], [-jnp.inf, -jnp.inf]]), ys)
    with pytest.raises(TypeError, match="IMMParams"):
        imm_filter(tuple(params), jnp.zeros((k, k)), ys)

    tracker = TrackerParams(_ssm(), 2)
    with pytest.raises(ValueError, match="max_misses: expected >= 0"):
        track(tracker._replace(max_misses=-1), ys)
    with pytest.raises(TypeError, match="max_misses: expected an integer"):
        track(tracker._replace(max_misses=1.5), ys)
    with pytest.raises(ValueError, match=r"measurements: expected shape \[T >= 1, N, 2\]"):
        track_identities(tracker, jnp.zeros((6, 3, 4)))
    with pytest.raises(ValueError, match=r"mask: expected shape \[6, 3\]"):
        track_identities(tracker, jnp.zeros((6, 3, 2)), jnp.ones((6, 2), bool))


def test_public_functions_still_jit_vmap_and_grad():
    params = _ssm()
    ys = jax.random.normal(jax.random.key(0), (3, 8, 2))
    jitted = jax.jit(lambda y: kalman_filter(params, y).log_likelihood)
    batched = jax.vmap(jitted)(ys)
    np.testing.assert_allclose(batched, [kalman_filter(params, y).log_likelihood for y in ys],
                               rtol=1e-6)

    def by_noise(scale):
        return kalman_filter(params._replace(emission_cov=scale * jnp.eye(2)), ys[0]).log_likelihood

    assert np.isfinite(float(jax.grad(by_noise)(1.0)))
    log_init, log_trans, log_lik = _hmm_inputs()
    value = jax.jit(lambda ll: hmm_filter(log_init, log_trans, ll).marginal_log_likelihood)(log_lik)
    np.testing.assert_allclose(value, 0.0, atol=1e-6)


@pytest.mark.parametrize("function", [hmm_filter, hmm_smoother, hmm_viterbi])
def test_transition_rows_must_be_normalised(function):
    """Rows of 0.9 each are no transition matrix: the filter used to return a marginal likelihood above 1."""
    log_init, log_trans, log_lik = _hmm_inputs()
    with pytest.raises(ValueError, match=r"log_transition_matrices: expected normalised.*row at index \[0, 0\] sums"):
        function(log_init, jnp.full_like(log_trans, jnp.log(0.9)), log_lik)
    with pytest.raises(ValueError, match="log_initial_probs: expected normalised"):
        function(log_init + 0.01, log_trans, log_lik)
    # float32 rounding of a softmax is within the tolerance.
    rows = jax.nn.log_softmax(jax.random.normal(jax.random.key(0), log_trans.shape, jnp.float32) * 5, axis=-1)
    function(log_init.astype(jnp.float32), rows, log_lik.astype(jnp.float32))
