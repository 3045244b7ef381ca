"""The study end to end on synthetic drivers: data, baselines, the toolkit's models, every metric.

Protocol (the study's): per driver, train on the first session and test on the second; the baselines' hyper-
parameters come from cross-validation over the training session's episodes (``hybrid.study.baselines``). Models:

* ``SVM``, ``RF``, ``LR``: the study's classifiers (scikit-learn) on the 29 per-frame features of the tracks;
* ``Guard``: the toolkit's static guard classifier (``StaticIntentClassifier``, the study's LR in JAX);
* ``Hybrid (filtered)`` and ``Hybrid (smoothed)``: the hybrid model's posterior (guard + mode dynamics), causal and
  offline, fitted on the training session's button labels (``objective="supervised"``; the drivers' missed
  PREPARE presses make KEEP -> CHANGE label steps, so the model's graph allows the switches the labels make,
  ``label_graph``).

Every model is scored per frame against the drivers' labels (what the study had) and against the true modes
(what the simulator adds); per manoeuvre against the lane-exit moment of the ego's bounding box. The pooled
("global") models train on every driver's first session at once. The out-of-family drivers (rules, not a
logistic guard) go through the same protocol.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field, replace

import numpy as np
import pandas as pd

from dynamics.params import VehicleParams
from hybrid.core.features import FeatureSpec
from hybrid.core.modes import ModeGraph, three_mode_graph
from hybrid.data.dataset import Dataset
from hybrid.data.recorded.common import dataset_features
from hybrid.metrics import (
    brier_score,
    confusion_table,
    detect_lane_changes,
    expected_calibration_error,
    false_alarms,
    frame_report,
    horizon_recall,
    lane_changes,
    lateral_offset_densities,
    lateral_offset_ks,
    manoeuvre_summary,
    reliability_diagram,
    scenario_accuracy_table,
)
from hybrid.models.estimators import StaticIntentClassifier
from hybrid.models.hybrid_model import HybridModel
from hybrid.sim.config import SimulatorConfig
from hybrid.sim.drivers import DEFAULT_POPULATION, OUT_OF_FAMILY_POPULATION
from hybrid.sim.generate import session_plan, simulate_dataset
from hybrid.sim.scenarios import ScenarioConfig
from hybrid.study.baselines import (
    BASELINES,
    LOGISTIC_REGRESSION,
    RANDOM_FOREST,
    BaselineConfig,
    fit_baseline,
    svm_subsample_cost,
)
from hybrid.study.table_one import study_table

GUARD, HYBRID_FILTERED, HYBRID_SMOOTHED = "Guard", "Hybrid (filtered)", "Hybrid (smoothed)"
MODELS = (*BASELINES, GUARD, HYBRID_FILTERED, HYBRID_SMOOTHED)
GLOBAL_BASELINES = (RANDOM_FOREST, LOGISTIC_REGRESSION)  # pooled SVM: its prediction on every test frame costs most
DETECTION_RADIUS = 50.0
TEMPERATURES = (1.0, 4.0, 16.0, 64.0)
"""Fixed likelihood temperatures of the hybrid posterior in the ``tempering`` table (1: the posterior of the model
as written, steps counted as independent)."""
FITTED = "fitted"
"""The hybrid posterior at each driver's temperature from its training residuals (column ``likelihood_temperature``
of the fits table): the one every other table shows, and a row of the ``tempering`` table."""


@dataclass(frozen=True)
class StudyScale:
    """How big a run of the study is.

    Attributes:
        name: a label for the reports.
        n_drivers: default drivers (at most 5); ``out_of_family_drivers`` rule drivers (at most 2, 0 for none).
        session_hours: length of each of the two sessions per driver [h]; ``episode_seconds`` per episode.
        fit_steps, polish_steps, batch_size: the hybrid fit (Adam steps, L-BFGS steps, episodes per step).
        baselines: training of the baselines.
        svm_sizes: training sizes of the SVM subsampling study (on driver 0).
        global_models: also fit the pooled models.
    """

    name: str = "paper"
    n_drivers: int = 5
    out_of_family_drivers: int = 2
    session_hours: float = 1.0
    episode_seconds: float = 60.0
    fit_steps: int = 40
    polish_steps: int = 8
    batch_size: int = 8
    baselines: BaselineConfig = BaselineConfig()
    svm_sizes: tuple = (500, 1000, 2000, 4000, 8000)
    global_models: bool = True

    def check(self) -> StudyScale:
        if not (isinstance(self.n_drivers, int) and 1 <= self.n_drivers <= len(DEFAULT_POPULATION)):
            raise ValueError(f"n_drivers must be an int in [1, {len(DEFAULT_POPULATION)}], got {self.n_drivers!r}")
        if not (isinstance(self.out_of_family_drivers, int)
                and 0 <= self.out_of_family_drivers <= len(OUT_OF_FAMILY_POPULATION)):
            raise ValueError(f"out_of_family_drivers must be an int in [0, {len(OUT_OF_FAMILY_POPULATION)}], "
                             f"got {self.out_of_family_drivers!r}")
        if not self.session_hours * 3600.0 >= 2 * self.episode_seconds:
            raise ValueError("a session must hold at least two episodes (session_hours * 3600 >= 2 * "
                             f"episode_seconds), got {self.session_hours} h and {self.episode_seconds} s")
        for name in ("fit_steps", "polish_steps", "batch_size"):
            value = getattr(self, name)
            if not (isinstance(value, int) and value >= 0) or (name == "batch_size" and value < 1):
                raise ValueError(f"{name} must be a non-negative int (batch_size >= 1), got {value!r}")
        self.baselines.check()
        return self


PAPER_SCALE = StudyScale()
QUICK_SCALE = StudyScale(
    name="quick", session_hours=0.05, episode_seconds=60.0, fit_steps=20, polish_steps=0, batch_size=3,
    baselines=BaselineConfig(svm_max_frames=1500, rf_trees=40), svm_sizes=(500, 1000), global_models=False,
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
    """

    frames: pd.DataFrame
    probabilities: dict = field(default_factory=dict)
    predictions: dict = field(default_factory=dict)
    exits: pd.DataFrame | None = None
    fits: list = field(default_factory=list)
    features: np.ndarray | None = None
    all_features: np.ndarray | None = None
    tempered: dict = field(default_factory=dict)


