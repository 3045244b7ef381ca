"""LQR design for lane keeping, on the linearised lateral error model, scheduled over speed.

Gains are designed offline with python-control's ``dlqr`` on the zero-order-hold discretisation of
``lateral_error_model`` at each speed of a grid, and interpolated over speed in JAX at run time.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from ._validation import check_positive_scalar
from .discretisation import DT
from .linearisation import lateral_error_model, zero_order_hold
from .params import VehicleParams
from .tyres import LINEAR

DEFAULT_STATE_WEIGHTS = (1.0, 1.0, 0.0, 0.0, 0.0, 0.0)
"""LQR weights on ``[e_y, e_psi, v_y, r, phi, p]``."""
DEFAULT_STEER_WEIGHT = 10.0
"""LQR weight on the steering angle."""
DEFAULT_SPEEDS = tuple(float(v) for v in np.arange(1.0, 51.0, 1.0))
"""Speed grid of the schedule [m/s]."""


class GainSchedule(NamedTuple):
    """State-feedback gains over speed: ``delta = -K(v_x) z``.

    Attributes:
        speeds: ``[S]`` evenly spaced, increasing grid speeds [m/s] (even spacing makes the look-up a
            multiply instead of a search).
        gains: ``[S, 6]`` gains on ``z = [e_y, e_psi, v_y, r, phi, p]`` [rad per unit of each state].
    """

    speeds: jnp.ndarray
    gains: jnp.ndarray


def lane_keeping_gain(
    params: VehicleParams,
    speed: float,
    dt: float = DT,
    state_weights=DEFAULT_STATE_WEIGHTS,
    steer_weight: float = DEFAULT_STEER_WEIGHT,
    tyre: str = LINEAR,
):
    """Discrete LQR gain ``K [6]`` and closed-loop eigenvalues ``[6]`` at one speed (numpy, float64)."""
    check_positive_scalar(speed, "speed")
    a, b, _ = lateral_error_model(params, speed, tyre)
    return _dlqr(a, b, dt, state_weights, steer_weight)


def _dlqr(a, b, dt, state_weights, steer_weight):
    check_positive_scalar(dt, "dt")
    check_positive_scalar(steer_weight, "steer_weight")
    q = np.diag(np.asarray(state_weights, dtype=float))
    if q.shape != (6, 6) or np.any(np.diag(q) < 0):
        raise ValueError(f"state_weights must be 6 non-negative numbers, got {state_weights!r}")
    import control as ct  # imported here: python-control takes seconds to import, and only design needs it

    ad, bd = zero_order_hold(a, b, dt)
    k, _, eig = ct.dlqr(ad, bd, q, np.array([[steer_weight]]))
    return np.asarray(k)[0], np.asarray(eig)


def design_gain_schedule(
    params: VehicleParams,
    speeds=DEFAULT_SPEEDS,
    dt: float = DT,
    state_weights=DEFAULT_STATE_WEIGHTS,
    steer_weight: float = DEFAULT_STEER_WEIGHT,
    tyre: str = LINEAR,
) -> GainSchedule:
    """LQR gains at every speed of ``speeds`` (increasing, > 0) as a ``GainSchedule``."""
    speeds = np.asarray(speeds, dtype=float)
    if speeds.ndim != 1 or speeds.size < 2 or np.any(np.diff(speeds) <= 0) or speeds[0] <= 0:
        raise ValueError(f"speeds must be an increasing 1-D grid of at least 2 speeds > 0, got {speeds!r}")
    if not np.allclose(np.diff(speeds), speeds[1] - speeds[0], rtol=1e-9, atol=1e-12):
        raise ValueError(f"speeds must be evenly spaced (like np.arange), got {speeds!r}")
    a, b, _ = lateral_error_model(params, speeds, tyre)
    gains = np.stack([_dlqr(a[i], b[i], dt, state_weights, steer_weight)[0] for i in range(speeds.size)])
    return GainSchedule(speeds=jnp.asarray(speeds), gains=jnp.asarray(gains))


def scheduled_gain(schedule: GainSchedule, speed):
    """``[6]`` gain at ``speed`` by linear interpolation (held constant beyond the grid's ends)."""
    n = schedule.speeds.shape[0]
    spacing = schedule.speeds[1] - schedule.speeds[0]
    position = jnp.clip((speed - schedule.speeds[0]) * (1.0 / spacing), 0.0, n - 1.0)
    index = jnp.minimum(jnp.floor(position).astype(jnp.int32), n - 2)
    frac = position - index
    return schedule.gains[index] * (1.0 - frac) + schedule.gains[index + 1] * frac
