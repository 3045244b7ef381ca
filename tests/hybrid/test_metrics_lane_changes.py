"""Lane changes and lane-exit times against analytic crossings and dynamics.road's own exit time."""

import jax.numpy as jnp
import numpy as np
import pytest

from dynamics.road import Road, box_outside_lane, lane_exit_time
from hybrid.metrics import lane_changes

ROAD = Road(n_lanes=2, lane_width=3.7)
LENGTH, WIDTH = 4.5, 1.8
DT = 1 / 60


def _ramp(t, start, y_from, y_to, speed):
    """Linear lateral motion from y_from to y_to at |speed| m/s, starting at time start."""
    direction = np.sign(y_to - y_from)
    moved = np.clip((t - start) * speed, 0.0, abs(y_to - y_from))
    return y_from + direction * moved


def test_linear_change_left_exit_and_crossing_are_analytic():
    t = 0.013 + np.arange(900) * DT  # frames off the analytic moments
    psi = np.full_like(t, 0.02)
    speed, start, y0 = 0.7, 4.0, 1.85
    y = _ramp(t, start, y0, 5.55, speed)
    table = lane_changes(t, y, psi, ROAD, LENGTH, WIDTH)
    assert len(table) == 1
    half = 0.5 * (LENGTH * np.sin(0.02) + WIDTH * np.cos(0.02))
    row = table.iloc[0]
    assert row["exit_time"] == pytest.approx(start + (3.7 - half - y0) / speed, abs=1e-9)
    assert row["crossing_time"] == pytest.approx(start + (3.7 - y0) / speed, abs=1e-9)
    assert (row["origin_lane"], row["destination_lane"], row["settled"]) == (0, 1, True)
    assert t[row["exit_index"]] <= row["exit_time"] < t[row["exit_index"] + 1]
    assert y[row["crossing_index"] - 1] < 3.7 <= y[row["crossing_index"]]


def test_linear_change_right_exit_is_analytic():
    t = np.arange(800) * DT
    psi = np.zeros_like(t)
    y = _ramp(t, 2.5, 5.55, 1.85, 0.9)
    row = lane_changes(t, y, psi, ROAD, LENGTH, WIDTH).iloc[0]
    assert row["exit_time"] == pytest.approx(2.5 + (5.55 - WIDTH / 2 - 3.7) / 0.9, abs=1e-9)
    assert row["crossing_time"] == pytest.approx(2.5 + (5.55 - 3.7) / 0.9, abs=1e-9)
    assert (row["origin_lane"], row["destination_lane"]) == (1, 0)


def test_exit_time_agrees_with_dynamics_road(x64):
    rng = np.random.default_rng(3)
    t = np.arange(1200) * DT
    y = 1.85 + 1.85 * (1 + np.tanh((t - 10.0) / 1.2)) + 0.05 * np.sin(3 * t)
    psi = 0.03 * np.exp(-(((t - 10.0) / 1.5) ** 2)) + 0.002 * rng.standard_normal(t.shape)
    row = lane_changes(t, y, psi, ROAD, LENGTH, WIDTH).iloc[0]
    expected = float(lane_exit_time(ROAD, jnp.asarray(t), jnp.asarray(y), jnp.asarray(psi), LENGTH, WIDTH))
    assert row["exit_time"] == pytest.approx(expected, abs=1e-9)
    k = row["exit_index"]
    outside = np.asarray(
        box_outside_lane(ROAD, 0, jnp.asarray(y[k : k + 2]), jnp.asarray(psi[k : k + 2]), LENGTH, WIDTH)
    )
    assert outside.tolist() == [False, True]


def test_centre_poking_across_and_back_is_no_lane_change():
    t = np.arange(600) * DT
    y = 1.85 + 2.2 * np.exp(-(((t - 5.0) / 0.8) ** 2))  # peaks at 4.05 m, past the line, then returns
    assert y.max() > 3.7
    assert len(lane_changes(t, y, np.zeros_like(t), ROAD, LENGTH, WIDTH)) == 0


def test_chattering_centre_gives_one_change_exiting_before_the_chatter():
    t = np.arange(1200) * DT
    y = _ramp(t, 3.0, 1.85, 3.65, 0.6)  # reaches 3.65 m at t = 6 s
    chatter = (t >= 6.0) & (t < 9.0)
    y[chatter] = 3.7 + 0.1 * np.sin(2 * np.pi * (t[chatter] - 6.0))  # centre across, back, across
    late = t >= 9.0
    y[late] = np.minimum(3.7 + 0.6 * (t[late] - 9.0), 5.55)
    table = lane_changes(t, y, np.zeros_like(t), ROAD, LENGTH, WIDTH)
    assert len(table) == 1
    row = table.iloc[0]
    assert row["exit_time"] == pytest.approx(3.0 + (3.7 - WIDTH / 2 - 1.85) / 0.6, abs=1e-9)
    assert t[row["crossing_index"]] >= 9.0  # the last time the centre left lane 0


