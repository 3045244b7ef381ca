"""``HybridModel``: the thin object layer over the functional core (fit, posterior, stream, sample, save, load)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from dynamics.controllers import ControllerParams, DrivingContext, default_controller_params
from dynamics.discretisation import DT
from dynamics.params import VehicleParams
from dynamics.road import Road
from hybrid.core._checks import check_finite_at, is_traced, mask_array, numeric_array, shape_text
from hybrid.core.batching import episode_chunk, map_chunks
from hybrid.core.durations import check_duration_phases
from hybrid.core.environment import episode_environment
from hybrid.core.features import (
    FeatureSpec,
    Normaliser,
    _episode_features,
    check_episode,
    fit_normaliser,
)
from hybrid.core.fitting import SUPERVISED, fit
from hybrid.core.joint import (
    EMISSIONS,
    ONE_STEP,
    SWITCHING,
    Episode,
    HybridConfig,
    init_hybrid_params,
    road_apart,
)
from hybrid.core.label_delay import advance_labels, label_delay_frames
from hybrid.core.mode_dynamics import OBSERVED
from hybrid.core.modes import ModeGraph, three_mode_graph
from hybrid.core.posterior import (
    StreamingPosterior,
    batch_posterior,
    check_likelihood_temperature,
    episode_posterior,
)
from hybrid.core.sampling import sample_rollout
from hybrid.core.switching_stream import StreamingSwitchingPosterior
from hybrid.core.tempering import innovation_temperature, residual_temperature
from hybrid.models.model_file import ModelFile, read_model_file, write_model_file


@jax.jit(static_argnames=("spec",))
def _batch_features(ego_states, positions, velocities, present, road, spec):
    def one(x, p, v, m):
        return _episode_features(x, p, v, m, road, spec), episode_environment(x, p, v, m, road, spec)

    return jax.vmap(one)(ego_states, positions, velocities, present)


@jax.jit(static_argnames=("config", "batched", "chunking"))
def _posterior(params, vehicle, normaliser, episode, likelihood_temperature, road, *, config, batched, chunking):
    config = config._replace(road=road)

    if not batched:
        return episode_posterior(params, config, vehicle, normaliser, episode, likelihood_temperature)

    def chunk_posterior(episodes):
        return batch_posterior(params, config, vehicle, normaliser, episodes, likelihood_temperature)

    return map_chunks(chunk_posterior, episode, *chunking)


@jax.jit(static_argnames=("config", "n_batch"))
def _sample(
    key, params, vehicle, normaliser, initial_state, initial_mode, positions, velocities, present, road, *, config,
    n_batch
):
    config = config._replace(road=road)

    def one(k, x0, q0, p, v, m):
        return sample_rollout(k, params, config, vehicle, normaliser, x0, q0, p, v, m)

    for _ in range(n_batch):
        one = jax.vmap(one)
    return one(key, initial_state, initial_mode, positions, velocities, present)


def _checked_weights(name: str, weights, frames: tuple) -> np.ndarray:
    """``weights`` of the steps of episodes with ``frames`` (``(T,)`` or ``(E, T)``): shape ``[.., T - 1]``, finite,
    >= 0."""
    weights = numeric_array(name, weights)
    wanted = (*frames[:-1], frames[-1] - 1)
    if weights.shape != wanted:
        letters = ("E", "T - 1")[-len(frames):]
        raise ValueError(f"{name} must have shape {shape_text(letters, wanted)}, got {list(weights.shape)}")
    axes = ("episode", "step")[-len(frames):]
    check_finite_at(name, weights[..., None], axes)
    if np.any(weights < 0):
        index = np.argwhere(weights < 0)[0]
        where = ", ".join(f"{a} {int(i)}" for a, i in zip(axes, index, strict=True))
        raise ValueError(f"{name} must be >= 0, got {weights[tuple(index)]} at {where}")
    return weights


def _check_episode(model: HybridModel, episode, name: str, batched: bool | None) -> bool:
    if not isinstance(episode, Episode):
        raise TypeError(f"{name}: expected an Episode (HybridModel.episode or HybridModel.episodes), "
                        f"got {type(episode).__name__}")
    if not isinstance(episode.contexts, DrivingContext):
        raise TypeError(f"{name}.contexts: expected a DrivingContext, got {type(episode.contexts).__name__}")
    if is_traced(episode):
        return episode.states.ndim == 3
    states = numeric_array(f"{name}.states", episode.states)
    if batched is None:
        batched = states.ndim == 3
    letters, axes = (("E", "T"), ("episode", "step")) if batched else (("T",), ("step",))
    if states.ndim != len(axes) + 1 or states.shape[-1] != 8:
        raise ValueError(f"{name}.states must have shape [{', '.join(letters)}, 8], got {list(states.shape)}")
    frames = states.shape[:-1]
    if batched and frames[0] == 0:
        raise ValueError(f"{name} holds no episodes")
    if frames[-1] < 2:
        raise ValueError(f"{name}: an episode needs at least 2 frames, got {frames[-1]}")
    n_features = model.config.spec.size
    features = numeric_array(f"{name}.features", episode.features)
    if features.shape != (*frames, n_features):
        raise ValueError(f"{name}.features must have shape {shape_text(letters, frames, ('F=' + str(n_features),))}"
                         f", got {list(features.shape)}")
    for field, value in episode.contexts._asdict().items():
        context = numeric_array(f"{name}.contexts.{field}", value)
        if context.shape != frames:
            raise ValueError(f"{name}.contexts.{field} must have shape {shape_text(letters, frames)}, "
                             f"got {list(context.shape)}")
        if np.isnan(context).any():
            where = ", ".join(f"{a} {int(i)}" for a, i in zip(axes, np.argwhere(np.isnan(context))[0], strict=True))
            raise ValueError(f"{name}.contexts.{field} must not be NaN, got NaN at {where}")
    labels = np.asarray(episode.labels)
    if labels.shape != frames:
        raise ValueError(f"{name}.labels must have shape {shape_text(letters, frames)}, got {list(labels.shape)}")
    if labels.dtype.kind not in "iu":
        raise TypeError(f"{name}.labels must be integer modes, got dtype {labels.dtype}")
    model.graph.check_labels(labels, f"{name}.labels")
    _checked_weights(f"{name}.weights", episode.weights, frames)
    check_finite_at(f"{name}.states", states, axes)
    check_finite_at(f"{name}.features", features, axes, ("feature",))
    return batched


def _checked_frame(ego_state, positions, velocities, present):
    """One frame of ``StreamingPosterior.update`` checked: ``[8]``, ``[M, 2]`` x2, ``[M]``."""
    ego_state = numeric_array("ego_state", ego_state)
    if ego_state.shape != (8,):
        raise ValueError(f"ego_state must have shape [8], got {list(ego_state.shape)}")
    positions = numeric_array("positions", positions)
    velocities = numeric_array("velocities", velocities)
    present = mask_array("present", present)
    if positions.ndim != 2 or positions.shape[-1] != 2:
        raise ValueError(f"positions must have shape [M, 2], got {list(positions.shape)}")
    if velocities.shape != positions.shape:
        raise ValueError(
            f"velocities must have the shape of positions {list(positions.shape)}, got {list(velocities.shape)}"
        )
    if present.shape != positions.shape[:1]:
        raise ValueError(f"present must have shape [M] = {list(positions.shape[:1])}, got {list(present.shape)}")
    check_finite_at("ego_state", ego_state, ())
    for name, arr in (("positions", positions), ("velocities", velocities)):
        check_finite_at(name, arr, (), ("neighbour", "component"), where=present)
    return ego_state, positions, velocities, present


class _CheckedFrames:
    """``update`` checks its frame (``_checked_frame``) before the filter sees it."""

    def update(self, ego_state, positions, velocities, present):
        """Add one frame (``[8]``, ``[M, 2]``, ``[M, 2]``, ``[M]``); returns ``[K]`` probabilities or ``None``. Bad
        shapes, types or non-finite values get a ``ValueError``/``TypeError`` naming the argument."""
        return super().update(*_checked_frame(ego_state, positions, velocities, present))


class CheckedStreamingPosterior(_CheckedFrames, StreamingPosterior):
    """``StreamingPosterior`` whose ``update`` checks its frame."""


class CheckedStreamingSwitchingPosterior(_CheckedFrames, StreamingSwitchingPosterior):
    """``StreamingSwitchingPosterior`` whose ``update`` checks its frame."""


def _sample_batch(model: HybridModel, key, initial_state, initial_mode, positions, velocities, present):
    """Check ``HybridModel.sample``'s arguments; returns them as arrays and the batch shape."""
    initial_state = numeric_array("initial_state", initial_state)
    if initial_state.ndim < 1 or initial_state.shape[-1] != 8:
        raise ValueError(f"initial_state must have shape [..., 8], got {list(initial_state.shape)}")
    batch = initial_state.shape[:-1]
    letters = tuple(f"B{i}" for i in range(len(batch)))
    axes = tuple(f"batch index {i}" for i in range(len(batch))) if len(batch) > 1 else ("episode",) * len(batch)
    modes = np.asarray(initial_mode)
    if modes.dtype.kind not in "iu":
        raise TypeError(f"initial_mode must be integer modes, got dtype {modes.dtype}")
    if modes.shape != batch:
        raise ValueError(f"initial_mode must have the batch shape of initial_state {list(batch)}, "
                         f"got {list(modes.shape)}")
    modes = model.graph.check_labels(modes, "initial_mode")
    positions = numeric_array("positions", positions)
    velocities = numeric_array("velocities", velocities)
    present = mask_array("present", present)
    n = len(batch)
    if positions.ndim != n + 3 or positions.shape[:n] != batch or positions.shape[-1] != 2:
        raise ValueError(f"positions must have shape {shape_text(letters, batch, ('T', 'M', 2))} (the batch of "
                         f"initial_state), got {list(positions.shape)}")
    if positions.shape[n] == 0:
        raise ValueError("positions: a rollout needs at least one frame, got T = 0")
    if velocities.shape != positions.shape:
        raise ValueError(
            f"velocities must have the shape of positions {list(positions.shape)}, got {list(velocities.shape)}"
        )
    if present.shape != positions.shape[:-1]:
        raise ValueError(f"present must have shape {list(positions.shape[:-1])} (positions without the last axis), "
                         f"got {list(present.shape)}")
    check_finite_at("initial_state", initial_state, axes)
    for name, arr in (("positions", positions), ("velocities", velocities)):
        check_finite_at(name, arr, (*axes, "step"), ("neighbour", "component"), where=present)
    key = jnp.asarray(key)
    typed = jnp.issubdtype(key.dtype, jax.dtypes.prng_key)
    if not typed and key.dtype != jnp.uint32:
        raise TypeError(f"key: expected a jax.random key, got dtype {key.dtype}")
    key_batch = key.shape if typed else key.shape[:-1]
    if key_batch != batch:
        raise ValueError(f"key: expected one key per rollout, keys of shape {list(batch)} "
                         f"(jax.random.split(key, {batch[0] if len(batch) == 1 else batch})) for initial_state "
                         f"{list(initial_state.shape)}, got keys of shape {list(key_batch)}"
                         if batch else f"key: expected a single key for an unbatched rollout, got keys of shape "
                         f"{list(key_batch)}")
    return key, initial_state, modes, positions, velocities, present, batch


