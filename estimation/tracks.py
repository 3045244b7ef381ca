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


class AxisTrackerParams(NamedTuple):
    """A tracker whose model splits into ``A`` independent per-axis ``(position, velocity)`` filters.

    This is ``TrackerParams`` for a state ``[p_1..p_A, v_1..v_A]`` (e.g. ``[px, py, vx, vy]``) measured whole
    (``H = I``) where ``F``, ``Q``, ``R`` and the prior couple no two axes, as a constant-velocity model with
    per-axis noise is; ``split_axes`` builds it and says when a model qualifies. Each field holds one entry per
    axis (``[A]``): transition ``F_a = [[f_pp, f_pv], [f_vp, f_vv]]``, process noise ``Q_a = [[q_pp, q_pv],
    [q_pv, q_vv]]``, measurement noise ``R_a`` (``r_*``) and prior mean/covariance (``m0_*``, ``p0_*``), in the
    units of the state (m, m/s and their squares).
    """

    f_pp: jax.Array
    f_pv: jax.Array
    f_vp: jax.Array
    f_vv: jax.Array
    q_pp: jax.Array
    q_pv: jax.Array
    q_vv: jax.Array
    r_pp: jax.Array
    r_pv: jax.Array
    r_vv: jax.Array
    m0_p: jax.Array
    m0_v: jax.Array
    p0_pp: jax.Array
    p0_pv: jax.Array
    p0_vv: jax.Array
    max_misses: jax.Array


class AxisTrackCarry(NamedTuple):
    """State of one identity's per-axis track (each field ``[A]`` per axis, or ``[]`` for the flags).

    Attributes:
        position, velocity: filtered means (the prior mean while inactive).
        cov_pp, cov_pv, cov_vv: entries of each axis's ``2 x 2`` covariance.
        active: boolean, a track exists (detected or coasting).
        misses: int32 consecutive missed detections.
    """

    position: jax.Array
    velocity: jax.Array
    cov_pp: jax.Array
    cov_pv: jax.Array
    cov_vv: jax.Array
    active: jax.Array
    misses: jax.Array


def split_axes(params: TrackerParams) -> AxisTrackerParams | None:
    """``AxisTrackerParams`` of ``params`` when its model decouples by axis (see there), else ``None``.

    Needs concrete arrays (call outside ``jit``). The split is exact: ``axis_track_step`` is the same filter as
    ``track_step`` for that model (up to rounding) whenever a measurement is observed whole or not at all.
    """
    import numpy as np

    model = params.model
    d = model.initial_mean.shape[0]
    h = np.asarray(model.emission_matrix)
    if d % 2 or h.shape != (d, d) or not np.array_equal(h, np.eye(d)):
        return None
    a = d // 2
    axis_of = np.arange(d) % a
    coupled = axis_of[:, None] != axis_of[None, :]
    matrices = (model.transition_matrix, model.transition_cov, model.emission_cov, model.initial_cov)
    if any(np.any(np.asarray(m)[coupled] != 0) for m in matrices):
        return None
    p, v = np.arange(a), np.arange(a) + a

    def entries(matrix, symmetric=True):
        m = jnp.asarray(matrix)
        m = 0.5 * (m + m.T) if symmetric else m
        return m[p, p], m[p, v], m[v, p], m[v, v]

    f = entries(model.transition_matrix, symmetric=False)
    q, r, p0 = (entries(m) for m in (model.transition_cov, model.emission_cov, model.initial_cov))
    mean = jnp.asarray(model.initial_mean)
    return AxisTrackerParams(*f, q[0], q[1], q[3], r[0], r[1], r[3], mean[:a], mean[a:], p0[0], p0[1], p0[3],
                             jnp.asarray(params.max_misses, jnp.int32))


def initial_axis_track_carry(params: AxisTrackerParams) -> AxisTrackCarry:
    """The ``axis_track_step`` carry before any detection."""
    return AxisTrackCarry(params.m0_p, params.m0_v, params.p0_pp, params.p0_pv, params.p0_vv,
                          jnp.zeros((), bool), jnp.zeros((), jnp.int32))


def axis_track_step(params: AxisTrackerParams, carry: AxisTrackCarry, measurement, detected):
    """``track_step`` of a per-axis tracker in closed form: ``2 x 2`` algebra per axis, no factorisation.

    Args:
        params: ``AxisTrackerParams`` (``A`` axes).
        carry: ``AxisTrackCarry``.
        measurement: ``[2A]`` ``[p_1..p_A, v_1..v_A]``; ignored (may be NaN) unless ``detected``.
        detected: boolean scalar, the whole measurement is observed.

    Returns:
        ``(new carry, started)``: the carry is this step's track (means, covariances, ``active``, ``misses``,
        as ``track_step`` reports them), ``started`` is True on the step a track starts.

    Per axis with predicted ``P`` and ``S = P + R``: ``K = P S^-1``, ``m' = m + K (y - m)`` and
    ``P' = K R`` (equal to the Joseph form ``(I - K) P (I - K)^T + K R K^T`` for ``H = I``; this product has no
    cancellation when the prior is vague), symmetrised. ``axis_track_update`` is the same step elementwise.
    """
    a = measurement.shape[-1] // 2
    return axis_track_update(params, carry, measurement[:a], measurement[a:], detected)


