"""Mode posteriors against brute-force enumeration of all mode paths and against dynamax, float64."""

import itertools
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.special import logsumexp

from estimation import (
    hmm_backward,
    hmm_filter,
    hmm_online_start,
    hmm_online_step,
    hmm_sample,
    hmm_smoother,
    hmm_viterbi,
)


@pytest.fixture(autouse=True, scope="module")
def _float64():
    with jax.enable_x64(True):
        yield


def _random_problem(rng, num_modes, num_steps, forbid=True):
    """Log initial probs, per-step log transition matrices (some -inf), log likelihoods."""
    log_init = np.log(rng.dirichlet(np.ones(num_modes)))
    logits = rng.normal(size=(num_steps - 1, num_modes, num_modes)) * 1.5
    if forbid:
        forbidden = rng.uniform(size=logits.shape) < 0.3
        keep = rng.integers(num_modes, size=(num_steps - 1, num_modes))
        forbidden[np.arange(num_steps - 1)[:, None], np.arange(num_modes)[None, :], keep] = False
        logits = np.where(forbidden, -np.inf, logits)
    log_trans = logits - logsumexp(logits, axis=-1, keepdims=True)
    log_lik = rng.normal(size=(num_steps, num_modes)) * 2.0
    return log_init, log_trans, log_lik


def _path_log_joint(path, log_init, log_trans, log_lik):
    total = log_init[path[0]] + log_lik[0, path[0]]
    for t in range(1, len(path)):
        total += log_trans[t - 1, path[t - 1], path[t]] + log_lik[t, path[t]]
    return total


def _brute_force(log_init, log_trans, log_lik):
    num_steps, num_modes = log_lik.shape
    paths = np.array(list(itertools.product(range(num_modes), repeat=num_steps)))
    joint = np.array([_path_log_joint(p, log_init, log_trans, log_lik) for p in paths])
    marginal = logsumexp(joint)
    posterior = np.exp(joint - marginal)
    smoothed = np.stack([np.bincount(paths[:, t], weights=posterior, minlength=num_modes)
                         for t in range(num_steps)])
    filtered = []
    for t in range(num_steps):
        prefixes = np.array(list(itertools.product(range(num_modes), repeat=t + 1)))
        prefix_joint = np.array([_path_log_joint(p, log_init, log_trans, log_lik[:t + 1])
                                 for p in prefixes])
        weights = np.exp(prefix_joint - logsumexp(prefix_joint))
        filtered.append(np.bincount(prefixes[:, -1], weights=weights, minlength=num_modes))
    best = int(np.argmax(joint))
    return marginal, np.array(filtered), smoothed, paths[best], joint[best], paths, posterior


CASES = [(2, 5, 0), (3, 5, 1), (3, 6, 2), (4, 4, 3), (2, 1, 4), (3, 2, 5)]


@pytest.mark.parametrize(("num_modes", "num_steps", "seed"), CASES)
def test_filter_smoother_viterbi_match_brute_force(num_modes, num_steps, seed):
    rng = np.random.default_rng(seed)
    log_init, log_trans, log_lik = _random_problem(rng, num_modes, num_steps)
    marginal, filtered, smoothed, best_path, best_joint, _, _ = _brute_force(
        log_init, log_trans, log_lik)

    result = hmm_filter(log_init, log_trans, log_lik)
    np.testing.assert_allclose(result.marginal_log_likelihood, marginal, rtol=0, atol=1e-9)
    np.testing.assert_allclose(result.filtered_probs, filtered, rtol=0, atol=1e-9)

    smooth = hmm_smoother(log_init, log_trans, log_lik)
    np.testing.assert_allclose(smooth.marginal_log_likelihood, marginal, rtol=0, atol=1e-9)
    np.testing.assert_allclose(smooth.smoothed_probs, smoothed, rtol=0, atol=1e-9)

    viterbi = hmm_viterbi(log_init, log_trans, log_lik)
    np.testing.assert_array_equal(viterbi.path, best_path)
    np.testing.assert_allclose(viterbi.log_joint_prob, best_joint, rtol=0, atol=1e-9)


def test_backward_pass_matches_brute_force():
    rng = np.random.default_rng(11)
    _, log_trans, log_lik = _random_problem(rng, 3, 5)
    betas = np.asarray(hmm_backward(log_trans, log_lik))
    for t in range(5):
        # log p(data_{t+1:} | q_t = i) by enumerating the future modes.
        future = list(itertools.product(range(3), repeat=4 - t))
        exact = []
        for i in range(3):
            terms = []
            for path in future:
                full = (i, *path)
                total = 0.0
                for s in range(1, len(full)):
                    total += log_trans[t + s - 1, full[s - 1], full[s]] + log_lik[t + s, full[s]]
                terms.append(total)
            exact.append(logsumexp(terms))
        exact = np.array(exact)
        np.testing.assert_allclose(betas[t] - logsumexp(betas[t]), exact - logsumexp(exact),
                                   rtol=0, atol=1e-9)


