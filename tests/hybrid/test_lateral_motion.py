"""The continuous-time lateral motion model as a switching linear-Gaussian model: exact composition across rates,
likelihood ratios that agree between 25 and 60 Hz, mode recovery by the estimation package's GPB2 filter, white
innovations of the true mode's Kalman filter, and gradients through the discretisation."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from estimation import LinearGaussianSSM, gpb2_filter, kalman_filter
from hybrid.core.lateral_motion import (
    LateralMotionParams,
    default_lateral_motion_params,
    lateral_motion_model,
)

LANE_WIDTH = 3.75
KEEP, PREPARE, CHANGE = 0, 1, 2


def test_bad_lateral_inputs_name_the_argument():
    params = default_lateral_motion_params()
    targets = np.zeros((5, 3))
    with pytest.raises(ValueError, match="natural_frequency"):
        lateral_motion_model(params._replace(natural_frequency=jnp.array([0.5, -1.0, 1.0])), targets, 0.04)
    with pytest.raises(ValueError, match="damping_ratio"):
        lateral_motion_model(params._replace(damping_ratio=jnp.ones(2)), targets, 0.04)
    with pytest.raises(ValueError, match="targets"):
        lateral_motion_model(params, np.zeros((5, 2)), 0.04)
    with pytest.raises(ValueError, match="targets"):
        lateral_motion_model(params, np.full((5, 3), np.nan), 0.04)
    with pytest.raises(ValueError, match="dt"):
        lateral_motion_model(params, targets, 0.0)
    with pytest.raises(TypeError, match="params"):
        lateral_motion_model(tuple(params), targets, 0.04)


def _params64() -> LateralMotionParams:
    return jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.float64), default_lateral_motion_params())


def _unit_offsets(params, dt):
    """``[K, 3]`` one step's offset per metre of target, and the model's matrices, at ``dt``."""
    model = lateral_motion_model(params, np.ones((2, 3)), dt)
    return model.offsets[0], model.params


def test_the_lateral_model_at_60_hz_composes_to_the_30_hz_one(x64):
    params = _params64()
    # Targets constant over each pair of 60 Hz frames, so the held 30 Hz target is the same input.
    targets_30 = np.random.default_rng(0).uniform(0.0, 7.5, (11, 3))
    fast = lateral_motion_model(params, np.repeat(targets_30, 2, axis=0), 1 / 60)
    slow = lateral_motion_model(params, targets_30, 1 / 30)
    f, q = fast.params.transition_matrices, fast.params.transition_covs
    np.testing.assert_allclose(slow.params.transition_matrices, f @ f, rtol=1e-12, atol=1e-14)
    composed_cov = f @ q @ np.swapaxes(f, -1, -2) + q
    np.testing.assert_allclose(slow.params.transition_covs, composed_cov, rtol=1e-10, atol=1e-16)
    composed_offsets = np.einsum("kij,tkj->tki", f, fast.offsets[0:-1:2]) + fast.offsets[1::2]
    np.testing.assert_allclose(slow.offsets, composed_offsets, rtol=1e-11, atol=1e-13)


def _sample(model_params, unit_offsets, x0, frames, mode_of, target_of, rng):
    """Exact samples of the switching model: states ``[T, 3]``, modes ``[T]`` and the targets ``[T, K]`` each
    frame's state gives the modes. ``mode_of(t, state, mode)`` is the mode of frame ``t`` (that of the step from
    ``t - 1``) from the previous frame's state and mode; the target of frame ``t - 1`` is held over the step."""
    f = np.asarray(model_params.transition_matrices)
    chol = np.linalg.cholesky(np.asarray(model_params.transition_covs))
    states, modes, targets = [np.asarray(x0, float)], [KEEP], [target_of(x0)]
    for t in range(1, frames):
        q = mode_of(t, states[-1], modes[-1])
        states.append(f[q] @ states[-1] + unit_offsets[q] * targets[-1][q] + chol[q] @ rng.standard_normal(3))
        modes.append(q)
        targets.append(target_of(states[-1]))
    return np.array(states), np.array(modes), np.array(targets)


def _constant(mode):
    return lambda t, state, previous: mode


