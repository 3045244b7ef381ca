"""Physical parameters of the ego vehicle: the bicycle-plus-roll model and its actuator limits.

Defaults are CommonRoad vehicle 2 (BMW 320i, ``parameters_vehicle2``), with the roll stiffness and damping
derived from its suspension data (``K_phi = sum 0.5 K_s T^2 - K_ts``, ``C_phi = sum 0.5 K_sd T^2``) and the
axle cornering stiffness ``C_alpha = mu C_S F_z`` at static load.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import numpy as np

from ._validation import is_concrete

GRAVITY = 9.81
"""Gravitational acceleration [m/s^2] (the value CommonRoad uses)."""


class _VehicleParamsFields(NamedTuple):
    mass: float = 1093.2952334674046
    """Total mass m [kg]."""
    sprung_mass: float = 965.7108098804363
    """Sprung mass m_s, the part that rolls [kg]."""
    yaw_inertia: float = 1791.5995300122856
    """Yaw moment of inertia I_z [kg m^2]."""
    roll_inertia: float = 207.26524557936952
    """Roll inertia of the sprung mass about its own centre of gravity I_xs [kg m^2]."""
    roll_yaw_inertia: float = 0.0
    """Roll-yaw product of inertia I_xz [kg m^2]."""
    cg_to_front_axle: float = 1.1561957064
    """Distance l_f from the centre of gravity to the front axle [m]."""
    cg_to_rear_axle: float = 1.4227170936
    """Distance l_r from the centre of gravity to the rear axle [m]."""
    cg_height: float = 0.5748689544000001
    """Height of the total centre of gravity above ground, for longitudinal load transfer [m]."""
    roll_arm: float = 0.61373004
    """Height h of the sprung-mass centre of gravity above the roll axis [m]."""
    roll_stiffness: float = 51339.50398142257
    """Total roll stiffness K_phi [N m/rad]."""
    roll_damping: float = 3251.775591055507
    """Total roll damping C_phi [N m s/rad]."""
    cornering_stiffness_front: float = 129696.6933080237
    """Front axle cornering stiffness C_alpha_f at static load [N/rad]."""
    cornering_stiffness_rear: float = 105400.26587968635
    """Rear axle cornering stiffness C_alpha_r at static load [N/rad]."""
    friction: float = 1.0489
    """Tyre-road friction coefficient mu (peak lateral force = mu F_z) [-]."""
    pacejka_shape: float = 1.3507
    """Magic-formula shape factor C [-] (B follows from C_alpha = B C D)."""
    pacejka_curvature: float = -0.0074722
    """Magic-formula curvature factor E [-]."""
    length: float = 4.508
    """Bounding-box length [m]."""
    width: float = 1.61
    """Bounding-box width [m]."""
    max_steer: float = 1.066
    """Largest front steering angle |delta| [rad]."""
    max_accel: float = 11.5
    """Largest longitudinal acceleration below the switching speed, and largest braking [m/s^2]."""
    switch_speed: float = 7.319
    """Speed above which the acceleration limit falls as max_accel * switch_speed / v_x [m/s]."""
    max_speed: float = 50.8
    """Top speed; no further positive acceleration above it [m/s]."""
    kinematic_below: float = 1.0
    """Below this speed the lateral dynamics are purely kinematic [m/s]."""
    dynamic_above: float = 4.0
    """Above this speed the lateral dynamics are purely the tyre model; in between they are blended [m/s]."""


_NONNEGATIVE = {"cg_height", "roll_arm", "roll_stiffness", "roll_damping", "kinematic_below"}
_ANY_SIGN = {"roll_yaw_inertia", "pacejka_curvature"}


class VehicleParams(_VehicleParamsFields):
    """Parameters of the bicycle-plus-roll vehicle model, a pytree (a NamedTuple of floats or arrays).

    Construct with keyword overrides, e.g. ``VehicleParams(mass=1500.0)``. Concrete values are checked at
    construction: a non-physical value raises ``ValueError`` naming the field. Traced values (inside
    ``jit``/``vmap``/``grad``) are not checked, so the parameters can be learned.
    """

    __slots__ = ()

    def __new__(cls, *args, **kwargs):
        self = super().__new__(cls, *args, **kwargs)
        _validate(self)
        return self

    @classmethod
    def _unchecked(cls, values) -> VehicleParams:
        """Rebuild from leaves without validation (cotangents and tracers are not physical values)."""
        return tuple.__new__(cls, values)

    @property
    def wheelbase(self):
        """l_f + l_r [m]."""
        return self.cg_to_front_axle + self.cg_to_rear_axle

    @property
    def roll_inertia_about_axis(self):
        """I_xs + m_s h^2, the sprung mass's roll inertia about the roll axis [kg m^2]."""
        return self.roll_inertia + self.sprung_mass * self.roll_arm**2

    @property
    def understeer_gradient(self):
        """K_us = m / L (l_r / C_f - l_f / C_r) [rad/(m/s^2)]; 0 is neutral steer."""
        return (self.mass / self.wheelbase) * (
            self.cg_to_rear_axle / self.cornering_stiffness_front
            - self.cg_to_front_axle / self.cornering_stiffness_rear
        )

    @property
    def roll_gradient(self):
        """Steady-state roll per lateral acceleration, m_s h / (K_phi - m_s g h) [rad/(m/s^2)]."""
        msh = self.sprung_mass * self.roll_arm
        return msh / (self.roll_stiffness - msh * GRAVITY)

    @property
    def roll_natural_frequency(self):
        """Undamped roll natural frequency sqrt((K_phi - m_s g h) / (I_xs + m_s h^2)) [rad/s]."""
        effective = self.roll_stiffness - self.sprung_mass * GRAVITY * self.roll_arm
        return (effective / self.roll_inertia_about_axis) ** 0.5

    @property
    def roll_damping_ratio(self):
        """Roll damping ratio C_phi / (2 sqrt((K_phi - m_s g h)(I_xs + m_s h^2))) [-]."""
        effective = self.roll_stiffness - self.sprung_mass * GRAVITY * self.roll_arm
        return self.roll_damping / (2.0 * (effective * self.roll_inertia_about_axis) ** 0.5)

    @classmethod
    def from_commonroad(cls, p, **overrides) -> VehicleParams:
        """Build from a CommonRoad ``VehicleParameters`` (e.g. ``vehiclemodels.parameters_vehicle2()``).

        Roll stiffness and damping come from the suspension springs, dampers and torsion bars; the axle
        cornering stiffness from ``mu C_S F_z`` at static load, as in CommonRoad's single-track model.
        """
        mu = p.tire.p_dy1
        c_s = -p.tire.p_ky1 / p.tire.p_dy1
        wheelbase = p.a + p.b
        roll_stiffness = 0.5 * p.K_sf * p.T_f**2 - p.K_tsf + 0.5 * p.K_sr * p.T_r**2 - p.K_tsr
        roll_damping = 0.5 * p.K_sdf * p.T_f**2 + 0.5 * p.K_sdr * p.T_r**2
        roll_axis_height = 0.5 * (p.h_raf + p.h_rar)
        values = dict(
            mass=p.m,
            sprung_mass=p.m_s,
            yaw_inertia=p.I_z,
            roll_inertia=p.I_Phi_s,
            roll_yaw_inertia=p.I_xz_s,
            cg_to_front_axle=p.a,
            cg_to_rear_axle=p.b,
            cg_height=p.h_cg,
            roll_arm=p.h_s - roll_axis_height,
            roll_stiffness=roll_stiffness,
            roll_damping=roll_damping,
            cornering_stiffness_front=mu * c_s * p.m * GRAVITY * p.b / wheelbase,
            cornering_stiffness_rear=mu * c_s * p.m * GRAVITY * p.a / wheelbase,
            friction=mu,
            pacejka_shape=p.tire.p_cy1,
            pacejka_curvature=p.tire.p_ey1,
            length=p.l,
            width=p.w,
            max_steer=p.steering.max,
            max_accel=p.longitudinal.a_max,
            switch_speed=p.longitudinal.v_switch,
            max_speed=p.longitudinal.v_max,
        )
        values.update(overrides)
        return cls(**{k: float(v) for k, v in values.items()})


