"""Cross-rate: a switching-emission model fitted on the 60 Hz sessions, applied to the same test sessions exported as
highD recordings at 60 Hz and at 25 Hz (highD's rate), scored per manoeuvre at both rates.

Each driver's test session goes through what a user's recordings go through: resampled to the rate
(``hybrid.sim.highd_corpus.resample``), written with ``write_highd`` (two decimals, no heading, highD's neighbour
columns), read back with ``read_highd``, and kept to the ego vehicles' tracks (the sidecar maps tracks to
episodes), so that the two rates differ in nothing but the rate. The model is applied as ``hybrid-intent apply``
applies it (``hybrid.study.apply.model_for``: its continuous-time motion parameters discretised for the data's
step, its guard's per-step probabilities carried to it with each mode's hazards held, the two decimals' rounding
added to its measurement noise) and scored by
``hybrid.study.apply.score_posterior``: lane changes detected before the lane exit, anticipation, false alarms per
10 min of lane keeping, at the most probable mode (alerts of at least the run's minimum duration), and the
operating curve's two headline numbers.

``cross_rate_rows`` gives one row per driver and rate; ``cross_rate_table`` pools the drivers (counts and hours
summed, anticipation averaged over the detected lane changes) and compares each figure at 25 Hz with its 60 Hz
value (``relative_difference``; ``within_tolerance`` at ``CROSS_RATE_TOLERANCE``).
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np
import pandas as pd

from hybrid.data.dataset import Dataset
from hybrid.data.recorded.highd import read_highd
from hybrid.data.recorded.highd_export import EGO_SLOT, write_highd
from hybrid.models.hybrid_model import HybridModel
from hybrid.sim.highd_corpus import resample
from hybrid.study.apply import combine_curves, model_for, score_posterior

CROSS_RATE = 25.0
"""The rate [Hz] the test sessions are exported at besides their own: highD's."""
CROSS_RATE_TOLERANCE = 0.10
"""How far (relative) a per-manoeuvre figure at ``CROSS_RATE`` may be from its value at the fitted rate."""
FIGURES = ("detection_rate", "mean_anticipation_s", "false_alarms_per_10_min",
           "anticipation_at_1_false_alarm_per_10_min_s", "false_alarms_per_10_min_at_95pct_detection")
"""The figures ``cross_rate_table`` compares, in its row order."""


def exported_egos(test: Dataset, frame_rate: float, folder) -> Dataset:
    """``test`` at ``frame_rate`` [Hz] as highD recording 1 in ``folder``, read back, its ego vehicles' tracks only
    (one episode each, in the order of ``test``'s episodes)."""
    native = 1.0 / test.dt
    data = test if abs(frame_rate - native) <= 1e-9 * native else resample(test, frame_rate)
    export = write_highd(data, folder, recording_id=1, overwrite=True)
    imported = read_highd(folder, expected_frame_rate=None)
    tracks = export.tracks
    egos = tracks.loc[tracks["slot"] == EGO_SLOT, "id"].to_numpy()
    keep = np.isin(np.asarray(imported.episodes["track_id"]), egos)
    if not keep.any():
        raise ValueError(f"the highD export of the test session in {folder} holds no ego track")
    return imported.select_episodes(keep)


def cross_rate_rows(model: HybridModel, test: Dataset, driver: int, *, frame_rate: float = CROSS_RATE,
                    min_alert_duration: float | None = None) -> tuple[list[dict], dict]:
    """``(rows, curves)``: two rows (``test``'s own rate, then ``frame_rate``) of ``model``'s per-manoeuvre figures
    on ``test`` exported at that rate (module docstring): ``driver, frame_rate, n_lane_changes, n_detected,
    anticipation_sum_s, false_alarms, keep_hours, anticipation_at_1_false_alarm_per_10_min_s,
    false_alarms_per_10_min_at_95pct_detection``; and ``{rate: operating curve}`` (``operating_curves``' table of
    the filtered and smoothed posteriors) at each rate."""
    if model.emission != "switching":
        raise ValueError(f"model: only a switching-emission model applies at another rate, got {model.emission!r}")
    rows, curves = [], {}
    with tempfile.TemporaryDirectory(prefix="cross-rate-") as tmp:
        for rate in (1.0 / test.dt, float(frame_rate)):
            data = exported_egos(test, rate, Path(tmp) / f"{rate:g}Hz")
            _, _, detections, evaluation, curve, headline = score_posterior(model_for(model, data), data,
                                                                            min_alert_duration=min_alert_duration)
            curves[float(rate)] = curve
            detected = detections["detected"].to_numpy(bool)
            rows.append({
                "driver": int(driver), "frame_rate": float(rate), "n_lane_changes": int(evaluation["n_lane_changes"]),
                "n_detected": int(detected.sum()),
                "anticipation_sum_s": float(np.sum(detections["anticipation_time"].to_numpy(float)[detected])),
                "false_alarms": int(evaluation["false_alarms"]), "keep_hours": float(evaluation["keep_hours"]),
                "anticipation_at_1_false_alarm_per_10_min_s":
                    float(headline["filtered"]["anticipation_at_1_false_alarm_per_10min"]),
                "false_alarms_per_10_min_at_95pct_detection":
                    float(headline["filtered"]["false_alarms_per_10min_at_95_detection"]),
            })
    return rows, curves


