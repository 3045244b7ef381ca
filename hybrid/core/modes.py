"""Modes of intent and the transition graph between them.

Three modes (the study's): ``KEEP=0`` lane keeping, ``PREPARE=1`` preparing to change lanes, ``CHANGE=2``
changing lanes. Edges: staying in any mode, KEEP->PREPARE, PREPARE->CHANGE, PREPARE->KEEP (an aborted
intention), CHANGE->KEEP (settled in the new lane), and optionally KEEP->CHANGE (a change without a
noticeable preparation). The six-mode variant labels the three for the lane the car starts in.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from dynamics.controllers import CHANGE, KEEP, PREPARE

__all__ = ["CHANGE", "KEEP", "PREPARE", "ModeGraph", "six_mode_graph", "three_mode_graph"]


class ModeGraph(NamedTuple):
    """Names of the ``K`` modes and which transitions are allowed (``allowed[i, j]``: from i to j).

    Static configuration (numpy, not a pytree leaf): it decides the structure of the guard.

    Attributes:
        names: ``K`` mode names.
        allowed: ``[K, K]`` bool.
        base_modes: ``[K]`` the controller each mode uses (KEEP, PREPARE or CHANGE).
    """

    names: tuple
    allowed: np.ndarray
    base_modes: tuple

    @property
    def n_modes(self) -> int:
        return len(self.names)

    def check_labels(self, labels, name: str = "labels") -> np.ndarray:
        """Return ``labels`` as an int array, or raise ``ValueError`` naming the first bad value."""
        arr = np.asarray(labels)
        if arr.size and not np.issubdtype(arr.dtype, np.integer):
            if not np.all(np.isfinite(arr)) or not np.all(arr == np.round(arr)):
                raise ValueError(f"{name} must be integer modes in 0..{self.n_modes - 1}, got {arr.dtype}")
            arr = arr.astype(np.int64)
        bad = (arr < 0) | (arr >= self.n_modes)
        if np.any(bad):
            where = tuple(int(i) for i in np.argwhere(bad)[0])
            raise ValueError(
                f"{name} must be modes in 0..{self.n_modes - 1} ({', '.join(self.names)}); "
                f"got {arr[where]} at index {where}"
            )
        return arr.astype(np.int32)

    def to_json(self) -> dict:
        return {
            "names": list(self.names),
            "allowed": self.allowed.astype(int).tolist(),
            "base_modes": list(self.base_modes),
        }

    @classmethod
    def from_json(cls, data: dict) -> ModeGraph:
        return cls(tuple(data["names"]), np.asarray(data["allowed"], dtype=bool), tuple(data["base_modes"]))


def three_mode_graph(allow_keep_to_change: bool = False) -> ModeGraph:
    """The study's graph over KEEP, PREPARE, CHANGE."""
    allowed = np.eye(3, dtype=bool)
    allowed[KEEP, PREPARE] = allowed[PREPARE, CHANGE] = allowed[PREPARE, KEEP] = allowed[CHANGE, KEEP] = True
    allowed[KEEP, CHANGE] = allow_keep_to_change
    return ModeGraph(("KEEP", "PREPARE", "CHANGE"), allowed, (KEEP, PREPARE, CHANGE))


def six_mode_graph(allow_keep_to_change: bool = False) -> ModeGraph:
    """Three modes for each lane of a two-lane road: ``*_RIGHT`` start in the right lane, ``*_LEFT`` in the left.

    A change from the right lane ends in ``KEEP_LEFT`` and vice versa.
    """
    names = ("KEEP_RIGHT", "PREPARE_RIGHT", "CHANGE_RIGHT", "KEEP_LEFT", "PREPARE_LEFT", "CHANGE_LEFT")
    allowed = np.eye(6, dtype=bool)
    for base, other in ((0, 3), (3, 0)):
        keep, prepare, change = base, base + 1, base + 2
        allowed[keep, prepare] = allowed[prepare, change] = allowed[prepare, keep] = True
        allowed[change, other] = True
        allowed[keep, change] = allow_keep_to_change
    return ModeGraph(names, allowed, (KEEP, PREPARE, CHANGE) * 2)
