"""Sweeps: a grid of cells described in a TOML file, each cell content-addressed.

A *cell* is one method (or the ``before`` baseline with its reference optimum) on one case of
one data set under one protocol point. A sweep file spans a grid of them::

    name = "size-noise"
    robot = "irb120"                   # a preset (irb120, ur5, arm7), a DH table TOML or a URDF (relative paths)
    data = ["synthetic"]               # "synthetic", scenario names (bench.data.scenarios), data files (relative paths)
    methods = ["paper", {name = "lm", mu0 = [0.01, 1.0]}]   # --methods lists; a table is a grid
    seeds = 20                         # n: seeds 0..n-1; or a list of seeds
    cases = 1                          # cases drawn per seed (default 1)
    case_size = [40, 60, 120, 500]     # default 120
    train_fraction = 0.8               # one value or a list
    noise_mm = [0.01, 0.05, 0.2]       # synthetic data only (default 0.05)
    stop = ["paper", {rule = "relative", rtol = 1e-5}]      # rules with the CLI's defaults, or tables
    model = "cable"                    # measurement models (bench.experiment.case_models), one or a list
    repeats = 1                        # generator seeds per case of each stochastic method (--repeats)

``repeats`` (one number; ``calbench sweep --repeats`` overrides it) runs every method that draws random
numbers (the capability ``"stochastic"``) with that many generator seeds per case, as ``calbench table
--repeats`` does (:func:`bench.experiment.protocol.case_seed`); repeat 0 is the cell a sweep without repeats has,
with the
same id, and the deterministic methods and ``before`` run once.

Every axis takes one value or a list; the grid is their product (``noise_mm`` applies to the plain
synthetic data alone: a file's or a synthetic scenario's cells, which have their own noise, do
not multiply by it). A simulated scenario (another arm, sensor or parameterisation: ``ur5-hayati``,
``irb120-tracker``, ...) must be on the sweep's robot; its cells calibrate the scenario's own kinematics
with its own measurement model (the ``model`` axis does not apply to them), and their id holds the
scenario's whole definition. Interpretations, as for
``calbench table``: the seed draws the cases and seeds the methods, and on synthetic data it
also draws the robot instance (its true deviations and poses; :func:`bench.data.datasets.synthetic_dataset`),
so seeds are instances as in COCO. Case ``k`` of a seed is the ``k``-th draw of
:func:`bench.experiment.protocol.make_cases` whatever ``cases`` is, so adding cases or seeds keeps the cells done.

A cell's id (:attr:`CellKey.cell`) is the sha256 of everything its records depend on: the data
(the file's checksum, or the synthetic seed, noise and rows), the robot's DH table, the method
spec, the protocol point (case size, train fraction, stop rule with its settings, model), the
seed, the case, the repeat (when it is not 0) and :data:`CELL_FORMAT`. The same cell in two
sweeps, on two backends or in a rerun is the same id and is computed once (:mod:`bench.sweeps.store`).

The cells of a method that runs on a stack of problems (:func:`optimizers.run.runs_stacked`) that share
everything but their seed, noise, case and repeat (one data source, model, case size, train fraction and stop
rule, so their problems share a shape) run as one stack (:func:`work_units`, :func:`run_unit`), in stacks of at
most :func:`optimizers.stack.stack_capacity` problems; each stack is one task of the executor. A cell's records
do not depend on its stack beyond rounding (:func:`bench.experiment.cells.stack_member_cells`), so a resumed
sweep, whose
stacks hold only the cells still to run, agrees with an uninterrupted one to rounding.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import math
import re
import sys
from collections.abc import Iterable
from dataclasses import asdict, dataclass, field, fields
from functools import lru_cache
from pathlib import Path
from typing import Any, cast

from kinematics.extensions import parse_model
from kinematics.loaders import URDF_PRESETS, is_preset, robot_from_spec
from kinematics.robot import PRESETS
from optimizers.stop import default_rules

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

CELL_FORMAT = 1
"""Raised when what a cell computes changes for the same inputs, so old cells are not reused."""
BEFORE = "before"
DEFAULT_NOISE_MM = 0.05  # bench.data.datasets.SYNTHETIC_NOISE_MM (named here so that --help imports no torch)
SYNTHETIC = "synthetic"
PLAIN_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._ -]{0,99}")  # the default folder's name: no path, nothing to hide
STOP_DEFAULTS: dict[str, dict[str, Any]] = {
    rule.rule: {k: v for k, v in rule.describe().items() if k not in ("rule", "unit")} for rule in default_rules()}
"""The stop rules a sweep file names, with the CLI's defaults (:func:`optimizers.stop.default_rules`)."""
KEYS = {"name", "robot", "data", "methods", "seeds", "cases", "case_size", "train_fraction", "noise_mm", "stop",
        "model", "repeats"}


