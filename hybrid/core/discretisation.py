"""Exact discretisation of a linear time-invariant stochastic differential equation.

The continuous-time model ``ds = (A s + b) dt + L dW``, with ``W`` a Brownian motion of spectral density
``Qc`` (``E[dW dW^T] = Qc dt``) and ``b`` held constant over the step, sampled ``dt`` apart, is exactly

    ``s_{k+1} = F s_k + G b + w_k``,  ``w_k ~ N(0, Q)``,

with ``F = expm(A dt)``, ``G = int_0^dt expm(A u) du`` and ``Q = int_0^dt expm(A u) L Qc L^T expm(A u)^T du``.
``G`` comes from the exponential of the augmented matrix ``[[A, I], [0, 0]] dt`` (its top-right block),
``Q`` from Van Loan's block exponential ``expm([[-A, L Qc L^T], [0, A^T]] dt) = [[., M12], [0, M22]]``:
``F = M22^T`` and ``Q = M22^T M12``. Nothing here is an approximation in ``dt``, so a model whose
parameters are rates, time constants and spectral densities gives consistent discrete models at any rate:
discretising at ``dt`` and composing two steps equals discretising at ``2 dt``.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.linalg import expm

from hybrid.core._checks import check_finite, check_step, float_array, is_traced


class DiscretisedSDE(NamedTuple):
    """One step of an exactly discretised linear SDE with state size ``D`` (units of the state).

    Attributes:
        transition_matrix: ``[D, D]`` ``F = expm(A dt)``.
        transition_cov: ``[D, D]`` ``Q``, the covariance the noise adds over one step (symmetric, PSD).
        input_matrix: ``[D, D]`` ``G = int_0^dt expm(A u) du`` [s]: a drift offset ``b`` held over the step
            adds ``G b`` to the state (use it for offsets that change from step to step).
        offset: ``[D]`` ``G b`` for the ``drift_offset`` given.
    """

    transition_matrix: jax.Array
    transition_cov: jax.Array
    input_matrix: jax.Array
    offset: jax.Array


def _symmetrize(matrix):
    return 0.5 * (matrix + jnp.swapaxes(matrix, -1, -2))


def discretise_sde(drift_matrix, drift_offset, noise_matrix, noise_density, dt) -> DiscretisedSDE:
    """Unchecked `discretise_linear_sde` (pure JAX: jit, vmap and grad through it freely)."""
    d = drift_matrix.shape[-1]
    dtype = drift_matrix.dtype
    diffusion = _symmetrize(noise_matrix @ noise_density @ noise_matrix.T)
    zeros = jnp.zeros((d, d), dtype)
    van_loan = expm(jnp.block([[-drift_matrix, diffusion], [zeros, drift_matrix.T]]) * dt)
    augmented = expm(jnp.block([[drift_matrix, jnp.eye(d, dtype=dtype)], [zeros, zeros]]) * dt)
    transition = augmented[:d, :d]
    input_matrix = augmented[:d, d:]
    transition_cov = _symmetrize(van_loan[d:, d:].T @ van_loan[:d, d:])
    return DiscretisedSDE(transition, transition_cov, input_matrix, input_matrix @ drift_offset)


def discretise_linear_sde(drift_matrix, noise_matrix, noise_density, dt, drift_offset=None) -> DiscretisedSDE:
    """Exact one-step model of ``ds = (A s + b) dt + L dW`` (spectral density ``Qc``) sampled ``dt`` apart.

    Args:
        drift_matrix: ``[D, D]`` ``A`` [1/s].
        noise_matrix: ``[D, P]`` ``L``, how the ``P`` noise channels enter the state.
        noise_density: ``[P, P]`` ``Qc``, symmetric positive semi-definite spectral density of the noise
            (state units squared per second, per ``L``).
        dt: step [s], > 0.
        drift_offset: ``[D]`` ``b`` (state units per second), held constant over the step; default 0.

    Returns:
        `DiscretisedSDE` in the inputs' common floating dtype (float32 or float64).

    Raises:
        ValueError: a shape that does not fit, a non-finite value, an asymmetric or indefinite ``Qc``, or
            ``dt <= 0``, naming the argument (value checks are skipped under jit, vmap and grad).
    """
    a = float_array("drift_matrix", drift_matrix, 2)
    d = a.shape[0]
    if a.shape != (d, d) or d < 1:
        raise ValueError(f"drift_matrix: expected a square [D, D] matrix, got shape {list(a.shape)}")
    lmat = float_array("noise_matrix", noise_matrix, 2)
    if lmat.shape[0] != d:
        raise ValueError(f"noise_matrix: expected shape [{d}, P] to match drift_matrix, got {list(lmat.shape)}")
    p = lmat.shape[1]
    qc = float_array("noise_density", noise_density, 2)
    if qc.shape != (p, p):
        raise ValueError(f"noise_density: expected shape [{p}, {p}] to match noise_matrix, got {list(qc.shape)}")
    b = jnp.zeros((d,), a.dtype) if drift_offset is None else float_array("drift_offset", drift_offset, 1)
    if b.shape != (d,):
        raise ValueError(f"drift_offset: expected shape [{d}] to match drift_matrix, got {list(b.shape)}")
    step = check_step("dt", dt)
    for name, array in (("drift_matrix", a), ("noise_matrix", lmat), ("noise_density", qc), ("drift_offset", b)):
        check_finite(name, array)
    if not is_traced(qc):
        values = np.asarray(qc, dtype=float)
        scale = max(1.0, float(np.max(np.abs(values), initial=0.0)))
        if not np.allclose(values, values.T, rtol=1e-6, atol=1e-6 * scale):
            raise ValueError("noise_density: expected a symmetric matrix")
        if p and float(np.min(np.linalg.eigvalsh(values))) < -1e-6 * scale:
            raise ValueError("noise_density: expected a positive semi-definite matrix")
    dtype = jnp.result_type(a, lmat, qc, b, jnp.float32)
    return _discretise_jit(a.astype(dtype), b.astype(dtype), lmat.astype(dtype), qc.astype(dtype), step.astype(dtype))


_discretise_jit = jax.jit(discretise_sde)


__all__ = ["DiscretisedSDE", "discretise_linear_sde", "discretise_sde"]
