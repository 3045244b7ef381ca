"""scikit-learn compatible classifiers over the toolkit's models, for ``Pipeline`` and ``cross_val_score``.

* ``StaticIntentClassifier``: the study's ``P(q | z)`` on feature rows ``X [N, F]``.
* ``TemporalIntentClassifier``: the hybrid model's causal (filtered) posterior on frame tables: each row of
  ``X`` is ``[episode_id, ego_state (8), neighbour positions (M x 2), velocities (M x 2), present (M)]`` for one
  frame, episodes contiguous and in time order (``frame_table`` builds it). Split them by episode (e.g.
  ``GroupKFold`` with the first column as groups).
"""

from __future__ import annotations

import numpy as np
from sklearn.base import BaseEstimator, ClassifierMixin
from sklearn.utils.validation import check_is_fitted

from dynamics.discretisation import DT
from hybrid.core.features import fit_normaliser
from hybrid.core.static_classifier import fit_static, static_log_probs


class StaticIntentClassifier(ClassifierMixin, BaseEstimator):
    """Multinomial logistic ``P(q | z)`` fitted by L-BFGS in JAX (scikit-learn's objective for ``C``).

    Args:
        C: inverse L2 strength, as in ``LogisticRegression``.
        max_iter: L-BFGS iterations.
        normalise: standardise features with statistics of the training rows.
    """

    def __init__(self, C: float = 1.0, max_iter: int = 500, normalise: bool = True):
        self.C = C
        self.max_iter = max_iter
        self.normalise = normalise

    def fit(self, X, y):
        X = _rows(X, "X")
        y = np.asarray(y)
        if y.shape != (X.shape[0],):
            raise ValueError(f"y must have shape [{X.shape[0]}] to match X, got {list(y.shape)}")
        self.classes_, codes = np.unique(y, return_inverse=True)
        if self.classes_.size < 2:
            raise ValueError(f"y holds a single class {self.classes_.tolist()}: nothing to classify")
        if not self.C > 0:
            raise ValueError(f"C must be > 0, got {self.C!r}")
        self.normaliser_ = fit_normaliser(X) if self.normalise else None
        z = self._scale(X)
        self.params_, loss, self.n_iter_ = fit_static(z, codes, self.classes_.size, c=self.C, max_iter=self.max_iter)
        self.loss_ = float(loss)
        self.n_features_in_ = X.shape[1]
        return self

    def _scale(self, X):
        return np.asarray(self.normaliser_(X)) if self.normaliser_ is not None else X

    def predict_log_proba(self, X):
        check_is_fitted(self, "params_")
        X = _rows(X, "X")
        if X.shape[1] != self.n_features_in_:
            raise ValueError(f"X has {X.shape[1]} features, the classifier was fitted with {self.n_features_in_}")
        log_p = np.asarray(static_log_probs(self.params_, self._scale(X)), dtype=np.float64)
        return log_p - np.logaddexp.reduce(log_p, axis=1, keepdims=True)  # exact normalisation in float64

    def predict_proba(self, X):
        return np.exp(self.predict_log_proba(X))

    def predict(self, X):
        return self.classes_[np.argmax(self.predict_log_proba(X), axis=1)]


def _rows(X, name):
    X = np.asarray(X, dtype=np.float32)
    if X.ndim != 2 or X.shape[0] == 0:
        raise ValueError(f"{name} must be a non-empty 2-D array [N, F], got shape {list(X.shape)}")
    if not np.all(np.isfinite(X)):
        r, c = np.argwhere(~np.isfinite(X))[0]
        raise ValueError(f"{name} must be finite; NaN or inf at row {r}, column {c}")
    return X


