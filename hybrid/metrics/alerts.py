"""Alerts with a minimum duration, and the operating curve of a predictor as its alert threshold sweeps.

An *alert* is a run of frames predicted other than KEEP, within one episode, that lasts at least ``min_duration``
seconds (the sum of its frames' durations, ``frame_durations``); shorter runs are read as KEEP. From a mode
posterior, the prediction is either the most probable mode or ``P(not KEEP) >= threshold``. The alerts are scored
per manoeuvre as in ``manoeuvres``: detection before the lane exit, anticipation time, false alarms over lane
keeping (here per 10 minutes of it).

The **operating curve** scores every threshold of a sweep. Two numbers summarise it:

* anticipation at a false-alarm budget (default 1 per 10 min): the largest mean anticipation time, misses
  counted as 0 s, over the thresholds whose false-alarm rate is within the budget;
* false alarms at a detection rate (default 95 %): the smallest false-alarm rate over the thresholds that detect
  at least that share of the lane changes.

Both are NaN when no threshold of the sweep qualifies.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from ._checks import KEEP, as_modes, as_vector, check_positive, episode_layout, run_first_of_frame, runs
from .manoeuvres import (
    DEFAULT_MAX_HORIZON,
    DEFAULT_TOLERANCE,
    alarms_of,
    checked_frames,
    detect_lane_changes,
    detections,
    false_alarms,
    frame_durations,
)

DEFAULT_MIN_ALERT_DURATION = 0.2
"""Seconds a run of non-KEEP predictions must last to count as an alert."""

DEFAULT_THRESHOLDS = np.unique(np.round(np.concatenate([np.linspace(0.02, 0.98, 49), 1.0 - np.logspace(-2, -6, 9)]),
                                        12))
"""Thresholds on ``P(not KEEP)`` of the default sweep: 0.02 to 0.98 by 0.02, and 0.99 to 1 - 1e-6."""

CURVE_COLUMNS = (
    "threshold",
    "n_lane_changes",
    "detection_rate",
    "mean_anticipation_time",
    "expected_anticipation_time",
    "false_alarms",
    "keep_hours",
    "false_alarms_per_10min",
)


def _long_runs(alert: np.ndarray, layout, cumulative: np.ndarray, min_duration: float) -> np.ndarray:
    """``alert [N]`` without its runs shorter than ``min_duration`` [s]; ``cumulative [N + 1]`` is the running sum
    of the frame durations."""
    first, last = runs(alert, layout)
    if first.size == 0:
        return alert
    # A nanosecond's slack, so that 12 frames at 60 Hz make 0.2 s whatever the rounding of the sums.
    short = cumulative[last + 1] - cumulative[first] < min_duration - 1e-9
    run_of_frame = np.searchsorted(first, run_first_of_frame(alert, first))
    return alert & ~short[np.minimum(run_of_frame, first.shape[0] - 1)]


def _cumulative_durations(time: np.ndarray, layout) -> np.ndarray:
    return np.concatenate([[0.0], np.cumsum(frame_durations(time, layout))])


def suppress_short_alerts(time, prediction, *, min_duration: float = DEFAULT_MIN_ALERT_DURATION, episode=None,
                          n_modes: int = 3) -> np.ndarray:
    """``[N]`` the prediction with every non-KEEP run shorter than ``min_duration`` [s] set to KEEP.

    Args:
        time: ``[N]`` frame times [s], strictly increasing within each episode.
        prediction: ``[N]`` predicted mode per frame (ints, KEEP=0).
        min_duration: shortest alert [s]; 0 keeps every run.
        episode: optional ``[N]`` episode id per frame (episodes contiguous).
        n_modes: number of modes the predictions range over.
    """
    time = as_vector(time, "time")
    prediction = as_modes(prediction, "prediction", n_modes=n_modes, length=time.shape[0])
    min_duration = check_positive(min_duration, "min_duration", allow_zero=True)
    layout = episode_layout(episode, time)
    alert = prediction != KEEP
    kept = _long_runs(alert, layout, _cumulative_durations(time, layout), min_duration)
    return np.where(alert & ~kept, KEEP, prediction)


def _probability(not_keep_probability, n: int) -> np.ndarray:
    probability = as_vector(not_keep_probability, "not_keep_probability", length=n)
    bad = (probability < 0) | (probability > 1)
    if np.any(bad):
        i = int(np.flatnonzero(bad)[0])
        raise ValueError(f"not_keep_probability must lie in [0, 1], got {probability[i]} at index {i}")
    return probability


def _check_threshold(threshold) -> float:
    if not 0.0 < float(threshold) <= 1.0:
        raise ValueError(f"threshold must lie in (0, 1], got {threshold!r}")
    return float(threshold)


def threshold_alerts(time, not_keep_probability, threshold: float, *,
                     min_duration: float = DEFAULT_MIN_ALERT_DURATION, episode=None) -> np.ndarray:
    """``[N]`` 1 where ``P(not KEEP) >= threshold`` in an alert lasting at least ``min_duration`` [s], else 0."""
    probability = _probability(not_keep_probability, np.shape(time)[0])
    raw = (probability >= _check_threshold(threshold)).astype(np.int64)
    return suppress_short_alerts(time, raw, min_duration=min_duration, episode=episode, n_modes=2)


def _scores(detected: pd.DataFrame, alarms) -> dict:
    found = detected["detected"].to_numpy(bool)
    anticipation = detected["anticipation_time"].to_numpy(float)
    n = found.shape[0]
    return {
        "n_lane_changes": n,
        "detection_rate": float(found.mean()) if n else float("nan"),
        "mean_anticipation_time": float(anticipation[found].mean()) if found.any() else float("nan"),
        "expected_anticipation_time": float(np.where(found, anticipation, 0.0).mean()) if n else float("nan"),
        "false_alarms": alarms.count,
        "keep_hours": alarms.keep_hours,
        "false_alarms_per_10min": alarms.per_hour / 6.0,
    }


def operating_point(time, prediction, true_mode, exit_time, *, episode=None, exit_episode=None,
                    tolerance: float = DEFAULT_TOLERANCE, max_horizon: float = DEFAULT_MAX_HORIZON,
                    n_modes: int = 3) -> dict:
    """Per-manoeuvre scores of one alert prediction (alerts already filtered by duration).

    Returns:
        ``n_lane_changes``, ``detection_rate``, ``mean_anticipation_time`` [s] (over detected lane changes),
        ``expected_anticipation_time`` [s] (misses counted as 0 s), ``false_alarms``, ``keep_hours`` [h] and
        ``false_alarms_per_10min``.
    """
    detected = detect_lane_changes(time, prediction, exit_time, episode=episode, exit_episode=exit_episode,
                                   tolerance=tolerance, max_horizon=max_horizon, n_modes=n_modes)
    alarms = false_alarms(time, prediction, true_mode, exit_time, episode=episode, exit_episode=exit_episode,
                          max_horizon=max_horizon, n_modes=n_modes)
    return _scores(detected, alarms)


def operating_curve(time, not_keep_probability, true_mode, exit_time, *, episode=None, exit_episode=None,
                    thresholds=DEFAULT_THRESHOLDS, min_duration: float = DEFAULT_MIN_ALERT_DURATION,
                    tolerance: float = DEFAULT_TOLERANCE, max_horizon: float = DEFAULT_MAX_HORIZON) -> pd.DataFrame:
    """The per-manoeuvre scores of ``P(not KEEP) >= threshold`` alerts at every threshold.

    The inputs are checked once; each threshold then costs one pass of numpy over the frames.

    Args:
        time: ``[N]`` frame times [s], strictly increasing within each episode.
        not_keep_probability: ``[N]`` the predictor's probability that the mode is not KEEP.
        true_mode: ``[N]`` true mode (or label) per frame; -1 unknown.
        exit_time: ``[E]`` lane-exit times [s]; ``episode``, ``exit_episode`` as in ``detect_lane_changes``.
        thresholds: ``[S]`` thresholds in (0, 1].
        min_duration: shortest alert [s].
        tolerance, max_horizon: as in ``detect_lane_changes`` and ``false_alarms`` [s].

    Returns:
        ``[S]`` rows with the ``CURVE_COLUMNS``, in the order of ``thresholds``.
    """
    thresholds = as_vector(thresholds, "thresholds")
    if thresholds.size == 0:
        raise ValueError("thresholds must hold at least one threshold in (0, 1]")
    for threshold in thresholds:
        _check_threshold(threshold)
    time = as_vector(time, "time")
    n = time.shape[0]
    probability = _probability(not_keep_probability, n)
    frames = checked_frames(time, np.zeros(n, dtype=np.int64), exit_time, episode, exit_episode, n_modes=2)
    true_mode = as_modes(true_mode, "true_mode", n_modes=3, length=n, allow_unknown=True)
    min_duration = check_positive(min_duration, "min_duration", allow_zero=True)
    tolerance = check_positive(tolerance, "tolerance", allow_zero=True)
    max_horizon = check_positive(max_horizon, "max_horizon")
    cumulative = _cumulative_durations(time, frames.layout)
    keep_hours = float(np.sum(frame_durations(time, frames.layout)[true_mode == KEEP]) / 3600.0)
    rows = []
    for threshold in thresholds:
        alert = _long_runs(probability >= threshold, frames.layout, cumulative, min_duration)
        point = _scores(detections(frames, alert, tolerance, max_horizon),
                        alarms_of(frames, alert, true_mode, max_horizon, keep_hours))
        rows.append({"threshold": float(threshold), **point})
    return pd.DataFrame(rows, columns=list(CURVE_COLUMNS))


def _check_curve(curve: pd.DataFrame) -> None:
    missing = [c for c in CURVE_COLUMNS if c not in getattr(curve, "columns", ())]
    if missing:
        raise ValueError(f"curve must be the table operating_curve returns; it lacks {missing}")


def anticipation_at_false_alarm_rate(curve: pd.DataFrame, rate_per_10min: float = 1.0) -> float:
    """The largest expected anticipation time [s] (misses as 0 s) over the thresholds of ``curve`` with at most
    ``rate_per_10min`` false alarms per 10 min of lane keeping; NaN when none has so few."""
    _check_curve(curve)
    rate = check_positive(rate_per_10min, "rate_per_10min", allow_zero=True)
    within = curve["false_alarms_per_10min"].to_numpy(float) <= rate
    values = curve["expected_anticipation_time"].to_numpy(float)[within]
    return float(np.nanmax(values)) if np.any(np.isfinite(values)) else float("nan")


def false_alarms_at_detection_rate(curve: pd.DataFrame, detection_rate: float = 0.95) -> float:
    """The smallest false-alarm rate [per 10 min] over the thresholds of ``curve`` that detect at least
    ``detection_rate`` of the lane changes; NaN when none detects so many."""
    _check_curve(curve)
    share = check_positive(detection_rate, "detection_rate")
    if share > 1:
        raise ValueError(f"detection_rate must lie in (0, 1], got {detection_rate!r}")
    enough = curve["detection_rate"].to_numpy(float) >= share
    values = curve["false_alarms_per_10min"].to_numpy(float)[enough]
    return float(np.nanmin(values)) if np.any(np.isfinite(values)) else float("nan")
