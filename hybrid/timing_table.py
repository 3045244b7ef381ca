"""The study's Table I for a dataset: label timing around every lane change, and TTC / THW at the transitions.

Per lane change (``hybrid.metrics.lane_change_timing`` on the ego's trajectory and the drivers' labels): T_P, the
labelled PREPARE time; Delta T_P and Delta T_LC, label onset before the bounding box leaves the lane; and the
study's TTC = d / v_e and THW = v_e / d to the lead car at the KEEP -> PREPARE and PREPARE -> CHANGE label
transitions. ``d`` comes from the true neighbour positions (``source="truth"``, what the study's simulator
logged) or from the Kalman tracks (``source="tracks"``); frames without a lead car within the detection radius
give NaN there. ``table_one`` aggregates as the study did: mean and SD of the per-driver means.
"""

from __future__ import annotations

from functools import partial

import jax
import numpy as np

from dynamics.params import VehicleParams

from .dataset import Dataset
from .features import FeatureSpec, features
from .metrics import driver_means, lane_change_timing, table_one


@partial(jax.jit, static_argnames=("road", "spec"))
def _frame_features(states, positions, velocities, present, road, spec):
    return jax.vmap(features, in_axes=(0, 0, 0, 0, None, None))(states, positions, velocities, present, road, spec)


def frame_features(dataset: Dataset, source: str = "tracks", spec: FeatureSpec = FeatureSpec(),
                   batch: int = 1 << 18) -> np.ndarray:
    """``[N, F]`` raw features of every frame (features are instantaneous, so frames are independent)."""
    states = np.nan_to_num(dataset.ego_states(), nan=0.0).astype(np.float32)
    positions, velocities, present = dataset.neighbours(source)
    out = []
    for start in range(0, dataset.n_frames, batch):
        sl = slice(start, start + batch)
        out.append(np.asarray(_frame_features(states[sl], positions[sl], velocities[sl], present[sl],
                                              dataset.road, spec)))
    return np.concatenate(out) if out else np.zeros((0, spec.size), np.float32)


def timing_rows(dataset: Dataset, source: str = "truth", spec: FeatureSpec = FeatureSpec(),
                vehicle: VehicleParams | None = None):
    """``hybrid.metrics.LabelTiming`` of every lane change in ``dataset`` (rows carry ``episode`` and ``driver``)."""
    vehicle = VehicleParams() if vehicle is None else vehicle
    if spec.kind != "paper":
        raise ValueError("the study's TTC and THW are paper features; pass a FeatureSpec of kind 'paper'")
    z = frame_features(dataset, source, spec)
    names = spec.names
    lead_present = z[:, names.index("lead_present")] > 0.5
    ttc = np.where(lead_present, z[:, names.index("lead_TTC")], np.nan)
    thw = np.where(lead_present, z[:, names.index("lead_THW")], np.nan)
    f = dataset.frames
    return lane_change_timing(
        f["time"], f["ego_py"], f["ego_psi"], f["label"], dataset.road, vehicle.length, vehicle.width,
        ttc=ttc, thw=thw, episode=f["episode"], driver=f["driver"],
    )


def study_table(dataset: Dataset, source: str = "truth"):
    """``(table_one, per_driver_means, timing)`` of ``dataset``: the study's Table I next to the paper's values."""
    timing = timing_rows(dataset, source)
    return table_one(timing.lane_changes), driver_means(timing.lane_changes), timing
