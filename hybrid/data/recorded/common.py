"""What the importers of recorded traffic (``hybrid.data.recorded.highd``, ``hybrid.data.recorded.ngsim``) share.

* Reading a table: ``read_table`` wraps ``pandas.read_csv`` with explicit dtypes and turns every problem into a
  ``ValueError`` (or ``FileNotFoundError``) that names the file, the row or column and what was expected.
* Kinematics: the recorded velocity in the road frame gives the heading ``psi = atan2(v_y, v_x)`` (held at its
  last value while the car is slower than ``heading_min_speed``, when the direction of motion is noise), the
  body-frame velocities (the road-frame velocity rotated by ``-psi``; zero side slip while moving) and the yaw
  rate (central differences of the heading).
* Lane changes and labels (``LabelRule``, ``detect_lane_changes``): a lane change is a frame ``k`` whose lane
  differs from frame ``k - 1`` in the same episode. Its frames are labelled CHANGE from the onset of lateral
  motion to settling: the two frames around the crossing, ``k - 1`` and ``k``, plus the run of frames before
  ``k - 1`` and after ``k`` whose lateral speed toward the new lane is at least ``lateral_speed_threshold``.
  Everything else is KEEP; PREPARE never appears (nobody pressed a button), so a mode graph for recorded data
  needs the KEEP -> CHANGE edge. The segments of successive changes of one episode never overlap: the onset of a
  change is searched back no further than the frame after the previous crossing, and the earlier segment ends
  where the next begins (in one continuous double lane change, the frames after the first crossing belong to
  the second change). Two moments are stored per change:

  - the centre-line crossing: the time the vehicle centre crosses the marking between the two lanes (linear
    interpolation between frames ``k - 1`` and ``k``; the time of frame ``k`` if the positions do not bracket
    the marking, which can happen when the lane comes from the source rather than from the positions);
  - the lane exit: the time the recorded (axis-aligned) bounding box first pokes over that marking, i.e. the
    box edge toward the new lane crosses it (interpolated; searched back from the crossing to the frame the
    vehicle entered the origin lane; NaN if the box was never inside the origin lane while observed).

* Neighbour slots: eight per frame in the order ``NEIGHBOUR_SLOTS``; "left" means toward higher lane index (lane
  0 is the rightmost lane in the direction of travel). ``neighbours_from_positions`` finds them from lanes and
  longitudinal positions (NGSIM, which records none for adjacent lanes).
* Neighbour columns: truth ``nb{i}_present, nb{i}_x, nb{i}_y, nb{i}_vx, nb{i}_vy`` (the recorded centres and
  road-frame velocities, NaN where absent) plus ``nb{i}_id`` (the source's vehicle id, -1 where absent). The
  tracked columns ``nb{i}_tracked, nb{i}_track_x, ...`` are the same values: a recorded track is what a
  sensor-and-tracker pipeline would hand to the features. They are the same numpy arrays as the truth columns
  (no copy), so treat the frame columns as read-only.

Extra frame columns written by both importers (on top of ``hybrid.data.dataset``'s): ``source_frame`` (the file's
frame number), ``ego_r`` (derived yaw rate [rad/s]), ``ego_accel_x, ego_accel_y`` (road-frame acceleration
[m/s^2]), ``ego_lane`` (lane from the right), ``source_lane_id`` (the file's lane id), ``lane_change_id`` (-1
outside CHANGE segments, else the 0-based index of the change within its episode), ``lane_change_direction``
(+1 left, -1 right, 0 outside), ``lane_exit_time`` and ``lane_crossing_time`` [s] (of the change a CHANGE frame
belongs to, NaN elsewhere). Episode columns: ``n_lane_changes``, ``first_lane_exit_time``,
``first_lane_crossing_time`` [s] (NaN without a change), ``first_lane_change_direction``. ``lane_changes``
collects one row per change from these columns.
"""

from __future__ import annotations

import difflib
import math
import os
import re
from collections.abc import Mapping, Sequence
from typing import NamedTuple

import numpy as np

from dynamics.road import Road
from dynamics.state import STATE_NAMES

FEET = 0.3048
"""Metres per foot."""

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


