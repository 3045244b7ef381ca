import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dynamics import (
    IDMParams,
    ScriptedSpeed,
    TrafficParams,
    TrafficState,
    idm_acceleration,
    leaders,
    scripted_distance,
    scripted_speed,
    simulate_traffic,
)


def test_idm_free_road_and_equilibrium_gap():
    p = IDMParams(desired_speed=30.0, time_headway=1.5, min_gap=2.0, max_accel=1.0, comfortable_decel=3.0)
    assert float(idm_acceleration(30.0, 0.0, jnp.inf, p)) == pytest.approx(0.0, abs=1e-6)
    assert float(idm_acceleration(0.0, 0.0, jnp.inf, p)) == pytest.approx(1.0, rel=1e-6)
    # equilibrium gap s_e = (s0 + v T) / sqrt(1 - (v / v0)^4): zero acceleration behind an equal-speed leader
    v = 20.0
    s_e = (2.0 + v * 1.5) / np.sqrt(1 - (v / 30.0) ** 4)
    assert float(idm_acceleration(v, v, s_e, p)) == pytest.approx(0.0, abs=1e-5)
    # closing on a slower leader brakes harder than following an equal-speed one
    assert float(idm_acceleration(v, 10.0, s_e, p)) < -0.5


def test_idm_is_finite_with_finite_gradients_at_the_edges():
    p = IDMParams()
    grad = jax.grad(idm_acceleration, argnums=(0, 1, 2))
    for v, vl, gap in ((0.0, 0.0, jnp.inf), (0.0, 5.0, 0.0), (25.0, 20.0, 1e-9), (30.0, 30.0, jnp.inf)):
        assert np.isfinite(idm_acceleration(v, vl, gap, p))
        assert all(np.isfinite(g) for g in grad(jnp.float32(v), jnp.float32(vl), jnp.float32(gap), p))
    gp = jax.grad(lambda q: idm_acceleration(0.0, 0.0, 10.0, q))(p)
    assert all(np.isfinite(g) for g in gp)


def test_scripted_profile_distance_is_the_integral_of_speed(x64):
    prof = ScriptedSpeed(initial=20.0, final=12.0, start=2.0, ramp=3.0)
    t = np.linspace(0, 10, 100001)
    v = np.asarray(scripted_speed(prof, t))
    assert v[0] == 20.0 and v[-1] == 12.0 and float(scripted_speed(prof, 3.5)) == pytest.approx(16.0)
    numeric = np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * np.diff(t))])
    np.testing.assert_allclose(np.asarray(scripted_distance(prof, t)), numeric, atol=1e-6)


def test_leaders_match_brute_force():
    rng = np.random.default_rng(0)
    n = 7
    pos, lane, length = rng.uniform(0, 100, n), rng.integers(0, 2, n), rng.uniform(4, 5, n)
    idx, gap = leaders(jnp.asarray(pos), jnp.asarray(lane), jnp.asarray(length))
    for i in range(n):
        ahead = [j for j in range(n) if j != i and lane[j] == lane[i] and pos[j] > pos[i]]
        if not ahead:
            assert int(idx[i]) == -1 and np.isinf(gap[i])
            continue
        j = min(ahead, key=lambda j: pos[j])
        assert int(idx[i]) == j
        assert float(gap[i]) == pytest.approx(pos[j] - pos[i] - 0.5 * (length[i] + length[j]), rel=1e-5)


def test_idm_follower_stops_behind_a_stopping_leader_without_collision():
    state = TrafficState(
        position=jnp.array([60.0, 20.0, 40.0]), speed=jnp.array([20.0, 20.0, 20.0]), lane=jnp.array([0, 0, 1])
    )
    params = TrafficParams(
        length=jnp.full(3, 4.5),
        scripted=jnp.array([True, False, False]),
        profile=ScriptedSpeed(
            initial=jnp.full(3, 20.0), final=jnp.full(3, 0.0), start=jnp.full(3, 2.0), ramp=jnp.full(3, 8.0)
        ),
        idm=IDMParams(desired_speed=jnp.full(3, 25.0)),
    )
    traj = simulate_traffic(state, params, 60 * 30, 1 / 60)
    gap = traj.position[:, 0] - traj.position[:, 1] - 4.5
    assert float(gap.min()) > 1.0
    assert float(traj.speed[-1, 1]) < 0.05 and float(traj.speed.min()) >= 0.0
    assert float(traj.position[-1, 0]) == pytest.approx(60.0 + 20 * 2 + 0.5 * 20 * 8, rel=1e-5)
    # the car alone in lane 1 accelerates toward its desired speed
    assert float(traj.speed[-1, 2]) == pytest.approx(25.0, abs=0.5)
