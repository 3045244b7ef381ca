"""Writing a run of the study: every table (Markdown and CSV), the figures (PNG), ``results.json``, ``report.md``.

Layout under ``out``::

    report.md               every table and figure, with the targets and whether each was met
    results.json            headline numbers, targets, stage times, the scale and seed
    tables/<name>.csv|.md   one file pair per table
    figures/<name>.png      the study's figures and the toolkit's own

Every file is written atomically (a temporary file in the same folder, then a rename), and so is the run as a
whole, as far as a reader can tell: ``results.json`` and ``report.md`` mark a complete run, so ``write_study``
removes them first, writes the tables and figures, then ``results.json`` and, last, ``report.md``. A run stopped
part way through leaves a folder without ``report.md`` (and without ``results.json`` unless it stopped after
writing it), never the new tables beside an earlier run's report. Tables and figures of an earlier run that this
run does not write are left as they are; only those ``results.json`` lists belong to it.

A run given the folder (``run_study(out=...)``) writes each stage's tables and figures as the stage ends
(``write_outputs``) and keeps its checkpoints under ``stages/`` until ``write_study`` has written ``report.md``;
``write_study`` then writes only what is still missing (the targets, the markers) and removes ``stages/``.
"""

from __future__ import annotations

import json
import shutil
from collections import Counter
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pandas as pd

from dynamics.controllers import MODE_NAMES
from hybrid.core.modes import three_mode_graph
from hybrid.data.files import atomic_text, json_safe
from hybrid.metrics import KSResult, scenario_accuracy_table
from hybrid.study.baselines import BASELINES, LOGISTIC_REGRESSION
from hybrid.study.cross_rate import CROSS_RATE_TOLERANCE
from hybrid.study.figures import (
    plot_confusion_matrices,
    plot_driver_accuracy,
    plot_feature_grid,
    plot_horizon_curves,
    plot_lateral_offset_pdfs,
    plot_mode_diagram,
    plot_mode_trace,
    plot_operating_curves,
    plot_reliability,
    plot_scenario_accuracy,
    plot_timing_distributions,
)
from hybrid.study.protocol import (
    HYBRID_FILTERED,
    HYBRID_PHASES_FILTERED,
    HYBRID_PHASES_SMOOTHED,
    HYBRID_SMOOTHED,
    HYBRID_SSM_FILTERED,
    HYBRID_SSM_SMOOTHED,
)
from hybrid.study.run import MARKERS, STAGES_FOLDER, StudyResult
from hybrid.study.tables import DETECTION_GOAL, FALSE_ALARM_BUDGET

PAPER_ACCURACY = (0.85, 0.92)
TARGET_MARGIN = 0.03
TARGET_DETECTION = 0.95
TARGET_ANTICIPATION = 1.5
TARGET_FALSE_ALARMS = 1.0
TARGET_ECE = 0.02
TARGET_ANTICIPATION_GAIN = 0.5
"""Seconds of anticipation at ``FALSE_ALARM_BUDGET`` false alarms per 10 min the hybrid model should add to the
best baseline's."""
TARGET_LOW_SPEED_ALERTS = 0.005
TARGET_DIGITS = 3
"""Decimals the report prints the targets' figures with (``_markdown``'s default); ``met`` and ``by`` judge each
figure as printed, so a figure printed at its bound is met and its margin prints as 0.000, never -0.000."""

FIGURES = (
    "mode_diagram", "feature_grid", "lateral_offset_pdfs", "timing_distributions", "driver_accuracy",
    "scenario_accuracy", "confusion_matrices", "logistic_trace", "hybrid_trace", "horizon_curves", "reliability",
    "out_of_family_driver_accuracy", "operating_curves", "cross_rate_operating_curves",
)
TABLES = (
    "headline", "targets", "table_one", "per_driver_means", "scenario_accuracy", "scenario_accuracy_driver_0",
    "frame_scores", "manoeuvres", "per_manoeuvre", "calibration", "horizon", "reliability", "confusion_vs_label",
    "confusion_vs_mode", "lateral_offset_ks", "individual_vs_global", "svm_subsampling", "fits", "tempering",
    "low_speed", "operating_curves", "operating_points", "cross_rate", "cross_rate_drivers",
    "cross_rate_curves",
    "out_of_family_headline", "out_of_family_targets", "out_of_family_frame_scores", "out_of_family_manoeuvres",
    "out_of_family_tempering",
)


