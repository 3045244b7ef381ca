"""Command line: ``hybrid-intent <command>`` (also ``python -m hybrid``)."""

from __future__ import annotations

import argparse
import contextlib
import difflib
import json
import math
import os
import signal
import sys
import tempfile
import threading
from pathlib import Path


def _positive(kind):
    def parse(text):
        try:
            value = kind(text)
        except ValueError as err:
            raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from err
        if not (value > 0 and math.isfinite(value)):
            raise argparse.ArgumentTypeError(f"expected a finite value > 0, got {text!r}")
        return value

    return parse


# Paths at the command line's boundary: every output is checked before any computation, and an OSError from the
# file system (a name too long, a folder that cannot be made) becomes one line naming the option.


def _shown(path) -> str:
    """``path`` quoted for a message, its middle cut out when it is long."""
    text = str(path)
    if len(text) > 120:
        text = f"{text[:50]}...{text[-50:]} ({len(text)} characters)"
    return repr(text)


def _os_reason(err: OSError) -> str:
    return err.strerror or str(err)


def _first_existing(path: Path) -> Path:
    """The nearest of ``path`` and its parents that exists (``Path(".")`` for a relative path with none); raises
    ``OSError`` when the file system refuses to look (a name too long ...)."""
    for candidate in (path, *path.parents):
        if candidate.exists():
            return candidate
    return Path(".")  # not reached: "." or "/" ends the parents


def _folder_problem(path: Path) -> str | None:
    """What keeps ``path`` from being (or becoming) a folder this process writes into, or None."""
    try:
        existing = _first_existing(path)
    except OSError as err:
        return f"it cannot be looked up ({_os_reason(err)})"
    if not existing.is_dir():
        where = "it" if existing == path else _shown(existing)
        return f"{where} is a file, not a folder"
    try:
        name_max = os.pathconf(existing, "PC_NAME_MAX")
        path_max = os.pathconf(existing, "PC_PATH_MAX")
    except (OSError, ValueError):
        name_max, path_max = 255, 4096
    for part in path.relative_to(existing).parts:
        if len(os.fsencode(part)) > name_max:
            return f"a name in it is longer than the {name_max} bytes the file system allows"
    if len(os.fsencode(os.path.abspath(path))) >= path_max:
        return f"it is longer than the {path_max} bytes the file system allows"
    try:
        probe = tempfile.mkdtemp(prefix=".hybrid-intent-write-check-", dir=existing)
        os.rmdir(probe)
    except OSError as err:
        return f"{_shown(existing)} cannot be written into ({_os_reason(err)})"
    return None


def _check_output_folder(option: str, path: Path, subfolders: tuple = ()) -> str | None:
    """The error message when ``path`` (given as ``option``), or one of its ``subfolders`` the command writes,
    cannot be a folder written to; None when it can."""
    problem = _folder_problem(path)
    if problem is None:
        for name in subfolders:
            try:
                if (path / name).exists() and not (path / name).is_dir():
                    problem = f"{_shown(path / name)} is a file, not a folder"
                    break
            except OSError as err:
                problem = f"it cannot be looked up ({_os_reason(err)})"
                break
    if problem is None:
        return None
    return f"{option} {_shown(path)}: expected a folder to write into, but {problem}"


def _check_output_file(option: str, path: Path) -> str | None:
    """The error message when the file ``path`` (given as ``option``) cannot be written; None when it can."""
    try:
        is_dir = path.is_dir()
    except OSError as err:
        return f"{option} {_shown(path)}: cannot be looked up ({_os_reason(err)})"
    if is_dir:
        return f"{option} {_shown(path)}: expected a file to write, but it is a folder"
    problem = _folder_problem(path.parent)
    if problem is not None:
        return (f"{option} {_shown(path)}: expected a file in a folder to write into, but of its folder "
                f"{_shown(path.parent)}, {problem}")
    if len(os.fsencode(path.name)) > 255:
        return f"{option} {_shown(path)}: its name is longer than the 255 bytes the file system allows"
    return None


def _check_input_paths(args, options: tuple) -> str | None:
    """The error message when the file system cannot even look up one of the input ``options`` of ``args`` (a
    name too long ...); a missing path is left to the reader, which says what it expected."""
    for option in options:
        value = _arg(args, option)
        for path in value if isinstance(value, list) else [value]:
            if path is None:
                continue
            try:
                path.exists()
            except OSError as err:
                return f"{option} {_shown(path)}: cannot be looked up ({_os_reason(err)})"
    return None


def _os_error(err: OSError) -> str:
    """One line for an ``OSError`` met while reading or writing files."""
    where = f"{_shown(err.filename)}: " if err.filename is not None else ""
    return f"{where}{_os_reason(err)}"


