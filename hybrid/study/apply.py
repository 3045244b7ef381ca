"""A fitted ``HybridModel`` applied to recorded data without fitting (``hybrid-intent apply``), and the report both
``apply`` and ``fit-recorded`` write of a model's posterior on a dataset.

``apply_model(model, dataset, out)`` computes the mode posterior of every frame
(``hybrid.study.recorded_fit.dataset_posterior``), scores it per manoeuvre (``manoeuvre_evaluation``,
``operating_curves``) and writes the files of ``hybrid.study.recorded_report`` (all but ``model.npz``). The model
takes the dataset's road (lane count and width: the geometry its features are measured against); its frame
period stays its own, and ``summary.md`` warns when the data's differs.

``apply_recordings(model, folder, out)`` does the same for a folder of highD recordings, one recording at a time,
so that memory is bounded by the largest recording, not the folder; several processes share the recordings.
Each recording is exactly what ``apply_model`` gives for that recording alone (its own road, so a folder may mix
2- and 3-lane carriageways). ``out`` then holds, besides the report files of ``apply_model``:

* ``posterior/frames/recording-XX.parquet`` (or ``.csv``): the per-frame posterior of recording ``XX``
  (``hybrid.study.recorded_report.posterior_table``'s columns), written as soon as the recording is done;
  ``pandas.read_parquet("out/posterior/frames")`` reads them as one table, recordings in order.
* ``posterior/recordings/recording-XX.json``: what the report needs of the recording (its evaluation, lane
  changes, operating curve, the posterior around its first ``max_figures`` lane changes, the checksum of its
  chunk, the settings and input files it was computed from), written after its chunk;
  ``recording-XX.failed.json`` instead when it could not be read or scored (the file and the error).
* ``posterior/manifest.json`` (schema ``POSTERIOR_SCHEMA``): every chunk with its rows and SHA-256, the failed
  recordings, ``complete``; written last, by process 0, after every process is done. ``read_posterior`` checks
  it and the checksums and returns the posterior as one DataFrame.

The report (``lane_changes.csv``, ``operating_curve.csv``, figures, ``summary.json``/``summary.md``) is aggregated
from the recordings' JSON files without holding any recording's frames: counts and lane-keeping hours are summed,
the lane changes concatenated in recording order, each threshold of the operating curve recombined from the
recordings' rows (its rates and means weighted by lane changes, detections and hours), so its numbers are those
of one evaluation over all recordings up to float rounding. ``summary.json`` adds ``recordings`` (one row each) and
``failed_recordings``.

Resume: a run again into the same ``out`` skips every recording whose JSON file and chunk are there, the chunk's
SHA-256 matching, computed from the same input files (size and modification time), model (its parameters) and
settings; any other is computed again. Process 0 first removes the temporary files a stopped run left.

Failures: a recording that cannot be read or scored does not stop the others; it is named (file, error) in
``summary.md``, ``summary.json`` (``failed_recordings``) and the manifest (``complete: false``), and
``FolderRun.failed`` lists it, so the command line exits non-zero; a run again retries it. A folder without
recordings is a ``FileNotFoundError`` before any work.

Several processes (``hybrid.sim.processes``): process ``i`` of ``n`` takes the recordings ``i, i + n, ...`` of the
folder's sorted list, every process writes its own chunks into the one ``out`` (a folder all of them see), then
all wait for each other (``jax.experimental.multihost_utils.sync_global_devices``) and process 0 writes the
manifest and the report. The files are the ones a single process writes.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import os
import time
from pathlib import Path
from typing import NamedTuple

import numpy as np

from hybrid.data.files import atomic_write, file_sha256, json_safe
from hybrid.models.hybrid_model import HybridModel
from hybrid.study.recorded_fit import dataset_posterior, manoeuvre_evaluation, operating_curves, recorded_model
from hybrid.study.recorded_report import (
    check_output_folder,
    check_posterior_format,
    data_summary,
    posterior_table,
    trace_windows,
    write_posterior_file,
    write_recorded_report,
    write_report_files,
)

POSTERIOR_SCHEMA = "hybrid-intent/posterior"
RECORDING_SCHEMA = "hybrid-intent/apply-recording"
SCHEMA_VERSION = 1
POSTERIOR_FOLDER = "posterior"
"""The subfolder of ``out`` that holds the posterior dataset of a folder run."""


def load_model(path, dataset=None) -> HybridModel:
    """The model in ``path`` (a ``model.npz``, or a folder holding one), checked to use the features a recorded
    fit uses (those of ``recorded_model(dataset)``). Raises ``FileNotFoundError`` or ``ValueError`` naming the
    file."""
    path = Path(path)
    if path.is_dir():
        path = path / "model.npz"
    spec = recorded_model(dataset).config.spec if dataset is not None else HybridModel().config.spec
    return HybridModel.load(path, expected_spec=spec)


def score_posterior(model: HybridModel, dataset, *, likelihood_temperature: float | None = None,
                    min_alert_duration: float | None = None):
    """``(filtered, smoothed, detections, evaluation, curve, headline)``: the posterior of ``model`` on every frame
    of ``dataset`` (``[N, K]`` each) and its scores (``manoeuvre_evaluation``, ``operating_curves``)."""
    filtered, smoothed = dataset_posterior(model, dataset, likelihood_temperature=likelihood_temperature)
    detections, _, evaluation = manoeuvre_evaluation(dataset, np.argmax(filtered, axis=1), model.graph.n_modes,
                                                     min_alert_duration=min_alert_duration)
    curve, headline = operating_curves(dataset, filtered, smoothed, min_alert_duration=min_alert_duration)
    return filtered, smoothed, detections, evaluation, curve, headline


def report_posterior(
    model: HybridModel,
    dataset,
    out,
    *,
    fit_report=None,
    save_model: bool = False,
    model_path=None,
    evaluated_on: str = "applied",
    training: dict | None = None,
    likelihood_temperature: float | None = None,
    min_alert_duration: float | None = None,
    max_figures: int = 12,
    posterior_format: str = "parquet",
    source: dict | None = None,
) -> dict:
    """The posterior of ``model`` on every frame of ``dataset``, its per-manoeuvre scores and operating curves,
    written to ``out`` (``write_recorded_report``, whose options these are); returns the summary written."""
    out = check_output_folder(out)
    filtered, smoothed, detections, evaluation, curve, headline = score_posterior(
        model, dataset, likelihood_temperature=likelihood_temperature, min_alert_duration=min_alert_duration)
    return write_recorded_report(out, dataset, model, fit_report, filtered, smoothed, detections, evaluation,
                                 max_figures=max_figures, posterior_format=posterior_format, source=source,
                                 likelihood_temperature=likelihood_temperature, curve=curve, headline=headline,
                                 save_model=save_model, model_path=model_path, evaluated_on=evaluated_on,
                                 training=training)


def _model_and_path(model, dataset=None):
    if isinstance(model, HybridModel):
        return model, None
    model_path = Path(model) / "model.npz" if Path(model).is_dir() else Path(model)
    return load_model(model_path, dataset), model_path


def model_for(model: HybridModel, dataset) -> HybridModel:
    """``model`` as applied to ``dataset``: on its road and, for a switching-emission model, at its frame rate
    (``HybridModel.at_time_step``) and with the rounding of its lateral measurements added to the measurement
    noise (``dataset.meta["lateral_rounding_std"]`` where the reader gives it:
    ``HybridModel.with_measurement_rounding``); a one-step model keeps its own rate."""
    model = model.with_road(dataset.road)
    if model.emission == "switching":
        model = model.at_time_step(dataset.dt)  # continuous-time parameters: the data's own rate
        rounding = dataset.meta.get("lateral_rounding_std")
        if rounding is not None:
            model = model.with_measurement_rounding(*(float(v) for v in rounding))
    return model


def apply_model(model, dataset, out, *, likelihood_temperature: float | None = None,
                min_alert_duration: float | None = None, max_figures: int = 12, posterior_format: str = "parquet",
                source: dict | None = None, model_path=None) -> dict:
    """Apply ``model`` (a ``HybridModel`` or the path of its ``model.npz`` or of the folder holding it) to
    ``dataset`` without fitting and write ``posterior.parquet``, ``lane_changes.csv``, ``operating_curve.csv``, the
    figures and ``summary.json``/``summary.md`` to ``out`` (module docstring); returns the summary written.
    ``model_path``: the file a ``HybridModel`` given was read from, for the summary.

    A switching-emission model is applied at the data's own frame rate (``HybridModel.at_time_step``); a one-step
    model at its own, with a warning in the summary when the two differ.

    Raises:
        ValueError: ``out`` (or a parent) is a file, or the model file is bad (checked before any work).
        FileNotFoundError: no model file at the path.
    """
    out = check_output_folder(out)
    model, read_from = _model_and_path(model, dataset)
    model_path = read_from if read_from is not None else model_path
    model = model_for(model, dataset)
    model.checked_temperature(likelihood_temperature)
    return report_posterior(model, dataset, out, model_path=model_path if model_path is not None else "(in memory)",
                            likelihood_temperature=likelihood_temperature, min_alert_duration=min_alert_duration,
                            max_figures=max_figures, posterior_format=posterior_format, source=source)


# ----------------------------------------------------------------------------------------------------------------
# A folder of recordings, one at a time


class FolderRun(NamedTuple):
    """What ``apply_recordings`` did in this process.

    Attributes:
        summary: the ``summary.json`` written (process 0), else None.
        computed: the recordings (``XX``) this process computed.
        resumed: the recordings this process found already written and skipped.
        failed: every recording of the run that failed, in any process: ``{"recording", "file", "error",
            "kind"}`` (``kind`` the exception's type name).
        out: the output folder.
    """

    summary: dict | None
    computed: list
    resumed: list
    failed: list
    out: Path


def model_fingerprint(model: HybridModel) -> str:
    """SHA-256 of what a posterior depends on in ``model``: its configuration, parameters, normaliser, vehicle and
    likelihood temperature (not the file it came from, whose bytes carry a time stamp)."""
    import jax

    digest = hashlib.sha256(repr(model.config).encode())
    for leaf in jax.tree_util.tree_leaves((model.params, model.normaliser, model.vehicle)):
        value = np.asarray(leaf)
        digest.update(str(value.dtype).encode() + str(value.shape).encode() + value.tobytes())
    digest.update(repr(float(model.likelihood_temperature)).encode())
    return digest.hexdigest()


def _inputs(files: tuple) -> dict:
    """Size [bytes] and modification time [ns] of a recording's three files, by kind."""
    out = {}
    for kind, path in zip(("tracks", "tracksMeta", "recordingMeta"), files, strict=True):
        stat = os.stat(path)
        out[kind] = {"path": str(path), "size": stat.st_size, "mtime_ns": stat.st_mtime_ns}
    return out


_BARRIERS = itertools.count()
BARRIER_TIMEOUT_S = 7 * 24 * 3600
"""How long a process waits for the others at a barrier [s]: as long as the slowest share of recordings takes
(a process that dies ends the wait sooner: the coordinator reports it)."""


def barrier(group, name: str, timeout_s: float = BARRIER_TIMEOUT_S) -> None:
    """Wait until every process of ``group`` gets here (nothing for a single process).

    The barrier of ``jax.distributed``'s coordination service, which waits as long as ``timeout_s``; a collective
    over the devices (``jax.experimental.multihost_utils.sync_global_devices``, used where the service's client
    is not reachable) gives up when the processes arrive minutes apart, as they do when their recordings differ in
    size."""
    if group.count == 1:
        return
    from jax._src import distributed

    name = f"{name} ({next(_BARRIERS)})"  # every process passes its barriers in the same order

    client = getattr(distributed.global_state, "client", None)
    if client is not None and hasattr(client, "wait_at_barrier"):
        client.wait_at_barrier(name, int(timeout_s * 1000))
    else:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(name)


class _Layout(NamedTuple):
    """The paths of a folder run inside ``out``."""

    root: Path

    @property
    def frames(self) -> Path:
        return self.root / "frames"

    @property
    def recordings(self) -> Path:
        return self.root / "recordings"

    @property
    def manifest(self) -> Path:
        return self.root / "manifest.json"

    def chunk(self, name: str, posterior_format: str) -> Path:
        return self.frames / f"recording-{name}.{posterior_format}"

    def part(self, name: str) -> Path:
        return self.recordings / f"recording-{name}.json"

    def failure(self, name: str) -> Path:
        return self.recordings / f"recording-{name}.failed.json"


def _foreign_files(layout: _Layout, names: list) -> list:
    """Chunks and recording files in ``layout`` of recordings that are not ``names`` (an earlier run's)."""
    wanted = {f"recording-{n}" for n in names}
    found = []
    for folder in (layout.frames, layout.recordings):
        if folder.is_dir():
            for child in sorted(folder.iterdir()):
                if child.name.startswith("."):
                    continue
                stem = child.name.split(".", 1)[0]
                if stem not in wanted:
                    found.append(child)
    return found


def _start_run(layout: _Layout, names: list, group) -> None:
    """Process 0's cleaning before any process writes: the temporary files of a stopped run, the failure records
    (retried now) and the manifest (rewritten at the end) go."""
    if not group.is_first:
        return
    for folder in (layout.frames, layout.recordings):
        folder.mkdir(parents=True, exist_ok=True)
        for child in folder.iterdir():
            if child.name.startswith(".tmp-") or child.name.endswith(".failed.json"):
                child.unlink()
    for child in layout.root.glob(".tmp-*"):
        child.unlink()
    if layout.manifest.exists():
        layout.manifest.unlink()


def _read_json(path: Path):
    try:
        return json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return None


def _finished(layout: _Layout, name: str, settings: dict, inputs: dict, max_figures: int) -> dict | None:
    """The recording's JSON file when it and its chunk are whole and were computed from these inputs and
    settings (the chunk's SHA-256 checked); None when the recording must be computed."""
    part = _read_json(layout.part(name))
    if not (isinstance(part, dict) and part.get("schema") == RECORDING_SCHEMA
            and part.get("schema_version") == SCHEMA_VERSION):
        return None
    if part.get("settings") != settings or part.get("inputs") != inputs or part.get("max_figures", -1) < max_figures:
        return None
    chunk = layout.root / part["chunk"]["path"]
    if not chunk.is_file() or file_sha256(chunk) != part["chunk"]["sha256"]:
        return None
    return part


def _jsonable_windows(windows: list) -> list:
    return [{k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in w.items()} for w in windows]


def _apply_one(model, prefix: Path, name: str, layout: _Layout, *, settings: dict, inputs: dict, read_options: dict,
               likelihood_temperature, min_alert_duration, max_figures: int, posterior_format: str) -> dict:
    """Read, score and write one recording (its chunk, then its JSON file); returns the JSON file's content.
    Raises what reading or scoring raises."""
    from hybrid.data.recorded.highd import read_highd

    start = time.perf_counter()
    dataset = read_highd(prefix, **read_options)
    if dataset.n_episodes == 0:
        raise ValueError(f"{prefix}: the recording holds no episode long enough to use (see its import summary)")
    applied = model_for(model, dataset)
    filtered, smoothed, detections, evaluation, curve, _ = score_posterior(
        applied, dataset, likelihood_temperature=likelihood_temperature, min_alert_duration=min_alert_duration)
    table = posterior_table(dataset, filtered, smoothed, list(model.graph.names))
    chunk = write_posterior_file(layout.chunk(name, posterior_format), table)
    windows = trace_windows(dataset, detections, filtered, smoothed, max_figures)
    import_summary = {k: v for k, v in dataset.meta.get("import_summary", {}).items() if k != "per_recording"}
    part = {
        "schema": RECORDING_SCHEMA,
        "schema_version": SCHEMA_VERSION,
        "recording": name,
        "recording_id": int(dataset.episodes["recording_id"][0]),
        "settings": settings,
        "inputs": inputs,
        "max_figures": int(max_figures),
        "chunk": {"path": str(chunk.relative_to(layout.root)), "n_rows": len(table), "sha256": file_sha256(chunk)},
        "dataset": data_summary(dataset),
        "import_summary": import_summary,
        "evaluation": evaluation,
        "detections": detections.to_dict(orient="list"),
        "curve": curve.to_dict(orient="list"),
        "windows": _jsonable_windows(windows),
        "seconds": time.perf_counter() - start,
    }
    part = json_safe(part)
    atomic_write(layout.part(name), lambda tmp: Path(tmp).write_text(json.dumps(part) + "\n"))
    return part


def _failure(err: BaseException, name: str, tracks: Path) -> dict:
    where = getattr(err, "path", None) or getattr(err, "filename", None) or tracks
    return {"recording": name, "file": str(where), "error": str(err), "kind": type(err).__name__}


def apply_recordings(model, path, out, *, recordings=None, driving_direction: int | None = None,
                     expected_frame_rate: float | None = 25.0, likelihood_temperature: float | None = None,
                     min_alert_duration: float | None = None, max_figures: int = 12,
                     posterior_format: str = "parquet", source: dict | None = None, model_path=None, processes=None,
                     progress: bool = False) -> FolderRun:
    """Apply ``model`` to every highD recording of the folder ``path`` (or those numbered ``recordings``), one at a
    time, and write the posterior dataset and the report to ``out`` (module docstring).

    Args:
        model: a ``HybridModel`` or the path of its ``model.npz`` (or of the folder holding it).
        driving_direction, expected_frame_rate: ``hybrid.data.recorded.highd.read_highd``'s.
        likelihood_temperature, min_alert_duration, max_figures, posterior_format, source: as in ``apply_model``.
        processes: this process's ``hybrid.sim.processes.ProcessGroup`` (default the one JAX runs in).
        progress: show a progress bar over this process's recordings.

    Returns:
        ``FolderRun``.

    Raises:
        FileNotFoundError: no recording in ``path`` (or one of ``recordings`` missing), or no model file.
        ValueError: a bad argument or model file, ``out`` a file, or ``out`` holding recordings of an earlier
            run that this one does not select (all checked before any work).
    """
    from hybrid.data.recorded.highd_format import recording_files
    from hybrid.sim.processes import current_processes

    out = check_output_folder(out)
    check_posterior_format(posterior_format)
    model, read_from = _model_and_path(model)
    model_path = read_from if read_from is not None else (model_path if model_path is not None else "(in memory)")
    model.checked_temperature(likelihood_temperature)
    group = processes if processes is not None else current_processes()
    listing = recording_files(path, recordings)
    names = [name for name, *_ in listing]
    layout = _Layout(out / POSTERIOR_FOLDER)
    foreign = _foreign_files(layout, names)
    if foreign:
        raise ValueError(f"--out {str(out)!r} holds recordings of another run ({', '.join(str(f) for f in foreign[:4])}"
                         f"{' ...' if len(foreign) > 4 else ''}) that this run does not select; choose another "
                         "folder or remove them")
    settings = {"model": model_fingerprint(model), "likelihood_temperature": likelihood_temperature,
                "min_alert_duration": min_alert_duration, "posterior_format": posterior_format,
                "driving_direction": driving_direction, "expected_frame_rate": expected_frame_rate}
    settings = json.loads(json.dumps(json_safe(settings)))
    read_options = {"driving_direction": driving_direction, "expected_frame_rate": expected_frame_rate}

    _start_run(layout, names, group)
    barrier(group, "hybrid-intent apply: start")
    mine = listing[group.index::group.count]
    computed, resumed = [], []
    bar = None
    if progress:
        from tqdm.auto import tqdm

        where = f"process {group.index}: " if group.count > 1 else ""
        bar = tqdm(total=len(mine), desc=f"{where}recordings", unit="recording", position=group.index)
    for name, tracks, tracks_meta, recording_meta in mine:
        files = (tracks, tracks_meta, recording_meta)
        try:
            inputs = _inputs(files)
            if _finished(layout, name, settings, inputs, max_figures) is not None:
                resumed.append(name)
            else:
                _apply_one(model, tracks.parent / name, name, layout, settings=settings, inputs=inputs,
                           read_options=read_options, likelihood_temperature=likelihood_temperature,
                           min_alert_duration=min_alert_duration, max_figures=max_figures,
                           posterior_format=posterior_format)
                computed.append(name)
        except (ValueError, OSError) as err:  # BadFileError, FileNotFoundError ... named in the failure record
            record = json_safe(_failure(err, name, tracks))
            atomic_write(layout.failure(name), lambda tmp, r=record: Path(tmp).write_text(json.dumps(r) + "\n"))
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    barrier(group, "hybrid-intent apply: recordings written")

    parts, failed = {}, []
    for name, tracks, *_ in listing:
        record = _read_json(layout.failure(name))
        part = _read_json(layout.part(name)) if record is None else None
        if record is not None:
            failed.append(record)
        elif not (isinstance(part, dict) and part.get("settings") == settings):
            failed.append({"recording": name, "file": str(tracks), "kind": "MissingError",
                           "error": f"no result written for recording {name} (its process stopped?)"})
        else:
            parts[name] = part
    summary = None
    if group.is_first:
        summary = _write_folder_report(out, layout, model, [parts[n] for n in names if n in parts], failed,
                                       names=names, settings=settings, source=source, model_path=model_path,
                                       likelihood_temperature=likelihood_temperature, max_figures=max_figures)
    return FolderRun(summary, computed, resumed, failed, out)


def _sum_dicts(dicts: list[dict]) -> dict:
    """Key by key sums of count dicts (nested dicts summed likewise)."""
    out = {}
    for d in dicts:
        for key, value in d.items():
            if isinstance(value, dict):
                out[key] = _sum_dicts([out.get(key, {}), value])
            else:
                out[key] = out.get(key, 0) + value
    return out


def combine_evaluations(evaluations: list[dict], detections) -> dict:
    """One evaluation (``manoeuvre_evaluation``'s summary) of recordings scored apart: ``evaluations`` their
    summaries, ``detections`` their lane changes concatenated. Counts and lane-keeping hours add up; the rates,
    the detection rate and the anticipation statistics are those of the whole."""
    from hybrid.metrics import FalseAlarms, manoeuvre_summary

    count = sum(int(e["false_alarms"]) for e in evaluations)
    keep_hours = float(sum(float(e["keep_hours"]) for e in evaluations))
    alarms = FalseAlarms(count=count, keep_hours=keep_hours,
                         per_hour=count / keep_hours if keep_hours > 0 else float("nan"),
                         alert_count=sum(int(e["alerts"]) for e in evaluations), start_index=np.zeros(0, np.int64))
    summary = manoeuvre_summary(detections, alarms)
    summary["n_detected"] = int(detections["detected"].sum())
    for key in ("lane_exits_not_observed", "alerts", "alerts_removed_as_too_short"):
        summary[key] = int(sum(int(e[key]) for e in evaluations))
    for key in ("tolerance", "max_horizon", "min_alert_duration"):
        summary[key] = evaluations[0][key]
    summary["false_alarms_per_10min"] = float(alarms.per_hour) / 6.0
    summary["false_alarm_breakdown"] = _sum_dicts([e["false_alarm_breakdown"] for e in evaluations])
    return summary


def combine_curves(curves: list):
    """``(curve, headline)`` of recordings whose operating curves (``operating_curves``' tables, the same
    thresholds) were computed apart: per posterior and threshold, lane changes, detections, false alarms and
    lane-keeping hours add up, and the rates and mean anticipation times are recomputed from the sums."""
    import pandas as pd

    from hybrid.metrics import anticipation_at_false_alarm_rate, false_alarms_at_detection_rate

    keys = ["posterior", "threshold"]
    frames = []
    for curve in curves:
        c = curve.copy()
        n = c["n_lane_changes"].to_numpy(np.int64)
        detected = np.rint(np.nan_to_num(c["detection_rate"].to_numpy(float)) * n).astype(np.int64)
        c["n_detected"] = detected
        c["anticipation_sum"] = np.where(detected > 0, c["mean_anticipation_time"].to_numpy(float) * detected, 0.0)
        c["expected_sum"] = np.where(n > 0, c["expected_anticipation_time"].to_numpy(float) * n, 0.0)
        frames.append(c)
    stacked = pd.concat(frames, ignore_index=True)
    order = stacked[keys].drop_duplicates()
    sums = stacked.groupby(keys, sort=False)[["n_lane_changes", "n_detected", "anticipation_sum", "expected_sum",
                                              "false_alarms", "keep_hours"]].sum()
    sums = sums.loc[pd.MultiIndex.from_frame(order)].reset_index()
    n, detected = sums["n_lane_changes"].to_numpy(np.int64), sums["n_detected"].to_numpy(np.int64)
    hours = sums["keep_hours"].to_numpy(float)
    with np.errstate(invalid="ignore", divide="ignore"):
        combined = pd.DataFrame({
            "posterior": sums["posterior"], "threshold": sums["threshold"].astype(float),
            "n_lane_changes": n,
            "detection_rate": np.where(n > 0, detected / np.maximum(n, 1), np.nan),
            "mean_anticipation_time": np.where(detected > 0, sums["anticipation_sum"] / np.maximum(detected, 1),
                                               np.nan),
            "expected_anticipation_time": np.where(n > 0, sums["expected_sum"] / np.maximum(n, 1), np.nan),
            "false_alarms": sums["false_alarms"].astype(np.int64),
            "keep_hours": hours,
            "false_alarms_per_10min": np.where(hours > 0, sums["false_alarms"] / np.where(hours > 0, hours, 1.0),
                                               np.nan) / 6.0,
        })
    headline = {}
    for name in dict.fromkeys(combined["posterior"]):
        part = combined[combined["posterior"] == name]
        headline[name] = {"anticipation_at_1_false_alarm_per_10min": anticipation_at_false_alarm_rate(part, 1.0),
                          "false_alarms_per_10min_at_95_detection": false_alarms_at_detection_rate(part, 0.95)}
    return combined, headline


def _combined_import_summary(summaries: list[dict]) -> dict:
    out = {"recordings": [r for s in summaries for r in s.get("recordings", [])]}
    for key, value in summaries[0].items():
        if key == "recordings":
            continue
        out[key] = value if key == "min_frames" else sum(s.get(key, 0) for s in summaries)
    return out


def _write_folder_report(out: Path, layout: _Layout, model: HybridModel, parts: list, failed: list, *, names: list,
                         settings: dict, source, model_path, likelihood_temperature, max_figures: int) -> dict:
    """Process 0's end of a folder run: the manifest, then the report aggregated from ``parts``."""
    import pandas as pd

    modes = list(model.graph.names)
    manifest = {
        "schema": POSTERIOR_SCHEMA,
        "schema_version": SCHEMA_VERSION,
        "modes": modes,
        "settings": settings,
        "model_file": str(model_path),
        "recordings": names,
        "chunks": [{"recording": p["recording"], "recording_id": p["recording_id"], **p["chunk"],
                    "frame_rate": p["dataset"]["frame_rate"], "road": p["dataset"]["road"]} for p in parts],
        "failed": failed,
        "complete": not failed and len(parts) == len(names),
    }
    atomic_write(layout.manifest, lambda tmp: Path(tmp).write_text(json.dumps(json_safe(manifest), indent=1) + "\n"))
    files = {"model": str(model_path), "posterior": str(layout.root), "posterior_manifest": str(layout.manifest)}
    extra = {"recordings": [_recording_row(p) for p in parts], "failed_recordings": failed,
             "complete": manifest["complete"]}
    if not parts:
        return None  # nothing to report: the failures are in the manifest and FolderRun.failed
    detections = pd.concat([pd.DataFrame(p["detections"]) for p in parts], ignore_index=True)
    for column in ("alert_start_time", "anticipation_time", "lane_exit_time", "lane_crossing_time",
                   "onset_time"):
        if column in detections:
            detections[column] = detections[column].astype(float)
    evaluation = combine_evaluations([p["evaluation"] for p in parts], detections)
    curve, headline = combine_curves([pd.DataFrame(p["curve"]) for p in parts])
    # every recording kept the posterior around its first max_figures lane changes (or more), so the run's first
    # max_figures lane changes are among them
    windows = [w for p in parts for w in p["windows"]][:max(0, int(max_figures))]
    roads = [p["dataset"]["road"] for p in parts]
    rates = {p["dataset"]["frame_rate"] for p in parts}
    data = {"episodes": sum(p["dataset"]["episodes"] for p in parts),
            "frames": sum(p["dataset"]["frames"] for p in parts),
            "frame_rate": rates.pop() if len(rates) == 1 else None,
            "road": roads[0] if all(r == roads[0] for r in roads) else None,
            "source": parts[0]["dataset"]["source"], "recordings": len(parts)}
    return write_report_files(out, model, None, detections, evaluation, windows, files=files, data=data,
                              import_summary=_combined_import_summary([p["import_summary"] for p in parts]),
                              source=source, likelihood_temperature=likelihood_temperature, curve=curve,
                              headline=headline, model_path=model_path, evaluated_on="applied", extra=extra)


def _recording_row(part: dict) -> dict:
    ev = part["evaluation"]
    return {"recording": part["recording"], "recording_id": part["recording_id"],
            "episodes": part["dataset"]["episodes"], "frames": part["dataset"]["frames"],
            "road": part["dataset"]["road"], "n_lane_changes": ev["n_lane_changes"], "n_detected": ev["n_detected"],
            "false_alarms": ev["false_alarms"], "keep_hours": ev["keep_hours"], "chunk": part["chunk"]["path"]}


def read_posterior(out, *, recordings=None, columns=None, require_complete: bool = True):
    """The posterior a run of ``apply`` wrote to ``out`` as one pandas DataFrame: of a folder run (``out`` or
    ``out/posterior``), the chunks its manifest lists, in recording order, each checked against its SHA-256 and
    row count; of a single run, ``posterior.parquet`` (or ``.csv``).

    Args:
        recordings: only these recordings (``"01"`` or 1 ...) of a folder run.
        columns: only these columns.
        require_complete: refuse a folder run whose manifest says recordings failed.

    Raises:
        FileNotFoundError: no posterior in ``out``, or a chunk the manifest lists is missing.
        hybrid.data.dataset.BadFileError: (a ``ValueError``) a manifest of another schema, a chunk that fails its
            checksum or row count; ``ValueError``: an incomplete run with ``require_complete``.
    """
    import pandas as pd

    from hybrid.data.dataset import BadFileError

    out = Path(out)
    root = out if (out / "manifest.json").is_file() else out / POSTERIOR_FOLDER
    if not (root / "manifest.json").is_file():
        for suffix in ("parquet", "csv"):
            single = out / f"posterior.{suffix}"
            if single.is_file():
                return pd.read_parquet(single, columns=columns) if suffix == "parquet" else \
                    pd.read_csv(single, usecols=columns)
        raise FileNotFoundError(f"{out}: no posterior (neither {POSTERIOR_FOLDER}/manifest.json nor "
                                "posterior.parquet / posterior.csv)")
    path = root / "manifest.json"
    manifest = _read_json(path)
    if not (isinstance(manifest, dict) and manifest.get("schema") == POSTERIOR_SCHEMA):
        raise BadFileError(f"{path}: not a posterior manifest (schema {POSTERIOR_SCHEMA!r} expected)", path)
    if manifest.get("schema_version") != SCHEMA_VERSION:
        raise BadFileError(f"{path}: schema_version {manifest.get('schema_version')!r}, expected {SCHEMA_VERSION}",
                           path)
    if require_complete and not manifest.get("complete"):
        failed = [f.get("recording") for f in manifest.get("failed", [])]
        raise ValueError(f"{path}: the run is incomplete (failed recordings {failed}); run it again or pass "
                         "require_complete=False")
    chunks = manifest["chunks"]
    if recordings is not None:
        wanted = {int(r) for r in recordings}
        chunks = [c for c in chunks if int(c["recording"]) in wanted]
    tables = []
    for chunk in chunks:
        file = root / chunk["path"]
        if not file.is_file():
            raise FileNotFoundError(f"{file}: listed in {path} but missing")
        digest = file_sha256(file)
        if digest != chunk["sha256"]:
            raise BadFileError(f"{file} fails its checksum (SHA-256 {digest[:12]}..., {path} says "
                               f"{chunk['sha256'][:12]}...): the file is truncated or was changed", file)
        table = pd.read_parquet(file, columns=columns) if file.suffix == ".parquet" else \
            pd.read_csv(file, usecols=columns)
        if len(table) != chunk["n_rows"]:
            raise BadFileError(f"{file} holds {len(table)} rows, {path} says {chunk['n_rows']}", file)
        tables.append(table)
    if not tables:
        raise ValueError(f"{path}: no chunk selected")
    return pd.concat(tables, ignore_index=True)
