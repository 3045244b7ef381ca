"""``fit-recorded --emission switching`` and ``apply`` of its model end to end on the small highD recording of
``test_import_highd`` (25 Hz): the model file says it is a switching model, the applied posterior equals the fit's,
and a likelihood temperature other than 1 is refused with a clear message."""

import json

import numpy as np
import pandas as pd
import pytest

from hybrid.cli import main
from hybrid.models.hybrid_model import HybridModel
from tests.hybrid.conftest import FIT_RECORDED_FAST
from tests.hybrid.test_import_highd import write_recording


@pytest.fixture(scope="module")
def switching_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("switching")
    prefix = write_recording(root / "highd")
    out, applied = root / "fit", root / "applied"
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("HYBRID_INTENT_JAX_CACHE", "off")
        assert main(["fit-recorded", "--highd", str(prefix.parent), "--emission", "switching", "--max-figures", "0",
                     "--out", str(out), *FIT_RECORDED_FAST]) == 0
        assert main(["apply", "--model", str(out / "model.npz"), "--highd", str(prefix.parent), "--any-frame-rate",
                     "--max-figures", "0", "--out", str(applied)]) == 0
    return prefix, out, applied


def test_switching_fit_and_apply_agree(switching_run):
    _, out, applied = switching_run
    model = HybridModel.load(out / "model.npz")
    assert model.config.emission == "switching" and model.config.dt == pytest.approx(1 / 25)
    assert model.innovation_temperature is not None and np.isfinite(model.innovation_temperature)
    fitted = pd.read_parquet(out / "posterior.parquet")
    again = pd.read_parquet(applied / "posterior.parquet")
    columns = [c for c in fitted.columns if c.startswith(("filtered_", "smoothed_"))]
    assert len(columns) == 6
    np.testing.assert_allclose(again[columns].to_numpy(), fitted[columns].to_numpy(), atol=1e-6)
    np.testing.assert_allclose(fitted[columns[:3]].sum(axis=1), 1.0, atol=1e-5)
    summary = json.loads((applied / "summary.json").read_text())
    assert summary["evaluated_on"] == "applied"
    # fitted on these files' rounding (read from their decimals): applying adds none, and both summaries say so
    assert model.measurement_rounding_std == tuple(summary["measurement_rounding_std"]) != (0.0, 0.0)
    for folder in (out, applied):
        assert "Measurement noise: includes the rounding of the lateral position" in (folder / "summary.md").read_text()


def test_a_temperature_for_the_switching_model_is_refused(switching_run, tmp_path, capsys):
    prefix, out, _ = switching_run
    code = main(["apply", "--model", str(out / "model.npz"), "--highd", str(prefix.parent), "--any-frame-rate",
                 "--likelihood-temperature", "3", "--max-figures", "0", "--out", str(tmp_path / "hot")])
    assert code != 0
    assert "likelihood_temperature" in capsys.readouterr().err


def test_fit_recorded_refuses_a_temperature_for_the_switching_emission_before_reading(tmp_path, capsys):
    code = main(["fit-recorded", "--highd", str(tmp_path / "nowhere"), "--emission", "switching",
                 "--likelihood-temperature", "2", "--out", str(tmp_path / "out")])
    assert code != 0
    assert "--likelihood-temperature" in capsys.readouterr().err


def test_a_switching_model_applies_at_another_rate_and_a_one_step_model_does_not(switching_run):
    _, out, _ = switching_run
    model = HybridModel.load(out / "model.npz")
    fast = model.at_time_step(1 / 60)
    assert fast.config.dt == pytest.approx(1 / 60) and model.config.dt == pytest.approx(1 / 25)
    assert fast.params is model.params and model.at_time_step(1 / 25) is model
    with pytest.raises(ValueError, match="one-step"):
        HybridModel(dt=1 / 25).at_time_step(1 / 60)


def test_fit_recorded_reports_on_test_recordings_at_their_own_frame_rate(switching_run, tmp_path):
    """``fit-recorded --test`` with test recordings of another rate (here the same rows declared at 30 Hz)
    applies the fitted switching model at the test data's step, as ``apply`` does: the two posteriors agree
    (run at the training step of 1/25 s instead, they do not)."""
    prefix, _, _ = switching_run
    test = write_recording(tmp_path / "test", number=2, frame_rate=30.0)
    out, applied = tmp_path / "fit", tmp_path / "applied"
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("HYBRID_INTENT_JAX_CACHE", "off")
        assert main(["fit-recorded", "--highd", str(prefix.parent), "--test", str(test.parent), "--any-frame-rate",
                     "--emission", "switching", "--max-figures", "0", "--out", str(out), *FIT_RECORDED_FAST]) == 0
        assert main(["apply", "--model", str(out / "model.npz"), "--highd", str(test.parent), "--any-frame-rate",
                     "--max-figures", "0", "--out", str(applied)]) == 0
    on_test = pd.read_parquet(out / "posterior.parquet")
    again = pd.read_parquet(applied / "posterior.parquet")
    columns = [c for c in on_test.columns if c.startswith("filtered_")]
    np.testing.assert_allclose(on_test["time"], again["time"])
    np.testing.assert_allclose(on_test[columns].to_numpy(), again[columns].to_numpy(), atol=1e-6)
    assert json.loads((out / "summary.json").read_text())["evaluated_on"] == "test"
