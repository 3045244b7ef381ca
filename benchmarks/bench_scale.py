"""Beyond one device: the same work on 1 device, on 2 host devices of one process, and in 2 processes of one device
each (``jax.distributed`` on localhost), float32.

Each part measures one piece of the toolkit and returns one table (``Part``); the script appends a dated section per
part, with the machine described, to ``benchmarks/RESULTS.md`` and keeps the raw figures under the part's name in
``benchmarks/bench_scale.json``. Every configuration runs in a child process of its own, since a process's device
count is fixed once JAX has started: ``--worker PART`` runs the part's worker (``WORKERS``) there, one device count
per child, and the worker prints its figures as one JSON line (``emit``). Compile time is reported apart from the
timed runs.

    python benchmarks/bench_scale.py [--part fit ...] [--quick] [--no-results]

A new part is a function ``part(quick: bool) -> Part`` in ``PARTS`` and, when it needs children, a worker
``worker(options: dict) -> dict`` in ``WORKERS`` that it starts with ``run_worker`` (one process, N host devices)
or ``run_worker_processes`` (N processes on localhost).

Parts:

* ``fit``: the data-parallel joint fit (``hybrid.core.fitting.fit`` with ``devices``): Adam steps/s on minibatches
  sharded along the episode axis, and the L-BFGS polish, on 1 device, 2 host devices and 2 processes; the speed-up
  over 1 device [target >= 1.7x from one to two on a 2-core machine] and the largest difference of the fitted
  parameters from those of 1 device.
* ``apply``: ``hybrid-intent apply`` over a highD-shaped corpus (``simulate --highd-export``), recording by
  recording (``hybrid.study.apply.apply_recordings``): frames/s and peak RSS in 1 process and in 2, and on one
  recording of highD's size; the whole of highD (60 recordings, 45 M frames) extrapolated [target < 10 min on
  2 cores, peak memory < 4 GB].
* ``simulate``: ``generate_dataset`` (what ``hybrid-intent simulate`` runs) of one plan in 1 process of 1 device, 1
  process of 2 host devices and 2 processes of 1 device: episode-steps/s of a run after a warm-up run (compiling
  and the drivers' controller design), and whether the three datasets hold the same bytes.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import NamedTuple

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.common import BENCH_DIR, append_results, machine_description, markdown_table  # noqa: E402

RESULT_PREFIX = "BENCH_SCALE_RESULT "
"""The start of the line on which a worker prints its figures (JSON)."""


class Part(NamedTuple):
    """What a part measured: one table of ``rows`` under ``header``, titled ``title``, with ``notes`` below it and
    the raw figures ``data`` (JSON-serialisable) for ``bench_scale.json``."""

    title: str
    header: list
    rows: list
    notes: str = ""
    data: dict | None = None


def emit(result: dict) -> None:
    """Print a worker's ``result`` as the one line ``run_worker`` reads."""
    print(RESULT_PREFIX + json.dumps(result), flush=True)


def _read_result(stdout: str, what: str) -> dict:
    lines = [line for line in stdout.splitlines() if line.startswith(RESULT_PREFIX)]
    if not lines:
        raise RuntimeError(f"{what} printed no result line; its output ends with: {stdout[-2000:]}")
    return json.loads(lines[-1][len(RESULT_PREFIX):])


def _worker_argv(part: str, options: dict) -> list[str]:
    return [str(Path(__file__).resolve()), "--worker", part, "--options", json.dumps(options)]