def frame_table(episode_id, ego_states, positions, velocities, present) -> np.ndarray:
    """Rows ``[episode_id, ego_state (8), positions (M x 2), velocities (M x 2), present (M)]``, one per frame.

    Args:
        episode_id: a number identifying the episode.
        ego_states: ``[T, 8]``; positions, velocities: ``[T, M, 2]``; present: ``[T, M]``.
    """
    ego_states = np.asarray(ego_states, np.float64)
    t = ego_states.shape[0]
    positions = np.where(np.asarray(present)[..., None], np.asarray(positions, np.float64), 0.0)
    velocities = np.where(np.asarray(present)[..., None], np.asarray(velocities, np.float64), 0.0)
    return np.concatenate(
        [
            np.full((t, 1), float(episode_id)),
            ego_states,
            positions.reshape(t, -1),
            velocities.reshape(t, -1),
            np.asarray(present, np.float64).reshape(t, -1),
        ],
        axis=1,
    )


def _split_table(X):
    """Contiguous episodes of a frame table: list of ``(rows slice, states, positions, velocities, present)``."""
    X = np.asarray(X, dtype=np.float64)
    if X.ndim != 2 or X.shape[1] < 14 or (X.shape[1] - 9) % 5:
        raise ValueError(
            "X must be a frame table [N, 9 + 5 M] (episode id, ego state, M neighbours' positions, velocities, "
            f"presence; see frame_table), got shape {list(X.shape)}"
        )
    m = (X.shape[1] - 9) // 5
    ids = X[:, 0]
    starts = np.flatnonzero(np.r_[True, ids[1:] != ids[:-1]])
    ends = np.r_[starts[1:], len(ids)]
    if len(np.unique(ids)) != len(starts):
        raise ValueError("X must hold each episode's frames contiguously (an episode id appears in two runs)")
    out = []
    for a, b in zip(starts, ends, strict=True):
        rows = X[a:b]
        if b - a < 3:
            raise ValueError(f"episode {ids[a]:g} has {b - a} frames; at least 3 are needed")
        out.append(
            (
                slice(a, b),
                rows[:, 1:9],
                rows[:, 9 : 9 + 2 * m].reshape(-1, m, 2),
                rows[:, 9 + 2 * m : 9 + 4 * m].reshape(-1, m, 2),
                rows[:, 9 + 4 * m :] > 0.5,
            )
        )
    return out


