"""Importer of highD recordings (``XX_tracks.csv``, ``XX_tracksMeta.csv``, ``XX_recordingMeta.csv``).

``read_highd(path)`` reads one recording or a folder of them into a ``hybrid.data.dataset.Dataset`` with one episode
per track (the ego is that vehicle). Conversion to the toolkit's road frame (x along the direction of travel,
y to the left, lane 0 the rightmost lane):

* Centre: ``x_c = x + width / 2``, ``y_c = y + height / 2`` (the file gives the upper-left corner of the
  bounding box; ``width`` is the vehicle length along x, ``height`` its width).
* Direction of travel: drivingDirection 2 (lower carriageway, moving +x): ``px = x_c``, ``py = m_last - y_c``
  with ``m_last`` the lowest lower lane marking (the right edge), ``vx = xVelocity``, ``vy = -yVelocity``.
  drivingDirection 1 (upper carriageway, moving -x): ``px = -x_c`` (so positions are negative but increase along
  the motion), ``py = y_c - m_first`` with ``m_first`` the highest upper marking (its right edge),
  ``vx = -xVelocity``, ``vy = yVelocity``. Accelerations and ``precedingXVelocity`` flip like velocities.
* Lanes: from the centre's ``py`` against the markings of its carriageway (lane 0 between the first two
  markings from the right edge). The file's ``laneId`` is kept in ``source_lane_id``; where its mapping
  (drivingDirection 1: ``laneId - 2``; 2: ``n_upper_markings + n_lower_markings - laneId``) disagrees with the
  lane from the markings, the row is counted in ``import_summary["lane_id_disagreements"]``.
* Road: ``Road(n_lanes, lane_width)`` with y measured from the right edge of the rightmost lane; when the lanes
  of the carriageways read differ in width, ``lane_width`` is the mean width of all their lanes (the exact
  markings are in ``meta["carriageways"]`` and each episode's ``n_lanes`` and ``lane_width`` columns). With
  unequal widths, code that finds lanes from ``Road`` (the features) can put a centre within a few centimetres
  of a marking in the other lane than ``ego_lane`` does. All carriageways read must have the same number of
  lanes (``driving_direction`` or ``recordings`` select some).
* Sentinels: neighbour ids 0 are empty slots, ``dhw``, ``thw``, ``ttc`` equal to 0 (and
  ``precedingXVelocity`` without a preceding vehicle) become NaN. So do the headways highD cannot define: a
  negative ``dhw`` or ``thw`` (a headway is never negative; -1 is highD's "none"), a ``ttc`` of -1, and a
  value beyond float32 (near-stopped cars get huge ``thw`` and ``ttc``); other negative ``ttc`` (an opening gap)
  are kept. The rows whose headway became NaN for any of these reasons other than 0 are counted in
  ``import_summary["dhw_out_of_range"]``, ``["thw_out_of_range"]`` and ``["ttc_out_of_range"]``.
* Ranges: positions, sizes, velocities and accelerations must be plausible (``TRACKS_COLUMNS``' bounds, sizes
  positive, lane markings within ``hybrid.data.recorded.tables.MAX_DISTANCE``); anything else is a
  ``BadFileError`` naming the file, row and column.
* Time: ``time = frame / frameRate`` [s] (the file's frame number, kept in ``source_frame``); ``dt =
  1 / frameRate`` from recordingMeta (``HIGHD_FRAME_RATE``, 25 Hz, in highD; another rate is an error unless
  ``expected_frame_rate`` says so).
* Neighbours: the slots of ``hybrid.data.recorded.neighbours.NEIGHBOUR_SLOTS`` are the file's ``precedingId,
  followingId, leftPrecedingId, leftAlongsideId, leftFollowingId, rightPrecedingId, rightAlongsideId,
  rightFollowingId``. highD's left and right are in the direction of travel, so after the flip "left" still
  means toward the higher lane index. Positions and velocities are those recorded for the neighbour at the same
  frame (centre, road frame); the tracked columns are the same (``hybrid.data.recorded.neighbours``).

Ids: ``episode = recording_id * 1_000_000 + track id``; ``driver`` and ``session`` are the recording id.
Tracks shorter than ``min_duration`` are left out (counted); they still appear as neighbours of others. Frame
and episode columns beyond ``hybrid.data.dataset``'s: see ``hybrid.data.recorded.frame_columns``,
``hybrid.data.recorded.lane_change_labels`` and, for highD, ``dhw`` [m], ``thw`` [s], ``ttc`` [s],
``preceding_vx`` [m/s], ``front_sight_distance``, ``back_sight_distance`` [m]; episode columns ``recording_id,
track_id, driving_direction, vehicle_class, length, width`` [m] (tracksMeta's ``width`` and ``height``),
``start_time`` [s], ``n_lanes``, ``lane_width`` [m], ``recorded_lane_changes``.
"""

