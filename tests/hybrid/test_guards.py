import jax
import jax.numpy as jnp
import numpy as np
import pytest
from sklearn.base import clone
from sklearn.linear_model import LogisticRegression
from sklearn.metrics import log_loss
from sklearn.model_selection import cross_val_score
from sklearn.pipeline import make_pipeline
from sklearn.preprocessing import StandardScaler

from hybrid.core.guards import (
    GuardParams,
    guard_in_raw_units,
    guard_log_probs,
    guard_row_log_probs,
    init_guard,
    rescaled_log_transitions,
    transition_log_matrices,
    weight_penalty,
)
from hybrid.core.modes import CHANGE, KEEP, PREPARE, six_mode_graph, three_mode_graph
from hybrid.core.static_classifier import static_log_probs
from hybrid.models.estimators import StaticIntentClassifier

GRAPH = three_mode_graph()


def random_guard(key, n_features=5, k=3):
    kb, kw = jax.random.split(key)
    return GuardParams(jax.random.normal(kb, (k, k)), jax.random.normal(kw, (k, k, n_features)))


@pytest.mark.parametrize("graph", [three_mode_graph(), six_mode_graph()], ids=["three", "six"])
def test_row_log_probs_are_the_rows_of_the_transition_matrix(graph):
    k = graph.n_modes
    params = random_guard(jax.random.key(7), n_features=29, k=k)
    for z in jax.random.normal(jax.random.key(8), (4, 29)):
        full = np.asarray(guard_log_probs(params, z, graph.allowed))
        for mode in range(k):
            row = np.asarray(guard_row_log_probs(params, z, graph.allowed, mode))
            np.testing.assert_array_equal(np.isinf(row), ~graph.allowed[mode])
            np.testing.assert_allclose(row[graph.allowed[mode]], full[mode][graph.allowed[mode]], rtol=1e-5,
                                       atol=1e-5)
    # under vmap, with a batched mode, as the simulator calls it
    modes = jnp.arange(8) % k
    zs = jax.random.normal(jax.random.key(9), (8, 29))
    rows = jax.vmap(guard_row_log_probs, in_axes=(None, 0, None, 0))(params, zs, graph.allowed, modes)
    full = jax.vmap(guard_log_probs, in_axes=(None, 0, None))(params, zs, graph.allowed)
    np.testing.assert_allclose(np.asarray(rows), np.asarray(full)[np.arange(8), np.asarray(modes)], rtol=1e-5,
                               atol=1e-5)


def test_mode_graphs():
    g = three_mode_graph()
    assert g.allowed[KEEP, PREPARE] and g.allowed[PREPARE, CHANGE] and g.allowed[PREPARE, KEEP]
    assert g.allowed[CHANGE, KEEP] and not g.allowed[KEEP, CHANGE] and not g.allowed[CHANGE, PREPARE]
    assert np.all(np.diag(g.allowed))
    assert three_mode_graph(allow_keep_to_change=True).allowed[KEEP, CHANGE]
    six = six_mode_graph()
    assert six.n_modes == 6 and six.allowed[2, 3] and six.allowed[5, 0] and not six.allowed[2, 0]
    with pytest.raises(ValueError, match=r"labels must be modes in 0..2 .* got 3 at index \(1,\)"):
        g.check_labels([0, 3, 1])
    with pytest.raises(ValueError, match="integer modes"):
        g.check_labels([0.5, 1.0])


def test_rows_normalise_over_allowed_targets_and_forbidden_are_minus_inf():
    p = random_guard(jax.random.key(0))
    z = jnp.array([0.3, -1.0, 2.0, 0.0, 5.0])
    lp = np.asarray(guard_log_probs(p, z, GRAPH.allowed))
    np.testing.assert_allclose(np.exp(lp).sum(axis=1), 1.0, rtol=1e-6)
    assert np.all(np.isneginf(lp[~GRAPH.allowed])) and np.all(np.isfinite(lp[GRAPH.allowed]))
    # by hand: row KEEP normalises over KEEP and PREPARE only
    logits = np.asarray(p.bias) + np.asarray(p.weights) @ np.asarray(z)
    row = logits[0, :2]
    np.testing.assert_allclose(lp[0, :2], row - np.log(np.exp(row).sum()), rtol=1e-5, atol=1e-5)


