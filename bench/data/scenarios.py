"""Scenarios: named benchmark problems (robot, parameterisation, measurement model, data source, protocol).

A :class:`Scenario` is what a method is benchmarked on: a robot (``irb120`` or a DH table file),
the kinematic parameterisation, the measurement model (:mod:`bench.experiment.case_models`), a data source (a
real file, named relative to the data root and checked against its sha256, or the seeded
synthetic simulator with its truth, noise level and share of outliers) and the protocol's
defaults (cases, case size, train fraction). "Scenario", not "problem": an
:class:`optimizers.Problem` is the optimisation problem one case hands a method.

Every command takes ``--scenario NAME`` (``--data``/``--robot`` stay, as an ad-hoc scenario);
``calbench scenarios`` lists the registered ones; ``calbench table --scenario all`` (or a comma
list) runs the suite (:mod:`bench.sweeps.suite`). Plug-ins add scenarios with :func:`register_scenario`
in a module exposed through the entry-point group ``calbench.scenarios``.

Real files live outside the repository: under ``$CALBENCH_DATA`` if set, else the first of
``../shared/data`` (from the working directory) and ``shared/data`` beside the checkout that
exists. A scenario whose file is missing is listed as unavailable, with where it was looked for.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from importlib.metadata import entry_points
from pathlib import Path

from bench.data.datasets import Simulator, load_dataset, synthetic_dataset
from bench.storage.run_folder import sha256
from kinematics import DHTable, robot_from_spec
from kinematics.chain import parameterise

ENTRY_POINT_GROUP = "calbench.scenarios"
DATA_ROOT_VARIABLE = "CALBENCH_DATA"
SYNTHETIC = "synthetic"
ALL = "all"


ROBUST_SCALE_NOISES = 3.0
"""The scale of a scenario's robust companion fit in units of its inlier noise (:attr:`Scenario.robust_loss`)."""


class ScenarioError(ValueError):
    """An unknown scenario, or one whose data cannot be had, with what to do about it."""


