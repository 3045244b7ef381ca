"""Tracks of known identities against a reference built from filterpy and plain Python bookkeeping."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from filterpy.kalman import KalmanFilter

from estimation import (
    LinearGaussianSSM,
    TrackerParams,
    constant_velocity,
    position_sensor,
    track,
    track_identities,
)
from estimation.tracks import (
    axis_track_step,
    axis_track_update,
    initial_axis_track_carry,
    initial_track_carry,
    split_axes,
    track_step,
)


@pytest.fixture(autouse=True, scope="module")
def _float64():
    with jax.enable_x64(True):
        yield


def _model():
    motion = constant_velocity(0.1, 2.0)
    sensor = position_sensor(0.5)
    return LinearGaussianSSM(jnp.zeros(4), jnp.diag(jnp.array([100.0, 100.0, 25.0, 25.0])),
                             motion.transition_matrix, motion.transition_cov,
                             sensor.emission_matrix, sensor.noise_cov)


def _reference(model, ys, max_misses):
    """filterpy filters started, coasted and ended by hand."""
    m0, p0, f, q, h, r = (np.asarray(a) for a in model)
    kf, misses, out = None, 0, []
    for y in ys:
        detected = bool(np.all(np.isfinite(y)))
        started = False
        if kf is None and detected:
            kf = KalmanFilter(dim_x=4, dim_z=2)
            kf.x, kf.P, kf.F, kf.Q, kf.H, kf.R = m0.reshape(-1, 1), p0.copy(), f, q, h, r
            kf.update(y)
            misses, started = 0, True
        elif kf is not None:
            kf.predict()
            if detected:
                kf.update(y)
                misses = 0
            else:
                misses += 1
                if misses > max_misses:
                    kf = None
        if kf is None:
            out.append((m0, p0, False, misses if not detected else 0, started))
            misses = 0
        else:
            out.append((np.ravel(kf.x).copy(), kf.P.copy(), True, misses, started))
    means, covs, valid, miss, start = zip(*out, strict=True)
    return np.array(means), np.array(covs), np.array(valid), np.array(miss), np.array(start)


def _detections(rng, steps):
    truth = np.cumsum(rng.normal(size=(steps, 2)), axis=0) + 20.0
    ys = truth + rng.normal(scale=0.5, size=truth.shape)
    seen = rng.uniform(size=steps) > 0.45
    seen[:3] = False
    return np.where(seen[:, None], ys, np.nan)


@pytest.mark.parametrize("max_misses", [0, 1, 3])
def test_track_matches_reference(max_misses):
    rng = np.random.default_rng(max_misses)
    model = _model()
    ys = _detections(rng, 80)
    means, covs, valid, misses, started = _reference(model, ys, max_misses)
    ours = track(TrackerParams(model, max_misses), ys)
    np.testing.assert_array_equal(ours.valid, valid)
    np.testing.assert_array_equal(ours.started, started)
    np.testing.assert_array_equal(ours.misses[valid], misses[valid])
    np.testing.assert_allclose(ours.means[valid], means[valid], rtol=0, atol=1e-9)
    np.testing.assert_allclose(ours.covs[valid], covs[valid], rtol=0, atol=1e-9)
    assert started.sum() >= 2  # the data end and restart tracks


def test_identities_are_independent_columns():
    rng = np.random.default_rng(9)
    model = _model()
    ys = np.stack([_detections(rng, 40) for _ in range(4)], axis=1)
    params = TrackerParams(model, 2)
    together = track_identities(params, ys)
    for n in range(4):
        alone = track(params, ys[:, n])
        for a, b in zip(together, alone, strict=True):
            np.testing.assert_allclose(np.asarray(a)[:, n], b, rtol=0, atol=1e-12)


def test_mask_and_nan_give_the_same_tracks():
    rng = np.random.default_rng(10)
    model = _model()
    ys = _detections(rng, 40)
    seen = np.isfinite(ys[:, 0])
    filled = np.where(seen[:, None], ys, 123.0)
    a = track(TrackerParams(model, 1), ys)
    b = track(TrackerParams(model, 1), filled, seen)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_allclose(x, y, rtol=0, atol=1e-12)


def test_never_detected_identity_has_no_track():
    model = _model()
    result = track(TrackerParams(model, 2), np.full((10, 2), np.nan))
    assert not np.any(result.valid)
    assert np.all(np.isfinite(result.means))


def _per_axis_model(rng):
    """A constant-velocity model measured whole, with per-axis noise that differs between x and y and a
    within-axis correlated measurement noise: it decouples by axis but is not trivially diagonal."""
    motion = constant_velocity(1.0 / 60.0, 2.0)
    r = np.zeros((4, 4))
    r[np.ix_([0, 2], [0, 2])] = [[0.3, 0.05], [0.05, 0.2]]
    r[np.ix_([1, 3], [1, 3])] = [[0.1, -0.02], [-0.02, 0.4]]
    p0 = np.diag([100.0, 80.0, 30.0, 20.0]) ** 2
    return LinearGaussianSSM(jnp.asarray(rng.normal(size=4)), jnp.asarray(p0), motion.transition_matrix,
                             motion.transition_cov, jnp.eye(4), jnp.asarray(r))


def test_per_axis_closed_form_equals_the_general_kalman_track_step():
    rng = np.random.default_rng(4)
    params = TrackerParams(_per_axis_model(rng), jnp.asarray(3, jnp.int32))
    axis_params = split_axes(params)
    assert axis_params is not None
    steps = 300
    truth = np.cumsum(rng.normal(size=(steps, 4)), axis=0)
    ys = truth + rng.normal(scale=0.4, size=truth.shape)
    seen = rng.uniform(size=steps) > 0.3
    seen[:5] = False
    seen[100:110] = False  # longer than max_misses: the track ends and restarts
    general = initial_track_carry(params)
    axis = initial_axis_track_carry(axis_params)
    step = jax.jit(track_step)
    fast = jax.jit(axis_track_step)
    for t in range(steps):
        y = jnp.where(seen[t], jnp.asarray(ys[t]), jnp.nan)
        general, (mean, cov, valid, misses, started) = step(params, general, y, jnp.full(4, bool(seen[t])))
        axis, axis_started = fast(axis_params, axis, y, jnp.asarray(bool(seen[t])))
        np.testing.assert_allclose(np.concatenate([axis.position, axis.velocity]), mean, rtol=1e-9, atol=1e-9)
        for (i, j), value in {(0, 0): axis.cov_pp, (0, 2): axis.cov_pv, (2, 2): axis.cov_vv}.items():
            np.testing.assert_allclose(value, [cov[i, j], cov[i + 1, j + 1]], rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(cov[0, 1], 0.0, atol=1e-12)
        assert bool(axis.active) == bool(valid) and int(axis.misses) == int(misses)
        assert bool(axis_started) == bool(started)


def test_flat_elementwise_update_of_many_tracks_equals_the_general_track_step_of_each():
    """Many tracks at once on the flat layout (one entry per track and axis, flags repeated per axis), as the
    batch simulator runs them, against the general Kalman ``track_step`` run track by track."""
    rng = np.random.default_rng(6)
    params = TrackerParams(_per_axis_model(rng), jnp.asarray(2, jnp.int32))
    axis_params = split_axes(params)
    n_tracks, axes, steps = 5, 2, 40
    flat = axis_params._replace(**{
        name: jnp.tile(value, n_tracks) for name, value in axis_params._asdict().items() if name != "max_misses"})
    carry = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, flat.m0_p.shape), initial_axis_track_carry(flat))
    general = [initial_track_carry(params) for _ in range(n_tracks)]
    update, step = jax.jit(axis_track_update), jax.jit(track_step)
    for _ in range(steps):
        ys = rng.normal(scale=5.0, size=(n_tracks, 2 * axes))
        seen = rng.uniform(size=n_tracks) > 0.4
        values = np.where(seen[:, None], ys, np.nan)
        flags = np.repeat(seen, axes)
        carry, started = update(flat, carry, jnp.asarray(values[:, :axes].reshape(-1)),
                                jnp.asarray(values[:, axes:].reshape(-1)), jnp.asarray(flags))
        for i in range(n_tracks):
            general[i], (mean, cov, valid, misses, first) = step(params, general[i], jnp.asarray(values[i]),
                                                                 jnp.full(4, bool(seen[i])))
            rows = slice(i * axes, (i + 1) * axes)
            np.testing.assert_allclose(np.concatenate([carry.position[rows], carry.velocity[rows]]), mean,
                                       rtol=1e-9, atol=1e-9)
            for value, (i_, j_) in ((carry.cov_pp, (0, 0)), (carry.cov_pv, (0, 2)), (carry.cov_vv, (2, 2))):
                np.testing.assert_allclose(value[rows], [cov[i_, j_], cov[i_ + 1, j_ + 1]], rtol=1e-9, atol=1e-12)
            assert np.all(np.asarray(carry.active[rows]) == bool(valid))
            assert np.all(np.asarray(carry.misses[rows]) == int(misses))
            assert np.all(np.asarray(started[rows]) == bool(first))


def test_split_axes_refuses_coupled_or_partly_measured_models():
    rng = np.random.default_rng(5)
    model = _per_axis_model(rng)
    coupled = model._replace(emission_cov=model.emission_cov.at[0, 1].set(0.01).at[1, 0].set(0.01))
    assert split_axes(TrackerParams(coupled, jnp.asarray(2, jnp.int32))) is None
    positions_only = _model()
    assert split_axes(TrackerParams(positions_only, jnp.asarray(2, jnp.int32))) is None
