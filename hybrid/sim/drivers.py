"""Synthetic drivers: ground-truth hybrid models with interpretable traits, and an out-of-family rule driver.

A **logistic driver** (``kind = LOGISTIC``) is a hybrid model of the study's form: its guard is a multinomial
logistic transition on the 29 raw paper features, built from thresholds a person can read:

* KEEP -> PREPARE when the lead's headway ``TTC = d / v_e`` falls below ``prepare_headway`` (rate
  ``prepare_rate`` per second at the threshold, ``sharpness`` e-folds per second of headway), sooner when closing;
* PREPARE -> KEEP (give up) once the headway is back above ``abort_headway``;
* PREPARE -> CHANGE at ``change_rate`` per second with an empty other lane and the lead at
  ``prepare_headway`` (``urgency`` e-folds faster per second of headway below it), e-fold slower for every
  ``gap_scale`` metres the car ahead / behind in the other lane is closer than the detection edge, for every
  ``1 / behind_speed_weight`` m/s the car behind closes, and ``safety_weight`` e-folds per 1/s of its THW
  (v_e / d, which soars as a car comes alongside);
* CHANGE -> KEEP once the car heads back toward the new lane's centre and is within ``settle_offset`` of it: the
  guard's heading term alone would end a change at the centre line below about 17 m/s, so a change is held
  until the car is in the new lane within ``settle_offset`` of its centre (``change_settles_in_new_lane``).

Its controllers are those of ``dynamics.controllers`` (LQR lane keeping, IDM following, PREPARE drift, quintic
lane change of ``change_duration``), plus Ornstein-Uhlenbeck steering noise and white acceleration noise.

A **gap-acceptance driver** (``kind = GAP_ACCEPTANCE``) decides by rules, not by a logistic guard: it prepares
once the headway has stayed below ``prepare_headway`` for ``reaction_time``, gives up above ``abort_headway``
(hysteresis), changes when both other-lane gaps exceed ``min_gap_ahead`` / ``min_gap_behind`` and the car behind
is at least ``min_behind_ttc`` away in time, again after ``reaction_time``, and ends the change at
``settle_offset``. Models fitted to logistic drivers are tested on it as data they were not shaped for.

Both kinds keep their lane when slow: below ``min_change_speed`` (5 m/s by default; the ego's longitudinal speed)
a driver does not start PREPARE or CHANGE, and a PREPARE under way ends (back to KEEP). Parked, crawling and
stop-and-go cars have no lateral intent to speak of. A CHANGE under way when the car drops below it is completed.
At speeds that stay above it the drivers are exactly those without the rule.

Both press buttons as a human does: see ``hybrid.sim.labelling``.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from dynamics.controllers import CHANGE, KEEP, PREPARE, ControllerParams, default_controller_params
from dynamics.discretisation import DT
from dynamics.params import VehicleParams
from dynamics.traffic import IDMParams
from hybrid.core.features import FeatureSpec
from hybrid.core.guards import GuardParams
from hybrid.sim.labelling import LabellingParams

LOGISTIC, GAP_ACCEPTANCE = 0, 1
DRIVER_KINDS = ("logistic", "gap_acceptance")


class DriverTraits(NamedTuple):
    """What makes one driver differ from another (floats, SI units; see the module docstring)."""

    name: str = "average"
    kind: int = LOGISTIC
    desired_speed: float = 17.5
    follow_headway: float = 0.5
    prepare_headway: float = 1.2
    sharpness: float = 6.0
    prepare_rate: float = 1.5
    closing_weight: float = 0.1
    abort_headway: float = 2.2
    change_rate: float = 1.3
    gap_scale: float = 18.0
    behind_speed_weight: float = 0.4
    safety_weight: float = 2.5
    urgency: float = 1.0
    settle_offset: float = 0.5
    prepare_offset: float = 0.4
    prepare_ramp_time: float = 1.5
    change_duration: float = 5.2
    steer_noise_std: float = 0.004
    steer_noise_time: float = 1.0
    accel_noise_std: float = 0.15
    reaction_time: float = 0.8
    min_gap_ahead: float = 18.0
    min_gap_behind: float = 15.0
    min_behind_ttc: float = 4.0
    prepare_press_delay: float = 0.35
    change_press_delay: float = 0.25
    release_delay: float = 0.3
    press_delay_std: float = 0.2
    miss_probability: float = 0.03
    min_change_speed: float = 5.0


DEFAULT_POPULATION = (
    DriverTraits("cautious", desired_speed=16.5, follow_headway=0.6, prepare_headway=1.3, change_rate=1.0,
                 gap_scale=15.0, change_duration=5.6, prepare_press_delay=0.45),
    DriverTraits("average", desired_speed=17.5),
    DriverTraits("assertive", desired_speed=19.0, follow_headway=0.4, prepare_headway=1.1, change_rate=1.6,
                 gap_scale=14.0, change_duration=4.8, prepare_offset=0.55),
    DriverTraits("wanderer", desired_speed=17.0, steer_noise_std=0.007, accel_noise_std=0.25, prepare_headway=1.2,
                 change_duration=5.4, press_delay_std=0.3),
    DriverTraits("late presser", desired_speed=18.0, follow_headway=0.45, prepare_headway=1.15, change_rate=1.4,
                 change_press_delay=0.45, prepare_press_delay=0.6, miss_probability=0.06),
)
"""The default five drivers (``population_table()`` prints them)."""

OUT_OF_FAMILY_POPULATION = (
    DriverTraits("gap acceptor", kind=GAP_ACCEPTANCE, desired_speed=17.5, prepare_headway=1.4, abort_headway=2.2,
                 reaction_time=0.8, min_gap_ahead=18.0, min_gap_behind=15.0, min_behind_ttc=4.0),
    DriverTraits("hesitant gap acceptor", kind=GAP_ACCEPTANCE, desired_speed=16.5, prepare_headway=1.5,
                 abort_headway=2.4, reaction_time=1.5, min_gap_ahead=25.0, min_gap_behind=22.0, min_behind_ttc=6.0,
                 change_duration=6.8),
)
"""Rule-based drivers, outside the logistic family."""


class DriverParams(NamedTuple):
    """A driver as arrays (a pytree; stack drivers along a leading axis and index with a driver id).

    ``dt`` is the step [s] its guard (log-odds per step) and controllers (LQR gains) were made for.
    """

    kind: jnp.ndarray
    dt: jnp.ndarray
    guard: GuardParams
    controls: ControllerParams
    steer_noise_std: jnp.ndarray
    steer_noise_time: jnp.ndarray
    accel_noise_std: jnp.ndarray
    prepare_headway: jnp.ndarray
    abort_headway: jnp.ndarray
    settle_offset: jnp.ndarray
    reaction_time: jnp.ndarray
    min_gap_ahead: jnp.ndarray
    min_gap_behind: jnp.ndarray
    min_behind_ttc: jnp.ndarray
    labelling: LabellingParams
    min_change_speed: jnp.ndarray


def _log_odds_per_step(rate_per_second, dt):
    p = np.clip(rate_per_second * dt, 1e-9, 1 - 1e-9)
    return float(np.log(p / (1 - p)))


def guard_from_traits(traits: DriverTraits, spec: FeatureSpec, dt: float) -> GuardParams:
    """The logistic guard ``[3, 3]`` biases and ``[3, 3, F]`` weights on raw ``spec`` features (paper kind), for
    steps of ``dt`` [s]."""
    if spec.kind != "paper":
        raise ValueError(f"driver guards are written on the paper features; got FeatureSpec.kind {spec.kind!r}")
    names = spec.names
    col = {n: i for i, n in enumerate(names)}
    bias = np.zeros((3, 3))
    weights = np.zeros((3, 3, len(names)))
    t = traits
    radius = spec.detection_radius

    bias[KEEP, PREPARE] = _log_odds_per_step(t.prepare_rate, dt) + t.sharpness * t.prepare_headway
    weights[KEEP, PREPARE, col["lead_TTC"]] = -t.sharpness
    weights[KEEP, PREPARE, col["lead_dvx"]] = -t.closing_weight

    bias[PREPARE, KEEP] = _log_odds_per_step(t.prepare_rate, dt) - t.sharpness * t.abort_headway
    weights[PREPARE, KEEP, col["lead_TTC"]] = t.sharpness

    # Gaps are measured from the detection edge, where an empty slot's padding car sits.
    per_metre = 1.0 / t.gap_scale
    bias[PREPARE, CHANGE] = _log_odds_per_step(t.change_rate, dt) - 2 * per_metre * radius
    weights[PREPARE, CHANGE, col["other_ahead_dx"]] = per_metre
    weights[PREPARE, CHANGE, col["other_behind_dx"]] = -per_metre
    weights[PREPARE, CHANGE, col["other_behind_dvx"]] = -t.behind_speed_weight
    # THW = v_e / d grows without bound (to the cap) as a car comes alongside: a near-veto on short gaps.
    weights[PREPARE, CHANGE, col["other_ahead_THW"]] = -t.safety_weight
    weights[PREPARE, CHANGE, col["other_behind_THW"]] = t.safety_weight
    # Empty slots sit at the detection edge: THW about v_e / radius there, taken at the desired speed.
    bias[PREPARE, CHANGE] += t.safety_weight * 2 * t.desired_speed / radius + t.urgency * t.prepare_headway
    weights[PREPARE, CHANGE, col["lead_TTC"]] = -t.urgency

    # Mirrored heading < 0 only once the centre line is crossed; the start of a change (offset ~ the PREPARE
    # drift, or less if PREPARE was short; heading ~ 0) must stay unlikely: below 1e-4 per step there. At the
    # headings of a change below about 17 m/s the heading term wins already at the centre line: the simulator
    # holds the change until the car is within settle_offset of the new centre (driver_step).
    heading_weight, offset_weight, base = 400.0, 20.0, -18.0
    bias[CHANGE, KEEP] = base + offset_weight * t.settle_offset
    weights[CHANGE, KEEP, col["ego_heading"]] = -heading_weight
    weights[CHANGE, KEEP, col["ego_lateral_offset"]] = -offset_weight
    return GuardParams(jnp.asarray(bias, jnp.float32), jnp.asarray(weights, jnp.float32))


def driver_params(
    traits: DriverTraits, vehicle: VehicleParams | None = None, spec: FeatureSpec = FeatureSpec(), dt: float = DT
) -> DriverParams:
    """Arrays of one driver from its traits, for steps of ``dt`` [s] (the study's 60 Hz by default)."""
    if traits.kind not in (LOGISTIC, GAP_ACCEPTANCE):
        raise ValueError(f"DriverTraits.kind must be {LOGISTIC} (logistic) or {GAP_ACCEPTANCE}, got {traits.kind!r}")
    for name in ("desired_speed", "follow_headway", "prepare_headway", "abort_headway", "change_duration",
                 "prepare_ramp_time", "steer_noise_time", "gap_scale", "prepare_rate", "change_rate"):
        value = getattr(traits, name)
        if not (np.isfinite(value) and value > 0):
            raise ValueError(f"DriverTraits.{name} of driver {traits.name!r} must be > 0, got {value!r}")
    if not (np.isfinite(traits.min_change_speed) and traits.min_change_speed >= 0):
        raise ValueError(
            f"DriverTraits.min_change_speed of driver {traits.name!r} must be a speed >= 0 m/s, got "
            f"{traits.min_change_speed!r}"
        )
    if traits.abort_headway <= traits.prepare_headway:
        raise ValueError(
            f"driver {traits.name!r}: abort_headway ({traits.abort_headway}) must exceed prepare_headway "
            f"({traits.prepare_headway})"
        )
    controls = default_controller_params(
        vehicle,
        dt=dt,
        desired_speed=traits.desired_speed,
        idm=IDMParams(time_headway=traits.follow_headway, min_gap=1.5, max_accel=1.5, comfortable_decel=3.0),
        prepare_offset=traits.prepare_offset,
        prepare_ramp_time=traits.prepare_ramp_time,
        change_duration=traits.change_duration,
    )
    controls = jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.float32), controls)

    def f32(x):
        return jnp.asarray(x, jnp.float32)

    return DriverParams(
        kind=jnp.asarray(traits.kind, jnp.int32),
        dt=f32(dt),
        guard=guard_from_traits(traits, spec, dt),
        controls=controls,
        steer_noise_std=f32(traits.steer_noise_std),
        steer_noise_time=f32(traits.steer_noise_time),
        accel_noise_std=f32(traits.accel_noise_std),
        prepare_headway=f32(traits.prepare_headway),
        abort_headway=f32(traits.abort_headway),
        settle_offset=f32(traits.settle_offset),
        reaction_time=f32(traits.reaction_time),
        min_gap_ahead=f32(traits.min_gap_ahead),
        min_gap_behind=f32(traits.min_gap_behind),
        min_behind_ttc=f32(traits.min_behind_ttc),
        labelling=LabellingParams(
            prepare_delay=f32(traits.prepare_press_delay),
            change_delay=f32(traits.change_press_delay),
            release_delay=f32(traits.release_delay),
            delay_std=f32(traits.press_delay_std),
            miss_probability=f32(traits.miss_probability),
        ),
        min_change_speed=f32(traits.min_change_speed),
    )


