"""Labels that lag the modes: a driver presses the button some time after the manoeuvre it names has begun.

Button labels (and most hand annotations) switch later than the modes they name: in the study's synthetic
drivers the press follows the start of a preparation by about half a second and every other switch by about a
quarter. A supervised fit on such labels credits the first fraction of a second of each manoeuvre to the mode
before it: the lane keeper's law learns the drift of a preparation, the preparation's the onset of a lane change.
Fitting on the labels taken earlier undoes the lag. A delay is either one number of seconds, every switch taken
that much earlier (``advance_labels``), or one per kind of switch, ``((from mode, to mode, seconds), ...)``, the
switches not named not moved (``per_switch_delay``). The right delay is a property of the labelling, chosen on
held-out episodes (``hybrid.study.protocol.fit_hybrid``).
"""

from __future__ import annotations

from collections.abc import Mapping

import jax.numpy as jnp
import numpy as np


def per_switch_delay(delays: Mapping) -> tuple:
    """``{(from mode, to mode): seconds}`` as the hashable per-switch delay ``((from, to, seconds), ...)``, sorted
    (so equal mappings give equal delays, usable in a frozen dataclass or as a dictionary key)."""
    if not isinstance(delays, Mapping):
        raise ValueError(f"delays must map (from mode, to mode) to seconds, got {type(delays).__name__}")
    return tuple(sorted((str(a), str(b), float(s)) for (a, b), s in delays.items()))


def describe_label_delay(delay) -> str:
    """``"0.3 s"`` or ``"KEEP->PREPARE 0.45 s, PREPARE->CHANGE 0.3 s"``: a label delay for tables and logs."""
    if isinstance(delay, tuple):
        return ", ".join(f"{a}->{b} {s:g} s" for a, b, s in delay)
    return f"{float(delay):g} s"


def _checked_seconds(delay, name="label_delay") -> float:
    if isinstance(delay, bool) or not isinstance(delay, int | float | np.integer | np.floating) \
            or not (np.isfinite(delay) and delay >= 0):
        raise ValueError(f"{name} must be a finite number of seconds >= 0, got {delay!r}")
    return float(delay)


def label_delay_frames(delay, dt, names=None):
    """A label delay in frames of ``dt`` [s], each rounded to the nearest frame: an ``int`` for one number of
    seconds (finite, >= 0); for a per-switch delay ``((from, to, seconds), ...)`` (or a mapping ``{(from, to):
    seconds}``) an ``[K, K]`` int array, entry ``[a, b]`` the frames a switch from mode ``a`` to ``b`` is taken
    earlier (0 for switches not named), modes named by ``names`` (the graph's mode names, needed then).
    A ``ValueError`` naming what is wrong otherwise."""
    if isinstance(delay, Mapping):
        delay = per_switch_delay(delay)
    if not isinstance(delay, tuple):
        return round(_checked_seconds(delay) / float(dt))
    if names is None:
        raise ValueError("a per-switch label_delay needs the mode names (names=...)")
    names = list(names)
    frames = np.zeros((len(names), len(names)), np.int64)
    for entry in delay:
        if not (isinstance(entry, tuple) and len(entry) == 3):
            raise ValueError(f"label_delay entries must be (from mode, to mode, seconds), got {entry!r}")
        a, b, seconds = entry
        for mode in (a, b):
            if mode not in names:
                raise ValueError(f"label_delay names mode {mode!r}; the modes are {names}")
        if a == b:
            raise ValueError(f"label_delay entry {entry!r} is not a switch (from and to are the same mode)")
        frames[names.index(a), names.index(b)] = round(_checked_seconds(seconds, f"label_delay[{a}->{b}]") / dt)
    return frames


