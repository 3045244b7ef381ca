import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from vehiclemodels.parameters_vehicle2 import parameters_vehicle2

from dynamics import GRAVITY, VehicleParams


def test_defaults_are_commonroad_vehicle_2():
    derived = VehicleParams.from_commonroad(parameters_vehicle2())
    for name, default, reference in zip(VehicleParams._fields, VehicleParams(), derived, strict=True):
        assert default == pytest.approx(reference, rel=1e-12), name


def test_derived_quantities_match_hand_computation():
    p = VehicleParams()
    # Roll stiffness from the suspension springs and torsion bars, damping from the dampers.
    cr = parameters_vehicle2()
    k_phi = 0.5 * cr.K_sf * cr.T_f**2 - cr.K_tsf + 0.5 * cr.K_sr * cr.T_r**2 - cr.K_tsr
    assert p.roll_stiffness == pytest.approx(k_phi, rel=1e-6)
    assert p.roll_stiffness == pytest.approx(51340, rel=1e-3)
    # 7.3 deg/g, 1.42 Hz, zeta 0.32 for this car.
    assert math.degrees(p.roll_gradient * GRAVITY) == pytest.approx(7.3, abs=0.05)
    assert p.roll_natural_frequency / (2 * math.pi) == pytest.approx(1.42, abs=0.01)
    assert p.roll_damping_ratio == pytest.approx(0.32, abs=0.01)
    # Cornering stiffness proportional to static load: exactly neutral steer.
    assert abs(p.understeer_gradient) < 1e-5
    assert p.roll_inertia_about_axis == pytest.approx(571, rel=2e-3)


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("mass", 0.0),
        ("mass", -1.0),
        ("yaw_inertia", 0.0),
        ("roll_inertia", -5.0),
        ("roll_stiffness", -1.0),
        ("roll_damping", -1.0),
        ("cornering_stiffness_front", 0.0),
        ("cornering_stiffness_rear", -1e4),
        ("cg_to_front_axle", 0.0),
        ("friction", 0.0),
        ("length", -4.0),
        ("max_steer", 2.0),
        ("mass", float("nan")),
        ("roll_damping", float("inf")),
        ("pacejka_shape", 2.5),
    ],
)
def test_non_physical_values_name_the_field(field, value):
    with pytest.raises(ValueError, match=f"VehicleParams.{field}"):
        VehicleParams(**{field: value})


def test_relations_between_fields_are_checked():
    with pytest.raises(ValueError, match="sprung_mass"):
        VehicleParams(sprung_mass=2000.0)
    with pytest.raises(ValueError, match="roll_stiffness must exceed"):
        VehicleParams(roll_stiffness=1000.0)
    with pytest.raises(ValueError, match="dynamic_above"):
        VehicleParams(kinematic_below=5.0, dynamic_above=4.0)
    with pytest.raises(ValueError, match="roll_yaw_inertia"):
        VehicleParams(roll_yaw_inertia=2000.0)


def test_is_a_pytree_usable_under_jit_vmap_grad():
    p = VehicleParams()
    assert jax.jit(lambda q: q.mass * 2.0)(p) == pytest.approx(2 * p.mass, rel=1e-6)
    batch = jax.tree_util.tree_map(lambda v: jnp.full(3, v), p)
    np.testing.assert_allclose(jax.vmap(lambda q: q.roll_gradient)(batch), p.roll_gradient, rtol=1e-6)
    grad = jax.grad(lambda q: q.roll_gradient)(p)
    assert isinstance(grad, VehicleParams)
    assert grad.mass == 0.0  # a cotangent of zeros is not validated as a physical vehicle
    msh, k = p.sprung_mass * p.roll_arm, p.roll_stiffness
    assert grad.roll_stiffness == pytest.approx(-msh / (k - msh * GRAVITY) ** 2, rel=1e-3)
