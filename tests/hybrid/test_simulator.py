"""The batch simulator and the synthetic driver datasets (issue: simulator and datasets)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import numpy as np
import pytest

from dynamics.controllers import CHANGE, KEEP, PREPARE
from hybrid.data.inputs import dataset_features
from hybrid.metrics import lane_changes
from hybrid.sim.config import SimulatorConfig
from hybrid.sim.drivers import (
    DEFAULT_POPULATION,
    GAP_ACCEPTANCE,
    OUT_OF_FAMILY_POPULATION,
    DriverTraits,
    driver_params,
    population_table,
    stack_drivers,
)
from hybrid.sim.generate import session_plan, simulate_dataset, summarise
from hybrid.sim.labelling import MAX_DELAY, MIN_DELAY, LabellingParams, human_labels
from hybrid.sim.scenarios import ScenarioConfig
from hybrid.sim.simulator import simulate_batch
from hybrid.study.table_one import study_table

ROOT = Path(__file__).resolve().parents[2]
CHUNK = 50


@pytest.fixture(scope="module")
def study_data():
    """Five drivers, two sessions of ten one-minute episodes each (100 episodes, 1.7 h at 60 Hz)."""
    return simulate_dataset(0, session_plan(5, 2, 10 / 60), episodes_per_chunk=CHUNK)


def _runs(values):
    """``(start, end, value)`` of the constant runs of a 1-D array."""
    values = np.asarray(values)
    edges = np.flatnonzero(np.diff(values)) + 1
    starts = np.r_[0, edges]
    ends = np.r_[edges, len(values)]
    return [(int(s), int(e), int(values[s])) for s, e in zip(starts, ends, strict=True)]


def test_population_table_lists_every_driver():
    table = population_table(DEFAULT_POPULATION + OUT_OF_FAMILY_POPULATION)
    assert len(table.splitlines()) == 2 + 7
    assert "gap_acceptance" in table and "late presser" in table


def test_driver_traits_are_checked():
    with pytest.raises(ValueError, match="abort_headway"):
        driver_params(DriverTraits(prepare_headway=2.0, abort_headway=1.5))
    with pytest.raises(ValueError, match="change_duration"):
        driver_params(DriverTraits(change_duration=0.0))
    with pytest.raises(ValueError, match="kind"):
        driver_params(DriverTraits(kind=7))


def test_same_seed_same_data_and_episodes_independent_of_batch(study_data):
    population = stack_drivers(DEFAULT_POPULATION)
    key = jax.random.key(0)
    plan = session_plan(5, 2, 10 / 60)
    # Episodes 50..99 are the second chunk of the fixture; simulated alone they must come out the same.
    idx = plan.episode[CHUNK:]
    _, record = simulate_batch(key, idx, plan.driver[CHUNK:], population)
    rows = np.isin(study_data.frames["episode"], idx)
    states = np.stack([study_data.frames[f"ego_{n}"][rows] for n in ("px", "py", "psi", "vx")], axis=-1)
    np.testing.assert_array_equal(record.states[..., :4].reshape(-1, 4), states)
    np.testing.assert_array_equal(record.labels.reshape(-1), study_data.frames["label"][rows])
    _, other = simulate_batch(jax.random.key(1), idx[:CHUNK], plan.driver[CHUNK:], population)
    assert not np.array_equal(other.states, record.states)


def test_results_are_bitwise_identical_on_one_and_four_host_devices(tmp_path):
    script = textwrap.dedent(
        """
        import sys, jax, numpy as np
        from hybrid.sim.drivers import DEFAULT_POPULATION, stack_drivers
        from hybrid.sim.scenarios import ScenarioConfig
        from hybrid.sim.config import SimulatorConfig
        from hybrid.sim.simulator import simulate_batch
        config = SimulatorConfig(scenario=ScenarioConfig(duration=20.0))
        _, rec = simulate_batch(jax.random.key(3), np.arange(10), np.arange(10) % 5,
                                stack_drivers(DEFAULT_POPULATION), config)
        np.savez(sys.argv[1], devices=len(jax.devices()), states=rec.states, modes=rec.modes, labels=rec.labels,
                 tracks=rec.track_means, measurements=rec.measurements)
        """
    )
    outputs = {}
    for count in (1, 4):
        env = {**os.environ, "XLA_FLAGS": f"--xla_force_host_platform_device_count={count}",
               "JAX_PLATFORMS": "cpu", "PYTHONPATH": str(ROOT)}
        out = tmp_path / f"run{count}.npz"
        subprocess.run([sys.executable, "-c", script, str(out)], check=True, env=env, cwd=ROOT, timeout=600)
        outputs[count] = np.load(out)
    assert int(outputs[1]["devices"]) == 1 and int(outputs[4]["devices"]) == 4
    for name in ("states", "modes", "labels", "tracks", "measurements"):
        a, b = outputs[1][name], outputs[4][name]
        assert a.tobytes() == b.tobytes(), name


def test_labels_differ_from_true_modes_only_as_the_labelling_model_says(study_data):
    f = study_data.frames
    bounds = study_data.episode_bounds
    dt = study_data.dt
    # A press lands between MIN_DELAY and MAX_DELAY after its transition, or (keeping presses in order) no
    # later than the press before it: allow twice MAX_DELAY for that.
    lo, hi = round(MIN_DELAY / dt), 2 * round(MAX_DELAY / dt)
    n_prepare = n_prepare_labels = 0
    for e in range(study_data.n_episodes):
        modes = f["mode"][bounds[e]:bounds[e + 1]]
        labels = f["label"][bounds[e]:bounds[e + 1]]
        assert labels[0] == modes[0]
        true_changes = _runs(modes)[1:]
        label_changes = _runs(labels)[1:]
        for s, _, value in label_changes:
            assert any(v == value and lo <= s - k <= hi for k, _, v in true_changes), (
                f"episode {e}: label {value} at frame {s} has no true transition to explain it"
            )
        for k, end, value in true_changes:
            # A change given up sooner than the presses' spread may be swallowed by the release press.
            if value == CHANGE and end - k > hi:
                assert any(v == CHANGE and lo <= s - k <= hi for s, _, v in label_changes), (
                    f"episode {e}: the CHANGE at frame {k} was never labelled"
                )
        # A PREPARE longer than the whole delay range cannot be swallowed: only a missed press hides it.
        for k, end, value in true_changes:
            if value == PREPARE and end - k > round((MAX_DELAY - MIN_DELAY) / dt):
                n_prepare += 1
                n_prepare_labels += any(v == PREPARE and lo <= s - k <= hi for s, _, v in label_changes)
    assert n_prepare > 50
    # The population misses 3-6 % of its PREPARE presses.
    assert 0.0 < 1 - n_prepare_labels / n_prepare < 0.12


def test_labelling_model_by_hand():
    dt = 0.1
    modes = np.zeros(100, np.int32)
    modes[10:30] = PREPARE
    modes[30:50] = CHANGE
    params = LabellingParams(prepare_delay=0.5, change_delay=0.2, release_delay=1.0, delay_std=0.0,
                             miss_probability=0.0)
    labels, events = human_labels(jax.random.key(0), modes, params, dt)
    expected = np.zeros(100, np.int32)
    expected[15:32] = PREPARE
    expected[32:60] = CHANGE
    np.testing.assert_array_equal(np.asarray(labels), expected)
    assert int(events.count) == 3
    missed, _ = human_labels(jax.random.key(0), modes, params._replace(miss_probability=1.0), dt)
    expected[15:32] = KEEP
    np.testing.assert_array_equal(np.asarray(missed), expected)


def test_every_lane_change_ends_in_the_other_lane(study_data):
    f = study_data.frames
    road = study_data.road
    bounds = study_data.episode_bounds
    n_changes = n_given_up = 0
    for e in range(study_data.n_episodes):
        sl = slice(bounds[e], bounds[e + 1])
        lane = np.floor(f["ego_py"][sl] / road.lane_width).astype(int)
        for start, end, value in _runs(f["mode"][sl]):
            if value != CHANGE or end == len(lane):
                continue
            if (lane[start:end + 1] == lane[start]).all():
                n_given_up += 1  # CHANGE ended before the car left its lane: no lane change
                continue
            n_changes += 1
            assert lane[end] == 1 - lane[start], f"episode {e}: CHANGE from frame {start} ends in lane {lane[end]}"
            assert (lane[end:end + 120] == lane[end]).all(), f"episode {e}: the car went back after frame {end}"
    events = lane_changes(f["time"], f["ego_py"], f["ego_psi"], road, 4.508, 1.61, episode=f["episode"])
    assert (events["destination_lane"] == 1 - events["origin_lane"]).all()
    assert n_changes >= 100 and len(events) >= 100
    assert n_given_up == 0  # a change is held until the car is near the new lane's centre


def test_a_lane_change_ends_in_the_new_lane_near_its_centre_without_a_large_steering_step(study_data):
    f = study_data.frames
    w = study_data.road.lane_width
    mode, y, steer = np.asarray(f["mode"]), np.asarray(f["ego_py"]), np.asarray(f["ego_delta"])
    same_episode = np.asarray(f["episode"])[1:] == np.asarray(f["episode"])[:-1]
    end = np.flatnonzero((mode[:-1] == CHANGE) & (mode[1:] == KEEP) & same_episode) + 1
    assert end.size >= 100
    distance = np.abs(y[end] - (np.floor(y[end] / w) + 0.5) * w)  # to the centre of the lane the car is in
    settle = max(t.settle_offset for t in DEFAULT_POPULATION)
    # The switch is decided on the frame before; one frame of lateral motion (< 2 m/s at 60 Hz) is 3 cm.
    assert distance.max() < settle + 0.04, np.sort(distance)[-5:]
    # Ending at the centre line, the lane keeper stepped the steering by 0.37 rad; near the centre by about 0.07.
    step = np.abs(steer[end] - steer[end - 1])
    assert np.quantile(step, 0.99) < 0.15, np.sort(step)[-5:]


def test_default_population_drives_without_collisions(study_data):
    summary = summarise(study_data)
    assert summary["collision_free_fraction"] >= 0.99
    assert summary["episodes_off_road"] == 0
    for row in summary["per_driver"].values():
        assert row["lane_changes"] >= 10


def test_calibration_table_of_the_default_population_falls_in_the_papers_bands(study_data):
    table, per_driver, timing = study_table(study_data)
    assert len(timing.lane_changes) >= 100
    assert table["within_paper_2sd"].all(), table
    assert (per_driver["n_lane_changes"] >= 10).all()


def test_tracks_follow_the_truth(study_data):
    f = study_data.frames
    for m in range(3):
        ok = f[f"nb{m}_tracked"] & f[f"nb{m}_present"]
        err = np.abs(f[f"nb{m}_track_x"][ok] - f[f"nb{m}_x"][ok])
        assert np.median(err) < 0.3 and np.percentile(err, 99) < 2.0
    detected = f["nb0_measured"] & f["nb0_present"]
    assert np.isnan(f["nb0_meas_x"][~f["nb0_measured"]]).all()
    assert np.isfinite(f["nb0_meas_x"][detected]).all()


def test_gap_acceptance_drivers_prepare_only_after_their_reaction_time():
    drivers = OUT_OF_FAMILY_POPULATION
    data = simulate_dataset(5, session_plan(len(drivers), 1, 10 / 60), drivers=drivers, episodes_per_chunk=CHUNK)
    assert all(d.kind == GAP_ACCEPTANCE for d in drivers)
    z = dataset_features(data, source="tracks")
    headway = z[:, SimulatorConfig().spec.names.index("lead_TTC")]
    f = data.frames
    bounds = data.episode_bounds
    n_checked = 0
    for e in range(data.n_episodes):
        traits = drivers[int(data.episodes["driver"][e])]
        react = round(traits.reaction_time / data.dt)
        sl = slice(bounds[e], bounds[e + 1])
        modes, h = f["mode"][sl], headway[sl]
        for k in np.flatnonzero((modes[1:] == PREPARE) & (modes[:-1] == KEEP)) + 1:
            assert (h[k - react:k] < traits.prepare_headway).all()
            n_checked += 1
    assert n_checked >= 10
    assert summarise(data)["collision_free_fraction"] >= 0.95


def test_json_config_round_trips():
    cfg = SimulatorConfig()
    assert json.loads(json.dumps(cfg.to_json()))["scenario"]["duration"] == 60.0


def test_model_rollouts_run_in_the_population_scenes():
    from hybrid.sim.scenarios import ScenarioConfig
    from hybrid.sim.simulator import simulate_model_batch
    from tests.hybrid.scenarios import true_model

    config = SimulatorConfig(scenario=ScenarioConfig(duration=10.0))
    model = true_model()
    idx = np.arange(5)
    scenes, record = simulate_model_batch(jax.random.key(0), idx, model, config, per_device_batch=4)
    population_scenes, _ = simulate_batch(jax.random.key(0), idx, idx % 5, stack_drivers(DEFAULT_POPULATION), config,
                                          per_device_batch=4)
    for a, b in zip(scenes, population_scenes, strict=True):
        np.testing.assert_array_equal(a, b)
    assert record.states.shape == (5, config.n_steps, 8) and np.all(np.isfinite(record.states))
    np.testing.assert_array_equal(record.labels, record.modes)
    again = simulate_model_batch(jax.random.key(0), idx, model, config, per_device_batch=4)[1]
    np.testing.assert_array_equal(again.states, record.states)


class _FakeDevice:
    """A stand-in for a ``jax.Device``: its platform and what ``memory_stats`` reports."""

    def __init__(self, platform: str, bytes_limit: int | None = None):
        self.platform = platform
        self._stats = None if bytes_limit is None else {"bytes_limit": bytes_limit, "bytes_in_use": 0}

    def memory_stats(self):
        return self._stats


def test_default_per_device_batch_by_platform_and_memory():
    from hybrid.sim.execution import (
        ACCELERATOR_MAX_BATCH,
        PER_DEVICE_BATCH,
        RECORD_BYTES_PER_STEP,
        default_per_device_batch,
    )

    config = SimulatorConfig()  # 60-s episodes: 3600 steps
    assert default_per_device_batch() == PER_DEVICE_BATCH  # this machine's CPU devices
    assert default_per_device_batch([_FakeDevice("cpu")] * 4, config) == PER_DEVICE_BATCH
    assert default_per_device_batch([_FakeDevice("gpu")], config) == 2048  # memory not reported
    assert RECORD_BYTES_PER_STEP * config.n_steps == 756_000  # bytes of a 60-s episode's record
    # 80 GB: an eighth holds 13,227 episodes of 756 kB; the largest power of two below is 8192.
    assert default_per_device_batch([_FakeDevice("gpu", 80 * 10**9)], config) == 8192
    # 8 GB: 1322 -> 1024; the smallest device of a list decides.
    assert default_per_device_batch([_FakeDevice("gpu", 80 * 10**9), _FakeDevice("gpu", 8 * 10**9)], config) == 1024
    assert default_per_device_batch([_FakeDevice("tpu", 10**9)], config) == PER_DEVICE_BATCH  # never below
    huge = 10**15
    assert default_per_device_batch([_FakeDevice("gpu", huge)], config) == ACCELERATOR_MAX_BATCH
    # 6-s episodes on 8 GB: a tenth of the bytes per episode, 13,227 episodes -> 8192.
    short = SimulatorConfig(scenario=ScenarioConfig(duration=6.0))
    assert default_per_device_batch([_FakeDevice("gpu", 8 * 10**9)], short) == 8192


def test_record_bytes_per_step_bound_the_record():
    from hybrid.sim.execution import RECORD_BYTES_PER_STEP

    config = SimulatorConfig(scenario=ScenarioConfig(duration=1.0))
    _, record = simulate_batch(jax.random.key(0), np.arange(3), np.zeros(3, np.int32),
                               stack_drivers(DEFAULT_POPULATION), config, per_device_batch=3)
    n_steps = config.n_steps
    per_step = sum(a.nbytes for a in jax.tree_util.tree_leaves(record)
                   if a.ndim >= 2 and a.shape[:2] == (3, n_steps)) / (3 * n_steps)
    assert 190 < per_step <= RECORD_BYTES_PER_STEP


@pytest.mark.parametrize("bad", [0, -4, 2.5, True, "128"])
def test_per_device_batch_is_checked(bad):
    with pytest.raises(ValueError, match="per_device_batch must be a positive integer"):
        simulate_batch(jax.random.key(0), np.arange(2), np.zeros(2, np.int32), stack_drivers(DEFAULT_POPULATION),
                       per_device_batch=bad)


def test_a_population_or_model_made_for_another_time_step_is_refused():
    from hybrid.sim.simulator import simulate_model_batch
    from tests.hybrid.scenarios import true_model

    population = stack_drivers(DEFAULT_POPULATION[:1], dt=1 / 30)
    with pytest.raises(ValueError, match=r"population was made for dt=0\.0333333 s, the simulator runs dt=0\.016"):
        simulate_batch(jax.random.key(0), np.arange(1), np.zeros(1, np.int32), population)
    with pytest.raises(ValueError, match=r"model was made for dt=0\.0333333 s, the simulator runs dt=0\.0166667 s"):
        simulate_model_batch(jax.random.key(0), np.arange(1), true_model(dt=1 / 30))