def _fixed_targets(state):
    return np.array([LANE_WIDTH / 2, LANE_WIDTH / 2 + 0.5, 1.5 * LANE_WIDTH])


def _measure(states, params, rng):
    noise = np.array([float(params.position_noise_std), float(params.velocity_noise_std)])
    return states[:, :2] + noise * rng.standard_normal((len(states), 2))


def _padded(array, frames):
    """``array`` with NaN frames appended up to ``frames`` (missing measurements, skipped by the filters), so
    that every filter in this file compiles for one length."""
    return np.concatenate([array, np.full((frames - len(array), *array.shape[1:]), np.nan)])


def _mode_filter(model, mode, target, measurements):
    """Kalman filter of a single mode whose target is constant, in the offset ``e_y = y - target``."""
    p = model.params
    shift = np.array([target, 0.0, 0.0])
    ssm = LinearGaussianSSM(p.initial_means[mode] - shift, p.initial_covs[mode], p.transition_matrices[mode],
                            p.transition_covs[mode], p.emission_matrices[mode], p.emission_covs[mode])
    return kalman_filter(ssm, _padded(measurements - shift[:2], KALMAN_FRAMES))


KALMAN_FRAMES = 3600


def test_likelihood_ratios_agree_between_25_and_60_hz(x64):
    """A 20 s lane change sampled exactly at 300 Hz, then seen at 60 Hz and at 25 Hz with 1 mm and 1 mm/s
    measurement noise: the log-likelihood ratio of the true mode (CHANGE) against KEEP and against PREPARE.

    The modes share the driver's noise density, so in continuous time they are mutually absolutely continuous
    and the ratio has a limit as the rate grows; with small noise both rates sit near it. Measured: the two
    rates differ by at most 9 nats (0.15 %) on ratios of 5400 to 7400 nats over two paths; the difference comes from
    the independent measurement noise at each rate and the path between 25 Hz samples. The test allows
    0.5 % + 2 nats. With the modes' noise densities unequal (0.02, 0.05 and 0.18 m^2/s^5, other frequencies),
    the same comparison gave ratios 11 % apart at this noise and 44 % apart at 10 um: the ratio then grows with
    the rate, and a model whose modes differ in diffusion is not portable across rates.
    """
    params = _params64()._replace(position_noise_std=jnp.asarray(1e-3), velocity_noise_std=jnp.asarray(1e-3))
    fine_dt = 1 / 300
    unit, fine_params = _unit_offsets(params, fine_dt)
    target = _fixed_targets(None)
    for seed in range(2):
        rng = np.random.default_rng(seed)
        states, _, _ = _sample(fine_params, np.asarray(unit), [LANE_WIDTH / 2, 0.0, 0.0], 6001, _constant(CHANGE),
                               _fixed_targets, rng)
        ratios = {}
        for every in (5, 12):
            seen = states[::every]
            y = _measure(seen, params, rng)
            model = lateral_motion_model(params, np.tile(target, (len(seen), 1)), every * fine_dt,
                                         initial_mean=seen[0], initial_std=np.array([0.1, 0.1, 0.5]))
            loglik = [float(_mode_filter(model, q, target[q], y).log_likelihood) for q in range(3)]
            ratios[every] = np.array([loglik[CHANGE] - loglik[KEEP], loglik[CHANGE] - loglik[PREPARE]])
        assert np.all(ratios[5] > 50.0)
        np.testing.assert_allclose(ratios[12], ratios[5], rtol=0.005, atol=2.0)


NEAR_TARGET = 0.3
"""Distance [m] from the new lane's centre at which a lane change ends."""


def _lane_change_modes(dt):
    """KEEP for 6 s, PREPARE for 3 s, CHANGE until the car is within `NEAR_TARGET` of the left lane's centre,
    then KEEP."""
    def mode_of(t, state, previous):
        if t * dt < 6.0:
            return KEEP
        if t * dt < 9.0:
            return PREPARE
        if previous == CHANGE and abs(state[0] - 1.5 * LANE_WIDTH) < NEAR_TARGET:
            return KEEP
        return CHANGE if previous in (PREPARE, CHANGE) else KEEP
    return mode_of


