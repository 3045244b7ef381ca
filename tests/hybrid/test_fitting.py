"""Parameter recovery: data sampled from a known hybrid driver, fitted with and without labels."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hybrid.core.fitting import _Phase, _polish_phase, minibatch_indices, polish_validation_slack, trainable_mask
from hybrid.core.guards import guard_in_raw_units, transition_log_matrices
from hybrid.core.joint import episode_terms
from hybrid.models.hybrid_model import HybridModel
from tests.hybrid.scenarios import simulate_episodes, true_model

N_EPISODES, N_FRAMES = 130, 900  # 116 870 labelled steps, 107 880 of them for training
N_TRAIN = 120
KEY_WEIGHTS = (((0, 1), "lead_TTC"), ((1, 2), "other_behind_dx"), ((2, 0), "ego_heading"))


@pytest.fixture(scope="module")
def dataset():
    truth = true_model()
    states, modes, pos, vel, present = simulate_episodes(truth, N_EPISODES, N_FRAMES, seed=11)
    batch = HybridModel().episodes(states, pos, vel, present, labels=modes)
    train = jax.tree_util.tree_map(lambda a: a[:N_TRAIN], batch)
    validation = jax.tree_util.tree_map(lambda a: a[N_TRAIN:], batch)
    return truth, train, validation, modes


def perturbed_model():
    """Start far from the truth: slower, wider lateral laws, 3x the noise, another drift and speed."""
    model = HybridModel()
    d = model.params.dynamics
    d = d._replace(
        lateral_speed=d.lateral_speed * 0.6,
        lateral_gain=d.lateral_gain * 1.6,
        log_noise_std=d.log_noise_std + np.log(3.0),
        controls=d.controls._replace(prepare_offset=0.2, desired_speed=16.0),
    )
    model.params = model.params._replace(dynamics=d)
    return model


def dynamics_vector(d):
    return jnp.concatenate(
        [
            d.lateral_speed,
            d.lateral_gain,
            d.log_noise_std.ravel(),
            jnp.stack([d.controls.prepare_offset, d.controls.desired_speed]),
        ]
    )


def with_dynamics_vector(d, v):
    k = d.log_noise_std.size
    return d._replace(
        lateral_speed=v[:3],
        lateral_gain=v[3:6],
        log_noise_std=v[6 : 6 + k].reshape(d.log_noise_std.shape),
        controls=d.controls._replace(prepare_offset=v[6 + k], desired_speed=v[7 + k]),
    )


def summed_hessian(loss, v, episodes) -> np.ndarray:
    """``sum_e d^2 loss(v, e) / dv^2`` over the batched ``episodes``, one episode's Hessian at a time (the
    Hessian of the whole sum would keep every episode's intermediates, once per parameter: gigabytes)."""
    per_episode = jax.jit(lambda v, ep: jax.hessian(loss)(v, ep))
    total = jax.lax.map(lambda ep: per_episode(v, ep), episodes)
    return np.asarray(jnp.sum(total, axis=0), dtype=np.float64)


def dynamics_standard_errors(model, episodes):
    """sqrt(diag(H^-1)) of the labelled emission log-likelihood in the dynamics parameters."""
    d0 = model.params.dynamics

    def neg_loglik(v, ep):
        params = model.params._replace(dynamics=with_dynamics_vector(d0, v))
        _, _, log_lik = episode_terms(params, model.config, model.vehicle, model.normaliser, ep)
        return -jnp.sum(log_lik[jnp.arange(log_lik.shape[0]), ep.labels[:-1]])

    with jax.enable_x64(True):  # 65 000 terms: the curvature needs float64 sums
        v0 = dynamics_vector(d0).astype(jnp.float64)
        hessian = summed_hessian(neg_loglik, v0, episodes)
    return np.sqrt(np.diag(np.linalg.inv(np.asarray(hessian, dtype=np.float64))))