def test_time_invariant_matrix_equals_repeated_matrices():
    rng = np.random.default_rng(12)
    log_init, log_trans, log_lik = _random_problem(rng, 3, 8)
    repeated = np.repeat(log_trans[:1], 7, axis=0)
    a = hmm_smoother(log_init, log_trans[0], log_lik)
    b = hmm_smoother(log_init, repeated, log_lik)
    np.testing.assert_allclose(a.smoothed_probs, b.smoothed_probs, rtol=0, atol=1e-12)


def test_online_steps_reproduce_the_filter():
    rng = np.random.default_rng(13)
    log_init, log_trans, log_lik = _random_problem(rng, 3, 10)
    batch = hmm_filter(log_init, log_trans, log_lik)
    state = hmm_online_start(log_init, log_lik[0])
    online = [state.filtered_probs]
    for t in range(1, 10):
        state = hmm_online_step(state, log_trans[t - 1], log_lik[t])
        online.append(state.filtered_probs)
    np.testing.assert_allclose(np.array(online), batch.filtered_probs, rtol=0, atol=1e-12)
    np.testing.assert_allclose(state.marginal_log_likelihood, batch.marginal_log_likelihood,
                               rtol=0, atol=1e-12)


def test_sampled_paths_follow_the_posterior():
    rng = np.random.default_rng(14)
    log_init, log_trans, log_lik = _random_problem(rng, 2, 4, forbid=False)
    _, _, _, _, _, paths, posterior = _brute_force(log_init, log_trans, log_lik)
    num_samples = 40_000
    keys = jax.random.split(jax.random.key(0), num_samples)
    samples = np.asarray(jax.vmap(lambda k: hmm_sample(k, log_init, log_trans, log_lik))(keys))
    codes = samples @ (2 ** np.arange(3, -1, -1))
    path_codes = paths @ (2 ** np.arange(3, -1, -1))
    frequencies = np.bincount(codes, minlength=16)[path_codes] / num_samples
    # Five standard errors of a binomial proportion.
    tolerance = 5 * np.sqrt(posterior * (1 - posterior) / num_samples) + 1e-4
    assert np.all(np.abs(frequencies - posterior) <= tolerance)


def test_sampled_paths_never_take_forbidden_transitions():
    rng = np.random.default_rng(15)
    log_init, log_trans, log_lik = _random_problem(rng, 3, 30)
    keys = jax.random.split(jax.random.key(1), 200)
    samples = np.asarray(jax.vmap(lambda k: hmm_sample(k, log_init, log_trans, log_lik))(keys))
    steps = np.arange(29)
    taken = log_trans[steps[None, :], samples[:, :-1], samples[:, 1:]]
    assert np.all(np.isfinite(taken))


def test_marginal_log_likelihood_gradient_matches_finite_differences():
    rng = np.random.default_rng(16)
    num_modes, num_steps = 3, 12
    logits = rng.normal(size=(num_steps - 1, num_modes, num_modes))
    mask = np.where(rng.uniform(size=logits.shape) < 0.25, -np.inf, 0.0)
    mask[..., 0] = 0.0
    log_lik = rng.normal(size=(num_steps, num_modes))
    log_init = np.array([np.log(0.6), np.log(0.4), -np.inf])

    def objective(scale):
        log_trans = jax.nn.log_softmax(scale * jnp.asarray(logits) + mask, axis=-1)
        return hmm_filter(log_init, log_trans, scale * jnp.asarray(log_lik)).marginal_log_likelihood

    grad = jax.grad(objective)(0.7)
    eps = 1e-6
    finite_difference = (objective(0.7 + eps) - objective(0.7 - eps)) / (2 * eps)
    assert np.isfinite(grad)
    np.testing.assert_allclose(grad, finite_difference, rtol=1e-6)


@pytest.mark.parametrize("seed", range(3))
def test_filter_and_smoother_match_dynamax(seed):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        from dynamax.hidden_markov_model import hmm_filter as dynamax_filter
        from dynamax.hidden_markov_model import hmm_smoother as dynamax_smoother
    rng = np.random.default_rng(200 + seed)
    log_init, log_trans, log_lik = _random_problem(rng, 3, 50, forbid=False)
    init, trans = jnp.exp(log_init), jnp.exp(log_trans)
    theirs = dynamax_filter(init, trans, jnp.asarray(log_lik))
    ours = hmm_filter(log_init, log_trans, log_lik)
    np.testing.assert_allclose(ours.marginal_log_likelihood, theirs.marginal_loglik, atol=1e-9)
    np.testing.assert_allclose(ours.filtered_probs, theirs.filtered_probs, atol=1e-9)
    np.testing.assert_allclose(ours.predicted_probs, theirs.predicted_probs, atol=1e-9)
    smoothed = dynamax_smoother(init, trans, jnp.asarray(log_lik))
    np.testing.assert_allclose(hmm_smoother(log_init, log_trans, log_lik).smoothed_probs,
                               smoothed.smoothed_probs, atol=1e-9)
