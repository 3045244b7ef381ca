"""Mode controllers of the driver: lane keeping (KEEP), preparing a lane change (PREPARE), changing (CHANGE).

Each controller maps the ego state and what the driver sees (a ``DrivingContext``) to ``[delta, a_x]``:

* KEEP tracks the centre of the current lane with the speed-scheduled LQR and keeps a desired speed and gap
  to the leader with IDM.
* PREPARE keeps the lane but drifts toward the target lane by ``prepare_offset`` (a smooth ramp over
  ``prepare_ramp_time``), and adapts its speed to the chosen gap in the target lane.
* CHANGE follows a quintic from where it started to the target lane centre over ``change_duration``, with
  steady-state feedforward (steer, side-slip, roll) plus the LQR on the error, and settles in the new lane.

Lateral law: ``delta = delta_ff - K(v_x) (z - z_ref)``, ``z = [e_y, e_psi, v_y, r, phi, p]``, where the
reference is the steady cornering state at the reference curvature ``kappa = y_ref'' / v_x^2``.
``controller(mode, ...)`` dispatches on an integer mode inside jit.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from .controller_design import GainSchedule, design_gain_schedule, scheduled_gain
from .discretisation import DT
from .lane_change import quintic_profile
from .params import VehicleParams
from .state import PSI, PY, ROLL, ROLL_RATE, VX, VY, YAW_RATE
from .traffic import IDMParams, idm_acceleration

KEEP, PREPARE, CHANGE = 0, 1, 2
MODE_NAMES = ("KEEP", "PREPARE", "CHANGE")


class ControllerParams(NamedTuple):
    """Parameters ``theta_q`` of the three mode controllers (a pytree a fit can learn).

    Attributes:
        gains: LQR gain schedule over speed (see ``controller_design``).
        desired_speed: speed the driver holds on a free road [m/s].
        idm: car-following parameters (its ``desired_speed`` is overridden by ``desired_speed``).
        prepare_offset: lateral drift toward the target lane while preparing [m].
        prepare_ramp_time: time to reach the drift [s].
        change_duration: lane-change duration T of the quintic [s].
        gap_position_gain: acceleration per metre of offset to the chosen target-lane gap [1/s^2].
        gap_speed_gain: acceleration per m/s of speed difference to the target lane [1/s].
    """

    gains: GainSchedule
    desired_speed: float = 17.5
    idm: IDMParams = IDMParams(time_headway=1.5, min_gap=2.0, max_accel=1.5, comfortable_decel=3.0)
    prepare_offset: float = 0.4
    prepare_ramp_time: float = 1.5
    change_duration: float = 4.0
    gap_position_gain: float = 0.04
    gap_speed_gain: float = 0.4


def default_controller_params(vehicle: VehicleParams | None = None, dt=DT, **overrides):
    """``ControllerParams`` with LQR gains designed for ``vehicle`` (default ``VehicleParams()``)."""
    vehicle = VehicleParams() if vehicle is None else vehicle
    return ControllerParams(gains=design_gain_schedule(vehicle, dt=dt), **overrides)


class DrivingContext(NamedTuple):
    """What the driver's controller sees at one step (scalars for one vehicle; batch with vmap).

    Attributes:
        lane_y: centre of the lane the driver is in (or leaving) [m].
        target_lane_y: centre of the lane the driver wants [m] (equal to ``lane_y`` when none).
        time_in_mode: time since the current mode began [s].
        mode_start_y: lateral position when the current mode began [m].
        lead_gap: bumper-to-bumper gap to the leader in the lane being followed [m]; inf if none.
        lead_speed: the leader's speed [m/s].
        gap_present: 1.0 if a target-lane gap has been chosen, else 0.0.
        gap_offset: longitudinal offset from the ego to the chosen gap's centre [m] (ahead > 0).
        gap_speed: speed of the target-lane traffic around the gap [m/s].
    """

    lane_y: float
    target_lane_y: float
    time_in_mode: float = 0.0
    mode_start_y: float = 0.0
    lead_gap: float = float("inf")
    lead_speed: float = 0.0
    gap_present: float = 0.0
    gap_offset: float = 0.0
    gap_speed: float = 0.0


def track_lateral_reference(state, y_ref, y_ref_rate, y_ref_accel, gains, vehicle: VehicleParams):
    """Steering [rad] that tracks a lateral reference ``y_ref(t)`` on the straight road.

    Args:
        state: ``[8]`` ego state.
        y_ref, y_ref_rate, y_ref_accel: reference position [m], its rate [m/s] and acceleration [m/s^2].
        gains: ``GainSchedule``.
        vehicle: vehicle parameters (for the steady-state feedforward).
    """
    vx = jnp.maximum(state[VX], 1.0)
    curvature = y_ref_accel / vx**2
    lat_acc = vx**2 * curvature
    r_ref = vx * curvature
    rear_force = vehicle.mass * lat_acc * vehicle.cg_to_front_axle / vehicle.wheelbase
    vy_ref = vehicle.cg_to_rear_axle * r_ref - vx * rear_force / vehicle.cornering_stiffness_rear
    psi_ref = (y_ref_rate - vy_ref) / vx
    roll_ref = vehicle.roll_gradient * lat_acc
    feedforward = vehicle.wheelbase * curvature + vehicle.understeer_gradient * lat_acc
    error = (
        state[PY] - y_ref,
        state[PSI] - psi_ref,
        state[VY] - vy_ref,
        state[YAW_RATE] - r_ref,
        state[ROLL] - roll_ref,
        state[ROLL_RATE],
    )
    gain = scheduled_gain(gains, state[VX])
    # Written out rather than `gain @ error`: under vmap a small dot or reduction is far slower on a CPU
    # than six multiply-adds.
    feedback = gain[0] * error[0]
    for i in range(1, 6):
        feedback = feedback + gain[i] * error[i]
    return feedforward - feedback


def _following_accel(state, context: DrivingContext, params: ControllerParams):
    idm = params.idm._replace(desired_speed=params.desired_speed)
    return idm_acceleration(state[VX], context.lead_speed, context.lead_gap, idm)


def _side(context: DrivingContext):
    return jnp.sign(context.target_lane_y - context.lane_y)


def keep_control(state, context: DrivingContext, params: ControllerParams, vehicle: VehicleParams):
    """KEEP: centre of the current lane, desired speed and gap. Returns ``[2]``."""
    steer = track_lateral_reference(state, context.lane_y, 0.0, 0.0, params.gains, vehicle)
    return jnp.stack([steer, _following_accel(state, context, params)])


def prepare_control(state, context: DrivingContext, params: ControllerParams, vehicle):
    """PREPARE: drift toward the target lane, match the chosen gap's position and speed. ``[2]``."""
    start = context.mode_start_y
    end = context.lane_y + _side(context) * params.prepare_offset
    y_ref, y_rate, y_acc = quintic_profile(context.time_in_mode, params.prepare_ramp_time, start, end)
    steer = track_lateral_reference(state, y_ref, y_rate, y_acc, params.gains, vehicle)
    follow = _following_accel(state, context, params)
    align = params.gap_position_gain * context.gap_offset + params.gap_speed_gain * (context.gap_speed - state[VX])
    accel = jnp.where(context.gap_present > 0.5, jnp.minimum(follow, align), follow)
    return jnp.stack([steer, accel])