def stack_drivers(traits: tuple, vehicle: VehicleParams | None = None, spec: FeatureSpec = FeatureSpec(),
                  dt: float = DT) -> DriverParams:
    """``DriverParams`` with a leading ``[D]`` axis, one entry per driver in ``traits``, for steps of ``dt`` [s]."""
    if not traits:
        raise ValueError("a population needs at least one driver")
    per_driver = [driver_params(t, vehicle, spec, dt) for t in traits]
    return jax.tree_util.tree_map(lambda *a: jnp.stack(a), *per_driver)


def select_driver(population: DriverParams, driver) -> DriverParams:
    """Driver ``driver`` (int, may be traced) of a stacked population."""
    return jax.tree_util.tree_map(lambda a: a[driver], population)


def population_table(traits: tuple = DEFAULT_POPULATION) -> str:
    """A Markdown table of the drivers' traits."""
    shown = ("kind", "desired_speed", "follow_headway", "prepare_headway", "abort_headway", "change_rate",
             "gap_scale", "change_duration", "prepare_offset", "steer_noise_std", "prepare_press_delay",
             "change_press_delay", "miss_probability")
    header = "| driver | " + " | ".join(shown) + " |"
    rule = "|" + "---|" * (len(shown) + 1)
    rows = []
    for t in traits:
        cells = [DRIVER_KINDS[t.kind] if k == "kind" else f"{getattr(t, k):g}" for k in shown]
        rows.append(f"| {t.name} | " + " | ".join(cells) + " |")
    return "\n".join([header, rule, *rows])
