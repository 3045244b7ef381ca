"""The whole study on synthetic drivers (``hybrid-intent reproduce``): simulate (or take) the data of the default
and out-of-family drivers, put each population through the protocol, compute every table.

``run_study`` returns a ``StudyResult``; ``hybrid.study.report.write_study`` writes it to disk.

The run goes in stages (``STAGES``: simulate, behaviour, default drivers, out-of-family drivers, scores, operating
curves, SVM subsampling). Given an output folder (``run_study(out=...)``), each stage's tables and figures are
written there as soon as the stage ends, and so is a checkpoint of what it computed, under ``out/stages/``: per
stage a JSON header (``<stage>.json``: schema and version, the run it belongs to, the stage's own options, its
seconds and warnings, the size and SHA-256 of its payload) and the payload (``<stage>.pkl``: a pickle of the
stage's datasets, evaluation or tables), both written atomically, the header last. A later run into the same
folder resumes: the checkpoints of the stages that ended are checked (header, size, checksum) and reused, in order,
and the run goes on from the first stage without a usable one. What decides whether a checkpoint is usable:

* checkpoints of another run (another scale, seed, input dataset or toolkit version) are never reused: the run
  stops before any work with a ``StageMismatchError`` that names what differs (``resume=False`` starts over);
* a checkpoint of this run computed with other options of its own (``min_alert_duration``, the operating
  thresholds) is computed again, and so are the stages after it, with a note;
* a damaged checkpoint (unreadable, truncated, failing its checksum, another schema version) is computed again,
  with a note naming the file.

Each stage is a deterministic function of its inputs, so a resumed run ends with the tables of a run never
stopped. The checkpoints are pickles: resume only from folders this toolkit wrote. ``write_study`` removes them
once the run's ``report.md`` is written.

While it runs, Python warnings do not go straight to the terminal: the expected ones (``EXPECTED_WARNINGS``, which
a run at a small scale raises by design) are collected into ``StudyResult.warnings`` for the report, and every
other warning is printed through the progress bar (``tqdm.write``), or as usual without one.
"""

from __future__ import annotations

import hashlib
import json
import pickle
import re
import shutil
import sys
import time
import warnings
from contextlib import ExitStack, contextmanager
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from hybrid.core.joint import SWITCHING
from hybrid.data.dataset import Dataset
from hybrid.data.files import atomic_text, atomic_write, file_sha256, json_safe
from hybrid.metrics import DEFAULT_MIN_ALERT_DURATION
from hybrid.sim.config import SimulatorConfig
from hybrid.sim.drivers import DEFAULT_POPULATION, OUT_OF_FAMILY_POPULATION
from hybrid.sim.generate import session_plan, simulate_dataset
from hybrid.sim.scenarios import ScenarioConfig
from hybrid.study.cross_rate import cross_rate_tables
from hybrid.study.evaluation import Evaluation, Step, evaluate_population, test_sessions
from hybrid.study.protocol import PAPER_SCALE, STAGE_SHARES, StudyScale, check_sessions, expected_minutes
from hybrid.study.tables import (
    OPERATING_THRESHOLDS,
    behaviour_tables,
    headline_table,
    individual_vs_global_table,
    operating_curves_table,
    operating_points_table,
    population_tables,
    svm_cost_table,
)

EXPECTED_WARNINGS = (
    r"`sklearn\.utils\.parallel\.Parallel` needs to be used in conjunction with `sklearn\.utils\.parallel\.delayed`",
    r"cross-validation folds .*lack frames",
)
"""Patterns (regular expressions, searched in the message) of the warnings a run expects: scikit-learn's about
``joblib.delayed`` in its own parallel loops, and the folds of a cross-validation without frames of some mode (a
short session holds few lane changes). ``run_study`` collects them into ``StudyResult.warnings``."""


STAGES = ("simulate", "behaviour", "default drivers", "out-of-family drivers", "scores", "operating curves",
          "cross-rate", "SVM subsampling")