DEFAULT_MIN_CHANGE_SPEED = 5.0
"""Speed [m/s] below which a model knows no lateral intent by default (18 km/h: the synthetic drivers' own
``min_change_speed``, and the study's stop-and-go threshold)."""


def check_min_change_speed(value) -> float | None:
    """``value`` as a speed [m/s] (finite, > 0) or None (also for 0: no gate); a ``ValueError`` naming
    ``min_change_speed`` else."""
    if value is None:
        return None
    try:
        speed = float(value)
    except (TypeError, ValueError):
        speed = float("nan")
    if not (np.isfinite(speed) and speed >= 0):
        raise ValueError(f"min_change_speed must be a speed >= 0 m/s or None (no low-speed gate), got {value!r}")
    return speed if speed > 0 else None


class HybridModel:
    """A hybrid driver-intent model: guard + mode dynamics + initial mode distribution.

    Args:
        graph: modes and allowed transitions (default: the study's three modes).
        spec: feature configuration.
        road: the road.
        vehicle: ego vehicle parameters (fixed).
        controls: controller parameters theta (default: LQR designed for ``vehicle``).
        dt: sample time [s] of the episodes the model reads and writes; default ``dynamics.discretisation.DT``
            (1/60 s, the study's 60 Hz; any rate works).
        observed: ego state components the one-step dynamics likelihood uses.
        emission: how the motion is scored (``hybrid.core.joint``): ``"one_step"`` (each step's residual on the
            observed state as independent noise; needs a likelihood temperature) or ``"switching"`` (the lateral
            motion as a latent linear-Gaussian state seen through noise, with continuous-time parameters that
            apply at any ``dt``; IMM filter, Kim's smoother).
        min_change_speed: the ego's longitudinal speed [m/s] below which the model knows no lateral intent (a
            parked, crawling or stop-and-go car keeps its lane: no PREPARE or CHANGE starts, one under way ends;
            ``hybrid.core.guards.low_speed_gated``), default
            ``DEFAULT_MIN_CHANGE_SPEED``; None or 0: no such gate.
        duration_phases: phases per mode (``hybrid.core.durations``; the one-step emission only). 1 (default):
            a stay in a mode is geometric, as the guard's chain makes it; ``m > 1``: each mode a chain of ``m``
            phases that share its dynamics, move on at a fitted rate and leave early only by a fitted fraction of
            the guard's exit (``params.durations``), the guard acting in full from the last: durations with a
            mode and a soft minimum.

    Attributes:
        likelihood_temperature: the posterior's default temperature (``hybrid.core.posterior``); 1 until ``fit``
            estimates it, saved with the model. Always 1 for the switching emission.
        innovation_temperature: the switching emission's diagnostic: ``(1 + rho) / (1 - rho)`` of the lag-1
            autocorrelation ``rho`` of the whitened training innovations (1 when the model's noise is right),
            estimated by ``fit``; ``None`` otherwise.
        measurement_rounding_std: ``(position [m], velocity [m/s])`` standard deviation of the rounding of the
            lateral measurements that the switching emission's measurement noise already includes: that of the data
            it was fitted on (0, 0 for exact states; set by whoever fits on rounded recordings), or raised by
            ``with_measurement_rounding``; saved with the model.
    """

    measurement_rounding_std: tuple = (0.0, 0.0)

    def __init__(
        self,
        graph: ModeGraph | None = None,
        spec: FeatureSpec = FeatureSpec(),
        road: Road = Road(),
        vehicle: VehicleParams | None = None,
        controls: ControllerParams | None = None,
        dt: float = DT,
        observed=OBSERVED,
        emission: str = ONE_STEP,
        min_change_speed: float | None = DEFAULT_MIN_CHANGE_SPEED,
        duration_phases: int = 1,
    ):
        if emission not in EMISSIONS:
            raise ValueError(f"emission must be one of {EMISSIONS}, got {emission!r}")
        phases = check_duration_phases(duration_phases)
        if phases > 1 and emission != ONE_STEP:
            raise ValueError(f"duration_phases: phase-type durations are built for the {ONE_STEP!r} emission only, "
                             f"got {phases} phases with emission={emission!r}")
        self.config = HybridConfig(graph or three_mode_graph(), spec.check(), road, float(dt), tuple(observed),
                                   emission, min_change_speed=check_min_change_speed(min_change_speed),
                                   duration_phases=phases)
        self.vehicle = vehicle if vehicle is not None else VehicleParams()
        controls = controls if controls is not None else default_controller_params(self.vehicle, dt=dt)
        self.params = init_hybrid_params(self.config, controls)
        f = spec.size
        self.normaliser = Normaliser(jnp.zeros(f), jnp.ones(f))
        self.likelihood_temperature = 1.0
        self.innovation_temperature = None
        self.measurement_rounding_std = (0.0, 0.0)
        self.history = None

    @property
    def emission(self) -> str:
        return self.config.emission

    def at_time_step(self, dt: float) -> HybridModel:
        """A copy of this switching-emission model (sharing its parameters) for episodes sampled every ``dt`` [s]:
        its motion parameters are continuous-time, so it applies at any rate, and its guard's per-step transition
        probabilities are carried from the step they were fitted at to ``dt`` with each mode's hazards held
        (``config.guard_dt``, ``hybrid.core.guards.rescaled_log_transitions``): the chance of leaving a mode within
        a second is the same at 25 Hz as at 60 Hz. The one-step emission's are those of its own ``dt`` (a
        ``ValueError`` unless ``dt`` is that)."""
        step = float(dt)
        if not (np.isfinite(step) and step > 0):
            raise ValueError(f"dt must be a finite number of seconds > 0, got {dt!r}")
        if abs(step - self.config.dt) <= 1e-9 * self.config.dt:
            return self
        if self.emission != SWITCHING:
            raise ValueError(f"dt: a one-step model applies only at its own time step ({self.config.dt:g} s), got "
                             f"{step:g} s; a switching-emission model applies at any")
        guard_dt = self.config.guard_dt if self.config.guard_dt is not None else self.config.dt
        return self._copy(config=self.config._replace(dt=step, guard_dt=None if abs(step - guard_dt)
                                                      <= 1e-9 * guard_dt else guard_dt))

    def with_road(self, road: Road) -> HybridModel:
        """A copy of this model (sharing its parameters) whose features are measured against ``road``: a
        recording's own lane width and lane count (a ``TypeError`` unless ``road`` is a ``dynamics.road.Road``)."""
        if not isinstance(road, Road):
            raise TypeError(f"road: expected a dynamics.road.Road, got {type(road).__name__}")
        return self._copy(config=self.config._replace(road=road))

    def _copy(self, **attributes) -> HybridModel:
        """A shallow copy of this model (sharing its parameters) with ``attributes`` replaced."""
        twin = HybridModel.__new__(HybridModel)
        twin.__dict__.update(self.__dict__)
        twin.__dict__.update(attributes)
        return twin

    def with_measurement_rounding(self, position_std: float, velocity_std: float) -> HybridModel:
        """A copy of this switching-emission model for data whose lateral position and velocity are rounded with
        standard deviations ``position_std`` [m] and ``velocity_std`` [m/s] (a file's decimals:
        ``hybrid.data.recorded.rounding``): each measurement variance gains what the data's rounding adds beyond the
        ``measurement_rounding_std`` the model already includes, ``max(0, s^2 - s_model^2)``. A model fitted on
        the simulator's exact states has measurement noise of micrometres, and without this reads every
        millimetre of a recording's rounding as lateral motion. The rest of the model is shared.

        Raises:
            ValueError: the one-step emission (it has no measurement noise), or a standard deviation that is not a
                finite number >= 0 (named).
        """
        if self.emission != SWITCHING:
            raise ValueError(f"with_measurement_rounding: only the {SWITCHING!r} emission has measurement noise, "
                             f"this model's emission is {self.emission!r}")
        stds = []
        for name, value in (("position_std", position_std), ("velocity_std", velocity_std)):
            if isinstance(value, bool) or not isinstance(value, int | float | np.floating | np.integer) \
                    or not (np.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be a finite number >= 0 (a standard deviation), got {value!r}")
            stds.append(float(value))
        own = self.measurement_rounding_std
        extra = [max(0.0, s**2 - o**2) for s, o in zip(stds, own, strict=True)]
        twin = self._copy(measurement_rounding_std=tuple(max(s, o) for s, o in zip(stds, own, strict=True)))
        if not any(extra):
            return twin
        motion = self.params.log_motion
        dtype = motion.position_noise_std.dtype

        def raised(log_std, variance):
            return jnp.asarray(0.5 * jnp.log(jnp.exp(2.0 * log_std) + variance), dtype)

        twin.params = self.params._replace(log_motion=motion._replace(
            position_noise_std=raised(motion.position_noise_std, extra[0]),
            velocity_noise_std=raised(motion.velocity_noise_std, extra[1])))
        return twin

    @property
    def graph(self) -> ModeGraph:
        return self.config.graph

    def episode(self, ego_states, positions, velocities, present, labels=None, weights=None) -> Episode:
        """Package one recorded or simulated episode (``[T, 8]``, ``[T, M, 2]`` x2, ``[T, M]``, ``[T]``).

        ``weights`` (``[T - 1]``, default 1) says which steps count. Bad shapes, types and non-finite values get a
        ``ValueError``/``TypeError`` naming the argument and the first bad step (``features.check_episode``);
        integer states are cast to float."""
        ego_states, positions, velocities, present = check_episode(ego_states, positions, velocities, present)
        t = ego_states.shape[0]
        if t < 3:
            raise ValueError(f"an episode needs at least 3 frames, got {t}")
        if labels is None:
            labels = np.zeros(t, dtype=np.int32)
        else:
            labels = np.asarray(labels)
            if labels.shape != (t,):
                raise ValueError(f"labels must have shape [T={t}], got {list(labels.shape)}")
            labels = self.graph.check_labels(labels)
        weights = np.ones(t - 1, np.float32) if weights is None else _checked_weights("weights", weights, (t,))
        positions = jnp.asarray(np.where(present[..., None], positions, 0.0))
        velocities = jnp.asarray(np.where(present[..., None], velocities, 0.0))
        x, present = jnp.asarray(ego_states), jnp.asarray(present)
        raw = _episode_features(x, positions, velocities, present, self.config.road, self.config.spec)
        contexts = episode_environment(x, positions, velocities, present, self.config.road, self.config.spec)
        episode = Episode(jnp.asarray(ego_states, jnp.float32), raw, contexts, jnp.asarray(labels),
                          jnp.asarray(weights, jnp.float32))
        self.check_episode(episode, "episode")
        return episode

    def episode_from_tracks(self, ego_states, tracks, labels=None) -> Episode:
        """``episode`` from Kalman tracks of the neighbours (``estimation.track_identities``: ``[T, M, D]`` means
        whose first four entries are ``[px, py, vx, vy]``, and ``valid [T, M]``) instead of their true states."""
        if not (hasattr(tracks, "means") and hasattr(tracks, "valid")):
            raise TypeError(f"tracks: expected Kalman tracks with means and valid (estimation.track_identities), "
                            f"got {type(tracks).__name__}")
        means = numeric_array("tracks.means", tracks.means)
        if means.ndim != 3 or means.shape[-1] < 4:
            raise ValueError(f"tracks.means must have shape [T, M, D >= 4], got {list(means.shape)}")
        valid = mask_array("tracks.valid", tracks.valid)
        if valid.shape != means.shape[:2]:
            raise ValueError(f"tracks.valid must have shape [T, M] = {list(means.shape[:2])}, got {list(valid.shape)}")
        check_finite_at("tracks.means", means, ("step",), ("track", "component"), where=valid)
        return self.episode(ego_states, means[..., :2], means[..., 2:4], valid, labels)

    def episodes(self, ego_states, positions, velocities, present, labels=None) -> Episode:
        """Package a batch of equal-length episodes at once: ``[E, T, 8]``, ``[E, T, M, 2]`` x2, ``[E, T, M]``,
        ``[E, T]`` -> an ``Episode`` with a leading ``E`` axis (vectorised; for many episodes)."""
        ego_states, positions, velocities, present = check_episode(ego_states, positions, velocities, present,
                                                                   batched=True)
        e, t = ego_states.shape[:2]
        if t < 3:
            raise ValueError(f"an episode needs at least 3 frames, got {t}")
        if labels is None:
            labels = np.zeros((e, t), np.int32)
        else:
            labels = np.asarray(labels)
            if labels.shape != (e, t):
                raise ValueError(f"labels must have shape [E={e}, T={t}], got {list(labels.shape)}")
            labels = self.graph.check_labels(labels)
        ego_states = ego_states.astype(np.float32)
        positions = np.where(present[..., None], positions.astype(np.float32), 0.0)
        velocities = np.where(present[..., None], velocities.astype(np.float32), 0.0)
        raw, contexts = _batch_features(
            jnp.asarray(ego_states),
            jnp.asarray(positions),
            jnp.asarray(velocities),
            jnp.asarray(present),
            self.config.road,
            self.config.spec,
        )
        episodes = Episode(jnp.asarray(ego_states), raw, contexts, jnp.asarray(labels),
                           jnp.ones((e, t - 1), jnp.float32))
        self.check_episode(episodes, "episodes", batched=True)
        return episodes

    def check_episode(self, episode, name: str = "episode", batched: bool | None = None) -> bool:
        """Check an ``Episode`` (one, or a batch with a leading axis; ``batched`` None accepts either) for this
        model: its type, every array's shape and dtype against ``states [.., T, 8]``, finite states and features,
        finite weights >= 0, labels that are modes, and contexts free of NaN (a missing leader's gap is inf). Errors
        are a ``TypeError``/``ValueError`` naming ``name``, the field and the first bad episode and step. Skipped
        for traced episodes. Returns whether the episode is a batch."""
        return _check_episode(self, episode, name, batched)

    def check_transitions(self, episodes: Episode) -> None:
        """Raise ``ValueError`` naming the first labelled transition the graph forbids."""
        labels = np.asarray(episodes.labels)
        labels = labels.reshape(-1, labels.shape[-1])
        allowed = self.graph.allowed
        bad = ~allowed[labels[:, :-2], labels[:, 1:-1]]
        if bad.any():
            e, k = np.argwhere(bad)[0]
            a, b = labels[e, k], labels[e, k + 1]
            raise ValueError(
                f"labels of episode {e} go {self.graph.names[a]} -> {self.graph.names[b]} at step {k}, "
                "a transition the mode graph forbids"
            )

    def fit(
        self,
        train: Episode,
        validation: Episode | None = None,
        objective: str = SUPERVISED,
        refit_normaliser: bool = True,
        fit_temperature: bool = True,
        seed: int = 0,
        devices=None,
        label_delay: float | tuple | dict = 0.0,
        **options,
    ):
        """Fit on batched episodes (leading axis); ``seed`` (default 0) draws the minibatches, options as
        ``hybrid.core.fitting.fit``. Returns ``self``.

        ``label_delay`` [s] (default 0) says the labels lag the modes they name by that long (a button pressed
        after the manoeuvre begins): the fit, and the temperature estimated after it, take every episode's labels
        that much earlier (``hybrid.core.label_delay.advance_labels``; a ``ValueError`` unless a number >= 0).
        A delay per kind of switch, ``{("KEEP", "PREPARE"): 0.45, ("PREPARE", "CHANGE"): 0.3}`` or the same as
        ``((from, to, seconds), ...)``, moves each switch the labels make by its own delay (others not at all).

        ``devices`` (default None: one device) fits data-parallel over a mesh or a sequence of devices, e.g.
        ``jax.devices()``, every device of every process of a ``jax.distributed`` run; each process then calls
        ``fit`` with the same episodes and gets the same parameters (``hybrid.core.fitting.fit``). The rest of the
        fit (normaliser, temperature) runs in each process on its own.

        With ``fit_temperature``, ``likelihood_temperature`` is then estimated from the training residuals
        (``hybrid.core.tempering.residual_temperature``: under the labels for the supervised objective, under the fitted
        model's Viterbi path otherwise); without, it is set to 1. The switching emission keeps temperature 1 and
        estimates ``innovation_temperature`` from its innovations instead, as a diagnostic.
        """
        self.check_episode(train, "train", batched=True)
        if validation is not None:
            self.check_episode(validation, "validation", batched=True)
        lead = label_delay_frames(label_delay, self.config.dt, self.graph.names)
        train = train._replace(labels=jnp.asarray(advance_labels(train.labels, train.weights, lead)))
        if validation is not None:
            validation = validation._replace(
                labels=jnp.asarray(advance_labels(validation.labels, validation.weights, lead)))
        if refit_normaliser:
            self.normaliser = fit_normaliser(np.asarray(train.features))
        if objective == SUPERVISED:
            self.check_transitions(train)
        self.params, self.history = fit(
            self.params,
            self.config,
            self.vehicle,
            self.normaliser,
            train,
            validation,
            objective=objective,
            seed=seed,
            devices=devices,
            **options,
        )
        self.likelihood_temperature = 1.0
        self.innovation_temperature = None
        if fit_temperature:
            modes = None if objective == SUPERVISED else np.asarray(self.posterior(train).viterbi)
            if self.emission == SWITCHING:
                self.innovation_temperature = innovation_temperature(self, train, modes)
            else:
                self.likelihood_temperature = residual_temperature(self, train, modes)
        return self

    def posterior(self, episode: Episode, likelihood_temperature=None):
        """Filter, smoother and Viterbi for one episode, or a batch (leading axis). ``likelihood_temperature``
        (> 0) divides each step's dynamics log likelihood (``hybrid.core.posterior``): 1 is the posterior of the model
        as written, larger values trust the motion less against the guard; default the model's own
        ``likelihood_temperature`` (estimated by ``fit``, 1 for a model that was not fitted)."""
        tau = self.checked_temperature(likelihood_temperature)
        batched = self.check_episode(episode, "episode")
        config, road = road_apart(self.config)
        return _posterior(self.params, self.vehicle, self.normaliser, episode, jnp.float32(tau), road, config=config,
                          batched=batched, chunking=episode_chunk(episode))

    def stream(self, likelihood_temperature=None) -> StreamingPosterior:
        """A streaming posterior that takes one frame at a time (``likelihood_temperature`` as in ``posterior``)."""
        tau = self.checked_temperature(likelihood_temperature)
        if self.emission == SWITCHING:
            return CheckedStreamingSwitchingPosterior(self.params, self.config, self.normaliser)
        return CheckedStreamingPosterior(self.params, self.config, self.vehicle, self.normaliser,
                                  tau)

    def checked_temperature(self, likelihood_temperature) -> float:
        """``likelihood_temperature`` (``None``: the model's own) as a float, or a ``ValueError`` unless it is a
        finite number > 0, and 1 for the switching emission."""
        tau = check_likelihood_temperature(
            self.likelihood_temperature if likelihood_temperature is None else likelihood_temperature)
        if self.emission == SWITCHING and tau != 1.0:
            raise ValueError(f"likelihood_temperature: the switching emission takes none (it must be 1), got {tau}; "
                             "its innovation_temperature is a diagnostic of the fit")
        return tau

    def sample(self, key, initial_state, initial_mode, positions, velocities, present):
        """Roll out the model (``hybrid.core.sampling.sample_rollout``): ``initial_state [..., 8]``, ``initial_mode
        [...]`` int, neighbours ``positions``/``velocities [..., T, M, 2]`` and ``present [..., T, M]``, with one
        key per rollout (``key`` of shape ``[...]``, e.g. ``jax.random.split(key, E)`` for ``E`` rollouts). Bad
        shapes, types or values get a ``ValueError``/``TypeError`` naming the argument."""
        key, initial_state, initial_mode, positions, velocities, present, batch = _sample_batch(
            self, key, initial_state, initial_mode, positions, velocities, present)
        config, road = road_apart(self.config)
        return _sample(
            key,
            self.params,
            self.vehicle,
            self.normaliser,
            jnp.asarray(initial_state),
            jnp.asarray(initial_mode, jnp.int32),
            jnp.asarray(positions),
            jnp.asarray(velocities),
            jnp.asarray(present, bool),
            road,
            config=config,
            n_batch=len(batch),
        )

    def save(self, path):
        """Write the fitted model to ``path`` (``.npz``) atomically; see ``hybrid.models.model_file``. Returns
        ``path``. A model carried to another rate (``at_time_step``) is written at the rate its guard was fitted
        at (its other parameters are continuous-time): loading it gives the fitted model."""
        model = self if self.config.guard_dt is None else self.at_time_step(self.config.guard_dt)
        stored = ModelFile(model.config, self.vehicle, self.params, self.normaliser, self.likelihood_temperature,
                           self.innovation_temperature, tuple(self.measurement_rounding_std))
        return write_model_file(path, stored)

    @classmethod
    def load(cls, path, expected_spec: FeatureSpec | None = None) -> HybridModel:
        """Read a model written by ``save``; ``expected_spec`` (optional) must equal the file's feature spec. A
        corrupt or mismatched file gets a clear error."""
        stored = read_model_file(path, expected_spec)
        cfg = stored.config
        model = cls(cfg.graph, cfg.spec, cfg.road, stored.vehicle, stored.params.dynamics.controls, cfg.dt,
                    cfg.observed, cfg.emission, cfg.min_change_speed, cfg.duration_phases)
        model.params, model.normaliser = stored.params, stored.normaliser
        model.likelihood_temperature = stored.likelihood_temperature
        model.innovation_temperature = stored.innovation_temperature
        model.measurement_rounding_std = stored.measurement_rounding_std
        return model
