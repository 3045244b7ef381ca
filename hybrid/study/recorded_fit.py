"""A ``HybridModel`` fitted to a recorded dataset (``hybrid.data.recorded.highd``, ``hybrid.data.recorded.ngsim``),
its mode posterior on every frame, and the per-manoeuvre evaluation of that posterior against the recorded lane changes.

* Graph and objective: recorded labels go KEEP -> CHANGE with no PREPARE (nobody pressed a button), so the
  supervised fit (the default) uses ``three_mode_graph(allow_keep_to_change=True)`` and learns the guard into
  CHANGE from the labelled onsets; no label leads into PREPARE, so the fit drives its probability toward zero.
  The latent fit sums the modes out (labels unused) on the study's graph, where a change must pass through
  PREPARE, so the fit has to find a PREPARE phase in the motion before each change itself.
* Windows: the batched fit needs episodes of one length, so the fit sees windows of ``window`` seconds cut from
  the episodes. By default (``max_windows=None``) they tile every episode (``tiling_windows``): consecutive
  windows share one frame, so every step of the recording is fitted on exactly once, and an episode's last window
  (or an episode shorter than a window) is padded by repeating its last frame with weight 0 on the padded steps.
  With ``max_windows``, a balanced sample (``training_windows``): windows around lane changes (the first frame in
  the new lane at 60 % of the window, moved to stay inside the episode), at most half of ``max_windows`` of them
  drawn at random (``seed``) when lane-keeping tiles can fill the rest, then non-overlapping tiles of the episodes
  from their starts; episodes shorter than a window are left out. ``FitReport`` says how many frames and lane
  changes the fit saw.
* Posterior on whole episodes: episodes are padded to a multiple of ``bucket`` frames (repeating the last frame,
  with weight 0 on the padded steps, so their likelihoods are 1 for every mode) and run in batches of
  ``batch_size``: the filtered and smoothed probabilities of the real frames are those of the unpadded episode,
  and the number of compiled shapes stays small. Frame ``k`` carries the posterior of the mode that drove the step
  from frame ``k`` to ``k + 1`` (the filter uses the data up to frame ``k + 1``: one frame of look-ahead); an
  episode's last frame repeats the one before.
* Evaluation (``hybrid.metrics.manoeuvres``, ``hybrid.metrics.alerts``): the prediction is the most probable mode
  of the filter (causal); an alert is a run of predictions other than KEEP lasting at least
  ``min_alert_duration`` seconds (shorter runs read as KEEP); a lane change is detected when an alert is on at
  its lane exit or ends at most ``tolerance`` before it, and its anticipation time is the exit time minus the
  alert's start; false alarms are alerts starting during recorded KEEP that no lane exit follows, per hour (and
  per 10 minutes) of KEEP, counted by the ego's speed and the time since its last lane change where they start
  (``false_alarm_breakdown``). ``operating_curves`` sweeps a threshold on ``1 - P(KEEP)`` of the filtered and
  the smoothed posterior (``hybrid.metrics.operating_curve``).
"""

from __future__ import annotations

import itertools
import math
from typing import NamedTuple

import numpy as np

from hybrid.core.fitting import LATENT, SUPERVISED
from hybrid.core.label_delay import advance_frame_labels, label_delay_frames
from hybrid.core.modes import three_mode_graph
from hybrid.data.inputs import dataset_lane_changes, feature_inputs
from hybrid.models.hybrid_model import DEFAULT_MIN_CHANGE_SPEED, HybridModel

OBJECTIVES = (SUPERVISED, LATENT)


SPEED_BINS = (5.0, 15.0)
"""Ego speeds [m/s] that split the false alarms: below 5, 5 to 15, 15 and above."""

SINCE_CHANGE_BINS = (3.0, 10.0)
"""Seconds since the vehicle's last lane change that split the false alarms: below 3, 3 to 10, 10 and above or
none before."""