def _long(tables: dict, key: str = "model") -> pd.DataFrame:
    """``{name: DataFrame}`` -> one DataFrame with a ``key`` column (index kept as a column when named)."""
    parts = []
    for name, table in tables.items():
        t = table.reset_index() if table.index.name is not None else table.copy()
        t.insert(0, key, name)
        parts.append(t)
    return pd.concat(parts, ignore_index=True) if parts else pd.DataFrame()


def _as_printed(x: float) -> float:
    """``x`` rounded to the ``TARGET_DIGITS`` decimals the report prints (NaN stays NaN; -0.0 becomes 0.0)."""
    return round(float(x), TARGET_DIGITS) + 0.0


def _target(target: str, model: str, value: float, goal: str, low: float = -np.inf, high: float = np.inf) -> dict:
    """One row of ``targets_table``: ``value`` against the interval ``[low, high]``, both judged at the printed
    precision (``TARGET_DIGITS``); ``by`` is the distance of the printed value outside the interval (negative
    below ``low``, positive above ``high``), for a one-sided goal the printed value minus its bound; NaN: not
    met."""
    v = _as_printed(value)
    met = bool(low <= v <= high)
    if np.isnan(v):
        by = np.nan
    elif np.isfinite(low) and np.isfinite(high):
        by = v - high if v > high else (v - low if v < low else 0.0)
    else:
        by = v - (low if np.isfinite(low) else high)
    return {"target": target, "model": model, "value": float(value), "goal": goal, "met": met,
            "by": _as_printed(by)}


def _markdown(table: pd.DataFrame, digits: int = TARGET_DIGITS) -> str:
    t = table.reset_index() if table.index.name is not None else table
    # object cells keep their own type, so integer columns are not printed with the float format
    return t.astype(object).to_markdown(index=False, floatfmt=f".{digits}f")


