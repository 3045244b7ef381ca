"""Gradient fitting of the joint hybrid model with optax: minibatches, early stopping, a fit history."""

from __future__ import annotations

import functools
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from hybrid.core.batching import EPISODES_PER_DEVICE, PATH_EPISODES_PER_DEVICE, map_chunks
from hybrid.core.data_parallel import (
    episode_mesh,
    episode_sharding,
    mesh_size,
    pad_episodes,
    padding_count,
    place,
    replicated,
    take_episodes,
    to_local,
)
from hybrid.core.features import Normaliser
from hybrid.core.guards import weight_penalty
from hybrid.core.joint import (
    SWITCHING,
    Episode,
    HybridConfig,
    HybridParams,
    marginal_log_likelihood_batch,
    supervised_log_likelihood_batch,
)

SUPERVISED = "supervised"
LATENT = "latent"
OBJECTIVES = (SUPERVISED, LATENT)


class FitHistory(NamedTuple):
    """What happened during a fit.

    Attributes:
        step: iteration of each evaluation.
        train_loss: mean negative log-likelihood per step on the minibatch (penalty included).
        val_loss: the same on the validation episodes (NaN without them).
        best_step: iteration whose parameters were returned.
        stopped_early: True when validation stopped improving for ``patience`` evaluations.
        seconds: wall time of the fit.
    """

    step: list
    train_loss: list
    val_loss: list
    best_step: int
    stopped_early: bool
    seconds: float


def trainable_mask(
    params: HybridParams, learn_gains: bool = False, learn_idm: bool = False, learn_label_noise: bool = False
) -> HybridParams:
    """Boolean pytree: which leaves a fit updates (the LQR schedule and IDM are physics, fixed by default)."""
    mask = jax.tree_util.tree_map(lambda _: True, params)
    controls = mask.dynamics.controls
    controls = controls._replace(
        gains=jax.tree_util.tree_map(lambda _: learn_gains, controls.gains),
        idm=jax.tree_util.tree_map(lambda _: learn_idm, controls.idm),
    )
    return mask._replace(
        dynamics=mask.dynamics._replace(controls=controls),
        label_logits=learn_label_noise,
    )


def _project(params: HybridParams) -> HybridParams:
    """Keep physical parameters in range after a gradient step."""
    d = params.dynamics
    c = d.controls
    return params._replace(
        log_motion=jax.tree_util.tree_map(lambda a: jnp.clip(a, -12.0, 4.0), params.log_motion),
        durations=params.durations._replace(
            log_advance_rate=jnp.clip(params.durations.log_advance_rate, np.log(0.05), np.log(200.0)),
            early_exit_logit=jnp.clip(params.durations.early_exit_logit, -12.0, 12.0),
        ),
        dynamics=d._replace(
            lateral_speed=jnp.maximum(d.lateral_speed, 1e-2),
            lateral_gain=jnp.maximum(d.lateral_gain, 1e-2),
            log_noise_std=jnp.clip(d.log_noise_std, -12.0, 3.0),
            controls=c._replace(
                desired_speed=jnp.maximum(c.desired_speed, 1.0),
                prepare_offset=jnp.clip(c.prepare_offset, 0.0, 1.5),
            ),
        )
    )


def objective_loss(
    params,
    batch: Episode,
    n_total_steps,
    vehicle,
    normaliser,
    config: HybridConfig,
    objective: str,
    label_noise: bool = False,
    l2: float = 0.0,
    l1: float = 0.0,
    chunking: tuple[int, int] | None = None,
):
    """Mean negative log-likelihood per step of a batch of episodes, plus the guard penalty per training step.
    The episodes are taken ``chunking = (chunk, blocks)`` at a time (`hybrid.core.batching.map_chunks`; None: all at
    once).

    An episode whose step weights are all 0 adds exactly nothing, not even its initial mode's term: that is how
    ``hybrid.core.data_parallel.pad_episodes`` pads a batch to a multiple of the device count."""

    def per_chunk(episodes):
        if objective == SUPERVISED:
            return supervised_log_likelihood_batch(params, config, vehicle, normaliser, episodes)
        return marginal_log_likelihood_batch(params, config, vehicle, normaliser, episodes, label_noise)

    logliks, steps = per_chunk(batch) if chunking is None else map_chunks(per_chunk, batch, *chunking)
    logliks = jnp.where(steps > 0, logliks, 0.0)  # an episode without a weighted step (padding) counts nothing
    penalty = weight_penalty(params.guard.weights, config.graph.allowed, l2, l1) / n_total_steps
    return -jnp.sum(logliks) / jnp.sum(steps) + penalty


