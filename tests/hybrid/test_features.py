import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dynamics import Road, make_state
from hybrid.core.features import (
    STANDARD,
    STANDARD_MEANING,
    FeatureSpec,
    episode_features,
    features,
    features_from_tracks,
    fit_normaliser,
)

SPEC = FeatureSpec()
NAMES = SPEC.names


def named(values, spec=SPEC):
    return dict(zip(spec.names, np.asarray(values).tolist(), strict=True))


def test_names_units_and_the_mapping_of_the_papers_names():
    assert len(NAMES) == len(SPEC.units) == SPEC.size == 29
    assert NAMES[:9] == tuple(f"lead_{q}" for q in ("dx", "dy", "dvx", "dvy", "TTC", "THW", "rTTC", "rTHW", "present"))
    assert NAMES[-2:] == ("ego_lateral_offset", "ego_heading")
    assert dict(zip(NAMES, SPEC.units, strict=True))["lead_THW"] == "1/s"
    assert set(STANDARD_MEANING) == {"TTC", "THW", "rTTC", "rTHW"}
    assert "time headway" in STANDARD_MEANING["TTC"] and "time to collision" in STANDARD_MEANING["rTTC"]
    std = FeatureSpec(kind=STANDARD)
    assert "lead_time_headway" in std.names and "other_behind_inverse_ttc" in std.names and std.size == 29


def test_hand_computed_slots():
    ego = make_state(px=100.0, py=1.85, vx=20.0)
    pos = jnp.array([[130.0, 1.85], [110.0, 5.55], [90.0, 5.55], [160.0, 1.85], [120.0, 1.85]])
    vel = jnp.array([[18.0, 0.0], [22.0, 0.5], [25.0, 0.0], [10.0, 0.0], [30.0, 0.0]])
    present = jnp.array([True, True, True, True, False])  # the car 20 m ahead is not there
    f = named(features(ego, pos, vel, present))
    # lead: 30 m ahead, 2 m/s slower; the car 60 m ahead is beyond the 50 m radius
    assert f["lead_dx"] == 30.0 and f["lead_dvx"] == -2.0 and f["lead_present"] == 1.0
    assert f["lead_TTC"] == pytest.approx(30 / 20) and f["lead_THW"] == pytest.approx(20 / 30)
    assert f["lead_rTTC"] == -10.0  # 30 / -2 = -15, clipped to the 10 s cap
    assert f["lead_rTHW"] == pytest.approx(-2 / 30)
    assert f["other_ahead_dx"] == 10.0 and f["other_ahead_dy"] == pytest.approx(3.7)
    assert f["other_ahead_dvy"] == 0.5 and f["other_ahead_rTTC"] == pytest.approx(5.0)
    assert f["other_behind_dx"] == -10.0 and f["other_behind_rTHW"] == pytest.approx(5 / -10)
    assert f["other_behind_TTC"] == pytest.approx(-0.5)
    assert f["ego_lateral_offset"] == 0.0


def test_standard_set_by_hand():
    spec = FeatureSpec(kind=STANDARD, ego_length=4.5, neighbour_length=4.5)
    ego = make_state(px=0.0, py=1.85, vx=20.0)
    pos = jnp.array([[24.5, 1.85], [-14.5, 5.55]])
    vel = jnp.array([[15.0, 0.0], [24.0, 0.0]])
    f = named(features(ego, pos, vel, jnp.array([True, True]), spec=spec), spec)
    assert f["lead_gap"] == pytest.approx(20.0)
    assert f["lead_time_headway"] == pytest.approx(1.0)  # 20 m at 20 m/s
    assert f["lead_ttc"] == pytest.approx(4.0)  # closing at 5 m/s
    assert f["lead_inverse_ttc"] == pytest.approx(0.25)
    assert f["other_behind_gap"] == pytest.approx(10.0)
    assert f["other_behind_time_headway"] == pytest.approx(10 / 24)  # the follower is the neighbour
    assert f["other_behind_ttc"] == pytest.approx(2.5)  # it closes at 4 m/s
    assert f["other_ahead_present"] == 0.0 and f["other_ahead_ttc"] == spec.time_cap


def test_mirroring_in_the_left_lane():
    """A scene reflected about the lane line gives the same features."""
    ego_r = make_state(px=0.0, py=1.85 + 0.3, vx=20.0, psi=0.02)
    pos_r = jnp.array([[20.0, 1.85], [15.0, 5.55], [-8.0, 5.0]])
    vel = jnp.array([[18.0, 0.1], [21.0, -0.2], [23.0, 0.3]])
    reflect = lambda y: 7.4 - y  # noqa: E731
    ego_l = make_state(px=0.0, py=reflect(1.85 + 0.3), vx=20.0, psi=-0.02)
    pos_l = pos_r.at[:, 1].set(reflect(pos_r[:, 1]))
    vel_l = vel.at[:, 1].set(-vel[:, 1])
    present = jnp.ones(3, bool)
    np.testing.assert_allclose(features(ego_r, pos_r, vel, present), features(ego_l, pos_l, vel_l, present), atol=1e-5)
    f = named(features(ego_r, pos_r, vel, present))
    assert f["ego_lateral_offset"] == pytest.approx(0.3) and f["ego_heading"] == pytest.approx(0.02)
    assert f["other_ahead_dy"] > 0


