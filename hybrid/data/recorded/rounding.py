"""How finely a recording writes its numbers, and what that rounding adds to the measurement noise.

A recording written as text rounds each value to a fixed number of decimals (highD: two, so centimetres and
centimetres per second). The rounding error of a value written with step ``s`` is uniform on ``[-s/2, s/2]``, of
variance ``s^2 / 12``; a position computed from two written values (highD's centre ``y + height / 2``) carries
both. A model fitted on exact states (the simulator's) has measurement noise far below that, and reads every
rounding error as motion; `hybrid.models.HybridModel.with_measurement_rounding` adds it back.
"""

from __future__ import annotations

import numpy as np

MAX_DECIMALS = 6
"""The finest step ``decimal_step`` looks for: ``10**-MAX_DECIMALS``."""
TOLERANCE = 1e-4
"""How far (in steps) a value may be from a whole multiple of a step and still count as written with it."""


def decimal_step(values, max_decimals: int = MAX_DECIMALS) -> float:
    """The coarsest step ``10**-d`` (``d = 0 .. max_decimals``) of which every finite value of ``values`` is a whole
    multiple, as a file written with ``d`` decimals holds them; 0.0 when there is none (values written in full) or
    no finite value. Values parsed as float64 are whole multiples to about ``1e-12`` steps."""
    v = np.asarray(values, np.float64).ravel()
    v = v[np.isfinite(v)]
    if v.size == 0:
        return 0.0
    for d in range(max_decimals + 1):
        scaled = v * 10.0**d
        if np.all(np.abs(scaled - np.round(scaled)) <= TOLERANCE):
            return 10.0**-d
    return 0.0


def rounding_std(*steps: float, weights=None) -> float:
    """Standard deviation of ``sum_i w_i e_i`` with ``e_i`` independent rounding errors of step ``steps[i]``
    (``weights`` default 1 each): ``sqrt(sum_i w_i^2 s_i^2 / 12)``."""
    s = np.asarray(steps, np.float64)
    w = np.ones_like(s) if weights is None else np.asarray(weights, np.float64)
    return float(np.sqrt(np.sum((w * s) ** 2) / 12.0))


__all__ = ["MAX_DECIMALS", "TOLERANCE", "decimal_step", "rounding_std"]
