"""How a driver labels their own intent with buttons: the true mode seen through a delayed, fallible hand.

The study's drivers pressed a button when they began to prepare a lane change and a paddle when they began the
change. This model turns the true mode sequence into such a label stream. Every mode transition is shifted by
its own delay, drawn ``mean + delay_std * N(0, 1)`` and clipped to ``[MIN_DELAY, MAX_DELAY]`` (negative means the
press came early), with a mean per kind of press: ``prepare_delay`` (entering PREPARE), ``change_delay``
(entering CHANGE), ``release_delay`` (back to KEEP). Shifted transitions keep their order. A PREPARE press is
missed with probability ``miss_probability``: the label then skips that PREPARE (KEEP straight to CHANGE, or no
label change at all when the preparation is given up). The true modes are kept beside the labels.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from dynamics.controllers import CHANGE, KEEP, PREPARE

MAX_TRANSITIONS = 48
"""Transitions per episode the model tracks; ``LabelEvents.count`` above it means later ones were not labelled."""
MIN_DELAY, MAX_DELAY = -0.5, 1.5


class LabellingParams(NamedTuple):
    """Delays [s] of the three kinds of press, their spread [s] and the chance of missing a PREPARE press."""

    prepare_delay: float = 0.35
    change_delay: float = 0.25
    release_delay: float = 0.3
    delay_std: float = 0.2
    miss_probability: float = 0.03


class LabelEvents(NamedTuple):
    """What the labelling did to one episode (``J = MAX_TRANSITIONS`` slots, padding where ``j >= count``).

    Attributes:
        frame: ``[J]`` frame of each true transition (the first frame of the new mode).
        label_frame: ``[J]`` frame the label changes (``T`` when never).
        mode: ``[J]`` the mode entered.
        kept: ``[J]`` bool, False where the press was missed (or padding).
        count: number of true transitions in the episode.
    """

    frame: jnp.ndarray
    label_frame: jnp.ndarray
    mode: jnp.ndarray
    kept: jnp.ndarray
    count: jnp.ndarray


def human_labels(key, modes, params: LabellingParams, dt: float):
    """Labels ``[T]`` (int32) and ``LabelEvents`` for ONE episode's true ``modes [T]`` (``vmap`` for a batch)."""
    modes = jnp.asarray(modes, jnp.int32)
    n = modes.shape[0]
    changed = jnp.concatenate([jnp.zeros(1, bool), modes[1:] != modes[:-1]])
    (frames,) = jnp.nonzero(changed, size=MAX_TRANSITIONS, fill_value=n)
    valid = frames < n
    entered = jnp.where(valid, modes[jnp.minimum(frames, n - 1)], KEEP)
    release_or_change = jnp.where(entered == CHANGE, params.change_delay, params.release_delay)
    mean = jnp.where(entered == PREPARE, params.prepare_delay, release_or_change)
    delay_key, miss_key = jax.random.split(key)
    delay = mean + params.delay_std * jax.random.normal(delay_key, (MAX_TRANSITIONS,))
    delay = jnp.clip(delay, MIN_DELAY, MAX_DELAY)
    shifted = frames + jnp.round(delay / dt).astype(jnp.int32)
    shifted = jnp.clip(jax.lax.cummax(shifted), 1, n)
    missed = (entered == PREPARE) & jax.random.bernoulli(miss_key, params.miss_probability, (MAX_TRANSITIONS,))
    kept = valid & ~missed
    label_frame = jnp.where(kept, shifted, n)

    # The label after slot j: the mode entered there if the press was made, else whatever it was before.
    def carry_label(previous, slot):
        entered_j, kept_j = slot
        value = jnp.where(kept_j, entered_j, previous)
        return value, value

    _, value_after = jax.lax.scan(carry_label, modes[0], (entered, kept))
    # `shifted` is sorted (cummax) and padding sits at n, so a binary search finds the last press at or before t.
    last = jnp.searchsorted(shifted, jnp.arange(n), side="right") - 1
    labels = jnp.where(last >= 0, value_after[jnp.maximum(last, 0)], modes[0])
    return labels.astype(jnp.int32), LabelEvents(frames, label_frame, entered, kept, jnp.sum(changed))
