"""The switching state-space emission: its Kalman likelihood along a mode path against the joint Gaussian of the
stacked measurements (numpy), parameter recovery from data sampled from a known switching lateral driver, white
innovations under the true model, and the emission behind ``HybridModel`` (fit, posterior, stream, files)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.optimize
from jax import flatten_util  # noqa: F401  (jax.flatten_util)

from hybrid.core.lateral_motion import LateralMotionParams, default_lateral_motion_params, switching_lateral_model
from hybrid.core.switching_emission import SwitchingInputs, motion_params, path_kalman
from hybrid.core.tempering import ar1_temperature
from hybrid.models.hybrid_model import HybridModel
from tests.hybrid.scenarios import simulate_episodes, true_model


def _inputs(params, targets, dt, n_frames, mean0, std0):
    model = switching_lateral_model(params, targets, dt, None, mean0, std0)
    return SwitchingInputs(model.params, jnp.zeros((n_frames - 1, 3, 3)), jnp.zeros((n_frames, 2)),
                           jnp.ones((n_frames,), bool), model.offsets)


def test_path_kalman_is_the_joint_gaussian_of_the_measurements(x64):
    """Stack ``y_0..y_{T-1}`` along a fixed mode path: their mean and covariance follow from the linear system in
    closed form; the Kalman filter's log likelihood must be that Gaussian's log density."""
    rng = np.random.default_rng(0)
    params = LateralMotionParams(*(jnp.asarray(a, jnp.float64) for a in (
        [1.2, 0.8, 0.6], [0.9, 1.1, 0.7], [0.8, 1.5, 1.1], [0.05, 0.02, 0.08], 0.07, 0.04, 0.03)))
    frames, dt = 7, 0.1
    targets = rng.normal(size=(frames, 3))
    path = rng.integers(0, 3, size=frames)
    mean0, std0 = np.array([0.3, -0.1, 0.0]), np.array([0.5, 0.4, 0.2])
    inputs = _inputs(params, targets, dt, frames, mean0, std0)
    ys = rng.normal(size=(frames, 2)) * 0.5
    p = inputs.params
    f, q, h, r = (np.asarray(a) for a in (p.transition_matrices, p.transition_covs, p.emission_matrices[0],
                                             p.emission_covs[0]))
    offsets = np.asarray(inputs.offsets)
    # x_t = A_t x_0 + c_t + sum_s B_{t,s} w_s  with A, c, B built step by step along the path
    d = 3
    a_t, c_t, b_t = np.eye(d), np.zeros(d), []
    means, loadings = [], []
    for t in range(frames):
        if t > 0:
            ft = f[path[t]]
            a_t, c_t = ft @ a_t, ft @ c_t + offsets[t - 1, path[t]]
            b_t = [ft @ b for b in b_t] + [np.eye(d)]
        means.append(h @ (a_t @ mean0 + c_t))
        loadings.append((h @ a_t, [h @ b for b in b_t]))
    cov = np.zeros((2 * frames, 2 * frames))
    p0 = np.diag(std0**2)
    for i in range(frames):
        for j in range(frames):
            ai, bi = loadings[i]
            aj, bj = loadings[j]
            block = ai @ p0 @ aj.T
            for s in range(min(len(bi), len(bj))):
                block = block + bi[s] @ q[path[s + 1]] @ bj[s].T
            if i == j:
                block = block + r
            cov[2 * i:2 * i + 2, 2 * j:2 * j + 2] = block
    diff = ys.ravel() - np.concatenate(means)
    expected = -0.5 * (diff @ np.linalg.solve(cov, diff) + np.linalg.slogdet(2 * np.pi * cov)[1])
    got = path_kalman(inputs._replace(measurements=jnp.asarray(ys)), jnp.asarray(path)).log_likelihood
    np.testing.assert_allclose(float(got), expected, rtol=0, atol=1e-9)


def _sample_paths(params, dt, n_episodes, frames, rng):
    """Episodes of a known switching lateral driver: modes switch at random times between lane keeping toward 0
    and a pull toward +-1 m, measured with the model's noise. Returns targets, paths, measurements."""
    targets = np.zeros((n_episodes, frames, 3))
    targets[..., 1], targets[..., 2] = 0.6, 1.0
    paths = np.zeros((n_episodes, frames), int)
    ys = np.zeros((n_episodes, frames, 2))
    for e in range(n_episodes):
        model = switching_lateral_model(params, jnp.asarray(targets[e]), dt)
        f, q = np.asarray(model.params.transition_matrices), np.asarray(model.params.transition_covs)
        offsets = np.asarray(model.offsets)
        switches = np.sort(rng.choice(np.arange(20, frames - 20), 4, replace=False))
        path = np.zeros(frames, int)
        for k, s in enumerate(switches):
            path[s:] = (k + 1) % 3
        x = np.array([0.0, 0.0, 0.0])
        for t in range(frames):
            if t > 0:
                x = f[path[t]] @ x + offsets[t - 1, path[t]] + rng.multivariate_normal(np.zeros(3), q[path[t]])
            ys[e, t] = x[:2] + rng.normal(size=2) * np.array([params.position_noise_std, params.velocity_noise_std])
        paths[e] = path
    return targets, paths, ys


