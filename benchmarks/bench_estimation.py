"""Benchmark of `estimation` against filterpy and dynamax, measured side by side in one run, float32.

Cases (issue targets in brackets):

- Kalman filter, 4-state constant velocity, 2-D position measurements: one track of 20 000 steps and
  a vmapped batch of 1000 tracks x 1000 steps, against filterpy ``KalmanFilter`` (per step, in a
  Python loop) and dynamax ``lgssm_filter`` on the same data [ratio to dynamax <= 1.0, >= 500x
  filterpy].
- Forward filter, 3 modes, per-step transition matrices: T = 100 000, and a batch of 1000 x 3600
  [<= 1.0x dynamax ``hmm_filter``].
- IMM, 3 modes, a batch of 1000 tracks [>= 100x filterpy ``IMMEstimator`` per track-step].

Compile time (first call minus the median of later calls) is reported apart. Times are medians of
repeats with ``block_until_ready``. Writes ``benchmarks/bench_estimation.json`` and appends a table to
``benchmarks/RESULTS.md``. Run: ``python benchmarks/bench_estimation.py`` (``--quick``: tiny sizes, a
check that it runs, no files written).
"""

from __future__ import annotations

import sys
import time
import warnings
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from common import append_results, machine_description, markdown_table, time_call, write_json

from estimation import (
    IMMParams,
    LinearGaussianSSM,
    constant_velocity,
    hmm_filter,
    imm_filter,
    kalman_filter,
    position_sensor,
)

DT = 0.1
REPEATS = 5
SIZES = {"kf_single": 20_000, "kf_batch": (1000, 1000), "hmm_single": 100_000,
         "hmm_batch": (1000, 3600), "imm_batch": (1000, 500)}
QUICK_SIZES = {"kf_single": 2000, "kf_batch": (20, 100), "hmm_single": 2000,
               "hmm_batch": (20, 100), "imm_batch": (10, 50)}


