"""The batch simulator: hybrid drivers in traffic, seen through sensors and Kalman tracks, at 60 Hz.

One step of one episode (``_scene_step`` then a driver update):

1. the sensor measures every neighbour within range (position and velocity, noise, missed detections);
2. one Kalman filter per neighbour updates its track (``estimation.track_step``);
3. the features and the driving context are computed from the tracks, not from the truth;
4. the mode's controller sets steering and acceleration (plus the driver's noise) and the vehicle model steps;
5. the driver's guard draws the next mode from the features (``jax.random.categorical``; a rule driver decides
   by its rules);
6. the neighbours move: a scripted speed profile with IDM braking for whoever is ahead, the ego included;
7. collisions (bounding boxes overlap) and leaving the road are detected.

This is the frame convention of the hybrid model: the mode recorded at frame k drives the step from k to k+1,
and the guard at frame k (features z_k) gives the mode of frame k+1. ``lax.scan`` runs over time, ``vmap`` over
episodes; ``simulate_batch`` splits the episode axis over ``jax.devices()``. Every random draw comes from
``fold_in(key, episode_index)``, so results do not depend on the batch size or on the device count.
``simulate_model_batch`` rolls out a fitted ``HybridModel`` in the same scenes.
"""

from __future__ import annotations

from functools import lru_cache, partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from dynamics.controllers import CHANGE, KEEP, PREPARE, controller
from dynamics.discretisation import DT, rk4_step
from dynamics.params import VehicleParams
from dynamics.road import Road, box_lateral_half_extent, lane_centre, lane_index, road_width
from dynamics.state import PSI, PX, PY, make_state, world_observation
from dynamics.traffic import IDMParams, ScriptedSpeed, leaders, scripted_following_acceleration
from estimation.kalman import LinearGaussianSSM
from estimation.motion_models import constant_velocity
from estimation.sensors import position_velocity_sensor, sample_measurements
from estimation.tracks import TrackerParams, track_step

from .drivers import GAP_ACCEPTANCE, DriverParams, select_driver
from .environment import environment
from .features import FeatureSpec, features, lane_geometry
from .guards import guard_log_probs
from .labelling import LabelEvents, human_labels
from .modes import three_mode_graph
from .scenarios import MAX_NEIGHBOURS, Scenario, ScenarioConfig, sample_scenario

_ALLOWED = three_mode_graph().allowed


class SimulatorConfig(NamedTuple):
    """Static configuration of the simulator (hashable).

    Attributes:
        scenario: how scenarios are sampled (its ``duration`` sets the episode length).
        spec: features the drivers see (paper kind).
        road: the road (two lanes).
        dt: step [s].
        position_std, velocity_std: sensor noise per axis [m], [m/s].
        miss_probability: chance a neighbour in range is not detected at a step.
        detection_range: sensor range [m].
        track_noise: acceleration noise intensity of the constant-velocity tracks [m^2/s^3].
        max_misses: missed detections a track coasts through.
        neighbour_length, neighbour_width: neighbours' box [m].
        neighbour_idm: neighbours' braking behaviour (IDM interaction term).
    """

    scenario: ScenarioConfig = ScenarioConfig()
    spec: FeatureSpec = FeatureSpec()
    road: Road = Road()
    dt: float = DT
    position_std: float = 0.25
    velocity_std: float = 0.25
    miss_probability: float = 0.05
    detection_range: float = 60.0
    track_noise: float = 2.0
    max_misses: int = 10
    neighbour_length: float = 4.5
    neighbour_width: float = 1.8
    neighbour_idm: IDMParams = IDMParams(time_headway=1.2, min_gap=2.0, max_accel=1.5, comfortable_decel=3.0)

    @property
    def n_steps(self) -> int:
        return round(self.scenario.duration / self.dt)

    def to_json(self) -> dict:
        out = {k: v for k, v in self._asdict().items() if k not in ("scenario", "spec", "road", "neighbour_idm")}
        out["scenario"] = self.scenario.to_json()
        out["spec"] = self.spec.to_json()
        out["road"] = {"n_lanes": self.road.n_lanes, "lane_width": self.road.lane_width}
        out["neighbour_idm"] = self.neighbour_idm._asdict()
        return out


