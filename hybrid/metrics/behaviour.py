"""Driver behaviour in the labelled modes: where drivers sit in their lane while keeping it and while preparing.

The study justifies splitting lane keeping into KEEP and PREPARE by the lateral offset from the lane centre:
drivers keep near the centre (edging away from traffic) in KEEP and drift toward the next lane in PREPARE, and a
two-sample Kolmogorov-Smirnov test rejects equal distributions (p << 0.01). The study uses the right lane's
frames; select them (or mirror the left lane's offsets) with ``where``.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import pandas as pd
from scipy.stats import ks_2samp

from ._checks import KEEP, MODE_NAMES, PREPARE, as_modes, as_vector


class KSResult(NamedTuple):
    """Two-sample Kolmogorov-Smirnov test of the offsets in two modes.

    Attributes:
        statistic: the KS distance between the empirical distributions.
        pvalue: p-value of equal distributions (scipy's two-sided test).
        n_first, n_second: frames in each sample.
        median_first, median_second: median offset in each sample [m].
    """

    statistic: float
    pvalue: float
    n_first: int
    n_second: int
    median_first: float
    median_second: float


def _samples(offset, label, where, n_modes) -> tuple[np.ndarray, np.ndarray]:
    offset = as_vector(offset, "offset", allow_nan=True)
    label = as_modes(label, "label", n_modes=n_modes, length=offset.shape[0], allow_unknown=True)
    keep = ~np.isnan(offset)
    if where is not None:
        mask = np.asarray(where)
        if mask.dtype != np.bool_ or mask.shape != offset.shape:
            raise ValueError(
                f"where must be a bool array of shape {list(offset.shape)}, got {mask.dtype} {list(mask.shape)}"
            )
        keep &= mask
    return offset[keep], label[keep]


def lateral_offset_ks(offset, label, *, first: int = KEEP, second: int = PREPARE, where=None, n_modes: int = 3):
    """KS test of whether the lateral offsets in modes ``first`` and ``second`` share one distribution.

    Args:
        offset: ``[N]`` lateral offset from the lane centre per frame [m] (NaN frames are skipped).
        label: ``[N]`` mode label per frame (-1: unknown).
        first, second: the two modes compared (default KEEP against PREPARE).
        where: optional ``[N]`` bool, the frames to use (e.g. the right lane only).

    Returns:
        ``KSResult``; a ``ValueError`` if either mode has no frames.
    """
    offset, label = _samples(offset, label, where, n_modes)
    a, b = offset[label == first], offset[label == second]
    if a.size == 0 or b.size == 0:
        raise ValueError(f"offset needs frames of both modes {first} and {second}; got {a.size} and {b.size}")
    result = ks_2samp(a, b)
    return KSResult(
        float(result.statistic),
        float(result.pvalue),
        int(a.size),
        int(b.size),
        float(np.median(a)),
        float(np.median(b)),
    )


def lateral_offset_densities(offset, label, *, bins=None, where=None, mode_names=MODE_NAMES) -> pd.DataFrame:
    """Empirical densities of the lateral offset in each mode (the study's figure of KEEP vs PREPARE).

    Args:
        offset, label, where: as in ``lateral_offset_ks``.
        bins: histogram edges [m]; default 41 equal bins over the range of the offsets.
        mode_names: names of the modes.

    Returns:
        Rows per bin: ``bin_low``, ``bin_high`` [m], and a density column [1/m] per mode name (NaN for a mode
        without frames).
    """
    offset, label = _samples(offset, label, where, len(mode_names))
    if offset.size == 0:
        raise ValueError("offset has no finite values to bin")
    edges = np.histogram_bin_edges(offset, bins=41) if bins is None else as_vector(bins, "bins")
    if edges.shape[0] < 2 or np.any(np.diff(edges) <= 0):
        raise ValueError(f"bins must be >= 2 strictly increasing edges [m], got {edges.tolist()}")
    table = {"bin_low": edges[:-1], "bin_high": edges[1:]}
    for k, name in enumerate(mode_names):
        values = offset[label == k]
        if values.size:
            table[name] = np.histogram(values, bins=edges, density=True)[0]
        else:
            table[name] = np.full(edges.shape[0] - 1, np.nan)
    return pd.DataFrame(table)
