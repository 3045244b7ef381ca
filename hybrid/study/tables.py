"""The study's score tables of an evaluated population (``hybrid.study.evaluation.Evaluation``).

Per frame (``frame_scores_table``: accuracy, balanced accuracy and macro F1 against the labels and the true modes,
overall, by scenario and by driver), per manoeuvre (``manoeuvre_table``: detection, anticipation, false alarms and
where they start; an alert is a run of non-KEEP prediction lasting at least ``min_alert_duration``, shorter runs
read as KEEP, ``alert_predictions``), the operating curves of every model as the threshold on ``P(not KEEP)``
sweeps and their summary numbers (``operating_curves_table``, ``operating_points_table``), calibration
(``calibration_table``), recall against the time to the lane exit (``horizon_table``), confusion matrices, the
hybrid posterior at other likelihood temperatures (``tempering_table``), the drivers' behaviour
(``behaviour_tables``: Table I, lateral offsets), one headline row per model, the pooled models beside the
individual ones and what subsampling costs the SVM.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from hybrid.core.modes import CHANGE, KEEP
from hybrid.data.dataset import Dataset
from hybrid.metrics import (
    DEFAULT_MIN_ALERT_DURATION,
    anticipation_at_false_alarm_rate,
    brier_score,
    confusion_table,
    detect_lane_changes,
    expected_calibration_error,
    false_alarms,
    false_alarms_at_detection_rate,
    frame_report,
    horizon_recall,
    lateral_offset_densities,
    lateral_offset_ks,
    manoeuvre_summary,
    operating_curve,
    operating_point,
    reliability_diagram,
    scenario_accuracy_table,
    suppress_short_alerts,
)
from hybrid.study.baselines import BASELINES, svm_subsample_cost
from hybrid.study.evaluation import Evaluation
from hybrid.study.protocol import FITTED, GUARD, MODELS, StudyScale, lateral_offsets
from hybrid.study.table_one import study_table


def fits_table(fits: list) -> pd.DataFrame:
    """The fit rows as a table; the count of folds without every mode stays an integer (empty for the models
    without a cross-validation)."""
    table = pd.DataFrame(fits)
    if "cv_folds_missing_modes" in table:
        table["cv_folds_missing_modes"] = table["cv_folds_missing_modes"].astype("Int64")
    return table


def frame_scores_table(ev: Evaluation) -> pd.DataFrame:
    """Per-frame scores of every model against labels and true modes, overall, by scenario and by driver."""
    parts = []
    for reference in ("label", "mode"):
        y = ev.frames[reference].to_numpy()
        for name, pred in ev.predictions.items():
            report = frame_report(y, pred, scenario=ev.frames["scenario"].to_numpy(),
                                  driver=ev.frames["driver"].to_numpy())
            parts.append(report.assign(model=name, reference=reference))
    table = pd.concat(parts, ignore_index=True)
    return table[["model", "reference", "grouping", "group", "n_frames", "accuracy", "balanced_accuracy", "macro_f1"]]


def false_alarm_kinds(ev: Evaluation, prediction, alarms, after_exit: float = 3.0) -> dict:
    """Where each false alarm starts: within ``after_exit`` seconds after a lane exit of its episode (the end of
    a change), in an alert during which the true mode leaves KEEP (an intention the driver then gave up), or in
    plain lane keeping. Returns counts ``false_alarms_after_change``, ``false_alarms_with_intent``,
    ``false_alarms_plain``."""
    f = ev.frames
    episode, t, mode = f["episode"].to_numpy(), f["time"].to_numpy(), f["mode"].to_numpy()
    alert = np.asarray(prediction) != 0
    exits = ev.exits.groupby("episode")["exit_time"].apply(np.asarray).to_dict()
    kinds = {"false_alarms_after_change": 0, "false_alarms_with_intent": 0, "false_alarms_plain": 0}
    for start in alarms.start_index:
        stop = start
        while stop < len(alert) and alert[stop] and episode[stop] == episode[start]:
            stop += 1
        before = exits.get(episode[start], np.zeros(0))
        if np.any((before <= t[start]) & (before >= t[start] - after_exit)):
            kinds["false_alarms_after_change"] += 1
        elif np.any(mode[start:stop] != 0):
            kinds["false_alarms_with_intent"] += 1
        else:
            kinds["false_alarms_plain"] += 1
    return kinds


def tempering_table(ev: Evaluation, min_alert_duration: float = DEFAULT_MIN_ALERT_DURATION) -> pd.DataFrame:
    """The hybrid posteriors at each likelihood temperature (``hybrid.core.posterior``): balanced accuracy against
    labels and true modes, ECE against true modes, lane changes detected, mean anticipation, and false alarms per
    10 min of lane keeping (all, and those starting within 3 s after a lane exit; alerts as in
    ``manoeuvre_table``). The ``fitted`` rows use each driver's temperature from its training residuals; their
    ``temperature`` is the mean over the drivers."""
    if not ev.tempered:
        return pd.DataFrame()
    fitted = [r["likelihood_temperature"] for r in ev.fits if r["model"] == "Hybrid"]  # the one-step emission's
    names = {key: f"{key[0]}, temperature {key[1]}" for key in ev.tempered}
    probabilities = {names[key]: p for key, p in ev.tempered.items()}
    sub = Evaluation(ev.frames, probabilities, {n: p.argmax(axis=1) for n, p in probabilities.items()}, ev.exits)
    scores = frame_scores_table(sub)
    overall = scores[scores["grouping"] == "overall"].set_index(["model", "reference"])["balanced_accuracy"]
    manoeuvres = manoeuvre_table(sub, min_alert_duration)[0].set_index("model")
    calibration = calibration_table(sub)[0].set_index("model")
    rows = []
    for (model, tau), name in names.items():
        m = manoeuvres.loc[name]
        rows.append({
            "model": model, "fitted": tau == FITTED,
            "temperature": float(np.mean(fitted)) if tau == FITTED else tau,
            "balanced_accuracy_vs_label": overall[(name, "label")],
            "balanced_accuracy_vs_mode": overall[(name, "mode")],
            "ece_vs_mode": calibration.loc[name, "ece_vs_mode"],
            "detection_rate": m["detection_rate"], "mean_anticipation_s": m["mean_anticipation_time"],
            "false_alarms_per_10_min": m["false_alarms_per_10_min"],
            "false_alarms_after_change_per_10_min": m["false_alarms_after_change"] / m["keep_hours"] / 6.0
            if m["keep_hours"] > 0 else np.nan,
        })
    return pd.DataFrame(rows).sort_values(["model", "fitted", "temperature"], ignore_index=True)


def alert_predictions(ev: Evaluation, min_alert_duration: float = DEFAULT_MIN_ALERT_DURATION) -> dict:
    """``{model: [N]}`` each model's most probable mode with every non-KEEP run shorter than
    ``min_alert_duration`` [s] read as KEEP: the alerts the per-manoeuvre scores judge."""
    f = ev.frames
    return {name: suppress_short_alerts(f["time"], pred, min_duration=min_alert_duration, episode=f["episode"])
            for name, pred in ev.predictions.items()}


def manoeuvre_table(ev: Evaluation, min_alert_duration: float = DEFAULT_MIN_ALERT_DURATION
                    ) -> tuple[pd.DataFrame, dict]:
    """Lane-change detection, anticipation and false alarms per model; and each model's per-manoeuvre rows.

    An alert is a run of non-KEEP prediction (most probable mode) lasting at least ``min_alert_duration`` [s]
    (``alert_predictions``); 0 judges every run, however short."""
    f = ev.frames
    rows, per_change = [], {}
    for name, pred in alert_predictions(ev, min_alert_duration).items():
        det = detect_lane_changes(f["time"], pred, ev.exits["exit_time"], episode=f["episode"],
                                  exit_episode=ev.exits["episode"])
        alarms = false_alarms(f["time"], pred, f["mode"], ev.exits["exit_time"], episode=f["episode"],
                              exit_episode=ev.exits["episode"])
        per_change[name] = det.assign(episode=ev.exits["episode"].to_numpy(), exit_time=ev.exits["exit_time"])
        rows.append({"model": name, **manoeuvre_summary(det, alarms), **false_alarm_kinds(ev, pred, alarms)})
    table = pd.DataFrame(rows)
    table["false_alarms_per_10_min"] = table["false_alarms_per_hour"] / 6.0
    return table, per_change


OPERATING_THRESHOLDS = np.unique(np.round(np.concatenate([np.linspace(0.05, 0.95, 19), 1.0 - np.logspace(-2, -6, 5)]),
                                          12))
"""Thresholds on ``P(not KEEP)`` of the study's operating curves: 0.05 to 0.95 by 0.05, and 0.99 to 1 - 1e-6."""
FALSE_ALARM_BUDGET = 1.0
"""False alarms per 10 min of lane keeping at which the operating points table reads the anticipation."""
DETECTION_GOAL = 0.95
"""Share of lane changes detected at which the operating points table reads the false-alarm rate."""


