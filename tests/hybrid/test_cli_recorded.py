"""``hybrid-intent fit-recorded`` end to end on the small highD recording of ``test_import_highd`` (the session's
shared run, ``fit_recorded_run``, with the default sampler): every promised file exists and is valid, the padded
whole-episode posterior equals the unpadded one, and bad input gets a clear error and exit code 2."""

import json
import os
import stat

import numpy as np
import pandas as pd
import pytest

from hybrid.cli import main
from hybrid.data.inputs import feature_inputs
from hybrid.data.recorded.highd import read_highd
from hybrid.models.hybrid_model import HybridModel
from tests.hybrid.conftest import FIT_RECORDED_FAST
from tests.hybrid.test_import_highd import write_recording

PNG = b"\x89PNG\r\n\x1a\n"
FAST = FIT_RECORDED_FAST


@pytest.fixture(scope="module")
def run(fit_recorded_run):
    """The session's ``fit-recorded`` run with the default sampler (every frame): code, recording prefix, output."""
    return fit_recorded_run


def test_fit_recorded_writes_every_promised_file(run):
    code, prefix, out = run
    assert code == 0
    dataset = read_highd(prefix)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["schema"] == "hybrid-intent/fit-recorded"
    assert summary["fit"]["objective"] == "supervised" and summary["modes"] == ["KEEP", "PREPARE", "CHANGE"]
    # the posterior is at the temperature fitted from the training residuals, which the model file keeps
    fitted = HybridModel.load(out / "model.npz").likelihood_temperature
    assert summary["likelihood_temperature"] == summary["fitted_likelihood_temperature"] == pytest.approx(fitted)
    assert fitted >= 1.0
    assert f"likelihood temperature {fitted:.3g}" in (out / "summary.md").read_text()
    ev = summary["evaluation"]
    assert ev["n_lane_changes"] == 2 and 0 <= ev["n_detected"] <= 2  # one change in each direction
    assert ev["keep_hours"] > 0 and ev["false_alarms_per_hour"] is not None
    for key in ("model", "posterior", "lane_changes", "anticipation", "summary", "summary_markdown"):
        assert (out / summary["files"][key].split("/")[-1]).is_file(), key

    model = HybridModel.load(out / "model.npz")
    assert model.config.dt == pytest.approx(1 / 25) and model.graph.allowed[0, 2]
    # the default low-speed gate, in the model file and said in the summary
    assert model.config.min_change_speed == summary["min_change_speed"] == 5.0
    assert "Low-speed gate at 5 m/s (18 km/h)" in (out / "summary.md").read_text()

    posterior = pd.read_parquet(out / "posterior.parquet")
    assert len(posterior) == dataset.n_frames
    assert np.array_equal(posterior["episode"], dataset.frames["episode"])
    for kind in ("filtered", "smoothed"):
        p = posterior[[f"{kind}_{m}" for m in ("KEEP", "PREPARE", "CHANGE")]].to_numpy()
        assert np.all(np.isfinite(p)) and np.allclose(p.sum(1), 1.0, atol=1e-4)
    assert np.array_equal(posterior["predicted"], posterior[["filtered_KEEP", "filtered_PREPARE",
                                                             "filtered_CHANGE"]].to_numpy().argmax(1))

    changes = pd.read_csv(out / "lane_changes.csv")
    assert len(changes) == 2 and sorted(changes["direction"]) == [-1, 1]
    assert changes["detected"].sum() == ev["n_detected"]
    assert np.all(np.isnan(changes.loc[~changes["detected"], "anticipation_time"]))

    traces = sorted((out / "figures").iterdir())
    assert len(traces) == 1 == len(summary["files"]["traces"])  # --max-figures 1
    for figure in [*traces, out / "anticipation.png"]:
        assert figure.read_bytes()[:8] == PNG
    markdown = (out / "summary.md").read_text()
    assert "| lane changes (lane exit observed) | 2 |" in markdown and "false alarms per hour" in markdown
    assert not list(out.rglob(".tmp-*"))


