"""Kalman filter and Rauch-Tung-Striebel smoother for linear-Gaussian state-space models, masked.

Model, for one sequence of ``T`` steps, state size ``D`` and measurement size ``M``::

    x_0 ~ N(initial_mean, initial_cov)
    x_{t+1} = F x_t + w_t,   w_t ~ N(0, Q)
    y_t     = H x_t + v_t,   v_t ~ N(0, R)

Convention: by default ``(initial_mean, initial_cov)`` is the prior of the FIRST measurement ``y_0``
(as in dynamax): step 0 updates first, and the state is predicted between measurements. With
``predict_first=True`` the filter predicts once before ``y_0`` (as filterpy's ``predict(); update(z)``
loop does), so ``(initial_mean, initial_cov)`` is the state one step before the first measurement.

Missing measurements are NaN, masked, or both; a mask may cover whole steps ``[T]`` or single
components ``[T, M]``. A missing component adds nothing: its row of ``H`` is dropped for that step,
and a step with nothing observed is a pure prediction. The covariance update is in Joseph form and
symmetrised, so float32 covariances stay symmetric positive definite over long tracks.

Everything is written for one sequence: batch over tracks and episodes with ``jax.vmap``. The
public functions validate concrete inputs and call jitted cores; under ``jit``/``vmap``/``grad`` the
value checks are skipped and the functions are differentiable in all parameters (noise included).
"""

from __future__ import annotations

import math
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp

from estimation import _linalg
from estimation import _validation as v


class LinearGaussianSSM(NamedTuple):
    """Parameters of a time-invariant linear-Gaussian state-space model (units are the caller's).

    Attributes:
        initial_mean: ``[D]`` prior mean (see the module docstring for which step it is the prior of).
        initial_cov: ``[D, D]`` prior covariance, positive definite.
        transition_matrix: ``[D, D]`` ``F``.
        transition_cov: ``[D, D]`` process noise ``Q``, positive semi-definite.
        emission_matrix: ``[M, D]`` ``H``.
        emission_cov: ``[M, M]`` measurement noise ``R``, positive definite.
    """

    initial_mean: jax.Array
    initial_cov: jax.Array
    transition_matrix: jax.Array
    transition_cov: jax.Array
    emission_matrix: jax.Array
    emission_cov: jax.Array


class KalmanFilterResult(NamedTuple):
    """Output of `kalman_filter` for one sequence.

    Attributes:
        log_likelihood: scalar ``log p(y_{0:T-1})`` of the observed components (nats).
        filtered_means: ``[T, D]`` mean of ``x_t`` given ``y_{0:t}``.
        filtered_covs: ``[T, D, D]``.
        innovations: ``[T, M]`` ``y_t - H predicted_mean_t``, 0 for missing components.
        innovation_covs: ``[T, M, M]`` ``H P H^T + R``; rows/columns of missing components are those
            of the identity.
        step_log_likelihoods: ``[T]`` ``log p(y_t | y_{0:t-1})``, 0 on steps with nothing observed.
    """

    log_likelihood: jax.Array
    filtered_means: jax.Array
    filtered_covs: jax.Array
    innovations: jax.Array
    innovation_covs: jax.Array
    step_log_likelihoods: jax.Array


class KalmanSmootherResult(NamedTuple):
    """Output of `rts_smoother`: the filter's result and the smoothed marginals.

    Attributes:
        log_likelihood: scalar, as in `KalmanFilterResult`.
        filtered_means: ``[T, D]``.
        filtered_covs: ``[T, D, D]``.
        smoothed_means: ``[T, D]`` mean of ``x_t`` given all of ``y_{0:T-1}``.
        smoothed_covs: ``[T, D, D]``.
        smoother_gains: ``[T-1, D, D]`` ``G_t = P_t|t F^T P_t+1|t^{-1}``.
    """

    log_likelihood: jax.Array
    filtered_means: jax.Array
    filtered_covs: jax.Array
    smoothed_means: jax.Array
    smoothed_covs: jax.Array
    smoother_gains: jax.Array


