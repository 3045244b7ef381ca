"""Sensor model: range, misses, noise statistics, NaN where nothing was measured, keyed randomness."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.stats

from estimation import SensorModel, measure, position_sensor, position_velocity_sensor


def test_targets_beyond_range_or_padding_are_never_detected():
    states = jnp.array([[10.0, 0.0, 1.0, 0.0], [0.0, 49.0, 0.0, 0.0], [40.0, 40.0, 0.0, 0.0],
                        [-60.0, 0.0, 0.0, 0.0], [5.0, 5.0, 0.0, 0.0]])
    exists = jnp.array([True, True, True, True, False])
    result = measure(jax.random.key(0), position_sensor(0.1), states, exists)
    np.testing.assert_array_equal(result.detected, [True, True, False, False, False])
    assert np.all(np.isnan(result.values[~np.asarray(result.detected)]))
    assert np.all(np.isfinite(result.values[np.asarray(result.detected)]))


def test_origin_moves_the_range():
    states = jnp.array([[100.0, 0.0, 0.0, 0.0]])
    sensor = position_sensor(0.1)
    assert not bool(measure(jax.random.key(0), sensor, states).detected[0])
    assert bool(measure(jax.random.key(0), sensor, states, origin=jnp.array([60.0, 0.0])).detected[0])


def test_noise_has_the_configured_covariance():
    base = position_velocity_sensor(0.5, 0.2)
    noise_cov = jnp.array([[0.25, 0.1, 0.0, 0.02], [0.1, 2.25, 0.05, 0.0],
                           [0.0, 0.05, 0.04, 0.01], [0.02, 0.0, 0.01, 0.04]])
    sensor = base._replace(noise_cov=noise_cov)
    n = 200_000
    truth = jnp.tile(jnp.array([3.0, -2.0, 10.0, 0.5]), (n, 1))
    result = measure(jax.random.key(1), sensor, truth)
    errors = np.asarray(result.values - truth, dtype=np.float64)
    # Whitened errors have identity covariance; five standard errors of 1/sqrt(n) (about 0.011).
    whitened = errors @ np.linalg.inv(np.linalg.cholesky(np.asarray(noise_cov, np.float64))).T
    np.testing.assert_allclose(whitened.mean(axis=0), 0.0, atol=5 / np.sqrt(n))
    np.testing.assert_allclose(np.cov(whitened.T), np.eye(4), atol=5 * np.sqrt(2 / n))


def test_miss_rate_matches_the_probability():
    sensor = position_sensor(0.1, miss_probability=0.3)
    states = jnp.zeros((50_000, 4))
    detected = np.asarray(measure(jax.random.key(2), sensor, states).detected)
    # Two-sided binomial test at a 1e-6 level.
    assert scipy.stats.binomtest(int((~detected).sum()), detected.size, 0.3).pvalue > 1e-6


def test_same_key_same_draws_and_batch_shapes():
    sensor = position_sensor(0.3, miss_probability=0.2)
    states = jax.random.normal(jax.random.key(3), (6, 5, 4)) * 20
    a = measure(jax.random.key(4), sensor, states)
    b = measure(jax.random.key(4), sensor, states)
    c = measure(jax.random.key(5), sensor, states)
    assert a.values.shape == (6, 5, 2) and a.detected.shape == (6, 5)
    np.testing.assert_array_equal(a.values, b.values)
    assert not np.array_equal(np.nan_to_num(a.values), np.nan_to_num(c.values))
    keys = jax.random.split(jax.random.key(6), 6)
    batched = jax.jit(jax.vmap(lambda k, s: measure(k, sensor, s)))(keys, states)
    looped = [measure(k, sensor, s) for k, s in zip(keys, states, strict=True)]
    np.testing.assert_array_equal(batched.values, np.stack([m.values for m in looped]))


def test_bad_sensor_and_states_are_refused():
    sensor = position_sensor(0.1)
    with pytest.raises(ValueError, match="states"):
        measure(jax.random.key(0), sensor, jnp.zeros(()))
    with pytest.raises(ValueError, match="emission_matrix"):
        measure(jax.random.key(0), sensor, jnp.zeros((3, 6)))
    with pytest.raises(ValueError, match="exists"):
        measure(jax.random.key(0), sensor, jnp.zeros((3, 4)), exists=jnp.ones(2, bool))
    with pytest.raises(ValueError, match="miss_probability"):
        measure(jax.random.key(0), sensor._replace(miss_probability=jnp.array(1.5)), jnp.zeros((1, 4)))
    not_psd = SensorModel(sensor.emission_matrix, jnp.array([[1.0, 2.0], [2.0, 1.0]]),
                          sensor.position_matrix, sensor.detection_range, sensor.miss_probability)
    with pytest.raises(ValueError, match=r"noise_cov.*positive definite"):
        measure(jax.random.key(0), not_psd, jnp.zeros((1, 4)))
    with pytest.raises(ValueError, match="noise_std"):
        position_sensor(0.0)