def objective_chunking(config: HybridConfig, objective: str, n_devices: int = 1) -> tuple[int, int] | None:
    """``(chunk, blocks)``: the episodes `objective_loss` takes at a time over ``n_devices``, as measured fastest
    for the value and gradient on XLA:CPU: the switching emission's in chunks (`hybrid.core.batching`), the
    one-step emission's all at once (None; its value and gradient ran at 0.44 M steps/s on 444 episodes in one
    batch, 0.25 to 0.31 in chunks)."""
    if config.emission != SWITCHING:
        return None
    per_device = PATH_EPISODES_PER_DEVICE if objective == SUPERVISED else EPISODES_PER_DEVICE
    return per_device * n_devices, n_devices


def _check_objective(objective):
    if objective not in OBJECTIVES:
        raise ValueError(f"objective must be one of {OBJECTIVES}, got {objective!r}")


_STATIC = ("config", "objective", "label_noise", "l2", "l1", "chunking")


def _masked(tree, mask):
    return jax.tree_util.tree_map(lambda g, m: jnp.where(m, g, 0.0), tree, mask)


@jax.jit(static_argnames=(*_STATIC, "optimizer"))
def _update(
    params, opt_state, batch, n_total, vehicle, normaliser, mask, *, config, objective, label_noise, l2, l1, chunking,
    optimizer
):
    def loss(p):
        return objective_loss(p, batch, n_total, vehicle, normaliser, config, objective, label_noise, l2, l1, chunking)

    value, grads = jax.value_and_grad(loss)(params)
    updates, opt_state = optimizer.update(_masked(grads, mask), opt_state, params)
    return _project(optax.apply_updates(params, _masked(updates, mask))), opt_state, value


@jax.jit(static_argnames=_STATIC)
def _evaluate(params, batch, n_total, vehicle, normaliser, *, config, objective, label_noise, l2, l1, chunking):
    return objective_loss(params, batch, n_total, vehicle, normaliser, config, objective, label_noise, l2, l1, chunking)


@jax.jit(static_argnames=(*_STATIC, "n_iter"))
def _polish(params, train, n_total, vehicle, normaliser, mask, *, config, objective, label_noise, l2, l1, chunking,
            n_iter):
    """Full-batch L-BFGS on the trainable leaves; returns the parameters and the loss of each iteration.

    It minimises the loss of the parameters projected onto their ranges (`_project`), so that a parameter held at
    a bound (the measurement noise of exact states, say) is a flat direction to it rather than a step undone
    after every iteration; and each iteration starts from the value and gradient at which its zoom line search
    ended, so it costs that search's evaluations and no more."""

    def loss(p):
        return objective_loss(_project(p), train, n_total, vehicle, normaliser, config, objective, label_noise, l2,
                              l1, chunking)

    solver = optax.lbfgs()
    value_and_grad = optax.value_and_grad_from_state(loss)

    def body(carry, _):
        p, state = carry
        value, grad = value_and_grad(p, state=state)
        grad = _masked(grad, mask)
        updates, state = solver.update(grad, state, p, value=value, grad=grad, value_fn=loss)
        return (optax.apply_updates(p, _masked(updates, mask)), state), value

    (p, _), values = jax.lax.scan(body, (params, solver.init(params)), None, length=n_iter)
    return _project(p), values


