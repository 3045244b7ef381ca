"""The batch simulator: hybrid drivers in traffic, seen through sensors and Kalman tracks, at 60 Hz.

``simulate_batch`` runs episodes of a driver population, ``simulate_model_batch`` rolls out a fitted
``HybridModel`` in the same scenes. The pieces, each in its own module:

* ``hybrid.sim.config``: ``SimulatorConfig``, ``EpisodeRecord`` and the sensor and track models;
* ``hybrid.sim.time_loop``: the step of an episode (sensor, tracks, the ego's update, neighbours, hazards) and the
  loop over time (``lax.scan`` over time, ``vmap`` over episodes);
* ``hybrid.sim.driver_step``: a population driver's update; ``hybrid.core.sampling.model_step``: a model's;
* ``hybrid.sim.frame_draws``: which random word of a frame is which draw;
* ``hybrid.sim.execution``: blocks of episodes over this process's devices (``jax.local_devices()``), the
  compiled programs.

Every random draw comes from ``episode_key(key, episode_index)`` (in the time loop by counter: frame and stream,
``hybrid.sim.counter_random``), so results do not depend on which episodes share a batch or on the device count.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from dynamics.params import VehicleParams
from hybrid.core.sampling import model_step
from hybrid.sim.config import EpisodeRecord, SimulatorConfig, loop_sensing
from hybrid.sim.driver_step import ALLOWED, N_DRIVER_NOISE, DriverCarry, driver_step, initial_driver_carry
from hybrid.sim.drivers import DriverParams, select_driver
from hybrid.sim.execution import (
    check_per_device_batch,
    compiled,
    gather,
    host_blocks,
    resolve_per_device_batch,
    run_blocks,
)
from hybrid.sim.labelling import LabelEvents, human_labels
from hybrid.sim.scenarios import Scenario, sample_scenario
from hybrid.sim.time_loop import episode_record, initial_ego, rollout

MODEL_STREAM = 0xFFFFFFFF
"""``fold_in`` data of a model episode's own key. The time loop addresses the run key's words by counter (frame,
stream) with small streams, so this key shares no hash input with them."""


def episode_key(key, episode_index):
    """The key of episode ``episode_index``: everything random about it derives from this."""
    return jax.random.fold_in(key, episode_index)


def _episode_keys(key, episode_indices):
    """``(scenario keys, run keys)`` ``[E]`` of episodes ``episode_indices``."""
    keys = jax.vmap(jax.random.split)(jax.vmap(episode_key, in_axes=(None, 0))(key, episode_indices))
    return keys[:, 0], keys[:, 1]


def check_time_step(what: str, dt, config: SimulatorConfig) -> None:
    """A ``ValueError`` unless ``what`` (a population, a model) was made for the configuration's step ``dt`` [s].

    ``dt`` may be an array (a population's, one per driver, float32); traced values are not checked.
    """
    try:
        values = np.unique(np.asarray(dt))
    except jax.errors.TracerArrayConversionError:
        return
    if values.size != 1 or values[0] != np.asarray(config.dt, values.dtype):
        made_for = ", ".join(f"{v:.6g}" for v in values)
        raise ValueError(f"the {what} was made for dt={made_for} s, the simulator runs dt={config.dt:.6g} s")


def _simulate_population(keys, scenarios: Scenario, drivers: DriverParams, config: SimulatorConfig,
                         vehicle: VehicleParams, sensing) -> EpisodeRecord:
    """Episodes of population drivers, all arrays with a leading ``[B]`` axis."""
    dyn_keys, label_keys = jnp.moveaxis(jax.vmap(jax.random.split)(keys), 1, 0)
    dtype = jnp.result_type(float)
    x0 = jax.vmap(initial_ego, in_axes=(0, None, None))(scenarios, config.road, dtype)
    carry = jax.vmap(initial_driver_carry, in_axes=(0, 0, None))(scenarios, x0, config.road)

    def update(driver, c: DriverCarry, x, scene, draws):
        return driver_step(driver, c, x, scene, draws, config, vehicle)

    out = rollout(dyn_keys, scenarios, x0, config, vehicle, sensing, update, carry, drivers, N_DRIVER_NOISE,
                  ALLOWED.shape[0])
    labels, events = jax.vmap(human_labels, in_axes=(0, 0, 0, None))(label_keys, out.mode, drivers.labelling,
                                                                     config.dt)
    return episode_record(scenarios, out, labels, events)


def _population_episodes(key, episode_indices, driver_ids, population, vehicle, sensing, *, config):
    scenario_keys, run_keys = _episode_keys(key, episode_indices)
    scenarios = jax.vmap(sample_scenario, in_axes=(0, None, None))(scenario_keys, config.scenario, config.road)
    drivers = jax.vmap(select_driver, in_axes=(None, 0))(population, driver_ids)
    return scenarios, _simulate_population(run_keys, scenarios, drivers, config, vehicle, sensing)


def _population_blocks(key, episode_indices, driver_ids, population: DriverParams, config: SimulatorConfig,
                       vehicle: VehicleParams | None, devices, per_device: int) -> list:
    """Check the arguments and dispatch their blocks: ``[(output, n_real)]`` (``execution.run_blocks``)."""
    check_time_step("population", population.dt, config)
    vehicle = VehicleParams() if vehicle is None else vehicle
    episode_indices = np.asarray(episode_indices, np.int32)
    driver_ids = np.asarray(driver_ids, np.int32)
    if episode_indices.ndim != 1 or driver_ids.shape != episode_indices.shape:
        raise ValueError(
            f"episode_indices and driver_ids must be [E] arrays of equal length, got {episode_indices.shape} and "
            f"{driver_ids.shape}"
        )
    n_drivers = int(np.shape(population.kind)[0])
    if driver_ids.size and (driver_ids.min() < 0 or driver_ids.max() >= n_drivers):
        raise ValueError(f"driver_ids must lie in 0..{n_drivers - 1} (the population's drivers)")
    run = compiled(_population_episodes, config=config)
    shared = {"population": population, "vehicle": vehicle, "sensing": loop_sensing(config)}
    return run_blocks(run, key=key, episode_indices=episode_indices, driver_ids=driver_ids, devices=devices,
                      per_device=per_device, shared=shared)


def simulate_batch(key, episode_indices, driver_ids, population: DriverParams,
                   config: SimulatorConfig = SimulatorConfig(), vehicle: VehicleParams | None = None, devices=None,
                   per_device_batch: int | None = None):
    """Simulate episodes ``episode_indices [E]`` driven by ``driver_ids [E]`` (rows of the stacked population).

    The episode axis is split over ``devices`` (default ``jax.local_devices()``) in blocks of ``per_device_batch``
    (default ``execution.default_per_device_batch``: ``PER_DEVICE_BATCH`` on a CPU) episodes, padded (padding is
    dropped), all devices working at once. The population must have been made for ``config.dt``.
    Returns ``(Scenario, EpisodeRecord)`` with a leading ``[E]`` axis, as numpy arrays on the host.
    """
    per_device = resolve_per_device_batch(per_device_batch, devices, config)
    return gather(_population_blocks(key, episode_indices, driver_ids, population, config, vehicle, devices,
                                     per_device))


def simulate_batch_blocks(key, episode_indices, driver_ids, population: DriverParams,
                          config: SimulatorConfig = SimulatorConfig(), vehicle: VehicleParams | None = None,
                          devices=None, *, per_device_batch: int) -> list:
    """``simulate_batch`` as the devices computed it: a list of ``(Scenario, EpisodeRecord)`` blocks of
    consecutive episodes (``per_device_batch`` each, the last one shorter), numpy views of the devices' buffers
    on a CPU (no copy). The caller chooses the block size (``execution.resolve_per_device_batch`` gives the
    default).

    Joining the blocks copies about 200 bytes an episode-step; a consumer that copies the data anyway (into
    columns, files) can take the blocks as they are and copy once.
    """
    per_device = check_per_device_batch(per_device_batch)
    return list(host_blocks(_population_blocks(key, episode_indices, driver_ids, population, config, vehicle,
                                               devices, per_device)))


def _batch_of_one(tree):
    return jax.tree_util.tree_map(lambda a: jnp.asarray(a)[None], tree)


def _first(tree):
    return jax.tree_util.tree_map(lambda a: a[0], tree)


def simulate_episode(key, scenario: Scenario, driver: DriverParams, config: SimulatorConfig,
                     vehicle: VehicleParams, sensing=None) -> EpisodeRecord:
    """One episode of a population driver (``simulate_batch`` runs many at once, faster than a ``vmap`` of this).

    ``sensing`` is ``hybrid.sim.config.loop_sensing(config)``, built outside ``jit`` (default: built here, outside
    jit only).
    """
    check_time_step("driver", driver.dt, config)
    sensing = loop_sensing(config) if sensing is None else sensing
    record = _simulate_population(_batch_of_one(key), _batch_of_one(scenario), _batch_of_one(driver), config,
                                  vehicle, sensing)
    return _first(record)


class _ModelCarry(NamedTuple):
    """What a model episode carries from step to step: its step key and its mode."""

    key: jax.Array
    mode: jnp.ndarray


def _simulate_model(keys, scenarios: Scenario, params, hybrid_config, normaliser, config: SimulatorConfig,
                    vehicle: VehicleParams, sensing) -> EpisodeRecord:
    """Episodes of a fitted hybrid model, all arrays with a leading ``[B]`` axis: ``model_step`` on the tracks.

    The run key's words give the sensor's draws by counter; the model draws its initial mode and its steps'
    noise and modes from its own key (``MODEL_STREAM``), split as ``sample_rollout`` splits it.
    """
    dtype = jnp.result_type(float)
    x0 = jax.vmap(initial_ego, in_axes=(0, None, None))(scenarios, config.road, dtype)

    def update(_, carry, x, scene, draws):
        key, mode = carry
        key, x_next, next_mode, _ = model_step(key, params, hybrid_config, vehicle, normaliser, x, mode,
                                               scene.track_position, scene.track_velocity, scene.tracked)
        return _ModelCarry(key, next_mode), x_next, jnp.zeros(2, x.dtype)

    def initial_carry(key):
        initial_key, step_key = jax.random.split(jax.random.fold_in(key, MODEL_STREAM))
        mode = jax.random.categorical(initial_key, params.initial_logits).astype(jnp.int32)
        return _ModelCarry(step_key, mode * hybrid_config.duration_phases)  # a stay starts in its first phase

    out = rollout(keys, scenarios, x0, config, vehicle, sensing, update, jax.vmap(initial_carry)(keys), None, 0, 0)
    batch = out.mode.shape[0]
    events = LabelEvents(*(jnp.zeros((batch, 0), jnp.int32) for _ in range(4)), jnp.zeros(batch, jnp.int32))
    modes = out.mode // hybrid_config.duration_phases
    return episode_record(scenarios, out._replace(mode=modes), modes, events)


def _model_episodes(key, episode_indices, params, normaliser, vehicle, sensing, *, hybrid_config, config):
    scenario_keys, run_keys = _episode_keys(key, episode_indices)
    scenarios = jax.vmap(sample_scenario, in_axes=(0, None, None))(scenario_keys, config.scenario, config.road)
    return scenarios, _simulate_model(run_keys, scenarios, params, hybrid_config, normaliser, config, vehicle,
                                      sensing)


def simulate_model_batch(key, episode_indices, model, config: SimulatorConfig = SimulatorConfig(), devices=None,
                         per_device_batch: int | None = None):
    """Roll out a ``HybridModel`` in the scenes of episodes ``episode_indices [E]`` (sharded like
    ``simulate_batch``). The same key and indices give the same scenes as the population's episodes.

    The ego moves by the model's closed-loop mode dynamics plus its noise ``Sigma_q`` on the observed components,
    and its next mode is drawn from the model's guard on the normalised features of the tracks
    (``hybrid.core.sampling.model_step``); scene, sensors and tracks are those of ``simulate_batch``.
    ``labels`` are the modes themselves. The model must have been made for ``config``'s ``dt`` and road.
    """
    check_time_step("model", model.config.dt, config)
    if model.config.road != config.road:
        raise ValueError(f"the model was made for {model.config.road}, the simulator runs on {config.road}")
    per_device = resolve_per_device_batch(per_device_batch, devices, config)
    run = compiled(_model_episodes, hybrid_config=model.config, config=config)
    shared = {"params": model.params, "normaliser": model.normaliser, "vehicle": model.vehicle,
              "sensing": loop_sensing(config)}
    return gather(run_blocks(run, key=key, episode_indices=np.asarray(episode_indices, np.int32), devices=devices,
                             per_device=per_device, shared=shared))
