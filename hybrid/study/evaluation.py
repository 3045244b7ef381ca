"""One population through the study's protocol: every model fitted per driver on its first session (and the pooled
models on every driver's), every frame of the second session predicted.

``evaluate_population`` returns an ``Evaluation``: the test frames, each model's mode probabilities on them, the
lane changes they hold and the fit rows; ``hybrid.study.tables`` scores it.
"""

from __future__ import annotations

import itertools
import time
import warnings
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
import pandas as pd

from dynamics.params import VehicleParams
from hybrid.core.features import FeatureSpec
from hybrid.core.joint import ONE_STEP, SWITCHING
from hybrid.core.label_delay import describe_label_delay
from hybrid.data.dataset import Dataset
from hybrid.data.inputs import dataset_features
from hybrid.metrics import lane_changes
from hybrid.models.estimators import StaticIntentClassifier
from hybrid.study.baselines import BASELINES, fit_baseline_over_label_delays
from hybrid.study.protocol import (
    FITTED,
    GLOBAL_BASELINES,
    GUARD,
    HYBRID_FILTERED,
    HYBRID_PHASES_FILTERED,
    HYBRID_PHASES_SMOOTHED,
    HYBRID_POSTERIORS,
    HYBRID_SMOOTHED,
    MODELS,
    TEMPERATURES,
    StudyScale,
    fit_hybrid,
    hybrid_probabilities,
    lateral_offsets,
    scenario_of_frames,
)


@dataclass
class Evaluation:
    """Per-frame outputs of every model on one population's test sessions (flat over test frames).

    Attributes:
        frames: ``DataFrame`` of the test frames: ``episode, time, driver, mode, label, scenario, lateral_offset``.
        probabilities: ``{model: [N, 3]}`` mode probabilities; ``predictions``: ``{model: [N]}`` modes.
        exits: lane changes of the test frames (``hybrid.metrics.lane_changes``, with ``episode``).
        features: ``[N, F]`` features of the test frames; ``all_features`` those of every frame of the dataset.
        fits: one row per fitted model and driver: ``model, driver, n_train_frames, fit_seconds, ...``.
        tempered: ``{(model, temperature): [N, 3]}`` the hybrid posteriors (filtered and smoothed) at each of
            ``TEMPERATURES``, and at each driver's fitted temperature under ``(model, FITTED)``.
        switching_models: ``{driver: HybridModel}`` the fitted switching-emission models (for
            ``hybrid.study.cross_rate``).
    """

    frames: pd.DataFrame
    probabilities: dict = field(default_factory=dict)
    predictions: dict = field(default_factory=dict)
    exits: pd.DataFrame | None = None
    fits: list = field(default_factory=list)
    features: np.ndarray | None = None
    all_features: np.ndarray | None = None
    tempered: dict = field(default_factory=dict)
    switching_models: dict = field(default_factory=dict)


class Step(str):
    """What ``evaluate_population`` starts next, as its ``on_stage`` callback receives it: a ``str`` (``"driver 1:
    RF"``) that also says where the population stands: ``done`` fits finished of ``total``."""

    done: int
    total: int

    def __new__(cls, text: str, done: int, total: int):
        step = super().__new__(cls, text)
        step.done, step.total = done, total
        return step


class _Sessions(NamedTuple):
    """The training and test sessions of a population, with their per-frame features ``[N, F]``."""

    train: Dataset
    test: Dataset
    train_features: np.ndarray
    test_features: np.ndarray