def run_worker(part: str, options: dict, host_devices: int = 1, timeout: float = 1800.0) -> dict:
    """Run ``WORKERS[part](options)`` in a child process with ``host_devices`` CPU devices; returns its result."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("JAX_COORDINATOR") and k not in (
        "JAX_NUM_PROCESSES", "JAX_PROCESS_ID")}
    env["XLA_FLAGS"] = " ".join(
        [f for f in env.get("XLA_FLAGS", "").split() if "xla_force_host_platform_device_count" not in f]
        + [f"--xla_force_host_platform_device_count={host_devices}"])
    env.update(JAX_PLATFORMS="cpu", HYBRID_INTENT_JAX_CACHE="off",
               PYTHONPATH=os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")])))
    proc = subprocess.run([sys.executable, *_worker_argv(part, options)], capture_output=True, text=True, env=env,
                          timeout=timeout, cwd=ROOT)
    if proc.returncode != 0:
        raise RuntimeError(f"worker {part} on {host_devices} device(s) failed ({proc.returncode}): "
                           f"{proc.stderr[-3000:]}")
    return _read_result(proc.stdout, f"worker {part} on {host_devices} device(s)")


def run_worker_processes(part: str, options: dict, n: int = 2, timeout: float = 1800.0) -> list[dict]:
    """Run ``WORKERS[part](options)`` in ``n`` processes of one CPU device each, joined by ``jax.distributed`` on
    localhost (the worker calls ``hybrid.sim.processes.start_processes()``); returns their results in process
    order."""
    from tests.hybrid.multiprocess import check_all_succeeded, run_processes

    results = run_processes(_worker_argv(part, options), n=n, timeout=timeout)
    check_all_succeeded(results)
    return [_read_result(r.stdout, f"worker {part}, process {i} of {n}") for i, r in enumerate(results)]


# --- fit -------------------------------------------------------------------------------------------------------


REPEATS = 3
"""Timed runs of each fit in the fit part (after one that compiles)."""


def _fit_sizes(quick: bool) -> dict:
    """Episodes, frames (60 Hz), minibatch, Adam steps and L-BFGS iterations of the fit part."""
    if quick:
        return {"episodes": 32, "frames": 300, "batch_size": 16, "n_steps": 60, "polish_steps": 10}
    return {"episodes": 96, "frames": 900, "batch_size": 16, "n_steps": 100, "polish_steps": 20}


def fit_worker(options: dict) -> dict:
    """The fit of ``options["data"]`` (an npz of sampled episodes) over every device this process sees (one of
    several processes when the environment says so): Adam alone (``polish_steps=0``), then with the L-BFGS polish,
    each once to compile and then ``REPEATS`` times, timed (medians). Returns the timings, the load average over
    the timed runs and the fitted parameters."""
    from hybrid.sim.processes import start_processes

    group = start_processes()
    import jax

    from hybrid.core.features import fit_normaliser
    from hybrid.core.fitting import fit
    from hybrid.models.hybrid_model import HybridModel

    data = np.load(options["data"])
    model = HybridModel(emission=options["emission"])
    train = model.episodes(data["states"], data["positions"], data["velocities"], data["present"],
                           labels=data["modes"])
    normaliser = fit_normaliser(np.asarray(train.features))
    devices = jax.devices() if options["sharded"] else None

    def run(polish_steps):
        t0 = time.perf_counter()
        params, history = fit(model.params, model.config, model.vehicle, normaliser, train, devices=devices,
                              n_steps=options["n_steps"], batch_size=options["batch_size"],
                              polish_steps=polish_steps, l2=1e-4, seed=0)
        jax.block_until_ready(params)
        return time.perf_counter() - t0, params, history

    adam_first, _, _ = run(0)
    both_first, _, _ = run(options["polish_steps"])
    load = os.getloadavg()[0]
    adam_runs = [run(0) for _ in range(REPEATS)]
    both_runs = [run(options["polish_steps"]) for _ in range(REPEATS)]
    adam = float(np.median([r[0] for r in adam_runs]))
    both = float(np.median([r[0] for r in both_runs]))
    params = both_runs[-1][1]
    return {"process": group.index, "processes": group.count, "devices": len(jax.devices()),
            "adam_s": adam, "adam_runs_s": [r[0] for r in adam_runs], "adam_compile_s": max(adam_first - adam, 0.0),
            "with_polish_s": both, "with_polish_runs_s": [r[0] for r in both_runs],
            "polish_compile_s": max(both_first - both, 0.0), "adam_final_loss": adam_runs[-1][2].train_loss[-1],
            "load_average": [load, os.getloadavg()[0]],
            "leaves": [np.asarray(a, np.float64).ravel().tolist() for a in jax.tree_util.tree_leaves(params)]}


def _parameter_difference(got: dict, reference: dict) -> tuple[float, float]:
    """The largest absolute difference of the fitted parameters, and the largest relative to its leaf's largest
    magnitude."""
    absolute = relative = 0.0
    for a, b in zip(got["leaves"], reference["leaves"], strict=True):
        a, b = np.asarray(a), np.asarray(b)
        if a.size:
            diff = float(np.max(np.abs(a - b)))
            absolute, relative = max(absolute, diff), max(relative, diff / max(float(np.max(np.abs(b))), 1e-30))
    return absolute, relative


def fit_part(quick: bool) -> Part:
    """``hybrid.core.fitting.fit`` on 1 device, sharded over 2 host devices, and over 2 processes of 1 device."""
    import tempfile

    from tests.hybrid.scenarios import simulate_episodes, true_model

    sizes = _fit_sizes(quick)
    emission = "one_step"
    t0 = time.perf_counter()
    states, modes, positions, velocities, present = simulate_episodes(true_model(), sizes["episodes"],
                                                                      sizes["frames"], seed=1)
    data_s = time.perf_counter() - t0
    runs = {}
    with tempfile.TemporaryDirectory(prefix="bench-fit-") as tmp:
        path = str(Path(tmp) / "episodes.npz")
        np.savez(path, states=states, modes=modes, positions=positions, velocities=velocities, present=present)
        options = {**sizes, "data": path, "emission": emission}
        runs["1 process, 1 device"] = [run_worker("fit", {**options, "sharded": False}, host_devices=1)]
        runs["1 process, 2 host devices"] = [run_worker("fit", {**options, "sharded": True}, host_devices=2)]
        runs["2 processes, 1 device each"] = run_worker_processes("fit", {**options, "sharded": True}, n=2)
    reference = runs["1 process, 1 device"][0]
    base = sizes["n_steps"] / reference["adam_s"]
    rows = []
    for name, results in runs.items():
        adam = max(r["adam_s"] for r in results)
        polish = max(r["with_polish_s"] - r["adam_s"] for r in results)
        absolute, relative = _parameter_difference(results[0], reference)
        same = all(r["leaves"] == results[0]["leaves"] for r in results)
        load = max(r["load_average"][0] for r in results), max(r["load_average"][1] for r in results)
        rows.append([name, f"{sizes['n_steps'] / adam:.2f}", f"{sizes['n_steps'] / adam / base:.2f}x",
                     f"{max(polish, 0.0) / sizes['polish_steps']:.3f} s",
                     " / ".join(f"{r['adam_compile_s']:.0f} + {r['polish_compile_s']:.0f}" for r in results) + " s",
                     f"{absolute:.2e} ({relative:.1e} of the leaf)" if name != "1 process, 1 device" else "-",
                     ("yes" if same else "NO") if len(results) > 1 else "-", f"{load[0]:.1f} / {load[1]:.1f}"])
    n_steps_data = int(sizes["episodes"] * (sizes["frames"] - 1))
    notes = (
        f"Target: >= 1.7x Adam steps/s from one device to two. Data: {sizes['episodes']} episodes of "
        f"{sizes['frames']} frames at 60 Hz ({n_steps_data:,} labelled steps) sampled from the test suite's "
        f"ground-truth driver in {data_s:.0f} s; the {emission} emission, supervised, minibatches of "
        f"{sizes['batch_size']} episodes, {sizes['n_steps']} Adam steps, then {sizes['polish_steps']} full-batch "
        f"L-BFGS iterations. Each configuration is a child process; each fit runs once to compile, then "
        f"{REPEATS} times, timed (medians; steps/s: Adam alone, `polish_steps=0`; polish: the extra seconds per "
        "L-BFGS iteration of the fit with it). Compile: the first run's seconds beyond the median, Adam + polish "
        "(per process). Load: the machine's 1-minute load average before and after the timed runs (2 cores: "
        "above 2, other work shared them). Sharded, each "
        "device computes half of every minibatch and of the full batch and the gradients are summed by the "
        "compiled program (over Gloo between the processes); the minibatches are the same episodes in every "
        "configuration (same seed). Parameters: the largest difference from the 1-device fit after Adam and the "
        "polish, absolute and relative to the largest magnitude of its leaf; same in each: whether every process "
        "returned the same parameters bit for bit.")
    data = {"sizes": sizes, "emission": emission, "data_s": data_s,
            "runs": {name: [{k: v for k, v in r.items() if k != "leaves"} for r in results]
                     for name, results in runs.items()},
            "parameter_difference": {name: _parameter_difference(results[0], reference)
                                     for name, results in runs.items()}}
    return Part("fit: the joint fit, data-parallel across devices and processes",
                ["run", "Adam steps / s", "speed-up", "polish per iteration", "compile (Adam + polish)",
                 "max parameter difference from 1 device", "same in each process", "load"], rows, notes, data)


# --- apply ------------------------------------------------------------------------------------------------------

HIGHD_FRAMES = 45_000_000
"""Frames of real highD's 60 recordings (about 110,000 vehicles, one episode per vehicle and frame)."""
HIGHD_RECORDING_FRAMES = HIGHD_FRAMES // 60
"""Frames of an average highD recording (about 750,000)."""