class TemporalIntentClassifier(ClassifierMixin, BaseEstimator):
    """The hybrid model's mode posterior as a scikit-learn classifier over frame tables (see ``frame_table``).

    ``fit`` runs the supervised joint fit on the labelled frames; ``predict_proba`` gives, for frame k, the
    filtered posterior of the mode driving the step from frame k (``p(q_k | data up to frame k + 1)``; the last
    frame of an episode gets the guard's one-step prediction), or the smoothed posterior with
    ``posterior="smoothed"``.

    Args:
        n_steps, batch_size, l2, polish_steps: passed to the fit (``hybrid.core.fitting.fit``).
        posterior: ``"filtered"`` (causal, one frame of latency) or ``"smoothed"`` (offline).
        likelihood_temperature: ``"fitted"`` (estimated from the training residuals, ``HybridModel.fit``) or a
            number > 0 (``hybrid.core.posterior``; 1 counts every step as independent evidence), e.g. to choose it by
            cross-validation. The switching emission takes none: ``"fitted"`` or 1.
        emission: ``"one_step"`` or ``"switching"`` (``HybridModel``'s ``emission``).
        duration_phases: phases per mode (``HybridModel``'s ``duration_phases``; the one-step emission only).
        dt: the frame tables' sample time [s] (default 1/60 s).
    """

    def __init__(
        self,
        n_steps: int = 300,
        batch_size: int = 8,
        l2: float = 1e-3,
        polish_steps: int = 50,
        posterior: str = "filtered",
        likelihood_temperature="fitted",
        emission: str = "one_step",
        duration_phases: int = 1,
        dt: float = DT,
    ):
        self.n_steps = n_steps
        self.batch_size = batch_size
        self.l2 = l2
        self.polish_steps = polish_steps
        self.posterior = posterior
        self.likelihood_temperature = likelihood_temperature
        self.emission = emission
        self.duration_phases = duration_phases
        self.dt = dt

    def _episodes(self, X, y=None):
        import jax
        import jax.numpy as jnp

        parts = _split_table(X)
        length = max(p[1].shape[0] for p in parts)
        episodes = []
        for rows, states, pos, vel, present in parts:
            labels = None if y is None else y[rows]
            ep = self.model_.episode(states, pos, vel, present, labels=labels)
            pad = length - states.shape[0]
            if pad:
                ep = jax.tree_util.tree_map(lambda a, pad=pad: jnp.concatenate([a, jnp.repeat(a[-1:], pad, 0)]), ep)
                ep = ep._replace(weights=ep.weights.at[-pad:].set(0.0))
            episodes.append(ep)
        return parts, jax.tree_util.tree_map(lambda *a: jnp.stack(a), *episodes)

    def fit(self, X, y):
        from hybrid.core.posterior import check_likelihood_temperature
        from hybrid.models.hybrid_model import HybridModel

        if self.posterior not in ("filtered", "smoothed"):
            raise ValueError(f"posterior must be 'filtered' or 'smoothed', got {self.posterior!r}")
        fitted = isinstance(self.likelihood_temperature, str) and self.likelihood_temperature == "fitted"
        if not fitted:
            try:
                tau = check_likelihood_temperature(self.likelihood_temperature)
            except ValueError:
                raise ValueError(f"likelihood_temperature must be 'fitted' or a finite number > 0, got "
                                 f"{self.likelihood_temperature!r}") from None
            if self.emission == "switching" and tau != 1.0:
                raise ValueError(f"likelihood_temperature: the switching emission takes none ('fitted' or 1), got "
                                 f"{self.likelihood_temperature!r}")
        y = np.asarray(y)
        if y.shape != (np.shape(X)[0],):
            raise ValueError(f"y must have shape [{np.shape(X)[0]}] to match X, got {list(y.shape)}")
        self.model_ = HybridModel(dt=self.dt, emission=self.emission, duration_phases=self.duration_phases)
        names = self.model_.graph.names
        if y.dtype.kind in "US":
            unknown = sorted(set(y.tolist()) - set(names))
            if unknown:
                raise ValueError(f"y holds labels {unknown} that are not modes {list(names)}")
            codes = np.array([names.index(v) for v in y])
            self.classes_ = np.array(names)
        else:
            codes = self.model_.graph.check_labels(y, "y")
            self.classes_ = np.arange(len(names))
        _, batch = self._episodes(X, codes)
        self.model_.fit(
            batch,
            objective="supervised",
            n_steps=self.n_steps,
            batch_size=self.batch_size,
            l2=self.l2,
            polish_steps=self.polish_steps,
            fit_temperature=fitted,
        )
        if not fitted:
            self.model_.likelihood_temperature = tau
        self.n_features_in_ = np.shape(X)[1]
        return self

    def predict_proba(self, X):
        import jax
        import jax.numpy as jnp

        from hybrid.core.joint import guard_transitions

        check_is_fitted(self, "model_")
        parts, batch = self._episodes(X)
        post = self.model_.posterior(batch)
        probs = np.asarray(post.smoothed if self.posterior == "smoothed" else post.filtered, dtype=np.float64)
        out = np.zeros((np.shape(X)[0], len(self.classes_)))
        m = self.model_
        for e, (rows, *_rest) in enumerate(parts):
            n = rows.stop - rows.start
            out[rows.start : rows.stop - 1] = probs[e, : n - 1]
            last = guard_transitions(m.params.guard, m.config, m.normaliser(batch.features[e, n - 2]),
                                     batch.states[e, n - 2])
            out[rows.stop - 1] = np.asarray(jnp.exp(jax.nn.logsumexp(jnp.log(probs[e, n - 2])[:, None] + last, 0)))
        return out / out.sum(axis=1, keepdims=True)

    def predict(self, X):
        return self.classes_[np.argmax(self.predict_proba(X), axis=1)]
