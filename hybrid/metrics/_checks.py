"""Checks of the arrays the metrics take, and the layout of flat multi-episode frame tables."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import pandas as pd

KEEP, PREPARE, CHANGE = 0, 1, 2
"""The modes as integers (the toolkit's convention, ``dynamics.controllers``'s values)."""

MODE_NAMES = ("KEEP", "PREPARE", "CHANGE")

UNKNOWN = -1
"""Mode or label value of a frame whose mode is not known (the datasets' convention)."""


def show(value) -> str:
    """``repr`` of a value, numpy scalars shown as plain Python ones."""
    return repr(value.item() if isinstance(value, np.generic) else value)


def as_vector(values, name: str, *, length: int | None = None, allow_nan: bool = False) -> np.ndarray:
    """``values`` as a float64 vector, or a ``ValueError`` naming ``name``."""
    try:
        arr = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise TypeError(f"{name} must be an array of numbers, got {type(values).__name__}") from err
    if arr.ndim != 1:
        raise ValueError(f"{name} must be a 1-D array, got shape {list(arr.shape)}")
    if length is not None and arr.shape[0] != length:
        raise ValueError(f"{name} must have length {length} (one value per frame), got {arr.shape[0]}")
    bad = np.isinf(arr) if allow_nan else ~np.isfinite(arr)
    if np.any(bad):
        i = int(np.flatnonzero(bad)[0])
        allowed = "finite or NaN" if allow_nan else "finite"
        raise ValueError(f"{name} must be {allowed}, got {arr[i]} at index {i}")
    return arr


def as_modes(values, name: str, *, n_modes: int = 3, length: int | None = None, allow_unknown: bool = False):
    """``values`` as an int64 vector of modes ``0..n_modes - 1`` (and ``-1`` if ``allow_unknown``)."""
    arr = np.asarray(values)
    if arr.ndim != 1:
        raise ValueError(f"{name} must be a 1-D array of modes, got shape {list(arr.shape)}")
    if length is not None and arr.shape[0] != length:
        raise ValueError(f"{name} must have length {length} (one mode per frame), got {arr.shape[0]}")
    if arr.size and not (np.issubdtype(arr.dtype, np.integer) or np.issubdtype(arr.dtype, np.bool_)):
        try:
            as_float = arr.astype(np.float64)
        except (TypeError, ValueError) as err:
            raise ValueError(f"{name} must hold integer modes, got dtype {arr.dtype}") from err
        if not np.all(np.isfinite(as_float)) or not np.all(as_float == np.round(as_float)):
            raise ValueError(f"{name} must hold integer modes, got non-integer values of dtype {arr.dtype}")
        arr = as_float
    arr = arr.astype(np.int64)
    low = UNKNOWN if allow_unknown else 0
    bad = (arr < low) | (arr >= n_modes)
    if np.any(bad):
        i = int(np.flatnonzero(bad)[0])
        expected = f"{low}..{n_modes - 1}" + (" (-1: unknown)" if allow_unknown else "")
        raise ValueError(f"{name} must hold modes in {expected}, got {arr[i]} at index {i}")
    return arr


def as_ids(values, name: str, length: int) -> np.ndarray:
    """``values`` as a 1-D array of ids (any hashable scalars) of the given length."""
    arr = np.asarray(values)
    if arr.ndim != 1 or arr.shape[0] != length:
        raise ValueError(f"{name} must be a 1-D array of length {length}, got shape {list(arr.shape)}")
    return arr


def check_positive(value, name: str, *, allow_zero: bool = False) -> float:
    """``value`` as a float, or a ``ValueError`` unless it is finite and > 0 (>= 0 if ``allow_zero``)."""
    try:
        number = float(value)
    except (TypeError, ValueError) as err:
        raise TypeError(f"{name} must be a number, got {type(value).__name__}") from err
    if not np.isfinite(number) or number < 0 or (number == 0 and not allow_zero):
        raise ValueError(f"{name} must be a finite number {'>=' if allow_zero else '>'} 0, got {value!r}")
    return number


class EpisodeLayout(NamedTuple):
    """Where each episode of a flat frame table lies.

    Attributes:
        code: ``[N]`` episode number of each frame, 0, 1, ... in order of appearance.
        ids: ``[E]`` the caller's episode ids, in order of appearance.
        start, stop: ``[E]`` first and one-past-last row of each episode.
    """

    code: np.ndarray
    ids: np.ndarray
    start: np.ndarray
    stop: np.ndarray

    @property
    def start_of_frame(self) -> np.ndarray:
        """``[N]`` first row of the episode of each frame."""
        return self.start[self.code]

    def codes_of(self, episode_ids, name: str) -> np.ndarray:
        """Episode numbers of ``episode_ids`` (one per event), or a ``ValueError`` for an unknown id."""
        ids = np.asarray(episode_ids)
        if ids.ndim != 1:
            raise ValueError(f"{name} must be a 1-D array of episode ids, got shape {list(ids.shape)}")
        codes = pd.Index(self.ids).get_indexer(ids)
        if np.any(codes < 0):
            i = int(np.flatnonzero(codes < 0)[0])
            raise ValueError(f"{name}[{i}] = {show(ids[i])} is not an episode of the frames")
        return codes.astype(np.int64)


def episode_layout(episode, time: np.ndarray) -> EpisodeLayout:
    """Check that episodes are contiguous and time strictly increases within each; return where they lie.

    ``episode=None`` makes all frames one episode.
    """
    n = time.shape[0]
    if episode is None:
        code = np.zeros(n, dtype=np.int64)
        ids = np.zeros(1 if n else 0, dtype=np.int64)
    else:
        episode = as_ids(episode, "episode", n)
        code, ids = pd.factorize(episode, sort=False)
        if np.any(code < 0):
            i = int(np.flatnonzero(code < 0)[0])
            raise ValueError(f"episode must not be missing (NaN/None), got {show(episode[i])} at index {i}")
        code = code.astype(np.int64)
        if np.any(np.diff(code) < 0):
            i = int(np.flatnonzero(np.diff(code) < 0)[0]) + 1
            raise ValueError(
                f"episode must be contiguous (all frames of an episode together); episode {show(episode[i])} "
                f"reappears at index {i}"
            )
        ids = np.asarray(ids)
    new = np.ones(n, dtype=bool)
    new[1:] = code[1:] != code[:-1]
    start = np.flatnonzero(new)
    stop = np.append(start[1:], n) if n else start.copy()
    same = ~new[1:]
    steps = np.diff(time)
    bad = same & ~(steps > 0)
    if np.any(bad):
        i = int(np.flatnonzero(bad)[0]) + 1
        raise ValueError(
            f"time must increase strictly within each episode; time[{i}] = {time[i]} follows {time[i - 1]}"
        )
    return EpisodeLayout(code, ids, start, stop)


def runs(mask: np.ndarray, layout: EpisodeLayout) -> tuple[np.ndarray, np.ndarray]:
    """First and last row of each maximal run of True in ``mask`` that stays within one episode."""
    n = mask.shape[0]
    new_episode = np.zeros(n, dtype=bool)
    new_episode[layout.start] = True
    before = np.zeros(n, dtype=bool)
    before[1:] = mask[:-1]
    after = np.zeros(n, dtype=bool)
    after[:-1] = mask[1:]
    last_of_episode = np.zeros(n, dtype=bool)
    last_of_episode[layout.stop - 1] = True
    first = np.flatnonzero(mask & (~before | new_episode))
    last = np.flatnonzero(mask & (~after | last_of_episode))
    return first, last


def run_first_of_frame(mask: np.ndarray, first: np.ndarray) -> np.ndarray:
    """``[N]`` first row of the run holding each frame (-1 outside runs); ``first`` from ``runs``."""
    n = mask.shape[0]
    is_first = np.zeros(n, dtype=bool)
    is_first[first] = True
    run_number = np.cumsum(is_first) - 1
    out = np.full(n, -1, dtype=np.int64)
    out[mask] = first[run_number[mask]]
    return out


def frame_at(time: np.ndarray, layout: EpisodeLayout, codes: np.ndarray, moments: np.ndarray, name: str):
    """``[E]`` last row of episode ``codes[e]`` with ``time <= moments[e]``; ``ValueError`` outside the episode."""
    out = np.empty(moments.shape[0], dtype=np.int64)
    for e, (c, t) in enumerate(zip(codes, moments, strict=True)):
        lo, hi = layout.start[c], layout.stop[c]
        if not time[lo] <= t <= time[hi - 1]:
            raise ValueError(
                f"{name}[{e}] = {t} s lies outside its episode's frames ({time[lo]} s to {time[hi - 1]} s)"
            )
        out[e] = lo + np.searchsorted(time[lo:hi], t, side="right") - 1
    return out


def event_codes(layout: EpisodeLayout, n_events: int, episode, event_episode, name: str) -> np.ndarray:
    """``[n_events]`` episode number of each event: all 0 for one episode, else looked up from ``event_episode``."""
    if episode is None:
        if event_episode is not None:
            raise ValueError(f"{name} needs episode (the episode id of every frame)")
        return np.zeros(n_events, dtype=np.int64)
    if event_episode is None:
        raise ValueError(f"{name} (the episode of each lane change) is needed when episode is given")
    codes = layout.codes_of(event_episode, name)
    if codes.shape[0] != n_events:
        raise ValueError(f"{name} must have one id per lane change ({n_events}), got {codes.shape[0]}")
    return codes


def check_lanes(road) -> tuple[int, float]:
    """``(n_lanes, lane_width [m])`` of a road (any object with those two attributes, e.g. ``dynamics.road.Road``),
    or a ``TypeError`` / ``ValueError`` naming the bad field."""
    try:
        n_lanes, lane_width = road.n_lanes, road.lane_width
    except AttributeError as err:
        raise TypeError(f"road must be a Road (n_lanes, lane_width), got {type(road).__name__}") from err
    if isinstance(n_lanes, bool) or int(n_lanes) != n_lanes or n_lanes < 1:
        raise ValueError(f"Road.n_lanes must be an integer >= 1, got {n_lanes!r}")
    lane_width = float(lane_width)
    if not (np.isfinite(lane_width) and lane_width > 0.0):
        raise ValueError(f"Road.lane_width must be positive and finite, got {lane_width!r}")
    return int(n_lanes), lane_width