"""The stages of a run, in order (``out-of-family drivers`` only with out-of-family drivers, ``cross-rate`` only
with the switching emission)."""
MARKERS = ("results.json", "report.md")
"""The files of an output folder that mark a complete run, in the order ``write_study`` writes them, after
everything else; ``run_study(out=...)`` removes them before its first stage."""
STAGES_FOLDER = "stages"
"""The subfolder of an output folder that holds the checkpoints of a run's stages."""
STAGE_SCHEMA = "hybrid-intent/study-stage"
STAGE_SCHEMA_VERSION = 1


class StageMismatchError(ValueError):
    """The output folder holds the checkpoints of another run (``differences``: what differs, one phrase each);
    ``folder`` is the checkpoints' folder."""

    def __init__(self, folder: Path, differences: list):
        self.folder, self.differences = Path(folder), list(differences)
        super().__init__(f"{folder} holds the checkpoints of a stopped run with other settings ("
                         f"{'; '.join(self.differences)}): run with that run's settings to resume it, or start over "
                         "with resume=False")


@dataclass
class StudyResult:
    """Everything a run of the study computes (tables as ``DataFrame``s); ``min_alert_duration`` [s]: the shortest
    run of non-KEEP prediction its per-manoeuvre scores count as an alert."""

    scale: StudyScale
    seed: int
    default: Evaluation
    out_of_family: Evaluation | None
    tables: dict
    seconds: dict
    datasets: dict
    min_alert_duration: float = DEFAULT_MIN_ALERT_DURATION
    warnings: list = field(default_factory=list)
    """The expected warnings the run raised (``EXPECTED_WARNINGS``), one ``"Category: message"`` per time raised,
    in order; the report counts them."""
    reused_stages: list = field(default_factory=list)
    """The stages taken from the checkpoints of a stopped run (``seconds`` holds the seconds they took then)."""
    notes: list = field(default_factory=list)
    """The one-line notes of the run (the stages reused, the checkpoints computed again, the expected duration)."""
    out: Path | None = None
    """The folder the run wrote its stages into (``run_study(out=...)``), or None."""
    written: dict = field(default_factory=dict)
    """``{file name: path}`` of the tables and figures the stages wrote into ``out``."""


