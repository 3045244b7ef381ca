"""The data-parallel joint fit: the same small fit (same seed) on one device, on 2 host devices of one process, and in
2 processes of one device each (``jax.distributed`` on localhost) gives the same parameters, and so does
``hybrid-intent fit-recorded`` in 2 processes; zero-weight padding changes nothing; a bad ``devices`` argument is
named.

Tolerance: the sharded fits sum each minibatch's loss in another order than one device (two partial sums, then
their sum), so the parameters differ by float32 rounding carried through the Adam and L-BFGS steps. They must agree
within ``RTOL`` of each leaf's largest magnitude (plus ``ATOL``), and the per-step losses within ``LOSS_RTOL``. The
two sharded runs sum in the same order, so they agree exactly with each other, as the processes do among themselves.

Run as a script (``--worker host`` or ``--worker processes``) it is the child of those tests: it fits the same small
problem over every device it sees and prints the result as one JSON line.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]
if str(ROOT) not in sys.path:  # run as a script by the tests below
    sys.path.insert(0, str(ROOT))

RTOL, ATOL, LOSS_RTOL = 1e-5, 1e-6, 1e-6
N_EPISODES, N_VALIDATION, N_FRAMES = 5, 3, 40
FIT_OPTIONS = dict(objective="supervised", n_steps=4, batch_size=3, eval_every=1, seed=3)
"""Five training episodes in minibatches of three: over two devices a minibatch is padded to four with a zero-weight
episode. The fits on 2 host devices stop after Adam; the fits in 2 processes go on with 2 L-BFGS iterations over
the full batch (padded to six) and keep the best of the validation losses (three episodes, padded to four): the
polish is the slowest program to compile, so it is compiled for one of the two configurations only."""
RESULT = "DATA_PARALLEL_FIT "


def small_problem(validation: bool = False):
    """``(model, train)``, or ``(model, train, validation)``: an unfitted switching-emission ``HybridModel`` (the
    cheaper emission to compile) and ``N_EPISODES`` (then ``N_VALIDATION``) labelled episodes of ``N_FRAMES`` frames
    at 60 Hz, made with numpy from a fixed seed: a car keeping its lane, preparing, then drifting to the left lane,
    with three neighbours."""
    from hybrid.models.hybrid_model import HybridModel

    rng = np.random.default_rng(7)
    model = HybridModel(emission="switching")
    e, t, dt = N_EPISODES + N_VALIDATION, N_FRAMES, 1 / 60
    time = np.arange(t) * dt
    speed = rng.uniform(16, 20, (e, 1))
    change_at = rng.integers(20, 30, (e, 1))
    frame = np.arange(t)[None, :]
    labels = np.where(frame < change_at - 10, 0, np.where(frame < change_at, 1, 2)).astype(np.int32)
    vy = np.where(labels == 2, 1.2, 0.0) + rng.normal(0, 0.05, (e, t))
    states = np.zeros((e, t, 8), np.float32)
    states[..., 0] = speed * time
    states[..., 1] = 1.85 + np.cumsum(vy, axis=1) * dt
    states[..., 3] = speed + rng.normal(0, 0.1, (e, t))
    states[..., 4] = vy
    states[..., 2] = np.arctan2(vy, speed) + rng.normal(0, 1e-3, (e, t))
    positions = np.zeros((e, t, 3, 2), np.float32)
    velocities = np.zeros((e, t, 3, 2), np.float32)
    lead_speed = speed - rng.uniform(1, 4, (e, 1))
    positions[:, :, 0, 0], positions[:, :, 0, 1], velocities[:, :, 0, 0] = 30 + lead_speed * time, 1.85, lead_speed
    for i, x0 in ((1, -40.0), (2, 60.0)):
        positions[:, :, i, 0], positions[:, :, i, 1], velocities[:, :, i, 0] = x0 + 22 * time, 5.55, 22.0
    present = np.ones((e, t, 3), bool)
    episodes = model.episodes(states, positions, velocities, present, labels=labels)
    train = jax.tree_util.tree_map(lambda a: a[:N_EPISODES], episodes)
    from hybrid.core.features import fit_normaliser

    model.normaliser = fit_normaliser(np.asarray(train.features))
    if validation:
        return model, train, jax.tree_util.tree_map(lambda a: a[N_EPISODES:], episodes)
    return model, train


def run_fit(devices, polish: bool) -> dict:
    """The small fit over ``devices`` (``hybrid.core.fitting.fit``), Adam only or (``polish``) with validation
    episodes and the L-BFGS polish: flat parameters and the losses of the history."""
    from hybrid.core.fitting import fit

    model, train, validation = small_problem(validation=True)
    options = dict(validation=validation, polish_steps=2) if polish else dict(polish_steps=0)
    params, history = fit(model.params, model.config, model.vehicle, model.normaliser, train, devices=devices,
                          **FIT_OPTIONS, **options)
    leaves = jax.tree_util.tree_leaves(params)
    return {"leaves": [np.asarray(a, np.float64).ravel().tolist() for a in leaves],
            "train_loss": [float(v) for v in history.train_loss], "val_loss": [float(v) for v in history.val_loss],
            "best_step": history.best_step,
            "on_default_device": all(a.devices() == {jax.local_devices()[0]} for a in leaves)}


def _worker(kind: str) -> None:
    if kind == "processes":
        from hybrid.sim.processes import start_processes

        start_processes()
    result = run_fit(jax.devices(), polish=kind == "processes")
    from hybrid.core.data_parallel import episode_mesh, episode_sharding, pad_episodes, place

    model, train = small_problem()
    split = place(pad_episodes(train, len(jax.devices())), episode_sharding(episode_mesh()))
    result.update(devices=len(jax.devices()), processes=jax.process_count(),
                  rows_per_device=sorted({s.data.shape[0] for s in split.states.addressable_shards}))
    if kind == "processes":  # a batch spread over the processes is refused: each process passes the whole batch
        from hybrid.core.data_parallel import place_local
        from hybrid.core.fitting import fit

        mine = jax.tree_util.tree_map(lambda a: np.asarray(a)[3 * jax.process_index():][:3],
                                      pad_episodes(train, 2))
        try:
            fit(model.params, model.config, model.vehicle, model.normaliser, place_local(mine, episode_mesh()),
                devices=jax.devices(), n_steps=1)
        except ValueError as err:
            result["spread_batch_error"] = str(err)
    print(RESULT + json.dumps(result), flush=True)


def _result(stdout: str) -> dict:
    lines = [line for line in stdout.splitlines() if line.startswith(RESULT)]
    assert lines, f"no result line in the child's output: {stdout[-2000:]}"
    return json.loads(lines[-1][len(RESULT):])


def assert_same_fit(got: dict, expected: dict, exact: bool = False) -> None:
    """Parameters within ``RTOL`` of each leaf's largest magnitude plus ``ATOL``, losses within ``LOSS_RTOL``."""
    assert len(got["leaves"]) == len(expected["leaves"])
    for i, (a, b) in enumerate(zip(got["leaves"], expected["leaves"], strict=True)):
        a, b = np.asarray(a), np.asarray(b)
        if exact:
            np.testing.assert_array_equal(a, b, err_msg=f"leaf {i}")
        else:
            np.testing.assert_allclose(a, b, rtol=0, atol=ATOL + RTOL * np.max(np.abs(b), initial=0.0),
                                       err_msg=f"leaf {i}")
    for key in ("train_loss", "val_loss"):
        np.testing.assert_allclose(got[key], expected[key], rtol=0 if exact else LOSS_RTOL, err_msg=key)
    assert got["best_step"] == expected["best_step"]


