"""Export of a dataset in highD's format (``XX_tracks.csv``, ``XX_tracksMeta.csv``, ``XX_recordingMeta.csv``), so
that tools made for highD read the toolkit's data; ``hybrid.data.recorded.highd.read_highd`` reads it back.

``write_highd(dataset, folder, recording_id)`` writes one recording in which every vehicle of every episode is a
highD track: the ego, and each neighbour slot over each run of frames in which it is present (``nb{i}_present``,
the truth columns; a slot that disappears and comes back gets a new track). Layout and conventions:

* Episodes are scenes of their own (their x coordinates overlap), so they get **disjoint frame ranges** of one
  recording: episode ``e`` occupies frames ``first_frame[e] ... first_frame[e] + n_frames[e] - 1``, episodes one
  after the other in dataset order from frame 1 (highD counts frames from 1), ``gap_frames`` empty frames
  between two episodes. No vehicle of one episode shares a frame with a vehicle of another, so a highD tool that
  compares the vehicles of one frame (neighbours, visualisation) sees one scene at a time. ``frameRate`` is the
  dataset's own rate ``1 / dt`` (60 Hz for simulated data; pass ``expected_frame_rate=None`` to ``read_highd``);
  ``time = frame / frameRate`` on import, so an episode's times come back shifted by ``first_frame / frameRate``
  (the episode column ``start_time`` of the import).
* Image frame: the vehicles drive on one carriageway, ``driving_direction`` 2 (default: the lower one, moving +x) or
  1 (the upper one, moving -x). Both carriageways have the dataset's lanes (``upperLaneMarkings``,
  ``lowerLaneMarkings`` in recordingMeta: ``highd_layout.MARGIN`` m from the image top, then ``n_lanes`` lanes of
  ``lane_width``, a median of ``highd_layout.MEDIAN`` m, the other carriageway). Road to image, centre ``(px, py)``:
  direction 2 ``x_c = px + x_shift``, ``y_c = m_last - py`` (``m_last`` the lowest lower marking, the right edge);
  direction 1 ``x_c = x_shift - px``, ``y_c = m_first + py`` (``m_first`` the highest upper marking). ``x_shift`` is
  the whole number of metres that puts every bounding box at ``x >= 0``; importing gives ``px + px_offset`` with
  ``px_offset = x_shift`` (direction 2) or ``-x_shift`` (direction 1), reported in ``HighDExport``. ``x, y`` are the
  **upper-left corner** of the axis-aligned bounding box (``x_c - width / 2``, ``y_c - height / 2``; highD's
  ``width`` is the vehicle length along x, ``height`` its width), y points down. Velocities and accelerations are
  road-frame (``vx cos(psi) - vy sin(psi)``, ``vx sin(psi) + vy cos(psi)`` for the ego, whose columns are
  body-frame) and flip sign with the axes; accelerations are central differences of the velocities.
* Lanes: ``laneId`` is highD's numbering (1 above the first upper marking, increasing with y; direction 1
  ``laneId = lane + 2``, direction 2 ``laneId = n_upper + n_lower - lane`` with lane 0 the right lane in the
  direction of travel), of the centre as written, with ``hybrid.data.recorded.lanes.lane_of`` (a centre on a
  marking is in the lane to its left; a centre off the carriageway is in its outermost lane), so the import
  finds no disagreement between ``laneId`` and the markings.
* Neighbours: ``precedingId, followingId, left/right Preceding/Alongside/FollowingId`` of every track from the
  positions of all vehicles of its frame (``hybrid.data.recorded.neighbours.neighbours_from_positions``; left =
  toward the higher lane index, as highD's left in the direction of travel), 0 where none. ``dhw`` is the
  bumper-to-bumper gap to the preceding vehicle (at least one unit of the last written decimal, so it never reads as
  the sentinel), ``thw = dhw / |xVelocity|``, ``ttc = dhw / (closing speed)`` while closing in,
  ``precedingXVelocity`` the preceding vehicle's ``xVelocity``; all 0 where undefined (highD's sentinels).
  tracksMeta's ``minDHW, minTHW, minTTC`` are -1 where undefined; ``numLaneChanges`` counts changes of ``laneId``;
  ``class`` is ``vehicle_class``. ``frontSightDistance`` and ``backSightDistance`` are measured to the ends of the
  section ``[0, section_length]`` that holds every box.
* Precision: every float is written with ``decimals`` decimals (2 by default, as highD's files), positions
  rounded after the box size, so the centres, velocities and sizes an import reads are within half a unit of
  the last decimal (5 mm, 5 mm/s at 2 decimals) of the dataset's values, plus the float32 rounding of its
  columns (about 1e-4 m at 1 km). Lane markings are written exactly (shortest round-trip repr).
* What does not come back: highD records the velocity, not the heading, so an import's heading is the direction of
  motion and its body-frame velocity is the speed with zero side slip
  (``hybrid.data.recorded.kinematics.ego_kinematics``); the road-frame velocity round-trips. Modes and labels are
  not part of highD (an import derives KEEP/CHANGE from the lane changes). The sidecar ``XX_hybridIntent.json``
  (schema ``SCHEMA``, version ``SCHEMA_VERSION``; highD tools ignore it) maps every track id back to its episode and
  slot and records the layout and the options.

The files are written all or nothing (each to a temporary file in the folder, then all renamed;
``XX_tracks.csv``, by which readers find a recording, last), with the permissions the umask gives.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import NamedTuple

import numpy as np

from hybrid.data.dataset import NEIGHBOUR_LENGTH, NEIGHBOUR_WIDTH, Dataset, neighbour_column
from hybrid.data.files import atomic_write
from hybrid.data.recorded.episodes import episode_gradient, episode_starts
from hybrid.data.recorded.highd_format import (
    NEIGHBOUR_ID_COLUMNS,
    RECORDING_META_HEADER,
    TRACKS_HEADER,
    TRACKS_META_HEADER,
)
from hybrid.data.recorded.highd_layout import (
    Headways,
    ImageLayout,
    as_written,
    image_layout,
    neighbours_and_headways,
    shortest_decimal,
)

SCHEMA = "hybrid-intent/highd-export"
SCHEMA_VERSION = 1
EGO_SLOT = -1
"""``slot`` of the ego's track in ``HighDExport.tracks``."""

