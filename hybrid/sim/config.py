"""What the simulator is given and what it returns: its configuration, the record of an episode, and the ego's
sensor and track models built from the configuration."""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp

from dynamics.discretisation import DT
from dynamics.road import Road
from dynamics.traffic import IDMParams
from estimation.kalman import LinearGaussianSSM
from estimation.motion_models import constant_velocity
from estimation.sensors import position_velocity_sensor
from estimation.tracks import TrackerParams, split_axes
from hybrid.core.features import FeatureSpec
from hybrid.data.dataset import NEIGHBOUR_LENGTH, NEIGHBOUR_WIDTH
from hybrid.sim.labelling import LabelEvents
from hybrid.sim.scenarios import ScenarioConfig


class SimulatorConfig(NamedTuple):
    """Static configuration of the simulator (hashable).

    Attributes:
        scenario: how scenarios are sampled (its ``duration`` sets the episode length).
        spec: features the drivers see (paper kind).
        road: the road (two lanes).
        dt: step [s] (the study's 60 Hz by default).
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
    neighbour_length: float = NEIGHBOUR_LENGTH
    neighbour_width: float = NEIGHBOUR_WIDTH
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


def loop_sensing(config: SimulatorConfig, dtype=None) -> tuple:
    """``(SensorModel, noise factor [4, 4], AxisTrackerParams)`` for the simulation loop (build outside ``jit``).

    The tracks' constant-velocity model, measured whole with per-axis noise, splits exactly into independent
    per-axis filters (``estimation.split_axes``), and the sensor's Cholesky factor is computed once here.
    """
    sensor, tracker = sensing_models(config, dtype)
    axis_tracker = split_axes(tracker)
    if axis_tracker is None:  # cannot happen for the models built by sensing_models
        raise ValueError("the simulator's track model must decouple by axis (constant velocity, measured whole)")
    return sensor, jnp.linalg.cholesky(sensor.noise_cov), axis_tracker
