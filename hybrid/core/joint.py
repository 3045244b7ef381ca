"""The joint hybrid model as pure functions: parameters, per-episode terms, the two fitting objectives.

For an episode of ``T`` frames (ego states ``x_0..x_{T-1}``, raw features ``z_k``, traffic contexts), the mode
``q_k`` drives the step ``x_k -> x_{k+1}`` (k = 0..T-2) and the guard at ``z_k`` draws ``q_{k+1}``:

    log p(x, q) = log pi(q_0) + sum_k log P(q_{k+1} | q_k, z_k) + sum_k log p(x_{k+1} | x_k, q_k).

Supervised: labels known, maximise that sum. Latent: sum the modes out with the forward filter
(``estimation.hmm_filter``). Optional label noise: an observed label ``l_k`` is the true mode through a
confusion matrix, ``log p(l_k | q_k)`` added to the step's likelihood.

Two emissions (``HybridConfig.emission``) give ``p(x | q)``: ``"one_step"`` scores each step on the observed state
as independent noise (`hybrid.core.mode_dynamics`, the terms above); ``"switching"`` treats the lateral motion
as a latent linear-Gaussian state seen through noise (`hybrid.core.switching_emission`), so the motion term
becomes the Kalman filter's likelihood along the labelled path (supervised) or the IMM filter's with the modes
summed out (latent).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from dynamics.controllers import ControllerParams, DrivingContext
from dynamics.params import VehicleParams
from dynamics.road import Road
from dynamics.state import VX
from estimation import hmm_filter
from hybrid.core.durations import (
    DurationParams,
    expanded_graph,
    expanded_log_initial,
    expanded_log_likelihoods,
    expanded_log_transitions,
    init_duration_params,
    label_log_mask,
)
from hybrid.core.features import FeatureSpec, Normaliser
from hybrid.core.guards import (
    GuardParams,
    init_guard,
    low_speed_gated,
    rescaled_log_transitions,
    transition_log_matrices,
)
from hybrid.core.lateral_motion import LateralMotionParams
from hybrid.core.mode_dynamics import (
    ModeDynamicsParams,
    default_mode_dynamics,
    labelled_transition_log_likelihoods,
    transition_log_likelihoods,
)
from hybrid.core.modes import ModeGraph
from hybrid.core.switching_emission import (
    SwitchingInputs,
    default_log_motion,
    path_kalman,
    path_kalman_batch,
    switching_filter,
    switching_filter_batch,
    switching_inputs,
)

ONE_STEP = "one_step"
SWITCHING = "switching"
EMISSIONS = (ONE_STEP, SWITCHING)


class HybridParams(NamedTuple):
    """Everything a fit learns (a pytree).

    Attributes:
        guard: transition guard.
        dynamics: mode dynamics theta_q, Sigma_q.
        initial_logits: ``[K]`` unnormalised log initial mode probabilities.
        label_logits: ``[K, K]`` unnormalised log confusion ``p(label | mode)`` (used by the label-noise model).
        log_motion: logarithms of the ``K`` modes' continuous-time `LateralMotionParams` (the switching
            emission's; ``dynamics.controls.prepare_offset`` places PREPARE's target for both emissions).
        durations: the phase chain's advance rates and early-exit factors (``hybrid.core.durations``; used with
            ``HybridConfig.duration_phases > 1``).
    """

    guard: GuardParams
    dynamics: ModeDynamicsParams
    initial_logits: jnp.ndarray
    label_logits: jnp.ndarray
    log_motion: LateralMotionParams
    durations: DurationParams


class HybridConfig(NamedTuple):
    """What a fit does not learn: structure and fixed physics (hashable, static under jit).

    Attributes:
        graph: modes and allowed transitions.
        spec: feature configuration.
        road: the road.
        dt: sample time of the episodes [s].
        observed: ego state components the one-step dynamics likelihood uses.
        emission: ``"one_step"`` or ``"switching"`` (module docstring).
        guard_dt: the time step [s] the guard's per-step transition probabilities are of, where it differs from
            ``dt`` (a switching model fitted at one rate and applied at another); None: ``dt``. The guard's
            matrices are then carried to ``dt`` by ``guard_step_log_probs``.
        min_change_speed: ego speed [m/s] below which the model knows no lateral intent (``guard_transitions``:
            no PREPARE or CHANGE starts, one under way ends); None: no such gate (models fitted before it).
    """

    graph: ModeGraph
    spec: FeatureSpec
    road: Road
    dt: float
    observed: tuple
    emission: str = ONE_STEP
    guard_dt: float | None = None
    min_change_speed: float | None = None
    duration_phases: int = 1

    def __hash__(self):
        return hash(
            (
                self.graph.names,
                self.graph.allowed.tobytes(),
                self.graph.base_modes,
                self.spec,
                self.road,
                self.dt,
                self.observed,
                self.emission,
                self.guard_dt,
                self.min_change_speed,
                self.duration_phases,
            )
        )

    def __eq__(self, other):
        return isinstance(other, HybridConfig) and hash(self) == hash(other)


def road_apart(config: HybridConfig) -> tuple[HybridConfig, Road]:
    """``(config without its road, the road)``: compiled programs take the road as an argument (a pytree whose lane
    width is traced) and the rest of the config as static, so roads with the same lane count share one program;
    inside, ``config._replace(road=road)`` puts it back."""
    return config._replace(road=None), config.road


def init_hybrid_params(config: HybridConfig, controls: ControllerParams) -> HybridParams:
    """Starting parameters: a guard that favours staying (``init_guard``), the typical mode dynamics around
    ``controls`` (``default_mode_dynamics``), uniform initial modes, labels that are right with odds ``e^3`` to 1.
    Every leaf is an array of the default float type, so that model files round-trip exactly."""
    k, f = config.graph.n_modes, config.spec.size
    params = HybridParams(
        guard=init_guard(config.graph.allowed, f),
        dynamics=default_mode_dynamics(controls, k, config.observed),
        initial_logits=jnp.zeros(k),
        label_logits=jnp.asarray(np.where(np.eye(k, dtype=bool), 3.0, 0.0), dtype=jnp.float32),
        log_motion=default_log_motion(config.graph.base_modes),
        durations=init_duration_params(k),
    )
    return jax.tree_util.tree_map(lambda a: jnp.asarray(a, dtype=jnp.result_type(float)), params)


class Episode(NamedTuple):
    """One episode's arrays (batch episodes of equal length with a leading axis).

    Attributes:
        states: ``[T, 8]`` ego states.
        features: ``[T, F]`` raw (unnormalised) features.
        contexts: ``DrivingContext`` with ``[T]`` fields.
        labels: ``[T]`` int modes (true or human labels); ignored by the latent objective without label noise.
        weights: ``[T - 1]`` 1 for steps that count, 0 for padding.
    """

    states: jnp.ndarray
    features: jnp.ndarray
    contexts: DrivingContext
    labels: jnp.ndarray
    weights: jnp.ndarray


def episode_terms(
    params: HybridParams,
    config: HybridConfig,
    vehicle: VehicleParams,
    normaliser: Normaliser,
    episode: Episode,
):
    """``(log_initial [K], log_transitions [T-2, S, S], log_likelihoods [T-1, K])`` of one episode: ``S = K`` modes,
    or with ``config.duration_phases = m > 1`` the ``K m`` expanded states (``model_transitions``)."""
    log_trans = model_transitions(params, config, normaliser(episode.features[:-2]), episode.states[:-2])
    log_lik = transition_log_likelihoods(
        episode.states,
        episode.contexts,
        params.dynamics,
        vehicle,
        config.road,
        config.graph.base_modes,
        config.observed,
        config.dt,
    )
    log_lik = log_lik * episode.weights[:, None]
    return jax.nn.log_softmax(params.initial_logits), log_trans, log_lik


def phase_terms(config: HybridConfig, log_init, log_lik):
    """``(log_initial [K m], log_likelihoods [..., K m])`` over the expanded states of ``config.duration_phases``
    phases per mode (``hybrid.core.durations``) from the modes' ``[K]`` and ``[..., K]``; as they are at one
    phase. (The transitions come expanded from ``model_transitions``.)"""
    m = config.duration_phases
    if m == 1:
        return log_init, log_lik
    return expanded_log_initial(log_init, m), expanded_log_likelihoods(log_lik, m)


def model_transitions(params: HybridParams, config: HybridConfig, z, states):
    """Log transition matrices ``[..., S, S]`` over the model's states at normalised features ``z [..., F]`` and
    ego states ``states [..., 8]``: the modes' (``guard_transitions``, ``S = K``), or with ``m =
    config.duration_phases > 1`` the phase chain's over ``S = K m`` expanded states, built from the ungated guard
    and then gated below ``config.min_change_speed`` on the expanded states, so that a slow car leaves every phase
    of PREPARE and CHANGE for KEEP's first phase (the chain's inner phases would otherwise hold it)."""
    m = config.duration_phases
    if m == 1:
        return guard_transitions(params.guard, config, z, states)
    log_p = guard_transitions(params.guard, config._replace(min_change_speed=None), z, states)
    expanded = expanded_log_transitions(log_p, params.durations, config.dt, m)
    if config.min_change_speed is None:
        return expanded
    allowed, base_modes = expanded_graph(config.graph.allowed, config.graph.base_modes, m)
    return low_speed_gated(expanded, jnp.asarray(states)[..., VX], allowed, base_modes, config.min_change_speed)


def guard_step_log_probs(config: HybridConfig, log_p):
    """The guard's log transition matrices ``[..., K, K]`` for a step of ``config.dt``: as they are, or, when the
    guard was fitted at another step (``config.guard_dt``), carried to ``dt`` with each mode's hazards held
    (``hybrid.core.guards.rescaled_log_transitions``)."""
    if config.guard_dt is None or config.guard_dt == config.dt:
        return log_p
    return rescaled_log_transitions(log_p, config.dt / config.guard_dt)


def guard_transitions(guard: GuardParams, config: HybridConfig, z, states):
    """The model's log transition matrices ``[..., K, K]`` at normalised features ``z [..., F]`` and ego states
    ``states [..., 8]`` of the same frames: the guard's (``transition_log_matrices``), carried to ``config.dt``
    (``guard_step_log_probs``), and shut below ``config.min_change_speed`` of the ego's longitudinal speed
    (``hybrid.core.guards.low_speed_gated``). Every path from features to transitions (fits, posteriors,
    streams, sampling) goes through here."""
    allowed = config.graph.allowed
    z = jnp.asarray(z)
    log_p = transition_log_matrices(guard, z.reshape(-1, z.shape[-1]), allowed)
    log_p = guard_step_log_probs(config, log_p.reshape(z.shape[:-1] + log_p.shape[-2:]))
    if config.min_change_speed is None:
        return log_p
    return low_speed_gated(log_p, jnp.asarray(states)[..., VX], allowed, config.graph.base_modes,
                           config.min_change_speed)


def episode_switching_inputs(params: HybridParams, config: HybridConfig, normaliser,
                             episode: Episode) -> SwitchingInputs:
    """The switching emission's filter inputs of one episode (`hybrid.core.switching_emission`)."""
    log_guard = guard_transitions(params.guard, config, normaliser(episode.features[:-2]), episode.states[:-2])
    return switching_inputs(jax.nn.log_softmax(params.initial_logits), log_guard, params.log_motion,
                            params.dynamics, episode.states, episode.contexts, episode.weights, config.road,
                            config.graph.base_modes, config.dt)


