"""Kalman filter and RTS smoother against filterpy and direct Gaussian computations, in float64."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.stats
from filterpy.kalman import KalmanFilter
from filterpy.kalman import rts_smoother as filterpy_rts_smoother

from estimation import LinearGaussianSSM, kalman_filter, rts_smoother


@pytest.fixture(autouse=True, scope="module")
def _float64():
    with jax.enable_x64(True):
        yield


def _ssm(system):
    return LinearGaussianSSM(*(jnp.asarray(a) for a in system))


def _filterpy_run(system, ys, observed, predict_first):
    """filterpy filter over ``ys`` with per-component ``observed``; returns means, covs, log-lik."""
    m0, p0, f, q, h, r = system
    d, m = f.shape[0], h.shape[0]
    kf = KalmanFilter(dim_x=d, dim_z=m)
    kf.x, kf.P, kf.F, kf.Q, kf.H, kf.R = m0.reshape(-1, 1), p0.copy(), f, q, h, r
    means, covs, log_lik = [], [], 0.0
    for t, (y, obs) in enumerate(zip(ys, observed, strict=True)):
        if predict_first or t > 0:
            kf.predict()
        if obs.all():
            kf.update(y)
            log_lik += kf.log_likelihood
        elif obs.any():
            kf.update(y[obs].reshape(-1, 1), R=r[np.ix_(obs, obs)], H=h[obs])
            log_lik += kf.log_likelihood
        else:
            kf.update(None)
        means.append(np.ravel(kf.x).copy())
        covs.append(kf.P.copy())
    return np.array(means), np.array(covs), log_lik


def _random_mask(rng, steps, m, per_component):
    if per_component:
        return rng.uniform(size=(steps, m)) > 0.3
    return np.repeat((rng.uniform(size=steps) > 0.3)[:, None], m, axis=1)


@pytest.mark.parametrize("predict_first", [False, True])
@pytest.mark.parametrize("per_component", [False, True])
@pytest.mark.parametrize("seed", range(4))
def test_filter_and_smoother_match_filterpy(seed, per_component, predict_first, lgssm):
    rng = np.random.default_rng(seed)
    d, m = int(rng.integers(2, 5)), int(rng.integers(1, 4))
    system = lgssm.random_stable_system(rng, d, m)
    steps = 40
    ys = lgssm.simulate(rng, system, steps)
    observed = _random_mask(rng, steps, m, per_component)

    means, covs, log_lik = _filterpy_run(system, ys, observed, predict_first)
    smoothed_means, smoothed_covs, _, _ = filterpy_rts_smoother(
        means, covs, [system[2]] * steps, [system[3]] * steps)

    ours = rts_smoother(_ssm(system), ys, observed, predict_first=predict_first)
    np.testing.assert_allclose(ours.filtered_means, means, rtol=0, atol=1e-9)
    np.testing.assert_allclose(ours.filtered_covs, covs, rtol=0, atol=1e-9)
    np.testing.assert_allclose(ours.log_likelihood, log_lik, rtol=0, atol=1e-9)
    np.testing.assert_allclose(ours.smoothed_means, smoothed_means, rtol=0, atol=1e-9)
    np.testing.assert_allclose(ours.smoothed_covs, smoothed_covs, rtol=0, atol=1e-9)


def test_nan_marks_missing_like_a_mask(lgssm):
    rng = np.random.default_rng(7)
    system = lgssm.random_stable_system(rng, 4, 2)
    ys = lgssm.simulate(rng, system, 30)
    observed = _random_mask(rng, 30, 2, per_component=True)
    with_nan = np.where(observed, ys, np.nan)
    by_mask = kalman_filter(_ssm(system), ys, observed)
    by_nan = kalman_filter(_ssm(system), with_nan)
    for a, b in zip(by_mask, by_nan, strict=True):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-12)
    assert np.all(np.isfinite(by_nan.filtered_means))


def test_fully_observed_fast_path_matches_masked_path(lgssm):
    rng = np.random.default_rng(8)
    system = lgssm.random_stable_system(rng, 4, 2)
    ys = lgssm.simulate(rng, system, 25)
    masked = kalman_filter(_ssm(system), ys)
    unmasked = kalman_filter(_ssm(system), ys, nan_is_missing=False)
    for a, b in zip(masked, unmasked, strict=True):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-12)


def _direct_log_likelihood(system, ys, observed, predict_first):
    """log N(stacked observed y; its mean, its covariance) from the joint Gaussian of all states."""
    m0, p0, f, q, h, r = system
    d = f.shape[0]
    steps = len(ys)
    mean = m0.copy()
    cov = p0.copy()
    if predict_first:
        mean, cov = f @ mean, f @ cov @ f.T + q
    # States x_t = A_t x_0' + sum_s B_ts w_s: build the joint covariance of (x_0 .. x_{T-1}).
    means = [mean]
    for _ in range(steps - 1):
        means.append(f @ means[-1])
    joint = np.zeros((steps * d, steps * d))
    for t in range(steps):
        for s in range(steps):
            k = min(t, s)
            cov_k = cov.copy()
            for _ in range(k):
                cov_k = f @ cov_k @ f.T + q
            left = np.linalg.matrix_power(f, t - k)
            right = np.linalg.matrix_power(f, s - k)
            joint[t * d:(t + 1) * d, s * d:(s + 1) * d] = left @ cov_k @ right.T
    big_h = np.kron(np.eye(steps), h)
    y_mean = big_h @ np.concatenate(means)
    y_cov = big_h @ joint @ big_h.T + np.kron(np.eye(steps), r)
    keep = observed.reshape(-1)
    return scipy.stats.multivariate_normal(y_mean[keep], y_cov[np.ix_(keep, keep)]).logpdf(
        ys.reshape(-1)[keep])


@pytest.mark.parametrize("predict_first", [False, True])
@pytest.mark.parametrize("seed", range(3))
def test_log_likelihood_matches_direct_gaussian(seed, predict_first, lgssm):
    rng = np.random.default_rng(100 + seed)
    d, m = 3, 2
    system = lgssm.random_stable_system(rng, d, m)
    ys = lgssm.simulate(rng, system, 6)
    observed = _random_mask(rng, 6, m, per_component=True)
    observed[0, 0] = True
    expected = _direct_log_likelihood(system, ys, observed, predict_first)
    ours = kalman_filter(_ssm(system), ys, observed, predict_first=predict_first)
    np.testing.assert_allclose(ours.log_likelihood, expected, rtol=0, atol=1e-9)


def test_log_likelihood_gradient_in_noise_matches_finite_differences(lgssm):
    rng = np.random.default_rng(3)
    system = lgssm.random_stable_system(rng, 4, 2)
    ys = jnp.asarray(lgssm.simulate(rng, system, 50))
    observed = jnp.asarray(_random_mask(rng, 50, 2, per_component=True))
    base = _ssm(system)

    def log_lik(log_q_scale, log_r_scale):
        params = base._replace(transition_cov=base.transition_cov * jnp.exp(log_q_scale),
                               emission_cov=base.emission_cov * jnp.exp(log_r_scale))
        return kalman_filter(params, ys, observed).log_likelihood

    grad = jax.grad(log_lik, argnums=(0, 1))(0.1, -0.2)
    eps = 1e-6
    fd_q = (log_lik(0.1 + eps, -0.2) - log_lik(0.1 - eps, -0.2)) / (2 * eps)
    fd_r = (log_lik(0.1, -0.2 + eps) - log_lik(0.1, -0.2 - eps)) / (2 * eps)
    np.testing.assert_allclose(grad, (fd_q, fd_r), rtol=1e-6)
    assert abs(float(grad[0])) > 1e-3 and abs(float(grad[1])) > 1e-3


def test_public_functions_jit_and_vmap_over_tracks(lgssm):
    rng = np.random.default_rng(4)
    system = lgssm.random_stable_system(rng, 4, 2)
    batch = np.stack([lgssm.simulate(rng, system, 20) for _ in range(5)])
    observed = rng.uniform(size=batch.shape) > 0.2
    params = _ssm(system)
    batched = jax.jit(jax.vmap(lambda y, o: rts_smoother(params, y, o)))(batch, observed)
    for i in range(5):
        single = rts_smoother(params, batch[i], observed[i])
        np.testing.assert_allclose(batched.smoothed_means[i], single.smoothed_means, atol=1e-12)
        np.testing.assert_allclose(batched.log_likelihood[i], single.log_likelihood, atol=1e-12)
