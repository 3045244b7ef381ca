"""Small-matrix products, Cholesky factorisation and triangular solves for filtering.

On a CPU, LAPACK calls and matrix multiplications inside a `lax.scan` (vmapped or not) cost far more
than the arithmetic of a 2x2 or 4x4 matrix. Up to `UNROLL_MAX` rows, products are written as
broadcast-multiply-sum and the factorisation and solves are unrolled into elementwise operations:
XLA fuses them and vectorises them over a batch. Larger matrices use `jnp.linalg`. (Unrolling the
products too made gradients take tens of seconds to compile, for no gain at run time.)
Shapes are static, so the Python loops below unroll at trace time.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

UNROLL_MAX = 8


def _small(*arrays: jax.Array) -> bool:
    return all(dim <= UNROLL_MAX for array in arrays for dim in array.shape)


def matmul(a: jax.Array, b: jax.Array) -> jax.Array:
    """``a [N, K] @ b [K, P]``."""
    if not _small(a, b):
        return a @ b
    return jnp.sum(a[:, :, None] * b[None, :, :], axis=1)


def matvec(a: jax.Array, x: jax.Array) -> jax.Array:
    """``a [N, K] @ x [K]``."""
    if not _small(a, x):
        return a @ x
    return jnp.sum(a * x[None, :], axis=1)


def sandwich(a: jax.Array, p: jax.Array) -> jax.Array:
    """``a [N, K] @ p [K, K] @ a^T`` for symmetric ``p``, symmetrised."""
    product = matmul(matmul(a, p), a.T)
    return 0.5 * (product + product.T)


def cholesky(matrix: jax.Array) -> jax.Array:
    """Lower Cholesky factor of a symmetric positive definite ``matrix [N, N]``."""
    n = matrix.shape[-1]
    if n > UNROLL_MAX:
        return jnp.linalg.cholesky(matrix)
    factor = [[None] * n for _ in range(n)]
    for j in range(n):
        diagonal = matrix[j, j] - sum((factor[j][k] ** 2 for k in range(j)), 0.0)
        root = jnp.sqrt(diagonal)
        factor[j][j] = root
        for i in range(j + 1, n):
            off = matrix[i, j] - sum((factor[i][k] * factor[j][k] for k in range(j)), 0.0)
            factor[i][j] = off / root
    zero = jnp.zeros_like(matrix[0, 0])
    rows = [jnp.stack([factor[i][j] if j <= i else zero for j in range(n)]) for i in range(n)]
    return jnp.stack(rows)


def solve_lower(factor: jax.Array, rhs: jax.Array) -> jax.Array:
    """``L^{-1} b`` for lower-triangular ``factor [N, N]`` and ``rhs [N]`` or ``[N, K]``."""
    n = factor.shape[-1]
    if n > UNROLL_MAX:
        return jax.scipy.linalg.solve_triangular(factor, rhs, lower=True)
    solution = []
    for i in range(n):
        value = rhs[i] - sum((factor[i, k] * solution[k] for k in range(i)), 0.0)
        solution.append(value / factor[i, i])
    return jnp.stack(solution)


def solve_upper_transposed(factor: jax.Array, rhs: jax.Array) -> jax.Array:
    """``L^{-T} b`` for lower-triangular ``factor [N, N]`` and ``rhs [N]`` or ``[N, K]``."""
    n = factor.shape[-1]
    if n > UNROLL_MAX:
        return jax.scipy.linalg.solve_triangular(factor, rhs, lower=True, trans=1)
    solution = [None] * n
    for i in reversed(range(n)):
        value = rhs[i] - sum((factor[k, i] * solution[k] for k in range(i + 1, n)), 0.0)
        solution[i] = value / factor[i, i]
    return jnp.stack(solution)


def cho_solve(factor: jax.Array, rhs: jax.Array) -> jax.Array:
    """``A^{-1} b`` given the lower Cholesky ``factor [N, N]`` of ``A`` and ``rhs [N]`` or ``[N, K]``."""
    return solve_upper_transposed(factor, solve_lower(factor, rhs))