def _drive(args) -> int:
    import numpy as np

    from dynamics.controllers import default_controller_params
    from dynamics.lane_change import QUINTIC_PEAK_ACCEL
    from dynamics.params import VehicleParams
    from dynamics.road import Road
    from dynamics.state import PSI, PY, ROLL, VX, VY, YAW_RATE
    from hybrid.sim.scheduled_drive import ModeSchedule, scheduled_drive
    from hybrid.study.figures import plot_drive

    vehicle = VehicleParams()
    road = Road(n_lanes=2, lane_width=args.lane_width)
    controls = default_controller_params(vehicle, desired_speed=args.speed)
    schedule = ModeSchedule(keep=args.keep, prepare=args.prepare, change=args.change, settle=args.settle)
    result = scheduled_drive(vehicle, controls, road, schedule, initial_speed=args.speed)
    x = np.asarray(result.states)
    lat_acc = np.gradient(x[:, VY], np.asarray(result.time)) + x[:, VX] * x[:, YAW_RATE]
    target = 1.5 * road.lane_width
    summary = {
        "duration_s": float(result.time[-1]),
        "final_lateral_error_m": float(x[-1, PY] - target),
        "final_heading_deg": float(np.degrees(x[-1, PSI])),
        "peak_lateral_accel_mps2": float(np.max(np.abs(lat_acc))),
        "quintic_peak_lateral_accel_mps2": float(QUINTIC_PEAK_ACCEL * road.lane_width / args.change**2),
        "peak_roll_deg": float(np.degrees(np.max(np.abs(x[:, ROLL])))),
        "finite": bool(np.all(np.isfinite(x))),
    }
    path = plot_drive(result, road, args.out)
    summary["figure"] = str(path)
    print(json.dumps(summary, indent=2))
    return 0 if summary["finite"] else 1


def _simulate(args) -> int:
    from hybrid.sim.drivers import DEFAULT_POPULATION, OUT_OF_FAMILY_POPULATION, population_table
    from hybrid.sim.generate import ProcessFailed, generate_dataset, session_plan
    from hybrid.sim.processes import SINGLE_PROCESS

    processes = getattr(args, "processes", None) or SINGLE_PROCESS
    populations = {
        "default": DEFAULT_POPULATION,
        "out-of-family": OUT_OF_FAMILY_POPULATION,
        "all": DEFAULT_POPULATION + OUT_OF_FAMILY_POPULATION,
    }
    drivers = populations[args.population]
    if args.drivers is not None:
        if args.drivers > len(drivers):
            print(f"hybrid-intent: error: --drivers {args.drivers} exceeds the {len(drivers)} drivers of the "
                  f"{args.population!r} population", file=sys.stderr)
            return 2
        drivers = drivers[: args.drivers]
    chunk_episodes = args.chunk_episodes
    if args.highd_export is not None:
        from hybrid.sim.highd_corpus import check_corpus_folder, corpus_plan, episodes_per_recording

        if (message := _check_output_folder("--highd-export", args.highd_export)) is not None:
            return _fail(message)
        try:
            check_corpus_folder(args.highd_export, args.recordings)
        except ValueError as err:
            return _fail(f"--highd-export: {err}")
        plan = corpus_plan(args.recordings, args.recording_minutes, args.episode_seconds, len(drivers))
        chunk_episodes = episodes_per_recording(args.recording_minutes, args.episode_seconds)
    else:
        plan = session_plan(len(drivers), args.sessions, args.hours / args.sessions, args.episode_seconds)
    from hybrid.sim.config import SimulatorConfig
    from hybrid.sim.scenarios import ScenarioConfig

    config = SimulatorConfig(scenario=ScenarioConfig(duration=args.episode_seconds))
    first = processes.is_first
    if first:
        print(population_table(drivers))
    try:
        summary = generate_dataset(args.out, args.seed, plan, drivers, config, episodes_per_chunk=chunk_episodes,
                                   resume=not args.restart_forbidden, progress=first and not args.no_progress,
                                   per_device_batch=args.per_device_batch, processes=processes)
        recordings = None
        if args.highd_export is not None:
            from hybrid.sim.highd_corpus import write_corpus

            recordings = write_corpus(args.out, args.highd_export, processes=processes,
                                      progress=first and not args.no_progress)
    except (FileExistsError, ValueError) as err:
        print(f"hybrid-intent: error: {err}", file=sys.stderr)
        return 2
    except ProcessFailed as err:
        print(f"hybrid-intent: error: {err}", file=sys.stderr)
        return 1
    where = f"on {summary['devices']} device(s)"
    if processes.count > 1:
        where += f" in each of {processes.count} processes"
    if not first:
        print(f"process {processes.index} of {processes.count}: done in {summary['seconds']:.1f} s {where}; "
              "process 0 prints the run's summary")
        return 0
    names = [d.name for d in drivers]
    lines = [
        f"{summary['episodes']} episodes, {summary['hours']:.2f} h at {1 / config.dt:g} Hz in {args.out} "
        f"({summary['seconds']:.1f} s {where}, {summary['chunks_resumed']} chunks resumed)",
        f"lane changes: {summary['lane_changes']}; episodes with a collision: {summary['episodes_with_collision']} "
        f"(collision-free {100 * summary['collision_free_fraction']:.2f} %); off the road: "
        f"{summary['episodes_off_road']}",
    ]
    for d, row in summary["per_driver"].items():
        lines.append(f"  driver {d} ({names[int(d)]}): {row['episodes']} episodes, {row['lane_changes']} lane "
                     f"changes, {row['collisions']} collisions")
    if recordings is not None:
        lines.append(f"highD corpus: {recordings} recordings of {chunk_episodes} x {args.episode_seconds:g} s at "
                     f"25 Hz, 2 x 3 lanes, in {args.highd_export}")
    print("\n".join(lines))
    if args.table:
        from hybrid.data.dataset_io import load_dataset
        from hybrid.study.table_one import study_table

        table, per_driver, _ = study_table(load_dataset(args.out))
        print("Table I (mean and SD of the per-driver means):")
        print(table.to_string())
        print(per_driver.to_string())
    return 0