class EpisodeRecord(NamedTuple):
    """Per-frame arrays of one episode (``[T, ...]``, ``M = MAX_NEIGHBOURS``) and its summary scalars."""

    states: jnp.ndarray  # [T, 8]
    controls: jnp.ndarray  # [T, 2]
    modes: jnp.ndarray  # [T]
    labels: jnp.ndarray  # [T]
    neighbour_positions: jnp.ndarray  # [T, M, 2]
    neighbour_velocities: jnp.ndarray  # [T, M, 2]
    neighbour_present: jnp.ndarray  # [T, M]
    measurements: jnp.ndarray  # [T, M, 4] (NaN where not detected)
    measured: jnp.ndarray  # [T, M]
    track_means: jnp.ndarray  # [T, M, 4]
    tracked: jnp.ndarray  # [T, M]
    collision: jnp.ndarray  # [T] bool, boxes overlap at this frame
    off_road: jnp.ndarray  # [T] bool, the box is partly off the carriageway
    label_events: LabelEvents


def sensing_models(config: SimulatorConfig, dtype=None) -> tuple:
    """``(SensorModel, TrackerParams)`` of the ego's sensor and neighbour tracks (build outside ``jit``)."""
    dtype = jnp.result_type(float) if dtype is None else dtype
    motion = constant_velocity(config.dt, config.track_noise)
    sensor = position_velocity_sensor(config.position_std, config.velocity_std,
                                      detection_range=config.detection_range,
                                      miss_probability=config.miss_probability)
    # A vague prior (100 m, 30 m/s): a new track takes its first measurement almost as it is.
    initial_cov = jnp.diag(jnp.asarray([100.0, 100.0, 30.0, 30.0]) ** 2)
    ssm = LinearGaussianSSM(
        initial_mean=jnp.zeros(4),
        initial_cov=initial_cov,
        transition_matrix=motion.transition_matrix,
        transition_cov=motion.transition_cov,
        emission_matrix=sensor.emission_matrix,
        emission_cov=sensor.noise_cov,
    )
    cast = partial(jax.tree_util.tree_map, lambda a: jnp.asarray(a, dtype))
    return cast(sensor), TrackerParams(cast(ssm), jnp.asarray(config.max_misses, jnp.int32))


class _Scene(NamedTuple):
    """Neighbour truth and the ego's tracks at one frame."""

    positions: jnp.ndarray
    velocities: jnp.ndarray
    measurements: jnp.ndarray
    measured: jnp.ndarray
    track_means: jnp.ndarray
    tracked: jnp.ndarray


def _neighbour_truth(scenario: Scenario, position, speed, road: Road):
    lane_y = lane_centre(road, scenario.lane)
    positions = jnp.stack([position, lane_y], axis=-1)
    velocities = jnp.stack([speed, jnp.zeros_like(speed)], axis=-1)
    return positions, velocities


def _sense(key, x, scenario, position, speed, track_carry, sensor, tracker, road):
    positions, velocities = _neighbour_truth(scenario, position, speed, road)
    truth = jnp.concatenate([positions, velocities], axis=-1)
    meas = sample_measurements(key, sensor, truth, scenario.present, x[:2])
    observed = jnp.broadcast_to(meas.detected[:, None], meas.values.shape)
    track_carry, outputs = jax.vmap(track_step, in_axes=(None, 0, 0, 0))(tracker, track_carry, meas.values, observed)
    means, _, active, _, _ = outputs
    scene = _Scene(positions, velocities, meas.values, meas.detected, means, active)
    return track_carry, scene


