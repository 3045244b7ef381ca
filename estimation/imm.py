"""Interacting multiple model (IMM) filter: ``K`` mode-conditioned linear-Gaussian filters of one
state, mixed at each step with a transition matrix the caller supplies per step.

Because the transition matrices are an input ``[T-1, K, K]`` (log probabilities, as in `estimation.hmm`),
a learned guard that depends on features can drive the mixing. Convention, as in
`estimation.kalman`: the initial mode probabilities, means and covariances are the prior of the
first measurement; between consecutive measurements the filter mixes, then predicts with each mode's
model. (filterpy's ``IMMEstimator`` mixes and predicts before the first measurement: to reproduce
it, start from the per-filter ``x``, ``P`` and ``cbar`` after its first ``predict()``.)

Missing measurements (NaN or a mask) are skipped as in `kalman_filter`; a step with nothing observed
leaves the mode probabilities at their prediction. Written for one sequence; batch with ``jax.vmap``, or,
several times faster on a CPU for a few dozen sequences of equal length, with `estimation.imm_batch`.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from estimation import _validation as v
from estimation.hmm import _condition, logsumexp
from estimation.kalman import masked_update, predict


class IMMParams(NamedTuple):
    """Mode-conditioned linear-Gaussian models of one state (``K`` modes, state ``D``, measurement ``M``).

    Attributes:
        log_initial_mode_probs: ``[K]`` log prior probabilities of the modes at the first measurement.
        initial_means: ``[K, D]``.
        initial_covs: ``[K, D, D]``.
        transition_matrices: ``[K, D, D]`` ``F_k``.
        transition_covs: ``[K, D, D]`` ``Q_k``.
        emission_matrices: ``[K, M, D]`` ``H_k``.
        emission_covs: ``[K, M, M]`` ``R_k``.
    """

    log_initial_mode_probs: jax.Array
    initial_means: jax.Array
    initial_covs: jax.Array
    transition_matrices: jax.Array
    transition_covs: jax.Array
    emission_matrices: jax.Array
    emission_covs: jax.Array


class IMMResult(NamedTuple):
    """Output of `imm_filter` for one sequence.

    Attributes:
        log_likelihood: scalar ``log p(y_{0:T-1})`` under the IMM approximation.
        mode_probs: ``[T, K]`` ``p(q_t | y_{0:t})``.
        means: ``[T, D]`` combined (moment-matched) state mean.
        covs: ``[T, D, D]`` combined state covariance.
        mode_means: ``[T, K, D]`` mode-conditioned filtered means.
        mode_covs: ``[T, K, D, D]`` mode-conditioned filtered covariances.
        mode_log_likelihoods: ``[T, K]`` ``log p(y_t, e_t | q_t = k, y_{0:t-1}, e_{0:t-1})``, each mode's
            predictive log likelihood of the measurement (and of the mode evidence ``e_t``, where given) under
            the filter's approximation; 0 where nothing is observed. Fed to `estimation.hmm_viterbi` with the
            transition matrices, it gives an approximate most probable mode path.
    """

    log_likelihood: jax.Array
    mode_probs: jax.Array
    means: jax.Array
    covs: jax.Array
    mode_means: jax.Array
    mode_covs: jax.Array
    mode_log_likelihoods: jax.Array


class IMMState(NamedTuple):
    """Where an online IMM filter stands after a measurement (`imm_start`, `imm_update`).

    Attributes:
        log_mode_probs: ``[K]`` ``log p(q_t | y_{0:t})``.
        mode_means: ``[K, D]`` mode-conditioned filtered means.
        mode_covs: ``[K, D, D]`` mode-conditioned filtered covariances.
        log_likelihood: scalar ``log p(y_{0:t})`` so far.
    """

    log_mode_probs: jax.Array
    mode_means: jax.Array
    mode_covs: jax.Array
    log_likelihood: jax.Array


def _moment_match(weights, means, covs):
    """Mean ``[D]`` and covariance ``[D, D]`` of the mixture ``sum_k w_k N(means_k, covs_k)``."""
    mean = weights @ means
    spread = means - mean
    cov = jnp.einsum("k,kij->ij", weights, covs + spread[:, :, None] * spread[:, None, :])
    return mean, 0.5 * (cov + cov.T)


def _mix(log_mode_probs, log_transition_matrix, means, covs):
    """Log predicted mode probs ``[K]`` and the mixed priors ``[K, D]``, ``[K, K, D]`` of each mode.

    Mixing weights come from log space, so transitions too unlikely for float32 probabilities
    still count.
    """
    log_joint = log_mode_probs[:, None] + log_transition_matrix
    log_predicted = logsumexp(log_joint, axis=0)
    reachable = jnp.isfinite(log_predicted)
    # Column j holds p(q_{t-1} = i | q_t = j); an unreachable mode j (probability 0) mixes with the
    # current probabilities, which keeps its state finite and does not matter to the result.
    mixing = jnp.exp(log_joint - jnp.where(reachable, log_predicted, 0.0)[None, :])
    mixing = jnp.where(reachable[None, :], mixing, jnp.exp(log_mode_probs)[:, None])
    mixed_means, mixed_covs = jax.vmap(_moment_match, in_axes=(1, None, None))(mixing, means, covs)
    return log_predicted, mixed_means, mixed_covs


def _update_modes(params, means, covs, measurement, observed):
    update = jax.vmap(masked_update, in_axes=(0, 0, 0, 0, None, None))
    means, covs, _, _, log_liks = update(means, covs, params.emission_matrices,
                                         params.emission_covs, measurement, observed)
    return means, covs, log_liks


def first_measurement(params: IMMParams, measurement, observed, evidence) -> tuple:
    """``(log_mode_probs [K], means [K, D], covs [K, D, D], log_normaliser, mode_log_likelihoods [K])``: the
    prior conditioned on the first measurement ``[M]`` (``observed [M]``) and mode evidence ``[K]``."""
    means, covs, log_liks = _update_modes(params, params.initial_means, params.initial_covs, measurement, observed)
    log_liks = log_liks + evidence
    log_probs, log_norm = _condition(params.log_initial_mode_probs, log_liks)
    return log_probs, means, covs, log_norm, log_liks


def switching_filter_scan(params: IMMParams, step, log_transition_matrices, measurements, observed,
                          offsets, evidence) -> IMMResult:
    """Condition the prior on the first measurement, then run ``step`` over the others.

    ``step(log_mode_probs [K], means [K, D], covs [K, D, D], log_transition [K, K], measurement [M],
    observed [M], offset [K, D], evidence [K])`` returns the next ``(log_mode_probs, means, covs,
    log_normaliser, mode_log_likelihoods [K])``; the per-step results are stacked into an `IMMResult`.
    ``evidence [T, K]`` is each frame's mode log evidence.
    """
    log_probs_0, means_0, covs_0, log_norm_0, log_liks_0 = first_measurement(params, measurements[0], observed[0],
                                                                            evidence[0])

    def body(carry, inputs):
        log_mode_probs, means, covs, total = carry
        new_probs, new_means, new_covs, log_norm, log_liks = step(log_mode_probs, means, covs, *inputs)
        return (new_probs, new_means, new_covs, total + log_norm), (new_probs, new_means, new_covs, log_liks)

    (_, _, _, total), (probs, means, covs, log_liks) = jax.lax.scan(
        body, (log_probs_0, means_0, covs_0, log_norm_0),
        (log_transition_matrices, measurements[1:], observed[1:], offsets, evidence[1:]))
    probs = jnp.exp(jnp.concatenate([log_probs_0[None], probs], axis=0))
    means = jnp.concatenate([means_0[None], means], axis=0)
    covs = jnp.concatenate([covs_0[None], covs], axis=0)
    log_liks = jnp.concatenate([log_liks_0[None], log_liks], axis=0)
    combined_means, combined_covs = jax.vmap(_moment_match)(probs, means, covs)
    return IMMResult(total, probs, combined_means, combined_covs, means, covs, log_liks)


def imm_step(params: IMMParams, log_mode_probs, means, covs, log_transition, measurement, observed, offset,
             evidence):
    """One IMM step, unchecked (pure JAX): mix with ``log_transition [K, K]``, predict with each mode's model
    plus ``offset [K, D]``, update on ``measurement [M]`` (``observed [M]``) and mode evidence ``[K]``.

    Returns:
        ``(log_mode_probs [K], means [K, D], covs [K, D, D], log_normaliser, mode_log_likelihoods [K])``.
    """
    log_predicted, mixed_means, mixed_covs = _mix(log_mode_probs, log_transition, means, covs)
    prior_means, prior_covs = jax.vmap(predict)(mixed_means, mixed_covs, params.transition_matrices,
                                                params.transition_covs)
    prior_means = prior_means + offset
    new_means, new_covs, log_liks = _update_modes(params, prior_means, prior_covs, measurement, observed)
    log_liks = log_liks + evidence
    new_probs, log_norm = _condition(log_predicted, log_liks)
    return new_probs, new_means, new_covs, log_norm, log_liks


@jax.jit
def _imm_filter(params: IMMParams, log_transition_matrices, measurements, observed, offsets, evidence) -> IMMResult:
    def step(*inputs):
        return imm_step(params, *inputs)

    return switching_filter_scan(params, step, log_transition_matrices, measurements, observed, offsets, evidence)


def imm_start(params: IMMParams, measurement, mask=None, mode_log_evidence=None) -> IMMState:
    """Start an online IMM filter at its first measurement ``[M]`` (NaN or ``mask [M]`` False is missing),
    with optional mode evidence ``[K]``; `imm_update` takes the next ones. Unchecked beyond shapes: build
    ``params`` with `validate_imm_params` once."""
    y = jnp.asarray(measurement, params.initial_means.dtype)
    observed = _online_observed(y, mask)
    k = params.log_initial_mode_probs.shape[0]
    evidence = jnp.zeros((k,), y.dtype) if mode_log_evidence is None else jnp.asarray(mode_log_evidence, y.dtype)
    log_probs, means, covs, log_norm, _ = first_measurement(params, jnp.where(observed, y, 0.0), observed, evidence)
    return IMMState(log_probs, means, covs, log_norm)


def imm_update(state: IMMState, params: IMMParams, log_transition_matrix, measurement, mask=None, offset=None,
               mode_log_evidence=None) -> IMMState:
    """Advance an online IMM filter by one measurement; ``log_transition_matrix [K, K]`` from the last
    measurement's mode to this one's, ``offset [K, D]`` as in `imm_filter`. The states it gives equal the rows of
    `imm_filter` on the whole sequence."""
    y = jnp.asarray(measurement, params.initial_means.dtype)
    observed = _online_observed(y, mask)
    k, d = params.initial_means.shape
    offset = jnp.zeros((k, d), y.dtype) if offset is None else jnp.asarray(offset, y.dtype)
    evidence = jnp.zeros((k,), y.dtype) if mode_log_evidence is None else jnp.asarray(mode_log_evidence, y.dtype)
    log_probs, means, covs, log_norm, _ = imm_step(params, state.log_mode_probs, state.mode_means, state.mode_covs,
                                                   jnp.asarray(log_transition_matrix, y.dtype),
                                                   jnp.where(observed, y, 0.0), observed, offset, evidence)
    return IMMState(log_probs, means, covs, state.log_likelihood + log_norm)


def _online_observed(y, mask):
    observed = ~jnp.isnan(y)
    if mask is not None:
        observed = observed & jnp.broadcast_to(jnp.asarray(mask, bool), y.shape)
    return observed


def validate_imm_params(params: IMMParams, name: str = "params") -> IMMParams:
    """Check shapes and (for concrete values) covariances and log probabilities of ``params``."""
    if not isinstance(params, IMMParams):
        raise TypeError(f"{name}: expected an IMMParams, got {type(params).__name__}")
    log_p0 = v.as_float_array(f"{name}.log_initial_mode_probs", params.log_initial_mode_probs, 1)
    k = log_p0.shape[0]
    m0 = v.as_float_array(f"{name}.initial_means", params.initial_means, ndim=2)
    d = m0.shape[1]
    h = v.as_float_array(f"{name}.emission_matrices", params.emission_matrices, ndim=3)
    m = h.shape[1]
    p0 = v.as_float_array(f"{name}.initial_covs", params.initial_covs, ndim=3)
    f = v.as_float_array(f"{name}.transition_matrices", params.transition_matrices, ndim=3)
    q = v.as_float_array(f"{name}.transition_covs", params.transition_covs, ndim=3)
    r = v.as_float_array(f"{name}.emission_covs", params.emission_covs, ndim=3)
    v.check_shape(f"{name}.initial_means", m0, (k, d))
    v.check_shape(f"{name}.initial_covs", p0, (k, d, d))
    v.check_shape(f"{name}.transition_matrices", f, (k, d, d))
    v.check_shape(f"{name}.transition_covs", q, (k, d, d))
    v.check_shape(f"{name}.emission_matrices", h, (k, m, d))
    v.check_shape(f"{name}.emission_covs", r, (k, m, m))
    v.check_log_probabilities(f"{name}.log_initial_mode_probs", log_p0)
    for label, array in (("initial_means", m0), ("transition_matrices", f),
                         ("emission_matrices", h)):
        v.check_finite(f"{name}.{label}", array)
    v.check_covariance(f"{name}.initial_covs", p0)
    v.check_covariance(f"{name}.transition_covs", q, strict=False)
    v.check_covariance(f"{name}.emission_covs", r)
    dtype = jnp.result_type(log_p0, m0, p0, f, q, h, r)
    return IMMParams(*(a.astype(dtype) for a in (log_p0, m0, p0, f, q, h, r)))


def per_step(name: str, value, steps: int, shape: tuple) -> jax.Array:
    """``value`` as ``[steps, *shape]``; one ``[*shape]`` array is the same at every step."""
    array = v.as_float_array(name, value, ndim=(len(shape), len(shape) + 1))
    if array.ndim == len(shape):
        v.check_shape(name, array, shape)
        return jnp.broadcast_to(array, (steps, *shape))
    v.check_shape(name, array, (steps, *shape))
    return array


def validate_switching_inputs(params: IMMParams, log_transition_matrices, measurements, mask=None, offsets=None,
                              mode_log_evidence=None):
    """Checked ``(params, log_transition_matrices [T-1, K, K], measurements [T, M], observed [T, M],
    offsets [T-1, K, D], mode_log_evidence [T, K])`` of a switching linear-Gaussian filter, in the parameters'
    dtype."""
    params = validate_imm_params(params)
    k = params.log_initial_mode_probs.shape[0]
    y = v.as_float_array("measurements", measurements, ndim=2)
    m = params.emission_matrices.shape[1]
    if y.shape[1] != m or y.shape[0] < 1:
        raise ValueError(f"measurements: expected shape [T >= 1, {m}] to match emission_matrices, "
                         f"got {list(y.shape)}")
    if not v.is_traced(y) and bool(jnp.any(jnp.isinf(y))):
        raise ValueError("measurements: expected finite values or NaN for missing, got infinity")
    observed = v.measurement_mask("mask", mask, y)
    steps = y.shape[0]
    log_trans = per_step("log_transition_matrices", log_transition_matrices, steps - 1, (k, k))
    v.check_log_probabilities("log_transition_matrices", log_trans)
    dtype = params.initial_means.dtype
    d = params.initial_means.shape[1]
    offsets = per_step("offsets", jnp.zeros((k, d), dtype) if offsets is None else offsets, steps - 1, (k, d))
    v.check_finite("offsets", offsets)
    evidence = per_step("mode_log_evidence", jnp.zeros((k,), dtype) if mode_log_evidence is None
                        else mode_log_evidence, steps, (k,))
    if not v.is_traced(evidence) and bool(jnp.any(jnp.isnan(evidence) | (evidence == jnp.inf))):
        raise ValueError("mode_log_evidence: expected log likelihoods (finite or -inf), got NaN or +inf")
    return params, log_trans.astype(dtype), y.astype(dtype), observed, offsets.astype(dtype), evidence.astype(dtype)


def imm_filter(params: IMMParams, log_transition_matrices, measurements, mask=None, offsets=None,
               mode_log_evidence=None) -> IMMResult:
    """IMM filter of one sequence.

    Args:
        params: `IMMParams` with ``K`` modes.
        log_transition_matrices: ``[T-1, K, K]`` (or one ``[K, K]``), entry ``[t, i, j]`` is
            ``log p(q_{t+1} = j | q_t = i)``; -inf forbids, each row must allow some mode.
        measurements: ``[T, M]``; NaN marks a missing component.
        mask: optional boolean ``[T]`` or ``[T, M]``; ``False`` is missing.
        offsets: optional ``[T-1, K, D]`` (or one ``[K, D]``) inputs ``b_k``: between measurements ``t`` and
            ``t + 1`` mode ``k`` moves the state as ``x_{t+1} = F_k x_t + b_k[t] + w``, ``w ~ N(0, Q_k)``.
        mode_log_evidence: optional ``[T, K]`` (or one ``[K]``) log likelihood ``log p(e_t | q_t = k)`` of
            evidence about the mode that is independent of the state given the mode (e.g. a noisy label);
            added to each mode's measurement log likelihood.

    Returns:
        `IMMResult`.
    """
    return _imm_filter(*validate_switching_inputs(params, log_transition_matrices, measurements, mask, offsets,
                                                  mode_log_evidence))