def run_study(scale: StudyScale = PAPER_SCALE, seed: int = 0, data: Dataset | None = None,
              out_of_family_data: Dataset | None = None, progress: bool = False,
              min_alert_duration: float = DEFAULT_MIN_ALERT_DURATION,
              operating_thresholds=OPERATING_THRESHOLDS, out=None, resume: bool = True,
              notes=None) -> StudyResult:
    """Run the study: simulate (or take) the data, fit every model, compute every table.

    Args:
        scale: sizes and fit budgets (``PAPER_SCALE``, ``QUICK_SCALE``).
        seed: seed of the simulation (the out-of-family drivers use ``seed + 1``) and of the fits.
        data, out_of_family_data: datasets to use instead of simulating (two sessions per driver).
        progress: show a progress bar over the run (the stages weighed by ``STAGE_SHARES``, and inside the
            populations' stages the fit under way and how many are done); warnings print through it.
        min_alert_duration: the shortest run of non-KEEP prediction [s] the per-manoeuvre scores count as an
            alert (shorter runs read as KEEP); 0 counts every run.
        operating_thresholds: the thresholds on ``P(not KEEP)`` of the operating curves (``[S]``, in (0, 1]).
        out: a folder to write each stage's tables, figures and checkpoint into as the stage ends (module
            docstring); None: keep everything in memory.
        resume: with ``out``, reuse the checkpoints a stopped run left there; False removes them first.
        notes: ``notes(line)`` receives each one-line note (the stages reused, a checkpoint computed again, the
            expected duration); None prints them to stderr with ``progress``, drops them without. Every note is
            also kept in ``StudyResult.notes``.

    Raises:
        StageMismatchError: ``out`` holds the checkpoints of another run and ``resume`` is True.

    Warnings raised during the run that match ``EXPECTED_WARNINGS`` are collected into ``StudyResult.warnings``
    instead of printed; the others print through the progress bar. The warning filters and
    ``warnings.showwarning`` are restored when the run ends, however it ends.
    """
    scale = scale.check()
    if not min_alert_duration >= 0.0:
        raise ValueError(f"min_alert_duration must be >= 0 s, got {min_alert_duration!r}")
    names = [n for n in STAGES if (n != "out-of-family drivers" or scale.out_of_family_drivers
                                   or out_of_family_data is not None)
             and (n != "cross-rate" or SWITCHING in scale.emissions)]
    run = _Run(scale, seed, data, out_of_family_data, min_alert_duration, operating_thresholds)
    said = []

    def note(text: str) -> None:
        said.append(text)
        if notes is not None:
            notes(text)
        elif progress:
            print(text, file=sys.stderr)

    store = None
    if out is not None:
        out = Path(out)
        store = _Checkpoints(out / STAGES_FOLDER, run.identity(), note)
        if not resume:
            store.clear()
        store.check_run()
        for name in MARKERS:
            (out / name).unlink(missing_ok=True)
    expected, seconds, written = [], {}, {}
    with ExitStack() as stack:
        if progress:
            from tqdm.contrib.logging import logging_redirect_tqdm

            stack.enter_context(logging_redirect_tqdm())
        reused = _reuse(store, names, run, expected, seconds)
        _say_plan(note, scale, names, reused, store)
        stages = _Stages(names, progress, reused)
        stack.callback(stages.close)
        stack.enter_context(_route_warnings(expected, stages.write))
        if store is not None and reused:
            stages.show("writing the tables and figures of the stages reused")
            written.update(_write_outputs(run, seconds, out, written))
        for name in names[len(reused):]:
            stages.start(name)
            first_warning = len(expected)
            products = run.stage(name, stages.show)
            seconds[name] = stages.done(name)
            if store is not None:
                stages.show("saving its checkpoint")
                store.save(name, run.params(name), products, seconds[name], expected[first_warning:])
                stages.show("writing its tables and figures")
                written.update(_write_outputs(run, seconds, out, written))
    result = run.result(seconds)
    result.warnings, result.reused_stages, result.notes = expected, list(reused), said
    result.out, result.written = out, written
    return result


