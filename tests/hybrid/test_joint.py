"""The joint model's pieces against direct computation, and its posteriors against brute-force enumeration."""

import copy
import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.special import logsumexp
from scipy.stats import norm

from estimation import hmm_filter
from hybrid.core.durations import expanded_log_initial, expanded_log_likelihoods, label_log_mask
from hybrid.core.guards import guard_log_probs
from hybrid.core.joint import episode_terms, marginal_log_likelihood, supervised_log_likelihood
from hybrid.core.mode_dynamics import labelled_transition_log_likelihoods, mode_step
from hybrid.models.hybrid_model import HybridModel
from tests.hybrid.scenarios import simulate_episodes, true_model


@pytest.fixture(scope="module")
def data():
    model = true_model()
    states, modes, pos, vel, present = simulate_episodes(model, 2, 400, seed=7)
    return model, states, modes, pos, vel, present


def short_episode(data, start=150, length=6):
    model, states, modes, pos, vel, present = data
    sl = slice(start, start + length)
    ep = model.episode(states[0, sl], pos[0, sl], vel[0, sl], present[0, sl], labels=modes[0, sl])
    return model, ep


def test_terms_match_direct_computation(data):
    model, ep = short_episode(data)
    log_init, log_trans, log_lik = (
        np.asarray(a) for a in episode_terms(model.params, model.config, model.vehicle, model.normaliser, ep)
    )
    cfg, d = model.config, model.params.dynamics
    obs = list(cfg.observed)
    for k in range(ep.states.shape[0] - 1):
        ctx = jax.tree_util.tree_map(lambda a, k=k: a[k], ep.contexts)
        for q in range(3):
            pred = np.asarray(mode_step(q, ep.states[k], ctx, d, model.vehicle, cfg.road, cfg.dt))
            std = np.exp(np.asarray(d.log_noise_std[q]))
            direct = norm.logpdf(np.asarray(ep.states[k + 1])[obs], pred[obs], std).sum()
            assert log_lik[k, q] == pytest.approx(direct, rel=1e-4, abs=1e-3)
    for k in range(ep.states.shape[0] - 2):
        direct = guard_log_probs(model.params.guard, model.normaliser(ep.features[k]), cfg.graph.allowed)
        np.testing.assert_allclose(log_trans[k], direct, rtol=1e-6)
    np.testing.assert_allclose(np.exp(log_init).sum(), 1.0, rtol=1e-6)


def test_the_labelled_path_steps_only_its_own_mode_and_scores_as_every_mode_does(data):
    """One vehicle step per frame along any mode sequence (not only the labels) gives the every-mode terms at those
    modes; the supervised likelihood and its gradient are those of the every-mode terms read along the labels."""
    model, states, modes, pos, vel, present = data
    ep = model.episode(states[0, :200], pos[0, :200], vel[0, :200], present[0, :200], labels=modes[0, :200])
    cfg, d = model.config, model.params.dynamics
    step_modes = jnp.asarray(np.random.default_rng(0).integers(0, 3, ep.states.shape[0] - 1))
    along = labelled_transition_log_likelihoods(ep.states, ep.contexts, d, model.vehicle, cfg.road,
                                                cfg.graph.base_modes, cfg.observed, cfg.dt, step_modes)
    _, _, every = episode_terms(model.params, cfg, model.vehicle, model.normaliser, ep)
    np.testing.assert_allclose(along, np.asarray(every)[np.arange(len(step_modes)), step_modes], rtol=1e-6,
                               atol=1e-4)
    assert len(set(np.asarray(ep.labels).tolist())) == 3  # the labels pass through every mode

    def from_every_mode(params):
        log_init, log_trans, log_lik = episode_terms(params, cfg, model.vehicle, model.normaliser, ep)
        labels = ep.labels[:-1]
        steps = jnp.arange(labels.shape[0])
        path = log_init[labels[0]] + jnp.sum(log_trans[steps[:-1], labels[:-1], labels[1:]])
        return path + jnp.sum(log_lik[steps, labels])

    def phases_from_every_mode(params):  # the phase paths that agree with the labels, summed by the HMM filter
        log_init, log_trans, log_lik = episode_terms(params, phased.config, model.vehicle, model.normaliser, ep)
        mask = label_log_mask(ep.labels[:-1], 3, 2, log_lik.dtype)
        return hmm_filter(expanded_log_initial(log_init, 2), log_trans,
                          expanded_log_likelihoods(log_lik, 2) + mask).marginal_log_likelihood

    phased = HybridModel(duration_phases=2)
    phased_params = phased.params._replace(guard=model.params.guard, dynamics=d)
    for config, params, reference_fn in ((cfg, model.params, from_every_mode),
                                         (phased.config, phased_params, phases_from_every_mode)):
        value, grad = jax.value_and_grad(
            lambda p, c=config: supervised_log_likelihood(p, c, model.vehicle, model.normaliser, ep)[0])(params)
        expected, expected_grad = jax.value_and_grad(reference_fn)(params)
        assert float(value) == pytest.approx(float(expected), rel=1e-6)
        for leaf, reference in zip(jax.tree_util.tree_leaves(grad), jax.tree_util.tree_leaves(expected_grad),
                                   strict=True):
            np.testing.assert_allclose(leaf, reference, rtol=2e-4,
                                       atol=1e-3 * float(np.max(np.abs(reference)) + 1e-12))


