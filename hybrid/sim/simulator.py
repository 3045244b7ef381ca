"""The batch simulator: hybrid drivers in traffic, seen through sensors and Kalman tracks, at 60 Hz.

One step of one episode (the time loop of ``_rollout``):

1. the sensor measures every neighbour within range (position and velocity, noise, missed detections);
2. one Kalman filter per neighbour updates its track (constant velocity, measured whole: the closed-form
   per-axis update ``estimation.axis_track_update``, the same filter as ``estimation.track_step`` for this
   model, run on all tracks of a batch at once);
3. the features and the driving context are computed from the tracks, not from the truth;
4. the mode's controller sets steering and acceleration (plus the driver's noise) and the vehicle model steps;
5. the driver's guard draws the next mode from the features (a categorical draw, ``argmax`` of the guard's
   log-probabilities plus Gumbel noise; a rule driver decides by its rules);
6. the neighbours move: a scripted speed profile with IDM braking for whoever is ahead, the ego included;
7. collisions (bounding boxes overlap) and leaving the road are detected.

This is the frame convention of the hybrid model: the mode recorded at frame k drives the step from k to k+1,
and the guard at frame k (features z_k) gives the mode of frame k+1. ``lax.scan`` runs over time, ``vmap`` over
episodes; ``simulate_batch`` splits the episode axis over ``jax.devices()``. Every random draw comes from
``fold_in(key, episode_index)`` (in the time loop by counter: frame and stream, ``hybrid.sim.counter_random``), so
results do not depend on which episodes share a batch or on the device count.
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
from estimation.sensors import measurements_from_draws, position_velocity_sensor
from estimation.tracks import (
    AxisTrackCarry,
    AxisTrackerParams,
    TrackerParams,
    axis_track_update,
    initial_axis_track_carry,
    split_axes,
)
from hybrid.core.environment import environment
from hybrid.core.features import FeatureSpec, features, lane_geometry
from hybrid.core.guards import guard_row_log_probs
from hybrid.core.modes import three_mode_graph
from hybrid.sim import counter_random
from hybrid.sim.drivers import GAP_ACCEPTANCE, DriverParams, select_driver
from hybrid.sim.labelling import LabelEvents, human_labels
from hybrid.sim.scenarios import MAX_NEIGHBOURS, Scenario, ScenarioConfig, sample_scenario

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


def _loop_sensing(config: SimulatorConfig, dtype=None) -> tuple:
    """``(SensorModel, noise factor [4, 4], AxisTrackerParams)`` for the simulation loop (build outside ``jit``).

    The tracks' constant-velocity model, measured whole with per-axis noise, splits exactly into independent
    per-axis filters (``estimation.split_axes``), and the sensor's Cholesky factor is computed once here.
    """
    sensor, tracker = sensing_models(config, dtype)
    axis_tracker = split_axes(tracker)
    if axis_tracker is None:  # cannot happen for the models built by sensing_models
        raise ValueError("the simulator's track model must decouple by axis (constant velocity, measured whole)")
    return sensor, jnp.linalg.cholesky(sensor.noise_cov), axis_tracker


BLOCK_STEPS = 60
"""Steps whose random draws are made at once, at the top of each block of the time loop."""

_SENSOR_WORDS = MAX_NEIGHBOURS * 5
"""Random words of a frame for the sensor (4 noise components and a miss draw per neighbour); the ego's follow
(its noise, then the Gumbel draws of the mode)."""


class _EgoDraws(NamedTuple):
    """One step's random draws for the ego of one episode (``[S, ..., B]`` for a block of steps of a batch).

    Attributes:
        noise: ``[n]`` standard normal, the ego's noise (steering and acceleration for a population driver).
        mode_gumbel: ``[K]`` standard Gumbel: the next mode is ``argmax(log p + gumbel)``, exactly the draw of
            ``jax.random.categorical``.
    """

    noise: jnp.ndarray
    mode_gumbel: jnp.ndarray


class _SensorDraws(NamedTuple):
    """One frame's sensor draws for one episode: ``noise [M, 4]`` standard normal, ``uniform [M]`` in [0, 1)."""

    noise: jnp.ndarray
    uniform: jnp.ndarray


