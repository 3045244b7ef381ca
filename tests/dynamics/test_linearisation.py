import control as ct
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.signal import cont2discrete

from dynamics import (
    GRAVITY,
    VehicleParams,
    lane_keeping_gain,
    lateral_error_model,
    linearize_continuous,
    linearize_step,
    make_state,
    step,
    to_state_space,
    vehicle_derivative,
    zero_order_hold,
)


def test_step_jacobians_match_central_differences(x64):
    p = jax.tree_util.tree_map(jnp.float64, VehicleParams())
    x = make_state(vx=18.0, vy=0.2, yaw_rate=0.05, roll=0.01, psi=0.1).astype(jnp.float64)
    u = jnp.array([0.01, 0.3])
    a, b = linearize_step(p, x, u)
    h = 1e-6
    fd_a = np.stack([(step(x + h * e, u, p) - step(x - h * e, u, p)) / (2 * h) for e in jnp.eye(8)], axis=1)
    fd_b = np.stack([(step(x, u + h * e, p) - step(x, u - h * e, p)) / (2 * h) for e in jnp.eye(2)], axis=1)
    np.testing.assert_allclose(a, fd_a, atol=1e-7)
    np.testing.assert_allclose(b, fd_b, atol=1e-7)
    ac, bc = linearize_continuous(p, x, u)
    fd_ac = np.stack(
        [(vehicle_derivative(x + h * e, u, p) - vehicle_derivative(x - h * e, u, p)) / (2 * h) for e in jnp.eye(8)],
        axis=1,
    )
    np.testing.assert_allclose(ac, fd_ac, atol=1e-6)
    assert bc.shape == (8, 2)


def analytic_yaw_roll_model(p: VehicleParams, vx):
    """The 4-state lateral-yaw-roll model M dx = F x + G delta written out by hand (x = [v_y, r, phi, p])."""
    m, ms, h = p.mass, p.sprung_mass, p.roll_arm
    cf, cr, lf, lr = (
        p.cornering_stiffness_front,
        p.cornering_stiffness_rear,
        p.cg_to_front_axle,
        p.cg_to_rear_axle,
    )
    ixeq = p.roll_inertia + ms * h**2
    mass = np.array(
        [
            [m, 0, 0, -ms * h],
            [0, p.yaw_inertia, 0, -p.roll_yaw_inertia],
            [0, 0, 1, 0],
            [-ms * h, -p.roll_yaw_inertia, 0, ixeq],
        ]
    )
    force = np.array(
        [
            [-(cf + cr) / vx, -(lf * cf - lr * cr) / vx - m * vx, 0, 0],
            [-(lf * cf - lr * cr) / vx, -(lf**2 * cf + lr**2 * cr) / vx, 0, 0],
            [0, 0, 0, 1],
            [0, ms * h * vx, ms * GRAVITY * h - p.roll_stiffness, -p.roll_damping],
        ]
    )
    g = np.array([cf, lf * cf, 0, 0])
    return np.linalg.solve(mass, force), np.linalg.solve(mass, g)


@pytest.mark.parametrize("speed", [8.0, 30.0])
def test_lateral_error_model_matches_the_hand_written_yaw_roll_model(speed):
    p = VehicleParams(roll_yaw_inertia=50.0)
    a, b, e = lateral_error_model(p, speed)
    a4, b4 = analytic_yaw_roll_model(p, speed)
    np.testing.assert_allclose(a[2:, 2:], a4, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(b[2:, 0], b4, rtol=1e-9)
    # de_y/dt = v_y + v_x e_psi, de_psi/dt = r - r_ref
    np.testing.assert_allclose(a[0], [0, speed, 1, 0, 0, 0])
    np.testing.assert_allclose(a[1], [0, 0, 0, 1, 0, 0])
    np.testing.assert_allclose(e[:, 0], [0, -1, 0, 0, 0, 0])


def test_eigenvalues_and_lqr_gain_at_30_mps_match_the_reference_design():
    """Reference design: set A at 30 m/s, ZOH at 60 Hz, Q = diag(1, 1, 0, 0, 0, 0), R = 10."""
    p = VehicleParams()
    a, _b, _ = lateral_error_model(p, 30.0)
    eig = np.sort_complex(np.linalg.eigvals(a[2:, 2:]))
    np.testing.assert_allclose(eig.real, [-18.2, -7.2, -5.6, -5.6], atol=0.06)
    np.testing.assert_allclose(np.abs(eig.imag), [0, 0, 6.4, 6.4], atol=0.05)
    k, closed = lane_keeping_gain(p, 30.0)
    np.testing.assert_allclose(k, [0.288, 2.186, 0.031, 0.087, -0.046, -0.017], atol=6e-4)
    assert np.max(np.abs(closed)) == pytest.approx(0.960, abs=6e-4)


def test_zero_order_hold_matches_scipy_and_state_space_conversion():
    a, b, _ = lateral_error_model(VehicleParams(), 20.0)
    ad, bd = zero_order_hold(a, b, 1 / 60)
    ref = cont2discrete((a, b, np.eye(6), np.zeros((6, 1))), 1 / 60, method="zoh")
    np.testing.assert_allclose(ad, ref[0], atol=1e-12)
    np.testing.assert_allclose(bd, ref[1], atol=1e-12)
    sys_d = to_state_space(ad, bd, dt=1 / 60, state_names=("e_y", "e_psi", "v_y", "r", "phi", "p"))
    assert isinstance(sys_d, ct.StateSpace) and sys_d.dt == pytest.approx(1 / 60)
    assert sys_d.nstates == 6 and sys_d.ninputs == 1 and sys_d.noutputs == 6
    np.testing.assert_allclose(ct.c2d(to_state_space(a, b), 1 / 60).A, ad, atol=1e-10)
    full = to_state_space(*linearize_step(VehicleParams(), make_state(vx=20.0), np.zeros(2)), dt=1 / 60)
    assert full.nstates == 8 and full.ninputs == 2
