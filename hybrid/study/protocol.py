"""The study's protocol on synthetic drivers: its scale, its models, its sessions and the fit of the hybrid model.

Protocol (the study's): per driver, train on the first session and test on the second; the baselines' hyper-
parameters, and how much earlier than pressed their training labels are taken (``StudyScale.baseline_label_delays``),
come from cross-validation over the training session's episodes (``hybrid.study.baselines``). Models:

* ``SVM``, ``RF``, ``LR``: the study's classifiers (scikit-learn) on the 29 per-frame features of the tracks;
* ``Guard``: the toolkit's static guard classifier (``StaticIntentClassifier``, the study's LR in JAX);
* ``Hybrid (filtered)`` and ``Hybrid (smoothed)``: the hybrid model's posterior (guard + mode dynamics), causal and
  offline, fitted on the training session's button labels (``objective="supervised"``; the drivers' missed
  PREPARE presses make KEEP -> CHANGE label steps, so the model's graph allows the switches the labels make,
  ``label_graph``), with the one-step emission and its fitted likelihood temperature;
* ``Hybrid SSM (filtered)`` and ``Hybrid SSM (smoothed)``: the same with the switching state-space emission
  (``emission="switching"``: IMM filter, Kim's smoother; no temperature).

Every model is scored per frame against the drivers' labels (what the study had) and against the true modes
(what the simulator adds); per manoeuvre against the lane-exit moment of the ego's bounding box. The pooled
("global") models train on every driver's first session at once. The out-of-family drivers (rules, not a
logistic guard) go through the same protocol.

This module holds the protocol's pieces: ``StudyScale`` (``PAPER_SCALE``, ``QUICK_SCALE``), the model names, the
per-frame quantities of the test frames (scenario, lateral offset), the batched episode arrays of a ``Dataset``
and the hybrid model's fit and posteriors. ``hybrid.study.evaluation`` fits every model of a population,
``hybrid.study.tables`` scores them and ``hybrid.study.run`` runs the whole study.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import NamedTuple

import jax
import numpy as np

from hybrid.core.joint import EMISSIONS, ONE_STEP, SWITCHING
from hybrid.core.label_delay import advance_labels, label_delay_frames, per_switch_delay
from hybrid.core.modes import ModeGraph, three_mode_graph
from hybrid.data.dataset import Dataset
from hybrid.metrics.frames import frame_scores
from hybrid.models.hybrid_model import HybridModel
from hybrid.sim.drivers import DEFAULT_POPULATION, OUT_OF_FAMILY_POPULATION
from hybrid.study.baselines import BASELINES, LOGISTIC_REGRESSION, RANDOM_FOREST, BaselineConfig

GUARD, HYBRID_FILTERED, HYBRID_SMOOTHED = "Guard", "Hybrid (filtered)", "Hybrid (smoothed)"
HYBRID_SSM_FILTERED, HYBRID_SSM_SMOOTHED = "Hybrid SSM (filtered)", "Hybrid SSM (smoothed)"
HYBRID_PHASES_FILTERED, HYBRID_PHASES_SMOOTHED = "Hybrid phases (filtered)", "Hybrid phases (smoothed)"
"""The one-step emission with phase-type mode durations (``StudyScale.duration_phases``)."""
HYBRID_POSTERIORS = {ONE_STEP: (HYBRID_FILTERED, HYBRID_SMOOTHED),
                     SWITCHING: (HYBRID_SSM_FILTERED, HYBRID_SSM_SMOOTHED)}
"""The (filtered, smoothed) model names of each emission."""
MODELS = (*BASELINES, GUARD, HYBRID_FILTERED, HYBRID_SMOOTHED, HYBRID_SSM_FILTERED, HYBRID_SSM_SMOOTHED,
          HYBRID_PHASES_FILTERED, HYBRID_PHASES_SMOOTHED)
GLOBAL_BASELINES = (RANDOM_FOREST, LOGISTIC_REGRESSION)  # pooled SVM: its prediction on every test frame costs most
DETECTION_RADIUS = 50.0
TEMPERATURES = (1.0, 4.0, 16.0, 64.0)
"""Fixed likelihood temperatures of the hybrid posterior in the ``tempering`` table (1: the posterior of the model
as written, steps counted as independent)."""
FITTED = "fitted"
"""The hybrid posterior at each driver's temperature from its training residuals (column ``likelihood_temperature``
of the fits table): the one every other table shows, and a row of the ``tempering`` table."""


BUTTON_LAGS = per_switch_delay({
    ("KEEP", "PREPARE"): 0.45, ("PREPARE", "CHANGE"): 0.3, ("CHANGE", "KEEP"): 0.25,
    ("KEEP", "CHANGE"): 0.3, ("PREPARE", "KEEP"): 0.35, ("CHANGE", "PREPARE"): 0.25,
})
"""A label delay per kind of switch, near the lags of the synthetic drivers' buttons behind their true modes
(driver 0, seed 0, medians: 0.47 s into a preparation, 0.27 s into a change, 0.25 s out of it, 0.38 s out of an
abandoned preparation): a candidate of the study's fits, chosen or not on held-out training data like the rest."""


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
        emissions: the hybrid model's emissions to fit and report (``"one_step"``, ``"switching"``).
        switching_fit_steps: the Adam steps of the switching emission's fit, one or more candidates; with more than
            one, each is fitted on the training session less its last ``SWITCHING_VALIDATION_SHARE`` of episodes
            and the one whose filtered posterior scores the best balanced accuracy against the labels of those
            episodes is kept (``fit_hybrid``): a longer fit raises the likelihood but can turn CHANGE into the mode
            that explains any motion. ``polish_steps`` and ``batch_size`` as above.
        switching_label_delays: how long the button labels may lag the modes they name, candidates for the
            switching emission's fit (``HybridModel.fit(label_delay=...)``): each a number of seconds or a delay
            per kind of switch, ``((from mode, to mode, seconds), ...)`` (``BUTTON_LAGS``), each tried with each
            of ``switching_fit_steps``; with more than one candidate in all, the held-out comparison above
            decides, each candidate's posterior scored against the held-out labels taken its own delay earlier.
        baseline_label_delays: the same candidates for the baselines (SVM, RF, LR, per driver and pooled), each
            baseline trained on the labels taken each delay earlier and the one with the best cross-validated score
            (against its own labels) kept (``hybrid.study.baselines.fit_baseline_over_label_delays``): the
            baselines get the correction the switching emission gets, so neither wins by it alone.
        duration_phases: phases per mode of a second one-step model, reported beside the first as ``Hybrid phases``
            (``hybrid.core.durations``: durations with a mode and a soft minimum instead of geometric ones); 1 for
            none.
        cross_rate_hours: how much of each driver's test session (its first episodes) the cross-rate stage
            exports at 60 and 25 Hz and scores (``hybrid.study.cross_rate``) [h]; the whole session when shorter.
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
    emissions: tuple = EMISSIONS
    switching_fit_steps: tuple = (60,)
    switching_label_delays: tuple = (0.0, 0.3, BUTTON_LAGS)
    baseline_label_delays: tuple = (0.0, 0.3, BUTTON_LAGS)
    cross_rate_hours: float = 0.25
    duration_phases: int = 3

    def check(self) -> StudyScale:
        """``self`` when every size is in range; a ``ValueError`` naming the field otherwise."""
        if not (isinstance(self.n_drivers, int) and 1 <= self.n_drivers <= len(DEFAULT_POPULATION)):
            raise ValueError(f"n_drivers must be an int in [1, {len(DEFAULT_POPULATION)}], got {self.n_drivers!r}")
        if not (isinstance(self.out_of_family_drivers, int)
                and 0 <= self.out_of_family_drivers <= len(OUT_OF_FAMILY_POPULATION)):
            raise ValueError(f"out_of_family_drivers must be an int in [0, {len(OUT_OF_FAMILY_POPULATION)}], "
                             f"got {self.out_of_family_drivers!r}")
        if not self.session_hours * 3600.0 >= 2 * self.episode_seconds:
            raise ValueError("a session must hold at least two episodes (session_hours * 3600 >= 2 * "
                             f"episode_seconds), got {self.session_hours} h and {self.episode_seconds} s")
        if not (isinstance(self.emissions, tuple) and self.emissions
                and all(e in EMISSIONS for e in self.emissions) and len(set(self.emissions)) == len(self.emissions)):
            raise ValueError(f"emissions must be a non-empty tuple of distinct names from {EMISSIONS}, "
                             f"got {self.emissions!r}")
        steps = self.switching_fit_steps
        if not (isinstance(steps, tuple) and steps and all(isinstance(n, int) and n >= 0 for n in steps)
                and len(set(steps)) == len(steps)):
            raise ValueError(f"switching_fit_steps must be a non-empty tuple of distinct non-negative ints, got "
                             f"{steps!r}")
        for name in ("switching_label_delays", "baseline_label_delays"):
            delays = getattr(self, name)
            if not (isinstance(delays, tuple) and delays and len(set(delays)) == len(delays)
                    and all(isinstance(d, tuple) or (isinstance(d, int | float) and not isinstance(d, bool)
                                                     and np.isfinite(d) and d >= 0) for d in delays)):
                raise ValueError(f"{name} must be a non-empty tuple of distinct delays (seconds >= 0, or per "
                                 f"switch ((from, to, seconds), ...)), got {delays!r}")
            for d in delays:
                if isinstance(d, tuple):
                    try:
                        label_delay_frames(d, 1.0, three_mode_graph().names)
                    except ValueError as error:
                        raise ValueError(f"{name}: {error}") from None
        if not (isinstance(self.duration_phases, int) and not isinstance(self.duration_phases, bool)
                and self.duration_phases >= 1):
            raise ValueError(f"duration_phases must be an int >= 1 (1: no phase-type model), got "
                             f"{self.duration_phases!r}")
        for name in ("fit_steps", "polish_steps", "batch_size"):
            value = getattr(self, name)
            if not (isinstance(value, int) and value >= 0) or (name == "batch_size" and value < 1):
                raise ValueError(f"{name} must be a non-negative int (batch_size >= 1), got {value!r}")
        if not (isinstance(self.cross_rate_hours, int | float) and self.cross_rate_hours * 3600.0
                >= self.episode_seconds):
            raise ValueError(f"cross_rate_hours must hold at least one episode (cross_rate_hours * 3600 >= "
                             f"episode_seconds), got {self.cross_rate_hours!r} h")
        self.baselines.check()
        return self


