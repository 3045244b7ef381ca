"""Roll out the hybrid model itself: modes drawn from the guard, motion from the mode dynamics.

Given the neighbours' trajectories, each step computes the features and the traffic context from the current
ego state, moves the ego car with the current mode's closed loop plus Gaussian noise ``Sigma_q`` on the
observed components, and draws the next mode from the guard with ``jax.random.categorical``.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from dynamics.params import VehicleParams
from hybrid.core.environment import environment
from hybrid.core.features import Normaliser, features
from hybrid.core.guards import guard_log_probs
from hybrid.core.joint import HybridConfig, HybridParams
from hybrid.core.mode_dynamics import mode_step


class Rollout(NamedTuple):
    """A sampled episode: ``states [T, 8]``, ``modes [T]`` (mode at each frame), ``features [T, F]`` (raw)."""

    states: jnp.ndarray
    modes: jnp.ndarray
    features: jnp.ndarray


def sample_rollout(
    key,
    params: HybridParams,
    config: HybridConfig,
    vehicle: VehicleParams,
    normaliser: Normaliser,
    initial_state,
    initial_mode,
    positions,
    velocities,
    present,
) -> Rollout:
    """One rollout of ``T`` frames for ONE ego car (``vmap`` over keys and episodes).

    Args:
        key: PRNG key.
        initial_state: ``[8]``; initial_mode: int.
        positions, velocities: ``[T, M, 2]`` neighbour trajectories in the road frame; present: ``[T, M]``.
    """
    obs = jnp.asarray(config.observed)
    base = jnp.asarray(config.graph.base_modes, dtype=jnp.int32)
    allowed = config.graph.allowed
    positions = jnp.where(present[..., None], positions, 0.0)
    velocities = jnp.where(present[..., None], velocities, 0.0)

    def body(carry, inputs):
        x, q, key = carry
        pos, vel, pres = inputs
        key, k_noise, k_mode = jax.random.split(key, 3)
        raw = features(x, pos, vel, pres, config.road, config.spec)
        ctx = environment(x, pos, vel, pres, config.road, config.spec)
        mean = mode_step(base[q], x, ctx, params.dynamics, vehicle, config.road, config.dt)
        std = jnp.exp(params.dynamics.log_noise_std[q])
        noise = std * jax.random.normal(k_noise, std.shape, dtype=x.dtype)
        x_next = mean.at[obs].add(noise)
        q_next = jax.random.categorical(k_mode, guard_log_probs(params.guard, normaliser(raw), allowed)[q])
        return (x_next, q_next.astype(jnp.int32), key), (x, q, raw)

    init = (jnp.asarray(initial_state), jnp.asarray(initial_mode, dtype=jnp.int32), key)
    _, (states, modes, raw) = jax.lax.scan(body, init, (positions, velocities, present))
    return Rollout(states, modes, raw)