def _lane_targets(state):
    """KEEP: the current lane's centre; PREPARE: the right lane's centre 0.5 m toward the left lane; CHANGE:
    the left lane's centre."""
    lane = np.clip(np.floor(state[0] / LANE_WIDTH), 0, 1)
    return np.array([(lane + 0.5) * LANE_WIDTH, LANE_WIDTH / 2 + 0.5, 1.5 * LANE_WIDTH])


def _guard_log_transitions(measurements, dt):
    """``[T-1, 3, 3]`` log transitions from rates [1/s]: KEEP -> PREPARE 0.3, PREPARE -> CHANGE 0.5 and -> KEEP
    0.1, CHANGE -> KEEP 2 once the measured position is within `NEAR_TARGET` of the left lane's centre, 0.02
    before; 0.01-0.02 elsewhere."""
    near = np.abs(measurements[:-1, 0] - 1.5 * LANE_WIDTH) < NEAR_TARGET
    rates = np.zeros((len(near), 3, 3))
    rates[:, KEEP, PREPARE], rates[:, KEEP, CHANGE] = 0.3, 0.02
    rates[:, PREPARE, KEEP], rates[:, PREPARE, CHANGE] = 0.1, 0.5
    rates[:, CHANGE, KEEP], rates[:, CHANGE, PREPARE] = np.where(near, 2.0, 0.02), 0.01
    probs = 1.0 - np.exp(-rates * dt)
    diagonal = np.arange(3)
    probs[:, diagonal, diagonal] = 1.0 - probs.sum(-1)
    return np.log(probs)


SWITCHING_FRAMES = 1200


@pytest.mark.parametrize("hz", [25, 60])
def test_gpb2_on_the_model_recovers_the_mode_path(x64, hz):
    """A 20 s lane change sampled from the switching model (1 cm, 2 cm/s measurement noise) with a known mode
    path, filtered by GPB2 with guard-like per-step transitions: the true mode has the highest filtered
    probability on more than 90 % of the frames (measured: 0.93-0.97 at 25 Hz and 0.95 at 60 Hz, seeds 10-11).
    The misses are the first frames after each switch, before the evidence for the new mode accumulates."""
    params = _params64()
    shares = []
    for seed in range(2):
        y, modes, targets = _lane_change_episode(params, hz, seed=10 + seed)
        model = lateral_motion_model(params, targets, 1.0 / hz)
        result = gpb2_filter(model.params, _guard_log_transitions(np.nan_to_num(y), 1.0 / hz), y,
                             offsets=model.offsets)
        predicted = np.argmax(np.asarray(result.mode_probs)[:len(modes)], axis=1)
        shares.append(float(np.mean(predicted == modes)))
    assert min(shares) > 0.9, shares


@pytest.mark.parametrize("hz", [25, 60])
@pytest.mark.parametrize("mode", [KEEP, CHANGE])
def test_true_mode_innovations_are_white_and_unit(x64, hz, mode):
    """60 s in one mode, sampled exactly at the data's rate (1 cm, 2 cm/s measurement noise): the true-mode
    Kalman filter's whitened innovations have lag-1 autocorrelation |rho| < 0.1 on each component (4 standard
    errors at 25 Hz, 1 / sqrt(1500)) and unit mean square within 4 standard errors, 4 sqrt(2 / N): the
    likelihood needs no temperature. Measured on 25 s samples over six seeds: |rho| <= 0.11 at 25 Hz and
    <= 0.06 at 60 Hz, mean squares 0.85-1.10 at 25 Hz and 0.93-1.06 at 60 Hz."""
    params = _params64()
    dt = 1.0 / hz
    unit, model_params = _unit_offsets(params, dt)
    frames = round(60.0 / dt)
    rng = np.random.default_rng(hz + mode)
    target = _fixed_targets(None)
    states, _, _ = _sample(model_params, np.asarray(unit), [LANE_WIDTH / 2, 0.0, 0.0], frames, _constant(mode),
                           _fixed_targets, rng)
    model = lateral_motion_model(params, np.tile(target, (frames, 1)), dt, initial_mean=states[0])
    result = _mode_filter(model, mode, target[mode], _measure(states, params, rng))
    chol = np.linalg.cholesky(np.asarray(result.innovation_covs)[:frames])
    white = np.linalg.solve(chol, np.asarray(result.innovations)[:frames, :, None])[..., 0][1:]
    rho = [np.corrcoef(component[:-1], component[1:])[0, 1] for component in white.T]
    assert np.all(np.abs(rho) < 0.1), rho
    np.testing.assert_allclose(np.mean(white**2, axis=0), 1.0, atol=4 * np.sqrt(2 / len(white)))


