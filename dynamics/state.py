"""Layout of the ego state and control vectors, and the world-frame observation of the state.

State ``x = [px, py, psi, vx, vy, r, phi, p]`` (shape ``[..., 8]``): position of the centre of gravity in the
road frame [m], heading [rad], longitudinal and lateral velocity in the body frame [m/s], yaw rate [rad/s],
roll angle [rad] (positive rolls the body toward -y, i.e. outward in a left turn) and roll rate [rad/s].
Control ``u = [delta, a_x]`` (shape ``[..., 2]``): front steering angle [rad] and longitudinal acceleration
[m/s^2].
"""

from __future__ import annotations

import jax.numpy as jnp

PX, PY, PSI, VX, VY, YAW_RATE, ROLL, ROLL_RATE = range(8)
STATE_SIZE = 8
STATE_NAMES = ("px", "py", "psi", "vx", "vy", "r", "phi", "p")
STATE_UNITS = ("m", "m", "rad", "m/s", "m/s", "rad/s", "rad", "rad/s")

STEER, ACCEL = range(2)
CONTROL_SIZE = 2
CONTROL_NAMES = ("delta", "a_x")
CONTROL_UNITS = ("rad", "m/s^2")

OBSERVATION_NAMES = ("p_x", "p_y", "v_x", "v_y", "theta")
OBSERVATION_UNITS = ("m", "m", "m/s", "m/s", "rad")


def make_state(px=0.0, py=0.0, psi=0.0, vx=0.0, vy=0.0, yaw_rate=0.0, roll=0.0, roll_rate=0.0) -> jnp.ndarray:
    """Stack the named components (scalars or equal-shaped arrays) into a state ``[..., 8]``."""
    parts = jnp.broadcast_arrays(
        *(jnp.asarray(v, dtype=float) for v in (px, py, psi, vx, vy, yaw_rate, roll, roll_rate))
    )
    return jnp.stack(parts, axis=-1)


def world_observation(state: jnp.ndarray) -> jnp.ndarray:
    """The paper's states of interest ``[p_x, p_y, v_x, v_y, theta]`` in the road (world) frame.

    Args:
        state: ``[..., 8]`` ego state.

    Returns:
        ``[..., 5]``: position [m], world-frame velocity [m/s] and heading theta = psi [rad].
    """
    psi = state[..., PSI]
    cos_psi, sin_psi = jnp.cos(psi), jnp.sin(psi)
    vx, vy = state[..., VX], state[..., VY]
    return jnp.stack(
        [
            state[..., PX],
            state[..., PY],
            vx * cos_psi - vy * sin_psi,
            vx * sin_psi + vy * cos_psi,
            psi,
        ],
        axis=-1,
    )
