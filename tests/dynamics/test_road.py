import math

import jax.numpy as jnp
import numpy as np
import pytest

from dynamics import (
    Road,
    box_outside_lane,
    lane_centre,
    lane_centres,
    lane_exit_time,
    lane_index,
    lateral_offset,
    on_road,
)
from dynamics.road import box_lateral_half_extent


def test_lanes_centres_and_offsets_by_hand():
    road = Road(n_lanes=3, lane_width=3.5)
    np.testing.assert_allclose(lane_centres(road), [1.75, 5.25, 8.75])
    assert float(lane_centre(road, 1)) == 5.25
    np.testing.assert_array_equal(lane_index(road, jnp.array([-1.0, 0.1, 3.49, 3.51, 10.4, 12.0])), [0, 0, 0, 1, 2, 2])
    np.testing.assert_allclose(lateral_offset(road, jnp.array([1.0, 5.75, 8.0])), [-0.75, 0.5, -0.75])
    np.testing.assert_array_equal(on_road(road, jnp.array([-0.1, 0.0, 10.5, 10.6])), [False, True, True, False])


def test_box_extent_and_lane_membership():
    assert float(box_lateral_half_extent(0.0, 4.5, 1.8)) == pytest.approx(0.9)
    assert float(box_lateral_half_extent(math.pi / 2, 4.5, 1.8)) == pytest.approx(2.25)
    psi = math.radians(10)
    half = 0.5 * (4.5 * math.sin(psi) + 1.8 * math.cos(psi))
    road = Road()
    assert not bool(box_outside_lane(road, 0, 3.7 - half - 1e-3, psi, 4.5, 1.8))
    assert bool(box_outside_lane(road, 0, 3.7 - half + 1e-3, psi, 4.5, 1.8))
    assert bool(box_outside_lane(road, 1, 3.7 + half - 1e-3, psi, 4.5, 1.8))


def test_lane_exit_time_interpolates_the_crossing():
    road = Road(lane_width=3.7)
    t = np.arange(0, 5.0, 0.1)
    # straight lateral drift at 0.5 m/s from the lane centre, heading zero: the box (width 1.8) reaches
    # the boundary 3.7 when y = 3.7 - 0.9 = 2.8, i.e. after (2.8 - 1.85) / 0.5 = 1.9 s
    y = 1.85 + 0.5 * t
    psi = np.zeros_like(t)
    assert float(lane_exit_time(road, t, y, psi, 4.5, 1.8)) == pytest.approx(1.9, abs=1e-5)
    # toward the right edge, batched with a trajectory that never leaves
    y2 = np.stack([1.85 - 0.4 * t, np.full_like(t, 1.85)])
    out = np.asarray(lane_exit_time(road, t, y2, np.zeros_like(y2), 4.5, 1.8))
    assert out[0] == pytest.approx(0.95 / 0.4, abs=1e-5)
    assert np.isnan(out[1])


def test_lane_exit_time_rejects_mismatched_shapes():
    with pytest.raises(ValueError, match="t must be"):
        lane_exit_time(Road(), np.arange(5.0), np.zeros(4), np.zeros(4), 4.5, 1.8)
    with pytest.raises(ValueError, match="lane_width"):
        lane_exit_time(Road(lane_width=0.0), np.arange(5.0), np.zeros(5), np.zeros(5), 4.5, 1.8)
