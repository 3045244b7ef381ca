"""Phase-type mode durations: the expanded chain against hand-computed durations, the posteriors and the labelled
likelihood against enumeration of the phase paths, and the chain with full early exits against the model without
phases."""

import itertools
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from estimation import hmm_smoother
from hybrid.core.durations import (
    DurationParams,
    expanded_log_initial,
    expanded_log_likelihoods,
    expanded_log_transitions,
    mode_probabilities,
)
from hybrid.core.joint import episode_terms, guard_transitions, model_transitions, supervised_log_likelihood
from hybrid.core.posterior import episode_posterior
from hybrid.models.hybrid_model import HybridModel
from tests.hybrid.scenarios import simulate_episodes, true_model

DT = 1 / 60


def durations(rate, rho, k=3):
    dtype = jnp.result_type(float)
    return DurationParams(jnp.full(k, np.log(rate), dtype), jnp.full(k, np.log(rho / (1 - rho)), dtype))


def random_guard(key, shape, k=3):
    return jax.nn.log_softmax(2.0 * jax.random.normal(key, (*shape, k, k)), axis=-1)


def test_rows_sum_to_one_and_one_phase_is_the_guard():
    log_p = random_guard(jax.random.key(0), (5,))
    d = durations(3.0, 0.2)
    np.testing.assert_allclose(np.exp(expanded_log_transitions(log_p, d, DT, 4)).sum(-1), 1.0, atol=1e-5)
    np.testing.assert_array_equal(expanded_log_transitions(log_p, d, DT, 1), log_p)


def test_full_early_exits_lump_to_the_guards_chain():
    """With rho = 1 every phase leaves as the guard says: from any phase of q, the probability of each next mode
    (its phases summed) is the guard's."""
    log_p = random_guard(jax.random.key(1), (4,))
    p = np.exp(np.asarray(expanded_log_transitions(log_p, durations(5.0, 1 - 1e-7), DT, 3), np.float64))
    lumped = p.reshape(4, 3, 3, 3, 3).sum(-1)  # [step, mode, phase, next mode]
    for phase in range(3):
        np.testing.assert_allclose(lumped[:, :, phase, :], np.exp(np.asarray(log_p, np.float64)), atol=2e-6)


def duration_pmf_by_hand(stay, rate, rho, n_phases, n_max):
    """P(a stay lasts d steps), d = 1..n_max: each inner phase ends at a step with probability ``c = rho e + (1 - rho
    e) a`` (``e = 1 - stay``, ``a = 1 - exp(-rate dt)``), in an exit with probability ``rho e / c``; the last phase
    ends with probability ``e``, always in an exit. Sums of geometric times, convolved."""
    e, a = 1 - stay, 1 - np.exp(-rate * DT)
    c = rho * e + (1 - rho * e) * a
    d = np.arange(1, n_max + 1)
    inner = np.concatenate([[0.0], c * (1 - c) ** (d - 1)])  # time spent in one inner phase (index = steps)
    last = np.concatenate([[0.0], e * (1 - e) ** (d - 1)])
    pmf = np.zeros(n_max + 1)
    reach = np.zeros(n_max + 1)
    reach[0] = 1.0  # time at which phase j is entered
    for _ in range(n_phases - 1):
        ends = np.convolve(reach, inner)[: n_max + 1]
        pmf += ends * (rho * e / c)
        reach = ends * (1 - rho * e / c)
    pmf += np.convolve(reach, last)[: n_max + 1]
    return pmf[1:]


def test_stay_durations_are_those_computed_by_hand():
    stay, rate, rho, m, n_max = 0.97, 6.0, 0.15, 3, 400
    log_p = jnp.log(jnp.asarray([[stay, 1 - stay], [0.5, 0.5]], jnp.float32))
    p = np.exp(np.asarray(expanded_log_transitions(log_p, durations(rate, rho, 2), DT, m), np.float64))
    # absorbing chain: the phases of mode 0; the probability of leaving at each step, from its first phase
    inside = p[:m, :m]
    leave = p[:m, m:].sum(1)
    occupancy = np.eye(m)[0]
    pmf = []
    for _ in range(n_max):
        pmf.append(occupancy @ leave)
        occupancy = occupancy @ inside
    np.testing.assert_allclose(pmf, duration_pmf_by_hand(stay, rate, rho, m, n_max), rtol=2e-4, atol=1e-9)
    # a mode: with few early exits the stay is rarely short, as a geometric stay most often is
    assert np.argmax(pmf) > 10 and pmf[0] < 0.2 * (1 - stay)