def _lane_change_episode(params, hz, seed):
    """Measurements ``[T, 2]``, true modes ``[T]`` and mode targets ``[T, K]`` of one sampled 20 s lane change,
    padded to `SWITCHING_FRAMES`."""
    dt = 1.0 / hz
    unit, model_params = _unit_offsets(params, dt)
    frames = round(20.0 / dt)
    rng = np.random.default_rng(seed)
    states, modes, targets = _sample(model_params, np.asarray(unit), [LANE_WIDTH / 2, 0.0, 0.0], frames,
                                     _lane_change_modes(dt), _lane_targets, rng)
    held = np.concatenate([targets, np.repeat(targets[-1:], SWITCHING_FRAMES - frames, axis=0)])
    return _padded(_measure(states, params, rng), SWITCHING_FRAMES), modes, held


def test_lateral_model_in_float32():
    params = default_lateral_motion_params()
    targets = np.tile(np.asarray(_fixed_targets(None), np.float32), (50, 1))
    model = lateral_motion_model(params, targets, 0.04)
    leaves = [*model.params, model.offsets]
    assert all(leaf.dtype == jnp.float32 for leaf in leaves)
    assert all(np.all(np.isfinite(np.asarray(leaf))) for leaf in leaves)
    assert np.all(np.linalg.eigvalsh(np.asarray(model.params.transition_covs, np.float64)) > -1e-9)
    with jax.enable_x64(True):
        reference = lateral_motion_model(_params64(), targets.astype(np.float64), 0.04)
        np.testing.assert_allclose(model.offsets, reference.offsets, rtol=1e-5, atol=1e-7)
        np.testing.assert_allclose(model.params.transition_covs, reference.params.transition_covs, rtol=1e-3,
                                   atol=1e-10)


def test_the_velocity_and_driver_noise_discretise_as_the_integral_of_their_diffusion(x64):
    """Every mode's one-step covariance at 10 Hz against ``int_0^dt expm(A u) L Qc L^T expm(A u)^T du`` by
    Gauss-Legendre quadrature of scipy's ``expm`` (not Van Loan's block exponential), ``A``, ``L`` and ``Qc``
    written out here from the model's equations: the white velocity noise ``c_v`` enters ``v_y`` and the driver's
    ``c_q`` enters ``a_d``. The transition matrix is checked against scipy's ``expm`` too."""
    from scipy.linalg import expm

    params = _params64()._replace(velocity_density=jnp.asarray(0.03), driver_accel_density=jnp.asarray([0.02,
                                                                                                         0.05, 0.1]))
    dt = 0.1
    _, model_params = _unit_offsets(params, dt)
    nodes, weights = np.polynomial.legendre.leggauss(40)
    nodes, weights = 0.5 * dt * (nodes + 1.0), 0.5 * dt * weights
    for q in range(3):
        omega, zeta, tau = (float(getattr(params, f)[q]) for f in ("natural_frequency", "damping_ratio",
                                                                    "driver_time_constant"))
        a = np.array([[0.0, 1.0, 0.0], [-omega**2, -2.0 * zeta * omega, 1.0], [0.0, 0.0, -1.0 / tau]])
        diffusion = np.diag([0.0, float(params.velocity_density), float(params.driver_accel_density[q])])
        expected = sum(w * expm(a * u) @ diffusion @ expm(a * u).T for u, w in zip(nodes, weights, strict=True))
        np.testing.assert_allclose(model_params.transition_covs[q], expected, rtol=1e-10, atol=1e-16)
        np.testing.assert_allclose(model_params.transition_matrices[q], expm(a * dt), rtol=1e-12, atol=1e-14)
    # Both channels matter: without the velocity noise the covariance differs by more than the tolerance.
    without = np.asarray(_unit_offsets(params._replace(velocity_density=jnp.asarray(1e-12)), dt)[1].transition_covs)
    assert np.max(np.abs(without - np.asarray(model_params.transition_covs))) > 1e-4
