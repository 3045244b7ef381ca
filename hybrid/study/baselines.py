"""The study's baselines: SVM, Random Forest and Logistic Regression (scikit-learn) on per-frame features.

As in the study, hyper-parameters come from cross-validation on the training session alone; the folds here are
whole episodes, because frames 1/60 s apart are nearly copies of each other and a random-frame split would leak,
and they are stratified (``episode_folds``, scikit-learn's ``StratifiedGroupKFold``) so that every fold holds
frames of every mode where the episodes allow it: most episodes are lane keeping only, and a fold without lane
changes would score the search on lane keeping alone. The SVM's Platt scaling is fitted on the same folds.
Frames are subsampled for training by a fixed stride within the training session (every ``stride``-th frame, so
every episode and every lane change keeps its share), and each model is capped at a number of training frames by
a larger stride: the RBF SVM, whose training cost grows about quadratically in the number of frames and whose
prediction cost grows with its support vectors, at ``svm_max_frames``; the forest at ``rf_max_frames``; the
logistic regression at ``lr_max_frames``.
Predictions are always made on every test frame.
"""

from __future__ import annotations

import time
import warnings
from typing import NamedTuple

import numpy as np
from sklearn.base import clone
from sklearn.calibration import CalibratedClassifierCV
from sklearn.ensemble import RandomForestClassifier
from sklearn.linear_model import LogisticRegression
from sklearn.model_selection import GridSearchCV, StratifiedGroupKFold
from sklearn.pipeline import make_pipeline
from sklearn.preprocessing import StandardScaler
from sklearn.svm import SVC

from hybrid.core.label_delay import advance_frame_labels, label_delay_frames

SVM, RANDOM_FOREST, LOGISTIC_REGRESSION = "SVM", "RF", "LR"
BASELINES = (SVM, RANDOM_FOREST, LOGISTIC_REGRESSION)


class BaselineConfig(NamedTuple):
    """How the baselines are trained.

    Attributes:
        stride: train on every ``stride``-th frame of the training session (6: 10 Hz from 60 Hz).
        svm_max_frames, rf_max_frames, lr_max_frames: each model trains on at most this many frames (a larger
            stride when needed).
        cv_folds: folds of the cross-validation over training episodes.
        scoring: scikit-learn scorer the cross-validation maximises.
        lr_c: grid of the logistic regression's inverse L2 strength.
        rf_min_samples_leaf: grid of the forest's minimum leaf size; ``rf_trees`` trees.
        svm_c, svm_gamma: grids of the RBF SVM's C and kernel width (``"scale"``: 1 / (F var(z))).
        n_jobs: parallel jobs of the search and the forest.
    """

    stride: int = 6
    svm_max_frames: int = 4000
    rf_max_frames: int = 20000
    lr_max_frames: int = 50000
    cv_folds: int = 3
    scoring: str = "balanced_accuracy"
    lr_c: tuple = (0.1, 1.0, 10.0)
    rf_trees: int = 100
    rf_min_samples_leaf: tuple = (2, 10, 40)
    svm_c: tuple = (1.0, 10.0)
    svm_gamma: tuple = ("scale",)
    n_jobs: int = 2

    def check(self) -> BaselineConfig:
        for name in ("stride", "svm_max_frames", "rf_max_frames", "lr_max_frames", "cv_folds", "rf_trees", "n_jobs"):
            value = getattr(self, name)
            if not (isinstance(value, int | np.integer) and value >= 1):
                raise ValueError(f"BaselineConfig.{name} must be an int >= 1, got {value!r}")
        if self.cv_folds < 2:
            raise ValueError(f"BaselineConfig.cv_folds must be >= 2, got {self.cv_folds}")
        for name in ("lr_c", "rf_min_samples_leaf", "svm_c", "svm_gamma"):
            if not len(getattr(self, name)):
                raise ValueError(f"BaselineConfig.{name} must list at least one value")
        return self


class FittedBaseline(NamedTuple):
    """A baseline fitted on one training set.

    Attributes:
        name: ``"SVM"``, ``"RF"`` or ``"LR"``.
        estimator: the refitted best scikit-learn estimator (``predict``, ``predict_proba``).
        best_params: the grid point the cross-validation chose.
        cv_score: its mean cross-validated score.
        n_train_frames: frames it was trained on; ``stride`` the subsampling stride used.
        fit_seconds: wall time of the search and the refit [s].
        folds_missing_classes: cross-validation folds whose test episodes lack frames of some class of the
            training labels (their balanced accuracy averages over the classes they hold; 0 when the training
            set has enough episodes of every mode).
        label_delay: how much earlier the training labels were taken (``fit_baseline_over_label_delays``): seconds,
            or per switch ``((from, to, seconds), ...)``.
        label_delay_scores: ``{label delay: cv_score}`` of each delay tried (None when one was given).
    """

    name: str
    estimator: object
    best_params: dict
    cv_score: float
    n_train_frames: int
    stride: int
    fit_seconds: float
    folds_missing_classes: int = 0
    label_delay: float | tuple = 0.0
    label_delay_scores: dict | None = None


