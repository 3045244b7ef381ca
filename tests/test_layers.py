"""The package's layers: import-linter's contracts hold, a wrong arrow breaks them, metrics loads without JAX."""

import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LINT = Path(sys.executable).with_name("lint-imports")


def lint_imports(cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([str(LINT)], cwd=cwd, capture_output=True, text=True, timeout=300)


def test_contracts_hold():
    run = lint_imports(ROOT)
    assert run.returncode == 0, run.stdout + run.stderr


def test_an_arrow_up_the_layers_breaks_the_build(tmp_path):
    for package in ("dynamics", "estimation", "hybrid"):
        shutil.copytree(ROOT / package, tmp_path / package, ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(ROOT / "pyproject.toml", tmp_path / "pyproject.toml")
    assert lint_imports(tmp_path).returncode == 0
    modes = tmp_path / "hybrid" / "core" / "modes.py"
    modes.write_text(modes.read_text() + "\nfrom hybrid.study import report  # noqa: E402\n")
    run = lint_imports(tmp_path)
    assert run.returncode != 0
    assert "hybrid.core is not allowed to import hybrid.study" in run.stdout
    assert "hybrid.core.modes -> hybrid.study.report" in run.stdout


def test_metrics_needs_no_jax():
    code = "import sys, hybrid.metrics; print(sorted(m for m in sys.modules if m.split('.')[0] in ('jax', 'dynamics')))"
    run = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    assert run.stdout.strip() == "[]"