def test_supervised_fit_recovers_a_known_switching_driver_within_four_standard_errors(x64):
    """Maximum likelihood along the known mode paths (the supervised objective) on data sampled from the model;
    standard errors from the inverse Hessian of the negative log likelihood."""
    rng = np.random.default_rng(1)
    true = LateralMotionParams(*(jnp.asarray(a, jnp.float64) for a in (
        [1.0, 1.4, 0.8], [1.0, 0.8, 0.7], [1.0, 1.0, 1.0], [0.05, 0.05, 0.05], 0.05, 0.01, 0.004)))
    dt, frames = 0.1, 300
    targets, paths, ys = _sample_paths(true, dt, 10, frames, rng)

    def nll(log_motion):
        params = motion_params(log_motion)

        def one(target, path, y):
            model = switching_lateral_model(params, target, dt, None, jnp.zeros(3), jnp.asarray([0.3, 0.3, 0.3]))
            inputs = SwitchingInputs(model.params, jnp.zeros((frames - 1, 3, 3)), y, jnp.ones((frames,), bool),
                                     model.offsets)
            return path_kalman(inputs, path).log_likelihood

        return -jnp.sum(jax.vmap(one)(jnp.asarray(targets), jnp.asarray(paths), jnp.asarray(ys)))

    start, unravel = jax.flatten_util.ravel_pytree(jax.tree_util.tree_map(lambda a: jnp.log(a) + 0.2, true))
    value_and_grad = jax.jit(jax.value_and_grad(lambda v: nll(unravel(v))))

    def objective(v):
        value, grad = value_and_grad(jnp.asarray(v))
        return float(value), np.asarray(grad, np.float64)

    result = scipy.optimize.minimize(objective, np.asarray(start), jac=True, method="L-BFGS-B",
                                     options={"maxiter": 500, "gtol": 1e-6})
    flat = jnp.asarray(result.x)
    hessian = jax.jit(jax.hessian(lambda v: nll(unravel(v))))(flat)
    se = np.sqrt(np.diag(np.linalg.inv(np.asarray(hessian))))
    truth = np.asarray(jax.flatten_util.ravel_pytree(jax.tree_util.tree_map(jnp.log, true))[0])
    z = (np.asarray(flat) - truth) / se
    assert np.all(np.abs(z) < 4), z
    assert np.all(se < 0.5)  # the test has power: every parameter is pinned to within a factor e^0.5


def test_innovations_are_white_under_the_true_model(x64):
    rng = np.random.default_rng(2)
    true = LateralMotionParams(*(jnp.asarray(a, jnp.float64) for a in (
        [1.0, 1.4, 0.8], [1.0, 0.8, 0.7], [1.0, 1.0, 1.0], [0.05, 0.05, 0.05], 0.05, 0.03, 0.002)))
    dt, frames = 1 / 25, 600
    targets, paths, ys = _sample_paths(true, dt, 4, frames, rng)
    white = []
    for e in range(4):
        inputs = _inputs(true, jnp.asarray(targets[e]), dt, frames, jnp.zeros(3), jnp.asarray([0.3, 0.3, 0.3]))
        white.append(path_kalman(inputs._replace(measurements=jnp.asarray(ys[e])), jnp.asarray(paths[e])).innovations)
    white = np.asarray(white)[:, 1:]
    assert np.var(white) == pytest.approx(1.0, abs=0.1)
    assert ar1_temperature(white) == pytest.approx(1.0, abs=0.1)
    # a model whose driver and velocity noise are 10 times too small sees correlated, oversized innovations
    wrong = true._replace(driver_accel_density=true.driver_accel_density / 10,
                          velocity_density=true.velocity_density / 10)
    inputs = _inputs(wrong, jnp.asarray(targets[0]), dt, frames, jnp.zeros(3), jnp.asarray([0.3, 0.3, 0.3]))
    bad = np.asarray(path_kalman(inputs._replace(measurements=jnp.asarray(ys[0])), jnp.asarray(paths[0])).innovations)
    assert ar1_temperature(bad[1:]) > 1.2