@dataclass(frozen=True)
class Scenario:
    """One benchmark problem. ``data``: ``"synthetic"`` or a file path relative to the data root;
    ``sha256``: the file's checksum (a different file is refused); ``noise_mm``, ``outlier_share``
    and ``outlier_mm``: the synthetic simulator's cable noise and gross errors (a share of rows
    offset by ``±outlier_mm``); ``cases``, ``case_size`` and ``train_fraction``: the protocol's
    defaults for this scenario (flags override them)."""

    name: str
    summary: str
    data: str = SYNTHETIC
    robot: str = "irb120"
    model: str = "cable"
    parameterisation: str = "dh"  # standard DH (paper eq. 2), the one the kinematics implement today
    sheet: str | None = None
    sha256: str | None = None
    noise_mm: float = 0.05
    outlier_share: float = 0.0
    outlier_mm: float = 5.0
    cases: int = 10
    case_size: int = 120
    train_fraction: float = 0.8
    truth_parameterisation: str | None = None
    joint_ranges_deg: tuple[tuple[float, float], ...] = ()
    anchor_mm: tuple[float, float, float] = (242.8, -454.5, 9.1)
    base_frame: bool = False
    tool_point_mm: tuple[float, float, float] | None = None
    true_frame: tuple[tuple[str, float], ...] = ()

    @property
    def is_synthetic(self) -> bool:
        return self.data == SYNTHETIC

    @property
    def robust_loss(self) -> tuple[str, float] | None:
        """The loss and scale (mm) of the robust companion fit of a scenario with gross errors (``outlier_share >
        0``; ``calbench table`` reports both losses), ``None`` for the others: ``soft_l1`` with the scale
        :data:`ROBUST_SCALE_NOISES` times the inlier noise ``noise_mm``. A rule set beforehand, not a value tuned on
        the cases: ``3σ`` bounds all but 0.3 % of Gaussian inliers, which then cost about ``r²``, while a gross
        error of 5–10 mm (30–70 ``σ``) costs about ``2·s·|r|``."""
        if self.outlier_share <= 0:
            return None
        return "soft_l1", round(ROBUST_SCALE_NOISES * self.noise_mm, 12)

    @property
    def is_simulated(self) -> bool:
        """Synthetic data of another arm, sensor or truth than the IRB 120 cable default's
        (:class:`bench.data.datasets.Simulator`)."""
        return self.is_synthetic and (self.robot != "irb120" or self.model != "cable" or self.parameterisation != "dh"
                                      or self.truth_parameterisation is not None or self.base_frame
                                      or self.tool_point_mm is not None)

    def kinematics(self, parameterisation: str | None = None):
        """The robot as calibrated (``parameterisation``: the scenario's own, or the truth's): a
        :class:`kinematics.DHTable` for plain standard DH, else a :class:`kinematics.chain.Chain` with the
        base frame and tool point groups where the scenario has them."""

        robot = robot_from_spec(self.robot)
        if not isinstance(robot, DHTable):
            return robot  # a URDF chain: its joint origins are the parameterisation
        return parameterise(robot, parameterisation or self.parameterisation, self.base_frame, self.tool_point_mm)

    def path(self) -> Path | None:
        """The data file (``None`` for synthetic data); raises :class:`ScenarioError` when it is not found."""
        if self.is_synthetic:
            return None
        for root in data_roots():
            candidate = root / self.data
            if candidate.is_file():
                return candidate
        looked = ", ".join(str(r / self.data) for r in data_roots())
        raise ScenarioError(f"scenario {self.name!r}: its data file {self.data} is not at {looked}; set "
                            f"{DATA_ROOT_VARIABLE} to the folder that holds it")

    def available(self) -> bool:
        try:
            self.path()
        except ScenarioError:
            return False
        return True

    def dataset(self, seed: int = 0):
        """The scenario's :class:`bench.data.datasets.Dataset` (synthetic: the instance of ``seed``)."""

        robot = robot_from_spec(self.robot)
        if self.is_simulated:

            truth = None if self.truth_parameterisation is None else self.kinematics(self.truth_parameterisation)
            simulator = Simulator(truth_robot=truth, measurement=self.model, ranges_deg=self.joint_ranges_deg,
                                  anchor=self.anchor_mm, frame=self.true_frame)
            return synthetic_dataset(seed=seed, noise_mm=self.noise_mm, robot=self.kinematics(), name=self.name,
                                     simulator=simulator)
        if self.is_synthetic:
            return synthetic_dataset(seed=seed, noise_mm=self.noise_mm, robot=robot, outlier_share=self.outlier_share,
                                     outlier_mm=self.outlier_mm, name=self.name)
        return load_dataset(str(self.checked_path()), robot=robot, sheet=self.sheet)

    def checked_path(self) -> Path:
        """The data file, if it is the one the scenario names (its sha256), before anything reads it; a
        :class:`ScenarioError` otherwise (also for synthetic data, which has no file)."""

        path = self.path()
        if path is None:
            raise ScenarioError(f"scenario {self.name!r} is synthetic: it has no data file")
        if self.sha256 is not None:
            digest = sha256(path)
            if digest != self.sha256:
                raise ScenarioError(f"scenario {self.name!r}: {path} is not the file the scenario names (sha256 "
                                    f"{digest}, expected {self.sha256}); use --data {path} for an ad-hoc run")
        return path

    def line(self) -> str:
        """One line for ``calbench scenarios``."""
        return f"{self.summary} [{self.robot}, {self.parameterisation}, {self.model}]"


def data_roots() -> list[Path]:
    """Where scenario files are looked for, in order (module docstring)."""
    setting = os.environ.get(DATA_ROOT_VARIABLE)
    if setting:
        return [Path(setting)]
    roots = [Path.cwd().parent / "shared" / "data", Path(__file__).resolve().parents[3] / "shared" / "data"]
    return list(dict.fromkeys(root.resolve() for root in roots))


WIDE_IRB120_RANGES_DEG = ((-120, 120), (-60, 90), (-90, 50), (-150, 150), (-110, 110), (-180, 180))
"""Joint ranges of the tracker scenario: most of the IRB 120's workspace (a tracker sees it all)."""
TRACKER_REFLECTOR_MM = (30.0, 0.0, 80.0)
"""The reflector's nominal place in the flange frame: off the axis of joint 6, so that joint moves it."""
TRACKER_FRAME = (("base_x", 1500.0), ("base_y", -800.0), ("base_z", -350.0), ("base_rz", 0.6109),
                 ("base_ry", 0.0087), ("base_rx", -0.014))
"""Where the simulated tracker stands in the robot's base frame: 1.7 m away, turned 35° (a 0.5° and 0.8° tilt)."""
UR5_RANGES_DEG = ((-90, 90), (-150, -30), (30, 150), (-150, -30), (-90, 90), (-180, 180))
UR5_PORT_MM = (400.0, -600.0, 0.0)
ARM7_RANGES_DEG = ((-120, 120), (-90, 90), (-120, 120), (-100, 100), (-120, 120), (-100, 100), (-170, 170))
ARM7_PORT_MM = (600.0, -500.0, 100.0)

_SCENARIOS: dict[str, Scenario] = {}
_loaded = False