def symmetrize(matrix: jax.Array) -> jax.Array:
    """``(A + A^T) / 2`` over the last two axes."""
    return 0.5 * (matrix + jnp.swapaxes(matrix, -1, -2))


def predict(mean: jax.Array, cov: jax.Array, transition_matrix: jax.Array,
            transition_cov: jax.Array) -> tuple[jax.Array, jax.Array]:
    """One prediction: ``(F m, F P F^T + Q)`` for ``mean [D]``, ``cov [D, D]``."""
    new_mean = _linalg.matvec(transition_matrix, mean)
    new_cov = _linalg.sandwich(transition_matrix, cov) + symmetrize(transition_cov)
    return new_mean, new_cov


def masked_update(mean: jax.Array, cov: jax.Array, emission_matrix: jax.Array,
                  emission_cov: jax.Array, measurement: jax.Array, observed: jax.Array):
    """Condition ``N(mean [D], cov [D, D])`` on the observed components of ``measurement [M]``.

    ``observed [M]`` is boolean; unobserved components (which may hold NaN) are dropped exactly: their
    rows of ``H`` become 0 and their block of the innovation covariance the identity, so they change
    neither the state nor the log-likelihood. Joseph form keeps the covariance positive definite.

    Returns:
        ``(mean [D], cov [D, D], innovation [M], innovation_cov [M, M], log_likelihood [])``.
    """
    dtype = mean.dtype
    weight = observed.astype(dtype)
    num_observed = jnp.sum(weight)
    identity = jnp.eye(weight.shape[0], dtype=dtype)
    # Masking H's rows by `weight` is done on the products, so H itself stays shared by a batch.
    emission_cov = (symmetrize(emission_cov) * (weight[:, None] * weight[None, :])
                    + identity * (1.0 - weight))
    safe_measurement = jnp.where(observed, measurement, 0.0).astype(dtype)
    innovation = weight * (safe_measurement - _linalg.matvec(emission_matrix, mean))

    cov_ht = _linalg.matmul(cov, emission_matrix.T) * weight[None, :]
    innovation_cov = _linalg.sandwich(emission_matrix, cov) * (weight[:, None] * weight[None, :])
    innovation_cov = innovation_cov + emission_cov
    chol = _linalg.cholesky(innovation_cov)
    gain = _linalg.cho_solve(chol, cov_ht.T).T
    new_mean = mean + _linalg.matvec(gain, innovation)
    identity_minus_kh = jnp.eye(mean.shape[0], dtype=dtype) - _linalg.matmul(gain, emission_matrix)
    new_cov = _linalg.sandwich(identity_minus_kh, cov) + _linalg.sandwich(gain, emission_cov)

    whitened = _linalg.solve_lower(chol, innovation)
    half_log_det = jnp.sum(jnp.log(jnp.diagonal(chol)))
    log_likelihood = (-0.5 * jnp.sum(whitened**2) - half_log_det
                      - 0.5 * num_observed * math.log(2.0 * math.pi))
    return new_mean, new_cov, innovation, innovation_cov, log_likelihood


