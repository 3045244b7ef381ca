"""The study's pipeline: baselines, per-frame helpers, the targets table and ``hybrid-intent reproduce --quick``."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
from sklearn.metrics import accuracy_score

from hybrid.data.dataset import Dataset
from hybrid.study.baselines import (
    BASELINES,
    LOGISTIC_REGRESSION,
    RANDOM_FOREST,
    SVM,
    BaselineConfig,
    fit_baseline,
    fit_baseline_over_label_delays,
    svm_subsample_cost,
    training_stride,
)
from hybrid.study.protocol import (
    HYBRID_FILTERED,
    HYBRID_PHASES_FILTERED,
    HYBRID_PHASES_SMOOTHED,
    HYBRID_SMOOTHED,
    HYBRID_SSM_FILTERED,
    HYBRID_SSM_SMOOTHED,
    lateral_offsets,
    scenario_of_frames,
)
from hybrid.study.report import FIGURES, TABLES, targets_table


def _blobs(n_episodes=12, frames=60, seed=0):
    """Three Gaussian classes in 4-D, whole episodes of one class each plus a few frames of another."""
    rng = np.random.default_rng(seed)
    centres = np.array([[0, 0, 0, 0], [3, 0, 0, 0], [0, 3, 0, 0]], float)
    labels = np.repeat(np.arange(n_episodes) % 3, frames)
    labels[::7] = (labels[::7] + 1) % 3
    z = centres[labels] + rng.normal(size=(labels.size, 4))
    return z, labels, np.repeat(np.arange(n_episodes), frames)


@pytest.mark.parametrize("name", BASELINES)
def test_baselines_learn_separable_classes(name):
    z, y, g = _blobs()
    zt, yt, _ = _blobs(seed=1)
    config = BaselineConfig(stride=2, svm_max_frames=200, rf_trees=20, n_jobs=1)
    fitted = fit_baseline(name, z, y, g, config)
    assert fitted.name == name
    assert fitted.n_train_frames == len(np.arange(0, len(z), fitted.stride))
    assert accuracy_score(yt, fitted.estimator.predict(zt)) > 0.85
    p = fitted.estimator.predict_proba(zt)
    np.testing.assert_allclose(p.sum(axis=1), 1.0, atol=1e-9)
    grid_key = next(iter(fitted.best_params))
    assert grid_key in ("logisticregression__C", "min_samples_leaf", "svc__C", "svc__gamma")


def test_logistic_baseline_equals_scikit_learn_at_the_chosen_c():
    from sklearn.linear_model import LogisticRegression
    from sklearn.preprocessing import StandardScaler

    z, y, g = _blobs()
    config = BaselineConfig(stride=1, lr_c=(0.5,), n_jobs=1)
    fitted = fit_baseline(LOGISTIC_REGRESSION, z, y, g, config)
    scaler = StandardScaler().fit(z)
    reference = LogisticRegression(C=0.5, max_iter=1000).fit(scaler.transform(z), y)
    np.testing.assert_allclose(fitted.estimator.predict_proba(z), reference.predict_proba(scaler.transform(z)),
                               atol=1e-6)


def test_the_baseline_keeps_the_label_delay_with_the_best_cross_validated_score():
    """Each delay's fit equals ``fit_baseline`` on labels shifted by hand within each episode; the best
    cross-validated score is kept, and a lag put into the labels is found."""
    z, modes, g = _blobs(seed=2)
    labels = modes.copy()
    for e in np.unique(g):  # labels that lag the classes by 4 frames (0.4 s at 10 Hz)
        rows = np.flatnonzero(g == e)
        labels[rows] = np.concatenate([modes[rows[:1]].repeat(4), modes[rows[:-4]]])
    config = BaselineConfig(stride=1, lr_c=(1.0,), n_jobs=1)
    fitted = fit_baseline_over_label_delays(LOGISTIC_REGRESSION, z, labels, g, 0.1, (0.0, 0.2, 0.4), config)
    scores = {}
    for delay in (0.0, 0.2, 0.4):
        shift = round(delay / 0.1)
        by_hand = labels.copy()
        for e in np.unique(g):
            rows = np.flatnonzero(g == e)
            by_hand[rows] = np.concatenate([labels[rows[shift:]], labels[rows[-1:]].repeat(shift)])
        scores[delay] = fit_baseline(LOGISTIC_REGRESSION, z, by_hand, g, config).cv_score
    assert fitted.label_delay_scores == pytest.approx(scores, abs=1e-12)
    assert fitted.label_delay == 0.4 == max(scores, key=scores.get)
    assert fitted.cv_score == scores[0.4]
    per_switch = tuple((a, b, 0.4) for a in ("KEEP", "PREPARE", "CHANGE") for b in ("KEEP", "PREPARE", "CHANGE")
                       if a != b)  # every switch 0.4 s: the same labels as 0.4, listed after it, so not kept
    both = fit_baseline_over_label_delays(LOGISTIC_REGRESSION, z, labels, g, 0.1, (0.4, per_switch), config)
    assert both.label_delay_scores == pytest.approx({0.4: scores[0.4], per_switch: scores[0.4]}, abs=1e-12)
    assert both.label_delay == 0.4
    single = fit_baseline_over_label_delays(LOGISTIC_REGRESSION, z, labels, g, 0.1, (0.0,), config)
    assert single.label_delay == 0.0 and single.label_delay_scores is None
    with pytest.raises(ValueError, match="label_delays must list at least one delay"):
        fit_baseline_over_label_delays(LOGISTIC_REGRESSION, z, labels, g, 0.1, ())


def test_strides_cap_the_training_frames():
    config = BaselineConfig(stride=6, svm_max_frames=4000, rf_max_frames=20_000, lr_max_frames=50_000)
    assert training_stride(RANDOM_FOREST, 216_000, config) == 11
    assert training_stride(LOGISTIC_REGRESSION, 216_000, config) == 6
    assert training_stride(LOGISTIC_REGRESSION, 1_080_000, config) == 22
    assert training_stride(SVM, 216_000, config) == 54
    assert len(range(0, 216_000, 54)) <= 4000
    assert training_stride(SVM, 1000, config) == 6


def test_baseline_input_errors_name_the_argument():
    z, y, g = _blobs()
    with pytest.raises(ValueError, match="name must be one of"):
        fit_baseline("kNN", z, y, g)
    bad = z.copy()
    bad[5, 2] = np.nan
    with pytest.raises(ValueError, match="row 5, column 2"):
        fit_baseline(LOGISTIC_REGRESSION, bad, y, g)
    with pytest.raises(ValueError, match="labels must have shape"):
        fit_baseline(LOGISTIC_REGRESSION, z, y[:-1], g)
    with pytest.raises(ValueError, match="single class"):
        fit_baseline(LOGISTIC_REGRESSION, z, np.zeros_like(y), g)
    with pytest.raises(ValueError, match="two episodes"):
        fit_baseline(LOGISTIC_REGRESSION, z, y, np.zeros_like(g))
    with pytest.raises(ValueError, match="cv_folds"):
        fit_baseline(LOGISTIC_REGRESSION, z, y, g, BaselineConfig(cv_folds=1))


def test_svm_subsample_cost_rows():
    z, y, _ = _blobs()
    rows = svm_subsample_cost(z, y, z, y, sizes=(60, 120, 10_000))
    assert [r["n_train_frames"] for r in rows] == [60, 120]
    assert all(r["fit_seconds"] >= 0 and r["n_support"] > 0 and 0 <= r["accuracy"] <= 1 for r in rows)


def _one_frame_dataset(ego_y, neighbours):
    """A dataset of len(ego_y) frames of one episode, ego at x = 0, with neighbour tracks ``[(x, y) or None]``."""
    n = len(ego_y)
    m = len(neighbours[0])
    frames = {
        "episode": np.zeros(n, np.int64), "frame": np.arange(n), "time": np.arange(n) / 60.0,
        "ego_px": np.zeros(n), "ego_py": np.asarray(ego_y, float), "ego_psi": np.zeros(n), "ego_vx": np.full(n, 20.0),
        "ego_vy": np.zeros(n), "mode": np.zeros(n, np.int64), "label": np.zeros(n, np.int64),
        "driver": np.zeros(n, np.int64), "session": np.zeros(n, np.int64),
    }
    for i in range(m):
        tracked = np.array([row[i] is not None for row in neighbours])
        xy = np.array([row[i] if row[i] is not None else (0.0, 0.0) for row in neighbours], float)
        frames[f"nb{i}_present"] = tracked
        frames[f"nb{i}_tracked"] = tracked
        for q, col in (("x", 0), ("y", 1)):
            frames[f"nb{i}_{q}"] = xy[:, col]
            frames[f"nb{i}_track_{q}"] = xy[:, col]
        for q in ("vx", "vy"):
            frames[f"nb{i}_{q}"] = np.zeros(n)
            frames[f"nb{i}_track_{q}"] = np.zeros(n)
    episodes = {"episode": [0], "driver": [0], "session": [0], "n_frames": [n]}
    return Dataset(frames, episodes, {"dt": 1 / 60, "n_neighbours": m})


def test_scenario_counts_tracked_vehicles_within_50_m():
    data = _one_frame_dataset(
        [1.85, 1.85, 5.55],
        [[(30.0, 1.85), (-49.0, 5.55), None], [(51.0, 1.85), (0.0, 5.55), (40.0, 30.0)], [None, None, None]],
    )
    # frame 1: 51 m is out; (40, 28.15) is sqrt(40^2 + 28.15^2) = 48.9 m, in
    np.testing.assert_array_equal(scenario_of_frames(data), [2, 2, 0])


def test_lateral_offset_from_the_lane_centre():
    data = _one_frame_dataset([1.85, 2.35, 5.0, 7.4], [[None]] * 4)
    np.testing.assert_allclose(lateral_offsets(data), [0.0, 0.5, 5.0 - 5.55, 7.4 - 5.55], atol=1e-6)


def test_targets_table_flags_each_target():
    models = ["SVM", "RF", "LR", HYBRID_FILTERED, HYBRID_SMOOTHED]
    headline = pd.DataFrame({
        "model": models,
        "accuracy_vs_label": [0.90, 0.95, 0.84, 0.96, 0.97],
        "balanced_accuracy_vs_label": [0.80, 0.85, 0.70, 0.89, 0.87],
        "balanced_accuracy_vs_mode": [0.80, 0.84, 0.70, 0.86, 0.88],
        "detection_rate": [1.0] * 5, "mean_anticipation_s": [2.0] * 4 + [1.0],
        "false_alarms_per_10_min": [0.5] * 3 + [2.0, 0.5], "ece_vs_mode": [0.01] * 3 + [0.015, 0.2],
    })
    t = targets_table(headline)
    regime = t[t["target"].str.startswith("baseline accuracy")].set_index("model")
    assert regime["met"].to_dict() == {"SVM": True, "RF": False, "LR": False}
    np.testing.assert_allclose(regime.loc["RF", "by"], 0.03)
    margin = t[t["target"].str.contains("over the best baseline")]
    vs_label = margin[margin["target"].str.contains("vs labels")].set_index("model")
    np.testing.assert_allclose(vs_label["value"], [0.04, 0.02])
    assert vs_label["met"].tolist() == [True, False]
    vs_mode = margin[margin["target"].str.contains("vs modes")].set_index("model")
    assert vs_mode["met"].tolist() == [False, True]
    rest = t[t["model"].eq(HYBRID_FILTERED) & ~t["target"].str.contains("best baseline")].set_index("target")
    assert rest["met"].tolist() == [True, True, False, True]
    assert rest.loc["ECE (vs true modes)", "goal"] == "<= 0.02"  # the switching-state-space issue's bound
    worse = targets_table(headline.assign(ece_vs_mode=[0.01] * 3 + [0.025, 0.2]))
    assert not worse.set_index(["target", "model"]).loc[("ECE (vs true modes)", HYBRID_FILTERED), "met"]


@pytest.mark.slow
def test_reproduce_quick_writes_every_file(tmp_path):
    from hybrid.cli import main

    out = tmp_path / "results"
    assert main(["reproduce", "--quick", "--out", str(out), "--no-progress"]) == 0
    for name in TABLES:
        for suffix in (".csv", ".md"):
            path = out / "tables" / f"{name}{suffix}"
            assert path.is_file() and path.stat().st_size > 0, path
    for name in FIGURES:
        path = out / "figures" / f"{name}.png"
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", path
    summary = json.loads((out / "results.json").read_text())
    models = {row["model"] for row in summary["headline"]}
    assert {"SVM", "RF", "LR", HYBRID_FILTERED, HYBRID_SMOOTHED} <= models
    for row in summary["headline"]:
        assert 0.0 <= row["accuracy_vs_label"] <= 1.0
    report = (out / "report.md").read_text()
    for name in FIGURES:
        assert f"figures/{name}.png" in report
    table_one = pd.read_csv(out / "tables" / "table_one.csv")
    assert set(table_one["metric"]) == {"T_P", "dT_P", "dT_LC", "TTC_P", "TTC_LC", "THW_P", "THW_LC"}
    assert not list(out.rglob(".tmp-*"))
    # The tempering table: both hybrid posteriors at every temperature; at the fitted ones they are the headline's.
    from hybrid.study.protocol import QUICK_SCALE, TEMPERATURES

    tempering = pd.read_csv(out / "tables" / "tempering.csv")
    fixed = tempering[~tempering["fitted"]]
    assert sorted(zip(fixed["model"], fixed["temperature"], strict=True)) == sorted(
        (m, t) for m in (HYBRID_FILTERED, HYBRID_SMOOTHED) for t in TEMPERATURES)
    fits = pd.read_csv(out / "tables" / "fits.csv")
    per_driver = fits.loc[fits["model"] == "Hybrid", "likelihood_temperature"]
    assert len(per_driver) == QUICK_SCALE.n_drivers and (per_driver >= 1.0).all()
    fitted = tempering[tempering["fitted"]]
    assert list(fitted["model"]) == [HYBRID_FILTERED, HYBRID_SMOOTHED]
    assert fitted["temperature"].to_numpy() == pytest.approx([per_driver.mean()] * 2)
    headline = pd.DataFrame(summary["headline"]).set_index("model")
    fitted = fitted.set_index("model")
    for model in (HYBRID_FILTERED, HYBRID_SMOOTHED):
        for column in ("balanced_accuracy_vs_label", "balanced_accuracy_vs_mode", "ece_vs_mode",
                       "false_alarms_per_10_min"):
            assert fitted.loc[model, column] == pytest.approx(headline.loc[model, column], rel=1e-9), column
    assert (tempering["false_alarms_after_change_per_10_min"] <= tempering["false_alarms_per_10_min"] + 1e-12).all()
    assert "likelihood temperatures" in report
    # The operating curves of every model over all test frames, and their summary numbers read off them.
    from hybrid.metrics import anticipation_at_false_alarm_rate, false_alarms_at_detection_rate

    curves = pd.read_csv(out / "tables" / "operating_curves.csv")
    points = pd.read_csv(out / "tables" / "operating_points.csv").set_index("model")
    assert points.index.tolist() == ["SVM", "RF", "LR", "Guard", HYBRID_FILTERED, HYBRID_SMOOTHED,
                                     HYBRID_SSM_FILTERED, HYBRID_SSM_SMOOTHED, HYBRID_PHASES_FILTERED,
                                     HYBRID_PHASES_SMOOTHED]
    assert curves["model"].unique().tolist() == points.index.tolist()
    for model, curve in curves.groupby("model"):
        assert curve["threshold"].is_monotonic_increasing and len(curve) > 10
        np.testing.assert_allclose(
            points.loc[model, ["anticipation_at_1_false_alarm_per_10_min_s",
                               "false_alarms_per_10_min_at_95pct_detection"]].to_numpy(float),
            [anticipation_at_false_alarm_rate(curve, 1.0), false_alarms_at_detection_rate(curve, 0.95)],
            rtol=1e-12, equal_nan=True)
        assert points.loc[model, "default_detection_rate"] == pytest.approx(headline.loc[model, "detection_rate"])
        assert points.loc[model, "default_false_alarms_per_10_min"] == pytest.approx(
            headline.loc[model, "false_alarms_per_10_min"])
    assert {row["model"] for row in summary["operating_points"]} == set(points.index)
    assert summary["min_alert_duration_s"] == 0.2
    targets = pd.read_csv(out / "tables" / "targets.csv")
    anticipation = targets[targets["target"].str.startswith("anticipation at 1 false alarm per 10 min")]
    assert anticipation["model"].tolist() == [HYBRID_FILTERED, HYBRID_SMOOTHED, HYBRID_SSM_FILTERED,
                                              HYBRID_SSM_SMOOTHED, HYBRID_PHASES_FILTERED, HYBRID_PHASES_SMOOTHED]
    slow = targets[targets["target"].str.startswith("lane-keeping frames below 5 m/s inside an alert")]
    assert slow["model"].tolist() == [HYBRID_FILTERED, HYBRID_SSM_FILTERED, HYBRID_PHASES_FILTERED]
    cross = targets[targets["target"].str.startswith("cross-rate:")]
    assert len(cross) == 5 and set(cross["model"]) == {HYBRID_SSM_FILTERED}
    cross_rate = pd.read_csv(out / "tables" / "cross_rate.csv")
    assert cross_rate["fitted_rate"].eq(60.0).all() and cross_rate["cross_rate"].eq(25.0).all()
    low_speed = pd.read_csv(out / "tables" / "low_speed.csv").set_index("model")
    assert low_speed.index.tolist() == points.index.tolist()
    assert low_speed["slow_frames"].nunique() == 1 and low_speed["share_of_frames"].between(0, 1).all()
    assert "P(not KEEP)" in report and "at least 0.2 s" in report


def test_label_graph_adds_the_switches_the_labels_make():
    from hybrid.core.modes import three_mode_graph
    from hybrid.study.protocol import label_graph

    labels = np.array([[0, 0, 1, 2, 1, 2, 0], [0, 2, 2, 0, 0, 0, 0]])
    allowed = label_graph(labels).allowed
    expected = three_mode_graph(allow_keep_to_change=True).allowed.copy()
    expected[2, 1] = True
    np.testing.assert_array_equal(allowed, expected)


def test_false_alarm_kinds_on_a_hand_made_episode():
    from hybrid.metrics import false_alarms
    from hybrid.study.evaluation import Evaluation
    from hybrid.study.tables import false_alarm_kinds

    t = np.arange(0, 30, 0.5)
    mode = np.zeros(t.size, int)
    mode[(t >= 20) & (t < 22)] = 1  # an intention given up: no lane exit follows
    pred = np.zeros(t.size, int)
    pred[(t >= 5) & (t < 6)] = 1  # plain false alarm
    pred[(t >= 12) & (t < 13)] = 2  # 1 s after the lane exit at 11 s
    pred[(t >= 19.5) & (t < 21)] = 1  # starts in KEEP, overlaps the intention
    frames = pd.DataFrame({"episode": 0, "time": t, "mode": mode})
    exits = pd.DataFrame({"episode": [0], "exit_time": [11.0]})
    ev = Evaluation(frames, exits=exits)
    alarms = false_alarms(t, pred, mode, exits["exit_time"], episode=frames["episode"],
                          exit_episode=exits["episode"], max_horizon=2.0)
    assert alarms.count == 3
    assert false_alarm_kinds(ev, pred, alarms) == {
        "false_alarms_after_change": 1, "false_alarms_with_intent": 1, "false_alarms_plain": 1}


def test_reproduce_names_a_missing_data_folder(tmp_path, capsys):
    from hybrid.cli import main

    missing = tmp_path / "no-such-dataset"
    assert main(["reproduce", "--quick", "--data", str(missing), "--out", str(tmp_path / "r"), "--no-progress"]) == 2
    assert str(missing) in capsys.readouterr().err
    assert not (tmp_path / "r").exists()


def test_episode_folds_keep_episodes_whole_and_spread_the_rare_mode():
    from sklearn.model_selection import GroupKFold

    from hybrid.study.baselines import episode_folds

    # Nine episodes of unequal length, each a third class 1 in its middle; episodes 4, 7 and 8 also end in five
    # frames of the rare class 2. GroupKFold deals episodes by size alone and leaves a fold without class 2.
    sizes, rare = [60, 40, 30, 30, 20, 20, 20, 20, 90], {4, 7, 8}
    labels, groups = [], []
    for episode, n in enumerate(sizes):
        y = np.zeros(n, int)
        y[n // 3: 2 * n // 3] = 1
        if episode in rare:
            y[-5:] = 2
        labels.append(y)
        groups.append(np.full(n, episode))
    labels, groups = np.concatenate(labels), np.concatenate(groups)
    plain = GroupKFold(n_splits=3).split(np.zeros(labels.size), labels, groups)
    assert any(set(labels[test]) != {0, 1, 2} for _, test in plain)
    folds = episode_folds(labels, groups, 3)
    assert len(folds) == 3
    seen = np.concatenate([test for _, test in folds])
    assert np.array_equal(np.sort(seen), np.arange(labels.size))
    for train, test in folds:
        assert not set(groups[train]) & set(groups[test])
        assert set(labels[test]) == {0, 1, 2}
    assert len(episode_folds(labels, groups, 20)) == len(sizes)
    with pytest.raises(ValueError, match="at least two episodes"):
        episode_folds(np.zeros(5), np.zeros(5), 3)


def test_a_fold_without_the_rare_mode_is_counted_and_said_once():
    z, y, g = _blobs()
    y = np.where(y == 2, 0, y)
    y[g == 0] = 2  # one episode holds the whole class 2: two of the three folds lack it
    with pytest.warns(UserWarning, match="2 of 3 cross-validation folds lack frames of some mode") as caught:
        fitted = fit_baseline(LOGISTIC_REGRESSION, z, y, g, BaselineConfig(stride=1, n_jobs=1))
    assert fitted.folds_missing_classes == 2
    assert len(caught) == 1
    fitted = fit_baseline(LOGISTIC_REGRESSION, *_blobs(), BaselineConfig(stride=1, n_jobs=1))
    assert fitted.folds_missing_classes == 0


def _hand_made_evaluation():
    """Two 30 s episodes at 10 Hz: a lane change with its exit at 20 s in the first, lane keeping in the second.
    The SVM alerts 2 s before the exit and for 0.1 s (one frame) at 5 s and 25 s, 0.3 s at 10 s; the filtered
    hybrid posterior's P(not KEEP) ramps up from 14 s to the exit and blips to 0.6 for 0.1 s at 10 s."""
    from hybrid.study.evaluation import Evaluation

    t = np.round(np.arange(0.0, 30.0, 0.1), 1)
    time, episode = np.concatenate([t, t]), np.repeat([0, 1], t.size)
    mode = np.zeros(time.size, np.int64)
    first = episode == 0
    mode[first & (time >= 17.0) & (time < 19.0)] = 1
    mode[first & (time >= 19.0) & (time < 22.0)] = 2
    svm = np.zeros(time.size)
    svm[first & (time >= 18.0) & (time < 22.0)] = 0.9
    for e, start, length in ((0, 5.0, 0.1), (1, 10.0, 0.3), (1, 25.0, 0.1)):
        svm[(episode == e) & (time >= start - 1e-9) & (time < start + length - 1e-9)] = 0.7
    hybrid = np.where(first, np.clip((time - 14.0) / 6.0, 0.0, 1.0) * (time < 22.0), 0.0)
    hybrid[(episode == 1) & (time == 10.0)] = 0.6
    probabilities = {}
    for name, p in (("SVM", svm), (HYBRID_FILTERED, hybrid)):
        probabilities[name] = np.stack([1.0 - p, p, np.zeros_like(p)], axis=1)
    frames = pd.DataFrame({"episode": episode, "time": time, "driver": 0, "mode": mode, "label": mode,
                           "scenario": 1, "lateral_offset": 0.0})
    exits = pd.DataFrame({"episode": [0], "exit_time": [20.0]})
    return Evaluation(frames, probabilities, {m: p.argmax(axis=1) for m, p in probabilities.items()}, exits)