class Column(NamedTuple):
    """One column a reader expects: its name, ``kind`` (``"int"``, ``"float"`` or ``"str"``), whether it is
    required, and its unit (for messages)."""

    name: str
    kind: str
    required: bool = True
    unit: str = ""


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


# ----- reading tables --------------------------------------------------------------------------------------------
_NUMPY_DTYPES = {"int": np.int64, "float": np.float64, "str": str}
_EXPECTED = {"int": "an integer", "float": "a number", "str": "text"}
_INTEGER = re.compile(r"^\s*[+-]?\d+\s*$")


def _normalised(name: str) -> str:
    return name.strip().lower()


def row_location(path, row: int, header: bool = True) -> str:
    """``'<file>, row r (line l)'`` for messages; rows count data rows from 0, lines count the header."""
    line = row + 2 if header else row + 1
    return f"{os.fspath(path)}, row {row} (line {line})"


def _first_bad_cell(path, frame, columns: Sequence[Column], header: bool, rename: Mapping[str, str]):
    """Locate the first cell that does not parse as its column's kind, in a table read as text."""
    for col in columns:
        file_name = rename.get(col.name, col.name)
        if col.kind == "str" or file_name not in frame:
            continue
        text = frame[file_name].astype(str)
        blank = text.str.strip() == ""
        if col.kind == "int":
            bad = ~text.str.match(_INTEGER) & ~blank
        else:
            import pandas as pd

            bad = pd.to_numeric(text.where(~blank, "0"), errors="coerce").isna()
        if col.required:
            bad = bad | blank
        if bad.any():
            row = int(np.flatnonzero(bad.to_numpy())[0])
            value = text.iloc[row]
            what = "an empty cell" if not value.strip() else repr(value)
            return (
                f"{row_location(path, row, header)}, column {file_name!r}: {what} is not {_EXPECTED[col.kind]}"
                + (f" [{col.unit}]" if col.unit else "")
            )
    return None