@functools.lru_cache(maxsize=16)
def default_optimizer(n_steps: int) -> optax.GradientTransformation:
    """Adam, learning rate from 0.1 down to 1e-4 on a cosine over ``n_steps``, gradients clipped at norm 10."""
    schedule = optax.cosine_decay_schedule(1e-1, n_steps, alpha=1e-3)
    return optax.chain(optax.clip_by_global_norm(10.0), optax.adam(schedule))


class _Phase(NamedTuple):
    """Where a phase of the fit left off: the parameters kept, their iteration, the last iteration run."""

    params: HybridParams
    best_step: int
    last_step: int
    stopped_early: bool


def _record(history: dict, step: int, train_loss: float, val_loss: float) -> None:
    history["step"].append(step)
    history["train_loss"].append(train_loss)
    history["val_loss"].append(val_loss)


def minibatch_indices(key, n_steps: int, n_episodes: int, batch_size: int) -> np.ndarray:
    """``[n_steps, batch_size]`` episode indices of every minibatch of a fit, drawn in one device call: step ``s``
    splits the key (``key, batch_key = jax.random.split(key)``) and draws ``batch_size`` of the ``n_episodes``
    without replacement with ``batch_key``. Drawn up front (on the host as numpy), no optimizer step waits for
    its minibatch's draw to come back from the device."""
    return np.asarray(_draw_indices(key, n_steps=int(n_steps), n_episodes=int(n_episodes),
                                    batch_size=int(batch_size)))


@jax.jit(static_argnames=("n_steps", "n_episodes", "batch_size"))
def _draw_indices(key, *, n_steps, n_episodes, batch_size):
    def draw(key, _):
        key, batch_key = jax.random.split(key)
        return key, jax.random.choice(batch_key, n_episodes, (batch_size,), replace=False)

    return jax.lax.scan(draw, key, None, length=n_steps)[1]


def _minibatch_phase(
    params, optimizer_state, update, evaluate, take, n_episodes, validation, key, objective, n_steps, batch_size,
    eval_every, patience, history,
) -> _Phase:
    """Up to ``n_steps`` optimizer steps on minibatches of ``batch_size`` of the ``n_episodes`` training episodes
    drawn without replacement (``take(index)`` gives the episodes at ``index [batch_size]``).

    Every ``eval_every`` steps (and at the last) the minibatch loss and the validation loss go to ``history``.
    With ``validation`` the parameters of the best validation loss are kept, and the phase stops after
    ``patience`` evaluations without an improvement of 1e-6; without, the last parameters are kept.
    """
    best, best_val, best_step, bad = params, np.inf, 0, 0
    step = 0
    indices = minibatch_indices(key, n_steps, n_episodes, batch_size)
    for step in range(1, n_steps + 1):
        params, optimizer_state, value = update(params, optimizer_state, take(indices[step - 1]))
        if step % eval_every == 0 or step == n_steps:
            val = evaluate(params, validation) if validation is not None else float("nan")
            _record(history, step, float(value), val)
            if not np.isfinite(float(value)):
                raise FloatingPointError(f"the {objective} loss became {float(value)} at step {step}")
            if validation is not None:
                if val < best_val - 1e-6:
                    best, best_val, best_step, bad = params, val, step, 0
                else:
                    bad += 1
                    if bad >= patience:
                        return _Phase(best, best_step, step, True)
    if validation is None:
        return _Phase(params, step, step, False)
    return _Phase(best, best_step, step, False)


def polish_validation_slack(params: HybridParams, mask: HybridParams, n_validation_steps: float) -> float:
    """How much worse [nats per step] the validation loss may get in the polish and the polish still be kept:
    half a nat per trainable parameter over the ``n_validation_steps`` validation steps.

    Two estimates a few standard errors apart differ in their validation log-likelihood, summed over the steps,
    by a few tenths of a nat per parameter that moves, whichever is closer to the truth (the difference of two
    ``O(1/sqrt(n))`` steps along a gradient of ``O(sqrt(n))`` noise); a polish that loses more than that has left
    the minibatch phase's optimum for a worse one."""
    leaves = jax.tree_util.tree_leaves(params)
    flags = jax.tree_util.tree_leaves(mask)
    n_trainable = sum(int(np.size(leaf)) for leaf, flag in zip(leaves, flags, strict=True) if bool(flag))
    return 0.5 * n_trainable / max(float(n_validation_steps), 1.0)


