"""Benchmark of the hybrid model, float32, one run: static guard fit against scikit-learn, the joint supervised fit,
and posterior throughput.

* Guard fit: the study's static multinomial logistic classifier on 10^6 frames x 29 features, 3 modes, against
  scikit-learn ``LogisticRegression(lbfgs)`` with the same C on the same standardised features [ratio <= 1.0].
* Joint supervised fit (guard + mode dynamics) on 10^6 labelled steps [target < 60 s], for the one-step and the
  switching state-space emission.
* Posterior (filter + smoother + Viterbi) over 1000 episodes x 3600 steps [target >= 10 M steps/s], on one
  XLA device and sharded over all host devices, for both emissions (the switching one: IMM filter, Kim's
  smoother, Viterbi over the IMM's per-mode likelihoods).

    python benchmarks/bench_hybrid.py [--quick]
"""

from __future__ import annotations

import argparse
import os
import sys
import time

os.environ["XLA_FLAGS"] = (
    os.environ.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={os.cpu_count() or 1}"
).strip()

import jax
import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
sys.path.insert(0, os.path.dirname(HERE))

from common import append_results, machine_description, markdown_table, time_call, write_json  # noqa: E402

from hybrid.core.static_classifier import fit_static  # noqa: E402
from hybrid.models.hybrid_model import HybridModel  # noqa: E402
from tests.hybrid.scenarios import simulate_episodes, true_model  # noqa: E402


def block(tree):
    return jax.tree_util.tree_map(lambda a: a.block_until_ready(), tree)


SKLEARN_TOL = 1e-4
"""scikit-learn's default ``LogisticRegression(tol=...)``."""


def bench_static(features, labels, c=1.0):
    from sklearn.linear_model import LogisticRegression
    from sklearn.preprocessing import StandardScaler

    def log_loss(y, log_probs):
        # mean negative log-likelihood in float64 without clipping (sklearn's log_loss clips float32 input at
        # float32 eps, which would favour whichever model returns float32)
        log_probs = np.asarray(log_probs, np.float64)
        log_probs = log_probs - np.logaddexp.reduce(log_probs, axis=1, keepdims=True)
        return float(-np.mean(log_probs[np.arange(len(y)), y]))

    z = StandardScaler().fit_transform(features).astype(np.float32)
    t0 = time.perf_counter()
    sk = LogisticRegression(C=c, max_iter=1000).fit(z, labels)
    sk_s = time.perf_counter() - t0
    sk_loss = log_loss(labels, sk.predict_log_proba(z.astype(np.float64)))
    t0 = time.perf_counter()
    block(fit_static(z, labels, 3, c=c))
    first = time.perf_counter() - t0
    run_s = time_call(lambda: block(fit_static(z, labels, 3, c=c)), repeats=3)
    params, _, iters = fit_static(z, labels, 3, c=c)
    from hybrid.core.static_classifier import static_log_probs

    ours_loss = log_loss(labels, static_log_probs(params, z))
    # scikit-learn stops its lbfgs at a largest gradient component of tol = 1e-4 (its default); stopping at a
    # gradient norm of 1e-4 (never before that) compares the two at the peer's own stopping rule
    block(fit_static(z, labels, 3, c=c, tol=SKLEARN_TOL))
    peer_tol_s = time_call(lambda: block(fit_static(z, labels, 3, c=c, tol=SKLEARN_TOL)), repeats=3)
    peer_tol_params, _, peer_tol_iters = fit_static(z, labels, 3, c=c, tol=SKLEARN_TOL)
    return {
        "at_sklearn_tol": {"tol": SKLEARN_TOL, "ours_s": peer_tol_s, "iterations": int(peer_tol_iters),
                           "ours_log_loss": log_loss(labels, static_log_probs(peer_tol_params, z))},
        "n": len(labels),
        "sklearn_s": sk_s,
        "sklearn_log_loss": sk_loss,
        "ours_s": run_s,
        "ours_compile_s": max(first - run_s, 0.0),
        "ours_log_loss": ours_loss,
        "iterations": int(iters),
    }


def bench_joint(batch, n_steps, polish, emission):
    model = HybridModel(emission=emission)
    options = dict(objective="supervised", n_steps=n_steps, batch_size=16, l2=1e-4, polish_steps=polish)
    t0 = time.perf_counter()
    model.fit(batch, **options)
    first = time.perf_counter() - t0
    model = HybridModel(emission=emission)
    t0 = time.perf_counter()
    model.fit(batch, **options)
    second = time.perf_counter() - t0
    return model, {
        "steps": int(np.asarray(batch.weights).sum()),
        "adam_steps": n_steps,
        "polish_steps": polish,
        "first_fit_s": first,
        "fit_s": second,
        "compile_s": max(first - second, 0.0),
        "final_loss": model.history.train_loss[-1],
    }


