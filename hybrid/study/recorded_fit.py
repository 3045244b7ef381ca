"""A ``HybridModel`` fitted to a recorded dataset (``hybrid.data.recorded.highd``, ``hybrid.data.recorded.ngsim``),
its mode posterior on every frame, and the per-manoeuvre evaluation of that posterior against the recorded lane changes.

* Graph and objective: recorded labels go KEEP -> CHANGE with no PREPARE (nobody pressed a button), so the
  supervised fit (the default) uses ``three_mode_graph(allow_keep_to_change=True)`` and learns the guard into
  CHANGE from the labelled onsets; no label leads into PREPARE, so the fit drives its probability toward zero.
  The latent fit sums the modes out (labels unused) on the study's graph, where a change must pass through
  PREPARE, so the fit has to find a PREPARE phase in the motion before each change itself.
* Windows: the batched fit needs episodes of one length, so the fit sees windows of ``window`` frames cut from the
  episodes: one around each lane change (its first frame in the new lane at 60 % of the window, moved to stay
  inside the episode), then non-overlapping tiles of every episode from its start, drawn at random (``seed``) to
  fill ``max_windows``. Episodes shorter than a window are not fitted on.
* Posterior on whole episodes: episodes are padded to a multiple of ``bucket`` frames (repeating the last frame,
  with weight 0 on the padded steps, so their likelihoods are 1 for every mode) and run in batches of
  ``batch_size``: the filtered and smoothed probabilities of the real frames are those of the unpadded episode,
  and the number of compiled shapes stays small. Frame ``k`` carries the posterior of the mode that drove the step
  from frame ``k`` to ``k + 1`` (the filter uses the data up to frame ``k + 1``: one frame of look-ahead); an
  episode's last frame repeats the one before.
* Evaluation (``hybrid.metrics.manoeuvres``): the prediction is the most probable mode of the filter (causal); a
  lane change is detected when an alert (any mode but KEEP) is on at its lane exit or ends at most ``tolerance``
  before it, and its anticipation time is the exit time minus the alert's start; false alarms are alerts during
  recorded KEEP that no lane exit follows, per hour of KEEP.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from hybrid.core.fitting import LATENT, SUPERVISED
from hybrid.core.modes import three_mode_graph
from hybrid.data.inputs import dataset_lane_changes, feature_inputs
from hybrid.models.hybrid_model import HybridModel

OBJECTIVES = (SUPERVISED, LATENT)


class FitReport(NamedTuple):
    """How the model was fitted: ``objective``, ``window_frames``, ``n_windows``, ``n_lane_change_windows``,
    ``episodes_too_short`` (shorter than a window), ``n_steps``, ``final_loss`` (mean negative log-likelihood
    per step), ``seconds``."""

    objective: str
    window_frames: int
    n_windows: int
    n_lane_change_windows: int
    episodes_too_short: int
    n_steps: int
    final_loss: float
    seconds: float


def recorded_model(dataset, objective: str = SUPERVISED) -> HybridModel:
    """An unfitted ``HybridModel`` for ``dataset``'s road and frame rate, with the graph ``objective`` needs."""
    if objective not in OBJECTIVES:
        raise ValueError(f"objective must be one of {OBJECTIVES}, got {objective!r}")
    graph = three_mode_graph(allow_keep_to_change=objective == SUPERVISED)
    return HybridModel(graph=graph, road=dataset.road, dt=dataset.dt)