def _fail(message) -> int:
    print(f"hybrid-intent: error: {message}", file=sys.stderr)
    return 2


def _read_recorded(args, highd=None, ngsim=None, recordings=None):
    """``(dataset, source)`` read from ``highd`` or ``ngsim`` with ``args``' import options; raises ``ValueError``
    (or ``FileNotFoundError``) with the message to print."""
    from hybrid.data.recorded.highd import FrameRateError, read_highd
    from hybrid.data.recorded.highd_format import HIGHD_FRAME_RATE

    try:
        if highd is not None:
            dataset = read_highd(highd, recordings, driving_direction=args.direction,
                                 expected_frame_rate=None if args.any_frame_rate else HIGHD_FRAME_RATE)
            source = {"format": "highD", "path": str(highd), "recordings": recordings,
                      "driving_direction": args.direction}
        else:
            from hybrid.data.recorded.ngsim import read_ngsim

            dataset = read_ngsim(ngsim if len(ngsim) > 1 else ngsim[0], location=args.location)
            source = {"format": "NGSIM", "paths": [str(p) for p in ngsim], "location": args.location}
    except FrameRateError as err:
        raise ValueError(f"{err} (on the command line: --any-frame-rate)") from None
    if dataset.n_episodes == 0:
        raise ValueError(f"{source.get('path') or source.get('paths')}: the recording holds no episode long enough "
                         "to use (see its import summary)")
    return dataset, source


def _check_recorded_args(args) -> str | None:
    if args.ngsim is not None and (args.recordings is not None or args.direction is not None):
        return "--recordings and --direction select highD recordings; NGSIM takes --location"
    return None


def _print_evaluation(summary: dict, out) -> None:
    ev = summary["evaluation"]
    mean = ev["mean_anticipation_time"]
    rate = ev["false_alarms_per_hour"]
    print(f"lane changes: {ev['n_lane_changes']}, detected {ev['n_detected']}, mean anticipation "
          f"{'n/a' if mean is None else f'{mean:.2f} s'}, false alarms {ev['false_alarms']} "
          f"({'n/a' if rate is None else f'{rate:.2f}'} per hour of lane keeping)")
    print(f"wrote {out} (summary: {summary['files']['summary']})")


def _fit_recorded(args) -> int:
    if (message := _check_recorded_args(args)) is not None:
        return _fail(message)
    if args.test is not None and args.ngsim is None and len(args.test) > 1:
        return _fail("--test takes one highD path (a folder, a recording's file or its prefix) with --highd")
    if args.test is None and args.test_recordings is not None:
        return _fail("--test-recordings selects recordings of --test")
    if args.emission == "switching" and args.likelihood_temperature not in (None, 1.0):
        return _fail("--likelihood-temperature: the switching emission takes none (it must be 1); its innovation "
                     "temperature is a diagnostic of the fit")
    if args.devices is not None:  # before JAX computes anything
        from hybrid.sim.devices import use_host_devices

        use_host_devices(args.devices)
    out = args.out
    try:
        dataset, source = _read_recorded(args, args.highd, args.ngsim, args.recordings)
        test = None
        if args.test is not None:
            highd_test = args.test[0] if args.highd is not None else None
            test, test_source = _read_recorded(args, highd_test, args.test if args.ngsim is not None else None,
                                               args.test_recordings)
    except (FileNotFoundError, ValueError) as err:
        return _fail(err)
    except OSError as err:
        return _fail(_os_error(err))
    import jax

    from hybrid.study.apply import model_for, report_posterior
    from hybrid.study.recorded_fit import fit_recorded

    group = args.processes
    devices = jax.devices() if len(jax.devices()) > 1 else None  # every device of every process
    if group.is_first:
        print(f"read {dataset!r}")
    try:
        model, report = fit_recorded(dataset, args.objective, args.window, args.max_windows, args.steps,
                                     args.batch_size, args.polish_steps, args.seed, args.emission, devices=devices,
                                     min_change_speed=args.min_change_speed, duration_phases=args.duration_phases,
                                     label_delay=args.label_delay)
    except ValueError as err:
        return _fail(err)
    if not group.is_first:
        print(f"process {group.index} of {group.count}: fitted over {len(jax.devices())} devices; process 0 writes "
              f"{out}")
        return 0
    print(f"fitted ({report.objective}) on {report.n_frames} frames ({100 * report.share_of_frames:.1f} %, "
          f"{report.sampler}) in {report.n_windows} windows of {report.window_frames} frames, "
          f"{report.n_lane_changes} of {report.n_lane_changes_total} lane changes, in {report.seconds:.1f} s, final "
          f"loss {report.final_loss:.3f}, " + (f"over {len(devices)} devices, " if devices else "") + (
              f"innovation temperature {model.innovation_temperature:.3g}" if model.innovation_temperature
              is not None else f"likelihood temperature {model.likelihood_temperature:.3g}"))
    options = dict(fit_report=report, likelihood_temperature=args.likelihood_temperature,
                   min_alert_duration=args.min_alert_duration, max_figures=args.max_figures,
                   posterior_format=args.posterior_format)
    if test is None:
        summary = report_posterior(model, dataset, out, save_model=True, evaluated_on="training", source=source,
                                   **options)
    else:
        print(f"test {test!r}")
        out.mkdir(parents=True, exist_ok=True)
        model_path = model.save(out / "model.npz")
        on_test = model_for(model, test)
        training = {"episodes": dataset.n_episodes, "frames": dataset.n_frames, "source": source}
        summary = report_posterior(on_test, test, out, model_path=model_path, evaluated_on="test",
                                   training=training, source=test_source, **options)
    _print_evaluation(summary, out)
    return 0


