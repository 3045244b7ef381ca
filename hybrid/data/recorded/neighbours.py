"""Neighbours of a recording's vehicles in eight slots per frame, in the order ``NEIGHBOUR_SLOTS``; "left" means
toward higher lane index (lane 0 is the rightmost lane in the direction of travel).

* ``neighbours_from_positions`` finds them from lanes and longitudinal positions (NGSIM, which records none for
  adjacent lanes).
* ``neighbour_columns``: truth ``nb{i}_present, nb{i}_x, nb{i}_y, nb{i}_vx, nb{i}_vy`` (the recorded centres and
  road-frame velocities, NaN where absent) plus ``nb{i}_id`` (the source's vehicle id, -1 where absent). The
  tracked columns ``nb{i}_tracked, nb{i}_track_x, ...`` are the same values: a recorded track is what a
  sensor-and-tracker pipeline would hand to the features. They are the same numpy arrays as the truth columns
  (no copy), so treat the frame columns as read-only.
"""

from __future__ import annotations

import numpy as np

NEIGHBOUR_SLOTS = (
    "preceding",
    "following",
    "left_preceding",
    "left_alongside",
    "left_following",
    "right_preceding",
    "right_alongside",
    "right_following",
)
"""Order of the neighbour slots ``nb0 ... nb7`` of an imported dataset."""

N_SLOTS = len(NEIGHBOUR_SLOTS)


def _composite(group: np.ndarray, value: np.ndarray, low: float, span: float) -> np.ndarray:
    """One sortable key per row: the group (a lane at one moment) first, then the value within it."""
    return group.astype(np.float64) * span + (value - low)


def neighbours_from_positions(
    instant: np.ndarray, lane: np.ndarray, x: np.ndarray, length: np.ndarray, n_lanes: int
) -> np.ndarray:
    """Rows of the neighbours in the eight ``NEIGHBOUR_SLOTS`` of every row, from lanes and positions.

    Rows with equal ``instant`` are the vehicles on the road at one moment. In the ego's lane, ``preceding`` and
    ``following`` are the nearest centres ahead and behind. In an adjacent lane, ``*_preceding`` is the first
    vehicle whose rear is ahead of the ego's front, ``*_following`` the last whose front is behind the ego's
    rear, and ``*_alongside`` the one overlapping the ego longitudinally (of the two vehicles whose centres
    enclose the ego's, the nearer that overlaps).

    Args:
        instant: ``[N]`` integer moment of each row (rows of one moment are compared).
        lane: ``[N]`` lane (0 = rightmost, ``< n_lanes``).
        x: ``[N]`` longitudinal centre [m].
        length: ``[N]`` vehicle length [m].
        n_lanes: number of lanes.

    Returns:
        ``[N, 8]`` int64 row indices, -1 where a slot is empty.
    """
    instant = np.asarray(instant, np.int64)
    lane = np.asarray(lane, np.int64)
    x = np.asarray(x, np.float64)
    half = 0.5 * np.asarray(length, np.float64)
    n = len(x)
    out = np.full((n, N_SLOTS), -1, np.int64)
    if n == 0:
        return out
    group = (instant - instant.min()) * n_lanes + lane
    rear, front = x - half, x + half
    low = float(min(rear.min(), x.min())) - 1.0
    span = float(max(front.max(), x.max())) - low + 1.0
    sorted_keys = {}  # name -> (keys, order, groups), rows sorted by (group, value)
    for name, value in (("centre", x), ("rear", rear), ("front", front)):
        key = _composite(group, value, low, span)
        order = np.argsort(key, kind="stable")
        sorted_keys[name] = (key[order], order, group[order])
    out[:, 0], out[:, 1] = _same_lane(sorted_keys["centre"], group)
    for side, first_slot in ((1, 2), (-1, 5)):
        target = lane + side
        has_lane = (target >= 0) & (target < n_lanes)
        out[:, first_slot : first_slot + 3] = _adjacent_lane(
            sorted_keys, group + side, has_lane, x, half, rear, front, low, span
        )
    return out


