"""Checks at the public boundary of ``dynamics``: run outside jit, skipped for traced values."""

from __future__ import annotations

import numpy as np
from jax import core as _jax_core


def is_concrete(value) -> bool:
    """True when ``value`` can be inspected now (not a tracer inside jit/vmap/grad)."""
    return not isinstance(value, _jax_core.Tracer)


def as_checked_array(value, name: str, shape: tuple | None = None) -> np.ndarray | None:
    """Return ``value`` as a float numpy array after checking finiteness and trailing shape.

    ``shape`` gives the expected trailing dimensions (leading batch dimensions are allowed).
    Returns ``None`` when ``value`` is traced, so jitted callers skip the check.
    """
    if not is_concrete(value):
        return None
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as err:
        raise TypeError(f"{name} must be an array of numbers, got {type(value).__name__}") from err
    if shape is not None:
        n = len(shape)
        if arr.ndim < n or tuple(arr.shape[arr.ndim - n :]) != tuple(shape):
            raise ValueError(
                f"{name} must have trailing shape {list(shape)} (leading batch dims allowed), "
                f"got shape {list(arr.shape)}"
            )
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite, got NaN or inf at index {_first_bad(arr)}")
    return arr


def check_positive_scalar(value, name: str) -> None:
    """Raise ``ValueError`` unless ``value`` is a finite number > 0 (skipped when traced)."""
    if not is_concrete(value):
        return
    arr = np.asarray(value, dtype=float)
    if arr.ndim != 0 or not np.isfinite(arr) or arr <= 0:
        raise ValueError(f"{name} must be a finite number > 0, got {value!r}")


def _first_bad(arr: np.ndarray) -> tuple:
    idx = np.argwhere(~np.isfinite(arr))
    return tuple(int(i) for i in idx[0]) if idx.size else ()