def _move_neighbours(scenario: Scenario, position, speed, x, t, config: SimulatorConfig, vehicle: VehicleParams):
    """Neighbours one step on: profile tracking with IDM braking behind the nearest car, ego included."""
    road = config.road
    half = box_lateral_half_extent(x[PSI], vehicle.length, vehicle.width)
    # The ego blocks every lane its box touches (both during a lane change).
    ego_lanes = jnp.clip(lane_index(road, jnp.stack([x[PY] - half, x[PY] + half])), 0, road.n_lanes - 1)
    ego_speed = world_observation(x)[2]
    all_position = jnp.concatenate([position, jnp.stack([x[PX], x[PX]])])
    all_speed = jnp.concatenate([speed, jnp.stack([ego_speed, ego_speed])])
    all_lane = jnp.concatenate([scenario.lane, ego_lanes.astype(scenario.lane.dtype)])
    lengths = jnp.concatenate([jnp.full(MAX_NEIGHBOURS, config.neighbour_length, position.dtype),
                               jnp.full(2, vehicle.length, position.dtype)])
    present = jnp.concatenate([scenario.present, jnp.ones(2, bool)])
    lead, gap = leaders(all_position, all_lane, lengths, present)
    lead_speed = jnp.where(lead >= 0, all_speed[jnp.maximum(lead, 0)], speed[0])[:MAX_NEIGHBOURS]
    profile = ScriptedSpeed(scenario.initial_speed, scenario.final_speed, scenario.change_time, scenario.ramp_time)
    accel = scripted_following_acceleration(speed, t, profile, lead_speed, gap[:MAX_NEIGHBOURS], config.neighbour_idm)
    accel = jnp.maximum(accel, -9.0)
    dt = config.dt
    stop = jnp.where(accel < 0.0, speed / jnp.maximum(-accel, 1e-6), dt)
    tau = jnp.clip(stop, 0.0, dt)
    return position + speed * tau + 0.5 * accel * tau**2, jnp.maximum(speed + accel * dt, 0.0)


def _hazards(x, scene: _Scene, scenario: Scenario, config: SimulatorConfig, vehicle: VehicleParams):
    """``(collision, off_road)`` at this frame, from the true neighbour boxes."""
    half = box_lateral_half_extent(x[PSI], vehicle.length, vehicle.width)
    dx = jnp.abs(scene.positions[:, 0] - x[PX])
    dy = jnp.abs(scene.positions[:, 1] - x[PY])
    overlap = (dx < 0.5 * (vehicle.length + config.neighbour_length)) & (dy < half + 0.5 * config.neighbour_width)
    off_road = (x[PY] - half < 0.0) | (x[PY] + half > road_width(config.road))
    return jnp.any(overlap & scenario.present), off_road


class _DriverCarry(NamedTuple):
    mode: jnp.ndarray
    time_in_mode: jnp.ndarray
    mode_start_y: jnp.ndarray
    target_lane_y: jnp.ndarray
    origin_lane: jnp.ndarray
    hold: jnp.ndarray
    steer_noise: jnp.ndarray


