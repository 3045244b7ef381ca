"""A straight road along +x with N lanes of equal width; lane 0 is the right lane, y points left.

The right road edge is at y = 0, lane i spans ``[i w, (i + 1) w)`` and its centre is at ``(i + 1/2) w``.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ._validation import check_positive_scalar, is_concrete


class Road(NamedTuple):
    """Straight multi-lane road.

    Attributes:
        n_lanes: number of lanes (a Python int, fixed under jit: part of the pytree's structure).
        lane_width: lane width [m] (the pytree's one leaf: traced when a road is a compiled program's argument).
    """

    n_lanes: int = 2
    lane_width: float = 3.7


# A pytree whose lane count is structure and whose lane width is a leaf: passed to a compiled program as an
# argument, roads that differ only in width share one program (the width is traced), while the lane count, which
# sets array shapes and loop bounds, still selects its own.
jax.tree_util.register_pytree_node(
    Road, lambda road: ((road.lane_width,), road.n_lanes), lambda n_lanes, leaves: Road(n_lanes, leaves[0])
)


def check_road(road: Road) -> None:
    """Raise ``ValueError`` for a road without lanes or with a non-positive lane width."""
    if not isinstance(road, Road):
        raise TypeError(f"road must be a Road, got {type(road).__name__}")
    if is_concrete(road.n_lanes) and (int(road.n_lanes) != road.n_lanes or road.n_lanes < 1):
        raise ValueError(f"Road.n_lanes must be an integer >= 1, got {road.n_lanes!r}")
    check_positive_scalar(road.lane_width, "Road.lane_width")


def lane_centre(road: Road, lane):
    """Lateral position of the centre of ``lane`` (int or array) [m]."""
    return (jnp.asarray(lane) + 0.5) * road.lane_width


def lane_centres(road: Road):
    """``[n_lanes]`` lateral positions of all lane centres [m]."""
    return (jnp.arange(road.n_lanes) + 0.5) * road.lane_width


def road_width(road: Road):
    """Total width of the carriageway [m]."""
    return road.n_lanes * road.lane_width


def lane_index(road: Road, y):
    """Lane containing lateral position ``y`` [m], clipped to ``[0, n_lanes - 1]`` (int32 array)."""
    lane = jnp.floor(jnp.asarray(y) / road.lane_width).astype(jnp.int32)
    return jnp.clip(lane, 0, road.n_lanes - 1)


def lateral_offset(road: Road, y):
    """Offset of ``y`` from the centre of its own lane [m] (positive to the left)."""
    return jnp.asarray(y) - lane_centre(road, lane_index(road, y))


def on_road(road: Road, y):
    """True where ``y`` lies on the carriageway ``[0, n_lanes w]``."""
    y = jnp.asarray(y)
    return (y >= 0.0) & (y <= road_width(road))


def box_lateral_half_extent(psi, length, width):
    """Half of the lateral extent [m] of a ``length x width`` box rotated by heading ``psi``."""
    return 0.5 * (length * jnp.abs(jnp.sin(psi)) + width * jnp.abs(jnp.cos(psi)))


def box_outside_lane(road: Road, lane, y, psi, length, width):
    """True where any corner of the vehicle's bounding box lies outside ``lane``.

    Args:
        lane: lane index (int or array broadcastable with ``y``).
        y, psi: lateral position of the box centre [m] and heading [rad].
        length, width: box size [m].
    """
    half = box_lateral_half_extent(psi, length, width)
    right_edge = jnp.asarray(lane) * road.lane_width
    left_edge = right_edge + road.lane_width
    y = jnp.asarray(y)
    return (y - half < right_edge) | (y + half > left_edge)


def lane_exit_time(road: Road, t, y, psi, length, width, lane=None):
    """First time the bounding box leaves ``lane`` (default: the lane at ``t[0]``), per trajectory.

    The crossing time is interpolated linearly between samples. This is the lane-exit moment used as
    the reference event for lane-change anticipation.

    Args:
        t: ``[T]`` sample times [s].
        y, psi: ``[..., T]`` lateral positions [m] and headings [rad].
        length, width: box size [m].
        lane: ``[...]`` lane to leave; default ``lane_index(y[..., 0])``.

    Returns:
        ``[...]`` exit time [s], NaN where the box never leaves the lane.
    """
    check_road(road)
    t, y, psi = jnp.asarray(t), jnp.asarray(y), jnp.asarray(psi)
    if is_concrete(t) and (t.ndim != 1 or y.shape[-1] != t.shape[0] or psi.shape != y.shape):
        raise ValueError(
            f"t must be [T] and y, psi [..., T] with equal shapes; got t {list(np.shape(t))}, "
            f"y {list(y.shape)}, psi {list(psi.shape)}"
        )
    if lane is None:
        lane = lane_index(road, y[..., 0])
    lane = jnp.asarray(lane)[..., None]
    half = box_lateral_half_extent(psi, length, width)
    right_edge = lane * road.lane_width
    # Signed margin to the nearer lane edge: negative once the box pokes out.
    margin = jnp.minimum(y - half - right_edge, right_edge + road.lane_width - (y + half))
    outside = margin < 0.0
    first = jnp.argmax(outside, axis=-1)
    ever = jnp.any(outside, axis=-1)
    prev = jnp.maximum(first - 1, 0)
    m_prev = jnp.take_along_axis(margin, prev[..., None], axis=-1)[..., 0]
    m_first = jnp.take_along_axis(margin, first[..., None], axis=-1)[..., 0]
    denom = m_prev - m_first
    frac = jnp.where((first > 0) & (denom > 0), m_prev / jnp.where(denom > 0, denom, 1.0), 0.0)
    time = t[prev] + frac * (t[first] - t[prev])
    return jnp.where(ever, time, jnp.nan)
