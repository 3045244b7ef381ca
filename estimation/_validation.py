"""Checks at the public boundary of `estimation`, run outside jit.

Shape checks always run (shapes are static even under `jax.jit`). Value checks (finiteness, positive
definiteness, transition rows) need concrete numbers, so they are skipped when an argument is a tracer:
users can still `jit`, `vmap` and `grad` the public functions, and then the values are their business.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


def is_traced(*values) -> bool:
    """True when any leaf of ``values`` is a JAX tracer (inside jit, vmap or grad)."""
    leaves = jax.tree_util.tree_leaves(values)
    return any(isinstance(leaf, jax.core.Tracer) for leaf in leaves)


def as_float_array(name: str, value, ndim: int | tuple[int, ...] | None = None) -> jax.Array:
    """``value`` as a floating JAX array, with ``ndim`` (one number or a tuple of allowed ones)."""
    if value is None:
        raise TypeError(f"{name}: expected an array, got None")
    if isinstance(value, jax.core.Tracer):
        array = value
    else:
        try:
            array = jnp.asarray(value)
        except (TypeError, ValueError) as err:
            raise TypeError(f"{name}: expected a numeric array, got {type(value).__name__}") from err
    if not (jnp.issubdtype(array.dtype, jnp.floating) or jnp.issubdtype(array.dtype, jnp.integer)
            or array.dtype == jnp.bool_):
        raise TypeError(f"{name}: expected a real numeric array, got dtype {array.dtype}")
    if not jnp.issubdtype(array.dtype, jnp.floating):
        array = array.astype(jnp.result_type(float))
    if ndim is not None:
        allowed = (ndim,) if isinstance(ndim, int) else tuple(ndim)
        if array.ndim not in allowed:
            wanted = " or ".join(str(n) for n in allowed)
            raise ValueError(f"{name}: expected {wanted} dimensions, got shape {tuple(array.shape)}")
    return array


def check_shape(name: str, array, expected: tuple) -> None:
    """Raise unless ``array.shape`` matches ``expected`` (``None`` entries match any size)."""
    shape = tuple(array.shape)
    matches = len(shape) == len(expected) and all(
        e is None or e == s for s, e in zip(shape, expected, strict=True))
    if not matches:
        wanted = "[" + ", ".join("*" if e is None else str(e) for e in expected) + "]"
        raise ValueError(f"{name}: expected shape {wanted}, got {list(shape)}")


def check_finite(name: str, array) -> None:
    """Raise if a concrete ``array`` holds NaN or infinity."""
    if is_traced(array):
        return
    if not np.all(np.isfinite(np.asarray(array))):
        raise ValueError(f"{name}: expected finite values, got NaN or infinity")


def check_positive(name: str, value) -> None:
    """Raise unless a concrete ``value`` is finite and > 0 everywhere."""
    if is_traced(value):
        return
    array = np.asarray(value)
    if not (np.all(np.isfinite(array)) and np.all(array > 0)):
        raise ValueError(f"{name}: expected finite values > 0, got {array}")


def check_probability(name: str, value) -> None:
    """Raise unless a concrete ``value`` lies in [0, 1]."""
    if is_traced(value):
        return
    array = np.asarray(value)
    if not (np.all(np.isfinite(array)) and np.all((array >= 0) & (array <= 1))):
        raise ValueError(f"{name}: expected a probability in [0, 1], got {array}")


def check_covariance(name: str, cov, *, strict: bool = True) -> None:
    """Raise unless a concrete ``cov [..., N, N]`` is square, finite, symmetric and positive definite.

    ``strict=False`` accepts positive semi-definite matrices (process noise may be singular).
    """
    if cov.ndim < 2 or cov.shape[-1] != cov.shape[-2]:
        raise ValueError(f"{name}: expected square matrices [..., N, N], got shape {list(cov.shape)}")
    if is_traced(cov):
        return
    matrix = np.asarray(cov, dtype=np.float64)
    if not np.all(np.isfinite(matrix)):
        raise ValueError(f"{name}: expected a finite covariance, got NaN or infinity")
    scale = max(float(np.max(np.abs(matrix), initial=0.0)), np.finfo(np.float64).tiny)
    tolerance = 1e-6 * scale if cov.dtype == jnp.float32 else 1e-9 * scale
    if not np.allclose(matrix, np.swapaxes(matrix, -1, -2), rtol=0.0, atol=tolerance):
        raise ValueError(f"{name}: expected a symmetric covariance")
    eigenvalues = np.linalg.eigvalsh(matrix)
    smallest = float(np.min(eigenvalues))
    if strict and smallest <= 0.0:
        raise ValueError(f"{name}: expected a positive definite covariance, smallest eigenvalue "
                         f"is {smallest:.3g}")
    if not strict and smallest < -tolerance:
        raise ValueError(f"{name}: expected a positive semi-definite covariance, smallest "
                         f"eigenvalue is {smallest:.3g}")


def check_log_probabilities(name: str, log_probs, axis: int = -1) -> None:
    """Raise unless concrete log probabilities have no NaN or +inf, allow something along ``axis`` and are
    normalised there (probabilities summing to 1 within 1e-9 in float64, 1e-4 otherwise).

    Used for log initial probabilities ``[K]`` and log transition matrices ``[..., K, K]`` whose rows
    (``axis=-1``) must each allow at least one next mode (-inf marks a forbidden one).
    """
    if is_traced(log_probs):
        return
    array = np.asarray(log_probs)
    if np.any(np.isnan(array)) or np.any(array == np.inf):
        raise ValueError(f"{name}: expected log probabilities (finite or -inf), got NaN or +inf")
    allowed = np.any(np.isfinite(array), axis=axis)
    if not np.all(allowed):
        where = np.argwhere(~allowed)[0].tolist()
        raise ValueError(f"{name}: every row must allow at least one mode, but row at index {where} is "
                         "all -inf (it allows nothing)")
    tolerance = 1e-9 if array.dtype == np.float64 else 1e-4
    totals = np.sum(np.exp(array.astype(np.float64)), axis=axis)
    off = np.abs(totals - 1.0) > tolerance
    if np.any(off):
        where = np.argwhere(off)[0].tolist()
        raise ValueError(f"{name}: expected normalised log probabilities (each row's probabilities sum to 1 "
                         f"within {tolerance:g}), but row at index {where} sums to {totals[tuple(where)]:.6g}")


def measurement_mask(name: str, mask, measurements: jax.Array, *,
                     nan_is_missing: bool = True) -> jax.Array:
    """A boolean mask ``[T, M]`` from ``mask`` (``None``, ``[T]`` or ``[T, M]``) and NaN in measurements.

    A component is observed where the mask says so and (if ``nan_is_missing``) the measurement is
    finite.
    """
    finite = jnp.isfinite(measurements) if nan_is_missing else jnp.ones(measurements.shape, bool)
    if mask is None:
        return finite
    mask = jnp.asarray(mask)
    if mask.dtype != jnp.bool_:
        if not is_traced(mask) and not np.all(np.isin(np.asarray(mask), (0, 1))):
            raise ValueError(f"{name}: expected a boolean mask (or 0/1), got other values")
        mask = mask.astype(bool)
    t, m = measurements.shape
    if mask.shape == (t,):
        mask = jnp.broadcast_to(mask[:, None], (t, m))
    elif mask.shape != (t, m):
        raise ValueError(f"{name}: expected shape [{t}] or [{t}, {m}] to match measurements, "
                         f"got {list(mask.shape)}")
    return mask & finite