class SweepError(ValueError):
    """A sweep file that cannot be run as written, with the file and the key."""


@dataclass(frozen=True)
class CellKey:
    """What a cell is: its grid coordinates (the leading columns of every table of the store) and
    its content id ``cell``. ``scenario`` labels the data set the cell runs on (the data, the
    synthetic noise, a model other than the plain cable one); ``noise_mm`` is NaN for a file."""

    cell: str
    scenario: str
    data: str
    data_sha256: str
    noise_mm: float
    robot: str
    model: str
    method: str
    case_size: int
    train_fraction: float
    stop_rule: str
    seed: int
    case: int
    repeat: int = 0  # which of the repeats' generator seeds (0 for a deterministic method and ``before``)


KEY_COLUMNS = tuple(f.name for f in fields(CellKey))
PROBLEM_COLUMNS = ("scenario", "model", "case_size", "train_fraction", "stop_rule", "seed", "case")
"""The columns that name one problem (one case of one scenario under one protocol point): the unit over
which methods are ranked."""


@dataclass(frozen=True)
class DataSource:
    """A data set of the sweep: synthetic (an instance per seed) or a file (``path``, ``sha256``, ``rows``,
    ``sheet``). ``noise_mm``: the fixed noise of a synthetic scenario (NaN: the sweep's ``noise_mm`` axis);
    ``outlier_share``, ``outlier_mm``: its gross errors (:func:`bench.data.datasets.synthetic_dataset`); ``scenario``: a
    simulated scenario (:attr:`bench.data.scenarios.Scenario.is_simulated`), whose kinematics, sensor and model the
    cells take from it."""

    name: str
    path: str | None = None
    sha256: str = ""
    rows: int = 0
    noise_mm: float = math.nan
    outlier_share: float = 0.0
    outlier_mm: float = 5.0
    sheet: str | None = None
    scenario: str | None = None  # a simulated scenario (another arm, sensor or parameterisation) by name

    @property
    def is_synthetic(self) -> bool:
        return self.path is None


@dataclass(frozen=True)
class CellTask:
    """What a worker needs to compute a cell: its key, the robot, where the data come from, the stop rule's settings,
    the per-cell limits (``--timeout`` s, ``--memory-limit`` bytes, ``None``: none) and ``--device``; not in the id."""

    key: CellKey
    robot: Any  # kinematics.DHTable (not imported here, so that --help imports no torch)
    source: DataSource
    stop: dict
    timeout: float | None = None
    memory_bytes: int | None = None
    device: str = "cpu"


@dataclass(frozen=True)
class SweepSpec:
    """A parsed sweep file: every axis as a tuple (the grid is their product)."""

    name: str
    robot: str
    robot_path: str | None
    data: tuple[DataSource, ...]
    methods: tuple[str, ...]
    seeds: tuple[int, ...]
    cases: int
    case_sizes: tuple[int, ...]
    train_fractions: tuple[float, ...]
    noise_levels: tuple[float, ...]
    stops: tuple[dict, ...]
    models: tuple[str, ...]
    repeats: int = 1
    text: str = field(default="", compare=False)  # the sweep file as written

    def describe(self) -> dict:
        """The spec as plain data (``sweep.json``)."""
        return {k: v for k, v in asdict(self).items() if k != "text"}


def _where(path: Path, key: str) -> str:
    return f"{path}: {key}"


def _list(doc: dict, key: str, default: list, path: Path) -> list:
    value = doc.get(key, default)
    values = list(value) if isinstance(value, list) else [value]
    if not values:
        raise SweepError(f"{_where(path, key)} is an empty list; give at least one value")
    return values


