"""Per-frame inputs of the features, shared by synthetic and recorded datasets: the arrays
``hybrid.core.features.episode_features`` takes (``feature_inputs``), the features of every frame
(``dataset_features``), and the lane changes of an imported dataset, one row per change
(``dataset_lane_changes``, from the label columns of ``hybrid.data.recorded.lane_change_labels``)."""

from __future__ import annotations

import numpy as np

from dynamics.state import STATE_NAMES


def _rows_of(dataset, episode) -> slice:
    if episode is None:
        return slice(0, dataset.n_frames)
    ids = dataset.episodes["episode"]
    where = np.flatnonzero(ids == episode)
    if not len(where):
        raise ValueError(f"episode {episode!r} is not in this dataset")
    bounds = dataset.episode_bounds
    return slice(int(bounds[where[0]]), int(bounds[where[0] + 1]))


def feature_inputs(dataset, episode: int | None = None, source: str = "tracks"):
    """The arrays ``hybrid.core.features.episode_features`` takes, for one episode (by id) or all frames.

    State components a recording does not have (roll angle and rate) are 0 here; they do not enter the
    features.

    Returns:
        ``(ego_states [T, 8], positions [T, M, 2], velocities [T, M, 2], present [T, M])``, float32 / bool.
    """
    rows = _rows_of(dataset, episode)
    positions, velocities, present = dataset.neighbours(source)
    ego = dataset.ego_states()[rows].astype(np.float32)
    for i, name in enumerate(STATE_NAMES):
        if f"ego_{name}" not in dataset.frames:
            ego[:, i] = 0.0
    return ego, positions[rows], velocities[rows], present[rows]


def dataset_features(dataset, spec=None, source: str = "tracks", chunk_size: int = 1 << 16) -> np.ndarray:
    """Features ``[N, F]`` of every frame, computed in chunks of ``chunk_size`` frames.

    Features are per instant, so frames of all episodes can share a batch; the last chunk is padded to the
    same size, so the features compile once.
    """
    from hybrid.core.features import FeatureSpec, episode_features

    spec = FeatureSpec() if spec is None else spec
    if not (isinstance(chunk_size, int) and chunk_size > 0):
        raise ValueError(f"chunk_size must be a positive int, got {chunk_size!r}")
    ego, positions, velocities, present = feature_inputs(dataset, None, source)
    n = len(ego)
    size = min(chunk_size, max(n, 1))
    out = np.empty((n, spec.size), np.float32)
    road = dataset.road
    for start in range(0, n, size):
        stop = min(start + size, n)
        pad = size - (stop - start)
        block = [a[start:stop] for a in (ego, positions, velocities, present)]
        if pad:
            block = [np.concatenate([a, np.repeat(a[-1:], pad, axis=0)]) for a in block]
        out[start:stop] = np.asarray(episode_features(*block, road=road, spec=spec))[: stop - start]
    return out


def dataset_lane_changes(dataset) -> dict:
    """One row per lane change of an imported dataset, from its frame columns: ``episode, index_in_episode,
    direction, onset_time, settle_time`` (first and last CHANGE frame) [s], ``lane_exit_time``,
    ``lane_crossing_time`` [s]; each ``[C]``."""
    frames = dataset.frames
    change = frames["lane_change_id"]
    episode = frames["episode"]
    boundary = np.r_[True, (change[1:] != change[:-1]) | (episode[1:] != episode[:-1])] if len(change) else (
        np.zeros(0, bool))
    run_first = np.flatnonzero(boundary)
    run_last = np.r_[run_first[1:], len(change)] - 1
    marked = change[run_first] >= 0
    first, last = run_first[marked], run_last[marked].astype(np.int64)
    return {
        "episode": episode[first],
        "index_in_episode": change[first].astype(np.int64),
        "direction": frames["lane_change_direction"][first].astype(np.int64),
        "onset_time": frames["time"][first],
        "settle_time": frames["time"][last],
        "lane_exit_time": frames["lane_exit_time"][first],
        "lane_crossing_time": frames["lane_crossing_time"][first],
    }