def test_whole_episode_posterior_equals_the_unpadded_one(run):
    _, prefix, out = run
    dataset = read_highd(prefix)
    model = HybridModel.load(out / "model.npz")
    posterior = pd.read_parquet(out / "posterior.parquet")
    episode = dataset.episodes["episode"][0]
    rows = dataset.frames["episode"] == episode
    direct = model.posterior(model.episode(*feature_inputs(dataset, episode)))
    for kind, values in (("filtered", direct.filtered), ("smoothed", direct.smoothed)):
        stored = posterior.loc[rows, [f"{kind}_{m}" for m in model.graph.names]].to_numpy()
        np.testing.assert_allclose(stored[:-1], np.asarray(values), atol=1e-5)
        np.testing.assert_allclose(stored[-1], np.asarray(values)[-1], atol=1e-5)
    # at another temperature, the padded batches give the episode's own tempered posterior
    from hybrid.study.recorded_fit import dataset_posterior

    other = 4.0 * model.likelihood_temperature
    filtered, _ = dataset_posterior(model, dataset, likelihood_temperature=other)
    tempered = model.posterior(model.episode(*feature_inputs(dataset, episode)), likelihood_temperature=other)
    np.testing.assert_allclose(filtered[rows][:-1], np.asarray(tempered.filtered), atol=1e-5)
    stored = posterior[[f"filtered_{m}" for m in model.graph.names]].to_numpy()  # at the fitted temperature
    assert np.abs(filtered - stored).max() > 1e-3  # somewhere in the recording, the temperature matters


