"""Benchmark: closed-loop bicycle-plus-roll step (KEEP controller + RK4), float32, 3600 steps at 60 Hz.

JAX (``lax.scan`` over time, ``vmap`` over N vehicles) on one XLA device and sharded over all host devices,
against the same step in vectorised NumPy and CommonRoad's single-track model called per step, in one run.
Rates are vehicle-steps per second of steady-state runs; compile time is reported apart.

    python benchmarks/bench_dynamics.py [--sizes 1 100 10000] [--steps 3600] [--quick]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

from common import append_results, machine_description, markdown_table, time_call, write_json  # noqa: E402


def initial_states(n: int, lane_y: float, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    x = np.zeros((n, 8), dtype=np.float32)
    x[:, 1] = lane_y + rng.uniform(-0.5, 0.5, n)
    x[:, 2] = rng.uniform(-0.02, 0.02, n)
    x[:, 3] = rng.uniform(5.0, 40.0, n)
    return x


def jax_worker(sizes, steps, repeats, variant):
    """Run inside a process whose XLA_FLAGS fix the host device count; prints one JSON line.

    Variants: ``batch-last`` (scan over time of a vmapped step with the vehicle axis last, the layout
    ``dynamics.simulate`` uses), ``vmap-of-scan`` (vmap of a per-vehicle scan), and ``plain-trig``
    (batch-last, but cos/sin of the heading in every RK4 stage instead of once per step).
    """
    import jax
    import jax.numpy as jnp
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    from dynamics import DrivingContext, VehicleParams, default_controller_params, keep_control, rk4_step
    from dynamics.vehicle_model import vehicle_derivative

    vehicle = VehicleParams()
    controls = default_controller_params(vehicle)
    lane_y = 1.85
    context = DrivingContext(lane_y=lane_y, target_lane_y=lane_y)
    dt = 1.0 / 60.0

    def plain_rk4(x, u):
        u = jax.lax.optimization_barrier(u)  # as rk4_step: the held input is computed once

        def deriv(z):
            return vehicle_derivative(z, u, vehicle)

        k1 = deriv(x)
        k2 = deriv(x + 0.5 * dt * k1)
        k3 = deriv(x + 0.5 * dt * k2)
        k4 = deriv(x + dt * k3)
        return x + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)

    def closed_loop_step(x):
        u = keep_control(x, context, controls, vehicle)
        return plain_rk4(x, u) if variant == "plain-trig" else rk4_step(x, u, vehicle, dt)

    if variant == "vmap-of-scan":

        def one_vehicle(x0):
            return jax.lax.scan(lambda x, _: (closed_loop_step(x), None), x0, None, length=steps)[0]

        rollout = jax.jit(jax.vmap(one_vehicle))
        batch_axis = 0
    else:
        batched_step = jax.vmap(closed_loop_step, in_axes=1, out_axes=1)

        def rollout_fn(x0):
            return jax.lax.scan(lambda x, _: (batched_step(x), None), x0, None, length=steps)[0]

        rollout = jax.jit(rollout_fn)
        batch_axis = 1

    devices = jax.devices()
    mesh = Mesh(np.array(devices), ("batch",))
    spec = PartitionSpec("batch") if batch_axis == 0 else PartitionSpec(None, "batch")
    out = {"devices": len(devices), "variant": variant, "rows": []}
    for n in sizes:
        x0 = initial_states(n, lane_y)
        x0 = x0 if batch_axis == 0 else x0.T
        if n % len(devices) == 0 and len(devices) > 1:
            xj = jax.device_put(jnp.asarray(x0), NamedSharding(mesh, spec))
        else:
            xj = jnp.asarray(x0)
        t0 = time.perf_counter()
        compiled = rollout.lower(xj).compile()
        compile_s = time.perf_counter() - t0
        final = np.asarray(compiled(xj).block_until_ready())
        final = final if batch_axis == 0 else final.T
        run_s = time_call(lambda c=compiled, x=xj: c(x).block_until_ready(), repeats=repeats)
        out["rows"].append(
            {
                "n": n,
                "compile_s": compile_s,
                "run_s": run_s,
                "rate": n * steps / run_s,
                "finite": bool(np.all(np.isfinite(final))),
                "final": final[: min(n, 100)].tolist(),
            }
        )
    print(json.dumps(out))


def run_jax(devices, sizes, steps, repeats, variant="batch-last"):
    env = dict(os.environ)
    env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={devices}").strip()
    env["JAX_PLATFORMS"] = "cpu"
    cmd = [
        sys.executable,
        __file__,
        "--worker",
        "--steps",
        str(steps),
        "--repeats",
        str(repeats),
        "--variant",
        variant,
        "--sizes",
        *map(str, sizes),
    ]
    res = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True)
    return json.loads(res.stdout.strip().splitlines()[-1])


def run_numpy(sizes, steps):
    from numpy_vehicle import NumpyKeepLoop

    from dynamics import VehicleParams, default_controller_params

    vehicle = VehicleParams()
    loop = NumpyKeepLoop(vehicle, default_controller_params(vehicle), 1.85, 1 / 60)
    rows = []
    for n in sizes:
        x0 = initial_states(n, 1.85)
        n_steps = max(30, min(steps, int(2e6 / n)))  # the rate does not depend on the horizon
        run_s = time_call(lambda x0=x0, k=n_steps: loop.rollout(x0, k), repeats=3)
        rows.append(
            {
                "n": n,
                "steps": n_steps,
                "run_s": run_s,
                "rate": n * n_steps / run_s,
                "final": loop.rollout(x0, steps)[:100].tolist() if n <= 100 else None,
            }
        )
    return rows


def run_commonroad(steps):
    """CommonRoad ST (7 states, no roll) with RK4 in Python, the LQR on its states, one vehicle per call."""
    from vehiclemodels.parameters_vehicle2 import parameters_vehicle2
    from vehiclemodels.vehicle_dynamics_st import vehicle_dynamics_st

    from dynamics import VehicleParams, default_controller_params, scheduled_gain

    p = parameters_vehicle2()
    vehicle = VehicleParams()
    gains = np.asarray(scheduled_gain(default_controller_params(vehicle).gains, 20.0))
    dt = 1 / 60

    def step(x):
        v, beta = x[3], x[6]
        err = [x[1] - 1.85, x[4], v * np.sin(beta), x[5], 0.0, 0.0]
        steer_cmd = -float(np.dot(gains, err))
        u = [float(np.clip((steer_cmd - x[2]) / dt, -0.4, 0.4)), 0.0]

        def f(z):
            return np.asarray(vehicle_dynamics_st(z, u, p))

        k1 = f(x)
        k2 = f(x + 0.5 * dt * k1)
        k3 = f(x + 0.5 * dt * k2)
        k4 = f(x + dt * k3)
        return x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)

    n_steps = min(steps, 600)
    x0 = np.array([0.0, 2.2, 0.0, 20.0, 0.0, 0.0, 0.0])

    def rollout():
        x = x0
        for _ in range(n_steps):
            x = step(x)
        return x

    run_s = time_call(rollout, repeats=3)
    return {"n": 1, "steps": n_steps, "run_s": run_s, "rate": n_steps / run_s}


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", type=int, nargs="+", default=[1, 100, 10000])
    ap.add_argument("--steps", type=int, default=3600)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--variant", default="batch-last", choices=["batch-last", "vmap-of-scan", "plain-trig"])
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--no-results", action="store_true", help="do not append to RESULTS.md")
    args = ap.parse_args()
    if args.worker:
        jax_worker(args.sizes, args.steps, args.repeats, args.variant)
        return

    cores = os.cpu_count() or 1
    single = run_jax(1, args.sizes, args.steps, args.repeats)
    sharded = run_jax(cores, args.sizes, args.steps, args.repeats) if cores > 1 else None
    plain = run_jax(1, [max(args.sizes)], args.steps, args.repeats, variant="plain-trig")
    aos = run_jax(1, [max(args.sizes)], args.steps, args.repeats, variant="vmap-of-scan")
    numpy_rows = run_numpy(args.sizes, args.steps)
    commonroad = run_commonroad(args.steps)

    # the NumPy port and the JAX step must compute the same thing
    agree = None
    for j, q in zip(single["rows"], numpy_rows, strict=True):
        if q["final"] is not None:
            agree = float(np.max(np.abs(np.asarray(j["final"]) - np.asarray(q["final"]))))

    rows, payload_rows = [], []
    for i, n in enumerate(args.sizes):
        s1 = single["rows"][i]
        sh = sharded["rows"][i] if sharded else None
        nr = numpy_rows[i]
        best = max(s1["rate"], sh["rate"] if sh else 0.0)
        rows.append(
            [
                n,
                f"{s1['rate'] / 1e6:.2f}",
                f"{s1['compile_s']:.2f}",
                f"{sh['rate'] / 1e6:.2f}" if sh else "-",
                f"{nr['rate'] / 1e6:.3f}",
                f"{commonroad['rate'] / 1e6:.5f}",
                f"{best / nr['rate']:.1f}x",
                f"{best / commonroad['rate']:.0f}x",
            ]
        )
        payload_rows.append({"n": n, "jax_1dev": s1, "jax_sharded": sh, "numpy": nr})
    for r in payload_rows:
        for key in ("jax_1dev", "jax_sharded", "numpy"):
            if r[key]:
                r[key].pop("final", None)
    table = markdown_table(
        [
            "N",
            "JAX 1 device [M veh-steps/s]",
            "compile [s]",
            f"JAX sharded x{cores} [M/s]",
            "NumPy [M/s]",
            "CommonRoad ST per step [M/s]",
            "best JAX / NumPy",
            "best JAX / CommonRoad",
        ],
        rows,
    )
    plain_rate = plain["rows"][0]["rate"]
    aos_rate = aos["rows"][0]["rate"]
    series_rate = single["rows"][-1]["rate"]
    notes = (
        f"Closed loop = KEEP controller (speed-scheduled LQR + IDM) + RK4 of the 8-state bicycle-plus-roll "
        f"model, {args.steps} steps at 60 Hz, final state kept. NumPy is a line-for-line port of the same "
        f"step (max |JAX - NumPy| on the final states: {agree:.2e}); CommonRoad ST is its 7-state model "
        f"(no roll) with RK4 and the same LQR in a Python loop, one vehicle per call. JAX runs `lax.scan` "
        f"over a step vmapped with the vehicle axis last; at N={max(args.sizes)} on one device that gives "
        f"{series_rate / 1e6:.2f} M/s, against {aos_rate / 1e6:.2f} M/s for `vmap` of a per-vehicle scan "
        f"(vehicle axis first) and {plain_rate / 1e6:.2f} M/s with cos/sin of the heading in every RK4 "
        f"stage instead of once per step."
    )
    payload = {
        "machine": machine_description(),
        "steps": args.steps,
        "rows": payload_rows,
        "commonroad": commonroad,
        "plain_trig_rate": plain_rate,
        "vmap_of_scan_rate": aos_rate,
        "numpy_jax_max_abs_diff": agree,
    }
    print(table)
    print(notes)
    write_json("bench_dynamics", payload)
    if not args.no_results:
        append_results("Dynamics: closed-loop vehicle step", payload["machine"], table, notes)


if __name__ == "__main__":
    main()
