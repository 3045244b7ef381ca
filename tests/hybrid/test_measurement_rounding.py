"""The rounding of a recording's lateral measurements: found from the files' decimals, carried into the switching
emission's measurement noise when a model is applied, saved with a model fitted on rounded data."""

import numpy as np
import pandas as pd
import pytest

from hybrid.data.recorded.highd import read_highd
from hybrid.data.recorded.rounding import decimal_step, rounding_std
from hybrid.models.hybrid_model import HybridModel
from hybrid.study.apply import model_for
from hybrid.study.recorded_fit import recorded_model
from tests.hybrid.test_durations import rewritten
from tests.hybrid.test_import_highd import write_recording


def test_decimal_steps_by_hand():
    assert decimal_step([1.25, 3.5, -0.75]) == 0.01
    assert decimal_step([2.0, -3.0, 40.0]) == 1.0
    assert decimal_step([0.1, 0.3, 412.7]) == pytest.approx(0.1)
    assert decimal_step([412.37, 0.01, np.nan]) == pytest.approx(0.01)  # NaN (absent) ignored
    assert decimal_step(np.random.default_rng(0).normal(size=100)) == 0.0  # written in full
    assert decimal_step([np.nan]) == 0.0 and decimal_step([]) == 0.0


def test_rounding_std_against_rounded_samples():
    rng = np.random.default_rng(1)
    y, h = rng.uniform(0, 40, 200_000), rng.uniform(1.5, 2.5, 200_000)
    centre_error = (np.round(y, 2) + np.round(h, 2) / 2) - (y + h / 2)
    assert np.std(centre_error) == pytest.approx(rounding_std(0.01, 0.01, weights=(1.0, 0.5)), rel=0.01)
    assert rounding_std(0.01) == pytest.approx(0.01 / np.sqrt(12))
    assert rounding_std(0.0) == 0.0


def written(folder, **options):
    """A test recording whose lateral positions and velocities are not round numbers, written with ``options``."""
    prefix = write_recording(folder)
    tracks = pd.read_csv(f"{prefix}_tracks.csv")
    rng = np.random.default_rng(2)
    for column in ("y", "yVelocity"):
        tracks[column] += rng.uniform(-0.05, 0.05, len(tracks))
    tracks.to_csv(f"{prefix}_tracks.csv", index=False, **options)
    return prefix


def test_highd_reader_says_how_its_files_round(tmp_path):
    assert read_highd(written(tmp_path / "full")).meta["lateral_rounding_std"] == [0.0, 0.0]  # nothing rounded
    two = read_highd(written(tmp_path / "two", float_format="%.2f"))  # as highD writes
    position, velocity = two.meta["lateral_rounding_std"]
    assert position == pytest.approx(0.01 * np.sqrt(1.25 / 12)) and velocity == pytest.approx(0.01 / np.sqrt(12))
    assert recorded_model(two, emission="switching").measurement_rounding_std == (position, velocity)


def noise(model):
    motion = model.params.log_motion
    return float(np.exp(motion.position_noise_std)), float(np.exp(motion.velocity_noise_std))


def test_the_rounding_adds_only_what_the_model_lacks():
    model = HybridModel(emission="switching")
    py, pv = noise(model)
    twin = model.with_measurement_rounding(0.003, 0.002)
    assert noise(twin)[0] ** 2 == pytest.approx(py**2 + 0.003**2, rel=1e-5)
    assert noise(twin)[1] ** 2 == pytest.approx(pv**2 + 0.002**2, rel=1e-5)
    assert twin.measurement_rounding_std == (0.003, 0.002) and model.measurement_rounding_std == (0.0, 0.0)
    assert noise(model) == (py, pv)  # the original is left as it was
    again = twin.with_measurement_rounding(0.003, 0.001)  # already included: nothing more
    assert noise(again) == pytest.approx(noise(twin)) and again.measurement_rounding_std == (0.003, 0.002)
    coarser = twin.with_measurement_rounding(0.005, 0.002)
    assert noise(coarser)[0] ** 2 == pytest.approx(py**2 + 0.005**2, rel=1e-5)
    assert twin.params.guard is model.params.guard  # the rest is shared


def test_bad_rounding_is_named():
    with pytest.raises(ValueError, match="only the 'switching' emission has measurement noise"):
        HybridModel().with_measurement_rounding(0.003, 0.002)
    for bad in (-1e-3, float("nan"), "3 mm", True):
        with pytest.raises(ValueError, match="position_std must be a finite number >= 0"):
            HybridModel(emission="switching").with_measurement_rounding(bad, 0.0)


def test_applied_models_take_the_datas_rounding(tmp_path):
    data = read_highd(written(tmp_path / "two", float_format="%.2f"))
    exact = HybridModel(emission="switching")
    applied = model_for(exact, data)
    assert applied.measurement_rounding_std == tuple(data.meta["lateral_rounding_std"])
    assert noise(applied)[0] ** 2 == pytest.approx(noise(exact)[0] ** 2 + data.meta["lateral_rounding_std"][0] ** 2,
                                                   rel=1e-5)
    fitted_on_it = recorded_model(data, emission="switching")  # its noise includes the rounding: none added
    assert noise(model_for(fitted_on_it, data)) == pytest.approx(noise(fitted_on_it))
    assert model_for(HybridModel(dt=data.dt), data).measurement_rounding_std == (0.0, 0.0)  # one-step: untouched


def test_model_files_keep_the_rounding_and_older_ones_load_without(tmp_path):
    model = HybridModel(emission="switching").with_measurement_rounding(0.003, 0.002)
    path = model.save(tmp_path / "m.npz")
    loaded = HybridModel.load(path)
    assert loaded.measurement_rounding_std == (0.003, 0.002)
    assert noise(loaded) == pytest.approx(noise(model))

    def as_version_6(header, arrays):
        header["schema_version"] = 6
        del header["measurement_rounding_std"]

    assert HybridModel.load(rewritten(path, tmp_path / "v6.npz", as_version_6)).measurement_rounding_std == (0, 0)
    for bad in ([0.003], [-1.0, 0.0], None, ["a", 0.0]):
        def edit(header, arrays, bad=bad):
            header["measurement_rounding_std"] = bad

        with pytest.raises(ValueError, match="the header's measurement_rounding_std must be two numbers >= 0"):
            HybridModel.load(rewritten(path, tmp_path / "bad.npz", edit))
