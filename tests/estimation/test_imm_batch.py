"""The batch-minor IMM filter against filterpy's IMMEstimator and against `imm_filter` run on each sequence."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from filterpy.kalman import IMMEstimator, KalmanFilter

from estimation import IMMParams, imm_filter, imm_filter_batch


@pytest.fixture(autouse=True, scope="module")
def _float64():
    with jax.enable_x64(True):
        yield


def _random_params(lgssm, rng, k=3, d=3, m=2):
    modes = [lgssm.random_stable_system(rng, d, m) for _ in range(k)]
    stacked = [np.stack([s[i] for s in modes]) for i in range(6)]
    return IMMParams(np.log(rng.dirichlet(np.ones(k) * 3)), *stacked)


def _log_transitions(rng, batch, steps, k, forbid=None):
    matrices = rng.dirichlet(np.ones(k), size=(batch, steps - 1, k)) + 3 * np.eye(k)
    if forbid is not None:
        matrices[..., forbid[0], forbid[1]] = 0.0
    with np.errstate(divide="ignore"):
        return np.log(matrices / matrices.sum(axis=-1, keepdims=True))


def test_each_sequence_matches_filterpy(lgssm):
    rng = np.random.default_rng(7)
    k, d, m, steps, batch = 3, 3, 2, 8, 4
    base = lgssm.random_stable_system(rng, d, m)
    modes = [(base[0], base[1], s[2], s[3], base[4], s[5])
             for s in (lgssm.random_stable_system(rng, d, m) for _ in range(k))]
    log_trans = _log_transitions(rng, batch, steps + 2, k)  # [:, 0]: before y_0, as filterpy predicts first
    ys = np.stack([lgssm.simulate(rng, modes[b % k], steps) for b in range(batch)])
    initial = rng.dirichlet(np.ones(k), size=batch)
    expected_mu, expected_x, starts = [], [], []
    for b in range(batch):
        filters = []
        for m0, p0, f, q, h, r in modes:
            kf = KalmanFilter(dim_x=d, dim_z=m)
            kf.x, kf.P, kf.F, kf.Q, kf.H, kf.R = m0.reshape(-1, 1), p0.copy(), f, q, h, r
            filters.append(kf)
        imm = IMMEstimator(filters, initial[b], np.exp(log_trans[b, 0]))
        imm.predict()  # the filters now hold the mixed, predicted prior of y_0: each sequence's own
        starts.append((np.log(imm.cbar), np.stack([np.ravel(f.x) for f in filters]), np.stack([f.P for f in filters])))
        mu, x = [], []
        for t, y in enumerate(ys[b]):
            if t > 0:
                imm.predict()
            imm.M = np.exp(log_trans[b, t + 1])  # filterpy mixes for the next step at the end of update()
            imm.update(y)
            mu.append(imm.mu.copy())
            x.append(np.ravel(imm.x).copy())
        expected_mu.append(mu)
        expected_x.append(x)
    params = IMMParams(*(np.stack([s[i] for s in starts]) for i in range(3)),
                       *(np.stack([s[i] for s in modes]) for i in (2, 3, 4, 5)))
    ours = imm_filter_batch(params, log_trans[:, 1:steps], ys)
    np.testing.assert_allclose(ours.mode_probs, np.array(expected_mu), rtol=0, atol=1e-9)
    np.testing.assert_allclose(ours.means, np.array(expected_x), rtol=0, atol=1e-9)


def test_matches_imm_filter_with_masks_offsets_evidence_and_forbidden_moves(lgssm):
    rng = np.random.default_rng(8)
    k, d, m, steps, batch = 3, 3, 2, 30, 5
    params = _random_params(lgssm, rng, k, d, m)
    log_trans = _log_transitions(rng, batch, steps, k, forbid=(0, 2))
    ys = rng.normal(size=(batch, steps, m))
    mask = rng.random((batch, steps, m)) > 0.25
    ys[1, 4, 0] = np.nan  # missing in the data as well as in the mask
    offsets = 0.1 * rng.normal(size=(batch, steps - 1, k, d))
    evidence = rng.normal(size=(batch, steps, k))
    evidence[0, 3, 1] = -np.inf
    got = imm_filter_batch(params, log_trans, ys, mask, offsets, evidence)
    for b in range(batch):
        want = imm_filter(params, log_trans[b], ys[b], mask[b], offsets[b], evidence[b])
        for field in want._fields:
            np.testing.assert_allclose(np.asarray(getattr(got, field))[b], getattr(want, field), rtol=1e-9,
                                       atol=1e-9, err_msg=f"sequence {b}, {field}")


def _random_inputs(lgssm, seed, steps, batch, k=3, d=3, m=2):
    """``(rng, params, log_transition_matrices [B, T-1, K, K], measurements [B, T, M])`` drawn from ``seed``."""
    rng = np.random.default_rng(seed)
    params = _random_params(lgssm, rng, k, d, m)
    return rng, params, _log_transitions(rng, batch, steps, k), rng.normal(size=(batch, steps, m))


def test_per_sequence_parameters_and_gradients_match(lgssm):
    k, d, batch = 3, 3, 3
    rng, params, log_trans, ys = _random_inputs(lgssm, 9, 12, batch)
    starts = rng.normal(size=(batch, k, d))
    per_sequence = params._replace(initial_means=starts)
    got = imm_filter_batch(per_sequence, log_trans, ys)
    for b in range(batch):
        want = imm_filter(params._replace(initial_means=starts[b]), log_trans[b], ys[b])
        np.testing.assert_allclose(got.log_likelihood[b], want.log_likelihood, rtol=1e-10)

    def total(p, fn):
        return sum(fn(p, b) for b in range(batch))

    as_jax = IMMParams(*(jnp.asarray(a) for a in params))
    grads_batch = jax.grad(lambda p: jnp.sum(imm_filter_batch(p, log_trans, ys).log_likelihood))(as_jax)
    grads_each = jax.grad(lambda p: total(p, lambda q, b: imm_filter(q, log_trans[b], ys[b]).log_likelihood))(as_jax)
    for name, a, b in zip(IMMParams._fields, grads_batch, grads_each, strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-7, atol=1e-9, err_msg=name)


def test_bad_inputs_name_the_sequence_or_argument(lgssm):
    k, d, batch = 3, 3, 3
    _, params, log_trans, ys = _random_inputs(lgssm, 10, 6, batch)
    bad = log_trans.copy()
    bad[2, 1, 0] = np.log(2.0)
    with pytest.raises(ValueError, match=r"sequence 2: log_transition_matrices"):
        imm_filter_batch(params, bad, ys)
    with pytest.raises(ValueError, match=r"log_transition_matrices: expected a leading batch axis of 3"):
        imm_filter_batch(params, log_trans[:2], ys)
    with pytest.raises(ValueError, match=r"params.initial_means: expected a leading batch axis of 3"):
        imm_filter_batch(params._replace(initial_means=np.zeros((2, k, d))), log_trans, ys)
    with pytest.raises(ValueError, match=r"sequence 1: measurements"):
        imm_filter_batch(params, log_trans, np.where(np.arange(batch)[:, None, None] == 1, np.inf, ys))