def targets_table(headline: pd.DataFrame, operating_points: pd.DataFrame | None = None,
                  low_speed: pd.DataFrame | None = None, cross_rate: pd.DataFrame | None = None) -> pd.DataFrame:
    """The issue's targets against the run's figures: ``target, model, value, goal, met, by``, for the hybrid
    posteriors of each emission the run fitted.

    The per-manoeuvre rows of ``headline`` are its default operating point (the most probable mode, alerts of at
    least the run's minimum duration); with ``operating_points`` (``operating_points_table``) also the
    anticipation at ``FALSE_ALARM_BUDGET`` false alarms per 10 min against the best baseline's; with
    ``low_speed`` (``low_speed_table``) the share of lane-keeping frames below 5 m/s the causal posteriors alert
    on; with
    ``cross_rate`` (``hybrid.study.cross_rate.cross_rate_table``) how far each per-manoeuvre figure of the
    switching model applied to the 25 Hz exports is from its 60 Hz value (relative, within
    ``CROSS_RATE_TOLERANCE``).

    ``met`` and ``by`` judge each ``value`` rounded to the ``TARGET_DIGITS`` decimals the report prints it with:
    a value printed at its bound is met, with ``by`` 0."""
    h = headline.set_index("model")
    hybrids = [m for m in (HYBRID_FILTERED, HYBRID_SMOOTHED, HYBRID_SSM_FILTERED, HYBRID_SSM_SMOOTHED,
                           HYBRID_PHASES_FILTERED, HYBRID_PHASES_SMOOTHED) if m in h.index]
    causal = [m for m in (HYBRID_FILTERED, HYBRID_SSM_FILTERED, HYBRID_PHASES_FILTERED) if m in h.index]
    baselines = [m for m in BASELINES if m in h.index]
    rows = []
    for m in baselines:
        a = float(h.loc[m, "accuracy_vs_label"])
        low, high = PAPER_ACCURACY
        rows.append(_target("baseline accuracy in the paper's regime (vs labels)", m, a, f"{low:.2f} to {high:.2f}",
                            low, high))
    for reference in ("label", "mode"):
        column = f"balanced_accuracy_vs_{reference}"
        best = max(baselines, key=lambda m: h.loc[m, column])
        for model in hybrids:
            margin = float(h.loc[model, column] - h.loc[best, column])
            rows.append(_target(f"balanced accuracy over the best baseline ({best}), vs {reference}s", model,
                                margin, f">= +{TARGET_MARGIN:.2f}", low=TARGET_MARGIN))
    checks = (
        ("lane changes detected before the lane exit (default operating point)", "detection_rate",
         TARGET_DETECTION, ">="),
        ("mean anticipation [s]", "mean_anticipation_s", TARGET_ANTICIPATION, ">="),
        ("false alarms per 10 min of lane keeping (default operating point)", "false_alarms_per_10_min",
         TARGET_FALSE_ALARMS, "<="),
        ("ECE (vs true modes)", "ece_vs_mode", TARGET_ECE, "<="),
    )
    for m in causal:
        for text, column, goal, sense in checks:
            value = float(h.loc[m, column])
            bound = {"low": goal} if sense == ">=" else {"high": goal}
            rows.append(_target(text, m, value, f"{sense} {goal:g}", **bound))
    if operating_points is not None:
        rows += _anticipation_targets(operating_points.set_index("model"), baselines, hybrids)
    if low_speed is not None and len(low_speed):
        slow = low_speed.set_index("model")
        for m in [m for m in causal if m in slow.index]:
            # in percent, so that the printed decimals resolve a share near its bound of 0.005 (NaN when no test
            # frame is that slow: not met)
            value = 100.0 * float(slow.loc[m, "alerting_share"])
            rows.append(_target("lane-keeping frames below 5 m/s inside an alert (stop-and-go) [%]", m, value,
                                f"<= {100 * TARGET_LOW_SPEED_ALERTS:g}", high=100 * TARGET_LOW_SPEED_ALERTS))
    if cross_rate is not None and len(cross_rate):
        for _, r in cross_rate.iterrows():
            # NaN (a figure undefined at a rate) is not met
            rows.append(_target(f"cross-rate: {r['figure']} at {r['cross_rate']:g} Hz against {r['fitted_rate']:g} Hz "
                                "(relative difference)", HYBRID_SSM_FILTERED, float(r["relative_difference"]),
                                f"within +/-{CROSS_RATE_TOLERANCE:g}", -CROSS_RATE_TOLERANCE, CROSS_RATE_TOLERANCE))
    return pd.DataFrame(rows)


def _anticipation_targets(points: pd.DataFrame, baselines: list, hybrids: list) -> list:
    """The rows of the target on the anticipation at ``FALSE_ALARM_BUDGET`` false alarms per 10 min: each hybrid
    posterior's margin over the best baseline's [s] (a model none of whose thresholds stays within the budget
    counts 0 s: it cannot alert at all within it)."""
    column = "anticipation_at_1_false_alarm_per_10_min_s"
    baseline_values = {b: float(points.loc[b, column]) for b in baselines if b in points.index}
    best = max(baseline_values, key=lambda b: np.nan_to_num(baseline_values[b], nan=0.0))
    rows = []
    for model in hybrids:
        if model not in points.index:
            continue
        margin = float(np.nan_to_num(points.loc[model, column], nan=0.0)
                       - np.nan_to_num(baseline_values[best], nan=0.0))
        rows.append(_target(f"anticipation at {FALSE_ALARM_BUDGET:g} false alarm per 10 min over the best "
                            f"baseline ({best}) [s]", model, margin, f">= +{TARGET_ANTICIPATION_GAIN:g}",
                            low=TARGET_ANTICIPATION_GAIN))
    return rows