def training_windows(dataset, window_frames: int, max_windows: int, seed: int = 0) -> tuple[np.ndarray, int]:
    """First rows ``[W]`` of the fitting windows (module docstring) and how many hold a lane change."""
    if not (isinstance(window_frames, int) and window_frames >= 3):
        raise ValueError(f"window_frames must be an int >= 3, got {window_frames!r}")
    if not (isinstance(max_windows, int) and max_windows >= 1):
        raise ValueError(f"max_windows must be an int >= 1, got {max_windows!r}")
    bounds = dataset.episode_bounds
    first, end = bounds[:-1], bounds[1:]
    long_enough = end - first >= window_frames
    episode_index = np.repeat(np.arange(dataset.n_episodes), dataset.episodes["n_frames"])
    change = dataset.frames.get("lane_change_id")
    around = []
    if change is not None:
        lane_change_rows = np.flatnonzero(np.r_[False, (change[1:] >= 0) & (change[1:] != change[:-1])])
        crossing = dataset.frames.get("lane_crossing_time")
        for row in lane_change_rows:
            e = episode_index[row]
            if not long_enough[e]:
                continue
            # the first frame in the new lane: the first frame at or after the crossing time
            k = row
            if crossing is not None and np.isfinite(crossing[row]):
                k = row + int(np.searchsorted(dataset.frames["time"][row : end[e]], crossing[row]))
            start = min(max(k - int(0.6 * window_frames), first[e]), end[e] - window_frames)
            around.append(start)
    around = np.unique(np.asarray(around, np.int64))
    tiles = np.concatenate(
        [np.arange(f, e - window_frames + 1, window_frames) for f, e in zip(first[long_enough], end[long_enough],
                                                                            strict=True)]
        or [np.zeros(0, np.int64)]
    ).astype(np.int64)
    rng = np.random.default_rng(seed)
    around = around[:max_windows] if len(around) <= max_windows else np.sort(rng.choice(around, max_windows, False))
    room = max_windows - len(around)
    if room and len(tiles):
        tiles = np.sort(rng.choice(tiles, min(room, len(tiles)), replace=False))
    else:
        tiles = np.zeros(0, np.int64)
    return np.concatenate([around, tiles]), len(around)


def _gather(arrays, starts, length):
    index = starts[:, None] + np.arange(length)[None, :]
    return [a[index] for a in arrays]


def fit_recorded(
    dataset,
    objective: str = SUPERVISED,
    window: float = 8.0,
    max_windows: int = 64,
    n_steps: int = 200,
    batch_size: int = 16,
    polish_steps: int = 20,
    seed: int = 0,
) -> tuple[HybridModel, FitReport]:
    """Fit a ``HybridModel`` to windows of ``window`` seconds of ``dataset`` (module docstring).

    Args:
        dataset: an imported dataset (``label`` KEEP/CHANGE, ``lane_change_id``, ...).
        objective: ``"supervised"`` (recorded labels, KEEP -> CHANGE allowed) or ``"latent"`` (modes summed out,
            PREPARE before CHANGE).
        window: window length [s].
        max_windows: most windows fitted on.
        n_steps, batch_size, polish_steps: as ``hybrid.core.fitting.fit`` (Adam steps, windows per step, L-BFGS
            iterations at the end).
        seed: windows drawn and minibatches.

    Raises:
        ValueError: bad options, or no episode as long as a window.
    """
    if not (isinstance(window, int | float) and math.isfinite(window) and window > 0):
        raise ValueError(f"window must be a positive number of seconds, got {window!r}")
    model = recorded_model(dataset, objective)
    window_frames = max(3, round(window / dataset.dt))
    starts, n_around = training_windows(dataset, window_frames, max_windows, seed)
    lengths = dataset.episodes["n_frames"]
    too_short = int(np.sum(lengths < window_frames))
    if not len(starts):
        raise ValueError(
            f"no episode is as long as a window of {window:g} s ({window_frames} frames; the longest has "
            f"{int(lengths.max()) if len(lengths) else 0}); pass a shorter window"
        )
    ego, positions, velocities, present = feature_inputs(dataset)
    labels = np.asarray(dataset.frames["label"], np.int32)
    ego, positions, velocities, present, labels = _gather((ego, positions, velocities, present, labels), starts,
                                                          window_frames)
    train = model.episodes(ego, positions, velocities, present, labels)
    model.fit(train, objective=objective, n_steps=int(n_steps), batch_size=int(batch_size),
              polish_steps=int(polish_steps), eval_every=max(1, min(10, int(n_steps))),
              seed=seed)
    history = model.history
    report = FitReport(objective, int(window_frames), len(starts), int(n_around), too_short, int(n_steps),
                       float(history.train_loss[-1]) if history.train_loss else float("nan"), float(history.seconds))
    return model, report