PAPER_SCALE = StudyScale()
QUICK_SCALE = StudyScale(
    name="quick", session_hours=0.05, episode_seconds=60.0, fit_steps=20, polish_steps=0, batch_size=3,
    baselines=BaselineConfig(svm_max_frames=1500, rf_trees=40), svm_sizes=(500, 1000), global_models=False,
    switching_fit_steps=(60,), switching_label_delays=(0.0,), baseline_label_delays=(0.0,),
)

SWITCHING_VALIDATION_SHARE = 0.2
"""The share of a training session's episodes (its last) on which the switching emission's candidate fits
are compared (``fit_hybrid``)."""

EXPECTED_MINUTES = {"paper": (21.0, 31.0), "quick": (6.0, 11.0)}
"""Minutes a whole run of each scale takes on a 2-core machine, ``(quiet, busy)``: with nothing else running and
with other work sharing the cores. Measured with the three hybrid models of each driver (one-step, switching with
three candidate label delays, phase-type) and three candidate label delays per baseline: paper scale 21 min quiet
(1235 s at 606964e, whose fits are two to three times as fast as those of the 1387 s run before); busy 31 min, not
measured since: the two busy runs before (a second run beside each throughout, 2079 and 2032 s) scaled by the quiet
runs' ratio.
Quick scale (one candidate each) 6 min quiet and 11 min busy. An estimate, not a bound."""
STAGE_SHARES = {"simulate": 0.03, "behaviour": 0.002, "default drivers": 0.66, "out-of-family drivers": 0.16,
                "scores": 0.08, "operating curves": 0.007, "cross-rate": 0.043, "SVM subsampling": 0.016}
