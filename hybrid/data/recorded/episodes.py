"""Per-episode arrays of a recording's rows, episodes contiguous: where each episode starts and ends, time
derivatives within episodes, and how many frames an episode needs to be kept."""

from __future__ import annotations

import math

import numpy as np


def episode_starts(episode_of_row: np.ndarray) -> np.ndarray:
    """``[E]`` first rows of the contiguous runs of equal values in ``episode_of_row`` ``[N]``."""
    n = len(episode_of_row)
    if n == 0:
        return np.zeros(0, np.int64)
    return np.r_[0, np.flatnonzero(episode_of_row[1:] != episode_of_row[:-1]) + 1].astype(np.int64)


def row_bounds(starts: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """``(first_row, end_row)`` ``[N]`` of each row's episode (``end_row`` exclusive)."""
    ends = np.r_[starts[1:], n].astype(np.int64)
    counts = ends - starts
    return np.repeat(starts, counts), np.repeat(ends, counts)


def episode_gradient(values: np.ndarray, starts: np.ndarray, dt: float, wrap_angles: bool = False) -> np.ndarray:
    """Time derivative ``[N]`` within episodes: central differences, one-sided at the ends, 0 for one frame.

    Args:
        values: ``[N]`` samples, episodes contiguous.
        starts: ``[E]`` first rows of the episodes.
        dt: frame period [s].
        wrap_angles: differences are wrapped to ``[-pi, pi)`` (for headings).
    """
    values = np.asarray(values, np.float64)
    n = len(values)
    if n < 2:
        return np.zeros(n)
    diff = np.diff(values)
    if wrap_angles:
        diff = (diff + np.pi) % (2 * np.pi) - np.pi
    diff /= dt
    is_start = np.zeros(n, bool)
    is_start[starts] = True
    forward_ok = np.r_[~is_start[1:], False]
    backward_ok = np.r_[False, ~is_start[1:]]
    forward = np.r_[diff, 0.0]
    backward = np.r_[0.0, diff]
    both = forward_ok & backward_ok
    out = np.where(forward_ok, forward, np.where(backward_ok, backward, 0.0))
    out[both] = 0.5 * (forward[both] + backward[both])
    return out


def min_frames(min_duration: float, frame_rate: float) -> int:
    """Frames a track needs to be kept: ``ceil(min_duration * frame_rate)``, at least 1."""
    if not (isinstance(min_duration, int | float) and math.isfinite(min_duration) and min_duration >= 0):
        raise ValueError(f"min_duration must be a finite number of seconds >= 0, got {min_duration!r}")
    return max(1, math.ceil(min_duration * frame_rate - 1e-9))

