"""The study's feature vector: a three-slot grid of neighbours around the ego car, plus the ego's pose.

Slots (mirrored when the ego car is in the left lane, so "the other lane" is always on the same side):

1. ``lead``: nearest vehicle ahead in the ego's lane;
2. ``other_ahead``: nearest vehicle in the other lane ahead of the ego's mid-point (dx >= 0);
3. ``other_behind``: nearest vehicle in the other lane behind it (dx < 0).

Only vehicles within the detection radius (50 m, centre to centre) count. Per slot, with ``d`` the signed
longitudinal centre distance (ahead > 0), ``v_i`` the relative longitudinal velocity (neighbour minus ego) and
``v_e`` the ego speed, the study's quantities are

    TTC = d / v_e,   THW = v_e / d,   rTTC = d / v_i,   rTHW = v_i / d.

The names are the study's; in standard terms TTC is the time headway (centre to centre), THW its inverse,
rTTC minus the usual time to collision and rTHW minus the inverse time to collision. The ``standard`` feature
set replaces them by the bumper-to-bumper gap, the time headway of whoever follows, the time to collision while
closing, and the inverse time to collision. Every ratio is computed with a floored denominator and clipped
(``time_cap`` seconds, ``rate_cap`` per second), so values and gradients are finite at d -> 0 and v -> 0.
An empty slot is padded with a virtual car at the detection edge moving at the ego's speed, presence 0.
Two ego features close the vector: lateral offset from the lane centre and heading, both mirrored so that
positive points toward the other lane.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from dynamics.road import Road, lane_centre, lane_index
from dynamics.state import PSI, PX, PY, world_observation
from hybrid.core._checks import check_finite_at, mask_array, numeric_array, shape_text

SLOTS = ("lead", "other_ahead", "other_behind")
PAPER = "paper"
STANDARD = "standard"
FEATURE_SETS = (PAPER, STANDARD)

_SLOT_QUANTITIES = {
    PAPER: (
        ("dx", "m"),
        ("dy", "m"),
        ("dvx", "m/s"),
        ("dvy", "m/s"),
        ("TTC", "s"),
        ("THW", "1/s"),
        ("rTTC", "s"),
        ("rTHW", "1/s"),
        ("present", "-"),
    ),
    STANDARD: (
        ("dx", "m"),
        ("dy", "m"),
        ("dvx", "m/s"),
        ("dvy", "m/s"),
        ("gap", "m"),
        ("time_headway", "s"),
        ("ttc", "s"),
        ("inverse_ttc", "1/s"),
        ("present", "-"),
    ),
}
_EGO_QUANTITIES = (("ego_lateral_offset", "m"), ("ego_heading", "rad"))

STANDARD_MEANING = {
    "TTC": "time headway, centre to centre (d / v_e)",
    "THW": "inverse time headway (v_e / d)",
    "rTTC": "minus the time to collision (d / v_rel; negative while closing on a leader)",
    "rTHW": "minus the inverse time to collision (v_rel / d)",
}
"""What the study's names are in standard terms."""


class FeatureSpec(NamedTuple):
    """How features are computed (static configuration, stored with a fitted model).

    Attributes:
        kind: ``"paper"`` (TTC, THW, rTTC, rTHW as in the study) or ``"standard"``.
        detection_radius: sensing radius, centre to centre [m].
        time_cap: clip for time-valued features [s].
        rate_cap: clip for inverse-time features [1/s].
        min_distance: floor on |d| in divisions [m].
        min_speed: floor on |v| in divisions [m/s].
        ego_length: ego length, for bumper gaps [m].
        neighbour_length: neighbours' length, for bumper gaps [m].
    """

    kind: str = PAPER
    detection_radius: float = 50.0
    time_cap: float = 10.0
    rate_cap: float = 10.0
    min_distance: float = 1.0
    min_speed: float = 0.1
    ego_length: float = 4.508
    neighbour_length: float = 4.5

    def check(self) -> FeatureSpec:
        if self.kind not in FEATURE_SETS:
            raise ValueError(f"FeatureSpec.kind must be one of {FEATURE_SETS}, got {self.kind!r}")
        for name in self._fields[1:]:
            value = getattr(self, name)
            if not (isinstance(value, int | float) and np.isfinite(value) and value > 0):
                raise ValueError(f"FeatureSpec.{name} must be a finite number > 0, got {value!r}")
        return self

    @property
    def names(self) -> tuple:
        """Names of the ``F`` features, in order."""
        return tuple(f"{s}_{q}" for s in SLOTS for q, _ in _SLOT_QUANTITIES[self.kind]) + tuple(
            q for q, _ in _EGO_QUANTITIES
        )

    @property
    def units(self) -> tuple:
        """Units of the ``F`` features, in order."""
        return tuple(u for _ in SLOTS for _, u in _SLOT_QUANTITIES[self.kind]) + tuple(u for _, u in _EGO_QUANTITIES)

    @property
    def size(self) -> int:
        return len(self.names)

    def to_json(self) -> dict:
        return self._asdict()