def evaluate_population(dataset: Dataset, scale: StudyScale, seed: int = 0, vehicle: VehicleParams | None = None,
                        on_stage=None) -> Evaluation:
    """Fit every model per driver on session 0 and predict every frame of session 1.

    ``on_stage(text)``, when given, is called as each fit starts, with a ``Step``: a ``str`` naming it
    (``"driver 1: RF"``, ``"pooled: LR"``) that also carries the fits ``done`` of ``total``, for progress bars.
    """
    vehicle = VehicleParams() if vehicle is None else vehicle
    features = dataset_features(dataset, FeatureSpec(), source="tracks")
    is_test = _is_test(dataset)
    train_set, test_set = dataset.split_by_session(np.unique(dataset.frames["session"][is_test]))
    sessions = _Sessions(train_set, test_set, features[~is_test], features[is_test])
    ev = Evaluation(_test_frames(test_set))
    unfitted = {name for emission, names in HYBRID_POSTERIORS.items() if emission not in scale.emissions
                for name in names}
    with_phases = scale.duration_phases > 1 and ONE_STEP in scale.emissions
    if not with_phases:
        unfitted |= {HYBRID_PHASES_FILTERED, HYBRID_PHASES_SMOOTHED}
    for name in (*MODELS, *(f"{m} (global)" for m in (*GLOBAL_BASELINES, GUARD))):
        if name not in unfitted:
            ev.probabilities[name] = np.zeros((len(ev.frames), 3))
    drivers = np.unique(test_set.frames["driver"])
    emissions = [e for e in HYBRID_POSTERIORS if e in scale.emissions]
    count = len(drivers) * (len(BASELINES) + 1 + len(emissions) + int(with_phases)) + (
        len(GLOBAL_BASELINES) + 1 if scale.global_models else 0)
    step = _announcer(on_stage, count)
    for d in drivers:
        _fit_driver_classifiers(ev, sessions, int(d), scale, seed, step)
        _fit_driver_hybrid(ev, sessions, int(d), scale, seed, step)
    if scale.global_models:
        _fit_pooled_classifiers(ev, sessions, scale, seed, step)
    else:
        for name in [k for k in ev.probabilities if k.endswith("(global)")]:
            del ev.probabilities[name]
    _warn_of_folds_missing_modes(ev.fits)
    ev.predictions = {name: p.argmax(axis=1) for name, p in ev.probabilities.items()}
    f = test_set.frames
    ev.exits = lane_changes(f["time"], f["ego_py"], f["ego_psi"], test_set.road, vehicle.length, vehicle.width,
                            episode=f["episode"])
    ev.features, ev.all_features = sessions.test_features, features
    return ev


def _is_test(dataset: Dataset) -> np.ndarray:
    """``[N]`` True for the frames of the test sessions: every session but the first."""
    return dataset.frames["session"] != np.min(dataset.frames["session"])


def test_sessions(dataset: Dataset) -> Dataset:
    """The frames ``evaluate_population`` predicts: every session of ``dataset`` but the first."""
    return dataset.split_by_session(np.unique(dataset.frames["session"][_is_test(dataset)]))[1]


def _announcer(on_stage, count: int):
    """``step(text)``: ``on_stage(Step(text, i, count))`` on the call after i others (nothing without
    ``on_stage``)."""
    calls = itertools.count()

    def step(text: str) -> None:
        index = next(calls)
        if on_stage is not None:
            on_stage(Step(text, index, count))

    return step


def _test_frames(test: Dataset) -> pd.DataFrame:
    f = test.frames
    return pd.DataFrame({
        "episode": f["episode"], "time": f["time"], "driver": f["driver"], "mode": f["mode"], "label": f["label"],
        "scenario": scenario_of_frames(test), "lateral_offset": lateral_offsets(test), "speed": f["ego_vx"],
    })


def _add_probabilities(ev: Evaluation, name: str, rows, estimator, features: np.ndarray) -> None:
    """Write ``estimator``'s probabilities of ``features`` into ``ev.probabilities[name][rows]`` (a mode the
    estimator never saw in training keeps probability 0)."""
    p = np.zeros((len(features), 3))
    p[:, np.asarray(estimator.classes_, int)] = estimator.predict_proba(features)
    ev.probabilities[name][rows] = p


def _baseline_fit_row(name: str, driver: int, fitted) -> dict:
    return {"model": name, "driver": driver, "n_train_frames": fitted.n_train_frames, "stride": fitted.stride,
            "fit_seconds": fitted.fit_seconds, "cv_score": fitted.cv_score, "best_params": str(fitted.best_params),
            "cv_folds_missing_modes": fitted.folds_missing_classes,
            "label_delay": describe_label_delay(fitted.label_delay),
            "label_delay_cv": "; ".join(f"{describe_label_delay(d)}: {score:.3f}"
                                        for d, score in (fitted.label_delay_scores or {}).items())}


