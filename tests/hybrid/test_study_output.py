"""What a run of the study leaves behind: ``write_study`` never leaves a folder that looks complete after an
interruption, and the warnings of a run land in its report, not on the terminal."""

from __future__ import annotations

import json
import warnings
from types import SimpleNamespace

import pandas as pd
import pytest

import hybrid.study.report as report
import hybrid.study.run as run
from hybrid.study.protocol import QUICK_SCALE
from hybrid.study.run import StudyResult, run_study

SKLEARN_DELAYED = ("`sklearn.utils.parallel.Parallel` needs to be used in conjunction with "
                   "`sklearn.utils.parallel.delayed` instead of `joblib.delayed` to correctly propagate the "
                   "scikit-learn configuration to the joblib workers.")
FOLDS = "LR: 2 of 3 cross-validation folds lack frames of some mode (the training set holds too few)"
UNEXPECTED = "something nobody expected happened"


def _result(expected_warnings=()) -> StudyResult:
    """A ``StudyResult`` with just the tables ``write_study`` reads when its table and figure steps are faked."""
    headline = pd.DataFrame({"model": ["LR"], "accuracy_vs_label": [0.9]})
    table_one = pd.DataFrame({"quantity": ["t"], "mean": [1.0]}).set_index("quantity")
    return StudyResult(QUICK_SCALE, 0, None, None, {"headline": headline, "table_one": table_one},
                       {"simulate": 1.0}, {}, warnings=list(expected_warnings))


@pytest.fixture
def fake_writers(monkeypatch):
    """``write_study`` with two small tables and no figures (its own markers and ordering are what is tested)."""
    monkeypatch.setattr(report, "targets_table", lambda *a: pd.DataFrame({"target": ["x"], "met": [True]}))
    monkeypatch.setattr(report, "_table_files",
                        lambda result: {"headline": result.tables["headline"], "targets": result.tables["targets"]})
    monkeypatch.setattr(report, "write_figures", lambda result, out: {})


def _earlier_run(out):
    (out / "tables").mkdir(parents=True)
    (out / "tables" / "headline.csv").write_text("old\n")
    (out / "results.json").write_text('{"old": true}\n')
    (out / "report.md").write_text("# old report\n")


def test_write_study_interrupted_after_the_tables_leaves_no_markers(tmp_path, fake_writers, monkeypatch):
    _earlier_run(tmp_path)

    def stop(result, out):
        raise KeyboardInterrupt

    monkeypatch.setattr(report, "write_figures", stop)
    with pytest.raises(KeyboardInterrupt):
        report.write_study(_result(), tmp_path)
    # the new tables are there, but nothing says the folder holds a complete run
    assert (tmp_path / "tables" / "headline.csv").read_text() != "old\n"
    assert (tmp_path / "tables" / "targets.md").exists()
    assert not (tmp_path / "results.json").exists()
    assert not (tmp_path / "report.md").exists()


def test_write_study_writes_the_markers_last(tmp_path, fake_writers, monkeypatch):
    _earlier_run(tmp_path)
    order = []
    atomic_text = report.atomic_text

    def recording(path, text):
        order.append(path.name)
        return atomic_text(path, text)

    monkeypatch.setattr(report, "atomic_text", recording)
    written = report.write_study(_result(), tmp_path)
    assert order[-2:] == ["results.json", "report.md"]
    assert set(order[:-2]) == {"headline.csv", "headline.md", "targets.csv", "targets.md"}
    summary = json.loads((tmp_path / "results.json").read_text())
    assert "old" not in summary
    assert summary["files"] == sorted(["tables/headline.csv", "tables/headline.md", "tables/targets.csv",
                                       "tables/targets.md"])
    assert (tmp_path / "report.md").read_text().startswith("# The study, reproduced")
    assert set(written) == {*order}


