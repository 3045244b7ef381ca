"""The study's Table I for a dataset: label timing around every lane change, and TTC / THW at the transitions.

Per lane change (``hybrid.metrics.lane_change_timing`` on the ego's trajectory and the drivers' labels): T_P, the
labelled PREPARE time; Delta T_P and Delta T_LC, label onset before the bounding box leaves the lane; and the
study's TTC = d / v_e and THW = v_e / d to the lead car at the KEEP -> PREPARE and PREPARE -> CHANGE label
transitions. ``d`` comes from the true neighbour positions (``source="truth"``, what the study's simulator
logged) or from the Kalman tracks (``source="tracks"``); frames without a lead car within the detection radius
give NaN there. ``table_one`` aggregates as the study did: mean and SD of the per-driver means.
"""

from __future__ import annotations

import numpy as np

from dynamics.params import VehicleParams
from hybrid.core.features import FeatureSpec
from hybrid.data.dataset import Dataset
from hybrid.data.inputs import dataset_features
from hybrid.metrics import driver_means, lane_change_timing, table_one


def timing_rows(dataset: Dataset, source: str = "truth", spec: FeatureSpec = FeatureSpec(),
                vehicle: VehicleParams | None = None):
    """``hybrid.metrics.LabelTiming`` of every lane change in ``dataset`` (rows carry ``episode`` and ``driver``)."""
    vehicle = VehicleParams() if vehicle is None else vehicle
    if spec.kind != "paper":
        raise ValueError("the study's TTC and THW are paper features; pass a FeatureSpec of kind 'paper'")
    z = dataset_features(dataset, spec, source)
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
