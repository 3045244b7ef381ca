"""The study's Table I timing metrics on constructed label sequences with known answers."""

import numpy as np
import pandas as pd
import pytest

from dynamics.controllers import CHANGE, KEEP, PREPARE
from dynamics.road import Road
from hybrid.metrics import PAPER_TABLE_ONE, TIMING_METRICS, driver_means, label_timing, lane_change_timing, table_one

DT = 0.1
T = np.round(np.arange(400) * DT, 10)  # 40 s at 10 Hz


def _labels(*segments, t=T):
    """KEEP everywhere except ``(mode, start, end)`` segments [s]."""
    label = np.full(t.shape, KEEP)
    for mode, a, b in segments:
        label[(t >= a - 1e-9) & (t < b - 1e-9)] = mode
    return label


LABEL = _labels(
    (PREPARE, 4.0, 7.0),
    (CHANGE, 7.0, 11.0),  # lane change 1
    (PREPARE, 15.0, 16.5),  # an aborted preparation
    (CHANGE, 20.0, 23.0),  # lane change 2: no PREPARE press
    (CHANGE, 34.5, 36.0),  # pressed after lane change 3 had crossed: not its label
)
EXIT = np.array([8.25, 21.15, 33.0])
CROSSING = np.array([9.05, 22.0, 34.0])


def _ttc_thw():
    ttc = 100.0 + T
    ttc[np.isclose(T, 20.0)] = np.nan  # no lead vehicle when lane change 2's CHANGE label begins
    return ttc, 1.0 / ttc


def test_hand_constructed_label_sequence():
    ttc, thw = _ttc_thw()
    timing = label_timing(T, LABEL, EXIT, CROSSING, ttc=ttc, thw=thw)
    rows = timing.lane_changes
    assert rows["has_change_label"].tolist() == [True, True, False]
    assert rows["has_prepare_label"].tolist() == [True, False, False]
    np.testing.assert_allclose(rows["T_P"], [3.0, np.nan, np.nan])
    np.testing.assert_allclose(rows["dT_P"], [4.25, np.nan, np.nan])
    np.testing.assert_allclose(rows["dT_LC"], [1.25, 1.15, np.nan])
    np.testing.assert_allclose(rows["TTC_P"], [104.0, np.nan, np.nan])
    np.testing.assert_allclose(rows["TTC_LC"], [107.0, np.nan, np.nan])
    np.testing.assert_allclose(rows["THW_P"], [1 / 104.0, np.nan, np.nan])
    np.testing.assert_allclose(rows["THW_LC"], [1 / 107.0, np.nan, np.nan])
    np.testing.assert_allclose(rows["dT_P"], rows["T_P"] + rows["dT_LC"])
    aborted = timing.aborted_preparations
    assert len(aborted) == 1
    row = aborted.iloc[0]
    assert (row["start_time"], row["end_time"], row["duration"], row["censored"]) == pytest.approx(
        (15.0, 16.5, 1.5, False)
    )
    assert row["TTC"] == pytest.approx(115.0)


def test_change_onset_must_lie_within_max_lead_of_the_exit():
    label = _labels((PREPARE, 1.0, 3.0), (CHANGE, 3.0, 16.0))
    far = label_timing(T, label, [15.5], [16.2], max_lead=10.0).lane_changes
    assert not far["has_change_label"][0]
    near = label_timing(T, label, [15.5], [16.2], max_lead=15.0).lane_changes
    assert near["dT_LC"][0] == pytest.approx(12.5) and near["T_P"][0] == pytest.approx(2.0)


def test_nearest_change_run_is_matched():
    label = _labels((PREPARE, 4.0, 7.0), (CHANGE, 7.0, 7.3), (CHANGE, 7.5, 11.0))
    rows = label_timing(T, label, [8.25], [9.05]).lane_changes
    assert rows["change_onset_time"][0] == pytest.approx(7.5)
    assert not rows["has_prepare_label"][0]  # KEEP, not PREPARE, just before the matched onset


def test_a_change_label_belongs_to_one_lane_change_only():
    label = _labels((PREPARE, 4.0, 7.0), (CHANGE, 7.0, 11.0))
    rows = label_timing(T, label, [8.25, 12.0], [9.05, 12.8]).lane_changes
    assert rows["has_change_label"].tolist() == [True, False]


def test_labels_under_way_at_the_first_frame_are_censored():
    prepared = label_timing(T, _labels((PREPARE, 0.0, 2.0), (CHANGE, 2.0, 5.0)), [3.0], [3.8]).lane_changes
    assert prepared["has_prepare_label"][0] and prepared["censored"][0]
    assert np.isnan(prepared["T_P"][0]) and prepared["dT_LC"][0] == pytest.approx(1.0)
    changing = label_timing(T, _labels((CHANGE, 0.0, 5.0)), [3.0], [3.8]).lane_changes
    assert changing["censored"][0] and np.isnan(changing["dT_LC"][0])
    aborted = label_timing(T, _labels((PREPARE, 0.0, 2.0)), [], []).aborted_preparations
    assert aborted["censored"].tolist() == [True]