def enumerate_posterior(log_init, log_trans, log_lik, n_modes, n_phases):
    """Smoothed mode marginals and the log evidence by summing every expanded-state path (brute force)."""
    n = n_modes * n_phases
    t = log_lik.shape[0]
    li = np.asarray(expanded_log_initial(log_init, n_phases), np.float64)
    lt = np.asarray(log_trans, np.float64)
    ll = np.asarray(expanded_log_likelihoods(log_lik, n_phases), np.float64)
    marg = np.zeros((t, n_modes))
    total = 0.0
    for path in itertools.product(range(n), repeat=t):
        logp = li[path[0]] + sum(lt[k, path[k], path[k + 1]] for k in range(t - 1)) + sum(ll[k, path[k]]
                                                                                          for k in range(t))
        w = np.exp(logp)
        total += w
        for k, s in enumerate(path):
            marg[k, s // n_phases] += w
    return marg / total, np.log(total)


def test_smoothed_modes_and_evidence_match_the_enumerated_phase_paths(x64):
    k, m, t = 3, 2, 5
    keys = jax.random.split(jax.random.key(2), 3)
    log_init = jax.nn.log_softmax(jax.random.normal(keys[0], (k,)))
    log_guard = random_guard(keys[1], (t - 1,))
    log_lik = jax.random.normal(keys[2], (t, k))
    d = durations(20.0, 0.3)
    log_trans = expanded_log_transitions(log_guard, d, 0.05, m)
    smooth = hmm_smoother(expanded_log_initial(log_init, m), log_trans, expanded_log_likelihoods(log_lik, m))
    marg, evidence = enumerate_posterior(log_init, log_trans, log_lik, k, m)
    np.testing.assert_allclose(mode_probabilities(jnp.exp(smooth.log_smoothed_probs), m), marg, atol=1e-10)
    assert float(smooth.marginal_log_likelihood) == pytest.approx(evidence, abs=1e-10)


@pytest.fixture(scope="module")
def short_episodes():
    states, modes, pos, vel, present = simulate_episodes(true_model(), 2, 120, seed=4)
    return states, modes, pos, vel, present


def phased(model_phases, rate, rho):
    model = HybridModel(duration_phases=model_phases)
    model.params = model.params._replace(durations=durations(rate, rho))
    return model


def test_the_labelled_likelihood_sums_the_phase_paths_that_agree_with_the_labels(short_episodes, x64):
    states, modes, pos, vel, present = short_episodes
    n = 7  # frames: 6 steps
    model = phased(2, 12.0, 0.25)
    episode = model.episode(states[0, 60:60 + n], pos[0, 60:60 + n], vel[0, 60:60 + n], present[0, 60:60 + n],
                            labels=modes[0, 60:60 + n])
    total, steps = supervised_log_likelihood(model.params, model.config, model.vehicle, model.normaliser, episode)
    log_init, log_guard, log_lik = (np.asarray(a, np.float64) for a in episode_terms(
        model.params, model.config, model.vehicle, model.normaliser, episode))
    labels = np.asarray(episode.labels[:-1])
    # the episode's transitions come over the expanded states; at 16 m/s and more the low-speed gate is open, so
    # they are the chain of the guard's matrices
    assert np.asarray(episode.states)[:, 3].min() > 8.0
    lt = log_guard
    by_hand = -np.inf
    for phases in itertools.product(range(2), repeat=labels.size):
        s = 2 * labels + np.asarray(phases)
        logp = (-np.inf if phases[0] else log_init[labels[0]]) + sum(lt[j, s[j], s[j + 1]] for j in range(s.size - 1))
        by_hand = np.logaddexp(by_hand, logp + log_lik[np.arange(labels.size), labels].sum())
    assert int(steps) == n - 1
    assert float(total) == pytest.approx(by_hand, rel=1e-9)


def test_with_full_early_exits_the_phases_change_nothing(short_episodes):
    states, modes, pos, vel, present = short_episodes
    plain = HybridModel()
    with_phases = phased(3, 4.0, 1 - 1e-7)
    episodes = plain.episodes(states, pos, vel, present, labels=modes)
    a = jax.vmap(lambda e: episode_posterior(plain.params, plain.config, plain.vehicle, plain.normaliser, e))(episodes)
    params = with_phases.params._replace(guard=plain.params.guard)
    b = jax.vmap(lambda e: episode_posterior(params, with_phases.config, plain.vehicle, plain.normaliser, e))(episodes)
    np.testing.assert_allclose(b.filtered, a.filtered, atol=2e-4)
    np.testing.assert_allclose(b.smoothed, a.smoothed, atol=2e-4)
    np.testing.assert_allclose(b.marginal_log_likelihood, a.marginal_log_likelihood, rtol=1e-5)
    la = jax.vmap(lambda e: supervised_log_likelihood(plain.params, plain.config, plain.vehicle, plain.normaliser,
                                                      e)[0])(episodes)
    lb = jax.vmap(lambda e: supervised_log_likelihood(params, with_phases.config, plain.vehicle, plain.normaliser,
                                                      e)[0])(episodes)
    np.testing.assert_allclose(lb, la, rtol=1e-5)


def test_the_stream_gives_the_batch_filter_with_phases(short_episodes, x64):
    states, modes, pos, vel, present = short_episodes
    model = phased(3, 5.0, 0.1)
    episode = model.episode(states[1], pos[1], vel[1], present[1])
    batch = np.asarray(model.posterior(episode).filtered)
    stream = model.stream()
    online = [stream.update(states[1, t], pos[1, t], vel[1, t], present[1, t]) for t in range(states.shape[1])]
    assert online[0] is None
    np.testing.assert_allclose(np.stack(online[1:]), batch, atol=1e-9)


def test_a_fitted_phase_model_round_trips_its_file(short_episodes, tmp_path):
    states, modes, pos, vel, present = short_episodes
    model = HybridModel(duration_phases=3)
    model.fit(model.episodes(states, pos, vel, present, labels=modes), n_steps=3, polish_steps=0, batch_size=2)
    loaded = HybridModel.load(model.save(tmp_path / "m.npz"))
    assert loaded.config == model.config and loaded.config.duration_phases == 3
    for got, want in zip(jax.tree_util.tree_leaves(loaded.params.durations),
                         jax.tree_util.tree_leaves(model.params.durations), strict=True):
        np.testing.assert_array_equal(got, want)


def test_sampled_modes_are_modes_not_phases(short_episodes):
    states, modes, pos, vel, present = short_episodes
    model = phased(3, 5.0, 0.1)
    roll = model.sample(jax.random.split(jax.random.key(5), 2), states[:, 0], np.zeros(2, np.int32), pos, vel,
                        present)
    assert set(np.unique(np.asarray(roll.modes))) <= {0, 1, 2}


@pytest.mark.parametrize("bad", [0, -1, 1.5, True, "2"])
def test_duration_phases_must_be_a_positive_integer(bad):
    with pytest.raises(ValueError, match="duration_phases must be an integer >= 1"):
        HybridModel(duration_phases=bad)


def test_phases_are_for_the_one_step_emission():
    with pytest.raises(ValueError, match="duration_phases: phase-type durations are built for the 'one_step'"):
        HybridModel(emission="switching", duration_phases=2)


def rewritten(path, out, edit):
    """A copy of model file ``path`` at ``out`` with its header and arrays passed through ``edit(header, arrays)``."""
    with np.load(path) as f:
        arrays = {k: f[k] for k in f.files}
    header = json.loads(str(arrays.pop("__header__")))
    edit(header, arrays)
    np.savez(out, __header__=np.array(json.dumps(header)), **arrays)
    return out


def test_files_written_before_phases_load_with_one_phase_and_bad_counts_are_named(tmp_path):
    path = HybridModel().save(tmp_path / "m.npz")

    def as_version_5(header, arrays):
        header["schema_version"] = 5
        del header["duration_phases"]
        for name in [n for n in header["arrays"] if n.startswith("['params'].durations")]:
            del arrays[header["array_keys"].pop(name)]
            del header["arrays"][name]

    old = HybridModel.load(rewritten(path, tmp_path / "v5.npz", as_version_5))
    assert old.config.duration_phases == 1
    np.testing.assert_array_equal(old.params.durations.log_advance_rate,
                                  HybridModel().params.durations.log_advance_rate)
    for bad in (0, 2.5, "3"):
        def edit(header, arrays, bad=bad):
            header["duration_phases"] = bad

        with pytest.raises(ValueError, match=r"the header's duration_phases must be an integer >= 1"):
            HybridModel.load(rewritten(path, tmp_path / "bad.npz", edit))


def test_a_slow_car_leaves_every_phase_of_prepare_and_change_for_keep(short_episodes):
    """Below the low-speed gate the expanded chain is the slow car's: KEEP's phases stay, every phase of PREPARE
    and CHANGE goes to KEEP's first phase (the chain's inner phases, which leave a mode with only rho of the guard's
    exit, do not hold a crawling car in CHANGE); at speed it is the chain of the guard's matrices."""
    states, modes, pos, vel, present = short_episodes
    model = phased(3, 5.0, 0.05)
    episode = model.episode(states[0], pos[0], vel[0], present[0])
    z = model.normaliser(episode.features[:2])
    x = np.array(episode.states[:2])
    x[0, 3] = 1.0  # crawling at 1 m/s; frame 1 as recorded
    log_t = np.exp(np.asarray(model_transitions(model.params, model.config, z, x)))
    np.testing.assert_allclose(log_t[0, :3, :3], np.eye(3), atol=1e-6)  # KEEP's phases hold
    np.testing.assert_allclose(log_t[0, 3:, 0], 1.0, atol=1e-6)  # every other phase: to KEEP's first
    ungated = model.config._replace(min_change_speed=None)
    guard = guard_transitions(model.params.guard, ungated, z[1:], x[1:])
    chain = expanded_log_transitions(guard, model.params.durations, model.config.dt, 3)
    np.testing.assert_allclose(log_t[1], np.exp(np.asarray(chain[0])), atol=1e-6)