def _rule_next_mode(driver: DriverParams, carry: _DriverCarry, x, z, config: SimulatorConfig):
    """Gap acceptance with hysteresis and a reaction time: the next mode and the updated hold timer."""
    names = config.spec.names
    col = {n: i for i, n in enumerate(names)}
    headway = z[col["lead_TTC"]]
    ahead_gap = z[col["other_ahead_dx"]] - 0.5 * (config.spec.ego_length + config.spec.neighbour_length)
    behind_gap = -z[col["other_behind_dx"]] - 0.5 * (config.spec.ego_length + config.spec.neighbour_length)
    behind_closing = z[col["other_behind_dvx"]]
    behind_ttc = jnp.where(behind_closing > 0.1, behind_gap / jnp.maximum(behind_closing, 0.1), jnp.inf)
    crossed = lane_index(config.road, x[PY]) != carry.origin_lane
    offset = z[col["ego_lateral_offset"]]
    q = carry.mode
    wants = jnp.where(
        q == KEEP,
        headway < driver.prepare_headway,
        jnp.where(
            q == PREPARE,
            (ahead_gap > driver.min_gap_ahead) & (behind_gap > driver.min_gap_behind)
            & (behind_ttc > driver.min_behind_ttc),
            crossed & (offset < driver.settle_offset),
        ),
    )
    gives_up = (q == PREPARE) & (headway > driver.abort_headway)
    hold = jnp.where(wants, carry.hold + config.dt, 0.0)
    react = jnp.where(q == CHANGE, 0.0, driver.reaction_time)
    go = wants & (hold >= react)
    target = jnp.where(q == KEEP, PREPARE, jnp.where(q == PREPARE, CHANGE, KEEP))
    next_mode = jnp.where(go, target, jnp.where(gives_up, KEEP, q))
    return next_mode.astype(jnp.int32), jnp.where(next_mode != q, 0.0, hold)


def _driver_step(key, driver: DriverParams, carry: _DriverCarry, x, scene: _Scene, config: SimulatorConfig,
                 vehicle: VehicleParams):
    """Control, vehicle step and next mode of a population driver."""
    road, spec = config.road, config.spec
    z = features(x, scene.track_means[:, :2], scene.track_means[:, 2:], scene.tracked, road, spec)
    ctx = environment(x, scene.track_means[:, :2], scene.track_means[:, 2:], scene.tracked, road, spec)
    in_change = carry.mode == CHANGE
    ctx = ctx._replace(
        time_in_mode=carry.time_in_mode,
        mode_start_y=carry.mode_start_y,
        target_lane_y=jnp.where(carry.mode == KEEP, ctx.lane_y, carry.target_lane_y),
        lane_y=jnp.where(in_change, lane_centre(road, carry.origin_lane), ctx.lane_y),
    )
    k_steer, k_accel, k_mode = jax.random.split(key, 3)
    u = controller(carry.mode, x, ctx, driver.controls, vehicle)
    decay = jnp.exp(-config.dt / driver.steer_noise_time)
    steer_noise = decay * carry.steer_noise + driver.steer_noise_std * jnp.sqrt(1 - decay**2) * jax.random.normal(
        k_steer, dtype=x.dtype
    )
    u = u + jnp.stack([steer_noise, driver.accel_noise_std * jax.random.normal(k_accel, dtype=x.dtype)])
    x_next = rk4_step(x, u, vehicle, config.dt)

    logistic_mode = jax.random.categorical(k_mode, guard_log_probs(driver.guard, z, _ALLOWED)[carry.mode])
    rule_mode, hold = _rule_next_mode(driver, carry, x, z, config)
    next_mode = jnp.where(driver.kind == GAP_ACCEPTANCE, rule_mode, logistic_mode.astype(jnp.int32))
    switched = next_mode != carry.mode
    _, other_lane, _ = lane_geometry(x_next[PY], road)
    entering = switched & (next_mode != KEEP)
    new_carry = _DriverCarry(
        mode=next_mode,
        time_in_mode=jnp.where(switched, 0.0, carry.time_in_mode + config.dt),
        mode_start_y=jnp.where(switched, x_next[PY], carry.mode_start_y),
        target_lane_y=jnp.where(entering & (next_mode == PREPARE), lane_centre(road, other_lane), carry.target_lane_y),
        origin_lane=jnp.where(switched, lane_index(road, x_next[PY]), carry.origin_lane).astype(jnp.int32),
        hold=jnp.where(driver.kind == GAP_ACCEPTANCE, hold, 0.0),
        steer_noise=steer_noise,
    )
    return new_carry, x_next, u