def _apply(args) -> int:
    if (message := _check_recorded_args(args)) is not None:
        return _fail(message)
    from hybrid.data.recorded.highd_format import HIGHD_FRAME_RATE, recording_files
    from hybrid.study.apply import apply_model, apply_recordings, barrier, load_model

    out = args.out
    group = args.processes
    try:
        model_path = args.model / "model.npz" if args.model.is_dir() else args.model
        model = load_model(model_path)
        model.checked_temperature(args.likelihood_temperature)
        several = args.highd is not None and len(recording_files(args.highd, args.recordings)) > 1
        if several:
            source = {"format": "highD", "path": str(args.highd), "recordings": args.recordings,
                      "driving_direction": args.direction}
            run = apply_recordings(model, args.highd, out, recordings=args.recordings,
                                   driving_direction=args.direction,
                                   expected_frame_rate=None if args.any_frame_rate else HIGHD_FRAME_RATE,
                                   likelihood_temperature=args.likelihood_temperature,
                                   min_alert_duration=args.min_alert_duration, max_figures=args.max_figures,
                                   posterior_format=args.posterior_format, source=source, model_path=model_path,
                                   processes=group, progress=not args.no_progress)
        elif group.is_first:
            dataset, source = _read_recorded(args, args.highd, args.ngsim, args.recordings)
    except (FileNotFoundError, ValueError) as err:
        return _fail(err)
    except OSError as err:
        return _fail(_os_error(err))
    if not several:  # one recording: process 0 applies it, the others wait for it
        if group.is_first:
            print(f"read {dataset!r}")
            summary = apply_model(model, dataset, out, likelihood_temperature=args.likelihood_temperature,
                                  min_alert_duration=args.min_alert_duration, max_figures=args.max_figures,
                                  posterior_format=args.posterior_format, source=source, model_path=model_path)
            _print_evaluation(summary, out)
        barrier(group, "hybrid-intent apply: one recording")
        if not group.is_first:
            print(f"process {group.index} of {group.count}: one recording, which process 0 applied")
        return 0
    where = f"process {group.index} of {group.count}: " if group.count > 1 else ""
    print(f"{where}computed {len(run.computed)} recording(s), {len(run.resumed)} already written (resumed)")
    if run.summary is not None:
        _print_evaluation(run.summary, out)
    for failure in run.failed:
        hint = " (on the command line: --any-frame-rate)" if failure["kind"] == "FrameRateError" else ""
        print(f"hybrid-intent: error: recording {failure['recording']} ({failure['file']}) failed: "
              f"{failure['error']}{hint}", file=sys.stderr)
    if run.failed:
        print(f"hybrid-intent: error: {len(run.failed)} recording(s) failed, named above and in "
              f"{out / 'summary.md'}; the others are written: run the command again to retry the failed ones",
              file=sys.stderr)
        return 1
    return 0


def _reproduce(args) -> int:
    import time

    from hybrid.data.dataset_io import load_dataset
    from hybrid.study.protocol import PAPER_SCALE, QUICK_SCALE
    from hybrid.study.report import write_study
    from hybrid.study.run import STAGES_FOLDER, StageMismatchError, run_study

    scale = QUICK_SCALE if args.quick else PAPER_SCALE
    try:
        data = load_dataset(args.data) if args.data is not None else None
        oof = load_dataset(args.out_of_family_data) if args.out_of_family_data is not None else None
    except (FileNotFoundError, ValueError) as err:
        return _fail(err)
    except OSError as err:
        return _fail(_os_error(err))

    def note(text: str) -> None:
        print(f"hybrid-intent: reproduce: {text}", file=sys.stderr)

    try:
        start = time.perf_counter()
        result = run_study(scale, seed=args.seed, data=data, out_of_family_data=oof, progress=not args.no_progress,
                           out=args.out, resume=not args.restart, notes=note)
    except StageMismatchError as err:
        return _fail(f"--out {_shown(args.out)} holds the checkpoints of a stopped run with other settings "
                     f"({'; '.join(err.differences)}): run it with that run's options to resume it, add --restart "
                     "to discard them and start over, or choose another --out")
    except ValueError as err:
        return _fail(err)
    except (KeyboardInterrupt, _Signalled):
        stages = args.out / STAGES_FOLDER
        if stages.is_dir() and any(stages.glob("*.json")):
            note(f"the stages that ended are kept in {_shown(stages)}; the same command resumes from them")
        raise
    written = write_study(result, args.out)
    headline = result.tables["headline"].set_index("model")
    summary = {
        "scale": scale.name,
        "seconds": round(time.perf_counter() - start, 1),
        "files": len(written),
        "report": str(args.out / "report.md"),
        "reused_stages": result.reused_stages,
        "balanced_accuracy_vs_label": headline["balanced_accuracy_vs_label"].round(4).to_dict(),
        "targets_met": int(result.tables["targets"]["met"].sum()),
        "targets": len(result.tables["targets"]),
    }
    print(json.dumps(summary, indent=2))
    return 0