def change_control(state, context: DrivingContext, params: ControllerParams, vehicle):
    """CHANGE: quintic from ``mode_start_y`` to the target lane centre, then hold it. ``[2]``."""
    y_ref, y_rate, y_acc = quintic_profile(
        context.time_in_mode, params.change_duration, context.mode_start_y, context.target_lane_y
    )
    steer = track_lateral_reference(state, y_ref, y_rate, y_acc, params.gains, vehicle)
    return jnp.stack([steer, _following_accel(state, context, params)])


MODE_CONTROLLERS = (keep_control, prepare_control, change_control)


def controller(mode, state, context: DrivingContext, params: ControllerParams, vehicle):
    """Control ``[delta, a_x]`` of mode ``mode`` (int, may be traced): KEEP=0, PREPARE=1, CHANGE=2.

    Modes outside ``[0, 2]`` are clamped. The same control as ``MODE_CONTROLLERS[mode]``, computed without a
    branch per mode: the modes differ only in the lateral reference (the lane centre, or a quintic with the
    mode's duration and end) and in PREPARE's gap alignment, so the reference is chosen first and the LQR and
    IDM run once (under ``vmap`` a ``lax.switch`` would evaluate all three controllers).
    """
    mode = jnp.clip(mode, 0, len(MODE_CONTROLLERS) - 1)
    preparing = mode == PREPARE
    duration = jnp.where(preparing, params.prepare_ramp_time, params.change_duration)
    end = jnp.where(preparing, context.lane_y + _side(context) * params.prepare_offset, context.target_lane_y)
    y_ref, y_rate, y_acc = quintic_profile(context.time_in_mode, duration, context.mode_start_y, end)
    keeping = mode == KEEP
    y_ref = jnp.where(keeping, context.lane_y, y_ref)
    y_rate = jnp.where(keeping, 0.0, y_rate)
    y_acc = jnp.where(keeping, 0.0, y_acc)
    steer = track_lateral_reference(state, y_ref, y_rate, y_acc, params.gains, vehicle)
    follow = _following_accel(state, context, params)
    align = params.gap_position_gain * context.gap_offset + params.gap_speed_gain * (context.gap_speed - state[VX])
    accel = jnp.where(preparing & (context.gap_present > 0.5), jnp.minimum(follow, align), follow)
    return jnp.stack([steer, accel])