def _block_words(key_words, frames, n: int, first: int, convert) -> jnp.ndarray:
    """``convert`` of random words ``first ... first + n - 1`` of ``frames [S]`` for keys ``key_words [B, 2]``,
    as ``[S, n, B]``: the episodes along the last axis, where every operand broadcast into XLA's fused loop is
    contiguous or constant along it and the loop vectorises (with the small word axis last it was about 15x
    slower). The time loop reads them in this layout (``vmap`` over the last axis): transposed to ``[S, B, n]``
    here, XLA fused the transpose into the hash and lost the vectorisation again.
    """
    streams = jnp.arange(first, first + n, dtype=jnp.uint32)
    words, _ = counter_random.threefry2x32(key_words[None, None, :, 0], key_words[None, None, :, 1],
                                           frames.astype(jnp.uint32)[:, None, None], streams[None, :, None])
    return convert(words)


def _ego_draws(key_words, frames, n_noise: int, n_modes: int, dtype) -> _EgoDraws:
    """Ego draws ``[S, ..., B]`` of ``frames [S]`` for episodes with keys ``key_words [B, 2]``."""
    first = _SENSOR_WORDS
    return _EgoDraws(_block_words(key_words, frames, n_noise, first, lambda w: counter_random.normal(w, dtype)),
                     _block_words(key_words, frames, n_modes, first + n_noise,
                                  lambda w: counter_random.gumbel(w, dtype)))


def _sensor_draws(key_words, frames, dtype) -> _SensorDraws:
    """Sensor draws ``[S, ..., B]`` of ``frames [S]`` for episodes with keys ``key_words [B, 2]``."""
    n_noise = 4 * MAX_NEIGHBOURS
    noise = _block_words(key_words, frames, n_noise, 0, lambda w: counter_random.normal(w, dtype))
    return _SensorDraws(noise.reshape(noise.shape[0], MAX_NEIGHBOURS, 4, noise.shape[-1]),
                        _block_words(key_words, frames, MAX_NEIGHBOURS, n_noise,
                                     lambda w: counter_random.uniform(w, dtype)))


class _Scene(NamedTuple):
    """Neighbour truth and the ego's tracks at one frame (``[M]`` along-road quantities, ``[M, 2]`` tracks)."""

    position: jnp.ndarray  # [M] true centre along the road [m]
    speed: jnp.ndarray  # [M] true speed [m/s]
    measurements: jnp.ndarray  # [M, 4] NaN where not detected
    measured: jnp.ndarray  # [M]
    track_position: jnp.ndarray  # [M, 2]
    track_velocity: jnp.ndarray  # [M, 2]
    tracked: jnp.ndarray  # [M]


def _measure(x, scenario, position, speed, draws: _SensorDraws, sensing, road):
    """The sensor's view of the neighbours: ``(measurements [M, 4] NaN where not detected, detected [M])``."""
    sensor, noise_factor, _ = sensing
    truth = jnp.stack([position, lane_centre(road, scenario.lane).astype(position.dtype), speed,
                       jnp.zeros_like(speed)], axis=-1)
    meas = measurements_from_draws(sensor, noise_factor, truth, scenario.present, x[:2], draws.noise, draws.uniform)
    return meas.values, meas.detected


def _flat_tracker(tracker: AxisTrackerParams, batch: int) -> AxisTrackerParams:
    """``tracker`` with each per-axis field repeated to the flat ``[B * M * A]`` track layout (``_update_tracks``)."""
    return tracker._replace(**{
        name: jnp.broadcast_to(value, (batch, MAX_NEIGHBOURS, value.shape[0])).reshape(-1)
        for name, value in tracker._asdict().items() if name != "max_misses"
    })


def _update_tracks(tracker: AxisTrackerParams, tracks: AxisTrackCarry, measurements, detected) -> AxisTrackCarry:
    """One Kalman update of every track of a batch, on the flat layout.

    ``tracks`` and ``tracker`` (``_flat_tracker``) hold one entry per episode, neighbour and axis (``[B * M * A]``,
    row-major, ``active`` and ``misses`` repeated per axis); ``measurements [B, M, 2A]`` and ``detected [B, M]``
    come from ``_measure``. On one-dimensional operands of one shape XLA:CPU's loop vectorises; the same update
    on ``[B, M, A]`` arrays was 6 to 8 times slower (benchmarks/RESULTS.md).
    """
    batch, n, width = measurements.shape
    axes = width // 2
    flags = jnp.broadcast_to(detected[..., None], (batch, n, axes)).reshape(-1)
    position, velocity = measurements[..., :axes].reshape(-1), measurements[..., axes:].reshape(-1)
    return axis_track_update(tracker, tracks, position, velocity, flags)[0]


