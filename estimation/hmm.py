"""Discrete-mode posteriors from log probabilities: forward filter, backward pass, smoother, Viterbi,
posterior sampling of mode paths, and a one-step online update.

Inputs, for one sequence of ``T`` steps and ``K`` modes (natural logarithms throughout):

- ``log_initial_probs [K]``: ``log p(q_0)``;
- ``log_transition_matrices [T-1, K, K]`` (or one ``[K, K]`` for all steps): entry ``[t, i, j]`` is
  ``log p(q_{t+1} = j | q_t = i)``; -inf marks a forbidden transition, and every row must allow
  at least one mode;
- ``log_likelihoods [T, K]``: ``log p(data_t | q_t = k)``.

Everything stays in log space, with a logsumexp that returns -inf (not NaN) for an all -inf input and
has a zero gradient there: forbidden transitions and unreachable modes give no NaN in values or
gradients, and a transition as unlikely as exp(-1000) still counts, which matters in float32, where
probabilities below about exp(-87) do not exist. (A filter that propagates probabilities, as
dynamax's does, is cheaper per step but loses such transitions, and its gradients overflow when a
predicted probability is tiny.) Written for one sequence; batch with ``jax.vmap``.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from estimation import _validation as v


class HMMFilterResult(NamedTuple):
    """Output of `hmm_filter`.

    Attributes:
        marginal_log_likelihood: scalar ``log p(data_{0:T-1})``.
        log_filtered_probs: ``[T, K]`` ``log p(q_t | data_{0:t})``, normalised per step.
        log_predicted_probs: ``[T, K]`` ``log p(q_t | data_{0:t-1})`` (step 0: the initial probs).
    """

    marginal_log_likelihood: jax.Array
    log_filtered_probs: jax.Array
    log_predicted_probs: jax.Array

    @property
    def filtered_probs(self) -> jax.Array:
        """``[T, K]`` filtered probabilities; each row sums to 1."""
        return jnp.exp(self.log_filtered_probs)

    @property
    def predicted_probs(self) -> jax.Array:
        """``[T, K]`` predicted probabilities."""
        return jnp.exp(self.log_predicted_probs)


class HMMSmootherResult(NamedTuple):
    """Output of `hmm_smoother`.

    Attributes:
        marginal_log_likelihood: scalar ``log p(data_{0:T-1})``.
        log_filtered_probs: ``[T, K]`` ``log p(q_t | data_{0:t})``.
        log_smoothed_probs: ``[T, K]`` ``log p(q_t | data_{0:T-1})``.
    """

    marginal_log_likelihood: jax.Array
    log_filtered_probs: jax.Array
    log_smoothed_probs: jax.Array

    @property
    def smoothed_probs(self) -> jax.Array:
        """``[T, K]`` smoothed probabilities."""
        return jnp.exp(self.log_smoothed_probs)


class ViterbiResult(NamedTuple):
    """Output of `hmm_viterbi`.

    Attributes:
        path: ``[T]`` int32, the most probable mode path.
        log_joint_prob: scalar ``log p(path, data_{0:T-1})``.
    """

    path: jax.Array
    log_joint_prob: jax.Array


class HMMOnlineState(NamedTuple):
    """State of the streaming filter after the latest step.

    Attributes:
        log_filtered_probs: ``[K]`` ``log p(q_t | data_{0:t})``.
        marginal_log_likelihood: scalar ``log p(data_{0:t})``.
    """

    log_filtered_probs: jax.Array
    marginal_log_likelihood: jax.Array

    @property
    def filtered_probs(self) -> jax.Array:
        """``[K]`` filtered probabilities."""
        return jnp.exp(self.log_filtered_probs)


def logsumexp(values: jax.Array, axis: int = -1) -> jax.Array:
    """``log sum exp`` over ``axis``; -inf (with zero gradient) where every entry is -inf."""
    top = jnp.max(values, axis=axis, keepdims=True)
    top = jax.lax.stop_gradient(jnp.where(jnp.isfinite(top), top, 0.0))
    total = jnp.sum(jnp.exp(values - top), axis=axis)
    positive = total > 0
    return jnp.where(positive, jnp.log(jnp.where(positive, total, 1.0)) + jnp.squeeze(top, axis),
                     -jnp.inf)


def _normalise(log_weights: jax.Array) -> tuple[jax.Array, jax.Array]:
    """``(log_weights - log_norm, log_norm)`` for ``log_weights [K]``.

    The maximum is subtracted before the small ``log sum exp`` remainder, so the normalised values
    keep float32 resolution when the weights are large (``w - (top + r)`` would round at ``top``).
    """
    top = jnp.max(log_weights)
    top = jax.lax.stop_gradient(jnp.where(jnp.isfinite(top), top, 0.0))
    shifted = log_weights - top
    total = jnp.sum(jnp.exp(shifted))
    positive = total > 0
    remainder = jnp.where(positive, jnp.log(jnp.where(positive, total, 1.0)), -jnp.inf)
    safe_remainder = jnp.where(positive, remainder, 0.0)
    return shifted - safe_remainder, top + remainder


def _condition(log_predicted: jax.Array, log_likelihood: jax.Array):
    """Normalised ``log p(q_t | data_{0:t}) [K]`` and the log normaliser, from ``[K]`` inputs."""
    return _normalise(log_predicted + log_likelihood)


def _predict(log_filtered: jax.Array, log_transition_matrix: jax.Array) -> jax.Array:
    """``log sum_i p(i) A[i, j]`` for ``log_filtered [K]`` and ``log_transition_matrix [K, K]``."""
    return logsumexp(log_filtered[:, None] + log_transition_matrix, axis=0)


@jax.jit
def _hmm_filter(log_initial_probs, log_transition_matrices, log_likelihoods) -> HMMFilterResult:
    num_steps = log_likelihoods.shape[0]
    if num_steps == 1:
        log_filtered, log_norm = _condition(log_initial_probs, log_likelihoods[0])
        return HMMFilterResult(log_norm, log_filtered[None], log_initial_probs[None])

    def step(carry, inputs):
        log_predicted, total = carry
        t, log_likelihood = inputs
        log_filtered, log_norm = _condition(log_predicted, log_likelihood)
        # The last step's prediction is never used; it reuses the last matrix to stay in bounds.
        log_transition = log_transition_matrices[jnp.minimum(t, num_steps - 2)]
        carry = (_predict(log_filtered, log_transition), total + log_norm)
        return carry, (log_filtered, log_predicted)

    zero = jnp.zeros((), log_likelihoods.dtype)
    (_, total), (filtered, predicted) = jax.lax.scan(
        step, (log_initial_probs, zero), (jnp.arange(num_steps), log_likelihoods))
    return HMMFilterResult(total, filtered, predicted)


@jax.jit
def _hmm_backward(log_transition_matrices, log_likelihoods) -> jax.Array:
    num_modes = log_likelihoods.shape[1]
    last = jnp.zeros((num_modes,), log_likelihoods.dtype)

    def step(log_beta_next, inputs):
        log_transition, log_likelihood_next = inputs
        log_beta = logsumexp(log_transition + (log_likelihood_next + log_beta_next)[None, :], axis=1)
        log_beta, _ = _normalise(log_beta)
        return log_beta, log_beta

    _, betas = jax.lax.scan(step, last, (log_transition_matrices, log_likelihoods[1:]),
                            reverse=True)
    return jnp.concatenate([betas, last[None]], axis=0)


@jax.jit
def _hmm_smoother(log_initial_probs, log_transition_matrices, log_likelihoods):
    filtered = _hmm_filter(log_initial_probs, log_transition_matrices, log_likelihoods)
    betas = _hmm_backward(log_transition_matrices, log_likelihoods)
    log_filtered = filtered.log_filtered_probs
    smoothed, _ = jax.vmap(_normalise)(log_filtered + betas)
    return HMMSmootherResult(filtered.marginal_log_likelihood, log_filtered, smoothed)


@jax.jit
def _hmm_viterbi(log_initial_probs, log_transition_matrices, log_likelihoods) -> ViterbiResult:
    # Scores are kept relative to their maximum (with the offset summed apart) so that float32
    # keeps its resolution over long sequences.
    score_0 = log_initial_probs + log_likelihoods[0]
    top_0 = jnp.max(score_0)

    def forward(carry, inputs):
        score, offset = carry
        log_transition, log_likelihood = inputs
        candidates = score[:, None] + log_transition
        best_previous = jnp.argmax(candidates, axis=0)
        new_score = jnp.max(candidates, axis=0) + log_likelihood
        top = jnp.max(new_score)
        return (new_score - top, offset + top), best_previous

    (score, offset), pointers = jax.lax.scan(
        forward, (score_0 - top_0, top_0), (log_transition_matrices, log_likelihoods[1:]))
    last = jnp.argmax(score).astype(jnp.int32)

    def backward(state, best_previous):
        previous = best_previous[state].astype(jnp.int32)
        return previous, previous

    _, earlier = jax.lax.scan(backward, last, pointers, reverse=True)
    path = jnp.concatenate([earlier, last[None]])
    return ViterbiResult(path, offset + score[last])


@jax.jit
def _hmm_sample(key, log_initial_probs, log_transition_matrices, log_likelihoods):
    filtered = _hmm_filter(log_initial_probs, log_transition_matrices, log_likelihoods)
    log_filtered = filtered.log_filtered_probs
    num_steps = log_likelihoods.shape[0]
    keys = jax.random.split(key, num_steps)
    last = jax.random.categorical(keys[-1], log_filtered[-1]).astype(jnp.int32)

    def step(next_state, inputs):
        step_key, log_filtered_t, log_transition = inputs
        state = jax.random.categorical(step_key, log_filtered_t + log_transition[:, next_state])
        state = state.astype(jnp.int32)
        return state, state

    _, earlier = jax.lax.scan(step, last, (keys[:-1], log_filtered[:-1], log_transition_matrices),
                              reverse=True)
    return jnp.concatenate([earlier, last[None]])


@jax.jit
def _online_start(log_initial_probs, log_likelihood) -> HMMOnlineState:
    return HMMOnlineState(*_condition(log_initial_probs, log_likelihood))


@jax.jit
def _online_step(state: HMMOnlineState, log_transition_matrix, log_likelihood) -> HMMOnlineState:
    log_predicted = _predict(state.log_filtered_probs, log_transition_matrix)
    log_filtered, log_norm = _condition(log_predicted, log_likelihood)
    return HMMOnlineState(log_filtered, state.marginal_log_likelihood + log_norm)


def _validate(log_initial_probs, log_transition_matrices, log_likelihoods):
    """Check shapes and values; returns the arrays with ``[T-1, K, K]`` transitions and one dtype."""
    log_lik = v.as_float_array("log_likelihoods", log_likelihoods, ndim=2)
    num_steps, num_modes = log_lik.shape
    if num_steps < 1 or num_modes < 1:
        raise ValueError(f"log_likelihoods: expected shape [T, K] with T, K >= 1, got "
                         f"{list(log_lik.shape)}")
    log_init = v.as_float_array("log_initial_probs", log_initial_probs, ndim=1)
    v.check_shape("log_initial_probs", log_init, (num_modes,))
    log_trans = v.as_float_array("log_transition_matrices", log_transition_matrices, ndim=(2, 3))
    if log_trans.ndim == 2:
        v.check_shape("log_transition_matrices", log_trans, (num_modes, num_modes))
        log_trans = jnp.broadcast_to(log_trans, (num_steps - 1, num_modes, num_modes))
    else:
        v.check_shape("log_transition_matrices", log_trans, (num_steps - 1, num_modes, num_modes))
    if not v.is_traced(log_lik):
        check = jnp.asarray(log_lik)
        if bool(jnp.any(jnp.isnan(check) | (check == jnp.inf))):
            raise ValueError("log_likelihoods: expected finite values or -inf, got NaN or +inf")
    v.check_log_probabilities("log_initial_probs", log_init)
    v.check_log_probabilities("log_transition_matrices", log_trans)
    dtype = jnp.result_type(log_init, log_trans, log_lik)
    return log_init.astype(dtype), log_trans.astype(dtype), log_lik.astype(dtype)


def hmm_filter(log_initial_probs, log_transition_matrices, log_likelihoods) -> HMMFilterResult:
    """Forward filter: normalised ``log p(q_t | data_{0:t})`` and the marginal log-likelihood.

    Args:
        log_initial_probs: ``[K]``.
        log_transition_matrices: ``[T-1, K, K]`` or ``[K, K]``, rows indexed by the mode at ``t``.
        log_likelihoods: ``[T, K]``.

    Returns:
        `HMMFilterResult`; its ``marginal_log_likelihood`` is differentiable in all inputs.
    """
    return _hmm_filter(*_validate(log_initial_probs, log_transition_matrices, log_likelihoods))


def hmm_backward(log_transition_matrices, log_likelihoods) -> jax.Array:
    """Backward pass: ``[T, K]`` ``log p(data_{t+1:T-1} | q_t)``, each step shifted to logsumexp 0.

    The last row is 0. Arguments as in `hmm_filter`.
    """
    num_modes = jnp.shape(log_likelihoods)[-1] if jnp.ndim(log_likelihoods) == 2 else 1
    uniform = jnp.full((num_modes,), -jnp.log(num_modes))  # only so that _validate checks the other two
    _, log_trans, log_lik = _validate(uniform, log_transition_matrices, log_likelihoods)
    return _hmm_backward(log_trans, log_lik)


def hmm_smoother(log_initial_probs, log_transition_matrices, log_likelihoods) -> HMMSmootherResult:
    """Forward-backward smoother: ``log p(q_t | data_{0:T-1})``. Arguments as in `hmm_filter`."""
    return _hmm_smoother(*_validate(log_initial_probs, log_transition_matrices, log_likelihoods))


def hmm_viterbi(log_initial_probs, log_transition_matrices, log_likelihoods) -> ViterbiResult:
    """Most probable mode path and its log joint probability. Arguments as in `hmm_filter`.

    Ties go to the lowest mode index.
    """
    return _hmm_viterbi(*_validate(log_initial_probs, log_transition_matrices, log_likelihoods))


def hmm_sample(key: jax.Array, log_initial_probs, log_transition_matrices,
               log_likelihoods) -> jax.Array:
    """One mode path ``[T]`` (int32) drawn from ``p(q_{0:T-1} | data)`` by forward filtering,
    backward sampling.

    With ``log_likelihoods`` all 0 this samples the prior Markov chain. Draw several paths with
    ``jax.vmap`` over ``jax.random.split(key, n)``.
    """
    arrays = _validate(log_initial_probs, log_transition_matrices, log_likelihoods)
    return _hmm_sample(key, *arrays)


def hmm_online_start(log_initial_probs, log_likelihood) -> HMMOnlineState:
    """Start the streaming filter with the first step's ``log_likelihood [K]``."""
    log_init = v.as_float_array("log_initial_probs", log_initial_probs, ndim=1)
    log_lik = v.as_float_array("log_likelihood", log_likelihood, ndim=1)
    v.check_shape("log_likelihood", log_lik, log_init.shape)
    v.check_log_probabilities("log_initial_probs", log_init)
    dtype = jnp.result_type(log_init, log_lik)
    return _online_start(log_init.astype(dtype), log_lik.astype(dtype))


def hmm_online_step(state: HMMOnlineState, log_transition_matrix,
                    log_likelihood) -> HMMOnlineState:
    """Advance the streaming filter by one step.

    Args:
        state: `HMMOnlineState` of the previous step.
        log_transition_matrix: ``[K, K]`` from the previous step's mode (rows) to this one's.
        log_likelihood: ``[K]`` for this step.

    Returns:
        The new `HMMOnlineState`; the same numbers `hmm_filter` gives for this step.
    """
    if not isinstance(state, HMMOnlineState):
        raise TypeError(f"state: expected an HMMOnlineState, got {type(state).__name__}")
    num_modes = state.log_filtered_probs.shape[-1]
    log_trans = v.as_float_array("log_transition_matrix", log_transition_matrix, ndim=2)
    v.check_shape("log_transition_matrix", log_trans, (num_modes, num_modes))
    log_lik = v.as_float_array("log_likelihood", log_likelihood, ndim=1)
    v.check_shape("log_likelihood", log_lik, (num_modes,))
    v.check_log_probabilities("log_transition_matrix", log_trans)
    dtype = state.log_filtered_probs.dtype
    return _online_step(state, log_trans.astype(dtype), log_lik.astype(dtype))
