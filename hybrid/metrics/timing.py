"""The study's timing analysis (its Table I) from the drivers' own mode labels.

For each lane change (``lane_changes``: its lane-exit time ``t_exit`` and centre-crossing time ``t_cross``):

* **Matching.** Its CHANGE label is the run of CHANGE labels whose onset lies in
  ``[t_exit - max_lead, t_cross]`` and after the previous lane change's crossing in the episode, nearest to
  ``t_exit``. Without one the lane change has no CHANGE label (every metric NaN).
* ``T_P``: duration of the PREPARE label run that immediately precedes that CHANGE onset (CHANGE onset minus
  PREPARE onset) [s]; ``dT_P = t_exit -`` PREPARE onset [s]; ``dT_LC = t_exit -`` CHANGE onset [s]. So
  ``dT_P = T_P + dT_LC`` for every lane change.
* ``TTC_P``, ``THW_P``: the study's TTC (lead distance / ego speed) [s] and THW (ego speed / lead distance) [1/s]
  at the first PREPARE frame (the KEEP->PREPARE transition); ``TTC_LC``, ``THW_LC`` at the first CHANGE frame.
  NaN where there is no lead vehicle; such values are left out of the means.
* A lane change whose CHANGE label is not immediately preceded by PREPARE (a missed button press) has
  ``has_prepare_label`` False and NaN ``T_P``, ``dT_P``, ``TTC_P``, ``THW_P``.
* A label run already under way at the first frame of an episode has no known onset (``censored``): the metrics
  that need that onset are NaN.

PREPARE runs that end back in KEEP (aborted preparations) are reported apart with their durations.
``table_one`` gives, for each metric, the mean and SD (ddof=1) over drivers of the per-driver means, as the study
does, next to the study's values.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import pandas as pd

from ._checks import (
    CHANGE,
    KEEP,
    PREPARE,
    as_ids,
    as_modes,
    as_vector,
    check_positive,
    episode_layout,
    event_codes,
    run_first_of_frame,
    runs,
    show,
)
from .lane_changes import lane_changes

TIMING_METRICS = ("T_P", "dT_P", "dT_LC", "TTC_P", "TTC_LC", "THW_P", "THW_LC")
METRIC_UNITS = {"T_P": "s", "dT_P": "s", "dT_LC": "s", "TTC_P": "s", "TTC_LC": "s", "THW_P": "1/s", "THW_LC": "1/s"}

PAPER_TABLE_ONE = {
    "T_P": (3.05, 0.29),
    "dT_P": (2.66, 1.17),
    "dT_LC": (1.52, 0.28),
    "TTC_P": (1.34, 0.17),
    "TTC_LC": (1.20, 0.14),
    "THW_P": (0.80, 0.11),
    "THW_LC": (0.96, 0.12),
}
"""The study's Table I: mean and SD over its five drivers of the per-driver means."""

DEFAULT_MAX_LEAD = 10.0
"""Seconds before the lane exit a CHANGE label onset may lie and still belong to that lane change."""


class LabelTiming(NamedTuple):
    """Result of ``label_timing``.

    Attributes:
        lane_changes: one row per lane change (columns in ``label_timing``).
        aborted_preparations: one row per PREPARE run that ends back in KEEP.
    """

    lane_changes: pd.DataFrame
    aborted_preparations: pd.DataFrame