def scenario_of_frames(dataset: Dataset, radius: float = DETECTION_RADIUS) -> np.ndarray:
    """``[N]`` the study's scenario: the number of tracked vehicles within ``radius`` [m] of the ego."""
    positions, _, present = dataset.neighbours("tracks")
    ego = np.stack([dataset.frames["ego_px"], dataset.frames["ego_py"]], axis=-1)[:, None, :]
    near = present & (np.linalg.norm(positions - ego, axis=-1) <= radius)
    return near.sum(axis=1).astype(np.int64)


def lateral_offsets(dataset: Dataset) -> np.ndarray:
    """``[N]`` lateral offset of the ego from the centre of the lane it is in [m] (positive to the left)."""
    road = dataset.road
    y = dataset.frames["ego_py"]
    lane = np.clip(np.floor(y / road.lane_width), 0, road.n_lanes - 1)
    return (y - (lane + 0.5) * road.lane_width).astype(np.float64)


def episode_arrays(dataset: Dataset):
    """The batched arrays ``HybridModel.episodes`` takes: ``[E, T, ...]`` (every episode must be T frames)."""
    lengths = np.unique(dataset.episodes["n_frames"])
    if lengths.size != 1:
        raise ValueError(f"the hybrid fit needs episodes of one length; this dataset has lengths {lengths.tolist()}")
    e, t = dataset.n_episodes, int(lengths[0])
    positions, velocities, present = dataset.neighbours("tracks")
    return (
        dataset.ego_states().reshape(e, t, -1),
        positions.reshape(e, t, -1, 2),
        velocities.reshape(e, t, -1, 2),
        present.reshape(e, t, -1),
        dataset.frames["label"].reshape(e, t),
    )