def _track_view(tracks: AxisTrackCarry, batch: int) -> tuple:
    """``(positions [B, M, A], velocities [B, M, A], tracked [B, M])`` of the flat tracks."""
    shape = (batch, MAX_NEIGHBOURS, -1)
    return (tracks.position.reshape(shape), tracks.velocity.reshape(shape),
            tracks.active.reshape(shape)[..., 0])


def _materialise(k, tree):
    """``tree`` as it is, computed into memory: XLA:CPU keeps a conditional, and fuses nothing across it."""
    return jax.lax.cond(k >= 0, lambda t: t, lambda t: jax.tree_util.tree_map(jnp.zeros_like, t), tree)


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
    dx = jnp.abs(scene.position - x[PX])
    dy = jnp.abs(lane_centre(config.road, scenario.lane) - x[PY])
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


def _driver_step(driver: DriverParams, carry: _DriverCarry, x, scene: _Scene, draws: _EgoDraws,
                 config: SimulatorConfig, vehicle: VehicleParams):
    """Control, vehicle step and next mode of a population driver (``draws.noise``: steering, acceleration)."""
    road, spec = config.road, config.spec
    pos, vel, valid = scene.track_position, scene.track_velocity, scene.tracked
    z = features(x, pos, vel, valid, road, spec)
    ctx = environment(x, pos, vel, valid, road, spec)
    in_change = carry.mode == CHANGE
    ctx = ctx._replace(
        time_in_mode=carry.time_in_mode,
        mode_start_y=carry.mode_start_y,
        target_lane_y=jnp.where(carry.mode == KEEP, ctx.lane_y, carry.target_lane_y),
        lane_y=jnp.where(in_change, lane_centre(road, carry.origin_lane), ctx.lane_y),
    )
    u = controller(carry.mode, x, ctx, driver.controls, vehicle)
    decay = jnp.exp(-config.dt / driver.steer_noise_time)
    steer_noise = decay * carry.steer_noise + driver.steer_noise_std * jnp.sqrt(1 - decay**2) * draws.noise[0]
    u = u + jnp.stack([steer_noise, driver.accel_noise_std * draws.noise[1]])
    x_next = rk4_step(x, u, vehicle, config.dt)

    log_probs = guard_row_log_probs(driver.guard, z, _ALLOWED, carry.mode)
    logistic_mode = jnp.argmax(log_probs + draws.mode_gumbel).astype(jnp.int32)
    rule_mode, hold = _rule_next_mode(driver, carry, x, z, config)
    next_mode = jnp.where(driver.kind == GAP_ACCEPTANCE, rule_mode, logistic_mode)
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


class _StepRecord(NamedTuple):
    """What the time loop records per step of one episode (``M = MAX_NEIGHBOURS``), written into the record's
    ``[B, T, ...]`` buffers (the ego's state and control, components apart in the loop, stacked there)."""

    state: tuple  # 8 scalars
    control: tuple  # 2 scalars
    mode: jnp.ndarray
    neighbour_positions: jnp.ndarray  # [M, 2]
    neighbour_velocities: jnp.ndarray  # [M, 2]
    measurements: jnp.ndarray  # [M, 4]
    measured: jnp.ndarray  # [M]
    track_means: jnp.ndarray  # [M, 4]
    tracked: jnp.ndarray  # [M]
    collision: jnp.ndarray
    off_road: jnp.ndarray