def not_keep_probability(probabilities) -> np.ndarray:
    """``[N]`` ``1 - P(KEEP)`` of ``[N, K]`` mode probabilities, clipped to [0, 1] against rounding."""
    return np.clip(1.0 - np.asarray(probabilities, np.float64)[:, 0], 0.0, 1.0)


def operating_curves_table(ev: Evaluation, min_alert_duration: float = DEFAULT_MIN_ALERT_DURATION,
                           thresholds=OPERATING_THRESHOLDS, models=MODELS) -> pd.DataFrame:
    """Each model's operating curve over all test frames (every driver at once): the per-manoeuvre scores of the
    alerts ``P(not KEEP) >= threshold`` lasting at least ``min_alert_duration`` [s], at every threshold.

    Returns:
        one row per model (those of ``models`` that ``ev`` holds) and threshold: ``model`` and the
        ``hybrid.metrics.CURVE_COLUMNS``.
    """
    f = ev.frames
    parts = []
    for name in [m for m in models if m in ev.probabilities]:
        curve = operating_curve(f["time"], not_keep_probability(ev.probabilities[name]), f["mode"],
                                ev.exits["exit_time"], episode=f["episode"], exit_episode=ev.exits["episode"],
                                thresholds=thresholds, min_duration=min_alert_duration)
        parts.append(curve.assign(model=name))
    table = pd.concat(parts, ignore_index=True)
    return table[["model", *[c for c in table.columns if c != "model"]]]


