"""The targets table judges each figure as the report prints it (3 decimals), and the report says why a table it
leaves empty is empty instead of printing an empty table."""

from __future__ import annotations

import pandas as pd

import hybrid.study.report as report
from hybrid.study.baselines import BASELINES
from hybrid.study.protocol import HYBRID_FILTERED, QUICK_SCALE
from hybrid.study.run import StudyResult
from hybrid.study.tables import individual_vs_global_table


def _headline(accuracy: dict) -> pd.DataFrame:
    """A headline of the three baselines (``accuracy``: model -> accuracy vs labels) and a causal hybrid whose
    figures sit at, just inside or just outside the targets."""
    rows = [{"model": m, "accuracy_vs_label": accuracy[m], "balanced_accuracy_vs_label": 0.80,
             "balanced_accuracy_vs_mode": 0.80} for m in BASELINES]
    rows.append({"model": HYBRID_FILTERED, "accuracy_vs_label": 0.9,
                 # 0.83 - 0.80 is 0.0299999... in floating point: the margin is exactly the 0.03 asked for
                 "balanced_accuracy_vs_label": 0.83, "balanced_accuracy_vs_mode": 0.8294,
                 "detection_rate": 0.95 - 1e-12, "mean_anticipation_s": 1.4994,
                 "false_alarms_per_10_min": 1.0004, "ece_vs_mode": 0.0206})
    return pd.DataFrame(rows)


def _printed(targets: pd.DataFrame) -> dict:
    """``{(target, model): (value, met, by)}`` as the markdown table prints them."""
    out = {}
    for line in report._markdown(targets).splitlines()[2:]:
        target, model, value, _goal, met, by = (c.strip() for c in line.strip("|").split("|"))
        out[(target, model)] = (value, met, by)
    return out


def _row(printed: dict, start: str, model: str, contains: str = "") -> tuple:
    """The printed ``(value, met, by)`` of the one target starting with ``start`` (and holding ``contains``)."""
    found = [v for (t, m), v in printed.items() if t.startswith(start) and contains in t and m == model]
    assert len(found) == 1, (start, model, contains, printed)
    return found[0]


def test_a_figure_printed_at_its_bound_is_met_with_margin_zero():
    # SVM exactly at the paper's lower bound (computed, so a hair below 0.85), RF 0.0004 below it (prints 0.850),
    # LR 0.0006 below (prints 0.849)
    accuracy = {"SVM": 0.1 + 0.75 - 1e-15, "RF": 0.8496, "LR": 0.8494}
    assert accuracy["SVM"] < 0.85  # the case the unrounded comparison got wrong
    targets = report.targets_table(_headline(accuracy))
    printed = _printed(targets)
    paper = "baseline accuracy in the paper's regime"
    assert _row(printed, paper, "SVM") == ("0.850", "True", "0.000")
    assert _row(printed, paper, "RF") == ("0.850", "True", "0.000")
    assert _row(printed, paper, "LR") == ("0.849", "False", "-0.001")
    # the value column keeps the unrounded figure
    assert targets.loc[targets["model"] == "LR", "value"].iloc[0] == 0.8494


def test_one_sided_targets_are_judged_as_printed():
    accuracy = {"SVM": 0.88, "RF": 0.88, "LR": 0.88}
    printed = _printed(report.targets_table(_headline(accuracy)))
    margin = "balanced accuracy over the best baseline"
    assert _row(printed, margin, HYBRID_FILTERED, "vs labels") == ("0.030", "True", "0.000")
    # 0.8294 - 0.80 = 0.0294, printed 0.029: short of 0.03 by 0.001
    assert _row(printed, margin, HYBRID_FILTERED, "vs modes") == ("0.029", "False", "-0.001")
    assert _row(printed, "lane changes detected", HYBRID_FILTERED) == ("0.950", "True", "0.000")
    assert _row(printed, "mean anticipation", HYBRID_FILTERED) == ("1.499", "False", "-0.001")
    assert _row(printed, "false alarms per 10 min", HYBRID_FILTERED) == ("1.000", "True", "0.000")
    assert _row(printed, "ECE", HYBRID_FILTERED) == ("0.021", "False", "0.001")
    # nothing prints as a negative zero
    assert not any(by == "-0.000" for _v, _m, by in printed.values())


def test_the_report_says_why_individual_vs_global_is_empty():
    # a quick-scale frame scores table: individual models only, no "(global)" ones
    scores = pd.DataFrame({"grouping": "driver", "reference": "label", "group": [0, 0, 1, 1],
                           "model": ["SVM", "LR", "SVM", "LR"], "accuracy": [0.9, 0.8, 0.85, 0.75]})
    table = individual_vs_global_table(scores)
    assert table.empty
    assert not QUICK_SCALE.global_models
    headline = pd.DataFrame({"model": ["LR"], "accuracy_vs_label": [0.9]})
    result = StudyResult(QUICK_SCALE, 0, None, None, {"headline": headline}, {"simulate": 1.0}, {})
    text = report.report_markdown(result, {"headline": headline, "individual_vs_global": table}, {}, None)
    section = text.split("## Individual vs global")[1].split("\n## ")[0]
    assert "no pooled (global) models" in section and "quick scale" in section
    assert "|" not in section  # no (empty) table
    # the headline, which has rows, is still a table
    assert "| LR" in text.split("## Headline")[1].split("\n## ")[0]


def test_the_stop_and_go_share_is_judged_in_percent_so_its_decimals_resolve_the_bound():
    # 0.0054 printed as a fraction at 3 decimals reads 0.005 and would pass a bound of 0.005; in percent it reads
    # 0.540 against 0.5
    accuracy = {"SVM": 0.88, "RF": 0.88, "LR": 0.88}
    low_speed = pd.DataFrame({"model": [HYBRID_FILTERED], "slow_frames": [1000], "share_of_frames": [0.1],
                              "alerting_share": [0.0054]})
    printed = _printed(report.targets_table(_headline(accuracy), low_speed=low_speed))
    slow_target = "lane-keeping frames below 5 m/s inside an alert"
    assert _row(printed, slow_target, HYBRID_FILTERED) == ("0.540", "False", "0.040")
    low_speed["alerting_share"] = 0.00499
    printed = _printed(report.targets_table(_headline(accuracy), low_speed=low_speed))
    assert _row(printed, slow_target, HYBRID_FILTERED) == ("0.499", "True", "-0.001")