DEFAULT_RECORDING_META = {"locationId": 0, "speedLimit": -1.0, "month": 1, "weekDay": "Mon", "startTime": "00:00"}
"""recordingMeta fields the dataset does not determine (``locationId`` 0: not one of highD's locations;
``speedLimit`` -1: none); override them with ``recording_meta``."""


class HighDExport(NamedTuple):
    """What ``write_highd`` wrote.

    Attributes:
        tracks_path, tracks_meta_path, recording_meta_path, sidecar_path: the files.
        tracks: one row per track (pandas DataFrame): ``id``, ``episode``, ``slot`` (``EGO_SLOT`` for the ego,
            else the neighbour slot), ``initial_frame``, ``final_frame``, ``first_row`` (the dataset row of
            ``initial_frame``).
        first_frame: ``[E]`` recording frame of each episode's frame 0.
        frame_rate: ``frameRate`` written [Hz].
        px_offset: an import's ``ego_px`` and neighbour ``x`` are the dataset's plus this [m].
        markings: ``(upper, lower)`` lane markings written [m].
    """

    tracks_path: Path
    tracks_meta_path: Path
    recording_meta_path: Path
    sidecar_path: Path
    tracks: object
    first_frame: np.ndarray
    frame_rate: float
    px_offset: float
    markings: tuple


