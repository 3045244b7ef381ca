"""The object layer: files, bad input, the scikit-learn temporal classifier, the label-noise fit."""

import json
import os
import stat
import zipfile

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from sklearn.model_selection import GroupKFold, cross_validate

from hybrid.core.features import STANDARD, FeatureSpec
from hybrid.models.estimators import TemporalIntentClassifier, frame_table
from hybrid.models.hybrid_model import HybridModel
from hybrid.models.model_file import read_model_file
from tests.hybrid.scenarios import simulate_episodes, true_model


@pytest.fixture(scope="module")
def data():
    model = true_model()
    return model, *simulate_episodes(model, 6, 600, seed=5)


def batch_of(model, states, modes, pos, vel, present):
    eps = [model.episode(states[e], pos[e], vel[e], present[e], labels=modes[e]) for e in range(len(states))]
    return jax.tree_util.tree_map(lambda *a: jnp.stack(a), *eps)


def test_save_and_load_round_trip(tmp_path, data):
    model, states, modes, pos, vel, present = data
    model.normaliser = model.normaliser._replace(mean=model.normaliser.mean + 0.1)
    path = model.save(tmp_path / "models" / "driver.npz")
    assert sorted(p.name for p in path.parent.iterdir()) == ["driver.npz"]  # no temporary file left
    loaded = HybridModel.load(path)
    assert loaded.config == model.config
    assert loaded.config.spec.names == model.config.spec.names
    for a, b in zip(jax.tree_util.tree_leaves(loaded.params), jax.tree_util.tree_leaves(model.params), strict=True):
        np.testing.assert_array_equal(a, b)
    ep = model.episode(states[0], pos[0], vel[0], present[0])
    np.testing.assert_allclose(loaded.posterior(ep).smoothed, model.posterior(ep).smoothed, atol=1e-6)
    model.normaliser = model.normaliser._replace(mean=model.normaliser.mean - 0.1)
    # the likelihood temperature travels with the model, and the loaded posterior uses it by default
    assert loaded.likelihood_temperature == 1.0
    model.likelihood_temperature = 7.25
    try:
        loaded = HybridModel.load(model.save(tmp_path / "tempered.npz"))
    finally:
        model.likelihood_temperature = 1.0
    assert loaded.likelihood_temperature == 7.25
    tempered = float(model.posterior(ep, 7.25).marginal_log_likelihood)
    assert float(loaded.posterior(ep).marginal_log_likelihood) == pytest.approx(tempered, rel=1e-6)
    assert float(model.posterior(ep).marginal_log_likelihood) > 2 * tempered  # so the temperature mattered


def test_saved_model_is_readable_by_others_under_umask_022(tmp_path, data):
    previous = os.umask(0o022)
    try:
        path = data[0].save(tmp_path / "shared.npz")
    finally:
        os.umask(previous)
    assert stat.S_IMODE(path.stat().st_mode) == 0o644