def test_headline_without_a_minimum_alert_duration_is_the_raw_per_manoeuvre_score():
    from hybrid.metrics import detect_lane_changes, false_alarms
    from hybrid.study.tables import headline_table, population_tables

    ev = _hand_made_evaluation()
    f = ev.frames
    raw = headline_table(population_tables(ev, min_alert_duration=0.0)).set_index("model")
    for name, pred in ev.predictions.items():
        det = detect_lane_changes(f["time"], pred, ev.exits["exit_time"], episode=f["episode"],
                                  exit_episode=ev.exits["episode"])
        alarms = false_alarms(f["time"], pred, f["mode"], ev.exits["exit_time"], episode=f["episode"],
                              exit_episode=ev.exits["episode"])
        assert raw.loc[name, "detection_rate"] == det["detected"].mean()
        assert raw.loc[name, "mean_anticipation_s"] == pytest.approx(np.nanmean(det["anticipation_time"]), rel=1e-12)
        assert raw.loc[name, "false_alarms_per_10_min"] == pytest.approx(alarms.per_hour / 6.0, rel=1e-12)
    keep_minutes = (f["mode"] == 0).sum() * 0.1 / 60.0
    assert raw.loc["SVM", "false_alarms_per_10_min"] == pytest.approx(3 / keep_minutes * 10.0, rel=0.05)
    judged = headline_table(population_tables(ev)).set_index("model")  # alerts of at least 0.2 s
    assert judged.loc["SVM", "false_alarms_per_10_min"] == pytest.approx(1 / keep_minutes * 10.0, rel=0.05)
    assert judged.loc[HYBRID_FILTERED, "false_alarms_per_10_min"] == 0.0 < raw.loc[HYBRID_FILTERED,
                                                                                   "false_alarms_per_10_min"]
    np.testing.assert_allclose(judged["detection_rate"], [1.0, 1.0])
    assert judged.loc["SVM", "mean_anticipation_s"] == pytest.approx(2.0)
    for column in ("balanced_accuracy_vs_label", "ece_vs_mode"):  # per-frame scores judge the raw predictions
        np.testing.assert_array_equal(judged[column], raw[column])