def _example_change(result: StudyResult, window: tuple = (-8.0, 4.0)):
    """Rows of the test frames around the first lane change of the first test driver with a full window."""
    ev = result.default
    f = ev.frames
    driver = int(f["driver"].min())
    for _, change in ev.exits.iterrows():
        rows = np.flatnonzero((f["episode"] == change["episode"]).to_numpy())
        if f["driver"].iloc[rows[0]] != driver:
            continue
        t = f["time"].to_numpy()[rows]
        inside = (t >= change["exit_time"] + window[0]) & (t <= change["exit_time"] + window[1])
        if t[0] <= change["exit_time"] + window[0] and t[-1] >= change["exit_time"] + window[1]:
            return rows[inside], float(change["exit_time"])
    change = ev.exits.iloc[0]
    rows = np.flatnonzero((f["episode"] == change["episode"]).to_numpy())
    return rows, float(change["exit_time"])


def _figure_makers(result: StudyResult, d: Path) -> dict:
    """``{name: draw}`` of the figures whose inputs ``result`` holds so far (each ``draw()`` writes its PNG under
    ``d`` and returns its path), in the report's order."""
    t = result.tables
    ev = result.default
    makers = {
        "mode_diagram": lambda: plot_mode_diagram(three_mode_graph(), d / "mode_diagram.png"),
        "feature_grid": lambda: plot_feature_grid(path=d / "feature_grid.png"),
    }

    def offset_pdfs():
        ks = t["lateral_offset_ks"]
        pooled = ks[ks["driver"] == "all"].iloc[0]
        return plot_lateral_offset_pdfs(t["densities"], KSResult(*(pooled[f] for f in KSResult._fields)),
                                        d / "lateral_offset_pdfs.png")

    def driver_accuracy():
        scores = t["frame_scores"]
        individual = scores[(scores["reference"] == "label") & ~scores["model"].str.endswith("(global)")]
        return plot_driver_accuracy(individual, d / "driver_accuracy.png")

    def confusion():
        shown = [m for m in (*BASELINES, HYBRID_FILTERED, HYBRID_SSM_FILTERED) if m in t["confusion_vs_label"]]
        return plot_confusion_matrices(
            {m: t["confusion_vs_label"][m] for m in shown}, d / "confusion_matrices.png", reference="label"
        )

    def trace(name, model, secondary):
        rows, exit_time = _example_change(result)
        f = ev.frames
        first = HYBRID_FILTERED if model == "Hybrid" else model
        return plot_mode_trace(
            f["time"].to_numpy()[rows], ev.probabilities[first][rows], f["label"].to_numpy()[rows], MODE_NAMES,
            lane_exit_time=exit_time,
            title=f"{model}: mode probabilities over a lane change" + (" (filtered; smoothed dashed)" if secondary
                                                                       else ""),
            path=d / f"{name}.png", secondary=None if secondary is None else ev.probabilities[secondary][rows],
            shade_label="label")

    def reliability():
        calibration = t["calibration"].set_index("model")["ece_vs_mode"].to_dict()
        diagrams = {m: r for m, r in t["reliability"].items() if not m.endswith("(global)")}
        return plot_reliability(diagrams, d / "reliability.png", ece=calibration)

    def operating():
        curves = t["operating_curves"]
        return plot_operating_curves(
            {m: c for m, c in curves.groupby("model", sort=False)}, t["operating_points"],
            d / "operating_curves.png", false_alarm_budget=FALSE_ALARM_BUDGET,
            title=f"Operating curves: alert while P(not KEEP) >= threshold for >= {result.min_alert_duration:g} s")

    def cross_rate():
        curves = t["cross_rate_curves"]
        shown = {f"{posterior}, {rate:g} Hz": c for (posterior, rate), c in curves.groupby(["posterior", "frame_rate"],
                                                                                          sort=False)}
        return plot_operating_curves(
            shown, None, d / "cross_rate_operating_curves.png", false_alarm_budget=FALSE_ALARM_BUDGET,
            title="Switching model fitted at 60 Hz: operating curves on the test sessions exported at each rate")

    def out_of_family_accuracy():
        s = t["out_of_family_frame_scores"]
        return plot_driver_accuracy(s[s["reference"] == "label"], d / "out_of_family_driver_accuracy.png",
                                    title="out-of-family drivers: per-driver accuracy")

    if {"lateral_offset_ks", "densities"} <= t.keys():
        makers["lateral_offset_pdfs"] = offset_pdfs
    if "timing_rows" in t:
        makers["timing_distributions"] = lambda: plot_timing_distributions(t["timing_rows"],
                                                                           d / "timing_distributions.png")
    if "frame_scores" in t:
        makers["driver_accuracy"] = driver_accuracy
    if "scenario_accuracy" in t:
        makers["scenario_accuracy"] = lambda: plot_scenario_accuracy(t["scenario_accuracy"],
                                                                     d / "scenario_accuracy.png")
    if "confusion_vs_label" in t:
        makers["confusion_matrices"] = confusion
    if ev is not None and ev.exits is not None:
        makers["logistic_trace"] = lambda: trace("logistic_trace", LOGISTIC_REGRESSION, None)
        makers["hybrid_trace"] = lambda: trace("hybrid_trace", "Hybrid", HYBRID_SMOOTHED)
    if "horizon" in t:
        horizon = {m: c for m, c in t["horizon"].items() if not m.endswith("(global)")}
        makers["horizon_curves"] = lambda: plot_horizon_curves(horizon, d / "horizon_curves.png")
    if {"calibration", "reliability"} <= t.keys():
        makers["reliability"] = reliability
    if {"operating_curves", "operating_points"} <= t.keys():
        makers["operating_curves"] = operating
    if "cross_rate_curves" in t and len(t["cross_rate_curves"]):
        makers["cross_rate_operating_curves"] = cross_rate
    if "out_of_family_frame_scores" in t:
        makers["out_of_family_driver_accuracy"] = out_of_family_accuracy
    return makers


