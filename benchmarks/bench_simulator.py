"""Batch simulator throughput: the full step (ego + 3 neighbours + sensors + Kalman tracks + features + guard +
controller + vehicle), float32, 60-s episodes at 60 Hz; beside it highway-env's ``highway-fast-v0``; and the memory
of streaming a dataset to disk.

Run: ``python benchmarks/bench_simulator.py [--episodes 1024] [--stream-episodes 1024]``. Each device count runs in
its own subprocess (``--xla_force_host_platform_device_count``: 1 and the core count); so does the stream to disk,
sharded over all cores, whose peak resident memory is that process's own.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.common import append_results, machine_description, markdown_table, write_json

ROOT = Path(__file__).resolve().parents[1]


def measure_simulator(n_episodes: int) -> dict:
    import jax
    import numpy as np

    from hybrid.sim import simulator as sim
    from hybrid.sim.config import SimulatorConfig
    from hybrid.sim.drivers import DEFAULT_POPULATION, stack_drivers
    from hybrid.sim.execution import default_per_device_batch
    from hybrid.sim.simulator import simulate_batch

    config = SimulatorConfig()
    population = stack_drivers(DEFAULT_POPULATION)
    n_dev = len(jax.devices())
    per_device = default_per_device_batch(config=config)
    n_episodes = max(n_episodes, n_dev * per_device)
    idx = np.arange(n_episodes)
    drivers = idx % 5
    t0 = time.perf_counter()
    simulate_batch(jax.random.key(0), idx[: n_dev * per_device], drivers[: n_dev * per_device],
                   population, config)
    first = time.perf_counter() - t0
    runs = []
    for repeat in range(3):
        t0 = time.perf_counter()
        simulate_batch(jax.random.key(1 + repeat), idx, drivers, population, config)
        runs.append(time.perf_counter() - t0)
    run = float(np.median(runs))
    steps = n_episodes * config.n_steps
    # The same blocks with their results left on the devices: what simulate_batch costs beyond this is the copy
    # of the [E, T, ...] records into host numpy arrays (about 200 bytes an episode-step).
    device_runs = []
    for repeat in range(3):
        t0 = time.perf_counter()
        blocks = [out for out, _ in sim._population_blocks(jax.random.key(1 + repeat), idx, drivers, population,
                                                           config, None, None, per_device)]
        jax.block_until_ready(blocks)
        device_runs.append(time.perf_counter() - t0)
        del blocks
    device_run = float(np.median(device_runs))
    return {"devices": n_dev, "episodes": n_episodes, "episode_steps": steps, "seconds": run,
            "seconds_per_repeat": runs, "first_call_seconds": first, "episode_steps_per_s": steps / run,
            "episode_steps_per_s_first_repeat": steps / runs[0], "device_seconds_per_repeat": device_runs,
            "device_episode_steps_per_s": steps / device_run}


def measure_highway_env(seconds: float = 10.0) -> dict | None:
    try:
        import gymnasium as gym
        import highway_env  # noqa: F401
    except ImportError as err:
        return {"error": f"highway-env not importable: {err}"}
    env = gym.make("highway-fast-v0")
    env.reset(seed=0)
    unwrapped = env.unwrapped
    policy_hz = unwrapped.config["policy_frequency"]
    sim_hz = unwrapped.config["simulation_frequency"]
    steps = vehicle_steps = 0
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        _, _, done, truncated, _ = env.step(env.action_space.sample())
        steps += 1
        vehicle_steps += len(unwrapped.road.vehicles) * (sim_hz // policy_hz)
        if done or truncated:
            env.reset()
    elapsed = time.perf_counter() - t0
    return {"env_steps_per_s": steps / elapsed, "vehicle_steps_per_s": vehicle_steps / elapsed,
            "simulation_hz": sim_hz, "policy_hz": policy_hz}


def measure_stream(n_episodes: int) -> dict:
    import jax

    from hybrid.sim.generate import generate_dataset, session_plan

    plan = session_plan(5, 1, n_episodes / 5 / 60)
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        # Compiles the block program for every device (each compiles its own: a warm-up block on the first
        # device alone left the others' compilation in the timed stream); the stream below is timed without it.
        warm_up = 256 * len(jax.devices()) // 5 + 1
        generate_dataset(Path(tmp) / "warm-up", 0, session_plan(5, 1, warm_up / 60), episodes_per_chunk=256,
                         progress=False)
        compile_seconds = time.perf_counter() - t0
        t0 = time.perf_counter()
        summary = generate_dataset(Path(tmp) / "d", 0, plan, episodes_per_chunk=256, progress=False)
        seconds = time.perf_counter() - t0
        size = sum(p.stat().st_size for p in (Path(tmp) / "d").rglob("*.parquet"))
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return {"episodes": summary["episodes"], "frames": summary["frames"], "seconds": seconds,
            "warm_up_seconds": compile_seconds,
            "peak_rss_mib": peak, "parquet_mib": size / 2**20, "collision_free": summary["collision_free_fraction"]}


def _worker(flag: str, n: int, devices: int) -> dict:
    env = {**os.environ, "XLA_FLAGS": f"--xla_force_host_platform_device_count={devices}", "PYTHONPATH": str(ROOT)}
    out = subprocess.run([sys.executable, __file__, flag, "--episodes", str(n)], env=env, capture_output=True,
                         text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--episodes", type=int, default=1024)
    parser.add_argument("--stream-episodes", type=int, default=1024)
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--stream-worker", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        print(json.dumps(measure_simulator(args.episodes)))
        return
    if args.stream_worker:
        print(json.dumps(measure_stream(args.episodes)))
        return
    cores = os.cpu_count() or 1
    runs = {n: _worker("--worker", args.episodes, n) for n in (1, cores)}
    highway = measure_highway_env()
    stream = _worker("--stream-worker", args.stream_episodes, cores)
    machine = machine_description()
    payload = {"machine": machine, "simulator": runs, "highway_env": highway, "stream": stream,
               "targets": {"sharded_episode_steps_per_s": 5e6, "ratio_to_highway_env": 1e4, "stream_peak_gb": 2}}
    write_json("bench_simulator", payload)
    rows = [[f"simulator, {n} device(s), {r['episodes']} episodes x 60 s", f"{r['episode_steps_per_s'] / 1e6:.3f} M",
             f"median of 3 runs; first run {r['episode_steps_per_s_first_repeat'] / 1e6:.3f} M; compile and first "
             f"call {r['first_call_seconds']:.1f} s"] for n, r in runs.items()]
    rows += [[f"the same, results left on the {n} device(s)", f"{r['device_episode_steps_per_s'] / 1e6:.3f} M",
              "median of 3 runs; simulate_batch less the copy of the records into host numpy arrays"]
             for n, r in runs.items()]
    if highway and "vehicle_steps_per_s" in highway:
        best = max(r["episode_steps_per_s"] for r in runs.values())
        best_device = max(r["device_episode_steps_per_s"] for r in runs.values())
        rows.append(["highway-env highway-fast-v0 (vehicle-steps/s)", f"{highway['vehicle_steps_per_s'] / 1e6:.4f} M",
                     f"ratio {best * 4 / highway['vehicle_steps_per_s']:.0f}x per vehicle-step (4 vehicles/episode; "
                     f"{best_device * 4 / highway['vehicle_steps_per_s']:.0f}x with the results left on the devices)"])
    else:
        rows.append(["highway-env", "not measured", str(highway.get("error") if highway else "")])
    stream_rate = stream["frames"] / stream["seconds"] / 1e6
    rows.append([f"stream {stream['episodes']} episodes to Parquet ({cores} devices, chunks of 256)",
                 f"{stream_rate:.3f} M",
                 f"peak RSS {stream['peak_rss_mib']:.0f} MiB, {stream['parquet_mib']:.0f} MiB on disk; compile "
                 f"apart ({stream['warm_up_seconds']:.1f} s)"])
    table = markdown_table(["what", "episode-steps/s", "notes"], rows)
    append_results("Batch simulator", machine, table,
                   "Targets: >= 5 M episode-steps/s sharded, >= 10 000x highway-env per vehicle-step, streaming 1e8 "
                   "episode-steps under 2 GB peak memory.")
    print(table)


if __name__ == "__main__":
    main()
