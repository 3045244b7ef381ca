"""Checks at the public boundary of the continuous-time model pieces, run outside jit.

Shape checks always run; value checks need concrete numbers and are skipped for tracers, so the public
functions can still be jitted, vmapped and differentiated.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


def is_traced(*values) -> bool:
    """True when any leaf of ``values`` is a JAX tracer (inside jit, vmap or grad)."""
    return any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree_util.tree_leaves(values))


def float_array(name: str, value, ndim: int) -> jax.Array:
    """``value`` as a real JAX array with ``ndim`` dimensions (TypeError / ValueError naming ``name``)."""
    if value is None:
        raise TypeError(f"{name}: expected an array, got None")
    array = value if isinstance(value, jax.core.Tracer) else jnp.asarray(value)
    if not (jnp.issubdtype(array.dtype, jnp.floating) or jnp.issubdtype(array.dtype, jnp.integer)):
        raise TypeError(f"{name}: expected a real numeric array, got dtype {array.dtype}")
    if array.ndim != ndim:
        raise ValueError(f"{name}: expected {ndim} dimensions, got shape {tuple(array.shape)}")
    return array


def check_finite(name: str, array) -> None:
    """Raise if a concrete ``array`` holds NaN or infinity."""
    if not is_traced(array) and not np.all(np.isfinite(np.asarray(array))):
        raise ValueError(f"{name}: expected finite values, got NaN or infinity")


def check_positive(name: str, array) -> None:
    """Raise unless every value of a concrete ``array`` is > 0."""
    if not is_traced(array) and not np.all(np.asarray(array) > 0):
        raise ValueError(f"{name}: expected values > 0, got {np.asarray(array)}")


def check_step(name: str, dt) -> jax.Array:
    """``dt`` as a scalar array; a concrete one must be finite and > 0 [s]."""
    step = float_array(name, dt, 0)
    if not is_traced(step) and not (np.isfinite(float(step)) and float(step) > 0.0):
        raise ValueError(f"{name}: expected a finite step > 0 [s], got {float(step)}")
    return step