def label_timing(
    time,
    label,
    exit_time,
    crossing_time,
    *,
    ttc=None,
    thw=None,
    episode=None,
    exit_episode=None,
    driver=None,
    max_lead: float = DEFAULT_MAX_LEAD,
) -> LabelTiming:
    """Timing of the drivers' labels around each lane change, and the aborted preparations.

    Args:
        time: ``[N]`` frame times [s], strictly increasing within each episode.
        label: ``[N]`` the driver's mode label per frame (KEEP=0, PREPARE=1, CHANGE=2; -1 unknown).
        exit_time, crossing_time: ``[E]`` lane-exit and centre-crossing time of each lane change [s]
            (``lane_changes`` columns).
        ttc, thw: optional ``[N]`` the study's TTC [s] and THW [1/s] to the lead vehicle; NaN without one.
        episode, exit_episode: ``[N]`` episode id per frame and ``[E]`` per lane change (both or neither).
        driver: optional ``[N]`` driver id per frame (one driver per episode).
        max_lead: how long before the exit a CHANGE onset may lie [s].

    Returns:
        ``LabelTiming``. ``lane_changes`` rows follow ``exit_time``: ``episode`` and ``driver`` (when given),
        ``exit_time``, ``crossing_time``, ``change_onset_time``, ``prepare_onset_time`` [s],
        ``has_change_label``, ``has_prepare_label``, ``censored`` and the ``TIMING_METRICS``.
        ``aborted_preparations`` rows: ``episode``/``driver`` (when given), ``start_time``, ``end_time`` (first
        KEEP frame), ``duration`` [s], ``censored`` (began at the episode's first frame, so ``duration`` is a
        lower bound), ``TTC`` [s] and ``THW`` [1/s] at the first PREPARE frame.
    """
    time = as_vector(time, "time")
    n = time.shape[0]
    label = as_modes(label, "label", length=n, allow_unknown=True)
    layout = episode_layout(episode, time)
    exit_time = as_vector(exit_time, "exit_time")
    crossing_time = as_vector(crossing_time, "crossing_time", length=exit_time.shape[0])
    exit_code = event_codes(layout, exit_time.shape[0], episode, exit_episode, "exit_episode")
    ttc = np.full(n, np.nan) if ttc is None else as_vector(ttc, "ttc", length=n, allow_nan=True)
    thw = np.full(n, np.nan) if thw is None else as_vector(thw, "thw", length=n, allow_nan=True)
    max_lead = check_positive(max_lead, "max_lead")
    drivers = None if driver is None else _driver_per_frame(driver, layout, n)

    onsets = _label_onsets(time, label, layout, exit_time, crossing_time, exit_code, max_lead)
    change_time = _at(time, onsets.change)
    prepare_time = _at(time, onsets.prepare)
    rows = {
        "exit_time": exit_time,
        "crossing_time": crossing_time,
        "change_onset_time": change_time,
        "prepare_onset_time": prepare_time,
        "has_change_label": onsets.has_change,
        "has_prepare_label": onsets.has_prepare,
        "censored": onsets.censored,
        "T_P": change_time - prepare_time,
        "dT_P": exit_time - prepare_time,
        "dT_LC": exit_time - change_time,
        "TTC_P": _at(ttc, onsets.prepare),
        "TTC_LC": _at(ttc, onsets.change),
        "THW_P": _at(thw, onsets.prepare),
        "THW_LC": _at(thw, onsets.change),
    }
    n_events = exit_time.shape[0]
    event_rows = layout.start[exit_code] if n_events else np.zeros(0, dtype=np.int64)
    table = _with_ids(pd.DataFrame(rows), episode, layout.ids[exit_code] if n_events else [], drivers, event_rows)
    aborted_table = _aborted_preparations(time, label, layout, ttc, thw, episode, drivers)
    return LabelTiming(table, aborted_table)


class _LabelOnsets(NamedTuple):
    """Per lane change: the rows of its CHANGE and PREPARE label onsets (-1: none or censored) and flags."""

    change: np.ndarray
    prepare: np.ndarray
    has_change: np.ndarray
    has_prepare: np.ndarray
    censored: np.ndarray


def _previous_crossings(exit_time: np.ndarray, crossing_time: np.ndarray, exit_code: np.ndarray) -> np.ndarray:
    """``[E]`` crossing time [s] of the lane change before each one in the same episode (``-inf`` for the first)."""
    previous = np.full(exit_time.shape[0], -np.inf)
    order = np.lexsort((exit_time, exit_code))
    same = exit_code[order][1:] == exit_code[order][:-1]
    previous[order[1:][same]] = crossing_time[order[:-1][same]]
    return previous