def operating_points_table(ev: Evaluation, curves: pd.DataFrame,
                           min_alert_duration: float = DEFAULT_MIN_ALERT_DURATION) -> pd.DataFrame:
    """Per model of ``curves`` (an ``operating_curves_table`` of ``ev``): the anticipation [s] (misses as 0 s) at
    ``FALSE_ALARM_BUDGET`` false alarms per 10 min, the false alarms per 10 min at ``DETECTION_GOAL`` of the lane
    changes detected (NaN where no threshold of the sweep qualifies), and the default operating point (most
    probable mode, alerts as in ``manoeuvre_table``): its detection rate, expected anticipation [s] and false
    alarms per 10 min."""
    f = ev.frames
    alerts = alert_predictions(ev, min_alert_duration)
    rows = []
    for name, curve in curves.groupby("model", sort=False):
        point = operating_point(f["time"], alerts[name], f["mode"], ev.exits["exit_time"], episode=f["episode"],
                                exit_episode=ev.exits["episode"])
        rows.append({
            "model": name,
            "anticipation_at_1_false_alarm_per_10_min_s": anticipation_at_false_alarm_rate(curve, FALSE_ALARM_BUDGET),
            "false_alarms_per_10_min_at_95pct_detection": false_alarms_at_detection_rate(curve, DETECTION_GOAL),
            "default_detection_rate": point["detection_rate"],
            "default_expected_anticipation_s": point["expected_anticipation_time"],
            "default_false_alarms_per_10_min": point["false_alarms_per_10min"],
        })
    return pd.DataFrame(rows)


def calibration_table(ev: Evaluation) -> tuple[pd.DataFrame, dict]:
    """Brier score and ECE of every model's probabilities (against true modes and labels); reliability diagrams
    against the true modes."""
    rows, diagrams = [], {}
    for name, p in ev.probabilities.items():
        row = {"model": name}
        for reference in ("mode", "label"):
            y = ev.frames[reference].to_numpy()
            row[f"brier_vs_{reference}"] = brier_score(p, y)
            row[f"ece_vs_{reference}"] = expected_calibration_error(p, y)
        rows.append(row)
        diagrams[name] = reliability_diagram(p, ev.frames["mode"].to_numpy())
    return pd.DataFrame(rows), diagrams