def _corpus(folder: Path, recordings: int, minutes: float) -> Path:
    """A highD-shaped corpus (``hybrid-intent simulate --highd-export``) of ``recordings`` recordings of
    ``minutes`` in ``folder/highd`` (reused when it is there: ``HYBRID_INTENT_BENCH_CORPUS`` names one to use)."""
    given = os.environ.get("HYBRID_INTENT_BENCH_CORPUS")
    if given:
        return Path(given)
    highd = folder / "highd"
    if not any(highd.glob("*_tracks.csv")):
        env = {**os.environ, "HYBRID_INTENT_JAX_CACHE": "off", "JAX_PLATFORMS": "cpu"}
        subprocess.run([sys.executable, "-m", "hybrid", "simulate", "--out", str(folder / "simulated"),
                        "--highd-export", str(highd), "--recordings", str(recordings), "--recording-minutes",
                        str(minutes), "--no-progress"], check=True, env=env, cwd=ROOT, capture_output=True)
    return highd


def _distinct_roads(highd: Path, out: Path) -> Path:
    """A copy of the corpus in ``out`` in which every recording's lane markings are another few centimetres apart
    (recording ``i``'s lanes ``0.3 i`` % wider about each carriageway's first marking, the cars left where they
    are), as highD's recordings differ: each recording is then on a road of its own."""
    import pandas as pd

    out.mkdir(parents=True, exist_ok=True)
    for k, meta_path in enumerate(sorted(highd.glob("*_recordingMeta.csv"))):
        prefix = meta_path.name.split("_")[0]
        for kind in ("tracks", "tracksMeta"):
            shutil.copyfile(highd / f"{prefix}_{kind}.csv", out / f"{prefix}_{kind}.csv")
        meta = pd.read_csv(meta_path)
        for column in ("upperLaneMarkings", "lowerLaneMarkings"):
            marks = np.array([float(v) for v in str(meta.loc[0, column]).split(";")])
            marks = marks[0] + (marks - marks[0]) * (1.0 + 0.003 * k)
            meta[column] = ";".join(f"{v:.3f}" for v in marks)
        meta.to_csv(out / meta_path.name, index=False)
    return out