from __future__ import annotations

import math
import os
from typing import NamedTuple

import numpy as np

from hybrid.data.dataset import BadFileError, Dataset
from hybrid.data.recorded.episodes import episode_starts, min_frames
from hybrid.data.recorded.frame_columns import concatenate_columns, ego_frame_columns, select_rows
from hybrid.data.recorded.highd_format import (
    HIGHD_FRAME_RATE,
    NEIGHBOUR_ID_COLUMNS,
    RECORDING_META_COLUMNS,
    TRACKS_COLUMNS,
    TRACKS_META_COLUMNS,
    recording_files,
)
from hybrid.data.recorded.kinematics import ego_kinematics
from hybrid.data.recorded.lane_change_labels import (
    LabelRule,
    episode_lane_change_columns,
    kept_rows_summary,
    label_lane_changes,
)
from hybrid.data.recorded.lanes import lane_of, road_from_boundaries
from hybrid.data.recorded.neighbours import NEIGHBOUR_SLOTS, neighbour_columns
from hybrid.data.recorded.rounding import decimal_step, rounding_std
from hybrid.data.recorded.tables import MAX_DISTANCE, read_table

EPISODE_ID_FACTOR = 1_000_000
"""``episode = recording_id * EPISODE_ID_FACTOR + track id``."""


_FLOAT32_MAX = float(np.finfo(np.float32).max)


def _markings(path, text, column: str) -> np.ndarray:
    try:
        values = np.array([float(v) for v in str(text).strip().strip(";").split(";")])
    except ValueError:
        values = np.zeros(0)
    plausible = np.all(np.abs(values) <= MAX_DISTANCE)  # False for NaN
    if len(values) < 2 or not plausible or np.any(np.diff(values) <= 0):
        raise BadFileError(
            f"{path}, column {column!r}: {text!r} is not a list of at least two increasing lane-marking "
            f"positions within [-{MAX_DISTANCE:g}, {MAX_DISTANCE:g}] separated by ';' [m]",
            path,
        )
    return values


class FrameRateError(BadFileError):
    """A recording's ``frameRate`` is not the one ``read_highd`` was told to expect (a ``BadFileError``, so a
    ``ValueError``)."""


def _fail(path, row, column, message, kind: type[BadFileError] = BadFileError) -> BadFileError:
    return kind(f"{os.fspath(path)}, row {row} (line {row + 2}), column {column!r}: {message}", path)


class _RecordingMeta(NamedTuple):
    """recordingMeta's one row: the recording id, ``frame_rate`` [Hz], the ``upper`` and ``lower`` lane markings
    of the image [m] and ``boundaries``, the markings of each carriageway (drivingDirection 1, 2) from its right
    edge in the direction of travel [m]."""

    recording_id: int
    frame_rate: float
    upper: np.ndarray
    lower: np.ndarray
    boundaries: dict