def _floored(x, floor):
    """``x`` pushed away from zero to at least ``floor`` in magnitude (sign kept, 0 counts as positive)."""
    return jnp.where(x >= 0, jnp.maximum(x, floor), jnp.minimum(x, -floor))


def _ratio(numerator, denominator, floor, cap):
    return jnp.clip(numerator / _floored(denominator, floor), -cap, cap)


def _slot_features(spec: FeatureSpec, dx, dy, dvx, dvy, ego_speed, present, behind):
    """``[9]`` features of one slot from relative position/velocity (already mirrored)."""
    if spec.kind == PAPER:
        quantities = (
            _ratio(dx, ego_speed, spec.min_speed, spec.time_cap),
            _ratio(ego_speed, dx, spec.min_distance, spec.rate_cap),
            _ratio(dx, dvx, spec.min_speed, spec.time_cap),
            _ratio(dvx, dx, spec.min_distance, spec.rate_cap),
        )
    else:
        gap = jnp.maximum(jnp.abs(dx) - 0.5 * (spec.ego_length + spec.neighbour_length), 0.0)
        # ahead: the ego follows and closes at -dvx; behind: the neighbour follows and closes at dvx
        closing = jnp.where(behind, dvx, -dvx)
        follower_speed = jnp.where(behind, ego_speed + dvx, ego_speed)
        safe_gap = jnp.maximum(gap, spec.min_distance)
        ttc = jnp.where(
            closing > spec.min_speed,
            jnp.minimum(safe_gap / jnp.maximum(closing, spec.min_speed), spec.time_cap),
            spec.time_cap,
        )
        quantities = (
            gap,
            jnp.minimum(gap / jnp.maximum(follower_speed, spec.min_speed), spec.time_cap),
            ttc,
            jnp.clip(closing / safe_gap, -spec.rate_cap, spec.rate_cap),
        )
    return jnp.stack([dx, dy, dvx, dvy, *quantities, present.astype(dx.dtype)])


class SlotNeighbours(NamedTuple):
    """The vehicle chosen for each of the three slots at one instant (mirrored ego-relative frame).

    Attributes (each ``[3]``, one entry per slot): ``found`` (bool), ``dx``, ``dy`` [m], ``dvx``, ``dvy``
    [m/s]; empty slots hold the padding car (detection edge, the ego's speed).
    """

    found: jnp.ndarray
    dx: jnp.ndarray
    dy: jnp.ndarray
    dvx: jnp.ndarray
    dvy: jnp.ndarray


def lane_geometry(ego_y, road: Road):
    """``(ego_lane, other_lane, side)``: the other lane is to the left if there is one; side = +1 left, -1 right."""
    ego_lane = lane_index(road, ego_y)
    has_left = ego_lane + 1 < road.n_lanes
    other_lane = jnp.where(has_left, ego_lane + 1, ego_lane - 1)
    side = jnp.where(has_left, 1.0, -1.0).astype(jnp.result_type(ego_y))
    return ego_lane, other_lane, side


