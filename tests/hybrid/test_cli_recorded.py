"""``hybrid-intent fit-recorded`` end to end on a small highD recording written here: every promised file exists
and is valid, the padded whole-episode posterior equals the unpadded one, and bad input gets a clear error and
exit code 2."""

import json

import numpy as np
import pandas as pd
import pytest

from hybrid.cli import main
from hybrid.highd import read_highd
from hybrid.model import HybridModel
from hybrid.recorded import feature_inputs
from tests.hybrid.test_import_highd import write_recording

PNG = b"\x89PNG\r\n\x1a\n"
FAST = ["--window", "2", "--steps", "2", "--polish-steps", "0", "--batch-size", "4"]


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    root = tmp_path_factory.mktemp("fit_recorded")
    prefix = write_recording(root / "highd")
    out = root / "out"
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("HYBRID_INTENT_JAX_CACHE", "off")
        code = main(["fit-recorded", "--highd", str(prefix.parent), "--max-figures", "1", "--out", str(out), *FAST])
    return code, prefix, out


def test_fit_recorded_writes_every_promised_file(run):
    code, prefix, out = run
    assert code == 0
    dataset = read_highd(prefix)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["schema"] == "hybrid-intent/fit-recorded"
    assert summary["fit"]["objective"] == "supervised" and summary["modes"] == ["KEEP", "PREPARE", "CHANGE"]
    ev = summary["evaluation"]
    assert ev["n_lane_changes"] == 2 and 0 <= ev["n_detected"] <= 2  # one change in each direction
    assert ev["keep_hours"] > 0 and ev["false_alarms_per_hour"] is not None
    for key in ("model", "posterior", "lane_changes", "anticipation", "summary", "summary_markdown"):
        assert (out / summary["files"][key].split("/")[-1]).is_file(), key

    model = HybridModel.load(out / "model.npz")
    assert model.config.dt == pytest.approx(1 / 25) and model.graph.allowed[0, 2]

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


def test_bad_input_gets_a_clear_error_and_exit_code_2(tmp_path, capsys, run):
    _, prefix, _ = run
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
    assert "01_tracks.csv" in err and "laneId" in err

    assert main(["fit-recorded", "--highd", str(prefix), "--window", "60", "--out", str(tmp_path / "out")]) == 2
    assert "no episode is as long as a window of 60 s" in capsys.readouterr().err

    assert main(["fit-recorded", "--ngsim", str(missing), "--recordings", "1", "--out", str(tmp_path / "o")]) == 2
    assert "--recordings and --direction select highD" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exit_info:
        main(["fit-recorded", "--out", str(tmp_path / "out")])
    assert exit_info.value.code == 2
    assert "one of the arguments --highd --ngsim is required" in capsys.readouterr().err
