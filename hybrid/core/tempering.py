"""A likelihood temperature for the posterior, from the autocorrelation of the training residuals.

The mode dynamics score each step's motion residual as independent Gaussian noise. Where successive residuals
are correlated, the posterior counts the same evidence many times over. For an AR(1) series with lag-1
autocorrelation ``rho``, the variance of a mean of ``n`` steps is that of ``n (1 - rho) / (1 + rho)`` independent
ones, so each step carries ``(1 - rho) / (1 + rho)`` of an independent step's information. The temperature that
weighs it so is ``(1 + rho) / (1 - rho)``. ``residual_temperature`` estimates ``rho`` from the standardised
residuals of the training episodes under their labelled modes (or, for a model fitted without labels, under its
most probable mode path), so nothing of the test data is used. ``HybridModel.fit`` stores the estimate in
``model.likelihood_temperature``, which ``posterior`` and ``stream`` use unless told otherwise.

The switching emission (`hybrid.core.switching_emission`) needs no temperature: its innovations are white when
its noise model is right. ``innovation_temperature`` measures the same quantity on its whitened Kalman
innovations, as a check of the fit: near 1 the posterior counts each step's evidence once.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from hybrid.core.batching import episode_chunk, map_episodes
from hybrid.core.joint import episode_switching_inputs, road_apart, step_modes_as_frames
from hybrid.core.mode_dynamics import mode_step
from hybrid.core.switching_emission import path_kalman


def ar1_temperature(residuals, weights=None) -> float:
    """``(1 + rho) / (1 - rho)``, at least 1, for the pooled lag-1 autocorrelation ``rho`` of residual series.

    Args:
        residuals: ``[E, T, O]`` (or ``[T, O]``) standardised residuals, series along ``T``, one per episode and
            component.
        weights: ``[E, T]`` 1 for the steps that count, 0 for padding (default all 1). A pair of successive steps
            counts when both do.

    ``rho = sum r_t r_{t+1} / sum (r_t^2 + r_{t+1}^2) / 2`` over all counted pairs of every series, clipped to
    [0, 1) (the residuals are taken as zero-mean, which standardised residuals of a fitted model are).
    """
    r = np.asarray(residuals, np.float64)
    if r.ndim == 2:
        r = r[None]
    if r.ndim != 3 or r.shape[1] < 2:
        raise ValueError(f"residuals must have shape [E, T, O] with T >= 2, got {list(np.shape(residuals))}")
    w = np.ones(r.shape[:2]) if weights is None else np.asarray(weights, np.float64).reshape(r.shape[:2])
    pair = (w[:, :-1] * w[:, 1:])[..., None]
    lagged = np.sum(pair * r[:, :-1] * r[:, 1:])
    power = 0.5 * np.sum(pair * (r[:, :-1] ** 2 + r[:, 1:] ** 2))
    if not np.isfinite(power) or power <= 0.0:
        raise ValueError("residuals hold no pair of counted, finite, non-zero successive steps")
    rho = float(np.clip(lagged / power, 0.0, 1.0 - 1e-6))
    return (1.0 + rho) / (1.0 - rho)


@jax.jit(static_argnames=("dt", "chunking"))
def _standardised_residuals(params, vehicle, episode, step_modes, base_modes, observed, road, dt, chunking):
    dynamics = params.dynamics

    def one(e, q):
        contexts = jax.tree_util.tree_map(lambda a: a[:-1], e.contexts)

        def step(x, c, base):
            return mode_step(base, x, c, dynamics, vehicle, road, dt)

        mean = jax.vmap(step)(e.states[:-1], contexts, base_modes[q])
        std = jnp.exp(dynamics.log_noise_std[q])
        return (e.states[1:][:, observed] - mean[:, observed]) / std

    return map_episodes(lambda pair: one(*pair), (episode, step_modes), *chunking)


def _step_modes(model, episodes, modes):
    """``[E, T - 1]`` checked step modes: ``modes``, or the episodes' labels without their last frame."""
    labels = np.asarray(episodes.labels)
    if labels.ndim != 2:
        raise ValueError(f"episodes must be a batch with a leading axis (labels [E, T]), got labels of shape "
                         f"{list(labels.shape)}")
    n_modes = model.graph.n_modes
    if modes is None:
        modes, name = labels[:, :-1], "episodes' labels"
    else:
        modes, name = np.asarray(modes), "modes"
        if modes.shape != (labels.shape[0], labels.shape[1] - 1):
            raise ValueError(f"modes must have shape [E={labels.shape[0]}, T - 1={labels.shape[1] - 1}], got "
                             f"{list(modes.shape)}")
    if modes.min() < 0 or modes.max() >= n_modes:
        raise ValueError(f"the {name} must lie in 0..{n_modes - 1} at every step, got {modes.min()} to "
                         f"{modes.max()}")
    return jnp.asarray(modes, jnp.int32)


@jax.jit(static_argnames=("config", "chunking"))
def _whitened_innovations(params, normaliser, episodes, step_modes, road, *, config, chunking):
    config = config._replace(road=road)

    def one(e, q):
        inputs = episode_switching_inputs(params, config, normaliser, e)
        return path_kalman(inputs, step_modes_as_frames(q)).innovations[1:]

    return map_episodes(lambda pair: one(*pair), (episodes, step_modes), *chunking)


def innovation_temperature(model, episodes, modes=None) -> float:
    """``(1 + rho) / (1 - rho)`` of the lag-1 autocorrelation of a switching-emission ``model``'s whitened Kalman
    innovations on ``episodes`` along the modes that drove each step (``modes [E, T - 1]``, default the labels, as
    for `residual_temperature`): 1 when successive innovations are uncorrelated, as the model says they are."""
    step_modes = _step_modes(model, episodes, modes)
    config, road = road_apart(model.config)
    white = _whitened_innovations(model.params, model.normaliser, episodes, step_modes, road, config=config,
                                  chunking=episode_chunk(episodes))
    return ar1_temperature(white, episodes.weights)


def residual_temperature(model, episodes, modes=None) -> float:
    """The likelihood temperature ``(1 + rho) / (1 - rho)`` of ``model`` (a fitted ``HybridModel``) on
    ``episodes`` (a batch from ``model.episodes``, normally its training episodes), from the lag-1 autocorrelation
    of the residuals under the modes that drove each step (module docstring).

    Args:
        modes: ``[E, T - 1]`` the mode of each step ``x_k -> x_{k+1}``; default the episodes' labels (without their
            last frame). Episodes made without labels carry KEEP at every frame: pass ``modes`` for them (e.g. the
            model's Viterbi path), or the answer is meaningless.
    """
    modes = _step_modes(model, episodes, modes)
    cfg = model.config
    residuals = _standardised_residuals(model.params, model.vehicle, episodes, modes,
                                        jnp.asarray(cfg.graph.base_modes), jnp.asarray(cfg.observed), road=cfg.road,
                                        dt=cfg.dt, chunking=episode_chunk(episodes))
    return ar1_temperature(residuals, episodes.weights)