def _typed(values: list, kind: type, path: Path, key: str, positive: bool = True) -> tuple:
    out: list[Any] = []
    for value in values:
        if kind is float and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)
        if not isinstance(value, kind) or isinstance(value, bool):
            raise SweepError(f"{_where(path, key)} takes {kind.__name__} values, got {value!r}")
        number = cast(float, value)
        if kind is float and not math.isfinite(number):
            raise SweepError(f"{_where(path, key)} takes finite numbers, got {value!r}")
        if positive and kind is not str and number <= 0:
            raise SweepError(f"{_where(path, key)} takes positive values, got {value!r}")
        out.append(value)
    if len(set(out)) != len(out):
        raise SweepError(f"{_where(path, key)} repeats a value ({out})")
    return tuple(out)


def _method_grid(entry: dict, path: Path) -> list[str]:
    """The specs of a method table: ``{name = "lm", mu0 = [0.01, 1.0]}`` → ``lm:mu0=0.01``, ``lm:mu0=1.0``."""
    if not isinstance(entry.get("name"), str):
        raise SweepError(f"{_where(path, 'methods')}: a method table needs name = \"<method>\", got {entry!r}")
    settings = {k: v if isinstance(v, list) else [v] for k, v in entry.items() if k != "name"}
    keys = sorted(settings)
    specs = []
    for combination in itertools.product(*(settings[k] for k in keys)):
        pairs = ",".join(f"{k}={str(v).lower() if isinstance(v, bool) else v}" for k, v in zip(keys, combination))
        specs.append(f"{entry['name']}:{pairs}" if pairs else entry["name"])
    return specs


def _methods(values: list, path: Path) -> tuple[str, ...]:
    # deferred: the sweep report reads the keys without torch; planning loads data, harness
    from optimizers import parse_methods

    specs: list[str] = []
    for entry in values:
        if isinstance(entry, str):
            specs.append(entry)
        elif isinstance(entry, dict):
            specs += _method_grid(entry, path)
        else:
            raise SweepError(f"{_where(path, 'methods')} takes method lists and method tables, got {entry!r}")
    expanded = []
    for spec in specs:
        try:
            expanded += parse_methods(spec)
        except (ValueError, KeyError) as err:
            raise SweepError(f"{_where(path, 'methods')}: {err.args[0] if err.args else err}") from None
    if BEFORE in expanded:
        raise SweepError(f"{_where(path, 'methods')}: 'before' is the baseline every case has; do not list it")
    try:
        return tuple(parse_methods(",".join(expanded)))  # one check for repeats across the entries
    except ValueError as err:
        raise SweepError(f"{_where(path, 'methods')}: {err}") from None


def _stops(values: list, path: Path) -> tuple[dict, ...]:
    stops = []
    for entry in values:
        settings: dict[str, Any] | None = ({"rule": entry} if isinstance(entry, str)
                                           else dict(entry) if isinstance(entry, dict) else None)
        if settings is None or settings.get("rule") not in STOP_DEFAULTS:
            raise SweepError(f"{_where(path, 'stop')} takes rules out of {', '.join(STOP_DEFAULTS)} or tables "
                             f"{{rule = ..., <setting> = ...}}, got {entry!r}")
        rule = settings.pop("rule")
        unknown = sorted(set(settings) - set(STOP_DEFAULTS[rule]))
        if unknown:
            raise SweepError(f"{_where(path, 'stop')}: the {rule} rule has no setting {', '.join(unknown)} "
                             f"(it takes {', '.join(STOP_DEFAULTS[rule])})")
        full = {"rule": rule, **STOP_DEFAULTS[rule], **settings}
        for setting, value in settings.items():
            expected = (int, float) if isinstance(STOP_DEFAULTS[rule][setting], float) else int
            if isinstance(value, bool) or not isinstance(value, expected):
                raise SweepError(f"{_where(path, 'stop')}: the {rule} rule's {setting} takes "
                                 f"{type(STOP_DEFAULTS[rule][setting]).__name__} values, got {value!r}")
        try:
            stops.append(stop_rule(full).describe())
        except (ValueError, TypeError) as err:
            raise SweepError(f"{_where(path, 'stop')}: {err}") from None
    rules = [s["rule"] for s in stops]
    if len(set(rules)) != len(rules):
        raise SweepError(f"{_where(path, 'stop')} names a rule twice ({', '.join(rules)}); the records tell cells "
                         f"apart by the rule's name, so run a second setting of one rule as its own sweep")
    return tuple(stops)