"""The share of a run's time each stage takes (measured at paper scale: 38, 3, 816, 199, 99, 8, 53 and 20 s of
1235 s, a quiet run); the progress bar and the expected duration of a resumed run weigh the stages by their share
of the sum."""


def expected_minutes(scale: StudyScale, stages=None) -> tuple[float, float] | None:
    """``(quiet, busy)`` minutes a run of ``scale`` is expected to take on a 2-core machine (``EXPECTED_MINUTES``),
    for the stages named in ``stages`` only when given (weighed by ``STAGE_SHARES``); None for a scale other than
    ``PAPER_SCALE`` or ``QUICK_SCALE``, which has no measured figure."""
    known = {PAPER_SCALE: "paper", QUICK_SCALE: "quick"}
    if scale not in known:
        return None
    quiet, busy = EXPECTED_MINUTES[known[scale]]
    share = 1.0 if stages is None else sum(STAGE_SHARES.get(s, 0.0) for s in stages) / sum(STAGE_SHARES.values())
    return quiet * share, busy * share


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


class HybridFit(NamedTuple):
    """A fitted hybrid model of the study: ``model``, the ``seconds`` its fit took (every candidate's), the Adam
    steps (``n_steps``) and label delay [s] (``label_delay``) of the fit kept and, where several were tried
    (``StudyScale.switching_fit_steps`` and ``switching_label_delays``), ``validation_scores``:
    ``{(Adam steps, label delay): balanced accuracy}`` of each candidate's filtered posterior against the labels
    of the held-out training episodes, taken the candidate's delay earlier (empty otherwise)."""

    model: HybridModel
    seconds: float
    n_steps: int
    validation_scores: dict
    label_delay: float | tuple = 0.0


