"""Sensor model: true target states to noisy measurements, with a detection range and misses.

``y = H x + v``, ``v ~ N(0, R)``, for targets whose distance ``|P x - origin|`` is within the range;
each such target is missed with a probability. Where nothing is measured the measurement is NaN and
the ``detected`` flag is ``False``. States are in whatever frame the caller uses (ego or road frame);
``origin`` is the sensor's position in that frame.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from estimation import _validation as v

DEFAULT_DETECTION_RANGE = 50.0  # m


class SensorModel(NamedTuple):
    """A linear sensor with Gaussian noise, a detection range and missed detections.

    Attributes:
        emission_matrix: ``[M, D]`` ``H``.
        noise_cov: ``[M, M]`` measurement noise ``R``, positive definite (units of ``y`` squared).
        position_matrix: ``[P, D]`` picks the target's position from its state, for the range.
        detection_range: scalar, m; targets farther than this are not detected.
        miss_probability: scalar in [0, 1]; chance that a target in range is not detected.
    """

    emission_matrix: jax.Array
    noise_cov: jax.Array
    position_matrix: jax.Array
    detection_range: jax.Array
    miss_probability: jax.Array


class Measurements(NamedTuple):
    """What a sensor returned for targets of shape ``[...]``.

    Attributes:
        values: ``[..., M]``; NaN where nothing was measured.
        detected: ``[...]`` boolean.
    """

    values: jax.Array
    detected: jax.Array


def position_sensor(noise_std, *, state_dim: int = 4, detection_range=DEFAULT_DETECTION_RANGE,
                    miss_probability=0.0) -> SensorModel:
    """Sensor measuring 2-D position ``[px, py]`` of a state whose first two entries are position.

    Args:
        noise_std: standard deviation of each position component, m (scalar or ``[2]``).
        state_dim: size ``D`` of the state (4 for constant velocity, 6 for constant acceleration).
        detection_range: m.
        miss_probability: in [0, 1].
    """
    if state_dim < 2:
        raise ValueError(f"state_dim: expected >= 2, got {state_dim}")
    std = jnp.broadcast_to(jnp.asarray(noise_std, dtype=jnp.result_type(float)), (2,))
    v.check_positive("noise_std", std)
    picks = jnp.eye(2, state_dim)
    return SensorModel(picks, jnp.diag(std**2), picks, jnp.asarray(detection_range, std.dtype),
                       jnp.asarray(miss_probability, std.dtype))


def position_velocity_sensor(position_std, velocity_std, *, state_dim: int = 4,
                             detection_range=DEFAULT_DETECTION_RANGE,
                             miss_probability=0.0) -> SensorModel:
    """Sensor measuring ``[px, py, vx, vy]``, the first four entries of the state.

    Args:
        position_std: m, scalar or ``[2]``.
        velocity_std: m/s, scalar or ``[2]``.
        state_dim: size ``D`` of the state (>= 4).
        detection_range: m.
        miss_probability: in [0, 1].
    """
    if state_dim < 4:
        raise ValueError(f"state_dim: expected >= 4, got {state_dim}")
    dtype = jnp.result_type(float)
    std = jnp.concatenate([jnp.broadcast_to(jnp.asarray(position_std, dtype), (2,)),
                           jnp.broadcast_to(jnp.asarray(velocity_std, dtype), (2,))])
    v.check_positive("position_std and velocity_std", std)
    return SensorModel(jnp.eye(4, state_dim), jnp.diag(std**2), jnp.eye(2, state_dim),
                       jnp.asarray(detection_range, dtype), jnp.asarray(miss_probability, dtype))


def validate_sensor(sensor: SensorModel, state_dim: int | None = None) -> SensorModel:
    """Check the shapes and values of ``sensor``; returns it with float arrays."""
    if not isinstance(sensor, SensorModel):
        raise TypeError(f"sensor: expected a SensorModel, got {type(sensor).__name__}")
    h = v.as_float_array("sensor.emission_matrix", sensor.emission_matrix, ndim=2)
    r = v.as_float_array("sensor.noise_cov", sensor.noise_cov, ndim=2)
    p = v.as_float_array("sensor.position_matrix", sensor.position_matrix, ndim=2)
    d = h.shape[1] if state_dim is None else state_dim
    v.check_shape("sensor.emission_matrix", h, (None, d))
    v.check_shape("sensor.noise_cov", r, (h.shape[0], h.shape[0]))
    v.check_shape("sensor.position_matrix", p, (None, d))
    v.check_covariance("sensor.noise_cov", r)
    rng = v.as_float_array("sensor.detection_range", sensor.detection_range, ndim=0)
    miss = v.as_float_array("sensor.miss_probability", sensor.miss_probability, ndim=0)
    v.check_positive("sensor.detection_range", rng)
    v.check_probability("sensor.miss_probability", miss)
    return SensorModel(h, r, p, rng, miss)


def sample_measurements(key, sensor: SensorModel, states, exists, origin) -> Measurements:
    """``measure`` without the checks, for use inside ``jit``/``scan`` (same shapes; ``exists`` boolean)."""
    noise_key, miss_key = jax.random.split(key)
    m = sensor.emission_matrix.shape[0]
    white = jax.random.normal(noise_key, (*states.shape[:-1], m), dtype=states.dtype)
    uniform = jax.random.uniform(miss_key, states.shape[:-1], dtype=states.dtype)
    return measurements_from_draws(sensor, jnp.linalg.cholesky(sensor.noise_cov), states, exists, origin, white,
                                   uniform)


def measurements_from_draws(sensor: SensorModel, noise_factor, states, exists, origin, white,
                            uniform) -> Measurements:
    """``sample_measurements`` with its random draws given, for loops that draw many steps at once.

    Args:
        sensor: ``SensorModel``.
        noise_factor: ``[M, M]`` lower Cholesky factor of ``sensor.noise_cov`` (compute it once, outside the loop).
        states: ``[..., D]`` true target states; ``exists``: ``[...]`` boolean; ``origin``: ``[P]``.
        white: ``[..., M]`` standard normal draws; ``uniform``: ``[...]`` uniform draws in ``[0, 1)``.

    Returns:
        ``Measurements``: ``states H^T + white L^T`` where detected (in range, existing, ``uniform`` at or above
        the miss probability), NaN elsewhere. The small products are written as sums of columns, so they stay
        elementwise under ``vmap``.
    """
    h = sensor.emission_matrix
    values = sum(states[..., j:j + 1] * h[:, j] for j in range(h.shape[1]))
    values = values + sum(white[..., j:j + 1] * noise_factor[:, j] for j in range(noise_factor.shape[1]))
    p = sensor.position_matrix
    offset = sum(states[..., j:j + 1] * p[:, j] for j in range(p.shape[1])) - origin
    in_range = jnp.sum(offset**2, axis=-1) <= sensor.detection_range**2
    detected = exists & in_range & (uniform >= sensor.miss_probability)
    return Measurements(jnp.where(detected[..., None], values, jnp.nan), detected)


_measure = jax.jit(sample_measurements)


def measure(key: jax.Array, sensor: SensorModel, states, exists=None, origin=None) -> Measurements:
    """Measure targets of any batch shape ``[...]`` with one key.

    Args:
        key: a `jax.random` key; the draws for every target come from it.
        sensor: `SensorModel`.
        states: ``[..., D]`` true target states, in the sensor's frame (positions in m).
        exists: optional boolean ``[...]``; ``False`` marks padding (no target), never detected.
        origin: optional ``[P]`` sensor position in the same frame (default 0), m.

    Returns:
        `Measurements` with ``values [..., M]`` (NaN where not detected) and ``detected [...]``.
    """
    x = v.as_float_array("states", states)
    if x.ndim < 1:
        raise ValueError("states: expected shape [..., D], got a scalar")
    sensor = validate_sensor(sensor, state_dim=x.shape[-1])
    v.check_finite("states", x)
    if exists is None:
        exists = jnp.ones(x.shape[:-1], dtype=bool)
    exists = jnp.asarray(exists)
    if exists.shape != x.shape[:-1]:
        raise ValueError(f"exists: expected shape {list(x.shape[:-1])} to match states, got "
                         f"{list(exists.shape)}")
    p = sensor.position_matrix.shape[0]
    origin = jnp.zeros((p,), x.dtype) if origin is None else v.as_float_array("origin", origin)
    v.check_shape("origin", origin, (p,))
    dtype = x.dtype
    sensor = SensorModel(*(a.astype(dtype) for a in sensor))
    return _measure(key, sensor, x, exists.astype(bool), origin.astype(dtype))
