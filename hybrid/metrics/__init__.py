"""Evaluation of mode classifiers and of driver behaviour, over numpy arrays (no JAX needed).

* ``frames``: per-frame accuracy, balanced accuracy, macro-F1, confusion matrices, by scenario and driver.
* ``lane_changes``: completed lane changes and their lane-exit moment (the box leaves its lane).
* ``manoeuvres``: detection and anticipation time of lane changes, false alarms per hour, horizon curves.
* ``alerts``: alerts with a minimum duration, the operating curve as the alert threshold sweeps, and its two
  headline numbers (anticipation at a false-alarm budget, false alarms at a detection rate).
* ``calibration``: Brier score, expected calibration error, reliability diagrams.
* ``behaviour``: lateral offsets in KEEP vs PREPARE and the two-sample KS test.
* ``timing``: the study's Table I (T_P, dT_P, dT_LC, TTC and THW at the label transitions) from human labels.

Modes are ints KEEP=0, PREPARE=1, CHANGE=2; a true mode or label of -1 is unknown. Flat frames of many episodes
come with an ``episode`` id per frame, episodes contiguous and each sorted by time.
"""

from ._checks import UNKNOWN
from .alerts import (
    CURVE_COLUMNS,
    DEFAULT_MIN_ALERT_DURATION,
    DEFAULT_THRESHOLDS,
    anticipation_at_false_alarm_rate,
    false_alarms_at_detection_rate,
    operating_curve,
    operating_point,
    suppress_short_alerts,
    threshold_alerts,
)
from .behaviour import KSResult, lateral_offset_densities, lateral_offset_ks
from .calibration import (
    DEFAULT_ECE_BINS,
    brier_score,
    expected_calibration_error,
    mode_calibration_curves,
    reliability_diagram,
)
from .frames import confusion_table, frame_report, frame_scores, scenario_accuracy_table
from .lane_changes import LANE_CHANGE_COLUMNS, lane_changes
from .manoeuvres import (
    DEFAULT_HORIZON_BINS,
    DEFAULT_MAX_HORIZON,
    DEFAULT_TOLERANCE,
    FalseAlarms,
    detect_lane_changes,
    false_alarms,
    frame_durations,
    horizon_recall,
    manoeuvre_summary,
)
from .timing import (
    DEFAULT_MAX_LEAD,
    METRIC_UNITS,
    PAPER_TABLE_ONE,
    TIMING_METRICS,
    LabelTiming,
    driver_means,
    label_timing,
    lane_change_timing,
    table_one,
)

__all__ = [
    "CURVE_COLUMNS",
    "DEFAULT_ECE_BINS",
    "DEFAULT_HORIZON_BINS",
    "DEFAULT_MAX_HORIZON",
    "DEFAULT_MAX_LEAD",
    "DEFAULT_MIN_ALERT_DURATION",
    "DEFAULT_THRESHOLDS",
    "DEFAULT_TOLERANCE",
    "LANE_CHANGE_COLUMNS",
    "METRIC_UNITS",
    "PAPER_TABLE_ONE",
    "TIMING_METRICS",
    "UNKNOWN",
    "FalseAlarms",
    "KSResult",
    "LabelTiming",
    "anticipation_at_false_alarm_rate",
    "brier_score",
    "confusion_table",
    "detect_lane_changes",
    "driver_means",
    "expected_calibration_error",
    "false_alarms",
    "false_alarms_at_detection_rate",
    "frame_durations",
    "frame_report",
    "frame_scores",
    "horizon_recall",
    "label_timing",
    "lane_change_timing",
    "lane_changes",
    "lateral_offset_densities",
    "lateral_offset_ks",
    "manoeuvre_summary",
    "mode_calibration_curves",
    "operating_curve",
    "operating_point",
    "reliability_diagram",
    "scenario_accuracy_table",
    "suppress_short_alerts",
    "table_one",
    "threshold_alerts",
]