def horizon_table(ev: Evaluation) -> dict:
    """Recall of a non-KEEP prediction against the time to the next lane exit, per model."""
    f = ev.frames
    return {name: horizon_recall(f["time"], pred, ev.exits["exit_time"], episode=f["episode"],
                                 exit_episode=ev.exits["episode"]) for name, pred in ev.predictions.items()}


def confusion_tables(ev: Evaluation, reference: str = "label") -> dict:
    """Row-normalised confusion matrices of every model against ``reference`` (``"label"`` or ``"mode"``)."""
    y = ev.frames[reference].to_numpy()
    return {name: confusion_table(y, pred) for name, pred in ev.predictions.items()}


def behaviour_tables(dataset: Dataset) -> dict:
    """The study's analysis of the drivers' behaviour: Table I and the lateral offsets in KEEP vs PREPARE."""
    table, per_driver, timing = study_table(dataset)
    offset = lateral_offsets(dataset)
    label = dataset.frames["label"]
    ks_rows = []
    for d in np.unique(dataset.frames["driver"]):
        where = dataset.frames["driver"] == d
        ks = lateral_offset_ks(offset, label, where=where)
        ks_rows.append({"driver": int(d), **ks._asdict()})
    pooled = lateral_offset_ks(offset, label)
    ks_rows.append({"driver": "all", **pooled._asdict()})
    return {
        "table_one": table, "per_driver_means": per_driver, "timing_rows": timing.lane_changes,
        "lateral_offset_ks": pd.DataFrame(ks_rows), "densities": lateral_offset_densities(offset, label),
    }


LOW_SPEED = 5.0
"""Ego speed [m/s] below which lateral intent has no meaning: the synthetic drivers keep their lane below it
(``hybrid.sim.drivers.DriverTraits.min_change_speed``), so any alert there is a false one."""


def low_speed_table(ev: Evaluation, min_alert_duration: float = DEFAULT_MIN_ALERT_DURATION) -> pd.DataFrame:
    """Per model: the test frames slower than ``LOW_SPEED`` (stop-and-go traffic) and how many of those a car
    spends lane keeping (true mode KEEP, the labels where the frames carry no modes) lie inside an alert (the most
    probable mode not KEEP, in a run of at least ``min_alert_duration`` [s]): the false alerts of slow traffic. A
    change under way when the car slows goes on (``hybrid.sim.drivers``), so some slow frames are rightly alerted
    on; they are counted apart. Columns ``model, slow_frames, share_of_frames, slow_keep_frames, alerting_share``
    (of the slow lane-keeping frames), ``alerting_share_all`` (of every slow frame), ``change_share`` (of the
    alerting slow lane-keeping frames, those read as a CHANGE); empty when the frames carry no ``speed``."""
    f = ev.frames
    columns = ["model", "slow_frames", "share_of_frames", "slow_keep_frames", "alerting_share",
               "alerting_share_all", "change_share"]
    if "speed" not in f:
        return pd.DataFrame(columns=columns)
    slow = f["speed"].to_numpy() < LOW_SPEED
    truth = f["mode"].to_numpy() if "mode" in f else f["label"].to_numpy()
    keeping = slow & (truth == KEEP)
    rows = []
    for name, prediction in ev.predictions.items():
        kept = suppress_short_alerts(f["time"].to_numpy(), prediction, min_duration=min_alert_duration,
                                     episode=f["episode"].to_numpy())
        alerts = kept != KEEP
        false = alerts & keeping
        rows.append({"model": name, "slow_frames": int(slow.sum()), "share_of_frames": float(slow.mean()),
                     "slow_keep_frames": int(keeping.sum()),
                     "alerting_share": float(false.sum() / keeping.sum()) if keeping.any() else float("nan"),
                     "alerting_share_all": float(alerts[slow].mean()) if slow.any() else float("nan"),
                     "change_share": float(np.mean(kept[false] == CHANGE)) if false.any() else float("nan")})
    return pd.DataFrame(rows, columns=columns)


