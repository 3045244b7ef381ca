"""The study's mode figure: the modes of a ``ModeGraph`` as boxes and its allowed transitions as arrows."""

from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.patches import FancyArrowPatch, FancyBboxPatch

from hybrid.core.modes import ModeGraph
from hybrid.study.figures._common import closes_on_error, figure_or_file
from hybrid.study.figures.style import MODE_COLOURS

_HALF_W, _HALF_H = 0.8, 0.32
"""Half width and half height of a mode's box in the mode diagram (axes units)."""


def _mode_positions(n_modes: int) -> tuple[np.ndarray, np.ndarray]:
    """Node centres ``[K, 2]`` and the side ``[K]`` (+1 up, -1 down) where each node's self loop goes.

    Multiples of three sit in rows of three, every other row reversed so that a six-mode cycle closes (loops
    above even rows, below odd ones); other counts on a circle (loops above).
    """
    if n_modes % 3 == 0:
        positions, sides = [], []
        for k in range(n_modes):
            row, col = divmod(k, 3)
            if row % 2:
                col = 2 - col
            positions.append((2.2 * col, -1.9 * row))
            sides.append(-1.0 if row % 2 else 1.0)
        return np.asarray(positions, dtype=float), np.asarray(sides)
    angle = np.pi / 2 - 2 * np.pi * np.arange(n_modes) / n_modes
    radius = max(2.0, 0.55 * n_modes)
    return radius * np.stack([np.cos(angle), np.sin(angle)], axis=1), np.ones(n_modes)


def _crosses_other_node(xy: np.ndarray, i: int, j: int) -> bool:
    """Whether the straight segment between the centres of nodes i and j passes through another node's box."""
    points = xy[i] + np.linspace(0.0, 1.0, 101)[:, None] * (xy[j] - xy[i])
    for m in range(xy.shape[0]):
        if m in (i, j):
            continue
        inside = (np.abs(points[:, 0] - xy[m, 0]) <= _HALF_W + 0.05) & (
            np.abs(points[:, 1] - xy[m, 1]) <= _HALF_H + 0.05
        )
        if inside.any():
            return True
    return False


def _boundary(centre: np.ndarray, direction: np.ndarray) -> np.ndarray:
    """Point a little outside a node's box, on the ray from its centre along ``direction``."""
    d = direction / np.linalg.norm(direction)
    scale = min(_HALF_W / max(abs(d[0]), 1e-9), _HALF_H / max(abs(d[1]), 1e-9))
    return centre + d * (scale + 0.04)


def _checked_graph(graph) -> tuple[tuple[str, ...], np.ndarray, tuple]:
    """``(names [K], allowed [K, K], base_modes [K])`` of ``graph``, or an error naming what is wrong."""
    if not isinstance(graph, ModeGraph):
        raise TypeError(f"graph must be a ModeGraph (hybrid.core.modes), got {type(graph).__name__}")
    names = tuple(str(n) for n in graph.names)
    k = len(names)
    allowed = np.asarray(graph.allowed)
    if k < 1:
        raise ValueError("graph.names is empty: a mode graph needs at least one mode")
    if allowed.shape != (k, k):
        raise ValueError(f"graph.allowed must have shape [{k}, {k}] (one row per name), got {list(allowed.shape)}")
    if allowed.dtype != np.bool_:
        raise ValueError(f"graph.allowed must be a bool array, got dtype {allowed.dtype}")
    base = tuple(graph.base_modes)
    if len(base) != k:
        raise ValueError(f"graph.base_modes must have one entry per mode ({k}), got {len(base)}")
    return names, allowed, base


def _draw_mode_box(ax, centre: np.ndarray, name: str, base_mode) -> None:
    """A mode as a rounded box (gid ``"node:<name>"``) in its base mode's colour, with its name inside."""
    colour = MODE_COLOURS[int(base_mode)] if 0 <= int(base_mode) < len(MODE_COLOURS) else "white"
    box = FancyBboxPatch(
        (centre[0] - _HALF_W, centre[1] - _HALF_H),
        2 * _HALF_W,
        2 * _HALF_H,
        boxstyle="round,pad=0.02,rounding_size=0.25",
        facecolor=colour,
        edgecolor="black",
        lw=1.2,
        zorder=2,
        gid=f"node:{name}",
    )
    ax.add_patch(box)
    ax.text(centre[0], centre[1], name.replace("_", "\n"), ha="center", va="center", fontsize=9, zorder=3)