def read_table(
    path,
    columns: Sequence[Column],
    *,
    what: str,
    aliases: Mapping[str, str] | None = None,
    header: bool = True,
):
    """Read a delimited table with explicit dtypes into a ``pandas.DataFrame`` named by ``columns``.

    Args:
        path: the file.
        columns: the expected columns. With ``header=True`` they are matched by name, case-insensitively and
            through ``aliases`` (``{alternative spelling (lower case): canonical name}``), in any order; other
            columns of the file are ignored. With ``header=False`` the file is whitespace-separated and holds
            exactly these columns in this order.
        what: what the file is, for messages (``"highD tracks"``).

    Returns:
        A DataFrame with one column per expected column the file has (all required ones), named as in
        ``columns``: ``int64``, ``float64`` or text. Rows are numbered from 0 in messages; the line number
        counts the header.

    Raises:
        FileNotFoundError: the file does not exist.
        ValueError: the file is empty or has no data rows, a required column is missing, a column appears under
            two spellings, a line has too many fields, or a cell is empty (required columns) or not of its kind.
    """
    import pandas as pd

    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{what} file not found: {path}")
    aliases = {_normalised(k): v for k, v in (aliases or {}).items()}
    by_key = {_normalised(c.name): c for c in columns}
    if header:
        try:
            names = list(pd.read_csv(path, nrows=0).columns)
        except pd.errors.EmptyDataError:
            raise ValueError(f"{path} is empty; expected a header row and rows of {what} data") from None
        rename = {}  # canonical name -> name in the file
        for name in names:
            key = _normalised(str(name))
            key = _normalised(aliases.get(key, key))
            if key in by_key:
                canonical = by_key[key].name
                if canonical in rename:
                    raise ValueError(
                        f"{path}: column {canonical!r} appears twice, as {rename[canonical]!r} and {name!r}"
                    )
                rename[canonical] = name
        missing = [c.name for c in columns if c.required and c.name not in rename]
        if missing:
            hints = []
            unmatched = [str(n) for n in names if n not in rename.values()]
            for m in missing:
                close = difflib.get_close_matches(m, unmatched, n=1, cutoff=0.6)
                if close:
                    hints.append(f"{m!r} (is {close[0]!r} it?)")
            hint = f"; close matches: {', '.join(hints)}" if hints else ""
            raise ValueError(
                f"{path}: missing {what} column(s) {missing}{hint}. Expected the columns "
                f"{[c.name for c in columns if c.required]}; the file has {names}"
            )
        present = [c for c in columns if c.name in rename]
        # pyarrow would truncate 2.5 to 2 when asked for int64: integer columns are inferred and checked below
        dtype = {rename[c.name]: _NUMPY_DTYPES[c.kind] for c in present if c.kind != "int"}
        usecols = [rename[c.name] for c in present]
        read = dict(usecols=usecols, dtype=dtype, engine="pyarrow")
        text_read = dict(usecols=usecols, dtype=str, keep_default_na=False, engine="c")
    else:
        rename = {}
        present = list(columns)
        names = [c.name for c in columns]
        dtype = {c.name: _NUMPY_DTYPES[c.kind] for c in columns if c.kind != "int"}
        common = dict(sep=r"\s+", header=None, names=names, index_col=False, engine="c")
        read = dict(common, dtype=dtype)
        text_read = dict(common, dtype=str, keep_default_na=False)
    try:
        frame = pd.read_csv(path, **read)
    except pd.errors.EmptyDataError:
        raise ValueError(f"{path} is empty; expected rows of {what} data") from None
    except pd.errors.ParserError as err:
        raise ValueError(
            f"{path}: cannot split the {what} file into {len(present)} columns ({err}); expected the columns "
            f"{[c.name for c in present]}"
        ) from None
    except (ValueError, TypeError, OverflowError) as err:
        detail = _first_bad_cell(path, pd.read_csv(path, **text_read), present, header, rename)
        raise ValueError(detail or f"{path}: cannot read the {what} file: {err}") from None
    if header:
        frame = frame.rename(columns={v: k for k, v in rename.items()})
    if len(frame) == 0:
        if not header:
            raise ValueError(f"{path} is empty; expected rows of {what} data")
        raise ValueError(f"{path} has no data rows; expected at least one row of {what} data")
    for col in present:
        if col.kind == "int":
            frame[col.name] = _as_integers(path, frame[col.name], col, header, text_read, rename)
            continue
        if col.kind == "str":
            continue
        values = frame[col.name].to_numpy()
        blank = np.isnan(values) if col.kind == "float" else np.zeros(len(values), bool)
        if col.required and blank.any():
            row = int(np.flatnonzero(blank)[0])
            short = "" if header else f" (the line may have fewer than {len(present)} fields)"
            raise ValueError(
                f"{row_location(path, row, header)}, column {col.name!r}: an empty cell is not "
                f"{_EXPECTED[col.kind]}{short}"
            )
        infinite = np.isinf(values) if col.kind == "float" else blank
        if infinite.any():
            row = int(np.flatnonzero(infinite)[0])
            raise ValueError(
                f"{row_location(path, row, header)}, column {col.name!r}: {values[row]} is not a finite number"
            )
    return frame


def _as_integers(path, series, col: Column, header: bool, text_read: dict, rename: Mapping[str, str]) -> np.ndarray:
    """An integer column read with inferred type, as int64; empty or fractional cells are errors."""
    import pandas as pd

    kind = series.dtype.kind
    if kind in "iu":
        return series.to_numpy(np.int64)
    if kind == "f":
        values = series.to_numpy()
        bad = ~np.isfinite(values) | (values != np.round(values))
        if not bad.any():
            return values.astype(np.int64)
        row = int(np.flatnonzero(bad)[0])
        what = "an empty cell" if np.isnan(values[row]) else repr(values[row])
        raise ValueError(f"{row_location(path, row, header)}, column {col.name!r}: {what} is not an integer")
    detail = _first_bad_cell(path, pd.read_csv(path, **text_read), [col], header, rename)
    raise ValueError(detail or f"{path}, column {col.name!r}: expected integers, got {series.dtype}")


# ----- per-episode arrays ----------------------------------------------------------------------------------------
def episode_starts(episode_of_row: np.ndarray) -> np.ndarray:
    """``[E]`` first rows of the contiguous runs of equal values in ``episode_of_row`` ``[N]``."""
    n = len(episode_of_row)
    if n == 0:
        return np.zeros(0, np.int64)
    return np.r_[0, np.flatnonzero(episode_of_row[1:] != episode_of_row[:-1]) + 1].astype(np.int64)