def test_corrupt_and_mismatched_files_get_clear_errors(tmp_path, data):
    model = data[0]
    path = model.save(tmp_path / "m.npz")
    assert HybridModel.load(path, expected_spec=FeatureSpec()).config.spec == FeatureSpec()
    with pytest.raises(ValueError, match="was fitted with features"):
        HybridModel.load(path, expected_spec=FeatureSpec(kind=STANDARD))
    with pytest.raises(ValueError, match="was fitted with features"):
        read_model_file(path, expected_spec=FeatureSpec(kind=STANDARD))
    truncated = tmp_path / "truncated.npz"
    truncated.write_bytes(path.read_bytes()[:2000])
    with pytest.raises(ValueError, match="not a readable hybrid-intent model file"):
        HybridModel.load(truncated)
    # an edited array fails its checksum
    edited = tmp_path / "edited.npz"
    with np.load(path) as f:
        arrays = {k: f[k] for k in f.files}
    header = json.loads(str(arrays["__header__"]))
    key = header["array_keys"]["['params'].guard.bias"]
    arrays[key] = arrays[key] + 1.0
    np.savez(edited, **arrays)
    with pytest.raises(ValueError, match=r"corrupt: array \['params'\]\.guard\.bias does not match its checksum"):
        HybridModel.load(edited)
    # a file of schema version 1 (no temperature in it) loads with temperature 1; a bad temperature is named
    for version, tau, error in ((1, None, None), (2, None, "likelihood_temperature"), (2, -2.0, "got -2.0")):
        header_v = {k: v for k, v in header.items() if k != "likelihood_temperature"}
        header_v["array_keys"] = header["array_keys"]
        header_v["schema_version"] = version
        if tau is not None:
            header_v["likelihood_temperature"] = tau
        with np.load(path) as f:
            original = {k: f[k] for k in f.files}
        original["__header__"] = np.array(json.dumps(header_v))
        np.savez(tmp_path / "variant.npz", **original)
        if error is None:
            assert HybridModel.load(tmp_path / "variant.npz").likelihood_temperature == 1.0
        else:
            with pytest.raises(ValueError, match=rf"variant\.npz': the header's .*{error}"):
                HybridModel.load(tmp_path / "variant.npz")
    header["schema_version"] = 99
    arrays["__header__"] = np.array(json.dumps(header))
    newer = tmp_path / "newer.npz"
    np.savez(newer, **arrays)
    with pytest.raises(ValueError, match="schema version 99"):
        HybridModel.load(newer)
    (tmp_path / "text.npz").write_text("not a model")
    with pytest.raises(ValueError, match=r"not a readable hybrid-intent model file \(not an \.npz archive\)"):
        HybridModel.load(tmp_path / "text.npz")
    with zipfile.ZipFile(tmp_path / "other.npz", "w") as z:
        z.writestr("x.npy", b"nonsense")
    with pytest.raises(ValueError, match="not a readable"):
        HybridModel.load(tmp_path / "other.npz")
    with pytest.raises(FileNotFoundError, match="does not exist"):
        HybridModel.load(tmp_path / "missing.npz")
    with pytest.raises(ValueError, match=r"must end in \.npz"):
        model.save(tmp_path / "m.json")


def test_bad_episodes_and_labels(data):
    model, states, modes, pos, vel, present = data
    with pytest.raises(ValueError, match=r"labels must be modes in 0\.\.2"):
        model.episode(states[0], pos[0], vel[0], present[0], labels=np.full(600, 3))
    with pytest.raises(ValueError, match=r"labels must have shape \[T=600\]"):
        model.episode(states[0], pos[0], vel[0], present[0], labels=modes[0][:10])
    with pytest.raises(ValueError, match="at least 3 frames"):
        model.episode(states[0, :2], pos[0, :2], vel[0, :2], present[0, :2])
    with pytest.raises(ValueError, match="ego_states is empty"):
        model.episode(states[0, :0], pos[0, :0], vel[0, :0], present[0, :0])
    bad = states[0].copy()
    bad[10, 1] = np.nan
    with pytest.raises(ValueError, match="ego_states must be finite, got NaN or inf at step 10, component 1"):
        model.episode(bad, pos[0], vel[0], present[0])
    labels = modes[0].copy()
    labels[100:103] = [0, 2, 2]  # KEEP -> CHANGE is forbidden by default
    labels[99] = 0
    batch = batch_of(model, states[:1], labels[None], pos[:1], vel[:1], present[:1])
    with pytest.raises(ValueError, match="labels of episode 0 go KEEP -> CHANGE at step 100"):
        HybridModel().fit(batch, n_steps=1)
    with pytest.raises(ValueError, match="objective must be one of"):
        HybridModel().fit(batch_of(model, states[:1], modes[:1], pos[:1], vel[:1], present[:1]), objective="em")


