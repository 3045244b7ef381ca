"""Labels that lag the modes: a driver presses the button some time after the manoeuvre it names has begun.

Button labels (and most hand annotations) switch later than the modes they name: in the study's synthetic
drivers the press follows the start of a preparation by about half a second and every other switch by about a
quarter. A supervised fit on such labels credits the first fraction of a second of each manoeuvre to the mode
before it: the lane keeper's law learns the drift of a preparation, the preparation's the onset of a lane change.
Fitting on the labels taken ``delay`` seconds earlier (``advance_labels``) undoes a constant lag; the right
``delay`` is a property of the labelling, chosen on held-out episodes (``hybrid.study.protocol.fit_hybrid``).
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np


def label_delay_frames(delay, dt) -> int:
    """Frames of ``dt`` [s] closest to ``delay`` [s] (a finite number >= 0; a ``ValueError`` naming it otherwise)."""
    if isinstance(delay, bool) or not isinstance(delay, int | float | np.integer | np.floating) \
            or not (np.isfinite(delay) and delay >= 0):
        raise ValueError(f"label_delay must be a finite number of seconds >= 0, got {delay!r}")
    return round(float(delay) / float(dt))


def advance_labels(labels, weights, n_frames: int):
    """Labels ``[..., T]`` taken ``n_frames`` earlier: frame ``t`` gets the label of frame ``t + n_frames``, the
    last observed frame's label held over the episode's last ``n_frames`` observed frames; padded frames (after the
    last step of weight > 0 in ``weights [..., T-1]``) keep theirs.

    Pure JAX (the same for numpy inputs); ``n_frames = 0`` returns ``labels`` unchanged."""
    if n_frames == 0:
        return labels
    labels = jnp.asarray(labels)
    t = labels.shape[-1]
    observed_steps = jnp.sum(jnp.asarray(weights) > 0, axis=-1, keepdims=True)  # the last observed frame's index
    frame = jnp.arange(t)
    source = jnp.where(frame <= observed_steps, jnp.minimum(frame + n_frames, observed_steps), frame)
    return jnp.take_along_axis(labels, jnp.broadcast_to(source, labels.shape), axis=-1)


def advance_frame_labels(labels, episode, n_frames: int) -> np.ndarray:
    """Labels ``[N]`` of frames stored episode after episode (``episode [N]``: the episode of each frame, each
    episode one run of consecutive frames) taken ``n_frames`` earlier: frame ``i`` gets the label ``n_frames``
    later in its episode, each episode's last label held over its last ``n_frames`` frames (numpy; the flat
    form of ``advance_labels``)."""
    labels, episode = np.asarray(labels), np.asarray(episode)
    if labels.shape != episode.shape or labels.ndim != 1:
        raise ValueError(f"labels and episode must both have shape [N], got {list(labels.shape)} and "
                         f"{list(episode.shape)}")
    if n_frames == 0 or labels.size == 0:
        return labels
    first = np.concatenate([[True], episode[1:] != episode[:-1]])
    run = np.cumsum(first) - 1
    last_of_run = np.concatenate([np.flatnonzero(first)[1:] - 1, [labels.size - 1]])
    return labels[np.minimum(np.arange(labels.size) + n_frames, last_of_run[run])]


__all__ = ["advance_frame_labels", "advance_labels", "label_delay_frames"]
