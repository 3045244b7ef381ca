"""Continuous-time bicycle-plus-roll vehicle model: lateral, yaw, roll and longitudinal motion.

Single-track model with the sprung mass rolling about a roll axis (lateral-yaw-roll equations, body frame):

    m (dvy/dt + vx r) - m_s h dp/dt                  = F_yf cos(delta) + F_yr
    I_z dr/dt - I_xz dp/dt                           = l_f F_yf cos(delta) - l_r F_yr
    (I_xs + m_s h^2) dp/dt - I_xz dr/dt - m_s h a_y  = (m_s g h - K_phi) phi - C_phi p
    dphi/dt = p,   dvx/dt = a_x + vy r,   a_y = dvy/dt + vx r

with axle forces from the tyre model, slip angles alpha_f = delta - (vy + l_f r)/vx and
alpha_r = -(vy - l_r r)/vx, and cornering stiffness scaled by the axle load (longitudinal load transfer).
Below ``kinematic_below`` the lateral motion follows the kinematic bicycle (no tyre slip); up to
``dynamic_above`` the two are blended smoothly, so nothing divides by a vanishing speed.
"""

from __future__ import annotations

import jax.numpy as jnp

from .params import GRAVITY, VehicleParams
from .state import ACCEL, PSI, ROLL, ROLL_RATE, STEER, VX, VY, YAW_RATE
from .tyres import LINEAR, lateral_force

KINEMATIC_RELAXATION_TIME = 0.1
"""Time constant [s] with which v_y and r settle onto the kinematic bicycle at low speed."""
STOP_SPEED = 0.5
"""Braking fades out linearly below this speed [m/s], so the car stops instead of reversing."""


def limit_control(control, vx, params: VehicleParams):
    """Clip ``[delta, a_x]`` to the actuator limits at longitudinal speed ``vx``.

    |delta| <= max_steer; -max_accel <= a_x <= max_accel * min(1, switch_speed / vx) (power limit);
    no acceleration above max_speed; braking fades out below ``STOP_SPEED`` (no reversing).

    Args:
        control: ``[..., 2]`` steering [rad] and acceleration [m/s^2].
        vx: ``[...]`` longitudinal speed [m/s].
    Returns:
        ``(delta, a_x)``, each ``[...]``.
    """
    delta = jnp.clip(control[..., STEER], -params.max_steer, params.max_steer)
    power_limit = params.max_accel * params.switch_speed / jnp.maximum(vx, params.switch_speed)
    upper = jnp.where(vx >= params.max_speed, 0.0, power_limit)
    accel = jnp.clip(control[..., ACCEL], -params.max_accel, upper)
    braking_fade = jnp.clip(vx / STOP_SPEED, 0.0, 1.0)
    accel = jnp.where(accel < 0.0, accel * braking_fade, accel)
    return delta, accel


def axle_loads(accel, params: VehicleParams):
    """Front and rear normal loads [N] with longitudinal load transfer at acceleration ``accel``."""
    m, L, h = params.mass, params.wheelbase, params.cg_height
    front = m * (GRAVITY * params.cg_to_rear_axle - accel * h) / L
    rear = m * (GRAVITY * params.cg_to_front_axle + accel * h) / L
    return jnp.maximum(front, 0.0), jnp.maximum(rear, 0.0)


