"""The study's low-speed table against a hand-computed case: the share of slow lane-keeping frames inside an alert
that lasts long enough, the slow frames of a change under way counted apart."""

import numpy as np
import pandas as pd
import pytest

from hybrid.study.evaluation import Evaluation
from hybrid.study.tables import LOW_SPEED, low_speed_table


def test_low_speed_alert_share_by_hand():
    time = np.arange(10) * 0.1
    # frames 3-4: a change under way as the car slows (rightly alerted on), the other slow frames lane keeping
    frames = pd.DataFrame({"episode": np.zeros(10, int), "time": time, "mode": [0, 0, 0, 2, 2, 0, 0, 0, 0, 0],
                           "speed": [2.0, 2.0, 2.0, 2.0, 2.0, 9.0, 9.0, 1.0, 1.0, 1.0]})
    # model A alerts on frames 1-4 (0.4 s: kept) and frame 8 alone (0.1 s: dropped as shorter than 0.2 s)
    a = np.array([0, 1, 1, 2, 2, 0, 0, 0, 1, 0])
    b = np.zeros(10, int)
    c = np.array([0, 2, 2, 2, 2, 2, 2, 2, 2, 0])  # holds on to the change
    predictions = {"A": a, "B": b, "C": c}
    ev = Evaluation(frames, {n: np.eye(3)[p] for n, p in predictions.items()}, predictions)
    table = low_speed_table(ev, min_alert_duration=0.2).set_index("model")
    assert LOW_SPEED == 5.0
    assert table.loc["A", "slow_frames"] == 8 and table.loc["A", "share_of_frames"] == pytest.approx(0.8)
    assert table.loc["A", "slow_keep_frames"] == 6
    # A: of the six slow lane-keeping frames, 1 and 2 are inside its alert (as PREPARE); of all eight slow, 4
    assert table.loc["A", "alerting_share"] == pytest.approx(2 / 6)
    assert table.loc["A", "alerting_share_all"] == pytest.approx(4 / 8)
    assert table.loc["A", "change_share"] == 0.0
    assert table.loc["B", "alerting_share"] == 0.0 and np.isnan(table.loc["B", "change_share"])
    # C: frames 1, 2, 7, 8 are slow, lane keeping and read as CHANGE
    assert table.loc["C", "alerting_share"] == pytest.approx(4 / 6) and table.loc["C", "change_share"] == 1.0


def test_low_speed_table_without_speeds_is_empty_with_its_columns():
    frames = pd.DataFrame({"episode": [0, 0], "time": [0.0, 0.1], "mode": [0, 0]})
    table = low_speed_table(Evaluation(frames, {"A": np.eye(3)[[0, 0]]}, {"A": np.array([0, 0])}))
    assert table.empty and "alerting_share" in table.columns and "slow_keep_frames" in table.columns