def _label_onsets(time, label, layout, exit_time, crossing_time, exit_code, max_lead: float) -> _LabelOnsets:
    """Match each lane change to its CHANGE label run (the onset nearest the exit within ``max_lead`` before it,
    after the previous crossing and not after this crossing) and that run's preceding PREPARE run."""
    change_first, _ = runs(label == CHANGE, layout)
    prepare = label == PREPARE
    prepare_first, _ = runs(prepare, layout)
    prepare_start = run_first_of_frame(prepare, prepare_first)
    previous_crossing = _previous_crossings(exit_time, crossing_time, exit_code)

    n_events = exit_time.shape[0]
    change_onset = np.full(n_events, -1, dtype=np.int64)
    prepare_onset = np.full(n_events, -1, dtype=np.int64)
    has_change = np.zeros(n_events, dtype=bool)
    has_prepare = np.zeros(n_events, dtype=bool)
    censored = np.zeros(n_events, dtype=bool)
    for e in range(n_events):
        lo, hi = layout.start[exit_code[e]], layout.stop[exit_code[e]]
        a, b = np.searchsorted(change_first, [lo, hi])
        onsets = change_first[a:b]
        t_on = time[onsets]
        ok = (t_on >= exit_time[e] - max_lead) & (t_on > previous_crossing[e]) & (t_on <= crossing_time[e])
        if not ok.any():
            continue
        has_change[e] = True
        k_on = onsets[ok][np.argmin(np.abs(t_on[ok] - exit_time[e]))]
        if k_on == lo:
            censored[e] = True
            continue
        change_onset[e] = k_on
        if label[k_on - 1] == PREPARE:
            has_prepare[e] = True
            p_on = prepare_start[k_on - 1]
            if p_on == lo:
                censored[e] = True
            else:
                prepare_onset[e] = p_on
    return _LabelOnsets(change_onset, prepare_onset, has_change, has_prepare, censored)


def _aborted_preparations(time, label, layout, ttc, thw, episode, drivers) -> pd.DataFrame:
    """One row per PREPARE label run that ends back in KEEP within its episode (``label_timing``'s second table)."""
    n = time.shape[0]
    prepare_first, prepare_last = runs(label == PREPARE, layout)
    following = prepare_last + 1
    followed = following < layout.stop[layout.code[prepare_first]] if prepare_first.size else np.zeros(0, bool)
    aborted = followed & (label[np.minimum(following, n - 1)] == KEEP) if prepare_first.size else followed
    first, end = prepare_first[aborted], following[aborted]
    aborted_table = pd.DataFrame(
        {
            "start_time": time[first],
            "end_time": time[end],
            "duration": time[end] - time[first],
            "censored": first == layout.start_of_frame[first],
            "TTC": ttc[first],
            "THW": thw[first],
        }
    )
    return _with_ids(aborted_table, episode, layout.ids[layout.code[first]], drivers, first)


def lane_change_timing(
    time,
    y,
    psi,
    label,
    road,
    length,
    width,
    *,
    ttc=None,
    thw=None,
    episode=None,
    driver=None,
    max_lead: float = DEFAULT_MAX_LEAD,
) -> LabelTiming:
    """Lane changes from the ego trajectory and the label timing of each, for flat frames of many episodes.

    Args:
        time, y, psi, road, length, width, episode: as in ``lane_changes`` (``y`` the ego's lateral position [m],
            ``psi`` its heading [rad]: a dataset's ``ego_py``, ``ego_psi``).
        label, ttc, thw, driver, max_lead: as in ``label_timing``.

    Returns:
        ``LabelTiming`` whose ``lane_changes`` also has the ``lane_changes`` columns (indices, lanes, settled).
    """
    events = lane_changes(time, y, psi, road, length, width, episode=episode)
    timing = label_timing(
        time,
        label,
        events["exit_time"].to_numpy(),
        events["crossing_time"].to_numpy(),
        ttc=ttc,
        thw=thw,
        episode=episode,
        exit_episode=None if episode is None else events["episode"].to_numpy(),
        driver=driver,
        max_lead=max_lead,
    )
    extra = events.drop(columns=[c for c in ("episode", "exit_time", "crossing_time") if c in events])
    merged = pd.concat([timing.lane_changes, extra.reset_index(drop=True)], axis=1)
    return LabelTiming(merged, timing.aborted_preparations)