@pytest.fixture(scope="module")
def one_device_adam():
    return run_fit(None, polish=False)


@pytest.fixture(scope="module")
def one_device_polished():
    return run_fit(None, polish=True)


def test_two_host_devices_give_the_parameters_of_one(one_device_adam):
    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=2", "JAX_PLATFORMS": "cpu",
           "PYTHONPATH": os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")]))}
    for name in ("JAX_COORDINATOR_ADDRESS", "JAX_NUM_PROCESSES", "JAX_PROCESS_ID"):
        env.pop(name, None)
    proc = subprocess.run([sys.executable, __file__, "--worker", "host"], capture_output=True, text=True, env=env,
                          cwd=ROOT, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    got = _result(proc.stdout)
    assert (got["devices"], got["processes"], got["rows_per_device"]) == (2, 1, [3])
    assert got["on_default_device"]
    assert_same_fit(got, one_device_adam)


def test_two_processes_give_the_parameters_of_one_and_the_same_in_each(one_device_polished):
    from tests.hybrid.multiprocess import check_all_succeeded, run_processes

    results = run_processes([__file__, "--worker", "processes"], n=2, timeout=600)
    check_all_succeeded(results)
    first, second = (_result(r.stdout) for r in results)
    assert (first["devices"], first["processes"], first["rows_per_device"]) == (2, 2, [3])
    assert first["on_default_device"] and second["on_default_device"]
    assert len(first["val_loss"]) == FIT_OPTIONS["n_steps"] + 1  # the polish was kept and recorded
    assert "train: pass the whole batch of episodes in every process" in first.get("spread_batch_error", "")
    assert_same_fit(second, first, exact=True)
    assert_same_fit(first, one_device_polished)


def test_fit_recorded_in_two_processes_fits_the_model_of_one_and_process_0_writes(fit_recorded_run, tmp_path):
    """``hybrid-intent fit-recorded`` with the process options from the environment, as the README launches it,
    against the session's one-process run of the same command (`fit_recorded_run`)."""
    from hybrid.models.hybrid_model import HybridModel
    from tests.hybrid.conftest import FIT_RECORDED_FAST
    from tests.hybrid.multiprocess import check_all_succeeded, run_processes

    code, prefix, one = fit_recorded_run
    assert code == 0
    two = tmp_path / "two"
    results = run_processes(["-m", "hybrid", "fit-recorded", "--highd", str(prefix.parent), "--max-figures", "1",
                             "--out", str(two), *FIT_RECORDED_FAST], n=2, timeout=600)
    check_all_succeeded(results)
    assert "over 2 devices" in results[0].stdout and f"wrote {two}" in results[0].stdout
    last_line = results[1].stdout.strip().splitlines()[-1]
    assert last_line == f"process 1 of 2: fitted over 2 devices; process 0 writes {two}"
    assert sorted(p.relative_to(two) for p in two.rglob("*")) == sorted(p.relative_to(one) for p in one.rglob("*"))
    fitted, expected = HybridModel.load(two / "model.npz"), HybridModel.load(one / "model.npz")
    for a, b in zip(jax.tree_util.tree_leaves(fitted.params), jax.tree_util.tree_leaves(expected.params),
                    strict=True):
        np.testing.assert_allclose(a, b, rtol=0, atol=ATOL + RTOL * float(np.max(np.abs(b), initial=0.0)))
    assert fitted.likelihood_temperature == pytest.approx(expected.likelihood_temperature, rel=1e-4)


def test_zero_weight_padding_changes_neither_the_loss_nor_its_gradient():
    from hybrid.core.data_parallel import pad_episodes
    from hybrid.core.fitting import objective_loss

    model, train = small_problem()
    padded = pad_episodes(train, 4)
    assert padded.states.shape[0] == 8 and float(jnp.sum(padded.weights[N_EPISODES:])) == 0.0
    np.testing.assert_array_equal(padded.states[N_EPISODES:], np.repeat(train.states[:1], 3, axis=0))

    @jax.jit
    def loss_and_grad(params, batch):
        return jax.value_and_grad(objective_loss)(params, batch, jnp.float32(200.0), model.vehicle,
                                                   model.normaliser, model.config, "supervised", l2=1e-3)

    value, grad = loss_and_grad(model.params, train)
    padded_value, padded_grad = loss_and_grad(model.params, padded)
    # the loss and the gradient sum the episodes' contributions over a longer axis, which may round differently in
    # the last bit (the padded episodes add exact zeros)
    assert np.isfinite(float(value))
    np.testing.assert_allclose(float(padded_value), float(value), rtol=2e-7)
    for a, b in zip(jax.tree_util.tree_leaves(padded_grad), jax.tree_util.tree_leaves(grad), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-9)
    assert pad_episodes(train, 5) is train


def test_padding_keeps_host_arrays_on_the_host():
    from hybrid.core.data_parallel import pad_episodes

    _, train = small_problem()
    host = jax.tree_util.tree_map(np.asarray, train)
    padded = pad_episodes(host, 3)
    assert all(isinstance(a, np.ndarray) for a in jax.tree_util.tree_leaves(padded))
    assert padded.weights.shape == (6, N_FRAMES - 1) and not padded.weights[N_EPISODES:].any()
    with pytest.raises(ValueError, match="multiple must be an int >= 1"):
        pad_episodes(host, 0)


@pytest.mark.parametrize(("devices", "error", "message"), [
    (2, TypeError, "devices must be None, a jax.sharding.Mesh or a sequence of jax devices, got int"),
    ("cpu", TypeError, "got str"),
    ([], ValueError, "devices is empty"),
    (["cpu:0"], TypeError, r"devices\[0\] must be a jax.Device"),
    ("twice", ValueError, "lists a device more than once"),
    ("2-d mesh", ValueError, "a mesh for the episode axis has one axis"),
])
def test_a_bad_devices_argument_is_named(devices, error, message):
    from jax.sharding import Mesh

    from hybrid.core.fitting import fit

    if devices == "twice":
        devices = [jax.devices()[0]] * 2
    elif devices == "2-d mesh":
        devices = Mesh(np.array(jax.devices()[:1]).reshape(1, 1), ("a", "b"))
    model, train = small_problem()
    with pytest.raises(error, match=message):
        fit(model.params, model.config, model.vehicle, model.normaliser, train, devices=devices, n_steps=1)


if __name__ == "__main__":
    _worker(sys.argv[sys.argv.index("--worker") + 1])
