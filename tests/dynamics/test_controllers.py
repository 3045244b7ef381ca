import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dynamics import (
    CHANGE,
    KEEP,
    PREPARE,
    QUINTIC_PEAK_ACCEL,
    DrivingContext,
    Road,
    change_control,
    controller,
    keep_control,
    lane_centre,
    make_state,
    prepare_control,
    quintic_profile,
    rk4_step,
    scheduled_gain,
)
from dynamics.state import PSI, PY, ROLL, VX, VY, YAW_RATE

ROAD = Road()
LANE0, LANE1 = float(lane_centre(ROAD, 0)), float(lane_centre(ROAD, 1))


def closed_loop_step(mode, x, context, controls, vehicle):
    u = controller(mode, x, context, controls, vehicle)
    return rk4_step(x, u, vehicle, 1 / 60), u


@pytest.mark.parametrize("speed", [5.0, 10.0, 17.0, 25.0, 33.0, 40.0])
def test_closed_loop_discrete_poles_inside_unit_circle(speed, vehicle, controls):
    context = DrivingContext(lane_y=LANE0, target_lane_y=LANE0, lead_speed=speed)
    x = make_state(py=LANE0, vx=speed)
    controls = controls._replace(desired_speed=speed)
    jac = jax.jacfwd(lambda s: closed_loop_step(KEEP, s, context, controls, vehicle)[0])(x)
    lateral = [PY, PSI, VY, YAW_RATE, ROLL, 7]
    eig = np.linalg.eigvals(np.asarray(jac)[np.ix_(lateral, lateral)])
    assert np.max(np.abs(eig)) < 1.0
    # and the speed loop (IDM at the desired speed) is stable too
    assert abs(float(jac[VX, VX])) < 1.0


def drive_lane_change(vehicle, controls, speed=17.0, before=1.0, after=3.0):
    duration = float(controls.change_duration)
    n_before, n_change, n_after = round(before * 60), round(duration * 60), round(after * 60)
    modes = np.array([KEEP] * n_before + [CHANGE] * n_change + [KEEP] * n_after)
    times = np.concatenate([np.arange(n_before), np.arange(n_change), np.arange(n_after)]) / 60
    lanes = np.array([LANE0] * (n_before + n_change) + [LANE1] * n_after)
    controls = controls._replace(desired_speed=speed)

    def body(x, inp):
        mode, t_mode, lane_y = inp
        ctx = DrivingContext(
            lane_y=lane_y, target_lane_y=LANE1, time_in_mode=t_mode, mode_start_y=LANE0, lead_speed=speed
        )
        x_next, u = closed_loop_step(mode, x, ctx, controls, vehicle)
        return x_next, (x_next, u)

    x0 = make_state(py=LANE0, vx=speed)
    _, (xs, us) = jax.lax.scan(
        body, x0, (jnp.asarray(modes), jnp.asarray(times, jnp.float32), jnp.asarray(lanes, jnp.float32))
    )
    return np.concatenate([np.asarray(x0)[None], np.asarray(xs)]), np.asarray(us), n_before, n_change


def test_lane_change_at_17_mps_meets_the_quintic(vehicle, controls):
    xs, _us, n_before, n_change = drive_lane_change(vehicle, controls)
    end = n_before + n_change
    # ends in the target lane centre, heading straight (at the end of the quintic and after settling)
    for k in (end, len(xs) - 1):
        assert abs(xs[k, PY] - LANE1) < 0.1
        assert abs(math.degrees(xs[k, PSI])) < 0.5
    lat_acc = np.gradient(xs[:, VY], 1 / 60) + xs[:, VX] * xs[:, YAW_RATE]
    quintic_peak = QUINTIC_PEAK_ACCEL * ROAD.lane_width / float(controls.change_duration) ** 2
    assert quintic_peak == pytest.approx(5.77 * 3.7 / 16, rel=1e-3)
    peak = np.abs(lat_acc[n_before : end + 1]).max()
    assert peak == pytest.approx(quintic_peak, rel=0.2)
    peak_roll = np.abs(xs[n_before : end + 1, ROLL]).max()
    assert peak_roll == pytest.approx(vehicle.roll_gradient * quintic_peak, rel=0.2)
    # it tracks the reference closely all along
    t = (np.arange(n_change + 1)) / 60
    ref = np.asarray(quintic_profile(t, controls.change_duration, LANE0, LANE1)[0])
    assert np.abs(xs[n_before : end + 1, PY] - ref).max() < 0.1