def step_modes_as_frames(step_modes):
    """``[T]`` frame modes of the switching filters (frame ``t`` carries the mode of step ``t - 1 -> t``; frame 0
    repeats the first) from ``[T - 1]`` step modes."""
    return jnp.concatenate([step_modes[:1], step_modes])


def supervised_log_likelihood(params: HybridParams, config: HybridConfig, vehicle, normaliser, episode: Episode):
    """``(total, n_steps)``: labelled log-likelihood of one episode and the number of weighted steps."""
    labels = episode.labels[:-1]
    if config.emission == SWITCHING:
        inputs = episode_switching_inputs(params, config, normaliser, episode)
        log_init = inputs.log_transition_matrices[0, 0]
        log_trans = inputs.log_transition_matrices[1:]
        emission = path_kalman(inputs, step_modes_as_frames(labels)).log_likelihood
    else:
        log_init = jax.nn.log_softmax(params.initial_logits)
        log_trans = model_transitions(params, config, normaliser(episode.features[:-2]), episode.states[:-2])
        along = episode.weights * labelled_transition_log_likelihoods(
            episode.states, episode.contexts, params.dynamics, vehicle, config.road, config.graph.base_modes,
            config.observed, config.dt, labels)
        if config.duration_phases > 1:
            # at a weighted step the labels shut every other mode's phases, so each mode may carry the labelled one's
            log_lik = jnp.broadcast_to(along[:, None], (along.shape[0], config.graph.n_modes))
            return _labelled_phase_log_likelihood(params, config, episode, log_init, log_trans, log_lik)
        emission = jnp.sum(along)
    return _labelled_path_log_prob(log_init, log_trans, labels, episode.weights) + emission, jnp.sum(episode.weights)


