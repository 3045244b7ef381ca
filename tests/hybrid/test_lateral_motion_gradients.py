"""Gradients of the exact Kalman likelihood in the lateral motion model's continuous-time parameters, through
the discretisation (what a gradient fit of the mode model with labelled mode paths needs)."""

import jax
import jax.numpy as jnp
import numpy as np

from hybrid.core.lateral_motion import switching_lateral_model
from tests.hybrid.test_lateral_motion import (
    KEEP,
    LANE_WIDTH,
    _constant,
    _fixed_targets,
    _measure,
    _mode_filter,
    _params64,
    _sample,
    _unit_offsets,
)


def test_kalman_likelihood_gradients_in_the_continuous_parameters_match_central_differences(x64):
    """The exact Kalman log-likelihood of 60 s of KEEP at 25 Hz (what a fit with labels fixing the mode path
    maximises), differentiated through the exact discretisation with respect to the logs of every
    continuous-time parameter, matches a central difference along a random direction."""
    params = _params64()
    dt = 1.0 / 25
    unit, model_params = _unit_offsets(params, dt)
    frames = round(60.0 / dt)
    rng = np.random.default_rng(30)
    target = _fixed_targets(None)
    states, _, _ = _sample(model_params, np.asarray(unit), [LANE_WIDTH / 2, 0.0, 0.0], frames, _constant(KEEP),
                           _fixed_targets, rng)
    y = _measure(states, params, rng)
    targets = np.tile(target, (frames, 1))

    def log_likelihood(log_params):
        model = switching_lateral_model(jax.tree_util.tree_map(jnp.exp, log_params), targets, dt,
                                        initial_mean=jnp.asarray(states[0]))
        return _mode_filter(model, KEEP, target[KEEP], y).log_likelihood

    log_params = jax.tree_util.tree_map(jnp.log, params)
    value, grad = jax.jit(jax.value_and_grad(log_likelihood))(log_params)
    leaves = jax.tree_util.tree_leaves(grad)
    assert np.isfinite(float(value)) and all(np.all(np.isfinite(leaf)) for leaf in leaves)
    assert all(np.any(leaf != 0) for leaf in leaves[:1] + leaves[3:])
    direction = jax.tree_util.tree_map(lambda a: jnp.asarray(rng.standard_normal(np.shape(a))), log_params)

    def along(step):
        return float(log_likelihood(jax.tree_util.tree_map(lambda a, d: a + step * d, log_params, direction)))

    h = 1e-5
    numeric = (along(h) - along(-h)) / (2 * h)
    analytic = sum(float(jnp.sum(g * d)) for g, d in zip(leaves, jax.tree_util.tree_leaves(direction),
                                                          strict=True))
    np.testing.assert_allclose(analytic, numeric, rtol=1e-5)
