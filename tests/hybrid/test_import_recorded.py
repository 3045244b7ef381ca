"""The conversion helpers both importers share: neighbour slots against brute force, lane changes in a row,
heading at standstill, derivatives within episodes."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hybrid.data.recorded.episodes import episode_gradient
from hybrid.data.recorded.kinematics import ego_kinematics
from hybrid.data.recorded.lane_change_labels import LabelRule, label_lane_changes
from hybrid.data.recorded.lanes import lane_of
from hybrid.data.recorded.neighbours import neighbours_from_positions


def brute_force_slots(instant, lane, x, half, n_lanes):
    n = len(x)
    out = np.full((n, 8), -1)
    for i in range(n):
        def nearest(mask, key, pick):
            idx = np.flatnonzero(mask)
            return idx[pick(key[idx])] if len(idx) else -1

        same = (instant == instant[i]) & (np.arange(n) != i)
        here = same & (lane == lane[i])
        out[i, 0] = nearest(here & (x > x[i]), x, np.argmin)
        out[i, 1] = nearest(here & (x < x[i]), x, np.argmax)
        for side, first in ((1, 2), (-1, 5)):
            there = same & (lane == lane[i] + side)
            rear, front = x - half, x + half
            out[i, first] = nearest(there & (rear > front[i]), rear, np.argmin)
            out[i, first + 2] = nearest(there & (front < rear[i]), front, np.argmax)
            overlap = there & (np.abs(x - x[i]) < half + half[i])
            out[i, first + 1] = nearest(overlap, np.abs(x - x[i]), np.argmin)
    return out


@st.composite
def traffic(draw):
    """Vehicles at two instants on three lanes, never overlapping within a lane, distinct positions."""
    instants, lanes, xs, halves = [], [], [], []
    for instant in range(2):
        for lane in range(3):
            count = draw(st.integers(0, 5))
            position = draw(st.floats(0, 30))
            for _ in range(count):
                half = draw(st.sampled_from([2.25, 2.5, 7.0]))
                position += half
                instants.append(instant)
                lanes.append(lane)
                xs.append(position + lane * 1e-3)
                halves.append(half)
                position += half + draw(st.floats(0.5, 40))
    return np.array(instants, int), np.array(lanes, int), np.array(xs), np.array(halves)


@settings(max_examples=60, deadline=None, derandomize=True)
@given(traffic())
def test_neighbour_slots_match_brute_force(vehicles):
    instant, lane, x, half = vehicles
    found = neighbours_from_positions(instant, lane, x, 2 * half, 3)
    np.testing.assert_array_equal(found, brute_force_slots(instant, lane, x, half, 3))


def test_two_lane_changes_in_one_motion_do_not_overlap():
    dt = 0.04
    t = np.arange(400) * dt
    boundaries = np.array([[0.0, 3.7, 7.4, 11.1]])
    y = 1.85 + np.clip(t - 2.0, 0.0, 7.4)  # 1 m/s from lane 0 to lane 2
    vy = np.where((t >= 2.0) & (t < 9.4), 1.0, 0.0)
    lane = lane_of(y, boundaries[0])
    starts = np.array([0])
    changes, frames = label_lane_changes(t, y, vy, lane, np.full(400, 0.9), boundaries, np.zeros(400, int),
                                          starts, LabelRule(0.2))
    assert list(changes.direction) == [1, 1] and list(changes.index_in_episode) == [0, 1]
    np.testing.assert_allclose(changes.crossing_time, [2.0 + 1.85, 2.0 + 5.55], atol=1e-9)
    np.testing.assert_allclose(changes.exit_time, [2.0 + 0.95, 2.0 + 4.65], atol=1e-9)
    # one CHANGE stretch; the second change starts right after the first crossing
    moving = (t >= 2.0 - 1e-9) & (t < 9.4)
    np.testing.assert_array_equal(frames.mode, np.where(moving, 2, 0))
    k1 = changes.row[0]
    assert changes.settle_row[0] == changes.onset_row[1] == k1 + 1
    np.testing.assert_array_equal(frames.lane_change_id[moving], np.where(np.flatnonzero(moving) <= k1, 0, 1))


def test_changes_never_cross_episode_boundaries():
    t = np.r_[np.arange(10), np.arange(10)] * 0.1
    lane = np.r_[np.zeros(10, int), np.ones(10, int)]  # a new episode in another lane is no lane change
    y = np.where(lane == 0, 1.85, 5.55)
    changes, frames = label_lane_changes(t, y, np.zeros(20), lane, np.full(20, 0.9), np.array([[0, 3.7, 7.4]]),
                                          np.zeros(20, int), np.array([0, 10]))
    assert len(changes.row) == 0 and not frames.mode.any()


def test_heading_is_held_while_stopped():
    vx = np.array([10.0, 5.0, 0.1, 0.0, 0.0, 5.0, 10.0])
    vy = np.array([1.0, 0.5, 0.0, 0.0, 0.0, -0.5, -1.0])
    kin = ego_kinematics(vx, vy, np.array([0]), 0.1)
    np.testing.assert_allclose(kin.psi[:5], np.arctan2(1.0, 10.0))
    np.testing.assert_allclose(kin.psi[5:], np.arctan2(-1.0, 10.0))
    # the body-frame velocity rotated back gives the road-frame velocity
    np.testing.assert_allclose(kin.vx * np.cos(kin.psi) - kin.vy * np.sin(kin.psi), vx, atol=1e-12)
    np.testing.assert_allclose(kin.vx * np.sin(kin.psi) + kin.vy * np.cos(kin.psi), vy, atol=1e-12)
    assert np.all(np.isfinite(kin.r))
    still = ego_kinematics(np.zeros(3), np.zeros(3), np.array([0]), 0.1)
    np.testing.assert_array_equal(still.psi, 0.0)


def test_gradient_within_episodes():
    values = np.r_[np.arange(5) ** 2, 100 + 3 * np.arange(4), 7.0]
    starts = np.array([0, 5, 9])
    grad = episode_gradient(values, starts, 0.5)
    np.testing.assert_allclose(grad[:5], np.gradient(np.arange(5.0) ** 2, 0.5))
    np.testing.assert_allclose(grad[5:9], 6.0)
    assert grad[9] == 0.0  # one frame: no derivative
    angles = np.array([np.pi - 0.01, -np.pi + 0.01])
    np.testing.assert_allclose(episode_gradient(angles, np.array([0]), 1.0, wrap_angles=True), 0.02, atol=1e-12)


def test_label_rule_is_checked():
    with pytest.raises(ValueError, match="lateral_speed_threshold"):
        LabelRule(0.0).check()