def _stacked_recording(highd: Path, out: Path, frames: int) -> tuple[Path, int]:
    """One recording of about ``frames`` frames (vehicle-frames, as highD counts its tracks' rows) made of copies of
    the corpus's first recording one after the other (frames and track ids shifted), so that memory is measured
    on a recording of highD's size; returns its folder and its rows."""
    import pandas as pd

    prefix = sorted(highd.glob("*_tracks.csv"))[0].name.split("_")[0]
    tracks = pd.read_csv(highd / f"{prefix}_tracks.csv")
    meta = pd.read_csv(highd / f"{prefix}_tracksMeta.csv")
    recording = pd.read_csv(highd / f"{prefix}_recordingMeta.csv")
    copies = max(1, round(frames / len(tracks)))
    frame_step, id_step = int(tracks["frame"].max()) + 1, int(tracks["id"].max())
    id_columns = ["precedingId", "followingId", "leftPrecedingId", "leftAlongsideId", "leftFollowingId",
                  "rightPrecedingId", "rightAlongsideId", "rightFollowingId"]
    parts, metas = [], []
    for k in range(copies):
        t = tracks.copy()
        t["frame"] += k * frame_step
        t["id"] += k * id_step
        for column in id_columns:
            t[column] = np.where(t[column] > 0, t[column] + k * id_step, 0)
        m = meta.copy()
        m["id"] += k * id_step
        m["initialFrame"] += k * frame_step
        m["finalFrame"] += k * frame_step
        parts.append(t)
        metas.append(m)
    out.mkdir(parents=True, exist_ok=True)
    stacked = pd.concat(parts, ignore_index=True)
    stacked.to_csv(out / "01_tracks.csv", index=False)
    pd.concat(metas, ignore_index=True).to_csv(out / "01_tracksMeta.csv", index=False)
    recording.assign(id=1).to_csv(out / "01_recordingMeta.csv", index=False)
    return out, len(stacked)