def test_empty_slots_are_padded():
    ego = make_state(px=0.0, py=5.55, vx=15.0)
    f = named(features(ego, jnp.zeros((2, 2)), jnp.zeros((2, 2)), jnp.array([False, False])))
    assert f["lead_present"] == f["other_ahead_present"] == f["other_behind_present"] == 0.0
    assert f["lead_dx"] == 50.0 and f["other_behind_dx"] == -50.0 and f["other_ahead_dy"] == pytest.approx(3.7)
    assert f["lead_dvx"] == 0.0 and f["lead_TTC"] == pytest.approx(50 / 15) and f["lead_rTTC"] == 10.0
    assert all(np.isfinite(v) for v in f.values())


def test_finite_values_and_gradients_at_zero_distance_and_zero_speed():
    ego = make_state(px=0.0, py=1.85, vx=0.0)
    for spec in (SPEC, FeatureSpec(kind=STANDARD)):

        def total(pos, vel, spec=spec):
            return jnp.sum(features(ego, pos, vel, jnp.array([True, True]), spec=spec))

        pos = jnp.array([[0.0, 1.85], [0.0, 5.55]])  # alongside: d = 0
        vel = jnp.array([[0.0, 0.0], [0.0, 0.0]])  # v_e = v_i = 0
        assert np.all(np.isfinite(features(ego, pos, vel, jnp.array([True, True]), spec=spec)))
        gp, gv = jax.grad(total, argnums=(0, 1))(pos, vel)
        assert np.all(np.isfinite(gp)) and np.all(np.isfinite(gv))


def test_episode_features_batch_equals_loop_and_tracks_route():
    rng = np.random.default_rng(0)
    t, m = 20, 3
    ego = np.stack([np.asarray(make_state(px=k * 0.3, py=1.85, vx=18.0)) for k in range(t)])
    pos = np.stack([rng.uniform([-40, 0.5], [40, 7.0], size=(m, 2)) for _ in range(t)])
    vel = rng.uniform(10, 25, size=(t, m, 2)) * [1, 0.01]
    present = rng.random((t, m)) > 0.3
    out = np.asarray(episode_features(ego, pos, vel, present))
    loop = np.stack([np.asarray(features(ego[k], pos[k], vel[k], present[k])) for k in range(t)])
    np.testing.assert_allclose(out, loop, atol=1e-5)
    pos_nan = np.where(present[..., None], pos, np.nan)  # absent neighbours may be NaN
    np.testing.assert_allclose(episode_features(ego, pos_nan, vel, present), out, atol=1e-6)
    means = np.concatenate([pos, vel], axis=-1)
    np.testing.assert_allclose(features_from_tracks(ego, means, present), out, atol=1e-6)


def test_normaliser():
    rows = np.random.default_rng(1).normal(3.0, 2.0, size=(5000, 4))
    rows[:, 3] = 1.0
    norm = fit_normaliser(rows)
    z = np.asarray(norm(rows))
    np.testing.assert_allclose(z[:, :3].mean(0), 0, atol=1e-4)
    np.testing.assert_allclose(z[:, :3].std(0), 1, atol=1e-4)
    assert np.all(z[:, 3] == 0) and float(norm.scale[3]) == 1.0


def test_bad_input_names_the_problem():
    ego = np.tile(np.asarray(make_state(vx=10.0)), (5, 1))
    pos, vel, present = np.zeros((5, 2, 2)), np.zeros((5, 2, 2)), np.ones((5, 2), bool)
    with pytest.raises(ValueError, match=r"ego_states must have shape \[T, 8\]"):
        episode_features(ego[:, :7], pos, vel, present)
    with pytest.raises(ValueError, match="ego_states is empty"):
        episode_features(ego[:0], pos[:0], vel[:0], present[:0])
    with pytest.raises(ValueError, match=r"positions must have shape \[T=5, M, 2\]"):
        episode_features(ego, pos[:4], vel, present)
    with pytest.raises(ValueError, match=r"present must have shape \[T, M\]"):
        episode_features(ego, pos, vel, present[:, :1])
    bad = pos.copy()
    bad[3, 1, 0] = np.nan
    with pytest.raises(ValueError, match="positions must be finite where present; NaN or inf at step 3, neighbour 1"):
        episode_features(ego, bad, vel, present)
    with pytest.raises(ValueError, match=r"FeatureSpec\.kind"):
        episode_features(ego, pos, vel, present, spec=FeatureSpec(kind="mine"))
    with pytest.raises(ValueError, match=r"FeatureSpec\.detection_radius"):
        FeatureSpec(detection_radius=-1.0).check()
    with pytest.raises(ValueError, match="track_means must have shape"):
        features_from_tracks(ego, np.zeros((5, 2, 2)), present)
    with pytest.raises(ValueError, match="feature_rows must be finite"):
        fit_normaliser(np.array([[1.0, np.nan]]))


def test_road_with_more_lanes_uses_the_left_neighbour_lane():
    road = Road(n_lanes=3, lane_width=3.5)
    ego = make_state(px=0.0, py=5.25, vx=20.0)  # middle lane
    pos = jnp.array([[10.0, 8.75], [10.0, 1.75]])
    f = named(features(ego, pos, jnp.full((2, 2), 20.0) * jnp.array([1.0, 0.0]), jnp.array([True, True]), road))
    assert f["other_ahead_present"] == 1.0 and f["other_ahead_dy"] == pytest.approx(3.5)