def test_operating_points_read_the_curves():
    from hybrid.metrics import anticipation_at_false_alarm_rate, false_alarms_at_detection_rate, operating_curve
    from hybrid.study.tables import operating_curves_table, operating_points_table

    ev = _hand_made_evaluation()
    f = ev.frames
    thresholds = (0.1, 0.5, 0.65, 0.95)
    curves = operating_curves_table(ev, thresholds=thresholds)
    assert list(curves["model"].unique()) == ["SVM", HYBRID_FILTERED]
    hybrid = curves[curves["model"] == HYBRID_FILTERED].reset_index(drop=True)
    reference = operating_curve(f["time"], ev.probabilities[HYBRID_FILTERED][:, 1], f["mode"], [20.0],
                                episode=f["episode"], exit_episode=[0], thresholds=thresholds)
    pd.testing.assert_frame_equal(hybrid.drop(columns="model"), reference)
    # The ramp crosses threshold s at 14 + 6 s: anticipation 6 (1 - s) s, capped at the detection horizon.
    np.testing.assert_allclose(hybrid["false_alarms"], [0, 0, 0, 0])
    points = operating_points_table(ev, curves).set_index("model")
    for name, curve in curves.groupby("model"):
        assert points.loc[name, "anticipation_at_1_false_alarm_per_10_min_s"] == \
            anticipation_at_false_alarm_rate(curve, 1.0)
        assert points.loc[name, "false_alarms_per_10_min_at_95pct_detection"] == \
            false_alarms_at_detection_rate(curve, 0.95)
    assert points.loc[HYBRID_FILTERED, "anticipation_at_1_false_alarm_per_10_min_s"] == pytest.approx(
        hybrid["expected_anticipation_time"].max())
    assert points.loc["SVM", "default_expected_anticipation_s"] == pytest.approx(2.0)