def test_prepare_drifts_toward_the_target_lane_and_matches_the_gap(vehicle, controls):
    ctx = DrivingContext(
        lane_y=LANE0,
        target_lane_y=LANE1,
        time_in_mode=0.0,
        mode_start_y=LANE0,
        lead_speed=17.0,
        gap_present=1.0,
        gap_offset=-10.0,
        gap_speed=15.0,
    )
    x = make_state(py=LANE0, vx=17.0)

    def body(carry, k):
        x = carry
        x_next, u = closed_loop_step(PREPARE, x, ctx._replace(time_in_mode=k / 60), controls, vehicle)
        return x_next, u

    xs, us = jax.lax.scan(body, x, jnp.arange(240))
    assert float(xs[PY]) == pytest.approx(LANE0 + float(controls.prepare_offset), abs=0.03)
    assert float(us[0, 1]) < -1.0  # the gap is behind and slower: slow down
    right = ctx._replace(lane_y=LANE1, target_lane_y=LANE0, mode_start_y=LANE1)
    u_right = prepare_control(make_state(py=LANE1, vx=17.0), right._replace(time_in_mode=0.5), controls, vehicle)
    assert float(u_right[0]) < 0  # steering right, toward lane 0


def test_dispatch_matches_each_controller_and_is_jit_vmap_grad_safe(vehicle, controls):
    ctx = DrivingContext(
        lane_y=LANE0,
        target_lane_y=LANE1,
        time_in_mode=1.0,
        mode_start_y=LANE0,
        lead_gap=30.0,
        lead_speed=15.0,
    )
    x = make_state(py=LANE0 + 0.2, vx=17.0, psi=0.01)
    with_gap = ctx._replace(gap_present=1.0, gap_offset=-12.0, gap_speed=14.0, time_in_mode=0.7)
    for c in (ctx, with_gap):
        for mode, fn in ((KEEP, keep_control), (PREPARE, prepare_control), (CHANGE, change_control)):
            np.testing.assert_allclose(
                jax.jit(controller)(mode, x, c, controls, vehicle), fn(x, c, controls, vehicle), rtol=1e-6
            )
    modes = jnp.array([KEEP, PREPARE, CHANGE, CHANGE])
    batched = jax.vmap(controller, in_axes=(0, None, None, None, None))(modes, x, ctx, controls, vehicle)
    np.testing.assert_allclose(batched[3], change_control(x, ctx, controls, vehicle), rtol=1e-6)

    def final_error(duration):
        return drive_error(vehicle, controls._replace(change_duration=duration))

    grad = jax.grad(final_error)(4.0)
    assert np.isfinite(grad) and grad != 0.0


def drive_error(vehicle, controls):
    def body(x, k):
        ctx = DrivingContext(lane_y=LANE0, target_lane_y=LANE1, time_in_mode=k / 60, mode_start_y=LANE0)
        x_next, _ = closed_loop_step(CHANGE, x, ctx, controls, vehicle)
        return x_next, None

    x, _ = jax.lax.scan(body, make_state(py=LANE0, vx=17.0), jnp.arange(120))
    return x[PY]


def test_gain_schedule_interpolates_between_design_speeds(controls):
    s = controls.gains
    mid = 0.5 * (s.speeds[10] + s.speeds[11])
    np.testing.assert_allclose(scheduled_gain(s, mid), 0.5 * (s.gains[10] + s.gains[11]), rtol=1e-6)
    np.testing.assert_allclose(scheduled_gain(s, 1000.0), s.gains[-1])
