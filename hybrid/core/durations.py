"""Mode durations by phase-type expansion: each mode a short chain of ``m`` phases sharing its dynamics.

With one phase per mode a stay in a mode is geometric, its most likely length one step. With ``m`` phases (a
Coxian chain), phase ``j`` of mode ``q`` leaves the mode with the guard's exit probabilities, scaled down by the
mode's early-exit factor ``rho_q`` in every phase but the last: to the first phase of ``q'`` with
``rho_q P(q -> q' | z)``; otherwise it moves on to phase ``j + 1`` with probability ``a_q = 1 - exp(-r_q dt)`` (``r_q``
the mode's advance rate [1/s]) or stays. The last phase leaves by the guard's row as it is. ``r_q`` and ``rho_q`` are
fitted (``DurationParams``). With ``rho_q = 1`` every phase leaves as the guard says and the chain is the guard's own
(the phases are then indistinguishable); with ``rho_q < 1`` a stay rarely ends before its phases have run, a
duration with a mode and a soft minimum, as human manoeuvres have, and still Markov in the expanded state, so every
forward-backward routine applies unchanged. Labelled paths stay possible at any ``rho_q > 0``.

Expanded state ``q * m + j`` (mode ``q``, phase ``j``). The functions here turn the ``K``-mode terms of an episode
into the ``K m``-state terms and the expanded posteriors back into mode posteriors.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from hybrid.core.guards import log1mexp

DEFAULT_PHASE_RATE = 4.0
"""Starting advance rate [1/s] of every mode's phases: a phase lasts a quarter of a second on average."""
DEFAULT_EARLY_EXIT = 0.1
"""Starting early-exit factor ``rho_q`` of every mode: a tenth of the guard's exit probability before the last
phase."""


class DurationParams(NamedTuple):
    """The phase chain's parameters (a pytree a fit can learn).

    Attributes:
        log_advance_rate: ``[K]`` log of each mode's phase advance rate ``r_q`` [log 1/s].
        early_exit_logit: ``[K]`` logit of each mode's early-exit factor ``rho_q`` in (0, 1).
    """

    log_advance_rate: jax.Array
    early_exit_logit: jax.Array


def init_duration_params(n_modes: int) -> DurationParams:
    """``DEFAULT_PHASE_RATE`` and ``DEFAULT_EARLY_EXIT`` for every mode, as arrays of the default float type."""
    dtype = jnp.result_type(float)
    rho = DEFAULT_EARLY_EXIT
    return DurationParams(jnp.full(n_modes, np.log(DEFAULT_PHASE_RATE), dtype),
                          jnp.full(n_modes, np.log(rho / (1.0 - rho)), dtype))


def check_duration_phases(value) -> int:
    """``value`` as an int, or a ``ValueError`` unless it is an integer >= 1."""
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or int(value) < 1:
        raise ValueError(f"duration_phases must be an integer >= 1 (1: geometric durations), got {value!r}")
    return int(value)


def _log1mexp(x):
    """``log(1 - exp(x))`` with ``x`` kept below 0 (a certain event, ``x = 0``, gives a large finite negative value
    and finite gradients)."""
    return log1mexp(jnp.minimum(x, -1e-30))


def log_advance_probabilities(log_advance_rate, dt: float):
    """``[K]`` ``log a_q = log(1 - exp(-r_q dt))`` of the per-step advance from one phase to the next, from the
    log advance rates ``log r_q`` [log 1/s] and the step ``dt`` [s]."""
    return _log1mexp(-jnp.exp(log_advance_rate) * dt)


