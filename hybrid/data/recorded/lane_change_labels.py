"""Lane changes of a recording and the labels derived from them (``LabelRule``, ``label_lane_changes``).

A lane change is a frame ``k`` whose lane differs from frame ``k - 1`` in the same episode. Its frames are
labelled CHANGE from the onset of lateral motion to settling: the two frames around the crossing, ``k - 1`` and
``k``, plus the run of frames before ``k - 1`` and after ``k`` whose lateral speed toward the new lane is at least
``lateral_speed_threshold``. Everything else is KEEP; PREPARE never appears (nobody pressed a button), so a mode
graph for recorded data needs the KEEP -> CHANGE edge. The segments of successive changes of one episode never
overlap: the onset of a change is searched back no further than the frame after the previous crossing, and the
earlier segment ends where the next begins (in one continuous double lane change, the frames after the first
crossing belong to the second change). Two moments are stored per change:

- the centre-line crossing: the time the vehicle centre crosses the marking between the two lanes (linear
  interpolation between frames ``k - 1`` and ``k``; the time of frame ``k`` if the positions do not bracket the
  marking, which can happen when the lane comes from the source rather than from the positions);
- the lane exit: the time the recorded (axis-aligned) bounding box first pokes over that marking, i.e. the box
  edge toward the new lane crosses it (interpolated; searched back from the crossing to the frame the vehicle
  entered the origin lane; NaN if the box was never inside the origin lane while observed).

Frame columns of the labels (``hybrid.data.recorded.frame_columns.ego_frame_columns``): ``lane_change_id`` (-1
outside CHANGE segments, else the 0-based index of the change within its episode), ``lane_change_direction`` (+1
left, -1 right, 0 outside), ``lane_exit_time`` and ``lane_crossing_time`` [s] (of the change a CHANGE frame
belongs to, NaN elsewhere). Episode columns (``episode_lane_change_columns``): ``n_lane_changes``,
``first_lane_exit_time``, ``first_lane_crossing_time`` [s] (NaN without a change), ``first_lane_change_direction``.
``hybrid.data.inputs.dataset_lane_changes`` collects one row per change from these columns.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from hybrid.data.recorded.episodes import row_bounds


class LabelRule(NamedTuple):
    """How lane-change labels are derived from a recorded track (see the module docstring).

    Attributes:
        lateral_speed_threshold: lateral speed toward the new lane above which a frame before or after the
            crossing counts as part of the change [m/s].
    """

    lateral_speed_threshold: float = 0.2

    def check(self) -> LabelRule:
        t = self.lateral_speed_threshold
        if not (isinstance(t, int | float) and math.isfinite(t) and t > 0):
            raise ValueError(f"LabelRule.lateral_speed_threshold must be a finite number > 0 [m/s], got {t!r}")
        return self


class LaneChanges(NamedTuple):
    """The lane changes found in a block of episodes, each field ``[C]``, in row order.

    Attributes:
        row: first row in the new lane (``k``).
        onset_row, settle_row: the CHANGE segment is rows ``onset_row:settle_row``.
        index_in_episode: 0 for an episode's first change, 1 for its second, ...
        direction: +1 left (to a higher lane index), -1 right.
        from_lane, to_lane: lanes (0 = rightmost).
        crossing_time: centre-line crossing [s].
        exit_time: lane exit of the bounding box [s], NaN if not observed.
        crossing_bracketed: whether frames ``k - 1`` and ``k`` lie on either side of the marking.
    """

    row: np.ndarray
    onset_row: np.ndarray
    settle_row: np.ndarray
    index_in_episode: np.ndarray
    direction: np.ndarray
    from_lane: np.ndarray
    to_lane: np.ndarray
    crossing_time: np.ndarray
    exit_time: np.ndarray
    crossing_bracketed: np.ndarray


class LaneChangeFrames(NamedTuple):
    """Per-frame results of ``label_lane_changes``, each ``[N]``: ``mode`` (KEEP=0 / CHANGE=2),
    ``lane_change_id``, ``lane_change_direction``, ``lane_exit_time``, ``lane_crossing_time``."""

    mode: np.ndarray
    lane_change_id: np.ndarray
    lane_change_direction: np.ndarray
    lane_exit_time: np.ndarray
    lane_crossing_time: np.ndarray


class _Segments(NamedTuple):
    """Where the lane changes of a block of episodes are, each ``[C]``: the first row ``k`` in the new lane,
    direction and lanes, the CHANGE rows ``onset:settle``, and the first row the exit search may look at."""

    k: np.ndarray
    direction: np.ndarray
    from_lane: np.ndarray
    to_lane: np.ndarray
    onset: np.ndarray
    settle: np.ndarray
    search_from: np.ndarray
    index_in_episode: np.ndarray


def _runs(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(start, end)`` ``[N]``: for a True entry, the first index and one past the last of its run of Trues."""
    n = len(mask)
    index = np.arange(n)
    start = np.maximum.accumulate(np.where(mask, -1, index)) + 1
    end = np.minimum.accumulate(np.where(mask, n, index)[::-1])[::-1]
    return start, end


