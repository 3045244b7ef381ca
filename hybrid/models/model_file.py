"""Saving and loading fitted models: one ``.npz`` with the arrays and a JSON header, written atomically.

The header holds a schema version, the mode graph, the feature spec (names included), the road, dt, the
observed components, the vehicle parameters, the likelihood temperature, a SHA-256 of every array and the list of
parameter leaves. Loading checks all of it and rebuilds the model; a file for other features, a truncated or
edited file, or a newer schema gets a ``ValueError`` that says which. Files of schema version 1, written before
models carried a temperature, load with temperature 1.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
import zipfile
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from dynamics.params import VehicleParams
from dynamics.road import Road
from hybrid.core.features import FeatureSpec, Normaliser
from hybrid.core.modes import ModeGraph
from hybrid.core.posterior import check_likelihood_temperature

SCHEMA = "hybrid-intent/model"
SCHEMA_VERSION = 2
READABLE_VERSIONS = (1, 2)


def _leaves(model):
    tree = {"params": model.params, "normaliser": model.normaliser}
    flat, _ = jax.tree_util.tree_flatten_with_path(tree)
    return {jax.tree_util.keystr(path): np.asarray(leaf) for path, leaf in flat}


def _digest(arr: np.ndarray) -> str:
    return hashlib.sha256(
        np.ascontiguousarray(arr).tobytes() + str(arr.dtype).encode() + str(arr.shape).encode()
    ).hexdigest()


def save_model(model, path) -> Path:
    """Write ``model`` to ``path`` atomically (temporary file in the same folder, then rename)."""
    path = Path(path)
    if path.suffix != ".npz":
        raise ValueError(f"path must end in .npz, got {str(path)!r}")
    arrays = _leaves(model)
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
        "vehicle": {k: float(v) for k, v in model.vehicle._asdict().items()},
        "likelihood_temperature": float(model.likelihood_temperature),
        "gain_speeds": int(np.asarray(model.params.dynamics.controls.gains.speeds).shape[0]),
        "arrays": {
            name: {"sha256": _digest(a), "shape": list(a.shape), "dtype": str(a.dtype)} for name, a in arrays.items()
        },
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".tmp-", suffix=".npz")
    os.close(fd)
    try:
        named = {f"a{i}": a for i, a in enumerate(arrays.values())}
        header["array_keys"] = dict(zip(arrays, named, strict=True))
        np.savez(tmp, __header__=np.array(json.dumps(header)), **named)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)
    return path


def load_model(path, expected_spec: FeatureSpec | None = None):
    """Read a model; ``expected_spec`` (optional) must equal the file's feature spec."""
    from dynamics.controller_design import GainSchedule
    from dynamics.controllers import ControllerParams
    from hybrid.models.hybrid_model import HybridModel

    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"model file {str(path)!r} does not exist")
    if not zipfile.is_zipfile(path):
        raise ValueError(f"{str(path)!r} is not a readable hybrid-intent model file (not an .npz archive)")
    try:
        with np.load(path, allow_pickle=False) as data:
            header = json.loads(str(data["__header__"]))
            stored = {name: np.array(data[key]) for name, key in header["array_keys"].items()}
    except (zipfile.BadZipFile, KeyError, ValueError, OSError, json.JSONDecodeError) as err:
        raise ValueError(f"{str(path)!r} is not a readable hybrid-intent model file ({err})") from err
    if header.get("schema") != SCHEMA:
        raise ValueError(f"{str(path)!r} is not a hybrid-intent model (schema {header.get('schema')!r})")
    if header.get("schema_version") not in READABLE_VERSIONS:
        raise ValueError(
            f"{str(path)!r} has schema version {header.get('schema_version')}, this version reads "
            f"{' and '.join(map(str, READABLE_VERSIONS))}"
        )
    for name, meta in header["arrays"].items():
        if name not in stored or _digest(stored[name]) != meta["sha256"]:
            raise ValueError(f"{str(path)!r} is corrupt: array {name} does not match its checksum")
    spec = FeatureSpec(**header["feature_spec"])
    if list(spec.names) != header["feature_names"]:
        raise ValueError(f"{str(path)!r} lists features that its feature spec does not produce")
    if expected_spec is not None and expected_spec != spec:
        raise ValueError(f"{str(path)!r} was fitted with features {spec}, not the expected {expected_spec}")
    graph = ModeGraph.from_json(header["graph"])
    vehicle = VehicleParams(**header["vehicle"])
    n_speeds = header["gain_speeds"]
    controls = ControllerParams(gains=GainSchedule(jnp.zeros(n_speeds), jnp.zeros((n_speeds, 6))))
    model = HybridModel.__new__(HybridModel)
    HybridModel.__init__(
        model, graph, spec, Road(**header["road"]), vehicle, controls, header["dt"], tuple(header["observed"])
    )
    template = {"params": model.params, "normaliser": model.normaliser}
    flat, treedef = jax.tree_util.tree_flatten_with_path(template)
    leaves = []
    for key_path, leaf in flat:
        name = jax.tree_util.keystr(key_path)
        if name not in stored:
            raise ValueError(f"{str(path)!r} lacks parameter {name}")
        arr = stored[name]
        if arr.shape != np.shape(leaf):
            raise ValueError(
                f"{str(path)!r}: parameter {name} has shape {list(arr.shape)}, the model expects {list(np.shape(leaf))}"
            )
        leaves.append(jnp.asarray(arr))
    tree = jax.tree_util.tree_unflatten(treedef, leaves)
    model.params, model.normaliser = tree["params"], Normaliser(*tree["normaliser"])
    tau = header.get("likelihood_temperature", 1.0 if header["schema_version"] == 1 else None)
    try:
        model.likelihood_temperature = check_likelihood_temperature(tau)
    except ValueError as err:
        raise ValueError(f"{str(path)!r}: the header's {err}") from None
    return model