def slot_neighbours(ego_state, positions, velocities, present, road: Road, detection_radius: float):
    """Pick the nearest in-range vehicle of each slot (``lead``, ``other_ahead``, ``other_behind``)."""
    ego_obs = world_observation(ego_state)
    ego_x, ego_y = ego_state[PX], ego_state[PY]
    ego_lane, other_lane, side = lane_geometry(ego_y, road)
    dx = positions[:, 0] - ego_x
    dy = (positions[:, 1] - ego_y) * side
    dvx = velocities[:, 0] - ego_obs[2]
    dvy = (velocities[:, 1] - ego_obs[3]) * side
    in_range = present & (dx**2 + (positions[:, 1] - ego_y) ** 2 <= detection_radius**2)
    lanes = lane_index(road, positions[:, 1])
    candidates = (
        in_range & (lanes == ego_lane) & (dx > 0),
        in_range & (lanes == other_lane) & (dx >= 0),
        in_range & (lanes == other_lane) & (dx < 0),
    )
    pad_dy = (lane_centre(road, other_lane) - lane_centre(road, ego_lane)) * side
    pads = ((detection_radius, 0.0), (detection_radius, pad_dy), (-detection_radius, pad_dy))
    columns = []
    for mask, (pad_dx, pad_lat) in zip(candidates, pads, strict=True):
        nearest = jnp.argmin(jnp.where(mask, jnp.abs(dx), jnp.inf))
        found = jnp.any(mask)
        columns.append(
            (
                found,
                jnp.where(found, dx[nearest], pad_dx),
                jnp.where(found, dy[nearest], pad_lat),
                jnp.where(found, dvx[nearest], 0.0),
                jnp.where(found, dvy[nearest], 0.0),
            )
        )
    return SlotNeighbours(*(jnp.stack(list(c)) for c in zip(*columns, strict=True)))


def features(ego_state, positions, velocities, present, road: Road = Road(), spec: FeatureSpec = FeatureSpec()):
    """Feature vector ``[F]`` at one instant, for ONE ego car (``vmap`` over time and episodes).

    Args:
        ego_state: ``[8]`` ego state (``dynamics.state``).
        positions: ``[M, 2]`` neighbour centre positions ``(x, y)`` in the road frame [m].
        velocities: ``[M, 2]`` neighbour velocities ``(v_x, v_y)`` in the road frame [m/s].
        present: ``[M]`` bool, which neighbours exist (or are tracked) at this instant.
        road: the road (lanes decide the slots).
        spec: feature configuration.

    Returns:
        ``[F]`` features named by ``spec.names`` (29 for both sets).
    """
    slots = slot_neighbours(ego_state, positions, velocities, present, road, spec.detection_radius)
    ego_speed = world_observation(ego_state)[2]
    blocks = [
        _slot_features(spec, slots.dx[s], slots.dy[s], slots.dvx[s], slots.dvy[s], ego_speed, slots.found[s], s == 2)
        for s in range(3)
    ]
    ego_lane, _, side = lane_geometry(ego_state[PY], road)
    offset = (ego_state[PY] - lane_centre(road, ego_lane)) * side
    blocks.append(jnp.stack([offset, ego_state[PSI] * side]))
    return jnp.concatenate(blocks)


def episode_features(
    ego_states, positions, velocities, present, road: Road = Road(), spec: FeatureSpec = FeatureSpec()
):
    """Features of a whole episode: ``[T, 8]``, ``[T, M, 2]``, ``[T, M, 2]``, ``[T, M]`` -> ``[T, F]``.

    Validates shapes and finiteness of present neighbours (NaN is allowed where ``present`` is False).
    """
    spec = spec.check()
    ego_states = jnp.asarray(ego_states)
    positions, velocities, present = jnp.asarray(positions), jnp.asarray(velocities), jnp.asarray(present)
    check_episode(ego_states, positions, velocities, present)
    positions = jnp.where(present[..., None], positions, 0.0)
    velocities = jnp.where(present[..., None], velocities, 0.0)
    return _episode_features(ego_states, positions, velocities, present.astype(bool), road, spec)


@jax.jit(static_argnames=("spec",))
def _episode_features(ego_states, positions, velocities, present, road, spec):
    return jax.vmap(features, in_axes=(0, 0, 0, 0, None, None))(ego_states, positions, velocities, present, road, spec)


def features_from_tracks(ego_states, track_means, track_valid, road: Road = Road(), spec: FeatureSpec = FeatureSpec()):
    """Features from Kalman tracks (``estimation.track_identities``) instead of true neighbour states.

    Args:
        ego_states: ``[T, 8]``.
        track_means: ``[T, M, D]`` track state means whose first four entries are ``[px, py, vx, vy]`` in the
            road frame (constant-velocity or constant-acceleration models).
        track_valid: ``[T, M]`` bool.

    Returns:
        ``[T, F]``.
    """
    track_means = jnp.asarray(track_means)
    if track_means.ndim != 3 or track_means.shape[-1] < 4:
        raise ValueError(f"track_means must have shape [T, M, D >= 4], got {list(track_means.shape)}")
    return episode_features(ego_states, track_means[..., :2], track_means[..., 2:4], track_valid, road, spec)


