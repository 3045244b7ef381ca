"""One step of a population driver in the time loop: its control, the vehicle step and its next mode.

A logistic driver draws its next mode from its guard (``argmax`` of the guard row's log-probabilities plus Gumbel
noise, a categorical draw); a gap-acceptance driver decides by its rules (``rule_next_mode``). Either way, below
its ``min_change_speed`` a driver keeps its lane (``slow_keeps_lane``). See ``hybrid.sim.drivers`` for the two
kinds.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from dynamics.controllers import CHANGE, KEEP, PREPARE, controller
from dynamics.discretisation import rk4_step
from dynamics.params import VehicleParams
from dynamics.road import Road, lane_centre, lane_index
from dynamics.state import PY, VX
from hybrid.core.environment import environment
from hybrid.core.features import features, lane_geometry
from hybrid.core.guards import guard_row_log_probs
from hybrid.core.modes import three_mode_graph
from hybrid.sim.config import SimulatorConfig
from hybrid.sim.drivers import GAP_ACCEPTANCE, LOGISTIC, DriverParams
from hybrid.sim.frame_draws import EgoDraws
from hybrid.sim.scenarios import Scenario
from hybrid.sim.time_loop import Scene

ALLOWED = three_mode_graph().allowed
"""``[3, 3]`` allowed transitions of the drivers' modes."""

N_DRIVER_NOISE = 2
"""Standard normals a population driver draws per step: steering, acceleration."""


class DriverCarry(NamedTuple):
    """What a population driver carries from step to step (scalars of one episode)."""

    mode: jnp.ndarray
    time_in_mode: jnp.ndarray  # [s]
    mode_start_y: jnp.ndarray  # [m], lateral position where the mode began
    target_lane_y: jnp.ndarray  # [m], centre of the lane a change goes to
    origin_lane: jnp.ndarray
    hold: jnp.ndarray  # [s], how long a rule driver's condition has held
    steer_noise: jnp.ndarray  # [rad], the Ornstein-Uhlenbeck steering noise


def initial_driver_carry(scenario: Scenario, x0, road: Road) -> DriverCarry:
    """The carry at frame 0: KEEP in the scenario's lane, the other lane as the target."""
    dtype = x0.dtype
    _, other_lane, _ = lane_geometry(x0[PY], road)
    return DriverCarry(
        mode=jnp.asarray(KEEP, jnp.int32),
        time_in_mode=jnp.zeros((), dtype),
        mode_start_y=x0[PY],
        target_lane_y=lane_centre(road, other_lane).astype(dtype),
        origin_lane=scenario.ego_lane.astype(jnp.int32),
        hold=jnp.zeros((), dtype),
        steer_noise=jnp.zeros((), dtype),
    )


def rule_next_mode(driver: DriverParams, carry: DriverCarry, x, z, config: SimulatorConfig):
    """Gap acceptance with hysteresis and a reaction time: the next mode and the updated hold timer [s]."""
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


def change_settles_in_new_lane(driver: DriverParams, carry: DriverCarry, x, z, next_mode, config: SimulatorConfig):
    """``next_mode`` with a logistic driver's CHANGE held until the car has crossed into the new lane and is within
    ``settle_offset`` of its centre, where the rule driver ends it too.

    Below about 17 m/s the heading of a lane change passes 0.1 rad at the centre line, where the logistic guard's
    heading term (400 per rad) outweighs its offset term: without the hold the change would end as the car
    crosses the line, and the lane keeper would take over 1.8 m from the new centre with a steering step of about
    0.4 rad in one frame."""
    col = config.spec.names.index("ego_lateral_offset")
    crossed = lane_index(config.road, x[PY]) != carry.origin_lane
    settled = crossed & (z[col] < driver.settle_offset)
    held = (driver.kind == LOGISTIC) & (carry.mode == CHANGE) & (next_mode != CHANGE) & ~settled
    return jnp.where(held, CHANGE, next_mode).astype(jnp.int32)


def slow_keeps_lane(driver: DriverParams, mode, next_mode, speed):
    """``next_mode`` with no PREPARE or CHANGE begun or PREPARE kept while ``speed`` [m/s] is below the driver's
    ``min_change_speed``: KEEP stays KEEP, PREPARE goes back to KEEP, a CHANGE under way goes on as decided.
    Returns ``(next mode, slow)``, ``slow`` True where the rule applies."""
    slow = speed < driver.min_change_speed
    held = slow & (mode != CHANGE) & (next_mode != KEEP)
    return jnp.where(held, KEEP, next_mode).astype(jnp.int32), slow & (mode != CHANGE)


def driver_step(driver: DriverParams, carry: DriverCarry, x, scene: Scene, draws: EgoDraws,
                config: SimulatorConfig, vehicle: VehicleParams):
    """Control, vehicle step and next mode of a population driver (``draws.noise``: steering, acceleration).

    Returns ``(DriverCarry of the next frame, x_next [8], u [2])``.
    """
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

    log_probs = guard_row_log_probs(driver.guard, z, ALLOWED, carry.mode)
    logistic_mode = jnp.argmax(log_probs + draws.mode_gumbel).astype(jnp.int32)
    rule_mode, hold = rule_next_mode(driver, carry, x, z, config)
    next_mode = jnp.where(driver.kind == GAP_ACCEPTANCE, rule_mode, logistic_mode)
    next_mode = change_settles_in_new_lane(driver, carry, x, z, next_mode, config)
    next_mode, slow = slow_keeps_lane(driver, carry.mode, next_mode, x[VX])
    # A rule driver's conditions do not build up while it is too slow to change lanes.
    hold = jnp.where(slow, 0.0, hold)
    switched = next_mode != carry.mode
    _, other_lane, _ = lane_geometry(x_next[PY], road)
    entering = switched & (next_mode != KEEP)
    new_carry = DriverCarry(
        mode=next_mode,
        time_in_mode=jnp.where(switched, 0.0, carry.time_in_mode + config.dt),
        mode_start_y=jnp.where(switched, x_next[PY], carry.mode_start_y),
        target_lane_y=jnp.where(entering & (next_mode == PREPARE), lane_centre(road, other_lane), carry.target_lane_y),
        origin_lane=jnp.where(switched, lane_index(road, x_next[PY]), carry.origin_lane).astype(jnp.int32),
        hold=jnp.where(driver.kind == GAP_ACCEPTANCE, hold, 0.0),
        steer_noise=steer_noise,
    )
    return new_carry, x_next, u