def _polish_phase(phase: _Phase, polish, evaluate, train: Episode, validation, polish_steps, history,
                  slack: float = 0.0) -> _Phase:
    """Full-batch L-BFGS from the minibatch phase's parameters, kept when its last loss is finite and (with
    ``validation``) the validation loss is no worse by more than ``slack`` [nats per step,
    ``polish_validation_slack``]; then recorded at ``last_step + polish_steps``."""
    polished, values = polish(phase.params)
    better = validation is None or evaluate(polished, validation) <= evaluate(phase.params, validation) + slack
    if not (bool(jnp.isfinite(values[-1])) and better):
        return phase
    val = evaluate(polished, validation) if validation is not None else float("nan")
    _record(history, phase.last_step + polish_steps, evaluate(polished, train), val)
    return phase._replace(params=polished)


def fit(
    params: HybridParams,
    config: HybridConfig,
    vehicle,
    normaliser: Normaliser,
    train: Episode,
    validation: Episode | None = None,
    objective: str = SUPERVISED,
    label_noise: bool = False,
    optimizer: optax.GradientTransformation | None = None,
    n_steps: int = 1000,
    batch_size: int = 16,
    eval_every: int = 10,
    patience: int = 20,
    l2: float = 1e-3,
    l1: float = 0.0,
    mask: HybridParams | None = None,
    polish_steps: int = 50,
    seed: int = 0,
    devices=None,
):
    """Fit ``params`` to batched ``train`` episodes (leading axis ``B``); returns ``(params, FitHistory)``.

    Minibatch phase: ``optimizer`` (default Adam, learning rate decaying from 0.1 to 1e-4 on a cosine, gradients
    clipped) for up to ``n_steps`` steps of ``batch_size`` episodes. With ``validation`` episodes the parameters
    of the best validation loss are kept and the phase stops after ``patience`` evaluations without improvement.
    Polish phase: up to ``polish_steps`` full-batch L-BFGS iterations from there, which take the estimate to the
    optimum that minibatch noise leaves a little way off; kept unless the validation loss gets worse by more than
    sampling noise allows (``polish_validation_slack``).

    Args:
        seed: seed of the key (``jax.random.key(seed)``) that draws the minibatches; the same seed gives the
            same fit. Default 0.
        devices: None (default) fits on one device, JAX's default. A one-axis ``jax.sharding.Mesh`` or a sequence
            of devices (``jax.devices()``: every device of every process of a ``jax.distributed`` run) fits
            data-parallel over them (``hybrid.core.data_parallel``): each minibatch, the polish's full batch and
            the validation episodes are split along the episode axis (padded with zero-weight episodes to a
            multiple of the device count), the gradients summed by the compiled program, the parameters and
            optimizer state replicated. Every device keeps a copy of the training episodes, from which it gathers
            its share of each minibatch (nothing but the gradients crosses devices during a step), and its share
            of them for the polish. The minibatches are the same episodes whatever the devices, so the
            parameters agree with one device's to float rounding (the sums run in another order, and the
            optimizer carries the difference on from step to step). With several
            processes each process calls ``fit`` with the same arguments and the same whole ``train`` and
            ``validation`` (it read the same data); each gets the same parameters back.
    """
    _check_objective(objective)
    n_episodes = int(train.states.shape[0])
    if n_episodes == 0:
        raise ValueError("train holds no episodes")
    if not batch_size >= 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    mesh = None if devices is None else episode_mesh(devices)
    for name, episodes in (("train", train), ("validation", validation)):
        spread = [a for a in jax.tree_util.tree_leaves(episodes) if isinstance(a, jax.Array)
                  and not a.is_fully_addressable and not a.is_fully_replicated]
        if spread:
            raise ValueError(f"{name}: pass the whole batch of episodes in every process (host or local arrays); "
                             f"got a global array of shape {spread[0].shape} spread over several processes")
    batch_size = min(batch_size, n_episodes)
    optimizer = optimizer if optimizer is not None else default_optimizer(n_steps)
    mask = mask if mask is not None else trainable_mask(params, learn_label_noise=label_noise)
    chunking = objective_chunking(config, objective, 1 if mesh is None else mesh_size(mesh))
    static = dict(config=config, objective=objective, label_noise=label_noise, l2=float(l2), l1=float(l1),
                  chunking=chunking)
    n_total = jnp.float32(np.asarray(train.weights).sum())
    slack = 0.0 if validation is None else polish_validation_slack(params, mask, np.asarray(validation.weights).sum())
    optimizer_state = optimizer.init(params)
    if mesh is None:
        full_train = train

        def take(idx):
            return jax.tree_util.tree_map(lambda a, i=idx: a[i], train)
    else:
        params, optimizer_state, take, full_train, validation, (n_total, vehicle, normaliser, mask) = _distribute(
            mesh, params, optimizer_state, train, validation, (n_total, vehicle, normaliser, mask))

    def update(p, optimizer_state, batch):
        return _update(p, optimizer_state, batch, n_total, vehicle, normaliser, mask, optimizer=optimizer, **static)

    def evaluate(p, episodes):
        return float(_evaluate(p, episodes, n_total, vehicle, normaliser, **static))

    def polish(p):
        return _polish(p, full_train, n_total, vehicle, normaliser, mask, n_iter=int(polish_steps), **static)

    history = {"step": [], "train_loss": [], "val_loss": []}
    start = time.perf_counter()
    phase = _minibatch_phase(params, optimizer_state, update, evaluate, take, n_episodes, validation,
                             jax.random.key(seed), objective, n_steps, batch_size, eval_every, patience, history)
    if polish_steps > 0:
        phase = _polish_phase(phase, polish, evaluate, full_train, validation, polish_steps, history, slack)
    fitted = phase.params if mesh is None else to_local(phase.params)
    return fitted, FitHistory(
        history["step"],
        history["train_loss"],
        history["val_loss"],
        phase.best_step,
        phase.stopped_early,
        time.perf_counter() - start,
    )


