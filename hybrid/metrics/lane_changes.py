"""Completed lane changes of the ego car and their reference moment, the lane exit of its bounding box.

A lane change is a move between two lanes in which the box is fully inside one lane, then (after frames in which
it is partly outside every lane) fully inside another. For each one:

* the *lane exit* is the first moment the box leaves the origin lane, interpolated linearly between the last frame
  with the box fully inside the origin lane and the next frame (as ``dynamics.road.lane_exit_time`` does);
* the *crossing* is the last frame before the box settles in the destination lane at which the box centre leaves
  the origin lane (``dynamics.road.lane_index`` changes), with the crossing time interpolated from ``y``.

A centre that pokes into the next lane and comes back is not a lane change; a centre that chatters across the
line before settling gives one lane change, whose exit is searched back to the last moment the box was fully
inside the origin lane. When an episode ends with the centre in another lane than the one the box was last
fully inside, the move counts as a lane change with ``settled`` False (the box had not settled yet).
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from ._checks import as_vector, check_lanes, check_positive, episode_layout

LANE_CHANGE_COLUMNS = (
    "exit_time",
    "crossing_time",
    "exit_index",
    "crossing_index",
    "origin_lane",
    "destination_lane",
    "settled",
)


def box_half_extent(psi: np.ndarray, length: float, width: float) -> np.ndarray:
    """Half of the lateral extent [m] of a ``length x width`` box [m] at heading ``psi`` [rad] (numpy)."""
    return 0.5 * (length * np.abs(np.sin(psi)) + width * np.abs(np.cos(psi)))


def lane_margin(road, lane: np.ndarray, y: np.ndarray, half: np.ndarray) -> np.ndarray:
    """Signed distance [m] from the box to the nearer edge of ``lane``: >= 0 while the box is fully inside."""
    right_edge = lane * road.lane_width
    return np.minimum(y - half - right_edge, right_edge + road.lane_width - (y + half))


def lane_changes(time, y, psi, road, length, width, *, episode=None) -> pd.DataFrame:
    """Every completed lane change in one episode (or in each episode of flat frames, with ``episode``).

    Args:
        time: ``[T]`` frame times [s], strictly increasing (within each episode).
        y: ``[T]`` lateral position of the box centre [m] (road frame: y to the left of the right edge).
        psi: ``[T]`` heading relative to the road [rad].
        road: the road (``dynamics.road.Road``, or anything with ``n_lanes`` and ``lane_width`` [m]); lane 0 is
            the right lane.
        length, width: bounding-box size [m].
        episode: optional ``[T]`` episode id per frame; episodes contiguous, each sorted by time.

    Returns:
        One row per lane change, in frame order, with columns ``episode`` (when given), ``exit_time`` [s] (the box
        leaves the origin lane), ``crossing_time`` [s] (the centre crosses the origin lane's edge),
        ``exit_index`` (row of the last frame with the box fully inside the origin lane), ``crossing_index`` (row
        of the first frame with the centre past that edge), ``origin_lane``, ``destination_lane`` and
        ``settled`` (the box got fully inside the destination lane before the episode ended). Row indices count
        over the arrays passed in (over all episodes).
    """
    check_lanes(road)
    time = as_vector(time, "time")
    n = time.shape[0]
    y = as_vector(y, "y", length=n)
    psi = as_vector(psi, "psi", length=n)
    length = check_positive(length, "length")
    width = check_positive(width, "width")
    layout = episode_layout(episode, time)

    half = box_half_extent(psi, length, width)
    centre_lane = np.clip(np.floor(y / road.lane_width), 0, road.n_lanes - 1).astype(np.int64)
    inside = lane_margin(road, centre_lane, y, half) >= 0.0
    settled_lane = np.where(inside, centre_lane, -1)

    events = {name: [] for name in LANE_CHANGE_COLUMNS}
    episodes = []
    for code, (lo, hi) in enumerate(zip(layout.start, layout.stop, strict=True)):
        rows = lo + np.flatnonzero(inside[lo:hi])
        lanes = settled_lane[rows]
        settled_flags = np.ones(rows.shape[0], dtype=bool)
        if rows.size and rows[-1] != hi - 1:
            # The episode ends with the box partly outside every lane: the centre's lane is where it ends up.
            rows = np.append(rows, hi - 1)
            lanes = np.append(lanes, centre_lane[hi - 1])
            settled_flags = np.append(settled_flags, False)
        for c in np.flatnonzero(lanes[1:] != lanes[:-1]):
            last_inside, end, origin = rows[c], rows[c + 1], lanes[c]
            segment = centre_lane[last_inside : end + 1]
            leaves = np.flatnonzero((segment[:-1] == origin) & (segment[1:] != origin))
            crossing = last_inside + 1 + leaves[-1]
            edge = (origin + (1 if y[crossing] > y[crossing - 1] else 0)) * road.lane_width
            pair = slice(crossing - 1, crossing + 1)
            events["crossing_time"].append(_interpolate_root(time[pair], y[pair] - edge))
            pair = slice(last_inside, last_inside + 2)
            events["exit_time"].append(_interpolate_root(time[pair], lane_margin(road, origin, y[pair], half[pair])))
            events["exit_index"].append(last_inside)
            events["crossing_index"].append(crossing)
            events["origin_lane"].append(origin)
            events["destination_lane"].append(lanes[c + 1])
            events["settled"].append(settled_flags[c + 1])
            episodes.append(code)

    table = pd.DataFrame(
        {
            "exit_time": np.asarray(events["exit_time"], dtype=np.float64),
            "crossing_time": np.asarray(events["crossing_time"], dtype=np.float64),
            "exit_index": np.asarray(events["exit_index"], dtype=np.int64),
            "crossing_index": np.asarray(events["crossing_index"], dtype=np.int64),
            "origin_lane": np.asarray(events["origin_lane"], dtype=np.int64),
            "destination_lane": np.asarray(events["destination_lane"], dtype=np.int64),
            "settled": np.asarray(events["settled"], dtype=bool),
        }
    )
    if episode is not None:
        table.insert(0, "episode", layout.ids[np.asarray(episodes, dtype=np.int64)])
    return table


def _interpolate_root(time: np.ndarray, value: np.ndarray) -> float:
    """Time at which ``value`` (``[2]``, changing sign) reaches 0 between two frames, linearly."""
    v0, v1 = value
    frac = v0 / (v0 - v1) if v0 != v1 else 0.0
    return float(time[0] + frac * (time[1] - time[0]))