def apply_worker(options: dict) -> dict:
    """``apply_recordings`` of ``options["model"]`` on ``options["highd"]`` into ``options["out"]`` in this process
    (one of several when the environment says so): wall time, each recording's seconds and frames in the order
    computed, peak RSS. ``options["warmup"]``: a highD folder applied first, untimed (the compile)."""
    import resource

    from hybrid.sim.processes import start_processes

    group = start_processes()
    from hybrid.study.apply import apply_recordings

    if options.get("warmup"):
        apply_recordings(options["model"], options["warmup"], options["out"] + "-warmup", recordings=[1],
                         max_figures=0, min_alert_duration=0.2)
    t0 = time.perf_counter()
    run = apply_recordings(options["model"], options["highd"], options["out"], max_figures=options["max_figures"],
                           min_alert_duration=0.2, processes=group)
    seconds = time.perf_counter() - t0
    folder = Path(options["out"]) / "posterior" / "recordings"
    parts = [json.loads((folder / f"recording-{name}.json").read_text()) for name in run.computed]
    return {"process": group.index, "processes": group.count, "seconds": seconds, "failed": run.failed,
            "recordings": [{"recording": p["recording"], "seconds": p["seconds"], "frames": p["dataset"]["frames"]}
                           for p in parts],
            "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0}


def _steady(result: dict) -> tuple[float, float] | None:
    """(frames/s of a worker's recordings after its first, the first's seconds beyond that rate: its compile);
    None for a worker of one recording."""
    rows = result["recordings"]
    if len(rows) < 2:
        return None
    rate = sum(r["frames"] for r in rows[1:]) / sum(r["seconds"] for r in rows[1:])
    return rate, max(0.0, rows[0]["seconds"] - rows[0]["frames"] / rate)


def apply_part(quick: bool) -> Part:
    """``hybrid-intent apply`` over a highD-shaped corpus in one process and in two, and on one recording of
    highD's size; the whole of highD extrapolated from them."""
    import tempfile

    from hybrid.core.modes import three_mode_graph
    from hybrid.models.hybrid_model import HybridModel

    recordings, minutes, big = (2, 2.0, 60_000) if quick else (4, 17.0, HIGHD_RECORDING_FRAMES)
    with tempfile.TemporaryDirectory(prefix="bench-apply-") as tmp:
        tmp = Path(tmp)
        t0 = time.perf_counter()
        highd = _distinct_roads(_corpus(tmp, recordings, minutes), tmp / "roads")
        corpus_seconds = time.perf_counter() - t0
        model = str(HybridModel(graph=three_mode_graph(allow_keep_to_change=True), dt=1 / 25).save(tmp / "model.npz"))
        common = {"model": model, "highd": str(highd), "max_figures": 12}
        one = run_worker("apply", {**common, "out": str(tmp / "one")})
        two = run_worker_processes("apply", {**common, "out": str(tmp / "two")}, n=2)
        stacked, rows = _stacked_recording(highd, tmp / "big", big)
        large = run_worker("apply", {**common, "highd": str(stacked), "out": str(tmp / "big_out"), "max_figures": 0,
                                     "warmup": str(highd)})
    frames = sum(r["frames"] for r in one["recordings"])
    n = len(one["recordings"])
    rate, compile_s = _steady(one) or (frames / one["seconds"], 0.0)
    two_seconds = max(r["seconds"] for r in two)
    steady_two = [s for s in (_steady(r) for r in two) if s is not None] or [(rate, compile_s)]
    contention = float(np.mean([r for r, _ in steady_two])) / rate  # a process's rate beside another / alone
    compile_two = float(np.mean([c for _, c in steady_two]))
    report_s = one["seconds"] - sum(r["seconds"] for r in one["recordings"])
    large_rate = rows / large["recordings"][0]["seconds"]
    # highD on 2 processes: 30 recordings of HIGHD_RECORDING_FRAMES each at the highD-size recording's rate slowed
    # by the contention measured (the corpus's recordings each on a road of its own, so the steady rate includes
    # whatever a new road costs), one compile per lane count (highD has 2 and 3 lanes per direction), the report once
    per_process = 30 * HIGHD_RECORDING_FRAMES / (large_rate * contention)
    highd_minutes = (per_process + 2 * compile_two + report_s) / 60
    rss_big = large["peak_rss_mib"]
    table = [
        [f"1 process, the corpus's {n} recordings", f"{frames:,}", f"{one['seconds']:.1f} s",
         f"{rate:,.0f}", f"{compile_s:.1f} s", f"{one['peak_rss_mib']:,.0f} MiB"],
        ["2 processes, the same recordings", f"{frames:,}",
         f"{two_seconds:.1f} s ({one['seconds'] / two_seconds:.2f}x)",
         " / ".join(f"{r:,.0f}" for r, _ in steady_two), " / ".join(f"{c:.1f}" for _, c in steady_two) + " s",
         " / ".join(f"{r['peak_rss_mib']:,.0f}" for r in two) + " MiB"],
        [f"1 process, one recording of {rows:,} rows (highD's size), compiled before", f"{rows:,}",
         f"{large['recordings'][0]['seconds']:.1f} s", f"{large_rate:,.0f}", "-", f"{rss_big:,.0f} MiB"],
        [f"highD extrapolated: 60 recordings, {HIGHD_FRAMES / 1e6:.0f} M rows, 2 processes", f"{HIGHD_FRAMES:,}",
         f"{highd_minutes:.1f} min (60 roads, 2 lane counts)", "-", "-",
         f"{rss_big:,.0f} MiB per process, {2 * rss_big:,.0f} MiB for both"],
    ]
    notes = (
        f"Target: the whole of highD in under 10 minutes on 2 cores, peak memory under 4 GB. Corpus: "
        f"`hybrid-intent simulate --highd-export` ({n} recordings; built in {corpus_seconds:.0f} s), an unfitted "
        "one-step model, `--max-figures 12` (0 for the highD-size recording). Rows are the posterior's (one per "
        "vehicle and frame, as highD's tracks). Frames/s: of the recordings after each process's first; compile: "
        "the first recording's seconds beyond that rate. Peak RSS: the child process's (`getrusage`). The "
        "highD-size recording is the corpus's first one repeated (frames and track ids shifted). Extrapolation: "
        "each process does 30 recordings of 750,000 rows at the highD-size recording's rate times the slow-down "
        f"two processes showed ({contention:.2f}), the report once ({report_s:.1f} s with 12 trace figures) and "
        "one compile per lane count (2 and 3 lanes per direction in highD). Each of the corpus's recordings has "
        "lane markings 0.3 % further apart than the one before (a road of its own, as highD's 60 recordings): the "
        "lane width is a traced argument of the compiled programs, so a new road of a known lane count compiles "
        "nothing, and the steady rate above includes any cost a new road still has.")
    data = {"one": one, "two": two, "large": large, "large_rows": rows, "corpus_seconds": corpus_seconds,
            "frames_per_s": rate, "compile_s": compile_s, "contention": contention, "report_s": report_s,
            "large_frames_per_s": large_rate, "highd_minutes": highd_minutes}
    return Part("apply: posteriors over many recordings",
                ["run", "rows", "wall time", "rows / s (steady)", "compile", "peak RSS"], table, notes, data)


# --- simulate ---------------------------------------------------------------------------------------------------


def simulate_worker(options: dict) -> dict:
    """``generate_dataset`` of ``options["episodes"]`` episodes of ``options["episode_seconds"]`` into
    ``options["out"]`` in this process (one of several when the environment says so), after a warm-up run into
    ``options["warmup"]`` that gives every device of every process one block of episodes. The warm-up compiles
    the simulator for each device and designs the drivers' controllers, which the timed run then reuses
    (``stack_drivers`` kept for the process), so the timed run is simulation and writing. Returns both wall
    times."""
    from hybrid.sim.processes import start_processes

    group = start_processes()
    import jax

    from hybrid.sim import generate
    from hybrid.sim.config import SimulatorConfig
    from hybrid.sim.drivers import DEFAULT_POPULATION
    from hybrid.sim.execution import PER_DEVICE_BATCH
    from hybrid.sim.scenarios import ScenarioConfig

    designed = {}
    stack_drivers = generate.stack_drivers

    def kept(*args):
        if args not in designed:
            designed[args] = stack_drivers(*args)
        return designed[args]

    generate.stack_drivers = kept
    seconds = options["episode_seconds"]
    config = SimulatorConfig(scenario=ScenarioConfig(duration=seconds))
    drivers = DEFAULT_POPULATION[:options["drivers"]]

    def run(out, episodes, per_chunk):
        plan = generate.session_plan(len(drivers), 1, episodes / len(drivers) * seconds / 3600.0, seconds)
        t0 = time.perf_counter()
        summary = generate.generate_dataset(out, 0, plan, drivers, config, episodes_per_chunk=per_chunk,
                                            progress=False, resume=False, processes=group)
        return time.perf_counter() - t0, summary

    block = PER_DEVICE_BATCH
    warmup_s, _ = run(options["warmup"], block * len(jax.local_devices()) * group.count, block)
    seconds_run, summary = run(options["out"], options["episodes"], options["chunk_episodes"])
    return {"process": group.index, "processes": group.count, "devices": len(jax.local_devices()),
            "warmup_s": warmup_s, "seconds": seconds_run, "frames": summary["frames"],
            "episodes": summary["episodes"]}


def simulate_part(quick: bool) -> Part:
    """``generate_dataset`` in 1 process of 1 device, 1 process of 2 devices and 2 processes of 1 device."""
    import tempfile

    episodes, episode_seconds = (1024, 20.0) if quick else (4096, 60.0)
    options = {"episodes": episodes, "episode_seconds": episode_seconds, "chunk_episodes": 256, "drivers": 4}
    runs = {}
    with tempfile.TemporaryDirectory(prefix="bench-simulate-") as tmp:
        tmp = Path(tmp)
        for name, start in (("1 process, 1 device", lambda o: [run_worker("simulate", o, host_devices=1)]),
                            ("1 process, 2 host devices", lambda o: [run_worker("simulate", o, host_devices=2)]),
                            ("2 processes, 1 device each", lambda o: run_worker_processes("simulate", o, n=2))):
            folder = tmp / name.replace(" ", "_").replace(",", "")
            runs[name] = start({**options, "out": str(folder / "data"), "warmup": str(folder / "warmup")})
            manifest = json.loads((folder / "data" / "manifest.json").read_text())
            runs[name][0]["chunk_sha256"] = [c["sha256"] for c in manifest["chunks"]]
    reference = runs["1 process, 1 device"][0]
    steps = reference["frames"]
    base = steps / reference["seconds"]
    rows = []
    for name, results in runs.items():
        wall = max(r["seconds"] for r in results)
        same = results[0]["chunk_sha256"] == reference["chunk_sha256"]
        rows.append([name, f"{steps / wall / 1e6:.3f} M", f"{wall:.1f} s", f"{steps / wall / base:.2f}x",
                     " / ".join(f"{r['warmup_s']:.1f}" for r in results) + " s", "yes" if same else "NO"])
    notes = (f"{reference['episodes']} episodes of {episode_seconds:g} s at 60 Hz ({steps / 1e6:.2f} M "
             "episode-steps), four "
             "drivers, chunks of 256 episodes, 128 episodes per device and call, written to Parquet as `simulate` "
             "writes them; each process of two simulates every other chunk on its own device and process 0 writes "
             "the manifest. Episode-steps/s is of the timed run after the warm-up; the warm-up column (per "
             "process) is a first run of one 128-episode block per device: the simulator's compile for each "
             "device, the drivers' controller design and that block's simulation. Same bytes: every chunk's "
             "SHA-256 equals the 1-device run's.")
    data = {name: results for name, results in runs.items()}
    data["episode_steps"] = steps
    return Part("simulate: one dataset across devices and processes",
                ["run", "episode-steps / s", "wall time", "speed-up", "warm-up", "same bytes"], rows, notes, data)


PARTS: dict[str, Callable[[bool], Part]] = {"fit": fit_part, "apply": apply_part,
                                               "simulate": simulate_part}
"""Name -> the function that measures that part (``quick``: small sizes, for a smoke run) in the parent process."""

WORKERS: dict[str, Callable[[dict], dict]] = {"fit": fit_worker, "apply": apply_worker,
                                              "simulate": simulate_worker}
"""Name -> the function a child process runs for that part (``--worker NAME``)."""


def _merge_json(name: str, data: dict) -> Path:
    """Keep ``data`` under ``name`` in ``bench_scale.json``, the other parts' figures as they were."""
    from benchmarks.common import write_json

    path = BENCH_DIR / "bench_scale.json"
    payload = json.loads(path.read_text()) if path.exists() else {}
    payload[name] = data
    return write_json("bench_scale", payload)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--part", nargs="+", choices=sorted(PARTS), default=None,
                    help="the parts to run (default: all)")
    ap.add_argument("--quick", action="store_true", help="small sizes, for a smoke run")
    ap.add_argument("--no-results", action="store_true", help="do not append to RESULTS.md or write the JSON")
    ap.add_argument("--worker", choices=sorted(WORKERS), default=None, help=argparse.SUPPRESS)
    ap.add_argument("--options", default="{}", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker is not None:
        emit(WORKERS[args.worker](json.loads(args.options)))
        return
    import jax

    jax.config.update("jax_platforms", "cpu")
    machine = machine_description()
    for name in args.part or list(PARTS):
        t0 = time.perf_counter()
        part = PARTS[name](args.quick)
        seconds = time.perf_counter() - t0
        table = markdown_table(part.header, part.rows)
        print(f"{part.title} ({seconds:.0f} s)\n{table}\n{part.notes}")
        if not args.no_results:
            run = "--quick" if args.quick else "full size"
            notes = f"{part.notes}\n\nRun: `python benchmarks/bench_scale.py --part {name}" + (
                " --quick" if args.quick else "") + f"` ({run}, {seconds:.0f} s in all)."
            append_results(part.title, machine, table, notes.strip())
            _merge_json(name, {"machine": machine, "quick": args.quick, "seconds": seconds, **(part.data or {})})


if __name__ == "__main__":
    main()
