"""Kim's smoother of a switching linear-Gaussian system, run backward over an IMM or GPB2 filter's output.

With filtered mode probabilities ``p(q_t | y_{0:t})`` and mode-conditioned filtered Gaussians
``N(m_t(i), P_t(i))`` (`estimation.imm.IMMResult`), each step back treats the future measurements as
independent of ``q_t`` given ``q_{t+1}`` (Kim, 1994):

    p(q_t = i, q_{t+1} = j | y_{0:T-1}) = p(q_{t+1} = j | y_{0:T-1}) p(q_t = i | y_{0:t}) Pi_t[i, j]
                                          / p(q_{t+1} = j | y_{0:t}),

and smooths each pair with a Rauch-Tung-Striebel step from ``m_t(i)`` through mode ``j``'s model, then merges
over ``j`` by moment matching. The mode probabilities are exact where the filter was and the future measurements
do carry no information on ``q_t`` beyond ``q_{t+1}`` (for example a hidden Markov model with Gaussian
emissions). Log space for the mode probabilities; written for one sequence, batch with ``jax.vmap``.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from estimation import _linalg
from estimation import _validation as v
from estimation.hmm import logsumexp
from estimation.imm import IMMParams, IMMResult, _moment_match, per_step, validate_imm_params
from estimation.kalman import predict, symmetrize


class SwitchingSmootherResult(NamedTuple):
    """Output of `kim_smoother` for one sequence.

    Attributes:
        mode_probs: ``[T, K]`` ``p(q_t | y_{0:T-1})``.
        means: ``[T, D]`` combined smoothed state mean.
        covs: ``[T, D, D]`` combined smoothed state covariance.
        mode_means: ``[T, K, D]`` mode-conditioned smoothed means.
        mode_covs: ``[T, K, D, D]`` mode-conditioned smoothed covariances.
    """

    mode_probs: jax.Array
    means: jax.Array
    covs: jax.Array
    mode_means: jax.Array
    mode_covs: jax.Array


def _rts_pair(params: IMMParams, mean, cov, offset, next_mean, next_cov):
    """Smoothed ``[K, D]``, ``[K, D, D]`` of one filtered Gaussian ``N(mean [D], cov [D, D])`` at ``t`` through
    each mode ``j``'s model, given the modes' smoothed ``next_mean [K, D]``, ``next_cov [K, D, D]`` at ``t + 1``."""

    def through(f, q, b, smoothed_mean, smoothed_cov):
        prior_mean, prior_cov = predict(mean, cov, f, q)
        gain = _linalg.cho_solve(_linalg.cholesky(prior_cov), _linalg.matmul(f, cov)).T
        new_mean = mean + _linalg.matvec(gain, smoothed_mean - prior_mean - b)
        new_cov = cov + _linalg.sandwich(gain, smoothed_cov - prior_cov)
        return new_mean, symmetrize(new_cov)

    return jax.vmap(through)(params.transition_matrices, params.transition_covs, offset, next_mean, next_cov)


def _mode_step(log_now, log_next, log_transition):
    """``(log p(q_t = i, q_{t+1} = j | y) [K, K], log p(q_t | y) [K])`` from the filtered ``log p(q_t | y_{0:t})``
    and the smoothed ``log p(q_{t+1} | y)`` (module docstring)."""
    log_joint = log_now[:, None] + log_transition
    log_predicted = logsumexp(log_joint, axis=0)
    # A mode the filter gave no probability at t + 1 has none smoothed either: its term is 0.
    log_ratio = jnp.where(jnp.isfinite(log_predicted), log_next - log_predicted, -jnp.inf)
    log_pair = log_joint + log_ratio[None, :]
    return log_pair, logsumexp(log_pair, axis=1)


@jax.jit
def _kim_mode_probabilities(log_transition_matrices, mode_probs):
    log_filtered = jnp.log(mode_probs)

    def step(log_next, inputs):
        log_now, log_transition = inputs
        _, log_smoothed = _mode_step(log_now, log_next, log_transition)
        return log_smoothed, log_smoothed

    _, log_probs = jax.lax.scan(step, log_filtered[-1], (log_filtered[:-1], log_transition_matrices), reverse=True)
    return jnp.exp(jnp.concatenate([log_probs, log_filtered[-1:]], axis=0))


def kim_mode_probabilities(log_transition_matrices, mode_probs) -> jax.Array:
    """``[T, K]`` Kim's smoothed mode probabilities ``p(q_t | y_{0:T-1})`` alone: `kim_smoother`'s ``mode_probs``
    without its Rauch-Tung-Striebel steps, which the mode probabilities do not depend on (the recursion needs only
    the filtered probabilities and the transitions). For the mode posterior of long batches, at the cost of a
    discrete backward pass.

    Args:
        log_transition_matrices: ``[T-1, K, K]`` (or one ``[K, K]``), as given to the filter.
        mode_probs: ``[T, K]`` the filter's ``p(q_t | y_{0:t})`` (`estimation.imm.IMMResult.mode_probs`).
    """
    probs = v.as_float_array("mode_probs", mode_probs, ndim=2)
    steps, k = probs.shape
    log_trans = per_step("log_transition_matrices", log_transition_matrices, steps - 1, (k, k))
    v.check_log_probabilities("log_transition_matrices", log_trans)
    return _kim_mode_probabilities(log_trans.astype(probs.dtype), probs)


@jax.jit
def _kim_smoother(params: IMMParams, log_transition_matrices, filtered: IMMResult, offsets) -> SwitchingSmootherResult:
    log_filtered = jnp.log(filtered.mode_probs)

    def step(carry, inputs):
        log_next, next_means, next_covs = carry
        log_now, means, covs, log_transition, offset = inputs
        log_pair, log_smoothed = _mode_step(log_now, log_next, log_transition)
        pair_means, pair_covs = jax.vmap(_rts_pair, in_axes=(None, 0, 0, None, None, None))(
            params, means, covs, offset, next_means, next_covs)
        reachable = jnp.isfinite(log_smoothed)
        # Row i holds p(q_{t+1} = j | q_t = i, y_{0:T-1}); a mode without probability keeps uniform weights.
        weights = jnp.exp(log_pair - jnp.where(reachable, log_smoothed, 0.0)[:, None])
        weights = jnp.where(reachable[:, None], weights, 1.0 / log_pair.shape[1])
        new_means, new_covs = jax.vmap(_moment_match)(weights, pair_means, pair_covs)
        return (log_smoothed, new_means, new_covs), (log_smoothed, new_means, new_covs)

    last = (log_filtered[-1], filtered.mode_means[-1], filtered.mode_covs[-1])
    _, (log_probs, means, covs) = jax.lax.scan(
        step, last,
        (log_filtered[:-1], filtered.mode_means[:-1], filtered.mode_covs[:-1], log_transition_matrices, offsets),
        reverse=True)
    probs = jnp.exp(jnp.concatenate([log_probs, last[0][None]], axis=0))
    means = jnp.concatenate([means, last[1][None]], axis=0)
    covs = jnp.concatenate([covs, last[2][None]], axis=0)
    combined_means, combined_covs = jax.vmap(_moment_match)(probs, means, covs)
    return SwitchingSmootherResult(probs, combined_means, combined_covs, means, covs)


def kim_smoother(params: IMMParams, log_transition_matrices, filtered: IMMResult,
                 offsets=None) -> SwitchingSmootherResult:
    """Kim's smoother of one sequence from the output of `imm_filter` or `gpb2_filter` on the same inputs.

    Args:
        params: the `IMMParams` the filter ran with (``K`` modes, state ``D``).
        log_transition_matrices: ``[T-1, K, K]`` (or one ``[K, K]``), as given to the filter.
        filtered: the filter's `IMMResult` (``mode_probs [T, K]``, ``mode_means [T, K, D]``, ``mode_covs``).
        offsets: optional ``[T-1, K, D]`` (or one ``[K, D]``) inputs, as given to the filter.

    Returns:
        `SwitchingSmootherResult`.
    """
    params = validate_imm_params(params)
    if not isinstance(filtered, IMMResult):
        raise TypeError(f"filtered: expected the IMMResult of imm_filter or gpb2_filter, got {type(filtered).__name__}")
    k, d = params.initial_means.shape
    dtype = params.initial_means.dtype
    probs = v.as_float_array("filtered.mode_probs", filtered.mode_probs, ndim=2)
    steps = probs.shape[0]
    v.check_shape("filtered.mode_probs", probs, (steps, k))
    v.check_shape("filtered.mode_means", filtered.mode_means, (steps, k, d))
    v.check_shape("filtered.mode_covs", filtered.mode_covs, (steps, k, d, d))
    log_trans = per_step("log_transition_matrices", log_transition_matrices, steps - 1, (k, k))
    v.check_log_probabilities("log_transition_matrices", log_trans)
    offsets = per_step("offsets", jnp.zeros((k, d), dtype) if offsets is None else offsets, steps - 1, (k, d))
    return _kim_smoother(params, log_trans.astype(dtype), filtered._replace(mode_probs=probs.astype(dtype)),
                         offsets.astype(dtype))