def test_from_a_trajectory_with_an_analytic_exit():
    road, length, width = Road(), 4.5, 1.8
    t = np.arange(1200) / 60.0
    y = 1.85 + np.clip(0.74 * (t - 6.0), 0.0, 3.7)
    label = _labels((PREPARE, 3.0, 6.0), (CHANGE, 6.0, 10.0), t=t)
    rows = lane_change_timing(t, y, np.zeros_like(t), label, road, length, width).lane_changes
    exit_time = 6.0 + (3.7 - 0.9 - 1.85) / 0.74
    assert rows["exit_time"][0] == pytest.approx(exit_time, abs=1e-9)
    assert rows["dT_LC"][0] == pytest.approx(exit_time - 6.0, abs=1e-9)
    assert rows["T_P"][0] == pytest.approx(3.0, abs=1e-9)
    assert (rows["origin_lane"][0], rows["destination_lane"][0]) == (0, 1)


def test_flat_episodes_with_drivers_equal_each_episode_alone():
    ttc, thw = _ttc_thw()
    second = _labels((PREPARE, 2.0, 5.5), (CHANGE, 5.5, 9.0), (PREPARE, 30.0, 31.0))
    t = np.concatenate([T, 500.0 + T])
    label = np.concatenate([LABEL, second])
    episode = np.repeat(["e1", "e2"], 400)
    driver = np.repeat([4, 9], 400)
    timing = label_timing(
        t,
        label,
        np.r_[EXIT, 506.0],
        np.r_[CROSSING, 506.5],
        ttc=np.r_[ttc, ttc],
        thw=np.r_[thw, thw],
        episode=episode,
        exit_episode=["e1"] * 3 + ["e2"],
        driver=driver,
    )
    rows = timing.lane_changes
    assert rows["episode"].tolist() == ["e1"] * 3 + ["e2"] and rows["driver"].tolist() == [4, 4, 4, 9]
    alone = label_timing(T, LABEL, EXIT, CROSSING, ttc=ttc, thw=thw).lane_changes
    pd.testing.assert_frame_equal(rows.iloc[:3, 2:].reset_index(drop=True), alone)
    np.testing.assert_allclose(rows.loc[3, ["T_P", "dT_P", "dT_LC"]].to_numpy(float), [3.5, 4.0, 0.5])
    assert timing.aborted_preparations["episode"].tolist() == ["e1", "e2"]
    np.testing.assert_allclose(timing.aborted_preparations["duration"], [1.5, 1.0])


def _rows():
    nan = np.nan
    data = {
        "driver": ["a", "a", "b", "c", "c"],
        "T_P": [2.0, 4.0, 3.5, nan, 2.5],
        "dT_P": [2.66] * 5,
        "dT_LC": [5.0] * 5,
        "TTC_P": [1.0, 2.0, nan, nan, nan],
        "TTC_LC": [nan] * 5,
        "THW_P": [0.8, 0.8, 0.9, 0.7, 0.7],
        "THW_LC": [1.0, 1.0, 0.9, 0.9, 0.9],
        "has_change_label": [True, True, True, True, False],
        "has_prepare_label": [True, True, True, False, False],
        "censored": [False] * 5,
    }
    return pd.DataFrame(data)


def test_table_one_is_mean_and_sd_of_driver_means():
    table = table_one(_rows())
    # T_P driver means 3.0, 3.5, 2.5: mean 3.0, SD (ddof=1) 0.5.
    assert table.loc["T_P", "mean"] == pytest.approx(3.0) and table.loc["T_P", "sd"] == pytest.approx(0.5)
    assert table.loc["T_P", "within_paper_2sd"]
    assert table.loc["dT_LC", "mean"] == pytest.approx(5.0) and not table.loc["dT_LC", "within_paper_2sd"]
    assert table.loc["TTC_P", "n_drivers"] == 1 and np.isnan(table.loc["TTC_P", "sd"])
    assert table.loc["TTC_LC", "n_drivers"] == 0 and not table.loc["TTC_LC", "within_paper_2sd"]
    means = np.array([0.8, 0.9, 0.7])
    assert table.loc["THW_P", "sd"] == pytest.approx(np.std(means, ddof=1))
    assert list(table.index) == list(TIMING_METRICS)
    assert table.loc["dT_P", "paper_mean"] == PAPER_TABLE_ONE["dT_P"][0]
    assert table.loc["THW_P", "unit"] == "1/s"


def test_driver_means_counts():
    means = driver_means(_rows())
    assert means["n_lane_changes"].tolist() == [2, 1, 2]
    assert means["n_with_prepare"].tolist() == [2, 1, 0]
    assert means["n_without_prepare"].tolist() == [0, 0, 1]
    assert means["n_without_change_label"].tolist() == [0, 0, 1]
    pooled = driver_means(_rows(), driver_column=None)
    assert pooled["n_lane_changes"].tolist() == [5] and pooled["T_P"].iloc[0] == pytest.approx(3.0)


def test_bad_input():
    with pytest.raises(ValueError, match="crossing_time must have length 3"):
        label_timing(T, LABEL, EXIT, CROSSING[:2])
    with pytest.raises(ValueError, match=r"label must hold modes in -1\.\.2"):
        label_timing(T, np.full(400, 5), EXIT, CROSSING)
    with pytest.raises(ValueError, match="ttc must be finite or NaN"):
        label_timing(T, LABEL, EXIT, CROSSING, ttc=np.full(400, np.inf))
    with pytest.raises(ValueError, match="driver must be constant within an episode"):
        label_timing(T, LABEL, EXIT, CROSSING, driver=np.repeat([1, 2], 200))
    with pytest.raises(ValueError, match=r"rows lacks the columns \['driver'\]"):
        table_one(_rows().drop(columns="driver"))
