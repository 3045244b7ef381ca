"""Command line: ``hybrid-intent <command>`` (also ``python -m hybrid``)."""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path


def _positive(kind):
    def parse(text):
        try:
            value = kind(text)
        except ValueError as err:
            raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from err
        if not value > 0:
            raise argparse.ArgumentTypeError(f"expected a value > 0, got {text!r}")
        return value

    return parse


def _drive(args) -> int:
    import numpy as np

    from dynamics.controllers import default_controller_params
    from dynamics.lane_change import QUINTIC_PEAK_ACCEL
    from dynamics.params import VehicleParams
    from dynamics.road import Road
    from dynamics.state import PSI, PY, ROLL, VX, VY, YAW_RATE

    from .plots import plot_drive
    from .scheduled_drive import ModeSchedule, scheduled_drive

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
    if args.devices:
        flag = f"--xla_force_host_platform_device_count={args.devices}"
        os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + flag).strip()
    from .drivers import DEFAULT_POPULATION, OUT_OF_FAMILY_POPULATION, population_table
    from .generate import generate_dataset, session_plan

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
    plan = session_plan(len(drivers), args.sessions, args.hours / args.sessions, args.episode_seconds)
    from .scenarios import ScenarioConfig
    from .simulator import SimulatorConfig

    config = SimulatorConfig(scenario=ScenarioConfig(duration=args.episode_seconds))
    print(population_table(drivers))
    try:
        summary = generate_dataset(args.out, args.seed, plan, drivers, config,
                                   episodes_per_chunk=args.chunk_episodes, resume=not args.restart_forbidden)
    except (FileExistsError, ValueError) as err:
        print(f"hybrid-intent: error: {err}", file=sys.stderr)
        return 2
    names = [d.name for d in drivers]
    lines = [
        f"{summary['episodes']} episodes, {summary['hours']:.2f} h at {1 / config.dt:g} Hz in {args.out} "
        f"({summary['seconds']:.1f} s, {summary['chunks_resumed']} chunks resumed)",
        f"lane changes: {summary['lane_changes']}; episodes with a collision: {summary['episodes_with_collision']} "
        f"(collision-free {100 * summary['collision_free_fraction']:.2f} %); off the road: "
        f"{summary['episodes_off_road']}",
    ]
    for d, row in summary["per_driver"].items():
        lines.append(f"  driver {d} ({names[int(d)]}): {row['episodes']} episodes, {row['lane_changes']} lane "
                     f"changes, {row['collisions']} collisions")
    print("\n".join(lines))
    if args.table:
        from .dataset_io import load_dataset
        from .timing_table import study_table

        table, per_driver, _ = study_table(load_dataset(args.out))
        print("Table I (mean and SD of the per-driver means):")
        print(table.to_string())
        print(per_driver.to_string())
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="hybrid-intent",
        description="Hybrid-system models of driver intent: simulate, fit, estimate.",
    )
    sub = parser.add_subparsers(dest="command", required=True)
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
                          help="host devices to shard episodes over on a CPU (default: what JAX finds)")
    simulate.add_argument("--no-resume", dest="restart_forbidden", action="store_true",
                          help="fail instead of resuming when --out already holds chunks")
    simulate.add_argument("--table", action="store_true", help="print the study's Table I of the data")
    simulate.set_defaults(run=_simulate)
    return parser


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
    enable_compilation_cache()
    if args.command == "drive" and args.out.suffix.lower() != ".png":
        print(
            f"hybrid-intent: error: --out must name a .png file, got {str(args.out)!r}",
            file=sys.stderr,
        )
        return 2
    return args.run(args)


if __name__ == "__main__":
    sys.exit(main())
