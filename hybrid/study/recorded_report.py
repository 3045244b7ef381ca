"""The files of a model's posterior on recorded data (``hybrid-intent fit-recorded`` and ``hybrid-intent apply``):
model, per-frame posterior, per-manoeuvre table, operating curve, posterior traces around lane changes, the
anticipation figure and a summary in JSON and Markdown.

``write_recorded_report(out, dataset, model, fit_report, ...)`` writes, all atomically:

* ``model.npz``: the fitted ``HybridModel`` (``HybridModel.load`` reads it); not with ``save_model=False``
  (``apply``, which names the model file it read instead).
* ``posterior.parquet`` (or ``posterior.csv``): one row per frame: ``episode, frame`` (index within the episode),
  ``time`` [s], ``recording_id, track_id, recording_frame`` (the recording's own ids and frame number: highD's
  recording id, track id and frame; NGSIM's file index, Vehicle_ID and Frame_ID), ``label`` (the recorded
  KEEP/CHANGE), ``lane_change_id``, ``filtered_<MODE>`` and ``smoothed_<MODE>`` for each mode, and ``predicted``
  (the filter's most probable mode, before the shortest-alert rule); see ``hybrid.study.recorded_fit``.
* ``lane_changes.csv``: one row per lane change with an observed lane exit: ``episode, index_in_episode,
  direction`` (+1 left), ``onset_time, lane_crossing_time, lane_exit_time`` [s], ``detected``,
  ``alert_start_time`` and ``anticipation_time`` [s] (NaN when missed).
* ``figures/trace_<episode>_<change>.png``: the filtered (solid) and smoothed (dashed) mode probabilities from
  ``before`` seconds before to ``after`` seconds after each lane exit, shaded by the recorded mode, the exit
  marked; at most ``max_figures`` (lane changes in table order).
* ``anticipation.png``: the anticipation time of every lane change, detected vs missed.
* ``operating_curve.csv``: ``hybrid.study.recorded_fit.operating_curves``, when given: per posterior (filtered,
  smoothed) and threshold on ``1 - P(KEEP)``, the detection rate, anticipation and false alarms per 10 min.
* ``summary.json`` and ``summary.md``: lane changes, detected, detection rate, mean and median anticipation [s],
  false alarms per hour and per 10 min of recorded KEEP and where they start (ego speed, time since a lane
  change), the operating curve's two headline numbers, the fit (and how many frames and lane changes it saw),
  which data the numbers are of (``evaluated_on``), the import summary, and the files written.

A run over a folder of recordings (``hybrid.study.apply.apply_recordings``) writes the posterior as the dataset
``posterior/`` (one chunk per recording and a manifest) instead of ``posterior.parquet``, and the rest with
``write_report_files`` from what each recording kept (``trace_windows`` for the figures); its summary adds
``recordings`` (one row each), ``failed_recordings`` and ``complete``.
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
    recording_id, track_id = recording_ids(dataset)
    table = {
        "episode": frames["episode"],
        "frame": frames["frame"],
        "time": frames["time"],
        "recording_id": recording_id,
        "track_id": track_id,
        "recording_frame": np.asarray(frames.get("source_frame", frames["frame"])),
        "label": frames["label"],
        "lane_change_id": frames.get("lane_change_id", np.full(dataset.n_frames, -1, np.int16)),
    }
    for j, name in enumerate(mode_names):
        table[f"filtered_{name}"] = filtered[:, j]
    for j, name in enumerate(mode_names):
        table[f"smoothed_{name}"] = smoothed[:, j]
    table["predicted"] = np.argmax(filtered, axis=1).astype(np.int8)
    return pd.DataFrame(table)


def recording_ids(dataset) -> tuple[np.ndarray, np.ndarray]:
    """``[N]`` recording id and track id of every frame: the episode columns ``recording_id, track_id`` (highD) or
    ``session, vehicle_id`` (NGSIM); -1 where the dataset has neither."""
    episodes = dataset.episodes
    lengths = episodes["n_frames"]
    ids = []
    for names in (("recording_id", "session"), ("track_id", "vehicle_id")):
        column = next((episodes[n] for n in names if n in episodes), None)
        ids.append(np.repeat(np.asarray(column, np.int64), lengths) if column is not None
                   else np.full(dataset.n_frames, -1, np.int64))
    return ids[0], ids[1]


def check_output_folder(out) -> Path:
    """``out`` as a Path, after checking that it can be a folder (it and every existing parent is one); raises
    ``ValueError`` naming the file in the way."""
    out = Path(out)
    for path in (out, *out.parents):
        if path.exists():
            if not path.is_dir():
                raise ValueError(f"--out {str(out)!r}: {str(path)!r} is a file, not a folder")
            break
    return out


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
    curve=None,
    headline: dict | None = None,
    save_model: bool = True,
    model_path=None,
    evaluated_on: str = "training",
    training: dict | None = None,
) -> dict:
    """Write the files of the module docstring to ``out``; returns the summary written (with ``files``).

    Args:
        likelihood_temperature: the one the posterior was computed at (default the model's own), recorded in the
            summary beside the model's fitted one.
        curve, headline: ``hybrid.study.recorded_fit.operating_curves``'s (written when given).
        save_model: write ``model.npz`` (fit-recorded) or not (apply: ``model_path`` names the file it read).
        fit_report: None when the model was not fitted here.
        evaluated_on: which data the numbers are of: ``"training"`` (the recordings fitted on), ``"test"``
            (others, ``training`` describing the fitted ones) or ``"applied"`` (a model fitted elsewhere).
    """
    check_posterior_format(posterior_format)
    out = check_output_folder(out)
    out.mkdir(parents=True, exist_ok=True)
    files = {"model": str(model.save(out / "model.npz")) if save_model else str(model_path)}
    table = posterior_table(dataset, filtered, smoothed, list(model.graph.names))
    files["posterior"] = str(write_posterior_file(out / f"posterior.{posterior_format}", table))
    windows = trace_windows(dataset, detections, filtered, smoothed, max_figures, before, after)
    return write_report_files(out, model, fit_report, detections, summary, windows, files=files,
                              data=data_summary(dataset), import_summary=dataset.meta.get("import_summary", {}),
                              source=source, likelihood_temperature=likelihood_temperature, curve=curve,
                              headline=headline, model_path=model_path, evaluated_on=evaluated_on, training=training)


POSTERIOR_FORMATS = ("parquet", "csv")


def check_posterior_format(posterior_format: str) -> str:
    """``posterior_format`` if it is one of ``POSTERIOR_FORMATS``; a ``ValueError`` otherwise."""
    if posterior_format not in POSTERIOR_FORMATS:
        raise ValueError(f"posterior_format must be 'parquet' or 'csv', got {posterior_format!r}")
    return posterior_format


def write_posterior_file(path, table) -> Path:
    """``table`` (``posterior_table``'s) written atomically to ``path``, as Parquet or CSV by its suffix."""
    path = Path(path)
    if path.suffix == ".parquet":
        return atomic_write(path, lambda tmp: table.to_parquet(tmp, index=False))
    return atomic_write(path, lambda tmp: table.to_csv(tmp, index=False))


def data_summary(dataset) -> dict:
    """``summary.json``'s ``dataset`` entry of one dataset: episodes, frames, frame rate [Hz], road, source."""
    return {"episodes": dataset.n_episodes, "frames": dataset.n_frames, "frame_rate": 1.0 / dataset.dt,
            "road": dataset.meta["road"], "source": dataset.meta.get("source")}


def write_report_files(out, model, fit_report, detections, summary: dict, windows: list, *, files: dict,
                       data: dict, import_summary: dict, source: dict | None = None,
                       likelihood_temperature: float | None = None, curve=None, headline: dict | None = None,
                       model_path=None, evaluated_on: str = "training", training: dict | None = None,
                       extra: dict | None = None) -> dict:
    """The report files of a posterior already written: ``lane_changes.csv`` (``detections``), the trace figures
    of ``windows`` (``trace_windows``'), ``anticipation.png``, ``operating_curve.csv`` (``curve``, when given) and
    ``summary.json``/``summary.md``; returns the summary written.

    Args:
        files: the files written so far (``model`` and ``posterior``), completed here.
        summary: the evaluation (``hybrid.study.recorded_fit.manoeuvre_evaluation``'s summary).
        data: the ``dataset`` entry (``data_summary``); ``import_summary``: the reader's.
        extra: more entries of ``summary.json`` (the recordings of a folder run ...).
    """
    out = Path(out)
    files = dict(files)
    names = list(model.graph.names)
    files["lane_changes"] = str(atomic_write(out / "lane_changes.csv", lambda tmp: detections.to_csv(tmp, index=False)))
    files["traces"] = write_traces(out / "figures", windows, names)
    files["anticipation"] = str(_write_anticipation(out / "anticipation.png", detections, summary, fit_report))
    if curve is not None:
        files["operating_curve"] = str(atomic_write(out / "operating_curve.csv",
                                                    lambda tmp: curve.to_csv(tmp, index=False)))
    full = _summary(data, import_summary, model, fit_report, summary, source, likelihood_temperature, files)
    full.update(evaluated_on=evaluated_on, training=training, operating_curve=headline, model_file=str(model_path)
                if model_path is not None else files["model"])
    full.update(extra or {})
    if fit_report is None:
        full["schema"] = "hybrid-intent/apply"
    full = json_safe(full)
    files["summary"] = str(out / "summary.json")
    files["summary_markdown"] = str(out / "summary.md")
    full["files"] = json_safe(files)
    atomic_write(out / "summary.json", lambda tmp: Path(tmp).write_text(json.dumps(full, indent=2) + "\n"))
    atomic_write(out / "summary.md", lambda tmp: Path(tmp).write_text(_markdown(full)))
    return full


def trace_windows(dataset, detections, filtered, smoothed, max_figures: int = 12, before: float = 6.0,
                  after: float = 3.0) -> list[dict]:
    """The posterior around each of the first ``max_figures`` lane changes of ``detections``, from ``before``
    seconds before its lane exit to ``after`` seconds after: per lane change a dict of its ``detections`` row
    (``episode, index_in_episode, direction, detected, anticipation_time, lane_exit_time``) and the frames'
    ``time [n]`` [s], ``filtered [n, K]``, ``smoothed [n, K]`` and ``label [n]`` (what ``write_traces`` draws)."""
    bounds = dataset.episode_bounds
    episode_ids = dataset.episodes["episode"]
    label = np.asarray(dataset.frames["label"])
    time = np.asarray(dataset.frames["time"], np.float64)
    windows = []
    for row in detections.head(max(0, int(max_figures))).itertuples():
        e = int(np.flatnonzero(episode_ids == row.episode)[0])
        lo, hi = bounds[e], bounds[e + 1]
        t = time[lo:hi]
        keep = (t >= row.lane_exit_time - before) & (t <= row.lane_exit_time + after)
        rows = lo + np.flatnonzero(keep)
        windows.append({"episode": int(row.episode), "index_in_episode": int(row.index_in_episode),
                        "direction": int(row.direction), "detected": bool(row.detected),
                        "anticipation_time": float(row.anticipation_time),
                        "lane_exit_time": float(row.lane_exit_time), "time": time[rows],
                        "filtered": np.asarray(filtered[rows]), "smoothed": np.asarray(smoothed[rows]),
                        "label": label[rows]})
    return windows


def write_traces(folder, windows: list, names) -> list:
    """One figure per window of ``trace_windows``: the filtered (solid) and smoothed (dashed) mode probabilities,
    shaded by the recorded mode, the lane exit marked, in ``folder/trace_<episode>_<change>.png``; returns the
    paths written (as strings)."""
    from hybrid.study.figures import plot_mode_trace

    figures = []
    for w in windows:
        verdict = (f"detected {w['anticipation_time']:.2f} s before the exit" if w["detected"] else "missed")
        title = f"episode {w['episode']}, lane change {w['index_in_episode']} " \
                f"({'left' if w['direction'] > 0 else 'right'}): {verdict}"
        path = Path(folder) / f"trace_{w['episode']}_{w['index_in_episode']}.png"
        plot_mode_trace(np.asarray(w["time"], np.float64), np.asarray(w["filtered"], np.float32),
                        np.asarray(w["label"]), names, lane_exit_time=w["lane_exit_time"], title=title, path=path,
                        secondary=np.asarray(w["smoothed"], np.float32), shade_label="recorded")
        figures.append(str(path))
    return figures


MAX_TICKED_CHANGES = 100
"""``anticipation.png`` labels each lane change when there are at most this many (more are drawn unlabelled)."""


def _write_anticipation(path: Path, detections, summary: dict, fit_report) -> Path:
    """The anticipation figure of every lane change of ``detections``, ticked ``episode/change`` (unticked when
    there are more than ``MAX_TICKED_CHANGES``)."""
    import matplotlib.pyplot as plt

    from hybrid.study.figures import plot_anticipation, save_figure

    how = f"{fit_report.objective} fit" if fit_report is not None else "model applied"
    title = f"Anticipation of {len(detections)} lane changes ({how})"
    anticipation = detections["anticipation_time"].to_numpy(float)
    detected = detections["detected"].to_numpy(bool)
    if len(detections) <= MAX_TICKED_CHANGES:
        tick_labels = [f"{ep}/{i}" for ep, i in zip(detections["episode"], detections["index_in_episode"],
                                                      strict=True)]
        return plot_anticipation(anticipation, detected, tick_labels, max_horizon=summary.get("max_horizon"),
                                 title=title, path=path)
    fig, ax = plt.subplots(figsize=(16.0, 3.4))
    plot_anticipation(anticipation, detected, max_horizon=summary.get("max_horizon"), title=title, ax=ax)
    ax.set_xticks([])
    ax.set_xlabel(f"lane change (the {len(detections)} rows of lane_changes.csv, in its order)")
    return save_figure(fig, path)


def _summary(data: dict, import_summary: dict, model, fit_report, evaluation: dict, source, likelihood_temperature,
             files: dict) -> dict:
    """``summary.json``'s content before ``json_safe`` (without the two summary files in ``files``)."""
    return {
        "schema": "hybrid-intent/fit-recorded",
        "schema_version": 1,
        "source": source or {},
        "dataset": data,
        "evaluation": evaluation,
        "fit": fit_report._asdict() if fit_report is not None else None,
        "likelihood_temperature": float(model.likelihood_temperature if likelihood_temperature is None
                                        else likelihood_temperature),
        "fitted_likelihood_temperature": float(model.likelihood_temperature),
        "model_frame_rate": 1.0 / float(model.config.dt),
        "min_change_speed": model.config.min_change_speed,
        "duration_phases": int(model.config.duration_phases),
        "emission": model.emission,
        "measurement_rounding_std": [float(v) for v in model.measurement_rounding_std],
        "modes": list(model.graph.names),
        "import_summary": {k: v for k, v in import_summary.items() if k != "per_recording"},
        "files": files,
    }


def _rounding_line(summary: dict) -> list:
    """The switching emission's measurement noise: what rounding of the lateral measurements it includes."""
    if summary.get("emission") != "switching":
        return []
    position, velocity = summary.get("measurement_rounding_std", (0.0, 0.0))
    if position == 0 and velocity == 0:
        return ["Measurement noise: as fitted (the data are taken as unrounded)."]
    return [f"Measurement noise: includes the rounding of the lateral position ({1000 * position:.2g} mm) and "
            f"velocity ({1000 * velocity:.2g} mm/s) that the files' decimals make."]


def _phases_line(phases: int) -> str:
    if phases == 1:
        return "Mode durations: geometric (one phase per mode; `fit-recorded --duration-phases` for more)."
    return (f"Mode durations: {phases} phases per mode (a stay lasts its phases and then the guard's wait; "
            "`fit-recorded --duration-phases`).")


def _gate_line(min_change_speed) -> str:
    if min_change_speed is None:
        return "No low-speed gate: the model may read intent into cars at any speed."
    return (f"Low-speed gate at {min_change_speed:g} m/s ({3.6 * min_change_speed:g} km/h): below it the model "
            "knows no lateral intent (no PREPARE or CHANGE starts, one under way ends); set when fitting "
            "(`fit-recorded --min-change-speed`, 0: none).")


def _number(value, unit: str = "", digits: int = 2) -> str:
    if value is None:
        return "n/a"
    if isinstance(value, int):
        return f"{value}{unit}"
    return f"{value:.{digits}f}{unit}"


def _fit_line(fit: dict | None, summary: dict) -> list[str]:
    if fit is None:
        return [f"Model: `{summary['model_file']}`, applied without fitting (fitted at "
                f"{summary['model_frame_rate']:g} Hz)."]
    seen = ""
    if fit.get("sampler"):
        share = None if fit["share_of_frames"] is None else 100 * fit["share_of_frames"]
        seen = (f" The fit saw {fit['n_frames']} of the training recordings' frames ({_number(share, ' %', 1)}, "
                f"{fit['sampler']}) and {fit['n_lane_changes']} of their {fit['n_lane_changes_total']} lane changes.")
    if fit.get("label_delay_s"):
        seen += f" The labels were taken {fit['label_delay_s']:g} s earlier (`--label-delay`)."
    return [f"Fit: {fit['objective']}, {fit['n_windows']} windows of {fit['window_frames']} frames "
            f"({fit['n_lane_change_windows']} with a lane change), {fit['n_steps']} steps, final loss "
            f"{_number(fit['final_loss'], digits=3)}, {fit['seconds']:.1f} s.{seen}"]


def _evaluated_on(summary: dict) -> list[str]:
    where = summary.get("evaluated_on", "training")
    if where == "test":
        train = summary.get("training") or {}
        return [f"**Numbers of the test recordings**: the model was fitted on other recordings "
                f"({train.get('episodes', '?')} episodes, {train.get('frames', '?')} frames) and every number below "
                f"is of the test data, which the fit did not see.", ""]
    if where == "applied":
        return ["Every number below is of these recordings, with a model fitted elsewhere.", ""]
    return ["Every number below is of the recordings the model was fitted on (pass `--test` to score others).", ""]


def _where_false_alarms_start(ev: dict) -> list[str]:
    breakdown = ev.get("false_alarm_breakdown")
    if not breakdown:
        return []
    speed = ", ".join(f"{k}: {v}" for k, v in breakdown["by_speed"].items())
    since = ", ".join(f"{k}: {v}" for k, v in breakdown["by_time_since_lane_change"].items())
    return [f"Where the {ev['false_alarms']} false alarms start: by ego speed {speed}; by time since the "
            f"vehicle's last lane change {since}.", ""]


def _operating_curve(summary: dict) -> list[str]:
    headline = summary.get("operating_curve")
    if not headline:
        return []
    lines = ["Operating curve (`operating_curve.csv`): alert when `1 - P(KEEP) >= threshold` for at least the "
             "minimum duration, thresholds swept.", "",
             "| posterior | anticipation at 1 false alarm / 10 min | false alarms / 10 min at 95 % detection |",
             "|---|---|---|"]
    for name, numbers in headline.items():
        lines.append(f"| {name} | {_number(numbers['anticipation_at_1_false_alarm_per_10min'], ' s')} | "
                     f"{_number(numbers['false_alarms_per_10min_at_95_detection'])} |")
    return [*lines, ""]


def _markdown(summary: dict) -> str:
    ev, fit, data = summary["evaluation"], summary["fit"], summary["dataset"]
    rate_warning = []
    rate = data["frame_rate"]
    if rate is not None and abs(summary["model_frame_rate"] - rate) > 1e-6 * rate:
        rate_warning = [f"Warning: the model was fitted at {summary['model_frame_rate']:g} Hz and these data are at "
                        f"{data['frame_rate']:g} Hz; its mode dynamics are those of its own frame rate.", ""]
    lines = [
        "# Mode posterior on recorded lane changes",
        "",
        *_evaluated_on(summary),
        f"Data: {data['episodes']} episodes, {data['frames']} frames at "
        f"{'several frame rates' if rate is None else f'{rate:g} Hz'} "
        f"({data['source']}); {_road_text(data)}.",
        *_fit_line(fit, summary),
        f"Posterior at likelihood temperature {summary['likelihood_temperature']:.3g} (fitted from the training "
        f"residuals: {summary['fitted_likelihood_temperature']:.3g}).",
        _gate_line(summary.get("min_change_speed")),
        _phases_line(summary.get("duration_phases", 1)),
        *_rounding_line(summary),
        "",
        *rate_warning,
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
        f"| false alarms per 10 min of lane keeping | {_number(ev.get('false_alarms_per_10min'))} |",
        "",
        f"Prediction: the filter's most probable mode; an alert is a run of modes other than KEEP lasting at least "
        f"{ev.get('min_alert_duration', 0.0):g} s ({ev.get('alerts_removed_as_too_short', 0)} shorter runs read as "
        f"KEEP). Detected: an alert on at the lane exit or ending at most {ev['tolerance']:g} s before it; "
        f"anticipation capped at {ev['max_horizon']:g} s.",
        "",
        *_where_false_alarms_start(ev),
        *_operating_curve(summary),
        "Files: " + ", ".join(f"`{Path(p).name}`" for k, p in summary["files"].items()
                              if isinstance(p, str) and (k != "model" or fit is not None)) +
        f", {len(summary['files']['traces'])} trace figures in `figures/`.",
        "",
        *_recordings(summary),
    ]
    return "\n".join(lines)


def _road_text(data: dict) -> str:
    road = data.get("road")
    if road is None:
        return "each recording on its own road (the recordings table)"
    return f"road {road['n_lanes']} lanes of {road['lane_width']:.2f} m"


def _recordings(summary: dict) -> list[str]:
    """The per-recording table and the failed recordings of a folder run (``hybrid.study.apply``)."""
    lines = []
    failed = summary.get("failed_recordings") or []
    if failed:
        lines += [f"**{len(failed)} recording(s) failed** and are missing from every number above; fix them and run "
                  "the command again (the recordings written are kept):", ""]
        lines += [f"- recording {f['recording']} (`{f['file']}`): {f['error']}" for f in failed]
        lines.append("")
    recordings = summary.get("recordings")
    if recordings:
        lines += ["| recording | episodes | frames | road | lane changes | detected | false alarms | lane keeping |",
                  "|---|---|---|---|---|---|---|---|"]
        for r in recordings:
            road = r["road"]
            lines.append(f"| {r['recording']} | {r['episodes']} | {r['frames']} | {road['n_lanes']} x "
                         f"{road['lane_width']:.2f} m | {r['n_lane_changes']} | {r['n_detected']} | "
                         f"{r['false_alarms']} | {_number(r['keep_hours'], ' h', 3)} |")
        lines.append("")
    return lines
