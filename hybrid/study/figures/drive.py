"""The closed-loop drive (``hybrid-intent drive``): lateral position, heading, roll, steering and speed over time,
the background shaded by mode."""

from __future__ import annotations

import matplotlib
import matplotlib.pyplot as plt
import numpy as np

from dynamics.controllers import MODE_NAMES
from dynamics.road import Road
from dynamics.state import PSI, PY, ROLL, STEER, VX
from hybrid.study.figures.style import MODE_COLOURS, save_figure


def shade_modes(ax, time, modes) -> None:
    """Shade the background of ``ax`` by mode over ``time`` (``[T + 1]``) and ``modes`` (``[T]``)."""
    modes = np.asarray(modes)
    start = 0
    for k in range(1, len(modes) + 1):
        if k == len(modes) or modes[k] != modes[start]:
            ax.axvspan(time[start], time[k], color=MODE_COLOURS[int(modes[start])], lw=0, zorder=0)
            start = k


def plot_drive(result, road: Road = Road(), path=None, title: str | None = None):
    """Lateral position, heading, roll, steering and speed of a ``DriveResult`` over time.

    Returns the figure, or writes it to ``path`` (PNG) and returns the path.
    """
    t = np.asarray(result.time)
    x = np.asarray(result.states)
    u = np.asarray(result.controls)
    modes = np.asarray(result.modes)
    panels = [
        ("lateral position y [m]", x[:, PY], t),
        ("heading psi [deg]", np.degrees(x[:, PSI]), t),
        ("roll phi [deg]", np.degrees(x[:, ROLL]), t),
        ("steering delta [deg]", np.degrees(u[:, STEER]), t[:-1]),
        ("speed v_x [m/s]", x[:, VX], t),
    ]
    fig, axes = plt.subplots(len(panels), 1, figsize=(8, 10), sharex=True)
    for ax, (label, values, tt) in zip(axes, panels, strict=True):
        shade_modes(ax, t, modes)
        ax.plot(tt, values, color="black", lw=1.4)
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    for i in range(road.n_lanes + 1):
        style = "-" if i in (0, road.n_lanes) else "--"
        axes[0].axhline(i * road.lane_width, color="grey", ls=style, lw=1)
    for i in range(road.n_lanes):
        axes[0].axhline((i + 0.5) * road.lane_width, color="grey", ls=":", lw=0.8)
    axes[-1].set_xlabel("time [s]")
    handles = [matplotlib.patches.Patch(color=c, label=n) for c, n in zip(MODE_COLOURS, MODE_NAMES, strict=True)]
    axes[0].legend(handles=handles, loc="upper left", ncol=3, fontsize=8)
    fig.suptitle(title or "Closed-loop drive: KEEP -> PREPARE -> CHANGE -> KEEP")
    fig.tight_layout()
    if path is None:
        return fig
    return save_figure(fig, path)
