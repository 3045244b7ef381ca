"""Mode probabilities over time (``plot_mode_trace``): a line per mode, the background shaded by the true or
recorded mode, the lane-exit moment(s) as vertical lines.

Generic over the number of modes and the frame rate: times are in seconds, probabilities ``[T, K]`` for any
``K``, modes are ints ``0 .. K - 1`` (``-1`` unknown, left unshaded).
"""

from __future__ import annotations

import matplotlib
import matplotlib.pyplot as plt
import numpy as np

from hybrid.study.figures.style import LINE_COLOURS, MODE_COLOURS, save_figure


def _mode_colours(k: int, base) -> list:
    cycle = plt.rcParams["axes.prop_cycle"].by_key().get("color", ["grey"])
    return [base[i] if i < len(base) else cycle[i % len(cycle)] for i in range(k)]


def _frame_edges(time: np.ndarray) -> np.ndarray:
    """``[T + 1]`` edges around the frame times (midpoints, the ends extended by half a step)."""
    if len(time) == 1:
        return np.array([time[0] - 0.5, time[0] + 0.5])
    mid = 0.5 * (time[1:] + time[:-1])
    return np.r_[2 * time[0] - mid[0], mid, 2 * time[-1] - mid[-1]]


def _checked_trace(time, probabilities, modes, mode_names, secondary):
    """``(time [T], probabilities [T, K], modes [T], names [K], secondary [T, K] or None)`` as arrays, or a
    ``ValueError`` naming the argument whose shape or values do not fit."""
    time = np.asarray(time, np.float64)
    probabilities = np.asarray(probabilities, np.float64)
    modes = np.asarray(modes)
    names = [str(n) for n in mode_names]
    k = len(names)
    if time.ndim != 1 or len(time) == 0:
        raise ValueError(f"time must be a non-empty [T] array of seconds, got shape {list(time.shape)}")
    if probabilities.shape != (len(time), k):
        raise ValueError(f"probabilities must have shape [T={len(time)}, K={k}], got {list(probabilities.shape)}")
    if modes.shape != time.shape:
        raise ValueError(f"modes must have shape [T={len(time)}], got {list(modes.shape)}")
    if modes.size and (modes.min() < -1 or modes.max() >= k):
        raise ValueError(f"modes must be -1 (unknown) or 0 .. {k - 1}, got values {np.unique(modes).tolist()}")
    if secondary is not None:
        secondary = np.asarray(secondary, np.float64)
        if secondary.shape != probabilities.shape:
            raise ValueError(f"secondary must have the shape of probabilities {list(probabilities.shape)}")
    return time, probabilities, modes, names, secondary


def _shade_frames(ax, edges: np.ndarray, modes: np.ndarray, shades) -> None:
    """Shade each run of equal ``modes`` ``[T]`` between its frame ``edges`` ``[T + 1]``; unknown (-1) stays clear."""
    start = 0
    for i in range(1, len(modes) + 1):
        if i == len(modes) or modes[i] != modes[start]:
            if modes[start] >= 0:
                ax.axvspan(edges[start], edges[i], color=shades[int(modes[start])], lw=0, zorder=0)
            start = i


def plot_mode_trace(
    time,
    probabilities,
    modes,
    mode_names,
    lane_exit_time=None,
    title: str | None = None,
    path=None,
    *,
    ax=None,
    secondary=None,
    secondary_label: str = "smoothed",
    shade_label: str = "true",
):
    """Mode probabilities over time, shaded by the true or recorded mode, with the lane exit marked.

    Args:
        time: ``[T]`` frame times [s], increasing.
        probabilities: ``[T, K]`` probability of each mode per frame (e.g. the filter's).
        modes: ``[T]`` true or recorded mode per frame (ints ``0 .. K - 1``, ``-1`` unknown: not shaded).
        mode_names: ``K`` names, in mode order.
        lane_exit_time: a time or a sequence of times [s] to mark (None: none).
        title: figure title.
        path: write the figure there (PNG, atomically) and return the path; None returns the figure.
        ax: draw into this axes instead of a new figure (then the figure is neither saved nor closed).
        secondary: optional second ``[T, K]`` probabilities, drawn dashed (e.g. the smoother's).
        secondary_label: legend name of ``secondary``.
        shade_label: legend prefix of the shaded modes (e.g. ``"label"`` for the drivers' button labels).

    Raises:
        ValueError: shapes that do not agree, or modes outside ``-1 .. K - 1``.
    """
    time, probabilities, modes, names, secondary = _checked_trace(time, probabilities, modes, mode_names, secondary)
    k = len(names)
    own = ax is None
    if own:
        fig, ax = plt.subplots(figsize=(8, 3.2))
    else:
        fig = ax.figure
    shades = _mode_colours(k, MODE_COLOURS)
    lines = _mode_colours(k, LINE_COLOURS)
    edges = _frame_edges(time)
    _shade_frames(ax, edges, modes, shades)
    for j in range(k):
        ax.plot(time, probabilities[:, j], color=lines[j], lw=1.6, label=f"p({names[j]})")
        if secondary is not None:
            ax.plot(time, secondary[:, j], color=lines[j], lw=1.0, ls="--")
    if secondary is not None:
        ax.plot([], [], color="grey", lw=1.0, ls="--", label=secondary_label)
    exits = [] if lane_exit_time is None else np.atleast_1d(np.asarray(lane_exit_time, np.float64))
    for n, t in enumerate(e for e in exits if np.isfinite(e)):
        ax.axvline(t, color="black", lw=1.2, ls=":", label="lane exit" if n == 0 else None)
    handles, _ = ax.get_legend_handles_labels()
    patches = [matplotlib.patches.Patch(color=shades[j], label=f"{shade_label} {names[j]}") for j in range(k)
               if np.any(modes == j)]
    ax.legend(handles=handles + patches, loc="center left", bbox_to_anchor=(1.01, 0.5), fontsize=8)
    ax.set_xlim(edges[0], edges[-1])
    ax.set_ylim(-0.03, 1.03)
    ax.set_xlabel("time [s]")
    ax.set_ylabel("mode probability")
    ax.grid(alpha=0.3)
    if title:
        ax.set_title(title)
    if not own:
        return ax
    fig.tight_layout()
    return fig if path is None else save_figure(fig, path)