def _initial_ego(scenario: Scenario, road: Road, dtype):
    return make_state(px=0.0, py=lane_centre(road, scenario.ego_lane), vx=scenario.ego_speed).astype(dtype)


def _rollout(key, scenario: Scenario, x0, config: SimulatorConfig, vehicle: VehicleParams, sensing, ego_update,
             ego_carry):
    """Scan the scene over the episode with ``ego_update(key, carry, x, scene) -> (carry, x_next, u)``."""
    dtype = x0.dtype
    sensor, tracker = sensing
    track_carry = jax.tree_util.tree_map(
        lambda a: jnp.broadcast_to(a, (MAX_NEIGHBOURS, *jnp.shape(a))),
        (tracker.model.initial_mean, tracker.model.initial_cov, jnp.zeros((), bool), jnp.zeros((), jnp.int32)),
    )
    position0 = scenario.position.astype(dtype)
    speed0 = scenario.initial_speed.astype(dtype)

    def step(carry, k):
        x, position, speed, track_carry, ego_carry = carry
        step_key = jax.random.fold_in(key, k)
        k_sense, k_ego = jax.random.split(step_key)
        t = k * config.dt
        track_carry, scene = _sense(k_sense, x, scenario, position, speed, track_carry, sensor, tracker,
                                    config.road)
        mode = ego_carry.mode
        ego_carry, x_next, u = ego_update(k_ego, ego_carry, x, scene)
        collision, off_road = _hazards(x, scene, scenario, config, vehicle)
        position, speed = _move_neighbours(scenario, position, speed, x, t, config, vehicle)
        out = (x, u, mode, scene, collision, off_road)
        return (x_next, position, speed, track_carry, ego_carry), out

    init = (x0, position0, speed0, track_carry, ego_carry)
    _, (states, controls, modes, scene, collision, off_road) = jax.lax.scan(
        step, init, jnp.arange(config.n_steps, dtype=jnp.int32)
    )
    return states, controls, modes, scene, collision, off_road


def simulate_episode(key, scenario: Scenario, driver: DriverParams, config: SimulatorConfig,
                     vehicle: VehicleParams, sensing=None) -> EpisodeRecord:
    """One episode of a population driver (``vmap`` over keys, scenarios and drivers).

    ``sensing`` is ``sensing_models(config)``, built outside ``jit`` (default: built here, outside jit only).
    """
    sensing = sensing_models(config) if sensing is None else sensing
    dyn_key, label_key = jax.random.split(key)
    dtype = jnp.result_type(float)
    x0 = _initial_ego(scenario, config.road, dtype)
    road = config.road
    _, other_lane, _ = lane_geometry(x0[PY], road)
    carry = _DriverCarry(
        mode=jnp.asarray(KEEP, jnp.int32),
        time_in_mode=jnp.zeros((), dtype),
        mode_start_y=x0[PY],
        target_lane_y=lane_centre(road, other_lane).astype(dtype),
        origin_lane=scenario.ego_lane.astype(jnp.int32),
        hold=jnp.zeros((), dtype),
        steer_noise=jnp.zeros((), dtype),
    )

    def update(k, c, x, scene):
        c, x_next, u = _driver_step(k, driver, c, x, scene, config, vehicle)
        return c, x_next, u

    states, controls, modes, scene, collision, off_road = _rollout(dyn_key, scenario, x0, config, vehicle, sensing,
                                                                   update, carry)
    labels, events = human_labels(label_key, modes, driver.labelling, config.dt)
    return EpisodeRecord(states, controls, modes, labels, scene.positions, scene.velocities,
                         jnp.broadcast_to(scenario.present, (*modes.shape, MAX_NEIGHBOURS)), scene.measurements,
                         scene.measured, scene.track_means, scene.tracked, collision, off_road, events)


class _ModelCarry(NamedTuple):
    mode: jnp.ndarray