def check_episode(ego_states, positions, velocities, present, *, batched: bool = False):
    """Check one episode (``[T, 8]``, ``[T, M, 2]`` x2, ``[T, M]``) or, with ``batched``, equal-length episodes
    (``[E, T, 8]``, ``[E, T, M, 2]`` x2, ``[E, T, M]``) and return them as numpy arrays.

    Shapes must agree, the ego states must be finite and the neighbours finite where present (absent ones may be
    NaN); errors name the argument and the first bad episode, step (frame), neighbour and component. Integer and
    boolean states are cast to JAX's default float type; text, mappings and other dtypes get a ``TypeError``;
    ``present`` must be booleans (or 0 and 1).

    Returns:
        ``(ego_states, positions, velocities, present)``: float arrays and a bool mask.
    """
    axes = ("episode", "step") if batched else ("step",)
    ego_states = numeric_array("ego_states", ego_states)
    positions = numeric_array("positions", positions)
    velocities = numeric_array("velocities", velocities)
    present = mask_array("present", present)
    lead = len(axes)
    if ego_states.ndim != lead + 1 or ego_states.shape[-1] != 8:
        wanted = "[E, T, 8]" if batched else "[T, 8]"
        raise ValueError(f"ego_states must have shape {wanted}, got {list(ego_states.shape)}")
    sizes = ego_states.shape[:-1]
    if batched and sizes[0] == 0:
        raise ValueError("ego_states holds no episodes")
    if sizes[-1] == 0:
        raise ValueError("ego_states is empty: an episode needs at least one step")
    letters = ("E", "T")[-lead:]
    if positions.ndim != lead + 2 or positions.shape[:lead] != sizes or positions.shape[-1] != 2:
        raise ValueError(f"positions must have shape {shape_text(letters, sizes, ('M', 2))}, "
                         f"got {list(positions.shape)}")
    if velocities.shape != positions.shape:
        raise ValueError(
            f"velocities must have the shape of positions {list(positions.shape)}, got {list(velocities.shape)}"
        )
    if present.shape != positions.shape[:-1]:
        raise ValueError(f"present must have shape [{', '.join(letters)}, M] = "
                         f"{list(positions.shape[:-1])}, got {list(present.shape)}")
    check_finite_at("ego_states", ego_states, axes)
    for name, arr in (("positions", positions), ("velocities", velocities)):
        check_finite_at(name, arr, axes, ("neighbour", "component"), where=present)
    return ego_states, positions, velocities, present


class Normaliser(NamedTuple):
    """Affine feature scaling ``(z - mean) / scale`` fitted on training data (a pytree).

    Attributes:
        mean: ``[F]``.
        scale: ``[F]`` (> 0; constant features get 1).
    """

    mean: jnp.ndarray
    scale: jnp.ndarray

    def __call__(self, z):
        return (z - self.mean) / self.scale

    def to_json(self) -> dict:
        return {"mean": np.asarray(self.mean).tolist(), "scale": np.asarray(self.scale).tolist()}

    @classmethod
    def from_json(cls, data: dict) -> Normaliser:
        return cls(jnp.asarray(data["mean"]), jnp.asarray(data["scale"]))


def fit_normaliser(feature_rows, floor: float = 1e-6) -> Normaliser:
    """Mean and standard deviation per feature over ``[..., F]`` rows (all leading axes pooled)."""
    arr = np.asarray(feature_rows, dtype=np.float64)
    if arr.ndim < 1 or arr.size == 0:
        raise ValueError(f"feature_rows must be a non-empty [..., F] array, got shape {list(arr.shape)}")
    if not np.all(np.isfinite(arr)):
        raise ValueError("feature_rows must be finite")
    flat = arr.reshape(-1, arr.shape[-1])
    mean = flat.mean(axis=0)
    std = flat.std(axis=0)
    scale = np.where(std > floor, std, 1.0)
    return Normaliser(jnp.asarray(mean, dtype=jnp.float32), jnp.asarray(scale, dtype=jnp.float32))
