"""The files of a fit on recorded data (``hybrid-intent fit-recorded``): model, per-frame posterior, per-manoeuvre
table, posterior traces around lane changes, the anticipation figure and a summary in JSON and Markdown.

``write_recorded_report(out, dataset, model, fit_report, ...)`` writes, all atomically:

* ``model.npz``: the fitted ``HybridModel`` (``HybridModel.load`` reads it).
* ``posterior.parquet`` (or ``posterior.csv``): one row per frame: ``episode, frame, time`` [s], ``label`` (the
  recorded KEEP/CHANGE), ``lane_change_id``, ``filtered_<MODE>`` and ``smoothed_<MODE>`` for each mode, and
  ``predicted`` (the filter's most probable mode, what the evaluation scores); see ``hybrid.study.recorded_fit``.
* ``lane_changes.csv``: one row per lane change with an observed lane exit: ``episode, index_in_episode,
  direction`` (+1 left), ``onset_time, lane_crossing_time, lane_exit_time`` [s], ``detected``,
  ``alert_start_time`` and ``anticipation_time`` [s] (NaN when missed).
* ``figures/trace_<episode>_<change>.png``: the filtered (solid) and smoothed (dashed) mode probabilities from
  ``before`` seconds before to ``after`` seconds after each lane exit, shaded by the recorded mode, the exit
  marked; at most ``max_figures`` (lane changes in table order).
* ``anticipation.png``: the anticipation time of every lane change, detected vs missed.
* ``summary.json`` and ``summary.md``: lane changes, detected, detection rate, mean and median anticipation [s],
  false alarms and false alarms per hour of recorded KEEP, the fit, the import summary, and the files written.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from hybrid.data.files import atomic_write, json_safe


def posterior_table(dataset, filtered, smoothed, mode_names):
    """The per-frame posterior as a pandas DataFrame (columns in the module docstring)."""
    import pandas as pd

    frames = dataset.frames
    table = {
        "episode": frames["episode"],
        "frame": frames["frame"],
        "time": frames["time"],
        "label": frames["label"],
        "lane_change_id": frames.get("lane_change_id", np.full(dataset.n_frames, -1, np.int16)),
    }
    for j, name in enumerate(mode_names):
        table[f"filtered_{name}"] = filtered[:, j]
    for j, name in enumerate(mode_names):
        table[f"smoothed_{name}"] = smoothed[:, j]
    table["predicted"] = np.argmax(filtered, axis=1).astype(np.int8)
    return pd.DataFrame(table)


def write_recorded_report(
    out,
    dataset,
    model,
    fit_report,
    filtered,
    smoothed,
    detections,
    summary: dict,
    *,
    max_figures: int = 12,
    before: float = 6.0,
    after: float = 3.0,
    posterior_format: str = "parquet",
    source: dict | None = None,
    likelihood_temperature: float | None = None,
) -> dict:
    """Write the files of the module docstring to ``out``; returns the summary written (with ``files``).
    ``likelihood_temperature``: the one the posterior was computed at (default the model's own), recorded in the
    summary beside the model's fitted one."""
    if posterior_format not in ("parquet", "csv"):
        raise ValueError(f"posterior_format must be 'parquet' or 'csv', got {posterior_format!r}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    names = list(model.graph.names)
    files = {"model": str(model.save(out / "model.npz"))}
    table = posterior_table(dataset, filtered, smoothed, names)
    posterior_path = out / f"posterior.{posterior_format}"
    if posterior_format == "parquet":
        atomic_write(posterior_path, lambda tmp: table.to_parquet(tmp, index=False))
    else:
        atomic_write(posterior_path, lambda tmp: table.to_csv(tmp, index=False))
    files["posterior"] = str(posterior_path)
    files["lane_changes"] = str(atomic_write(out / "lane_changes.csv", lambda tmp: detections.to_csv(tmp, index=False)))
    files["traces"] = _write_traces(out / "figures", dataset, detections, filtered, smoothed, names,
                                    max(0, int(max_figures)), before, after)
    files["anticipation"] = str(_write_anticipation(out / "anticipation.png", detections, summary, fit_report))
    full = json_safe(_summary(dataset, model, fit_report, summary, source, likelihood_temperature, files))
    files["summary"] = str(out / "summary.json")
    files["summary_markdown"] = str(out / "summary.md")
    full["files"] = json_safe(files)
    atomic_write(out / "summary.json", lambda tmp: Path(tmp).write_text(json.dumps(full, indent=2) + "\n"))
    atomic_write(out / "summary.md", lambda tmp: Path(tmp).write_text(_markdown(full)))
    return full


def _write_traces(folder: Path, dataset, detections, filtered, smoothed, names, max_figures: int, before: float,
                  after: float) -> list:
    """The posterior trace around each of the first ``max_figures`` lane changes of ``detections``, from
    ``before`` seconds before its lane exit to ``after`` seconds after; returns the paths written (as strings)."""
    from hybrid.study.figures import plot_mode_trace

    figures = []
    bounds = dataset.episode_bounds
    episode_ids = dataset.episodes["episode"]
    label = np.asarray(dataset.frames["label"])
    time = np.asarray(dataset.frames["time"], np.float64)
    for row in detections.head(max_figures).itertuples():
        e = int(np.flatnonzero(episode_ids == row.episode)[0])
        lo, hi = bounds[e], bounds[e + 1]
        t = time[lo:hi]
        keep = (t >= row.lane_exit_time - before) & (t <= row.lane_exit_time + after)
        rows = lo + np.flatnonzero(keep)
        verdict = (f"detected {row.anticipation_time:.2f} s before the exit" if row.detected else "missed")
        title = f"episode {row.episode}, lane change {row.index_in_episode} " \
                f"({'left' if row.direction > 0 else 'right'}): {verdict}"
        path = folder / f"trace_{row.episode}_{row.index_in_episode}.png"
        plot_mode_trace(time[rows], filtered[rows], label[rows], names, lane_exit_time=row.lane_exit_time,
                        title=title, path=path, secondary=smoothed[rows])
        figures.append(str(path))
    return figures


def _write_anticipation(path: Path, detections, summary: dict, fit_report) -> Path:
    """The anticipation figure of every lane change of ``detections``, ticked ``episode/change``."""
    from hybrid.study.figures import plot_anticipation

    tick_labels = [f"{ep}/{i}" for ep, i in zip(detections["episode"], detections["index_in_episode"], strict=True)]
    return plot_anticipation(
        detections["anticipation_time"].to_numpy(float), detections["detected"].to_numpy(bool), tick_labels,
        max_horizon=summary.get("max_horizon"),
        title=f"Anticipation of {len(detections)} lane changes ({fit_report.objective} fit)",
        path=path)


def _summary(dataset, model, fit_report, evaluation: dict, source, likelihood_temperature, files: dict) -> dict:
    """``summary.json``'s content before ``json_safe`` (without the two summary files in ``files``)."""
    return {
        "schema": "hybrid-intent/fit-recorded",
        "schema_version": 1,
        "source": source or {},
        "dataset": {"episodes": dataset.n_episodes, "frames": dataset.n_frames, "frame_rate": 1.0 / dataset.dt,
                    "road": dataset.meta["road"], "source": dataset.meta.get("source")},
        "evaluation": evaluation,
        "fit": fit_report._asdict(),
        "likelihood_temperature": float(model.likelihood_temperature if likelihood_temperature is None
                                        else likelihood_temperature),
        "fitted_likelihood_temperature": float(model.likelihood_temperature),
        "modes": list(model.graph.names),
        "import_summary": {k: v for k, v in dataset.meta.get("import_summary", {}).items() if k != "per_recording"},
        "files": files,
    }


def _number(value, unit: str = "", digits: int = 2) -> str:
    if value is None:
        return "n/a"
    if isinstance(value, int):
        return f"{value}{unit}"
    return f"{value:.{digits}f}{unit}"


def _markdown(summary: dict) -> str:
    ev, fit, data = summary["evaluation"], summary["fit"], summary["dataset"]
    lines = [
        "# Mode posterior on recorded lane changes",
        "",
        f"Data: {data['episodes']} episodes, {data['frames']} frames at {data['frame_rate']:g} Hz "
        f"({data['source']}); road {data['road']['n_lanes']} lanes of {data['road']['lane_width']:.2f} m.",
        f"Fit: {fit['objective']}, {fit['n_windows']} windows of {fit['window_frames']} frames "
        f"({fit['n_lane_change_windows']} around lane changes), {fit['n_steps']} steps, final loss "
        f"{_number(fit['final_loss'], digits=3)}, {fit['seconds']:.1f} s.",
        f"Posterior at likelihood temperature {summary['likelihood_temperature']:.3g} (fitted from the training "
        f"residuals: {summary['fitted_likelihood_temperature']:.3g}).",
        "",
        "| measure | value |",
        "|---|---|",
        f"| lane changes (lane exit observed) | {ev['n_lane_changes']} |",
        f"| detected | {ev['n_detected']} |",
        f"| detection rate | {_number(ev['detection_rate'])} |",
        f"| mean anticipation before the lane exit | {_number(ev['mean_anticipation_time'], ' s')} |",
        f"| median anticipation | {_number(ev['median_anticipation_time'], ' s')} |",
        f"| false alarms | {ev['false_alarms']} |",
        f"| recorded lane keeping | {_number(ev['keep_hours'], ' h', 3)} |",
        f"| false alarms per hour of lane keeping | {_number(ev['false_alarms_per_hour'], ' /h')} |",
        "",
        f"Prediction: the filter's most probable mode; an alert is any mode but KEEP. Detected: an alert on at "
        f"the lane exit or ending at most {ev['tolerance']:g} s before it; anticipation capped at "
        f"{ev['max_horizon']:g} s.",
        "",
        "Files: " + ", ".join(f"`{Path(p).name}`" for k, p in summary["files"].items() if isinstance(p, str)) +
        f", {len(summary['files']['traces'])} trace figures in `figures/`.",
        "",
    ]
    return "\n".join(lines)