def guard_contrast_standard_errors(model, episodes):
    """Standard errors of the off-diagonal allowed guard entries (contrasts to staying), raw feature units."""
    allowed = model.config.graph.allowed
    edges = [(i, j) for i in range(3) for j in range(3) if allowed[i, j] and i != j]
    g0 = model.params.guard
    f = g0.weights.shape[-1]

    def with_vector(v):
        bias, weights = g0.bias.astype(v.dtype), g0.weights.astype(v.dtype)
        for n, (i, j) in enumerate(edges):
            block = v[n * (f + 1) : (n + 1) * (f + 1)]
            bias, weights = bias.at[i, j].set(block[0]), weights.at[i, j].set(block[1:])
        return g0._replace(bias=bias, weights=weights)

    def neg_loglik(v, ep):
        lm = transition_log_matrices(with_vector(v), model.normaliser(ep.features[:-2]), allowed)
        labels = ep.labels[:-1]
        return -jnp.sum(lm[jnp.arange(lm.shape[0]), labels[:-1], labels[1:]])

    v0 = jnp.concatenate([jnp.concatenate([g0.bias[i, j][None], g0.weights[i, j]]) for i, j in edges])
    with jax.enable_x64(True):
        cov = np.linalg.pinv(summed_hessian(neg_loglik, v0.astype(jnp.float64), episodes))
    se = {}
    for n, (i, j) in enumerate(edges):
        w_se = np.sqrt(np.diag(cov)[n * (f + 1) + 1 : (n + 1) * (f + 1)])
        se[(i, j)] = w_se / np.asarray(model.normaliser.scale)
    return se


def raw_contrast(guard, normaliser, edge, feature_index):
    raw = guard_in_raw_units(guard, normaliser.mean, normaliser.scale)
    i, j = edge
    return float(raw.weights[i, j, feature_index] - raw.weights[i, i, feature_index])


@pytest.mark.slow
def test_supervised_fit_recovers_guard_and_dynamics_within_a_few_standard_errors(dataset):
    truth, train, validation, _ = dataset
    model = perturbed_model()
    model.fit(
        train, validation, objective="supervised", n_steps=500, batch_size=12, l2=1e-4, eval_every=10, patience=15
    )
    assert model.history.val_loss[-1] < model.history.val_loss[0]
    names = model.config.spec.names
    # dynamics: every parameter within 4 standard errors (and the SEs are small: the data say a lot)
    se = dynamics_standard_errors(model, train)
    fitted = np.asarray(dynamics_vector(model.params.dynamics))
    target = np.asarray(dynamics_vector(truth.params.dynamics))
    z = (fitted - target) / se
    assert np.all(np.abs(z) < 4.0), (fitted, target, se)
    # guard: the weights that drive the switches, as contrasts to staying, in raw feature units
    guard_se = guard_contrast_standard_errors(model, train)
    for edge, name in KEY_WEIGHTS:
        k = names.index(name)
        est = raw_contrast(model.params.guard, model.normaliser, edge, k)
        true = float(truth.params.guard.weights[edge][k])
        assert abs(est - true) < 4.0 * guard_se[edge][k] + 0.05 * abs(true), (edge, name, est, true, guard_se[edge][k])


