"""Chunked maps over episodes give what one `jax.vmap` gives, on one device and sharded; the model's batched
posterior (one batch-minor IMM filter per chunk for the switching emission) is each episode's own posterior."""

import os
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from estimation import kim_mode_probabilities, kim_smoother
from hybrid.core.batching import map_chunks, map_episodes
from hybrid.models.hybrid_model import HybridModel
from tests.hybrid.scenarios import simulate_episodes, true_model

ROOT = Path(__file__).resolve().parents[2]


def _episode_fn(e):
    """A per-episode function with a scan over time, as the posteriors have."""
    total, running = jax.lax.scan(lambda c, x: (c + jnp.sum(x * e["w"]), c), 0.0, e["x"])
    return {"total": total, "running": running, "first": e["x"][0]}


def _batch(n, rng):
    return {"x": jnp.asarray(rng.normal(size=(n, 9, 2)), jnp.float32),
            "w": jnp.asarray(rng.normal(size=(n, 2)), jnp.float32)}


@pytest.mark.parametrize("n_episodes, chunk, blocks", [(1, 4, 1), (4, 4, 1), (10, 4, 1), (13, 5, 1), (9, 1, 1),
                                                       (14, 4, 2), (18, 6, 3), (13, 4, 2)])
def test_map_episodes_is_vmap(n_episodes, chunk, blocks):
    batch = _batch(n_episodes, np.random.default_rng(n_episodes))
    want = jax.vmap(_episode_fn)(batch)
    got = jax.jit(lambda b: map_episodes(_episode_fn, b, chunk, blocks))(batch)
    for key in want:
        np.testing.assert_allclose(got[key], want[key], rtol=1e-6, err_msg=key)


_SHARDED_CHECK = """
import jax, jax.numpy as jnp, numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec
from hybrid.core.batching import EPISODES_PER_DEVICE, batch_devices, episode_chunk, map_chunks
from tests.hybrid.test_batching import _batch, _episode_fn
mesh = Mesh(np.array(jax.devices()), ("episodes",))
batch = _batch(14, np.random.default_rng(0))
sharded = jax.device_put(batch, NamedSharding(mesh, PartitionSpec("episodes")))
assert batch_devices(sharded) == 2 and batch_devices(batch) == 1, (batch_devices(sharded), batch_devices(batch))
assert episode_chunk(sharded) == (2 * EPISODES_PER_DEVICE, 2)
want = jax.vmap(_episode_fn)(batch)
for chunk, blocks in ((4, 2), (4, 1), (3, 2)):  # (3, 2): chunk not a multiple of the blocks, taken as one block
    got = jax.jit(lambda b: map_chunks(jax.vmap(_episode_fn), b, chunk, blocks))(sharded)
    assert len(got["total"].sharding.device_set) == 2
    for key in want:
        np.testing.assert_allclose(got[key], want[key], rtol=1e-6, err_msg=f"{chunk}, {blocks}: {key}")
print("same")
"""


def test_map_chunks_of_a_batch_sharded_over_two_devices_is_vmap():
    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=2", "JAX_PLATFORMS": "cpu",
           "PYTHONPATH": os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")]))}
    proc = subprocess.run([sys.executable, "-c", _SHARDED_CHECK], capture_output=True, text=True, env=env, cwd=ROOT,
                          timeout=300)
    assert proc.returncode == 0 and proc.stdout.strip() == "same", proc.stderr[-3000:]


def test_map_chunks_refuses_bad_chunks_and_ragged_batches():
    batch = _batch(3, np.random.default_rng(1))
    with pytest.raises(ValueError, match="chunk must be an int >= 1, got 0"):
        map_chunks(jax.vmap(_episode_fn), batch, 0)
    ragged = r"every leaf of batch must have the leading episode axis of 2, got \[\(2,\), \(3,\)\]"
    with pytest.raises(ValueError, match=ragged):
        map_chunks(jax.vmap(_episode_fn), {**batch, "w": batch["w"][:2]}, 2)


def test_kim_mode_probabilities_are_the_smoothers():
    rng = np.random.default_rng(3)
    k, d, steps = 3, 2, 25
    probs = rng.dirichlet(np.ones(k), size=steps)
    log_trans = np.log(rng.dirichlet(np.ones(k) * 2, size=(steps - 1, k)))
    log_trans[:, 0, 2] = -np.inf
    log_trans[:, 0] -= np.logaddexp.reduce(log_trans[:, 0], axis=-1, keepdims=True)
    from estimation import IMMParams, IMMResult

    params = IMMParams(np.log(np.ones(k) / k), np.zeros((k, d)), np.stack([np.eye(d)] * k),
                       np.stack([np.eye(d) * 0.9] * k), np.stack([np.eye(d) * 0.1] * k),
                       np.stack([np.eye(d)] * k), np.stack([np.eye(d)] * k))
    filtered = IMMResult(0.0, probs, np.zeros((steps, d)), np.stack([np.eye(d)] * steps),
                         rng.normal(size=(steps, k, d)), np.broadcast_to(np.eye(d), (steps, k, d, d)).copy(),
                         np.zeros((steps, k)))
    want = kim_smoother(params, log_trans, filtered).mode_probs
    np.testing.assert_allclose(kim_mode_probabilities(log_trans, probs), want, rtol=1e-5, atol=1e-7)