def advance_labels(labels, weights, n_frames):
    """Labels ``[..., T]`` taken ``n_frames`` earlier (an ``int``, or ``[K, K]`` frames per switch as
    ``label_delay_frames`` gives): with an int, frame ``t`` gets the label of frame ``t + n_frames``, the last
    observed frame's label held over the episode's last ``n_frames`` observed frames; per switch as
    ``advance_frame_labels``. Padded frames (after the last step of weight > 0 in ``weights [..., T-1]``) keep
    theirs.

    With an int, pure JAX (the same for numpy inputs); ``n_frames = 0`` returns ``labels`` unchanged. Per switch,
    numpy (labels are data, not traced)."""
    if np.ndim(n_frames) == 0:
        if n_frames == 0:
            return labels
        labels = jnp.asarray(labels)
        t = labels.shape[-1]
        observed_steps = jnp.sum(jnp.asarray(weights) > 0, axis=-1, keepdims=True)  # the last observed frame
        frame = jnp.arange(t)
        source = jnp.where(frame <= observed_steps, jnp.minimum(frame + n_frames, observed_steps), frame)
        return jnp.take_along_axis(labels, jnp.broadcast_to(source, labels.shape), axis=-1)
    labels = np.asarray(labels)
    t = labels.shape[-1]
    rows = labels.reshape(-1, t)
    observed_steps = np.sum(np.asarray(weights) > 0, axis=-1).reshape(-1, 1)
    frame = np.arange(t)[None, :]
    # each row one episode; each padded frame an episode of its own, so that it keeps its label
    episode = np.where(frame <= observed_steps, np.arange(rows.shape[0])[:, None] * (t + 1),
                       np.arange(rows.shape[0])[:, None] * (t + 1) + 1 + frame)
    return advance_frame_labels(rows.ravel(), episode.ravel(), n_frames).reshape(labels.shape)


def advance_frame_labels(labels, episode, n_frames) -> np.ndarray:
    """Labels ``[N]`` of frames stored episode after episode (``episode [N]``: the episode of each frame, each
    episode one run of consecutive frames) taken earlier, within each episode (numpy).

    ``n_frames`` an int: frame ``i`` gets the label ``n_frames`` later in its episode, each episode's last label
    held over its last ``n_frames`` frames (the flat form of ``advance_labels``). ``n_frames`` a ``[K, K]`` int
    array: each switch from label ``a`` to ``b`` moves ``n_frames[a, b]`` frames earlier, but not before its
    episode's first frame and not onto or before the switch ahead of it (moved already): the switches keep their
    order and every segment between two keeps at least one frame, so the labels make no switch they did not make
    before (a fit's mode graph still holds them). With every entry equal to ``n`` this is the int form wherever
    no two switches lie within the first ``n`` frames of an episode (there the int form drops the segments
    between, this keeps one frame of each)."""
    labels, episode = np.asarray(labels), np.asarray(episode)
    if labels.shape != episode.shape or labels.ndim != 1:
        raise ValueError(f"labels and episode must both have shape [N], got {list(labels.shape)} and "
                         f"{list(episode.shape)}")
    if labels.size == 0 or (np.ndim(n_frames) == 0 and n_frames == 0):
        return labels
    first = np.concatenate([[True], episode[1:] != episode[:-1]])
    run = np.cumsum(first) - 1
    starts = np.flatnonzero(first)
    if np.ndim(n_frames) == 0:
        last_of_run = np.concatenate([starts[1:] - 1, [labels.size - 1]])
        return labels[np.minimum(np.arange(labels.size) + n_frames, last_of_run[run])]
    n_frames = np.asarray(n_frames)
    k = n_frames.shape[0]
    switch = np.flatnonzero(~first[1:] & (labels[1:] != labels[:-1])) + 1
    ends = np.concatenate([labels[switch - 1], labels[switch]])
    if n_frames.shape != (k, k) or (ends.size and not (ends.min() >= 0 and ends.max() < k)):
        raise ValueError(f"per-switch n_frames must be [K, K] for labels in [0, K), got shape "
                         f"{list(n_frames.shape)} for switches between labels {sorted(set(ends.tolist()))}")
    wanted = np.maximum(switch - n_frames[labels[switch - 1], labels[switch]], starts[run[switch]])
    # p_j = max(wanted_j, p_{j-1} + 1) within an episode: p_j - j is the running maximum of wanted_i - i, the
    # episode added in multiples of N + 1 so that the maximum starts afresh with each episode
    order = np.arange(switch.size)
    offset = run[switch].astype(np.int64) * (2 * labels.size + 1)
    moved_to = np.maximum.accumulate(wanted - order + offset) - offset + order if switch.size else switch
    # each frame takes the label after the last switch moved to it or before, else its episode's first label
    latest = np.full(labels.size, -1, np.int64)
    latest[starts] = starts
    latest[moved_to] = switch
    return labels[np.maximum.accumulate(latest)]


__all__ = ["advance_frame_labels", "advance_labels", "describe_label_delay", "label_delay_frames",
           "per_switch_delay"]
