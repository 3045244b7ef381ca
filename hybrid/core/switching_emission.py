"""The switching state-space emission: each mode's motion a latent linear-Gaussian state seen through noise.

Where the one-step emission (`hybrid.core.mode_dynamics`) scores each step's residual on the observed state as
independent noise, this emission treats the measured lateral position and velocity ``y_t = [y, v_y]`` (road
frame, from the ego state) as noisy observations of the latent ``[y, v_y, a_d]`` of
`hybrid.core.lateral_motion`: a damped pull toward each mode's target lateral position, driven by an
Ornstein-Uhlenbeck driver acceleration that carries the correlation of the driver's input over time, and white
noise on the velocity that takes up short bursts of acceleration (a steering step when a mode switches). The mode
targets are those of the one-step emission (`hybrid.core.mode_dynamics.lateral_target`: the lane centre, the
centre shifted by ``prepare_offset``, the new lane); the parameters are continuous-time rates, time constants
and spectral densities, discretised exactly for the episode's ``dt``.

Indexing. The filters' frame ``t`` carries the mode that drove the step ``x_{t-1} -> x_t`` (``q_{t-1}`` of
`hybrid.core.joint`); frame 0 carries a placeholder whose row of the first transition matrix is the initial
mode distribution. Results are returned on the ``T - 1`` steps, as the one-step emission's.

Inference: the IMM filter with the guard's per-step transition matrices (causal), Kim's smoother of the mode
probabilities (offline; `estimation.kim_mode_probabilities`, without the smoothed states) and
Viterbi over the IMM's per-mode predictive log likelihoods (an approximate most probable mode path). With
labels the mode path is known and the likelihood is the exact Kalman filter's along it (`path_kalman`).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from dynamics.controllers import DrivingContext
from dynamics.road import Road
from dynamics.state import PY, world_observation
from estimation import IMMParams, hmm_viterbi, imm_filter, kim_mode_probabilities
from estimation.imm_batch import imm_filter_batch_unchecked, mode_path_kalman_batch
from estimation.kalman import masked_update, predict
from hybrid.core.lateral_motion import (
    STATE_SIZE,
    LateralMotionParams,
    default_lateral_motion_params,
    stationary_driver_accel_var,
    switching_lateral_model,
)
from hybrid.core.mode_dynamics import ModeDynamicsParams, lateral_target

INITIAL_POSITION_STD = 0.5
"""Prior standard deviation [m] of the latent lateral position at the first frame, about its measurement."""
INITIAL_VELOCITY_STD = 0.5
"""Prior standard deviation [m/s] of the latent lateral velocity at the first frame, about its measurement."""


class SwitchingInputs(NamedTuple):
    """One episode's switching linear-Gaussian filter inputs (frame ``t`` carries the mode of step ``t-1 -> t``).

    Attributes:
        params: `estimation.IMMParams` of the ``K`` modes over ``[y, v_y, a_d]``.
        log_transition_matrices: ``[T-1, K, K]``: the initial mode distribution in every row of the first, then
            the guard's matrices at the features of frames ``0 .. T-3``.
        measurements: ``[T, 2]`` measured ``[y, v_y]`` [m, m/s].
        observed: ``[T]`` False for the padded frames (step weight 0).
        offsets: ``[T-1, K, 3]`` each mode's state offset on each step (its target held over the step).
    """

    params: IMMParams
    log_transition_matrices: jax.Array
    measurements: jax.Array
    observed: jax.Array
    offsets: jax.Array


def default_log_motion(base_modes, dtype=None) -> LateralMotionParams:
    """Logarithms of `hybrid.core.lateral_motion.default_lateral_motion_params`, one entry per graph mode (each
    taking its base mode's values): the unconstrained parameters a fit learns."""
    dtype = dtype or jnp.result_type(float)
    defaults = default_lateral_motion_params(dtype)
    index = jnp.asarray([int(b) for b in base_modes])
    return LateralMotionParams(*(jnp.log(a if a.ndim == 0 else a[index]) for a in defaults))


def motion_params(log_motion: LateralMotionParams) -> LateralMotionParams:
    """The continuous-time parameters from their logarithms."""
    return LateralMotionParams(*(jnp.exp(a) for a in log_motion))


def lateral_measurements(ego_states) -> jax.Array:
    """``[T, 2]`` lateral position [m] and road-frame lateral velocity [m/s] of ``[T, 8]`` ego states."""
    return jnp.stack([ego_states[:, PY], world_observation(ego_states)[:, 3]], axis=-1)


def mode_targets(ego_states, contexts: DrivingContext, dynamics: ModeDynamicsParams, road: Road,
                 base_modes: tuple) -> jax.Array:
    """``[T, K]`` target lateral position [m] of each graph mode at each frame."""

    def at(x, c):
        return jnp.stack([lateral_target(int(b), x, c, dynamics, road) for b in base_modes])

    return jax.vmap(at)(ego_states, contexts)


def switching_inputs(log_init, log_guard, log_motion: LateralMotionParams, dynamics: ModeDynamicsParams,
                     ego_states, contexts: DrivingContext, weights, road: Road, base_modes: tuple,
                     dt: float) -> SwitchingInputs:
    """The filter inputs of one episode.

    Args:
        log_init: ``[K]`` log initial mode distribution (of the mode of the first step).
        log_guard: ``[T-2, K, K]`` guard log transition matrices (``hybrid.core.guards``) at frames ``0 .. T-3``.
        log_motion: logarithms of the ``K`` modes' `LateralMotionParams`.
        dynamics: the mode dynamics parameters (their ``prepare_offset`` places PREPARE's target).
        ego_states: ``[T, 8]``; contexts: ``DrivingContext`` of ``[T]`` fields; weights: ``[T-1]`` step weights.
        dt: sample time [s].
    """
    targets = mode_targets(ego_states, contexts, dynamics, road, base_modes)
    measurements = lateral_measurements(ego_states)
    params = motion_params(log_motion)
    dtype = measurements.dtype
    initial_mean = jnp.zeros((STATE_SIZE,), dtype).at[:2].set(measurements[0])
    initial_std = jnp.stack([jnp.asarray(INITIAL_POSITION_STD, dtype), jnp.asarray(INITIAL_VELOCITY_STD, dtype),
                             jnp.sqrt(jnp.mean(stationary_driver_accel_var(params)))])
    k = log_init.shape[0]
    model = switching_lateral_model(params, targets, dt, jnp.full((k,), -jnp.log(k), dtype), initial_mean,
                                    initial_std)
    first = jnp.broadcast_to(log_init, (1, k, k))
    observed = jnp.concatenate([jnp.ones((1,), bool), weights > 0])
    return SwitchingInputs(model.params, jnp.concatenate([first, log_guard], axis=0), measurements, observed,
                           model.offsets)


def _frame_mask(inputs: SwitchingInputs):
    return jnp.broadcast_to(inputs.observed[:, None], inputs.measurements.shape)


def switching_filter(inputs: SwitchingInputs, mode_log_evidence=None):
    """The IMM filter of one episode (`estimation.imm_filter`); ``mode_log_evidence [T, K]`` optional."""
    return imm_filter(inputs.params, inputs.log_transition_matrices, inputs.measurements, _frame_mask(inputs),
                      inputs.offsets, mode_log_evidence)


class SwitchingPosterior(NamedTuple):
    """``[T-1, K]`` filtered and smoothed mode probabilities of the steps, the ``[T-1]`` path and
    ``log p(y | z)`` (the IMM's)."""

    filtered: jax.Array
    smoothed: jax.Array
    viterbi: jax.Array
    marginal_log_likelihood: jax.Array


def switching_filter_batch(inputs: SwitchingInputs, mode_log_evidence=None):
    """`switching_filter` of a batch of episodes (``inputs`` with a leading ``[E]`` on every leaf, as
    ``jax.vmap(switching_inputs)`` returns them) in one `estimation.imm_batch` filter; ``mode_log_evidence``
    optional ``[E, T, K]``. Batch a few dozen episodes at a time (`hybrid.core.batching.map_chunks`)."""
    evidence = (jnp.zeros(inputs.measurements.shape[:2] + inputs.offsets.shape[-2:-1], inputs.measurements.dtype)
                if mode_log_evidence is None else mode_log_evidence)
    return imm_filter_batch_unchecked(inputs.params, inputs.log_transition_matrices, inputs.measurements,
                                      jax.vmap(_frame_mask)(inputs), inputs.offsets, evidence)


def switching_posterior(inputs: SwitchingInputs) -> SwitchingPosterior:
    """IMM filter, Kim's smoother and the approximate Viterbi path of one episode, on its ``T - 1`` steps."""
    return _posterior_from_filter(inputs, switching_filter(inputs))


def switching_posterior_batch(inputs: SwitchingInputs) -> SwitchingPosterior:
    """`switching_posterior` of a batch of episodes (``inputs`` as for `switching_filter_batch`), fields with a
    leading ``[E]``."""
    return jax.vmap(_posterior_from_filter)(inputs, switching_filter_batch(inputs))


def _posterior_from_filter(inputs: SwitchingInputs, filtered) -> SwitchingPosterior:
    smoothed = kim_mode_probabilities(inputs.log_transition_matrices, filtered.mode_probs)
    k = inputs.log_transition_matrices.shape[-1]
    uniform = jnp.full((k,), -jnp.log(k), filtered.mode_probs.dtype)
    path = hmm_viterbi(uniform, inputs.log_transition_matrices, filtered.mode_log_likelihoods).path

    def probabilities(p):  # exp of a log probability may round past 1 by an ulp
        return jnp.clip(p[1:], 0.0, 1.0)

    return SwitchingPosterior(probabilities(filtered.mode_probs), probabilities(smoothed), path[1:],
                              filtered.log_likelihood)


class PathKalman(NamedTuple):
    """The Kalman filter along a known mode path.

    Attributes:
        log_likelihood: ``log p(y_{0:T-1} | path)``.
        innovations: ``[T, 2]`` innovations whitened by the Cholesky factor of their covariance (standard normal
            and independent over time when the model is right; 0 where nothing is observed).
    """

    log_likelihood: jax.Array
    innovations: jax.Array


def path_kalman(inputs: SwitchingInputs, frame_modes) -> PathKalman:
    """Exact Kalman filter of one episode whose frame ``t`` (``t >= 1``) moved under mode ``frame_modes[t]``
    (``[T]`` ints; entry 0 is not used)."""
    p = inputs.params
    h, r = p.emission_matrices[0], p.emission_covs[0]
    mask = _frame_mask(inputs)

    def whitened(mean, cov, y, observed):
        innovation = jnp.where(observed, y - h @ mean, 0.0)
        s = h @ cov @ h.T + r
        return jax.scipy.linalg.solve_triangular(jnp.linalg.cholesky(s), innovation, lower=True)

    mean_0, cov_0 = p.initial_means[0], p.initial_covs[0]
    white_0 = whitened(mean_0, cov_0, inputs.measurements[0], mask[0])
    mean, cov, _, _, log_lik_0 = masked_update(mean_0, cov_0, h, r, inputs.measurements[0], mask[0])

    def step(carry, xs):
        mean, cov, total = carry
        q, offset, y, observed = xs
        prior_mean, prior_cov = predict(mean, cov, p.transition_matrices[q], p.transition_covs[q])
        prior_mean = prior_mean + offset[q]
        white = whitened(prior_mean, prior_cov, y, observed)
        mean, cov, _, _, log_lik = masked_update(prior_mean, prior_cov, h, r, y, observed)
        return (mean, cov, total + log_lik), white

    (_, _, total), white = jax.lax.scan(step, (mean, cov, log_lik_0),
                                        (frame_modes[1:], inputs.offsets, inputs.measurements[1:], mask[1:]))
    return PathKalman(total, jnp.concatenate([white_0[None], white], axis=0))


def path_kalman_batch(inputs: SwitchingInputs, frame_modes) -> PathKalman:
    """`path_kalman` of a batch of episodes in one batch-minor scan (`estimation.imm_batch.mode_path_kalman_batch`):
    ``inputs`` with a leading ``[E]`` on every leaf, ``frame_modes [E, T]``; fields with a leading ``[E]``."""
    result = mode_path_kalman_batch(inputs.params, frame_modes, inputs.measurements, jax.vmap(_frame_mask)(inputs),
                                    inputs.offsets)
    return PathKalman(result.log_likelihood, result.innovations)


__all__ = [
    "INITIAL_POSITION_STD",
    "INITIAL_VELOCITY_STD",
    "PathKalman",
    "SwitchingInputs",
    "SwitchingPosterior",
    "default_log_motion",
    "lateral_measurements",
    "mode_targets",
    "motion_params",
    "path_kalman",
    "path_kalman_batch",
    "switching_filter",
    "switching_filter_batch",
    "switching_inputs",
    "switching_posterior",
    "switching_posterior_batch",
]
