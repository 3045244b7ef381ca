"""Detection, anticipation, false alarms and horizon curves: hand-made cases and a frame-by-frame reference."""

import itertools

import numpy as np
import pytest

from dynamics.controllers import CHANGE, KEEP, PREPARE
from hybrid.metrics import detect_lane_changes, false_alarms, horizon_recall, manoeuvre_summary

DT = 0.1
T = np.round(np.arange(300) * DT, 10)  # 30 s at 10 Hz
EXIT = 12.35


def _alert(*spans):
    """Prediction: PREPARE on [a, b) for each span, else KEEP."""
    t = T
    prediction = np.full(t.shape, KEEP)
    for a, b in spans:
        prediction[(t >= a - 1e-9) & (t < b - 1e-9)] = PREPARE
    return prediction


def test_detection_and_anticipation_by_hand():
    result = detect_lane_changes(T, _alert((9.0, 14.0)), [EXIT])
    assert result["detected"].tolist() == [True]
    assert result["alert_start_time"][0] == pytest.approx(9.0)
    assert result["anticipation_time"][0] == pytest.approx(EXIT - 9.0)


def test_alert_ending_just_before_the_exit_needs_the_tolerance():
    ends_at_exit_frame = _alert((9.0, 12.4))  # last alert frame 12.3 s, the last frame before the exit
    assert detect_lane_changes(T, ends_at_exit_frame, [EXIT], tolerance=0.0)["detected"][0]
    early = _alert((9.0, 12.2))  # last alert frame 12.1 s, 0.25 s before the exit
    assert not detect_lane_changes(T, early, [EXIT], tolerance=0.2)["detected"][0]
    late_enough = detect_lane_changes(T, early, [EXIT], tolerance=0.3)
    assert late_enough["detected"][0]
    assert late_enough["anticipation_time"][0] == pytest.approx(EXIT - 9.0)


def test_anticipation_is_capped_and_a_miss_is_nan():
    capped = detect_lane_changes(T, _alert((0.0, 13.0)), [EXIT], max_horizon=10.0)
    assert capped["anticipation_time"][0] == pytest.approx(10.0)
    missed = detect_lane_changes(T, _alert((20.0, 22.0)), [EXIT])
    assert not missed["detected"][0] and np.isnan(missed["anticipation_time"][0])


def test_false_alarms_per_hour_by_hand():
    true_mode = np.full(T.shape, KEEP)
    true_mode[(T >= 10.0 - 1e-9) & (T < 15.0 - 1e-9)] = CHANGE  # 50 frames not lane keeping
    prediction = _alert(
        (1.0, 1.5),  # exit 12.35 s is more than 10 s after its end: a false alarm
        (5.0, 5.5),  # followed by the exit within 10 s: justified
        (10.5, 13.0),  # starts while the true mode is CHANGE: not a lane-keeping alarm
        (20.0, 21.0),  # after the exit, in lane keeping: a false alarm
    )
    alarms = false_alarms(T, prediction, true_mode, [EXIT], max_horizon=10.0)
    assert alarms.count == 2 and alarms.alert_count == 4
    assert alarms.keep_hours == pytest.approx(250 * DT / 3600)
    assert alarms.per_hour == pytest.approx(2 / (25.0 / 3600))
    np.testing.assert_allclose(T[alarms.start_index], [1.0, 20.0])
    # A longer horizon justifies the first one too.
    assert false_alarms(T, prediction, true_mode, [EXIT], max_horizon=11.0).count == 1


def test_horizon_recall_by_hand():
    prediction = _alert((11.0, 13.0))
    curve = horizon_recall(T, prediction, [EXIT], bin_edges=[0.0, 0.5, 1.0, 2.0])
    # Frames 12.3 .. 11.9 s are 0.05 .. 0.45 s before the exit; 11.8 .. 11.4 s: 0.55 .. 0.95; 11.3 .. 10.4 s: 1-2 s.
    assert curve["n_frames"].tolist() == [5, 5, 10]
    assert curve["n_alert"].tolist() == [5, 5, 4]  # alerts from 11.0 s: 11.0 .. 11.3 s in the last bin
    np.testing.assert_allclose(curve["recall"], [1.0, 1.0, 0.4])


def test_summary():
    detections = detect_lane_changes(T, _alert((9.0, 14.0)), [EXIT, 25.05])
    alarms = false_alarms(T, _alert((9.0, 14.0)), np.zeros(300, int), [EXIT, 25.05])
    summary = manoeuvre_summary(detections, alarms)
    assert summary["n_lane_changes"] == 2 and summary["detection_rate"] == 0.5
    assert summary["mean_anticipation_time"] == pytest.approx(EXIT - 9.0)
    assert summary["false_alarms_per_hour"] == 0.0


# A frame-by-frame reference, written as plainly as possible, on random flat episodes.


def _reference_detection(t, pred, t_exit, tolerance, horizon):
    k = max(i for i in range(len(t)) if t[i] <= t_exit)
    j = k
    while j >= 0 and (j == k or t[j] >= t_exit - tolerance):
        if pred[j] != KEEP:
            s = j
            while s > 0 and pred[s - 1] != KEEP:
                s -= 1
            return True, min(t_exit - t[s], horizon)
        j -= 1
    return False, np.nan


def _reference_runs(pred):
    i = 0
    for alert, group in itertools.groupby(pred, key=lambda m: m != KEEP):
        n = len(list(group))
        if alert:
            yield i, i + n - 1
        i += n