def _rollout(keys, scenarios: Scenario, x0, config: SimulatorConfig, vehicle: VehicleParams, sensing, ego_update,
             ego_carry, episode_consts, n_ego_noise: int, n_modes: int):
    """Scan a batch of ``B`` episodes over time; every argument has a leading ``[B]`` axis (``keys``, ``x0 [B, 8]``).

    ``ego_update(consts, carry, x, scene, draws) -> (carry, x_next [8], u [2])`` is written for ONE episode, with
    ``consts`` its row of ``episode_consts``. Returns a ``_StepRecord`` of ``[B, T, ...]`` arrays.

    How the loop is laid out, for speed on a CPU (the results are those of the step as described in the module
    docstring): the step is ``vmap``-ed over the batch INSIDE the time loop, so the carry holds one array per
    quantity with the episodes along it (the ego state as 8 such arrays, not ``[B, 8]``, which XLA would fill by
    recomputing the step for each component). The measurement and track update of frame k+1 run at the end of
    step k and travel in the carry: read from memory by their many consumers (slots, features, context,
    hazards) instead of being fused into, and so recomputed in, each of them. The tracks are updated on the
    whole batch at once, one flat array per quantity (``_update_tracks``). Random draws come from the
    episode's key by counter (``hybrid.sim.counter_random``: frame, stream), made per block of ``BLOCK_STEPS`` steps.
    Each step writes its record into ``[B, T, ...]`` buffers carried through the loop.
    """
    dtype = x0.dtype
    n_steps = config.n_steps
    block = min(BLOCK_STEPS, n_steps)
    n_blocks = -(-n_steps // block)
    batch = x0.shape[0]
    key_words = jax.vmap(jax.random.key_data)(keys)
    position0 = scenarios.position.astype(dtype)
    speed0 = scenarios.initial_speed.astype(dtype)
    tracker = _flat_tracker(sensing[2], batch)
    tracks0 = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, tracker.m0_p.shape),
                                     initial_axis_track_carry(tracker))
    first = jax.tree_util.tree_map(lambda a: jnp.moveaxis(a[0], -1, 0),
                                   _sensor_draws(key_words, jnp.zeros(1, jnp.int32), dtype))
    meas0, detected0 = jax.vmap(_measure, in_axes=(0, 0, 0, 0, 0, None, None))(
        x0, scenarios, position0, speed0, first, sensing, config.road)
    tracks0 = _update_tracks(tracker, tracks0, meas0, detected0)
    init = (tuple(x0[:, i] for i in range(x0.shape[1])), position0, speed0, tracks0, meas0, detected0, ego_carry)

    def episode_step(carry, track_view, k, ego_draws, sensor_draws, scenario, consts):
        x_parts, position, speed, meas, detected, ego = carry
        track_position, track_velocity, tracked = track_view
        x = jnp.stack(x_parts)
        scene = _Scene(position, speed, meas, detected, track_position, track_velocity, tracked)
        mode = ego.mode
        ego, x_next, u = ego_update(consts, ego, x, scene, ego_draws)
        collision, off_road = _hazards(x, scene, scenario, config, vehicle)
        next_position, next_speed = _move_neighbours(scenario, position, speed, x, k * config.dt, config, vehicle)
        next_meas, next_detected = _measure(x_next, scenario, next_position, next_speed, sensor_draws, sensing,
                                            config.road)
        lane_y = lane_centre(config.road, scenario.lane).astype(position.dtype)
        out = _StepRecord(x_parts, (u[0], u[1]), mode, jnp.stack([position, lane_y], axis=-1),
                          jnp.stack([speed, jnp.zeros_like(speed)], axis=-1), meas, detected,
                          jnp.concatenate([track_position, track_velocity], axis=-1), tracked, collision, off_road)
        x_next_parts = tuple(x_next[i] for i in range(x_next.shape[0]))
        return (x_next_parts, next_position, next_speed, next_meas, next_detected, ego), out

    episodes_step = jax.vmap(episode_step, in_axes=(0, 0, None, -1, -1, 0, 0))

    def batched_step(carry, k, ego_draws, sensor_draws):
        (x_parts, position, speed, tracks, meas, detected, ego), record = carry
        (x_parts, position, speed, meas, detected, ego), out = episodes_step(
            (x_parts, position, speed, meas, detected, ego), _track_view(tracks, batch), k, ego_draws, sensor_draws,
            scenarios, episode_consts)
        # The tracks of frame k + 1, from its measurements: both travel in the carry to step k + 1. In memory
        # first: fused into the update, the measurement was evaluated again for each of its outputs.
        meas, detected = _materialise(k, (meas, detected))
        tracks = _update_tracks(tracker, tracks, meas, detected)
        out = out._replace(state=jnp.stack(out.state, axis=-1), control=jnp.stack(out.control, axis=-1))
        record = jax.tree_util.tree_map(
            lambda buffer, value: jax.lax.dynamic_update_slice_in_dim(buffer, value[:, None], k, axis=1), record, out)
        return ((x_parts, position, speed, tracks, meas, detected, ego), record), None

    def block_step(carry, b):
        frames = b * block + jnp.arange(block, dtype=jnp.int32)
        # Step k draws the ego's noise of frame k and the sensor's of frame k + 1 (it measures frame k + 1).
        draws = (_ego_draws(key_words, frames, n_ego_noise, n_modes, dtype), _sensor_draws(key_words, frames + 1,
                                                                                            dtype))

        def inner(c, step_inputs):
            k, (e, s) = step_inputs
            return batched_step(c, k, e, s)

        return jax.lax.scan(inner, carry, (frames, draws))

    # The record is written in place, frame by frame, into [B, T, ...] buffers: stacked by the scan as
    # [T, B, ...] it had to be transposed after the loop.
    padded, m, axes = n_blocks * block, MAX_NEIGHBOURS, sensing[2].m0_p.shape[0]

    def buffer(*shape, dtype=dtype):
        return jnp.zeros((batch, padded, *shape), dtype)

    record0 = _StepRecord(buffer(x0.shape[1]), buffer(2), buffer(dtype=jnp.int32), buffer(m, 2), buffer(m, 2),
                          buffer(*meas0.shape[1:]), buffer(m, dtype=bool), buffer(m, 2 * axes),
                          buffer(m, dtype=bool), buffer(dtype=bool), buffer(dtype=bool))
    (_, record), _ = jax.lax.scan(block_step, (init, record0), jnp.arange(n_blocks, dtype=jnp.int32))
    return jax.tree_util.tree_map(lambda a: a[:, :n_steps], record)


