"""Against an independent implementation: CommonRoad's single-track model (``vehiclemodels``)."""

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from vehiclemodels.parameters_vehicle2 import parameters_vehicle2
from vehiclemodels.vehicle_dynamics_st import vehicle_dynamics_st

from dynamics import VehicleParams, make_state, simulate
from dynamics.state import PSI, PX, PY, VX, VY, YAW_RATE

AMPLITUDE, FREQUENCY, SPEED, DURATION = 0.03, 2.0, 20.0, 5.0


def commonroad_solution():
    """Sinusoidal steering (through CommonRoad's steering-rate input) at constant speed, solved tightly."""
    p = parameters_vehicle2()

    def rhs(t, x):
        return vehicle_dynamics_st(x, [AMPLITUDE * FREQUENCY * np.cos(FREQUENCY * t), 0.0], p)

    sol = solve_ivp(
        rhs,
        (0, DURATION),
        [0, 0, 0, SPEED, 0, 0, 0],
        method="DOP853",
        rtol=1e-10,
        atol=1e-10,
        dense_output=True,
    )
    return p, rhs, sol


def test_trajectories_agree_with_commonroad_single_track(x64):
    """Same manoeuvre, roll made stiff, tyres matched (C_alpha = mu C_S F_z): agreement to 2 cm over 100 m.

    CommonRoad holds |v| constant where this model has v_x as a state, so a_x is set along CommonRoad's
    solution to hold the same speed; what remains is roll (stiff, not rigid) and CommonRoad's
    small-angle kinematics of the slip angle.
    """
    p, rhs, sol = commonroad_solution()
    stiff = 2e6
    ours = VehicleParams.from_commonroad(p, roll_stiffness=stiff, roll_damping=2 * np.sqrt(stiff * 600.0))
    dt = 1 / 600
    n = round(DURATION / dt)
    mid = (np.arange(n) + 0.5) * dt
    cr_mid = sol.sol(mid)
    cr_rate = np.array([rhs(t, sol.sol(t)) for t in mid]).T
    speed, beta, yaw_rate = cr_mid[3], cr_mid[6], cr_mid[5]
    accel = -speed * np.sin(beta) * cr_rate[6] - speed * np.sin(beta) * yaw_rate
    controls = np.stack([AMPLITUDE * np.sin(FREQUENCY * mid), accel], axis=1)
    xs = np.asarray(simulate(make_state(vx=SPEED), controls, ours, dt))
    cr = sol.sol(np.arange(n + 1) * dt)

    assert np.abs(cr[1]).max() > 10.0  # a real manoeuvre: 10+ m of lateral motion
    assert np.max(np.hypot(xs[:, PX] - cr[0], xs[:, PY] - cr[1])) < 0.02
    assert np.max(np.abs(xs[:, PSI] - cr[4])) < 5e-4
    assert np.max(np.abs(xs[:, YAW_RATE] - cr[5])) < 1e-3
    assert np.max(np.abs(np.arctan2(xs[:, VY], xs[:, VX]) - cr[6])) < 1e-4


def test_without_speed_matching_the_difference_is_the_speed_the_tyres_bleed(x64):
    p, _, sol = commonroad_solution()
    ours = VehicleParams.from_commonroad(p)
    n = 300
    mid = (np.arange(n) + 0.5) / 60
    controls = np.stack([AMPLITUDE * np.sin(FREQUENCY * mid), np.zeros(n)], axis=1)
    xs = np.asarray(simulate(make_state(vx=SPEED), controls, ours))
    cr = sol.sol(np.arange(n + 1) / 60)
    # Heading agrees to 0.2 % of its range; speed drops by < 0.5 % here and not at all in CommonRoad.
    assert np.max(np.abs(xs[:, PSI] - cr[4])) < 2e-3 * np.abs(cr[4]).max() + 1e-4
    assert np.hypot(xs[-1, VX], xs[-1, VY]) == pytest.approx(SPEED, rel=5e-3)
