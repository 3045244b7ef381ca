"""Saving and loading fitted models: one ``.npz`` with the arrays and a JSON header, written atomically.

The header holds a schema version, the mode graph, the feature spec (names included), the road, dt, the
observed components, the emission, the vehicle parameters, the likelihood temperature (and the switching
emission's innovation temperature), a SHA-256 of every array and the list of parameter leaves. Reading checks all
of it and returns the pieces (``ModelFile``) that ``HybridModel.load`` builds the model from; a file for other
features gets a ``ValueError``; a truncated, garbled or edited file, or a newer schema, a
``hybrid.data.dataset.BadFileError`` (a ``ValueError``) that names the file and says which. Files of schema
version 1, written before models carried a temperature, load with temperature 1; files of versions 1 and 2,
written before the switching emission, load as one-step models with the default switching parameters; switching
models of version 3, written before the lateral motion model had white noise on the velocity, load with that
noise's density at `_V3_LOG_VELOCITY_DENSITY` (none to speak of: the model they were fitted as); files before
version 5, written before the low-speed gate (``HybridConfig.min_change_speed``), load without it; files before
version 6, written before phase-type durations (``HybridConfig.duration_phases``), load with one phase per mode;
files before version 7, written before models said what rounding of their measurements their noise includes
(``HybridModel.measurement_rounding_std``), load with none.
"""

from __future__ import annotations

import hashlib
import json
import zipfile
import zlib
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from dynamics.controller_design import GainSchedule
from dynamics.controllers import ControllerParams
from dynamics.params import VehicleParams
from dynamics.road import Road
from hybrid.core.features import FeatureSpec, Normaliser
from hybrid.core.joint import EMISSIONS, ONE_STEP, HybridConfig, HybridParams, init_hybrid_params
from hybrid.core.modes import ModeGraph
from hybrid.core.posterior import check_likelihood_temperature
from hybrid.data.dataset import BadFileError
from hybrid.data.files import atomic_write

SCHEMA = "hybrid-intent/model"
SCHEMA_VERSION = 7
READABLE_VERSIONS = (1, 2, 3, 4, 5, 6, 7)
_SWITCHING_LEAVES = "['params'].log_motion"
"""Prefix of the parameter leaves that files before schema version 3 do not hold."""
_PHASE_LEAVES = "['params'].durations"
"""Prefix of the parameter leaves that files before schema version 6 do not hold."""
_VELOCITY_DENSITY_LEAF = "['params'].log_motion.velocity_density"
"""The parameter leaf that files of schema version 3 do not hold."""
_V3_LOG_VELOCITY_DENSITY = -30.0
"""Log of the velocity noise density [m^2/s^3] a version-3 file loads with: ``e^-30``, the model without it."""


def _leaves(params: HybridParams, normaliser: Normaliser) -> dict:
    tree = {"params": params, "normaliser": normaliser}
    flat, _ = jax.tree_util.tree_flatten_with_path(tree)
    return {jax.tree_util.keystr(path): np.asarray(leaf) for path, leaf in flat}


def _digest(arr: np.ndarray) -> str:
    return hashlib.sha256(
        np.ascontiguousarray(arr).tobytes() + str(arr.dtype).encode() + str(arr.shape).encode()
    ).hexdigest()




class ModelFile(NamedTuple):
    """What a model file holds: everything ``HybridModel`` needs to rebuild a fitted model.

    Attributes:
        config: structure and fixed physics (graph, feature spec, road, dt [s], observed components).
        vehicle: ego vehicle parameters.
        params: the fitted parameters.
        normaliser: the feature normaliser.
        likelihood_temperature: the posterior's default temperature (> 0).
        innovation_temperature: the switching emission's fit diagnostic, or ``None``.
        measurement_rounding_std: ``(position [m], velocity [m/s])`` rounding the measurement noise includes.
    """

    config: HybridConfig
    vehicle: VehicleParams
    params: HybridParams
    normaliser: Normaliser
    likelihood_temperature: float
    innovation_temperature: float | None = None
    measurement_rounding_std: tuple = (0.0, 0.0)


