"""A reduced lateral motion model per mode, in continuous time, as a switching linear-Gaussian model.

The latent state is in road coordinates, shared by every mode: ``s = [y, v_y, a_d]`` with ``y`` the lateral
position [m] (y to the left), ``v_y`` the lateral velocity [m/s] and ``a_d`` the driver's lateral
acceleration [m/s^2], the part of the driver's input that is correlated over time. In mode ``q``, with target
lateral position ``r_q(t)`` [m] (the context: the lane centre for KEEP, the shifted centre for PREPARE, the
new lane for CHANGE),

    ``dy   = v_y dt``
    ``dv_y = (-omega_q^2 (y - r_q) - 2 zeta_q omega_q v_y + a_d) dt + dW_v``,  ``E[dW_v^2] = c_v dt``,
    ``da_d = -a_d / tau_q dt + dW``,  ``E[dW^2] = c_q dt``,

a damped second-order pull of the offset ``e_y = y - r_q`` to 0 (natural frequency ``omega_q`` [rad/s], damping
ratio ``zeta_q``) driven by an Ornstein-Uhlenbeck driver acceleration (time constant ``tau_q`` [s], spectral
density ``c_q`` [m^2/s^5]; stationary variance ``c_q tau_q / 2``), plus white noise on the velocity (spectral
density ``c_v`` [m^2/s^3], shared by the modes): short bursts of lateral acceleration, such as a steering step
when the driver's reference changes, move the velocity by an amount the state keeps, where measurement noise
would be forgotten by the next frame and leave a run of innovations of one sign. The target enters only
through the drift offset ``b_q = [0, omega_q^2 r_q, 0]``, so the modes differ in ``F_q``, ``Q_q`` and a per-step
offset, and one state carries over a switch. Measurements are ``[y, v_y]`` with independent Gaussian noise.

Every parameter is a rate, a time constant or a spectral density: `lateral_motion_model` discretises them
exactly (`hybrid.core.discretisation`) for the data's own ``dt``, so one model applies at 10, 25 or 60 Hz.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from estimation.imm import IMMParams
from hybrid.core._checks import check_finite, check_positive, check_step, float_array, is_traced
from hybrid.core.discretisation import DiscretisedSDE, discretise_sde

POSITION, VELOCITY, DRIVER_ACCEL = 0, 1, 2
"""Indices of the latent state ``[y, v_y, a_d]``."""
STATE_SIZE = 3
MEASURED = (POSITION, VELOCITY)
"""Latent components the measurement ``[y, v_y]`` observes."""


class LateralMotionParams(NamedTuple):
    """Continuous-time parameters of ``K`` modes' lateral motion (a pytree a fit can learn).

    Attributes:
        natural_frequency: ``[K]`` ``omega_q`` [rad/s] > 0 of the pull toward the mode's target.
        damping_ratio: ``[K]`` ``zeta_q`` > 0.
        driver_time_constant: ``[K]`` ``tau_q`` [s] > 0 of the driver's lateral acceleration.
        driver_accel_density: ``[K]`` ``c_q`` [m^2/s^5] > 0, spectral density of the white noise driving it.
        position_noise_std: scalar [m] > 0, standard deviation of the measured lateral position.
        velocity_noise_std: scalar [m/s] > 0, standard deviation of the measured lateral velocity.
        velocity_density: scalar ``c_v`` [m^2/s^3] > 0, spectral density of the white noise on the lateral
            velocity, shared by the modes.
    """

    natural_frequency: jax.Array
    damping_ratio: jax.Array
    driver_time_constant: jax.Array
    driver_accel_density: jax.Array
    position_noise_std: jax.Array
    velocity_noise_std: jax.Array
    velocity_density: jax.Array


SCALAR_FIELDS = ("position_noise_std", "velocity_noise_std", "velocity_density")
"""The `LateralMotionParams` fields shared by the modes (scalars); the others are ``[K]``."""


class SwitchingLateralModel(NamedTuple):
    """What `estimation.imm_filter` and `estimation.gpb2_filter` take, for one episode.

    Attributes:
        params: `IMMParams` over the state ``[y, v_y, a_d]`` (``D = 3``) and measurement ``[y, v_y]`` (``M = 2``).
        offsets: ``[T-1, K, 3]`` state offset of each mode on each step, ``G_q b_q(r_q[t])``.
    """

    params: IMMParams
    offsets: jax.Array


def default_lateral_motion_params(dtype=jnp.float32) -> LateralMotionParams:
    """Typical KEEP, PREPARE, CHANGE values: KEEP and PREPARE the same law toward their own targets, a lane
    change a little less damped, within 0.3 m of the new lane about 3.5 s after it starts; the driver's
    lateral acceleration wanders by 0.1 m/s^2 (standard deviation) over about a second; white velocity noise of
    0.02 m^2/s^3 (0.14 m/s over a second); 1 cm and 2 cm/s measurement noise (the simulator's ego states are
    exact, so a fit moves both down from there).

    The modes share the driver's noise density: modes whose diffusions differ are told apart by the quadratic
    variation of the path alone in continuous time, so their likelihood ratio would grow without bound with
    the sample rate instead of settling to one value at any rate.
    """
    return LateralMotionParams(
        natural_frequency=jnp.asarray([1.0, 1.0, 0.9], dtype),
        damping_ratio=jnp.asarray([1.0, 1.0, 0.8], dtype),
        driver_time_constant=jnp.asarray([1.0, 1.0, 1.0], dtype),
        driver_accel_density=jnp.asarray([0.02, 0.02, 0.02], dtype),
        position_noise_std=jnp.asarray(0.01, dtype),
        velocity_noise_std=jnp.asarray(0.02, dtype),
        velocity_density=jnp.asarray(0.02, dtype),
    )


def continuous_lateral_model(params: LateralMotionParams):
    """The continuous-time pieces of every mode.

    Returns:
        ``(drift_matrices [K, 3, 3] A_q [1/s], target_inputs [K, 3] (b_q per metre of target [1/s^2]),
        noise_matrix [3, 2] L (velocity, driver acceleration), noise_densities [K, 2, 2] ``diag(c_v, c_q)``)``.
    """
    omega, zeta, tau = params.natural_frequency, params.damping_ratio, params.driver_time_constant
    zero, one = jnp.zeros_like(omega), jnp.ones_like(omega)
    drift = jnp.stack([
        jnp.stack([zero, one, zero], -1),
        jnp.stack([-omega**2, -2.0 * zeta * omega, one], -1),
        jnp.stack([zero, zero, -1.0 / tau], -1),
    ], -2)
    target_inputs = jnp.stack([zero, omega**2, zero], -1)
    noise_matrix = jnp.zeros((STATE_SIZE, 2), omega.dtype).at[VELOCITY, 0].set(1.0).at[DRIVER_ACCEL, 1].set(1.0)
    velocity_density = jnp.broadcast_to(params.velocity_density, omega.shape)
    densities = jax.vmap(jnp.diag)(jnp.stack([velocity_density, params.driver_accel_density], -1))
    return drift, target_inputs, noise_matrix, densities


def stationary_driver_accel_var(params: LateralMotionParams) -> jax.Array:
    """``[K]`` stationary variance of the driver's lateral acceleration ``c_q tau_q / 2`` [m^2/s^4]."""
    return 0.5 * params.driver_accel_density * params.driver_time_constant


