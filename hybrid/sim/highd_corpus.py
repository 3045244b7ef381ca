"""A synthetic corpus shaped like highD: recordings of simulated traffic at 25 Hz on a road of 2 x 3 lanes, in
highD's format, to run the recorded-data commands and benchmarks on at highD's scale without highD.

highD has 60 recordings of about 17 minutes each, filmed at 25 Hz over a road of two carriageways of two or
three lanes. The corpus has ``n_recordings`` recordings (default ``HIGHD_RECORDINGS``) of ``recording_minutes``
(``HIGHD_RECORDING_MINUTES``): recording ``r`` (highD id ``r + 1``) is ``episodes_per_recording`` consecutive
episodes of the simulator, one driver per recording (driver ``r % n_drivers``, session ``r // n_drivers``),
written with ``hybrid.data.recorded.highd_export.write_highd`` (one scene after the other in disjoint frame
ranges; the ego of every episode and each of its neighbours a track). What differs from highD:

* The simulator drives at 60 Hz on two lanes; each episode is resampled to ``HIGHD_FRAME_RATE`` (positions,
  velocities, heading and controls linearly interpolated between the two 60-Hz frames around each 25-Hz
  instant, ``mode`` and ``label`` of the nearer frame, a neighbour present where it is present in both), and
  the road written has ``CORPUS_LANES`` lanes per carriageway: the traffic uses the right two lanes, the left
  one stays empty. Measurements and tracks of the simulator are left out (highD has none).
* Each recording holds traffic on one carriageway, the lower (drivingDirection 2) in even recordings ``r``,
  the upper (1) in odd ones; a highD recording films both at once.
* A frame holds one scene of up to four vehicles, where highD's hold dozens: the corpus has highD's duration,
  frame rate and layout, not its density.

``write_corpus`` reads the Parquet dataset that ``generate_dataset`` wrote with ``corpus_plan`` (one chunk per
recording) and writes the recordings; several processes share them out as they share the chunks.
"""

from __future__ import annotations

import math
import re
from fractions import Fraction
from pathlib import Path

import numpy as np

from hybrid.data.dataset import EGO_CONTROL_COLUMNS, EGO_STATE_COLUMNS, Dataset, neighbour_column
from hybrid.data.dataset_io import load_dataset, read_manifest
from hybrid.data.recorded.highd_export import write_highd
from hybrid.data.recorded.highd_format import HIGHD_FRAME_RATE
from hybrid.sim.generate import SessionPlan
from hybrid.sim.processes import ProcessGroup, agree, attempt, current_processes

HIGHD_RECORDINGS = 60
"""highD's number of recordings."""
HIGHD_RECORDING_MINUTES = 17.0
"""highD's typical recording length [min]."""
CORPUS_LANES = 3
"""Lanes per carriageway of the corpus's road (highD's recordings have two or three)."""

_NEIGHBOUR_FLOATS = ("x", "y", "vx", "vy")
_RECORDING_FILE = re.compile(r"^(\d+)_(tracks|tracksMeta|recordingMeta|hybridIntent)\.(csv|json)$")


def episodes_per_recording(recording_minutes: float, episode_seconds: float) -> int:
    """Episodes of ``episode_seconds`` [s] that make a recording of ``recording_minutes`` [min] (at least 1)."""
    for name, value in (("recording_minutes", recording_minutes), ("episode_seconds", episode_seconds)):
        if not (isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)
                and value > 0):
            raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
    return max(1, round(recording_minutes * 60.0 / episode_seconds))