jax.tree_util.register_pytree_with_keys(
    VehicleParams,
    lambda p: (
        tuple((jax.tree_util.GetAttrKey(n), v) for n, v in zip(p._fields, p, strict=True)),
        None,
    ),
    lambda _, leaves: VehicleParams._unchecked(leaves),
    flatten_func=lambda p: (tuple(p), None),
)


def _validate(params: VehicleParams) -> None:
    concrete = {}
    for name, value in zip(params._fields, params, strict=True):
        if not is_concrete(value) or not isinstance(value, int | float | np.ndarray | np.generic):
            try:
                value = np.asarray(value, dtype=float) if is_concrete(value) else None
            except (TypeError, ValueError):
                value = None
            if value is None:
                continue
        arr = np.asarray(value, dtype=float)
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"VehicleParams.{name} must be finite, got {value!r}")
        if name in _ANY_SIGN:
            pass
        elif name in _NONNEGATIVE:
            if np.any(arr < 0):
                raise ValueError(f"VehicleParams.{name} must be >= 0, got {value!r}")
        elif np.any(arr <= 0):
            raise ValueError(f"VehicleParams.{name} must be > 0, got {value!r}")
        concrete[name] = arr

    def have(*names):
        return all(n in concrete for n in names)

    if have("sprung_mass", "mass") and np.any(concrete["sprung_mass"] > concrete["mass"]):
        raise ValueError(f"VehicleParams.sprung_mass must be <= mass, got {params.sprung_mass!r} > {params.mass!r}")
    if have("roll_stiffness", "sprung_mass", "roll_arm"):
        tipping = concrete["sprung_mass"] * GRAVITY * concrete["roll_arm"]
        if np.any(concrete["roll_stiffness"] <= tipping):
            raise ValueError(
                "VehicleParams.roll_stiffness must exceed sprung_mass * g * roll_arm "
                f"= {float(np.max(tipping)):.1f} N m/rad (else the body tips over), "
                f"got {params.roll_stiffness!r}"
            )
    if have("max_steer") and np.any(concrete["max_steer"] >= math.pi / 2):
        raise ValueError(f"VehicleParams.max_steer must be < pi/2 rad, got {params.max_steer!r}")
    if have("pacejka_shape") and np.any(concrete["pacejka_shape"] >= 2.0):
        raise ValueError(
            f"VehicleParams.pacejka_shape must be in (0, 2) for a saturating tyre, got {params.pacejka_shape!r}"
        )
    if have("pacejka_curvature") and np.any(concrete["pacejka_curvature"] > 1.0):
        raise ValueError(f"VehicleParams.pacejka_curvature must be <= 1, got {params.pacejka_curvature!r}")
    if have("kinematic_below", "dynamic_above") and np.any(concrete["dynamic_above"] <= concrete["kinematic_below"]):
        raise ValueError(
            "VehicleParams.dynamic_above must be > kinematic_below, got "
            f"{params.dynamic_above!r} <= {params.kinematic_below!r}"
        )
    if have("yaw_inertia", "roll_inertia", "roll_yaw_inertia", "sprung_mass", "roll_arm"):
        i_x = concrete["roll_inertia"] + concrete["sprung_mass"] * concrete["roll_arm"] ** 2
        if np.any(concrete["roll_yaw_inertia"] ** 2 >= concrete["yaw_inertia"] * i_x):
            raise ValueError(
                "VehicleParams.roll_yaw_inertia must satisfy I_xz^2 < I_z (I_xs + m_s h^2) "
                f"(positive-definite inertia), got {params.roll_yaw_inertia!r}"
            )