def brute_force(log_init, log_trans, log_lik):
    t, k = log_lik.shape
    paths = list(itertools.product(range(k), repeat=t))
    scores = []
    for path in paths:
        s = log_init[path[0]] + sum(log_lik[i, q] for i, q in enumerate(path))
        s += sum(log_trans[i, path[i], path[i + 1]] for i in range(t - 1))
        scores.append(s)
    scores = np.array(scores)
    marginal = logsumexp(scores)
    weights = np.exp(scores - marginal)
    smoothed = np.zeros((t, k))
    for w, path in zip(weights, paths, strict=True):
        smoothed[np.arange(t), path] += w
    filtered = np.zeros((t, k))
    for i in range(t):
        # p(q_i | data_0..i): enumerate prefixes
        prefix_scores = {}
        for path in itertools.product(range(k), repeat=i + 1):
            s = log_init[path[0]] + sum(log_lik[j, q] for j, q in enumerate(path))
            s += sum(log_trans[j, path[j], path[j + 1]] for j in range(i))
            prefix_scores[path] = s
        total = logsumexp(list(prefix_scores.values()))
        for path, s in prefix_scores.items():
            filtered[i, path[-1]] += np.exp(s - total)
    return marginal, filtered, smoothed, np.array(paths[int(np.argmax(scores))]), scores


def test_posteriors_and_likelihoods_match_enumeration_of_all_mode_paths(data):
    model, ep = short_episode(data)
    model = copy.copy(model)
    cfg = model.config
    # soften the dynamics so that every mode has weight and the check is not trivial
    model.params = model.params._replace(
        dynamics=model.params.dynamics._replace(log_noise_std=model.params.dynamics.log_noise_std + 3.0)
    )
    terms = [
        np.asarray(a, dtype=np.float64) for a in episode_terms(model.params, cfg, model.vehicle, model.normaliser, ep)
    ]
    marginal, filtered, smoothed, best, scores = brute_force(*terms)
    post = model.posterior(ep)
    assert float(post.marginal_log_likelihood) == pytest.approx(marginal, rel=1e-5)
    mll, n = marginal_log_likelihood(model.params, cfg, model.vehicle, model.normaliser, ep)
    assert float(mll) == pytest.approx(marginal, rel=1e-5) and float(n) == ep.states.shape[0] - 1
    np.testing.assert_allclose(post.filtered, filtered, atol=1e-4)
    np.testing.assert_allclose(post.smoothed, smoothed, atol=1e-4)
    np.testing.assert_array_equal(post.viterbi, best)
    assert smoothed.max(axis=1).min() > 0.05  # several modes carry weight somewhere
    # the supervised log-likelihood is the score of the labelled path
    labels = tuple(int(q) for q in np.asarray(ep.labels[:-1]))
    sup, _ = supervised_log_likelihood(model.params, cfg, model.vehicle, model.normaliser, ep)
    paths = list(itertools.product(range(3), repeat=len(labels)))
    assert float(sup) == pytest.approx(scores[paths.index(labels)], rel=1e-5)


def test_streaming_posterior_equals_the_batch_filter(data):
    model, states, modes, pos, vel, present = data
    ep = model.episode(states[1, :120], pos[1, :120], vel[1, :120], present[1, :120])
    batch = np.asarray(model.posterior(ep).filtered)
    stream = model.stream()
    assert stream.update(states[1, 0], pos[1, 0], vel[1, 0], present[1, 0]) is None
    online = np.stack(
        [np.asarray(stream.update(states[1, k], pos[1, k], vel[1, k], present[1, k])) for k in range(1, 120)]
    )
    np.testing.assert_allclose(online, batch, atol=1e-4)
    assert float(stream.marginal_log_likelihood) == pytest.approx(
        float(model.posterior(ep).marginal_log_likelihood), rel=1e-4
    )