def _same_lane(by_centre: tuple, group: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(preceding, following)`` ``[N]``: the rows next ahead and behind in the ego's own group, -1 if none;
    ``by_centre`` is ``(keys, order, groups)`` of the rows sorted by group and centre."""
    n = len(group)
    _, order, groups = by_centre
    position = np.empty(n, np.int64)
    position[order] = np.arange(n)
    ahead, behind = position + 1, position - 1
    ok_ahead = (ahead < n) & (groups[np.minimum(ahead, n - 1)] == group)
    ok_behind = (behind >= 0) & (groups[np.maximum(behind, 0)] == group)
    return (np.where(ok_ahead, order[np.minimum(ahead, n - 1)], -1),
            np.where(ok_behind, order[np.maximum(behind, 0)], -1))


def _adjacent_lane(sorted_keys: dict, target_group, has_lane, x, half, rear, front, low, span) -> np.ndarray:
    """``[N, 3]`` rows of the preceding, alongside and following vehicle in ``target_group`` (the adjacent lane
    at the same moment), -1 if none or where ``has_lane`` is False."""
    n = len(x)
    out = np.empty((n, 3), np.int64)
    # preceding: first rear strictly ahead of the ego's front
    keys, order, groups = sorted_keys["rear"]
    i = np.searchsorted(keys, _composite(target_group, front, low, span), side="right")
    ok = has_lane & (i < n) & (groups[np.minimum(i, n - 1)] == target_group)
    out[:, 0] = np.where(ok, order[np.minimum(i, n - 1)], -1)
    # following: last front strictly behind the ego's rear
    keys, order, groups = sorted_keys["front"]
    i = np.searchsorted(keys, _composite(target_group, rear, low, span), side="left") - 1
    ok = has_lane & (i >= 0) & (groups[np.maximum(i, 0)] == target_group)
    out[:, 2] = np.where(ok, order[np.maximum(i, 0)], -1)
    # alongside: overlapping, nearest centre of the two around the ego's centre
    keys, order, groups = sorted_keys["centre"]
    i = np.searchsorted(keys, _composite(target_group, x, low, span), side="left")
    best = np.full(n, -1, np.int64)
    best_distance = np.full(n, np.inf)
    for j in (i - 1, i):
        jc = np.clip(j, 0, n - 1)
        row = order[jc]
        ok = has_lane & (j >= 0) & (j < n) & (groups[jc] == target_group)
        distance = np.abs(x[row] - x)
        ok &= distance < half[row] + half
        better = ok & (distance < best_distance)
        best = np.where(better, row, best)
        best_distance = np.where(better, distance, best_distance)
    out[:, 1] = best
    return out


def neighbour_columns(rows: np.ndarray, x, y, vx, vy, vehicle_id) -> dict:
    """Truth and tracked neighbour columns (module docstring) from ``[N, 8]`` neighbour rows (-1 = empty).

    ``x, y, vx, vy`` are every row's road-frame centre [m] and velocity [m/s], ``vehicle_id`` the source's
    vehicle ids, all ``[R]`` over the rows ``rows`` points into.
    """
    sources = {name: np.asarray(v, np.float32) for name, v in (("x", x), ("y", y), ("vx", vx), ("vy", vy))}
    vehicle_id = np.asarray(vehicle_id, np.int32)
    columns = {}
    for slot in range(rows.shape[1]):
        r = rows[:, slot]
        absent = r < 0
        safe = np.where(absent, 0, r)
        columns[f"nb{slot}_present"] = ~absent
        ids = vehicle_id[safe]
        ids[absent] = -1
        columns[f"nb{slot}_id"] = ids
        for name, values in sources.items():
            gathered = values[safe]
            gathered[absent] = np.nan
            columns[f"nb{slot}_{name}"] = gathered
    for slot in range(rows.shape[1]):
        columns[f"nb{slot}_tracked"] = columns[f"nb{slot}_present"]
        for name in ("x", "y", "vx", "vy"):
            columns[f"nb{slot}_track_{name}"] = columns[f"nb{slot}_{name}"]
    return columns