def _episode_record(scenarios: Scenario, out: _StepRecord, labels, events) -> EpisodeRecord:
    """``EpisodeRecord`` (``[B, T, ...]``) from the time loop's record."""
    return EpisodeRecord(
        out.state, out.control, out.mode, labels, out.neighbour_positions, out.neighbour_velocities,
        jnp.broadcast_to(scenarios.present[:, None, :], out.measured.shape), out.measurements, out.measured,
        out.track_means, out.tracked, out.collision, out.off_road, events,
    )


def _initial_driver_carry(scenario: Scenario, x0, road: Road) -> _DriverCarry:
    dtype = x0.dtype
    _, other_lane, _ = lane_geometry(x0[PY], road)
    return _DriverCarry(
        mode=jnp.asarray(KEEP, jnp.int32),
        time_in_mode=jnp.zeros((), dtype),
        mode_start_y=x0[PY],
        target_lane_y=lane_centre(road, other_lane).astype(dtype),
        origin_lane=scenario.ego_lane.astype(jnp.int32),
        hold=jnp.zeros((), dtype),
        steer_noise=jnp.zeros((), dtype),
    )


def _simulate_population(keys, scenarios: Scenario, drivers: DriverParams, config: SimulatorConfig,
                         vehicle: VehicleParams, sensing) -> EpisodeRecord:
    """Episodes of population drivers, all arrays with a leading ``[B]`` axis."""
    dyn_keys, label_keys = jnp.moveaxis(jax.vmap(jax.random.split)(keys), 1, 0)
    dtype = jnp.result_type(float)
    x0 = jax.vmap(_initial_ego, in_axes=(0, None, None))(scenarios, config.road, dtype)
    carry = jax.vmap(_initial_driver_carry, in_axes=(0, 0, None))(scenarios, x0, config.road)

    def update(driver, c, x, scene, draws):
        return _driver_step(driver, c, x, scene, draws, config, vehicle)

    out = _rollout(dyn_keys, scenarios, x0, config, vehicle, sensing, update, carry, drivers, 2, _ALLOWED.shape[0])
    labels, events = jax.vmap(human_labels, in_axes=(0, 0, 0, None))(label_keys, out.mode, drivers.labelling,
                                                                     config.dt)
    return _episode_record(scenarios, out, labels, events)


def _batch_of_one(tree):
    return jax.tree_util.tree_map(lambda a: jnp.asarray(a)[None], tree)


def _first(tree):
    return jax.tree_util.tree_map(lambda a: a[0], tree)