def stop_rule(settings: dict):
    """The :class:`optimizers.StopRule` of a stop entry (``StopRule.describe()`` form)."""
    # deferred: the sweep report reads the keys without torch; planning loads data, harness
    from optimizers import StopRule

    return StopRule.from_description(settings)


def _scenario_source(name: str, robot, path: Path) -> DataSource:
    """The data source of a registered scenario (:mod:`bench.data.scenarios`), on the sweep's robot."""
    # deferred: the sweep report reads the keys without torch; planning loads data, harness
    from bench.data.scenarios import ScenarioError, lookup
    from kinematics import robot_from_spec

    scenario = lookup(name)
    if robot_from_spec(scenario.robot) != robot:
        raise SweepError(f"{_where(path, 'data')}: scenario {name!r} is on robot {scenario.robot}, the sweep on "
                         f"{robot.name}; run it in a sweep of its robot (robot = \"{scenario.robot}\")")
    if scenario.is_simulated:
        return DataSource(name, noise_mm=scenario.noise_mm, scenario=name)
    if scenario.is_synthetic:
        return DataSource(name, noise_mm=scenario.noise_mm, outlier_share=scenario.outlier_share,
                          outlier_mm=scenario.outlier_mm)
    # deferred: the sweep report reads the keys without torch; planning loads data, harness
    from bench.data.files import DataError

    try:
        file = scenario.checked_path()
        dataset = _file(str(file), robot, scenario.sheet)
    except (ScenarioError, DataError) as err:
        raise SweepError(f"{_where(path, 'data')}: {err}") from None
    return DataSource(name, str(file), dataset.sha256 or "", len(dataset), sheet=scenario.sheet)


def _data_source(entry: Any, base: Path, path: Path, robot) -> list[DataSource]:
    if not isinstance(entry, str):
        raise SweepError(f"{_where(path, 'data')} takes 'synthetic', scenario names or data file paths, got {entry!r}")
    if entry == SYNTHETIC:
        return [DataSource(SYNTHETIC)]
    # deferred: the sweep report reads the keys without torch; planning loads data, harness
    from bench.data.scenarios import scenarios

    if entry in scenarios():
        return [_scenario_source(entry, robot, path)]
    # deferred: the sweep report reads the keys without torch; planning loads data, harness
    from bench.data.files import DataError

    file = (base / entry).resolve()
    try:
        dataset = _file(str(file), robot, None)
    except (DataError, FileNotFoundError, ValueError) as err:
        raise SweepError(f"{_where(path, 'data')}: {err}") from None
    return [DataSource(dataset.name, str(file), dataset.sha256 or "", len(dataset))]


def load_sweep(path: str | Path) -> SweepSpec:
    """Reads and checks a sweep file; raises :class:`SweepError` naming the file and key of what is wrong."""
    path = Path(path)
    try:
        text = path.read_text()
        doc = tomllib.loads(text)
    except OSError as err:
        raise SweepError(f"{path}: cannot read the sweep file ({err.strerror or err})") from None
    except tomllib.TOMLDecodeError as err:
        raise SweepError(f"{path}: not valid TOML ({err})") from None
    unknown = sorted(set(doc) - KEYS)
    if unknown:
        raise SweepError(f"{path}: unknown key(s) {', '.join(unknown)}; a sweep file takes {', '.join(sorted(KEYS))}")
    base = path.parent
    robot, robot_path = _robot(doc, base, path)
    data = tuple(s for entry in _list(doc, "data", [SYNTHETIC], path) for s in _data_source(entry, base, path, robot))
    if len({s.name for s in data}) != len(data):
        raise SweepError(f"{_where(path, 'data')} names a data set twice, or two files of one name (the "
                         f"scenario labels of the records would mix them)")
    name = doc.get("name", path.stem)
    if not isinstance(name, str) or not PLAIN_NAME.fullmatch(name.strip()) or ".." in name:
        raise SweepError(f"{_where(path, 'name')} takes a plain folder name (a letter or digit, then letters, digits, "
                         f"'.', '_', '-' or spaces, no '..', at most 100 characters), got {name!r}")
    spec = SweepSpec(
        name=name.strip(), robot=robot.name, robot_path=robot_path, data=data,
        methods=_methods(_list(doc, "methods", ["paper"], path), path), seeds=_seeds(doc, path),
        cases=_count(doc, "cases", "a number of cases per seed", path),
        case_sizes=_typed(_list(doc, "case_size", [120], path), int, path, "case_size"),
        train_fractions=_typed(_list(doc, "train_fraction", [0.8], path), float, path, "train_fraction"),
        noise_levels=_typed(_list(doc, "noise_mm", [DEFAULT_NOISE_MM], path), float, path, "noise_mm",
                            positive=False),
        stops=_stops(_list(doc, "stop", ["paper"], path), path), models=_models(doc, path),
        repeats=_count(doc, "repeats", "a number of generator seeds per case", path), text=text)
    if min(spec.noise_levels) < 0:
        raise SweepError(f"{_where(path, 'noise_mm')} takes noise levels ≥ 0 mm, got {min(spec.noise_levels)}")
    check_protocols(spec, robot, path)
    try:
        plan_cells(spec, robot)  # refuses a grid that holds one cell twice
    except SweepError as err:
        raise SweepError(f"{path}: {err}") from None
    return spec