def simulate_model_episode(key, scenario: Scenario, params, hybrid_config, normaliser, config: SimulatorConfig,
                           vehicle: VehicleParams, sensing=None) -> EpisodeRecord:
    """One episode of a fitted hybrid model in a sampled scene (``vmap`` over keys and scenarios).

    The ego moves by the model's closed-loop mode dynamics plus its noise ``Sigma_q`` on the observed
    components, and its next mode is drawn from the model's guard on the normalised features of the tracks;
    scene, sensors and tracks are those of ``simulate_episode``. ``labels`` are the modes themselves.
    """
    from .mode_dynamics import mode_step

    sensing = sensing_models(config) if sensing is None else sensing
    dtype = jnp.result_type(float)
    x0 = _initial_ego(scenario, config.road, dtype)
    observed = jnp.asarray(hybrid_config.observed)
    base = jnp.asarray(hybrid_config.graph.base_modes, jnp.int32)
    allowed = hybrid_config.graph.allowed

    def update(k, c, x, scene):
        pos, vel, valid = scene.track_means[:, :2], scene.track_means[:, 2:], scene.tracked
        z = features(x, pos, vel, valid, hybrid_config.road, hybrid_config.spec)
        ctx = environment(x, pos, vel, valid, hybrid_config.road, hybrid_config.spec)
        k_noise, k_mode = jax.random.split(k)
        mean = mode_step(base[c.mode], x, ctx, params.dynamics, vehicle, hybrid_config.road, hybrid_config.dt)
        std = jnp.exp(params.dynamics.log_noise_std[c.mode])
        x_next = mean.at[observed].add(std * jax.random.normal(k_noise, std.shape, dtype=x.dtype))
        logits = guard_log_probs(params.guard, normaliser(z), allowed)[c.mode]
        return _ModelCarry(jax.random.categorical(k_mode, logits).astype(jnp.int32)), x_next, jnp.zeros(2, x.dtype)

    initial = jax.random.categorical(jax.random.fold_in(key, -1), params.initial_logits).astype(jnp.int32)
    states, controls, modes, scene, collision, off_road = _rollout(key, scenario, x0, config, vehicle, sensing,
                                                                   update, _ModelCarry(initial))
    events = LabelEvents(*(jnp.zeros(0, jnp.int32) for _ in range(4)), jnp.zeros((), jnp.int32))
    return EpisodeRecord(states, controls, modes, modes, scene.positions, scene.velocities,
                         jnp.broadcast_to(scenario.present, (*modes.shape, MAX_NEIGHBOURS)), scene.measurements,
                         scene.measured, scene.track_means, scene.tracked, collision, off_road, events)


def _model_episodes(key, episode_indices, params, normaliser, vehicle, sensing, *, hybrid_config, config):
    def one(index):
        k = episode_key(key, index)
        scenario_key, run_key = jax.random.split(k)
        scenario = sample_scenario(scenario_key, config.scenario, config.road)
        return scenario, simulate_model_episode(run_key, scenario, params, hybrid_config, normaliser, config,
                                                vehicle, sensing)

    return jax.vmap(one)(episode_indices)


def simulate_model_batch(key, episode_indices, model, config: SimulatorConfig = SimulatorConfig(), devices=None,
                         per_device_batch: int | None = None):
    """Roll out a ``HybridModel`` in the scenes of episodes ``episode_indices [E]`` (sharded like
    ``simulate_batch``). The same key and indices give the same scenes as the population's episodes."""
    if model.config.dt != config.dt or model.config.road != config.road:
        raise ValueError(
            f"the model was made for dt={model.config.dt} and {model.config.road}, the simulator runs "
            f"dt={config.dt} on {config.road}"
        )
    per_device_batch = PER_DEVICE_BATCH if per_device_batch is None else int(per_device_batch)
    run = _compiled(_model_episodes, hybrid_config=model.config, config=config)
    args = (key, model.params, model.normaliser, model.vehicle, sensing_models(config))
    return _gather(_run_blocks(run, np.asarray(episode_indices, np.int32), None, devices, per_device_batch, args))