def write_figures(result: StudyResult, out: Path, skip=()) -> dict:
    """Every figure of the run under ``out / "figures"`` (of a run part way through, those its stages so far
    give), except those named in ``skip``, which are taken as already there; returns ``{name: path}`` of all."""
    d = Path(out) / "figures"
    return {name: d / f"{name}.png" if name in skip else Path(draw())
            for name, draw in _figure_makers(result, d).items()}


_LONG_TABLES = ("per_manoeuvre", "horizon", "reliability", "confusion_vs_label", "confusion_vs_mode")
"""The tables kept as ``{model: DataFrame}`` that go to disk as one long table with a ``model`` column."""


def _table_files(result: StudyResult) -> dict:
    """``{name: DataFrame}`` of the table files of ``result`` (of a run part way through, those its stages so far
    give), in the order of ``TABLES``."""
    t = result.tables
    ev = result.default
    files = {}
    for name in TABLES:
        if name == "scenario_accuracy_driver_0":
            if ev is not None and ev.predictions:
                f = ev.frames
                first = (f["driver"] == f["driver"].min()).to_numpy()
                files[name] = scenario_accuracy_table(f["label"].to_numpy()[first],
                                                      {m: p[first] for m, p in ev.predictions.items()},
                                                      f["scenario"].to_numpy()[first])
        elif name in t:
            files[name] = _long(t[name]) if name in _LONG_TABLES else t[name]
    return files


def _write_table(out: Path, name: str, table: pd.DataFrame) -> dict:
    """``tables/<name>.csv`` and ``.md`` under ``out``; returns ``{file name: path}``."""
    return {
        f"{name}.csv": atomic_text(out / "tables" / f"{name}.csv", table.to_csv(index=table.index.name is not None)),
        f"{name}.md": atomic_text(out / "tables" / f"{name}.md", _markdown(table) + "\n"),
    }