def test_posterior_from_kalman_tracks_of_noisy_misdetected_neighbours(data):
    """Sensor (noise, 50 m range, 10 % misses) -> Kalman tracks -> features -> posterior, against true modes."""
    from estimation import (
        LinearGaussianSSM,
        TrackerParams,
        constant_velocity,
        measure,
        position_velocity_sensor,
        track_identities,
    )

    model, states, modes, pos, vel, present = data
    sensor = position_velocity_sensor(0.3, 0.2, miss_probability=0.1)
    truth = np.concatenate([pos[0], vel[0]], axis=-1)  # [T, M, 4]
    keys = jax.random.split(jax.random.key(3), truth.shape[0])
    measured = jax.vmap(lambda k, s, o: measure(k, sensor, s, origin=o))(keys, truth, states[0, :, :2])
    motion = constant_velocity(1 / 60, 1.0)
    ssm = LinearGaussianSSM(
        jnp.zeros(4),
        jnp.diag(jnp.array([100.0, 100.0, 100.0, 100.0])),
        motion.transition_matrix,
        motion.transition_cov,
        sensor.emission_matrix,
        sensor.noise_cov,
    )
    tracks = track_identities(TrackerParams(ssm, 6), measured.values)
    assert float(jnp.mean(measured.detected)) < 0.95  # some misses and out-of-range steps
    ep = model.episode_from_tracks(states[0], tracks)
    post = model.posterior(ep)
    accuracy = np.mean(np.asarray(post.smoothed).argmax(-1) == modes[0, :-1])
    assert accuracy > 0.9
    with pytest.raises(ValueError, match=r"tracks.means must have shape \[T, M, D >= 4\]"):
        model.episode_from_tracks(states[0], tracks._replace(means=tracks.means[..., :2]))


def test_temporal_classifier_in_cross_validation(data):
    model, states, modes, pos, vel, present = data
    X = np.concatenate([frame_table(e, states[e], pos[e], vel[e], present[e]) for e in range(6)])
    y = np.array(model.graph.names)[modes.ravel()]
    clf = TemporalIntentClassifier(n_steps=150, batch_size=4, polish_steps=0)
    assert clf.get_params()["posterior"] == "filtered"
    result = cross_validate(clf, X, y, groups=X[:, 0], cv=GroupKFold(n_splits=3), return_estimator=True)
    assert np.all(result["test_score"] > 0.9), result["test_score"]
    fitted = result["estimator"][0]
    proba = fitted.predict_proba(X)
    np.testing.assert_allclose(proba.sum(axis=1), 1.0, rtol=1e-9)
    assert set(fitted.predict(X)) <= set(model.graph.names)
    assert np.mean(fitted.predict(X) == y) > 0.9
    with pytest.raises(ValueError, match="frame table"):
        fitted.predict(X[:, :10])
    with pytest.raises(ValueError, match="contiguously"):
        fitted.predict(np.concatenate([X[:100], X[700:800], X[100:200]]))
    with pytest.raises(ValueError, match="not modes"):
        TemporalIntentClassifier().fit(X, np.where(y == "KEEP", "CRUISE", y))


def test_temporal_classifier_likelihood_temperature(data):
    """``"fitted"`` keeps the fit's estimate, a number replaces it (and changes the probabilities), junk is named."""
    model, states, modes, pos, vel, present = data
    X = np.concatenate([frame_table(e, states[e], pos[e], vel[e], present[e]) for e in range(3)])
    y = modes[:3].ravel()
    options = dict(n_steps=3, batch_size=3, polish_steps=0)
    fitted = TemporalIntentClassifier(**options).fit(X, y)
    tau = fitted.model_.likelihood_temperature
    assert tau >= 1.0
    fixed = TemporalIntentClassifier(likelihood_temperature=4 * tau, **options).fit(X, y)
    assert fixed.model_.likelihood_temperature == 4 * tau
    assert np.abs(fixed.predict_proba(X) - fitted.predict_proba(X)).max() > 1e-3
    for bad in ("hot", 0.0, float("nan")):
        with pytest.raises(ValueError, match="likelihood_temperature must be 'fitted' or a finite number > 0"):
            TemporalIntentClassifier(likelihood_temperature=bad, **options).fit(X, y)