def _robot(doc: dict, base: Path, path: Path):
    """The sweep's robot and, for a file, its resolved path (``None`` for a preset)."""
    robot_spec = doc.get("robot", "irb120")
    if not isinstance(robot_spec, str):
        raise SweepError(f"{_where(path, 'robot')} takes a preset ({', '.join(sorted({*PRESETS, *URDF_PRESETS}))}), "
                         f"a DH table file or a URDF, got {robot_spec!r}")
    robot_path = None if is_preset(robot_spec) else str((base / robot_spec).resolve())
    try:
        return robot_from_spec(robot_path or robot_spec), robot_path
    except (OSError, ValueError, KeyError) as err:
        raise SweepError(f"{_where(path, 'robot')}: {err}") from None


def _seeds(doc: dict, path: Path) -> tuple[int, ...]:
    """``seeds``: a count n (seeds 0..n-1) or a list of seeds ≥ 0."""
    seeds_doc = doc.get("seeds", 10)
    if isinstance(seeds_doc, int) and not isinstance(seeds_doc, bool):
        if seeds_doc < 1:
            raise SweepError(f"{_where(path, 'seeds')} must be at least 1, got {seeds_doc}")
        return tuple(range(seeds_doc))
    seeds = _typed(_list(doc, "seeds", [], path), int, path, "seeds", positive=False)
    if min(seeds) < 0:
        raise SweepError(f"{_where(path, 'seeds')} takes seeds ≥ 0, got {min(seeds)}")
    return seeds


def _count(doc: dict, key: str, what: str, path: Path) -> int:
    """A whole number ≥ 1 under ``key`` (default 1), ``what`` it counts named in the error."""
    value = doc.get(key, 1)
    if not isinstance(value, int) or isinstance(value, bool) or value < 1:
        raise SweepError(f"{_where(path, key)} takes {what} ≥ 1, got {value!r}")
    return value


def _models(doc: dict, path: Path) -> tuple[str, ...]:
    """``model``: measurement models that :func:`kinematics.extensions.parse_model` reads."""
    models = _typed(_list(doc, "model", ["cable"], path), str, path, "model", positive=False)
    for model in models:
        try:
            parse_model(model)
        except (ValueError, KeyError, TypeError) as err:
            raise SweepError(f"{_where(path, 'model')}: {err.args[0] if err.args else err}") from None
    return models


