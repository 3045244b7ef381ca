"""Ego kinematics of a recording: the recorded velocity in the road frame gives the heading
``psi = atan2(v_y, v_x)`` (held at its last value while the car is slower than ``heading_min_speed``, when the
direction of motion is noise), the body-frame velocities (the road-frame velocity rotated by ``-psi``; zero side
slip while moving) and the yaw rate (central differences of the heading)."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from hybrid.data.recorded.episodes import episode_gradient, row_bounds


def _hold(values: np.ndarray, valid: np.ndarray, first_row: np.ndarray, end_row: np.ndarray) -> np.ndarray:
    """``values`` with invalid entries replaced by the last valid one of the episode (else the next; else 0)."""
    n = len(values)
    index = np.arange(n)
    last = np.maximum.accumulate(np.where(valid, index, -1))
    nxt = np.minimum.accumulate(np.where(valid, index, n)[::-1])[::-1]
    pick = np.where(last >= first_row, last, np.where(nxt < end_row, nxt, -1))
    return np.where(pick >= 0, values[np.clip(pick, 0, max(n - 1, 0))], 0.0)


class Kinematics(NamedTuple):
    """Ego state components derived from road-frame velocities, each ``[N]``: heading ``psi`` [rad], body-frame
    ``vx``, ``vy`` [m/s] and yaw rate ``r`` [rad/s]."""

    psi: np.ndarray
    vx: np.ndarray
    vy: np.ndarray
    r: np.ndarray


def ego_kinematics(vx_road, vy_road, starts, dt: float, heading_min_speed: float = 1.0) -> Kinematics:
    """Heading, body-frame velocity and yaw rate from road-frame velocities ``[N]`` (see the module docstring)."""
    vx_road = np.asarray(vx_road, np.float64)
    vy_road = np.asarray(vy_road, np.float64)
    first_row, end_row = row_bounds(starts, len(vx_road))
    moving = np.hypot(vx_road, vy_road) >= heading_min_speed
    psi = _hold(np.arctan2(vy_road, vx_road), moving, first_row, end_row)
    cos, sin = np.cos(psi), np.sin(psi)
    body_vx = vx_road * cos + vy_road * sin
    body_vy = -vx_road * sin + vy_road * cos
    return Kinematics(psi, body_vx, body_vy, episode_gradient(psi, starts, dt, wrap_angles=True))

