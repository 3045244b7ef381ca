"""The study on synthetic drivers and the fit of a model to recorded data, with their tables, figures and reports.

* ``protocol``: the study's scale (``PAPER_SCALE``, ``QUICK_SCALE``), its model names, the test frames' scenario
  and lateral offset, a ``Dataset`` as batched episode arrays, the hybrid model's fit and posteriors.
* ``baselines``: the study's SVM / RF / LR (scikit-learn), cross-validated over whole training episodes.
* ``evaluation``: one population through the protocol (train on session 1, test on session 2), every model.
* ``tables``, ``table_one``: the score tables of an evaluation; the study's Table I of a dataset.
* ``run``: ``run_study``, the whole study end to end (``hybrid-intent reproduce``); ``report``: it on disk.
* ``figures``: every figure (the study's, posterior traces, the closed-loop drive).
* ``recorded_fit``, ``recorded_report``: a model fitted to recorded data, its posterior and scores, their files.

The names users reach for are importable from here (``from hybrid.study import run_study, episode_arrays``).
"""

from hybrid.study.baselines import BASELINES, BaselineConfig
from hybrid.study.evaluation import Evaluation, evaluate_population
from hybrid.study.protocol import (
    BUTTON_LAGS,
    FITTED,
    GUARD,
    HYBRID_FILTERED,
    HYBRID_SMOOTHED,
    MODELS,
    PAPER_SCALE,
    QUICK_SCALE,
    TEMPERATURES,
    HybridFit,
    StudyScale,
    episode_arrays,
    fit_hybrid,
    hybrid_probabilities,
    label_graph,
    lateral_offsets,
    scenario_of_frames,
)
from hybrid.study.report import targets_table, write_study
from hybrid.study.run import StudyResult, run_study
from hybrid.study.table_one import study_table

__all__ = [
    "BASELINES",
    "BUTTON_LAGS",
    "FITTED",
    "GUARD",
    "HYBRID_FILTERED",
    "HYBRID_SMOOTHED",
    "MODELS",
    "PAPER_SCALE",
    "QUICK_SCALE",
    "TEMPERATURES",
    "BaselineConfig",
    "Evaluation",
    "HybridFit",
    "StudyResult",
    "StudyScale",
    "episode_arrays",
    "evaluate_population",
    "fit_hybrid",
    "hybrid_probabilities",
    "label_graph",
    "lateral_offsets",
    "run_study",
    "scenario_of_frames",
    "study_table",
    "targets_table",
    "write_study",
]