class FitReport(NamedTuple):
    """How the model was fitted: ``objective``, ``window_frames``, ``n_windows``, ``n_lane_change_windows``,
    ``episodes_too_short`` (shorter than a window and left out; 0 when tiling), ``n_steps`` (optimiser steps),
    ``final_loss`` (mean negative log-likelihood per step), ``seconds``, then what the fit saw: ``sampler``
    (``"every frame"`` or ``"balanced sample"``), ``n_frames`` (distinct frames of the recording in a window),
    ``share_of_frames`` (of all the recording's frames), ``n_lane_changes`` (distinct lane changes with a frame in
    a window) and ``n_lane_changes_total`` (in the recording), and ``label_delay_s``, how long the labels were
    taken to lag the modes [s] (``fit_recorded``)."""

    objective: str
    window_frames: int
    n_windows: int
    n_lane_change_windows: int
    episodes_too_short: int
    n_steps: int
    final_loss: float
    seconds: float
    sampler: str = ""
    n_frames: int = 0
    share_of_frames: float = float("nan")
    n_lane_changes: int = 0
    n_lane_changes_total: int = 0
    label_delay_s: float = 0.0


def recorded_model(dataset, objective: str = SUPERVISED, emission: str = "one_step",
                   min_change_speed: float | None = DEFAULT_MIN_CHANGE_SPEED, duration_phases: int = 1) -> HybridModel:
    """An unfitted ``HybridModel`` with ``emission``, ``min_change_speed`` and ``duration_phases`` for ``dataset``'s
    road and frame rate, with the graph ``objective`` needs, and the rounding of ``dataset``'s lateral measurements
    (``meta["lateral_rounding_std"]``, where the reader gives it) as the ``measurement_rounding_std`` its fit
    includes."""
    if objective not in OBJECTIVES:
        raise ValueError(f"objective must be one of {OBJECTIVES}, got {objective!r}")
    graph = three_mode_graph(allow_keep_to_change=objective == SUPERVISED)
    model = HybridModel(graph=graph, road=dataset.road, dt=dataset.dt, emission=emission,
                        min_change_speed=min_change_speed, duration_phases=duration_phases)
    rounding = dataset.meta.get("lateral_rounding_std")
    if rounding is not None:  # a fit on these data learns noise that includes their rounding
        model.measurement_rounding_std = tuple(float(v) for v in rounding)
    return model


