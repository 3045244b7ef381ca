"""Lanes of a recording from its lane markings: the lane of a lateral position, and the ``Road`` of one or more
carriageways."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from dynamics.road import Road


def lane_of(y: np.ndarray, boundaries: np.ndarray) -> np.ndarray:
    """Lane ``[N]`` (0 = rightmost) of lateral positions ``y`` [m] given the ``[n_lanes + 1]`` increasing marking
    positions (0 = the right edge); a position on a marking counts in the lane to its left; clipped to
    ``[0, n_lanes - 1]``."""
    n_lanes = len(boundaries) - 1
    return np.clip(np.searchsorted(boundaries, y, side="right") - 1, 0, n_lanes - 1).astype(np.int64)


def road_from_boundaries(boundary_sets: Sequence[np.ndarray]) -> Road:
    """``Road(n_lanes, mean lane width)`` over one or more carriageways with the same number of lanes."""
    widths = np.concatenate([np.diff(b) for b in boundary_sets])
    return Road(int(len(boundary_sets[0]) - 1), float(np.mean(widths)))
