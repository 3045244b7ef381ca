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
    if args.out.suffix.lower() != ".png":
        print(
            f"hybrid-intent: error: --out must name a .png file, got {str(args.out)!r}",
            file=sys.stderr,
        )
        return 2
    return args.run(args)


if __name__ == "__main__":
    sys.exit(main())