def test_extreme_features_stay_finite_with_finite_gradients():
    p = random_guard(jax.random.key(1))
    for scale in (1e4, 1e8, -1e12):
        z = jnp.full(5, scale)
        lp = guard_log_probs(p, z, GRAPH.allowed)
        assert np.all(np.isfinite(np.asarray(lp)[GRAPH.allowed]))
        grad = jax.grad(lambda q, z=z: jnp.sum(jnp.where(GRAPH.allowed, guard_log_probs(q, z, GRAPH.allowed), 0.0)))(p)
        assert all(np.all(np.isfinite(g)) for g in jax.tree_util.tree_leaves(grad))


def test_gradient_matches_finite_differences(x64):
    p = jax.tree_util.tree_map(lambda a: a.astype(jnp.float64), random_guard(jax.random.key(2)))
    z = jax.random.normal(jax.random.key(3), (7, 5), dtype=jnp.float64)
    labels = jnp.array([0, 1, 2, 0, 0, 1, 1])

    def objective(q):
        lm = transition_log_matrices(q, z, GRAPH.allowed)
        return jnp.sum(lm[jnp.arange(6), labels[:-1], labels[1:]])

    g = jax.grad(objective)(p)
    h = 1e-6
    for idx in [(0, 1, 2), (1, 2, 0), (2, 0, 4), (1, 1, 3)]:
        e = jnp.zeros_like(p.weights).at[idx].set(h)
        fd = (objective(p._replace(weights=p.weights + e)) - objective(p._replace(weights=p.weights - e))) / (2 * h)
        assert float(g.weights[idx]) == pytest.approx(float(fd), rel=1e-6, abs=1e-9)
    assert float(g.weights[0, 2, 0]) == 0.0  # a forbidden edge gets no gradient


def test_jit_and_vmap_equal_loops_and_raw_units():
    p = random_guard(jax.random.key(4))
    z = jax.random.normal(jax.random.key(5), (6, 5))
    batched = jax.jit(transition_log_matrices, static_argnums=())(p, z, GRAPH.allowed)
    for k in range(6):
        np.testing.assert_allclose(batched[k], guard_log_probs(p, z[k], GRAPH.allowed), rtol=1e-6)
    mean, scale = jnp.array([1.0, -2.0, 0.5, 3.0, 0.0]), jnp.array([2.0, 0.5, 1.0, 4.0, 1.5])
    raw = guard_in_raw_units(p, mean, scale)
    x = z * scale + mean
    for k in range(6):
        np.testing.assert_allclose(guard_log_probs(raw, x[k], GRAPH.allowed), batched[k], rtol=1e-4, atol=1e-5)


def test_penalty_ignores_forbidden_edges_and_biases():
    p = init_guard(GRAPH.allowed, 2)
    w = jnp.ones((3, 3, 2))
    assert float(weight_penalty(w, GRAPH.allowed, l2=2.0)) == pytest.approx(7 * 2 * 1.0)
    assert float(weight_penalty(w, None, l2=0.0, l1=1.0)) == pytest.approx(18.0, rel=1e-5)
    assert float(jnp.sum(p.weights)) == 0.0


def classification_data(n=4000, f=12, seed=0):
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(n, f)) * rng.uniform(0.5, 3.0, f) + rng.normal(size=f)
    w = rng.normal(size=(3, f))
    logits = (x - x.mean(0)) / x.std(0) @ w.T
    y = np.array([rng.choice(3, p=np.exp(r - r.max()) / np.exp(r - r.max()).sum()) for r in logits])
    return x.astype(np.float32), y


@pytest.mark.parametrize("c", [0.05, 1.0, 100.0])
def test_static_classifier_matches_scikit_learns_logistic_regression(c):
    x, y = classification_data()
    ours = StaticIntentClassifier(C=c).fit(x, y)
    theirs = make_pipeline(StandardScaler(), LogisticRegression(C=c, max_iter=2000, tol=1e-10)).fit(x, y)
    ll_ours, ll_theirs = log_loss(y, ours.predict_proba(x)), log_loss(y, theirs.predict_proba(x))
    assert ll_ours == pytest.approx(ll_theirs, rel=1e-3)
    assert ours.score(x, y) == pytest.approx(theirs.score(x, y), abs=2e-3)
    # the static probabilities come from the core's static_log_probs
    z = np.asarray(ours.normaliser_(x))
    np.testing.assert_allclose(np.exp(static_log_probs(ours.params_, z)), ours.predict_proba(x), rtol=1e-5)


