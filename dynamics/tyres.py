"""Lateral tyre force per axle as a function of slip angle: linear, Dugoff, simplified Pacejka.

Sign convention: a positive slip angle gives a positive (leftward, +y body) force. All models share the
cornering stiffness ``C_alpha`` at small slip, so they agree in the linear range.
"""

from __future__ import annotations

import jax.numpy as jnp

LINEAR = "linear"
DUGOFF = "dugoff"
PACEJKA = "pacejka"
TYRE_MODELS = (LINEAR, DUGOFF, PACEJKA)


def check_tyre_model(tyre: str) -> None:
    """Raise ``ValueError`` unless ``tyre`` names a known tyre model."""
    if tyre not in TYRE_MODELS:
        raise ValueError(f"tyre must be one of {TYRE_MODELS}, got {tyre!r}")


def lateral_force(
    slip,
    cornering_stiffness,
    normal_load,
    friction,
    shape=1.3507,
    curvature=-0.00747,
    tyre: str = LINEAR,
):
    """Axle lateral force [N].

    Args:
        slip: slip angle alpha [rad] (the linear model takes the small-angle slip, the others the true angle).
        cornering_stiffness: C_alpha at the current load [N/rad].
        normal_load: vertical load F_z on the axle [N].
        friction: peak friction coefficient mu [-].
        shape, curvature: magic-formula C and E (Pacejka only); B = C_alpha / (C mu F_z).
        tyre: ``"linear"``, ``"dugoff"`` or ``"pacejka"`` (a Python string, fixed under jit).
    """
    check_tyre_model(tyre)
    if tyre == LINEAR:
        return cornering_stiffness * slip
    peak = friction * jnp.maximum(normal_load, 0.0)
    if tyre == DUGOFF:
        tan_slip = jnp.tan(slip)
        demand = 2.0 * cornering_stiffness * jnp.abs(tan_slip)
        saturated = demand > peak
        ratio = peak / jnp.where(saturated, demand, 1.0)
        scale = jnp.where(saturated, (2.0 - ratio) * ratio, 1.0)
        return cornering_stiffness * tan_slip * scale
    safe_peak = jnp.maximum(peak, 1e-6)
    stiffness_factor = cornering_stiffness / (shape * safe_peak)
    bx = stiffness_factor * slip
    return peak * jnp.sin(shape * jnp.arctan(bx - curvature * (bx - jnp.arctan(bx))))
