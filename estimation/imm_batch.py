"""The IMM filter of many sequences at once, with the sequences along the last (minor) axis of every array.

`estimation.imm.imm_filter` is written for one sequence and batched with `jax.vmap`, which leaves the batch as the
leading axis and each step's work as many operations on 2x2 and 3x3 blocks. Here every quantity of a step carries
the batch last (``means [K, D, B]``, ``covs [K, D, D, B]``), products of the small matrices are written as
broadcast-multiply-sums over their leading axes and the factorisations are unrolled, so each operation of a step
is one fused loop over a contiguous batch that XLA:CPU vectorises. Same recursion, same results (to float
rounding) as `imm_filter` on each sequence, several times faster on a CPU for a few dozen sequences; on XLA:CPU the
scan over steps is fastest while a step's state stays small, so batch at most about 50 sequences per call
(`hybrid.core.batching` loops over larger batches in chunks).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from estimation import _validation as v
from estimation.hmm import logsumexp
from estimation.imm import IMMParams, IMMResult, validate_switching_inputs

_BASE_NDIM = IMMParams(log_initial_mode_probs=1, initial_means=2, initial_covs=3, transition_matrices=3,
                       transition_covs=3, emission_matrices=3, emission_covs=3)


def _matmul(a, b):
    """``a [N, K, ...] @ b [K, P, ...]`` over the two leading axes, batch axes trailing."""
    return jnp.sum(a[:, :, None] * b[None], axis=1)


def _transpose(a):
    return jnp.swapaxes(a, 0, 1)


def _symmetrize(a):
    return 0.5 * (a + _transpose(a))


def _sandwich(a, p):
    """``a p a^T`` symmetrised, for ``a [N, K, ...]``, ``p [K, K, ...]``."""
    return _symmetrize(_matmul(_matmul(a, p), _transpose(a)))


_sandwich_modes = jax.vmap(_sandwich)
"""`_sandwich` of each mode: ``a [K_modes, N, K, ...]``, ``p [K_modes, K, K, ...]``."""


def _cholesky(matrix):
    """Lower Cholesky factor of ``matrix [N, N, ...]`` (small ``N``, unrolled), batch axes trailing."""
    n = matrix.shape[0]
    factor = [[None] * n for _ in range(n)]
    for j in range(n):
        root = jnp.sqrt(matrix[j, j] - sum((factor[j][k] ** 2 for k in range(j)), 0.0))
        factor[j][j] = root
        for i in range(j + 1, n):
            factor[i][j] = (matrix[i, j] - sum((factor[i][k] * factor[j][k] for k in range(j)), 0.0)) / root
    zero = jnp.zeros_like(matrix[0, 0])
    return jnp.stack([jnp.stack([factor[i][j] if j <= i else zero for j in range(n)]) for i in range(n)])


def _solve_lower(factor, rhs):
    """``L^{-1} b`` for ``factor [N, N, ...]`` and ``rhs [N, ...]`` (unrolled)."""
    solution = []
    for i in range(factor.shape[0]):
        solution.append((rhs[i] - sum((factor[i, k] * solution[k] for k in range(i)), 0.0)) / factor[i, i])
    return jnp.stack(solution)


def _solve_upper_transposed(factor, rhs):
    """``L^{-T} b`` for ``factor [N, N, ...]`` and ``rhs [N, ...]`` (unrolled)."""
    n = factor.shape[0]
    solution = [None] * n
    for i in reversed(range(n)):
        solution[i] = (rhs[i] - sum((factor[k, i] * solution[k] for k in range(i + 1, n)), 0.0)) / factor[i, i]
    return jnp.stack(solution)


def _normalise(log_weights):
    """``(log_weights - log_norm, log_norm)`` along axis 0, as `estimation.hmm._normalise` per sequence."""
    top = jnp.max(log_weights, axis=0)
    top = jax.lax.stop_gradient(jnp.where(jnp.isfinite(top), top, 0.0))
    shifted = log_weights - top[None]
    total = jnp.sum(jnp.exp(shifted), axis=0)
    positive = total > 0
    remainder = jnp.where(positive, jnp.log(jnp.where(positive, total, 1.0)), -jnp.inf)
    return shifted - jnp.where(positive, remainder, 0.0)[None], top + remainder


def _moment_match(weights, means, covs):
    """Mixtures ``sum_i w[i, j] N(means_i, covs_i)`` per column ``j``: ``weights [K, J, B]``, ``means [K, D, B]``,
    ``covs [K, D, D, B]`` -> ``[J, D, B]``, ``[J, D, D, B]``."""
    mean = jnp.sum(weights[:, :, None] * means[:, None], axis=0)
    spread = means[:, None] - mean[None]
    outer = spread[:, :, :, None] * spread[:, :, None, :]
    cov = jnp.sum(weights[:, :, None, None] * (covs[:, None] + outer), axis=0)
    return mean, 0.5 * (cov + jnp.swapaxes(cov, 1, 2))


def _update(means, covs, emission_matrices, emission_covs, measurement, observed):
    """`estimation.kalman.masked_update` of every mode of every sequence: ``means [K, D, B]``, ``covs [K, D, D, B]``,
    ``emission_matrices [K, M, D, B]``, ``emission_covs [K, M, M, B]``, ``measurement``, ``observed [M, B]``."""
    dtype = means.dtype
    weight = observed.astype(dtype)
    m = weight.shape[0]
    pair = weight[:, None] * weight[None, :]
    identity = jnp.eye(m, dtype=dtype).reshape(m, m, *(1,) * (weight.ndim - 1))
    emission_covs = _symmetrize_modes(emission_covs) * pair[None] + identity[None] * (1.0 - weight)[None, :, None]
    safe = jnp.where(observed, measurement, 0.0).astype(dtype)
    h, ht = emission_matrices, jnp.swapaxes(emission_matrices, 1, 2)
    innovation = weight[None] * (safe[None] - jnp.sum(h * means[:, None], axis=2))
    cov_ht = jax.vmap(_matmul)(covs, ht) * weight[None, None]
    s = _sandwich_modes(h, covs) * pair[None] + emission_covs
    chol = jax.vmap(_cholesky)(s)
    gain = jax.vmap(lambda c, b: _transpose(_solve_upper_transposed(c, _solve_lower(c, b))))(chol, _transpose_modes(
        cov_ht))
    new_means = means + jnp.sum(gain * innovation[:, None], axis=2)
    d = means.shape[1]
    eye_d = jnp.eye(d, dtype=dtype).reshape(d, d, *(1,) * (weight.ndim - 1))
    i_kh = eye_d[None] - jax.vmap(_matmul)(gain, h)
    new_covs = _sandwich_modes(i_kh, covs) + _sandwich_modes(gain, emission_covs)
    whitened = jax.vmap(_solve_lower)(chol, innovation)
    half_log_det = sum(jnp.log(chol[:, i, i]) for i in range(m))
    log_liks = -0.5 * jnp.sum(whitened**2, axis=1) - half_log_det - 0.5 * jnp.sum(weight, 0) * math.log(2.0 * math.pi)
    return new_means, new_covs, log_liks


def _recomputed(step):
    """``step`` of a scan, whose gradient recomputes the step's intermediates from its inputs instead of storing
    them for every step: the same values and gradients, and on a CPU the reverse pass of these small-matrix steps
    runs about twice as fast as over the stored intermediates (`benchmarks/RESULTS.md`)."""
    return jax.checkpoint(step, prevent_cse=False)


def _symmetrize_modes(a):
    return 0.5 * (a + jnp.swapaxes(a, 1, 2))


def _transpose_modes(a):
    return jnp.swapaxes(a, 1, 2)


def _step(params, log_mode_probs, means, covs, log_transition, measurement, observed, offset, evidence):
    """One step of `estimation.imm.imm_step` for every sequence (batch last)."""
    log_joint = log_mode_probs[:, None] + log_transition
    log_predicted = logsumexp(log_joint, axis=0)
    reachable = jnp.isfinite(log_predicted)
    mixing = jnp.exp(log_joint - jnp.where(reachable, log_predicted, 0.0)[None])
    mixing = jnp.where(reachable[None], mixing, jnp.exp(log_mode_probs)[:, None])
    mixed_means, mixed_covs = _moment_match(mixing, means, covs)
    f, q = params.transition_matrices, params.transition_covs
    prior_means = jnp.sum(f * mixed_means[:, None], axis=2) + offset
    prior_covs = _sandwich_modes(f, mixed_covs) + _symmetrize_modes(q)
    new_means, new_covs, log_liks = _update(prior_means, prior_covs, params.emission_matrices, params.emission_covs,
                                            measurement, observed)
    log_liks = log_liks + evidence
    new_probs, log_norm = _normalise(log_predicted + log_liks)
    return new_probs, new_means, new_covs, log_norm, log_liks


@jax.jit
def _imm_filter_batch(params: IMMParams, log_transition_matrices, measurements, observed, offsets,
                      evidence) -> IMMResult:
    params = IMMParams(*(jnp.moveaxis(a, 0, -1) for a in params))
    log_trans = jnp.moveaxis(log_transition_matrices, 0, -1)  # [T-1, K, K, B]
    y, obs = jnp.moveaxis(measurements, 0, -1), jnp.moveaxis(observed, 0, -1)  # [T, M, B]
    offsets, evidence = jnp.moveaxis(offsets, 0, -1), jnp.moveaxis(evidence, 0, -1)
    means_0, covs_0, log_liks_0 = _update(params.initial_means, params.initial_covs, params.emission_matrices,
                                          params.emission_covs, y[0], obs[0])
    log_liks_0 = log_liks_0 + evidence[0]
    log_probs_0, log_norm_0 = _normalise(params.log_initial_mode_probs + log_liks_0)

    @_recomputed
    def body(carry, inputs):
        log_mode_probs, means, covs, total = carry
        new_probs, new_means, new_covs, log_norm, log_liks = _step(params, log_mode_probs, means, covs, *inputs)
        return (new_probs, new_means, new_covs, total + log_norm), (new_probs, new_means, new_covs, log_liks)

    (_, _, _, total), (probs, means, covs, log_liks) = jax.lax.scan(
        body, (log_probs_0, means_0, covs_0, log_norm_0), (log_trans, y[1:], obs[1:], offsets, evidence[1:]))
    probs = jnp.exp(jnp.concatenate([log_probs_0[None], probs], axis=0))  # [T, K, B]
    means = jnp.concatenate([means_0[None], means], axis=0)
    covs = jnp.concatenate([covs_0[None], covs], axis=0)
    log_liks = jnp.concatenate([log_liks_0[None], log_liks], axis=0)
    combined_means, combined_covs = jax.vmap(_moment_match)(probs[:, :, None], means, covs)
    back = lambda a: jnp.moveaxis(a, -1, 0)  # noqa: E731
    return IMMResult(total, back(probs), back(combined_means[:, 0]), back(combined_covs[:, 0]), back(means),
                     back(covs), back(log_liks))


class PathKalmanBatch(NamedTuple):
    """Kalman filters of ``B`` sequences along known mode paths (`mode_path_kalman_batch`).

    Attributes:
        log_likelihood: ``[B]`` ``log p(y_{0:T-1} | path)``.
        innovations: ``[B, T, M]`` innovations whitened by the Cholesky factor of their covariance ``H P H^T + R``
            (standard normal and independent over time when the model is right; 0 where nothing is observed).
    """

    log_likelihood: jax.Array
    innovations: jax.Array


def _select(one_hot, stacked):
    """``stacked[q]`` per sequence: ``one_hot [K, B]``, ``stacked [K, ..., B]``."""
    return jnp.sum(one_hot.reshape(one_hot.shape[:1] + (1,) * (stacked.ndim - 2) + one_hot.shape[1:]) * stacked,
                   axis=0)


def _whitened(mean, cov, h, r, y, observed):
    """``L^{-1} (y - H m)`` (0 where unobserved) with ``L L^T = H P H^T + R``, for ``[D, B]``, ``[D, D, B]``."""
    innovation = jnp.where(observed, y - jnp.sum(h * mean[None], axis=1), 0.0)
    s = _sandwich(h, cov) + r
    return _solve_lower(_cholesky(s), innovation)


@jax.jit
def _mode_path_kalman_batch(params: IMMParams, frame_modes, measurements, observed, offsets) -> PathKalmanBatch:
    params = IMMParams(*(jnp.moveaxis(a, 0, -1) for a in params))
    k = params.log_initial_mode_probs.shape[0]
    one_hot = jnp.moveaxis(jax.nn.one_hot(frame_modes, k, dtype=params.initial_means.dtype), 0, -1)  # [T, K, B]
    y, obs = jnp.moveaxis(measurements, 0, -1), jnp.moveaxis(observed, 0, -1)
    offsets = jnp.moveaxis(offsets, 0, -1)

    def conditioned(q, mean, cov, y_t, obs_t):
        h, r = _select(q, params.emission_matrices), _select(q, params.emission_covs)
        white = _whitened(mean, cov, h, r, y_t, obs_t)
        new_mean, new_cov, log_lik = _update(mean[None], cov[None], h[None], r[None], y_t, obs_t)
        return new_mean[0], new_cov[0], log_lik[0], white

    mean, cov, total, white_0 = conditioned(one_hot[0], _select(one_hot[0], params.initial_means),
                                            _select(one_hot[0], params.initial_covs), y[0], obs[0])

    @_recomputed
    def step(carry, inputs):
        mean, cov, total = carry
        q, offset, y_t, obs_t = inputs
        f = _select(q, params.transition_matrices)
        prior_mean = jnp.sum(f * mean[None], axis=1) + _select(q, offset)
        prior_cov = _sandwich(f, cov) + _symmetrize(_select(q, params.transition_covs))
        mean, cov, log_lik, white = conditioned(q, prior_mean, prior_cov, y_t, obs_t)
        return (mean, cov, total + log_lik), white

    (_, _, total), white = jax.lax.scan(step, (mean, cov, total), (one_hot[1:], offsets, y[1:], obs[1:]))
    white = jnp.concatenate([white_0[None], white], axis=0)  # [T, M, B]
    return PathKalmanBatch(total, jnp.moveaxis(white, -1, 0))


def mode_path_kalman_batch(params: IMMParams, frame_modes, measurements, observed, offsets) -> PathKalmanBatch:
    """Exact Kalman filters of ``B`` sequences, each moving along its own known mode path, in one batch-minor
    scan (module docstring): sequence ``b``'s frame ``t >= 1`` moved under mode ``frame_modes[b, t]`` (its model
    and ``offsets[b, t - 1]``) and was measured through that mode's emission; frame 0 starts from mode
    ``frame_modes[b, 0]``'s prior. Unchecked (for use inside ``jit``): ``params`` leaves with a leading ``[B]``,
    ``frame_modes [B, T]`` ints, ``measurements [B, T, M]``, ``observed [B, T, M]`` boolean, ``offsets
    [B, T-1, K, D]``."""
    return _mode_path_kalman_batch(params, frame_modes, measurements, observed, offsets)


def imm_filter_batch_unchecked(params: IMMParams, log_transition_matrices, measurements, observed, offsets,
                               evidence) -> IMMResult:
    """`imm_filter_batch` without checks or defaults, for callers inside ``jit`` (every argument complete, with
    the leading batch axis, ``observed`` boolean ``[B, T, M]``)."""
    return _imm_filter_batch(params, log_transition_matrices, measurements, observed, offsets, evidence)


def _batched_params(params: IMMParams, batch: int) -> IMMParams:
    if not isinstance(params, IMMParams):
        raise TypeError(f"params: expected an IMMParams, got {type(params).__name__}")
    leaves = []
    for name, value, base in zip(IMMParams._fields, params, _BASE_NDIM, strict=True):
        array = v.as_float_array(f"params.{name}", value, ndim=(base, base + 1))
        if array.ndim == base:
            array = jnp.broadcast_to(array, (batch, *array.shape))
        elif array.shape[0] != batch:
            raise ValueError(f"params.{name}: expected a leading batch axis of {batch} (or none), got shape "
                             f"{list(array.shape)}")
        leaves.append(array)
    return IMMParams(*leaves)


def imm_filter_batch(params: IMMParams, log_transition_matrices, measurements, mask=None, offsets=None,
                     mode_log_evidence=None) -> IMMResult:
    """IMM filter of ``B`` sequences of equal length ``T`` at once: `estimation.imm.imm_filter` of each (module
    docstring).

    Args:
        params: `IMMParams` with ``K`` modes; each leaf either shared by the sequences or with a leading ``[B]``.
        log_transition_matrices: ``[B, T-1, K, K]`` (or ``[B, K, K]``, the same at every step).
        measurements: ``[B, T, M]``; NaN marks a missing component.
        mask: optional boolean ``[B, T]`` or ``[B, T, M]``; ``False`` is missing.
        offsets: optional ``[B, T-1, K, D]`` (or ``[B, K, D]``) inputs, as in `imm_filter`.
        mode_log_evidence: optional ``[B, T, K]`` (or ``[B, K]``).

    Returns:
        `IMMResult` whose fields carry the leading ``[B]``. Each sequence's inputs are checked as `imm_filter`
        checks them (errors name the sequence).
    """
    y = v.as_float_array("measurements", measurements, ndim=3)
    batch = y.shape[0]
    if batch < 1:
        raise ValueError("measurements: expected at least one sequence, got shape [0, ...]")
    params = _batched_params(params, batch)
    optional = {"mask": mask, "offsets": offsets, "mode_log_evidence": mode_log_evidence}
    for name, value in (("log_transition_matrices", log_transition_matrices), *optional.items()):
        if value is not None and (jnp.ndim(value) < 1 or jnp.shape(value)[0] != batch):
            raise ValueError(f"{name}: expected a leading batch axis of {batch} to match measurements, got shape "
                             f"{list(jnp.shape(value))}")
    checked = []
    for b in range(batch):
        one = jax.tree_util.tree_map(lambda a, i=b: a[i], params)
        try:
            checked.append(validate_switching_inputs(
                one, log_transition_matrices[b], y[b], None if mask is None else mask[b],
                None if offsets is None else offsets[b], None if mode_log_evidence is None else mode_log_evidence[b]))
        except (ValueError, TypeError) as error:
            raise type(error)(f"sequence {b}: {error}") from None
    params = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *(c[0] for c in checked))
    arrays = [jnp.stack(parts) for parts in zip(*(c[1:] for c in checked), strict=True)]
    return _imm_filter_batch(params, *arrays)


__all__ = ["PathKalmanBatch", "imm_filter_batch", "imm_filter_batch_unchecked", "mode_path_kalman_batch"]
