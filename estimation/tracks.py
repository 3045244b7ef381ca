"""Kalman tracks of targets with known identities (simulation ids, dataset ids).

For each identity a track starts on its first detection (the prior ``model.initial_mean``,
``model.initial_cov`` updated with that measurement), is predicted and updated at every later step,
coasts on predictions through up to ``max_misses`` consecutive missed detections, and ends at the
next miss. A later detection of the same identity starts a new track. A step counts as a detection
when any component of its measurement is observed (NaN or the mask mark the others missing).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from estimation import _validation as v
from estimation.kalman import LinearGaussianSSM, masked_update, predict, validate_ssm


class TrackerParams(NamedTuple):
    """How tracks are kept.

    Attributes:
        model: `LinearGaussianSSM`; its initial mean and covariance are the prior of a target's state
            at the step of its first detection.
        max_misses: scalar int; consecutive missed detections a track coasts through (>= 0).
    """

    model: LinearGaussianSSM
    max_misses: jax.Array


class Tracks(NamedTuple):
    """Per-step output for one identity (``[T, ...]``) or many (``[T, N, ...]``).

    Attributes:
        means: ``[T, D]`` filtered state mean while ``valid``; the prior mean otherwise.
        covs: ``[T, D, D]`` filtered covariance while ``valid``; the prior covariance otherwise.
        valid: ``[T]`` boolean, True while a track exists (detected or coasting).
        misses: ``[T]`` int32 consecutive missed detections of the current track.
        started: ``[T]`` boolean, True on the step a track starts.
    """

    means: jax.Array
    covs: jax.Array
    valid: jax.Array
    misses: jax.Array
    started: jax.Array


def track_step(params: TrackerParams, carry, measurement, observed):
    """One step of one identity's track: ``carry = (mean [D], cov [D, D], active [], misses [])``.

    ``measurement [M]`` may hold NaN where ``observed [M]`` is False. Returns ``(new carry, Tracks`` fields of
    this step``)``. Pure and unchecked: the building block of ``track`` for use inside a larger ``scan``.
    """
    model = params.model
    prior_mean, prior_cov = model.initial_mean, model.initial_cov
    mean, cov, active, misses = carry
    detected = jnp.any(observed)
    predicted_mean, predicted_cov = predict(mean, cov, model.transition_matrix, model.transition_cov)
    start_mean = jnp.where(active, predicted_mean, prior_mean)
    start_cov = jnp.where(active, predicted_cov, prior_cov)
    new_mean, new_cov, _, _, _ = masked_update(start_mean, start_cov, model.emission_matrix,
                                               model.emission_cov, measurement, observed)
    new_misses = jnp.where(detected, 0, jnp.where(active, misses + 1, 0)).astype(jnp.int32)
    new_active = detected | (active & (new_misses <= params.max_misses))
    new_mean = jnp.where(new_active, new_mean, prior_mean)
    new_cov = jnp.where(new_active, new_cov, prior_cov)
    started = detected & ~active
    return (new_mean, new_cov, new_active, new_misses), (new_mean, new_cov, new_active, new_misses, started)


def initial_track_carry(params: TrackerParams):
    """The ``track_step`` carry before any detection."""
    model = params.model
    return (model.initial_mean, model.initial_cov, jnp.zeros((), bool), jnp.zeros((), jnp.int32))


@jax.jit
def _track(params: TrackerParams, measurements, observed) -> Tracks:
    def step(carry, inputs):
        return track_step(params, carry, *inputs)

    _, outputs = jax.lax.scan(step, initial_track_carry(params), (measurements, observed))
    return Tracks(*outputs)


def _validate(params: TrackerParams, measurements, mask, identity_axis: bool):
    if not isinstance(params, TrackerParams):
        raise TypeError(f"params: expected a TrackerParams, got {type(params).__name__}")
    model = validate_ssm(params.model, "params.model")
    max_misses = jnp.asarray(params.max_misses)
    if max_misses.ndim != 0 or not jnp.issubdtype(max_misses.dtype, jnp.integer):
        raise TypeError(f"params.max_misses: expected an integer scalar, got {params.max_misses!r}")
    if not v.is_traced(max_misses) and int(max_misses) < 0:
        raise ValueError(f"params.max_misses: expected >= 0, got {int(max_misses)}")
    y = v.as_float_array("measurements", measurements, ndim=3 if identity_axis else 2)
    m = model.emission_matrix.shape[0]
    if y.shape[-1] != m or y.shape[0] < 1:
        shape = "[T >= 1, N, " if identity_axis else "[T >= 1, "
        raise ValueError(f"measurements: expected shape {shape}{m}] to match the emission matrix, "
                         f"got {list(y.shape)}")
    if not v.is_traced(y) and bool(jnp.any(jnp.isinf(y))):
        raise ValueError("measurements: expected finite values or NaN for missing, got infinity")
    params = TrackerParams(model, max_misses.astype(jnp.int32))
    return params, y.astype(model.initial_mean.dtype)


def track(params: TrackerParams, measurements, mask=None) -> Tracks:
    """Track one identity.

    Args:
        params: `TrackerParams`.
        measurements: ``[T, M]``; NaN where the target was not measured.
        mask: optional boolean ``[T]`` (detections) or ``[T, M]``; ``False`` is missing.

    Returns:
        `Tracks` with ``[T, ...]`` arrays.
    """
    params, y = _validate(params, measurements, mask, identity_axis=False)
    observed = v.measurement_mask("mask", mask, y)
    return _track(params, y, observed)


def track_identities(params: TrackerParams, measurements, mask=None) -> Tracks:
    """Track ``N`` identities at once; identity ``n`` is column ``n`` of every array.

    Args:
        params: `TrackerParams`, shared by all identities.
        measurements: ``[T, N, M]``; NaN where identity ``n`` was not measured at step ``t``.
        mask: optional boolean ``[T, N]`` or ``[T, N, M]``.

    Returns:
        `Tracks` with ``[T, N, ...]`` arrays.
    """
    params, y = _validate(params, measurements, mask, identity_axis=True)
    t, n, m = y.shape
    if mask is not None:
        mask = jnp.asarray(mask)
        if mask.shape not in ((t, n), (t, n, m)):
            raise ValueError(f"mask: expected shape [{t}, {n}] or [{t}, {n}, {m}] to match "
                             f"measurements, got {list(mask.shape)}")
        if mask.shape == (t, n):
            mask = jnp.broadcast_to(mask[:, :, None], (t, n, m))
    per_identity = jnp.swapaxes(y, 0, 1)
    masks = None if mask is None else jnp.swapaxes(mask, 0, 1)
    observed = jax.vmap(lambda ys, ms: v.measurement_mask("mask", ms, ys))(per_identity, masks)
    tracks = jax.vmap(_track, in_axes=(None, 0, 0))(params, per_identity, observed)
    return Tracks(*(jnp.swapaxes(a, 0, 1) for a in tracks))