@pytest.mark.parametrize("options", [dict(emission="switching"), dict(duration_phases=3)])
def test_temporal_classifier_with_other_mode_models(data, options):
    """The switching emission and phase-type durations through the scikit-learn interface: the estimator builds
    the model it is told to, classifies held-out episodes as well as the default, and clones with its options."""
    from sklearn.base import clone

    model, states, modes, pos, vel, present = data
    X = np.concatenate([frame_table(e, states[e], pos[e], vel[e], present[e]) for e in range(6)])
    y = np.array(model.graph.names)[modes.ravel()]
    train = X[:, 0] < 4
    clf = TemporalIntentClassifier(n_steps=60, batch_size=4, polish_steps=0, **options)
    assert clone(clf).get_params() == clf.get_params()
    clf.fit(X[train], y[train])
    assert clf.model_.emission == options.get("emission", "one_step")
    assert clf.model_.config.duration_phases == options.get("duration_phases", 1)
    proba = clf.predict_proba(X[~train])
    np.testing.assert_allclose(proba.sum(axis=1), 1.0, rtol=1e-9)
    assert np.mean(clf.predict(X[~train]) == y[~train]) > 0.9


def test_temporal_classifier_names_bad_options(data):
    model, states, modes, pos, vel, present = data
    X = frame_table(0, states[0], pos[0], vel[0], present[0])
    y = modes[0]
    with pytest.raises(ValueError, match="switching emission takes none"):
        TemporalIntentClassifier(emission="switching", likelihood_temperature=2.0).fit(X, y)
    with pytest.raises(ValueError, match="emission must be one of"):
        TemporalIntentClassifier(emission="kalman").fit(X, y)
    with pytest.raises(ValueError, match="duration_phases"):
        TemporalIntentClassifier(emission="switching", duration_phases=2).fit(X, y)


@pytest.mark.slow
def test_label_noise_model_learns_how_labels_were_corrupted(data):
    """Human-like labels: 8 % of frames relabelled at random; the latent fit with label noise finds the rate."""
    truth = data[0]
    states, modes, pos, vel, present = simulate_episodes(truth, 24, 900, seed=21)
    rng = np.random.default_rng(0)
    noisy = modes.copy()
    flip = rng.random(modes.shape) < 0.08
    noisy[flip] = (modes[flip] + rng.integers(1, 3, flip.sum())) % 3
    model = HybridModel()
    batch = batch_of(model, states, noisy, pos, vel, present)
    model.fit(batch, objective="latent", label_noise=True, n_steps=200, batch_size=8, l2=1e-4)
    confusion = np.exp(np.asarray(jax.nn.log_softmax(model.params.label_logits, axis=1)))
    for q in range(3):
        truth_row = np.bincount(noisy[modes == q], minlength=3) / np.sum(modes == q)
        np.testing.assert_allclose(confusion[q], truth_row, atol=0.04)
    post = model.posterior(batch)
    assert np.mean(np.asarray(post.smoothed).argmax(-1) == modes[:, :-1]) > 0.97


