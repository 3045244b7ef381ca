"""Conversion between filterpy's ``KalmanFilter`` and `LinearGaussianSSM`, for existing filterpy models.

filterpy keeps ``x, P`` as the state before its first ``predict()``; run `kalman_filter` with
``predict_first=True`` on the converted parameters to reproduce filterpy's ``predict(); update(z)``
loop. filterpy is imported only when these functions are called (it is not a dependency of the
package itself).
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from estimation.kalman import LinearGaussianSSM, validate_ssm


def from_filterpy(kalman_filter_object) -> LinearGaussianSSM:
    """`LinearGaussianSSM` with filterpy's ``x, P, F, Q, H, R`` (``x`` may be ``[D]`` or ``[D, 1]``).

    Control inputs (``B``) and fading memory (``alpha != 1``) have no counterpart and are refused.
    """
    kf = kalman_filter_object
    missing = [name for name in ("x", "P", "F", "Q", "H", "R") if not hasattr(kf, name)]
    if missing:
        raise TypeError(f"kalman_filter_object: expected a filterpy KalmanFilter, it lacks "
                        f"{', '.join(missing)}")
    alpha = float(getattr(kf, "alpha", 1.0))
    if alpha != 1.0:
        raise ValueError(f"kalman_filter_object: fading memory (alpha = {alpha}) is not supported")
    control = getattr(kf, "B", None)
    if control is not None and np.any(np.asarray(control) != 0):
        raise ValueError("kalman_filter_object: control inputs (B) are not supported")
    x = np.asarray(kf.x, dtype=float)
    if x.ndim == 2 and x.shape[1] != 1:
        raise ValueError(f"kalman_filter_object.x: expected shape [D] or [D, 1], got {list(x.shape)}")
    d = x.shape[0]
    q = np.asarray(kf.Q, dtype=float)
    r = np.asarray(kf.R, dtype=float)
    m = np.asarray(kf.H).shape[0]
    # filterpy accepts scalars for Q and R meaning a multiple of the identity.
    q = q * np.eye(d) if q.ndim == 0 else q
    r = r * np.eye(m) if r.ndim == 0 else r
    params = LinearGaussianSSM(
        initial_mean=jnp.asarray(x.reshape(d)),
        initial_cov=jnp.asarray(np.asarray(kf.P, dtype=float)),
        transition_matrix=jnp.asarray(np.asarray(kf.F, dtype=float)),
        transition_cov=jnp.asarray(q),
        emission_matrix=jnp.asarray(np.asarray(kf.H, dtype=float)),
        emission_cov=jnp.asarray(r))
    return validate_ssm(params, "kalman_filter_object")


def to_filterpy(params: LinearGaussianSSM):
    """A new filterpy ``KalmanFilter`` with ``params`` (``x`` as a ``[D, 1]`` column, float64)."""
    from filterpy.kalman import KalmanFilter

    params = validate_ssm(params)
    d = params.initial_mean.shape[0]
    m = params.emission_matrix.shape[0]
    kf = KalmanFilter(dim_x=d, dim_z=m)
    kf.x = np.asarray(params.initial_mean, dtype=float).reshape(d, 1)
    kf.P = np.asarray(params.initial_cov, dtype=float)
    kf.F = np.asarray(params.transition_matrix, dtype=float)
    kf.Q = np.asarray(params.transition_cov, dtype=float)
    kf.H = np.asarray(params.emission_matrix, dtype=float)
    kf.R = np.asarray(params.emission_cov, dtype=float)
    return kf
