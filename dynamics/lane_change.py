"""Smooth lateral reference shapes for lane changes and in-lane drifts.

The quintic ``y = y0 + dy (10 tau^3 - 15 tau^4 + 6 tau^5)``, ``tau = t / T``, starts and ends with zero
lateral velocity and acceleration; its peak lateral acceleration is ``10 sqrt(3)/3 dy / T^2 = 5.774 dy / T^2``
and its peak lateral velocity ``1.875 dy / T``.
"""

from __future__ import annotations

import jax.numpy as jnp

QUINTIC_PEAK_ACCEL = 10.0 * 3.0**0.5 / 3.0
"""Peak of |d^2y/dt^2| T^2 / dy for the quintic (5.7735)."""
QUINTIC_PEAK_SPEED = 1.875
"""Peak of |dy/dt| T / dy for the quintic."""


def quintic_profile(t, duration, start, end):
    """Position, velocity and acceleration of the quintic from ``start`` to ``end`` over ``duration``.

    Before ``t = 0`` the profile rests at ``start``; after ``duration`` at ``end``.

    Args:
        t: time since the manoeuvre began [s] (any shape).
        duration: T [s] (> 0).
        start, end: lateral positions [m].

    Returns:
        ``(y [m], dy/dt [m/s], d^2y/dt^2 [m/s^2])``, broadcast shapes.
    """
    tau = jnp.clip(t / duration, 0.0, 1.0)
    dy = end - start
    tau2 = tau * tau
    shape = tau2 * tau * (10.0 + tau * (-15.0 + 6.0 * tau))
    shape_d = 30.0 * tau2 * (1.0 - tau) ** 2
    shape_dd = 60.0 * tau * (1.0 - tau) * (1.0 - 2.0 * tau)
    return start + dy * shape, dy * shape_d / duration, dy * shape_dd / duration**2
