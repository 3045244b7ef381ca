"""Per-frame scores of a mode classifier: accuracy, balanced accuracy, macro-F1, confusion matrices, by group.

Lane keeping dominates the frames, so plain accuracy flatters a classifier that always says KEEP; balanced
accuracy (the mean per-mode recall) and macro-F1 do not. The study reports accuracy overall and by *scenario*,
the number of vehicles within 50 m of the ego car (1, 2 or 3); callers pass that number per frame. Frames whose
true mode is unknown (-1, the datasets' convention) are left out of every score.
"""

from __future__ import annotations

import warnings

import numpy as np
import pandas as pd
from sklearn.metrics import accuracy_score, balanced_accuracy_score, confusion_matrix, f1_score

from ._checks import MODE_NAMES, UNKNOWN, as_ids, as_modes

SCORE_COLUMNS = ("n_frames", "accuracy", "balanced_accuracy", "macro_f1")


def _checked(y_true, y_pred, mode_names) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    n_modes = len(mode_names)
    y_true = as_modes(y_true, "y_true", n_modes=n_modes, allow_unknown=True)
    y_pred = as_modes(y_pred, "y_pred", n_modes=n_modes, length=y_true.shape[0])
    known = y_true != UNKNOWN
    return y_true, y_pred, known


def _scores(y_true: np.ndarray, y_pred: np.ndarray) -> dict:
    if y_true.size == 0:
        return {"n_frames": 0, "accuracy": np.nan, "balanced_accuracy": np.nan, "macro_f1": np.nan}
    with warnings.catch_warnings():
        # A group without some mode (a scenario with no lane change) is normal here, not worth a warning.
        warnings.filterwarnings("ignore", message="y_pred contains classes not in y_true")
        warnings.filterwarnings("ignore", message="A single label was found")
        return {
            "n_frames": int(y_true.size),
            "accuracy": float(accuracy_score(y_true, y_pred)),
            "balanced_accuracy": float(balanced_accuracy_score(y_true, y_pred)),
            "macro_f1": float(f1_score(y_true, y_pred, average="macro", zero_division=0)),
        }


def frame_scores(y_true, y_pred, *, mode_names=MODE_NAMES) -> dict:
    """Accuracy, balanced accuracy and macro-F1 over frames.

    Args:
        y_true: ``[N]`` true mode (or label) per frame, ints; -1 marks an unknown mode (frame left out).
        y_pred: ``[N]`` predicted mode per frame.
        mode_names: names of the modes ``0..K-1`` (default KEEP, PREPARE, CHANGE).

    Returns:
        ``{"n_frames", "accuracy", "balanced_accuracy", "macro_f1"}``. Balanced accuracy averages the recall of
        the modes present in ``y_true``; macro-F1 averages the F1 of the modes present in either array (an F1
        without predictions or without true frames counts as 0), both as scikit-learn defines them.
    """
    y_true, y_pred, known = _checked(y_true, y_pred, mode_names)
    return _scores(y_true[known], y_pred[known])


def confusion_table(y_true, y_pred, *, normalize: str | None = "true", mode_names=MODE_NAMES) -> pd.DataFrame:
    """Confusion matrix over all modes, rows the true mode, columns the predicted one.

    Args:
        y_true, y_pred, mode_names: as in ``frame_scores``.
        normalize: ``"true"`` (rows sum to 1: per-mode recall on the diagonal), ``"pred"``, ``"all"`` or None
            (counts), as in ``sklearn.metrics.confusion_matrix``. A mode without true frames gets a row of zeros.

    Returns:
        ``[K, K]`` DataFrame indexed ``true`` by mode name, columns ``predicted`` by mode name.
    """
    if normalize not in ("true", "pred", "all", None):
        raise ValueError(f"normalize must be 'true', 'pred', 'all' or None, got {normalize!r}")
    y_true, y_pred, known = _checked(y_true, y_pred, mode_names)
    matrix = confusion_matrix(y_true[known], y_pred[known], labels=np.arange(len(mode_names)), normalize=normalize)
    return pd.DataFrame(
        matrix,
        index=pd.Index(list(mode_names), name="true"),
        columns=pd.Index(list(mode_names), name="predicted"),
    )


def _group_rows(grouping: str, groups: np.ndarray, y_true, y_pred) -> list[dict]:
    codes, ids = pd.factorize(groups, sort=True)
    order = np.argsort(codes, kind="stable")
    bounds = np.searchsorted(codes[order], np.arange(len(ids) + 1))
    rows = []
    for g, group in enumerate(ids):
        members = order[bounds[g] : bounds[g + 1]]
        rows.append({"grouping": grouping, "group": group, **_scores(y_true[members], y_pred[members])})
    return rows


def frame_report(y_true, y_pred, *, scenario=None, driver=None, mode_names=MODE_NAMES) -> pd.DataFrame:
    """Tidy table of per-frame scores overall, by scenario and by driver.

    Args:
        y_true, y_pred, mode_names: as in ``frame_scores``.
        scenario: optional ``[N]`` scenario per frame (the study's: vehicles within 50 m, 1, 2 or 3).
        driver: optional ``[N]`` driver id per frame.

    Returns:
        One row per group, columns ``grouping`` ("overall", "scenario" or "driver"), ``group`` (the scenario or
        driver; "all" for the overall row), ``n_frames``, ``accuracy``, ``balanced_accuracy``, ``macro_f1``.
        Groups come in sorted order; frames with an unknown true mode are left out.
    """
    y_true, y_pred, known = _checked(y_true, y_pred, mode_names)
    n = y_true.shape[0]
    extra = {}
    if scenario is not None:
        extra["scenario"] = as_ids(scenario, "scenario", n)[known]
    if driver is not None:
        extra["driver"] = as_ids(driver, "driver", n)[known]
    y_true, y_pred = y_true[known], y_pred[known]
    rows = [{"grouping": "overall", "group": "all", **_scores(y_true, y_pred)}]
    for grouping, groups in extra.items():
        rows.extend(_group_rows(grouping, groups, y_true, y_pred))
    return pd.DataFrame(rows, columns=["grouping", "group", *SCORE_COLUMNS])


def scenario_accuracy_table(y_true, predictions: dict, scenario, *, mode_names=MODE_NAMES) -> pd.DataFrame:
    """The study's accuracy table: one row per method, accuracy [%] overall and per scenario.

    Args:
        y_true: ``[N]`` true modes; ``scenario``: ``[N]`` vehicles within 50 m per frame.
        predictions: ``{method name: [N] predicted modes}``.

    Returns:
        DataFrame indexed by method, columns ``Overall`` and ``Scen. i`` for each scenario value, in percent.
    """
    if not isinstance(predictions, dict) or not predictions:
        raise ValueError("predictions must be a non-empty dict {method name: [N] predicted modes}")
    table = {}
    for method, y_pred in predictions.items():
        report = frame_report(y_true, y_pred, scenario=scenario, mode_names=mode_names)
        row = {"Overall": 100.0 * report["accuracy"].iloc[0]}
        for _, r in report[report["grouping"] == "scenario"].iterrows():
            row[f"Scen. {r['group']}"] = 100.0 * r["accuracy"]
        table[method] = row
    return pd.DataFrame.from_dict(table, orient="index").rename_axis("method")
