"""Shared helpers for the benchmark scripts: machine description, timing, and result files.

Every benchmark writes a JSON file next to this one and appends a Markdown table to
``benchmarks/RESULTS.md``. Timings are medians over repeats; compile time is measured apart.
"""

from __future__ import annotations

import datetime as _dt
import json
import os
import platform
import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

BENCH_DIR = Path(__file__).resolve().parent
RESULTS_MD = BENCH_DIR / "RESULTS.md"


def machine_description() -> dict:
    """CPU model, core count, memory, Python, JAX and numpy versions, and the JAX devices."""
    import jax
    import numpy as np

    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    mem_gib = None
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemTotal"):
                    mem_gib = round(int(line.split()[1]) / 2**20, 1)
                    break
    except OSError:
        pass
    devices = jax.devices()
    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "memory_gib": mem_gib,
        "python": platform.python_version(),
        "jax": jax.__version__,
        "numpy": np.__version__,
        "backend": jax.default_backend(),
        "devices": f"{len(devices)} x {devices[0].device_kind}",
        "date": _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%d %H:%M UTC"),
    }


def time_call(fn: Callable[[], object], repeats: int = 5, min_time: float = 0.0) -> float:
    """Median wall time in seconds of ``fn()`` over ``repeats`` runs (``fn`` must block until done)."""
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
        if min_time and sum(times) > min_time and len(times) >= 2:
            break
    return statistics.median(times)


def write_json(name: str, payload: dict) -> Path:
    """Write ``payload`` atomically to ``benchmarks/<name>.json`` and return the path."""
    path = BENCH_DIR / f"{name}.json"
    fd, tmp = tempfile.mkstemp(dir=BENCH_DIR, suffix=".json.tmp")
    with os.fdopen(fd, "w") as fh:
        json.dump(payload, fh, indent=2)
    os.replace(tmp, path)
    return path


def markdown_table(header: list[str], rows: list[list[object]]) -> str:
    """A GitHub Markdown table from a header and rows of printable cells."""
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


def append_results(title: str, machine: dict, table: str, notes: str = "") -> None:
    """Append a dated section with the machine and ``table`` to ``benchmarks/RESULTS.md``."""
    header = "" if RESULTS_MD.exists() else "# Benchmark results\n\nAppended by the scripts in this folder.\n"
    m = machine
    section = (
        f"\n## {title} ({m['date']})\n\n"
        f"Machine: {m['cpu']}, {m['cores']} cores, {m['memory_gib']} GiB; Python {m['python']}, "
        f"JAX {m['jax']} ({m['backend']}, {m['devices']}), numpy {m['numpy']}.\n\n"
        f"{table}\n"
    )
    if notes:
        section += f"\n{notes}\n"
    with open(RESULTS_MD, "a") as fh:
        fh.write(header + section)