def _read_recording_meta(path, expected_frame_rate: float | None) -> _RecordingMeta:
    """recordingMeta, checked: one row, a positive frame rate (``expected_frame_rate`` unless None), an id in
    ``[0, 2^31)`` and increasing lane markings."""
    recording = read_table(path, RECORDING_META_COLUMNS, what="highD recordingMeta")
    if len(recording) != 1:
        raise BadFileError(f"{path}: expected one data row, found {len(recording)}", path)
    recording_id = int(recording["id"].iloc[0])
    frame_rate = float(recording["frameRate"].iloc[0])
    if not (math.isfinite(frame_rate) and frame_rate > 0):
        raise _fail(path, 0, "frameRate", f"{frame_rate!r} is not a positive frame rate [Hz]")
    if expected_frame_rate is not None and abs(frame_rate - expected_frame_rate) > 1e-9 * expected_frame_rate:
        raise _fail(
            path, 0, "frameRate",
            f"{frame_rate:g} Hz, expected {expected_frame_rate:g} Hz (highD records at {HIGHD_FRAME_RATE:g} Hz; "
            "pass expected_frame_rate=None to accept another rate)", FrameRateError,
        )
    if not 0 <= recording_id < 2**31:
        raise _fail(path, 0, "id", f"{recording_id} is not a recording id in [0, 2^31)")
    upper = _markings(path, recording["upperLaneMarkings"].iloc[0], "upperLaneMarkings")
    lower = _markings(path, recording["lowerLaneMarkings"].iloc[0], "lowerLaneMarkings")
    boundaries = {1: upper - upper[0], 2: lower[-1] - lower[::-1]}
    return _RecordingMeta(recording_id, frame_rate, upper, lower, boundaries)


def _read_tracks_meta(path):
    """tracksMeta sorted by track id, and the file row of each sorted row (for messages); checked: ids unique
    in ``[0, 10^6)``, drivingDirection 1 or 2, ``numFrames = finalFrame - initialFrame + 1``, positive sizes."""
    meta = read_table(path, TRACKS_META_COLUMNS, what="highD tracksMeta")
    meta_id = meta["id"].to_numpy()
    order = np.argsort(meta_id, kind="stable")
    meta = meta.iloc[order].reset_index(drop=True)
    meta_row = order
    meta_id = meta_id[order]
    repeated = np.flatnonzero(np.diff(meta_id) == 0)
    if len(repeated):
        raise _fail(path, int(meta_row[repeated[0] + 1]), "id", f"track id {meta_id[repeated[0]]} repeats")
    if meta_id[0] < 0 or meta_id[-1] >= EPISODE_ID_FACTOR:
        bad = 0 if meta_id[0] < 0 else len(meta_id) - 1
        raise _fail(path, int(meta_row[bad]), "id", f"{meta_id[bad]} is not a track id in [0, 10^6)")
    direction = meta["drivingDirection"].to_numpy()
    bad = np.flatnonzero(~np.isin(direction, (1, 2)))
    if len(bad):
        raise _fail(path, int(meta_row[bad[0]]), "drivingDirection", f"{direction[bad[0]]} is not 1 or 2")
    initial, final = meta["initialFrame"].to_numpy(), meta["finalFrame"].to_numpy()
    count = meta["numFrames"].to_numpy()
    bad = np.flatnonzero(count != final - initial + 1)
    if len(bad):
        b = bad[0]
        raise _fail(path, int(meta_row[b]), "numFrames",
                    f"{count[b]} frames, expected finalFrame - initialFrame + 1 = {final[b] - initial[b] + 1}")
    return meta, meta_row