def _check_size(value, name) -> tuple[float, float]:
    try:
        length, width = (float(v) for v in value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be (length, width) in metres, got {value!r}") from None
    if not (math.isfinite(length) and math.isfinite(width) and length > 0 and width > 0):
        raise ValueError(f"{name} must be a positive finite (length, width) [m], got {value!r}")
    return length, width


def _check_finite(dataset: Dataset, values: np.ndarray, rows: np.ndarray, column: str) -> None:
    bad = ~np.isfinite(values)
    if bad.any():
        row = int(rows[np.flatnonzero(bad)[0]])
        episode = dataset.frames["episode"][row]
        raise ValueError(
            f"frames column {column!r} is {float(values[np.flatnonzero(bad)[0]])} at row {row} (episode {episode}, "
            f"frame {dataset.frames['frame'][row]}); highD needs finite positions and velocities"
        )


def _vehicle_rows(dataset: Dataset, ego_size, neighbour_size):
    """Per vehicle-frame arrays (ego and present neighbours), sorted by track then frame."""
    frames = dataset.frames
    n = dataset.n_frames
    psi = np.asarray(frames["ego_psi"], np.float64)
    vx, vy = np.asarray(frames["ego_vx"], np.float64), np.asarray(frames["ego_vy"], np.float64)
    rows = np.arange(n)
    ego = {
        "px": np.asarray(frames["ego_px"], np.float64),
        "py": np.asarray(frames["ego_py"], np.float64),
        "vx": vx * np.cos(psi) - vy * np.sin(psi),
        "vy": vx * np.sin(psi) + vy * np.cos(psi),
    }
    for name, column in (("px", "ego_px"), ("py", "ego_py"), ("vx", "ego_vx"), ("vy", "ego_vy")):
        _check_finite(dataset, ego[name], rows, column)
    _check_finite(dataset, psi, rows, "ego_psi")

    episode_index = np.repeat(np.arange(dataset.n_episodes), dataset.episodes["n_frames"])
    blocks = [dict(ego, row=rows, slot=np.full(n, EGO_SLOT), length=np.full(n, ego_size[0]),
                   width=np.full(n, ego_size[1]))]
    for slot in range(dataset.n_neighbours):
        names = {q: neighbour_column(slot, q) for q in ("present", "x", "y", "vx", "vy")}
        missing = [c for c in names.values() if c not in frames]
        if missing:
            raise ValueError(
                f"the dataset has {dataset.n_neighbours} neighbour slots but lacks the frame columns {missing}; "
                "highD tracks need each neighbour's presence, position and velocity"
            )
        present = np.asarray(frames[names["present"]], bool)
        r = np.flatnonzero(present)
        block = {"row": r, "slot": np.full(len(r), slot), "length": np.full(len(r), neighbour_size[0]),
                 "width": np.full(len(r), neighbour_size[1])}
        for q, key in (("x", "px"), ("y", "py"), ("vx", "vx"), ("vy", "vy")):
            block[key] = np.asarray(frames[names[q]], np.float64)[r]
            _check_finite(dataset, block[key], r, names[q])
        blocks.append(block)
    table = {k: np.concatenate([b[k] for b in blocks]) for k in blocks[0]}
    # one track per (episode, slot) run of consecutive frames
    episode = episode_index[table["row"]]
    order = np.lexsort((table["row"], table["slot"], episode))
    table = {k: v[order] for k, v in table.items()}
    episode = episode[order]
    new_track = np.r_[True, (np.diff(table["row"]) != 1) | (np.diff(table["slot"]) != 0) | (np.diff(episode) != 0)]
    table["track"] = np.cumsum(new_track) - 1
    table["episode_index"] = episode
    return table


def write_highd(
    dataset: Dataset,
    folder,
    recording_id: int = 1,
    *,
    driving_direction: int = 2,
    decimals: int = 2,
    ego_size=None,
    neighbour_size=None,
    vehicle_class: str = "Car",
    gap_frames: int = 0,
    recording_meta: dict | None = None,
    overwrite: bool = False,
) -> HighDExport:
    """Write ``dataset`` as highD recording ``recording_id`` in ``folder`` (layout in the module docstring).

    Args:
        dataset: a dataset on a straight road (``meta["road"]``) whose vehicles drive forward, episodes sampled
            every ``dt``; its ego columns and, for each neighbour slot, ``nb{i}_present, nb{i}_x, nb{i}_y,
            nb{i}_vx, nb{i}_vy`` are used.
        folder: where the files go (created if needed).
        recording_id: the recording number ``XX`` (file prefix, two digits at least) and recordingMeta ``id``.
        driving_direction: 2 (lower carriageway, moving +x) or 1 (upper, moving -x).
        decimals: decimals of every float written (highD writes 2).
        ego_size: ego ``(length, width)`` [m]; default the episode columns ``length``, ``width`` if the dataset
            has them (first episode), else ``dynamics.params.VehicleParams``'s box.
        neighbour_size: neighbours' ``(length, width)`` [m]; default ``hybrid.data.dataset.NEIGHBOUR_LENGTH``,
            ``NEIGHBOUR_WIDTH`` (the simulator's neighbours).
        vehicle_class: tracksMeta ``class`` of every track (``"Car"`` or ``"Truck"``).
        gap_frames: empty frames between two episodes.
        recording_meta: overrides of ``DEFAULT_RECORDING_META``.
        overwrite: replace the files of an existing recording ``XX``.

    Returns:
        ``HighDExport``.

    Raises:
        TypeError: ``dataset`` is not a ``Dataset``.
        ValueError: an argument out of range, a missing neighbour column, a non-finite position or velocity,
            frames not ``dt`` apart, or a vehicle driving backwards.
        FileExistsError: the recording's files exist and ``overwrite`` is False.
    """
    fields = _check_arguments(dataset, recording_id, driving_direction, decimals, gap_frames, vehicle_class,
                              recording_meta)
    ego_size, neighbour_size = _vehicle_sizes(dataset, ego_size, neighbour_size)
    _check_time_steps(dataset)
    dt = dataset.dt
    frame_rate = float(np.round(1.0 / dt, 9))
    v = _vehicle_rows(dataset, ego_size, neighbour_size)
    track_starts = episode_starts(v["track"])
    counts = np.diff(np.r_[track_starts, len(v["track"])])
    first_frame = 1 + np.r_[0, np.cumsum(dataset.episodes["n_frames"] + gap_frames)[:-1]].astype(np.int64)
    frame = first_frame[v["episode_index"]] + np.asarray(dataset.frames["frame"], np.int64)[v["row"]]
    _check_forward(dataset, v)
    image = image_layout(v, dataset.road, driving_direction, decimals, ego_size, neighbour_size)
    track_id = (v["track"] + 1).astype(np.int64)
    headways = neighbours_and_headways(frame, track_id, image, int(dataset.road.n_lanes), decimals)
    tracks = _tracks_table(frame, track_id, image, headways, track_starts, dt, decimals)
    tracks_meta, travelled = _tracks_meta_table(frame, track_id, image, headways, track_starts, counts,
                                                vehicle_class, driving_direction, decimals)
    n_frames_total = int(first_frame[-1] + dataset.episodes["n_frames"][-1] - 1)
    recording = _recording_meta_table(recording_id, frame_rate, fields, image, n_frames_total, travelled, counts,
                                      vehicle_class, decimals)
    track_table = _track_table(dataset, v, track_id, frame, track_starts, counts)
    sidecar = _sidecar(dataset, image, first_frame, track_table, recording_id=recording_id, frame_rate=frame_rate,
                       driving_direction=driving_direction, decimals=decimals, gap_frames=gap_frames,
                       ego_size=ego_size, neighbour_size=neighbour_size)
    paths = _write_recording(folder, recording_id, tracks, tracks_meta, recording, sidecar, decimals, overwrite)
    return HighDExport(
        paths["tracks.csv"], paths["tracksMeta.csv"], paths["recordingMeta.csv"], paths["hybridIntent.json"],
        track_table, first_frame, frame_rate, image.px_offset, (image.upper, image.lower),
    )


def _sidecar(dataset: Dataset, image: ImageLayout, first_frame, track_table, *, recording_id, frame_rate,
             driving_direction, decimals, gap_frames, ego_size, neighbour_size) -> dict:
    """``XX_hybridIntent.json``: the layout and options of the export, each episode's first frame and each
    track's episode and slot."""
    return {
        "schema": SCHEMA,
        "schema_version": SCHEMA_VERSION,
        "recording_id": int(recording_id),
        "frame_rate": frame_rate,
        "driving_direction": int(driving_direction),
        "decimals": int(decimals),
        "px_offset": image.px_offset,
        "gap_frames": int(gap_frames),
        "ego_size": list(ego_size),
        "neighbour_size": list(neighbour_size),
        "upper_lane_markings": image.upper.tolist(),
        "lower_lane_markings": image.lower.tolist(),
        "episodes": {
            "episode": dataset.episodes["episode"].tolist(),
            "first_frame": first_frame.tolist(),
            "n_frames": dataset.episodes["n_frames"].tolist(),
        },
        "tracks": {k: track_table[k].tolist() for k in ("id", "episode", "slot")},
        "source": {"source": dataset.meta.get("source"), "dt": dataset.dt, "road": dataset.meta["road"],
                   "n_neighbours": dataset.n_neighbours},
    }


def _check_arguments(dataset, recording_id, driving_direction, decimals, gap_frames, vehicle_class,
                     recording_meta) -> dict:
    """``write_highd``'s arguments, checked; returns the recordingMeta fields (``DEFAULT_RECORDING_META`` with
    ``recording_meta``'s overrides)."""
    if not isinstance(dataset, Dataset):
        raise TypeError(f"dataset must be a hybrid.data.dataset.Dataset, got {type(dataset).__name__}")
    if dataset.n_frames == 0:
        raise ValueError("dataset holds no frames; there is nothing to write")
    if not (isinstance(recording_id, int | np.integer) and 0 <= recording_id < 2**31):
        raise ValueError(f"recording_id must be an int in [0, 2^31), got {recording_id!r}")
    if driving_direction not in (1, 2):
        raise ValueError(f"driving_direction must be 1 (upper carriageway) or 2 (lower), got {driving_direction!r}")
    if not (isinstance(decimals, int | np.integer) and 0 <= decimals <= 9):
        raise ValueError(f"decimals must be an int in 0..9, got {decimals!r}")
    if not (isinstance(gap_frames, int | np.integer) and gap_frames >= 0):
        raise ValueError(f"gap_frames must be an int >= 0, got {gap_frames!r}")
    if vehicle_class not in ("Car", "Truck"):
        raise ValueError(f"vehicle_class must be 'Car' or 'Truck' (highD's classes), got {vehicle_class!r}")
    extra = dict(recording_meta or {})
    unknown = sorted(set(extra) - set(DEFAULT_RECORDING_META))
    if unknown:
        raise ValueError(f"recording_meta may set {sorted(DEFAULT_RECORDING_META)}, not {unknown}")
    road = dataset.road
    if not (int(road.n_lanes) >= 1 and math.isfinite(road.lane_width) and road.lane_width > 0):
        raise ValueError(f"the dataset's road must have lanes of positive width, got {dataset.meta['road']!r}")
    return {**DEFAULT_RECORDING_META, **extra}


def _vehicle_sizes(dataset: Dataset, ego_size, neighbour_size) -> tuple[tuple, tuple]:
    """``(ego_size, neighbour_size)``, each ``(length, width)`` [m], the defaults filled in, checked."""
    from dynamics.params import VehicleParams

    if ego_size is None:
        if "length" in dataset.episodes and "width" in dataset.episodes:
            ego_size = (dataset.episodes["length"][0], dataset.episodes["width"][0])
        else:
            vehicle = VehicleParams()
            ego_size = (vehicle.length, vehicle.width)
    if neighbour_size is None:
        neighbour_size = (NEIGHBOUR_LENGTH, NEIGHBOUR_WIDTH)
    return _check_size(ego_size, "ego_size"), _check_size(neighbour_size, "neighbour_size")


def _check_time_steps(dataset: Dataset) -> None:
    """The frames of every episode must be ``dt`` apart."""
    dt = dataset.dt
    starts = dataset.episode_bounds[:-1]
    time = np.asarray(dataset.frames["time"], np.float64)
    step = np.diff(time)
    inside = np.ones(len(step), bool)
    inside[starts[1:] - 1] = False
    bad = np.flatnonzero(inside & (np.abs(step - dt) > 1e-6 * max(1.0, dt) + 1e-9 * np.abs(time[1:])))
    if len(bad):
        r = int(bad[0]) + 1
        raise ValueError(
            f"frames column 'time' advances by {step[bad[0]]:.6g} s at row {r} (episode "
            f"{dataset.frames['episode'][r]}), not by dt = {dt:.6g} s; highD frames are equally spaced"
        )


def _check_forward(dataset: Dataset, v: dict) -> None:
    """No vehicle may drive backwards (a highD carriageway has one direction of travel)."""
    backwards = np.flatnonzero(v["vx"] < -0.1)
    if len(backwards):
        b = backwards[0]
        r = int(v["row"][b])
        who = "the ego" if v["slot"][b] == EGO_SLOT else f"neighbour slot {v['slot'][b]}"
        raise ValueError(
            f"{who} drives backwards (road-frame vx = {v['vx'][b]:.3g} m/s) at row {r} (episode "
            f"{dataset.frames['episode'][r]}); a highD carriageway has one direction of travel"
        )


def _tracks_table(frame, track_id, image: ImageLayout, headways: Headways, track_starts, dt: float, decimals: int):
    """``XX_tracks.csv``: one row per vehicle and frame, highD's 25 columns."""
    import pandas as pd

    up = image.sign < 0
    x_acceleration = as_written(image.sign * episode_gradient(image.vx, track_starts, dt), decimals)
    y_acceleration = as_written(-image.sign * episode_gradient(image.vy, track_starts, dt), decimals)
    section = float(math.ceil(np.max(image.x + image.length)))
    x_read = image.x_read
    front_sight = as_written(section - x_read if not up else x_read, decimals)
    back_sight = as_written(x_read if not up else section - x_read, decimals)
    return pd.DataFrame(
        {
            "frame": frame, "id": track_id, "x": image.x, "y": image.y, "width": image.length,
            "height": image.width, "xVelocity": image.x_velocity, "yVelocity": image.y_velocity,
            "xAcceleration": x_acceleration, "yAcceleration": y_acceleration, "frontSightDistance": front_sight,
            "backSightDistance": back_sight, "dhw": headways.dhw, "thw": headways.thw, "ttc": headways.ttc,
            "precedingXVelocity": headways.preceding_velocity,
            **{name: headways.ids[:, i] for i, name in enumerate(NEIGHBOUR_ID_COLUMNS)},
            "laneId": image.lane_id,
        },
        columns=list(TRACKS_HEADER),
    )


def _tracks_meta_table(frame, track_id, image: ImageLayout, headways: Headways, track_starts, counts, vehicle_class,
                       driving_direction: int, decimals: int):
    """``(XX_tracksMeta.csv`` table, one row per track with highD's 16 columns; ``[K]`` distance each track
    travelled [m])."""
    import pandas as pd

    def per_track(values, how):
        return np.array([how(values[s : s + c]) for s, c in zip(track_starts, counts, strict=True)])

    def min_or_minus_one(values):
        values = values[values > 0]
        return float(values.min()) if len(values) else -1.0

    speed = np.abs(image.x_velocity)
    travelled = per_track(image.sign * image.x_read, lambda a: abs(a[-1] - a[0]))
    lane_changes = per_track(image.lane_id, lambda a: int(np.sum(a[1:] != a[:-1])))
    meta = pd.DataFrame(
        {
            "id": track_id[track_starts],
            "width": image.length[track_starts],
            "height": image.width[track_starts],
            "initialFrame": frame[track_starts],
            "finalFrame": frame[track_starts + counts - 1],
            "numFrames": counts,
            "class": vehicle_class,
            "drivingDirection": driving_direction,
            "traveledDistance": as_written(travelled, decimals),
            "minXVelocity": per_track(speed, np.min),
            "maxXVelocity": per_track(speed, np.max),
            "meanXVelocity": as_written(per_track(speed, np.mean), decimals),
            "minDHW": per_track(headways.dhw, min_or_minus_one),
            "minTHW": per_track(headways.thw, min_or_minus_one),
            "minTTC": per_track(headways.ttc, min_or_minus_one),
            "numLaneChanges": lane_changes,
        },
        columns=list(TRACKS_META_HEADER),
    )
    return meta, travelled


def _recording_meta_table(recording_id, frame_rate: float, fields: dict, image: ImageLayout, n_frames_total: int,
                          travelled, counts, vehicle_class: str, decimals: int):
    """``XX_recordingMeta.csv``: one row, highD's 15 columns."""
    import pandas as pd

    n_tracks = len(counts)
    n_cars = n_tracks if vehicle_class == "Car" else 0
    return pd.DataFrame(
        {
            "id": [int(recording_id)],
            "frameRate": [shortest_decimal(frame_rate)],
            "locationId": [fields["locationId"]],
            "speedLimit": [fields["speedLimit"]],
            "month": [fields["month"]],
            "weekDay": [fields["weekDay"]],
            "startTime": [fields["startTime"]],
            "duration": [round(n_frames_total / frame_rate, decimals)],
            "totalDrivenDistance": [round(float(travelled.sum()), decimals)],
            "totalDrivenTime": [round(float(counts.sum() / frame_rate), decimals)],
            "numVehicles": [n_tracks],
            "numCars": [n_cars],
            "numTrucks": [n_tracks - n_cars],
            "upperLaneMarkings": [";".join(shortest_decimal(m) for m in image.upper)],
            "lowerLaneMarkings": [";".join(shortest_decimal(m) for m in image.lower)],
        },
        columns=list(RECORDING_META_HEADER),
    )


def _track_table(dataset: Dataset, v: dict, track_id, frame, track_starts, counts):
    """``HighDExport.tracks``: where each track comes from (episode, slot, first dataset row) and its frames."""
    import pandas as pd

    return pd.DataFrame(
        {
            "id": track_id[track_starts],
            "episode": dataset.episodes["episode"][v["episode_index"][track_starts]],
            "slot": v["slot"][track_starts],
            "initial_frame": frame[track_starts],
            "final_frame": frame[track_starts + counts - 1],
            "first_row": v["row"][track_starts],
        }
    )


def _write_recording(folder, recording_id, tracks, tracks_meta, recording, sidecar: dict, decimals: int,
                     overwrite: bool) -> dict:
    """Write the recording's four files, ``XX_tracks.csv`` last (readers find a recording by it); returns their
    paths by kind (``"tracks.csv"``, ...)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    prefix = f"{int(recording_id):02d}"
    paths = {kind: folder / f"{prefix}_{kind}" for kind in ("tracksMeta.csv", "recordingMeta.csv",
                                                             "hybridIntent.json", "tracks.csv")}
    existing = [str(p) for p in paths.values() if p.exists()]
    if existing and not overwrite:
        raise FileExistsError(f"highD recording {prefix} exists in {folder} ({existing}); pass overwrite=True")
    float_format = f"%.{int(decimals)}f"
    texts = {
        "tracksMeta.csv": tracks_meta.to_csv(index=False, float_format=float_format, lineterminator="\n"),
        "recordingMeta.csv": recording.to_csv(index=False, float_format=float_format, lineterminator="\n"),
        "hybridIntent.json": json.dumps(sidecar, indent=1) + "\n",
        "tracks.csv": tracks.to_csv(index=False, float_format=float_format, lineterminator="\n"),
    }
    _write_together([(paths[kind], texts[kind]) for kind in reversed(texts)])
    return paths


def _write_together(files: list[tuple[Path, str]]) -> None:
    """Write ``[(path, text), ...]`` all or nothing: every text goes to its temporary file
    (``hybrid.data.files.atomic_write``) before any is renamed over its path; the renames go from the last file
    to the first, so the first appears last. A failed write leaves no file changed."""
    if not files:
        return
    (path, text), rest = files[0], files[1:]

    def write(tmp):
        with open(tmp, "w", newline="") as handle:
            handle.write(text)
        _write_together(rest)

    atomic_write(path, write)
