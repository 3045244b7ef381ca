"""Discretisation: convergence order, precision, jit/vmap equivalence, gradients, stability."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dynamics import (
    EULER,
    VehicleParams,
    drift,
    input_effect,
    make_state,
    rk4_step,
    simulate,
    step,
    world_observation,
)
from dynamics.state import PY, ROLL, ROLL_RATE, VX, VY, YAW_RATE


def manoeuvre(n, dt):
    t = (np.arange(n) + 0.5) * dt
    return np.stack([0.04 * np.sin(2.0 * t), 0.3 * np.cos(t)], axis=1)


def final_state(dt, seconds=2.0):
    n = round(seconds / dt)
    x0 = make_state(vx=15.0, vy=0.1, yaw_rate=0.05, roll=0.01)
    # hold each control over a 1/60 s sample so that every dt sees the same piecewise-constant input
    coarse = manoeuvre(round(seconds * 60), 1 / 60)
    controls = np.repeat(coarse, round((1 / 60) / dt), axis=0)[:n]
    return np.asarray(simulate(x0, controls, VehicleParams(), dt))[-1]


def test_rk4_is_fourth_order(x64):
    reference = final_state(1 / 1920)
    errors = [np.max(np.abs(final_state(1 / (60 * m)) - reference)) for m in (1, 2, 4)]
    orders = [np.log2(errors[0] / errors[1]), np.log2(errors[1] / errors[2])]
    # halving dt divides the error by ~16 (order 4), approaching it from above as dt shrinks
    assert all(3.7 < order < 4.5 for order in orders), (errors, orders)
    assert abs(orders[1] - 4.0) < abs(orders[0] - 4.0)


def test_float32_agrees_with_float64():
    x0, controls = make_state(vx=17.0, vy=0.1), manoeuvre(600, 1 / 60)
    with jax.enable_x64(True):
        ref = np.asarray(simulate(x0.astype(jnp.float64), controls, VehicleParams()))
    out = np.asarray(simulate(x0, controls.astype(np.float32), VehicleParams()))
    assert out.dtype == np.float32
    np.testing.assert_allclose(out[:, PY], ref[:, PY], atol=2e-3)
    np.testing.assert_allclose(
        out[:, [VY, YAW_RATE, ROLL, ROLL_RATE]], ref[:, [VY, YAW_RATE, ROLL, ROLL_RATE]], atol=2e-4
    )


def test_jit_matches_eager_and_vmap_matches_loop():
    p = VehicleParams()
    keys = jax.random.split(jax.random.key(0), 6)
    states = jnp.stack([make_state(vx=5.0 + 5 * i, vy=0.1, yaw_rate=0.05 * i) for i in range(6)])
    controls = jnp.stack([jax.random.uniform(k, (2,), minval=-0.1, maxval=0.1) for k in keys])
    with jax.disable_jit():
        eager = np.stack([np.asarray(rk4_step(s, u, p, 1 / 60)) for s, u in zip(states, controls, strict=True)])
    jitted = np.asarray(jax.jit(jax.vmap(rk4_step, in_axes=(0, 0, None, None)))(states, controls, p, 1 / 60))
    looped = np.stack([np.asarray(step(s, u, p)) for s, u in zip(states, controls, strict=True)])
    batched = np.asarray(step(states, controls, p))
    np.testing.assert_allclose(jitted, eager, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(batched, looped, rtol=1e-6, atol=1e-6)
    assert step(states.reshape(2, 3, 8), controls.reshape(2, 3, 2), p).shape == (2, 3, 8)


def test_batched_simulate_matches_one_vehicle_at_a_time():
    p = VehicleParams()
    x0 = jnp.stack([make_state(vx=8.0 + 4 * i, vy=0.05 * i) for i in range(6)]).reshape(2, 3, 8)
    controls = np.random.default_rng(1).normal(scale=0.05, size=(90, 2, 3, 2)).astype(np.float32)
    batched = np.asarray(simulate(x0, controls, p))
    assert batched.shape == (91, 2, 3, 8)
    for i in range(2):
        for j in range(3):
            one = np.asarray(simulate(x0[i, j], controls[:, i, j], p))
            np.testing.assert_allclose(batched[:, i, j], one, rtol=1e-6, atol=1e-6)
    shared = np.asarray(simulate(x0, controls[:, 0, 0], p))
    np.testing.assert_allclose(shared[:, 1, 2], np.asarray(simulate(x0[1, 2], controls[:, 0, 0], p)), atol=1e-6)


def test_drift_plus_input_effect_is_the_step():
    p = VehicleParams()
    x = make_state(vx=20.0, vy=0.2, yaw_rate=0.1, roll=0.01)
    u = jnp.array([0.02, 0.5])
    np.testing.assert_allclose(drift(x, p) + input_effect(x, u, p), step(x, u, p), rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(drift(x, p), step(x, jnp.zeros(2), p), rtol=0, atol=0)
    assert float(jnp.abs(input_effect(x, u, p)).max()) > 1e-4


def test_world_observation():
    x = make_state(px=3.0, py=1.0, psi=np.pi / 2, vx=10.0, vy=1.0)
    np.testing.assert_allclose(world_observation(x), [3.0, 1.0, -1.0, 10.0, np.pi / 2], atol=1e-6)


def test_gradients_with_respect_to_parameters_and_state_are_finite():
    p = VehicleParams()
    controls = jnp.asarray(manoeuvre(240, 1 / 60), dtype=jnp.float32)

    def final_offset(params, x0):
        return simulate(x0, controls, params)[-1, PY]

    gp, gx = jax.grad(final_offset, argnums=(0, 1))(p, make_state(vx=15.0))
    leaves = jax.tree_util.tree_leaves(gp)
    assert all(np.isfinite(v) for v in leaves)
    assert abs(gp.cornering_stiffness_front) > 0
    assert np.all(np.isfinite(gx)) and abs(gx[VX]) > 0
    # forward-mode agrees with a central finite difference
    with jax.enable_x64(True):
        p64 = jax.tree_util.tree_map(lambda v: jnp.float64(v), p)
        c64 = controls.astype(jnp.float64)

        def offset_of_mass(m):
            return simulate(make_state(vx=15.0).astype(jnp.float64), c64, p64._replace(mass=m))[-1, PY]

        g = jax.grad(offset_of_mass)(jnp.float64(p.mass))
        h = 1e-2
        fd = (offset_of_mass(p.mass + h) - offset_of_mass(p.mass - h)) / (2 * h)
        assert float(g) == pytest.approx(float(fd), rel=1e-5)


@pytest.mark.parametrize("speed", [1.0, 2.0, 3.0, 4.0, 6.0, 10.0, 20.0, 30.0, 45.0])
def test_stable_at_60_hz_from_1_to_45_mps(speed):
    """A lateral/roll disturbance dies out in open loop at every speed, with RK4 at 1/60 s."""
    x0 = make_state(vx=speed, vy=0.3, yaw_rate=0.1, roll=0.02, roll_rate=0.05)
    xs = np.asarray(simulate(x0, np.zeros((900, 2)), VehicleParams()))
    assert np.all(np.isfinite(xs))
    lateral = np.abs(xs[:, [VY, YAW_RATE, ROLL, ROLL_RATE]])
    assert np.all(lateral[-1] < 1e-3 * np.maximum(lateral[0], 1.0))


def test_forward_euler_is_unstable_where_rk4_is_not():
    x0 = make_state(vx=3.0, vy=0.3, yaw_rate=0.1)
    rk4 = np.asarray(simulate(x0, np.zeros((300, 2)), VehicleParams()))
    euler = np.asarray(simulate(x0, np.zeros((300, 2)), VehicleParams(), method=EULER))
    assert np.abs(rk4[-1, [VY, YAW_RATE]]).max() < 1e-4
    assert np.abs(rk4[:, VY]).max() <= 0.3 + 1e-6
    assert np.abs(euler[:, VY]).max() > 100.0
