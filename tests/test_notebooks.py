"""The notebooks run top to bottom without an error (the reproduction at its ``test`` scale).

Each notebook runs in a fresh ``python3`` kernel of this interpreter, in a temporary folder (nothing is written to
the checkout), with the checkout first on the kernel's path. The two kernels share a JAX compilation cache in that
folder, so programs both notebooks compile are compiled once.
"""

from __future__ import annotations

import os
from pathlib import Path

import ipykernel  # noqa: F401  (the kernel the notebooks run in: part of the test extra, never skipped)
import nbclient
import nbformat
import pytest

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOKS = ROOT / "notebooks"
CELL_TIMEOUT = 900  # seconds; compilation dominates on a small CPU


@pytest.fixture(scope="module")
def jax_cache(tmp_path_factory):
    return tmp_path_factory.mktemp("jax-cache")


def run_notebook(name: str, cwd: Path, monkeypatch, cache: Path):
    """Execute ``notebooks/<name>`` in ``cwd``; returns the executed notebook (an error in a cell raises)."""
    monkeypatch.setenv("HYBRID_INTENT_NOTEBOOK_SCALE", "test")
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join(filter(None, (str(ROOT), os.environ.get("PYTHONPATH")))))
    monkeypatch.setenv("JAX_COMPILATION_CACHE_DIR", str(cache))
    notebook = nbformat.read(NOTEBOOKS / name, as_version=4)
    client = nbclient.NotebookClient(
        notebook, timeout=CELL_TIMEOUT, kernel_name="python3", resources={"metadata": {"path": str(cwd)}}
    )
    client.execute()
    return notebook


def outputs(notebook, kind: str) -> list:
    return [o for cell in notebook.cells if cell.cell_type == "code" for o in cell.get("outputs", [])
            if kind in o.get("data", {})]


@pytest.mark.slow
@pytest.mark.parametrize("name", ["quickstart.ipynb", "reproduce_paper.ipynb"])
def test_notebook_runs(name, tmp_path, monkeypatch, jax_cache):
    committed = nbformat.read(NOTEBOOKS / name, as_version=4)
    assert all(not c.get("outputs") and c.get("execution_count") is None for c in committed.cells
               if c.cell_type == "code"), f"{name} is committed with outputs; clear them"
    executed = run_notebook(name, tmp_path, monkeypatch, jax_cache)
    errors = [o for c in executed.cells for o in c.get("outputs", []) if o.get("output_type") == "error"]
    assert not errors
    assert outputs(executed, "image/png"), f"{name} drew no figure inline"