def test_static_classifier_is_a_scikit_learn_estimator():
    x, y = classification_data(n=900)
    labels = np.array(["KEEP", "PREPARE", "CHANGE"])[y]
    clf = StaticIntentClassifier(C=2.0)
    assert clf.get_params() == {"C": 2.0, "max_iter": 500, "normalise": True}
    scores = cross_val_score(make_pipeline(StandardScaler(), clone(clf)), x, labels, cv=3)
    assert scores.shape == (3,) and np.all(scores > 0.5)
    fitted = clf.fit(x, labels)
    assert set(fitted.predict(x[:10])) <= set(labels)
    with pytest.raises(ValueError, match="X must be finite; NaN or inf at row 0, column 1"):
        fitted.predict(np.array([[0.0, np.nan] + [0.0] * 10]))
    with pytest.raises(ValueError, match="X has 3 features"):
        fitted.predict(np.zeros((2, 3)))
    with pytest.raises(ValueError, match="single class"):
        StaticIntentClassifier().fit(x, np.zeros(len(x)))


def _first_jump_matrix(rates, dt):
    """``P(dt)`` of competing hazards ``rates [K, K]`` (off-diagonal, per second) with at most one jump per step,
    computed by hand: stay ``exp(-Lambda dt)``, move to ``j`` with ``(1 - stay) rates_ij / Lambda``."""
    total = rates.sum(axis=1)
    stay = np.exp(-total * dt)
    p = (1.0 - stay)[:, None] * np.divide(rates, total[:, None], out=np.zeros_like(rates),
                                          where=total[:, None] > 0)
    p[np.diag_indices_from(p)] = stay
    return p


def test_rescaled_transitions_keep_the_hazards_of_each_mode_at_any_frame_rate(x64):
    from scipy.linalg import expm

    # KEEP -> PREPARE 0.3/s; PREPARE -> KEEP 0.2/s, -> CHANGE 0.5/s; CHANGE -> KEEP 1/s; and an absorbing 4th mode
    rates = np.array([[0, 0.3, 0, 0], [0.2, 0, 0.5, 0], [1.0, 0, 0, 0], [0, 0, 0, 0]], float)
    at_60 = _first_jump_matrix(rates, 1 / 60)
    with np.errstate(divide="ignore"):
        log_60 = np.log(at_60)
    at_25 = np.exp(np.asarray(rescaled_log_transitions(jnp.asarray(log_60, jnp.float64), 60 / 25)))
    np.testing.assert_allclose(at_25, _first_jump_matrix(rates, 1 / 25), atol=1e-12)
    np.testing.assert_allclose(at_25.sum(axis=1), 1.0, atol=1e-12)
    assert at_25[3, 3] == 1.0 and np.all(at_25[3, :3] == 0.0)  # never leaves, forbidden moves stay impossible
    # the chance of having left KEEP within 2 s is the same at both rates, and close to the chain's own
    np.testing.assert_allclose(1 - at_25[0, 0] ** 50, 1 - at_60[0, 0] ** 120, rtol=1e-10)
    generator = rates - np.diag(rates.sum(axis=1))
    # the chain itself, up to the second jumps within a step: (Lambda dt)^2 / 2, about 1e-3 here
    np.testing.assert_allclose(at_25, expm(generator / 25), atol=1e-3)
    # ratio 1 changes nothing, and there and back is the identity
    np.testing.assert_array_equal(np.asarray(rescaled_log_transitions(jnp.asarray(log_60), 1.0)),
                                  np.asarray(jnp.asarray(log_60)))
    back = rescaled_log_transitions(rescaled_log_transitions(jnp.asarray(log_60, jnp.float64), 2.4), 1 / 2.4)
    np.testing.assert_allclose(np.exp(np.asarray(back)), at_60, atol=1e-12)


def test_rescaled_guard_matrices_are_finite_with_finite_gradients():
    guard = random_guard(jax.random.key(3))
    z = jax.random.normal(jax.random.key(4), (7, 5))

    def total(p, ratio):
        log_p = rescaled_log_transitions(transition_log_matrices(p, z, GRAPH.allowed), ratio)
        return jnp.sum(jnp.where(GRAPH.allowed, log_p, 0.0))

    for ratio in (0.4, 1.0, 2.4):
        log_p = rescaled_log_transitions(transition_log_matrices(guard, z, GRAPH.allowed), ratio)
        np.testing.assert_allclose(np.exp(np.asarray(log_p)).sum(axis=-1), 1.0, atol=1e-5)
        assert np.all(np.isneginf(np.asarray(log_p)[:, ~GRAPH.allowed]))
        grads = jax.grad(total)(guard, ratio)
        assert all(np.all(np.isfinite(np.asarray(g))) for g in jax.tree_util.tree_leaves(grads))
