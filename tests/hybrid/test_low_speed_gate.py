"""The model's low-speed gate (issue 18, item 5): below ``min_change_speed`` a model knows no lateral intent.

Checked against the mixture ``g P + (1 - g) S`` computed by hand in numpy, on the six-mode graph, through every
path from features to transitions (episode terms, the switching emission's inputs, both streams, sampling) and
through a model file."""

from __future__ import annotations

import copy

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dynamics import make_state
from hybrid.core.guards import LOW_SPEED_GATE_WIDTH, GuardParams, guard_log_probs, low_speed_gated
from hybrid.core.joint import episode_switching_inputs, episode_terms
from hybrid.core.modes import six_mode_graph, three_mode_graph
from hybrid.models.hybrid_model import DEFAULT_MIN_CHANGE_SPEED, HybridModel
from tests.hybrid.scenarios import true_model

GRAPH = three_mode_graph(allow_keep_to_change=True)


def _guard(key, k, f=4):
    kb, kw = jax.random.split(key)
    return GuardParams(jax.random.normal(kb, (k, k)), 0.5 * jax.random.normal(kw, (k, k, f)))


def _sigmoid(x):
    return 1.0 / (1.0 + np.exp(-x))


@pytest.mark.parametrize("speed", [0.0, 3.0, 4.8, 5.0, 5.3, 7.0, 30.0])
def test_gate_is_the_guard_mixed_with_a_slow_cars_chain(speed):
    guard = _guard(jax.random.key(0), 3)
    z = jnp.array([0.4, -1.2, 2.0, 0.1])
    log_p = guard_log_probs(guard, z, GRAPH.allowed)
    gated = np.asarray(low_speed_gated(log_p, speed, GRAPH.allowed, GRAPH.base_modes, 5.0))
    p = np.exp(np.asarray(log_p, np.float64))
    g = _sigmoid((speed - 5.0) / LOW_SPEED_GATE_WIDTH)
    slow = np.array([[1.0, 0, 0], [1.0, 0, 0], [1.0, 0, 0]])  # KEEP stays, PREPARE and CHANGE end in KEEP
    expected = g * p + (1 - g) * slow
    np.testing.assert_allclose(np.exp(gated), expected, rtol=1e-5, atol=1e-7)
    assert np.all(np.isneginf(gated[~GRAPH.allowed]))
    np.testing.assert_allclose(np.exp(gated).sum(axis=1), 1.0, rtol=1e-6)
    if speed == 0.0:  # shut: nothing starts, nothing goes on
        assert np.exp(gated[:, 1:]).max() < 1e-8


def test_gate_on_the_six_mode_graph_ends_in_the_keeper_each_mode_may_move_to():
    graph = six_mode_graph()
    log_p = guard_log_probs(_guard(jax.random.key(1), 6), jnp.ones(4), graph.allowed)
    shut = np.exp(np.asarray(low_speed_gated(log_p, 0.0, graph.allowed, graph.base_modes, 5.0)))
    side = {"RIGHT": "LEFT", "LEFT": "RIGHT"}
    for i, name in enumerate(graph.names):
        kind, lane = name.split("_")
        # a change from the right lane ends in KEEP_LEFT (the graph's only way out of it)
        keeper = graph.names.index(f"KEEP_{side[lane] if kind == 'CHANGE' else lane}")
        assert shut[i, keeper] == pytest.approx(1.0, abs=1e-6), name


def test_gate_gradients_are_finite_where_moves_are_forbidden_or_certain():
    guard = _guard(jax.random.key(2), 3)
    guard = guard._replace(bias=guard.bias.at[2, 2].set(60.0))  # CHANGE all but never leaves

    def total(params, speed):
        lp = guard_log_probs(params, jnp.ones(4), GRAPH.allowed)
        gated = low_speed_gated(lp, speed, GRAPH.allowed, GRAPH.base_modes, 5.0)
        return jnp.sum(jnp.where(GRAPH.allowed, gated, 0.0))

    for speed in (0.0, 5.0, 40.0):
        grads = jax.grad(total, argnums=(0, 1))(guard, jnp.asarray(speed))
        assert all(np.all(np.isfinite(np.asarray(leaf))) for leaf in jax.tree_util.tree_leaves(grads))


def _slow_scene(n_frames):
    """A lead 6 m ahead crawling at 2 m/s and two cars in the left lane; ``(positions, velocities, present, ego
    state)``."""
    t = np.arange(n_frames) / 60
    positions = np.zeros((n_frames, 3, 2), np.float32)
    velocities = np.zeros((n_frames, 3, 2), np.float32)
    positions[:, 0, 0], positions[:, 0, 1], velocities[:, 0, 0] = 6.0 + 2.0 * t, 1.85, 2.0
    for i, (speed, x0) in enumerate(((4.0, -60.0), (3.0, 40.0)), start=1):
        positions[:, i, 0], positions[:, i, 1], velocities[:, i, 0] = x0 + speed * t, 5.55, speed
    return positions, velocities, np.ones((n_frames, 3), bool), np.asarray(make_state(py=1.85, vx=2.0))