def label_graph(labels) -> ModeGraph:
    """The study's graph plus every switch the button labels ``[E, T]`` make (a missed PREPARE press gives
    KEEP -> CHANGE, a PREPARE pressed before the end of a change CHANGE -> PREPARE), so that a supervised fit
    on the labels is possible."""
    graph = three_mode_graph(allow_keep_to_change=True)
    labels = np.asarray(labels)
    seen = np.zeros_like(graph.allowed)
    seen[labels[..., :-1].ravel(), labels[..., 1:].ravel()] = True
    return graph._replace(allowed=graph.allowed | seen)


def fit_hybrid(train: Dataset, scale: StudyScale, seed: int = 0) -> tuple[HybridModel, float]:
    """The hybrid model fitted on ``train``'s button labels (its ``likelihood_temperature`` estimated from the
    training residuals by ``HybridModel.fit``); returns ``(model, fit seconds)``."""
    import jax

    states, positions, velocities, present, labels = episode_arrays(train)
    model = HybridModel(graph=label_graph(labels), dt=train.dt)
    start = time.perf_counter()
    episodes = model.episodes(states, positions, velocities, present, labels=labels)
    model.fit(episodes, objective="supervised", n_steps=scale.fit_steps, polish_steps=scale.polish_steps,
              batch_size=scale.batch_size, key=jax.random.PRNGKey(seed))
    return model, time.perf_counter() - start


def hybrid_probabilities(model: HybridModel, test: Dataset, likelihood_temperatures=(None,)) -> list:
    """``[(filtered [N, K], smoothed [N, K])]`` per test frame, one pair per likelihood temperature (``None``:
    the model's own; the test episodes' features are computed once); the last frame of an episode repeats the one
    before (posterior entry k is the mode that drove frame k to k + 1)."""
    states, positions, velocities, present, _ = episode_arrays(test)
    episodes = model.episodes(states, positions, velocities, present)

    def per_frame(p):
        p = np.asarray(p, np.float64)
        p = np.concatenate([p, p[:, -1:]], axis=1)
        return p.reshape(-1, p.shape[-1])

    posteriors = (model.posterior(episodes, tau) for tau in likelihood_temperatures)
    return [(per_frame(post.filtered), per_frame(post.smoothed)) for post in posteriors]


def _test_frames(test: Dataset) -> pd.DataFrame:
    f = test.frames
    return pd.DataFrame({
        "episode": f["episode"], "time": f["time"], "driver": f["driver"], "mode": f["mode"], "label": f["label"],
        "scenario": scenario_of_frames(test), "lateral_offset": lateral_offsets(test),
    })