def test_bad_input_gets_a_clear_error_and_exit_code_2(tmp_path, capsys, monkeypatch, run):
    _, prefix, _ = run
    monkeypatch.setenv("HYBRID_INTENT_JAX_CACHE", "off")  # no compilation cache in the user's home
    missing = tmp_path / "nowhere"
    assert main(["fit-recorded", "--highd", str(missing), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("hybrid-intent: error:") and str(missing) in err and "Traceback" not in err
    assert not (tmp_path / "out").exists()

    broken = tmp_path / "broken"
    broken.mkdir()
    for name in ("tracksMeta", "recordingMeta", "tracks"):
        (broken / f"01_{name}.csv").write_bytes((prefix.parent / f"01_{name}.csv").read_bytes())
    tracks = pd.read_csv(broken / "01_tracks.csv").rename(columns={"laneId": "lane"})
    tracks.to_csv(broken / "01_tracks.csv", index=False)
    assert main(["fit-recorded", "--highd", str(broken), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert "01_tracks.csv" in err and "laneId" in err and "--any-frame-rate" not in err

    fast = write_recording(tmp_path / "fast", frame_rate=60.0)
    assert main(["fit-recorded", "--highd", str(fast), "--out", str(tmp_path / "out")]) == 2
    assert "expected 25 Hz" in (err := capsys.readouterr().err) and "--any-frame-rate" in err

    assert main(["fit-recorded", "--highd", str(prefix), "--window", "60", "--max-windows", "8", "--out",
                 str(tmp_path / "out")]) == 2
    assert "no episode is as long as a window of 60 s" in capsys.readouterr().err
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    assert main(["fit-recorded", "--highd", str(prefix), "--out", str(blocker / "out")]) == 2
    assert "is a file, not a folder" in capsys.readouterr().err

    assert main(["fit-recorded", "--ngsim", str(missing), "--location", "us-101", "--out", str(tmp_path / "o")]) == 2
    assert str(missing) in capsys.readouterr().err
    assert main(["fit-recorded", "--ngsim", str(missing), "--recordings", "1", "--out", str(tmp_path / "o")]) == 2
    assert "--recordings and --direction select highD" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exit_info:
        main(["fit-recorded", "--highd", str(prefix), "--likelihood-temperature", "inf", "--out", str(tmp_path / "o")])
    assert exit_info.value.code == 2
    assert "--likelihood-temperature: expected a finite value > 0" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exit_info:
        main(["fit-recorded", "--highd", str(prefix), "--min-change-speed", "-3", "--out", str(tmp_path / "o")])
    assert exit_info.value.code == 2
    assert "--min-change-speed: expected a finite value >= 0, got '-3'" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exit_info:
        main(["fit-recorded", "--out", str(tmp_path / "out")])
    assert exit_info.value.code == 2
    assert "one of the arguments --highd --ngsim is required" in capsys.readouterr().err


def test_windows_hold_every_lane_change_and_the_objective_picks_the_graph(tmp_path):
    from hybrid.data.inputs import dataset_lane_changes
    from hybrid.study.recorded_fit import recorded_model, training_windows

    dataset = read_highd(write_recording(tmp_path))
    starts, n_around = training_windows(dataset, 50, 64)
    assert n_around == 2 and len(starts) == 2 + 4 * 2  # two lane changes, then two 50-frame tiles per track
    time = dataset.frames["time"]
    episode = dataset.frames["episode"]
    for e, crossing in zip(*(dataset_lane_changes(dataset)[k] for k in ("episode", "lane_crossing_time")), strict=True):
        inside = [s for s in starts[:n_around] if episode[s] == e and time[s] < crossing < time[s + 49]]
        assert len(inside) == 1
    assert np.all(episode[starts] == episode[starts + 49])  # no window spans two episodes
    assert len(training_windows(dataset, 50, 3)[0]) == 3
    assert training_windows(dataset, 101, 8)[0].size == 0  # longer than every track
    assert recorded_model(dataset, "supervised").graph.allowed[0, 2]
    latent = recorded_model(dataset, "latent")
    assert not latent.graph.allowed[0, 2] and latent.config.dt == pytest.approx(0.04)
    with pytest.raises(ValueError, match="objective must be one of"):
        recorded_model(dataset, "unsupervised")


def test_report_writes_a_csv_posterior_and_caps_the_figures(tmp_path):
    from hybrid.study.recorded_fit import FitReport, manoeuvre_evaluation, recorded_model
    from hybrid.study.recorded_report import write_recorded_report

    dataset = read_highd(write_recording(tmp_path / "highd"))
    model = recorded_model(dataset)
    rng = np.random.default_rng(0)
    filtered = rng.dirichlet(np.ones(3), dataset.n_frames).astype(np.float32)
    smoothed = rng.dirichlet(np.ones(3), dataset.n_frames).astype(np.float32)
    detections, _, evaluation = manoeuvre_evaluation(dataset, filtered.argmax(1), 3)
    report = FitReport("supervised", 50, 10, 2, 0, 0, float("nan"), 0.0)
    summary = write_recorded_report(tmp_path / "out", dataset, model, report, filtered, smoothed, detections,
                                    evaluation, max_figures=0, posterior_format="csv")
    table = pd.read_csv(tmp_path / "out" / "posterior.csv")
    np.testing.assert_allclose(table["smoothed_CHANGE"], smoothed[:, 2], rtol=1e-6)
    assert summary["files"]["traces"] == [] and not (tmp_path / "out" / "figures").exists()
    assert json.loads((tmp_path / "out" / "summary.json").read_text())["fit"]["final_loss"] is None  # NaN -> null
    with pytest.raises(ValueError, match="posterior_format must be 'parquet' or 'csv'"):
        write_recorded_report(tmp_path / "out", dataset, model, report, filtered, smoothed, detections, evaluation,
                              posterior_format="feather")


def test_report_files_are_readable_by_others_under_umask_022(tmp_path):
    from hybrid.study.recorded_fit import FitReport, manoeuvre_evaluation, recorded_model
    from hybrid.study.recorded_report import write_recorded_report

    dataset = read_highd(write_recording(tmp_path / "highd"))
    model = recorded_model(dataset)
    rng = np.random.default_rng(0)
    filtered = rng.dirichlet(np.ones(3), dataset.n_frames).astype(np.float32)
    detections, _, evaluation = manoeuvre_evaluation(dataset, filtered.argmax(1), 3)
    report = FitReport("supervised", 50, 10, 2, 0, 0, 1.0, 0.0)
    previous = os.umask(0o022)
    try:
        write_recorded_report(tmp_path / "out", dataset, model, report, filtered, filtered, detections, evaluation,
                              max_figures=1, posterior_format="csv")
    finally:
        os.umask(previous)
    files = sorted(p for p in (tmp_path / "out").rglob("*") if p.is_file())
    names = {p.name for p in files}
    assert {"model.npz", "posterior.csv", "lane_changes.csv", "anticipation.png", "summary.json"} <= names
    assert any(p.parent.name == "figures" and p.suffix == ".png" for p in files)
    assert {p.name: oct(stat.S_IMODE(p.stat().st_mode)) for p in files} == {p.name: oct(0o644) for p in files}


def test_the_fit_sees_every_frame_and_lane_change_and_says_so(run):
    _, prefix, out = run
    dataset = read_highd(prefix)
    fit = json.loads((out / "summary.json").read_text())["fit"]
    assert fit["sampler"] == "every frame" and fit["n_frames"] == dataset.n_frames == 400
    assert fit["share_of_frames"] == 1.0 and fit["n_lane_changes"] == fit["n_lane_changes_total"] == 2
    assert fit["episodes_too_short"] == 0
    markdown = (out / "summary.md").read_text()
    assert "The fit saw 400 of the training recordings' frames (100.0 %, every frame) and 2 of their 2 lane " \
           "changes" in markdown
    assert "Every number below is of the recordings the model was fitted on" in markdown


def test_tiling_counts_every_step_once_and_the_sample_is_balanced(tmp_path):
    from hybrid.study.recorded_fit import tiling_windows, training_windows, window_coverage

    dataset = read_highd(write_recording(tmp_path))
    last_frames = dataset.episode_bounds[1:] - 1
    for window in (3, 30, 50, 100, 150):
        starts, first_new, n_real = tiling_windows(dataset, window)
        counted = np.zeros(dataset.n_frames, int)
        for start, first, real in zip(starts, first_new, n_real, strict=True):
            counted[start + first : start + real - 1] += 1  # steps from frame k to k + 1, counted at k
        expected = np.ones(dataset.n_frames, int)
        expected[last_frames] = 0
        np.testing.assert_array_equal(counted, expected)
        assert np.all(dataset.frames["episode"][starts] == dataset.frames["episode"][starts + n_real - 1])
        assert window_coverage(dataset, starts, n_real) == (400, 2, 2)
    # a sample: at most half the windows around lane changes when lane keeping can fill the rest
    starts, n_around = training_windows(dataset, 50, 2)
    assert len(starts) == 2 and n_around == 1
    starts, n_around = training_windows(dataset, 50, 4)
    assert len(starts) == 4 and n_around == 2
    covered = np.zeros(dataset.n_frames, bool)
    for start in starts:
        covered[start : start + 50] = True
    change = dataset.frames["lane_change_id"]
    seen = {(e, c) for e, c, on in zip(dataset.frames["episode"], change, covered, strict=True) if on and c >= 0}
    assert window_coverage(dataset, starts, np.full(4, 50)) == (covered.sum(), len(seen), 2)


def test_short_alerts_are_not_alerts_and_false_alarms_are_located(tmp_path):
    from hybrid.study.recorded_fit import false_alarm_breakdown, manoeuvre_evaluation

    dataset = read_highd(write_recording(tmp_path))
    keeper = np.flatnonzero(dataset.episodes["n_lane_changes"] == 0)[0]
    lo = dataset.episode_bounds[keeper]
    prediction = np.zeros(dataset.n_frames, np.int64)
    prediction[lo + 10 : lo + 14] = 1  # 4 frames at 25 Hz: 0.16 s
    prediction[lo + 40 : lo + 46] = 2  # 6 frames: 0.24 s
    _, _, summary = manoeuvre_evaluation(dataset, prediction, 3)
    assert summary["false_alarms"] == 1 and summary["alerts_removed_as_too_short"] == 1
    assert summary["false_alarms_per_10min"] == pytest.approx(summary["false_alarms_per_hour"] / 6)
    _, alarms, summary = manoeuvre_evaluation(dataset, prediction, 3, min_alert_duration=0.0)
    assert summary["false_alarms"] == 2 and list(alarms.start_index) == [lo + 10, lo + 40]
    speed = float(np.hypot(dataset.frames["ego_vx"][lo + 10], dataset.frames["ego_vy"][lo + 10]))
    assert speed >= 15 and summary["false_alarm_breakdown"]["by_speed"][">= 15 m/s"] == 2

    # by hand: two episodes, lane changes at 2 s (episode 1) and 20 s (episode 2)
    time = np.r_[np.arange(0, 30, 0.5), np.arange(0, 30, 0.5)]
    episode = np.repeat([1, 2], 60)
    speed = np.r_[np.full(60, 3.0), np.full(60, 20.0)]
    speed[[10, 11]] = 5.0, 14.9
    start = np.array([10, 11, 12, 30, 60 + 30, 60 + 41, 60 + 59])  # times 5, 5.5, 6, 15 | 15, 20.5, 29.5
    breakdown = false_alarm_breakdown(time, speed, episode, start, np.array([1, 2, 2]), np.array([2.0, 20.0, np.nan]))
    assert breakdown["by_speed"] == {"< 5 m/s": 2, "5-15 m/s": 2, ">= 15 m/s": 3}
    # since a lane change: 3, 3.5, 4, 13 (episode 1); none, 0.5, 9.5 (episode 2)
    assert breakdown["by_time_since_lane_change"] == {"< 3 s": 1, "3-10 s": 4, ">= 10 s or none": 2}


def test_fit_recorded_reports_on_test_recordings(run, tmp_path):
    _, prefix, _ = run
    test = write_recording(tmp_path / "test", number=2)
    out = tmp_path / "out"
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("HYBRID_INTENT_JAX_CACHE", "off")
        assert main(["fit-recorded", "--highd", str(prefix), "--test", str(test), "--max-figures", "0", "--out",
                     str(out), *FAST]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["evaluated_on"] == "test" and summary["source"]["path"] == str(test)
    assert summary["training"]["source"]["path"] == str(prefix) and summary["training"]["frames"] == 400
    assert summary["fit"]["n_frames"] == 400
    posterior = pd.read_parquet(out / "posterior.parquet")
    assert set(posterior["recording_id"]) == {2}  # the test recording's frames, not the training ones
    assert HybridModel.load(out / "model.npz").config.dt == pytest.approx(0.04)
    assert "**Numbers of the test recordings**" in (out / "summary.md").read_text()


def test_fit_recorded_fits_phase_type_durations_when_asked(run, tmp_path, capsys):
    _, prefix, default = run
    assert "Mode durations: geometric" in (default / "summary.md").read_text()
    out = tmp_path / "out"
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("HYBRID_INTENT_JAX_CACHE", "off")
        assert main(["fit-recorded", "--highd", str(prefix), "--duration-phases", "2", "--max-figures", "0",
                     "--out", str(out), *FAST]) == 0
        capsys.readouterr()
        assert main(["fit-recorded", "--highd", str(prefix), "--duration-phases", "2", "--emission", "switching",
                     "--max-figures", "0", "--out", str(tmp_path / "switching"), *FAST]) == 2
    assert "duration_phases: phase-type durations are built for the 'one_step' emission only" in capsys.readouterr().err
    assert json.loads((out / "summary.json").read_text())["duration_phases"] == 2
    assert HybridModel.load(out / "model.npz").config.duration_phases == 2
    assert "Mode durations: 2 phases per mode" in (out / "summary.md").read_text()
