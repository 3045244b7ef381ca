"""Linear-Gaussian motion models in 2-D with exactly discretised white-noise process noise.

States are ordered by derivative, then axis:

- constant velocity: ``[px, py, vx, vy]`` (m, m/s);
- constant acceleration: ``[px, py, vx, vy, ax, ay]`` (m, m/s, m/s²).

The highest derivative is driven by continuous white noise of spectral density ``noise_intensity``
per axis (constant velocity: white acceleration, m²/s³; constant acceleration: white jerk, m²/s⁵).
The discrete covariance ``Q = ∫_0^dt e^{Aτ} G q G^T e^{A^T τ} dτ`` is exact for any ``dt``.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from estimation import _validation as v


class MotionModel(NamedTuple):
    """The transition of a linear-Gaussian motion model over one step.

    Attributes:
        transition_matrix: ``[D, D]`` ``F``.
        transition_cov: ``[D, D]`` ``Q``, positive semi-definite.
    """

    transition_matrix: jax.Array
    transition_cov: jax.Array


def _integrated_chain(dt, noise_intensity, order: int) -> MotionModel:
    """Chain of ``order`` integrators per axis, two axes, white noise on the last derivative."""
    dt = jnp.asarray(dt, dtype=jnp.result_type(dt, float))
    q = jnp.asarray(noise_intensity, dtype=dt.dtype)
    # One axis: F[i, j] = dt^(j-i) / (j-i)!, Q[i, j] = q dt^(2n-1-i-j) / ((2n-1-i-j) (n-1-i)! (n-1-j)!)
    n = order
    transition_1d = jnp.stack([
        jnp.stack([dt ** (j - i) / math.factorial(j - i) if j >= i else jnp.zeros_like(dt)
                   for j in range(n)])
        for i in range(n)])
    cov_1d = jnp.stack([
        jnp.stack([q * dt ** (2 * n - 1 - i - j)
                   / ((2 * n - 1 - i - j) * math.factorial(n - 1 - i) * math.factorial(n - 1 - j))
                   for j in range(n)])
        for i in range(n)])
    identity = jnp.eye(2, dtype=dt.dtype)
    return MotionModel(jnp.kron(transition_1d, identity), jnp.kron(cov_1d, identity))


def _check(dt, noise_intensity) -> None:
    v.check_positive("dt", dt)
    if not v.is_traced(noise_intensity):
        v.check_finite("noise_intensity", noise_intensity)
        if float(jnp.min(jnp.asarray(noise_intensity))) < 0:
            raise ValueError(f"noise_intensity: expected >= 0, got {noise_intensity}")
    for name, value in (("dt", dt), ("noise_intensity", noise_intensity)):
        if jnp.ndim(value) != 0:
            raise ValueError(f"{name}: expected a scalar, got shape {jnp.shape(value)}")


def constant_velocity(dt, noise_intensity) -> MotionModel:
    """Constant-velocity model, state ``[px, py, vx, vy]``, white acceleration noise.

    Args:
        dt: step in s (> 0).
        noise_intensity: spectral density of the acceleration noise per axis, m²/s³ (>= 0).

    Returns:
        `MotionModel` with ``F, Q`` of shape ``[4, 4]``; differentiable in both arguments.
    """
    _check(dt, noise_intensity)
    return _integrated_chain(dt, noise_intensity, order=2)


def constant_acceleration(dt, noise_intensity) -> MotionModel:
    """Constant-acceleration model, state ``[px, py, vx, vy, ax, ay]``, white jerk noise.

    Args:
        dt: step in s (> 0).
        noise_intensity: spectral density of the jerk noise per axis, m²/s⁵ (>= 0).

    Returns:
        `MotionModel` with ``F, Q`` of shape ``[6, 6]``; differentiable in both arguments.
    """
    _check(dt, noise_intensity)
    return _integrated_chain(dt, noise_intensity, order=3)