class _HelpFormatter(argparse.HelpFormatter):
    """Help that ends each option's line with its default, unless the line already says it or there is none to
    show (no default, an on/off flag)."""

    def _get_help_string(self, action):
        text = action.help or ""
        if (not action.option_strings or any(action.default is v for v in (None, False, True, argparse.SUPPRESS))
                or "default" in text.lower()):
            return text
        return f"{text} (default: %(default)s)"


class _CommandParser(argparse.ArgumentParser):
    """A subcommand's parser: no abbreviated options, and an unknown option is reported with this command's
    usage (argparse leaves it to the top-level parser, whose usage does not show the command's options)."""

    def __init__(self, *args, **kwargs):
        kwargs.setdefault("allow_abbrev", False)
        kwargs.setdefault("formatter_class", _HelpFormatter)
        super().__init__(*args, **kwargs)

    def parse_known_args(self, args=None, namespace=None):
        namespace, extras = super().parse_known_args(args, namespace)
        if extras:
            message = f"unrecognized arguments: {' '.join(extras)}"
            known = [s for action in self._actions for s in action.option_strings if s.startswith("--")]
            unknown = [e.split("=", 1)[0] for e in extras if e.startswith("--")]
            close = [m for e in unknown
                     for m in ([k for k in known if k.startswith(e)][:1]
                               or difflib.get_close_matches(e, known, n=1, cutoff=0.8))]
            if close:
                message += f" (did you mean {', '.join(dict.fromkeys(close))}?)"
            self.error(message)
        return namespace, extras


def build_parser() -> argparse.ArgumentParser:
    """The ``hybrid-intent`` parser: one subcommand per command, each with its ``run`` function.

    No option may be abbreviated (``--driver`` is an error, not ``--drivers``); an unknown option is reported
    with its command's usage; ``--help`` shows each option's default.
    """
    parser = argparse.ArgumentParser(
        prog="hybrid-intent",
        description="Hybrid-system models of driver intent: simulate, fit, estimate.",
        allow_abbrev=False,
    )
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_CommandParser)
    _add_drive(sub)
    _add_simulate(sub)
    _add_fit_recorded(sub)
    _add_apply(sub)
    _add_reproduce(sub)
    return parser


def _add_drive(sub) -> None:
    """``drive``: the closed-loop drive and its figure."""
    drive = sub.add_parser(
        "drive",
        help="closed-loop drive KEEP -> PREPARE -> CHANGE -> KEEP; writes a PNG of the motion",
        description="Simulate the ego car following a slowing lead car, preparing, changing to the "
        "left lane and settling, and plot lateral position, heading, roll, steering and speed.",
    )
    drive.add_argument("--out", type=Path, default=Path("results/drive.png"), help="PNG to write")
    drive.add_argument("--speed", type=_positive(float), default=17.0, help="initial and desired speed [m/s]")
    drive.add_argument("--lane-width", type=_positive(float), default=3.7, help="lane width [m]")
    drive.add_argument("--keep", type=_positive(float), default=4.0, help="first KEEP phase [s]")
    drive.add_argument("--prepare", type=_positive(float), default=2.0, help="PREPARE phase [s]")
    drive.add_argument("--change", type=_positive(float), default=4.0, help="lane-change duration [s]")
    drive.add_argument("--settle", type=_positive(float), default=6.0, help="final KEEP phase [s]")
    drive.set_defaults(run=_drive)


def _add_simulate(sub) -> None:
    """``simulate``: a synthetic driver dataset on disk."""
    simulate = sub.add_parser(
        "simulate",
        help="simulate a synthetic driver dataset (Parquet chunks + manifest) with a progress bar",
        description="Drive a population of synthetic drivers through sampled scenarios, two sessions each as in "
        "the study, and stream the data to a folder of Parquet chunks; an interrupted run resumes.",
    )
    simulate.add_argument("--out", type=Path, default=Path("data/synthetic"), help="dataset folder")
    simulate.add_argument("--population", choices=("default", "out-of-family", "all"), default="default",
                          help="which drivers: the five logistic drivers, the rule drivers, or both")
    simulate.add_argument("--drivers", type=_positive(int), default=None, help="use the first N drivers")
    simulate.add_argument("--hours", type=_positive(float), default=2.0, help="hours per driver (all sessions)")
    simulate.add_argument("--sessions", type=_positive(int), default=2, help="sessions per driver")
    simulate.add_argument("--episode-seconds", type=_positive(float), default=60.0, help="episode length [s]")
    simulate.add_argument("--seed", type=int, default=0, help="seed of the whole run")
    simulate.add_argument("--chunk-episodes", type=_positive(int), default=256, help="episodes per Parquet chunk")
    simulate.add_argument("--devices", type=_positive(int), default=None,
                          help="CPU devices to shard episodes over (default: one per core)")
    simulate.add_argument("--per-device-batch", type=_positive(int), default=None,
                          help="episodes each device simulates per call (default: 128 on a CPU, more on a GPU or "
                               "TPU, by its memory)")
    simulate.add_argument("--no-resume", dest="restart_forbidden", action="store_true",
                          help="fail instead of resuming when --out already holds chunks")
    simulate.add_argument("--table", action="store_true", help="print the study's Table I of the data")
    simulate.add_argument("--no-progress", action="store_true", help="no progress bar")
    corpus = simulate.add_argument_group(
        "a synthetic corpus shaped like highD", "with --highd-export, the plan is the corpus's (--hours, "
        "--sessions and --chunk-episodes do not apply): --recordings recordings of --recording-minutes, one driver "
        "each, simulated into --out (one chunk per recording) and written to the export folder at 25 Hz on a road "
        "of 2 x 3 lanes in highD's format (hybrid.sim.highd_corpus)")
    corpus.add_argument("--highd-export", type=Path, default=None, metavar="DIR",
                        help="write the highD-format corpus into DIR")
    corpus.add_argument("--recordings", type=_positive(int), default=60, metavar="N", help="recordings of the corpus")
    corpus.add_argument("--recording-minutes", type=_positive(float), default=17.0, metavar="MIN",
                        help="length of each recording [min]")
    _add_process_options(simulate)
    simulate.set_defaults(run=_simulate)


