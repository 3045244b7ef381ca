"""Posterior over modes from an episode: filter (online, causal), smoother (offline), Viterbi, and streaming.

The fitted model turns an episode into log transition matrices (the guard at each step's features) and
per-step log likelihoods (the mode dynamics), which ``estimation``'s discrete-mode routines consume. Entry
``k`` of every result is the mode that drove the step ``x_k -> x_{k+1}`` (``T - 1`` entries for ``T`` frames).

``likelihood_temperature`` divides every step's dynamics log likelihood. At 1 the results are the posterior of
the model as written, which treats the motion residuals of successive steps as independent; at 60 Hz they are
not, so each step's evidence is counted several times over and the posterior is overconfident. A temperature
``tau`` weighs each step as ``1 / tau`` of one; the guard's transition probabilities are unchanged.
``hybrid.core.tempering.residual_temperature`` estimates ``tau`` from the training residuals, ``HybridModel.fit``
stores it as the model's default, and the study's ``tempering`` table shows what it does on the synthetic
drivers.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from estimation import hmm_online_start, hmm_online_step, hmm_smoother, hmm_viterbi
from hybrid.core.durations import mode_path, mode_probabilities
from hybrid.core.environment import environment
from hybrid.core.features import features
from hybrid.core.joint import (
    SWITCHING,
    Episode,
    HybridConfig,
    HybridParams,
    batch_switching_inputs,
    episode_switching_inputs,
    episode_terms,
    model_transitions,
    phase_terms,
)
from hybrid.core.mode_dynamics import transition_log_likelihoods
from hybrid.core.switching_emission import switching_posterior, switching_posterior_batch


class Posterior(NamedTuple):
    """Mode posteriors of one episode (``[T - 1, K]`` probabilities, ``[T - 1]`` path).

    Attributes:
        filtered: ``p(q_k | data up to x_{k+1})``, causal.
        smoothed: ``p(q_k | whole episode)``.
        viterbi: most probable mode path.
        marginal_log_likelihood: ``log p(x | z)``.
    """

    filtered: jnp.ndarray
    smoothed: jnp.ndarray
    viterbi: jnp.ndarray
    marginal_log_likelihood: jnp.ndarray


def check_likelihood_temperature(value) -> float:
    """``value`` as a float, or a ``ValueError`` unless it is a finite number > 0."""
    try:
        tau = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"likelihood_temperature must be a finite number > 0, got {value!r}") from None
    if not np.isfinite(tau) or tau <= 0.0:
        raise ValueError(f"likelihood_temperature must be a finite number > 0, got {value!r}")
    return tau


def batch_posterior(params: HybridParams, config: HybridConfig, vehicle, normaliser, episodes: Episode,
                    likelihood_temperature=1.0) -> Posterior:
    """`episode_posterior` of a batch of episodes (leading axis ``[E]``; fields of the result too). The switching
    emission filters the whole batch in one `estimation.imm_batch` filter; take a few dozen episodes at a time
    (`hybrid.core.batching.map_chunks`)."""
    if config.emission == SWITCHING:
        return Posterior(*switching_posterior_batch(batch_switching_inputs(params, config, normaliser, episodes)))
    return jax.vmap(lambda e: episode_posterior(params, config, vehicle, normaliser, e, likelihood_temperature))(
        episodes)


def episode_posterior(params: HybridParams, config: HybridConfig, vehicle, normaliser, episode: Episode,
                      likelihood_temperature=1.0) -> Posterior:
    """Filter, smoother and Viterbi for ONE episode (``vmap`` over a batch); the dynamics log likelihood of every
    step divided by ``likelihood_temperature`` (module docstring; the marginal log likelihood is then that of the
    tempered terms).

    With the switching emission (``config.emission``) these are the IMM filter, Kim's smoother and Viterbi over the
    IMM's per-mode likelihoods (`hybrid.core.switching_emission`), and ``likelihood_temperature`` is not used: that
    model's evidence is not counted twice, so it needs none. With ``config.duration_phases > 1`` the routines run
    over the expanded states (``hybrid.core.durations``) and the results are summed over each mode's phases; the
    Viterbi path is then the modes of the most probable expanded path.
    """
    if config.emission == SWITCHING:
        return Posterior(*switching_posterior(episode_switching_inputs(params, config, normaliser, episode)))
    log_init, log_trans, log_lik = episode_terms(params, config, vehicle, normaliser, episode)
    log_init, log_lik = phase_terms(config, log_init, log_lik / likelihood_temperature)
    smooth = hmm_smoother(log_init, log_trans, log_lik)
    path = hmm_viterbi(log_init, log_trans, log_lik).path
    m = config.duration_phases
    return Posterior(
        mode_probabilities(jnp.exp(smooth.log_filtered_probs), m),
        mode_probabilities(jnp.exp(smooth.log_smoothed_probs), m),
        mode_path(path, m),
        smooth.marginal_log_likelihood,
    )


class StreamingPosterior:
    """Causal mode posterior, one frame at a time (for real-time use).

    ``update`` takes the ego state and the neighbours of the newest frame and returns ``p(q | data so far)``
    over the ``K`` modes for the mode that drove the latest step (``None`` after the first frame, when no
    step has been seen). It gives the numbers of ``episode_posterior(...).filtered`` at the same
    ``likelihood_temperature``.
    """

    def __init__(self, params: HybridParams, config: HybridConfig, vehicle, normaliser, likelihood_temperature=1.0):
        self.params, self.config, self.vehicle, self.normaliser = params, config, vehicle, normaliser
        self.likelihood_temperature = check_likelihood_temperature(likelihood_temperature)
        self._previous = None  # (state, context, z) of the last frame
        self._before = None  # (z, state) of the frame before it
        self._state = None
        self._step = jax.jit(self._frame_terms)

    def _frame_terms(self, x_prev, ctx_prev, before, x, positions, velocities, present):
        cfg = self.config
        states = jnp.stack([x_prev, x])
        ctx = jax.tree_util.tree_map(lambda a: jnp.stack([a, a]), ctx_prev)
        log_lik = transition_log_likelihoods(
            states,
            ctx,
            self.params.dynamics,
            self.vehicle,
            cfg.road,
            cfg.graph.base_modes,
            cfg.observed,
            cfg.dt,
        )[0] / self.likelihood_temperature
        z_before, x_before = before
        log_trans = model_transitions(self.params, cfg, self.normaliser(z_before), x_before)
        log_init, log_lik = phase_terms(cfg, jax.nn.log_softmax(self.params.initial_logits), log_lik)
        raw = features(x, positions, velocities, present, cfg.road, cfg.spec)
        context = environment(x, positions, velocities, present, cfg.road, cfg.spec)
        return log_init, log_lik, log_trans, raw, context

    def update(self, ego_state, positions, velocities, present):
        """Add one frame (``[8]``, ``[M, 2]``, ``[M, 2]``, ``[M]``); returns ``[K]`` probabilities or ``None``."""
        x = jnp.asarray(ego_state)
        present = jnp.asarray(present, dtype=bool)
        positions = jnp.where(present[:, None], jnp.asarray(positions), 0.0)
        velocities = jnp.where(present[:, None], jnp.asarray(velocities), 0.0)
        cfg = self.config
        if self._previous is None:
            raw = features(x, positions, velocities, present, cfg.road, cfg.spec)
            context = environment(x, positions, velocities, present, cfg.road, cfg.spec)
            self._previous = (x, context, raw)
            return None
        x_prev, ctx_prev, z_prev = self._previous
        before = self._before if self._before is not None else (z_prev, x_prev)
        log_init, log_lik, log_trans, raw, context = self._step(x_prev, ctx_prev, before, x, positions, velocities,
                                                                present)
        if self._state is None:
            self._state = hmm_online_start(log_init, log_lik)
        else:
            self._state = hmm_online_step(self._state, log_trans, log_lik)
        self._before, self._previous = (z_prev, x_prev), (x, context, raw)
        return mode_probabilities(self._state.filtered_probs, cfg.duration_phases)

    @property
    def marginal_log_likelihood(self):
        return None if self._state is None else self._state.marginal_log_likelihood
