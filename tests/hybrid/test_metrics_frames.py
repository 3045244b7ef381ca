"""Per-frame scores against hand-computed values and scikit-learn's own metrics."""

import numpy as np
import pytest
from sklearn.metrics import accuracy_score, balanced_accuracy_score, confusion_matrix, f1_score

from dynamics.controllers import CHANGE, KEEP, PREPARE
from hybrid.metrics import confusion_table, frame_report, frame_scores, scenario_accuracy_table

Y_TRUE = np.array([KEEP, KEEP, KEEP, KEEP, PREPARE, PREPARE, CHANGE, CHANGE])
Y_PRED = np.array([KEEP, KEEP, KEEP, PREPARE, PREPARE, KEEP, CHANGE, KEEP])


def _recall_mean(y_true, y_pred):
    """Balanced accuracy by hand: mean recall of the modes present in y_true."""
    return np.mean([np.mean(y_pred[y_true == k] == k) for k in np.unique(y_true)])


def test_hand_computed_scores():
    scores = frame_scores(Y_TRUE, Y_PRED)
    assert scores["n_frames"] == 8
    assert scores["accuracy"] == pytest.approx(5 / 8)
    assert scores["balanced_accuracy"] == pytest.approx((3 / 4 + 1 / 2 + 1 / 2) / 3)
    # F1: KEEP precision 3/5 recall 3/4; PREPARE 1/2, 1/2; CHANGE 1, 1/2.
    f1_keep = 2 * 0.6 * 0.75 / (0.6 + 0.75)
    assert scores["macro_f1"] == pytest.approx((f1_keep + 0.5 + 2 / 3) / 3)


def test_row_normalised_confusion_by_hand():
    table = confusion_table(Y_TRUE, Y_PRED)
    expected = [[0.75, 0.25, 0.0], [0.5, 0.5, 0.0], [0.5, 0.0, 0.5]]
    np.testing.assert_allclose(table.to_numpy(), expected)
    assert list(table.index) == ["KEEP", "PREPARE", "CHANGE"]
    assert list(table.columns) == ["KEEP", "PREPARE", "CHANGE"]
    counts = confusion_table(Y_TRUE, Y_PRED, normalize=None)
    assert counts.to_numpy().sum() == 8 and counts.loc["KEEP", "PREPARE"] == 1


def test_agrees_with_scikit_learn_on_random_frames():
    rng = np.random.default_rng(0)
    y_true = rng.choice(3, size=5000, p=[0.8, 0.12, 0.08])
    y_pred = np.where(rng.random(5000) < 0.7, y_true, rng.integers(0, 3, 5000))
    scores = frame_scores(y_true, y_pred)
    assert scores["accuracy"] == pytest.approx(accuracy_score(y_true, y_pred))
    assert scores["balanced_accuracy"] == pytest.approx(balanced_accuracy_score(y_true, y_pred))
    assert scores["macro_f1"] == pytest.approx(f1_score(y_true, y_pred, average="macro"))
    np.testing.assert_allclose(
        confusion_table(y_true, y_pred).to_numpy(), confusion_matrix(y_true, y_pred, normalize="true")
    )


def test_report_by_scenario_and_driver_matches_masked_hand_scores():
    rng = np.random.default_rng(1)
    n = 3000
    y_true = rng.choice(3, size=n, p=[0.7, 0.2, 0.1])
    y_pred = np.where(rng.random(n) < 0.6, y_true, rng.integers(0, 3, n))
    scenario = rng.integers(1, 4, n)
    driver = rng.choice(np.array(["ann", "bo", "cy"]), n)
    report = frame_report(y_true, y_pred, scenario=scenario, driver=driver)
    assert list(report["grouping"]) == ["overall"] + ["scenario"] * 3 + ["driver"] * 3
    assert list(report["group"][1:4]) == [1, 2, 3] and list(report["group"][4:]) == ["ann", "bo", "cy"]
    for _, row in report.iterrows():
        if row["grouping"] == "overall":
            mask = np.ones(n, bool)
        else:
            mask = (scenario if row["grouping"] == "scenario" else driver) == row["group"]
        assert row["n_frames"] == mask.sum()
        assert row["accuracy"] == pytest.approx(np.mean(y_true[mask] == y_pred[mask]))
        assert row["balanced_accuracy"] == pytest.approx(_recall_mean(y_true[mask], y_pred[mask]))


def test_unknown_true_modes_are_left_out():
    y_true = np.append(Y_TRUE, [-1, -1])
    y_pred = np.append(Y_PRED, [CHANGE, CHANGE])
    assert frame_scores(y_true, y_pred) == frame_scores(Y_TRUE, Y_PRED)
    report = frame_report(y_true, y_pred, scenario=np.array([1] * 5 + [2] * 5))
    assert report["n_frames"].tolist() == [8, 5, 3]


def test_group_without_some_mode_is_scored_on_the_modes_it_has():
    report = frame_report(Y_TRUE, Y_PRED, scenario=np.array([1, 1, 1, 1, 2, 2, 2, 2]))
    scen1 = report[(report["grouping"] == "scenario") & (report["group"] == 1)].iloc[0]
    # Only KEEP is true in scenario 1: balanced accuracy is its recall.
    assert scen1["balanced_accuracy"] == pytest.approx(0.75)
    assert scen1["accuracy"] == pytest.approx(0.75)


def test_scenario_accuracy_table_in_percent():
    scenario = np.array([1, 1, 1, 1, 2, 2, 3, 3])
    table = scenario_accuracy_table(Y_TRUE, {"perfect": Y_TRUE, "model": Y_PRED}, scenario)
    assert list(table.columns) == ["Overall", "Scen. 1", "Scen. 2", "Scen. 3"]
    np.testing.assert_allclose(table.loc["perfect"].to_numpy(), 100.0)
    np.testing.assert_allclose(table.loc["model"].to_numpy(), [62.5, 75.0, 50.0, 50.0])


@pytest.mark.parametrize(
    ("y_true", "y_pred", "match"),
    [
        (Y_TRUE, Y_PRED[:-1], "y_pred must have length 8"),
        (Y_TRUE, np.append(Y_PRED[:-1], 3), r"y_pred must hold modes in 0\.\.2, got 3 at index 7"),
        (Y_TRUE, np.append(Y_PRED[:-1], -1), r"y_pred must hold modes in 0\.\.2"),
        (Y_TRUE + 0.5, Y_PRED, "y_true must hold integer modes"),
        (Y_TRUE[None], Y_PRED, "y_true must be a 1-D array"),
    ],
)
def test_bad_input_names_the_argument(y_true, y_pred, match):
    with pytest.raises(ValueError, match=match):
        frame_scores(y_true, y_pred)


def test_bad_grouping_and_normalisation():
    with pytest.raises(ValueError, match="scenario must be a 1-D array of length 8"):
        frame_report(Y_TRUE, Y_PRED, scenario=np.ones(7))
    with pytest.raises(ValueError, match="normalize must be"):
        confusion_table(Y_TRUE, Y_PRED, normalize="rows")
