"""Linearisation of the vehicle model with ``jax.jacfwd``, and the lateral error model in road frame.

The lateral error state is ``z = [e_y, e_psi, v_y, r, phi, p]``: lateral offset from the reference line [m],
heading error [rad], body lateral velocity [m/s], yaw rate [rad/s], roll angle [rad] and roll rate [rad/s],
with ``de_y/dt = v_y + v_x e_psi`` and ``de_psi/dt = r - r_ref``. Its matrices are the Jacobian of the full
nonlinear model about straight driving at speed ``v_x``, so the controller is designed on the same model
it drives.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import scipy.linalg

from ._validation import check_positive_scalar
from .discretisation import DT, RK4, _step_function, check_step_inputs
from .params import VehicleParams
from .state import PSI, PY, ROLL, ROLL_RATE, STATE_NAMES, VY, YAW_RATE, make_state
from .tyres import LINEAR
from .vehicle_model import vehicle_derivative

LATERAL_ERROR_STATES = (PY, PSI, VY, YAW_RATE, ROLL, ROLL_RATE)
LATERAL_ERROR_NAMES = ("e_y", "e_psi", "v_y", "r", "phi", "p")


def linearize_continuous(params: VehicleParams, state, control, tyre: str = LINEAR):
    """Jacobians ``(A [8, 8], B [8, 2])`` of ``dx/dt = f(x, u)`` at ``(state, control)``."""
    check_step_inputs(state, control, params, 1.0, tyre, RK4)
    x = jnp.asarray(state, dtype=float)
    u = jnp.asarray(control, dtype=x.dtype)
    a, b = jax.jacfwd(vehicle_derivative, argnums=(0, 1))(x, u, params, tyre)
    return a, b


def linearize_step(params: VehicleParams, state, control, dt=DT, tyre: str = LINEAR, method: str = RK4):
    """Jacobians ``(A_d [8, 8], B_d [8, 2])`` of the discrete step ``x_{k+1} = F(x_k, u_k)``."""
    check_step_inputs(state, control, params, dt, tyre, method)
    x = jnp.asarray(state, dtype=float)
    u = jnp.asarray(control, dtype=x.dtype)
    step_fn = _step_function(method)
    a, b = jax.jacfwd(step_fn, argnums=(0, 1))(x, u, params, dt, tyre)
    return a, b


def to_state_space(a, b, dt=None, c=None, d=None, state_names=STATE_NAMES):
    """A ``control.StateSpace`` from linearised matrices (discrete when ``dt`` is given).

    ``c`` defaults to the identity (all states measured) and ``d`` to zeros.
    """
    import control as ct  # imported here: python-control takes seconds to import

    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    n, m = b.shape
    c = np.eye(n) if c is None else np.asarray(c, dtype=float)
    d = np.zeros((c.shape[0], m)) if d is None else np.asarray(d, dtype=float)
    names = list(state_names) if len(state_names) == n else None
    kwargs = {} if dt is None else {"dt": float(dt)}
    return ct.ss(a, b, c, d, states=names, **kwargs)


def lateral_error_model(params: VehicleParams, speed, tyre: str = LINEAR):
    """Continuous lateral error dynamics at constant speed ``speed`` on a straight road.

    Args:
        params: vehicle parameters.
        speed: longitudinal speed v_x [m/s] (> 0), a number or a ``[S]`` array of speeds.

    Returns:
        ``(A [6, 6], B [6, 1], E [6, 1])`` with ``dz/dt = A z + B delta + E r_ref`` for
        ``z = [e_y, e_psi, v_y, r, phi, p]`` (see module docstring), numpy float64 arrays; with a ``[S]``
        array of speeds, ``A`` and ``B`` get a leading ``[S]`` axis.
    """
    speeds = np.asarray(speed, dtype=float)
    if speeds.ndim > 1 or not np.all(np.isfinite(speeds)) or np.any(speeds <= 0):
        raise ValueError(f"speed must be a number or 1-D array of speeds > 0 m/s, got {speed!r}")
    check_step_inputs(np.zeros(8), np.zeros(2), params, 1.0, tyre, RK4)
    with jax.enable_x64(True):
        p64 = jax.tree_util.tree_map(lambda v: jnp.asarray(v, jnp.float64), params)
        a_full, b_full = _straight_driving_jacobians(jnp.atleast_1d(speeds), p64, tyre)
    idx = np.array(LATERAL_ERROR_STATES)
    a = np.asarray(a_full)[:, idx][:, :, idx]
    b = np.asarray(b_full)[:, idx, :1]
    e = np.zeros((6, 1))
    e[1, 0] = -1.0
    if speeds.ndim == 0:
        return a[0], b[0], e
    return a, b, e


@jax.jit(static_argnames=("tyre",))
def _straight_driving_jacobians(speeds, params, tyre):
    def at_speed(v):
        x = make_state(vx=v).astype(speeds.dtype)
        u = jnp.zeros(2, dtype=speeds.dtype)
        return jax.jacfwd(vehicle_derivative, argnums=(0, 1))(x, u, params, tyre)

    return jax.vmap(at_speed)(speeds)


def zero_order_hold(a, b, dt):
    """Exact discretisation ``(A_d, B_d)`` of ``dz/dt = A z + B u`` with the input held over ``dt``."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    check_positive_scalar(dt, "dt")
    n, m = b.shape
    block = np.zeros((n + m, n + m))
    block[:n, :n] = a
    block[:n, n:] = b
    phi = scipy.linalg.expm(block * dt)
    return phi[:n, :n], phi[:n, n:]

