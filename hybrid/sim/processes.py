"""Several processes, on one machine or many, as one JAX program (``jax.distributed``).

Every process runs the same command with the same arguments plus its own ``process_id``; process 0's machine
also hosts the coordinator, a small service JAX starts there that the others connect to at ``HOST:PORT``. Once
started, ``jax.devices()`` lists the devices of every process (``jax.local_devices()`` this process's own), a
mesh over ``jax.devices()`` spans them all, and collectives between processes are compiled by XLA (over Gloo
on CPUs, NCCL on GPUs). A single process needs none of this: ``start_processes()`` with nothing given and
nothing in the environment leaves JAX as it is.

The three settings come from the arguments or, for each one left out, from the environment:
``JAX_COORDINATOR_ADDRESS`` (the variable JAX itself reads), ``JAX_NUM_PROCESSES`` and ``JAX_PROCESS_ID``.

A stage every process runs ends at ``agree``: each says whether its part failed (``attempt`` catches the error),
and every process raises together, its own error or ``ProcessFailed`` naming the others, so none waits forever.
"""

from __future__ import annotations

import os
from typing import NamedTuple

import numpy as np

ENVIRONMENT = {
    "coordinator": "JAX_COORDINATOR_ADDRESS",
    "num_processes": "JAX_NUM_PROCESSES",
    "process_id": "JAX_PROCESS_ID",
}
"""The environment variable read for each setting left out."""


class ProcessGroup(NamedTuple):
    """Where this process stands among the processes of one run."""

    index: int
    """This process's id, ``0 <= index < count``; process 0 writes what the run writes once."""
    count: int
    """The number of processes in the run (1: a single process)."""
    coordinator: str | None = None
    """``HOST:PORT`` of the coordinator (None for a single process)."""

    @property
    def is_first(self) -> bool:
        return self.index == 0


SINGLE_PROCESS = ProcessGroup(0, 1)


def parse_coordinator(address: str, name: str = "coordinator") -> str:
    """``address`` checked as ``HOST:PORT`` (a port in 1..65535); a ``ValueError`` naming ``name`` otherwise."""
    host, sep, port = str(address).rpartition(":")
    if not sep or not host or not port.isdigit() or not 1 <= int(port) <= 65535:
        raise ValueError(f"{name} must be HOST:PORT with a port in 1..65535, got {address!r}")
    return f"{host}:{int(port)}"


def process_settings(coordinator: str | None = None, num_processes: int | None = None,
                     process_id: int | None = None, environ=None) -> ProcessGroup:
    """The run's process group from the arguments and, for those left out, the environment (``ENVIRONMENT``).

    Nothing given anywhere: a single process. A coordinator needs ``num_processes`` and ``process_id``, and they
    need it; a ``ValueError`` names the argument (or variable) that is missing or out of range.
    """
    environ = os.environ if environ is None else environ
    given = {"coordinator": coordinator, "num_processes": num_processes, "process_id": process_id}
    where = {}
    for key, value in given.items():
        if value is None and environ.get(ENVIRONMENT[key], "") != "":
            given[key] = environ[ENVIRONMENT[key]]
            where[key] = ENVIRONMENT[key]
    label = {key: where.get(key, key) for key in given}
    if given["coordinator"] is None and given["num_processes"] in (None, 1, "1") and given["process_id"] in (
            None, 0, "0"):
        return SINGLE_PROCESS
    missing = [label[key] for key, value in given.items() if value is None]
    if missing:
        variables = ", ".join(ENVIRONMENT[key] for key, value in given.items() if value is None)
        raise ValueError(f"several processes need a coordinator, num_processes and process_id; missing: "
                         f"{', '.join(missing)} (or set {variables})")
    address = parse_coordinator(given["coordinator"], label["coordinator"])
    count = _integer(given["num_processes"], label["num_processes"])
    index = _integer(given["process_id"], label["process_id"])
    if count < 1:
        raise ValueError(f"{label['num_processes']} must be >= 1, got {count}")
    if not 0 <= index < count:
        raise ValueError(f"{label['process_id']} must be in 0..{count - 1} for {count} processes, got {index}")
    return ProcessGroup(index, count, address)


def _integer(value, name: str) -> int:
    try:
        number = int(str(value).strip())
    except ValueError:
        raise ValueError(f"{name} must be an integer, got {value!r}") from None
    return number


def start_processes(coordinator: str | None = None, num_processes: int | None = None,
                    process_id: int | None = None, timeout_s: int = 300) -> ProcessGroup:
    """Join this process to the run's process group (``process_settings``) and return the group.

    A single process returns ``SINGLE_PROCESS`` without touching JAX. Several call
    ``jax.distributed.initialize``, which must happen before JAX computes anything; each waits up to
    ``timeout_s`` [s] for the others. Calling it again in the same process returns the group already started.
    """
    group = process_settings(coordinator, num_processes, process_id)
    if group.count == 1:
        return group
    import jax

    if jax.distributed.is_initialized():
        return ProcessGroup(jax.process_index(), jax.process_count(), group.coordinator)
    jax.distributed.initialize(group.coordinator, num_processes=group.count, process_id=group.index,
                               initialization_timeout=timeout_s)
    return group


def current_processes() -> ProcessGroup:
    """The process group JAX runs in now (``SINGLE_PROCESS`` unless ``start_processes`` started several)."""
    import jax

    if not jax.distributed.is_initialized():
        return SINGLE_PROCESS
    return ProcessGroup(jax.process_index(), jax.process_count())


class ProcessFailed(RuntimeError):
    """Another process of the run failed, so this one stopped too (what it wrote is kept for a resumed run)."""


def attempt(function, *args):
    """``function(*args)``'s exception, or None where it returned."""
    try:
        function(*args)
    except Exception as err:  # any failure: handed to agree, which raises it
        return err
    return None


def agree(processes: ProcessGroup, error: Exception | None, stage: str, value: int = 0) -> np.ndarray:
    """Meet the run's other processes after ``stage`` and raise if any failed: ``error`` itself (this process's
    failure, or None) or ``ProcessFailed`` naming the others. Returns every process's ``value``, ``[N]``.

    The meeting is one all-gather over every device of the run (``multihost_utils.process_allgather``, a program
    XLA compiles with its collectives), which every process must reach, failed or not. One process: no meeting.
    """
    if processes.count == 1:
        if error is not None:
            raise error
        return np.asarray([value])
    from jax.experimental import multihost_utils

    gathered = np.asarray(multihost_utils.process_allgather(np.asarray([error is not None, value], np.int32)))
    gathered = gathered.reshape(processes.count, 2)
    if error is not None:
        raise error
    failed = np.flatnonzero(gathered[:, 0]).tolist()
    if failed:
        raise ProcessFailed(f"process(es) {failed} of {processes.count} failed while {stage} (see their output); "
                            f"process {processes.index} stopped too; run again to resume")
    return gathered[:, 1]