def training_windows(dataset, window_frames: int, max_windows: int, seed: int = 0) -> tuple[np.ndarray, int]:
    """First rows ``[W]`` of a balanced sample of ``max_windows`` fitting windows (module docstring) and how many
    are around a lane change (the first ones)."""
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
    # balance: lane-change windows fill at most half the sample when lane-keeping tiles can fill the rest
    cap = max(max_windows - len(tiles), -(-max_windows // 2))
    around = around if len(around) <= cap else np.sort(rng.choice(around, cap, False))
    room = max_windows - len(around)
    if room and len(tiles):
        tiles = np.sort(rng.choice(tiles, min(room, len(tiles)), replace=False))
    else:
        tiles = np.zeros(0, np.int64)
    return np.concatenate([around, tiles]), len(around)


def tiling_windows(dataset, window_frames: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(starts, first_new, n_real)``, each ``[W]``: windows of ``window_frames`` frames tiling every episode so
    that each step (frame ``k`` to ``k + 1``) counts in exactly one window.

    Consecutive windows of an episode share one frame; an episode's last window ends at the episode's end and
    counts only its steps from ``first_new`` on (the earlier ones are the previous window's). An episode shorter
    than a window has one window whose first ``n_real`` frames are the episode's (the rest padding). Episodes of
    one frame have no step and no window.
    """
    if not (isinstance(window_frames, int) and window_frames >= 3):
        raise ValueError(f"window_frames must be an int >= 3, got {window_frames!r}")
    starts, first_new, n_real = [], [], []
    for first, end in itertools.pairwise(dataset.episode_bounds.tolist()):
        length = end - first
        if length < 2:
            continue
        if length <= window_frames:
            starts.append(first), first_new.append(0), n_real.append(length)
            continue
        tiles = np.arange(first, end - window_frames + 1, window_frames - 1).tolist()
        starts += tiles
        first_new += [0] * len(tiles)
        covered_to = tiles[-1] + window_frames - 1  # the last frame covered so far
        if covered_to < end - 1:
            starts.append(end - window_frames)
            first_new.append(covered_to - (end - window_frames))
        n_real += [window_frames] * (len(starts) - len(n_real))
    return tuple(np.asarray(a, np.int64) for a in (starts, first_new, n_real))


def _gather(arrays, starts, n_real, length):
    index = starts[:, None] + np.minimum(np.arange(length)[None, :], n_real[:, None] - 1)
    return [a[index] for a in arrays]


def window_coverage(dataset, starts, n_real) -> tuple[int, int, int]:
    """Distinct frames in the windows, distinct lane changes with a frame in them, lane changes in ``dataset``."""
    covered = np.zeros(dataset.n_frames + 1, np.int64)
    np.add.at(covered, starts, 1)
    np.add.at(covered, starts + n_real, -1)
    covered = np.cumsum(covered[:-1]) > 0
    change = dataset.frames.get("lane_change_id")
    if change is None:
        return int(covered.sum()), 0, 0
    episode, change = np.asarray(dataset.frames["episode"]), np.asarray(change)
    pairs = np.unique(np.stack([episode, change])[:, change >= 0], axis=1)
    seen = np.unique(np.stack([episode, change])[:, covered & (change >= 0)], axis=1)
    return int(covered.sum()), int(seen.shape[1]), int(pairs.shape[1])


def fit_recorded(
    dataset,
    objective: str = SUPERVISED,
    window: float = 8.0,
    max_windows: int | None = None,
    n_steps: int = 200,
    batch_size: int = 16,
    polish_steps: int = 20,
    seed: int = 0,
    emission: str = "one_step",
    devices=None,
    min_change_speed: float | None = DEFAULT_MIN_CHANGE_SPEED,
    duration_phases: int = 1,
    label_delay: float = 0.0,
) -> tuple[HybridModel, FitReport]:
    """Fit a ``HybridModel`` to windows of ``window`` seconds of ``dataset`` (module docstring).

    Args:
        dataset: an imported dataset (``label`` KEEP/CHANGE, ``lane_change_id``, ...).
        objective: ``"supervised"`` (recorded labels, KEEP -> CHANGE allowed) or ``"latent"`` (modes summed out,
            PREPARE before CHANGE).
        window: window length [s].
        max_windows: None (default) fits on every frame (``tiling_windows``); a number fits on a balanced sample
            of that many windows (``training_windows``).
        n_steps, batch_size, polish_steps: as ``hybrid.core.fitting.fit`` (Adam steps, windows per step, L-BFGS
            iterations at the end).
        seed: windows drawn and minibatches.
        emission: the model's emission, ``"one_step"`` or ``"switching"`` (``HybridModel``).
        devices: None (one device) or the devices to fit over, data-parallel along the window axis
            (``hybrid.core.fitting.fit``), e.g. ``jax.devices()``. With several processes each process reads the
            same recordings, cuts the same windows and calls this with the same arguments; every window is placed
            once as a global array over the devices, each device computes its share of each minibatch, and every
            process gets the same model back.
        min_change_speed: the model's low-speed gate [m/s] (``HybridModel``; None or 0: none).
        duration_phases: phases per mode (``HybridModel``; 1: geometric mode durations; the one-step emission).
        label_delay: how long [s] the labels lag the modes they name (an annotator's or a button's delay): each
            episode's labels are taken that much earlier before the windows are cut (``HybridModel.fit``; 0: as
            they are).

    Raises:
        ValueError: bad options, or no episode as long as a window.
    """
    if not (isinstance(window, int | float) and math.isfinite(window) and window > 0):
        raise ValueError(f"window must be a positive number of seconds, got {window!r}")
    if isinstance(label_delay, tuple | dict):
        raise ValueError("label_delay must be one number of seconds here (a recording's labels switch only into and "
                         f"out of CHANGE), got a delay per switch {label_delay!r}")
    model = recorded_model(dataset, objective, emission, min_change_speed, duration_phases)
    lead = label_delay_frames(label_delay, dataset.dt)
    window_frames = max(3, round(window / dataset.dt))
    lengths = dataset.episodes["n_frames"]
    if max_windows is None:
        window_frames = min(window_frames, max(3, int(np.max(lengths, initial=0))))  # no window of padding only
        starts, first_new, n_real = tiling_windows(dataset, window_frames)
        too_short, sampler = 0, "every frame"
        change = dataset.frames.get("lane_change_id")
        n_around = 0 if change is None else int(np.sum(
            [np.any(np.asarray(change)[s : s + n] >= 0) for s, n in zip(starts, n_real, strict=True)]))
        if not len(starts):
            raise ValueError("no episode has two frames to fit on")
    else:
        starts, n_around = training_windows(dataset, window_frames, max_windows, seed)
        n_real = np.full(len(starts), window_frames, np.int64)
        first_new = np.zeros(len(starts), np.int64)
        too_short, sampler = int(np.sum(lengths < window_frames)), "balanced sample"
        if not len(starts):
            raise ValueError(
                f"no episode is as long as a window of {window:g} s ({window_frames} frames; the longest has "
                f"{int(lengths.max()) if len(lengths) else 0}); pass a shorter window"
            )
    ego, positions, velocities, present = feature_inputs(dataset)
    labels = np.asarray(dataset.frames["label"], np.int32)
    bounds = np.asarray(dataset.episode_bounds)
    labels = advance_frame_labels(labels, np.repeat(np.arange(bounds.size - 1), np.diff(bounds)), lead)
    ego, positions, velocities, present, labels = _gather((ego, positions, velocities, present, labels), starts,
                                                          n_real, window_frames)
    train = model.episodes(ego, positions, velocities, present, labels)
    offset = np.arange(window_frames)[None, :]
    counted_steps = (offset[:, :-1] >= first_new[:, None]) & (offset[:, 1:] < n_real[:, None])
    # each frame once: a window's first frame is the previous window's last unless it starts its episode
    frame_from = np.where(first_new > 0, first_new + 1, (~np.isin(starts, dataset.episode_bounds[:-1])).astype(int))
    real = (offset < n_real[:, None]) & (offset >= frame_from[:, None])
    windows_overlap = not (real.all() and counted_steps.all())
    if windows_overlap:
        import jax.numpy as jnp

        from hybrid.core.features import fit_normaliser

        train = train._replace(weights=jnp.asarray(counted_steps, jnp.float32))
        model.normaliser = fit_normaliser(np.asarray(train.features)[real])  # each frame of the recording once
    model.fit(train, objective=objective, refit_normaliser=not windows_overlap, n_steps=int(n_steps),
              batch_size=int(batch_size), polish_steps=int(polish_steps), eval_every=max(1, min(10, int(n_steps))),
              seed=seed, devices=devices)
    history = model.history
    n_frames, n_changes, n_changes_total = window_coverage(dataset, starts, n_real)
    report = FitReport(objective, int(window_frames), len(starts), int(n_around), too_short, int(n_steps),
                       float(history.train_loss[-1]) if history.train_loss else float("nan"), float(history.seconds),
                       sampler, n_frames, n_frames / dataset.n_frames if dataset.n_frames else float("nan"),
                       n_changes, n_changes_total, float(label_delay))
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
                         max_horizon: float | None = None, min_alert_duration: float | None = None):
    """``(detections, alarms, summary)``: per lane change (with an observed lane exit) whether and how early the
    ``prediction [N]`` announced it with alerts of at least ``min_alert_duration`` [s] (default
    ``hybrid.metrics.DEFAULT_MIN_ALERT_DURATION``), the false alarms, and ``hybrid.metrics.manoeuvre_summary`` plus
    counts, false alarms per 10 min and ``false_alarm_breakdown``."""
    from hybrid.metrics import (
        DEFAULT_MAX_HORIZON,
        DEFAULT_MIN_ALERT_DURATION,
        DEFAULT_TOLERANCE,
        detect_lane_changes,
        false_alarms,
        manoeuvre_summary,
        suppress_short_alerts,
    )

    tolerance = DEFAULT_TOLERANCE if tolerance is None else tolerance
    max_horizon = DEFAULT_MAX_HORIZON if max_horizon is None else max_horizon
    min_alert_duration = DEFAULT_MIN_ALERT_DURATION if min_alert_duration is None else min_alert_duration
    changes = dataset_lane_changes(dataset)
    all_changes = changes
    observed = np.isfinite(changes["lane_exit_time"])
    changes = {key: np.asarray(v)[observed] for key, v in changes.items()}
    frames = dataset.frames
    alerts = suppress_short_alerts(frames["time"], prediction, min_duration=min_alert_duration,
                                   episode=frames["episode"], n_modes=n_modes)
    common = dict(episode=frames["episode"], exit_episode=changes["episode"], max_horizon=max_horizon,
                  n_modes=n_modes)
    detections = detect_lane_changes(frames["time"], alerts, changes["lane_exit_time"], tolerance=tolerance,
                                     **common)
    for key in ("episode", "index_in_episode", "direction", "lane_exit_time", "lane_crossing_time", "onset_time"):
        detections.insert(len(detections.columns), key, changes[key])
    alarms = false_alarms(frames["time"], alerts, frames["label"], changes["lane_exit_time"], **common)
    summary = manoeuvre_summary(detections, alarms)
    summary["n_detected"] = int(detections["detected"].sum())
    summary["lane_exits_not_observed"] = int(np.sum(~observed))
    summary["tolerance"] = float(tolerance)
    summary["max_horizon"] = float(max_horizon)
    summary["min_alert_duration"] = float(min_alert_duration)
    summary["false_alarms_per_10min"] = float(alarms.per_hour) / 6.0
    summary["alerts"] = int(alarms.alert_count)
    summary["alerts_removed_as_too_short"] = _run_count(np.asarray(prediction) != 0, frames["episode"]) - \
        int(alarms.alert_count)
    change_time = np.where(np.isfinite(all_changes["lane_crossing_time"]), all_changes["lane_crossing_time"],
                           all_changes["lane_exit_time"])
    summary["false_alarm_breakdown"] = false_alarm_breakdown(
        frames["time"], ego_speed(dataset), frames["episode"], alarms.start_index, all_changes["episode"],
        change_time)
    return detections, alarms, summary


def _run_count(on: np.ndarray, episode) -> int:
    """Runs of ``on`` frames, a run broken at every episode boundary."""
    episode = np.asarray(episode)
    start = on & np.r_[True, ~on[:-1] | (episode[1:] != episode[:-1])] if on.size else on
    return int(np.sum(start))


def ego_speed(dataset) -> np.ndarray:
    """``[N]`` the ego's speed [m/s] per frame (the norm of its velocity)."""
    return np.hypot(np.asarray(dataset.frames["ego_vx"], np.float64), np.asarray(dataset.frames["ego_vy"], np.float64))


def false_alarm_breakdown(time, speed, episode, start_index, change_episode, change_time) -> dict:
    """Where false alarms start: counts by the ego's speed and by the time since its last lane change.

    Args:
        time: ``[N]`` frame times [s]; ``speed``: ``[N]`` ego speed [m/s]; ``episode``: ``[N]`` episode ids.
        start_index: ``[A]`` first frame of each false alarm.
        change_episode, change_time: ``[C]`` the episode and time [s] of every lane change (its lane crossing);
            NaN times are ignored.

    Returns:
        ``{"by_speed": {"< 5 m/s": n, "5-15 m/s": n, ">= 15 m/s": n}, "by_time_since_lane_change": {"< 3 s": n,
        "3-10 s": n, ">= 10 s or none": n}}`` with the bins of ``SPEED_BINS`` and ``SINCE_CHANGE_BINS``.
    """
    start = np.asarray(start_index, np.int64)
    time = np.asarray(time, np.float64)
    speed_at = np.asarray(speed, np.float64)[start]
    lo, hi = SPEED_BINS
    by_speed = {f"< {lo:g} m/s": int(np.sum(speed_at < lo)),
                f"{lo:g}-{hi:g} m/s": int(np.sum((speed_at >= lo) & (speed_at < hi))),
                f">= {hi:g} m/s": int(np.sum(speed_at >= hi))}
    change_episode = np.asarray(change_episode)
    change_time = np.asarray(change_time, np.float64)
    since = np.full(start.shape[0], np.inf)
    for i, row in enumerate(start):
        before = change_time[(change_episode == np.asarray(episode)[row]) & (change_time <= time[row])]
        if before.size:
            since[i] = time[row] - before.max()
    lo, hi = SINCE_CHANGE_BINS
    by_since = {f"< {lo:g} s": int(np.sum(since < lo)), f"{lo:g}-{hi:g} s": int(np.sum((since >= lo) & (since < hi))),
                f">= {hi:g} s or none": int(np.sum(since >= hi))}
    return {"by_speed": by_speed, "by_time_since_lane_change": by_since}


def operating_curves(dataset, filtered, smoothed, min_alert_duration: float | None = None,
                     tolerance: float | None = None, max_horizon: float | None = None):
    """``(curve, headline)``: ``hybrid.metrics.operating_curve`` of ``1 - P(KEEP)`` for the ``filtered`` and the
    ``smoothed`` posterior ``[N, K]`` (one table, a ``posterior`` column first), and per posterior the
    anticipation [s] at 1 false alarm per 10 min and the false alarms per 10 min at 95 % detection."""
    import pandas as pd

    from hybrid.metrics import (
        DEFAULT_MAX_HORIZON,
        DEFAULT_MIN_ALERT_DURATION,
        DEFAULT_TOLERANCE,
        anticipation_at_false_alarm_rate,
        false_alarms_at_detection_rate,
        operating_curve,
    )

    changes = dataset_lane_changes(dataset)
    observed = np.isfinite(changes["lane_exit_time"])
    frames = dataset.frames
    options = dict(episode=frames["episode"], exit_episode=np.asarray(changes["episode"])[observed],
                   min_duration=DEFAULT_MIN_ALERT_DURATION if min_alert_duration is None else min_alert_duration,
                   tolerance=DEFAULT_TOLERANCE if tolerance is None else tolerance,
                   max_horizon=DEFAULT_MAX_HORIZON if max_horizon is None else max_horizon)
    tables, headline = [], {}
    for name, posterior in (("filtered", filtered), ("smoothed", smoothed)):
        not_keep = np.clip(1.0 - np.asarray(posterior, np.float64)[:, 0], 0.0, 1.0)
        curve = operating_curve(frames["time"], not_keep, frames["label"],
                                np.asarray(changes["lane_exit_time"])[observed], **options)
        curve.insert(0, "posterior", name)
        tables.append(curve)
        headline[name] = {"anticipation_at_1_false_alarm_per_10min": anticipation_at_false_alarm_rate(curve, 1.0),
                          "false_alarms_per_10min_at_95_detection": false_alarms_at_detection_rate(curve, 0.95)}
    return pd.concat(tables, ignore_index=True), headline
