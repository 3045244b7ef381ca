"""Alerts with a minimum duration and the operating curve, against a case computed by hand.

Frames every 0.125 s (exact in binary), two 10-s episodes: A changes lanes (exit at 6.0625 s), B keeps its lane.
"""

import numpy as np
import pandas as pd
import pytest

from hybrid.metrics import (
    anticipation_at_false_alarm_rate,
    false_alarms_at_detection_rate,
    operating_curve,
    operating_point,
    suppress_short_alerts,
    threshold_alerts,
)

DT = 0.125
N = 80


def _case():
    time = np.tile(np.arange(N) * DT, 2)
    episode = np.repeat(["A", "B"], N)
    true_mode = np.zeros(2 * N, dtype=int)
    true_mode[32:48] = 1  # A: PREPARE from 4 s
    true_mode[48:61] = 2  # A: CHANGE from 6 s
    p = np.full(2 * N, 0.01)
    p[32:40] = 0.6  # A: 4.0-4.875 s
    p[40:57] = 0.95  # A: 5.0-7.0 s
    p[N + 16 : N + 18] = 0.7  # B: 0.25 s
    p[N + 40] = 0.97  # B: one frame, 0.125 s
    p[N + 64 : N + 72] = 0.55  # B: 1 s
    return time, p, true_mode, episode


def test_short_runs_become_keep_and_runs_stop_at_episode_ends():
    time = np.arange(10) * DT
    prediction = np.array([0, 1, 1, 0, 2, 0, 0, 1, 1, 1])
    out = suppress_short_alerts(time, prediction, min_duration=0.2)
    np.testing.assert_array_equal(out, [0, 1, 1, 0, 0, 0, 0, 1, 1, 1])
    np.testing.assert_array_equal(suppress_short_alerts(time, prediction, min_duration=0.0), prediction)
    # The same frames as two episodes split inside the last run: its one frame in the first is too short alone.
    two = suppress_short_alerts(time, prediction, min_duration=0.2, episode=np.r_[[0] * 8, [1] * 2])
    np.testing.assert_array_equal(two, [0, 1, 1, 0, 0, 0, 0, 0, 1, 1])


def test_twelve_frames_at_60_hz_last_the_default_minimum():
    time = np.arange(40) / 60.0
    prediction = np.zeros(40, dtype=int)
    prediction[5:17] = 1  # 12 frames: 0.2 s
    prediction[25:36] = 2  # 11 frames
    out = suppress_short_alerts(time, prediction)
    np.testing.assert_array_equal(out[5:17], 1)
    np.testing.assert_array_equal(out[25:36], 0)


def test_operating_curve_by_hand():
    time, p, true_mode, episode = _case()
    curve = operating_curve(time, p, true_mode, [6.0625], episode=episode, exit_episode=["A"],
                            thresholds=[0.5, 0.9, 0.99], min_duration=0.2)
    keep_minutes = (51 + 80) * DT / 60.0  # A keeps its lane for 51 frames, B for all 80
    expected = pd.DataFrame({
        "threshold": [0.5, 0.9, 0.99],
        "detection_rate": [1.0, 1.0, 0.0],
        "mean_anticipation_time": [2.0625, 1.0625, np.nan],
        "expected_anticipation_time": [2.0625, 1.0625, 0.0],
        "false_alarms": [2, 0, 0],
        "false_alarms_per_10min": [2 / keep_minutes * 10, 0.0, 0.0],
    })
    pd.testing.assert_frame_equal(curve[expected.columns], expected, check_dtype=False, rtol=1e-12)
    assert anticipation_at_false_alarm_rate(curve, 1.0) == 1.0625
    assert false_alarms_at_detection_rate(curve, 0.95) == 0.0

    # Without a minimum duration B's one-frame blip is a false alarm at 0.9 too.
    loose = operating_curve(time, p, true_mode, [6.0625], episode=episode, exit_episode=["A"],
                            thresholds=[0.5, 0.9, 0.99], min_duration=0.0)
    np.testing.assert_array_equal(loose["false_alarms"], [3, 1, 0])
    assert anticipation_at_false_alarm_rate(loose, 1.0) == 0.0
    assert false_alarms_at_detection_rate(loose, 0.95) == pytest.approx(1 / keep_minutes * 10, rel=1e-12)
    assert np.isnan(false_alarms_at_detection_rate(loose.iloc[2:], 0.95))


def test_threshold_alerts_check_their_inputs():
    time, p, _, episode = _case()
    with pytest.raises(ValueError, match="threshold"):
        threshold_alerts(time, p, 0.0, episode=episode)
    with pytest.raises(ValueError, match="not_keep_probability"):
        threshold_alerts(time, p + 1.0, 0.5, episode=episode)
    with pytest.raises(ValueError, match="curve"):
        anticipation_at_false_alarm_rate(pd.DataFrame({"threshold": [0.5]}))


def test_the_sweep_equals_one_operating_point_per_threshold():
    rng = np.random.default_rng(3)
    n_episodes, n = 6, 600
    time = np.tile(np.arange(n) / 60.0, n_episodes)
    episode = np.repeat(np.arange(n_episodes), n)
    true_mode = rng.integers(0, 3, size=n * n_episodes)
    # A smooth probability with runs of every length, from a random walk through a logistic.
    p = 1.0 / (1.0 + np.exp(-np.cumsum(rng.normal(size=n * n_episodes)) * 0.3))
    exit_time = rng.uniform(1.0, 9.0, size=4)
    exit_episode = np.array([0, 2, 2, 5])
    thresholds = [0.1, 0.5, 0.9, 0.999]
    curve = operating_curve(time, p, true_mode, exit_time, episode=episode, exit_episode=exit_episode,
                            thresholds=thresholds)
    for row, threshold in zip(curve.itertuples(), thresholds, strict=True):
        alerts = threshold_alerts(time, p, threshold, episode=episode)
        point = operating_point(time, alerts, true_mode, exit_time, episode=episode, exit_episode=exit_episode)
        for key, value in point.items():
            np.testing.assert_equal(getattr(row, key), value)