def _smoothstep(x):
    x = jnp.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def vehicle_derivative(
    state,
    control,
    params: VehicleParams,
    tyre: str = LINEAR,
    heading_trig=None,
):
    """Time derivative of the ego state, for ONE vehicle (``vmap`` for batches).

    Args:
        state: ``[8]`` state ``[px, py, psi, vx, vy, r, phi, p]`` (see ``dynamics.state``).
        control: ``[2]`` ``[delta, a_x]``; clipped to the actuator limits here.
        params: vehicle parameters.
        tyre: ``"linear"`` (default), ``"dugoff"`` or ``"pacejka"``.
        heading_trig: optional ``(psi0, cos(psi0), sin(psi0))`` for a nearby heading; cos/sin of the
            state's heading then come from a 5th-order expansion about psi0 instead of new transcendentals
            (exact to float64 rounding for |psi - psi0| < 0.02 rad, the range within one integrator step).

    Returns:
        ``[8]`` derivative in SI units per second.
    """
    psi, vx, vy, r = state[PSI], state[VX], state[VY], state[YAW_RATE]
    phi, p = state[ROLL], state[ROLL_RATE]
    delta, accel = limit_control(control, vx, params)
    cos_psi, sin_psi = _heading_cos_sin(psi, heading_trig)

    m, ms, h = params.mass, params.sprung_mass, params.roll_arm
    lf, lr = params.cg_to_front_axle, params.cg_to_rear_axle
    iz, ixz, ix = params.yaw_inertia, params.roll_yaw_inertia, params.roll_inertia_about_axis
    inv_wheelbase = 1.0 / params.wheelbase

    # Axle loads with longitudinal load transfer; cornering stiffness scales with load.
    load_f, load_r = axle_loads(accel, params)
    transfer = accel * params.cg_height
    stiff_f = params.cornering_stiffness_front * jnp.maximum(1.0 - transfer * (1.0 / (GRAVITY * lr)), 0.0)
    stiff_r = params.cornering_stiffness_rear * jnp.maximum(1.0 + transfer * (1.0 / (GRAVITY * lf)), 0.0)

    inv_vx = 1.0 / jnp.maximum(vx, jnp.maximum(params.kinematic_below, 0.1))
    if tyre == LINEAR:
        slip_f = delta - (vy + lf * r) * inv_vx
        slip_r = (lr * r - vy) * inv_vx
        force_f = stiff_f * slip_f
        force_r = stiff_r * slip_r
    else:
        slip_f = delta - jnp.arctan((vy + lf * r) * inv_vx)
        slip_r = jnp.arctan((lr * r - vy) * inv_vx)
        shape, curvature = params.pacejka_shape, params.pacejka_curvature
        force_f = jnp.cos(delta) * lateral_force(slip_f, stiff_f, load_f, params.friction, shape, curvature, tyre)
        force_r = lateral_force(slip_r, stiff_r, load_r, params.friction, shape, curvature, tyre)

    roll_moment = (ms * GRAVITY * h - params.roll_stiffness) * phi - params.roll_damping * p
    lat_acc_dyn, yaw_acc_dyn = _solve_lateral_yaw(
        force_f + force_r, lf * force_f - lr * force_r, roll_moment, m, ms * h, iz, ixz, ix
    )

    # Kinematic bicycle at low speed: v_y and r relax onto v tan(delta) (l_r, 1) / L.
    tan_delta = jnp.tan(delta)
    curvature_kin = tan_delta * inv_wheelbase
    yaw_rate_kin = vx * curvature_kin
    inv_tau = 1.0 / KINEMATIC_RELAXATION_TIME
    yaw_acc_kin = (yaw_rate_kin - r) * inv_tau + accel * curvature_kin
    vy_acc_kin = (lr * yaw_rate_kin - vy) * inv_tau + lr * accel * curvature_kin
    lat_acc_kin = vy_acc_kin + vx * r

    weight = _smoothstep((vx - params.kinematic_below) * (1.0 / (params.dynamic_above - params.kinematic_below)))
    lat_acc = lat_acc_kin + weight * (lat_acc_dyn - lat_acc_kin)
    yaw_acc = yaw_acc_kin + weight * (yaw_acc_dyn - yaw_acc_kin)
    roll_acc = (roll_moment + ixz * yaw_acc + ms * h * lat_acc) * (1.0 / ix)

    return jnp.stack(
        [
            vx * cos_psi - vy * sin_psi,
            vx * sin_psi + vy * cos_psi,
            r,
            accel + vy * r,
            lat_acc - vx * r,
            yaw_acc,
            p,
            roll_acc,
        ]
    )


def _solve_lateral_yaw(force, yaw_moment, roll_moment, m, msh, iz, ixz, ix):
    """Solve the 3x3 mass-matrix system for (a_y, dr/dt) in closed form (dp/dt follows from the roll row).

    [[m, 0, -msh], [0, iz, -ixz], [-msh, -ixz, ix]] @ [a_y, dr, dp] = [force, yaw_moment, roll_moment]
    """
    det = m * (iz * ix - ixz**2) - msh**2 * iz
    lat_acc = ((iz * ix - ixz**2) * force + msh * ixz * yaw_moment + msh * iz * roll_moment) / det
    yaw_acc = (msh * ixz * force + (m * ix - msh**2) * yaw_moment + m * ixz * roll_moment) / det
    return lat_acc, yaw_acc


def _heading_cos_sin(psi, heading_trig):
    if heading_trig is None:
        return jnp.cos(psi), jnp.sin(psi)
    psi0, cos0, sin0 = heading_trig
    eps = psi - psi0
    eps2 = eps * eps
    cos_eps = 1.0 - eps2 * (0.5 - eps2 / 24.0)
    sin_eps = eps * (1.0 - eps2 * (1.0 / 6.0 - eps2 / 120.0))
    return cos0 * cos_eps - sin0 * sin_eps, sin0 * cos_eps + cos0 * sin_eps