class _Run:
    """The state of one run: its settings and what its stages computed so far (``data``, ``oof``, the
    evaluations, ``tables``); ``stage(name)`` computes one stage and returns its products, ``restore`` puts back
    the products of a checkpoint."""

    def __init__(self, scale, seed, data, out_of_family_data, min_alert_duration, operating_thresholds):
        self.scale, self.seed = scale, seed
        self.given = (data, out_of_family_data)
        self.min_alert_duration, self.operating_thresholds = min_alert_duration, operating_thresholds
        self.data = self.oof = self.default = self.out_of_family = None
        self.tables = {}

    def identity(self) -> dict:
        """What makes a run this run: scale, seed, the identity of the datasets given, the toolkit's version."""
        return json_safe({
            "scale": {**asdict(self.scale), "baselines": self.scale.baselines._asdict()}, "seed": self.seed,
            "data": None if self.given[0] is None else _dataset_digest(self.given[0]),
            "out_of_family_data": None if self.given[1] is None else _dataset_digest(self.given[1]),
            "version": _version(),
        })

    def params(self, name: str) -> dict:
        """The options of ``run_study`` a stage depends on beyond the run's identity."""
        if name in ("scores", "cross-rate"):
            return {"min_alert_duration": float(self.min_alert_duration)}
        if name == "operating curves":
            return {"min_alert_duration": float(self.min_alert_duration),
                    "operating_thresholds": [float(t) for t in np.asarray(self.operating_thresholds).ravel()]}
        return {}

    def stage(self, name: str, show) -> dict:
        """Compute stage ``name`` (``show(text)`` says what it does), keep its products, return them."""
        compute = {"simulate": self._simulate, "behaviour": self._behaviour, "default drivers": self._default_drivers,
                   "out-of-family drivers": self._out_of_family_drivers, "scores": self._scores,
                   "operating curves": self._operating_curves, "cross-rate": self._cross_rate,
                   "SVM subsampling": self._svm_subsampling}[name]
        products = compute(show)
        self.restore(products)
        return products

    def restore(self, products: dict) -> None:
        for key, value in products.items():
            if key == "tables":
                self.tables.update(value)
            elif key == "datasets":
                given = self.given
                self.data = given[0] if value[0] is None else value[0]
                self.oof = given[1] if value[1] is None else value[1]
            else:
                setattr(self, key, value)

    def _simulate(self, show) -> dict:
        show("simulating" if self.given[0] is None else "taking the datasets given")
        data, oof = _simulate_populations(self.scale, self.seed, *self.given)
        check_sessions(data, "data")
        if oof is not None:
            check_sessions(oof, "out_of_family_data")
        # the datasets given are not copied into the checkpoint: the run's identity holds their checksums
        return {"datasets": (None if data is self.given[0] else data, None if oof is self.given[1] else oof)}

    def _behaviour(self, show) -> dict:
        show("Table I and lateral offsets")
        return {"tables": behaviour_tables(self.data)}

    def _default_drivers(self, show) -> dict:
        return {"default": evaluate_population(self.data, self.scale, self.seed, on_stage=show)}

    def _out_of_family_drivers(self, show) -> dict:
        if self.oof is None:
            return {"out_of_family": None}
        ev = evaluate_population(self.oof, replace(self.scale, global_models=False), self.seed, on_stage=show)
        return {"out_of_family": ev}

    def _scores(self, show) -> dict:
        show("scores")
        tables = dict(self.tables)
        new = population_tables(self.default, min_alert_duration=self.min_alert_duration)
        tables.update(new)
        new["headline"] = tables["headline"] = headline_table(tables)
        if self.out_of_family is not None:
            more = population_tables(self.out_of_family, "out_of_family_", self.min_alert_duration)
            tables.update(more)
            more["out_of_family_headline"] = headline_table(tables, "out_of_family_")
            new.update(more)
        new["individual_vs_global"] = individual_vs_global_table(new["frame_scores"])
        return {"tables": new}

    def _operating_curves(self, show) -> dict:
        show("operating curves")
        curves = operating_curves_table(self.default, self.min_alert_duration, self.operating_thresholds)
        points = operating_points_table(self.default, curves, self.min_alert_duration)
        return {"tables": {"operating_curves": curves, "operating_points": points}}

    def _cross_rate(self, show) -> dict:
        show("cross-rate")
        return {"tables": cross_rate_tables(test_sessions(self.data), self.default, self.min_alert_duration, show,
                                            hours=self.scale.cross_rate_hours)}

    def _svm_subsampling(self, show) -> dict:
        show("SVM subsampling")
        return {"tables": {"svm_subsampling": svm_cost_table(self.data, self.default, self.scale)}}

    def result(self, seconds: dict) -> StudyResult:
        return StudyResult(self.scale, self.seed, self.default, self.out_of_family, self.tables, dict(seconds),
                           {"default": self.data, "out_of_family": self.oof}, self.min_alert_duration)


def _reuse(store, names: list, run: _Run, expected: list, seconds: dict) -> list:
    """Restore into ``run`` the checkpoints of the first stages of ``names`` that have a usable one, in order,
    up to the first that has none; returns the names of those reused."""
    reused = []
    if store is None:
        return reused
    for name in names:
        checkpoint = store.load(name, run.params(name))
        if checkpoint is None:
            break
        products, stage_seconds, stage_warnings = checkpoint
        run.restore(products)
        seconds[name] = stage_seconds
        expected.extend(stage_warnings)
        reused.append(name)
    return reused


def _say_plan(note, scale: StudyScale, names: list, reused: list, store) -> None:
    """The notes a run starts with: the stages it reuses and how to start over, its expected duration."""
    left = names[len(reused):]
    if reused:
        note(f"resuming the stopped run in {store.folder.parent}: reusing its stages {', '.join(reused)} "
             f"(checkpoints in {store.folder}); start over with --restart (run_study(resume=False))")
    minutes = expected_minutes(scale, left)
    if minutes is None or not left:
        return
    quiet, busy = minutes
    what = "" if not reused else f" for the {len(left)} stage(s) left"
    note(f"expected duration{what}: {_minutes(quiet)} on a quiet 2-core machine, {_minutes(busy)} or more "
         "on a busy one (an estimate; another run's compiled programs in the cache make it shorter)")


