"""Lateral offsets in KEEP vs PREPARE: the KS test against a hand-computed statistic and known distributions."""

import numpy as np
import pytest

from dynamics.controllers import CHANGE, KEEP, PREPARE
from hybrid.metrics import lateral_offset_densities, lateral_offset_ks


def _ks_distance(a, b):
    """Largest gap between the two empirical distribution functions, by hand."""
    grid = np.concatenate([a, b])
    cdf_a = np.searchsorted(np.sort(a), grid, side="right") / a.size
    cdf_b = np.searchsorted(np.sort(b), grid, side="right") / b.size
    return np.max(np.abs(cdf_a - cdf_b))


def _offsets(shift, seed=0):
    rng = np.random.default_rng(seed)
    offset = np.concatenate([rng.normal(-0.1, 0.2, 2000), rng.normal(-0.1 + shift, 0.2, 600)])
    label = np.repeat([KEEP, PREPARE], [2000, 600])
    return offset, label


def test_shifted_normals_are_rejected():
    offset, label = _offsets(shift=0.3)
    result = lateral_offset_ks(offset, label)
    assert result.pvalue < 1e-6
    assert result.statistic == pytest.approx(_ks_distance(offset[:2000], offset[2000:]))
    assert (result.n_first, result.n_second) == (2000, 600)
    assert result.median_second - result.median_first == pytest.approx(0.3, abs=0.05)


def test_identical_distributions_are_not_rejected():
    offset, label = _offsets(shift=0.0, seed=4)
    assert lateral_offset_ks(offset, label).pvalue > 0.05


def test_where_nan_and_other_modes_select_the_samples():
    offset, label = _offsets(shift=0.3)
    label = label.copy()
    label[:100] = CHANGE
    offset = offset.copy()
    offset[100:150] = np.nan
    right_lane = np.ones(offset.size, bool)
    right_lane[-100:] = False
    result = lateral_offset_ks(offset, label, where=right_lane)
    assert (result.n_first, result.n_second) == (1850, 500)
    a, b = offset[150:2000], offset[2000:-100]
    assert result.statistic == pytest.approx(_ks_distance(a, b))


def test_densities_integrate_to_one():
    offset, label = _offsets(shift=0.3)
    table = lateral_offset_densities(offset, label)
    widths = table["bin_high"] - table["bin_low"]
    assert float((table["KEEP"] * widths).sum()) == pytest.approx(1.0)
    assert float((table["PREPARE"] * widths).sum()) == pytest.approx(1.0)
    assert table["CHANGE"].isna().all()
    # PREPARE sits further left (toward the next lane) than KEEP.
    centres = 0.5 * (table["bin_low"] + table["bin_high"])
    assert float((centres * table["PREPARE"] * widths).sum()) > float((centres * table["KEEP"] * widths).sum())


def test_bad_input():
    offset, label = _offsets(shift=0.3)
    with pytest.raises(ValueError, match="offset needs frames of both modes 0 and 2"):
        lateral_offset_ks(offset, label, second=CHANGE)
    with pytest.raises(ValueError, match="label must have length 2600"):
        lateral_offset_ks(offset, label[:-1])
    with pytest.raises(ValueError, match="where must be a bool array"):
        lateral_offset_ks(offset, label, where=np.ones(offset.size))
    with pytest.raises(ValueError, match="offset must be finite or NaN"):
        lateral_offset_ks(np.r_[offset[:-1], np.inf], label)