def baseline_search(name: str, config: BaselineConfig = BaselineConfig(), seed: int = 0):
    """``(estimator, parameter grid)`` of one baseline; features are standardised inside the pipeline."""
    if name == LOGISTIC_REGRESSION:
        model = make_pipeline(StandardScaler(), LogisticRegression(max_iter=1000))
        return model, {"logisticregression__C": list(config.lr_c)}
    if name == RANDOM_FOREST:
        model = RandomForestClassifier(n_estimators=config.rf_trees, random_state=seed, n_jobs=1)
        return model, {"min_samples_leaf": list(config.rf_min_samples_leaf)}
    if name == SVM:
        model = make_pipeline(StandardScaler(), SVC(kernel="rbf", random_state=seed))
        return model, {"svc__C": list(config.svm_c), "svc__gamma": list(config.svm_gamma)}
    raise ValueError(f"name must be one of {BASELINES}, got {name!r}")


def training_stride(name: str, n_frames: int, config: BaselineConfig = BaselineConfig()) -> int:
    """The subsampling stride of baseline ``name`` for a training set of ``n_frames`` frames."""
    cap = {SVM: config.svm_max_frames, RANDOM_FOREST: config.rf_max_frames, LOGISTIC_REGRESSION: config.lr_max_frames}
    if name not in cap:
        raise ValueError(f"name must be one of {BASELINES}, got {name!r}")
    return int(max(config.stride, -(-n_frames // cap[name])))


def _checked(features, labels, groups):
    z = np.asarray(features, dtype=np.float64)
    if z.ndim != 2 or z.shape[0] == 0:
        raise ValueError(f"features must have shape [N > 0, F], got {list(z.shape)}")
    if not np.all(np.isfinite(z)):
        row, col = np.argwhere(~np.isfinite(z))[0]
        raise ValueError(f"features must be finite; row {row}, column {col} is {z[row, col]}")
    y = np.asarray(labels)
    g = np.asarray(groups)
    for name, a in (("labels", y), ("groups", g)):
        if a.shape != (z.shape[0],):
            raise ValueError(f"{name} must have shape [N={z.shape[0]}], got {list(a.shape)}")
    if np.unique(y).size < 2:
        raise ValueError(f"labels hold a single class {np.unique(y).tolist()}: nothing to classify")
    return z, y, g


def episode_folds(labels, groups, n_folds: int) -> list:
    """Cross-validation folds of whole episodes, stratified by class: ``[(train_rows, test_rows)]``.

    ``StratifiedGroupKFold`` (no shuffling, so the folds are a function of the data): no episode is split, and
    the episodes are dealt so that each fold's class proportions come as close to the whole set's as whole
    episodes allow. ``min(n_folds, number of episodes)`` folds.

    Args:
        labels: ``[N]`` class per frame.
        groups: ``[N]`` episode id per frame.
        n_folds: folds wanted (>= 2).
    """
    labels, groups = np.asarray(labels), np.asarray(groups)
    n_episodes = np.unique(groups).size
    folds = min(int(n_folds), n_episodes)
    if folds < 2:
        raise ValueError(f"groups must hold at least two episodes for the cross-validation, got {n_episodes}")
    return list(StratifiedGroupKFold(n_splits=folds).split(np.zeros((labels.size, 1)), labels, groups))


def fit_baseline(
    name: str, features, labels, groups, config: BaselineConfig = BaselineConfig(), seed: int = 0
) -> FittedBaseline:
    """Cross-validate ``name``'s grid on the training frames and refit the best point.

    Args:
        name: one of ``BASELINES``.
        features: ``[N, F]`` training features (every frame of the training session, in episode order).
        labels: ``[N]`` training labels (the drivers' button labels).
        groups: ``[N]`` episode id per frame: the cross-validation folds never split an episode.
        config: strides, grids and folds.
        seed: seed of the forest and the SVM.
    """
    config = config.check()
    z, y, g = _checked(features, labels, groups)
    stride = training_stride(name, z.shape[0], config)
    rows = np.arange(0, z.shape[0], stride)
    z, y, g = z[rows], y[rows], g[rows]
    folds = episode_folds(y, g, config.cv_folds)
    classes = np.unique(y)
    missing = sum(np.unique(y[test]).size < classes.size for _, test in folds)
    if missing:
        warnings.warn(
            f"{name}: {missing} of {len(folds)} cross-validation folds lack frames of some mode (the training set "
            f"has too few episodes with lane changes); the hyper-parameter search scores them on the modes they "
            f"hold", UserWarning, stacklevel=2,
        )
    model, grid = baseline_search(name, config, seed)
    start = time.perf_counter()
    if name == RANDOM_FOREST:
        model.set_params(n_jobs=config.n_jobs)
    search = GridSearchCV(
        model, grid, scoring=config.scoring, cv=folds, refit=False,
        n_jobs=1 if name == RANDOM_FOREST else config.n_jobs,
    )
    with warnings.catch_warnings():
        # Said once above, instead of once per fold and grid point.
        for message in ("y_pred contains classes not in y_true", "A single label was found"):
            warnings.filterwarnings("ignore", message=message, category=UserWarning)
        search.fit(z, y)
    best = clone(model).set_params(**search.best_params_)
    if name == SVM:
        # Platt scaling for the final model only: the search needs labels, not probabilities
        best = CalibratedClassifierCV(best, method="sigmoid", cv=folds, ensemble=False)
    best.fit(z, y)
    if name == RANDOM_FOREST:
        # a forest predicting on several threads adds its trees up in the order they finish: float sums that
        # differ from run to run (and flip a tie now and then); one thread adds them in a fixed order
        best.set_params(n_jobs=1)
    return FittedBaseline(
        name, best, dict(search.best_params_), float(search.best_score_), int(z.shape[0]), stride,
        time.perf_counter() - start, int(missing),
    )


def fit_baseline_over_label_delays(
    name: str, features, labels, groups, dt: float, label_delays=(0.0,), config: BaselineConfig = BaselineConfig(),
    seed: int = 0, mode_names=("KEEP", "PREPARE", "CHANGE"),
) -> FittedBaseline:
    """``fit_baseline`` on the labels taken each of ``label_delays`` earlier, the fit with the best
    cross-validated score kept (the delay listed first on a tie).

    The same choice the study makes for the switching emission (``hybrid.study.protocol.fit_hybrid``): button
    labels lag the modes they name (``hybrid.core.label_delay``), and a classifier trained on them learns the lag
    too. Each candidate's score is its cross-validated score against the labels taken its own delay earlier.

    Args:
        name, features, groups, config, seed: as ``fit_baseline``; ``groups`` also says where each episode starts
            and ends (each episode one run of consecutive frames).
        labels: ``[N]`` training labels as recorded.
        dt: time step of the frames [s].
        label_delays: candidate delays, each a number of seconds >= 0 or one per kind of switch
            (``hybrid.core.label_delay.label_delay_frames``).
        mode_names: the names of labels 0, 1, ... (per-switch delays name them).
    """
    delays = tuple(label_delays)
    if not delays:
        raise ValueError("label_delays must list at least one delay [s]")
    fits = {}
    for delay in delays:
        advanced = advance_frame_labels(labels, groups, label_delay_frames(delay, dt, mode_names))
        fits[delay if isinstance(delay, tuple) else float(delay)] = fit_baseline(name, features, advanced, groups,
                                                                                 config, seed)
    order = list(fits)
    best = max(fits, key=lambda d: (fits[d].cv_score, -order.index(d)))
    scores = {d: f.cv_score for d, f in fits.items()} if len(fits) > 1 else None
    return fits[best]._replace(label_delay=best, label_delay_scores=scores,
                               fit_seconds=sum(f.fit_seconds for f in fits.values()))


def svm_subsample_cost(
    train_features, train_labels, test_features, test_labels, sizes=(500, 1000, 2000, 4000, 8000),
    c: float = 10.0, seed: int = 0,
):
    """What subsampling costs the RBF SVM: fit and predict time and test scores against training size.

    Each size trains on evenly strided frames of the training set (no search: ``C = c``, ``gamma="scale"``).

    Returns:
        A list of dicts ``n_train_frames, stride, fit_seconds, predict_seconds, n_support, accuracy,
        balanced_accuracy`` (one per size not above the training set's size).
    """
    from sklearn.metrics import accuracy_score, balanced_accuracy_score

    z, y, _ = _checked(train_features, train_labels, np.zeros(len(train_labels)))
    zt = np.asarray(test_features, dtype=np.float64)
    yt = np.asarray(test_labels)
    rows = []
    for size in sizes:
        if size > z.shape[0]:
            continue
        stride = max(1, z.shape[0] // int(size))
        idx = np.arange(0, z.shape[0], stride)[: int(size)]
        model = make_pipeline(StandardScaler(), SVC(kernel="rbf", C=c, random_state=seed))
        start = time.perf_counter()
        model.fit(z[idx], y[idx])
        fitted = time.perf_counter()
        pred = model.predict(zt)
        done = time.perf_counter()
        rows.append({
            "n_train_frames": int(idx.size), "stride": int(stride), "fit_seconds": fitted - start,
            "predict_seconds": done - fitted, "n_support": int(model[-1].n_support_.sum()),
            "accuracy": float(accuracy_score(yt, pred)), "balanced_accuracy": float(balanced_accuracy_score(yt, pred)),
        })
    return rows
