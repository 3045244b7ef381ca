"""Small scripted traffic scenes and a ground-truth hybrid driver for the tests of ``hybrid``."""

import jax
import jax.numpy as jnp
import numpy as np

from dynamics import make_state
from hybrid.models.hybrid_model import HybridModel


def scene(n_frames, seed, dt=1 / 60):
    """A lead car in the right lane that slows down, and two faster cars in the left lane.

    Returns ``positions [T, 3, 2]``, ``velocities [T, 3, 2]``, ``present [T, 3]`` (road frame).
    """
    rng = np.random.default_rng(seed)
    t = np.arange(n_frames) * dt
    v0, v1, t_slow = rng.uniform(16, 19), rng.uniform(8, 13), rng.uniform(2, 8)
    lead_speed = np.interp(t, [0, t_slow, t_slow + 4], [v0, v0, v1])
    lead_x = rng.uniform(25, 45) + np.concatenate([[0], np.cumsum(lead_speed[:-1]) * dt])
    positions = np.zeros((n_frames, 3, 2))
    velocities = np.zeros((n_frames, 3, 2))
    positions[:, 0, 0], positions[:, 0, 1], velocities[:, 0, 0] = lead_x, 1.85, lead_speed
    for i in (1, 2):
        speed, x0 = rng.uniform(20, 26), rng.uniform(-150, -20)
        positions[:, i, 0], positions[:, i, 1], velocities[:, i, 0] = x0 + speed * t, 5.55, speed
    return positions, velocities, np.ones((n_frames, 3), bool)


def true_model(**kwargs):
    """A driver whose guard reads raw features: prepare when the lead's time headway (paper TTC) is short,
    change when nobody is close behind in the other lane, keep again once past the lane line."""
    model = HybridModel(**kwargs)
    names = model.config.spec.names
    g = model.params.guard
    bias = np.asarray(g.bias).copy()
    weights = np.zeros(g.weights.shape, np.float32)
    bias[0, 1], weights[0, 1, names.index("lead_TTC")] = 2.0, -2.0
    bias[1, 2], weights[1, 2, names.index("other_behind_dx")] = -9.0, -0.3
    bias[2, 0], weights[2, 0, names.index("ego_heading")] = -4.0, -300.0
    model.params = model.params._replace(guard=g._replace(bias=jnp.asarray(bias), weights=jnp.asarray(weights)))
    return model


def simulate_episodes(model, n_episodes, n_frames, seed=0):
    """``(states [E, T, 8], modes [E, T], positions, velocities, present)`` sampled from ``model``."""
    scenes = [scene(n_frames, seed * 1000 + e) for e in range(n_episodes)]
    positions = np.stack([s[0] for s in scenes]).astype(np.float32)
    velocities = np.stack([s[1] for s in scenes]).astype(np.float32)
    present = np.stack([s[2] for s in scenes])
    x0 = np.stack([np.asarray(make_state(py=1.85, vx=float(velocities[e, 0, 0, 0]))) for e in range(n_episodes)])
    keys = jax.random.split(jax.random.key(seed), n_episodes)
    roll = model.sample(keys, x0, np.zeros(n_episodes, np.int32), positions, velocities, present)
    return np.asarray(roll.states), np.asarray(roll.modes), positions, velocities, present