def dataset_posterior(model: HybridModel, dataset, batch_size: int = 32, bucket: int = 256,
                      likelihood_temperature: float | None = None):
    """Filtered and smoothed mode probabilities ``[N, K]`` of every frame (module docstring), at
    ``likelihood_temperature`` (``HybridModel.posterior``; default the model's own)."""
    import jax.numpy as jnp

    if not (isinstance(batch_size, int) and batch_size >= 1 and isinstance(bucket, int) and bucket >= 3):
        raise ValueError(f"batch_size must be an int >= 1 and bucket an int >= 3, got {batch_size!r}, {bucket!r}")
    k = model.graph.n_modes
    n = dataset.n_frames
    filtered = np.full((n, k), np.nan, np.float32)
    smoothed = np.full((n, k), np.nan, np.float32)
    arrays = feature_inputs(dataset)
    bounds = dataset.episode_bounds
    lengths = np.diff(bounds)
    short = np.flatnonzero(lengths < 3)
    if len(short):
        raise ValueError(f"episode {dataset.episodes['episode'][short[0]]} has {lengths[short[0]]} frames; the "
                         "posterior needs at least 3")
    padded = np.maximum(bucket, -(-lengths // bucket) * bucket)
    for size in np.unique(padded):
        members = np.flatnonzero(padded == size)
        for i in range(0, len(members), batch_size):
            chunk = members[i : i + batch_size]
            if len(members) > batch_size:  # one batch shape per bucket
                chunk_full = np.r_[chunk, np.repeat(chunk[-1:], batch_size - len(chunk))]
            else:
                chunk_full = chunk
            first, last = bounds[chunk_full][:, None], bounds[chunk_full + 1][:, None] - 1
            index = np.minimum(first + np.arange(size)[None, :], last)
            ego, positions, velocities, present = (a[index] for a in arrays)
            episodes = model.episodes(ego, positions, velocities, present)
            steps = np.arange(size - 1)[None, :] < (lengths[chunk_full] - 1)[:, None]
            episodes = episodes._replace(weights=jnp.asarray(steps, jnp.float32))
            post = model.posterior(episodes, likelihood_temperature)
            f, s = np.asarray(post.filtered), np.asarray(post.smoothed)
            for j, e in enumerate(chunk):
                lo, t = bounds[e], lengths[e]
                filtered[lo : lo + t - 1], smoothed[lo : lo + t - 1] = f[j, : t - 1], s[j, : t - 1]
                filtered[lo + t - 1], smoothed[lo + t - 1] = f[j, t - 2], s[j, t - 2]
    return filtered, smoothed


def manoeuvre_evaluation(dataset, prediction, n_modes: int, tolerance: float | None = None,
                         max_horizon: float | None = None):
    """``(detections, alarms, summary)``: per lane change (with an observed lane exit) whether and how early the
    ``prediction [N]`` announced it, the false alarms, and ``hybrid.metrics.manoeuvre_summary`` plus counts."""
    from hybrid.metrics import (
        DEFAULT_MAX_HORIZON,
        DEFAULT_TOLERANCE,
        detect_lane_changes,
        false_alarms,
        manoeuvre_summary,
    )

    tolerance = DEFAULT_TOLERANCE if tolerance is None else tolerance
    max_horizon = DEFAULT_MAX_HORIZON if max_horizon is None else max_horizon
    changes = dataset_lane_changes(dataset)
    observed = np.isfinite(changes["lane_exit_time"])
    changes = {key: np.asarray(v)[observed] for key, v in changes.items()}
    frames = dataset.frames
    common = dict(episode=frames["episode"], exit_episode=changes["episode"], max_horizon=max_horizon,
                  n_modes=n_modes)
    detections = detect_lane_changes(frames["time"], prediction, changes["lane_exit_time"], tolerance=tolerance,
                                     **common)
    for key in ("episode", "index_in_episode", "direction", "lane_exit_time", "lane_crossing_time", "onset_time"):
        detections.insert(len(detections.columns), key, changes[key])
    alarms = false_alarms(frames["time"], prediction, frames["label"], changes["lane_exit_time"], **common)
    summary = manoeuvre_summary(detections, alarms)
    summary["n_detected"] = int(detections["detected"].sum())
    summary["lane_exits_not_observed"] = int(np.sum(~observed))
    summary["tolerance"] = float(tolerance)
    summary["max_horizon"] = float(max_horizon)
    return detections, alarms, summary