@jax.jit
def discretise_lateral_modes(params: LateralMotionParams, dt) -> DiscretisedSDE:
    """Every mode's exact one-step model at ``dt`` [s]: a `DiscretisedSDE` of ``[K, ...]`` arrays whose
    ``offset [K, 3]`` is the offset per metre of target (pure JAX; compiled once per ``K`` and dtype)."""
    drift, target_inputs, noise_matrix, densities = continuous_lateral_model(params)
    dt = jnp.asarray(dt, drift.dtype)
    return jax.vmap(discretise_sde, in_axes=(0, 0, None, 0, None))(drift, target_inputs, noise_matrix, densities, dt)


def switching_lateral_model(params: LateralMotionParams, targets, dt, log_initial_mode_probs=None,
                            initial_mean=None, initial_std=None) -> SwitchingLateralModel:
    """Unchecked `lateral_motion_model` (pure JAX: jit, vmap and grad through it freely)."""
    step = discretise_lateral_modes(params, dt)
    k, dtype = params.natural_frequency.shape[0], step.transition_matrix.dtype
    # A target held over step t -> t+1 adds G_q b_q r_q[t]; b_q is linear in the target.
    offsets = targets[:-1, :, None] * step.offset[None, :, :]
    if initial_mean is None:
        means = jnp.zeros((k, STATE_SIZE), dtype).at[:, POSITION].set(targets[0])
    else:
        means = jnp.broadcast_to(jnp.asarray(initial_mean, dtype), (k, STATE_SIZE))
    if initial_std is None:
        std = jnp.stack([jnp.ones((k,), dtype), 0.5 * jnp.ones((k,), dtype),
                         jnp.sqrt(stationary_driver_accel_var(params))], -1)
    else:
        std = jnp.broadcast_to(jnp.asarray(initial_std, dtype), (k, STATE_SIZE))
    covs = jax.vmap(jnp.diag)(std**2)
    if log_initial_mode_probs is None:
        log_initial_mode_probs = jnp.full((k,), -jnp.log(k), dtype)
    emission = jnp.eye(STATE_SIZE, dtype=dtype)[jnp.asarray(MEASURED)]
    noise = jnp.diag(jnp.stack([params.position_noise_std, params.velocity_noise_std]) ** 2)
    imm = IMMParams(
        log_initial_mode_probs=jnp.asarray(log_initial_mode_probs, dtype),
        initial_means=means,
        initial_covs=covs,
        transition_matrices=step.transition_matrix,
        transition_covs=step.transition_cov,
        emission_matrices=jnp.broadcast_to(emission, (k, *emission.shape)),
        emission_covs=jnp.broadcast_to(noise.astype(dtype), (k, *noise.shape)),
    )
    return SwitchingLateralModel(imm, offsets)


