"""The study's static classifier ``P(q_k | z_k)`` (multinomial logistic regression), fitted by L-BFGS in JAX.

``log P(q_k = j | z_k) = log softmax_j (b_j + w_j . z_k)``. The objective is scikit-learn's for
``LogisticRegression(C=C)`` with the lbfgs solver:
``sum_k -log P(q_k | z_k) + ||W||^2 / (2 C)`` (biases unpenalised), so both find the same optimum.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import optax


class StaticParams(NamedTuple):
    """Static classifier parameters: ``bias [K]``, ``weights [K, F]``."""

    bias: jnp.ndarray
    weights: jnp.ndarray


def init_static(n_modes: int, n_features: int, dtype=jnp.float32) -> StaticParams:
    """Zero biases and weights: every mode equally likely."""
    return StaticParams(jnp.zeros(n_modes, dtype), jnp.zeros((n_modes, n_features), dtype))


def static_log_probs(params: StaticParams, z):
    """``[..., K]`` log P(q | z) for features ``[..., F]``."""
    return jax.nn.log_softmax(params.bias + z @ params.weights.T, axis=-1)


def static_loss(params: StaticParams, z, labels, inverse_c):
    """Mean negative log-likelihood per sample plus ``||W||^2 / (2 C N)``."""
    log_p = static_log_probs(params, z)
    nll = -jnp.mean(jnp.take_along_axis(log_p, labels[:, None], axis=1))
    return nll + 0.5 * inverse_c * jnp.sum(params.weights**2) / z.shape[0]


def fit_static(z, labels, n_modes: int, c: float = 1.0, max_iter: int = 500, tol: float = 1e-7):
    """Fit on normalised features ``z [N, F]`` and integer ``labels [N]``; returns ``(params, final_loss, iters)``."""
    z = jnp.asarray(z)
    labels = jnp.asarray(labels, dtype=jnp.int32)
    params = init_static(n_modes, z.shape[1], z.dtype)
    return _fit_static(params, z, labels, 1.0 / c, max_iter, tol)


@jax.jit(static_argnames=("max_iter",))
def _fit_static(params, z, labels, inverse_c, max_iter, tol):
    loss = lambda p: static_loss(p, z, labels, inverse_c)  # noqa: E731
    solver = optax.lbfgs()
    value_and_grad = optax.value_and_grad_from_state(loss)

    def body(carry):
        p, state, _, i = carry
        value, grad = value_and_grad(p, state=state)
        updates, state = solver.update(grad, state, p, value=value, grad=grad, value_fn=loss)
        return optax.apply_updates(p, updates), state, value, i + 1

    def cond(carry):
        _, state, _, i = carry
        grad = optax.tree.get(state, "grad")
        norm = optax.tree.norm(grad)
        return (i == 0) | ((i < max_iter) & (norm >= tol))

    state = solver.init(params)
    params, state, _, iters = jax.lax.while_loop(cond, body, (params, state, jnp.inf, 0))
    return params, loss(params), iters