def _read_tracks(path, meta_path, meta, meta_row):
    """tracks sorted by track id then frame, the file row of each sorted row, and the first row of each track
    ``[E]``; checked against tracksMeta (``meta``, sorted by id): every track known, present and ``numFrames``
    long, its frames from ``initialFrame`` without gaps or repeats."""
    meta_id, initial, count = (meta[c].to_numpy() for c in ("id", "initialFrame", "numFrames"))
    tracks = read_table(path, TRACKS_COLUMNS, what="highD tracks")
    track_id = tracks["id"].to_numpy()
    frame = tracks["frame"].to_numpy()
    source_row = np.arange(len(tracks))
    key_sorted = np.all((np.diff(track_id) > 0) | ((np.diff(track_id) == 0) & (np.diff(frame) > 0)))
    if not key_sorted:
        source_row = np.lexsort((frame, track_id))
        tracks = tracks.iloc[source_row].reset_index(drop=True)
        track_id, frame = track_id[source_row], frame[source_row]
    position = np.searchsorted(meta_id, track_id)
    known = (position < len(meta_id)) & (meta_id[np.minimum(position, len(meta_id) - 1)] == track_id)
    if not known.all():
        r = int(np.flatnonzero(~known)[0])
        raise _fail(path, int(source_row[r]), "id", f"track {track_id[r]} is not in {meta_path.name}")
    starts = episode_starts(track_id)
    if len(starts) != len(meta_id):
        absent = np.setdiff1d(meta_id, track_id[starts])[0]
        raise _fail(meta_path, int(meta_row[np.searchsorted(meta_id, absent)]), "id",
                    f"track {absent} has no rows in {path.name}")
    counts = np.diff(np.r_[starts, len(track_id)])
    bad = np.flatnonzero(counts != count)
    if len(bad):
        b = bad[0]
        raise _fail(path, int(source_row[starts[b]]), "frame",
                    f"track {meta_id[b]} has {counts[b]} rows, {meta_path.name} says numFrames = {count[b]}")
    expected_frame = np.repeat(initial, counts) + (np.arange(len(frame)) - np.repeat(starts, counts))
    bad = np.flatnonzero(frame != expected_frame)
    if len(bad):
        r = bad[0]
        raise _fail(path, int(source_row[r]), "frame",
                    f"track {track_id[r]} has frame {frame[r]}, expected {expected_frame[r]} (frames from "
                    f"initialFrame {initial[position[r]]} without gaps or repeats)")
    return tracks, source_row, starts


class _RoadFrame(NamedTuple):
    """Every row in the toolkit's road frame (module docstring), each ``[N]``: centre ``px, py`` [m], velocity
    ``vx, vy`` [m/s], acceleration ``ax, ay`` [m/s^2], ``lane`` from the markings, ``source_lane`` from the
    file's laneId, and ``flip`` (-1 on the upper carriageway, whose x axis points against the motion)."""

    px: np.ndarray
    py: np.ndarray
    vx: np.ndarray
    vy: np.ndarray
    ax: np.ndarray
    ay: np.ndarray
    lane: np.ndarray
    source_lane: np.ndarray
    flip: np.ndarray


def _road_frame(col: dict, row_direction: np.ndarray, recording: _RecordingMeta) -> _RoadFrame:
    """The rows of ``col`` (tracks' columns ``[N]``) in the road frame of their carriageway."""
    upper, lower, boundaries = recording.upper, recording.lower, recording.boundaries
    up = row_direction == 1
    flip = np.where(up, -1.0, 1.0)
    x_centre = col["x"] + 0.5 * col["width"]
    y_centre = col["y"] + 0.5 * col["height"]
    px = flip * x_centre
    py = np.where(up, y_centre - upper[0], lower[-1] - y_centre)
    vx, vy = flip * col["xVelocity"], -flip * col["yVelocity"]
    ax, ay = flip * col["xAcceleration"], -flip * col["yAcceleration"]
    lane = np.where(up, lane_of(py, boundaries[1]), lane_of(py, boundaries[2]))
    source_lane = np.where(up, col["laneId"] - 2, len(upper) + len(lower) - col["laneId"])
    return _RoadFrame(px, py, vx, vy, ax, ay, lane, source_lane, flip)


def _neighbour_rows(col: dict, tracks_path, file_row, meta_id, initial, final, starts) -> tuple[np.ndarray, int]:
    """``([N, 8] rows of the neighbours in NEIGHBOUR_SLOTS, -1 if none; how many references found no row)``.

    A reference is resolved when its track was read (same direction selection) and covers the row's frame;
    ``file_row [N]`` is each row's row in the tracks file, for messages.
    """
    frame = col["frame"]
    neighbour_rows = np.full((len(frame), len(NEIGHBOUR_ID_COLUMNS)), -1, np.int64)
    unresolved = 0
    for slot, name in enumerate(NEIGHBOUR_ID_COLUMNS):
        other = col[name]
        negative = np.flatnonzero(other < 0)
        if len(negative):
            r = negative[0]
            raise _fail(tracks_path, int(file_row[r]), name, f"{other[r]} is not a track id (0 = none)")
        wanted = other > 0
        pos = np.minimum(np.searchsorted(meta_id, other), max(len(meta_id) - 1, 0))
        found = wanted & (meta_id[pos] == other) & (frame >= initial[pos]) & (frame <= final[pos])
        neighbour_rows[:, slot] = np.where(found, starts[pos] + frame - initial[pos], -1)
        unresolved += int(np.sum(wanted & ~found))
    return neighbour_rows, unresolved


