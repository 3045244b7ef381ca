"""The cross-rate comparison: test sessions exported at 60 and 25 Hz come back as the same ego episodes at the
rate asked, a switching model is scored on both, and the pooled table is the hand computation of its rows."""

import numpy as np
import pandas as pd
import pytest

from hybrid.models.hybrid_model import HybridModel
from hybrid.sim.config import SimulatorConfig
from hybrid.sim.generate import session_plan, simulate_dataset
from hybrid.sim.scenarios import ScenarioConfig
from hybrid.study.cross_rate import CROSS_RATE_TOLERANCE, FIGURES, cross_rate_rows, cross_rate_table, exported_egos


@pytest.fixture(scope="module")
def session():
    config = SimulatorConfig(scenario=ScenarioConfig(duration=30.0))
    return simulate_dataset(3, session_plan(1, 1, 4 * 30.0 / 3600.0, 30.0), config=config)


def test_the_exports_are_the_ego_episodes_at_each_rate(session, tmp_path):
    at_60 = exported_egos(session, 60.0, tmp_path / "60")
    at_25 = exported_egos(session, 25.0, tmp_path / "25")
    n = np.asarray(session.episodes["n_frames"])
    assert at_60.n_episodes == at_25.n_episodes == session.n_episodes
    np.testing.assert_array_equal(at_60.episodes["n_frames"], n)
    np.testing.assert_array_equal(at_25.episodes["n_frames"], (n - 1) * 5 // 12 + 1)  # 25/60 = 5/12
    assert at_60.dt == pytest.approx(1 / 60) and at_25.dt == pytest.approx(1 / 25)
    # the ego's lateral position comes back to the export's 2 decimals (5 mm) plus float32 rounding
    np.testing.assert_allclose(np.asarray(at_60.frames["ego_py"], float), np.asarray(session.frames["ego_py"],
                               float), atol=6e-3)


def test_a_switching_model_is_scored_at_both_rates(session):
    model = HybridModel(dt=1 / 60, emission="switching")
    rows, curves = cross_rate_rows(model, session, driver=0)
    assert sorted(curves) == [25.0, 60.0] and set(curves[25.0]["posterior"]) == {"filtered", "smoothed"}
    assert [r["frame_rate"] for r in rows] == [60.0, 25.0]
    # the same lane changes and (to a frame) the same hours of lane keeping at both rates
    assert rows[0]["n_lane_changes"] == rows[1]["n_lane_changes"] > 0
    assert rows[0]["keep_hours"] == pytest.approx(rows[1]["keep_hours"], rel=1e-3)
    assert all(np.isfinite(r["anticipation_sum_s"]) and r["n_detected"] <= r["n_lane_changes"] for r in rows)
    with pytest.raises(ValueError, match="switching"):
        cross_rate_rows(HybridModel(dt=1 / 60), session, driver=0)


def test_the_first_hours_of_a_session(session):
    from hybrid.study.cross_rate import first_hours

    two = float(np.sum(session.episodes["n_frames"][:2]) * session.dt) / 3600  # two 30-s episodes [h]
    assert first_hours(session, two).n_episodes == 2
    assert first_hours(session, 0.99 * two).n_episodes == 1
    assert first_hours(session, 1 / 3600).n_episodes == 1  # at least one
    assert first_hours(session, 1.0).n_episodes == session.n_episodes
    np.testing.assert_array_equal(first_hours(session, two).episodes["episode"], session.episodes["episode"][:2])


def test_the_table_pools_the_drivers_as_computed_by_hand():
    table_rows = [
        (0, 60.0, 10, 9, 18.0, 3, 0.5, 1.0, 2.0), (0, 25.0, 10, 8, 14.0, 4, 0.5, np.nan, 3.0),
        (1, 60.0, 6, 6, 15.0, 1, 0.25, 2.0, 0.0), (1, 25.0, 6, 6, 15.6, 1, 0.25, 2.2, 0.0),
    ]
    names = ("driver", "frame_rate", "n_lane_changes", "n_detected", "anticipation_sum_s", "false_alarms",
             "keep_hours", "anticipation_at_1_false_alarm_per_10_min_s", "false_alarms_per_10_min_at_95pct_detection")
    rows = [dict(zip(names, r, strict=True)) for r in table_rows]
    table = cross_rate_table(rows).set_index("figure")
    assert list(table.index) == list(FIGURES)
    expected = {  # (at 60 Hz, at 25 Hz)
        "detection_rate": (15 / 16, 14 / 16),
        "mean_anticipation_s": (33.0 / 15, 29.6 / 14),
        "false_alarms_per_10_min": (4 / 0.75 / 6, 5 / 0.75 / 6),
        "anticipation_at_1_false_alarm_per_10_min_s": (1.5, 2.2),  # the driver without one left out
        "false_alarms_per_10_min_at_95pct_detection": (1.0, 1.5),
    }
    for figure, (a, b) in expected.items():
        assert table.loc[figure, "at_fitted_rate"] == pytest.approx(a)
        assert table.loc[figure, "at_cross_rate"] == pytest.approx(b)
        assert table.loc[figure, "relative_difference"] == pytest.approx(b / a - 1)
        assert table.loc[figure, "within_tolerance"] == (abs(b / a - 1) <= CROSS_RATE_TOLERANCE)
    assert table.loc["detection_rate", "within_tolerance"]  # 14/15 - 1 = -6.7 %
    assert not table.loc["false_alarms_per_10_min", "within_tolerance"]  # +25 %
    # a figure that is 0 at both rates is the same; one undefined at a rate is not within tolerance
    rows[0]["false_alarms"] = rows[1]["false_alarms"] = rows[2]["false_alarms"] = rows[3]["false_alarms"] = 0
    for r in rows:
        r["anticipation_at_1_false_alarm_per_10_min_s"] = np.nan if r["frame_rate"] == 25.0 else 1.0
    table = cross_rate_table(rows).set_index("figure")
    assert table.loc["false_alarms_per_10_min", "relative_difference"] == 0.0
    assert table.loc["false_alarms_per_10_min", "within_tolerance"]
    assert np.isnan(table.loc["anticipation_at_1_false_alarm_per_10_min_s", "relative_difference"])
    assert not table.loc["anticipation_at_1_false_alarm_per_10_min_s", "within_tolerance"]
    assert cross_rate_table([]).empty and isinstance(cross_rate_table([]), pd.DataFrame)


def test_with_the_drivers_curves_the_operating_numbers_are_those_of_the_pooled_curve(session):
    from types import SimpleNamespace

    from hybrid.study.apply import combine_curves
    from hybrid.study.cross_rate import cross_rate_tables

    model = HybridModel(dt=1 / 60, emission="switching")
    tables = cross_rate_tables(session, SimpleNamespace(switching_models={0: model}))
    rows, curves = cross_rate_rows(model, session, driver=0)
    pd.testing.assert_frame_equal(tables["cross_rate_drivers"], pd.DataFrame(rows))
    table = tables["cross_rate"].set_index("figure")
    for rate, column in ((60.0, "at_fitted_rate"), (25.0, "at_cross_rate")):
        pooled, headline = combine_curves([curves[rate]])
        expected = headline["filtered"]["false_alarms_per_10min_at_95_detection"]
        got = table.loc["false_alarms_per_10_min_at_95pct_detection", column]
        assert got == pytest.approx(expected, nan_ok=True)
        mine = tables["cross_rate_curves"]
        np.testing.assert_allclose(mine.loc[mine["frame_rate"] == rate, "false_alarms_per_10min"],
                                   pooled["false_alarms_per_10min"])