def _fit_driver_classifiers(ev: Evaluation, sessions: _Sessions, driver: int, scale: StudyScale, seed: int,
                            step) -> None:
    """The baselines and the static guard classifier of one driver (``step(text)`` as each fit starts)."""
    train, test = sessions.train.frames, sessions.test.frames
    tr, te = train["driver"] == driver, test["driver"] == driver
    z_train, z_test, labels = sessions.train_features[tr], sessions.test_features[te], train["label"][tr]
    for name in BASELINES:
        step(f"driver {driver}: {name}")
        fitted = _fit_baseline(name, z_train, labels, train["episode"][tr], sessions.train.dt,
                               scale.baseline_label_delays, scale.baselines, seed)
        _add_probabilities(ev, name, te, fitted.estimator, z_test)
        ev.fits.append(_baseline_fit_row(name, driver, fitted))
    stride = scale.baselines.stride
    step(f"driver {driver}: {GUARD}")
    start = time.perf_counter()
    guard = StaticIntentClassifier(C=1.0).fit(z_train[::stride], labels[::stride])
    ev.fits.append({"model": GUARD, "driver": driver, "n_train_frames": int(tr.sum() // stride), "stride": stride,
                    "fit_seconds": time.perf_counter() - start})
    _add_probabilities(ev, GUARD, te, guard, z_test)


def _fit_driver_hybrid(ev: Evaluation, sessions: _Sessions, driver: int, scale: StudyScale, seed: int,
                       step) -> None:
    """The hybrid models of one driver: the one-step emission's posteriors at its fitted temperature and at each
    of ``TEMPERATURES``, the switching emission's (which takes no temperature); ``step(text)`` as each starts."""
    if ONE_STEP in scale.emissions:
        step(f"driver {driver}: Hybrid")
        _fit_driver_one_step(ev, sessions, driver, scale, seed)
        if scale.duration_phases > 1:
            step(f"driver {driver}: Hybrid phases")
            _fit_driver_phases(ev, sessions, driver, scale, seed)
    if SWITCHING in scale.emissions:
        step(f"driver {driver}: Hybrid SSM")
        tr, te = sessions.train.frames["driver"] == driver, sessions.test.frames["driver"] == driver
        fitted = fit_hybrid(sessions.train.for_driver(driver), scale, seed, SWITCHING)
        model = ev.switching_models[driver] = fitted.model
        [(filtered, smoothed)] = hybrid_probabilities(model, sessions.test.for_driver(driver))
        for name, p in zip(HYBRID_POSTERIORS[SWITCHING], (filtered, smoothed), strict=True):
            ev.probabilities[name][te] = p
        ev.fits.append({"model": "Hybrid SSM", "driver": driver, "n_train_frames": int(tr.sum()), "stride": 1,
                        "fit_seconds": fitted.seconds, "likelihood_temperature": 1.0,
                        "innovation_temperature": model.innovation_temperature, "adam_steps": fitted.n_steps,
                        "label_delay": describe_label_delay(fitted.label_delay),
                        "adam_steps_validation": _validation_text(fitted.validation_scores)})


def _fit_driver_one_step(ev: Evaluation, sessions: _Sessions, driver: int, scale: StudyScale, seed: int) -> None:
    tr, te = sessions.train.frames["driver"] == driver, sessions.test.frames["driver"] == driver
    fitted = fit_hybrid(sessions.train.for_driver(driver), scale, seed, ONE_STEP)
    model = fitted.model
    posteriors = hybrid_probabilities(model, sessions.test.for_driver(driver), (*TEMPERATURES, None))
    for tau, (filtered, smoothed) in zip((*TEMPERATURES, FITTED), posteriors, strict=True):
        for name, p in ((HYBRID_FILTERED, filtered), (HYBRID_SMOOTHED, smoothed)):
            ev.tempered.setdefault((name, tau), np.zeros((len(ev.frames), 3)))[te] = p
            if tau == FITTED:
                ev.probabilities[name][te] = p
    ev.fits.append({"model": "Hybrid", "driver": driver, "n_train_frames": int(tr.sum()), "stride": 1,
                    "fit_seconds": fitted.seconds, "likelihood_temperature": model.likelihood_temperature,
                    "adam_steps": fitted.n_steps})


def _fit_driver_phases(ev: Evaluation, sessions: _Sessions, driver: int, scale: StudyScale, seed: int) -> None:
    """The one-step emission with ``scale.duration_phases`` phases per mode: its posteriors at its fitted
    temperature, its fitted phase advance rates [1/s] and early-exit factors in the fits table."""
    tr, te = sessions.train.frames["driver"] == driver, sessions.test.frames["driver"] == driver
    fitted = fit_hybrid(sessions.train.for_driver(driver), scale, seed, ONE_STEP, scale.duration_phases)
    model = fitted.model
    [(filtered, smoothed)] = hybrid_probabilities(model, sessions.test.for_driver(driver))
    ev.probabilities[HYBRID_PHASES_FILTERED][te] = filtered
    ev.probabilities[HYBRID_PHASES_SMOOTHED][te] = smoothed
    d = model.params.durations
    rates = np.exp(np.asarray(d.log_advance_rate, np.float64))
    early = 1.0 / (1.0 + np.exp(-np.asarray(d.early_exit_logit, np.float64)))
    names = model.graph.names
    ev.fits.append({"model": "Hybrid phases", "driver": driver, "n_train_frames": int(tr.sum()), "stride": 1,
                    "fit_seconds": fitted.seconds, "likelihood_temperature": model.likelihood_temperature,
                    "adam_steps": fitted.n_steps,
                    "phase_rates_per_s": ", ".join(f"{n}: {r:.2f}" for n, r in zip(names, rates, strict=True)),
                    "early_exit": ", ".join(f"{n}: {e:.3f}" for n, e in zip(names, early, strict=True))})


def _validation_text(scores: dict) -> str:
    """``"60 steps 0 s: 0.812; 60 steps 0.3 s: 0.845"``: each candidate's (Adam steps, label delay) held-out
    balanced accuracy, in the order tried ('' for none)."""
    return "; ".join(f"{n} steps {describe_label_delay(delay)}: {score:.3f}" for (n, delay), score in scores.items())


def _fit_pooled_classifiers(ev: Evaluation, sessions: _Sessions, scale: StudyScale, seed: int, step) -> None:
    """The pooled ("global") baselines and guard, trained on every driver's first session at once (``step(text)``
    as each fit starts)."""
    train = sessions.train.frames
    z_train, z_test, labels = sessions.train_features, sessions.test_features, train["label"]
    for name in GLOBAL_BASELINES:
        step(f"pooled: {name}")
        fitted = _fit_baseline(name, z_train, labels, train["episode"], sessions.train.dt,
                               scale.baseline_label_delays, scale.baselines, seed)
        _add_probabilities(ev, f"{name} (global)", slice(None), fitted.estimator, z_test)
        ev.fits.append(_baseline_fit_row(f"{name} (global)", -1, fitted))
    stride = scale.baselines.stride
    step(f"pooled: {GUARD}")
    guard = StaticIntentClassifier(C=1.0).fit(z_train[::stride], labels[::stride])
    _add_probabilities(ev, f"{GUARD} (global)", slice(None), guard, z_test)


def _fit_baseline(name, *args):
    """``fit_baseline_over_label_delays`` without its warning about folds that lack a mode:
    ``evaluate_population`` says it once for all fits."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=r".*cross-validation folds lack frames", category=UserWarning)
        return fit_baseline_over_label_delays(name, *args)


def _warn_of_folds_missing_modes(fits: list) -> None:
    short = [f"driver {r['driver']} {r['model']}" for r in fits if r.get("cv_folds_missing_modes")]
    if short:
        warnings.warn(
            f"the cross-validation folds of {len(short)} baseline fits ({', '.join(short)}) lack frames of some mode: "
            "their training sessions hold too few episodes with lane changes, so their hyper-parameters are "
            "chosen on fewer modes (column cv_folds_missing_modes of tables/fits); longer sessions fix it",
            UserWarning, stacklevel=3,
        )