@partial(jax.jit, static_argnames=("predict_first",))
def _kalman_filter(params: LinearGaussianSSM, measurements: jax.Array, observed: jax.Array | None,
                   predict_first: bool = False) -> KalmanFilterResult:
    F, Q = params.transition_matrix, params.transition_cov
    H, R = params.emission_matrix, params.emission_cov
    mean, cov = params.initial_mean, params.initial_cov
    if observed is None:
        # A mask that does not depend on the data keeps the covariance recursion shared by a batch.
        observed = jnp.ones(measurements.shape, dtype=bool)
    if predict_first:
        mean, cov = predict(mean, cov, F, Q)

    def step(carry, inputs):
        prior_mean, prior_cov = carry
        measurement, is_observed = inputs
        post_mean, post_cov, innovation, innovation_cov, log_lik = masked_update(
            prior_mean, prior_cov, H, R, measurement, is_observed)
        next_mean, next_cov = predict(post_mean, post_cov, F, Q)
        outputs = (post_mean, post_cov, innovation, innovation_cov, log_lik)
        return (next_mean, next_cov), outputs

    _, outputs = jax.lax.scan(step, (mean, cov), (measurements, observed))
    filtered_means, filtered_covs, innovations, innovation_covs, step_ll = outputs
    return KalmanFilterResult(jnp.sum(step_ll), filtered_means, filtered_covs, innovations,
                              innovation_covs, step_ll)


@jax.jit
def _rts_backward(params: LinearGaussianSSM, filtered: KalmanFilterResult) -> KalmanSmootherResult:
    F, Q = params.transition_matrix, params.transition_cov
    identity = jnp.eye(F.shape[0], dtype=F.dtype)

    def step(carry, inputs):
        next_smoothed_mean, next_smoothed_cov = carry
        filtered_mean, filtered_cov = inputs
        # The prediction is recomputed rather than stored by the filter: cheaper than writing it.
        next_predicted_mean, next_predicted_cov = predict(filtered_mean, filtered_cov, F, Q)
        chol = _linalg.cholesky(next_predicted_cov)
        gain = _linalg.cho_solve(chol, _linalg.matmul(F, filtered_cov)).T
        mean = filtered_mean + _linalg.matvec(gain, next_smoothed_mean - next_predicted_mean)
        # P_f - G P_pred G^T written as a sum of positive semi-definite terms.
        identity_minus_gf = identity - _linalg.matmul(gain, F)
        cov = (_linalg.sandwich(identity_minus_gf, filtered_cov)
               + _linalg.sandwich(gain, symmetrize(Q)) + _linalg.sandwich(gain, next_smoothed_cov))
        return (mean, cov), (mean, cov, gain)

    last = (filtered.filtered_means[-1], filtered.filtered_covs[-1])
    inputs = (filtered.filtered_means[:-1], filtered.filtered_covs[:-1])
    _, (means, covs, gains) = jax.lax.scan(step, last, inputs, reverse=True)
    smoothed_means = jnp.concatenate([means, last[0][None]], axis=0)
    smoothed_covs = jnp.concatenate([covs, last[1][None]], axis=0)
    return KalmanSmootherResult(filtered.log_likelihood, filtered.filtered_means,
                                filtered.filtered_covs, smoothed_means, smoothed_covs, gains)


def validate_ssm(params: LinearGaussianSSM, name: str = "params") -> LinearGaussianSSM:
    """Check shapes and (for concrete values) finiteness and positive definiteness of ``params``."""
    if not isinstance(params, LinearGaussianSSM):
        raise TypeError(f"{name}: expected a LinearGaussianSSM, got {type(params).__name__}")
    m0 = v.as_float_array(f"{name}.initial_mean", params.initial_mean, ndim=1)
    d = m0.shape[0]
    p0 = v.as_float_array(f"{name}.initial_cov", params.initial_cov, ndim=2)
    f = v.as_float_array(f"{name}.transition_matrix", params.transition_matrix, ndim=2)
    q = v.as_float_array(f"{name}.transition_cov", params.transition_cov, ndim=2)
    h = v.as_float_array(f"{name}.emission_matrix", params.emission_matrix, ndim=2)
    r = v.as_float_array(f"{name}.emission_cov", params.emission_cov, ndim=2)
    m = h.shape[0]
    v.check_shape(f"{name}.initial_cov", p0, (d, d))
    v.check_shape(f"{name}.transition_matrix", f, (d, d))
    v.check_shape(f"{name}.transition_cov", q, (d, d))
    v.check_shape(f"{name}.emission_matrix", h, (m, d))
    v.check_shape(f"{name}.emission_cov", r, (m, m))
    v.check_finite(f"{name}.initial_mean", m0)
    v.check_finite(f"{name}.transition_matrix", f)
    v.check_finite(f"{name}.emission_matrix", h)
    v.check_covariance(f"{name}.initial_cov", p0)
    v.check_covariance(f"{name}.transition_cov", q, strict=False)
    v.check_covariance(f"{name}.emission_cov", r)
    dtype = jnp.result_type(m0, p0, f, q, h, r)
    return LinearGaussianSSM(*(x.astype(dtype) for x in (m0, p0, f, q, h, r)))