def check_protocols(spec: SweepSpec, robot, path: Path) -> None:
    """Refuses a grid point that some data set or model cannot serve (too few rows, too few training
    rows for the parameters) before any cell runs."""
    # deferred: the sweep report reads the keys without torch; planning loads data, harness
    import torch

    # deferred: the sweep report reads the keys without torch; planning loads data, harness
    from bench.experiment.case_models import case_models
    from bench.experiment.protocol import Protocol

    for source in spec.data:
        dataset = cell_dataset(source, robot, spec.seeds[0], spec.noise_levels[0])
        everything = torch.arange(len(dataset))
        for model in source_models(source, spec):
            parameters = case_models(dataset, everything, everything[:1], model)[0].layout.size
            for size, fraction in itertools.product(spec.case_sizes, spec.train_fractions):
                try:
                    Protocol(cases=spec.cases, case_size=size, train_fraction=fraction, model=model).check(
                        len(dataset), parameters=parameters)
                except ValueError as err:
                    message = str(err).replace("--case-size", "case_size")
                    raise SweepError(f"{path}: case_size {size}, train_fraction {fraction} on {source.name} "
                                     f"({model}): {message}") from None


def source_models(source: DataSource, spec: SweepSpec) -> tuple[str, ...]:
    """The measurement models the cells of ``source`` run: a simulated scenario's own, else the sweep's axis."""
    if source.scenario is not None:
        # deferred: the sweep report reads the keys without torch; planning loads data, harness
        from bench.data.scenarios import lookup

        return (lookup(source.scenario).model,)
    return spec.models


def source_robot(source: DataSource, robot):
    """The kinematics the cells of ``source`` calibrate: a simulated scenario's own, else the sweep's robot."""
    if source.scenario is not None:
        # deferred: the sweep report reads the keys without torch; planning loads data, harness
        from bench.data.scenarios import lookup

        return lookup(source.scenario).kinematics()
    return robot