def _labelled_path_log_prob(log_init, log_trans, step_labels, weights):
    """``log p(labels)`` of one episode's ``[T - 1]`` step labels under the initial distribution and the guard's
    transitions (a step of weight 0 adds no transition)."""
    steps = jnp.arange(step_labels.shape[0])
    trans = log_trans[steps[:-1], step_labels[:-1], step_labels[1:]]
    return log_init[step_labels[0]] + jnp.sum(jnp.where(weights[1:] > 0, trans, 0.0))


def batch_switching_inputs(params: HybridParams, config: HybridConfig, normaliser, episodes: Episode):
    """`episode_switching_inputs` of a batch of episodes (every leaf with a leading ``[E]``)."""
    return jax.vmap(lambda e: episode_switching_inputs(params, config, normaliser, e))(episodes)


def supervised_log_likelihood_batch(params: HybridParams, config: HybridConfig, vehicle, normaliser,
                                    episodes: Episode):
    """`supervised_log_likelihood` of a batch of episodes: ``(totals [E], n_steps [E])``. The switching emission's
    Kalman filters along the labels run as one batch-minor scan (`estimation.imm_batch.mode_path_kalman_batch`);
    take a few dozen episodes at a time (`hybrid.core.batching.map_chunks`)."""
    if config.emission != SWITCHING:
        return jax.vmap(lambda e: supervised_log_likelihood(params, config, vehicle, normaliser, e))(episodes)
    inputs = batch_switching_inputs(params, config, normaliser, episodes)
    step_labels = episodes.labels[:, :-1]
    emission = path_kalman_batch(inputs, jax.vmap(step_modes_as_frames)(step_labels)).log_likelihood
    path = jax.vmap(lambda m, labels, w: _labelled_path_log_prob(m[0, 0], m[1:], labels, w))(
        inputs.log_transition_matrices, step_labels, episodes.weights)
    return path + emission, jnp.sum(episodes.weights, axis=1)