def test_there_and_back_and_an_unsettled_end():
    t = np.arange(1800) * DT
    y = _ramp(t, 2.0, 1.85, 5.55, 1.0) - (_ramp(t, 12.0, 0.0, 3.7, 1.0)) + _ramp(t, 25.0, 0.0, 2.5, 1.0)
    table = lane_changes(t, y, np.zeros_like(t), ROAD, LENGTH, WIDTH)
    assert table[["origin_lane", "destination_lane"]].to_numpy().tolist() == [[0, 1], [1, 0], [0, 1]]
    assert table["settled"].tolist() == [True, True, False]
    np.testing.assert_allclose(table["crossing_time"], [2.0 + 1.85, 12.0 + 1.85, 25.0 + 1.85], atol=1e-9)


def test_three_lanes_two_changes():
    road = Road(n_lanes=3, lane_width=3.5)
    t = np.arange(1500) * DT
    y = _ramp(t, 1.0, 1.75, 5.25, 0.8) + _ramp(t, 10.0, 0.0, 3.5, 0.8)
    table = lane_changes(t, y, np.zeros_like(t), road, LENGTH, WIDTH)
    assert table[["origin_lane", "destination_lane"]].to_numpy().tolist() == [[0, 1], [1, 2]]
    np.testing.assert_allclose(table["exit_time"], [1.0 + (3.5 - 0.9 - 1.75) / 0.8, 10.0 + (7.0 - 0.9 - 5.25) / 0.8])


def test_flat_episodes_equal_each_episode_alone():
    t1 = np.arange(700) * DT
    y1 = _ramp(t1, 3.0, 1.85, 5.55, 0.8)
    t2 = 100.0 + np.arange(500) * DT
    y2 = _ramp(t2, 102.0, 5.55, 1.85, 1.1)
    t, y = np.concatenate([t1, t2]), np.concatenate([y1, y2])
    episode = np.repeat([7, 3], [700, 500])
    both = lane_changes(t, y, np.zeros_like(t), ROAD, LENGTH, WIDTH, episode=episode)
    one = lane_changes(t1, y1, np.zeros_like(t1), ROAD, LENGTH, WIDTH)
    two = lane_changes(t2, y2, np.zeros_like(t2), ROAD, LENGTH, WIDTH)
    assert both["episode"].tolist() == [7, 3]
    np.testing.assert_allclose(both["exit_time"], [one["exit_time"][0], two["exit_time"][0]])
    assert both["crossing_index"].tolist() == [one["crossing_index"][0], 700 + two["crossing_index"][0]]


def test_episode_boundary_is_not_a_lane_change():
    t = np.concatenate([np.arange(100) * DT, np.arange(100) * DT])
    y = np.repeat([1.85, 5.55], 100)
    episode = np.repeat([0, 1], 100)
    assert len(lane_changes(t, y, np.zeros_like(t), ROAD, LENGTH, WIDTH, episode=episode)) == 0


def test_bad_input():
    t = np.arange(10) * DT
    y = np.full(10, 1.85)
    with pytest.raises(ValueError, match="y must have length 10"):
        lane_changes(t, y[:-1], np.zeros(10), ROAD, LENGTH, WIDTH)
    with pytest.raises(ValueError, match="width must be a finite number > 0"):
        lane_changes(t, y, np.zeros(10), ROAD, LENGTH, -1.0)
    with pytest.raises(ValueError, match="time must increase strictly"):
        lane_changes(t[::-1], y, np.zeros(10), ROAD, LENGTH, WIDTH)
    with pytest.raises(ValueError, match="psi must be finite"):
        lane_changes(t, y, np.full(10, np.nan), ROAD, LENGTH, WIDTH)
    with pytest.raises(ValueError, match="episode must be contiguous"):
        lane_changes(t, y, np.zeros(10), ROAD, LENGTH, WIDTH, episode=np.array([0, 0, 1, 1, 0, 0, 2, 2, 2, 2]))


def test_road_is_checked_without_dynamics():
    t = np.arange(10) / 60.0
    y = np.full_like(t, 1.85)
    with pytest.raises(TypeError, match="road must be a Road"):
        lane_changes(t, y, np.zeros_like(t), object(), LENGTH, WIDTH)
    with pytest.raises(ValueError, match=r"Road\.n_lanes"):
        lane_changes(t, y, np.zeros_like(t), Road(n_lanes=0), LENGTH, WIDTH)
    with pytest.raises(ValueError, match=r"Road\.lane_width"):
        lane_changes(t, y, np.zeros_like(t), Road(lane_width=-3.7), LENGTH, WIDTH)


def test_metrics_modes_are_the_toolkits():
    from dynamics import controllers
    from hybrid.metrics import _checks

    ours = (_checks.KEEP, _checks.PREPARE, _checks.CHANGE)
    assert ours == (controllers.KEEP, controllers.PREPARE, controllers.CHANGE)
    assert _checks.MODE_NAMES == controllers.MODE_NAMES