def write_outputs(result: StudyResult, out, skip=()) -> dict:
    """The table files and figures ``result`` gives so far under ``out`` (``tables/``, ``figures/``), except the
    files named in ``skip`` (``"headline.csv"``, ``"reliability.png"``); returns ``{file name: path}`` of those
    written. ``run_study`` calls it as each stage ends."""
    out = Path(out)
    written = {}
    for name, table in _table_files(result).items():
        if f"{name}.csv" not in skip or f"{name}.md" not in skip:
            written.update(_write_table(out, name, table))
    d = out / "figures"
    for name, draw in _figure_makers(result, d).items():
        if f"{name}.png" not in skip:
            written[f"{name}.png"] = Path(draw())
    return written


def write_study(result: StudyResult, out) -> dict:
    """Write every table, figure, ``results.json`` and ``report.md`` of ``result`` under ``out``.

    ``out`` may hold an earlier run: its ``results.json`` and ``report.md`` are removed before anything else is
    written, and this run's are written after every table and figure (``report.md`` last), so a folder with a
    ``report.md`` holds a complete run, and one interrupted part way through has none.

    When ``out`` is the folder ``run_study(out=...)`` wrote ``result``'s stages into, the tables and figures it
    wrote there are kept and not drawn again, and its checkpoints (``stages/``) are removed once ``report.md``
    is written: they served to resume the run, which is now complete.

    Returns:
        ``{name: path}`` of every file written (and, into the run's own folder, of those its stages wrote).
    """
    out = Path(out)
    for name in MARKERS:
        (out / name).unlink(missing_ok=True)
    own = result.out is not None and _same_folder(result.out, out)
    already = dict(result.written) if own else {}
    result.tables["targets"] = targets_table(result.tables["headline"], result.tables.get("operating_points"),
                                             result.tables.get("low_speed"), result.tables.get("cross_rate"))
    if "out_of_family_headline" in result.tables:
        result.tables["out_of_family_targets"] = targets_table(result.tables["out_of_family_headline"])
    written = {}
    tables = _table_files(result)
    for name, table in tables.items():
        if f"{name}.csv" in already and f"{name}.md" in already:
            written.update({k: already[k] for k in (f"{name}.csv", f"{name}.md")})
        else:
            written.update(_write_table(out, name, table))
    drawn = {k.removesuffix(".png") for k in already if k.endswith(".png")}
    figure_paths = write_figures(result, out, drawn) if drawn else write_figures(result, out)
    written.update({f"{k}.png": v for k, v in figure_paths.items()})
    summary = {
        "scale": asdict(result.scale), "seed": result.seed, "stage_seconds": result.seconds,
        "reused_stages": list(result.reused_stages),
        "headline": result.tables["headline"].to_dict(orient="records"),
        "targets": result.tables["targets"].to_dict(orient="records"),
        "min_alert_duration_s": result.min_alert_duration,
        "table_one": result.tables["table_one"].reset_index().to_dict(orient="records"),
        "datasets": {k: {"episodes": int(v.n_episodes), "frames": int(v.n_frames)}
                     for k, v in result.datasets.items() if v is not None},
    }
    if "operating_points" in result.tables:
        summary["operating_points"] = result.tables["operating_points"].to_dict(orient="records")
    if "out_of_family_headline" in result.tables:
        summary["out_of_family_headline"] = result.tables["out_of_family_headline"].to_dict(orient="records")
        summary["out_of_family_targets"] = result.tables["out_of_family_targets"].to_dict(orient="records")
    summary["warnings"] = [{"message": m, "count": n} for m, n in _warning_counts(result)]
    summary["files"] = sorted(Path(p).relative_to(out).as_posix() for p in written.values())
    written["results.json"] = atomic_text(out / "results.json", json.dumps(json_safe(summary), indent=2) + "\n")
    written["report.md"] = atomic_text(out / "report.md", report_markdown(result, tables, figure_paths, out))
    if own:
        shutil.rmtree(out / STAGES_FOLDER, ignore_errors=True)
    return written


def _same_folder(a, b) -> bool:
    try:
        return Path(a).resolve() == Path(b).resolve()
    except OSError:
        return False