def corpus_plan(n_recordings: int, recording_minutes: float, episode_seconds: float, n_drivers: int) -> SessionPlan:
    """The episodes of the corpus: recording ``r`` holds episodes ``r k ... (r + 1) k - 1`` (``k =
    episodes_per_recording``), all driven by driver ``r % n_drivers`` in its session ``r // n_drivers``."""
    for name, value in (("n_recordings", n_recordings), ("n_drivers", n_drivers)):
        if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 1:
            raise ValueError(f"{name} must be a positive integer, got {value!r}")
    per = episodes_per_recording(recording_minutes, episode_seconds)
    episode = np.arange(n_recordings * per, dtype=np.int64)
    recording = episode // per
    return SessionPlan(episode, (recording % n_drivers).astype(np.int32), (recording // n_drivers).astype(np.int32))


def resample(dataset: Dataset, frame_rate: float) -> Dataset:
    """``dataset`` at ``frame_rate`` [Hz]: each episode's frames at ``k / frame_rate`` for every instant within
    the episode, interpolated as the module docstring says; the frame columns are those highD can hold (ego state
    and controls, neighbour truth, mode, label, driver, session).

    The ratio of the two frame rates must be a fraction of small integers (60 Hz to 25 Hz is 12/5), so the
    instants fall exactly where they should, without rounding drift over an episode.
    """
    if not (isinstance(frame_rate, int | float) and math.isfinite(frame_rate) and frame_rate > 0):
        raise ValueError(f"frame_rate must be a finite number > 0 [Hz], got {frame_rate!r}")
    ratio = Fraction(1.0 / dataset.dt / frame_rate).limit_denominator(1000)
    if abs(float(ratio) - 1.0 / dataset.dt / frame_rate) > 1e-9:
        raise ValueError(f"the ratio of the dataset's rate {1 / dataset.dt:g} Hz to {frame_rate:g} Hz must be a "
                         "fraction of integers up to 1000")
    p, q = ratio.numerator, ratio.denominator
    bounds = dataset.episode_bounds
    n_old = np.diff(bounds)
    n_new = (n_old - 1) * q // p + 1
    k = np.arange(n_new.sum()) - np.repeat(np.cumsum(n_new) - n_new, n_new)
    steps = k * p  # the 25-Hz instant k is 60-Hz frame steps / q
    before = np.minimum(steps // q, np.repeat(n_old, n_new) - 1)
    weight = (steps - before * q) / q
    first = np.repeat(bounds[:-1], n_new)
    i0, i1 = first + before, first + np.minimum(before + 1, np.repeat(n_old, n_new) - 1)
    old = dataset.frames

    def between(name):
        a = np.asarray(old[name], np.float64)
        return ((1.0 - weight) * a[i0] + weight * a[i1]).astype(np.asarray(old[name]).dtype)

    nearer = np.where(weight < 0.5, i0, i1)
    frames = {"episode": np.asarray(old["episode"])[i0], "frame": k.astype(np.int32),
              "time": k / float(frame_rate)}
    for name in (*EGO_STATE_COLUMNS, *EGO_CONTROL_COLUMNS):
        if name in old:
            frames[name] = between(name)
    for name in ("mode", "label", "driver", "session"):
        frames[name] = np.asarray(old[name])[nearer]
    for slot in range(dataset.n_neighbours):
        present = np.asarray(old[neighbour_column(slot, "present")], bool)
        frames[neighbour_column(slot, "present")] = present[i0] & (present[i1] | (weight == 0))
        for quantity in _NEIGHBOUR_FLOATS:
            frames[neighbour_column(slot, quantity)] = between(neighbour_column(slot, quantity))
    episodes = {**dataset.episodes, "n_frames": n_new.astype(np.int64)}
    return Dataset(frames, episodes, {**dataset.meta, "dt": 1.0 / float(frame_rate)})


def recording_files_in(folder) -> dict:
    """``{recording id: [files]}`` of the highD recordings (and sidecars) in ``folder`` (empty if none)."""
    found = {}
    folder = Path(folder)
    if folder.is_dir():
        for path in sorted(folder.iterdir()):
            if match := _RECORDING_FILE.match(path.name):
                found.setdefault(int(match.group(1)), []).append(path)
    return found


def check_corpus_folder(folder, n_recordings: int) -> None:
    """A ``ValueError`` if ``folder`` holds highD recordings other than the ``n_recordings`` a corpus writes
    there (ids ``1 .. n_recordings``, which a new run rewrites): a reader of the folder would mix them in."""
    other = sorted(set(recording_files_in(folder)) - set(range(1, n_recordings + 1)))
    if other:
        raise ValueError(f"{folder} holds highD recordings {other[:10]} that a corpus of {n_recordings} "
                         "recordings does not write; choose an empty folder or remove them")


def write_corpus(root, folder, frame_rate: float = HIGHD_FRAME_RATE, n_lanes: int = CORPUS_LANES,
                 processes: ProcessGroup | None = None, progress: bool = False) -> int:
    """Write the dataset in ``root`` (``generate_dataset`` of a ``corpus_plan``, one chunk per recording) as
    highD recordings in ``folder``: chunk ``c`` becomes recording ``c + 1``, resampled to ``frame_rate`` [Hz] on
    a road of ``n_lanes`` lanes per carriageway (module docstring). Existing files of those recordings are
    replaced. Process ``i`` of ``processes`` (default ``current_processes()``) writes the recordings of the
    chunks ``i, i + N, ...``, and all return once every recording is written. Returns the number of recordings
    written (by all processes).

    Raises:
        ValueError: ``n_lanes`` is fewer than the simulated lanes, or ``folder`` holds other recordings
            (``check_corpus_folder``).
        hybrid.sim.generate.ProcessFailed: another process failed.
    """
    processes = current_processes() if processes is None else processes
    manifest = read_manifest(root)
    simulated_lanes = (manifest.get("road") or {}).get("n_lanes", 1)
    if isinstance(n_lanes, bool) or not isinstance(n_lanes, int) or n_lanes < simulated_lanes:
        raise ValueError(f"n_lanes must be an int >= the {simulated_lanes} simulated lanes, got {n_lanes!r}")
    check_corpus_folder(folder, manifest["n_chunks"])
    mine = list(range(processes.index, manifest["n_chunks"], processes.count))
    error = attempt(_write_recordings, root, folder, mine, frame_rate, n_lanes, progress)
    return int(agree(processes, error, f"writing its highD recordings in {folder}", len(mine)).sum())


def _write_recordings(root, folder, chunks: list, frame_rate: float, n_lanes: int, progress: bool) -> None:
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=len(chunks), desc="writing highD recordings", unit="recording")
    try:
        for chunk in chunks:
            data = resample(load_dataset(root, chunks=[chunk]), frame_rate)
            road = {"n_lanes": n_lanes, "lane_width": float(data.road.lane_width)}
            data = Dataset(data.frames, data.episodes, {**data.meta, "road": road})
            write_highd(data, folder, recording_id=chunk + 1, driving_direction=2 if chunk % 2 == 0 else 1,
                        overwrite=True)
            if bar is not None:
                bar.update()
    finally:
        if bar is not None:
            bar.close()


__all__ = ["CORPUS_LANES", "HIGHD_RECORDINGS", "HIGHD_RECORDING_MINUTES", "check_corpus_folder", "corpus_plan",
           "episodes_per_recording", "resample", "write_corpus"]
