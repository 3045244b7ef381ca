"""Per-manoeuvre evaluation of a mode predictor against lane changes: detection, anticipation, false alarms.

The reference event of a lane change is its lane exit (``lane_changes``: the first moment the bounding box leaves
the origin lane). An *alert* is a run of frames predicted PREPARE or CHANGE (anything but KEEP), never spanning
two episodes.

* A lane change is **detected** when an alert covers the last frame at or before the exit, or ends no more than
  ``tolerance`` seconds before it. Its **anticipation time** is the exit time minus the start of that alert, capped
  at ``max_horizon``.
* A **false alarm** is an alert that begins on a frame whose true mode is KEEP and is not followed by a lane exit
  of its episode between its start and ``max_horizon`` seconds after its end. They are counted per hour of
  frames whose true mode is KEEP.
* The **horizon curve** is the fraction of frames predicted non-KEEP (the recall of PREPARE or CHANGE), binned by
  the time left until the next lane exit of the episode.

Every function takes one episode, or flat frames of many with ``episode`` (per frame) and ``exit_episode`` (per
lane change), as ``lane_changes(..., episode=...)`` returns them.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import pandas as pd

from ._checks import (
    KEEP,
    EpisodeLayout,
    as_modes,
    as_vector,
    check_positive,
    episode_layout,
    event_codes,
    frame_at,
    run_first_of_frame,
    runs,
)

DEFAULT_TOLERANCE = 0.1
"""Seconds an alert may end before the lane exit and still count as a detection."""

DEFAULT_MAX_HORIZON = 10.0
"""Seconds: cap of the anticipation time, and how long after an alert a lane exit still justifies it."""

DEFAULT_HORIZON_BINS = np.round(np.arange(0.0, 5.01, 0.5), 10)
"""Edges [s] of the time-to-exit bins of the horizon curve: 0-0.5, 0.5-1, ..., 4.5-5 s."""


class Frames(NamedTuple):
    """Checked frames and lane exits of a per-manoeuvre evaluation (``checked_frames``)."""

    time: np.ndarray
    prediction: np.ndarray
    layout: EpisodeLayout
    exit_time: np.ndarray
    exit_code: np.ndarray
    exit_row: np.ndarray


def checked_frames(time, prediction, exit_time, episode, exit_episode, n_modes: int) -> Frames:
    """The inputs of the per-manoeuvre metrics checked (``ValueError`` naming the argument), with the row of
    each lane exit."""
    time = as_vector(time, "time")
    prediction = as_modes(prediction, "prediction", n_modes=n_modes, length=time.shape[0])
    layout = episode_layout(episode, time)
    exit_time = as_vector(exit_time, "exit_time")
    exit_code = event_codes(layout, exit_time.shape[0], episode, exit_episode, "exit_episode")
    if exit_time.size and time.size == 0:
        raise ValueError("exit_time is given but there are no frames")
    exit_row = frame_at(time, layout, exit_code, exit_time, "exit_time")
    return Frames(time, prediction, layout, exit_time, exit_code, exit_row)


def detect_lane_changes(
    time,
    prediction,
    exit_time,
    *,
    episode=None,
    exit_episode=None,
    tolerance: float = DEFAULT_TOLERANCE,
    max_horizon: float = DEFAULT_MAX_HORIZON,
    n_modes: int = 3,
) -> pd.DataFrame:
    """Whether each lane change was announced by an alert, and how early.

    Args:
        time: ``[N]`` frame times [s], strictly increasing within each episode.
        prediction: ``[N]`` predicted mode per frame (ints, KEEP=0).
        exit_time: ``[E]`` lane-exit time of each lane change [s].
        episode, exit_episode: ``[N]`` episode id per frame and ``[E]`` per lane change (both or neither).
        tolerance: an alert may end up to this many seconds before the exit [s].
        max_horizon: cap of the anticipation time [s].
        n_modes: number of modes the predictions range over.

    Returns:
        ``[E]`` rows in the order of ``exit_time``: ``detected`` (bool), ``alert_start_time`` [s] and
        ``anticipation_time`` [s] (exit time minus alert start, at most ``max_horizon``; NaN when missed).
    """
    tolerance = check_positive(tolerance, "tolerance", allow_zero=True)
    max_horizon = check_positive(max_horizon, "max_horizon")
    f = checked_frames(time, prediction, exit_time, episode, exit_episode, n_modes)
    return detections(f, f.prediction != KEEP, tolerance, max_horizon)


def detections(f: Frames, alert: np.ndarray, tolerance: float, max_horizon: float) -> pd.DataFrame:
    """``detect_lane_changes`` of checked frames ``f`` and an ``[N]`` alert mask."""
    first, _ = runs(alert, f.layout)
    run_start = run_first_of_frame(alert, first)

    # Row of the latest alert frame at or before each frame, within its episode (-1: none yet).
    last_alert = np.maximum.accumulate(np.where(alert, np.arange(alert.shape[0]), -1))
    last_alert = np.where(last_alert >= f.layout.start_of_frame, last_alert, -1)

    window_low = np.empty_like(f.exit_row)
    for e, (c, t) in enumerate(zip(f.exit_code, f.exit_time, strict=True)):
        lo, hi = f.layout.start[c], f.layout.stop[c]
        window_low[e] = lo + np.searchsorted(f.time[lo:hi], t - tolerance, side="left")
    window_low = np.minimum(window_low, f.exit_row)
    latest = last_alert[f.exit_row]
    detected = latest >= window_low
    start_time = np.full(f.exit_row.shape[0], np.nan)
    start_time[detected] = f.time[run_start[latest[detected]]]
    anticipation = np.minimum(f.exit_time - start_time, max_horizon)
    return pd.DataFrame({"detected": detected, "alert_start_time": start_time, "anticipation_time": anticipation})


class FalseAlarms(NamedTuple):
    """False alarms of a predictor over lane keeping.

    Attributes:
        count: number of false alarms.
        keep_hours: time of frames whose true mode is KEEP [h].
        per_hour: ``count / keep_hours`` [1/h] (NaN without lane keeping).
        alert_count: number of alerts of any kind.
        start_index: ``[count]`` row of the first frame of each false alarm.
    """

    count: int
    keep_hours: float
    per_hour: float
    alert_count: int
    start_index: np.ndarray


def frame_durations(time: np.ndarray, layout: EpisodeLayout) -> np.ndarray:
    """``[N]`` duration of each frame [s]: until the next frame of its episode; the last as long as the one before.

    An episode of one frame gets 0.
    """
    n = time.shape[0]
    duration = np.zeros(n)
    if n > 1:
        duration[:-1] = np.diff(time)
    last = layout.stop - 1
    long_enough = layout.stop - layout.start > 1
    duration[last] = np.where(long_enough, duration[np.maximum(last - 1, 0)], 0.0)
    return duration


def false_alarms(
    time,
    prediction,
    true_mode,
    exit_time,
    *,
    episode=None,
    exit_episode=None,
    max_horizon: float = DEFAULT_MAX_HORIZON,
    n_modes: int = 3,
) -> FalseAlarms:
    """Alerts during lane keeping that no lane exit follows, per hour of lane keeping.

    Args:
        time: ``[N]`` frame times [s], strictly increasing within each episode.
        prediction: ``[N]`` predicted mode per frame.
        true_mode: ``[N]`` true mode (or the driver's label) per frame; -1 marks an unknown mode.
        exit_time: ``[E]`` lane-exit times [s]; ``episode``, ``exit_episode`` as in ``detect_lane_changes``.
        max_horizon: a lane exit up to this long after an alert ends justifies it [s].

    Returns:
        ``FalseAlarms``; frame durations as in ``frame_durations``.
    """
    max_horizon = check_positive(max_horizon, "max_horizon")
    f = checked_frames(time, prediction, exit_time, episode, exit_episode, n_modes)
    true_mode = as_modes(true_mode, "true_mode", n_modes=n_modes, length=f.time.shape[0], allow_unknown=True)
    return alarms_of(f, f.prediction != KEEP, true_mode, max_horizon)


def alarms_of(f: Frames, alert: np.ndarray, true_mode: np.ndarray, max_horizon: float,
              keep_hours: float | None = None) -> FalseAlarms:
    """``false_alarms`` of checked frames ``f``, an ``[N]`` alert mask and checked true modes (``keep_hours``
    computed when not given)."""
    first, last = runs(alert, f.layout)

    order = np.argsort(f.exit_row, kind="stable")
    exit_row, exit_code, exit_t = f.exit_row[order], f.exit_code[order], f.exit_time[order]
    following = np.searchsorted(exit_row, first, side="left")
    has_next = following < exit_row.shape[0]
    nxt = np.minimum(following, max(exit_row.shape[0] - 1, 0))
    justified = np.zeros(first.shape[0], dtype=bool)
    if exit_row.size:
        justified = has_next & (exit_code[nxt] == f.layout.code[first]) & (exit_t[nxt] <= f.time[last] + max_horizon)
    false = (true_mode[first] == KEEP) & ~justified

    if keep_hours is None:
        keep_hours = float(np.sum(frame_durations(f.time, f.layout)[true_mode == KEEP]) / 3600.0)
    count = int(np.sum(false))
    return FalseAlarms(
        count=count,
        keep_hours=keep_hours,
        per_hour=count / keep_hours if keep_hours > 0 else float("nan"),
        alert_count=int(first.shape[0]),
        start_index=first[false],
    )


def horizon_recall(
    time,
    prediction,
    exit_time,
    *,
    episode=None,
    exit_episode=None,
    bin_edges=DEFAULT_HORIZON_BINS,
    n_modes: int = 3,
) -> pd.DataFrame:
    """Recall of PREPARE or CHANGE (prediction non-KEEP) against the time left until the next lane exit.

    Args:
        time, prediction, exit_time, episode, exit_episode: as in ``detect_lane_changes``.
        bin_edges: ``[B + 1]`` increasing edges of the time-to-exit bins [s]; bins are ``[low, high)``.

    Returns:
        ``[B]`` rows: ``time_to_exit_low``, ``time_to_exit_high`` [s], ``n_frames``, ``n_alert`` and ``recall``
        (NaN for an empty bin). A frame belongs to the bin of the first lane exit of its episode at or after it.
    """
    edges = as_vector(bin_edges, "bin_edges")
    if edges.shape[0] < 2 or np.any(np.diff(edges) <= 0) or edges[0] < 0:
        raise ValueError(f"bin_edges must be >= 2 strictly increasing times >= 0 [s], got {edges.tolist()}")
    f = checked_frames(time, prediction, exit_time, episode, exit_episode, n_modes)
    n_bins = edges.shape[0] - 1
    order = np.argsort(f.exit_row, kind="stable")
    exit_row, exit_code, exit_t = f.exit_row[order], f.exit_code[order], f.exit_time[order]
    rows = np.arange(f.time.shape[0])
    n_frames = np.zeros(n_bins, dtype=np.int64)
    n_alert = np.zeros(n_bins, dtype=np.int64)
    if exit_row.size and rows.size:
        following = np.searchsorted(exit_row, rows, side="left")
        valid = following < exit_row.shape[0]
        nxt = np.minimum(following, exit_row.shape[0] - 1)
        valid &= exit_code[nxt] == f.layout.code
        time_to_exit = exit_t[nxt] - f.time
        b = np.searchsorted(edges, time_to_exit, side="right") - 1
        valid &= (b >= 0) & (b < n_bins)
        n_frames = np.bincount(b[valid], minlength=n_bins)
        n_alert = np.bincount(b[valid & (f.prediction != KEEP)], minlength=n_bins)
    with np.errstate(invalid="ignore", divide="ignore"):
        recall = np.where(n_frames > 0, n_alert / np.maximum(n_frames, 1), np.nan)
    return pd.DataFrame(
        {
            "time_to_exit_low": edges[:-1],
            "time_to_exit_high": edges[1:],
            "n_frames": n_frames,
            "n_alert": n_alert,
            "recall": recall,
        }
    )


def manoeuvre_summary(detections: pd.DataFrame, alarms: FalseAlarms) -> dict:
    """Headline numbers from ``detect_lane_changes`` and ``false_alarms``.

    Returns:
        ``n_lane_changes``, ``detection_rate``, ``mean_anticipation_time`` and ``median_anticipation_time`` [s]
        (over detected lane changes), ``false_alarms``, ``keep_hours`` [h] and ``false_alarms_per_hour`` [1/h].
    """
    for column in ("detected", "anticipation_time"):
        if column not in detections:
            raise ValueError(f"detections must be the table detect_lane_changes returns; it lacks {column!r}")
    anticipation = detections["anticipation_time"].to_numpy(dtype=float)[detections["detected"].to_numpy(bool)]
    n = len(detections)
    return {
        "n_lane_changes": n,
        "detection_rate": float(detections["detected"].mean()) if n else float("nan"),
        "mean_anticipation_time": float(np.mean(anticipation)) if anticipation.size else float("nan"),
        "median_anticipation_time": float(np.median(anticipation)) if anticipation.size else float("nan"),
        "false_alarms": alarms.count,
        "keep_hours": alarms.keep_hours,
        "false_alarms_per_hour": alarms.per_hour,
    }
