"""What the driver's controller needs from the traffic at each instant, from the same slots as the features.

``episode_environment`` turns ego states and neighbour positions/velocities (true states or Kalman tracks) into a
``dynamics.DrivingContext`` per step: the ego's lane centre and the other lane's centre, the gap and speed of
the lead car (bumper to bumper; inf when there is none), and the gap in the other lane between the cars ahead
and behind (its centre and speed).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from dynamics.controllers import DrivingContext
from dynamics.road import Road, lane_centre
from dynamics.state import PY, world_observation
from hybrid.core.features import FeatureSpec, lane_geometry, slot_neighbours

ONE_SIDED_GAP_MARGIN = 15.0
"""With a car on one side only, the chosen gap lies this far behind the car ahead / ahead of the car behind [m]."""


def environment(ego_state, positions, velocities, present, road: Road = Road(), spec: FeatureSpec = FeatureSpec()):
    """``DrivingContext`` (scalar fields) at one instant for ONE ego car; see the module docstring."""
    slots = slot_neighbours(ego_state, positions, velocities, present, road, spec.detection_radius)
    ego_speed = world_observation(ego_state)[2]
    ego_lane, other_lane, _ = lane_geometry(ego_state[PY], road)
    lead_gap = jnp.where(slots.found[0], slots.dx[0] - 0.5 * (spec.ego_length + spec.neighbour_length), jnp.inf)
    either = slots.found[1] | slots.found[2]
    both = slots.found[1] & slots.found[2]
    gap_offset = jnp.where(
        both,
        0.5 * (slots.dx[1] + slots.dx[2]),
        jnp.where(slots.found[1], slots.dx[1] - ONE_SIDED_GAP_MARGIN, slots.dx[2] + ONE_SIDED_GAP_MARGIN),
    )
    n_found = jnp.maximum(slots.found[1].astype(ego_speed.dtype) + slots.found[2], 1.0)
    gap_speed = ego_speed + (slots.dvx[1] * slots.found[1] + slots.dvx[2] * slots.found[2]) / n_found
    return DrivingContext(
        lane_y=lane_centre(road, ego_lane),
        target_lane_y=lane_centre(road, other_lane),
        time_in_mode=jnp.zeros_like(ego_speed),
        mode_start_y=ego_state[PY],
        lead_gap=lead_gap,
        lead_speed=ego_speed + slots.dvx[0],
        gap_present=either.astype(ego_speed.dtype),
        gap_offset=jnp.where(either, gap_offset, 0.0),
        gap_speed=jnp.where(either, gap_speed, ego_speed),
    )


def episode_environment(
    ego_states, positions, velocities, present, road: Road = Road(), spec: FeatureSpec = FeatureSpec()
) -> DrivingContext:
    """``DrivingContext`` with ``[T]`` fields for an episode (shapes as ``features.episode_features``)."""
    positions = jnp.where(jnp.asarray(present)[..., None], jnp.asarray(positions), 0.0)
    velocities = jnp.where(jnp.asarray(present)[..., None], jnp.asarray(velocities), 0.0)
    return _episode_environment(jnp.asarray(ego_states), positions, velocities, jnp.asarray(present, bool), road, spec)


@jax.jit(static_argnames=("spec",))
def _episode_environment(ego_states, positions, velocities, present, road, spec):
    return jax.vmap(environment, in_axes=(0, 0, 0, 0, None, None))(
        ego_states, positions, velocities, present, road, spec
    )
