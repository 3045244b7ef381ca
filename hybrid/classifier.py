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

from .features import fit_normaliser
from .guards import static_log_probs
from .static_classifier import fit_static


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