def _read_recording(files, directions, expected_frame_rate, min_duration, rule, heading_min_speed):
    _, tracks_path, meta_path, recording_path = files
    recording = _read_recording_meta(recording_path, expected_frame_rate)
    recording_id, frame_rate = recording.recording_id, recording.frame_rate
    meta, meta_row = _read_tracks_meta(meta_path)
    tracks, source_row, starts = _read_tracks(tracks_path, meta_path, meta, meta_row)
    counts = np.diff(np.r_[starts, len(tracks)])

    included_track = np.isin(meta["drivingDirection"].to_numpy(), directions)
    included = np.repeat(included_track, counts)
    summary = {
        "rows_read": len(tracks),
        "tracks_read": len(meta),
        "rows_other_direction": int(np.sum(~included)),
        "tracks_other_direction": int(np.sum(~included_track)),
    }
    if not included.all():
        tracks = tracks.iloc[np.flatnonzero(included)].reset_index(drop=True)
        meta = meta.iloc[np.flatnonzero(included_track)].reset_index(drop=True)
        counts = meta["numFrames"].to_numpy()
        starts = np.r_[0, np.cumsum(counts)[:-1]].astype(np.int64) if len(counts) else np.zeros(0, np.int64)
    meta_id, direction, initial, final = (meta[c].to_numpy() for c in ("id", "drivingDirection", "initialFrame",
                                                                       "finalFrame"))
    col = {name: tracks[name].to_numpy() for name in tracks.columns}
    track_id, frame = col["id"], col["frame"]
    row_direction = np.repeat(direction, counts)
    time = frame / frame_rate

    road = _road_frame(col, row_direction, recording)
    right_edge_width = np.where(row_direction == 1, recording.boundaries[1][-1], recording.boundaries[2][-1])
    summary["rows_off_carriageway"] = int(np.sum((road.py < 0) | (road.py > right_edge_width)))
    summary["lane_id_disagreements"] = int(np.sum(road.source_lane != road.lane))
    neighbour_rows, summary["unresolved_neighbour_references"] = _neighbour_rows(
        col, tracks_path, source_row[included], meta_id, initial, final, starts
    )

    kin = ego_kinematics(road.vx, road.vy, starts, 1.0 / frame_rate, heading_min_speed)
    upper, lower = recording.upper, recording.lower
    boundary_table = np.full((2, max(len(upper), len(lower))), np.nan)
    boundary_table[0, : len(upper)] = recording.boundaries[1]
    boundary_table[1, : len(lower)] = recording.boundaries[2]
    changes, labels = label_lane_changes(
        time, road.py, road.vy, road.lane, 0.5 * col["height"], boundary_table, row_direction - 1, starts, rule
    )

    def sentinel(values, absent):
        return np.where(absent, np.nan, values).astype(np.float32)

    headways = {}
    for name in ("dhw", "thw", "ttc"):
        values = col[name]
        negative = (values == -1.0) if name == "ttc" else (values < 0)
        undefined = negative | (np.abs(values) > _FLOAT32_MAX)
        summary[f"{name}_out_of_range"] = int(np.sum(undefined))
        headways[name] = sentinel(values, (values == 0) | undefined)
    frames = {
        **ego_frame_columns(recording_id * EPISODE_ID_FACTOR + track_id, starts, counts, time, frame, road.px,
                            road.py, kin, road.ax, road.ay, road.lane, col["laneId"], labels, recording_id),
        **headways,
        "preceding_vx": sentinel(road.flip * col["precedingXVelocity"], col["precedingId"] == 0),
        "front_sight_distance": col["frontSightDistance"].astype(np.float32),
        "back_sight_distance": col["backSightDistance"].astype(np.float32),
    }
    shortest = min_frames(min_duration, frame_rate)
    kept_track = counts >= shortest
    keep = np.repeat(kept_track, counts)
    episodes = _episode_columns(meta, recording, changes, starts, len(track_id))
    summary.update(kept_rows_summary(kept_track, keep, shortest, changes))
    widths = {d: np.diff(b) for d, b in recording.boundaries.items()}
    carriageways = [
        {"recording_id": recording_id, "driving_direction": d, "markings": recording.boundaries[d].tolist(),
         "lane_widths": widths[d].tolist()}
        for d in directions
    ]
    neighbours = neighbour_columns(neighbour_rows[keep], road.px, road.py, road.vx, road.vy, track_id)
    return {
        "frames": {**select_rows(frames, keep), **neighbours},
        "episodes": {k: v[kept_track] for k, v in episodes.items()},
        "summary": summary,
        "frame_rate": frame_rate,
        "carriageways": carriageways,
        "files": [os.fspath(f) for f in (tracks_path, meta_path, recording_path)],
        "recording_id": recording_id,
        "steps": {name: decimal_step(col[name]) for name in ROUNDED_COLUMNS},
    }


