"""Per-mode closed-loop dynamics of the observed ego state and their Gaussian log-likelihood.

``F_q(x_k)`` is one vehicle step (``dynamics.rk4_step``) under the controller of mode q, driven only by the
state and the traffic (no recorded control input: the study's portability point). For a likelihood the modes
must be Markov in ``(x, traffic)``, so each mode's lateral law is a state feedback toward a mode target:

* KEEP: the centre of the current lane;
* PREPARE: the current lane's centre shifted toward the other lane by ``prepare_offset``;
* CHANGE: the next lane centre in the direction the car moves laterally (the other lane while it barely
  moves), so the target stays the new lane after the car has crossed the line.

The car follows the lateral speed ``v_q tanh(g_q (target - y) / v_q)`` (``v_q = lateral_speed``, ``g_q =
lateral_gain``: the gain near the target, the speed far from it) through the
speed-scheduled LQR of ``dynamics``; speed comes from IDM (PREPARE also matches the other lane's gap).
``log p(x_{k+1} | x_k, q) = log N(x_{k+1}[obs]; F_q(x_k)[obs], diag(sigma_q^2))`` on the observed components.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from dynamics.controllers import (
    CHANGE,
    KEEP,
    PREPARE,
    ControllerParams,
    DrivingContext,
    track_lateral_reference,
)
from dynamics.discretisation import rk4_step
from dynamics.params import VehicleParams
from dynamics.road import Road
from dynamics.state import PSI, PY, VX, VY, YAW_RATE, world_observation
from dynamics.traffic import idm_acceleration

OBSERVED = (PY, PSI, VX, VY, YAW_RATE)
"""Default observed components of the ego state: lateral position, heading, velocities, yaw rate."""
LATERAL_MOTION_THRESHOLD = 0.2
"""Lateral speed [m/s] above which a CHANGE targets the lane it moves toward."""


class ModeDynamicsParams(NamedTuple):
    """Parameters theta_q and Sigma_q of the mode dynamics (a pytree a fit can learn).

    Attributes:
        controls: the controller parameters shared by the modes (LQR schedule, desired speed, IDM,
            ``prepare_offset``, gap gains).
        lateral_speed: ``[3]`` largest lateral speed of KEEP, PREPARE, CHANGE [m/s].
        lateral_gain: ``[3]`` lateral speed per metre of offset near the target [1/s].
        log_noise_std: ``[K, O]`` log standard deviation of the one-step prediction error of each mode on each
            observed component (units of the component).
    """

    controls: ControllerParams
    lateral_speed: jnp.ndarray
    lateral_gain: jnp.ndarray
    log_noise_std: jnp.ndarray


def default_mode_dynamics(controls: ControllerParams, n_modes: int = 3, observed=OBSERVED) -> ModeDynamicsParams:
    """Typical values: lane keeping slow, a lane change at up to 1.2 m/s lateral speed."""
    noise = np.log(np.array([0.01, 0.002, 0.0005, 0.004, 0.004, 0.002, 0.001, 0.002]))[list(observed)]
    return ModeDynamicsParams(
        controls=controls,
        lateral_speed=jnp.array([0.4, 0.3, 1.2]),
        lateral_gain=jnp.array([0.5, 0.75, 1.0]),
        log_noise_std=jnp.asarray(np.tile(noise, (n_modes, 1)), dtype=jnp.float32),
    )


def lateral_target(base_mode, ego_state, context: DrivingContext, params: ModeDynamicsParams, road: Road):
    """Target lateral position [m] of a base mode (KEEP/PREPARE/CHANGE) at one instant."""
    y = ego_state[PY]
    side = jnp.sign(context.target_lane_y - context.lane_y)
    lateral_velocity = world_observation(ego_state)[3]
    w = road.lane_width
    toward_left = jnp.clip(jnp.ceil(y / w - 0.5), 0, road.n_lanes - 1)
    toward_right = jnp.clip(jnp.floor(y / w - 0.5), 0, road.n_lanes - 1)
    moving = jnp.abs(lateral_velocity) > LATERAL_MOTION_THRESHOLD
    change_target = jnp.where(
        moving, (jnp.where(lateral_velocity > 0, toward_left, toward_right) + 0.5) * w, context.target_lane_y
    )
    targets = jnp.stack([context.lane_y, context.lane_y + side * params.controls.prepare_offset, change_target])
    return targets[base_mode]


def mode_control(
    base_mode,
    ego_state,
    context: DrivingContext,
    params: ModeDynamicsParams,
    vehicle: VehicleParams,
    road: Road,
):
    """``[2]`` control of a base mode (int, may be traced) from the state and the traffic."""
    y = ego_state[PY]
    target = lateral_target(base_mode, ego_state, context, params, road)
    speed = params.lateral_speed[base_mode]
    speed_ref = speed * jnp.tanh(params.lateral_gain[base_mode] * (target - y) / speed)
    steer = track_lateral_reference(ego_state, y, speed_ref, 0.0, params.controls.gains, vehicle)
    c = params.controls
    idm = c.idm._replace(desired_speed=c.desired_speed)
    follow = idm_acceleration(ego_state[VX], context.lead_speed, context.lead_gap, idm)
    align = c.gap_position_gain * context.gap_offset + c.gap_speed_gain * (context.gap_speed - ego_state[VX])
    prepare_accel = jnp.where(context.gap_present > 0.5, jnp.minimum(follow, align), follow)
    accel = jnp.where(base_mode == PREPARE, prepare_accel, follow)
    return jnp.stack([steer, accel])


def mode_step(base_mode, ego_state, context, params: ModeDynamicsParams, vehicle, road: Road, dt: float):
    """``F_q(x)``: the next ego state ``[8]`` under base mode ``base_mode``, ``dt`` [s] later."""
    return rk4_step(ego_state, mode_control(base_mode, ego_state, context, params, vehicle, road), vehicle, dt)


def transition_log_likelihoods(
    ego_states,
    contexts: DrivingContext,
    params: ModeDynamicsParams,
    vehicle,
    road: Road,
    base_modes: tuple,
    observed: tuple,
    dt: float,
):
    """``[T - 1, K]`` log p(x_{k+1} | x_k, q) for an episode of ``[T, 8]`` states and ``[T]`` contexts.

    Args:
        base_modes: ``K`` base modes (KEEP / PREPARE / CHANGE) of the graph's modes.
        observed: ``O`` ego state components scored.
        dt: sample time of the episode [s].
    """
    current = ego_states[:-1]
    ctx = jax.tree_util.tree_map(lambda a: a[:-1], contexts)
    unique = tuple(sorted(set(int(b) for b in base_modes)))

    def predict(x, c):
        return jnp.stack([mode_step(q, x, c, params, vehicle, road, dt) for q in unique])

    predicted = jax.vmap(predict)(current, ctx)  # [T-1, B, 8] for the distinct base modes
    index = jnp.asarray([unique.index(int(b)) for b in base_modes])
    obs = jnp.asarray(observed)
    residual = ego_states[1:, None, :][..., obs] - predicted[:, index][..., obs]  # [T-1, K, O]
    return _diagonal_gaussian_log_density(residual, params.log_noise_std)


def _diagonal_gaussian_log_density(residual, log_std):
    """``log N(residual; 0, diag exp(log_std)^2)`` summed over the last axis (broadcast)."""
    z = residual * jnp.exp(-log_std)
    return jnp.sum(-0.5 * z**2 - log_std - 0.5 * np.log(2 * np.pi), axis=-1)


def labelled_transition_log_likelihoods(
    ego_states,
    contexts: DrivingContext,
    params: ModeDynamicsParams,
    vehicle,
    road: Road,
    base_modes: tuple,
    observed: tuple,
    dt: float,
    step_modes,
):
    """``[T - 1]`` log p(x_{k+1} | x_k, q_k) along known modes ``step_modes [T - 1]`` (ints, indices into
    ``base_modes``): ``transition_log_likelihoods(...)[k, step_modes[k]]`` with one vehicle step per frame instead of
    one per mode, what a fit on labels needs. Arguments otherwise as `transition_log_likelihoods`."""
    base = jnp.asarray([int(b) for b in base_modes])[step_modes]
    ctx = jax.tree_util.tree_map(lambda a: a[:-1], contexts)
    predicted = jax.vmap(lambda q, x, c: mode_step(q, x, c, params, vehicle, road, dt))(base, ego_states[:-1], ctx)
    obs = jnp.asarray(observed)
    residual = ego_states[1:][..., obs] - predicted[..., obs]  # [T-1, O]
    return _diagonal_gaussian_log_density(residual, params.log_noise_std[step_modes])


__all__ = [
    "CHANGE",
    "KEEP",
    "OBSERVED",
    "PREPARE",
    "ModeDynamicsParams",
    "default_mode_dynamics",
    "labelled_transition_log_likelihoods",
    "lateral_target",
    "mode_control",
    "mode_step",
    "transition_log_likelihoods",
]
