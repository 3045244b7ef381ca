"""Figures of the study's reproduction, drawn from what ``hybrid.metrics`` returns.

Each figure is a function ``plot_xxx(..., path=None)`` that returns the matplotlib figure, or, given ``path``,
writes it as a PNG atomically (``hybrid.study.plots.save_figure``) and returns the path. The inputs are the tables of
``hybrid.metrics`` as they come; a table that is empty or lacks a column gets a ``ValueError`` naming the
argument and the column, a wrong type a ``TypeError``.

* ``plot_mode_diagram``: the modes and the allowed transitions of a ``ModeGraph`` (the study's mode figure).
* ``plot_feature_grid``: the three feature slots around the ego car E, ego in the right lane and mirrored in
  the left lane, with the detection radius (the study's ordering figure).
* ``plot_lateral_offset_pdfs``: densities of the lateral offset in KEEP vs PREPARE (``lateral_offset_densities``)
  with the KS test (``lateral_offset_ks``), pooled or one panel per driver.
* ``plot_timing_distributions``: distributions of T_P, dT_P, dT_LC (and TTC/THW at the label transitions) from
  ``label_timing(...).lane_changes``, pooled or per driver.
* ``plot_driver_accuracy``: per-driver accuracy and balanced accuracy of several models (``frame_report`` rows
  with a ``model`` column).
* ``plot_confusion_matrices``: row-normalised confusion matrices (``confusion_table``), white = 1, black = 0.
* ``plot_horizon_curves``: recall of PREPARE/CHANGE against the time to the lane exit (``horizon_recall``).
* ``plot_reliability``: reliability diagrams (``reliability_diagram``) with bin counts and the ECE.
* ``plot_mode_calibration``: one-vs-rest calibration curves per mode (``mode_calibration_curves``).
* ``plot_scenario_accuracy``: accuracy by scenario, vehicles within 50 m (``scenario_accuracy_table``).
"""

from __future__ import annotations

import functools
from collections.abc import Mapping, Sequence

import matplotlib
import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
from matplotlib.patches import FancyArrowPatch, FancyBboxPatch, Patch, Rectangle

from dynamics.controllers import MODE_NAMES
from dynamics.road import Road, check_road
from hybrid.core.features import FeatureSpec
from hybrid.core.modes import ModeGraph
from hybrid.metrics.timing import METRIC_UNITS, PAPER_TABLE_ONE, TIMING_METRICS
from hybrid.study.plots import MODE_COLOURS, save_figure

__all__ = [
    "plot_confusion_matrices",
    "plot_driver_accuracy",
    "plot_feature_grid",
    "plot_horizon_curves",
    "plot_lateral_offset_pdfs",
    "plot_mode_calibration",
    "plot_mode_diagram",
    "plot_reliability",
    "plot_scenario_accuracy",
    "plot_timing_distributions",
]

METRIC_LABELS = {
    "T_P": r"$T_P$",
    "dT_P": r"$\Delta T_P$",
    "dT_LC": r"$\Delta T_{LC}$",
    "TTC_P": r"$TTC_P$",
    "TTC_LC": r"$TTC_{LC}$",
    "THW_P": r"$THW_P$",
    "THW_LC": r"$THW_{LC}$",
}
"""How the study writes the timing metrics."""

SLOT_COLOURS = ("#9ecae1", "#fdae6b", "#a1d99b")
"""Fill of the feature slots 1 (lead), 2 (other lane ahead), 3 (other lane behind)."""

HORIZON_COLUMNS = ("time_to_exit_low", "time_to_exit_high", "recall")
RELIABILITY_COLUMNS = ("bin_low", "bin_high", "count", "confidence", "accuracy")
CALIBRATION_COLUMNS = ("mode", "predicted_probability", "observed_frequency")
DENSITY_COLUMNS = ("bin_low", "bin_high")


# --- checks -------------------------------------------------------------------------------------------------------


def _check_table(table, name: str, columns: Sequence[str] = (), *, what: str = "") -> pd.DataFrame:
    """``table`` as a non-empty DataFrame holding ``columns``, or a ``TypeError``/``ValueError`` naming ``name``."""
    source = f" (the table {what} returns)" if what else ""
    if not isinstance(table, pd.DataFrame):
        raise TypeError(f"{name} must be a pandas DataFrame{source}, got {type(table).__name__}")
    missing = [c for c in columns if c not in table.columns]
    if missing:
        raise ValueError(f"{name} lacks the column {missing[0]!r}{source}; it has {list(map(str, table.columns))}")
    if table.empty:
        raise ValueError(f"{name} is empty: it needs at least one row{source}")
    return table


def _check_tables(tables, name: str, columns: Sequence[str] = (), *, what: str = "") -> dict[str, pd.DataFrame]:
    """A non-empty ``{model: DataFrame}`` mapping, each table checked as in ``_check_table``."""
    if not isinstance(tables, Mapping):
        raise TypeError(f"{name} must be a dict {{model name: DataFrame}}, got {type(tables).__name__}")
    if not tables:
        raise ValueError(f"{name} is empty: it needs at least one model")
    return {str(k): _check_table(v, f"{name}[{k!r}]", columns, what=what) for k, v in tables.items()}