def _edge_ends(xy: np.ndarray, loop_side: np.ndarray, allowed: np.ndarray, i: int, j: int):
    """``(start [2], end [2], rad)`` of the arrow from mode i to mode j: straight between the boxes (beside the
    arrow back when there is one), or bent around a box in the way (``rad``: matplotlib's arc3 curvature)."""
    direction = xy[j] - xy[i]
    if _crosses_other_node(xy, i, j):
        # bend away from the loops: below a row whose loops are above, and the other way round
        centre_y = 0.5 * (xy[:, 1].max() + xy[:, 1].min())
        side = -loop_side[i]
        depth = 0.3 if (allowed[j, i] and i > j) else 0.15
        if xy.shape[0] > 3 and side * (xy[i, 1] - centre_y) < 0:
            depth = 0.12  # into the gap between rows: stay shallow
        start = xy[i] + np.array([0.15 * np.sign(direction[0]), side * (_HALF_H + 0.04)])
        end = xy[j] + np.array([-0.15 * np.sign(direction[0]), side * (_HALF_H + 0.04)])
        return start, end, -side * depth * np.sign(direction[0])
    start, end = _boundary(xy[i], direction), _boundary(xy[j], -direction)
    if allowed[j, i]:
        normal = np.array([-direction[1], direction[0]]) / np.linalg.norm(direction)
        start, end = start + 0.11 * normal, end + 0.11 * normal
    return start, end, 0.0


def _draw_self_loop(ax, centre: np.ndarray, side: float, name: str) -> None:
    """A mode's transition to itself as a small loop (gid ``"loop:<name>"``) above (``side`` +1) or below (-1)."""
    foot = centre + np.array([0.0, side * (_HALF_H + 0.02)])
    loop = FancyArrowPatch(
        foot + np.array([-0.28 * side, 0.0]),
        foot + np.array([0.28 * side, 0.0]),
        arrowstyle="-|>",
        mutation_scale=11,
        connectionstyle="arc3,rad=-1.6",
        color="dimgrey",
        lw=1.0,
        zorder=1,
        gid=f"loop:{name}",
    )
    ax.add_patch(loop)


@closes_on_error
def plot_mode_diagram(graph: ModeGraph, path=None, *, self_loops: bool = True, title: str | None = None):
    """The modes of ``graph`` as nodes and its allowed transitions as arrows (the study's mode figure).

    Args:
        graph: a ``ModeGraph`` (``three_mode_graph()``, ``six_mode_graph()`` or any other): ``names`` ``[K]``,
            ``allowed`` ``[K, K]`` bool, ``base_modes`` ``[K]`` (KEEP, PREPARE or CHANGE; colours the nodes).
        path: where to write the PNG; None returns the figure.
        self_loops: draw the transitions of a mode to itself as small loops.
        title: figure title.

    Each arrow is a ``FancyArrowPatch`` whose gid is ``"edge:<from>-><to>"`` (``"loop:<mode>"`` for a self
    loop), exactly one per allowed transition. The two directions between a pair of modes run side by side; an
    edge that would cross another mode's box bends around it.
    """
    names, allowed, base = _checked_graph(graph)
    k = len(names)
    xy, loop_side = _mode_positions(k)
    span = xy.max(axis=0) - xy.min(axis=0)
    fig, ax = plt.subplots(figsize=(max(6.0, 1.6 * (span[0] + 2.4)), max(2.6, 1.6 * (span[1] + 2.2))))
    for i, name in enumerate(names):
        _draw_mode_box(ax, xy[i], name, base[i])
    for i in range(k):
        for j in range(k):
            if not allowed[i, j] or i == j:
                continue
            start, end, rad = _edge_ends(xy, loop_side, allowed, i, j)
            arrow = FancyArrowPatch(
                start,
                end,
                arrowstyle="-|>",
                mutation_scale=14,
                connectionstyle=f"arc3,rad={rad:.3f}",
                color="black",
                lw=1.3,
                zorder=1,
                gid=f"edge:{names[i]}->{names[j]}",
            )
            ax.add_patch(arrow)
        if self_loops and allowed[i, i]:
            _draw_self_loop(ax, xy[i], loop_side[i], names[i])
    ax.set_xlim(xy[:, 0].min() - 1.2, xy[:, 0].max() + 1.2)
    ax.set_ylim(xy[:, 1].min() - 1.1, xy[:, 1].max() + 1.1)
    ax.set_aspect("equal")
    ax.axis("off")
    n_edges = int(np.sum(allowed & ~np.eye(k, dtype=bool)))
    ax.set_title(title or f"Modes of intent and their transitions ({k} modes, {n_edges} switches)")
    return figure_or_file(fig, path)