def simulate_episode(key, scenario: Scenario, driver: DriverParams, config: SimulatorConfig,
                     vehicle: VehicleParams, sensing=None) -> EpisodeRecord:
    """One episode of a population driver (``simulate_batch`` runs many at once, faster than a ``vmap`` of this).

    ``sensing`` is ``_loop_sensing(config)``, built outside ``jit`` (default: built here, outside jit only).
    """
    sensing = _loop_sensing(config) if sensing is None else sensing
    record = _simulate_population(_batch_of_one(key), _batch_of_one(scenario), _batch_of_one(driver), config,
                                  vehicle, sensing)
    return _first(record)


class _ModelCarry(NamedTuple):
    mode: jnp.ndarray


def _simulate_model(keys, scenarios: Scenario, params, hybrid_config, normaliser, config: SimulatorConfig,
                    vehicle: VehicleParams, sensing) -> EpisodeRecord:
    """Episodes of a fitted hybrid model, all arrays with a leading ``[B]`` axis."""
    from hybrid.core.mode_dynamics import mode_step

    dtype = jnp.result_type(float)
    x0 = jax.vmap(_initial_ego, in_axes=(0, None, None))(scenarios, config.road, dtype)
    observed = jnp.asarray(hybrid_config.observed)
    base = jnp.asarray(hybrid_config.graph.base_modes, jnp.int32)
    allowed = hybrid_config.graph.allowed

    def update(_, c, x, scene, draws):
        pos, vel, valid = scene.track_position, scene.track_velocity, scene.tracked
        z = features(x, pos, vel, valid, hybrid_config.road, hybrid_config.spec)
        ctx = environment(x, pos, vel, valid, hybrid_config.road, hybrid_config.spec)
        mean = mode_step(base[c.mode], x, ctx, params.dynamics, vehicle, hybrid_config.road, hybrid_config.dt)
        std = jnp.exp(params.dynamics.log_noise_std[c.mode])
        x_next = mean.at[observed].add(std * draws.noise)
        logits = guard_row_log_probs(params.guard, normaliser(z), allowed, c.mode)
        next_mode = jnp.argmax(logits + draws.mode_gumbel).astype(jnp.int32)
        return _ModelCarry(next_mode), x_next, jnp.zeros(2, x.dtype)

    # The initial mode from its own key (the time loop's draws use the key's words by counter, not fold_in).
    initial = jax.vmap(lambda k: jax.random.categorical(jax.random.fold_in(k, 0xFFFFFFFF), params.initial_logits))(
        keys)
    out = _rollout(keys, scenarios, x0, config, vehicle, sensing, update, _ModelCarry(initial.astype(jnp.int32)),
                   None, int(observed.shape[0]), len(hybrid_config.graph.base_modes))
    batch = out.mode.shape[0]
    events = LabelEvents(*(jnp.zeros((batch, 0), jnp.int32) for _ in range(4)), jnp.zeros(batch, jnp.int32))
    return _episode_record(scenarios, out, out.mode, events)


def simulate_model_episode(key, scenario: Scenario, params, hybrid_config, normaliser, config: SimulatorConfig,
                           vehicle: VehicleParams, sensing=None) -> EpisodeRecord:
    """One episode of a fitted hybrid model in a sampled scene (``simulate_model_batch`` runs many at once).

    The ego moves by the model's closed-loop mode dynamics plus its noise ``Sigma_q`` on the observed
    components, and its next mode is drawn from the model's guard on the normalised features of the tracks;
    scene, sensors and tracks are those of ``simulate_episode``. ``labels`` are the modes themselves.
    """
    sensing = _loop_sensing(config) if sensing is None else sensing
    record = _simulate_model(_batch_of_one(key), _batch_of_one(scenario), params, hybrid_config, normaliser,
                             config, vehicle, sensing)
    return _first(record)


def _episode_keys(key, episode_indices):
    """``(scenario keys, run keys)`` ``[E]`` of episodes ``episode_indices``."""
    keys = jax.vmap(jax.random.split)(jax.vmap(episode_key, in_axes=(None, 0))(key, episode_indices))
    return keys[:, 0], keys[:, 1]


def _model_episodes(key, episode_indices, params, normaliser, vehicle, sensing, *, hybrid_config, config):
    scenario_keys, run_keys = _episode_keys(key, episode_indices)
    scenarios = jax.vmap(sample_scenario, in_axes=(0, None, None))(scenario_keys, config.scenario, config.road)
    return scenarios, _simulate_model(run_keys, scenarios, params, hybrid_config, normaliser, config, vehicle,
                                      sensing)