@pytest.mark.slow
def test_latent_fit_recovers_the_dynamics_and_the_modes_from_unlabelled_data(dataset):
    truth, train, validation, modes = dataset
    model = perturbed_model()
    model.fit(train, validation, objective="latent", n_steps=300, batch_size=12, l2=1e-4, eval_every=10, patience=10)
    d, t = model.params.dynamics, truth.params.dynamics
    np.testing.assert_allclose(d.lateral_speed, t.lateral_speed, rtol=0.15)
    np.testing.assert_allclose(d.lateral_gain, t.lateral_gain, rtol=0.25)
    np.testing.assert_allclose(jnp.exp(d.log_noise_std), jnp.exp(t.log_noise_std), rtol=0.15)
    assert float(d.controls.desired_speed) == pytest.approx(float(t.controls.desired_speed), rel=0.02)
    # the switching weights keep their sign and size; the CHANGE -> KEEP switch on the heading is so sharp in
    # the truth (-300 per rad) that beyond a steepness the data cannot tell, so for it only the sign and a
    # lower bound on the steepness are identifiable
    names = model.config.spec.names
    for edge, name in KEY_WEIGHTS:
        k = names.index(name)
        est = raw_contrast(model.params.guard, model.normaliser, edge, k)
        true = float(truth.params.guard.weights[edge][k])
        upper = 2.0 if name != "ego_heading" else 1.5
        assert np.sign(est) == np.sign(true) and 1.0 / 3.0 < est / true < upper, (edge, name, est, true)
    # the fitted guard gives the true transition probabilities on held-out frames
    allowed = model.config.graph.allowed
    fitted = jax.vmap(lambda z: transition_log_matrices(model.params.guard, model.normaliser(z), allowed))(
        validation.features
    )
    target = jax.vmap(lambda z: transition_log_matrices(truth.params.guard, z, allowed))(validation.features)
    visited = modes[N_TRAIN:]
    rows_fit = np.take_along_axis(np.exp(np.asarray(fitted)), visited[..., None, None], axis=2)[..., 0, :]
    rows_true = np.take_along_axis(np.exp(np.asarray(target)), visited[..., None, None], axis=2)[..., 0, :]
    assert 0.5 * np.abs(rows_fit - rows_true).sum(-1).mean() < 0.02
    # and the smoothed posterior finds the true modes of held-out episodes
    post = model.posterior(validation)
    true_modes = modes[N_TRAIN:, :-1]
    accuracy = float(np.mean(np.asarray(post.smoothed).argmax(-1) == true_modes))
    assert accuracy > 0.95


@pytest.mark.parametrize("n_episodes, batch_size", [(40, 16), (7, 7), (1, 1)])
def test_minibatches_drawn_up_front_are_the_step_by_step_draws(n_episodes, batch_size):
    """The fit draws every minibatch in one device call; they are the draws of splitting the key step by step."""
    key = jax.random.key(5)
    drawn = minibatch_indices(key, 25, n_episodes, batch_size)
    assert drawn.shape == (25, batch_size) and isinstance(drawn, np.ndarray)
    for step in range(25):
        key, batch_key = jax.random.split(key)
        expected = np.asarray(jax.random.choice(batch_key, n_episodes, (batch_size,), replace=False))
        np.testing.assert_array_equal(drawn[step], expected)
        assert len(set(drawn[step].tolist())) == batch_size  # without replacement


def test_polish_validation_slack_is_half_a_nat_per_trainable_parameter():
    model = HybridModel()
    mask = trainable_mask(model.params)
    leaves = jax.tree_util.tree_leaves(model.params)
    n_trainable = sum(np.size(a) for a, m in zip(leaves, jax.tree_util.tree_leaves(mask), strict=True) if m)
    # the LQR gains and IDM are fixed, the label confusion too: fewer than all the leaves' entries
    assert 0 < n_trainable < sum(np.size(a) for a in leaves)
    assert polish_validation_slack(model.params, mask, 2000.0) == pytest.approx(0.5 * n_trainable / 2000.0)


@pytest.mark.parametrize("val_change, last_loss, kept", [
    (-1e-3, -1.0, True),  # better on validation
    (2e-5, -1.0, True),  # worse by less than the slack: sampling noise, kept
    (2e-3, -1.0, False),  # worse by more than the slack
    (-1e-3, np.nan, False),  # the line search failed
])
def test_the_polish_is_kept_unless_validation_gets_worse_than_noise_allows_or_it_fails(val_change, last_loss, kept):
    before, after = {"p": 0.0}, {"p": 1.0}
    val_loss = {0.0: -5.0, 1.0: -5.0 + val_change}

    def polish(params):
        return after, jnp.asarray([-0.5, last_loss])

    def evaluate(params, episodes):
        return val_loss[params["p"]] if episodes == "validation" else -1.0

    history = {"step": [], "train_loss": [], "val_loss": []}
    phase = _Phase(before, 40, 40, False)
    out = _polish_phase(phase, polish, evaluate, "train", "validation", 8, history, slack=1e-4)
    assert (out.params is after) == kept and (out.params is before) == (not kept)
    assert history["step"] == ([48] if kept else [])