def test_targets_table_measures_the_anticipation_at_the_false_alarm_budget():
    headline = pd.DataFrame({
        "model": ["SVM", "RF", "LR", HYBRID_FILTERED, HYBRID_SMOOTHED],
        "accuracy_vs_label": [0.9] * 5, "balanced_accuracy_vs_label": [0.8] * 5,
        "balanced_accuracy_vs_mode": [0.8] * 5, "detection_rate": [1.0] * 5, "mean_anticipation_s": [2.0] * 5,
        "false_alarms_per_10_min": [0.5] * 5, "ece_vs_mode": [0.01] * 5,
    })
    points = pd.DataFrame({"model": headline["model"],
                           "anticipation_at_1_false_alarm_per_10_min_s": [np.nan, 1.2, 0.9, 1.9, 1.5]})
    assert len(targets_table(headline)) == len(targets_table(headline, points)) - 2
    rows = targets_table(headline, points)
    rows = rows[rows["target"].str.startswith("anticipation at 1 false alarm")].set_index("model")
    assert rows.index.tolist() == [HYBRID_FILTERED, HYBRID_SMOOTHED]
    assert rows["target"].str.contains(r"\(RF\)").all()
    np.testing.assert_allclose(rows["value"], [0.7, 0.3])
    np.testing.assert_allclose(rows["by"], [0.2, -0.2])
    assert rows["met"].tolist() == [True, False]