def _random_episodes(seed, n_episodes=6):
    rng = np.random.default_rng(seed)
    parts = {"episode": [], "time": [], "prediction": [], "true_mode": []}
    exits, exit_episode = [], []
    for e in range(n_episodes):
        n = int(rng.integers(60, 200))
        t = 50.0 * e + np.cumsum(rng.uniform(0.05, 0.15, n))
        pred = np.zeros(n, int)
        mode = 0
        for i in range(n):
            if rng.random() < 0.08:
                mode = int(rng.integers(0, 3))
            pred[i] = mode
        true_mode = np.where(rng.random(n) < 0.9, np.roll(pred, 5), -1)
        for ex in np.sort(rng.uniform(t[0], t[-1], int(rng.integers(0, 4)))):
            exits.append(ex)
            exit_episode.append(100 + e)
        for key, value in zip(parts, (np.full(n, 100 + e), t, pred, true_mode), strict=True):
            parts[key].append(value)
    flat = {k: np.concatenate(v) for k, v in parts.items()}
    return flat, np.array(exits), np.array(exit_episode)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_flat_episodes_match_a_frame_by_frame_reference(seed):
    flat, exits, exit_episode = _random_episodes(seed)
    tolerance, horizon = 0.3, 4.0
    kw = {"episode": flat["episode"], "exit_episode": exit_episode}
    detections = detect_lane_changes(
        flat["time"], flat["prediction"], exits, tolerance=tolerance, max_horizon=horizon, **kw
    )
    alarms = false_alarms(flat["time"], flat["prediction"], flat["true_mode"], exits, max_horizon=horizon, **kw)
    edges = np.arange(0.0, 5.01, 0.5)
    curve = horizon_recall(flat["time"], flat["prediction"], exits, bin_edges=edges, **kw)

    expected_alarms, keep_seconds = [], 0.0
    n_frames, n_alert = np.zeros(10, int), np.zeros(10, int)
    for ep in np.unique(flat["episode"]):
        rows = np.flatnonzero(flat["episode"] == ep)
        t, pred, true_mode = flat["time"][rows], flat["prediction"][rows], flat["true_mode"][rows]
        ep_exits = exits[exit_episode == ep]
        for e in np.flatnonzero(exit_episode == ep):
            detected, anticipation = _reference_detection(t, pred, exits[e], tolerance, horizon)
            assert detections["detected"][e] == detected
            np.testing.assert_allclose(detections["anticipation_time"][e], anticipation)
        for s, last in _reference_runs(pred):
            followed = any(t[s] <= x <= t[last] + horizon for x in ep_exits)
            if true_mode[s] == KEEP and not followed:
                expected_alarms.append(rows[s])
        durations = [t[i + 1] - t[i] for i in range(len(t) - 1)]
        durations.append(durations[-1])
        keep_seconds += sum(d for d, m in zip(durations, true_mode, strict=True) if m == KEEP)
        for i in range(len(t)):
            ahead = [x - t[i] for x in ep_exits if x >= t[i]]
            if ahead and min(ahead) < 5.0:
                b = int(min(ahead) // 0.5)
                n_frames[b] += 1
                n_alert[b] += pred[i] != KEEP
    assert alarms.start_index.tolist() == expected_alarms
    assert alarms.keep_hours == pytest.approx(keep_seconds / 3600)
    assert curve["n_frames"].tolist() == n_frames.tolist()
    assert curve["n_alert"].tolist() == n_alert.tolist()


def test_bad_input():
    with pytest.raises(ValueError, match="exit_episode needs episode"):
        detect_lane_changes(T, _alert(), [EXIT], exit_episode=[0])
    with pytest.raises(ValueError, match=r"exit_episode \(the episode of each lane change\) is needed"):
        detect_lane_changes(T, _alert(), [EXIT], episode=np.zeros(300, int))
    with pytest.raises(ValueError, match=r"exit_episode\[0\] = 5 is not an episode"):
        detect_lane_changes(T, _alert(), [EXIT], episode=np.zeros(300, int), exit_episode=[5])
    with pytest.raises(ValueError, match=r"exit_time\[0\] = 40.0 s lies outside its episode"):
        detect_lane_changes(T, _alert(), [40.0])
    with pytest.raises(ValueError, match=r"prediction must hold modes in 0\.\.2"):
        detect_lane_changes(T, np.full(300, -1), [EXIT])
    with pytest.raises(ValueError, match="true_mode must have length 300"):
        false_alarms(T, _alert(), np.zeros(10, int), [EXIT])
    with pytest.raises(ValueError, match="bin_edges must be"):
        horizon_recall(T, _alert(), [EXIT], bin_edges=[1.0, 0.5])
    with pytest.raises(ValueError, match="tolerance must be a finite number >= 0"):
        detect_lane_changes(T, _alert(), [EXIT], tolerance=-0.1)


def test_no_frames_and_no_lane_changes():
    empty = np.zeros(0)
    assert len(detect_lane_changes(empty, empty.astype(int), [])) == 0
    alarms = false_alarms(empty, empty.astype(int), empty.astype(int), [])
    assert alarms.count == 0 and np.isnan(alarms.per_hour)
    curve = horizon_recall(T, _alert((1.0, 2.0)), [])
    assert curve["n_frames"].sum() == 0 and curve["recall"].isna().all()
