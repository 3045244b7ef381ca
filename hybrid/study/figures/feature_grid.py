"""The study's ordering figure: the three feature slots around the ego car E, with the ego in the right lane and
mirrored in the left lane, and the detection radius."""

from __future__ import annotations

import matplotlib
import matplotlib.pyplot as plt
from matplotlib.patches import Patch, Rectangle

from dynamics.road import Road, check_road
from hybrid.core.features import FeatureSpec
from hybrid.study.figures._common import closes_on_error, figure_or_file
from hybrid.study.figures.road_scene import (
    TwoLanes,
    draw_detection_radius,
    draw_lanes,
    draw_vehicle,
    label_lanes,
    two_lanes,
)

SLOT_COLOURS = ("#9ecae1", "#fdae6b", "#a1d99b")
"""Fill of the feature slots 1 (lead), 2 (other lane ahead), 3 (other lane behind)."""


def _draw_slots(ax, radius: float, lanes: TwoLanes, lane_width: float) -> None:
    """The three slots as numbered cells: 1 ahead in the ego's lane, 2 ahead and 3 behind in the other lane."""
    cells = (
        (1, lanes.ego_y, 0.0, radius),
        (2, lanes.other_y, 0.0, radius),
        (3, lanes.other_y, -radius, 0.0),
    )
    for slot, centre, x0, x1 in cells:
        cell = Rectangle(
            (x0, centre - 0.5 * lane_width + 0.15),
            x1 - x0,
            lane_width - 0.3,
            facecolor=SLOT_COLOURS[slot - 1],
            edgecolor="none",
            alpha=0.55,
            zorder=1,
            gid=f"slot{slot}",
        )
        ax.add_patch(cell)
        ax.text(0.5 * (x0 + x1), centre, str(slot), ha="center", va="center", fontsize=15, weight="bold", zorder=4)


def _draw_panel(ax, spec: FeatureSpec, road: Road, ego_lane: int, label: str) -> None:
    """One panel: the ego in ``ego_lane``, its slots, an example neighbour in each and the detection radius."""
    radius = spec.detection_radius
    lanes = two_lanes(road, ego_lane)
    reach = 1.15 * radius
    draw_lanes(ax, lanes)
    _draw_slots(ax, radius, lanes, road.lane_width)
    for x, y in ((0.25 * radius, lanes.ego_y), (0.72 * radius, lanes.other_y), (-0.28 * radius, lanes.other_y)):
        draw_vehicle(ax, x, y, spec.neighbour_length, "dimgrey")
    draw_vehicle(ax, 0.0, lanes.ego_y, spec.ego_length, "#d62728", gid="ego")
    ax.text(0.0, lanes.ego_y, "E", ha="center", va="center", color="white", weight="bold", fontsize=10, zorder=5)
    ax.axvline(0.0, color="black", lw=0.8, ls=":", zorder=2)
    draw_detection_radius(ax, radius, lanes, road.lane_width)
    label_lanes(ax, -reach + 1.0, lanes)
    ax.set_xlim(-reach, reach)
    ax.set_ylim(lanes.low - 0.3, lanes.high + 0.3)
    ax.set_ylabel("y [m]")
    ax.set_title(label, fontsize=10)


@closes_on_error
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
    _draw_panel(axes[0], spec, road, 0, "ego in the right lane")
    _draw_panel(axes[1], spec, road, 1, "ego in the left lane (mirrored)")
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
    return figure_or_file(fig, path)