def _validate_measurements(params: LinearGaussianSSM, measurements, mask, nan_is_missing: bool):
    y = v.as_float_array("measurements", measurements, ndim=2)
    m = params.emission_matrix.shape[0]
    if y.shape[1] != m:
        raise ValueError(f"measurements: expected shape [T, {m}] to match emission_matrix "
                         f"[{m}, {params.emission_matrix.shape[1]}], got {list(y.shape)}")
    if y.shape[0] < 1:
        raise ValueError("measurements: expected at least one step, got T = 0")
    if not v.is_traced(y) and bool(jnp.any(jnp.isinf(y))):
        raise ValueError("measurements: expected finite values or NaN for missing, got infinity")
    if mask is None and not nan_is_missing:
        if not v.is_traced(y) and bool(jnp.any(jnp.isnan(y))):
            raise ValueError("measurements: hold NaN but nan_is_missing=False and no mask; pass a "
                             "mask or nan_is_missing=True")
        return y.astype(params.initial_mean.dtype), None
    observed = v.measurement_mask("mask", mask, y, nan_is_missing=nan_is_missing)
    return y.astype(params.initial_mean.dtype), observed


def kalman_filter(params: LinearGaussianSSM, measurements, mask=None, *,
                  predict_first: bool = False, nan_is_missing: bool = True) -> KalmanFilterResult:
    """Kalman filter of one sequence, with missing measurements skipped.

    Args:
        params: `LinearGaussianSSM` with state size ``D`` and measurement size ``M``.
        measurements: ``[T, M]``; NaN marks a missing component.
        mask: optional boolean ``[T]`` (whole steps) or ``[T, M]`` (components); ``False`` is missing.
        predict_first: ``False`` (default): ``params.initial_*`` is the prior of ``y_0`` (dynamax's
            convention). ``True``: predict once before ``y_0`` (filterpy's ``predict(); update()``).
        nan_is_missing: ``True`` (default): NaN components are missing. ``False``: only ``mask``
            marks missing components (all are observed without one). Without a mask the covariance
            recursion then does not depend on the data, so ``vmap`` over sequences computes it once
            for the whole batch: the fast path for fully observed batches.

    Returns:
        `KalmanFilterResult` with ``[T, ...]`` arrays and the log-likelihood.
    """
    params = validate_ssm(params)
    y, observed = _validate_measurements(params, measurements, mask, nan_is_missing)
    return _kalman_filter(params, y, observed, predict_first=predict_first)


def rts_smoother(params: LinearGaussianSSM, measurements, mask=None, *,
                 predict_first: bool = False, nan_is_missing: bool = True) -> KalmanSmootherResult:
    """Rauch-Tung-Striebel smoother of one sequence: `kalman_filter`, then a backward pass.

    Arguments are those of `kalman_filter`. The smoothed covariance is computed as
    ``(I - G F) P_f (I - G F)^T + G Q G^T + G P_s G^T``, a sum of positive semi-definite terms.

    Returns:
        `KalmanSmootherResult` with ``[T, ...]`` arrays.
    """
    params = validate_ssm(params)
    y, observed = _validate_measurements(params, measurements, mask, nan_is_missing)
    filtered = _kalman_filter(params, y, observed, predict_first=predict_first)
    return _rts_backward(params, filtered)
