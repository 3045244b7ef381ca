"""Brier score, ECE and reliability diagrams against hand values, scikit-learn and calibrated samples."""

import numpy as np
import pytest
from sklearn.calibration import calibration_curve
from sklearn.metrics import brier_score_loss

from hybrid.metrics import brier_score, expected_calibration_error, mode_calibration_curves, reliability_diagram


def test_brier_by_hand():
    p = np.array([[0.7, 0.2, 0.1], [0.1, 0.8, 0.1]])
    # Row 1, true KEEP: 0.09 + 0.04 + 0.01; row 2, true CHANGE: 0.01 + 0.64 + 0.81.
    assert brier_score(p, [0, 2]) == pytest.approx((0.14 + 1.46) / 2)


def test_brier_binary_is_twice_scikit_learns_binary_form():
    rng = np.random.default_rng(0)
    p1 = rng.random(500)
    y = (rng.random(500) < p1).astype(int)
    score = brier_score(np.c_[1 - p1, p1], y)
    assert score == pytest.approx(2 * brier_score_loss(y, p1))
    assert score == pytest.approx(2 * np.mean((p1 - y) ** 2))


def test_brier_with_an_absent_mode():
    p = np.array([[0.5, 0.25, 0.25], [0.25, 0.5, 0.25]])
    assert brier_score(p, [0, 0]) == pytest.approx((0.25 + 0.0625 * 2 + 0.5625 + 0.25 + 0.0625) / 2)


def test_ece_of_calibrated_probabilities_is_near_zero():
    rng = np.random.default_rng(1)
    p = rng.dirichlet([1.0, 1.0, 1.0], size=200_000)
    y = (rng.random(200_000)[:, None] > np.cumsum(p, axis=1)).sum(axis=1)  # y ~ Categorical(p)
    assert expected_calibration_error(p, y) < 0.01


def test_ece_of_a_known_miscalibration():
    # 100 frames at confidence 0.9 with 60 correct (gap 0.3); 100 at 0.55 with 55 correct (gap 0).
    p = np.vstack([np.tile([0.9, 0.05, 0.05], (100, 1)), np.tile([0.55, 0.45, 0.0], (100, 1))])
    y = np.concatenate([np.r_[np.zeros(60), np.ones(40)], np.r_[np.zeros(55), np.ones(45)]]).astype(int)
    assert expected_calibration_error(p, y, n_bins=10) == pytest.approx(0.5 * 0.3)
    diagram = reliability_diagram(p, y, n_bins=10)
    assert diagram["count"].sum() == 200
    filled = diagram[diagram["count"] > 0]
    assert filled["bin_high"].tolist() == pytest.approx([0.6, 0.9])  # bins are (low, high]
    np.testing.assert_allclose(filled["confidence"], [0.55, 0.9])
    np.testing.assert_allclose(filled["accuracy"], [0.55, 0.6])
    assert diagram["accuracy"].isna().sum() == 8


def test_overconfident_classifier_has_the_gap_as_ece():
    p = np.tile([0.05, 0.9, 0.05], (1000, 1))
    y = np.ones(1000, int)
    y[:500] = 0
    assert expected_calibration_error(p, y) == pytest.approx(0.4)


def test_mode_curves_are_scikit_learns_one_vs_rest():
    rng = np.random.default_rng(2)
    p = rng.dirichlet([2.0, 1.0, 1.0], size=3000)
    y = (rng.random(3000)[:, None] > np.cumsum(p, axis=1)).sum(axis=1)
    curves = mode_calibration_curves(p, y, n_bins=5)
    for k, name in enumerate(["KEEP", "PREPARE", "CHANGE"]):
        observed, predicted = calibration_curve(y == k, p[:, k], n_bins=5)
        mode = curves[curves["mode"] == name]
        np.testing.assert_allclose(mode["observed_frequency"], observed)
        np.testing.assert_allclose(mode["predicted_probability"], predicted)
        np.testing.assert_allclose(observed, predicted, atol=0.08)  # calibrated samples lie near the diagonal


@pytest.mark.parametrize(
    ("p", "y", "match"),
    [
        (np.array([0.2, 0.8]), [0], r"probabilities must be \[N, K\]"),
        (np.array([[0.2, 0.7]]), [0], "row 0 sums to 0.9"),
        (np.array([[-0.2, 1.2]]), [0], "probabilities must lie in"),
        (np.array([[np.nan, 1.0]]), [0], "probabilities must lie in"),
        (np.array([[0.2, 0.8]]), [2], r"labels must hold modes in 0\.\.1"),
        (np.array([[0.2, 0.8]]), [0, 1], "labels must have length 1"),
    ],
)
def test_bad_input(p, y, match):
    with pytest.raises(ValueError, match=match):
        brier_score(p, y)


def test_bad_bin_count():
    with pytest.raises(ValueError, match="n_bins must be an integer >= 1"):
        expected_calibration_error(np.array([[0.5, 0.5]]), [0], n_bins=0)