def _minutes(value: float) -> str:
    return "under a minute" if value < 1.0 else f"about {value:.0f} min"


def _write_outputs(run: _Run, seconds: dict, out: Path, written: dict) -> dict:
    """The tables and figures the stages so far give that are not in ``written`` yet, written under ``out``."""
    from hybrid.study.report import write_outputs  # the report imports this module

    return write_outputs(run.result(seconds), out, skip=written)


def _dataset_digest(dataset: Dataset) -> str:
    """SHA-256 of a dataset's columns (names, types, shapes, values) and metadata."""
    digest = hashlib.sha256()
    for part, columns in (("frames", dataset.frames), ("episodes", dataset.episodes)):
        for name in sorted(columns):
            values = np.ascontiguousarray(columns[name])
            digest.update(f"{part}/{name}/{values.dtype.str}/{values.shape};".encode())
            digest.update(repr(values.tolist()).encode() if values.dtype.hasobject else values.view(np.uint8))
    digest.update(json.dumps(json_safe(dataset.meta), sort_keys=True, default=repr).encode())
    return digest.hexdigest()


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("hybrid-intent")
    except PackageNotFoundError:
        return "unknown"


class _HashingFile:
    """A binary file wrapper that counts and hashes (SHA-256) what is written through it."""

    def __init__(self, f):
        self._f, self.sha256, self.size = f, hashlib.sha256(), 0

    def write(self, data) -> int:
        self.sha256.update(data)
        self.size += memoryview(data).nbytes
        return self._f.write(data)


