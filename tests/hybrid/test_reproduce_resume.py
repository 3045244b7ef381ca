"""A run of the study writes each stage as it ends and resumes from the stages a stopped run left: the checkpoints
of another run are refused, damaged ones computed again, and a resumed run ends with the tables of one never
stopped."""

from __future__ import annotations

import json
import pickle
from collections import Counter
from dataclasses import replace
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pandas as pd
import pytest

import hybrid.study.report as report
import hybrid.study.run as run
from hybrid.study.baselines import BaselineConfig
from hybrid.study.evaluation import Step
from hybrid.study.protocol import ONE_STEP, QUICK_SCALE, StudyScale
from hybrid.study.run import STAGES, StageMismatchError, run_study

# ---------------------------------------------------------------------------------------------------------------
# The stages faked (no simulation, no fit): what is computed, reused and said, in a second or two.


@pytest.fixture
def fake(monkeypatch):
    """``run_study`` on fakes of every stage. ``calls`` counts the stages computed; ``stop_in`` names a stage that
    raises ``KeyboardInterrupt`` (as Ctrl-C does) when it starts; ``written`` records each call that writes the
    stages' tables and figures (the tables it had)."""
    state = SimpleNamespace(calls=Counter(), stop_in=None, written=[])

    def stage(name):
        state.calls[name] += 1
        if state.stop_in == name:
            raise KeyboardInterrupt

    def simulate(scale, seed, given, oof):
        stage("simulate")
        return SimpleNamespace(n_episodes=2, n_frames=10, seed=seed), SimpleNamespace(n_episodes=1, n_frames=5)

    def behaviour(data):
        stage("behaviour")
        return {"table_one": pd.DataFrame({"mean": [1.0 + getattr(data, "seed", 0)]})}

    def evaluate(data, scale, seed, on_stage):
        name = "out-of-family drivers" if data.n_frames == 5 else "default drivers"
        stage(name)
        on_stage(Step("driver 0: LR", 0, 1))
        return f"evaluation of {name}"

    def population(ev, prefix="", min_alert_duration=0.2):
        if not prefix:
            stage("scores")
        return {f"{prefix}frame_scores": pd.DataFrame({"score": [min_alert_duration]})}

    def curves(ev, min_alert_duration, thresholds):
        stage("operating curves")
        return pd.DataFrame({"threshold": np.asarray(thresholds, float)})

    def cross_rate(test, ev, min_alert_duration, show, hours):
        stage("cross-rate")
        return {"cross_rate": pd.DataFrame({"min_alert_duration": [min_alert_duration]})}

    def svm(data, ev, scale):
        stage("SVM subsampling")
        return pd.DataFrame({"n": list(scale.svm_sizes)})

    monkeypatch.setattr(run, "_simulate_populations", simulate)
    monkeypatch.setattr(run, "check_sessions", lambda data, name: None)
    monkeypatch.setattr(run, "behaviour_tables", behaviour)
    monkeypatch.setattr(run, "evaluate_population", evaluate)
    monkeypatch.setattr(run, "population_tables", population)
    monkeypatch.setattr(run, "headline_table", lambda tables, prefix="": pd.DataFrame({"model": [f"{prefix}LR"]}))
    monkeypatch.setattr(run, "individual_vs_global_table", lambda scores: pd.DataFrame({"x": [1]}))
    monkeypatch.setattr(run, "operating_curves_table", curves)
    monkeypatch.setattr(run, "operating_points_table", lambda ev, c, m: pd.DataFrame({"n": [len(c)]}))
    monkeypatch.setattr(run, "svm_cost_table", svm)
    monkeypatch.setattr(run, "test_sessions", lambda data: data)
    monkeypatch.setattr(run, "cross_rate_tables", cross_rate)
    monkeypatch.setattr(run, "_write_outputs",
                        lambda r, seconds, out, written: state.written.append(sorted(r.tables)) or {})
    return state


