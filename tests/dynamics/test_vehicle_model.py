"""Physics of the bicycle-plus-roll model against analytic results."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dynamics import (
    DUGOFF,
    GRAVITY,
    LINEAR,
    PACEJKA,
    VehicleParams,
    lateral_force,
    linearize_continuous,
    make_state,
    simulate,
    vehicle_derivative,
)
from dynamics.state import PSI, PX, PY, ROLL, ROLL_RATE, VX, VY, YAW_RATE

# An understeering car (stiffer front-to-rear balance than the neutral default).
UNDERSTEER = VehicleParams(cornering_stiffness_front=90000.0, cornering_stiffness_rear=140000.0)


def steady_turn(params, speed, steer, seconds=12.0, dt=1 / 120):
    n = round(seconds / dt)
    controls = np.tile([steer, 0.0], (n, 1))
    return np.asarray(simulate(make_state(vx=speed), controls, params, dt))[-1]


@pytest.mark.parametrize("params", [VehicleParams(), UNDERSTEER], ids=["neutral", "understeer"])
@pytest.mark.parametrize("speed", [10.0, 25.0])
def test_steady_state_yaw_rate_gain_and_understeer_gradient(x64, params, speed):
    steer = 0.004
    x = steady_turn(params, speed, steer)
    vx = x[VX]  # tyre drag bleeds a little speed; the gain is a function of the current speed
    wheelbase = params.cg_to_front_axle + params.cg_to_rear_axle
    k_us = (
        params.mass
        / wheelbase
        * (
            params.cg_to_rear_axle / params.cornering_stiffness_front
            - params.cg_to_front_axle / params.cornering_stiffness_rear
        )
    )
    assert x[YAW_RATE] / steer == pytest.approx(vx / (wheelbase + k_us * vx**2), rel=2e-3)
    # delta = L / R + K_us a_y with R = v / r, a_y = v r
    lat_acc = vx * x[YAW_RATE]
    assert steer == pytest.approx(wheelbase * x[YAW_RATE] / vx + k_us * lat_acc, rel=2e-3)
    if params is UNDERSTEER:
        assert k_us > 1e-3


def test_steady_state_roll_gradient(x64):
    p = VehicleParams()
    x = steady_turn(p, 20.0, 0.01)
    lat_acc = x[VX] * x[YAW_RATE]
    expected = p.sprung_mass * p.roll_arm / (p.roll_stiffness - p.sprung_mass * GRAVITY * p.roll_arm)
    assert x[ROLL] / lat_acc == pytest.approx(expected, rel=2e-3)
    assert x[ROLL] > 0  # positive roll is outward (toward -y) in a left turn


def test_free_roll_oscillation_frequency_and_damping(x64):
    """At standstill the roll mode is a damped oscillator: measure period and log decrement."""
    p = VehicleParams()
    dt = 1 / 2000
    n = round(3.0 / dt)
    xs = np.asarray(simulate(make_state(roll=0.02), np.zeros((n, 2)), p, dt))
    roll = xs[:, ROLL]
    peaks = [k for k in range(1, n) if roll[k] > roll[k - 1] and roll[k] >= roll[k + 1] and roll[k] > 0]
    period = (peaks[2] - peaks[0]) * dt / 2
    decrement = math.log(roll[peaks[0]] / roll[peaks[1]])
    zeta = decrement / math.sqrt(4 * math.pi**2 + decrement**2)
    omega_n = 2 * math.pi / period / math.sqrt(1 - zeta**2)
    k_eff = p.roll_stiffness - p.sprung_mass * GRAVITY * p.roll_arm
    i_x = p.roll_inertia + p.sprung_mass * p.roll_arm**2
    assert omega_n == pytest.approx(math.sqrt(k_eff / i_x), rel=5e-3)
    assert zeta == pytest.approx(p.roll_damping / (2 * math.sqrt(k_eff * i_x)), rel=5e-3)
    # and the linearised (phi, p) block has the same eigenvalues
    a, _ = linearize_continuous(p, make_state(), np.zeros(2))
    eig = np.linalg.eigvals(np.asarray(a)[np.ix_([ROLL, ROLL_RATE], [ROLL, ROLL_RATE])])
    assert np.abs(eig[0]) == pytest.approx(math.sqrt(k_eff / i_x), rel=1e-6)


def test_straight_line_coasting_and_braking_to_a_stop(x64):
    p = VehicleParams()
    dt = 1 / 60
    xs = np.asarray(simulate(make_state(py=1.85, vx=20.0), np.zeros((600, 2)), p, dt))
    np.testing.assert_allclose(xs[:, PX], 20.0 * dt * np.arange(601), rtol=1e-12)
    np.testing.assert_allclose(xs[:, [PY, PSI, VY, YAW_RATE, ROLL, ROLL_RATE]][:, 0], 1.85)
    np.testing.assert_allclose(xs[:, [PSI, VY, YAW_RATE, ROLL, ROLL_RATE]], 0.0, atol=1e-15)
    np.testing.assert_allclose(xs[:, VX], 20.0, rtol=1e-12)
    # braking at 4 m/s^2 from 20 m/s: stops after ~5 s and ~50 m, and never reverses
    controls = np.tile([0.0, -4.0], (600, 1))
    xs = np.asarray(simulate(make_state(vx=20.0), controls, p, dt))
    assert xs[:, VX].min() >= 0.0
    assert xs[-1, VX] < 1e-3
    assert xs[-1, PX] == pytest.approx(20.0**2 / (2 * 4.0), abs=0.2)


@pytest.mark.parametrize("tyre", [LINEAR, DUGOFF, PACEJKA])
def test_mirrored_steering_gives_mirrored_motion(tyre):
    p = VehicleParams()
    t = np.arange(300) / 60
    steer = 0.05 * np.sin(1.5 * t) * (t < 3)
    accel = 0.5 * np.ones_like(t)
    left = np.asarray(simulate(make_state(vx=15.0), np.stack([steer, accel], 1), p, tyre=tyre))
    right = np.asarray(simulate(make_state(vx=15.0), np.stack([-steer, accel], 1), p, tyre=tyre))
    flip = np.array([1, -1, -1, 1, -1, -1, -1, -1])
    np.testing.assert_allclose(right, left * flip, atol=1e-5)
    assert np.abs(left[:, PY]).max() > 1.0


def test_tyre_models_share_the_linear_range_and_saturate_at_mu_fz():
    c, fz, mu = 1.2e5, 5000.0, 1.0
    small = jnp.linspace(-1e-3, 1e-3, 5)
    for tyre in (LINEAR, DUGOFF, PACEJKA):
        np.testing.assert_allclose(lateral_force(small, c, fz, mu, tyre=tyre), c * small, rtol=2e-3)
    slips = jnp.linspace(0.0, 0.6, 2001)
    pac = lateral_force(slips, c, fz, mu, 1.3507, -0.00747, PACEJKA)
    assert float(jnp.max(pac)) == pytest.approx(mu * fz, rel=1e-3)
    dug = lateral_force(slips, c, fz, mu, tyre=DUGOFF)
    assert float(jnp.max(dug)) <= mu * fz * 1.0001
    assert float(dug[-1]) == pytest.approx(mu * fz, rel=0.02)
    np.testing.assert_allclose(lateral_force(-slips, c, fz, mu, tyre=DUGOFF), -dug, rtol=1e-6)
    # Dugoff is exactly linear (in tan alpha) until the friction limit is reached
    lim = 0.5 * mu * fz / c
    below = jnp.linspace(0.0, 0.9 * math.atan(lim), 50)
    np.testing.assert_allclose(lateral_force(below, c, fz, mu, tyre=DUGOFF), c * jnp.tan(below), rtol=1e-6)


def test_saturating_tyres_limit_lateral_acceleration():
    p = VehicleParams()
    controls = np.tile([0.2, 0.0], (300, 1))
    for tyre in (DUGOFF, PACEJKA):
        xs = np.asarray(simulate(make_state(vx=25.0), controls, p, tyre=tyre))
        assert np.all(np.isfinite(xs))
        lat_acc = np.gradient(xs[:, VY], 1 / 60) + xs[:, VX] * xs[:, YAW_RATE]
        assert np.abs(lat_acc[30:]).max() < 1.1 * p.friction * GRAVITY


def test_low_speed_guard_keeps_everything_finite():
    p = VehicleParams()
    for speed in (0.0, 0.05, 0.5, 1.0, 2.0, 3.0):
        x = make_state(vx=speed, vy=0.1, yaw_rate=0.2)
        for tyre in (LINEAR, DUGOFF, PACEJKA):
            d = vehicle_derivative(x, jnp.array([0.3, 1.0]), p, tyre)
            assert np.all(np.isfinite(d)), (speed, tyre)
            jac = jax.jacfwd(vehicle_derivative)(x, jnp.array([0.3, 1.0]), p, tyre)
            assert np.all(np.isfinite(jac)), (speed, tyre)
    # Below kinematic_below the car follows the kinematic bicycle: r = v tan(delta) / L.
    xs = np.asarray(simulate(make_state(vx=0.8), np.tile([0.2, 0.0], (240, 1)), p))
    assert xs[-1, YAW_RATE] == pytest.approx(xs[-1, VX] * math.tan(0.2) / p.wheelbase, rel=1e-3)