def write_model_file(path, model: ModelFile) -> Path:
    """Write ``model`` to ``path`` (``.npz``) atomically (``hybrid.data.files.atomic_write``); returns ``path``."""
    path = Path(path)
    if path.suffix != ".npz":
        raise ValueError(f"path must end in .npz, got {str(path)!r}")
    arrays = _leaves(model.params, model.normaliser)
    cfg = model.config
    header = {
        "schema": SCHEMA,
        "schema_version": SCHEMA_VERSION,
        "graph": cfg.graph.to_json(),
        "feature_spec": cfg.spec.to_json(),
        "feature_names": list(cfg.spec.names),
        "road": {"n_lanes": int(cfg.road.n_lanes), "lane_width": float(cfg.road.lane_width)},
        "dt": cfg.dt,
        "observed": list(cfg.observed),
        "emission": cfg.emission,
        "min_change_speed": cfg.min_change_speed,
        "duration_phases": int(cfg.duration_phases),
        "innovation_temperature": (None if model.innovation_temperature is None
                                   else float(model.innovation_temperature)),
        "measurement_rounding_std": [float(v) for v in model.measurement_rounding_std],
        "vehicle": {k: float(v) for k, v in model.vehicle._asdict().items()},
        "likelihood_temperature": float(model.likelihood_temperature),
        "gain_speeds": int(np.asarray(model.params.dynamics.controls.gains.speeds).shape[0]),
        "arrays": {
            name: {"sha256": _digest(a), "shape": list(a.shape), "dtype": str(a.dtype)} for name, a in arrays.items()
        },
    }
    named = {f"a{i}": a for i, a in enumerate(arrays.values())}
    header["array_keys"] = dict(zip(arrays, named, strict=True))
    return atomic_write(path, lambda tmp: np.savez(tmp, __header__=np.array(json.dumps(header)), **named))


def read_model_file(path, expected_spec: FeatureSpec | None = None) -> ModelFile:
    """Read and check a file written by ``write_model_file``; ``expected_spec`` (optional) must equal the file's
    feature spec. A missing file gets ``FileNotFoundError``; a file that is not a readable model (not an archive,
    a garbled header, a failed checksum, a newer schema ...) a ``hybrid.data.dataset.BadFileError`` (a
    ``ValueError``) naming it; a model fitted with other features than ``expected_spec`` a ``ValueError``."""
    path = Path(path)
    header, stored = _read_archive(path)
    try:
        model = _model_from(path, header, stored)
    except BadFileError:
        raise
    except (KeyError, TypeError, ValueError, AttributeError, IndexError) as err:
        raise BadFileError(f"{str(path)!r} is not a readable hybrid-intent model file (its header: "
                           f"{type(err).__name__}: {err})", path) from err
    spec = model.config.spec
    if expected_spec is not None and expected_spec != spec:
        raise ValueError(f"{str(path)!r} was fitted with features {spec}, not the expected {expected_spec}")
    return model


def _model_from(path: Path, header: dict, stored: dict) -> ModelFile:
    """The checked ``ModelFile`` of a header and its arrays (``BadFileError`` for what is wrong, or the error of
    a header field of the wrong type)."""
    if not isinstance(header, dict):
        raise BadFileError(f"{str(path)!r} is not a readable hybrid-intent model file (its header is a "
                           f"{type(header).__name__}, not a JSON object)", path)
    _check_header(path, header, stored)
    spec = FeatureSpec(**header["feature_spec"])
    if list(spec.names) != header["feature_names"]:
        raise BadFileError(f"{str(path)!r} lists features that its feature spec does not produce", path)
    graph = ModeGraph.from_json(header["graph"])
    vehicle = VehicleParams(**header["vehicle"])
    n_speeds = header["gain_speeds"]
    controls = ControllerParams(gains=GainSchedule(jnp.zeros(n_speeds), jnp.zeros((n_speeds, 6))))
    road = Road(**header["road"])
    version = header["schema_version"]
    emission = header.get("emission", ONE_STEP if version < 3 else None)
    if emission not in EMISSIONS:
        raise BadFileError(f"{str(path)!r}: the header's emission must be one of {EMISSIONS}, got {emission!r}",
                           path)
    min_speed = header.get("min_change_speed") if version >= 5 else None
    if min_speed is not None and not (isinstance(min_speed, int | float) and np.isfinite(min_speed)
                                      and min_speed >= 0):
        raise BadFileError(f"{str(path)!r}: the header's min_change_speed must be a speed >= 0 m/s or null, got "
                           f"{min_speed!r}", path)
    phases = header.get("duration_phases") if version >= 6 else 1
    if isinstance(phases, bool) or not isinstance(phases, int) or phases < 1 or (phases > 1 and emission != ONE_STEP):
        raise BadFileError(f"{str(path)!r}: the header's duration_phases must be an integer >= 1 (1 for a "
                           f"{emission} model unless one_step), got {phases!r}", path)
    config = HybridConfig(graph, spec.check(), road, float(header["dt"]), tuple(header["observed"]), emission,
                          min_change_speed=None if min_speed is None else float(min_speed), duration_phases=phases)
    template = {"params": init_hybrid_params(config, controls), "normaliser": _unit_normaliser(spec.size)}
    if version == 3 and _VELOCITY_DENSITY_LEAF not in stored:
        like = stored.get("['params'].log_motion.velocity_noise_std", np.zeros((), np.float32))
        stored = {**stored, _VELOCITY_DENSITY_LEAF: np.asarray(_V3_LOG_VELOCITY_DENSITY, like.dtype)}
    defaults = (_SWITCHING_LEAVES, _PHASE_LEAVES) if version < 3 else (_PHASE_LEAVES,) if version < 6 else ()
    tree = _stored_like(path, template, stored, defaults_for=defaults)
    innovation = header.get("innovation_temperature")
    if innovation is not None and not (isinstance(innovation, int | float) and np.isfinite(innovation)
                                       and innovation > 0):
        raise BadFileError(f"{str(path)!r}: the header's innovation_temperature must be a number > 0 or null, "
                           f"got {innovation!r}", path)
    rounding = header.get("measurement_rounding_std") if version >= 7 else [0.0, 0.0]
    if not (isinstance(rounding, list) and len(rounding) == 2
            and all(isinstance(v, int | float) and not isinstance(v, bool) and np.isfinite(v) and v >= 0
                    for v in rounding)):
        raise BadFileError(f"{str(path)!r}: the header's measurement_rounding_std must be two numbers >= 0 "
                           f"[m, m/s], got {rounding!r}", path)
    tau = header.get("likelihood_temperature", 1.0 if header["schema_version"] == 1 else None)
    try:
        tau = check_likelihood_temperature(tau)
    except ValueError as err:
        raise BadFileError(f"{str(path)!r}: the header's {err}", path) from None
    return ModelFile(config, vehicle, tree["params"], Normaliser(*tree["normaliser"]), tau,
                     None if innovation is None else float(innovation), tuple(float(v) for v in rounding))