def bench_posterior(model, batch):
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    n_steps = int(np.prod(batch.weights.shape))
    out = {}
    devices = jax.devices()
    t0 = time.perf_counter()
    block(model.posterior(batch))
    first = time.perf_counter() - t0
    one = time_call(lambda: block(model.posterior(batch)), repeats=3)
    out["one_device"] = {"s": one, "rate": n_steps / one, "compile_s": max(first - one, 0.0)}
    if len(devices) > 1 and batch.states.shape[0] % len(devices) == 0:
        mesh = Mesh(np.array(devices), ("episodes",))
        sharded = jax.device_put(batch, NamedSharding(mesh, PartitionSpec("episodes")))
        block(model.posterior(sharded))
        s = time_call(lambda: block(model.posterior(sharded)), repeats=3)
        out["sharded"] = {"s": s, "rate": n_steps / s, "devices": len(devices)}
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="a tenth of the sizes, for a smoke run")
    ap.add_argument("--no-results", action="store_true", help="do not append to RESULTS.md")
    args = ap.parse_args()
    scale = 10 if args.quick else 1
    truth = true_model()

    n_fit_episodes, n_frames = 1112 // scale, 900  # ~10^6 steps
    t0 = time.perf_counter()
    states, modes, pos, vel, present = simulate_episodes(truth, n_fit_episodes, n_frames, seed=1)
    model = HybridModel()
    batch = model.episodes(states, pos, vel, present, labels=modes)
    data_s = time.perf_counter() - t0
    features = np.asarray(batch.features).reshape(-1, batch.features.shape[-1])
    static = bench_static(features, modes.reshape(-1))
    emissions = ("one_step", "switching")
    fits = {e: bench_joint(batch, n_steps=300, polish=30, emission=e) for e in emissions}
    del batch, features

    n_post, t_post = 1000 // scale, 3600
    states, modes, pos, vel, present = simulate_episodes(truth, n_post, t_post, seed=2)
    post_batch = fits["one_step"][0].episodes(states, pos, vel, present)
    del states, pos, vel, present
    posteriors = {e: bench_posterior(fits[e][0], post_batch) for e in emissions}

    rows = [
        [
            "static guard fit, 10^6 x 29 (ours L-BFGS vs scikit-learn lbfgs)",
            f"{static['ours_s']:.2f} s (compile {static['ours_compile_s']:.1f} s), "
            f"log-loss {static['ours_log_loss']:.5f}",
            f"{static['sklearn_s']:.2f} s, log-loss {static['sklearn_log_loss']:.5f}",
            f"{static['ours_s'] / static['sklearn_s']:.2f}x (target <= 1.0)",
        ],
        [
            f"the same, ours stopped at scikit-learn's tolerance (gradient norm {static['at_sklearn_tol']['tol']:g}, "
            f"{static['at_sklearn_tol']['iterations']} iterations; default 1e-7, {static['iterations']})",
            f"{static['at_sklearn_tol']['ours_s']:.2f} s, log-loss {static['at_sklearn_tol']['ours_log_loss']:.5f}",
            f"{static['sklearn_s']:.2f} s, log-loss {static['sklearn_log_loss']:.5f}",
            f"{static['at_sklearn_tol']['ours_s'] / static['sklearn_s']:.2f}x (target <= 1.0)",
        ],
    ]
    for emission in emissions:
        joint, posterior = fits[emission][1], posteriors[emission]
        rows += [
            [
                f"joint supervised fit ({emission}), {joint['steps']:,} steps "
                f"({joint['adam_steps']} Adam + {joint['polish_steps']} L-BFGS)",
                f"{joint['fit_s']:.1f} s (+ {joint['compile_s']:.0f} s compile on the first fit)",
                "-",
                "target < 60 s",
            ],
            [
                f"posterior ({emission}), {n_post} x {t_post} steps, one device",
                f"{posterior['one_device']['rate'] / 1e6:.2f} M steps/s",
                "-",
                "target >= 10 M steps/s",
            ],
        ]
        if "sharded" in posterior:
            rows.append(
                [
                    f"posterior ({emission}), sharded over {posterior['sharded']['devices']} host devices",
                    f"{posterior['sharded']['rate'] / 1e6:.2f} M steps/s",
                    "-",
                    "target >= 10 M steps/s",
                ]
            )
    table = markdown_table(["what", "hybrid-intent", "peer", "ratio / target"], rows)
    notes = (
        f"Data: episodes sampled from the test suite's ground-truth driver (three neighbours, 60 Hz); "
        f"simulating and packaging the fit data took {data_s:.0f} s. The one-step posterior includes the "
        f"mode-dynamics likelihood (one closed-loop RK4 step per mode and frame), the guard, the forward-backward "
        f"smoother and Viterbi; the switching posterior the mode targets, the guard, the IMM filter over the "
        f"3-state lateral model, Kim's smoother and Viterbi."
    )
    payload = {
        "machine": machine_description(),
        "static": static,
        "joint": {e: fits[e][1] for e in emissions},
        "posterior": posteriors,
        "quick": args.quick,
    }
    print(table)
    print(notes)
    write_json("bench_hybrid", payload)
    if not args.no_results:
        append_results("Hybrid model: guard fit, joint fit, posterior", payload["machine"], table, notes)


if __name__ == "__main__":
    main()