def register_scenario(scenario: Scenario) -> Scenario:
    """Adds ``scenario`` to the registry (a different scenario under a taken name raises)."""
    known = _SCENARIOS.get(scenario.name)
    if known is not None and known != scenario:
        raise ValueError(f"a different scenario named {scenario.name!r} is registered already")
    if scenario.name == ALL or "," in scenario.name:
        raise ValueError(f"a scenario cannot be named {scenario.name!r} ('all' and commas select scenarios)")
    _SCENARIOS[scenario.name] = scenario
    return scenario


def scenarios() -> dict[str, Scenario]:
    """Name → scenario: the built-ins, then those of the entry points, in registration order."""
    global _loaded
    if not _loaded:
        _loaded = True
        for ep in entry_points(group=ENTRY_POINT_GROUP):
            ep.load()
    return dict(_SCENARIOS)


def lookup(name: str) -> Scenario:
    known = scenarios()
    if name not in known:
        raise ScenarioError(f"unknown scenario {name!r}; 'calbench scenarios' lists them ({', '.join(known)})")
    return known[name]


def select(text: str) -> list[Scenario]:
    """``"all"`` (every available scenario) or a comma list of names."""
    if text.strip() == ALL:
        return [s for s in scenarios().values() if s.available()]
    names = [n.strip() for n in text.split(",") if n.strip()]
    if not names:
        raise ScenarioError("--scenario names no scenario; give a name, a comma list or 'all'")
    if len(set(names)) != len(names):
        raise ScenarioError(f"--scenario names a scenario twice ({text})")
    return [lookup(n) for n in names]


BUILT_INS = (
    Scenario("robotcali-new", "RobotCali-new: the paper's IRB 120 cable data, 1042 rows, 51 sessions",
             data="robotcali/RobotCali-new.xlsx",
             sha256="724dbbeb90f6469dc1ce9273618df3326a0791aa8a118c79c3c8e59dcf83d7aa"),
    Scenario("robotcali-130", "RobotCali.xlsx: an IRB 120 cable data set of 130 rows in two sheets",
             data="robotcali/RobotCali.xlsx",
             sha256="664bea5d29a2f44a6120bb9c28ed9e10008171214fa45eadc99f02c8f304939a"),
    Scenario("synthetic-low", "synthetic IRB 120 with a known truth, cable noise 0.01 mm", noise_mm=0.01),
    Scenario("synthetic", "synthetic IRB 120 with a known truth, cable noise 0.05 mm (the embedded default)"),
    Scenario("synthetic-high", "synthetic IRB 120 with a known truth, cable noise 0.2 mm", noise_mm=0.2),
    Scenario("synthetic-outliers", "synthetic IRB 120, noise 0.05 mm, 2 % of rows off by ±5–10 mm (gross errors)",
             outlier_share=0.02),
    Scenario("irb120-tracker", "synthetic IRB 120 measured by a laser tracker: xyz of a reflector, noise 0.02 mm "
             "per axis; the tracker's frame and the reflector are identified", model="position", noise_mm=0.02,
             base_frame=True, tool_point_mm=TRACKER_REFLECTOR_MM, joint_ranges_deg=WIDE_IRB120_RANGES_DEG,
             true_frame=TRACKER_FRAME),
    Scenario("irb120-pose", "synthetic IRB 120 measured by a 6-DoF tracker probe: the reflector's xyz (0.02 mm) and "
             "the tool frame's orientation (0.01°) per axis; the tracker's frame and the reflector are identified",
             model="pose", noise_mm=0.02, base_frame=True, tool_point_mm=TRACKER_REFLECTOR_MM,
             joint_ranges_deg=WIDE_IRB120_RANGES_DEG, true_frame=TRACKER_FRAME),
    Scenario("ur5-hayati", "synthetic UR5 (axes 2-3-4 parallel), cable noise 0.05 mm, truth and calibration "
             "in Hayati's parameterisation", robot="ur5", parameterisation="hayati", truth_parameterisation="hayati",
             joint_ranges_deg=UR5_RANGES_DEG, anchor_mm=UR5_PORT_MM),
    Scenario("ur5-dh", "the same UR5 data calibrated in standard DH, which cannot tilt a parallel pair "
             "within its bounds", robot="ur5", parameterisation="dh", truth_parameterisation="hayati",
             joint_ranges_deg=UR5_RANGES_DEG, anchor_mm=UR5_PORT_MM),
    Scenario("arm7-urdf", "synthetic 7-joint arm read from a URDF (joint origins as parameters), cable noise "
             "0.05 mm", robot="arm7", parameterisation="urdf", joint_ranges_deg=ARM7_RANGES_DEG,
             anchor_mm=ARM7_PORT_MM),
)
"""The scenarios calbench ships (plug-ins add theirs through the entry points)."""
for _scenario in BUILT_INS:
    register_scenario(_scenario)