def _pooled(rows: pd.DataFrame, curve_headline: dict | None) -> dict:
    """The figures of ``FIGURES`` over the drivers of ``rows`` (one rate): counts and hours summed; the operating
    curve's two numbers those of ``curve_headline`` (the drivers' curves pooled: ``combine_curves``' headline of
    the filtered posterior) where given, else averaged over the drivers that have one."""
    changes, detected = rows["n_lane_changes"].sum(), rows["n_detected"].sum()
    hours = rows["keep_hours"].sum()
    if curve_headline is None:
        budget = _mean(rows["anticipation_at_1_false_alarm_per_10_min_s"])
        goal = _mean(rows["false_alarms_per_10_min_at_95pct_detection"])
    else:
        budget = float(curve_headline["anticipation_at_1_false_alarm_per_10min"])
        goal = float(curve_headline["false_alarms_per_10min_at_95_detection"])
    return {
        "detection_rate": detected / changes if changes else np.nan,
        "mean_anticipation_s": rows["anticipation_sum_s"].sum() / detected if detected else np.nan,
        "false_alarms_per_10_min": rows["false_alarms"].sum() / hours / 6.0 if hours > 0 else np.nan,
        "anticipation_at_1_false_alarm_per_10_min_s": budget,
        "false_alarms_per_10_min_at_95pct_detection": goal,
    }


def _mean(values: pd.Series) -> float:
    finite = values.to_numpy(float)
    finite = finite[np.isfinite(finite)]
    return float(finite.mean()) if finite.size else np.nan


def cross_rate_table(rows, curves: dict | None = None) -> pd.DataFrame:
    """One row per figure of ``FIGURES``: ``figure, fitted_rate, at_fitted_rate, cross_rate, at_cross_rate,
    relative_difference`` (``at_cross_rate / at_fitted_rate - 1``; NaN where the fitted-rate figure is 0 or either
    is NaN) and ``within_tolerance`` (``|relative_difference| <= CROSS_RATE_TOLERANCE``; for a figure that is 0 at
    both rates, True). ``curves`` (``{rate: [each driver's operating curve]}``): the operating curve's two numbers
    are read off the drivers' curves pooled (``hybrid.study.apply.combine_curves``); without, they are means over
    the drivers where they are defined (NaN: no threshold qualified)."""
    frame = pd.DataFrame(list(rows))
    if frame.empty:
        return pd.DataFrame(columns=["figure", "fitted_rate", "at_fitted_rate", "cross_rate", "at_cross_rate",
                                     "relative_difference", "within_tolerance"])
    rates = sorted(frame["frame_rate"].unique(), reverse=True)
    if len(rates) != 2:
        raise ValueError(f"rows must hold two frame rates, got {rates}")
    headlines = {r: None if curves is None else combine_curves(curves[r])[1]["filtered"] for r in rates}
    fitted, other = (_pooled(frame[frame["frame_rate"] == r], headlines[r]) for r in rates)
    out = []
    for name in FIGURES:
        a, b = fitted[name], other[name]
        if np.isfinite(a) and np.isfinite(b) and a == 0 and b == 0:
            difference, within = 0.0, True
        elif np.isfinite(a) and np.isfinite(b) and a != 0:
            difference = b / a - 1.0
            within = bool(abs(difference) <= CROSS_RATE_TOLERANCE)
        else:
            difference, within = np.nan, False
        out.append({"figure": name, "fitted_rate": rates[0], "at_fitted_rate": a, "cross_rate": rates[1],
                    "at_cross_rate": b, "relative_difference": difference, "within_tolerance": within})
    return pd.DataFrame(out)


def first_hours(dataset: Dataset, hours: float) -> Dataset:
    """The first episodes of ``dataset`` (in its order) that together last at most ``hours`` [h] (at least one)."""
    seconds = np.cumsum(np.asarray(dataset.episodes["n_frames"]) * dataset.dt)
    count = max(1, int(np.searchsorted(seconds, hours * 3600.0 * (1 + 1e-9), side="right")))
    keep = np.zeros(dataset.n_episodes, bool)
    keep[:count] = True
    return dataset.select_episodes(keep)


def cross_rate_tables(test: Dataset, evaluation, min_alert_duration: float | None = None, show=None,
                      hours: float | None = None) -> dict:
    """The tables of every driver's switching model in ``evaluation.switching_models``
    (``hybrid.study.evaluation.Evaluation``) on its test session in ``test``: ``cross_rate`` (``cross_rate_table``
    with the drivers' curves pooled), ``cross_rate_drivers`` (the rows of ``cross_rate_rows``) and
    ``cross_rate_curves`` (the pooled operating curve at each rate: ``frame_rate`` then ``combine_curves``'
    columns); empty tables without switching models. ``hours``: of each driver's test session, only the first
    episodes that last at most that long (``first_hours``); None: all of it. ``show(text)``, when given, as each
    driver starts."""
    rows, curves = [], {}
    for driver, model in sorted(evaluation.switching_models.items()):
        if show is not None:
            show(f"driver {driver}: exported at {1 / test.dt:g} and {CROSS_RATE:g} Hz, applied")
        session = test.for_driver(driver)
        session = session if hours is None else first_hours(session, hours)
        driver_rows, driver_curves = cross_rate_rows(model, session, driver, min_alert_duration=min_alert_duration)
        rows += driver_rows
        for rate, curve in driver_curves.items():
            curves.setdefault(rate, []).append(curve)
    pooled = [combine_curves(c)[0].assign(frame_rate=rate) for rate, c in curves.items()]
    pooled = pd.concat(pooled, ignore_index=True) if pooled else pd.DataFrame(columns=["frame_rate"])
    pooled = pooled[["frame_rate", *[c for c in pooled.columns if c != "frame_rate"]]]
    return {"cross_rate": cross_rate_table(rows, curves or None), "cross_rate_drivers": pd.DataFrame(rows),
            "cross_rate_curves": pooled}


__all__ = ["CROSS_RATE", "CROSS_RATE_TOLERANCE", "FIGURES", "cross_rate_rows", "cross_rate_table", "cross_rate_tables",
           "exported_egos", "first_hours"]