def _add_process_options(parser) -> None:
    """The options that run a command as one of several processes (``hybrid.sim.processes``)."""
    group = parser.add_argument_group(
        "several processes", "run the same command in N processes, on one machine or several; process 0's "
        "machine hosts the coordinator. Each option left out is read from JAX_COORDINATOR_ADDRESS, "
        "JAX_NUM_PROCESSES, JAX_PROCESS_ID; none given: one process")
    group.add_argument("--coordinator", default=None, metavar="HOST:PORT",
                       help="address of the coordinator, the same in every process")
    group.add_argument("--num-processes", type=_positive(int), default=None, metavar="N",
                       help="how many processes run the command")
    group.add_argument("--process-id", type=int, default=None, metavar="I", help="this process, 0 .. N-1")


def _start_processes(args):
    """Join the command's process group (a single process unless options or environment say otherwise)."""
    from hybrid.sim.processes import SINGLE_PROCESS, start_processes

    if not hasattr(args, "coordinator"):
        return SINGLE_PROCESS
    return start_processes(args.coordinator, args.num_processes, args.process_id)


def _add_recorded_source(parser) -> None:
    """The import options of ``fit-recorded`` and ``apply``."""
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--highd", type=Path, help="highD folder, one of a recording's files, or its prefix")
    source.add_argument("--ngsim", type=Path, nargs="+", help="NGSIM trajectory file(s) or folder")
    parser.add_argument("--recordings", type=int, nargs="+", default=None,
                        help="highD: recording numbers to read from a folder (default all)")
    parser.add_argument("--direction", type=int, choices=(1, 2), default=None,
                        help="highD: drivingDirection to read (1 upper, 2 lower; default both)")
    parser.add_argument("--any-frame-rate", action="store_true",
                        help="highD: accept a frameRate other than 25 Hz (e.g. an exported simulated dataset)")
    parser.add_argument("--location", default=None, help="NGSIM: us-101 or i-80")


def _add_posterior_report(parser) -> None:
    """The posterior and report options of ``fit-recorded`` and ``apply``."""
    parser.add_argument("--likelihood-temperature", type=_positive(float), default=None,
                        help="divide each step's dynamics log likelihood by this in the posterior (default: the "
                             "temperature fitted from the training residuals; 1: steps counted as independent; "
                             "larger trusts the motion less against the guard)")
    parser.add_argument("--min-alert-duration", type=_non_negative, default=0.2,
                        help="shortest alert [s]: shorter runs of a mode other than KEEP read as KEEP (0: none)")
    parser.add_argument("--max-figures", type=int, default=12, help="most posterior-trace figures written")
    parser.add_argument("--posterior-format", choices=("parquet", "csv"), default="parquet",
                        help="file format of the per-frame posterior")


