"""Conversion to and from filterpy's KalmanFilter, float64."""

import jax
import numpy as np
import pytest
from filterpy.kalman import KalmanFilter

from estimation import from_filterpy, kalman_filter, to_filterpy


@pytest.fixture(autouse=True, scope="module")
def _float64():
    with jax.enable_x64(True):
        yield


def _filterpy_model(lgssm, rng):
    m0, p0, f, q, h, r = lgssm.random_stable_system(rng, 4, 2)
    kf = KalmanFilter(dim_x=4, dim_z=2)
    kf.x, kf.P, kf.F, kf.Q, kf.H, kf.R = m0.reshape(-1, 1), p0, f, q, h, r
    return kf, (m0, p0, f, q, h, r)


def test_round_trip_keeps_every_matrix(lgssm):
    kf, system = _filterpy_model(lgssm, np.random.default_rng(0))
    params = from_filterpy(kf)
    for ours, theirs in zip(params, system, strict=True):
        np.testing.assert_array_equal(np.asarray(ours), theirs)
    back = to_filterpy(params)
    for name, theirs in zip(("x", "P", "F", "Q", "H", "R"), system, strict=True):
        np.testing.assert_array_equal(np.ravel(getattr(back, name)), np.ravel(theirs))
    assert back.x.shape == (4, 1)


def test_converted_model_filters_like_filterpy(lgssm):
    rng = np.random.default_rng(1)
    kf, system = _filterpy_model(lgssm, rng)
    ys = lgssm.simulate(rng, system, 30)
    params = from_filterpy(kf)
    means = []
    for y in ys:
        kf.predict()
        kf.update(y)
        means.append(np.ravel(kf.x).copy())
    ours = kalman_filter(params, ys, predict_first=True)
    np.testing.assert_allclose(ours.filtered_means, np.array(means), rtol=0, atol=1e-9)


def test_scalar_noise_and_unsupported_features(lgssm):
    kf, _ = _filterpy_model(lgssm, np.random.default_rng(2))
    kf.Q, kf.R = 0.5, 2.0
    params = from_filterpy(kf)
    np.testing.assert_array_equal(params.transition_cov, 0.5 * np.eye(4))
    np.testing.assert_array_equal(params.emission_cov, 2.0 * np.eye(2))
    kf.alpha = 1.02
    with pytest.raises(ValueError, match="fading memory"):
        from_filterpy(kf)
    with pytest.raises(TypeError, match="KalmanFilter"):
        from_filterpy(object())