def _numeric(table: pd.DataFrame, column: str, name: str, *, allow_nan: bool = True) -> np.ndarray:
    try:
        values = table[column].to_numpy(dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{name}[{column!r}] must hold numbers, got dtype {table[column].dtype}") from err
    bad = np.isinf(values) if allow_nan else ~np.isfinite(values)
    if np.any(bad):
        i = int(np.flatnonzero(bad)[0])
        raise ValueError(
            f"{name}[{column!r}] must be finite{' or NaN' if allow_nan else ''}, got {values[i]} at row {i}"
        )
    return values


def _closes_on_error(function):
    """Close the figures ``function`` opened when it raises (bad input found while drawing, a failed write)."""

    @functools.wraps(function)
    def wrapper(*args, **kwargs):
        before = set(plt.get_fignums())
        try:
            return function(*args, **kwargs)
        except Exception:
            for number in set(plt.get_fignums()) - before:
                plt.close(number)
            raise

    return wrapper


def _finish(fig, path):
    if path is None:
        return fig
    return save_figure(fig, path)


def _grid(n: int, max_columns: int = 3, panel=(4.2, 3.6)):
    columns = min(n, max_columns)
    rows = -(-n // columns)
    fig, axes = plt.subplots(
        rows, columns, figsize=(panel[0] * columns, panel[1] * rows), squeeze=False, layout="constrained"
    )
    flat = axes.ravel()
    for ax in flat[n:]:
        ax.set_visible(False)
    return fig, flat[:n]


def _sorted(values) -> list:
    unique = list(pd.unique(pd.Series(values)))
    try:
        return sorted(unique)
    except TypeError:
        return unique


def _colours(n: int) -> list:
    cycle = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    return [cycle[i % len(cycle)] for i in range(n)]


# --- 1. modes -----------------------------------------------------------------------------------------------------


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


@_closes_on_error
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

    xy, loop_side = _mode_positions(k)
    span = xy.max(axis=0) - xy.min(axis=0)
    fig, ax = plt.subplots(figsize=(max(6.0, 1.6 * (span[0] + 2.4)), max(2.6, 1.6 * (span[1] + 2.2))))
    for i, name in enumerate(names):
        colour = MODE_COLOURS[int(base[i])] if 0 <= int(base[i]) < len(MODE_COLOURS) else "white"
        box = FancyBboxPatch(
            (xy[i, 0] - _HALF_W, xy[i, 1] - _HALF_H),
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
        ax.text(xy[i, 0], xy[i, 1], name.replace("_", "\n"), ha="center", va="center", fontsize=9, zorder=3)

    centre_y = 0.5 * (xy[:, 1].max() + xy[:, 1].min())
    for i in range(k):
        for j in range(k):
            if not allowed[i, j] or i == j:
                continue
            direction = xy[j] - xy[i]
            if _crosses_other_node(xy, i, j):
                # bend away from the loops: below a row whose loops are above, and the other way round
                side = -loop_side[i]
                depth = 0.3 if (allowed[j, i] and i > j) else 0.15
                if k > 3 and side * (xy[i, 1] - centre_y) < 0:
                    depth = 0.12  # into the gap between rows: stay shallow
                start = xy[i] + np.array([0.15 * np.sign(direction[0]), side * (_HALF_H + 0.04)])
                end = xy[j] + np.array([-0.15 * np.sign(direction[0]), side * (_HALF_H + 0.04)])
                rad = -side * depth * np.sign(direction[0])
            else:
                start, end = _boundary(xy[i], direction), _boundary(xy[j], -direction)
                if allowed[j, i]:
                    normal = np.array([-direction[1], direction[0]]) / np.linalg.norm(direction)
                    start, end = start + 0.11 * normal, end + 0.11 * normal
                rad = 0.0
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
            foot = xy[i] + np.array([0.0, loop_side[i] * (_HALF_H + 0.02)])
            loop = FancyArrowPatch(
                foot + np.array([-0.28 * loop_side[i], 0.0]),
                foot + np.array([0.28 * loop_side[i], 0.0]),
                arrowstyle="-|>",
                mutation_scale=11,
                connectionstyle="arc3,rad=-1.6",
                color="dimgrey",
                lw=1.0,
                zorder=1,
                gid=f"loop:{names[i]}",
            )
            ax.add_patch(loop)
    ax.set_xlim(xy[:, 0].min() - 1.2, xy[:, 0].max() + 1.2)
    ax.set_ylim(xy[:, 1].min() - 1.1, xy[:, 1].max() + 1.1)
    ax.set_aspect("equal")
    ax.axis("off")
    n_edges = int(np.sum(allowed & ~np.eye(k, dtype=bool)))
    ax.set_title(title or f"Modes of intent and their transitions ({k} modes, {n_edges} switches)")
    return _finish(fig, path)


# --- 2. feature grid ----------------------------------------------------------------------------------------------


def _draw_road(ax, spec: FeatureSpec, road: Road, ego_lane: int, label: str) -> None:
    radius = spec.detection_radius
    width = road.lane_width
    other_lane = ego_lane + 1 if ego_lane + 1 < road.n_lanes else ego_lane - 1
    lanes = sorted((ego_lane, other_lane))
    low, high = lanes[0] * width, (lanes[1] + 1) * width
    ego_y = (ego_lane + 0.5) * width
    other_y = (other_lane + 0.5) * width
    reach = 1.15 * radius
    ax.axhspan(low, high, color="#eeeeee", zorder=0)
    ax.axhline(low, color="black", lw=1.5)
    ax.axhline(high, color="black", lw=1.5)
    ax.axhline(max(lanes) * width, color="black", lw=1.2, ls=(0, (8, 6)))

    car_w = 1.8
    cells = (
        (1, ego_y, 0.0, radius),
        (2, other_y, 0.0, radius),
        (3, other_y, -radius, 0.0),
    )
    for slot, centre, x0, x1 in cells:
        cell = Rectangle(
            (x0, centre - 0.5 * width + 0.15),
            x1 - x0,
            width - 0.3,
            facecolor=SLOT_COLOURS[slot - 1],
            edgecolor="none",
            alpha=0.55,
            zorder=1,
            gid=f"slot{slot}",
        )
        ax.add_patch(cell)
        ax.text(0.5 * (x0 + x1), centre, str(slot), ha="center", va="center", fontsize=15, weight="bold", zorder=4)
    # example neighbours, one per slot
    for x, y in ((0.25 * radius, ego_y), (0.72 * radius, other_y), (-0.28 * radius, other_y)):
        ax.add_patch(
            Rectangle(
                (x - 0.5 * spec.neighbour_length, y - 0.5 * car_w),
                spec.neighbour_length,
                car_w,
                facecolor="dimgrey",
                edgecolor="black",
                zorder=3,
            )
        )
    ax.add_patch(
        Rectangle(
            (-0.5 * spec.ego_length, ego_y - 0.5 * car_w),
            spec.ego_length,
            car_w,
            facecolor="#d62728",
            edgecolor="black",
            zorder=3,
            gid="ego",
        )
    )
    ax.text(0.0, ego_y, "E", ha="center", va="center", color="white", weight="bold", fontsize=10, zorder=5)
    ax.axvline(0.0, color="black", lw=0.8, ls=":", zorder=2)
    # the detection circle where it meets the road (metres on both axes, so it looks flattened)
    y = np.linspace(low, high, 60)
    x = np.sqrt(np.maximum(radius**2 - (y - ego_y) ** 2, 0.0))
    ax.plot(
        np.concatenate([x, [np.nan], -x]),
        np.concatenate([y, [np.nan], y]),
        color="#d62728",
        lw=1.3,
        ls="--",
        zorder=2,
        gid="detection",
        label=f"detection radius {radius:g} m",
    )
    ax.annotate(
        "",
        xy=(radius, ego_y - 0.3 * width),
        xytext=(0.0, ego_y - 0.3 * width),
        arrowprops={"arrowstyle": "->", "color": "#d62728", "lw": 1.0},
        zorder=2,
    )
    ax.text(
        0.5 * radius,
        ego_y - 0.42 * width,
        f"{radius:g} m",
        ha="center",
        va="center",
        fontsize=7,
        color="#d62728",
        zorder=4,
    )
    ax.text(-reach + 1.0, ego_y, "ego lane", ha="left", va="center", fontsize=8, color="dimgrey")
    ax.text(-reach + 1.0, other_y, "other lane", ha="left", va="center", fontsize=8, color="dimgrey")
    ax.set_xlim(-reach, reach)
    ax.set_ylim(low - 0.3, high + 0.3)
    ax.set_ylabel("y [m]")
    ax.set_title(label, fontsize=10)


@_closes_on_error
def plot_feature_grid(spec: FeatureSpec = FeatureSpec(), path=None, *, road: Road = Road(), title: str | None = None):
    """The study's ordering of the feature vector: three slots around the ego car E on a two-lane road.

    Slot 1 is the lead in the ego's lane, slot 2 the other lane ahead of the ego's mid-point, slot 3 the other
    lane behind it, each only within ``spec.detection_radius`` (centre to centre). The top panel has the ego in
    the right lane (lane 0, at the bottom: y points left), the bottom panel its mirror with the ego in the left
    lane, where the other lane is on the right.

    Args:
        spec: the feature configuration (its ``detection_radius`` [m], ``ego_length`` and ``neighbour_length``
            [m] set the drawing).
        path: where to write the PNG; None returns the figure.
        road: the road; its ``lane_width`` [m] sets the drawing, and it needs at least two lanes.
        title: figure title.

    The slot cells are ``Rectangle`` patches with gids ``"slot1"``, ``"slot2"``, ``"slot3"``, the ego ``"ego"``
    and the detection boundary a line with gid ``"detection"``.
    """
    if not isinstance(spec, FeatureSpec):
        raise TypeError(f"spec must be a FeatureSpec (hybrid.core.features), got {type(spec).__name__}")
    spec.check()
    check_road(road)
    if road.n_lanes < 2:
        raise ValueError(
            f"road.n_lanes must be >= 2 for the feature grid (an ego lane and another), got {road.n_lanes}"
        )
    fig, axes = plt.subplots(2, 1, figsize=(9.0, 4.8), sharex=True, layout="constrained")
    _draw_road(axes[0], spec, road, 0, "ego in the right lane")
    _draw_road(axes[1], spec, road, 1, "ego in the left lane (mirrored)")
    axes[1].set_xlabel("longitudinal distance from the ego's mid-point d [m]")
    handles = [
        Patch(color=c, alpha=0.55, label=n)
        for c, n in zip(
            SLOT_COLOURS, ("1: lead, own lane", "2: other lane, ahead", "3: other lane, behind"), strict=True
        )
    ]
    handles.append(
        matplotlib.lines.Line2D([], [], color="#d62728", ls="--", label=f"{spec.detection_radius:g} m radius")
    )
    fig.legend(handles=handles, loc="outside lower center", ncol=4, fontsize=8, frameon=False)
    fig.suptitle(title or "Ordering of the feature vector around the ego vehicle E")
    return _finish(fig, path)


# --- 3. lateral offsets -------------------------------------------------------------------------------------------


def _ks_text(ks, name: str) -> str:
    try:
        statistic, pvalue = float(ks.statistic), float(ks.pvalue)
    except (AttributeError, TypeError, ValueError) as err:
        raise TypeError(f"{name} must be the KSResult lateral_offset_ks returns, got {type(ks).__name__}") from err
    text = f"KS D = {statistic:.3f}, p = {pvalue:.2g}"
    n_first, n_second = getattr(ks, "n_first", None), getattr(ks, "n_second", None)
    if n_first is not None and n_second is not None:
        text += f" (n = {int(n_first)} vs {int(n_second)})"
    return text


@_closes_on_error
def plot_lateral_offset_pdfs(
    densities, ks=None, path=None, *, modes: Sequence[str] = MODE_NAMES, title: str | None = None
):
    """Empirical densities of the lateral offset from the lane centre, KEEP vs PREPARE (and CHANGE if present).

    Args:
        densities: what ``metrics.lateral_offset_densities`` returns, a DataFrame with ``bin_low``, ``bin_high``
            [m] and a density column [1/m] per mode name; or a dict ``{driver: DataFrame}`` for one panel per
            driver.
        ks: optional ``metrics.lateral_offset_ks`` result (``KSResult``: ``statistic``, ``pvalue``, ``n_first``,
            ``n_second``, ``median_first``, ``median_second``), or a dict ``{driver: KSResult}`` matching the
            panels (drivers may be missing); shown in the panel title, its medians as dotted lines.
        path: where to write the PNG; None returns the figure.
        modes: density columns to draw, in order; the first two (KEEP and PREPARE) must be present, the rest are
            drawn when present and not all NaN (a mode without frames is NaN).
        title: figure title.

    Each density is a ``StepPatch`` (``ax.stairs``) labelled with its mode.
    """
    modes = [str(m) for m in modes]
    if len(modes) < 2:
        raise ValueError(f"modes must name at least two density columns, got {modes}")
    if isinstance(densities, pd.DataFrame):
        panels = {None: densities}
        if ks is not None and isinstance(ks, Mapping):
            raise TypeError("ks must be one KSResult when densities is one DataFrame (a dict goes with a dict)")
        ks_of = {None: ks}
    elif isinstance(densities, Mapping):
        if not densities:
            raise ValueError("densities is empty: it needs at least one driver's table")
        panels = dict(densities)
        if ks is not None and not isinstance(ks, Mapping):
            raise TypeError("ks must be a dict {driver: KSResult} when densities is a dict of drivers")
        ks_of = dict(ks or {})
        unknown = [d for d in ks_of if d not in panels]
        if unknown:
            raise ValueError(f"ks has driver {unknown[0]!r}, which densities lacks")
    else:
        raise TypeError(
            f"densities must be the DataFrame lateral_offset_densities returns, got {type(densities).__name__}"
        )

    fig, axes = _grid(len(panels))
    colours = dict(zip(modes, _colours(len(modes)), strict=True))
    for ax, (driver, table) in zip(axes, panels.items(), strict=True):
        name = "densities" if driver is None else f"densities[{driver!r}]"
        table = _check_table(table, name, [*DENSITY_COLUMNS, *modes[:2]], what="lateral_offset_densities")
        low, high = (
            _numeric(table, "bin_low", name, allow_nan=False),
            _numeric(table, "bin_high", name, allow_nan=False),
        )
        edges = np.append(low, high[-1])
        if np.any(np.diff(edges) <= 0) or not np.allclose(low[1:], high[:-1]):
            raise ValueError(f"{name} must have contiguous increasing bins (bin_high[i] == bin_low[i + 1])")
        for mode in modes:
            if mode not in table.columns:
                continue
            values = _numeric(table, mode, name)
            if np.all(np.isnan(values)):
                continue
            ax.stairs(values, edges, label=mode, color=colours[mode], lw=1.6, fill=False)
            ax.stairs(values, edges, color=colours[mode], alpha=0.15, fill=True)
        result = ks_of.get(driver)
        heading = "" if driver is None else f"driver {driver}"
        if result is not None:
            ks_name = "ks" if driver is None else f"ks[{driver!r}]"
            text = _ks_text(result, ks_name)
            heading = f"{heading}\n{text}" if heading else text
            for attr, mode in (("median_first", modes[0]), ("median_second", modes[1])):
                median = getattr(result, attr, None)
                if median is not None and np.isfinite(median):
                    ax.axvline(float(median), color=colours[mode], ls=":", lw=1.2)
        ax.set_title(heading, fontsize=9)
        ax.set_xlabel("lateral offset from the lane centre [m]")
        ax.set_ylabel("density [1/m]")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(title or "Lateral offset in lane keeping vs preparing to change lanes")
    return _finish(fig, path)


# --- 4. timing ----------------------------------------------------------------------------------------------------


@_closes_on_error
def plot_timing_distributions(
    rows,
    path=None,
    *,
    metrics: Sequence[str] = ("T_P", "dT_P", "dT_LC"),
    by_driver: bool | None = None,
    bins: int = 15,
    show_paper: bool = True,
    title: str | None = None,
):
    """Empirical distributions of the study's timing metrics over lane changes (its timing figure).

    Args:
        rows: ``label_timing(...).lane_changes`` or ``lane_change_timing(...).lane_changes``: one row per lane
            change with the ``metrics`` columns (NaN where a lane change lacks the label; left out) and, for
            per-driver curves, ``driver``.
        path: where to write the PNG; None returns the figure.
        metrics: which of ``TIMING_METRICS`` to draw, one panel each (``T_P``, ``dT_P``, ``dT_LC`` [s] by
            default; add ``TTC_P``, ``TTC_LC`` [s], ``THW_P``, ``THW_LC`` [1/s] for the features at the
            transitions).
        by_driver: one curve per driver (needs ``driver``); None: per driver when ``rows`` has ``driver``.
        bins: number of histogram bins, shared by the drivers of a panel.
        show_paper: mark the study's Table I mean as a dashed vertical line.
        title: figure title.

    Each curve is a density histogram (``StepPatch``) labelled with the driver and its number of values; a
    panel without values says so.
    """
    metrics = [str(m) for m in metrics]
    if not metrics:
        raise ValueError("metrics is empty: name at least one of " + ", ".join(TIMING_METRICS))
    unknown = [m for m in metrics if m not in TIMING_METRICS]
    if unknown:
        raise ValueError(f"metrics must be among {TIMING_METRICS}, got {unknown[0]!r}")
    if not isinstance(bins, (int, np.integer)) or isinstance(bins, bool) or bins < 1:
        raise ValueError(f"bins must be an integer >= 1, got {bins!r}")
    if by_driver is None:
        by_driver = isinstance(rows, pd.DataFrame) and "driver" in rows.columns
    needed = [*metrics, "driver"] if by_driver else metrics
    rows = _check_table(rows, "rows", needed, what="label_timing(...).lane_changes")
    groups = _sorted(rows["driver"]) if by_driver else [None]
    colours = _colours(len(groups))

    fig, axes = _grid(len(metrics), panel=(4.2, 3.4))
    for ax, metric in zip(axes, metrics, strict=True):
        values = _numeric(rows, metric, "rows")
        finite = np.isfinite(values)
        unit = METRIC_UNITS[metric]
        ax.set_xlabel(f"{METRIC_LABELS[metric]} [{unit}]")
        ax.set_ylabel(f"density [1/{unit}]" if unit == "s" else "density [s]")
        ax.grid(alpha=0.3)
        if not finite.any():
            ax.text(0.5, 0.5, "no values", transform=ax.transAxes, ha="center", va="center", color="grey")
            continue
        edges = np.histogram_bin_edges(values[finite], bins=int(bins))
        for colour, group in zip(colours, groups, strict=True):
            member = finite if group is None else finite & (rows["driver"] == group).to_numpy()
            if not member.any():
                continue
            density = np.histogram(values[member], bins=edges, density=True)[0]
            label = f"{'all' if group is None else f'driver {group}'} (n={int(member.sum())})"
            ax.stairs(
                density,
                edges,
                label=label,
                color=colour,
                lw=1.5,
                fill=group is None and len(groups) == 1,
                alpha=0.6 if len(groups) == 1 else 1.0,
            )
        if show_paper:
            ax.axvline(PAPER_TABLE_ONE[metric][0], color="black", ls="--", lw=1.0, label="study mean")
        ax.legend(fontsize=7)
    fig.suptitle(title or "Timing of the drivers' labels around the lane exit")
    return _finish(fig, path)


# --- 5. per-driver accuracy ---------------------------------------------------------------------------------------


def _grouped_bars(ax, table: pd.DataFrame, column: str, categories: list, models: list, colours: list) -> None:
    width = 0.8 / len(models)
    x = np.arange(len(categories))
    for m, (model, colour) in enumerate(zip(models, colours, strict=True)):
        sub = table[table["model"] == model].set_index("category")[column]
        heights = [float(sub.get(c, np.nan)) for c in categories]
        ax.bar(x - 0.4 + width * (m + 0.5), heights, width, label=str(model), color=colour, edgecolor="black", lw=0.5)
    ax.set_xticks(x, [str(c) for c in categories])


@_closes_on_error
def plot_driver_accuracy(table, path=None, *, metrics: Sequence[str] | None = None, title: str | None = None):
    """Per-driver accuracy (and balanced accuracy) of several models, grouped bars (the study's accuracy figure).

    Args:
        table: a long DataFrame, one row per (model, driver), with columns ``model``, ``driver`` and the
            ``metrics`` (fractions in [0, 1], as ``frame_report`` gives them; NaN leaves a gap). ``frame_report``
            rows with a ``model`` column added work as they are: without a ``driver`` column, the rows with
            ``grouping == "driver"`` are used and ``group`` is the driver.
        path: where to write the PNG; None returns the figure.
        metrics: score columns, one panel each; None: ``accuracy``, plus ``balanced_accuracy`` when present.
        title: figure title.

    Each panel holds one ``BarContainer`` per model (label = model), bars in sorted driver order.
    """
    table = _check_table(table, "table", ["model"], what="frame_report plus a model column")
    if "driver" in table.columns:
        long = table.assign(category=table["driver"])
    elif "grouping" in table.columns and "group" in table.columns:
        long = table[table["grouping"] == "driver"]
        if long.empty:
            raise ValueError("table has no rows with grouping == 'driver' (frame_report needs driver=...)")
        long = long.assign(category=long["group"])
    else:
        raise ValueError("table lacks the column 'driver' (or frame_report's 'grouping' and 'group')")
    if metrics is None:
        metrics = ["accuracy"] + (["balanced_accuracy"] if "balanced_accuracy" in long.columns else [])
    metrics = [str(m) for m in metrics]
    if not metrics:
        raise ValueError("metrics is empty: name at least one score column")
    _check_table(long, "table", metrics)
    duplicated = long.duplicated(["model", "category"])
    if duplicated.any():
        row = long[duplicated].iloc[0]
        raise ValueError(f"table has more than one row for model {row['model']!r}, driver {row['category']!r}")
    for metric in metrics:
        _numeric(long, metric, "table")
    models = list(pd.unique(long["model"]))
    drivers = _sorted(long["category"])
    colours = _colours(len(models))
    fig, axes = plt.subplots(
        1,
        len(metrics),
        figsize=(len(metrics) * max(5.0, 1.5 + 0.35 * len(drivers) * len(models)), 3.8),
        squeeze=False,
        layout="constrained",
    )
    for ax, metric in zip(axes[0], metrics, strict=True):
        _grouped_bars(ax, long, metric, drivers, models, colours)
        ax.set_xlabel("driver")
        ax.set_ylabel(metric.replace("_", " "))
        ax.set_ylim(0.0, 1.18)
        ax.set_yticks(np.linspace(0.0, 1.0, 6))
        ax.grid(axis="y", alpha=0.3)
        ax.legend(fontsize=8, loc="upper center", ncol=len(models), frameon=False)
    fig.suptitle(title or "Accuracy per driver")
    return _finish(fig, path)


# --- 6. confusion matrices ----------------------------------------------------------------------------------------


def _row_normalised(table: pd.DataFrame, name: str) -> np.ndarray:
    rows, columns = [str(i) for i in table.index], [str(c) for c in table.columns]
    if len(rows) != len(columns):
        raise ValueError(f"{name} must be square (true modes x predicted modes), got {len(rows)} x {len(columns)}")
    missing = [r for r in rows if r not in columns]
    if missing:
        raise ValueError(f"{name} lacks the column {missing[0]!r} (its rows are {rows})")
    table = table.copy()
    table.index, table.columns = rows, columns
    matrix = np.column_stack([_numeric(table, c, name, allow_nan=False) for c in rows])
    if np.any(matrix < 0):
        raise ValueError(f"{name} must hold counts or fractions >= 0")
    sums = matrix.sum(axis=1, keepdims=True)
    return np.where(sums > 0, matrix / np.where(sums > 0, sums, 1.0), 0.0)


@_closes_on_error
def plot_confusion_matrices(
    tables: Mapping[str, pd.DataFrame], path=None, *, annotate: bool = True, title: str | None = None
):
    """Row-normalised confusion matrices, one per model, in greyscale (white = 1, black = 0) as in the study.

    Args:
        tables: ``{model name: confusion_table(...)}``: square DataFrames, rows the true mode and columns the
            predicted mode, both by mode name (counts or any of ``confusion_table``'s normalisations; the rows
            are normalised here, so entry (i, j) is the fraction of mode i's frames predicted as j; a row
            without frames stays 0). Columns are put in the order of the rows.
        path: where to write the PNG; None returns the figure.
        annotate: write each entry in its cell.
        title: figure title.

    Each panel is one ``AxesImage`` whose data is the normalised matrix; its title has the mean of the
    diagonal over modes with frames (the balanced accuracy for ``normalize="true"``).
    """
    tables = _check_tables(tables, "tables", what="confusion_table")
    matrices = {model: _row_normalised(t, f"tables[{model!r}]") for model, t in tables.items()}
    fig, axes = _grid(len(matrices), panel=(3.6, 3.4))
    image = None
    for ax, (model, matrix) in zip(axes, matrices.items(), strict=True):
        names = [str(i) for i in tables[model].index]
        image = ax.imshow(matrix, cmap="gray", vmin=0.0, vmax=1.0, interpolation="nearest")
        k = matrix.shape[0]
        ax.set_xticks(range(k), names, rotation=30, ha="right", fontsize=8)
        ax.set_yticks(range(k), names, fontsize=8)
        ax.set_xlabel("predicted mode")
        ax.set_ylabel("true mode")
        if annotate:
            for i in range(k):
                for j in range(k):
                    ax.text(
                        j,
                        i,
                        f"{matrix[i, j]:.2f}",
                        ha="center",
                        va="center",
                        fontsize=9,
                        color="black" if matrix[i, j] > 0.5 else "white",
                    )
        with_frames = matrix.sum(axis=1) > 0
        recall = float(np.mean(np.diag(matrix)[with_frames])) if with_frames.any() else float("nan")
        ax.set_title(f"{model}\nmean recall {recall:.3f}", fontsize=10)
    fig.colorbar(image, ax=list(axes), shrink=0.8, label="fraction of the true mode's frames")
    fig.suptitle(title or "Normalised confusion matrices")
    return _finish(fig, path)


# --- 7. horizon curves --------------------------------------------------------------------------------------------


@_closes_on_error
def plot_horizon_curves(curves: Mapping[str, pd.DataFrame], path=None, *, title: str | None = None):
    """Recall of PREPARE or CHANGE (any non-KEEP prediction) against the time left to the lane exit, per model.

    Args:
        curves: ``{model name: horizon_recall(...)}``: DataFrames with ``time_to_exit_low``,
            ``time_to_exit_high`` [s] and ``recall`` (NaN for an empty bin: a gap); ``n_frames`` when present
            is drawn as bars in a lower panel.
        path: where to write the PNG; None returns the figure.
        title: figure title.

    One ``Line2D`` per model (label = model) at the bin centres; the time axis runs toward the exit (0 s at
    the right).
    """
    curves = _check_tables(curves, "curves", HORIZON_COLUMNS, what="horizon_recall")
    with_counts = all("n_frames" in c.columns for c in curves.values())
    if with_counts:
        fig, (ax, count_ax) = plt.subplots(
            2, 1, figsize=(7.0, 5.2), sharex=True, height_ratios=(3, 1), layout="constrained"
        )
    else:
        fig, ax = plt.subplots(figsize=(7.0, 4.0), layout="constrained")
        count_ax = None
    colours = _colours(len(curves))
    right = 0.0
    for colour, (model, curve) in zip(colours, curves.items(), strict=True):
        name = f"curves[{model!r}]"
        low = _numeric(curve, "time_to_exit_low", name, allow_nan=False)
        high = _numeric(curve, "time_to_exit_high", name, allow_nan=False)
        recall = _numeric(curve, "recall", name)
        if np.any(high <= low):
            raise ValueError(f"{name} must have time_to_exit_high > time_to_exit_low in every row")
        ax.plot(0.5 * (low + high), recall, marker="o", ms=3.5, lw=1.5, color=colour, label=model)
        right = max(right, float(high.max()))
        if count_ax is not None:
            counts = _numeric(curve, "n_frames", name)
            count_ax.stairs(counts, np.append(low, high[-1]), color=colour, lw=1.2)
    ax.set_xlim(right, 0.0)
    ax.set_ylim(0.0, 1.02)
    ax.set_ylabel("recall of PREPARE / CHANGE")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    bottom = count_ax if count_ax is not None else ax
    if count_ax is not None:
        count_ax.set_ylabel("frames")
        count_ax.grid(alpha=0.3)
    bottom.set_xlabel("time to lane exit [s]")
    fig.suptitle(title or "Anticipation: recall against the time left to the lane exit")
    return _finish(fig, path)


# --- 8. reliability -----------------------------------------------------------------------------------------------


@_closes_on_error
def plot_reliability(
    diagrams: Mapping[str, pd.DataFrame], path=None, *, ece: Mapping[str, float] | None = None, title: str | None = None
):
    """Reliability diagrams: accuracy of the most probable mode against its confidence, one line per model.

    Args:
        diagrams: ``{model name: reliability_diagram(...)}``: DataFrames with ``bin_low``, ``bin_high``,
            ``count``, ``confidence`` and ``accuracy`` (NaN in empty bins, which are left out).
        path: where to write the PNG; None returns the figure.
        ece: optional ``{model name: expected_calibration_error(...)}``, shown in the legend of the models it
            names (entries of models not in ``diagrams`` are ignored, so one dict of every model's ECE serves).
        title: figure title.

    The upper panel has one ``Line2D`` per model (label starting with the model name) through the non-empty
    bins and the diagonal (gid ``"diagonal"``); the lower one the frames per bin (log scale).
    """
    diagrams = _check_tables(diagrams, "diagrams", RELIABILITY_COLUMNS, what="reliability_diagram")
    if ece is not None:
        if not isinstance(ece, Mapping):
            raise TypeError(f"ece must be a dict {{model name: ECE}}, got {type(ece).__name__}")
        given = {str(k): v for k, v in ece.items()}
        ece = {}
        for model in diagrams:
            if model in given:
                try:
                    ece[model] = float(given[model])
                except (TypeError, ValueError) as err:
                    raise TypeError(f"ece[{model!r}] must be a number, got {type(given[model]).__name__}") from err
    fig, (ax, count_ax) = plt.subplots(
        2, 1, figsize=(5.6, 6.4), sharex=True, height_ratios=(3, 1), layout="constrained"
    )
    ax.plot([0.0, 1.0], [0.0, 1.0], color="grey", ls="--", lw=1.0, gid="diagonal", label="perfect calibration")
    for colour, (model, diagram) in zip(_colours(len(diagrams)), diagrams.items(), strict=True):
        name = f"diagrams[{model!r}]"
        low = _numeric(diagram, "bin_low", name, allow_nan=False)
        high = _numeric(diagram, "bin_high", name, allow_nan=False)
        count = _numeric(diagram, "count", name, allow_nan=False)
        confidence = _numeric(diagram, "confidence", name)
        accuracy = _numeric(diagram, "accuracy", name)
        filled = (count > 0) & np.isfinite(confidence) & np.isfinite(accuracy)
        label = model
        if ece is not None and model in ece:
            label = f"{model} (ECE {ece[model]:.3f})"
        ax.plot(confidence[filled], accuracy[filled], marker="o", ms=4, lw=1.5, color=colour, label=label)
        count_ax.stairs(np.where(count > 0, count, np.nan), np.append(low, high[-1]), color=colour, lw=1.2)
    ax.set_xlim(0.0, 1.0)
    ax.set_ylim(0.0, 1.02)
    ax.set_ylabel("observed accuracy")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="upper left")
    count_ax.set_yscale("log")
    count_ax.set_xlabel("confidence (largest predicted probability)")
    count_ax.set_ylabel("frames")
    count_ax.grid(alpha=0.3)
    fig.suptitle(title or "Reliability of the predicted mode probabilities")
    return _finish(fig, path)


@_closes_on_error
def plot_mode_calibration(curves: Mapping[str, pd.DataFrame], path=None, *, title: str | None = None):
    """One-vs-rest calibration curves: a panel per mode, one line per model.

    Args:
        curves: ``{model name: mode_calibration_curves(...)}``: DataFrames with ``mode`` (name),
            ``predicted_probability`` and ``observed_frequency``.
        path: where to write the PNG; None returns the figure.
        title: figure title.

    Panels follow the modes in order of first appearance; each has the diagonal and a ``Line2D`` per model.
    """
    curves = _check_tables(curves, "curves", CALIBRATION_COLUMNS, what="mode_calibration_curves")
    modes = list(pd.unique(pd.concat([c["mode"] for c in curves.values()], ignore_index=True)))
    fig, axes = _grid(len(modes), panel=(3.6, 3.6))
    colours = _colours(len(curves))
    for ax, mode in zip(axes, modes, strict=True):
        ax.plot([0.0, 1.0], [0.0, 1.0], color="grey", ls="--", lw=1.0, gid="diagonal")
        for colour, (model, curve) in zip(colours, curves.items(), strict=True):
            name = f"curves[{model!r}]"
            sub = curve[curve["mode"] == mode]
            if sub.empty:
                continue
            ax.plot(
                _numeric(sub, "predicted_probability", name),
                _numeric(sub, "observed_frequency", name),
                marker="o",
                ms=3.5,
                lw=1.4,
                color=colour,
                label=model,
            )
        ax.set_xlim(0.0, 1.0)
        ax.set_ylim(0.0, 1.02)
        ax.set_aspect("equal", adjustable="box")
        ax.set_title(str(mode), fontsize=10)
        ax.set_xlabel("predicted probability")
        ax.set_ylabel("observed frequency")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="upper left")
    fig.suptitle(title or "Calibration of each mode's probability (one vs rest)")
    return _finish(fig, path)


# --- 9. scenarios -------------------------------------------------------------------------------------------------


@_closes_on_error
def plot_scenario_accuracy(table, path=None, *, title: str | None = None):
    """Accuracy [%] overall and by scenario (vehicles within 50 m of the ego: 1, 2, 3), grouped bars per model.

    Args:
        table: what ``scenario_accuracy_table`` returns: indexed by method (or with a ``method`` column),
            columns ``Overall`` and ``Scen. i`` per scenario, in percent (NaN leaves a gap).
        path: where to write the PNG; None returns the figure.
        title: figure title.

    One ``BarContainer`` per method (label = method), bars in the order Overall, then the scenario columns.
    """
    table = _check_table(table, "table", ["Overall"], what="scenario_accuracy_table")
    if "method" in table.columns:
        table = table.set_index("method")
    scenarios = ["Overall", *[c for c in table.columns if str(c).startswith("Scen.")]]
    for column in scenarios:
        _numeric(table, column, "table")
    methods = [str(m) for m in table.index]
    if len(set(methods)) != len(methods):
        raise ValueError(f"table must have one row per method, got {methods}")
    long = pd.DataFrame(
        [
            {"model": m, "category": c, "value": float(table.iloc[i][c])}
            for i, m in enumerate(methods)
            for c in scenarios
        ]
    )
    fig, ax = plt.subplots(figsize=(max(5.5, 1.0 + 0.5 * len(methods) * len(scenarios)), 3.8), layout="constrained")
    _grouped_bars(ax, long, "value", scenarios, methods, _colours(len(methods)))
    ax.set_ylabel("accuracy [%]")
    ax.set_ylim(0.0, 118.0)
    ax.set_yticks(np.linspace(0.0, 100.0, 6))
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize=8, loc="upper center", ncol=len(methods), frameon=False)
    ax.set_title(title or "Accuracy by scenario (vehicles within 50 m)")
    return _finish(fig, path)