def simulate_model_batch(key, episode_indices, model, config: SimulatorConfig = SimulatorConfig(), devices=None,
                         per_device_batch: int | None = None):
    """Roll out a ``HybridModel`` in the scenes of episodes ``episode_indices [E]`` (sharded like
    ``simulate_batch``). The same key and indices give the same scenes as the population's episodes."""
    if model.config.dt != config.dt or model.config.road != config.road:
        raise ValueError(
            f"the model was made for dt={model.config.dt} and {model.config.road}, the simulator runs "
            f"dt={config.dt} on {config.road}"
        )
    per_device_batch = resolve_per_device_batch(per_device_batch, devices, config)
    run = _compiled(_model_episodes, hybrid_config=model.config, config=config)
    args = (key, model.params, model.normaliser, model.vehicle, _loop_sensing(config))
    return _gather(_run_blocks(run, np.asarray(episode_indices, np.int32), None, devices, per_device_batch, args))


PER_DEVICE_BATCH = 128
"""Episodes each CPU device simulates per call. Every call gives each device exactly this many, so the compiled
per-device program, and with it every floating-point result, is the same whatever the device count. On a 2-core
CPU, 128 was faster than 512 and 1024 on one core and fastest on two devices; timed alternating with it in one
process, 64 was slower (0.90) and 256 no faster (0.99) (benchmarks/RESULTS.md, "Batch simulator")."""

ACCELERATOR_MAX_BATCH = 16384
"""The most episodes a GPU or TPU device simulates per call by default (``default_per_device_batch``)."""

ACCELERATOR_MEMORY_SHARE = 0.125
"""The share of an accelerator's memory that one call's records may fill by default."""

RECORD_BYTES_PER_STEP = 210
"""An upper bound on the bytes of the record of one episode-step (ego state, controls, modes, labels, neighbour
truth, measurements and tracks of ``MAX_NEIGHBOURS`` neighbours; 203 at float32)."""


def default_per_device_batch(devices=None, config: SimulatorConfig | None = None) -> int:
    """Episodes per device and call when none is given, for ``devices`` (default ``jax.devices()``).

    ``PER_DEVICE_BATCH`` on CPU devices. A GPU or TPU launches each of the step's kernels (about 280 on a CPU)
    whatever the batch, so it needs far more episodes per call to be busy: the largest power of two, from
    ``PER_DEVICE_BATCH`` to ``ACCELERATOR_MAX_BATCH``, whose records of ``config``'s episodes fill at most
    ``ACCELERATOR_MEMORY_SHARE`` of the smallest device's memory (2048 where the memory is not reported). This
    rule has not been timed on a GPU; pass ``per_device_batch`` to choose.
    """
    devices = jax.devices() if devices is None else list(devices)
    if all(d.platform == "cpu" for d in devices):
        return PER_DEVICE_BATCH
    limits = [(d.memory_stats() or {}).get("bytes_limit") for d in devices]
    if not all(limits):
        return 2048
    config = SimulatorConfig() if config is None else config
    episodes = min(limits) * ACCELERATOR_MEMORY_SHARE / (RECORD_BYTES_PER_STEP * config.n_steps)
    batch = PER_DEVICE_BATCH
    while 2 * batch <= min(episodes, ACCELERATOR_MAX_BATCH):
        batch *= 2
    return batch


def resolve_per_device_batch(value, devices, config: SimulatorConfig) -> int:
    """``value`` checked (a positive integer), or ``default_per_device_batch`` where it is ``None``."""
    if value is None:
        return default_per_device_batch(devices, config)
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise ValueError(f"per_device_batch must be a positive integer, got {value!r}")
    return int(value)