def validate_lateral_motion_params(params: LateralMotionParams, name: str = "params") -> LateralMotionParams:
    """Checked ``params`` in one floating dtype: ``[K]`` mode arrays (``K >= 1``) and scalar noise levels, all
    finite and > 0 (value checks skipped under jit, vmap and grad)."""
    if not isinstance(params, LateralMotionParams):
        raise TypeError(f"{name}: expected a LateralMotionParams, got {type(params).__name__}")
    arrays = {}
    for field in LateralMotionParams._fields:
        scalar = field in SCALAR_FIELDS
        array = float_array(f"{name}.{field}", getattr(params, field), 0 if scalar else 1)
        check_finite(f"{name}.{field}", array)
        check_positive(f"{name}.{field}", array)
        arrays[field] = array
    k = arrays["natural_frequency"].shape[0]
    if k < 1:
        raise ValueError(f"{name}.natural_frequency: expected at least one mode, got shape [0]")
    for field in ("damping_ratio", "driver_time_constant", "driver_accel_density"):
        if arrays[field].shape != (k,):
            raise ValueError(f"{name}.{field}: expected shape [{k}] to match natural_frequency, "
                             f"got {list(arrays[field].shape)}")
    dtype = jnp.result_type(*arrays.values(), jnp.float32)
    return LateralMotionParams(**{field: array.astype(dtype) for field, array in arrays.items()})


def lateral_motion_model(params: LateralMotionParams, targets, dt, *, log_initial_mode_probs=None,
                         initial_mean=None, initial_std=None) -> SwitchingLateralModel:
    """The switching linear-Gaussian model of one episode's lateral motion, discretised exactly for ``dt``.

    Args:
        params: `LateralMotionParams` of ``K`` modes.
        targets: ``[T, K]`` target lateral position [m] of each mode on each frame (road coordinates); the
            target of frame ``t`` is held over the step to frame ``t + 1``.
        dt: sample time [s] of the episode, > 0.
        log_initial_mode_probs: ``[K]`` log prior of the first frame's mode; default uniform.
        initial_mean: ``[3]`` prior mean of ``[y, v_y, a_d]`` at the first frame, shared by the modes;
            default each mode's own first target, at rest.
        initial_std: ``[3]`` prior standard deviations [m, m/s, m/s^2]; default 1 m, 0.5 m/s and each mode's
            stationary driver acceleration.

    Returns:
        `SwitchingLateralModel`: ``IMMParams`` and ``offsets [T-1, K, 3]`` in the parameters' dtype, ready for
        ``imm_filter(model.params, log_transition_matrices, measurements, offsets=model.offsets)`` with
        ``measurements [T, 2]`` the measured ``[y, v_y]``.

    Raises:
        ValueError: a shape that does not fit, a non-finite value, a parameter or ``dt`` not > 0, naming it.
    """
    params = validate_lateral_motion_params(params)
    k = params.natural_frequency.shape[0]
    dtype = params.natural_frequency.dtype
    r = float_array("targets", targets, 2)
    if r.shape[0] < 1 or r.shape[1] != k:
        raise ValueError(f"targets: expected shape [T >= 1, {k}] to match params, got {list(r.shape)}")
    check_finite("targets", r)
    step = check_step("dt", dt)
    optional = {}
    for name, value, shape in (("log_initial_mode_probs", log_initial_mode_probs, (k,)),
                               ("initial_mean", initial_mean, (STATE_SIZE,)),
                               ("initial_std", initial_std, (STATE_SIZE,))):
        if value is None:
            continue
        array = float_array(name, value, 1)
        if array.shape != shape:
            raise ValueError(f"{name}: expected shape {list(shape)}, got {list(array.shape)}")
        if name == "log_initial_mode_probs":
            if not is_traced(array) and not np.isclose(float(jax.scipy.special.logsumexp(array)), 0.0, atol=1e-4):
                raise ValueError(f"{name}: expected log probabilities that sum to 1")
        else:
            check_finite(name, array)
            if name == "initial_std":
                check_positive(name, array)
        optional[name] = array.astype(dtype)
    return switching_lateral_model(params, r.astype(dtype), step.astype(dtype), **optional)


__all__ = [
    "DRIVER_ACCEL",
    "MEASURED",
    "POSITION",
    "SCALAR_FIELDS",
    "STATE_SIZE",
    "VELOCITY",
    "LateralMotionParams",
    "SwitchingLateralModel",
    "continuous_lateral_model",
    "default_lateral_motion_params",
    "discretise_lateral_modes",
    "lateral_motion_model",
    "stationary_driver_accel_var",
    "switching_lateral_model",
    "validate_lateral_motion_params",
]