PER_DEVICE_BATCH = 32
"""Episodes each device simulates per call. Every call gives each device exactly this many, so the compiled
per-device program, and with it every floating-point result, is the same whatever the device count."""


def _run_blocks(run, episode_indices, driver_ids, devices, per_device: int, args: tuple):
    """Run ``run(key_and_args..., indices[, drivers])`` on blocks of ``per_device`` episodes, one block per device
    at a time (dispatched asynchronously, so the devices work in parallel); yields ``(output, n_real)``.

    Each device executes the same single-device program on a block of the same shape. (An SPMD-partitioned
    program over a mesh measured not bitwise equal to the single-device one on a CPU, so the batch is split by
    hand instead.)
    """
    devices = list(jax.devices() if devices is None else devices)
    pending = []
    for start in range(0, max(len(episode_indices), 1), per_device):
        device = devices[(start // per_device) % len(devices)]
        idx = episode_indices[start:start + per_device]
        n = len(idx)
        fill = idx[-1] if n else 0
        inputs = [np.concatenate([idx, np.full(per_device - n, fill, np.int32)])]
        if driver_ids is not None:
            inputs.append(np.concatenate([driver_ids[start:start + per_device], np.zeros(per_device - n, np.int32)]))
        placed = jax.device_put((args[0], *inputs, *args[1:]), device)
        pending.append((run(*placed), n))
        if len(pending) == len(devices):
            yield from pending
            pending = []
    yield from pending


def _gather(blocks):
    """Concatenate host copies of ``(scenario, record)`` blocks, dropping each block's padding."""
    parts = [jax.tree_util.tree_map(lambda a, n=n: np.asarray(a)[:n], jax.device_get(out)) for out, n in blocks]
    return jax.tree_util.tree_map(lambda *a: np.concatenate(a), *parts)


def episode_key(key, episode_index):
    """The key of episode ``episode_index``: everything random about it derives from this."""
    return jax.random.fold_in(key, episode_index)


def _episode_from_index(key, episode_index, driver_id, population, config, vehicle, sensing):
    k = episode_key(key, episode_index)
    scenario_key, run_key = jax.random.split(k)
    scenario = sample_scenario(scenario_key, config.scenario, config.road)
    record = simulate_episode(run_key, scenario, select_driver(population, driver_id), config, vehicle, sensing)
    return scenario, record


def _population_episodes(key, episode_indices, driver_ids, population, vehicle, sensing, *, config):
    return jax.vmap(_episode_from_index, in_axes=(None, 0, 0, None, None, None, None))(
        key, episode_indices, driver_ids, population, config, vehicle, sensing
    )


@lru_cache(maxsize=16)
def _compiled(function, **static):
    return jax.jit(partial(function, **static))


def simulate_batch(key, episode_indices, driver_ids, population: DriverParams,
                   config: SimulatorConfig = SimulatorConfig(), vehicle: VehicleParams | None = None, devices=None,
                   per_device_batch: int | None = None):
    """Simulate episodes ``episode_indices [E]`` driven by ``driver_ids [E]`` (rows of the stacked population).

    The episode axis is split over ``devices`` (default ``jax.devices()``) in blocks of ``per_device_batch``
    (default ``PER_DEVICE_BATCH``) episodes, padded (padding is dropped), all devices working at once.
    Returns ``(Scenario, EpisodeRecord)`` with a leading ``[E]`` axis, as numpy arrays on the host.
    """
    vehicle = VehicleParams() if vehicle is None else vehicle
    per_device_batch = PER_DEVICE_BATCH if per_device_batch is None else int(per_device_batch)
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
    run = _compiled(_population_episodes, config=config)
    args = (key, population, vehicle, sensing_models(config))
    return _gather(_run_blocks(run, episode_indices, driver_ids, devices, per_device_batch, args))
