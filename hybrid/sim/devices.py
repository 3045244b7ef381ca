"""One JAX CPU device per core, so that the simulator's sharded batches use every core of a CPU."""

from __future__ import annotations

import os
import sys


def available_cores() -> int:
    """The cores this process may run on (its CPU affinity where the system has one)."""
    if hasattr(os, "sched_getaffinity"):
        return len(os.sched_getaffinity(0))
    return os.cpu_count() or 1


def use_host_devices(count: int | None = None) -> int:
    """Give JAX ``count`` CPU devices (default: one per core this process may run on); returns the count in use.

    JAX finds a single CPU device, which runs one batch of episodes at a time on one core (a second core then
    adds next to nothing: benchmarks/RESULTS.md); the simulator shards its episodes over every device, so one
    device per core is what makes a CPU's cores work together. Call before JAX runs anything: afterwards the
    device count is fixed, and a different ``count`` is reported on stderr and ignored.
    """
    import jax

    if count is None and "xla_force_host_platform_device_count" in os.environ.get("XLA_FLAGS", ""):
        return len(jax.devices("cpu"))
    wanted = available_cores() if count is None else int(count)
    try:
        jax.config.update("jax_num_cpu_devices", wanted)
    except RuntimeError:
        have = len(jax.devices("cpu"))
        if count is not None and have != wanted:
            print(f"hybrid-intent: warning: {wanted} CPU devices asked for, but JAX already runs with {have}; "
                  "call use_host_devices before JAX computes anything", file=sys.stderr)
        return have
    return wanted
