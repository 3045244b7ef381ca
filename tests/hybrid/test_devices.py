"""One JAX CPU device per core: set before JAX computes, reported (not silently dropped) after."""

import os
import subprocess
import sys

from hybrid.sim.devices import available_cores


def _run(code: str) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True)


def test_one_device_per_core_by_default_or_as_asked():
    res = _run("from hybrid.sim.devices import use_host_devices\n"
               "n = use_host_devices()\nimport jax\nprint(n, len(jax.devices('cpu')))")
    assert res.stdout.split() == [str(available_cores())] * 2
    res = _run("from hybrid.sim.devices import use_host_devices\n"
               "n = use_host_devices(3)\nimport jax\nprint(n, len(jax.devices('cpu')))")
    assert res.stdout.split() == ["3", "3"]


def test_a_count_asked_for_too_late_is_reported():
    res = _run("import jax, jax.numpy as jnp\njnp.zeros(1).block_until_ready()\n"
               "from hybrid.sim.devices import use_host_devices\nprint(use_host_devices(3))")
    assert res.stdout.strip() == "1"
    assert "3 CPU devices asked for, but JAX already runs with 1" in res.stderr
    res = _run("import jax, jax.numpy as jnp\njnp.zeros(1).block_until_ready()\n"
               "from hybrid.sim.devices import use_host_devices\nprint(use_host_devices())")
    assert res.stdout.strip() == "1" and "asked for" not in res.stderr
