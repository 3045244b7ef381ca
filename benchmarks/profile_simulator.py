"""Where the batch simulator's step spends its time: each piece of the step jitted alone over a realistic batch.

Every piece runs as the simulator runs it: written for one episode, ``vmap``-ed over ``B`` episodes inside a
``lax.scan`` over ``T`` steps, fed with the per-step inputs a real simulation recorded (so branches and masks
see realistic data). Its time divided by ``B * T`` is its cost per episode-step; the full program's time is
that of one ``simulate_batch`` block (scenario sampling, the time loop, labels and the recorded outputs).

Run: ``python benchmarks/profile_simulator.py [--batch 256] [--steps 600]`` (one XLA device); prints a Markdown
table (microseconds per episode-step, best of 5 after a compile call).
"""

from __future__ import annotations

import argparse
import sys
import time
from functools import partial
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--steps", type=int, default=600)
    args = parser.parse_args()

    import jax
    import jax.numpy as jnp
    import numpy as np

    from dynamics.controllers import controller
    from dynamics.discretisation import DT, rk4_step
    from dynamics.params import VehicleParams
    from estimation.tracks import initial_axis_track_carry
    from hybrid.core.environment import environment
    from hybrid.core.features import features
    from hybrid.core.guards import guard_row_log_probs
    from hybrid.sim import driver_step, execution, frame_draws, simulator, time_loop
    from hybrid.sim.config import SimulatorConfig, loop_sensing
    from hybrid.sim.drivers import DEFAULT_POPULATION, select_driver, stack_drivers
    from hybrid.sim.scenarios import ScenarioConfig

    b, t = args.batch, args.steps
    config = SimulatorConfig(scenario=ScenarioConfig(duration=t * DT))
    vehicle = VehicleParams()
    population = stack_drivers(DEFAULT_POPULATION)
    sensing = loop_sensing(config)
    idx = np.arange(b, dtype=np.int32)
    driver_ids = idx % len(DEFAULT_POPULATION)
    scenarios, record = simulator.simulate_batch(jax.random.key(0), idx, driver_ids, population, config,
                                           per_device_batch=b)

    def by_step(a):
        return jnp.asarray(np.swapaxes(np.asarray(a), 0, 1))  # [B, T, ...] -> [T, B, ...]

    x, u, mode = by_step(record.states), by_step(record.controls), by_step(record.modes)
    positions, speeds = by_step(record.neighbour_positions), by_step(record.neighbour_velocities)
    tracks, tracked = by_step(record.track_means), by_step(record.tracked)
    scenarios = jax.tree_util.tree_map(jnp.asarray, scenarios)
    drivers = jax.vmap(select_driver, in_axes=(None, 0))(population, jnp.asarray(driver_ids))
    steps = jnp.broadcast_to(jnp.arange(t, dtype=jnp.int32)[:, None], (t, b))

    def per_step(tree):
        return jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (t, *a.shape)), tree)

    rows = []

    def timeit(name, step, xs, carry0):
        """``step(carry, inputs) -> carry`` for ONE episode, vmapped over B inside a scan over T."""
        batched = jax.vmap(step)

        @partial(jax.jit, compiler_options=execution.COMPILER_OPTIONS)
        def run(inputs, c0):
            return jax.lax.scan(lambda c, i: (batched(c, i), None), c0, inputs)[0]

        t0 = time.perf_counter()
        jax.block_until_ready(run(xs, carry0))
        compile_s = time.perf_counter() - t0
        best = min(_timed(lambda: run(xs, carry0)) for _ in range(5))
        rows.append((name, best / (b * t) * 1e6, compile_s))

    def _timed(fn):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        return time.perf_counter() - t0

    # The whole simulate_batch block program.
    run = execution.compiled(simulator._population_episodes, config=config)
    full_args = {"key": jax.random.key(1), "episode_indices": jnp.asarray(idx), "driver_ids": jnp.asarray(driver_ids),
                 "population": population, "vehicle": vehicle, "sensing": sensing}
    t0 = time.perf_counter()
    jax.block_until_ready(run(**full_args))
    compile_s = time.perf_counter() - t0
    full = min(_timed(lambda: run(**full_args)) for _ in range(3))
    rows.append(("full step: one simulate_batch block program (all below, scenarios, labels, recorded outputs)",
                 full / (b * t) * 1e6, compile_s))

    key_words = jax.vmap(lambda i: jax.random.key_data(jax.random.key(i)))(jnp.arange(b))
    block = time_loop.BLOCK_STEPS
    n_blocks = t // block  # n_blocks iterations of a block's draws: the time per B * T is the cost per step

    @partial(jax.jit, compiler_options=execution.COMPILER_OPTIONS)
    def all_draws(words):
        def one_block(c, k):
            frames = k * block + jnp.arange(block, dtype=jnp.int32)
            e = frame_draws.ego_draws(words, frames, 2, 3, jnp.float32)
            s = frame_draws.sensor_draws(words, frames + 1, jnp.float32)
            # every draw is [S, ..., B]: sum all but the episodes
            return c + e.noise.sum((0, 1)) + e.mode_gumbel.sum((0, 1)) + s.noise.sum((0, 1, 2)) + s.uniform.sum(
                (0, 1)), None
        return jax.lax.scan(one_block, jnp.zeros(b), jnp.arange(n_blocks))[0]

    t0 = time.perf_counter()
    jax.block_until_ready(all_draws(key_words))
    compile_s = time.perf_counter() - t0
    best = min(_timed(lambda: all_draws(key_words)) for _ in range(5))
    rows.append(("random draws (counter-based Threefry: ego noise, Gumbel, sensor noise and misses)",
                 best / (b * t) * 1e6, compile_s))

    tracker = time_loop.flat_tracker(sensing[2], b)
    tracks0 = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, tracker.m0_p.shape),
                                     initial_axis_track_carry(tracker))
    sensor_draws = jax.tree_util.tree_map(lambda a: jnp.moveaxis(a, -1, 1),  # [T, ..., B] -> [T, B, ...]
                                          frame_draws.sensor_draws(key_words, jnp.arange(t, dtype=jnp.int32),
                                                                   jnp.float32))
    measure = jax.vmap(time_loop.measure, in_axes=(0, 0, 0, 0, 0, None, None))

    @partial(jax.jit, compiler_options=execution.COMPILER_OPTIONS)
    def sense(inputs, c0):
        def step(c, i):  # as the time loop runs it: measured per episode, tracked on the whole batch
            k, ego, sc, pos, speed, d = i
            meas, detected = time_loop.materialise(k, measure(ego, sc, pos[..., 0], speed[..., 0], d, sensing,
                                                         config.road))
            return time_loop.update_tracks(tracker, c, meas, detected), None
        return jax.lax.scan(step, c0, inputs)[0]

    sense_inputs = (jnp.arange(t), x, per_step(scenarios), positions, speeds, sensor_draws)
    t0 = time.perf_counter()
    jax.block_until_ready(sense(sense_inputs, tracks0))
    compile_s = time.perf_counter() - t0
    best = min(_timed(lambda: sense(sense_inputs, tracks0)) for _ in range(5))
    rows.append(("sensor + 3 per-axis Kalman track updates (flat layout)", best / (b * t) * 1e6, compile_s))

    def feature_step(c, inputs):
        ego, tm, tr = inputs
        return c + features(ego, tm[:, :2], tm[:, 2:], tr, config.road, config.spec).sum()

    timeit("features (slot search + 29 features)", feature_step, (x, tracks, tracked), jnp.zeros(b))

    def context_step(c, inputs):
        ego, tm, tr = inputs
        ctx = environment(ego, tm[:, :2], tm[:, 2:], tr, config.road, config.spec)
        return c + sum(jnp.where(jnp.isfinite(a), a, 0.0) for a in ctx)

    timeit("driving context (slot search + gap)", context_step, (x, tracks, tracked), jnp.zeros(b))

    contexts = jax.jit(jax.vmap(jax.vmap(lambda e, tm, tr: environment(e, tm[:, :2], tm[:, 2:], tr, config.road,
                                                                     config.spec))))(x, tracks, tracked)

    def control_step(c, inputs):
        q, ego, ctx, drv = inputs
        control = controller(q, ego, ctx, drv.controls, vehicle)
        return c + control[0] + control[1]

    timeit("mode controller", control_step, (mode, x, contexts, per_step(drivers)), jnp.zeros(b))

    def vehicle_step(c, inputs):
        ego, control = inputs
        x_next = rk4_step(ego, control, vehicle, config.dt)
        return c + sum(x_next[i] for i in range(8))  # components apart, as the simulator carries them

    timeit("vehicle RK4 step", vehicle_step, (x, u), jnp.zeros(b))

    z = jax.jit(jax.vmap(jax.vmap(lambda e, tm, tr: features(e, tm[:, :2], tm[:, 2:], tr, config.road,
                                                             config.spec))))(x, tracks, tracked)
    gumbel = jax.random.gumbel(jax.random.key(2), (t, b, 3))

    def guard_step(c, inputs):
        zk, q, g, drv = inputs
        return c + jnp.argmax(guard_row_log_probs(drv.guard, zk, driver_step.ALLOWED, q) + g)

    timeit("guard log-probabilities + mode draw", guard_step, (z, mode, gumbel, per_step(drivers)),
           jnp.zeros(b, jnp.int32))

    carry0 = jax.vmap(driver_step.initial_driver_carry, in_axes=(0, 0, None))(scenarios, x[0], config.road)

    def rule_step(c, inputs):
        ego, zk, q, drv = inputs
        next_mode, hold = driver_step.rule_next_mode(drv, c._replace(mode=q), ego, zk, config)
        return c._replace(hold=hold, origin_lane=c.origin_lane + next_mode)

    timeit("rule driver's next mode", rule_step, (x, z, mode, per_step(drivers)), carry0)

    def neighbour_step(c, inputs):
        sc, pos, speed, ego, k = inputs
        p, s = time_loop.move_neighbours(sc, pos[:, 0], speed[:, 0], ego, k * config.dt, config, vehicle)
        return c + p.sum() + s.sum()

    timeit("neighbours: leaders + scripted speed with IDM braking", neighbour_step,
           (per_step(scenarios), positions, speeds, x, steps), jnp.zeros(b))

    def hazard_step(c, inputs):
        sc, pos, ego = inputs
        scene = time_loop.Scene(pos[:, 0], pos[:, 0], None, None, None, None, None)
        collision, off_road = time_loop.hazards(ego, scene, sc, config, vehicle)
        return c + collision + off_road

    timeit("collision and off-road checks", hazard_step, (per_step(scenarios), positions, x), jnp.zeros(b, jnp.int32))

    parts = sum(us for _, us, _ in rows[1:])
    print(f"B = {b} episodes, T = {t} steps, one XLA device ({jax.devices()[0].device_kind})\n")
    print("| piece of the step | us per episode-step | share of the full step | compile [s] |")
    print("|---|---|---|---|")
    for name, us, c in rows:
        print(f"| {name} | {us:.3f} | {us / rows[0][1]:.0%} | {c:.1f} |")
    print(f"| sum of the pieces | {parts:.3f} | {parts / rows[0][1]:.0%} | |")
    print(f"| rest: loop, recorded outputs, sampling, labels, fusion across pieces | {rows[0][1] - parts:.3f} | "
          f"{(rows[0][1] - parts) / rows[0][1]:.0%} | |")


if __name__ == "__main__":
    main()