@pytest.fixture(scope="module")
def slow_rollouts():
    """``(gated model, ungated twin, states [E, T, 8] and modes [E, T] of the ungated driver, scene)``."""
    gated = true_model()
    assert gated.config.min_change_speed == DEFAULT_MIN_CHANGE_SPEED
    ungated = true_model(min_change_speed=None)
    for model in (gated, ungated):  # a driver that prepares within a few frames of any headway
        guard = model.params.guard
        model.params = model.params._replace(guard=guard._replace(bias=guard.bias.at[0, 1].add(8.0)))
    pos, vel, present, x0 = _slow_scene(240)
    n = 6
    tile = lambda a: np.repeat(a[None], n, axis=0)  # noqa: E731
    keys = jax.random.split(jax.random.key(3), n)
    free = ungated.sample(keys, tile(x0), np.zeros(n, np.int32), tile(pos), tile(vel), tile(present))
    held = gated.sample(keys, tile(x0), np.zeros(n, np.int32), tile(pos), tile(vel), tile(present))
    return gated, ungated, np.asarray(free.states), np.asarray(free.modes), np.asarray(held.states), \
        np.asarray(held.modes), (pos, vel, present)


def test_a_gated_driver_keeps_its_lane_where_the_ungated_one_would_prepare(slow_rollouts):
    _, _, free_states, free_modes, held_states, held_modes = slow_rollouts[:6]
    assert (free_modes != 0).mean() > 0.5  # the scene would make the driver prepare
    slow = held_states[..., 3] < DEFAULT_MIN_CHANGE_SPEED - 4 * LOW_SPEED_GATE_WIDTH
    assert slow.mean() > 0.9
    assert np.all(held_modes[slow] == 0)


def test_every_path_to_transitions_is_gated_alike(slow_rollouts):
    """Episode terms and the switching inputs of a gated model are the ungated model's transitions mixed by hand;
    the one-step and switching streams give the batch filters' answers."""
    gated, ungated, states, _, _, _, (pos, vel, present) = slow_rollouts
    ep = gated.episode(states[0], pos, vel, present)
    _, free_trans, _ = episode_terms(ungated.params, ungated.config, ungated.vehicle, ungated.normaliser, ep)
    _, held_trans, _ = episode_terms(gated.params, gated.config, gated.vehicle, gated.normaliser, ep)
    p = np.exp(np.asarray(free_trans, np.float64))
    g = _sigmoid((states[0, :-2, 3] - 5.0) / LOW_SPEED_GATE_WIDTH)[:, None, None]
    slow = np.broadcast_to(np.array([[1.0, 0, 0], [1.0, 0, 0], [1.0, 0, 0]]), p.shape)
    np.testing.assert_allclose(np.exp(np.asarray(held_trans)), g * p + (1 - g) * slow, atol=1e-6)

    switching = copy.copy(gated)
    switching.config = gated.config._replace(emission="switching")
    inputs = episode_switching_inputs(switching.params, switching.config, switching.normaliser, ep)
    np.testing.assert_allclose(np.asarray(inputs.log_transition_matrices[1:]), np.asarray(held_trans), atol=1e-5)


def test_streams_give_the_batch_filters_answers_at_low_speed(slow_rollouts, x64):
    """In 64-bit floats: this driver changes lanes at 1 m/s (the ungated one), where the gated posterior swings
    within a few frames and float32 rounding alone moves it by up to 1e-2."""
    gated, _, states, _, _, _, (pos, vel, present) = slow_rollouts
    gated = copy.copy(gated)
    as64 = lambda tree: jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.float64), tree)  # noqa: E731
    gated.params, gated.normaliser = as64(gated.params), as64(gated.normaliser)
    ep = gated.episode(states[0], pos, vel, present)
    switching = copy.copy(gated)
    switching.config = gated.config._replace(emission="switching")
    for model in (gated, switching):
        batch = np.asarray(model.posterior(ep).filtered)
        stream = model.stream()
        stream.update(states[0, 0], pos[0], vel[0], present[0])
        online = np.stack([np.asarray(stream.update(states[0, k], pos[k], vel[k], present[k]))
                           for k in range(1, states.shape[1])])
        np.testing.assert_allclose(online, batch, atol=1e-6)


def test_model_files_keep_the_gate_and_older_files_load_without(tmp_path):
    for speed, expected in ((7.5, 7.5), (None, None), (0.0, None)):
        model = HybridModel(min_change_speed=speed)
        path = model.save(tmp_path / f"m{speed}.npz")
        assert HybridModel.load(path).config.min_change_speed == expected
    with pytest.raises(ValueError, match="min_change_speed must be a speed >= 0 m/s"):
        HybridModel(min_change_speed=-1.0)
    with pytest.raises(ValueError, match="min_change_speed"):
        HybridModel(min_change_speed="fast")