def content_id(parts: dict) -> str:
    """The sha256 of ``parts`` as canonical JSON (sorted keys; floats as ``repr``, which round-trips)."""
    return hashlib.sha256(json.dumps(parts, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def scenario_label(source: DataSource, noise_mm: float, model: str) -> str:
    label = f"{source.name} σ={noise_mm:g} mm" if source.name == SYNTHETIC else source.name
    return label if model == "cable" else f"{label} [{model}]"


MAX_PLANNED_CELLS = 1_000_000  # each planned cell is a hashed id and ~2 KB in memory: a larger grid is to be split


def _repeats(spec: SweepSpec) -> dict[str, int]:
    """Each method's repeats per case (``before`` and the deterministic methods 1)."""
    # deferred: the sweep report reads the keys without torch; planning loads data, harness
    from bench.experiment.protocol import Protocol, repeats_of

    return {method: repeats_of(method, Protocol(repeats=spec.repeats)) for method in (BEFORE, *spec.methods)}


def cell_count(spec: SweepSpec) -> int:
    """How many cells :func:`plan_cells` plans, counted from the axes without enumerating them."""
    per_case = sum(_repeats(spec).values())
    grid = len(spec.case_sizes) * len(spec.train_fractions) * len(spec.stops) * len(spec.seeds) * spec.cases
    noise = lambda s: len(spec.noise_levels) if s.is_synthetic and math.isnan(s.noise_mm) else 1  # noqa: E731
    return sum(noise(source) * len(source_models(source, spec)) for source in spec.data) * grid * per_case


def plan_cells(spec: SweepSpec, robot) -> list[CellTask]:
    """Every cell of the grid, in a fixed order (data, model, noise, case size, train fraction, stop rule,
    seed, case; ``before`` first, then the methods, each with its repeats). A grid of more than
    :data:`MAX_PLANNED_CELLS` is a :class:`SweepError` that gives its count, before any cell is planned."""
    count = cell_count(spec)
    if count > MAX_PLANNED_CELLS:
        raise SweepError(f"sweep {spec.name}: the grid has {count:,} cells, more than the {MAX_PLANNED_CELLS:,} a "
                         f"sweep plans; split it into sweeps of fewer seeds, case sizes, noise levels or methods")
    repeats = _repeats(spec)
    tasks = []
    for source, model in ((s, m) for s in spec.data for m in source_models(s, spec)):
        cell_robot = source_robot(source, robot)
        robot_id = cell_robot.describe()
        axis = spec.noise_levels if source.is_synthetic and math.isnan(source.noise_mm) else (source.noise_mm,)
        for noise in axis:
            for size, fraction, stop, seed, case in itertools.product(
                    spec.case_sizes, spec.train_fractions, spec.stops, spec.seeds, range(spec.cases)):
                data_id = _data_identity(source, seed, noise)
                for method in (BEFORE, *spec.methods):
                    for repeat in range(repeats[method]):
                        parts = {"format": CELL_FORMAT, "data": data_id, "robot": robot_id, "method": method,
                                 "protocol": {"case_size": size, "train_fraction": fraction, "stop": stop,
                                              "model": model, "params": "all", "seed": seed}, "case": case,
                                 **({"repeat": repeat} if repeat else {})}  # repeat 0: the id of a sweep without
                        key = CellKey(cell=content_id(parts), scenario=scenario_label(source, noise, model),
                                      data=source.name, data_sha256=source.sha256, noise_mm=noise,
                                      robot=cell_robot.name, model=model, method=method, case_size=size,
                                      train_fraction=fraction, stop_rule=stop["rule"], seed=seed, case=case,
                                      repeat=repeat)
                        tasks.append(CellTask(key, cell_robot, source, stop))
    ids = [t.key.cell for t in tasks]
    if len(set(ids)) != len(ids):
        twice = next(t.key for t in tasks if ids.count(t.key.cell) > 1)
        raise SweepError(f"the grid holds one cell twice ({twice.scenario}, {twice.method}, case size "
                         f"{twice.case_size}, seed {twice.seed}): two data entries or models give the same data; "
                         f"name each once")
    return tasks


def _data_identity(source: DataSource, seed: int, noise: float) -> dict:
    """What the cell id says of its data (a plain synthetic source's keys are those of the first format)."""
    # deferred: the sweep report reads the keys without torch; planning loads data, harness
    from bench.data.datasets import SYNTHETIC_ROWS

    if not source.is_synthetic:
        return {"file_sha256": source.sha256, **({"sheet": source.sheet} if source.sheet else {})}  # content only
    if source.scenario is not None:  # the simulator is the scenario's: its whole definition
        # deferred: the sweep report reads the keys without torch; planning loads data, harness
        from bench.data.scenarios import lookup

        return {"simulated": {**asdict(lookup(source.scenario)), "seed": seed, "rows": SYNTHETIC_ROWS}}
    identity = {"seed": seed, "noise_mm": noise, "rows": SYNTHETIC_ROWS}
    if source.outlier_share:
        identity.update(outlier_share=source.outlier_share, outlier_mm=source.outlier_mm)
    return {"synthetic": identity}


@lru_cache(maxsize=64)
def _synthetic(seed: int, noise_mm: float, robot, outlier_share: float, outlier_mm: float):
    # deferred: the sweep report reads the keys without torch; planning loads data, harness
    from bench.data.datasets import synthetic_dataset

    return synthetic_dataset(seed=seed, noise_mm=noise_mm, robot=robot, outlier_share=outlier_share,
                             outlier_mm=outlier_mm)


@lru_cache(maxsize=16)
def _simulated(scenario: str, seed: int):
    # deferred: the sweep report reads the keys without torch; planning loads data, harness
    from bench.data.scenarios import lookup

    return lookup(scenario).dataset(seed=seed)


@lru_cache(maxsize=8)
def _file(path: str, robot, sheet: str | None):
    # deferred: the sweep report reads the keys without torch; planning loads data, harness
    from bench.data.datasets import load_dataset

    return load_dataset(path, robot=robot, sheet=sheet)


def cell_dataset(source: DataSource, robot, seed: int, noise_mm: float):
    """The data set of a cell (cached per process): the synthetic instance of ``seed`` with ``noise_mm``, or
    the file, checked against the checksum the sweep was planned with."""
    if source.scenario is not None:
        return _simulated(source.scenario, seed)
    if source.is_synthetic:
        return _synthetic(seed, noise_mm, robot, source.outlier_share, source.outlier_mm)
    assert source.path is not None
    dataset = _file(source.path, robot, source.sheet)
    if source.sha256 and dataset.sha256 != source.sha256:
        raise ValueError(f"{source.path} changed since the sweep was planned (sha256 {dataset.sha256}, "
                         f"planned {source.sha256})")
    return dataset


def counts_by(tasks: Iterable[CellTask], column: str) -> dict:
    """How many cells have each value of a key column (for ``--dry-run``)."""
    out: dict = {}
    for task in tasks:
        value = getattr(task.key, column)
        out[value] = out.get(value, 0) + 1
    return out