def fit_hybrid(train: Dataset, scale: StudyScale, seed: int = 0, emission: str = ONE_STEP,
               duration_phases: int = 1) -> HybridFit:
    """The hybrid model with ``emission`` (and ``duration_phases`` phases per mode) fitted on ``train``'s button
    labels (the one-step emission's ``likelihood_temperature`` estimated from the training residuals by
    ``HybridModel.fit``).

    The switching emission with several candidates (each of ``scale.switching_fit_steps`` with each of
    ``scale.switching_label_delays``) fits each on all but the last ``SWITCHING_VALIDATION_SHARE`` of ``train``'s
    episodes (at least one held out) and keeps the candidate whose filtered posterior has the best balanced
    accuracy against the held-out episodes' labels taken the candidate's delay earlier (the shorter fit, then the
    delay listed first, on a tie); that model, fitted on the rest, is returned."""
    states, positions, velocities, present, labels = episode_arrays(train)
    graph = label_graph(labels)
    start = time.perf_counter()

    def fitted(candidate, episodes):
        n_steps, delay = candidate
        model = HybridModel(graph=graph, dt=train.dt, emission=emission, duration_phases=duration_phases)
        model.fit(episodes, objective="supervised", n_steps=n_steps, polish_steps=scale.polish_steps,
                  batch_size=scale.batch_size, seed=seed, label_delay=delay)
        return model

    episodes = HybridModel(graph=graph, dt=train.dt, emission=emission).episodes(
        states, positions, velocities, present, labels=labels)
    if emission == SWITCHING:
        candidates = [(n, d if isinstance(d, tuple) else float(d)) for n in sorted(scale.switching_fit_steps)
                      for d in scale.switching_label_delays]
    else:
        candidates = [(scale.fit_steps, 0.0)]
    if len(candidates) == 1:
        [(n_steps, delay)] = candidates
        return HybridFit(fitted((n_steps, delay), episodes), time.perf_counter() - start, n_steps, {}, delay)
    if labels.shape[0] < 2:
        raise ValueError(f"train holds {labels.shape[0]} episode(s); comparing the switching fit's candidates "
                         f"(Adam steps, label delay) {candidates} needs at least two (one held out)")
    n_held = max(1, round(SWITCHING_VALIDATION_SHARE * labels.shape[0]))
    fit_part = jax.tree_util.tree_map(lambda a: a[:-n_held], episodes)
    held = jax.tree_util.tree_map(lambda a: a[-n_held:], episodes)
    models, scores = {}, {}
    for candidate in candidates:
        models[candidate] = fitted(candidate, fit_part)
        lead = label_delay_frames(candidate[1], train.dt, graph.names)
        held_labels = np.asarray(advance_labels(held.labels, held.weights, lead))[:, :-1].ravel()
        predicted = np.asarray(models[candidate].posterior(held).filtered).argmax(-1).ravel()
        scores[candidate] = frame_scores(held_labels, predicted)["balanced_accuracy"]
    best = max(scores, key=lambda c: (scores[c], -candidates.index(c)))
    return HybridFit(models[best], time.perf_counter() - start, best[0], scores, best[1])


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


def check_sessions(dataset: Dataset, name: str) -> None:
    """Raise a ``ValueError`` naming ``name`` unless every driver of ``dataset`` has exactly two sessions."""
    for d in np.unique(dataset.frames["driver"]):
        sessions = np.unique(dataset.frames["session"][dataset.frames["driver"] == d])
        if sessions.size != 2:
            raise ValueError(f"{name}: driver {d} has sessions {sessions.tolist()}; the study needs exactly two "
                             "per driver (train on the first, test on the second)")
