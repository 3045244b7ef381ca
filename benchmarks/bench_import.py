"""Benchmark of the highD importer plus features on a recording of realistic size [target < 10 s].

A synthetic highD recording (20 min at 25 Hz, 2 x 3 lanes over 420 m, about 10^6 rows of tracks.csv from a few
thousand vehicles, 15 % of them changing lanes, neighbour ids and headways consistent with the positions) is
written to a temporary folder in the highD format, values rounded to 2 decimals as in the dataset. A fresh
process then times ``hybrid.data.recorded.highd.read_highd`` and
``hybrid.data.inputs.dataset_features`` (all frames in chunks of 65536, one compile) and reports rows per
second and its peak resident memory (``ru_maxrss``). For scale:
``pandas.read_csv`` of tracks.csv alone with the pyarrow engine.

    python benchmarks/bench_import.py [--minutes 20] [--no-results]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
sys.path.insert(0, os.path.dirname(HERE))

from common import append_results, machine_description, markdown_table, time_call, write_json  # noqa: E402

from hybrid.data.recorded.highd_format import NEIGHBOUR_ID_COLUMNS  # noqa: E402
from hybrid.data.recorded.lanes import lane_of  # noqa: E402
from hybrid.data.recorded.neighbours import neighbours_from_positions  # noqa: E402

RATE = 25.0
ROAD_LENGTH = 420.0
UPPER = np.array([8.51, 12.59, 16.43, 20.26])
LOWER = np.array([24.38, 28.07, 31.73, 35.74])
LANE_SPEED = (23.0, 30.0, 36.0)  # right, middle, left lane [m/s]
HEADWAY = 2.6  # mean time between vehicles entering a lane [s]
CHANGE_SHARE, CHANGE_DURATION = 0.15, 5.0


def generate(folder: Path, minutes: float, seed: int = 0) -> dict:
    """Write ``01_tracks.csv``, ``01_tracksMeta.csv``, ``01_recordingMeta.csv``; return their sizes."""
    import pyarrow as pa
    import pyarrow.csv as pacsv

    rng = np.random.default_rng(seed)
    duration = minutes * 60.0
    n_frames = int(duration * RATE)
    boundaries = {1: UPPER - UPPER[0], 2: LOWER[-1] - LOWER[::-1]}
    entries = []
    for direction in (1, 2):
        for lane in range(3):
            t = np.cumsum(rng.exponential(HEADWAY, int(2 * duration / HEADWAY)))
            t = t[t < duration]
            entries += [(ti, direction, lane) for ti in t]
    entries.sort()
    n = len(entries)
    t0 = np.array([e[0] for e in entries])
    direction = np.array([e[1] for e in entries])
    lane0 = np.array([e[2] for e in entries])
    truck = (lane0 == 0) & (rng.random(n) < 0.4)
    speed = np.where(truck, 22.0, np.take(LANE_SPEED, lane0)) + rng.normal(0, 0.5, n)
    length = np.where(truck, rng.uniform(12, 16, n), rng.uniform(4.0, 5.0, n))
    width = np.where(truck, 2.5, rng.uniform(1.7, 2.0, n))
    first = np.ceil(t0 * RATE).astype(int) + 1
    last = np.minimum(first + np.floor(ROAD_LENGTH / speed * RATE).astype(int), n_frames)
    keep = last > first
    t0, direction, lane0, truck, speed, length, width, first, last = (
        a[keep] for a in (t0, direction, lane0, truck, speed, length, width, first, last))
    n = len(t0)
    track_id = np.arange(1, n + 1)
    count = last - first + 1
    offset = np.repeat(np.cumsum(count) - count, count)
    row_vehicle = np.repeat(np.arange(n), count)
    frame = np.repeat(first, count) + np.arange(count.sum()) - offset
    t = frame / RATE - np.repeat(t0, count)
    x_road = np.repeat(speed, count) * t
    # lane changes: a cosine lateral profile to an adjacent lane
    target = lane0 + np.where(lane0 == 2, -1, np.where(lane0 == 0, 1, rng.choice([-1, 1], n)))
    changes = (rng.random(n) < CHANGE_SHARE) & (count > (CHANGE_DURATION + 2) * RATE)
    start = rng.uniform(1.0, np.maximum(count / RATE - CHANGE_DURATION - 1.0, 1.0))
    centre = {d: 0.5 * (b[:-1] + b[1:]) for d, b in boundaries.items()}
    y_from = np.where(direction == 1, centre[1][lane0], centre[2][lane0])
    y_to = np.where(direction == 1, centre[1][np.clip(target, 0, 2)], centre[2][np.clip(target, 0, 2)])
    tau = np.clip((t - np.repeat(start, count)) / CHANGE_DURATION, 0.0, 1.0)
    moving = np.repeat(changes, count) & (tau > 0) & (tau < 1)
    delta = np.repeat(np.where(changes, y_to - y_from, 0.0), count)
    y_road = np.repeat(y_from, count) + delta * 0.5 * (1 - np.cos(np.pi * tau))
    vy_road = np.where(moving, delta * 0.5 * np.pi * np.sin(np.pi * tau) / CHANGE_DURATION, 0.0)
    vx_road = np.repeat(speed, count)
    row_direction = np.repeat(direction, count)
    lane = np.where(row_direction == 1, lane_of(y_road, boundaries[1]), lane_of(y_road, boundaries[2]))
    rows_length, rows_width = np.repeat(length, count), np.repeat(width, count)

    neighbours = neighbours_from_positions(frame * 2 + row_direction - 1, lane, x_road, rows_length, 3)
    ids = np.where(neighbours >= 0, track_id[row_vehicle][np.maximum(neighbours, 0)], 0)
    ahead = neighbours[:, 0]
    has = ahead >= 0
    safe = np.maximum(ahead, 0)
    dhw = np.where(has, x_road[safe] - 0.5 * rows_length[safe] - (x_road + 0.5 * rows_length), 0.0)
    closing = vx_road - vx_road[safe]
    thw = np.where(has, dhw / vx_road, 0.0)
    ttc = np.where(has & (closing > 0), dhw / np.where(closing > 0, closing, 1.0), 0.0)

    up = row_direction == 1
    x_img = np.where(up, ROAD_LENGTH - x_road, x_road) - 0.5 * rows_length
    y_img = np.where(up, y_road + UPPER[0], LOWER[-1] - y_road) - 0.5 * rows_width
    sign = np.where(up, -1.0, 1.0)
    lane_id = np.where(up, lane + 2, len(UPPER) + len(LOWER) - lane)
    r2 = np.round
    columns = {
        "frame": frame, "id": track_id[row_vehicle], "x": r2(x_img, 2), "y": r2(y_img, 2),
        "width": r2(rows_length, 2), "height": r2(rows_width, 2),
        "xVelocity": r2(sign * vx_road, 2), "yVelocity": r2(-sign * vy_road, 2),
        "xAcceleration": np.zeros(len(frame)), "yAcceleration": r2(-sign * np.gradient(vy_road) * RATE, 2),
        "frontSightDistance": r2(ROAD_LENGTH - x_road, 2), "backSightDistance": r2(x_road, 2),
        "dhw": r2(dhw, 2), "thw": r2(thw, 2), "ttc": r2(ttc, 2),
        "precedingXVelocity": r2(np.where(has, sign * vx_road[safe], 0.0), 2),
        **{name: ids[:, i] for i, name in enumerate(NEIGHBOUR_ID_COLUMNS)}, "laneId": lane_id,
    }
    pacsv.write_csv(pa.table(columns), folder / "01_tracks.csv")
    n_changes = np.zeros(n, int)
    np.add.at(n_changes, row_vehicle[1:][(lane[1:] != lane[:-1]) & (row_vehicle[1:] == row_vehicle[:-1])], 1)
    meta = {
        "id": track_id, "width": r2(length, 2), "height": r2(width, 2), "initialFrame": first, "finalFrame": last,
        "numFrames": count, "class": np.where(truck, "Truck", "Car"), "drivingDirection": direction,
        "traveledDistance": r2(speed * (count - 1) / RATE, 2), "minXVelocity": r2(speed, 2),
        "maxXVelocity": r2(speed, 2), "meanXVelocity": r2(speed, 2), "minDHW": np.full(n, -1.0),
        "minTHW": np.full(n, -1.0), "minTTC": np.full(n, -1.0), "numLaneChanges": n_changes,
    }
    pacsv.write_csv(pa.table(meta), folder / "01_tracksMeta.csv")
    recording = {
        "id": [1], "frameRate": [RATE], "locationId": [2], "speedLimit": [-1.0], "month": [9], "weekDay": ["Tue"],
        "startTime": ["08:38"], "duration": [duration], "totalDrivenDistance": [float(np.sum(speed * count / RATE))],
        "totalDrivenTime": [float(count.sum() / RATE)], "numVehicles": [n], "numCars": [int(np.sum(~truck))],
        "numTrucks": [int(np.sum(truck))], "upperLaneMarkings": [";".join(f"{v:.2f}" for v in UPPER)],
        "lowerLaneMarkings": [";".join(f"{v:.2f}" for v in LOWER)],
    }
    pacsv.write_csv(pa.table(recording), folder / "01_recordingMeta.csv")
    return {"rows": int(count.sum()), "vehicles": n, "lane_changes": int(n_changes.sum()),
            "tracks_csv_mib": (folder / "01_tracks.csv").stat().st_size / 2**20, "minutes": minutes}


def measure(folder: str, repeats: int) -> dict:
    """Run in a fresh process: import and features, timed, with the process's peak memory."""
    import resource

    import pandas as pd

    from hybrid.core.features import FeatureSpec
    from hybrid.data.inputs import dataset_features
    from hybrid.data.recorded.highd import read_highd

    def rss_mib():
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("VmRSS"):
                    return int(line.split()[1]) / 1024
        return float("nan")

    baseline = rss_mib()
    tracks = Path(folder) / "01_tracks.csv"
    read_s = time_call(lambda: pd.read_csv(tracks, engine="pyarrow"), repeats=repeats)
    t0 = time.perf_counter()
    ds = read_highd(folder)
    first_import_s = time.perf_counter() - t0
    import_s = time_call(lambda: read_highd(folder), repeats=repeats)
    t0 = time.perf_counter()
    z = dataset_features(ds, FeatureSpec())
    first_features_s = time.perf_counter() - t0
    features_s = time_call(lambda: dataset_features(ds, FeatureSpec()), repeats=max(repeats - 1, 1))
    summary = ds.meta["import_summary"]
    return {
        "rows": summary["rows_read"],
        "frames": ds.n_frames,
        "episodes": ds.n_episodes,
        "lane_changes": summary["lane_changes"],
        "pandas_read_s": read_s,
        "import_s": import_s,
        "features_first_s": first_features_s,
        "features_s": features_s,
        "features_finite": bool(np.isfinite(z).all()),
        "total_s": import_s + features_s,
        "import_first_s": first_import_s,
        "total_first_s": first_import_s + first_features_s,
        "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "baseline_rss_mib": baseline,
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--minutes", type=float, default=20.0)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--measure", help=argparse.SUPPRESS)
    ap.add_argument("--no-results", action="store_true", help="do not append to RESULTS.md")
    args = ap.parse_args()
    if args.measure:
        print(json.dumps(measure(args.measure, args.repeats)))
        return
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        generated = generate(Path(tmp), args.minutes)
        generate_s = time.perf_counter() - t0
        out = subprocess.run([sys.executable, os.path.abspath(__file__), "--measure", tmp, "--repeats",
                              str(args.repeats)], capture_output=True, text=True, check=True)
        result = json.loads(out.stdout.strip().splitlines()[-1])
    rows = result["rows"]
    table = markdown_table(
        ["step", "time [s]", "rows/s"],
        [
            ["pandas.read_csv of tracks.csv (pyarrow engine), for scale", f"{result['pandas_read_s']:.2f}",
             f"{rows / result['pandas_read_s'] / 1e6:.2f} M"],
            ["read_highd, warm (import, labels, neighbour slots)", f"{result['import_s']:.2f}",
             f"{rows / result['import_s'] / 1e6:.2f} M"],
            ["dataset_features, warm (29 features, all frames)", f"{result['features_s']:.2f}",
             f"{rows / result['features_s'] / 1e6:.2f} M"],
            ["import + features, warm [target < 10 s]", f"{result['total_s']:.2f}",
             f"{rows / result['total_s'] / 1e6:.2f} M"],
            ["import + features, first calls in a fresh process (compile included)", f"{result['total_first_s']:.2f}",
             f"{rows / result['total_first_s'] / 1e6:.2f} M"],
        ],
    )
    notes = (
        f"Synthetic highD recording: {generated['minutes']:g} min at 25 Hz, 2 x 3 lanes, {rows:,} rows of "
        f"tracks.csv ({generated['tracks_csv_mib']:.0f} MiB), {generated['vehicles']:,} vehicles, "
        f"{result['lane_changes']} lane changes found (of {generated['lane_changes']} written). Import and "
        f"features ran in a fresh process; its peak resident memory was {result['peak_rss_mib']:.0f} MiB "
        f"({result['baseline_rss_mib']:.0f} MiB after importing the libraries). Times are medians of "
        f"{args.repeats} runs after a first one, on a machine shared with other jobs; the first read_highd in the "
        f"process took {result['import_first_s']:.2f} s and the first features call {result['features_first_s']:.2f} s."
    )
    payload = {"machine": machine_description(), "generated": generated, "generate_s": generate_s, **result}
    print(table)
    print(notes)
    write_json("bench_import", payload)
    if not args.no_results:
        append_results("Import: a highD recording plus features", payload["machine"], table, notes)


if __name__ == "__main__":
    main()
