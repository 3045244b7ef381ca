"""The operating curves of the models: expected anticipation time against false alarms per 10 min of lane keeping
as the alert threshold on ``P(not KEEP)`` sweeps, one line per model, each model's default operating point marked.

The false-alarm count need not fall as the threshold rises (a higher threshold can split one alert into two), so
each model's thresholds are drawn as points and its line is their frontier: the best anticipation within each
false-alarm rate, what ``hybrid.metrics.anticipation_at_false_alarm_rate`` reads off the curve."""

from __future__ import annotations

from collections.abc import Mapping

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
from matplotlib.lines import Line2D
from matplotlib.ticker import FuncFormatter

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


def frontier(false_alarm_rate, anticipation) -> tuple[np.ndarray, np.ndarray]:
    """The distinct false-alarm rates ``[M]`` of an operating curve's thresholds (ascending, NaN dropped) and the
    largest anticipation over the thresholds with at most that rate ``[M]`` (NaN until a finite one)."""
    x, y = np.asarray(false_alarm_rate, np.float64), np.asarray(anticipation, np.float64)
    keep = np.isfinite(x)
    x, y = x[keep], y[keep]
    rates = np.unique(x)
    best = np.full(rates.shape, np.nan)
    running = np.nan
    for i, rate in enumerate(rates):
        values = y[x == rate]
        if np.any(np.isfinite(values)):
            running = np.nanmax([running, np.nanmax(values)])
        best[i] = running
    return rates, best


def _linear_below(rates) -> float:
    """The power of ten at or below the smallest positive false-alarm rate: below it the x axis is linear, so
    that 0 has a place on the log scale."""
    positive = rates[np.isfinite(rates) & (rates > 0)]
    return float(10.0 ** np.floor(np.log10(positive.min()))) if positive.size else 0.1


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

    Per model a ``Line2D`` of its thresholds' points (gid ``thresholds:<model>``) and one of their ``frontier``
    (label = model); the x axis is logarithmic above the power of ten below the smallest positive rate and linear
    below it, so that thresholds without false alarms sit at 0.
    """
    curves = check_tables(curves, "curves", CURVE_AXES, what="operating_curve")
    points = None
    if default_points is not None:
        points = check_table(default_points, "default_points", POINT_COLUMNS, what="operating_points_table")
        points = points.set_index("model")
    fig, ax = plt.subplots(figsize=(7.6, 4.8), layout="constrained")
    colours = cycle_colours(len(curves))
    right, every_rate = 1.0, [np.zeros(0)]
    for i, (colour, (model, curve)) in enumerate(zip(colours, curves.items(), strict=True)):
        name = f"curves[{model!r}]"
        x = numeric_column(curve, "false_alarms_per_10min", name)
        y = numeric_column(curve, "expected_anticipation_time", name)
        if np.any(x < 0) or np.any(y < 0):
            raise ValueError(f"{name} must hold non-negative false-alarm rates and anticipation times")
        ax.plot(x, y, marker="o", ms=3.0, ls="none", color=colour, alpha=0.45, gid=f"thresholds:{model}")
        rates, best = frontier(x, y)
        # every other model dashed, so that a line under a near-identical one shows through its gaps
        ax.step(rates, best, where="post", lw=1.8, color=colour, ls=("-", "--")[i % 2], label=model)
        right = max(right, float(np.nanmax(x, initial=0.0)))
        every_rate.append(x)
        if points is not None and model in points.index:
            px = float(points.loc[model, "default_false_alarms_per_10_min"])
            py = float(points.loc[model, "default_expected_anticipation_s"])
            ax.plot([px], [py], marker="*", ms=14, color=colour, mec="black", mew=0.7, ls="none", zorder=5,
                    gid=f"default:{model}")
            right = max(right, px if np.isfinite(px) else 0.0)
            every_rate.append(np.array([px]))
    linear_below = _linear_below(np.concatenate(every_rate))
    ax.set_xscale("symlog", linthresh=linear_below, linscale=0.6)
    ax.set_xlim(-0.35 * linear_below, right * 1.6)
    ax.xaxis.set_major_formatter(FuncFormatter(lambda value, _: f"{value:g}"))
    ax.set_ylim(bottom=0.0)
    handles, labels = ax.get_legend_handles_labels()
    if false_alarm_budget is not None:
        ax.axvline(false_alarm_budget, color="grey", lw=1.0, ls=":")
        handles.append(Line2D([], [], color="grey", lw=1.0, ls=":"))
        labels.append(f"{false_alarm_budget:g} false alarm / 10 min")
    if points is not None:
        handles.append(Line2D([], [], marker="*", ms=11, color="white", mec="black", mew=0.7, ls="none"))
        labels.append("default operating point\n(most probable mode)")
    handles.append(Line2D([], [], marker="o", ms=3.0, color="grey", alpha=0.45, ls="none"))
    labels.append("one threshold; line: best\nanticipation within the rate")
    ax.set_xlabel(f"false alarms per 10 min of lane keeping (log scale above {linear_below:g}, linear below)")
    ax.set_ylabel("expected anticipation time [s]\n(missed lane changes as 0 s)")
    ax.grid(alpha=0.3, which="both")
    ax.legend(handles, labels, fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)
    ax.set_title(title or "Operating curves: alert when P(not KEEP) >= threshold")
    return figure_or_file(fig, path)