def _non_negative(text):
    try:
        value = float(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from err
    if not (value >= 0 and math.isfinite(value)):
        raise argparse.ArgumentTypeError(f"expected a finite value >= 0, got {text!r}")
    return value


def _add_fit_recorded(sub) -> None:
    """``fit-recorded``: a model fitted to a highD or NGSIM recording, and its files."""
    recorded = sub.add_parser(
        "fit-recorded",
        help="import a highD or NGSIM recording, fit a hybrid model, write posteriors, figures and a summary",
        description="Import recorded traffic, fit a HybridModel on every frame of it (supervised on the recorded "
        "KEEP/CHANGE labels by default, or latent), and write to --out: model.npz, the per-frame posterior, "
        "lane_changes.csv, operating_curve.csv, posterior traces around lane changes (figures/), anticipation.png, "
        "summary.json and summary.md; with --test, of other recordings than the ones fitted on. Several "
        "processes (--coordinator, --num-processes, --process-id) fit as one, data-parallel over every device of "
        "every process: each reads the same recordings and process 0 writes --out.",
    )
    _add_recorded_source(recorded)
    recorded.add_argument("--test", type=Path, nargs="+", default=None,
                          help="recordings to report on (same format as --highd / --ngsim) instead of the ones "
                               "fitted on")
    recorded.add_argument("--test-recordings", type=int, nargs="+", default=None,
                          help="highD: recording numbers to read from the --test folder (default all)")
    recorded.add_argument("--objective", choices=("supervised", "latent"), default="supervised",
                          help="supervised on the recorded labels (KEEP -> CHANGE allowed), or latent (modes "
                          "summed out, PREPARE before CHANGE)")
    recorded.add_argument("--emission", choices=("one_step", "switching"), default="one_step",
                          help="how the motion is scored: one_step (each step's residual, with a fitted likelihood "
                          "temperature) or switching (lateral motion as a latent state seen through noise: IMM "
                          "filter, Kim's smoother, no temperature)")
    recorded.add_argument("--min-change-speed", type=_non_negative, default=5.0,
                          help="ego speed [m/s] below which the model knows no lateral intent: a parked, crawling "
                               "or stop-and-go car keeps its lane (no PREPARE or CHANGE starts, one under way ends); "
                               "0: no such gate (default 5, i.e. 18 km/h)")
    recorded.add_argument("--duration-phases", type=_positive(int), default=1,
                          help="phases per mode (one_step emission): 1 (default), geometric mode durations; 3, each "
                               "mode a chain of phases, so that stays have a typical length and rarely end at once")
    recorded.add_argument("--label-delay", type=_non_negative, default=0.0,
                          help="seconds the labels lag the manoeuvres they name (an annotator's or a button's "
                               "delay): the fit takes them that much earlier (default 0: as they are)")
    recorded.add_argument("--window", type=_positive(float), default=8.0, help="fitting window [s]")
    recorded.add_argument("--max-windows", type=_positive(int), default=None,
                          help="fit on a balanced sample of this many windows (default: windows tiling every frame)")
    recorded.add_argument("--steps", type=_positive(int), default=200, help="Adam steps")
    recorded.add_argument("--polish-steps", type=int, default=20, help="L-BFGS iterations after Adam (0: none)")
    recorded.add_argument("--batch-size", type=_positive(int), default=16, help="windows per Adam step")
    recorded.add_argument("--seed", type=int, default=0, help="seed of the windows and minibatches")
    recorded.add_argument("--devices", type=_positive(int), default=None,
                          help="CPU devices of this process to fit over, data-parallel along the windows (default: "
                               "JAX's devices, one on a CPU); with several processes the fit spans every device of "
                               "every process")
    _add_posterior_report(recorded)
    recorded.add_argument("--out", type=Path, default=Path("results/fit-recorded"), help="output folder")
    _add_process_options(recorded)
    recorded.set_defaults(run=_fit_recorded)


def _add_apply(sub) -> None:
    """``apply``: a fitted model's posterior on other recordings, without fitting."""
    apply = sub.add_parser(
        "apply",
        help="apply a fitted model (fit-recorded's model.npz) to highD or NGSIM recordings, without fitting",
        description="Import recorded traffic, compute a fitted HybridModel's mode posterior on every frame and "
        "write to --out: the per-frame posterior, lane_changes.csv, operating_curve.csv, posterior traces around "
        "lane changes (figures/), anticipation.png, summary.json and summary.md. With several highD recordings "
        "(a folder, or --recordings), one recording at a time: posterior/ holds one chunk per recording and a "
        "manifest, a run again resumes, several processes share the recordings, and a recording that fails is "
        "named and the exit code is 1.",
    )
    apply.add_argument("--model", type=Path, required=True, help="model.npz (or the folder holding it)")
    _add_recorded_source(apply)
    _add_posterior_report(apply)
    apply.add_argument("--out", type=Path, default=Path("results/apply"), help="output folder")
    apply.add_argument("--no-progress", action="store_true", help="no progress bar over the recordings")
    _add_process_options(apply)
    apply.set_defaults(run=_apply)


def _add_reproduce(sub) -> None:
    """``reproduce``: the whole study on synthetic drivers."""
    reproduce = sub.add_parser(
        "reproduce",
        help="the whole study on synthetic drivers: data, baselines, hybrid model, every table and figure",
        description="Simulate the study's five drivers (two sessions each) and the out-of-family drivers, fit "
        "SVM, RF and LR (cross-validated on the training session), the guard classifier and the hybrid posterior "
        "per driver, and write every table (Markdown, CSV), figure (PNG), results.json and report.md. Each "
        "stage's tables and figures are written as it ends, with a checkpoint under OUT/stages; run again, a "
        "stopped run resumes from the stages that ended (the checkpoints go once report.md is written).",
    )
    reproduce.add_argument("--out", type=Path, default=Path("results"), help="folder to write")
    reproduce.add_argument("--quick", action="store_true",
                           help="a small scale (3 min per session) that takes 6 to 11 min on 2 cores, quiet to busy "
                           "(the paper's scale: 23 to 40)")
    reproduce.add_argument("--restart", action="store_true",
                           help="discard the checkpoints of a stopped run in --out and start over (without it, a "
                           "run resumes from them, and refuses those of a run with other options)")
    reproduce.add_argument("--seed", type=int, default=0, help="seed of the simulation and the fits")
    reproduce.add_argument("--data", type=Path, default=None,
                           help="a dataset folder (hybrid-intent simulate) to use instead of simulating")
    reproduce.add_argument("--out-of-family-data", type=Path, default=None,
                           help="a dataset folder of out-of-family drivers to use instead of simulating")
    reproduce.add_argument("--no-progress", action="store_true", help="no progress bar")
    reproduce.add_argument("--devices", type=_positive(int), default=None,
                           help="CPU devices to shard the simulation over (default: one per core)")
    reproduce.set_defaults(run=_reproduce)


def enable_compilation_cache() -> None:
    """Keep compiled XLA programs on disk between runs (``HYBRID_INTENT_JAX_CACHE``; ``off`` disables it).

    The default folder is ``~/.cache/hybrid-intent/jax``; a second run of a command skips most compilation.
    """
    where = os.environ.get("HYBRID_INTENT_JAX_CACHE", str(Path.home() / ".cache" / "hybrid-intent" / "jax"))
    if where.lower() in ("", "0", "off", "none"):
        return
    import jax

    jax.config.update("jax_compilation_cache_dir", where)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.2)


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``hybrid-intent`` console command."""
    args = build_parser().parse_args(argv)
    if args.command == "drive" and args.out.suffix.lower() != ".png":
        return _fail(f"--out must name a .png file, got {_shown(args.out)}")
    if (message := check_paths(args)) is not None:
        return _fail(message)
    if args.command in ("simulate", "reproduce"):
        from hybrid.sim.devices import use_host_devices

        use_host_devices(args.devices)
    try:
        args.processes = _start_processes(args)
    except ValueError as err:
        return _fail(err)
    enable_compilation_cache()
    with _StopOnSignal() as stop:
        try:
            return args.run(args)
        except OSError as err:
            print(f"hybrid-intent: error: {args.command}: {_os_error(err)}", file=sys.stderr)
            return 1
        except (KeyboardInterrupt, _Signalled) as err:
            signum = err.signum if isinstance(err, _Signalled) else signal.SIGINT
        ended = stop.end_workers()
    again = "; run it again to resume" if args.command == "simulate" else ""
    workers = f", ended {ended} worker process(es)" if ended else ""
    print(f"hybrid-intent: {args.command} interrupted by {signal.Signals(signum).name}{workers}; files are written "
          f"whole or not at all{again}", file=sys.stderr)
    return 128 + signum


class _Signalled(BaseException):
    """SIGTERM, raised in the main thread as Ctrl-C raises ``KeyboardInterrupt``."""

    def __init__(self, signum: int):
        super().__init__(signum)
        self.signum = signum


class _StopOnSignal:
    """While a command runs, SIGTERM stops it as Ctrl-C does (an exception in the main thread, so that ``finally``
    blocks run and half-written temporary files go); ``end_workers`` then ends the worker processes it started
    (the scikit-learn searches' joblib workers ...) with further signals ignored. The handlers are put back on
    exit. Outside the main thread (no signals there) it does nothing."""

    def __enter__(self):
        self._previous = {}
        if threading.current_thread() is threading.main_thread():
            self._previous[signal.SIGTERM] = signal.signal(signal.SIGTERM, self._raise)
        return self

    @staticmethod
    def _raise(signum, frame):
        raise _Signalled(signum)

    def end_workers(self, grace: float = 2.0) -> int:
        """Terminate (then kill, after ``grace`` seconds) every child process still running; returns how many."""
        import multiprocessing

        if self._previous:
            for signum in (signal.SIGINT, signal.SIGTERM):
                self._previous.setdefault(signum, signal.getsignal(signum))
                signal.signal(signum, signal.SIG_IGN)
        children = multiprocessing.active_children()
        for child in children:
            child.terminate()
        for child in children:
            child.join(grace)
            if child.is_alive() and child.pid is not None:
                # loky's worker processes (scikit-learn's searches) have no kill(): signal the pid itself
                with contextlib.suppress(ProcessLookupError):
                    os.kill(child.pid, signal.SIGKILL)
                child.join(grace)
        return len(children)

    def __exit__(self, *exc):
        for signum, handler in self._previous.items():
            signal.signal(signum, handler)
        return False


# The input options each command reads, and the output folders (with the subfolders it writes into) or files.
_INPUTS = {"fit-recorded": ("--highd", "--ngsim", "--test"), "apply": ("--model", "--highd", "--ngsim"),
           "reproduce": ("--data", "--out-of-family-data")}
_OUTPUT_FOLDERS = {"simulate": {"--out": ()}, "fit-recorded": {"--out": ("figures",)},
                   "apply": {"--out": ("figures",)}, "reproduce": {"--out": ("tables", "figures", "stages")}}
_OUTPUT_FILES = {"drive": ("--out",)}


def check_paths(args) -> str | None:
    """The error message when an input path of ``args`` cannot be looked up or an output cannot be written
    (an existing file where a folder goes, a folder that cannot be made or written into, a name too long for the
    file system); None when all can. Runs before any computation, so a bad ``--out`` costs no work."""
    if (message := _check_input_paths(args, _INPUTS.get(args.command, ()))) is not None:
        return message
    for option, subfolders in _OUTPUT_FOLDERS.get(args.command, {}).items():
        if (message := _check_output_folder(option, _arg(args, option), subfolders)) is not None:
            return message
    for option in _OUTPUT_FILES.get(args.command, ()):
        if (message := _check_output_file(option, _arg(args, option))) is not None:
            return message
    return None


def _arg(args, option: str):
    return getattr(args, option.lstrip("-").replace("-", "_"))


if __name__ == "__main__":
    sys.exit(main())