def _episode_columns(meta, recording: _RecordingMeta, changes, starts: np.ndarray, n: int) -> dict:
    """The episode columns ``[E]`` of the tracks in ``meta`` (module docstring), ``n`` their rows in all."""
    meta_id, direction = meta["id"].to_numpy(), meta["drivingDirection"].to_numpy()
    recording_id = recording.recording_id
    widths = {d: np.diff(b) for d, b in recording.boundaries.items()}
    return {
        "episode": recording_id * EPISODE_ID_FACTOR + meta_id,
        "driver": np.full(len(meta_id), recording_id, np.int32),
        "session": np.full(len(meta_id), recording_id, np.int32),
        "n_frames": meta["numFrames"].to_numpy().astype(np.int64),
        "recording_id": np.full(len(meta_id), recording_id, np.int32),
        "track_id": meta_id,
        "driving_direction": direction.astype(np.int8),
        "vehicle_class": meta["class"].astype(str).to_numpy(dtype=str),
        "length": meta["width"].to_numpy(),
        "width": meta["height"].to_numpy(),
        "start_time": meta["initialFrame"].to_numpy() / recording.frame_rate,
        "n_lanes": np.where(direction == 1, len(recording.upper) - 1, len(recording.lower) - 1).astype(np.int32),
        "lane_width": np.where(direction == 1, widths[1].mean(), widths[2].mean()),
        "recorded_lane_changes": (meta["numLaneChanges"].to_numpy() if "numLaneChanges" in meta
                                  else np.full(len(meta_id), -1)),
        **episode_lane_change_columns(changes, starts, n),
    }