def label_lane_changes(
    time: np.ndarray,
    y: np.ndarray,
    vy: np.ndarray,
    lane: np.ndarray,
    half_width: np.ndarray,
    boundaries: np.ndarray,
    boundary_set: np.ndarray,
    starts: np.ndarray,
    rule: LabelRule | None = None,
) -> tuple[LaneChanges, LaneChangeFrames]:
    """Lane changes, their moments and the KEEP/CHANGE labels of a block of episodes (module docstring).

    Args:
        time: ``[N]`` frame times [s].
        y: ``[N]`` lateral centre positions, road frame [m].
        vy: ``[N]`` lateral velocity, road frame [m/s].
        lane: ``[N]`` lane of each frame (0 = rightmost).
        half_width: ``[N]`` half the lateral extent of the bounding box [m].
        boundaries: ``[S, n_lanes + 1]`` marking positions of ``S`` carriageways, road frame [m].
        boundary_set: ``[N]`` which carriageway (row of ``boundaries``) each frame is on.
        starts: ``[E]`` first rows of the episodes (contiguous, in time order).
        rule: the labelling rule (default ``LabelRule()``).
    """
    rule = (LabelRule() if rule is None else rule).check()
    s = _segments(lane, vy, starts, rule.lateral_speed_threshold)
    marking_lane = np.where(s.direction > 0, s.from_lane + 1, s.from_lane)
    marking = boundaries[boundary_set[s.k - 1], marking_lane] if len(s.k) else np.zeros(0)
    crossing_time, bracketed = _crossing_times(time, y, s.k, s.direction, marking)
    exit_time = _lane_exit_times(time, y, half_width, s, marking)
    changes = LaneChanges(s.k, s.onset, s.settle, s.index_in_episode, s.direction, s.from_lane, s.to_lane,
                          crossing_time, exit_time, bracketed)
    return changes, _frame_labels(len(lane), changes)


def _segments(lane: np.ndarray, vy: np.ndarray, starts: np.ndarray, threshold: float) -> _Segments:
    """The lane changes (frames ``k`` whose lane differs from frame ``k - 1`` of the episode) and their CHANGE
    segments: from the onset of lateral motion toward the new lane to settling, never overlapping."""
    n = len(lane)
    first_row, end_row = row_bounds(starts, n)
    is_start = np.zeros(n, bool)
    is_start[starts] = True
    k = np.flatnonzero(np.r_[False, lane[1:] != lane[:-1]] & ~is_start)
    direction = np.sign(lane[k] - lane[k - 1]).astype(np.int64)
    from_lane, to_lane = lane[k - 1], lane[k]
    episode_first = first_row[k]
    same_as_previous = np.r_[False, episode_first[1:] == episode_first[:-1]]
    same_as_next = np.r_[episode_first[:-1] == episode_first[1:], False]
    previous_k = np.r_[-1, k[:-1]]
    lower = np.where(same_as_previous, previous_k + 1, episode_first)

    toward_left, toward_right = vy >= threshold, vy <= -threshold
    (left_start, left_end), (right_start, right_end) = _runs(toward_left), _runs(toward_right)
    left = direction > 0
    before, after = k - 1, k
    moving_before = np.where(left, toward_left[before], toward_right[before])
    onset = np.where(moving_before, np.where(left, left_start[before], right_start[before]), before)
    moving_after = np.where(left, toward_left[after], toward_right[after])
    settle = np.where(moving_after, np.where(left, left_end[after], right_end[after]), after + 1)
    onset = np.maximum(onset, lower)
    upper = np.where(same_as_next, np.r_[onset[1:], 0], end_row[k])
    settle = np.minimum(settle, upper)

    change_number = np.arange(len(k))
    first_of_episode = ~same_as_previous
    index_in_episode = change_number - np.maximum.accumulate(np.where(first_of_episode, change_number, 0))
    search_from = np.where(same_as_previous, previous_k, episode_first)
    return _Segments(k, direction, from_lane, to_lane, onset, settle, search_from, index_in_episode)


