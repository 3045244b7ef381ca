"""A stretch of road seen from above: two adjacent lanes with their markings, vehicles as boxes, a detection circle.

Metres on both axes, x along the road (the ego's mid-point at 0), y to the left from the right edge of lane 0, as in
``dynamics.road``.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from matplotlib.patches import Rectangle

from dynamics.road import Road

CAR_WIDTH = 1.8
"""Drawn width of every vehicle box [m]."""


class TwoLanes(NamedTuple):
    """The ego's lane and the lane beside it (to its left, or to its right from the leftmost lane).

    Attributes:
        low, high: the right and left edges of the two lanes [m].
        ego_y, other_y: the centre lines of the ego's lane and of the other lane [m].
        marking_y: the lane marking between them [m].
    """

    low: float
    high: float
    ego_y: float
    other_y: float
    marking_y: float


def two_lanes(road: Road, ego_lane: int) -> TwoLanes:
    """Where the ego's lane ``ego_lane`` and the lane beside it lie on ``road``."""
    width = road.lane_width
    other_lane = ego_lane + 1 if ego_lane + 1 < road.n_lanes else ego_lane - 1
    lanes = sorted((ego_lane, other_lane))
    return TwoLanes(
        low=lanes[0] * width,
        high=(lanes[1] + 1) * width,
        ego_y=(ego_lane + 0.5) * width,
        other_y=(other_lane + 0.5) * width,
        marking_y=max(lanes) * width,
    )


def draw_lanes(ax, lanes: TwoLanes) -> None:
    """The two lanes as a grey band with solid edges and a dashed marking between them."""
    ax.axhspan(lanes.low, lanes.high, color="#eeeeee", zorder=0)
    ax.axhline(lanes.low, color="black", lw=1.5)
    ax.axhline(lanes.high, color="black", lw=1.5)
    ax.axhline(lanes.marking_y, color="black", lw=1.2, ls=(0, (8, 6)))


def draw_vehicle(ax, x: float, y: float, length: float, colour, gid: str | None = None) -> None:
    """A vehicle of ``length`` [m] (and ``CAR_WIDTH``) centred on ``(x, y)`` [m], a box with a black edge."""
    ax.add_patch(
        Rectangle(
            (x - 0.5 * length, y - 0.5 * CAR_WIDTH),
            length,
            CAR_WIDTH,
            facecolor=colour,
            edgecolor="black",
            zorder=3,
            gid=gid,
        )
    )


def draw_detection_radius(ax, radius: float, lanes: TwoLanes, lane_width: float) -> None:
    """The circle of ``radius`` [m] around the ego's mid-point ``(0, lanes.ego_y)`` where it meets the two lanes
    (metres on both axes, so it looks flattened), a line with gid ``"detection"``, and the radius as an arrow."""
    y = np.linspace(lanes.low, lanes.high, 60)
    x = np.sqrt(np.maximum(radius**2 - (y - lanes.ego_y) ** 2, 0.0))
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
        xy=(radius, lanes.ego_y - 0.3 * lane_width),
        xytext=(0.0, lanes.ego_y - 0.3 * lane_width),
        arrowprops={"arrowstyle": "->", "color": "#d62728", "lw": 1.0},
        zorder=2,
    )
    ax.text(
        0.5 * radius,
        lanes.ego_y - 0.42 * lane_width,
        f"{radius:g} m",
        ha="center",
        va="center",
        fontsize=7,
        color="#d62728",
        zorder=4,
    )


def label_lanes(ax, x: float, lanes: TwoLanes) -> None:
    """Name the two lanes ("ego lane", "other lane") from ``x`` [m] rightwards."""
    ax.text(x, lanes.ego_y, "ego lane", ha="left", va="center", fontsize=8, color="dimgrey")
    ax.text(x, lanes.other_y, "other lane", ha="left", va="center", fontsize=8, color="dimgrey")
