"""The frame columns both importers write, and how blocks of them are cut and joined.

Extra frame columns written by both importers (on top of ``hybrid.data.dataset``'s): ``source_frame`` (the file's
frame number), ``ego_r`` (derived yaw rate [rad/s], ``hybrid.data.recorded.kinematics``), ``ego_accel_x,
ego_accel_y`` (road-frame acceleration [m/s^2]), ``ego_lane`` (lane from the right), ``source_lane_id`` (the
file's lane id) and the lane-change labels of ``hybrid.data.recorded.lane_change_labels``. The neighbour columns
(``hybrid.data.recorded.neighbours``) alias their tracked columns to the truth ones; ``select_rows`` and
``concatenate_columns`` keep that aliasing.
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence

import numpy as np

from hybrid.data.recorded.kinematics import Kinematics
from hybrid.data.recorded.lane_change_labels import LaneChangeFrames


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

