"""Calibration of probabilistic mode outputs (posteriors, softmax, Platt-scaled scores).

* Brier score: ``mean_n sum_k (p_nk - 1[y_n = k])^2``, in ``[0, 2]`` (scikit-learn's multi-class form).
* Expected calibration error (ECE): frames binned by their confidence (the largest probability) into
  ``n_bins`` equal-width bins ``((b-1)/n_bins, b/n_bins]``; ``ECE = sum_b (n_b / N) |accuracy_b - confidence_b|``,
  where accuracy_b is the fraction of frames in bin b whose most probable mode is the true one. The default is
  15 bins (Guo et al. 2017). ECE depends on the bin count and is biased upward for small bins.
* Reliability diagram: the per-bin confidence, accuracy and count behind the ECE; and one-vs-rest calibration
  curves per mode (``sklearn.calibration.calibration_curve``).
"""

from __future__ import annotations

import numpy as np
import pandas as pd
from sklearn.calibration import calibration_curve
from sklearn.metrics import brier_score_loss

from ._checks import MODE_NAMES, as_modes

DEFAULT_ECE_BINS = 15
"""Equal-width confidence bins of the ECE and the reliability diagram."""

SUM_TOLERANCE = 1e-4
"""How far a row of probabilities may sum from 1."""


def _checked(probabilities, labels) -> tuple[np.ndarray, np.ndarray]:
    try:
        p = np.asarray(probabilities, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise TypeError(f"probabilities must be an array of numbers, got {type(probabilities).__name__}") from err
    if p.ndim != 2 or p.shape[1] < 2:
        raise ValueError(f"probabilities must be [N, K] with K >= 2 modes, got shape {list(p.shape)}")
    if not np.all(np.isfinite(p)) or np.any(p < 0) or np.any(p > 1):
        i = np.argwhere(~(np.isfinite(p) & (p >= 0) & (p <= 1)))[0]
        raise ValueError(f"probabilities must lie in [0, 1], got {p[tuple(i)]} at index {tuple(int(j) for j in i)}")
    sums = p.sum(axis=1)
    if np.any(np.abs(sums - 1.0) > SUM_TOLERANCE):
        i = int(np.flatnonzero(np.abs(sums - 1.0) > SUM_TOLERANCE)[0])
        raise ValueError(f"each row of probabilities must sum to 1, row {i} sums to {sums[i]:.6g}")
    y = as_modes(labels, "labels", n_modes=p.shape[1], length=p.shape[0])
    # rows within the tolerance (float32 posteriors) are renormalised, as scikit-learn's checks are tighter
    return p / sums[:, None], y


def brier_score(probabilities, labels) -> float:
    """Multi-class Brier score, ``mean_n sum_k (p_nk - 1[y_n = k])^2`` in ``[0, 2]``.

    Args:
        probabilities: ``[N, K]`` probability of each mode per frame (rows sum to 1).
        labels: ``[N]`` true mode per frame.
    """
    p, y = _checked(probabilities, labels)
    if y.size == 0:
        return float("nan")
    return float(brier_score_loss(y, p, labels=np.arange(p.shape[1]), scale_by_half=False))


def reliability_diagram(probabilities, labels, *, n_bins: int = DEFAULT_ECE_BINS) -> pd.DataFrame:
    """Per-bin confidence and accuracy of the most probable mode (the data of a reliability diagram).

    Args:
        probabilities, labels: as in ``brier_score``.
        n_bins: number of equal-width confidence bins over ``[0, 1]``; bin b is ``((b-1)/n_bins, b/n_bins]``
            (a confidence of exactly 0 falls in the first).

    Returns:
        ``[n_bins]`` rows: ``bin_low``, ``bin_high``, ``count``, ``confidence`` (mean largest probability) and
        ``accuracy`` (fraction whose most probable mode is the true one); NaN in empty bins.
    """
    if not isinstance(n_bins, (int, np.integer)) or isinstance(n_bins, bool) or n_bins < 1:
        raise ValueError(f"n_bins must be an integer >= 1, got {n_bins!r}")
    p, y = _checked(probabilities, labels)
    confidence = p.max(axis=1)
    correct = (p.argmax(axis=1) == y).astype(np.float64)
    b = np.clip(np.ceil(confidence * n_bins).astype(np.int64) - 1, 0, n_bins - 1)
    count = np.bincount(b, minlength=n_bins)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean_confidence = np.bincount(b, weights=confidence, minlength=n_bins) / count
        accuracy = np.bincount(b, weights=correct, minlength=n_bins) / count
    edges = np.linspace(0.0, 1.0, n_bins + 1)
    return pd.DataFrame(
        {
            "bin_low": edges[:-1],
            "bin_high": edges[1:],
            "count": count,
            "confidence": mean_confidence,
            "accuracy": accuracy,
        }
    )


def expected_calibration_error(probabilities, labels, *, n_bins: int = DEFAULT_ECE_BINS) -> float:
    """ECE of the most probable mode: ``sum_b (n_b / N) |accuracy_b - confidence_b|`` over equal-width bins.

    Args:
        probabilities, labels, n_bins: as in ``reliability_diagram`` (default 15 bins).
    """
    diagram = reliability_diagram(probabilities, labels, n_bins=n_bins)
    count = diagram["count"].to_numpy()
    total = count.sum()
    if total == 0:
        return float("nan")
    filled = count > 0
    gap = np.abs(diagram["accuracy"].to_numpy()[filled] - diagram["confidence"].to_numpy()[filled])
    return float(np.sum(count[filled] * gap) / total)


def mode_calibration_curves(
    probabilities, labels, *, n_bins: int = 10, strategy: str = "uniform", mode_names=MODE_NAMES
) -> pd.DataFrame:
    """One-vs-rest calibration curve of each mode (``sklearn.calibration.calibration_curve``).

    Args:
        probabilities, labels: as in ``brier_score``; ``mode_names``: names of the ``K`` modes.
        n_bins, strategy: as in ``calibration_curve`` ("uniform" or "quantile"); empty bins are dropped.

    Returns:
        Rows ``mode`` (name), ``predicted_probability`` (mean predicted probability of the bin) and
        ``observed_frequency`` (fraction of frames of the bin in that mode); a mode that never or always
        occurs has no curve.
    """
    if strategy not in ("uniform", "quantile"):
        raise ValueError(f"strategy must be 'uniform' or 'quantile', got {strategy!r}")
    p, y = _checked(probabilities, labels)
    if len(mode_names) != p.shape[1]:
        raise ValueError(f"mode_names must name the {p.shape[1]} columns of probabilities, got {len(mode_names)}")
    parts = []
    for k, name in enumerate(mode_names):
        is_mode = y == k
        if is_mode.all() or not is_mode.any():
            continue
        observed, predicted = calibration_curve(is_mode, p[:, k], n_bins=n_bins, strategy=strategy)
        parts.append(pd.DataFrame({"mode": name, "predicted_probability": predicted, "observed_frequency": observed}))
    if not parts:
        return pd.DataFrame(columns=["mode", "predicted_probability", "observed_frequency"])
    return pd.concat(parts, ignore_index=True)