def test_the_polish_descends_within_the_ranges_and_reuses_its_line_searchs_last_evaluation(monkeypatch):
    """On exact simulator states the switching emission's position noise runs to its lower bound; started there, the
    polish keeps it there (the result is its own projection) and its loss never rises. Against plain L-BFGS on the
    same projected loss that evaluates the value and gradient afresh at the start of every iteration: the same
    iterates, with one evaluation fewer per iteration but the first."""
    import optax

    from hybrid.core import fitting

    states, modes, pos, vel, present = simulate_episodes(true_model(), 6, 300, seed=3)
    model = HybridModel(emission="switching")
    train = model.episodes(states, pos, vel, present, labels=modes)
    model.fit(train, n_steps=40, batch_size=6, polish_steps=0, fit_temperature=False)
    at_bound = model.params.log_motion._replace(position_noise_std=jnp.float32(-12.0))
    model.params = model.params._replace(log_motion=at_bound)
    calls = []
    counted = fitting.objective_loss

    def objective_loss(*args, **kwargs):
        jax.debug.callback(lambda: calls.append(1))
        return counted(*args, **kwargs)

    monkeypatch.setattr(fitting, "objective_loss", objective_loss)
    n_iter = 12
    mask = trainable_mask(model.params)
    n_total = jnp.float32(np.asarray(train.weights).sum())
    static = dict(config=model.config, objective="supervised", label_noise=False, l2=1e-4, l1=0.0, chunking=None)
    data = (train, n_total, model.vehicle, model.normaliser)

    @jax.jit
    def plain_lbfgs(params):
        def loss(p):
            return objective_loss(fitting._project(p), *data, **static)

        solver = optax.lbfgs()

        def body(carry, _):
            p, state = carry
            value, grad = jax.value_and_grad(loss)(p)
            grad = fitting._masked(grad, mask)
            updates, state = solver.update(grad, state, p, value=value, grad=grad, value_fn=loss)
            return (optax.apply_updates(p, fitting._masked(updates, mask)), state), value

        (p, _), values = jax.lax.scan(body, (params, solver.init(params)), None, length=n_iter)
        return fitting._project(p), values

    expected, expected_values = plain_lbfgs(model.params)
    jax.effects_barrier()
    plain_calls, calls[:] = len(calls), []
    polish = jax.jit(fitting._polish.__wrapped__, static_argnames=(*fitting._STATIC, "n_iter"))
    polished, values = polish(model.params, train, n_total, model.vehicle, model.normaliser, mask, n_iter=n_iter,
                              **static)
    jax.effects_barrier()
    assert len(calls) == plain_calls - n_iter + 1
    np.testing.assert_allclose(values, expected_values, rtol=1e-5, atol=1e-4)  # float32 loss, summed otherwise
    for leaf, reference in zip(jax.tree_util.tree_leaves(polished), jax.tree_util.tree_leaves(expected), strict=True):
        np.testing.assert_allclose(leaf, reference, rtol=1e-4, atol=1e-5)
    values = np.asarray(values)
    assert np.all(np.diff(values) <= 1e-6 * np.abs(values[:-1])), values
    assert float(counted(polished, *data, **static)) < values[0] - 1e-4
    for leaf, projected in zip(jax.tree_util.tree_leaves(polished),
                               jax.tree_util.tree_leaves(fitting._project(polished)), strict=True):
        np.testing.assert_array_equal(leaf, projected)
    assert float(polished.log_motion.position_noise_std) == pytest.approx(-12.0)
