"""dynamics: physics and control of the ego car and its neighbours, in JAX (nothing probabilistic).

* ``params``: ``VehicleParams`` (CommonRoad vehicle 2 defaults, with roll).
* ``state``: state/control layout and the world-frame observation ``[p_x, p_y, v_x, v_y, theta]``.
* ``tyres``: linear, Dugoff and simplified Pacejka lateral tyre forces.
* ``vehicle_model``: continuous bicycle-plus-roll model with a low-speed kinematic guard.
* ``discretisation``: RK4/Euler step at 60 Hz, ``drift`` f(x), ``input_effect`` g(x, u), ``simulate``.
* ``road``: straight multi-lane road, lanes, offsets, bounding-box lane exit.
* ``linearisation``: Jacobians, ``control.StateSpace``, lateral error model, zero-order hold.
* ``controller_design``: LQR gain schedule over speed (python-control).
* ``lane_change``: quintic lateral reference.
* ``controllers``: KEEP / PREPARE / CHANGE controllers and ``controller(mode, ...)``.
* ``traffic``: IDM, scripted speed profiles, neighbour stepping.
"""

from .controller_design import GainSchedule, design_gain_schedule, lane_keeping_gain, scheduled_gain
from .controllers import (
    CHANGE,
    KEEP,
    MODE_NAMES,
    PREPARE,
    ControllerParams,
    DrivingContext,
    change_control,
    controller,
    default_controller_params,
    keep_control,
    prepare_control,
)
from .discretisation import DT, EULER, RK4, drift, euler_step, input_effect, rk4_step, simulate, step
from .lane_change import QUINTIC_PEAK_ACCEL, quintic_profile
from .linearisation import (
    lateral_error_model,
    linearize_continuous,
    linearize_step,
    to_state_space,
    zero_order_hold,
)
from .params import GRAVITY, VehicleParams
from .road import (
    Road,
    box_outside_lane,
    lane_centre,
    lane_centres,
    lane_exit_time,
    lane_index,
    lateral_offset,
    on_road,
)
from .state import STATE_NAMES, STATE_UNITS, make_state, world_observation
from .traffic import (
    IDMParams,
    ScriptedSpeed,
    TrafficParams,
    TrafficState,
    idm_acceleration,
    leaders,
    scripted_distance,
    scripted_speed,
    simulate_traffic,
    traffic_step,
)
from .tyres import DUGOFF, LINEAR, PACEJKA, lateral_force
from .vehicle_model import limit_control, vehicle_derivative

__all__ = [name for name in dir() if not name.startswith("_")]