def _peer(name: str):
    """The peer module, or None when it is not installed."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)
            if name == "filterpy":
                import filterpy.kalman as module
            elif name == "dynamax":
                import dynamax.hidden_markov_model as hmm
                import dynamax.linear_gaussian_ssm as lgssm

                module = (lgssm, hmm)
            else:
                raise ValueError(name)
        return module
    except ImportError:
        return None


def _jax_timing(fn, *args, repeats: int = REPEATS) -> dict:
    """Compile time and median run time (s) of a jitted ``fn(*args)``."""
    start = time.perf_counter()
    jax.block_until_ready(fn(*args))
    first = time.perf_counter() - start
    run = time_call(lambda: jax.block_until_ready(fn(*args)), repeats=repeats)
    return {"compile_s": max(first - run, 0.0), "run_s": run}


def _cv_model():
    motion = constant_velocity(DT, 1.0)
    sensor = position_sensor(0.5)
    return LinearGaussianSSM(jnp.zeros(4), 10.0 * jnp.eye(4), motion.transition_matrix,
                             motion.transition_cov, sensor.emission_matrix, sensor.noise_cov)


def _cv_measurements(rng, shape):
    steps = shape[-2]
    velocity = rng.normal(size=(*shape[:-2], 1, 2)) * 5
    noise = np.cumsum(rng.normal(scale=0.1, size=shape), axis=-2)
    positions = velocity * DT * np.arange(steps)[:, None] + noise
    return (positions + rng.normal(scale=0.5, size=shape)).astype(np.float32)


def _filterpy_kf_per_step(model, ys, steps: int) -> float:
    filterpy = _peer("filterpy")
    kf = filterpy.KalmanFilter(dim_x=4, dim_z=2)
    kf.x = np.asarray(model.initial_mean, np.float64).reshape(4, 1)
    kf.P = np.asarray(model.initial_cov, np.float64)
    kf.F = np.asarray(model.transition_matrix, np.float64)
    kf.Q = np.asarray(model.transition_cov, np.float64)
    kf.H = np.asarray(model.emission_matrix, np.float64)
    kf.R = np.asarray(model.emission_cov, np.float64)
    data = np.asarray(ys[:steps], np.float64)

    def run():
        for y in data:
            kf.predict()
            kf.update(y)

    return time_call(run, repeats=3) / steps


def bench_kalman(rng, results: dict, rows: list, sizes: dict) -> None:
    model = _cv_model()
    steps = sizes["kf_single"]
    tracks, track_steps = sizes["kf_batch"]
    single = jnp.asarray(_cv_measurements(rng, (steps, 2)))
    batch = jnp.asarray(_cv_measurements(rng, (tracks, track_steps, 2)))
    mask = jnp.asarray(rng.uniform(size=batch.shape[:2]) > 0.1)

    ours_single = jax.jit(lambda y: kalman_filter(model, y, nan_is_missing=False))
    ours_batch = jax.jit(jax.vmap(lambda y: kalman_filter(model, y, nan_is_missing=False)))
    ours_masked = jax.jit(jax.vmap(lambda y, m: kalman_filter(model, y, m)))
    timing = {
        "ours_single": _jax_timing(ours_single, single),
        "ours_batch": _jax_timing(ours_batch, batch, repeats=3),
        "ours_batch_masked": _jax_timing(ours_masked, batch, mask, repeats=3),
    }
    single_step = timing["ours_single"]["run_s"] / steps
    batch_step = timing["ours_batch"]["run_s"] / (tracks * track_steps)
    masked_step = timing["ours_batch_masked"]["run_s"] / (tracks * track_steps)

    dynamax = _peer("dynamax")
    dyn_single = dyn_batch = None
    if dynamax is not None:
        lgssm, _ = dynamax
        params = lgssm.inference.make_lgssm_params(
            model.initial_mean, model.initial_cov, model.transition_matrix, model.transition_cov,
            model.emission_matrix, model.emission_cov)
        timing["dynamax_single"] = _jax_timing(jax.jit(lambda y: lgssm.lgssm_filter(params, y)),
                                               single)
        timing["dynamax_batch"] = _jax_timing(
            jax.jit(jax.vmap(lambda y: lgssm.lgssm_filter(params, y))), batch, repeats=3)
        dyn_single = timing["dynamax_single"]["run_s"] / steps
        dyn_batch = timing["dynamax_batch"]["run_s"] / (tracks * track_steps)
    filterpy_step = (_filterpy_kf_per_step(model, np.asarray(single), min(steps, 3000))
                     if _peer("filterpy") else None)
    timing["filterpy_per_step_s"] = filterpy_step
    results["kalman"] = timing

    for label, ours, dyn in (
            (f"KF, 1 track x {steps:,} steps", single_step, dyn_single),
            (f"KF, vmap {tracks} tracks x {track_steps} steps", batch_step, dyn_batch),
            (f"KF, vmap {tracks} x {track_steps}, 10 % of steps missing (masked)", masked_step,
             dyn_batch)):
        rows.append([label, _ns(ours), _peer_cell("dynamax lgssm_filter", dyn),
                     _ratio(ours, dyn), "<= 1.0", _met(ours, dyn, 1.0)])
        rows.append([label, _ns(ours), _peer_cell("filterpy KalmanFilter", filterpy_step),
                     _speedup(filterpy_step, ours), ">= 500x faster",
                     _met_speedup(filterpy_step, ours, 500)])


def _random_log_transitions(rng, shape_prefix, num_modes=3):
    logits = rng.normal(size=(*shape_prefix, num_modes, num_modes)) + 2.0 * np.eye(num_modes)
    return jax.nn.log_softmax(jnp.asarray(logits, jnp.float32), axis=-1)


def _ours_hmm(log_init, batched: bool):
    def run(log_trans, log_lik):
        return hmm_filter(log_init, log_trans, log_lik)

    return jax.jit(jax.vmap(run) if batched else run)


def _dynamax_hmm(hmm_module, init, batched: bool, from_logs: bool):
    def run(trans, log_lik):
        return hmm_module.hmm_filter(init, jnp.exp(trans) if from_logs else trans, log_lik)

    return jax.jit(jax.vmap(run) if batched else run)


def bench_hmm(rng, results: dict, rows: list, sizes: dict) -> None:
    num_modes = 3
    log_init = jnp.log(jnp.ones(num_modes) / num_modes)
    cases = {
        "single": (sizes["hmm_single"], None),
        "batch": (sizes["hmm_batch"][1], sizes["hmm_batch"][0]),
    }
    dynamax = _peer("dynamax")
    timing = {}
    for name, (steps, batch) in cases.items():
        prefix = (steps - 1,) if batch is None else (batch, steps - 1)
        log_trans = _random_log_transitions(rng, prefix, num_modes)
        log_lik = jnp.asarray(rng.normal(size=(*prefix[:-1], steps, num_modes)) * 3, jnp.float32)
        ours = _ours_hmm(log_init, batched=batch is not None)
        repeats = REPEATS if batch is None else 3
        timing[f"ours_{name}"] = _jax_timing(ours, log_trans, log_lik, repeats=repeats)
        sequence_steps = steps * (batch or 1)
        ours_step = timing[f"ours_{name}"]["run_s"] / sequence_steps
        dyn_step = dyn_exp_step = None
        if dynamax is not None:
            _, hmm_module = dynamax
            init = jnp.exp(log_init)
            on_probs = _dynamax_hmm(hmm_module, init, batch is not None, from_logs=False)
            on_logs = _dynamax_hmm(hmm_module, init, batch is not None, from_logs=True)
            trans = jax.block_until_ready(jnp.exp(log_trans))
            timing[f"dynamax_{name}"] = _jax_timing(on_probs, trans, log_lik, repeats=repeats)
            timing[f"dynamax_{name}_from_logs"] = _jax_timing(on_logs, log_trans, log_lik,
                                                              repeats=repeats)
            dyn_step = timing[f"dynamax_{name}"]["run_s"] / sequence_steps
            dyn_exp_step = timing[f"dynamax_{name}_from_logs"]["run_s"] / sequence_steps
            del trans
        label = (f"forward filter, 3 modes, T = {steps:,}" if batch is None
                 else f"forward filter, 3 modes, vmap {batch} x {steps}")
        rows.append([label, _ns(ours_step), _peer_cell("dynamax hmm_filter (probabilities given)",
                                                        dyn_step),
                     _ratio(ours_step, dyn_step), "<= 1.0", _met(ours_step, dyn_step, 1.0)])
        rows.append([label, _ns(ours_step),
                     _peer_cell("dynamax hmm_filter (exp of the same log matrices inside)",
                                dyn_exp_step),
                     _ratio(ours_step, dyn_exp_step), "<= 1.0", _met(ours_step, dyn_exp_step, 1.0)])
        del log_trans, log_lik
    results["hmm"] = timing


def _imm_setup(num_modes=3):
    motion = constant_velocity(DT, 1.0)
    scales = jnp.array([0.05, 1.0, 20.0])[:num_modes]
    return IMMParams(
        log_initial_mode_probs=jnp.log(jnp.ones(num_modes) / num_modes),
        initial_means=jnp.zeros((num_modes, 4)),
        initial_covs=jnp.tile(10.0 * jnp.eye(4), (num_modes, 1, 1)),
        transition_matrices=jnp.tile(motion.transition_matrix, (num_modes, 1, 1)),
        transition_covs=scales[:, None, None] * motion.transition_cov,
        emission_matrices=jnp.tile(jnp.eye(2, 4), (num_modes, 1, 1)),
        emission_covs=jnp.tile(0.25 * jnp.eye(2), (num_modes, 1, 1)))


def _filterpy_imm_per_step(params: IMMParams, transition, ys, steps: int) -> float:
    filterpy = _peer("filterpy")
    filters = []
    for k in range(params.initial_means.shape[0]):
        kf = filterpy.KalmanFilter(dim_x=4, dim_z=2)
        kf.x = np.asarray(params.initial_means[k], np.float64).reshape(4, 1)
        kf.P = np.asarray(params.initial_covs[k], np.float64)
        kf.F = np.asarray(params.transition_matrices[k], np.float64)
        kf.Q = np.asarray(params.transition_covs[k], np.float64)
        kf.H = np.asarray(params.emission_matrices[k], np.float64)
        kf.R = np.asarray(params.emission_covs[k], np.float64)
        filters.append(kf)
    mu = np.exp(np.asarray(params.log_initial_mode_probs, np.float64))
    imm = filterpy.IMMEstimator(filters, mu, np.asarray(transition, np.float64))
    data = np.asarray(ys[:steps], np.float64)

    def run():
        for y in data:
            imm.predict()
            imm.update(y)

    return time_call(run, repeats=3) / steps


def bench_imm(rng, results: dict, rows: list, sizes: dict) -> None:
    num_modes = 3
    tracks, steps = sizes["imm_batch"]
    params = _imm_setup(num_modes)
    transition = np.full((num_modes, num_modes), 0.02) + np.eye(num_modes) * (1 - 0.02 * num_modes)
    log_trans = jnp.log(jnp.asarray(transition, jnp.float32))
    ys = jnp.asarray(_cv_measurements(rng, (tracks, steps, 2)))
    ours = jax.jit(jax.vmap(lambda y: imm_filter(params, log_trans, y)))
    timing = {"ours_batch": _jax_timing(ours, ys, repeats=3)}
    ours_step = timing["ours_batch"]["run_s"] / (tracks * steps)
    filterpy_step = (_filterpy_imm_per_step(params, transition, np.asarray(ys[0]), steps)
                     if _peer("filterpy") else None)
    timing["filterpy_per_step_s"] = filterpy_step
    results["imm"] = timing
    rows.append([f"IMM, 3 modes, vmap {tracks} tracks x {steps} steps", _ns(ours_step),
                 _peer_cell("filterpy IMMEstimator", filterpy_step),
                 _speedup(filterpy_step, ours_step), ">= 100x faster",
                 _met_speedup(filterpy_step, ours_step, 100)])


def _ns(seconds):
    return f"{seconds * 1e9:,.1f} ns"


def _peer_cell(name, seconds):
    return f"{name}: not installed" if seconds is None else f"{name}: {_ns(seconds)}"


def _ratio(ours, peer):
    return "n/a" if peer is None else f"{ours / peer:.2f}"


def _speedup(peer, ours):
    return "n/a" if peer is None else f"{peer / ours:,.0f}x faster"


def _met(ours, peer, limit):
    return "n/a" if peer is None else ("yes" if ours / peer <= limit else "no")


def _met_speedup(peer, ours, factor):
    return "n/a" if peer is None else ("yes" if peer / ours >= factor else "no")


def main(argv: list[str] | None = None) -> None:
    """Run every case; ``--quick`` runs tiny sizes as a check and writes no result files."""
    args = sys.argv[1:] if argv is None else argv
    quick = "--quick" in args
    if jax.config.jax_enable_x64:
        raise SystemExit("run in float32: unset JAX_ENABLE_X64")
    sizes = QUICK_SIZES if quick else SIZES
    rng = np.random.default_rng(0)
    machine = machine_description()
    results: dict = {"machine": machine, "dtype": "float32", "repeats": REPEATS, "sizes": sizes}
    rows: list = []
    bench_kalman(rng, results, rows, sizes)
    bench_hmm(rng, results, rows, sizes)
    bench_imm(rng, results, rows, sizes)
    compile_rows = [[case, key, f"{value['compile_s']:.2f} s"]
                    for case, entries in results.items() if isinstance(entries, dict)
                    for key, value in entries.items() if isinstance(value, dict)
                    and "compile_s" in value]
    results["table"] = rows
    table = markdown_table(["case", "ours, per sequence-step", "peer, same run", "ratio / speed-up",
                            "target", "met"], rows)
    compile_table = markdown_table(["case", "function", "compile time"], compile_rows)
    if not quick:
        write_json("bench_estimation", results)
        notes = (NOTES + "\n\nCompile times (first call minus later calls):\n\n" + compile_table)
        append_results("estimation", machine, table, notes)
    print(table)
    print()
    print(compile_table)


NOTES = """\
Per sequence-step times are medians of repeats, float32, in one process. filterpy runs predict() +
update() per step in a Python loop over a few thousand steps (without its log-likelihood, which costs
more); dynamax and ours are jitted. Our Kalman filter returns more than dynamax's (innovations, innovation
covariances and per-step log-likelihoods besides the filtered means, covariances and log-likelihood)
and, fully observed, is called with nan_is_missing=False so that the covariance recursion is shared by
the batch; the masked row shows the per-track cost when tracks miss detections, which dynamax cannot
represent.
Our forward filter works in log space throughout (exact for transitions below exp(-87), which float32
probabilities cannot hold, and with finite gradients where a probability-space filter overflows);
dynamax's works on probabilities, so it is shown both with the probabilities precomputed and with
exp() of the same log matrices inside the timed call. A log-space step costs K^2 exponentials and
K + 1 logs inside the loop against K exponentials and one log for a probability-space step: that, not
the bookkeeping, is the gap. A single Kalman track is bound by the cost of one iteration of XLA's CPU
while loop (about a microsecond), so the 500x over filterpy needs batching; batched and fully
observed, most of the time is writing the shared covariances that vmap copies into every track."""


if __name__ == "__main__":
    main()
