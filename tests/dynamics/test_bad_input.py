"""Bad input gets a clear error from the public functions, naming the argument."""

import numpy as np
import pytest

from dynamics import (
    Road,
    VehicleParams,
    design_gain_schedule,
    drift,
    lane_keeping_gain,
    lateral_error_model,
    linearize_step,
    make_state,
    simulate,
    step,
)

X = make_state(vx=20.0)
U = np.zeros(2)


@pytest.mark.parametrize(
    ("call", "match"),
    [
        (lambda: step(np.zeros(7), U, VehicleParams()), r"state must have trailing shape \[8\]"),
        (lambda: step(X, np.zeros(3), VehicleParams()), r"control must have trailing shape \[2\]"),
        (lambda: step(X.at[3].set(np.nan), U, VehicleParams()), "state must be finite"),
        (lambda: step(X, np.array([np.inf, 0.0]), VehicleParams()), "control must be finite"),
        (lambda: step(X, U, VehicleParams(), dt=0.0), "dt must be a finite number > 0"),
        (lambda: step(X, U, VehicleParams(), dt=-1 / 60), "dt must be a finite number > 0"),
        (lambda: step(X, U, VehicleParams(), dt=float("nan")), "dt must be a finite number > 0"),
        (lambda: step(X, U, VehicleParams(), tyre="magic"), "tyre must be one of"),
        (lambda: step(X, U, VehicleParams(), method="rk45"), "method must be one of"),
        (lambda: drift(np.zeros((3, 4)), VehicleParams()), r"state must have trailing shape \[8\]"),
        (lambda: simulate(X, np.zeros((10, 3)), VehicleParams()), r"controls must have shape \[T, 2\]"),
        (lambda: simulate(X, np.full((10, 2), np.nan), VehicleParams()), "controls must be finite"),
        (lambda: linearize_step(VehicleParams(), X, U, dt=0.0), "dt must be"),
        (lambda: lateral_error_model(VehicleParams(), 0.0), "speed must be"),
        (lambda: lateral_error_model(VehicleParams(), np.nan), "speed must be"),
        (lambda: lane_keeping_gain(VehicleParams(), 20.0, state_weights=(1, 1)), "state_weights"),
        (lambda: design_gain_schedule(VehicleParams(), speeds=[10.0, 5.0]), "speeds must be an increasing"),
        (
            lambda: design_gain_schedule(VehicleParams(), speeds=[5.0, 6.0, 8.0]),
            "speeds must be evenly spaced",
        ),
        (
            lambda: simulate(np.zeros((3, 8)), np.zeros((10, 4, 2)), VehicleParams()),
            r"controls must have shape \[T, 2\] or \[T, 3, 2\]",
        ),
        (lambda: VehicleParams(mass=np.nan), "VehicleParams.mass must be finite"),
    ],
)
def test_clear_errors(call, match):
    with pytest.raises(ValueError, match=match):
        call()


def test_type_errors_name_the_argument():
    with pytest.raises(TypeError, match="params must be a VehicleParams"):
        step(X, U, {"mass": 1000.0})
    with pytest.raises(TypeError, match="state must be an array of numbers"):
        step("fast", U, VehicleParams())
    with pytest.raises(TypeError, match="road must be a Road"):
        from dynamics import lane_exit_time

        lane_exit_time((2, 3.7), np.arange(3.0), np.zeros(3), np.zeros(3), 4.5, 1.8)
    with pytest.raises(ValueError, match=r"Road\.n_lanes"):
        from dynamics.road import check_road

        check_road(Road(n_lanes=0))