def _labelled_phase_log_likelihood(params, config, episode, log_init, log_trans, log_lik):
    """``(total, n_steps)``: the labelled log-likelihood with phases, every phase path that agrees with the labels
    summed out (a forward pass over the expanded states, the other modes' states shut at every weighted step; a
    step of weight 0 constrains nothing)."""
    k = config.graph.n_modes
    mask = label_log_mask(episode.labels[:-1], k, config.duration_phases, log_lik.dtype)
    mask = jnp.where(episode.weights[:, None] > 0, mask, 0.0)
    log_init, log_lik = phase_terms(config, log_init, log_lik)
    return hmm_filter(log_init, log_trans, log_lik + mask).marginal_log_likelihood, jnp.sum(episode.weights)


def label_log_likelihoods(params: HybridParams, labels):
    """``[T, K]`` log p(observed label | true mode) under the confusion model."""
    log_confusion = jax.nn.log_softmax(params.label_logits, axis=1)
    return log_confusion[:, labels].T


def marginal_log_likelihood(
    params: HybridParams,
    config: HybridConfig,
    vehicle,
    normaliser,
    episode: Episode,
    label_noise: bool = False,
):
    """``(log p(x | z), n_steps)`` with the modes summed out (and, with ``label_noise``, the labels observed)."""
    if config.emission == SWITCHING:
        inputs = episode_switching_inputs(params, config, normaliser, episode)
        evidence = _label_evidence(params, episode) if label_noise else None
        return switching_filter(inputs, evidence).log_likelihood, jnp.sum(episode.weights)
    log_init, log_trans, log_lik = episode_terms(params, config, vehicle, normaliser, episode)
    if label_noise:
        log_lik = log_lik + label_log_likelihoods(params, episode.labels[:-1]) * episode.weights[:, None]
    log_init, log_lik = phase_terms(config, log_init, log_lik)
    return hmm_filter(log_init, log_trans, log_lik).marginal_log_likelihood, jnp.sum(episode.weights)


def _label_evidence(params: HybridParams, episode: Episode):
    """``[T, K]`` the switching filters' mode evidence of the labels under the confusion model (frame 0 none)."""
    steps = label_log_likelihoods(params, episode.labels[:-1]) * episode.weights[:, None]
    return jnp.concatenate([jnp.zeros_like(steps[:1]), steps], axis=0)


def marginal_log_likelihood_batch(params: HybridParams, config: HybridConfig, vehicle, normaliser,
                                  episodes: Episode, label_noise: bool = False):
    """`marginal_log_likelihood` of a batch of episodes: ``(totals [E], n_steps [E])``; the switching emission
    filters the batch in one `estimation.imm_batch` filter (take a few dozen episodes at a time)."""
    if config.emission != SWITCHING:
        return jax.vmap(lambda e: marginal_log_likelihood(params, config, vehicle, normaliser, e, label_noise))(
            episodes)
    inputs = batch_switching_inputs(params, config, normaliser, episodes)
    evidence = jax.vmap(lambda e: _label_evidence(params, e))(episodes) if label_noise else None
    return switching_filter_batch(inputs, evidence).log_likelihood, jnp.sum(episodes.weights, axis=1)