def row_bounds(starts: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """``(first_row, end_row)`` ``[N]`` of each row's episode (``end_row`` exclusive)."""
    ends = np.r_[starts[1:], n].astype(np.int64)
    counts = ends - starts
    return np.repeat(starts, counts), np.repeat(ends, counts)


def episode_gradient(values: np.ndarray, starts: np.ndarray, dt: float, wrap_angles: bool = False) -> np.ndarray:
    """Time derivative ``[N]`` within episodes: central differences, one-sided at the ends, 0 for one frame.

    Args:
        values: ``[N]`` samples, episodes contiguous.
        starts: ``[E]`` first rows of the episodes.
        dt: frame period [s].
        wrap_angles: differences are wrapped to ``[-pi, pi)`` (for headings).
    """
    values = np.asarray(values, np.float64)
    n = len(values)
    if n < 2:
        return np.zeros(n)
    diff = np.diff(values)
    if wrap_angles:
        diff = (diff + np.pi) % (2 * np.pi) - np.pi
    diff /= dt
    is_start = np.zeros(n, bool)
    is_start[starts] = True
    forward_ok = np.r_[~is_start[1:], False]
    backward_ok = np.r_[False, ~is_start[1:]]
    forward = np.r_[diff, 0.0]
    backward = np.r_[0.0, diff]
    both = forward_ok & backward_ok
    out = np.where(forward_ok, forward, np.where(backward_ok, backward, 0.0))
    out[both] = 0.5 * (forward[both] + backward[both])
    return out


def _hold(values: np.ndarray, valid: np.ndarray, first_row: np.ndarray, end_row: np.ndarray) -> np.ndarray:
    """``values`` with invalid entries replaced by the last valid one of the episode (else the next; else 0)."""
    n = len(values)
    index = np.arange(n)
    last = np.maximum.accumulate(np.where(valid, index, -1))
    nxt = np.minimum.accumulate(np.where(valid, index, n)[::-1])[::-1]
    pick = np.where(last >= first_row, last, np.where(nxt < end_row, nxt, -1))
    return np.where(pick >= 0, values[np.clip(pick, 0, max(n - 1, 0))], 0.0)


class Kinematics(NamedTuple):
    """Ego state components derived from road-frame velocities, each ``[N]``: heading ``psi`` [rad], body-frame
    ``vx``, ``vy`` [m/s] and yaw rate ``r`` [rad/s]."""

    psi: np.ndarray
    vx: np.ndarray
    vy: np.ndarray
    r: np.ndarray


def ego_kinematics(vx_road, vy_road, starts, dt: float, heading_min_speed: float = 1.0) -> Kinematics:
    """Heading, body-frame velocity and yaw rate from road-frame velocities ``[N]`` (see the module docstring)."""
    vx_road = np.asarray(vx_road, np.float64)
    vy_road = np.asarray(vy_road, np.float64)
    first_row, end_row = row_bounds(starts, len(vx_road))
    moving = np.hypot(vx_road, vy_road) >= heading_min_speed
    psi = _hold(np.arctan2(vy_road, vx_road), moving, first_row, end_row)
    cos, sin = np.cos(psi), np.sin(psi)
    body_vx = vx_road * cos + vy_road * sin
    body_vy = -vx_road * sin + vy_road * cos
    return Kinematics(psi, body_vx, body_vy, episode_gradient(psi, starts, dt, wrap_angles=True))


def lane_of(y: np.ndarray, boundaries: np.ndarray) -> np.ndarray:
    """Lane ``[N]`` (0 = rightmost) of lateral positions ``y`` [m] given the ``[n_lanes + 1]`` increasing marking
    positions (0 = the right edge); a position on a marking counts in the lane to its left; clipped to
    ``[0, n_lanes - 1]``."""
    n_lanes = len(boundaries) - 1
    return np.clip(np.searchsorted(boundaries, y, side="right") - 1, 0, n_lanes - 1).astype(np.int64)


# ----- lane changes ----------------------------------------------------------------------------------------------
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
    """Per-frame results of ``detect_lane_changes``, each ``[N]``: ``mode`` (KEEP=0 / CHANGE=2),
    ``lane_change_id``, ``lane_change_direction``, ``lane_exit_time``, ``lane_crossing_time``."""

    mode: np.ndarray
    lane_change_id: np.ndarray
    lane_change_direction: np.ndarray
    lane_exit_time: np.ndarray
    lane_crossing_time: np.ndarray


def _runs(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(start, end)`` ``[N]``: for a True entry, the first index and one past the last of its run of Trues."""
    n = len(mask)
    index = np.arange(n)
    start = np.maximum.accumulate(np.where(mask, -1, index)) + 1
    end = np.minimum.accumulate(np.where(mask, n, index)[::-1])[::-1]
    return start, end


def detect_lane_changes(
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
    n = len(lane)
    threshold = rule.lateral_speed_threshold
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

    marking_lane = np.where(direction > 0, from_lane + 1, from_lane)
    marking = boundaries[boundary_set[k - 1], marking_lane] if len(k) else np.zeros(0)
    y0, y1 = y[k - 1], y[k]
    t0, t1 = time[k - 1], time[k]
    # a position on a marking belongs to the lane to its left (``lane_of``)
    bracketed = np.where(direction > 0, (y0 < marking) & (y1 >= marking), (y0 >= marking) & (y1 < marking))
    with np.errstate(divide="ignore", invalid="ignore"):
        fraction = np.where(bracketed, (marking - y0) / np.where(bracketed, y1 - y0, 1.0), 1.0)
    crossing_time = t0 + fraction * (t1 - t0)

    exit_time = np.full(len(k), np.nan)
    for c in range(len(k)):
        lo = previous_k[c] if same_as_previous[c] else episode_first[c]
        d, m = direction[c], marking[c]
        edge = y[lo : k[c] + 1] + d * half_width[lo : k[c] + 1]
        inside = np.flatnonzero(edge[:-1] < m if d > 0 else edge[:-1] >= m)
        if len(inside):
            j = inside[-1]
            e0, e1 = edge[j], edge[j + 1]
            frac = (m - e0) / (e1 - e0) if e1 != e0 else 1.0
            exit_time[c] = time[lo + j] + min(max(frac, 0.0), 1.0) * (time[lo + j + 1] - time[lo + j])

    change_number = np.arange(len(k))
    first_of_episode = ~same_as_previous
    index_in_episode = change_number - np.maximum.accumulate(np.where(first_of_episode, change_number, 0))

    mode = np.zeros(n, np.int8)
    change_id = np.full(n, -1, np.int16)
    change_direction = np.zeros(n, np.int8)
    frame_exit = np.full(n, np.nan)
    frame_crossing = np.full(n, np.nan)
    for c in range(len(k)):
        rows = slice(onset[c], settle[c])
        mode[rows] = 2
        change_id[rows] = index_in_episode[c]
        change_direction[rows] = direction[c]
        frame_exit[rows] = exit_time[c]
        frame_crossing[rows] = crossing_time[c]
    changes = LaneChanges(
        k, onset, settle, index_in_episode, direction, from_lane, to_lane, crossing_time, exit_time, bracketed
    )
    return changes, LaneChangeFrames(mode, change_id, change_direction, frame_exit, frame_crossing)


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


def ego_frame_columns(episode_of_row, starts, counts, time, source_frame, px, py, kin: Kinematics, ax, ay, lane,
                      source_lane_id, labels: LaneChangeFrames, group) -> dict:
    """The frame columns every importer writes for the ego vehicle, each ``[N]``: ids and time, road-frame
    position, kinematics and acceleration, lane, the recorded-lane-change labels (``mode`` and ``label`` alike:
    nobody pressed a button) and ``group`` as both ``driver`` and ``session`` (a recording or a file)."""
    n = len(episode_of_row)
    return {
        "episode": episode_of_row,
        "frame": (np.arange(n) - np.repeat(starts, counts)).astype(np.int32),
        "time": time,
        "source_frame": source_frame,
        "ego_px": px,
        "ego_py": py,
        "ego_psi": kin.psi,
        "ego_vx": kin.vx,
        "ego_vy": kin.vy,
        "ego_r": kin.r,
        "ego_accel_x": np.asarray(ax).astype(np.float32),
        "ego_accel_y": np.asarray(ay).astype(np.float32),
        "ego_lane": np.asarray(lane).astype(np.int8),
        "source_lane_id": np.asarray(source_lane_id).astype(np.int16),
        "mode": labels.mode,
        "label": labels.mode,
        "driver": np.full(n, group, np.int32),
        "session": np.full(n, group, np.int32),
        "lane_change_id": labels.lane_change_id,
        "lane_change_direction": labels.lane_change_direction,
        "lane_exit_time": labels.lane_exit_time,
        "lane_crossing_time": labels.lane_crossing_time,
    }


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


# ----- neighbours ------------------------------------------------------------------------------------------------
def _composite(group: np.ndarray, value: np.ndarray, low: float, span: float) -> np.ndarray:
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
    sorted_keys = {}
    for name, value in (("centre", x), ("rear", rear), ("front", front)):
        key = _composite(group, value, low, span)
        order = np.argsort(key, kind="stable")
        sorted_keys[name] = (key[order], order, group[order])

    keys, order, groups = sorted_keys["centre"]
    position = np.empty(n, np.int64)
    position[order] = np.arange(n)
    ahead, behind = position + 1, position - 1
    ok_ahead = (ahead < n) & (groups[np.minimum(ahead, n - 1)] == group)
    ok_behind = (behind >= 0) & (groups[np.maximum(behind, 0)] == group)
    out[:, 0] = np.where(ok_ahead, order[np.minimum(ahead, n - 1)], -1)
    out[:, 1] = np.where(ok_behind, order[np.maximum(behind, 0)], -1)

    for side, first_slot in ((1, 2), (-1, 5)):
        target = lane + side
        has_lane = (target >= 0) & (target < n_lanes)
        target_group = group + side
        # preceding: first rear strictly ahead of the ego's front
        keys, order, groups = sorted_keys["rear"]
        i = np.searchsorted(keys, _composite(target_group, front, low, span), side="right")
        ok = has_lane & (i < n) & (groups[np.minimum(i, n - 1)] == target_group)
        out[:, first_slot] = np.where(ok, order[np.minimum(i, n - 1)], -1)
        # following: last front strictly behind the ego's rear
        keys, order, groups = sorted_keys["front"]
        i = np.searchsorted(keys, _composite(target_group, rear, low, span), side="left") - 1
        ok = has_lane & (i >= 0) & (groups[np.maximum(i, 0)] == target_group)
        out[:, first_slot + 2] = np.where(ok, order[np.maximum(i, 0)], -1)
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
        out[:, first_slot + 1] = best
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


def select_rows(columns: Mapping[str, np.ndarray], keep: np.ndarray) -> dict:
    """Rows ``keep`` (bool ``[N]``) of every column, keeping the aliasing of tracked and truth columns."""
    if keep.all():
        return dict(columns)
    out = {}
    for name, values in columns.items():
        alias = _truth_alias(name)
        out[name] = out[alias] if alias is not None and alias in out else values[keep]
    return out


def _truth_alias(name: str) -> str | None:
    match = re.fullmatch(r"nb(\d+)_(tracked|track_x|track_y|track_vx|track_vy)", name)
    if match is None:
        return None
    quantity = {"tracked": "present", "track_x": "x", "track_y": "y", "track_vx": "vx", "track_vy": "vy"}
    return f"nb{match.group(1)}_{quantity[match.group(2)]}"


def concatenate_columns(blocks: Sequence[Mapping[str, np.ndarray]]) -> dict:
    """Join column dicts with the same keys, keeping the aliasing of tracked and truth columns."""
    if len(blocks) == 1:
        return dict(blocks[0])
    out = {}
    for name in blocks[0]:
        alias = _truth_alias(name)
        if alias is not None and alias in out:
            out[name] = out[alias]
        else:
            out[name] = np.concatenate([b[name] for b in blocks])
    return out


def min_frames(min_duration: float, frame_rate: float) -> int:
    """Frames a track needs to be kept: ``ceil(min_duration * frame_rate)``, at least 1."""
    if not (isinstance(min_duration, int | float) and math.isfinite(min_duration) and min_duration >= 0):
        raise ValueError(f"min_duration must be a finite number of seconds >= 0, got {min_duration!r}")
    return max(1, math.ceil(min_duration * frame_rate - 1e-9))


# ----- using imported data ---------------------------------------------------------------------------------------
def _rows_of(dataset, episode) -> slice:
    if episode is None:
        return slice(0, dataset.n_frames)
    ids = dataset.episodes["episode"]
    where = np.flatnonzero(ids == episode)
    if not len(where):
        raise ValueError(f"episode {episode!r} is not in this dataset")
    bounds = dataset.episode_bounds
    return slice(int(bounds[where[0]]), int(bounds[where[0] + 1]))


def feature_inputs(dataset, episode: int | None = None, source: str = "tracks"):
    """The arrays ``hybrid.core.features.episode_features`` takes, for one episode (by id) or all frames.

    State components a recording does not have (roll angle and rate) are 0 here; they do not enter the
    features.

    Returns:
        ``(ego_states [T, 8], positions [T, M, 2], velocities [T, M, 2], present [T, M])``, float32 / bool.
    """
    rows = _rows_of(dataset, episode)
    positions, velocities, present = dataset.neighbours(source)
    ego = dataset.ego_states()[rows].astype(np.float32)
    for i, name in enumerate(STATE_NAMES):
        if f"ego_{name}" not in dataset.frames:
            ego[:, i] = 0.0
    return ego, positions[rows], velocities[rows], present[rows]


def dataset_features(dataset, spec=None, source: str = "tracks", chunk_size: int = 1 << 16) -> np.ndarray:
    """Features ``[N, F]`` of every frame, computed in chunks of ``chunk_size`` frames.

    Features are per instant, so frames of all episodes can share a batch; the last chunk is padded to the
    same size, so the features compile once.
    """
    from hybrid.core.features import FeatureSpec, episode_features

    spec = FeatureSpec() if spec is None else spec
    if not (isinstance(chunk_size, int) and chunk_size > 0):
        raise ValueError(f"chunk_size must be a positive int, got {chunk_size!r}")
    ego, positions, velocities, present = feature_inputs(dataset, None, source)
    n = len(ego)
    size = min(chunk_size, max(n, 1))
    out = np.empty((n, spec.size), np.float32)
    road = dataset.road
    for start in range(0, n, size):
        stop = min(start + size, n)
        pad = size - (stop - start)
        block = [a[start:stop] for a in (ego, positions, velocities, present)]
        if pad:
            block = [np.concatenate([a, np.repeat(a[-1:], pad, axis=0)]) for a in block]
        out[start:stop] = np.asarray(episode_features(*block, road=road, spec=spec))[: stop - start]
    return out


def lane_changes(dataset) -> dict:
    """One row per lane change of an imported dataset, from its frame columns: ``episode, index_in_episode,
    direction, onset_time, settle_time`` (first and last CHANGE frame) [s], ``lane_exit_time``,
    ``lane_crossing_time`` [s]; each ``[C]``."""
    frames = dataset.frames
    change = frames["lane_change_id"]
    episode = frames["episode"]
    boundary = np.r_[True, (change[1:] != change[:-1]) | (episode[1:] != episode[:-1])] if len(change) else (
        np.zeros(0, bool))
    run_first = np.flatnonzero(boundary)
    run_last = np.r_[run_first[1:], len(change)] - 1
    marked = change[run_first] >= 0
    first, last = run_first[marked], run_last[marked].astype(np.int64)
    return {
        "episode": episode[first],
        "index_in_episode": change[first].astype(np.int64),
        "direction": frames["lane_change_direction"][first].astype(np.int64),
        "onset_time": frames["time"][first],
        "settle_time": frames["time"][last],
        "lane_exit_time": frames["lane_exit_time"][first],
        "lane_crossing_time": frames["lane_crossing_time"][first],
    }


def road_from_boundaries(boundary_sets: Sequence[np.ndarray]) -> Road:
    """``Road(n_lanes, mean lane width)`` over one or more carriageways with the same number of lanes."""
    widths = np.concatenate([np.diff(b) for b in boundary_sets])
    return Road(int(len(boundary_sets[0]) - 1), float(np.mean(widths)))