def _crossing_times(time, y, k, direction, marking) -> tuple[np.ndarray, np.ndarray]:
    """``(crossing_time [C] [s], bracketed [C])``: when the centre crosses the marking between frames ``k - 1``
    and ``k`` (interpolated), or the time of frame ``k`` where the two positions do not bracket the marking."""
    y0, y1 = y[k - 1], y[k]
    t0, t1 = time[k - 1], time[k]
    # a position on a marking belongs to the lane to its left (``lane_of``)
    bracketed = np.where(direction > 0, (y0 < marking) & (y1 >= marking), (y0 >= marking) & (y1 < marking))
    with np.errstate(divide="ignore", invalid="ignore"):
        fraction = np.where(bracketed, (marking - y0) / np.where(bracketed, y1 - y0, 1.0), 1.0)
    return t0 + fraction * (t1 - t0), bracketed


def _lane_exit_times(time, y, half_width, s: _Segments, marking) -> np.ndarray:
    """``[C]`` when the box edge toward the new lane last crossed the marking before ``k`` (interpolated),
    searched back to the previous change or the episode's start; NaN if it was never inside the origin lane."""
    exit_time = np.full(len(s.k), np.nan)
    for c in range(len(s.k)):
        lo = s.search_from[c]
        d, m = s.direction[c], marking[c]
        edge = y[lo : s.k[c] + 1] + d * half_width[lo : s.k[c] + 1]
        inside = np.flatnonzero(edge[:-1] < m if d > 0 else edge[:-1] >= m)
        if len(inside):
            j = inside[-1]
            e0, e1 = edge[j], edge[j + 1]
            frac = (m - e0) / (e1 - e0) if e1 != e0 else 1.0
            exit_time[c] = time[lo + j] + min(max(frac, 0.0), 1.0) * (time[lo + j + 1] - time[lo + j])
    return exit_time


def _frame_labels(n: int, changes: LaneChanges) -> LaneChangeFrames:
    """The ``[N]`` frame labels: CHANGE, the change's index, direction and moments over each segment."""
    mode = np.zeros(n, np.int8)
    change_id = np.full(n, -1, np.int16)
    change_direction = np.zeros(n, np.int8)
    frame_exit = np.full(n, np.nan)
    frame_crossing = np.full(n, np.nan)
    for c in range(len(changes.row)):
        rows = slice(changes.onset_row[c], changes.settle_row[c])
        mode[rows] = 2
        change_id[rows] = changes.index_in_episode[c]
        change_direction[rows] = changes.direction[c]
        frame_exit[rows] = changes.exit_time[c]
        frame_crossing[rows] = changes.crossing_time[c]
    return LaneChangeFrames(mode, change_id, change_direction, frame_exit, frame_crossing)


def episode_lane_change_columns(changes: LaneChanges, starts: np.ndarray, n: int) -> dict:
    """Episode columns ``n_lane_changes, first_lane_exit_time, first_lane_crossing_time,
    first_lane_change_direction`` ``[E]`` for the episodes starting at ``starts``."""
    episode_of_row = np.repeat(np.arange(len(starts)), np.diff(np.r_[starts, n]))
    episode = episode_of_row[changes.row]
    count = np.bincount(episode, minlength=len(starts))
    first = changes.index_in_episode == 0
    exit_time = np.full(len(starts), np.nan)
    crossing_time = np.full(len(starts), np.nan)
    direction = np.zeros(len(starts), np.int8)
    exit_time[episode[first]] = changes.exit_time[first]
    crossing_time[episode[first]] = changes.crossing_time[first]
    direction[episode[first]] = changes.direction[first]
    return {
        "n_lane_changes": count.astype(np.int32),
        "first_lane_exit_time": exit_time,
        "first_lane_crossing_time": crossing_time,
        "first_lane_change_direction": direction,
    }


def lane_change_summary(changes: LaneChanges) -> dict:
    """Counts for an import summary."""
    return {
        "lane_changes": len(changes.row),
        "lane_changes_left": int(np.sum(changes.direction > 0)),
        "lane_changes_right": int(np.sum(changes.direction < 0)),
        "lane_changes_over_several_lanes": int(np.sum(np.abs(changes.to_lane - changes.from_lane) > 1)),
        "lane_exits_not_observed": int(np.sum(np.isnan(changes.exit_time))),
        "crossings_not_bracketed": int(np.sum(~changes.crossing_bracketed)),
    }


def kept_rows_summary(kept_track: np.ndarray, keep: np.ndarray, shortest: int, changes: LaneChanges) -> dict:
    """What the minimum-duration rule left out and kept: ``kept_track [E]`` per track, ``keep [N]`` per row,
    ``shortest`` the minimum frames, and the lane changes of the rows kept (``lane_change_summary``)."""
    kept_changes = LaneChanges(*(f[keep[changes.row]] for f in changes))
    return {
        "tracks_too_short": int(np.sum(~kept_track)),
        "rows_too_short": int(np.sum(~keep)),
        "min_frames": shortest,
        "episodes": int(np.sum(kept_track)),
        "rows_kept": int(np.sum(keep)),
        **lane_change_summary(kept_changes),
    }