def _run_blocks(run, episode_indices, driver_ids, devices, per_device: int, args: tuple):
    """Run ``run(key_and_args..., indices[, drivers])`` on blocks of ``per_device`` episodes, the blocks dealt to
    the devices in turn and all dispatched at once (asynchronously, so the devices work in parallel); returns the
    ``(output, n_real)`` of each block, in order.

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
    return pending


def _host_blocks(blocks):
    """Host views (numpy, no copy on a CPU) of ``(output, n_real)`` blocks, each block's padding dropped, each as
    soon as it is computed."""
    for out, n in blocks:
        yield jax.tree_util.tree_map(lambda a, n=n: np.asarray(a)[:n], jax.device_get(out))


def _gather(blocks):
    """The host blocks of ``(output, n_real)`` blocks joined along the episodes. Each block is copied into place
    as soon as it is computed, while the devices compute the next ones."""
    total = sum(n for _, n in blocks)
    joined, offset = None, 0
    for part in _host_blocks(blocks):
        if joined is None:
            joined = jax.tree_util.tree_map(lambda a: np.empty((total, *a.shape[1:]), a.dtype), part)
        rows = slice(offset, offset + len(jax.tree_util.tree_leaves(part)[0]))
        for out, a in zip(jax.tree_util.tree_leaves(joined), jax.tree_util.tree_leaves(part), strict=True):
            out[rows] = a
        offset = rows.stop
    return joined


def episode_key(key, episode_index):
    """The key of episode ``episode_index``: everything random about it derives from this."""
    return jax.random.fold_in(key, episode_index)


def _population_episodes(key, episode_indices, driver_ids, population, vehicle, sensing, *, config):
    scenario_keys, run_keys = _episode_keys(key, episode_indices)
    scenarios = jax.vmap(sample_scenario, in_axes=(0, None, None))(scenario_keys, config.scenario, config.road)
    drivers = jax.vmap(select_driver, in_axes=(None, 0))(population, driver_ids)
    return scenarios, _simulate_population(run_keys, scenarios, drivers, config, vehicle, sensing)


COMPILER_OPTIONS = {"xla_cpu_experimental_ynn_fusion_type": ""}
"""XLA options of the simulator's programs: no XNNPACK fusions. XLA:CPU handed them the per-episode guard products
as tiny batched matrix products, several times slower than its own fused loops in the time loop
(benchmarks/RESULTS.md); other backends ignore the option."""


@lru_cache(maxsize=16)
def _compiled(function, **static):
    return jax.jit(partial(function, **static), compiler_options=COMPILER_OPTIONS)


def simulate_batch(key, episode_indices, driver_ids, population: DriverParams,
                   config: SimulatorConfig = SimulatorConfig(), vehicle: VehicleParams | None = None, devices=None,
                   per_device_batch: int | None = None):
    """Simulate episodes ``episode_indices [E]`` driven by ``driver_ids [E]`` (rows of the stacked population).

    The episode axis is split over ``devices`` (default ``jax.devices()``) in blocks of ``per_device_batch``
    (default ``default_per_device_batch``: ``PER_DEVICE_BATCH`` on a CPU) episodes, padded (padding is dropped),
    all devices working at once.
    Returns ``(Scenario, EpisodeRecord)`` with a leading ``[E]`` axis, as numpy arrays on the host.
    """
    return _gather(_population_blocks(key, episode_indices, driver_ids, population, config, vehicle, devices,
                                      per_device_batch))


def simulate_batch_blocks(key, episode_indices, driver_ids, population: DriverParams,
                          config: SimulatorConfig = SimulatorConfig(), vehicle: VehicleParams | None = None,
                          devices=None, per_device_batch: int | None = None) -> list:
    """``simulate_batch`` as the devices computed it: a list of ``(Scenario, EpisodeRecord)`` blocks of
    consecutive episodes (``per_device_batch`` each, the last one shorter), numpy views of the devices' buffers
    on a CPU (no copy).

    Joining the blocks copies about 200 bytes an episode-step; a consumer that copies the data anyway (into
    columns, files) can take the blocks as they are and copy once.
    """
    return list(_host_blocks(_population_blocks(key, episode_indices, driver_ids, population, config, vehicle,
                                                devices, per_device_batch)))


def _population_blocks(key, episode_indices, driver_ids, population: DriverParams, config: SimulatorConfig,
                       vehicle: VehicleParams | None, devices, per_device_batch: int | None) -> list:
    """Check the arguments and dispatch their blocks: ``[(output, n_real)]`` (``_run_blocks``)."""
    vehicle = VehicleParams() if vehicle is None else vehicle
    per_device_batch = resolve_per_device_batch(per_device_batch, devices, config)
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
    args = (key, population, vehicle, _loop_sensing(config))
    return _run_blocks(run, episode_indices, driver_ids, devices, per_device_batch, args)