def _tables_equal(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for name in a:
        pd.testing.assert_frame_equal(a[name], b[name])


def test_a_stopped_run_resumes_from_the_stages_that_ended(tmp_path, fake):
    whole = run_study(QUICK_SCALE, out=tmp_path / "whole")
    assert set(fake.calls) == set(STAGES) and set(fake.calls.values()) == {1}
    fake.calls.clear()
    out = tmp_path / "stopped"
    fake.stop_in = "scores"
    with pytest.raises(KeyboardInterrupt):
        run_study(QUICK_SCALE, out=out)
    ended = ["simulate", "behaviour", "default drivers", "out-of-family drivers"]
    assert sorted(p.name for p in (out / "stages").iterdir()) == sorted(
        f"{s.replace(' ', '-').lower()}{ext}" for s in ended for ext in (".json", ".pkl"))
    # the tables of a stage are written as it ends: Table I after the behaviour stage, before the fits
    assert fake.written[1] == ["table_one"]
    fake.calls.clear()
    fake.stop_in = None
    said = []
    resumed = run_study(QUICK_SCALE, out=out, notes=said.append)
    assert set(fake.calls) == {"scores", "operating curves", "cross-rate", "SVM subsampling"}
    assert resumed.reused_stages == ended
    assert said[0].startswith(f"resuming the stopped run in {out}: reusing its stages " + ", ".join(ended))
    assert "--restart" in said[0] and "resume=False" in said[0]
    assert said[1].startswith("expected duration for the 4 stage(s) left: ")
    _tables_equal(resumed.tables, whole.tables)
    assert (resumed.default, resumed.out_of_family) == (whole.default, whole.out_of_family)
    assert resumed.datasets == whole.datasets
    assert resumed.seconds.keys() == whole.seconds.keys()


def test_the_expected_duration_is_said_up_front(tmp_path, fake):
    said = []
    run_study(QUICK_SCALE, out=tmp_path, notes=said.append)
    assert said == ["expected duration: about 6 min on a quiet 2-core machine, about 11 min or more on a busy one (an "
                    "estimate; another run's compiled programs in the cache make it shorter)"]
    said.clear()
    run_study(StudyScale(name="custom", n_drivers=2), notes=said.append)
    assert said == []  # no measured figure for a custom scale


def test_without_a_progress_bar_or_notes_the_run_is_silent(tmp_path, fake, capsys):
    fake.stop_in = "scores"
    with pytest.raises(KeyboardInterrupt):
        run_study(QUICK_SCALE, out=tmp_path)
    fake.stop_in = None
    result = run_study(QUICK_SCALE, out=tmp_path)
    assert capsys.readouterr() == ("", "")
    assert result.notes[0].startswith("resuming the stopped run")


def test_a_damaged_checkpoint_is_computed_again_with_a_note(tmp_path, fake):
    whole = run_study(QUICK_SCALE, out=tmp_path)
    payload = tmp_path / "stages" / "default-drivers.pkl"
    data = bytearray(payload.read_bytes())
    data[len(data) // 2] ^= 0xFF  # one flipped byte, same size
    payload.write_bytes(bytes(data))
    fake.calls.clear()
    said = []
    resumed = run_study(QUICK_SCALE, out=tmp_path, notes=said.append)
    assert resumed.reused_stages == ["simulate", "behaviour"]
    assert set(fake.calls) == set(STAGES) - {"simulate", "behaviour"}
    assert said[0] == (f"stage default drivers: its checkpoint {tmp_path / 'stages' / 'default-drivers.json'} cannot "
                       "be used (its payload default-drivers.pkl fails its SHA-256 checksum); computing it and the "
                       "stages after it again")
    _tables_equal(resumed.tables, whole.tables)
    # the stage computed again has a sound checkpoint now
    assert run_study(QUICK_SCALE, out=tmp_path).reused_stages == list(STAGES)

    def damaged(reused: list) -> str:
        said = []
        assert run_study(QUICK_SCALE, out=tmp_path, notes=said.append).reused_stages == reused
        [note] = [s for s in said if "cannot be used" in s]
        return note

    header = tmp_path / "stages" / "behaviour.json"
    header.write_text(header.read_text()[:40])  # a header cut short
    assert "behaviour.json cannot be used (it cannot be read" in damaged(["simulate"])
    payload.write_bytes(payload.read_bytes()[:-3])  # a payload cut short
    size = payload.stat().st_size
    assert f"default-drivers.pkl holds {size} bytes, {size + 3} expected" in damaged(["simulate", "behaviour"])
    simulate = tmp_path / "stages" / "simulate.json"
    simulate.write_text(simulate.read_text().replace('"version": 1,', '"version": 99,'))
    assert "simulate.json cannot be used (it has schema version 99, this toolkit reads 1)" in damaged([])
    (tmp_path / "stages" / "scores.pkl").write_bytes(b"not a pickle")  # its header's size and checksum fail
    assert "scores.pkl holds 12 bytes" in damaged(["simulate", "behaviour", "default drivers",
                                                   "out-of-family drivers"])


def test_a_checkpoint_header_says_what_made_it(tmp_path, fake):
    run_study(QUICK_SCALE, out=tmp_path)
    header_path = tmp_path / "stages" / "simulate.json"
    header = json.loads(header_path.read_text())
    assert header["schema"] == "hybrid-intent/study-stage" and header["stage"] == "simulate"
    assert header["run"]["seed"] == 0 and header["run"]["scale"]["name"] == "quick"
    assert header["params"] == {} and header["payload_bytes"] == (tmp_path / "stages" / "simulate.pkl").stat().st_size
    scores = json.loads((tmp_path / "stages" / "scores.json").read_text())
    assert scores["params"] == {"min_alert_duration": 0.2}


def test_checkpoints_of_another_run_are_refused_until_restarted(tmp_path, fake):
    fake.stop_in = "scores"
    with pytest.raises(KeyboardInterrupt):
        run_study(QUICK_SCALE, out=tmp_path)
    fake.stop_in = None
    fake.calls.clear()
    with pytest.raises(StageMismatchError, match=r"seed 0 \(this run: 1\)") as caught:
        run_study(QUICK_SCALE, seed=1, out=tmp_path)
    assert "resume=False" in str(caught.value) and not fake.calls  # refused before any work
    other = replace(QUICK_SCALE, fit_steps=21)
    with pytest.raises(StageMismatchError, match=r"scale\.fit_steps 20 \(this run: 21\)"):
        run_study(other, out=tmp_path)
    result = run_study(QUICK_SCALE, seed=1, out=tmp_path, resume=False)
    assert result.reused_stages == [] and set(fake.calls) == set(STAGES)
    assert result.tables["table_one"]["mean"].tolist() == [2.0]  # computed with seed 1
    assert json.loads((tmp_path / "stages" / "simulate.json").read_text())["run"]["seed"] == 1


def test_other_scoring_options_compute_again_from_the_stage_they_change(tmp_path, fake):
    run_study(QUICK_SCALE, out=tmp_path)
    fake.calls.clear()
    said = []
    result = run_study(QUICK_SCALE, out=tmp_path, min_alert_duration=0.5, notes=said.append)
    assert result.reused_stages == ["simulate", "behaviour", "default drivers", "out-of-family drivers"]
    assert set(fake.calls) == {"scores", "operating curves", "cross-rate", "SVM subsampling"}
    assert said[0] == ("stage scores: its checkpoint was computed with min_alert_duration 0.2, this run asks "
                       "min_alert_duration 0.5; computing it and the stages after it again")
    assert result.tables["frame_scores"]["score"].tolist() == [0.5]
    assert result.tables["cross_rate"]["min_alert_duration"].tolist() == [0.5]
    fake.calls.clear()
    result = run_study(QUICK_SCALE, out=tmp_path, min_alert_duration=0.5, operating_thresholds=[0.5, 0.9])
    assert set(fake.calls) == {"operating curves", "cross-rate", "SVM subsampling"}
    assert result.tables["operating_curves"]["threshold"].tolist() == [0.5, 0.9]


def test_the_given_datasets_are_part_of_the_run_and_not_copied(tmp_path, fake, monkeypatch):
    data = _small_dataset(seed=0)
    monkeypatch.setattr(run, "_simulate_populations", lambda scale, seed, given, oof: (given, None))
    run_study(QUICK_SCALE, data=data, out=tmp_path)
    stored = pickle.loads((tmp_path / "stages" / "simulate.pkl").read_bytes())
    assert stored == {"datasets": (None, None)}
    header = json.loads((tmp_path / "stages" / "simulate.json").read_text())
    assert header["run"]["data"] == run._dataset_digest(data) and header["run"]["out_of_family_data"] is None
    again = _small_dataset(seed=0)  # the same values: the same run
    result = run_study(QUICK_SCALE, data=again, out=tmp_path)
    assert result.reused_stages == list(STAGES) and result.datasets["default"] is again
    with pytest.raises(StageMismatchError, match="the dataset given differs"):
        run_study(QUICK_SCALE, data=_small_dataset(seed=1), out=tmp_path)


def _small_dataset(seed: int):
    from hybrid.data.dataset import Dataset

    rng = np.random.default_rng(seed)
    n = 6
    frames = {"episode": np.repeat([0, 1], 3), "frame": np.tile(np.arange(3), 2), "time": np.tile(np.arange(3), 2) / 60,
              "driver": np.zeros(n, np.int64), "session": np.repeat([0, 1], 3), "mode": np.zeros(n, np.int64),
              "label": np.zeros(n, np.int64)}
    for name in ("ego_px", "ego_py", "ego_psi", "ego_vx", "ego_vy"):
        frames[name] = rng.normal(size=n)
    episodes = {"episode": np.array([0, 1]), "driver": np.array([0, 0]), "session": np.array([0, 1]),
                "n_frames": np.array([3, 3])}
    return Dataset(frames, episodes, {"dt": 1 / 60})


def test_the_progress_bar_moves_with_the_fits_and_weighs_the_stages(capsys):
    names = ["simulate", "behaviour", "default drivers", "scores"]
    stages = run._Stages(names, progress=True, done=["simulate"])
    share = {n: run.STAGE_SHARES[n] for n in names}
    total = sum(share.values())
    bar = stages._bar
    assert bar.n == pytest.approx(100 * share["simulate"] / total)
    stages.start("behaviour")
    stages.done("behaviour")
    stages.start("default drivers")
    before = bar.n
    stages.show(Step("driver 1: RF", 3, 12))
    assert bar.n == pytest.approx(before + 100 * share["default drivers"] / total * 3 / 12)
    assert "stage 3/4 default drivers: fit 4/12 driver 1: RF" in str(bar)
    stages.show("a plain text moves nothing")
    assert bar.n == pytest.approx(before + 100 * share["default drivers"] / total * 3 / 12)
    stages.done("default drivers")
    assert bar.n == pytest.approx(100 * (total - share["scores"]) / total)
    stages.close()
    silent = run._Stages(names, progress=False)
    silent.start("default drivers")
    silent.show(Step("driver 1: RF", 3, 12))
    assert silent.done("default drivers") >= 0.0
    assert "reproduce" in capsys.readouterr().err


def test_the_command_line_resumes_a_stopped_run_and_names_restart(tmp_path, fake, monkeypatch, capsys):
    from hybrid.cli import main

    monkeypatch.setattr(report, "targets_table", lambda *a: pd.DataFrame({"target": ["x"], "met": [True]}))
    monkeypatch.setattr(report, "_table_files", lambda result: {"headline": result.tables["headline"]})
    monkeypatch.setattr(report, "write_figures", lambda result, out: {})
    monkeypatch.setattr(run, "headline_table", lambda tables, prefix="": pd.DataFrame(
        {"model": ["LR"], "balanced_accuracy_vs_label": [0.5]}))
    out = tmp_path / "results"
    command = ["reproduce", "--quick", "--out", str(out), "--no-progress"]
    fake.stop_in = "default drivers"
    assert main(command) == 130
    err = capsys.readouterr().err
    assert "hybrid-intent: reproduce: expected duration: about 6 min" in err
    assert f"the stages that ended are kept in '{out / 'stages'}'; the same command resumes from them" in err
    fake.stop_in = None
    assert main([*command, "--seed", "1"]) == 2
    err = capsys.readouterr().err
    assert "holds the checkpoints of a stopped run with other settings (seed 0 (this run: 1))" in err
    assert "--restart" in err and not (out / "report.md").exists()
    fake.calls.clear()
    assert main(command) == 0
    captured = capsys.readouterr()
    assert "hybrid-intent: reproduce: resuming the stopped run" in captured.err
    assert json.loads(captured.out)["reused_stages"] == ["simulate", "behaviour"]
    assert "simulate" not in fake.calls and (out / "report.md").exists()
    assert not (out / "stages").exists()  # the run is complete: its checkpoints are gone
    assert json.loads((out / "results.json").read_text())["reused_stages"] == ["simulate", "behaviour"]
    fake.calls.clear()
    assert main([*command, "--restart"]) == 0 and set(fake.calls) == set(STAGES)


# ---------------------------------------------------------------------------------------------------------------
# The real stages at the smallest scale that runs them all: stopped twice, resumed, the same tables.

TINY = StudyScale(name="tiny", n_drivers=2, out_of_family_drivers=1, session_hours=2 / 60, episode_seconds=60.0,
                  fit_steps=2, polish_steps=0, batch_size=2, emissions=(ONE_STEP,), svm_sizes=(200,),
                  baselines=BaselineConfig(svm_max_frames=300, rf_trees=5, cv_folds=2, lr_c=(1.0,),
                                           rf_min_samples_leaf=(10,), svm_c=(1.0,), n_jobs=1))
"""``n_jobs=1``: a forest predicting on two threads sums its trees' probabilities in the order the threads end, which
can flip a tie between two modes from one run to the next, stopped or not."""
TIMINGS = ("fit_seconds", "predict_seconds")


def _stop_in(monkeypatch, name: str):
    def stop(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(run, name, stop)


def _written(out: Path) -> dict:
    return {p.relative_to(out).as_posix(): p for p in sorted(out.rglob("*")) if p.is_file()}


@pytest.mark.slow
def test_a_run_stopped_after_its_first_stage_ends_with_the_tables_of_an_uninterrupted_run(tmp_path, monkeypatch):
    whole = tmp_path / "whole"
    report.write_study(run_study(TINY, out=whole), whole)
    out = tmp_path / "stopped"
    with monkeypatch.context() as patch:  # Ctrl-C in the second stage
        _stop_in(patch, "behaviour_tables")
        with pytest.raises(KeyboardInterrupt):
            run_study(TINY, out=out)
    assert sorted(_written(out)) == ["figures/feature_grid.png", "figures/mode_diagram.png", "stages/simulate.json",
                                     "stages/simulate.pkl"]
    simulated = Counter()
    simulate = run._simulate_populations
    monkeypatch.setattr(run, "_simulate_populations",
                        lambda *a: simulated.update(["simulate"]) or simulate(*a))
    with monkeypatch.context() as patch:  # resumed, and stopped again once the fits have ended
        _stop_in(patch, "population_tables")
        with pytest.raises(KeyboardInterrupt):
            run_study(TINY, out=out)
    files = _written(out)
    assert "tables/table_one.csv" in files and "tables/scenario_accuracy_driver_0.csv" in files
    assert "figures/hybrid_trace.png" in files and "tables/headline.csv" not in files
    assert "stages/out-of-family-drivers.pkl" in files and "report.md" not in files
    said = []
    result = run_study(TINY, out=out, notes=said.append)
    assert not simulated  # the datasets came from the checkpoint
    assert result.reused_stages == ["simulate", "behaviour", "default drivers", "out-of-family drivers"]
    assert said[0].startswith("resuming the stopped run")
    report.write_study(result, out)
    assert not (out / "stages").exists()
    ours, theirs = _written(out), _written(whole)
    assert ours.keys() == theirs.keys()
    tables = [name for name in ours if name.endswith(".csv")]
    # the one-step emission only: no cross-rate stage and none of its tables
    assert len(tables) == len([t for t in report.TABLES if not t.startswith("cross_rate")])
    for name in tables:
        a, b = pd.read_csv(ours[name]), pd.read_csv(theirs[name])
        a, b = a.drop(columns=[c for c in TIMINGS if c in a]), b.drop(columns=[c for c in TIMINGS if c in b])
        pd.testing.assert_frame_equal(a, b, check_exact=True, obj=name)
    ours, theirs = (json.loads((d / "results.json").read_text()) for d in (out, whole))
    assert ours.pop("reused_stages") == result.reused_stages and theirs.pop("reused_stages") == []
    assert ours.pop("stage_seconds").keys() == theirs.pop("stage_seconds").keys()
    assert ours == theirs