@pytest.fixture(scope="module")
def many_short_episodes():
    """70 episodes of 60 frames: more than two chunks of `EPISODES_PER_DEVICE`."""
    truth = true_model()
    states, modes, positions, velocities, present = simulate_episodes(truth, 70, 60, seed=4)
    return states, modes, positions, velocities, present


@pytest.mark.parametrize("emission", ["switching", "one_step"])
def test_batched_posterior_is_each_episodes_posterior(many_short_episodes, emission):
    states, modes, positions, velocities, present = many_short_episodes
    model = HybridModel(emission=emission)
    train = model.episodes(states[:20], positions[:20], velocities[:20], present[:20], labels=modes[:20])
    model.fit(train, objective="supervised", n_steps=10, batch_size=8, polish_steps=0, fit_temperature=False)
    batch = model.episodes(states, positions, velocities, present)
    got = model.posterior(batch)
    for e in (0, 31, 32, 69):
        one = model.posterior(jax.tree_util.tree_map(lambda a, i=e: a[i], batch))
        for field in ("filtered", "smoothed", "marginal_log_likelihood"):
            np.testing.assert_allclose(np.asarray(getattr(got, field))[e], getattr(one, field), rtol=2e-4,
                                       atol=2e-5, err_msg=f"episode {e}, {field}")
        np.testing.assert_array_equal(np.asarray(got.viterbi)[e], one.viterbi)


@pytest.mark.parametrize("objective", ["supervised", "latent", "label_noise"])
def test_batched_objectives_are_each_episodes(many_short_episodes, objective):
    """The fit's batch likelihoods (batch-minor Kalman filters along the labels, or one IMM filter of the batch)
    and their gradients against `jax.vmap` of the per-episode functions."""
    from hybrid.core.joint import (
        marginal_log_likelihood,
        marginal_log_likelihood_batch,
        road_apart,
        supervised_log_likelihood,
        supervised_log_likelihood_batch,
    )

    states, modes, positions, velocities, present = many_short_episodes
    model = HybridModel(emission="switching")
    batch = model.episodes(states[:9], positions[:9], velocities[:9], present[:9], labels=modes[:9])
    config, road = road_apart(model.config)
    config = config._replace(road=road)
    if objective == "supervised":
        def one(p, e):
            return supervised_log_likelihood(p, config, model.vehicle, model.normaliser, e)

        def many(p, b):
            return supervised_log_likelihood_batch(p, config, model.vehicle, model.normaliser, b)
    else:
        noise = objective == "label_noise"

        def one(p, e):
            return marginal_log_likelihood(p, config, model.vehicle, model.normaliser, e, noise)

        def many(p, b):
            return marginal_log_likelihood_batch(p, config, model.vehicle, model.normaliser, b, noise)

    want, want_steps = jax.jit(jax.vmap(one, in_axes=(None, 0)))(model.params, batch)
    got, got_steps = jax.jit(many)(model.params, batch)
    np.testing.assert_allclose(got, want, rtol=2e-5)
    np.testing.assert_array_equal(got_steps, want_steps)
    grad_want = jax.jit(jax.grad(lambda p: jnp.sum(jax.vmap(one, in_axes=(None, 0))(p, batch)[0])))(model.params)
    grad_got = jax.jit(jax.grad(lambda p: jnp.sum(many(p, batch)[0])))(model.params)
    for path, a, b in zip(jax.tree_util.tree_leaves_with_path(grad_want), jax.tree_util.tree_leaves(grad_want),
                          jax.tree_util.tree_leaves(grad_got), strict=True):
        scale = max(float(jnp.max(jnp.abs(a))), 1e-3)
        np.testing.assert_allclose(b, a, rtol=0, atol=2e-3 * scale, err_msg=jax.tree_util.keystr(path[0]))


def test_batched_innovations_are_each_episodes(many_short_episodes):
    from hybrid.core.joint import batch_switching_inputs, road_apart, step_modes_as_frames
    from hybrid.core.switching_emission import path_kalman, path_kalman_batch

    states, modes, positions, velocities, present = many_short_episodes
    model = HybridModel(emission="switching")
    batch = model.episodes(states[:5], positions[:5], velocities[:5], present[:5], labels=modes[:5])
    config, road = road_apart(model.config)
    inputs = batch_switching_inputs(model.params, config._replace(road=road), model.normaliser, batch)
    frames = jax.vmap(step_modes_as_frames)(batch.labels[:, :-1])
    got = path_kalman_batch(inputs, frames)
    for e in range(5):
        want = path_kalman(jax.tree_util.tree_map(lambda a, i=e: a[i], inputs), frames[e])
        np.testing.assert_allclose(got.log_likelihood[e], want.log_likelihood, rtol=1e-5)
        np.testing.assert_allclose(got.innovations[e], want.innovations, rtol=1e-4, atol=1e-4)