def axis_track_update(params: AxisTrackerParams, carry: AxisTrackCarry, position_measurement,
                      velocity_measurement, detected):
    """``axis_track_step`` elementwise: every field, measurement and flag broadcasts against the others.

    With every argument of one shape ``[N]`` (``N`` tracks times axes, flags repeated per axis) this is one
    flat vectorised loop over a whole batch, where a ``vmap`` of ``axis_track_step`` gives ``[..., A]`` arrays
    whose short minor axis XLA:CPU does not vectorise (6 to 8 times slower, benchmarks/RESULTS.md).

    Args:
        params: ``AxisTrackerParams``, fields broadcastable to the measurements' shape.
        carry: ``AxisTrackCarry``, likewise (``active`` and ``misses`` too).
        position_measurement, velocity_measurement: measured position [m] and velocity [m/s] per axis; ignored
            (may be NaN) where not ``detected``.
        detected: boolean, the axis's measurement is observed.

    Returns:
        ``(new carry, started)`` as ``axis_track_step``, in the broadcast shape.
    """
    c = carry
    # Prediction (a new track starts from the prior instead).
    mp = params.f_pp * c.position + params.f_pv * c.velocity
    mv = params.f_vp * c.position + params.f_vv * c.velocity
    # F P F^T + Q, written out.
    a_pp = params.f_pp * c.cov_pp + params.f_pv * c.cov_pv
    a_pv = params.f_pp * c.cov_pv + params.f_pv * c.cov_vv
    a_vp = params.f_vp * c.cov_pp + params.f_vv * c.cov_pv
    a_vv = params.f_vp * c.cov_pv + params.f_vv * c.cov_vv
    pp = a_pp * params.f_pp + a_pv * params.f_pv + params.q_pp
    pv = a_pp * params.f_vp + a_pv * params.f_vv + params.q_pv
    vv = a_vp * params.f_vp + a_vv * params.f_vv + params.q_vv
    active = c.active
    mp = jnp.where(active, mp, params.m0_p)
    mv = jnp.where(active, mv, params.m0_v)
    pp = jnp.where(active, pp, params.p0_pp)
    pv = jnp.where(active, pv, params.p0_pv)
    vv = jnp.where(active, vv, params.p0_vv)
    # Update with the whole measurement of each axis.
    yp = jnp.where(detected, position_measurement, mp)
    yv = jnp.where(detected, velocity_measurement, mv)
    s_pp, s_pv, s_vv = pp + params.r_pp, pv + params.r_pv, vv + params.r_vv
    inv_det = 1.0 / (s_pp * s_vv - s_pv * s_pv)
    # K = P S^-1 (not symmetric in general).
    k_pp = (pp * s_vv - pv * s_pv) * inv_det
    k_pv = (pv * s_pp - pp * s_pv) * inv_det
    k_vp = (pv * s_vv - vv * s_pv) * inv_det
    k_vv = (vv * s_pp - pv * s_pv) * inv_det
    ep, ev = yp - mp, yv - mv
    up = mp + k_pp * ep + k_pv * ev
    uv = mv + k_vp * ep + k_vv * ev
    u_pp = k_pp * params.r_pp + k_pv * params.r_pv
    u_pv = 0.5 * ((k_pp * params.r_pv + k_pv * params.r_vv) + (k_vp * params.r_pp + k_vv * params.r_pv))
    u_vv = k_vp * params.r_pv + k_vv * params.r_vv
    mp, mv = jnp.where(detected, up, mp), jnp.where(detected, uv, mv)
    pp, pv, vv = jnp.where(detected, u_pp, pp), jnp.where(detected, u_pv, pv), jnp.where(detected, u_vv, vv)
    misses = jnp.where(detected, 0, jnp.where(active, c.misses + 1, 0)).astype(jnp.int32)
    new_active = detected | (active & (misses <= params.max_misses))
    new = AxisTrackCarry(
        jnp.where(new_active, mp, params.m0_p),
        jnp.where(new_active, mv, params.m0_v),
        jnp.where(new_active, pp, params.p0_pp),
        jnp.where(new_active, pv, params.p0_pv),
        jnp.where(new_active, vv, params.p0_vv),
        new_active,
        misses,
    )
    return new, detected & ~active
