"""Guards: multinomial-logistic mode transitions driven by features (weights per (from, to) pair, forbidden
edges masked):

    log P(q_{k+1} = j | q_k = i, z_k) = b_ij + w_ij . z_k - logsumexp_{j' allowed from i} (b_ij' + w_ij' . z_k)

The study's static classifier ``P(q_k | z_k)`` is in ``hybrid.core.static_classifier``.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from dynamics.controllers import KEEP


class GuardParams(NamedTuple):
    """Transition guard parameters (a pytree).

    Attributes:
        bias: ``[K, K]`` b_ij.
        weights: ``[K, K, F]`` w_ij.
    """

    bias: jnp.ndarray
    weights: jnp.ndarray


def init_guard(allowed, n_features: int, stay_log_odds: float = 4.0, dtype=jnp.float32) -> GuardParams:
    """Zero weights; biases that favour staying (``stay_log_odds`` over each allowed move)."""
    allowed = np.asarray(allowed, dtype=bool)
    k = allowed.shape[0]
    bias = np.where(np.eye(k, dtype=bool), stay_log_odds, 0.0)
    return GuardParams(jnp.asarray(bias, dtype), jnp.zeros((k, k, n_features), dtype))


def guard_log_probs(params: GuardParams, z, allowed):
    """``[K, K]`` log transition matrix at features ``z [F]``; rows sum to one over allowed targets.

    Forbidden entries are exactly ``-inf``; gradients with respect to parameters are finite everywhere.
    """
    allowed = jnp.asarray(allowed, dtype=bool)
    logits = params.bias + params.weights @ z
    return jax.nn.log_softmax(jnp.where(allowed, logits, -jnp.inf), axis=1)


def guard_row_log_probs(params: GuardParams, z, allowed, mode):
    """``[K]`` row ``mode`` of ``guard_log_probs``: log P(q_{k+1} = j | q_k = mode, z_k), forbidden targets ``-inf``.

    Only the current mode's row, as elementwise products summed over the ``F`` features: what a simulator needs
    per step (under ``vmap`` this is a cheap reduction instead of a batched matrix product of all ``K`` rows).
    """
    allowed = jnp.asarray(allowed, dtype=bool)
    logits = params.bias[mode] + jnp.sum(params.weights[mode] * z, axis=-1)
    return jax.nn.log_softmax(jnp.where(allowed[mode], logits, -jnp.inf))


def transition_log_matrices(params: GuardParams, features, allowed):
    """``[T, K, K]`` log transition matrices from ``[T, F]`` features (row k governs step k -> k+1)."""
    return jax.vmap(guard_log_probs, in_axes=(None, 0, None))(params, features, allowed)


def rescaled_log_transitions(log_p, ratio):
    """Log transition matrices ``[..., K, K]`` of one time step carried to a step ``ratio`` times as long, holding
    each mode's hazards constant: the guard read as the competing hazards ``lambda_ij`` of leaving mode ``i`` for
    ``j`` over a step of ``dt0`` (``P_ii = exp(-Lambda_i dt0)``, ``P_ij = (1 - P_ii) lambda_ij / Lambda_i``), the
    same hazards over ``ratio dt0``:

        ``log P'_ii = ratio log P_ii``,  ``log P'_ij = log(1 - P'_ii) - log(1 - P_ii) + log P_ij``.

    The chance of leaving each mode within a given time, and where to, are then the same at any frame rate (up to
    the second jumps within one step, which a per-step guard cannot represent). ``ratio`` 1 returns ``log_p``
    as it is; a mode that never leaves (``P_ii = 1``) keeps never leaving, forbidden moves stay ``-inf``.
    """
    log_p = jnp.asarray(log_p)
    k = log_p.shape[-1]
    eye = jnp.eye(k, dtype=bool)
    log_stay = jnp.sum(jnp.where(eye, log_p, 0.0), axis=-1, keepdims=True)  # [..., K, 1]
    # log(1 - e^x) for x <= 0, as -inf at x = 0 (a mode that never leaves)
    stays = log_stay >= 0.0
    safe = jnp.where(stays, -1.0, log_stay)
    new_stay = ratio * safe
    leave_gain = log1mexp(new_stay) - log1mexp(safe)
    moved = jnp.where(stays, log_p, log_p + leave_gain)
    new = jnp.where(eye, jnp.where(stays, 0.0, new_stay), moved)
    return jnp.where(ratio == 1.0, log_p, new)


LOW_SPEED_GATE_WIDTH = 0.25
"""Width [m/s] of the low-speed gate's logistic ramp (``low_speed_gated``): half open at its speed, within 2 % of
shut 1 m/s below it and of open 1 m/s above it. A ramp rather than a step, so that a labelled PREPARE below the
speed (a late button) costs a fit a finite log-likelihood."""


def slow_traffic_log_transitions(allowed, base_modes) -> np.ndarray:
    """``[K, K]`` log transition matrix of a car too slow for lateral intent: a lane-keeping mode stays, a
    preparing or changing mode goes to the first lane-keeping mode it may move to (stays where it may move to
    none: a graph without that edge)."""
    allowed = np.asarray(allowed, dtype=bool)
    k = allowed.shape[0]
    out = np.full((k, k), -np.inf)
    for i, base in enumerate(base_modes):
        keepers = [j for j in range(k) if allowed[i, j] and base_modes[j] == KEEP]
        out[i, i if base == KEEP or not keepers else keepers[0]] = 0.0
    return out


def low_speed_gated(log_p, speed, allowed, base_modes, min_speed: float, width: float = LOW_SPEED_GATE_WIDTH):
    """Log transition matrices ``[..., K, K]`` with lateral intent switched off below ``min_speed`` [m/s]:

        ``P' = g P + (1 - g) S``,  ``g = sigmoid((speed - min_speed) / width)``,

    ``S`` the slow car's matrix (``slow_traffic_log_transitions``: KEEP stays, PREPARE and CHANGE end in KEEP). A
    parked, crawling or stop-and-go car is then a lane keeper whatever its features say; above about
    ``min_speed + 4 width`` the guard is as it was. (The synthetic drivers finish a change under way when they
    slow, ``hybrid.sim.drivers``; a model that held on to CHANGE below the speed held on to the CHANGEs it had
    wrongly entered too, before a stop, and those were nearly all its slow-traffic alerts.) ``speed``: ``[...]``
    the ego's longitudinal speed at the matrices' frames. Rows still sum to one, forbidden moves stay ``-inf``
    and gradients are finite; the gate learns nothing (``log P' = log g + log P`` on the moves ``S`` does not
    make), so below the speed a fit's gradients are those of the guard alone.
    """
    log_p = jnp.asarray(log_p)
    rows = np.arange(log_p.shape[-1])
    slow_moves = np.argmax(np.isfinite(slow_traffic_log_transitions(allowed, base_modes)), axis=1)  # one per row
    allowed = jnp.asarray(allowed, dtype=bool)
    ramp = (jnp.asarray(speed, log_p.dtype) - min_speed) / width
    log_open = jax.nn.log_sigmoid(ramp)
    log_shut = jax.nn.log_sigmoid(-ramp)
    # a finite stand-in for -inf, so that neither branch of logaddexp is -inf on both sides (a NaN gradient)
    floor = jnp.asarray(-1e30, log_p.dtype)
    opened = log_open[..., None, None] + jnp.maximum(log_p, floor)  # log g P: every move but S's
    onto_slow = jnp.logaddexp(opened[..., rows, slow_moves], log_shut[..., None])  # log (g P + (1 - g)) on S's
    mixed = opened.at[..., rows, slow_moves].set(onto_slow)
    return jnp.where(allowed, mixed, -jnp.inf)


def log1mexp(x):
    """``log(1 - e^x)`` for ``x < 0``, accurate near 0 and far from it; each branch sees only the inputs it is
    chosen for, so neither gives the other's infinite gradient (``0 * inf``) where ``x`` is tiny or large."""
    near = x > -0.6931471805599453
    return jnp.where(near, jnp.log(-jnp.expm1(jnp.where(near, x, -1.0))),
                     jnp.log1p(-jnp.exp(jnp.where(near, -1.0, x))))


def weight_penalty(weights, allowed=None, l2: float = 0.0, l1: float = 0.0):
    """``l2/2 ||w||^2 + l1 ||w||_1`` over the weights (masked edges of a guard excluded); biases are free."""
    if allowed is not None:
        weights = jnp.where(jnp.asarray(allowed, bool)[..., None], weights, 0.0)
    penalty = 0.5 * l2 * jnp.sum(weights**2)
    if l1:
        penalty = penalty + l1 * jnp.sum(jnp.sqrt(weights**2 + 1e-12))
    return penalty


def guard_in_raw_units(params: GuardParams, mean, scale) -> GuardParams:
    """The same guard acting on raw features: ``w_raw = w / scale``, ``b_raw = b - w_raw . mean``."""
    weights = params.weights / scale
    return GuardParams(params.bias - weights @ mean, weights)
