"""Generic inference over arrays: sensors, Kalman filtering of tracks, and discrete-mode posteriors.

Functional core: parameters and results are `typing.NamedTuple` pytrees, functions are pure and
written for one sequence (batch with `jax.vmap`), loops over time are `jax.lax.scan`, randomness
takes an explicit `jax.random` key. Public functions check concrete inputs at the boundary and raise
`ValueError`/`TypeError` naming the argument; under `jit`/`vmap`/`grad` the value checks are skipped.
"""

from estimation.filterpy_bridge import from_filterpy, to_filterpy
from estimation.gpb2 import gpb2_filter
from estimation.hmm import (
    HMMFilterResult,
    HMMOnlineState,
    HMMSmootherResult,
    ViterbiResult,
    hmm_backward,
    hmm_filter,
    hmm_online_start,
    hmm_online_step,
    hmm_sample,
    hmm_smoother,
    hmm_viterbi,
)
from estimation.imm import IMMParams, IMMResult, IMMState, imm_filter, imm_start, imm_update
from estimation.imm_batch import imm_filter_batch
from estimation.kalman import (
    KalmanFilterResult,
    KalmanSmootherResult,
    LinearGaussianSSM,
    kalman_filter,
    rts_smoother,
)
from estimation.kim_smoother import SwitchingSmootherResult, kim_mode_probabilities, kim_smoother
from estimation.motion_models import MotionModel, constant_acceleration, constant_velocity
from estimation.sensors import (
    Measurements,
    SensorModel,
    measure,
    position_sensor,
    position_velocity_sensor,
    sample_measurements,
)
from estimation.tracks import (
    AxisTrackCarry,
    AxisTrackerParams,
    TrackerParams,
    Tracks,
    axis_track_step,
    axis_track_update,
    initial_axis_track_carry,
    initial_track_carry,
    split_axes,
    track,
    track_identities,
    track_step,
)

__all__ = [
    "AxisTrackCarry",
    "AxisTrackerParams",
    "HMMFilterResult",
    "HMMOnlineState",
    "HMMSmootherResult",
    "IMMParams",
    "IMMResult",
    "IMMState",
    "KalmanFilterResult",
    "KalmanSmootherResult",
    "LinearGaussianSSM",
    "Measurements",
    "MotionModel",
    "SensorModel",
    "SwitchingSmootherResult",
    "TrackerParams",
    "Tracks",
    "ViterbiResult",
    "axis_track_step",
    "axis_track_update",
    "constant_acceleration",
    "constant_velocity",
    "from_filterpy",
    "gpb2_filter",
    "hmm_backward",
    "hmm_filter",
    "hmm_online_start",
    "hmm_online_step",
    "hmm_sample",
    "hmm_smoother",
    "hmm_viterbi",
    "imm_filter",
    "imm_filter_batch",
    "imm_start",
    "imm_update",
    "initial_axis_track_carry",
    "initial_track_carry",
    "kalman_filter",
    "kim_mode_probabilities",
    "kim_smoother",
    "measure",
    "position_sensor",
    "position_velocity_sensor",
    "rts_smoother",
    "sample_measurements",
    "split_axes",
    "to_filterpy",
    "track",
    "track_identities",
    "track_step",
]
