"""The switching emission's causal mode posterior, one frame at a time (`estimation.imm_update` per frame)."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from estimation import imm_start, imm_update
from hybrid.core.environment import environment
from hybrid.core.features import features
from hybrid.core.joint import HybridConfig, HybridParams, guard_transitions
from hybrid.core.switching_emission import lateral_measurements, switching_inputs


class StreamingSwitchingPosterior:
    """Causal mode posterior of a switching-emission model, one frame at a time (for real-time use).

    ``update`` takes the ego state and the neighbours of the newest frame and returns ``p(q | data so far)`` over
    the ``K`` modes for the mode that drove the latest step (``None`` after the first frame). It gives the numbers
    of ``episode_posterior(...).filtered`` of the same frames.
    """

    def __init__(self, params: HybridParams, config: HybridConfig, normaliser):
        self.params, self.config, self.normaliser = params, config, normaliser
        self._previous = None  # (state, context, raw features) of the last frame
        self._before = None  # (raw features, state) of the frame before it
        self._state = None
        self._frame = jax.jit(self._frame_inputs)
        self._start = jax.jit(self._first)
        self._advance = jax.jit(self._next)

    def _frame_inputs(self, x, positions, velocities, present):
        cfg = self.config
        return (features(x, positions, velocities, present, cfg.road, cfg.spec),
                environment(x, positions, velocities, present, cfg.road, cfg.spec))

    def _model(self, x_prev, ctx_prev, x):
        """``(IMMParams, offsets [1, K, 3])`` of the step from the last frame to ``x``."""
        cfg, p = self.config, self.params
        states = jnp.stack([x_prev, x, x])
        contexts = jax.tree_util.tree_map(lambda a: jnp.stack([a, a, a]), ctx_prev)
        k = cfg.graph.n_modes
        log_init = jax.nn.log_softmax(p.initial_logits)
        guard = jnp.broadcast_to(log_init, (1, k, k))
        return switching_inputs(log_init, guard, p.log_motion, p.dynamics, states, contexts,
                                jnp.ones((2,), states.dtype), cfg.road, cfg.graph.base_modes, cfg.dt)

    def _first(self, x_prev, ctx_prev, x):
        inputs = self._model(x_prev, ctx_prev, x)
        log_init = inputs.log_transition_matrices[0]
        state = imm_start(inputs.params, lateral_measurements(x_prev[None])[0])
        return imm_update(state, inputs.params, log_init, inputs.measurements[1], offset=inputs.offsets[0])

    def _next(self, state, x_prev, ctx_prev, before, x):
        cfg = self.config
        inputs = self._model(x_prev, ctx_prev, x)
        z_before, x_before = before
        log_trans = guard_transitions(self.params.guard, cfg, self.normaliser(z_before), x_before)
        return imm_update(state, inputs.params, log_trans, inputs.measurements[1], offset=inputs.offsets[0])

    def update(self, ego_state, positions, velocities, present):
        """Add one frame (``[8]``, ``[M, 2]``, ``[M, 2]``, ``[M]``); returns ``[K]`` probabilities or ``None``."""
        x = jnp.asarray(ego_state, jnp.float32)
        present = jnp.asarray(present, dtype=bool)
        positions = jnp.where(present[:, None], jnp.asarray(positions), 0.0)
        velocities = jnp.where(present[:, None], jnp.asarray(velocities), 0.0)
        raw, context = self._frame(x, positions, velocities, present)
        if self._previous is None:
            self._previous = (x, context, raw)
            return None
        x_prev, ctx_prev, z_prev = self._previous
        if self._state is None:
            self._state = self._start(x_prev, ctx_prev, x)
        else:
            self._state = self._advance(self._state, x_prev, ctx_prev, self._before, x)
        self._before, self._previous = (z_prev, x_prev), (x, context, raw)
        return jnp.exp(self._state.log_mode_probs)

    @property
    def marginal_log_likelihood(self):
        return None if self._state is None else self._state.log_likelihood


__all__ = ["StreamingSwitchingPosterior"]
