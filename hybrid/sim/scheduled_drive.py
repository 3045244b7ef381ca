"""A closed-loop drive through a fixed mode schedule: KEEP -> PREPARE -> CHANGE -> KEEP.

The ego car follows a lead car that slows down in the right lane, prepares, changes to the left lane and
settles there. Modes switch at fixed times here (the learned guards of the hybrid model decide them
elsewhere); everything else is the closed loop of ``dynamics``: controllers, vehicle model, traffic.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from dynamics.controllers import CHANGE, KEEP, PREPARE, ControllerParams, DrivingContext, controller
from dynamics.discretisation import DT, rk4_step
from dynamics.params import VehicleParams
from dynamics.road import Road, lane_centre, lane_index
from dynamics.state import PX, PY, make_state
from dynamics.traffic import ScriptedSpeed, scripted_distance, scripted_speed


class ModeSchedule(NamedTuple):
    """Durations of the phases of the drive [s]."""

    keep: float = 4.0
    prepare: float = 2.0
    change: float = 4.0
    settle: float = 6.0


class DriveResult(NamedTuple):
    """A simulated drive: ``T + 1`` samples of state, ``T`` of control and mode.

    Attributes:
        time: ``[T + 1]`` [s].
        states: ``[T + 1, 8]`` ego states.
        controls: ``[T, 2]`` applied ``[delta, a_x]``.
        modes: ``[T]`` mode during each step.
        lead_position, lead_speed: ``[T + 1]`` the lead car's centre position [m] and speed [m/s].
    """

    time: jnp.ndarray
    states: jnp.ndarray
    controls: jnp.ndarray
    modes: jnp.ndarray
    lead_position: jnp.ndarray
    lead_speed: jnp.ndarray


def schedule_modes(schedule: ModeSchedule, dt: float = DT) -> jnp.ndarray:
    """``[T]`` integer modes of the schedule sampled every ``dt``."""
    phases = [
        (KEEP, schedule.keep),
        (PREPARE, schedule.prepare),
        (CHANGE, schedule.change),
        (KEEP, schedule.settle),
    ]
    return jnp.concatenate([jnp.full(round(d / dt), m, dtype=jnp.int32) for m, d in phases])


def scheduled_drive(
    vehicle: VehicleParams,
    controls: ControllerParams,
    road: Road = Road(),
    schedule: ModeSchedule = ModeSchedule(),
    initial_speed: float = 17.0,
    lead_gap: float = 35.0,
    lead_profile: ScriptedSpeed = ScriptedSpeed(initial=17.0, final=12.0, start=1.0, ramp=4.0),
    dt: float = DT,
) -> DriveResult:
    """Simulate the drive with ``lax.scan`` (one ego car; ``vmap`` over parameters for batches)."""
    if schedule.change > 0 and abs(schedule.change - float(controls.change_duration)) > 1e-9:
        controls = controls._replace(change_duration=schedule.change)
    modes = schedule_modes(schedule, dt)
    start_lane, target_lane = 0, 1
    lane_y0 = lane_centre(road, start_lane)
    x0 = make_state(py=lane_y0, vx=initial_speed)
    lead_offset = lead_gap + vehicle.length

    def body(carry, inputs):
        x, prev_mode, t_mode, start_y, lane_y = carry
        k, mode = inputs
        t = k * dt
        switched = mode != prev_mode
        t_mode = jnp.where(switched, 0.0, t_mode)
        start_y = jnp.where(switched, x[PY], start_y)
        # After a lane change the driver keeps the lane it arrived in.
        lane_y = jnp.where(switched & (prev_mode == CHANGE), lane_centre(road, target_lane), lane_y)
        lead_s = lead_offset + scripted_distance(lead_profile, t)
        in_lead_lane = lane_index(road, x[PY]) == start_lane
        gap = jnp.where(in_lead_lane, lead_s - x[PX] - vehicle.length, jnp.inf)
        context = DrivingContext(
            lane_y=lane_y,
            target_lane_y=lane_centre(road, target_lane),
            time_in_mode=t_mode,
            mode_start_y=start_y,
            lead_gap=gap,
            lead_speed=scripted_speed(lead_profile, t),
        )
        u = controller(mode, x, context, controls, vehicle)
        x_next = rk4_step(x, u, vehicle, dt)
        return (x_next, mode, t_mode + dt, start_y, lane_y), (x_next, u)

    ks = jnp.arange(modes.shape[0])
    init = (x0, jnp.int32(KEEP), 0.0, lane_y0, lane_y0)
    _, (states, applied) = jax.lax.scan(body, init, (ks, modes))
    time = jnp.arange(modes.shape[0] + 1) * dt
    states = jnp.concatenate([x0[None], states])
    lead_position = lead_offset + scripted_distance(lead_profile, time)
    return DriveResult(time, states, applied, modes, lead_position, scripted_speed(lead_profile, time))