def _fake_stages(monkeypatch, raise_warnings):
    """``run_study`` on fakes of every stage; the default drivers' stage calls ``raise_warnings()``."""
    data = SimpleNamespace(n_episodes=2, n_frames=10)
    monkeypatch.setattr(run, "_simulate_populations", lambda scale, seed, given, oof: (data, None))
    monkeypatch.setattr(run, "check_sessions", lambda data, name: None)
    monkeypatch.setattr(run, "behaviour_tables", lambda data: {"table_one": pd.DataFrame({"mean": [1.0]})})

    def evaluate(data, scale, seed, on_stage):
        on_stage("driver 0: baselines")
        raise_warnings()
        return "evaluation"

    monkeypatch.setattr(run, "evaluate_population", evaluate)
    monkeypatch.setattr(run, "population_tables", lambda *a, **k: {"frame_scores": None})
    monkeypatch.setattr(run, "headline_table", lambda *a: pd.DataFrame({"model": ["LR"]}))
    for name in ("individual_vs_global_table", "operating_curves_table", "operating_points_table",
                 "svm_cost_table", "test_sessions"):
        monkeypatch.setattr(run, name, lambda *a: None)
    monkeypatch.setattr(run, "cross_rate_tables", lambda *a, **k: {})


def _raise_all():
    for _ in range(3):
        warnings.warn(SKLEARN_DELAYED, UserWarning, stacklevel=1)
    warnings.warn(FOLDS, UserWarning, stacklevel=1)
    warnings.warn(UNEXPECTED, RuntimeWarning, stacklevel=1)


def test_expected_warnings_land_in_the_report_not_on_stderr(monkeypatch, capsys, tmp_path, fake_writers):
    _fake_stages(monkeypatch, _raise_all)
    shown_before, filters_before = warnings.showwarning, list(warnings.filters)
    result = run_study(QUICK_SCALE, progress=True)
    err = capsys.readouterr().err
    assert UNEXPECTED in err and "RuntimeWarning" in err
    assert "joblib" not in err and "lack frames" not in err
    # every time raised, not once per place
    assert result.warnings == [f"UserWarning: {SKLEARN_DELAYED}"] * 3 + [f"UserWarning: {FOLDS}"]
    assert warnings.showwarning is shown_before and warnings.filters == filters_before

    # the faked stages' tables (None) are not written
    result.tables = {k: v for k, v in result.tables.items() if v is not None}
    report.write_study(result, tmp_path)
    text = (tmp_path / "report.md").read_text()
    section = text[text.index("## Warnings"):text.index("## Figures")]
    assert f"- 3 x UserWarning: {SKLEARN_DELAYED}" in section
    assert f"- 1 x UserWarning: {FOLDS}" in section
    assert UNEXPECTED not in section
    summary = json.loads((tmp_path / "results.json").read_text())
    assert summary["warnings"] == [{"message": f"UserWarning: {SKLEARN_DELAYED}", "count": 3},
                                   {"message": f"UserWarning: {FOLDS}", "count": 1}]


def test_unexpected_warnings_reach_the_user_without_a_bar(monkeypatch):
    _fake_stages(monkeypatch, _raise_all)
    with pytest.warns(RuntimeWarning, match=UNEXPECTED) as caught:
        result = run_study(QUICK_SCALE, progress=False)
    assert [str(w.message) for w in caught] == [UNEXPECTED]
    assert len(result.warnings) == 4


def test_a_run_without_warnings_has_no_warnings_section(tmp_path, fake_writers):
    report.write_study(_result(), tmp_path)
    assert "## Warnings" not in (tmp_path / "report.md").read_text()


def test_warning_routing_is_undone_when_the_run_fails(monkeypatch):
    def fail():
        warnings.warn(FOLDS, UserWarning, stacklevel=1)
        raise ValueError("a stage failed")

    _fake_stages(monkeypatch, fail)
    shown_before, filters_before = warnings.showwarning, list(warnings.filters)
    with pytest.raises(ValueError, match="a stage failed"):
        run_study(QUICK_SCALE, progress=True)
    assert warnings.showwarning is shown_before and warnings.filters == filters_before
