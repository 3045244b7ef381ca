"""The operating curves of the models: expected anticipation time against false alarms per 10 min of lane keeping
as the alert threshold on ``P(not KEEP)`` sweeps, one line per model, each model's default operating point marked."""

from __future__ import annotations

from collections.abc import Mapping

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
from matplotlib.lines import Line2D

from hybrid.study.figures._common import (
    check_table,
    check_tables,
    closes_on_error,
    cycle_colours,
    figure_or_file,
    numeric_column,
)

CURVE_AXES = ("false_alarms_per_10min", "expected_anticipation_time")
POINT_COLUMNS = ("model", "default_false_alarms_per_10_min", "default_expected_anticipation_s")
LINEAR_BELOW = 0.1
"""False alarms per 10 min below which the x axis is linear, so that 0 has a place on the log scale."""


@closes_on_error
def plot_operating_curves(curves: Mapping[str, pd.DataFrame], default_points: pd.DataFrame | None = None, path=None,
                          *, false_alarm_budget: float | None = 1.0, title: str | None = None):
    """Expected anticipation time (misses as 0 s) against false alarms per 10 min of lane keeping, per model.

    Args:
        curves: ``{model name: operating_curve(...)}``: DataFrames with ``false_alarms_per_10min`` and
            ``expected_anticipation_time`` [s], one row per threshold (NaN rows are gaps).
        default_points: optional table with ``model``, ``default_false_alarms_per_10_min`` and
            ``default_expected_anticipation_s`` (``operating_points_table``): each model's operating point at its
            most probable mode, drawn as a star in the model's colour.
        path: where to write the PNG; None returns the figure.
        false_alarm_budget: false alarms per 10 min drawn as a dotted vertical line; None for none.
        title: figure title.

    One ``Line2D`` per model (label = model) through its thresholds in their order; the x axis is logarithmic
    above ``LINEAR_BELOW`` and linear below it, so that thresholds without false alarms sit at 0.
    """
    curves = check_tables(curves, "curves", CURVE_AXES, what="operating_curve")
    points = None
    if default_points is not None:
        points = check_table(default_points, "default_points", POINT_COLUMNS, what="operating_points_table")
        points = points.set_index("model")
    fig, ax = plt.subplots(figsize=(7.2, 4.8), layout="constrained")
    colours = cycle_colours(len(curves))
    right = 1.0
    for colour, (model, curve) in zip(colours, curves.items(), strict=True):
        name = f"curves[{model!r}]"
        x = numeric_column(curve, "false_alarms_per_10min", name)
        y = numeric_column(curve, "expected_anticipation_time", name)
        if np.any(x < 0) or np.any(y < 0):
            raise ValueError(f"{name} must hold non-negative false-alarm rates and anticipation times")
        ax.plot(x, y, marker="o", ms=2.5, lw=1.5, color=colour, label=model)
        right = max(right, float(np.nanmax(x, initial=0.0)))
        if points is not None and model in points.index:
            px = float(points.loc[model, "default_false_alarms_per_10_min"])
            py = float(points.loc[model, "default_expected_anticipation_s"])
            ax.plot([px], [py], marker="*", ms=13, color=colour, mec="black", mew=0.7, ls="none", zorder=5,
                    gid=f"default:{model}")
            right = max(right, px if np.isfinite(px) else 0.0)
    ax.set_xscale("symlog", linthresh=LINEAR_BELOW, linscale=0.5)
    ax.set_xlim(0.0, right * 1.5)
    ax.set_ylim(bottom=0.0)
    handles, labels = ax.get_legend_handles_labels()
    if false_alarm_budget is not None:
        ax.axvline(false_alarm_budget, color="grey", lw=1.0, ls=":")
        handles.append(Line2D([], [], color="grey", lw=1.0, ls=":"))
        labels.append(f"{false_alarm_budget:g} false alarm / 10 min")
    if points is not None:
        handles.append(Line2D([], [], marker="*", ms=11, color="white", mec="black", mew=0.7, ls="none"))
        labels.append("default operating point\n(most probable mode)")
    ax.set_xlabel(f"false alarms per 10 min of lane keeping (log scale above {LINEAR_BELOW:g})")
    ax.set_ylabel("expected anticipation time [s]\n(missed lane changes as 0 s)")
    ax.grid(alpha=0.3, which="both")
    ax.legend(handles, labels, fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)
    ax.set_title(title or "Operating curves: alert when P(not KEEP) >= threshold")
    return figure_or_file(fig, path)