def _unit_normaliser(n_features: int) -> Normaliser:
    return Normaliser(jnp.zeros(n_features), jnp.ones(n_features))


def _read_archive(path: Path) -> tuple[dict, dict]:
    """``(header, arrays by parameter name)`` of an ``.npz`` model file, unchecked."""
    if not path.exists():
        raise FileNotFoundError(f"model file {str(path)!r} does not exist")
    if not zipfile.is_zipfile(path):
        raise BadFileError(f"{str(path)!r} is not a readable hybrid-intent model file (not an .npz archive)", path)
    try:
        with np.load(path, allow_pickle=False) as data:
            header = json.loads(str(data["__header__"]))
            stored = {name: np.array(data[key]) for name, key in header["array_keys"].items()}
    except (zipfile.BadZipFile, KeyError, ValueError, TypeError, AttributeError, OSError, EOFError, zlib.error,
            json.JSONDecodeError) as err:
        raise BadFileError(f"{str(path)!r} is not a readable hybrid-intent model file ({err})", path) from err
    return header, stored


def _check_header(path: Path, header: dict, stored: dict) -> None:
    """The schema, its version and every array's checksum."""
    if header.get("schema") != SCHEMA:
        raise BadFileError(f"{str(path)!r} is not a hybrid-intent model (schema {header.get('schema')!r})", path)
    if header.get("schema_version") not in READABLE_VERSIONS:
        raise BadFileError(
            f"{str(path)!r} has schema version {header.get('schema_version')}, this version reads "
            f"{' and '.join(map(str, READABLE_VERSIONS))}",
            path,
        )
    for name, meta in header["arrays"].items():
        if name not in stored or _digest(stored[name]) != meta["sha256"]:
            raise BadFileError(f"{str(path)!r} is corrupt: array {name} does not match its checksum", path)


def _stored_like(path: Path, template, stored: dict, defaults_for: tuple = ()):
    """``template`` (a pytree) with every leaf replaced by the stored array of its name and shape; leaves whose
    name starts with one of ``defaults_for`` keep the template's value when the file lacks them."""
    flat, treedef = jax.tree_util.tree_flatten_with_path(template)
    leaves = []
    for key_path, leaf in flat:
        name = jax.tree_util.keystr(key_path)
        if name not in stored and name.startswith(tuple(defaults_for)):
            leaves.append(jnp.asarray(leaf))
            continue
        if name not in stored:
            raise BadFileError(f"{str(path)!r} lacks parameter {name}", path)
        arr = stored[name]
        if arr.shape != np.shape(leaf):
            raise BadFileError(
                f"{str(path)!r}: parameter {name} has shape {list(arr.shape)}, "
                f"the model expects {list(np.shape(leaf))}",
                path,
            )
        leaves.append(jnp.asarray(arr))
    return jax.tree_util.tree_unflatten(treedef, leaves)
