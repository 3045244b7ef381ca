"""Every figure of the toolkit (matplotlib, Agg backend), one module per group of figures.

Each figure is a function ``plot_xxx(..., path=None)`` that returns the matplotlib figure, or, given ``path``,
writes it as a PNG atomically (``style.save_figure``) and returns the path. The study's figures take the tables of
``hybrid.metrics`` as they come; a table that is empty or lacks a column gets a ``ValueError`` naming the argument
and the column, a wrong type a ``TypeError``.

* ``mode_diagram``: ``plot_mode_diagram``, the modes and allowed transitions of a ``ModeGraph``.
* ``feature_grid``: ``plot_feature_grid``, the three feature slots around the ego car E, ego in the right lane and
  mirrored in the left lane, with the detection radius; drawn with ``road_scene`` (lanes, vehicles, the radius).
* ``behaviour``: ``plot_lateral_offset_pdfs`` (KEEP vs PREPARE, with the KS test) and
  ``plot_timing_distributions`` (T_P, dT_P, dT_LC, TTC/THW at the label transitions).
* ``accuracy``: ``plot_driver_accuracy``, ``plot_scenario_accuracy`` (vehicles within 50 m) and
  ``plot_confusion_matrices`` (row-normalised, white = 1, black = 0).
* ``anticipation``: ``plot_horizon_curves`` (recall against the time to the lane exit) and ``plot_anticipation``
  (each lane change's anticipation time, missed ones marked).
* ``operating``: ``plot_operating_curves``, expected anticipation against false alarms per 10 min as the alert
  threshold sweeps, each model's default operating point marked.
* ``calibration``: ``plot_reliability`` (with bin counts and the ECE) and ``plot_mode_calibration`` (one vs rest).
* ``traces``: ``plot_mode_trace``, mode probabilities over time shaded by the true or recorded mode.
* ``drive``: ``plot_drive``, the closed-loop drive's motion over time; ``shade_modes``.
* ``style``: ``MODE_COLOURS``, ``LINE_COLOURS``, ``save_figure``.
"""

from hybrid.study.figures.accuracy import plot_confusion_matrices, plot_driver_accuracy, plot_scenario_accuracy
from hybrid.study.figures.anticipation import plot_anticipation, plot_horizon_curves
from hybrid.study.figures.behaviour import plot_lateral_offset_pdfs, plot_timing_distributions
from hybrid.study.figures.calibration import plot_mode_calibration, plot_reliability
from hybrid.study.figures.drive import plot_drive, shade_modes
from hybrid.study.figures.feature_grid import plot_feature_grid
from hybrid.study.figures.mode_diagram import plot_mode_diagram
from hybrid.study.figures.operating import plot_operating_curves
from hybrid.study.figures.style import LINE_COLOURS, MODE_COLOURS, save_figure
from hybrid.study.figures.traces import plot_mode_trace

__all__ = [
    "LINE_COLOURS",
    "MODE_COLOURS",
    "plot_anticipation",
    "plot_confusion_matrices",
    "plot_drive",
    "plot_driver_accuracy",
    "plot_feature_grid",
    "plot_horizon_curves",
    "plot_lateral_offset_pdfs",
    "plot_mode_calibration",
    "plot_mode_diagram",
    "plot_mode_trace",
    "plot_operating_curves",
    "plot_reliability",
    "plot_scenario_accuracy",
    "plot_timing_distributions",
    "save_figure",
    "shade_modes",
]
