"""Where the highD export puts the vehicles: highD's image frame (lane markings ``MARGIN`` m from the image top,
the two carriageways ``MEDIAN`` m apart), the boxes and upper-left corners as written (rounded to the decimals of
the files), the centres and lanes an importer will read back, and the neighbours and headways highD derives from
the positions of the vehicles of a frame (``hybrid.data.recorded.highd_export`` has the conventions)."""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from hybrid.data.recorded.lanes import lane_of
from hybrid.data.recorded.neighbours import neighbours_from_positions

MARGIN = 2.0
"""Distance from the image top to the first upper lane marking [m]."""
MEDIAN = 4.0
"""Distance between the two carriageways [m]."""


def shortest_decimal(value: float) -> str:
    """``value`` in the shortest decimal notation that reads back as the same float."""
    return np.format_float_positional(float(value), trim="-")


def as_written(values, decimals: int) -> np.ndarray:
    """``values`` rounded to ``decimals`` decimals, as written (``+ 0.0``: no ``-0.00`` in the files)."""
    scale = 10.0**decimals
    return np.round(np.asarray(values, np.float64) * scale) / scale + 0.0


class ImageLayout(NamedTuple):
    """The vehicle rows as written, in the image frame (module docstring): lane markings ``upper, lower`` [m],
    box sizes ``length, width`` and upper-left corners ``x, y`` [m] (rounded), the centre as an importer reads it
    (``x_read`` in the image, ``px_read`` in the road frame) [m], ``lane`` and ``lane_id``, the image velocities
    as written ``x_velocity, y_velocity`` and the road-frame ones ``vx, vy`` [m/s], ``sign`` (-1 on the upper
    carriageway, whose x axis points against the motion) and ``px_offset`` [m]; arrays ``[N]``."""

    upper: np.ndarray
    lower: np.ndarray
    length: np.ndarray
    width: np.ndarray
    x: np.ndarray
    y: np.ndarray
    x_read: np.ndarray
    px_read: np.ndarray
    lane: np.ndarray
    lane_id: np.ndarray
    x_velocity: np.ndarray
    y_velocity: np.ndarray
    vx: np.ndarray
    vy: np.ndarray
    sign: float
    px_offset: float


def image_layout(v: dict, road, driving_direction: int, decimals: int, ego_size, neighbour_size) -> ImageLayout:
    """The markings, boxes, positions and lanes as written, from the vehicle rows ``v`` (``[N]`` arrays ``px, py``
    [m], ``vx, vy`` [m/s], road frame, and box ``length, width`` [m]) on ``road``."""
    n_lanes, lane_width = int(road.n_lanes), float(road.lane_width)
    upper = MARGIN + lane_width * np.arange(n_lanes + 1)
    lower = upper[-1] + MEDIAN + lane_width * np.arange(n_lanes + 1)
    # the markings as an importer parses them
    upper = np.array([float(shortest_decimal(m)) for m in upper])
    lower = np.array([float(shortest_decimal(m)) for m in lower])
    length = as_written(v["length"], decimals)
    width = as_written(v["width"], decimals)
    if np.any(length <= 0) or np.any(width <= 0):
        raise ValueError(f"vehicle sizes {ego_size}, {neighbour_size} round to 0 at {decimals} decimals")
    up = driving_direction == 1
    sign = -1.0 if up else 1.0
    if up:
        x_shift = float(math.ceil(np.max(v["px"] + 0.5 * length)))
        x_centre = x_shift - v["px"]
        y_centre = upper[0] + v["py"]
    else:
        x_shift = float(math.ceil(-np.min(v["px"] - 0.5 * length)))
        x_centre = v["px"] + x_shift
        y_centre = lower[-1] - v["py"]
    x = as_written(x_centre - 0.5 * length, decimals)
    y = as_written(y_centre - 0.5 * width, decimals)
    x_read = x + 0.5 * length
    y_read = y + 0.5 * width
    py_read = (y_read - upper[0]) if up else (lower[-1] - y_read)
    boundaries = (upper - upper[0]) if up else (lower[-1] - lower[::-1])
    lane = lane_of(py_read, boundaries)
    lane_id = lane + 2 if up else len(upper) + len(lower) - lane
    return ImageLayout(
        upper, lower, length, width, x, y, x_read, sign * x_read, lane, lane_id,
        as_written(sign * v["vx"], decimals), as_written(-sign * v["vy"], decimals), v["vx"], v["vy"], sign,
        x_shift if not up else -x_shift,
    )


class Headways(NamedTuple):
    """Per vehicle row: neighbour track ``ids`` ``[N, 8]`` (0 = none) and, to the preceding vehicle, ``dhw``
    [m], ``thw``, ``ttc`` [s] and ``preceding_velocity`` [m/s] (0 where undefined, highD's sentinel)."""

    ids: np.ndarray
    dhw: np.ndarray
    thw: np.ndarray
    ttc: np.ndarray
    preceding_velocity: np.ndarray


def neighbours_and_headways(frame: np.ndarray, track_id: np.ndarray, image: ImageLayout, n_lanes: int,
                            decimals: int) -> Headways:
    """Neighbours of every vehicle row among the vehicles of its frame, and the headways to the preceding one."""
    neighbour_rows = neighbours_from_positions(frame, image.lane, image.px_read, image.length, n_lanes)
    ids = np.where(neighbour_rows >= 0, track_id[np.maximum(neighbour_rows, 0)], 0)
    preceding = neighbour_rows[:, 0]
    has_preceding = preceding >= 0
    p = np.maximum(preceding, 0)
    unit = 1.0 / 10.0**decimals
    length, px_read, x_velocity = image.length, image.px_read, image.x_velocity
    gap = (px_read[p] - 0.5 * length[p]) - (px_read + 0.5 * length)
    dhw = np.where(has_preceding, np.maximum(as_written(gap, decimals), unit), 0.0)
    speed = np.abs(x_velocity)
    thw = np.where(has_preceding & (speed > 0), dhw / np.where(speed > 0, speed, 1.0), 0.0)
    closing = speed - np.abs(x_velocity[p])
    ttc = np.where(has_preceding & (closing > 0), dhw / np.where(closing > 0, closing, 1.0), 0.0)
    thw, ttc = as_written(thw, decimals), as_written(ttc, decimals)
    thw = np.where(has_preceding & (speed > 0), np.maximum(thw, unit), 0.0)
    ttc = np.where(has_preceding & (closing > 0), np.maximum(ttc, unit), 0.0)
    preceding_velocity = np.where(has_preceding, x_velocity[p], 0.0)
    return Headways(ids, dhw, thw, ttc, preceding_velocity)
