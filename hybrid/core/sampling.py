"""Roll out the hybrid model itself: modes drawn from the guard, motion from the mode dynamics.

``model_step`` is the model's one step, for ONE ego car: from the current ego state and the neighbours it
computes the features and the traffic context, moves the ego car with the current mode's closed loop plus
Gaussian noise ``Sigma_q`` on the observed components, and draws the next mode from the guard with
``jax.random.categorical``. With ``duration_phases > 1`` the step carries the expanded state (mode times phases
plus phase, ``hybrid.core.durations``) and draws the next one from the phase chain. ``sample_rollout`` runs it
along given neighbour trajectories; the simulator (``hybrid.sim.simulator.simulate_model_batch``) runs it on the
ego's tracks of simulated scenes.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from dynamics.params import VehicleParams
from hybrid.core.environment import environment
from hybrid.core.features import Normaliser, features
from hybrid.core.joint import HybridConfig, HybridParams, model_transitions
from hybrid.core.mode_dynamics import mode_step


class Rollout(NamedTuple):
    """A sampled episode: ``states [T, 8]``, ``modes [T]`` (mode at each frame), ``features [T, F]`` (raw)."""

    states: jnp.ndarray
    modes: jnp.ndarray
    features: jnp.ndarray


def model_step(key, params: HybridParams, config: HybridConfig, vehicle: VehicleParams, normaliser: Normaliser, x,
               mode, positions, velocities, present) -> tuple:
    """One step of the model for ONE ego car, from frame k to k + 1.

    Args:
        key: PRNG key of this step; split here into the next step's key, the noise's and the mode draw's.
        x: ``[8]`` ego state at frame k; mode: int, its mode (with ``config.duration_phases = m > 1`` its
            expanded state ``mode * m + phase``, and the next one is returned).
        positions, velocities: ``[M, 2]`` neighbours in the road frame at frame k; present: ``[M]``.

    Returns:
        ``(key for frame k + 1, x_next [8], next mode (int32), raw features z_k [F])``.
    """
    obs = jnp.asarray(config.observed)
    base = jnp.asarray(config.graph.base_modes, dtype=jnp.int32)
    m = config.duration_phases
    state, mode = mode, mode // m
    key, k_noise, k_mode = jax.random.split(key, 3)
    raw = features(x, positions, velocities, present, config.road, config.spec)
    ctx = environment(x, positions, velocities, present, config.road, config.spec)
    mean = mode_step(base[mode], x, ctx, params.dynamics, vehicle, config.road, config.dt)
    std = jnp.exp(params.dynamics.log_noise_std[mode])
    noise = std * jax.random.normal(k_noise, std.shape, dtype=x.dtype)
    x_next = mean.at[obs].add(noise)
    log_p = model_transitions(params, config, normaliser(raw), x)
    next_mode = jax.random.categorical(k_mode, log_p[state])
    return key, x_next, next_mode.astype(jnp.int32), raw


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
    """One rollout of ``T`` frames for ONE ego car (``vmap`` over keys and episodes), ``model_step`` by step.

    Args:
        key: PRNG key.
        initial_state: ``[8]``; initial_mode: int (with phases, the stay starts in the mode's first phase).
        positions, velocities: ``[T, M, 2]`` neighbour trajectories in the road frame; present: ``[T, M]``.
    """
    positions = jnp.where(present[..., None], positions, 0.0)
    velocities = jnp.where(present[..., None], velocities, 0.0)

    def body(carry, inputs):
        x, q, key = carry
        pos, vel, pres = inputs
        key, x_next, q_next, raw = model_step(key, params, config, vehicle, normaliser, x, q, pos, vel, pres)
        return (x_next, q_next, key), (x, q, raw)

    m = config.duration_phases
    init = (jnp.asarray(initial_state), jnp.asarray(initial_mode, dtype=jnp.int32) * m, key)
    _, (states, expanded, raw) = jax.lax.scan(body, init, (positions, velocities, present))
    return Rollout(states, expanded // m, raw)