def _distribute(mesh, params, optimizer_state, train: Episode, validation, constants):
    """The data-parallel fit's inputs on ``mesh`` (``fit``'s ``devices``): parameters, optimizer state and
    ``constants`` replicated; the training episodes replicated for the minibatches, with one zero-weight episode
    appended at row ``B`` that pads a minibatch to a multiple of the device count, and split along the episode
    axis (padded) for the polish, as the validation episodes are. Returns the placed parameters, optimizer state,
    ``take(index)`` (the minibatch of ``index [b]``, split over the devices), the split training and validation
    episodes, and the placed constants."""
    n_devices = mesh_size(mesh)
    everywhere, split = replicated(mesh), episode_sharding(mesh)
    host_train = jax.tree_util.tree_map(np.asarray, train)
    n_episodes = int(host_train.weights.shape[0])
    with_padding = pad_episodes(host_train, n_episodes + 1)  # one zero-weight episode, at row n_episodes
    rows = place(with_padding, everywhere)

    def take(idx):
        idx = np.asarray(idx)
        idx = np.concatenate([idx, np.full(padding_count(len(idx), n_devices), n_episodes, idx.dtype)])
        return take_episodes(rows, place(idx, split), sharding=split)

    if validation is not None:
        validation = place(pad_episodes(jax.tree_util.tree_map(np.asarray, validation), n_devices), split)
    return (place(params, everywhere), place(optimizer_state, everywhere), take,
            place(pad_episodes(host_train, n_devices), split), validation, place(constants, everywhere))


