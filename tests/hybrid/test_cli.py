import json
import os
import subprocess
import sys

import numpy as np
import pytest

from dynamics import VehicleParams, default_controller_params
from dynamics.state import PSI, PY
from hybrid.cli import main
from hybrid.sim.scheduled_drive import ModeSchedule, schedule_modes, scheduled_drive


def test_drive_command_writes_a_png_and_reports_the_lane_change(tmp_path, capsys):
    out = tmp_path / "figs" / "drive.png"
    assert main(["drive", "--out", str(out), "--settle", "3"]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    summary = json.loads(capsys.readouterr().out)
    assert abs(summary["final_lateral_error_m"]) < 0.1
    assert abs(summary["final_heading_deg"]) < 0.5
    assert summary["peak_lateral_accel_mps2"] == pytest.approx(summary["quintic_peak_lateral_accel_mps2"], rel=0.2)
    assert list(tmp_path.joinpath("figs").iterdir()) == [out]  # no temporary files left behind


def test_drive_command_rejects_bad_arguments(tmp_path, capsys):
    assert main(["drive", "--out", str(tmp_path / "drive.jpg")]) == 2
    assert "--out must name a .png file" in capsys.readouterr().err
    with pytest.raises(SystemExit) as err:
        main(["drive", "--speed", "-3"])
    assert err.value.code == 2
    assert "expected a finite value > 0" in capsys.readouterr().err


def test_python_dash_m_hybrid_runs_and_keeps_compiled_programs(tmp_path):
    env = {**os.environ, "HYBRID_INTENT_JAX_CACHE": str(tmp_path / "cache")}
    command = [sys.executable, "-m", "hybrid", "drive", "--out", str(tmp_path / "d.png"), "--settle", "1"]
    res = subprocess.run(command, capture_output=True, text=True, env=env, check=True)
    assert json.loads(res.stdout)["finite"] is True
    assert any((tmp_path / "cache").iterdir())
    res = subprocess.run([sys.executable, "-m", "hybrid", "--help"], capture_output=True, text=True, check=True)
    assert "drive" in res.stdout


def test_scheduled_drive_goes_through_the_modes():
    schedule = ModeSchedule(keep=1.0, prepare=1.0, change=4.0, settle=2.0)
    modes = np.asarray(schedule_modes(schedule))
    assert list(np.unique(modes[:60])) == [0] and list(np.unique(modes[60:120])) == [1]
    assert list(np.unique(modes[120:360])) == [2] and list(np.unique(modes[360:])) == [0]
    vehicle = VehicleParams()
    result = scheduled_drive(vehicle, default_controller_params(vehicle), schedule=schedule)
    x = np.asarray(result.states)
    assert x.shape == (481, 8) and np.all(np.isfinite(x))
    assert abs(x[-1, PY] - 1.5 * 3.7) < 0.1 and abs(x[-1, PSI]) < np.radians(0.5)
    assert x[110, PY] > 1.85 + 0.2  # PREPARE drifted toward the left lane before the change


def _simulate_command(out, *extra):
    return [sys.executable, "-m", "hybrid", "simulate", "--drivers", "2", "--hours", "0.01", "--sessions", "1",
            "--episode-seconds", "9", "--chunk-episodes", "2", "--out", str(out), *extra]


def test_simulate_command_writes_a_dataset_sharded_over_the_cores_and_resumes(tmp_path):
    from hybrid.data.dataset_io import load_dataset

    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    env["HYBRID_INTENT_JAX_CACHE"] = str(tmp_path / "cache")
    out = tmp_path / "data"
    res = subprocess.run(_simulate_command(out, "--devices", "3"), capture_output=True, text=True, env=env)
    assert res.returncode == 0, res.stderr
    assert "simulating" in res.stderr  # the progress bar
    # 0.01 h per driver in 9-s episodes: 4 episodes each, 8 in all, in chunks of 2
    assert "8 episodes" in res.stdout and "on 3 device(s)" in res.stdout and "0 chunks resumed" in res.stdout
    assert "driver 0 (" in res.stdout and "driver 1 (" in res.stdout
    data = load_dataset(out)
    assert data.n_episodes == 8 and list(data.drivers()) == [0, 1]

    # Default: one device per core this process may use; the finished run is resumed, not redone.
    res = subprocess.run(_simulate_command(out, "--no-progress"), capture_output=True, text=True, env=env)
    assert res.returncode == 0, res.stderr
    assert "simulating" not in res.stderr
    assert f"on {len(os.sched_getaffinity(0))} device(s)" in res.stdout and "4 chunks resumed" in res.stdout

    res = subprocess.run(_simulate_command(out, "--no-resume"), capture_output=True, text=True, env=env)
    assert res.returncode == 2 and res.stderr.startswith("hybrid-intent: error:")


def test_simulate_command_takes_the_episodes_per_device_and_checks_them(tmp_path):
    from hybrid.data.dataset_io import load_dataset

    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    env["HYBRID_INTENT_JAX_CACHE"] = str(tmp_path / "cache")
    res = subprocess.run(_simulate_command(tmp_path / "d", "--devices", "1", "--per-device-batch", "3",
                                           "--no-progress"), capture_output=True, text=True, env=env)
    assert res.returncode == 0, res.stderr
    assert load_dataset(tmp_path / "d").n_episodes == 8  # calls of two chunks: blocks of 3 and of 1 padded to 3
    res = subprocess.run(_simulate_command(tmp_path / "e", "--per-device-batch", "0"), capture_output=True, text=True)
    assert res.returncode == 2 and "--per-device-batch" in res.stderr and not (tmp_path / "e").exists()


def test_simulate_command_names_a_bad_driver_count(tmp_path):
    res = subprocess.run(_simulate_command(tmp_path / "d", "--drivers", "9"), capture_output=True, text=True)
    assert res.returncode == 2
    assert "--drivers 9 exceeds the 5 drivers of the 'default' population" in res.stderr