def evaluate_population(dataset: Dataset, scale: StudyScale, seed: int = 0, vehicle: VehicleParams | None = None,
                        on_stage=None) -> Evaluation:
    """Fit every model per driver on session 0 and predict every frame of session 1."""
    vehicle = VehicleParams() if vehicle is None else vehicle
    on_stage = on_stage or (lambda name: None)
    features = dataset_features(dataset, FeatureSpec(), source="tracks")
    is_test = dataset.frames["session"] != np.min(dataset.frames["session"])
    train_set, test_set = dataset.split_by_session(np.unique(dataset.frames["session"][is_test]))
    z_train, z_test = features[~is_test], features[is_test]
    ev = Evaluation(_test_frames(test_set))
    n_test = len(ev.frames)
    for name in (*MODELS, *(f"{m} (global)" for m in (*GLOBAL_BASELINES, GUARD))):
        ev.probabilities[name] = np.zeros((n_test, 3))
    train_driver, test_driver = train_set.frames["driver"], test_set.frames["driver"]
    train_labels, train_episode = train_set.frames["label"], train_set.frames["episode"]

    def add_proba(name, rows, estimator, z):
        p = np.zeros((len(z), 3))
        p[:, np.asarray(estimator.classes_, int)] = estimator.predict_proba(z)
        ev.probabilities[name][rows] = p

    for d in np.unique(test_driver):
        on_stage(f"driver {d}: baselines")
        tr, te = train_driver == d, test_driver == d
        for name in BASELINES:
            fitted = _fit_baseline(name, z_train[tr], train_labels[tr], train_episode[tr], scale.baselines, seed)
            add_proba(name, te, fitted.estimator, z_test[te])
            ev.fits.append({"model": name, "driver": int(d), "n_train_frames": fitted.n_train_frames,
                            "stride": fitted.stride, "fit_seconds": fitted.fit_seconds,
                            "cv_score": fitted.cv_score, "best_params": str(fitted.best_params),
                            "cv_folds_missing_modes": fitted.folds_missing_classes})
        start = time.perf_counter()
        guard = StaticIntentClassifier(C=1.0).fit(z_train[tr][:: scale.baselines.stride],
                                                  train_labels[tr][:: scale.baselines.stride])
        ev.fits.append({"model": GUARD, "driver": int(d), "n_train_frames": int(tr.sum() // scale.baselines.stride),
                        "stride": scale.baselines.stride, "fit_seconds": time.perf_counter() - start})
        add_proba(GUARD, te, guard, z_test[te])
        on_stage(f"driver {d}: hybrid model")
        model, seconds = fit_hybrid(train_set.for_driver(int(d)), scale, seed)
        posteriors = hybrid_probabilities(model, test_set.for_driver(int(d)), (*TEMPERATURES, None))
        for tau, (filtered, smoothed) in zip((*TEMPERATURES, FITTED), posteriors, strict=True):
            for name, p in ((HYBRID_FILTERED, filtered), (HYBRID_SMOOTHED, smoothed)):
                ev.tempered.setdefault((name, tau), np.zeros((n_test, 3)))[te] = p
                if tau == FITTED:
                    ev.probabilities[name][te] = p
        ev.fits.append({"model": "Hybrid", "driver": int(d), "n_train_frames": int(tr.sum()), "stride": 1,
                        "fit_seconds": seconds, "likelihood_temperature": model.likelihood_temperature})
    if scale.global_models:
        on_stage("pooled models")
        for name in GLOBAL_BASELINES:
            fitted = _fit_baseline(name, z_train, train_labels, train_episode, scale.baselines, seed)
            add_proba(f"{name} (global)", slice(None), fitted.estimator, z_test)
            ev.fits.append({"model": f"{name} (global)", "driver": -1, "n_train_frames": fitted.n_train_frames,
                            "stride": fitted.stride, "fit_seconds": fitted.fit_seconds, "cv_score": fitted.cv_score,
                            "best_params": str(fitted.best_params),
                            "cv_folds_missing_modes": fitted.folds_missing_classes})
        guard = StaticIntentClassifier(C=1.0).fit(z_train[:: scale.baselines.stride],
                                                  train_labels[:: scale.baselines.stride])
        add_proba(f"{GUARD} (global)", slice(None), guard, z_test)
    else:
        for name in [k for k in ev.probabilities if k.endswith("(global)")]:
            del ev.probabilities[name]
    short = [f"driver {r['driver']} {r['model']}" for r in ev.fits if r.get("cv_folds_missing_modes")]
    if short:
        warnings.warn(
            f"the cross-validation folds of {len(short)} baseline fits ({', '.join(short)}) lack frames of some mode: "
            "their training sessions hold too few episodes with lane changes, so their hyper-parameters are "
            "chosen on fewer modes (column cv_folds_missing_modes of tables/fits); longer sessions fix it",
            UserWarning, stacklevel=2,
        )
    ev.predictions = {name: p.argmax(axis=1) for name, p in ev.probabilities.items()}
    f = test_set.frames
    ev.exits = lane_changes(f["time"], f["ego_py"], f["ego_psi"], test_set.road, vehicle.length, vehicle.width,
                            episode=f["episode"])
    ev.features, ev.all_features = z_test, features
    return ev


def _fit_baseline(name, *args):
    """``fit_baseline`` without its warning about folds that lack a mode: ``evaluate_population`` says it once
    for all fits."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=r".*cross-validation folds lack frames", category=UserWarning)
        return fit_baseline(name, *args)


def _fits_table(fits: list) -> pd.DataFrame:
    """The fit rows as a table; the count of folds without every mode stays an integer (empty for the models
    without a cross-validation)."""
    table = pd.DataFrame(fits)
    if "cv_folds_missing_modes" in table:
        table["cv_folds_missing_modes"] = table["cv_folds_missing_modes"].astype("Int64")
    return table


# ----- scores ------------------------------------------------------------------------------------------------
def frame_scores_table(ev: Evaluation) -> pd.DataFrame:
    """Per-frame scores of every model against labels and true modes, overall, by scenario and by driver."""
    parts = []
    for reference in ("label", "mode"):
        y = ev.frames[reference].to_numpy()
        for name, pred in ev.predictions.items():
            report = frame_report(y, pred, scenario=ev.frames["scenario"].to_numpy(),
                                  driver=ev.frames["driver"].to_numpy())
            parts.append(report.assign(model=name, reference=reference))
    table = pd.concat(parts, ignore_index=True)
    return table[["model", "reference", "grouping", "group", "n_frames", "accuracy", "balanced_accuracy", "macro_f1"]]


def false_alarm_kinds(ev: Evaluation, prediction, alarms, after_exit: float = 3.0) -> dict:
    """Where each false alarm starts: within ``after_exit`` seconds after a lane exit of its episode (the end of
    a change), in an alert during which the true mode leaves KEEP (an intention the driver then gave up), or in
    plain lane keeping. Returns counts ``false_alarms_after_change``, ``false_alarms_with_intent``,
    ``false_alarms_plain``."""
    f = ev.frames
    episode, t, mode = f["episode"].to_numpy(), f["time"].to_numpy(), f["mode"].to_numpy()
    alert = np.asarray(prediction) != 0
    exits = ev.exits.groupby("episode")["exit_time"].apply(np.asarray).to_dict()
    kinds = {"false_alarms_after_change": 0, "false_alarms_with_intent": 0, "false_alarms_plain": 0}
    for start in alarms.start_index:
        stop = start
        while stop < len(alert) and alert[stop] and episode[stop] == episode[start]:
            stop += 1
        before = exits.get(episode[start], np.zeros(0))
        if np.any((before <= t[start]) & (before >= t[start] - after_exit)):
            kinds["false_alarms_after_change"] += 1
        elif np.any(mode[start:stop] != 0):
            kinds["false_alarms_with_intent"] += 1
        else:
            kinds["false_alarms_plain"] += 1
    return kinds


def tempering_table(ev: Evaluation) -> pd.DataFrame:
    """The hybrid posteriors at each likelihood temperature (``hybrid.core.posterior``): balanced accuracy against
    labels and true modes, ECE against true modes, lane changes detected, mean anticipation, and false alarms per
    10 min of lane keeping (all, and those starting within 3 s after a lane exit). The ``fitted`` rows use each
    driver's temperature from its training residuals; their ``temperature`` is the mean over the drivers."""
    if not ev.tempered:
        return pd.DataFrame()
    fitted = [r["likelihood_temperature"] for r in ev.fits if "likelihood_temperature" in r]
    names = {key: f"{key[0]}, temperature {key[1]}" for key in ev.tempered}
    probabilities = {names[key]: p for key, p in ev.tempered.items()}
    sub = Evaluation(ev.frames, probabilities, {n: p.argmax(axis=1) for n, p in probabilities.items()}, ev.exits)
    scores = frame_scores_table(sub)
    overall = scores[scores["grouping"] == "overall"].set_index(["model", "reference"])["balanced_accuracy"]
    manoeuvres = manoeuvre_table(sub)[0].set_index("model")
    calibration = calibration_table(sub)[0].set_index("model")
    rows = []
    for (model, tau), name in names.items():
        m = manoeuvres.loc[name]
        rows.append({
            "model": model, "fitted": tau == FITTED,
            "temperature": float(np.mean(fitted)) if tau == FITTED else tau,
            "balanced_accuracy_vs_label": overall[(name, "label")],
            "balanced_accuracy_vs_mode": overall[(name, "mode")],
            "ece_vs_mode": calibration.loc[name, "ece_vs_mode"],
            "detection_rate": m["detection_rate"], "mean_anticipation_s": m["mean_anticipation_time"],
            "false_alarms_per_10_min": m["false_alarms_per_10_min"],
            "false_alarms_after_change_per_10_min": m["false_alarms_after_change"] / m["keep_hours"] / 6.0
            if m["keep_hours"] > 0 else np.nan,
        })
    return pd.DataFrame(rows).sort_values(["model", "fitted", "temperature"], ignore_index=True)


def manoeuvre_table(ev: Evaluation) -> tuple[pd.DataFrame, dict]:
    """Lane-change detection, anticipation and false alarms per model; and each model's per-manoeuvre rows."""
    f = ev.frames
    rows, per_change = [], {}
    for name, pred in ev.predictions.items():
        det = detect_lane_changes(f["time"], pred, ev.exits["exit_time"], episode=f["episode"],
                                  exit_episode=ev.exits["episode"])
        alarms = false_alarms(f["time"], pred, f["mode"], ev.exits["exit_time"], episode=f["episode"],
                              exit_episode=ev.exits["episode"])
        per_change[name] = det.assign(episode=ev.exits["episode"].to_numpy(), exit_time=ev.exits["exit_time"])
        rows.append({"model": name, **manoeuvre_summary(det, alarms), **false_alarm_kinds(ev, pred, alarms)})
    table = pd.DataFrame(rows)
    table["false_alarms_per_10_min"] = table["false_alarms_per_hour"] / 6.0
    return table, per_change


def calibration_table(ev: Evaluation) -> tuple[pd.DataFrame, dict]:
    """Brier score and ECE of every model's probabilities (against true modes and labels); reliability diagrams
    against the true modes."""
    rows, diagrams = [], {}
    for name, p in ev.probabilities.items():
        row = {"model": name}
        for reference in ("mode", "label"):
            y = ev.frames[reference].to_numpy()
            row[f"brier_vs_{reference}"] = brier_score(p, y)
            row[f"ece_vs_{reference}"] = expected_calibration_error(p, y)
        rows.append(row)
        diagrams[name] = reliability_diagram(p, ev.frames["mode"].to_numpy())
    return pd.DataFrame(rows), diagrams


def horizon_table(ev: Evaluation) -> dict:
    """Recall of a non-KEEP prediction against the time to the next lane exit, per model."""
    f = ev.frames
    return {name: horizon_recall(f["time"], pred, ev.exits["exit_time"], episode=f["episode"],
                                 exit_episode=ev.exits["episode"]) for name, pred in ev.predictions.items()}


def confusion_tables(ev: Evaluation, reference: str = "label") -> dict:
    """Row-normalised confusion matrices of every model against ``reference`` (``"label"`` or ``"mode"``)."""
    y = ev.frames[reference].to_numpy()
    return {name: confusion_table(y, pred) for name, pred in ev.predictions.items()}


def behaviour_tables(dataset: Dataset) -> dict:
    """The study's analysis of the drivers' behaviour: Table I and the lateral offsets in KEEP vs PREPARE."""
    table, per_driver, timing = study_table(dataset)
    offset = lateral_offsets(dataset)
    label = dataset.frames["label"]
    ks_rows = []
    for d in np.unique(dataset.frames["driver"]):
        where = dataset.frames["driver"] == d
        ks = lateral_offset_ks(offset, label, where=where)
        ks_rows.append({"driver": int(d), **ks._asdict()})
    pooled = lateral_offset_ks(offset, label)
    ks_rows.append({"driver": "all", **pooled._asdict()})
    return {
        "table_one": table, "per_driver_means": per_driver, "timing_rows": timing.lane_changes,
        "lateral_offset_ks": pd.DataFrame(ks_rows), "densities": lateral_offset_densities(offset, label),
    }


@dataclass
class StudyResult:
    """Everything a run of the study computes (tables as ``DataFrame``s)."""

    scale: StudyScale
    seed: int
    default: Evaluation
    out_of_family: Evaluation | None
    tables: dict
    seconds: dict
    datasets: dict


def population_tables(ev: Evaluation, prefix: str = "") -> dict:
    """All score tables of one evaluated population, keyed ``prefix + name``."""
    manoeuvres, per_change = manoeuvre_table(ev)
    calibration, diagrams = calibration_table(ev)
    return {
        f"{prefix}frame_scores": frame_scores_table(ev),
        f"{prefix}scenario_accuracy": scenario_accuracy_table(ev.frames["label"].to_numpy(), ev.predictions,
                                                              ev.frames["scenario"].to_numpy()),
        f"{prefix}manoeuvres": manoeuvres,
        f"{prefix}per_manoeuvre": per_change,
        f"{prefix}calibration": calibration,
        f"{prefix}reliability": diagrams,
        f"{prefix}horizon": horizon_table(ev),
        f"{prefix}confusion_vs_label": confusion_tables(ev, "label"),
        f"{prefix}confusion_vs_mode": confusion_tables(ev, "mode"),
        f"{prefix}fits": _fits_table(ev.fits),
        f"{prefix}tempering": tempering_table(ev),
    }


def headline_table(tables: dict, prefix: str = "") -> pd.DataFrame:
    """One row per model: accuracy and balanced accuracy (vs labels and true modes), detection, anticipation,
    false alarms per 10 min of lane keeping, ECE."""
    scores = tables[f"{prefix}frame_scores"]
    overall = scores[scores["grouping"] == "overall"]
    out = []
    for name in overall["model"].unique():
        row = {"model": name}
        for reference in ("label", "mode"):
            r = overall[(overall["model"] == name) & (overall["reference"] == reference)].iloc[0]
            row[f"accuracy_vs_{reference}"] = r["accuracy"]
            row[f"balanced_accuracy_vs_{reference}"] = r["balanced_accuracy"]
        m = tables[f"{prefix}manoeuvres"].set_index("model").loc[name]
        c = tables[f"{prefix}calibration"].set_index("model").loc[name]
        row.update(detection_rate=m["detection_rate"], mean_anticipation_s=m["mean_anticipation_time"],
                   false_alarms_per_10_min=m["false_alarms_per_10_min"], ece_vs_mode=c["ece_vs_mode"])
        out.append(row)
    return pd.DataFrame(out)


def svm_cost_table(dataset: Dataset, ev: Evaluation, scale: StudyScale) -> pd.DataFrame:
    """What subsampling costs the RBF SVM on the first driver: time and scores against training size
    (``ev``: the evaluation of ``dataset``, whose features it reuses)."""
    features = ev.all_features
    f = dataset.frames
    driver = np.min(f["driver"])
    first = np.min(f["session"])
    tr = (f["driver"] == driver) & (f["session"] == first)
    te = (f["driver"] == driver) & (f["session"] != first)
    return pd.DataFrame(svm_subsample_cost(features[tr], f["label"][tr], features[te], f["label"][te],
                                           sizes=scale.svm_sizes, c=max(scale.baselines.svm_c)))


def run_study(scale: StudyScale = PAPER_SCALE, seed: int = 0, data: Dataset | None = None,
              out_of_family_data: Dataset | None = None, progress: bool = False) -> StudyResult:
    """Run the study: simulate (or take) the data, fit every model, compute every table.

    Args:
        scale: sizes and fit budgets (``PAPER_SCALE``, ``QUICK_SCALE``).
        seed: seed of the simulation (the out-of-family drivers use ``seed + 1``) and of the fits.
        data, out_of_family_data: datasets to use instead of simulating (two sessions per driver).
        progress: show a progress bar over the stages.
    """
    scale = scale.check()
    stages = ["simulate", "behaviour", "default drivers", "scores", "SVM subsampling"]
    if scale.out_of_family_drivers:
        stages.insert(3, "out-of-family drivers")
    bar = _bar(len(stages), progress)
    seconds = {}
    clock = [time.perf_counter()]

    def done(stage):
        now = time.perf_counter()
        seconds[stage] = now - clock[0]
        clock[0] = now
        bar.update(1)

    def on_stage(text):
        bar.set_postfix_str(text)

    on_stage("simulating")
    config = SimulatorConfig(scenario=ScenarioConfig(duration=scale.episode_seconds))
    if data is None:
        data = simulate_dataset(seed, session_plan(scale.n_drivers, 2, scale.session_hours, scale.episode_seconds),
                                DEFAULT_POPULATION[: scale.n_drivers], config)
    oof = out_of_family_data
    if oof is None and scale.out_of_family_drivers:
        plan = session_plan(scale.out_of_family_drivers, 2, scale.session_hours, scale.episode_seconds)
        oof = simulate_dataset(seed + 1, plan, OUT_OF_FAMILY_POPULATION[: scale.out_of_family_drivers], config)
    _check_sessions(data, "data")
    done("simulate")
    on_stage("Table I and lateral offsets")
    tables = behaviour_tables(data)
    done("behaviour")
    default = evaluate_population(data, scale, seed, on_stage=on_stage)
    done("default drivers")
    out_ev = None
    if oof is not None:
        _check_sessions(oof, "out_of_family_data")
        out_ev = evaluate_population(oof, replace(scale, global_models=False), seed, on_stage=on_stage)
        done("out-of-family drivers")
    on_stage("scores")
    tables.update(population_tables(default))
    tables["headline"] = headline_table(tables)
    if out_ev is not None:
        tables.update(population_tables(out_ev, "out_of_family_"))
        tables["out_of_family_headline"] = headline_table(tables, "out_of_family_")
    tables["individual_vs_global"] = _individual_vs_global(tables["frame_scores"])
    done("scores")
    on_stage("SVM subsampling")
    tables["svm_subsampling"] = svm_cost_table(data, default, scale)
    done("SVM subsampling")
    bar.close()
    return StudyResult(scale, seed, default, out_ev, tables, seconds, {"default": data, "out_of_family": oof})


def _individual_vs_global(scores: pd.DataFrame) -> pd.DataFrame:
    rows = scores[(scores["grouping"] == "driver") & (scores["reference"] == "label")]
    pivot = rows.pivot_table(index="group", columns="model", values="accuracy")
    pairs = [m for m in (*BASELINES, GUARD) if f"{m} (global)" in pivot.columns]
    out = pd.DataFrame(index=pivot.index)
    for m in pairs:
        out[f"{m} individual"] = pivot[m]
        out[f"{m} global"] = pivot[f"{m} (global)"]
    out.index.name = "driver"
    return out


def _check_sessions(dataset: Dataset, name: str) -> None:
    for d in np.unique(dataset.frames["driver"]):
        sessions = np.unique(dataset.frames["session"][dataset.frames["driver"] == d])
        if sessions.size != 2:
            raise ValueError(f"{name}: driver {d} has sessions {sessions.tolist()}; the study needs exactly two "
                             "per driver (train on the first, test on the second)")


class _NoBar:
    def update(self, n):
        pass

    def set_postfix_str(self, text):
        pass

    def close(self):
        pass


def _bar(total: int, enabled: bool):
    if not enabled:
        return _NoBar()
    from tqdm.auto import tqdm

    return tqdm(total=total, desc="reproduce", unit="stage")