def population_tables(ev: Evaluation, prefix: str = "", min_alert_duration: float = DEFAULT_MIN_ALERT_DURATION
                      ) -> dict:
    """All score tables of one evaluated population, keyed ``prefix + name`` (alerts of the per-manoeuvre scores
    lasting at least ``min_alert_duration`` [s])."""
    manoeuvres, per_change = manoeuvre_table(ev, min_alert_duration)
    calibration, diagrams = calibration_table(ev)
    return {
        f"{prefix}frame_scores": frame_scores_table(ev),
        f"{prefix}scenario_accuracy": scenario_accuracy_table(ev.frames["label"].to_numpy(), ev.predictions,
                                                              ev.frames["scenario"].to_numpy()),
        f"{prefix}manoeuvres": manoeuvres,
        f"{prefix}per_manoeuvre": per_change,
        f"{prefix}calibration": calibration,
        f"{prefix}reliability": diagrams,
        f"{prefix}horizon": horizon_table(ev),
        f"{prefix}confusion_vs_label": confusion_tables(ev, "label"),
        f"{prefix}confusion_vs_mode": confusion_tables(ev, "mode"),
        f"{prefix}fits": fits_table(ev.fits),
        f"{prefix}tempering": tempering_table(ev, min_alert_duration),
        f"{prefix}low_speed": low_speed_table(ev, min_alert_duration),
    }


def headline_table(tables: dict, prefix: str = "") -> pd.DataFrame:
    """One row per model: accuracy and balanced accuracy (vs labels and true modes), detection, anticipation,
    false alarms per 10 min of lane keeping, ECE."""
    scores = tables[f"{prefix}frame_scores"]
    overall = scores[scores["grouping"] == "overall"]
    out = []
    for name in overall["model"].unique():
        row = {"model": name}
        for reference in ("label", "mode"):
            r = overall[(overall["model"] == name) & (overall["reference"] == reference)].iloc[0]
            row[f"accuracy_vs_{reference}"] = r["accuracy"]
            row[f"balanced_accuracy_vs_{reference}"] = r["balanced_accuracy"]
        m = tables[f"{prefix}manoeuvres"].set_index("model").loc[name]
        c = tables[f"{prefix}calibration"].set_index("model").loc[name]
        row.update(detection_rate=m["detection_rate"], mean_anticipation_s=m["mean_anticipation_time"],
                   false_alarms_per_10_min=m["false_alarms_per_10_min"], ece_vs_mode=c["ece_vs_mode"])
        out.append(row)
    return pd.DataFrame(out)


def svm_cost_table(dataset: Dataset, ev: Evaluation, scale: StudyScale) -> pd.DataFrame:
    """What subsampling costs the RBF SVM on the first driver: time and scores against training size
    (``ev``: the evaluation of ``dataset``, whose features it reuses)."""
    features = ev.all_features
    f = dataset.frames
    driver = np.min(f["driver"])
    first = np.min(f["session"])
    tr = (f["driver"] == driver) & (f["session"] == first)
    te = (f["driver"] == driver) & (f["session"] != first)
    return pd.DataFrame(svm_subsample_cost(features[tr], f["label"][tr], features[te], f["label"][te],
                                           sizes=scale.svm_sizes, c=max(scale.baselines.svm_c)))


def individual_vs_global_table(scores: pd.DataFrame) -> pd.DataFrame:
    """Per-driver accuracy against the labels of each individual model beside its pooled ("global") counterpart
    (``scores``: a ``frame_scores_table``)."""
    rows = scores[(scores["grouping"] == "driver") & (scores["reference"] == "label")]
    pivot = rows.pivot_table(index="group", columns="model", values="accuracy")
    pairs = [m for m in (*BASELINES, GUARD) if f"{m} (global)" in pivot.columns]
    out = pd.DataFrame(index=pivot.index)
    for m in pairs:
        out[f"{m} individual"] = pivot[m]
        out[f"{m} global"] = pivot[f"{m} (global)"]
    out.index.name = "driver"
    return out