def expanded_log_transitions(log_p, durations: DurationParams, dt: float, n_phases: int):
    """``[..., K m, K m]`` log transition matrices of the phase chain from the guard's ``log_p [..., K, K]`` and the
    chain's parameters at the step ``dt`` [s]; rows sum to one. ``log_p`` itself at one phase."""
    if n_phases == 1:
        return log_p
    k, m = log_p.shape[-1], n_phases
    lead = log_p.shape[:-2]
    q = np.arange(k)
    other = ~np.eye(k, dtype=bool)
    log_advance = log_advance_probabilities(durations.log_advance_rate, dt)
    log_hold = _log1mexp(log_advance)  # 1 - a_q
    log_rho = jax.nn.log_sigmoid(durations.early_exit_logit)
    log_exit = _log1mexp(jnp.diagonal(log_p, axis1=-2, axis2=-1))  # the guard's 1 - P(q -> q)
    log_remain = _log1mexp(log_rho + log_exit)  # an inner phase's 1 - rho_q (1 - P(q -> q))
    early = jnp.where(other, log_rho[:, None] + log_p, -jnp.inf)
    out = jnp.full((*lead, k, m, k, m), -jnp.inf, dtype=log_p.dtype)
    for j in range(m - 1):
        out = out.at[..., :, j, :, 0].set(early)
        out = out.at[..., q, j, q, j].set(log_remain + log_hold)
        out = out.at[..., q, j, q, j + 1].set(log_remain + log_advance)
    # the last phase: the guard's row, entering the first phase of another mode or staying in the last phase
    out = out.at[..., :, m - 1, :, 0].set(jnp.where(other, log_p, -jnp.inf))
    out = out.at[..., q, m - 1, q, m - 1].set(jnp.diagonal(log_p, axis1=-2, axis2=-1))
    return out.reshape(*lead, k * m, k * m)


def expanded_graph(allowed, base_modes, n_phases: int) -> tuple[np.ndarray, tuple]:
    """``(allowed [K m, K m], base modes [K m])`` of the phase chain: the moves ``expanded_log_transitions`` can
    make (within a mode to the same or the next phase, its last phase to itself where the graph lets the mode stay;
    from any phase to the first phase of every mode the graph lets it move to) and each expanded state's base mode."""
    allowed = np.asarray(allowed, dtype=bool)
    k, m = allowed.shape[0], n_phases
    out = np.zeros((k, m, k, m), dtype=bool)
    for q in range(k):
        for j in range(m):
            out[q, j, :, 0] = allowed[q] & (np.arange(k) != q)
            if j < m - 1:
                out[q, j, q, j] = out[q, j, q, j + 1] = True
        out[q, m - 1, q, m - 1] = allowed[q, q]
    return out.reshape(k * m, k * m), tuple(b for b in base_modes for _ in range(m))


def expanded_log_likelihoods(log_lik, n_phases: int):
    """``[..., K m]``: each mode's log likelihoods ``[..., K]`` repeated for its phases (they share its dynamics)."""
    return jnp.repeat(log_lik, n_phases, axis=-1)


def expanded_log_initial(log_init, n_phases: int):
    """``[K m]``: a stay starts in the first phase of its mode."""
    k = log_init.shape[-1]
    first = jnp.full((k, n_phases), -jnp.inf, dtype=log_init.dtype).at[:, 0].set(log_init)
    return first.reshape(k * n_phases)


def label_log_mask(labels, n_modes: int, n_phases: int, dtype=jnp.float32):
    """``[T, K m]``: 0 on the phases of each step's labelled mode ``labels [T]``, ``-inf`` elsewhere (a labelled
    likelihood sums the phase paths that agree with the labels)."""
    states = jnp.arange(n_modes * n_phases) // n_phases
    return jnp.where(states[None, :] == jnp.asarray(labels)[:, None], 0.0, -jnp.inf).astype(dtype)


def mode_probabilities(p, n_phases: int):
    """``[..., K]``: expanded-state probabilities ``[..., K m]`` summed over each mode's phases (at most 1: the sum
    of float32 phases can round past it)."""
    if n_phases == 1:
        return p
    return jnp.minimum(jnp.sum(p.reshape(*p.shape[:-1], -1, n_phases), axis=-1), 1.0)


def mode_path(path, n_phases: int):
    """The modes ``[T]`` of an expanded-state path ``[T]``."""
    return jnp.asarray(path) // n_phases