class _Checkpoints:
    """The checkpoints of a run's stages in ``folder`` (module docstring): ``<stage>.json`` and ``<stage>.pkl``.

    ``identity``: the run's (``_Run.identity``); ``note(text)``: where to say that a checkpoint is not used.
    """

    def __init__(self, folder: Path, identity: dict, note):
        self.folder, self.identity, self._note = Path(folder), identity, note

    def _paths(self, stage: str) -> tuple[Path, Path]:
        slug = stage.lower().replace(" ", "-")
        return self.folder / f"{slug}.json", self.folder / f"{slug}.pkl"

    def clear(self) -> None:
        """Remove every checkpoint (the folder with them)."""
        shutil.rmtree(self.folder, ignore_errors=True)

    def check_run(self) -> None:
        """Raise ``StageMismatchError`` when a readable checkpoint of the folder belongs to another run."""
        if not self.folder.is_dir():
            return
        for path in sorted(self.folder.glob("*.json")):
            try:
                header = self._header(path)
            except ValueError:
                continue  # damaged: said, and computed again, when its stage comes
            if header["run"] != self.identity:
                raise StageMismatchError(self.folder, _differences(header["run"], self.identity))

    @staticmethod
    def _header(path: Path) -> dict:
        try:
            header = json.loads(path.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
            raise ValueError(f"it cannot be read ({err})") from err
        if not isinstance(header, dict) or header.get("schema") != STAGE_SCHEMA:
            raise ValueError(f"it is not a checkpoint of this toolkit (schema {STAGE_SCHEMA!r} expected)")
        if header.get("version") != STAGE_SCHEMA_VERSION:
            raise ValueError(f"it has schema version {header.get('version')!r}, this toolkit reads "
                             f"{STAGE_SCHEMA_VERSION}")
        keys = ("stage", "run", "params", "seconds", "warnings", "payload_bytes", "payload_sha256")
        if missing := [k for k in keys if k not in header]:
            raise ValueError(f"it lacks the fields {missing}")
        return header

    def load(self, stage: str, params: dict):
        """``(products, seconds, warnings)`` of ``stage``'s checkpoint when it is usable for ``params``; None when
        there is none or it is not usable (with a note saying why)."""
        header_path, payload_path = self._paths(stage)
        if not header_path.exists():
            return None
        try:
            header = self._header(header_path)
            if header["stage"] != stage:
                raise ValueError(f"it is the checkpoint of stage {header['stage']!r}")
            if header["run"] != self.identity:  # check_run has said so already unless the folder changed since
                raise StageMismatchError(self.folder, _differences(header["run"], self.identity))
            if header["params"] != json_safe(params):
                self._note(f"stage {stage}: its checkpoint was computed with {_options(header['params'])}, this run "
                           f"asks {_options(params)}; computing it and the stages after it again")
                return None
            products = self._payload(payload_path, header)
        except (ValueError, OSError) as err:
            if isinstance(err, StageMismatchError):
                raise
            self._note(f"stage {stage}: its checkpoint {header_path} cannot be used ({err}); computing it and the "
                       "stages after it again")
            return None
        return products, float(header["seconds"]), list(header["warnings"])

    @staticmethod
    def _payload(path: Path, header: dict):
        if not path.is_file():
            raise ValueError(f"its payload {path.name} is missing")
        size = path.stat().st_size
        if size != header["payload_bytes"]:
            raise ValueError(f"its payload {path.name} holds {size} bytes, {header['payload_bytes']} expected")
        if file_sha256(path) != header["payload_sha256"]:
            raise ValueError(f"its payload {path.name} fails its SHA-256 checksum")
        try:
            with open(path, "rb") as f:
                return pickle.load(f)
        except Exception as err:  # a payload that passed its checksum but does not load (another library version)
            raise ValueError(f"its payload {path.name} does not load ({type(err).__name__}: {err})") from err

    def save(self, stage: str, params: dict, products: dict, seconds: float, stage_warnings: list) -> None:
        """Write ``stage``'s checkpoint: the payload first, then its header (a stopped save leaves none usable)."""
        header_path, payload_path = self._paths(stage)
        header_path.unlink(missing_ok=True)
        sizes = {}

        def write(tmp):
            with open(tmp, "wb") as f:
                hashing = _HashingFile(f)
                pickle.dump(products, hashing, protocol=pickle.HIGHEST_PROTOCOL)
            sizes.update(payload_bytes=hashing.size, payload_sha256=hashing.sha256.hexdigest())

        atomic_write(payload_path, write)
        header = {"schema": STAGE_SCHEMA, "version": STAGE_SCHEMA_VERSION, "stage": stage, "run": self.identity,
                  "params": json_safe(params), "seconds": float(seconds), "warnings": list(stage_warnings), **sizes}
        atomic_text(header_path, json.dumps(header, indent=1) + "\n")


def _differences(theirs: dict, ours: dict, prefix: str = "") -> list:
    """The fields where two run identities differ, as ``"seed 0 (this run: 1)"``."""
    out = []
    for key in sorted(set(theirs) | set(ours)):
        a, b = theirs.get(key), ours.get(key)
        if a == b:
            continue
        if isinstance(a, dict) and isinstance(b, dict):
            out += _differences(a, b, f"{prefix}{key}.")
        else:
            shown = {"data": "the dataset given", "out_of_family_data": "the out-of-family dataset given"}
            if key in shown and not prefix:
                if a is not None and b is not None:
                    out.append(f"{shown[key]} differs")
                else:
                    out.append(f"{shown[key]}: {'none' if a is None else 'one'} (this run: "
                               f"{'none' if b is None else 'one'})")
            else:
                out.append(f"{prefix}{key} {a!r} (this run: {b!r})")
    return out


def _options(params: dict) -> str:
    return ", ".join(f"{k} {v}" for k, v in params.items()) or "no options"


def _simulate_populations(scale: StudyScale, seed: int, data: Dataset | None,
                          out_of_family_data: Dataset | None) -> tuple[Dataset, Dataset | None]:
    """The default drivers' dataset and the out-of-family drivers' (None without them): the ones given, else
    simulated, two sessions per driver (the out-of-family drivers with ``seed + 1``)."""
    config = SimulatorConfig(scenario=ScenarioConfig(duration=scale.episode_seconds))
    if data is None:
        data = simulate_dataset(seed, session_plan(scale.n_drivers, 2, scale.session_hours, scale.episode_seconds),
                                DEFAULT_POPULATION[: scale.n_drivers], config)
    oof = out_of_family_data
    if oof is None and scale.out_of_family_drivers:
        plan = session_plan(scale.out_of_family_drivers, 2, scale.session_hours, scale.episode_seconds)
        oof = simulate_dataset(seed + 1, plan, OUT_OF_FAMILY_POPULATION[: scale.out_of_family_drivers], config)
    return data, oof


@contextmanager
def _route_warnings(expected: list, write):
    """For the duration of the block, warnings matching ``EXPECTED_WARNINGS`` are appended to ``expected`` (as
    ``"Category: message"``, every time they are raised) and not shown; ``write(text)`` shows every other warning
    (``None``: the usual ``warnings.showwarning``). The filters and ``showwarning`` are restored afterwards."""
    patterns = [re.compile(p) for p in EXPECTED_WARNINGS]
    with warnings.catch_warnings():
        show = warnings.showwarning
        for p in EXPECTED_WARNINGS:
            # every time, not once per place: the report counts them
            warnings.filterwarnings("always", message=f".*{p}")

        def showwarning(message, category, filename, lineno, file=None, line=None):
            text = str(message)
            if any(p.search(text) for p in patterns):
                expected.append(f"{category.__name__}: {text}")
            elif write is None or file is not None:
                show(message, category, filename, lineno, file, line)
            else:
                write(warnings.formatwarning(message, category, filename, lineno, line).rstrip("\n"))

        warnings.showwarning = showwarning
        yield


class _Stages:
    """The seconds each stage of a run takes, and its progress bar (tqdm, when ``progress``): one bar over the
    whole run, each stage weighed by its share of the run's time (``STAGE_SHARES``), moving inside the
    populations' stages as their fits end; beside it the stage and what it is doing."""

    def __init__(self, names: list, progress: bool, done=()):
        weights = np.array([STAGE_SHARES.get(n, 0.01) for n in names])
        self._weights = dict(zip(names, 100.0 * weights / weights.sum(), strict=True))
        self._names = list(names)
        self._position = sum(self._weights[n] for n in done)
        self._stage, self._base = None, self._position
        self._clock = time.perf_counter()
        self._bar = None
        if progress:
            from tqdm.auto import tqdm

            # smoothing 0: the time left from the average rate since the start (the reused stages left out)
            self._bar = tqdm(total=100.0, initial=self._position, desc="reproduce", unit="%", smoothing=0,
                             bar_format="{desc}: {percentage:3.0f}%|{bar}| [{elapsed}<{remaining}{postfix}]")

    def start(self, stage: str) -> None:
        """Stage ``stage`` starts now."""
        self._stage, self._base = stage, self._position
        self._clock = time.perf_counter()
        self.show("")

    def show(self, text: str) -> None:
        """Say what the run is doing now beside the bar; a ``Step`` (a fit of a population) also moves it."""
        if self._bar is None:
            return
        stage = "" if self._stage is None else (f"stage {self._names.index(self._stage) + 1}/{len(self._names)} "
                                                f"{self._stage}")
        if isinstance(text, Step) and self._stage is not None and text.total:
            self._move(self._base + self._weights[self._stage] * text.done / text.total)
            text = f"fit {text.done + 1}/{text.total} {text}"
        self._bar.set_postfix_str(f"{stage}: {text}" if stage and text else stage or text)

    def _move(self, position: float) -> None:
        if position > self._position:
            self._bar.update(position - self._position)
            self._position = position

    @property
    def write(self):
        """``write(text)``: print a line to stderr through the bar without breaking it; None without a bar."""
        if self._bar is None:
            return None
        bar = type(self._bar)
        return lambda text: bar.write(text, file=sys.stderr)

    def done(self, stage: str) -> float:
        """Stage ``stage`` ended: advance the bar past it; returns its seconds."""
        seconds = time.perf_counter() - self._clock
        if self._bar is not None:
            self._move(self._base + self._weights[stage])
        return seconds

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None