def test_tempered_posteriors_match_enumeration_with_divided_likelihoods(data):
    """A temperature of 4 must give the posteriors of the same mode paths scored with log likelihoods / 4."""
    model, ep = short_episode(data)
    model = copy.copy(model)
    model.params = model.params._replace(
        dynamics=model.params.dynamics._replace(log_noise_std=model.params.dynamics.log_noise_std + 1.0)
    )
    log_init, log_trans, log_lik = (
        np.asarray(a, dtype=np.float64)
        for a in episode_terms(model.params, model.config, model.vehicle, model.normaliser, ep)
    )
    marginal, filtered, smoothed, best, _ = brute_force(log_init, log_trans, log_lik / 4.0)
    post = model.posterior(ep, likelihood_temperature=4.0)
    assert float(post.marginal_log_likelihood) == pytest.approx(marginal, rel=1e-5)
    np.testing.assert_allclose(post.filtered, filtered, atol=1e-4)
    np.testing.assert_allclose(post.smoothed, smoothed, atol=1e-4)
    np.testing.assert_array_equal(post.viterbi, best)
    untempered = brute_force(log_init, log_trans, log_lik)[1]
    assert np.abs(untempered - filtered).max() > 0.05  # the temperature changed the answer
    # the default is the model's own posterior
    np.testing.assert_array_equal(model.posterior(ep).filtered, model.posterior(ep, 1.0).filtered)


def test_a_very_high_temperature_leaves_the_guard_chain_alone(data):
    """At temperature 1e7 the dynamics carry no weight: the filter is the prior chain of the guard's transitions."""
    model, ep = short_episode(data, length=40)
    log_init, log_trans, _ = (
        np.asarray(a, dtype=np.float64)
        for a in episode_terms(model.params, model.config, model.vehicle, model.normaliser, ep)
    )
    chain = [np.exp(log_init)]
    for m in np.exp(log_trans):
        chain.append(chain[-1] @ m)
    np.testing.assert_allclose(model.posterior(ep, likelihood_temperature=1e7).filtered, np.stack(chain), atol=1e-3)


def test_streaming_posterior_takes_the_temperature(data):
    model, states, modes, pos, vel, present = data
    ep = model.episode(states[1, :60], pos[1, :60], vel[1, :60], present[1, :60])
    batch = np.asarray(model.posterior(ep, likelihood_temperature=8.0).filtered)
    stream = model.stream(likelihood_temperature=8.0)
    stream.update(states[1, 0], pos[1, 0], vel[1, 0], present[1, 0])
    online = np.stack([np.asarray(stream.update(states[1, k], pos[1, k], vel[1, k], present[1, k]))
                       for k in range(1, 60)])
    np.testing.assert_allclose(online, batch, atol=1e-4)


@pytest.mark.parametrize("bad", [0.0, -2.0, float("nan"), float("inf"), "hot"])
def test_bad_temperatures_are_named(data, bad):
    model, ep = short_episode(data)
    with pytest.raises(ValueError, match="likelihood_temperature must be a finite number > 0"):
        model.posterior(ep, likelihood_temperature=bad)
    with pytest.raises(ValueError, match="likelihood_temperature"):
        model.stream(likelihood_temperature=bad)
    # the model's own default is checked too
    model.likelihood_temperature = bad
    try:
        with pytest.raises(ValueError, match="likelihood_temperature must be a finite number > 0"):
            model.posterior(ep)
    finally:
        model.likelihood_temperature = 1.0


def test_marginal_likelihood_gradient_matches_finite_differences(data):
    model, ep = short_episode(data, length=40)
    cfg = model.config

    def mll(scale, speed):
        d = model.params.dynamics
        params = model.params._replace(
            dynamics=d._replace(
                lateral_gain=d.lateral_gain.at[2].set(scale),
                lateral_speed=d.lateral_speed.at[1].set(speed),
                log_noise_std=d.log_noise_std + 1.0,
            )
        )
        return marginal_log_likelihood(params, cfg, model.vehicle, model.normaliser, ep)[0]

    g = jax.grad(mll, argnums=(0, 1))(1.2, 0.3)
    assert all(np.isfinite(v) for v in g)
    for i, h in ((0, 1e-2), (1, 1e-2)):
        args_p, args_m = [1.2, 0.3], [1.2, 0.3]
        args_p[i] += h
        args_m[i] -= h
        fd = (float(mll(*args_p)) - float(mll(*args_m))) / (2 * h)
        assert float(g[i]) == pytest.approx(fd, rel=2e-2, abs=1e-2)


def test_batched_posterior_equals_one_at_a_time(data):
    model, states, modes, pos, vel, present = data
    eps = [model.episode(states[e, :60], pos[e, :60], vel[e, :60], present[e, :60]) for e in range(2)]
    batch = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *eps)
    post = model.posterior(batch)
    for e in range(2):
        np.testing.assert_allclose(post.smoothed[e], model.posterior(eps[e]).smoothed, atol=1e-5)


def test_sampling_is_reproducible_and_moves_through_the_modes(data):
    model, states, modes, pos, vel, present = data
    again = simulate_episodes(model, 2, 400, seed=7)
    np.testing.assert_array_equal(again[1], modes)
    np.testing.assert_allclose(again[0], states, atol=1e-6)
    assert set(np.unique(modes)) == {0, 1, 2}
    assert np.all(np.isfinite(states))