def read_highd(
    path,
    recordings=None,
    *,
    driving_direction: int | None = None,
    expected_frame_rate: float | None = HIGHD_FRAME_RATE,
    min_duration: float = 1.0,
    label_rule: LabelRule | None = None,
    heading_min_speed: float = 1.0,
) -> Dataset:
    """Read highD recordings into a ``Dataset`` (conversion rules in the module docstring).

    Args:
        path: a folder of recordings, one of a recording's three files, or its prefix ``folder/XX``.
        recordings: with a folder, the recording numbers to read (default all).
        driving_direction: 1 (upper carriageway) or 2 (lower) to read one; default both.
        expected_frame_rate: recordingMeta's ``frameRate`` must equal this [Hz]; ``None`` accepts any (all
            recordings read must still share one rate).
        min_duration: tracks shorter than this are left out of the episodes (counted) [s].
        label_rule: how lane changes are labelled (``hybrid.data.recorded.lane_change_labels.LabelRule``).
        heading_min_speed: below this speed the heading is held [m/s].

    Returns:
        The dataset; ``meta["import_summary"]`` counts what was read and what was left out, and why;
        ``meta["lateral_rounding_std"]`` is the standard deviation [m, m/s] of the rounding in the lateral position
        and velocity, from the decimals the files are written with (``hybrid.data.recorded.rounding``).

    Raises:
        FileNotFoundError: a file is missing.
        FrameRateError: a recording's frame rate is not ``expected_frame_rate`` (a ``BadFileError``).
        BadFileError: (a ``ValueError``, naming the file and where there is one the row and column) a file is
            not text, is empty, lacks a column, has a cell of the wrong type or out of range, or inconsistent
            tracks.
        ValueError: the recordings read have different frame rates, or their carriageways different numbers
            of lanes.
    """
    if driving_direction not in (None, 1, 2):
        raise ValueError(f"driving_direction must be None, 1 or 2, got {driving_direction!r}")
    rule = (LabelRule() if label_rule is None else label_rule).check()
    if not (isinstance(heading_min_speed, int | float) and heading_min_speed >= 0):
        raise ValueError(f"heading_min_speed must be a number >= 0 [m/s], got {heading_min_speed!r}")
    directions = (1, 2) if driving_direction is None else (driving_direction,)
    parts = [
        _read_recording(files, directions, expected_frame_rate, min_duration, rule, heading_min_speed)
        for files in recording_files(path, recordings)
    ]
    rates = {p["frame_rate"] for p in parts}
    if len(rates) > 1:
        listing = {p["recording_id"]: p["frame_rate"] for p in parts}
        raise ValueError(f"the recordings read have different frame rates {listing} [Hz]; read them apart")
    carriageways = [c for p in parts for c in p["carriageways"]]
    lane_counts = {(c["recording_id"], c["driving_direction"]): len(c["lane_widths"]) for c in carriageways}
    if len(set(lane_counts.values())) > 1:
        raise ValueError(
            "the carriageways read have different numbers of lanes {(recording, drivingDirection): lanes} = "
            f"{lane_counts}; a Dataset has one road, so read them apart (driving_direction=, recordings=)"
        )
    road = road_from_boundaries([np.asarray(c["markings"]) for c in carriageways])
    frames = concatenate_columns([p["frames"] for p in parts])
    episodes = {k: np.concatenate([p["episodes"][k] for p in parts]) for k in parts[0]["episodes"]}
    summary = {"recordings": [p["recording_id"] for p in parts]}
    for key, value in parts[0]["summary"].items():
        summary[key] = value if key == "min_frames" else sum(p["summary"][key] for p in parts)
    summary["per_recording"] = {p["recording_id"]: p["summary"] for p in parts}
    files = [f for p in parts for f in p["files"]]
    frame_rate = parts[0]["frame_rate"]
    meta = {
        "dt": 1.0 / frame_rate,
        "frame_rate": frame_rate,
        "n_neighbours": len(NEIGHBOUR_SLOTS),
        "road": {"n_lanes": road.n_lanes, "lane_width": road.lane_width},
        "source": "highD",
        "files": files,
        "neighbour_slots": list(NEIGHBOUR_SLOTS),
        "neighbour_tracks": "recorded: nb*_tracked/track_* are the recorded positions (the truth columns)",
        "label_rule": rule._asdict(),
        "labels": "mode = label = KEEP/CHANGE derived from the recorded lane changes "
                  "(hybrid.data.recorded.lane_change_labels)",
        "carriageways": carriageways,
        "import_summary": summary,
        "lateral_rounding_std": lateral_rounding_std([p["steps"] for p in parts]),
    }
    return Dataset(frames, episodes, meta)


ROUNDED_COLUMNS = ("y", "yVelocity")
"""The tracks columns the lateral position and velocity come from whose decimals say how the files round."""


def lateral_rounding_std(steps: list) -> list:
    """``[position [m], velocity [m/s]]`` standard deviation of the rounding in the lateral measurements, from each
    recording's ``{column: decimal step}`` of ``ROUNDED_COLUMNS`` (the coarsest of the recordings). The position is
    ``y + height / 2`` and ``height`` is written with ``y``'s decimals (its own, one value per track, cannot tell
    rounding from a round number)."""
    coarsest = {name: max(s[name] for s in steps) for name in ROUNDED_COLUMNS}
    return [rounding_std(coarsest["y"], coarsest["y"], weights=(1.0, 0.5)), rounding_std(coarsest["yVelocity"])]