@pytest.fixture(scope="module")
def switching_data():
    model = true_model()
    states, modes, pos, vel, present = simulate_episodes(model, 6, 400, seed=7)
    fitted = HybridModel(emission="switching")
    episodes = fitted.episodes(states, pos, vel, present, labels=modes)
    fitted.fit(episodes, objective="supervised", n_steps=30, polish_steps=5, batch_size=3)
    return fitted, episodes, (states, modes, pos, vel, present)


def test_switching_model_fits_filters_smooths_and_streams(switching_data):
    model, episodes, (states, modes, pos, vel, present) = switching_data
    assert model.emission == "switching" and model.likelihood_temperature == 1.0
    assert model.innovation_temperature is not None and model.innovation_temperature >= 1.0
    post = model.posterior(episodes)
    for probs in (post.filtered, post.smoothed):
        assert probs.shape == (6, 399, 3)
        np.testing.assert_allclose(np.asarray(probs).sum(-1), 1.0, atol=1e-5)
    assert post.viterbi.shape == (6, 399)
    stream = model.stream()
    online = [stream.update(states[0, t], pos[0, t], vel[0, t], present[0, t]) for t in range(60)]
    assert online[0] is None
    np.testing.assert_allclose(np.stack(online[1:]), post.filtered[0, :59], atol=2e-4)
    with pytest.raises(ValueError, match="likelihood_temperature"):
        model.posterior(episodes, 4.0)


def test_switching_model_file_round_trip(tmp_path, switching_data):
    model, episodes, _ = switching_data
    loaded = HybridModel.load(model.save(tmp_path / "switching.npz"))
    assert loaded.config == model.config and loaded.emission == "switching"
    assert loaded.innovation_temperature == model.innovation_temperature
    one = jax.tree_util.tree_map(lambda a: a[0], episodes)
    np.testing.assert_array_equal(loaded.posterior(one).filtered, model.posterior(one).filtered)


def test_a_schema_3_switching_file_loads_without_velocity_noise(tmp_path, switching_data):
    """A file written before the velocity noise (schema 3: no such leaf) loads as the model without it: every
    stored parameter as saved, the velocity noise density e^-30 m^2/s^3, and the same posterior as the fitted
    model with that density."""
    import json

    model, episodes, _ = switching_data
    path = model.save(tmp_path / "switching.npz")
    leaf = "['params'].log_motion.velocity_density"
    with np.load(path) as f:
        arrays = {k: f[k] for k in f.files}
    header = json.loads(str(arrays["__header__"]))
    del arrays[header["array_keys"].pop(leaf)]
    del header["arrays"][leaf]
    header["schema_version"] = 3
    arrays["__header__"] = np.array(json.dumps(header))
    np.savez(tmp_path / "v3.npz", **arrays)
    loaded = HybridModel.load(tmp_path / "v3.npz")
    motion, fitted = loaded.params.log_motion, model.params.log_motion
    assert float(motion.velocity_density) == -30.0
    for field in motion._fields[:-1]:
        np.testing.assert_array_equal(getattr(motion, field), getattr(fitted, field))
    model.params = model.params._replace(log_motion=fitted._replace(velocity_density=motion.velocity_density))
    try:
        one = jax.tree_util.tree_map(lambda a: a[0], episodes)
        np.testing.assert_allclose(loaded.posterior(one).filtered, model.posterior(one).filtered, atol=1e-6)
    finally:
        model.params = model.params._replace(log_motion=fitted)


def test_switching_latent_objective_has_the_finite_difference_gradient(x64):
    from hybrid.core.joint import marginal_log_likelihood

    model = true_model(emission="switching")
    states, modes, pos, vel, present = simulate_episodes(true_model(), 1, 60, seed=3)
    episode = model.episode(states[0], pos[0], vel[0], present[0], labels=modes[0])
    episode = jax.tree_util.tree_map(lambda a: a.astype(jnp.float64) if a.dtype == jnp.float32 else a, episode)
    params = jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.float64), model.params)

    def value(log_motion):
        p = params._replace(log_motion=log_motion)
        return marginal_log_likelihood(p, model.config, model.vehicle, model.normaliser, episode, True)[0]

    grad = jax.grad(value)(params.log_motion)
    for field in ("natural_frequency", "driver_accel_density"):
        for k in range(3):
            step = jnp.zeros(3).at[k].set(1e-6)
            plus = params.log_motion._replace(**{field: getattr(params.log_motion, field) + step})
            minus = params.log_motion._replace(**{field: getattr(params.log_motion, field) - step})
            numeric = (value(plus) - value(minus)) / 2e-6
            assert float(getattr(grad, field)[k]) == pytest.approx(float(numeric), rel=1e-4, abs=1e-5)


def test_unknown_emission_is_refused():
    with pytest.raises(ValueError, match="emission"):
        HybridModel(emission="kalman")
    assert default_lateral_motion_params().natural_frequency.shape == (3,)
