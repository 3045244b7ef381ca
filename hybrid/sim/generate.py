"""Synthetic driver datasets: a session plan, simulation in chunks, and streaming to disk with resume.

The study's data were five drivers, two one-hour sessions each, at 60 Hz. ``session_plan`` lays out episodes the
same way (``episode = (driver * sessions + session) * episodes_per_session + i``); ``simulate_dataset`` runs a
plan in memory and ``generate_dataset`` streams it to a folder of Parquet chunks (``hybrid.data.dataset_io``), writing
one chunk while simulating the next, skipping the chunks an interrupted run already wrote. Episode ``e`` depends
only on the seed and ``e``, so chunking, resuming, the device count and the process count leave the data unchanged.

Several processes (``hybrid.sim.processes``, one ``jax.distributed`` run) write one dataset together: process ``i``
of ``N`` simulates the chunks ``i, i + N, ...`` on its own devices (``jax.local_devices()``; the simulation needs
no communication) and writes them as a single process would; at the end process 0 writes the one manifest
(``hybrid.data.dataset_io``). The processes meet only a few times (opening the folder, at the end), in an
all-gather over every device of the run that XLA compiles, which also tells each process whether the others
failed. They must all see the output folder (on several machines, a shared file system); a run checks this
before simulating.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import time
from concurrent.futures import ThreadPoolExecutor
from typing import NamedTuple

import jax
import numpy as np

from dynamics.params import VehicleParams
from dynamics.state import PSI, PY
from hybrid.data.dataset import EGO_CONTROL_COLUMNS, EGO_STATE_COLUMNS, Dataset, concatenate, neighbour_column
from hybrid.data.dataset_io import DatasetWriter, load_dataset
from hybrid.sim.config import SimulatorConfig
from hybrid.sim.drivers import DEFAULT_POPULATION, DriverTraits, stack_drivers
from hybrid.sim.execution import resolve_per_device_batch
from hybrid.sim.labelling import MAX_TRANSITIONS
from hybrid.sim.processes import ProcessFailed, ProcessGroup, agree, attempt, current_processes
from hybrid.sim.scenarios import MAX_NEIGHBOURS, scenario_columns
from hybrid.sim.simulator import simulate_batch_blocks


class SessionPlan(NamedTuple):
    """Which episode is driven by whom: ``[E]`` arrays ``episode``, ``driver``, ``session``."""

    episode: np.ndarray
    driver: np.ndarray
    session: np.ndarray


def session_plan(n_drivers: int, sessions_per_driver: int = 2, session_hours: float = 1.0,
                 episode_seconds: float = 60.0) -> SessionPlan:
    """Episodes of ``episode_seconds`` filling ``sessions_per_driver`` sessions of ``session_hours`` per driver."""
    for name, value in (("n_drivers", n_drivers), ("sessions_per_driver", sessions_per_driver)):
        if int(value) != value or value < 1:
            raise ValueError(f"{name} must be a positive integer, got {value!r}")
    if not (session_hours > 0 and episode_seconds > 0):
        raise ValueError(f"session_hours and episode_seconds must be > 0, got {session_hours!r}, {episode_seconds!r}")
    per_session = max(1, round(session_hours * 3600.0 / episode_seconds))
    n = n_drivers * sessions_per_driver * per_session
    episode = np.arange(n, dtype=np.int64)
    driver = (episode // (sessions_per_driver * per_session)).astype(np.int32)
    session = ((episode // per_session) % sessions_per_driver).astype(np.int32)
    return SessionPlan(episode, driver, session)


def _joined(pieces: list, get) -> np.ndarray:
    """``get(record)`` of every piece of consecutive episodes as one array (``[E, ...]``)."""
    parts = [np.asarray(get(r)) for r in pieces]
    return parts[0] if len(parts) == 1 else np.concatenate(parts)


def _frame_columns(plan: SessionPlan, pieces: list, dt: float) -> dict:
    """The per-frame columns (``E * T`` rows, episode after episode) of records ``pieces``."""

    def column(get):
        return _joined(pieces, get).reshape(-1)

    e, t = sum(r.modes.shape[0] for r in pieces), pieces[0].modes.shape[1]
    frames = {
        "episode": np.repeat(plan.episode, t),
        "frame": np.tile(np.arange(t, dtype=np.int32), e),
        "time": np.tile(np.arange(t) * dt, e),
    }
    for i, name in enumerate(EGO_STATE_COLUMNS):
        frames[name] = column(lambda r, i=i: r.states[..., i])
    for i, name in enumerate(EGO_CONTROL_COLUMNS):
        frames[name] = column(lambda r, i=i: r.controls[..., i])
    for m in range(MAX_NEIGHBOURS):
        def put(quantity, get, m=m):
            frames[neighbour_column(m, quantity)] = column(lambda r: get(r, m))

        put("present", lambda r, m: r.neighbour_present[..., m])
        put("x", lambda r, m: r.neighbour_positions[..., m, 0])
        put("y", lambda r, m: r.neighbour_positions[..., m, 1])
        put("vx", lambda r, m: r.neighbour_velocities[..., m, 0])
        put("vy", lambda r, m: r.neighbour_velocities[..., m, 1])
        put("measured", lambda r, m: r.measured[..., m])
        for j, q in enumerate(("meas_x", "meas_y", "meas_vx", "meas_vy")):
            put(q, lambda r, m, j=j: r.measurements[..., m, j])
        put("tracked", lambda r, m: r.tracked[..., m])
        for j, q in enumerate(("track_x", "track_y", "track_vx", "track_vy")):
            put(q, lambda r, m, j=j: r.track_means[..., m, j])
    frames["mode"] = column(lambda r: r.modes)
    frames["label"] = column(lambda r: r.labels)
    frames["driver"] = np.repeat(plan.driver, t)
    frames["session"] = np.repeat(plan.session, t)
    return frames


def _episode_columns(plan: SessionPlan, pieces: list, scenarios, config: SimulatorConfig) -> dict:
    """The per-episode columns (``E`` rows) of records ``pieces``: plan, hazards, manoeuvres and scenario."""
    e, t = sum(r.modes.shape[0] for r in pieces), pieces[0].modes.shape[1]
    dt = config.dt
    lane = np.floor(_joined(pieces, lambda r: r.states[..., PY]) / config.road.lane_width)
    collision, off_road = _joined(pieces, lambda r: r.collision), _joined(pieces, lambda r: r.off_road)
    collision_any = collision.any(axis=1)
    off_road_any = off_road.any(axis=1)
    transitions = _joined(pieces, lambda r: r.label_events.count)
    return {
        "episode": plan.episode,
        "driver": plan.driver,
        "session": plan.session,
        "n_frames": np.full(e, t, np.int64),
        "collision": collision_any,
        "collision_time": np.where(collision_any, collision.argmax(axis=1) * dt, np.nan),
        "off_road": off_road_any,
        "off_road_time": np.where(off_road_any, off_road.argmax(axis=1) * dt, np.nan),
        "n_lane_changes": (np.diff(lane, axis=1) != 0).sum(axis=1).astype(np.int32),
        "n_mode_transitions": np.asarray(transitions, np.int32),
        "labels_truncated": transitions > MAX_TRANSITIONS,
        "max_abs_heading": np.abs(_joined(pieces, lambda r: r.states[..., PSI])).max(axis=1),
        **scenario_columns(scenarios),
    }


def records_to_dataset(plan: SessionPlan, scenarios, records, config: SimulatorConfig, drivers: tuple) -> Dataset:
    """Flatten simulator output (``[E, T, ...]`` arrays) into a ``Dataset``.

    ``scenarios`` and ``records`` may also be lists of pieces of consecutive episodes (the blocks of
    ``simulate_batch_blocks``), joined here column by column: the data is copied once, not twice.
    """
    scenario_pieces = scenarios if isinstance(scenarios, list) else [scenarios]
    pieces = records if isinstance(records, list) else [records]
    scenarios = jax.tree_util.tree_map(lambda *a: np.concatenate(a), *scenario_pieces)
    meta = {
        "dt": config.dt,
        "n_neighbours": MAX_NEIGHBOURS,
        "road": config.road,
        "source": "simulated",
        "drivers": [d._asdict() for d in drivers],
    }
    return Dataset(_frame_columns(plan, pieces, config.dt), _episode_columns(plan, pieces, scenarios, config), meta)


def _chunks(plan: SessionPlan, episodes_per_chunk: int):
    for start in range(0, len(plan.episode), episodes_per_chunk):
        sl = slice(start, start + episodes_per_chunk)
        yield start // episodes_per_chunk, SessionPlan(plan.episode[sl], plan.driver[sl], plan.session[sl])


def _episode_rows(tree, start: int, stop: int):
    """Rows ``start:stop`` (clipped to the block) of every array of ``tree``, as views."""
    return jax.tree_util.tree_map(lambda a: a[max(start, 0):max(stop, 0)], tree)


def _simulated_chunks(chunks: list, key, population, config, vehicle, devices, progress,
                      per_device_batch: int | None = None):
    """Simulate ``chunks`` (``(index, SessionPlan)`` pairs), yielding ``(index, part, scenarios, records)``, the
    last two as lists of pieces (``records_to_dataset`` takes them).

    Enough chunks go into each ``simulate_batch_blocks`` call to give every device a block of ``per_device_batch``
    (default ``default_per_device_batch``) episodes: a chunk of 256 episodes alone keeps two CPU devices busy,
    however many there are. The chunks stay what they are on disk, whatever the device count. ``devices``
    defaults to this process's (``jax.local_devices()``); ``progress`` is False, True, or the bar's label.
    """
    n_devices = len(jax.local_devices() if devices is None else devices)
    episodes_per_chunk = max((len(part.episode) for _, part in chunks), default=1)
    per_device_batch = resolve_per_device_batch(per_device_batch, devices, config)
    per_call = max(1, -(-n_devices * per_device_batch // episodes_per_chunk))
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=len(chunks), desc=progress if isinstance(progress, str) else "simulating", unit="chunk")
    try:
        for start in range(0, len(chunks), per_call):
            group = chunks[start:start + per_call]
            episodes = np.concatenate([part.episode for _, part in group])
            driver_ids = np.concatenate([part.driver for _, part in group])
            blocks = simulate_batch_blocks(key, episodes, driver_ids, population, config, vehicle, devices,
                                           per_device_batch=per_device_batch)
            starts = np.cumsum([0] + [len(r.modes) for _, r in blocks])
            offset = 0
            for index, part in group:
                rows = (offset, offset + len(part.episode))
                offset = rows[1]
                # Views of the blocks that hold these episodes, no copy: records_to_dataset joins them.
                pieces = [_episode_rows(b, rows[0] - first, rows[1] - first)
                          for b, first, end in zip(blocks, starts[:-1], starts[1:], strict=True)
                          if first < rows[1] and end > rows[0]]
                yield index, part, [p[0] for p in pieces], [p[1] for p in pieces]
            del blocks
            if bar is not None:
                bar.update(len(group))
    finally:
        if bar is not None:
            bar.close()


def _check_plan_drivers(plan: SessionPlan, drivers: tuple) -> None:
    if not drivers or not all(isinstance(d, DriverTraits) for d in drivers):
        raise TypeError("drivers must be a non-empty tuple of DriverTraits")
    if len(plan.driver) and plan.driver.max() >= len(drivers):
        raise ValueError(f"the plan uses driver {plan.driver.max()}, but only {len(drivers)} drivers are given")


def simulate_dataset(seed: int, plan: SessionPlan, drivers: tuple = DEFAULT_POPULATION,
                     config: SimulatorConfig = SimulatorConfig(), vehicle: VehicleParams | None = None,
                     episodes_per_chunk: int = 256, devices=None, progress: bool = False) -> Dataset:
    """Simulate every episode of ``plan`` in memory (chunks of ``episodes_per_chunk`` at a time)."""
    _check_plan_drivers(plan, drivers)
    population = stack_drivers(drivers, vehicle, config.spec, config.dt)
    key = jax.random.key(seed)
    parts = []
    chunks = list(_chunks(plan, episodes_per_chunk))
    for _, part, scenarios, records in _simulated_chunks(chunks, key, population, config, vehicle, devices,
                                                         progress):
        parts.append(records_to_dataset(part, scenarios, records, config, drivers))
    return parts[0] if len(parts) == 1 else concatenate(parts)


def _summary(episodes, n_frames: int, dt: float) -> dict:
    """The run summary from an episode table (a pandas ``DataFrame``)."""
    n = len(episodes)
    per_driver = {
        int(d): {"episodes": len(g), "lane_changes": int(g["n_lane_changes"].sum()),
                 "collisions": int(g["collision"].sum())}
        for d, g in episodes.groupby("driver")
    } if n else {}
    return {
        "episodes": n,
        "frames": int(n_frames),
        "hours": n_frames * dt / 3600.0,
        "lane_changes": int(episodes["n_lane_changes"].sum()) if n else 0,
        "collision_free_fraction": float(1.0 - episodes["collision"].mean()) if n else float("nan"),
        "episodes_with_collision": int(episodes["collision"].sum()) if n else 0,
        "episodes_off_road": int(episodes["off_road"].sum()) if n else 0,
        "per_driver": per_driver,
    }


def summarise(dataset: Dataset) -> dict:
    """Episodes, hours, lane changes per driver, collisions and road departures of a simulated dataset."""
    return _summary(dataset.episodes_frame(), dataset.n_frames, dataset.dt)


def _return_freed_memory() -> None:
    """Hand the heap's freed pages back to the system (glibc's ``malloc_trim``; elsewhere nothing).

    glibc keeps the pages of a chunk's freed arrays in its per-thread arenas, so between chunks the process held
    about 400 MB it no longer used, and the peak resident memory of a stream was that much higher.
    """
    with contextlib.suppress(OSError, AttributeError, TypeError):
        ctypes.CDLL(ctypes.util.find_library("c")).malloc_trim(0)


def _check_shared(writer: DatasetWriter) -> None:
    if missing := writer.missing_progress():
        raise FileNotFoundError(
            f"{missing[0]} not found: the processes do not share {writer.root}; every process must write into the "
            "same folder (on several machines, a shared file system)")


def generate_dataset(root, seed: int, plan: SessionPlan, drivers: tuple = DEFAULT_POPULATION,
                     config: SimulatorConfig = SimulatorConfig(), vehicle: VehicleParams | None = None,
                     episodes_per_chunk: int = 256, devices=None, progress: bool = True, resume: bool = True,
                     per_device_batch: int | None = None, processes: ProcessGroup | None = None) -> dict:
    """Stream ``plan`` to ``root`` as Parquet chunks; returns the run summary.

    Chunks already in ``root`` from an interrupted run with the same seed and configuration are kept and
    skipped, and the temporary files of a write the interruption cut short are removed. Each chunk is written by
    a second thread while the next ones are simulated, so memory holds the chunks of at most two simulator calls
    (a call covers the chunks that fill every device's block, see ``_simulated_chunks``: one chunk of 256
    episodes on two CPU devices). ``devices`` (default: this process's, ``jax.local_devices()``) and
    ``per_device_batch`` go to ``simulate_batch_blocks``.

    ``processes`` (default ``hybrid.sim.processes.current_processes()``, a single process unless
    ``start_processes`` started several) is this process's place in the run: each of ``N`` processes calls
    ``generate_dataset`` with the same arguments, simulates every ``N``-th chunk, and all return once process 0
    has written the manifest (module docstring). The progress bar is process 0's.

    The manifest stores the summary of the data (episodes, frames, hours, lane changes, collisions, per driver),
    which is the same whoever wrote the chunks, so the folder is byte for byte the same for any device or process
    count and for a resumed run. The summary returned adds what describes the run: ``seconds`` (this process's
    wall time), ``chunks_resumed`` (chunks found written, over all processes), ``processes`` and ``devices``
    (this process's).

    Raises:
        ProcessFailed: another process of the run failed (this one stops too, at the same point).
    """
    _check_plan_drivers(plan, drivers)
    processes = current_processes() if processes is None else processes
    started = time.perf_counter()
    run_config = {
        "simulator": config.to_json(),
        "drivers": [d._asdict() for d in drivers],
        "episodes_per_chunk": int(episodes_per_chunk),
        "plan": {"n_episodes": len(plan.episode), "drivers": int(plan.driver.max()) + 1 if len(plan.driver) else 0,
                 "sessions": int(plan.session.max()) + 1 if len(plan.session) else 0},
    }
    chunks = list(_chunks(plan, episodes_per_chunk))
    meta = {"dt": config.dt, "n_neighbours": MAX_NEIGHBOURS,
            "road": {"n_lanes": config.road.n_lanes, "lane_width": config.road.lane_width}, "source": "simulated"}
    writer, error = None, None
    try:
        resolve_per_device_batch(per_device_batch, devices, config)
        writer = DatasetWriter(root, meta, run_config, seed, len(chunks), resume=resume,
                               process_index=processes.index, process_count=processes.count)
    except (OSError, ValueError) as err:
        error = err
    # Process 0 has removed the temporaries of an interrupted write before anyone writes into the folder.
    agree(processes, error, f"opening {root}")
    if processes.count > 1:
        agree(processes, attempt(writer.write_progress), f"writing its progress file in {root}")
        agree(processes, attempt(_check_shared, writer), f"looking for the other processes' files in {root}")
    todo = [(i, part) for i, part in chunks if i in writer.owned and i not in writer.done]
    resumed = len(writer.owned) - len(todo)
    if progress and processes.count > 1:
        progress = f"simulating (process {processes.index} of {processes.count})" if processes.is_first else False
    error = attempt(_simulate_and_write, writer, todo, seed, drivers, config, vehicle, devices, progress,
                     per_device_batch)
    resumed = int(agree(processes, error, "simulating its chunks", resumed).sum())
    summary, error = None, None
    if processes.is_first:
        try:
            manifest = writer.collect()
            summary = _summary_of_chunks(root, manifest["chunks"], manifest["dt"])
            writer.finish(summary)
        except (OSError, ValueError) as err:
            error = err
    agree(processes, error, "writing the manifest")
    if summary is None:
        summary = summarise_folder(root)
    n_devices = len(jax.local_devices() if devices is None else devices)
    return {**summary, "seconds": time.perf_counter() - started, "chunks_resumed": resumed,
            "processes": processes.count, "devices": n_devices}


def _simulate_and_write(writer: DatasetWriter, todo: list, seed: int, drivers: tuple, config: SimulatorConfig,
                        vehicle, devices, progress, per_device_batch) -> None:
    """Simulate the chunks ``todo`` (``(index, SessionPlan)`` pairs) and write each with ``writer``."""
    population = stack_drivers(drivers, vehicle, config.spec, config.dt)
    key = jax.random.key(seed)

    def write(index, part, scenarios, records):
        chunk = records_to_dataset(part, scenarios, records, config, drivers)
        del scenarios, records  # the simulator's arrays go before the Parquet writer's buffers come
        writer.write_chunk(index, chunk)

    # One writer thread: chunk i is converted and written while the devices simulate the next ones. At most one
    # chunk waits for its write; the writer finishes its chunk even when the loop is interrupted, so a resumed
    # run finds it complete.
    with ThreadPoolExecutor(max_workers=1, thread_name_prefix="dataset-writer") as pool:
        pending = None
        for index, part, scenarios, records in _simulated_chunks(todo, key, population, config, vehicle, devices,
                                                                 progress, per_device_batch):
            if pending is not None:
                pending.result()
            _return_freed_memory()
            pending = pool.submit(write, index, part, scenarios, records)
            del scenarios, records
        if pending is not None:
            pending.result()
    _return_freed_memory()


def summarise_folder(root) -> dict:
    """``summarise`` of a dataset folder, reading only the episode tables."""
    from hybrid.data.dataset_io import read_manifest

    manifest = read_manifest(root)
    return _summary_of_chunks(root, manifest["chunks"], manifest["dt"])


def _summary_of_chunks(root, chunks: list, dt: float) -> dict:
    """``summarise`` of the chunks ``chunks`` (manifest entries) of the dataset folder ``root``."""
    import pandas as pd

    tables = [pd.read_parquet(f"{root}/{c['episodes']}") for c in chunks]
    episodes = pd.concat(tables, ignore_index=True) if tables else pd.DataFrame()
    return _summary(episodes, sum(c["n_frames"] for c in chunks), dt)


__all__ = ["ProcessFailed", "SessionPlan", "agree", "attempt", "generate_dataset", "load_dataset",
           "records_to_dataset", "session_plan", "simulate_dataset", "summarise", "summarise_folder"]