def test_roads_of_one_lane_count_share_compiled_programs_and_differ_only_in_geometry(data):
    """A road is a compiled program's argument with the lane width traced: applying one model to recordings whose
    lane markings differ by centimetres compiles nothing new, while the features and the posterior still follow
    each road (the lateral offset checked by hand); another lane count compiles its own program."""
    from dynamics.road import Road
    from dynamics.state import PY
    from hybrid.models import hybrid_model

    model, states, modes, pos, vel, present = data
    spec = model.config.spec
    offset = spec.names.index("ego_lateral_offset")

    def applied(road):
        twin = model.with_road(road)
        episodes = twin.episodes(states[:2], pos[:2], vel[:2], present[:2], modes[:2])
        return episodes, twin.posterior(episodes)

    with pytest.raises(TypeError, match="road"):
        model.with_road((2, 3.7))
    applied(Road(2, 3.7))
    programs = hybrid_model._posterior._cache_size(), hybrid_model._batch_features._cache_size()
    results = {width: applied(Road(2, width)) for width in (3.5, 3.9)}
    assert (hybrid_model._posterior._cache_size(), hybrid_model._batch_features._cache_size()) == programs
    for width, (episodes, _) in results.items():
        y = states[:2, :, PY].astype(np.float64)
        lane = np.clip(np.floor(y / width), 0, 1)
        np.testing.assert_allclose(np.abs(np.asarray(episodes.features[..., offset])),
                                   np.abs(y - (lane + 0.5) * width), atol=2e-5)
    assert not np.allclose(results[3.5][1].filtered, results[3.9][1].filtered)
    applied(Road(3, 3.7))
    assert hybrid_model._posterior._cache_size() == programs[0] + 1


def test_a_switching_model_at_another_rate_keeps_its_guards_hazards(data, tmp_path):
    """Fitted at 60 Hz and applied at 25 Hz, the guard's chance of leaving a mode within a given time, and where
    to, stay those fitted: its per-step matrices are those of constant hazards over the longer step (computed by
    hand from the 60-Hz matrix), in the batch filter and the stream alike; the model file keeps the fitted rate."""
    from hybrid.core.joint import episode_switching_inputs

    _, states, modes, pos, vel, present = data
    fitted = true_model(emission="switching", dt=1 / 60)
    guard = fitted.params.guard
    # no feature weights: one matrix at every step
    fitted.params = fitted.params._replace(guard=guard._replace(weights=jnp.zeros_like(guard.weights)))
    at_25 = fitted.at_time_step(1 / 25)
    assert at_25.config.dt == 1 / 25 and at_25.config.guard_dt == 1 / 60 and fitted.config.guard_dt is None
    episode = at_25.episode(states[0, :40], pos[0, :40], vel[0, :40], present[0, :40])

    allowed = np.asarray(fitted.graph.allowed)
    logits = np.where(allowed, np.asarray(guard.bias, np.float64), -np.inf)
    p60 = np.exp(logits - np.log(np.exp(logits).sum(axis=1, keepdims=True)))
    stay = np.diag(p60) ** (60 / 25)
    expected = (1 - stay)[:, None] * p60 / (1 - np.diag(p60))[:, None]
    expected[np.diag_indices_from(expected)] = stay
    inputs = episode_switching_inputs(at_25.params, at_25.config, at_25.normaliser, episode)
    got = np.exp(np.asarray(inputs.log_transition_matrices[1:], np.float64))
    np.testing.assert_allclose(got, np.broadcast_to(expected, got.shape), rtol=2e-4, atol=1e-7)
    same = episode_switching_inputs(fitted.params, fitted.config, fitted.normaliser, episode)
    np.testing.assert_allclose(np.exp(np.asarray(same.log_transition_matrices[1:])),
                               np.broadcast_to(p60, got.shape), rtol=2e-4, atol=1e-7)

    stream = at_25.stream()
    online = [stream.update(states[0, t], pos[0, t], vel[0, t], present[0, t]) for t in range(40)]
    np.testing.assert_allclose(np.stack(online[1:]), np.asarray(at_25.posterior(episode).filtered), atol=2e-4)

    at_25.save(tmp_path / "model.npz")
    loaded = HybridModel.load(tmp_path / "model.npz")
    assert loaded.config.dt == 1 / 60 and loaded.config.guard_dt is None
    assert loaded.at_time_step(1 / 25).config == at_25.config and loaded.at_time_step(1 / 60).config == fitted.config