def driver_means(rows: pd.DataFrame, driver_column: str | None = "driver") -> pd.DataFrame:
    """Per-driver means of the ``TIMING_METRICS`` (NaN values left out) and counts of lane changes.

    Args:
        rows: ``label_timing(...).lane_changes``.
        driver_column: column with the driver id; None treats all rows as one driver, ``"all"``.

    Returns:
        Indexed by driver: the metric means and ``n_lane_changes``, ``n_with_prepare``, ``n_without_prepare``
        (a CHANGE label not preceded by PREPARE: a missed button press) and ``n_without_change_label``.
    """
    rows = _check_rows(rows, driver_column)
    groups = rows[driver_column] if driver_column is not None else pd.Series("all", index=rows.index, name="driver")
    grouped = rows.groupby(groups, sort=True)
    table = grouped[list(TIMING_METRICS)].mean()
    labelled = rows["has_change_label"].astype(bool) & ~rows["censored"].astype(bool)
    table["n_lane_changes"] = grouped.size()
    table["n_with_prepare"] = (labelled & rows["has_prepare_label"].astype(bool)).groupby(groups).sum()
    table["n_without_prepare"] = (labelled & ~rows["has_prepare_label"].astype(bool)).groupby(groups).sum()
    table["n_without_change_label"] = (~rows["has_change_label"].astype(bool)).groupby(groups).sum()
    table.index.name = driver_column or "driver"
    return table


def table_one(rows: pd.DataFrame, driver_column: str | None = "driver") -> pd.DataFrame:
    """The study's Table I: per metric, mean and SD (ddof=1) over drivers of the per-driver means.

    Args:
        rows, driver_column: as in ``driver_means``.

    Returns:
        Indexed by metric: ``unit``, ``mean``, ``sd`` (NaN with fewer than two drivers), ``n_drivers`` (drivers
        with a value), ``paper_mean``, ``paper_sd`` and ``within_paper_2sd`` (``mean`` within the study's
        mean +/- 2 SD).
    """
    means = driver_means(rows, driver_column)
    out = []
    for metric in TIMING_METRICS:
        values = means[metric].dropna().to_numpy(dtype=float)
        mean = float(np.mean(values)) if values.size else np.nan
        sd = float(np.std(values, ddof=1)) if values.size > 1 else np.nan
        paper_mean, paper_sd = PAPER_TABLE_ONE[metric]
        out.append(
            {
                "metric": metric,
                "unit": METRIC_UNITS[metric],
                "mean": mean,
                "sd": sd,
                "n_drivers": int(values.size),
                "paper_mean": paper_mean,
                "paper_sd": paper_sd,
                "within_paper_2sd": bool(abs(mean - paper_mean) <= 2.0 * paper_sd) if values.size else False,
            }
        )
    return pd.DataFrame(out).set_index("metric")


def _at(values: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """``values[rows]`` as floats, NaN where ``rows`` is -1."""
    out = np.full(rows.shape[0], np.nan)
    found = rows >= 0
    out[found] = values[rows[found]]
    return out


def _driver_per_frame(driver, layout, n: int) -> np.ndarray:
    drivers = as_ids(driver, "driver", n)
    codes, _ = pd.factorize(drivers)
    differs = codes != codes[layout.start_of_frame]
    if np.any(differs):
        i = int(np.flatnonzero(differs)[0])
        raise ValueError(
            f"driver must be constant within an episode; row {i} has {show(drivers[i])}, "
            f"its episode began with {show(drivers[layout.start_of_frame[i]])}"
        )
    return drivers


def _with_ids(table: pd.DataFrame, episode, episode_ids, drivers, rows: np.ndarray) -> pd.DataFrame:
    position = 0
    if episode is not None:
        table.insert(position, "episode", np.asarray(episode_ids))
        position += 1
    if drivers is not None:
        table.insert(position, "driver", drivers[rows])
    return table


def _check_rows(rows, driver_column) -> pd.DataFrame:
    if not isinstance(rows, pd.DataFrame):
        raise TypeError(f"rows must be the DataFrame label_timing returns, got {type(rows).__name__}")
    needed = [*TIMING_METRICS, "has_change_label", "has_prepare_label", "censored"]
    if driver_column is not None:
        needed.append(driver_column)
    missing = [c for c in needed if c not in rows]
    if missing:
        raise ValueError(f"rows lacks the columns {missing} (driver_column={driver_column!r})")
    return rows
