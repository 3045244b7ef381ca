import jax
import pytest

from dynamics import VehicleParams, default_controller_params


@pytest.fixture
def x64():
    """Run the test body with 64-bit floats, restoring the previous setting afterwards."""
    with jax.enable_x64(True):
        yield


@pytest.fixture(scope="session")
def vehicle():
    return VehicleParams()


@pytest.fixture(scope="session")
def controls(vehicle):
    return default_controller_params(vehicle)