def _warning_counts(result: StudyResult) -> list:
    """``[(message, times raised)]`` of the run's expected warnings, each message once, in the order first
    raised."""
    return list(Counter(getattr(result, "warnings", ())).items())


def warnings_section(result: StudyResult) -> list:
    """The lines of the report's "Warnings" section: each expected warning of the run once, with how many times
    it was raised; none when the run raised none."""
    counts = _warning_counts(result)
    if not counts:
        return []
    lines = ["## Warnings", "",
             "Warnings the run raised and expected at its scale (collected here instead of printed):", ""]
    lines += [f"- {n} x {message}" for message, n in counts]
    return [*lines, ""]


EMPTY_TABLE_NOTES = {
    "individual_vs_global": "Empty: this run fitted no pooled (global) models (`StudyScale.global_models` is "
                            "False, as at the quick scale), so there is nothing to set beside the individual ones.",
}
"""The sentence ``report_markdown`` writes in place of a table the run left empty, by table name."""


def report_markdown(result: StudyResult, tables: dict, figure_paths: dict, out: Path) -> str:
    """``report.md``: the run's tables and figures with a line on what each is."""
    s = result.scale
    lines = [
        "# The study, reproduced on synthetic drivers",
        "",
        f"Scale `{s.name}`: {s.n_drivers} default drivers and {s.out_of_family_drivers} out-of-family drivers, two "
        f"sessions of {s.session_hours:g} h each (train on the first, test on the second), seed {result.seed}. "
        f"Stage times [s]: " + ", ".join(f"{k} {v:.0f}" for k, v in result.seconds.items()) + "."
        + (f" Resumed from a stopped run: its {', '.join(result.reused_stages)} stage(s) came from the checkpoints."
           if result.reused_stages else ""),
        "",
        f"Per manoeuvre, an alert is a run of frames predicted other than KEEP lasting at least "
        f"{result.min_alert_duration:g} s (shorter runs read as KEEP); the per-frame scores (accuracy, balanced "
        "accuracy, F1, calibration, recall against the time to the lane exit) judge the raw per-frame predictions.",
        "",
    ]
    thresholds = np.unique(result.tables["operating_curves"]["threshold"]) if "operating_curves" in result.tables \
        else np.zeros(1)
    sweep = f"{thresholds.min():g} to {thresholds.max():g} ({thresholds.size} thresholds)"
    sections = (
        ("Headline: every model on the held-out sessions", "headline",
         "Accuracy against the drivers' button labels (what the study had) and the true modes; lane changes "
         "detected before the box leaves the lane, mean anticipation [s] over the detected ones, false alarms per "
         "10 min of lane keeping (alerts from the most probable mode), ECE of the mode probabilities."),
        ("Targets", "targets", "Each target of the study's reproduction, the run's figure and the margin (`by`)."),
        ("Table I: timing and TTC/THW at the label transitions", "table_one",
         "Mean and SD of the per-driver means, beside the paper's."),
        ("Accuracy by scenario (vehicles within 50 m), all drivers [%]", "scenario_accuracy", ""),
        ("Accuracy by scenario, driver 0 [%] (the study's Table II)", "scenario_accuracy_driver_0", ""),
        ("Lane changes: detection, anticipation, false alarms", "manoeuvres", ""),
        ("Operating points: anticipation and false alarms as the alert threshold sweeps", "operating_points",
         f"Each model alerts while P(not KEEP) = 1 - P(KEEP) >= a threshold; the thresholds sweep from "
         f"{sweep} (table `operating_curves`, figure `operating_curves`), over all test drivers' frames "
         f"at once. Anticipation [s] counts a missed lane change as 0 s; `anticipation_at_1_false_alarm_per_10_min_s`"
         f" is the largest over the thresholds with at most {FALSE_ALARM_BUDGET:g} false alarm per 10 min of lane "
         f"keeping, `false_alarms_per_10_min_at_95pct_detection` the fewest over those that detect at least "
         f"{DETECTION_GOAL:.0%} of the lane changes before the lane exit (NaN: no threshold of the sweep "
         "qualifies). The `default_` columns: the most probable mode, as in the headline."),
        ("Calibration", "calibration", "Brier score and ECE against true modes and labels."),
        ("The hybrid posterior at other likelihood temperatures", "tempering",
         "Each step's dynamics log likelihood divided by the temperature. Successive motion residuals at 60 Hz are "
         "correlated, which the model does not know, so at temperature 1 it counts their evidence several times "
         "over. The tables above use each driver's temperature fitted from its training residuals (the `fitted` "
         "rows; column `likelihood_temperature` of the fits table)."),
        ("Stop-and-go: alerts below 5 m/s", "low_speed",
         "Test frames slower than 5 m/s: the synthetic drivers start no PREPARE or CHANGE below it, but finish a "
         "change under way, so some slow frames are rightly alerted on. `alerting_share`: the slow lane-keeping "
         "frames (true mode KEEP) inside an alert of the most probable mode, every one a false alert; "
         "`alerting_share_all`: every slow frame inside an alert; `change_share`: of the falsely alerting slow "
         "frames, those read as CHANGE (a change the posterior holds on to)."),
        ("Cross-rate: the switching model fitted at 60 Hz, applied at 25 Hz", "cross_rate",
         "Each driver's switching-emission model (fitted on its 60 Hz training session) applied to its test session "
         "exported as a highD recording at 60 Hz and at 25 Hz (`write_highd`, read back, the ego tracks), the "
         "motion discretised for each rate and the guard's per-step probabilities carried to it with each mode's "
         "hazards held; drivers pooled (lane changes, detections, false alarms and hours summed; the operating "
         "curve's two numbers averaged over the drivers where they are defined). Per driver: table "
         "`cross_rate_drivers`."),
        ("Lateral offset, KEEP vs PREPARE (two-sample KS)", "lateral_offset_ks", ""),
        ("Individual vs global (pooled) models: per-driver accuracy vs labels", "individual_vs_global", ""),
        ("What subsampling costs the RBF SVM (driver 0)", "svm_subsampling", ""),
        ("Fits: training frames, stride and time", "fits",
         "Baseline rows: `cv_score`, the cross-validated score of the grid point kept; `label_delay`, how long "
         "the fit took the button labels to lag the modes (the delay of `label_delay_cv` with the best "
         "cross-validated score, each scored against the labels taken its own delay earlier). Hybrid rows: "
         "`adam_steps`, the Adam steps of the fit kept; `label_delay` (switching emission), how "
         "long the fit took the button labels to lag the modes (they were taken that much earlier); with several "
         "candidates (Adam steps x label delay), `adam_steps_validation` gives each candidate's filtered balanced "
         "accuracy against the labels of the training session's last episodes, held out of its fit and taken the "
         "candidate's delay earlier (the best is kept). `Hybrid phases` "
         "rows (the one-step emission with phase-type mode durations): each mode's fitted phase advance rate "
         "`phase_rates_per_s` [1/s] and early-exit factor `early_exit` (the share of the guard's exit probability "
         "a mode's inner phases keep)."),
        ("Out-of-family drivers (rules with hysteresis and a reaction time)", "out_of_family_headline", ""),
        ("Out-of-family targets", "out_of_family_targets", ""),
        ("Out-of-family drivers: the hybrid posterior at other likelihood temperatures", "out_of_family_tempering",
         ""),
    )
    for title, name, text in sections:
        if name not in tables:
            continue
        lines += [f"## {title}", ""]
        if text:
            lines += [text, ""]
        if tables[name].empty:
            lines += [EMPTY_TABLE_NOTES.get(name, "The run computed no rows for this table."), ""]
            continue
        lines += [_markdown(tables[name]), ""]
    lines += warnings_section(result)
    lines += ["## Figures", ""]
    for name, path in figure_paths.items():
        lines += [f"![{name}]({Path(path).relative_to(out).as_posix()})", ""]
    return "\n".join(lines)
