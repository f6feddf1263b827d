"""The experiment's protocol (paper, "Experimental verifications"; DESIGN.md): its settings (:class:`Protocol`),
its cases (:func:`make_cases`: a seeded draw of ``case_size`` rows, the first 80 % training), the generator seed of
every method on a case (:func:`case_seed`) and the repeats of a stochastic method (:func:`repeats_of`)."""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass, field

import torch

from bench.experiment.parameters import ParameterSelection
from bench.records import BEFORE
from kinematics.extensions import BASE_MODEL, parse_model
from optimizers import StopRule, make
from optimizers.robust import RobustLoss

RANDOM_SPLIT = "random"
SESSION_SPLIT = "sessions"
SPLITS = (RANDOM_SPLIT, SESSION_SPLIT)
"""How a case's rows are drawn (``--split``). ``random``: the paper's ``case_size`` rows drawn uniformly, the first
80 % train. ``sessions``: leave sessions out, so that no validation row shares a measurement session (and its
fitted offset, its wrist angles) with a training row: the validation rows measure accuracy in a session the fit has
not seen, not interpolation inside known ones (:func:`make_cases`)."""


@dataclass(frozen=True)
class Protocol:
    """The experiment's settings (paper defaults)."""

    cases: int = 10
    case_size: int = 120
    train_fraction: float = 0.8
    seed: int = 0
    stop: StopRule = field(default_factory=StopRule)
    rankings: tuple[StopRule, ...] = ()  # further stop rules every method also runs under (rankings only)
    params: ParameterSelection = field(default_factory=ParameterSelection)  # which parameters are estimated
    model: str = BASE_MODEL  # the measurement model: "cable" or "cable+<extension>[+...]" (experiment.case_models)
    repeats: int = 1  # generator seeds per case for every stochastic method (--repeats); the others run once
    split: str = RANDOM_SPLIT  # how a case's rows are drawn (SPLITS): rows at random, or whole sessions held out
    method_seed: int | None = None  # the methods' generators' seed (--method-seed); None: ``seed``, as before
    box_scale: float = 1.0  # the default box (±5 mm, ±8°, port ±5 mm) scaled around the start (--box-scale)
    box_study: bool = False  # the before cells solve the box study too (table; --no-box-study)
    loss: str = "linear"  # the fit's loss (--loss; optimizers.robust): validation and truth stay on plain residuals
    loss_scale: float = 1.0  # its scale s, mm (--loss-scale): residuals well inside s cost r², beyond it less
    device: str = "cpu"  # where the methods run (--device; setup_case): the records are computed on the CPU

    def __post_init__(self) -> None:
        parse_model(self.model)
        RobustLoss(self.loss, self.loss_scale)  # one-line errors naming --loss and --loss-scale
        if self.repeats < 1:
            raise ValueError(f"--repeats must be at least 1, got {self.repeats}")
        if not (math.isfinite(self.box_scale) and self.box_scale > 0):
            raise ValueError(f"--box-scale must be a positive finite number, got {self.box_scale}")
        if self.split not in SPLITS:
            raise ValueError(f"--split must be one of {', '.join(SPLITS)}, got {self.split!r}")
        kinds = [rule.rule for rule in self.stops]
        if len(set(kinds)) != len(kinds):
            raise ValueError(f"each stop rule may appear once, got {', '.join(kinds)}")

    @property
    def stops(self) -> tuple[StopRule, ...]:
        """The stop rules of the run: the primary one (Tables 5–7) first."""
        return (self.stop, *self.rankings)

    @property
    def n_train(self) -> int:
        return round(self.train_fraction * self.case_size)

    def check(self, rows: int, parameters: int | None = None, residuals_per_row: int = 1) -> None:
        """Refuses a protocol that ``rows`` data rows cannot serve, or whose training share is too small to identify
        ``parameters`` free parameters: a case needs more training residuals than parameters, and each data row gives
        ``residuals_per_row`` (1 for a cable length, 3 for a tracker's x, y, z, 6 with an orientation)."""
        if self.cases < 1:
            raise ValueError(f"--cases must be at least 1, got {self.cases}")
        if not math.isfinite(self.train_fraction) or not 0 < self.n_train < self.case_size:
            raise ValueError(f"a case of {self.case_size} samples (--case-size) with train fraction "
                             f"{self.train_fraction} (--train-fraction) leaves no training or no validation samples")
        if rows < self.case_size:
            raise ValueError(f"the data set has {rows} samples; a case needs {self.case_size} "
                             f"(set --case-size to at most {rows})")
        if parameters is not None and self.n_train * residuals_per_row <= parameters:
            per_row = residuals_per_row
            given = f"{self.n_train} rows" + (f" ({self.n_train * per_row} residuals)" if per_row > 1 else "")
            least = math.ceil((math.floor(parameters / per_row) + 1) / self.train_fraction)
            raise ValueError(f"a case of {self.case_size} samples trains on {given}, too few for {parameters} free "
                             f"parameters (a case needs more training residuals than parameters: --case-size at "
                             f"least {least})")

    def describe(self) -> dict:
        """The protocol as plain data (the run manifest; a resumed run must match it)."""
        return {"cases": self.cases, "case_size": self.case_size, "train_fraction": self.train_fraction,
                "seed": self.seed, "stop": self.stop.describe(),
                "rankings": [rule.describe() for rule in self.rankings], "params": self.params.describe(),
                "model": self.model, **({"repeats": self.repeats} if self.repeats > 1 else {}),
                **({"split": self.split} if self.split != RANDOM_SPLIT else {}),
                **({"method_seed": self.method_seed} if self.method_seed is not None else {}),
                **({"box_scale": self.box_scale} if self.box_scale != 1.0 else {}),
                **({"box_study": True} if self.box_study else {}),
                **({} if self.robust.is_linear else self.robust.describe()),
                **({"device": self.device} if self.device != "cpu" else {})}

    @property
    def robust(self) -> RobustLoss:
        """The fit's loss (:mod:`optimizers.robust`): each case's problem minimises it (:func:`setup_case`)."""
        return RobustLoss(self.loss, self.loss_scale)

    @property
    def generator_seed(self) -> int:
        """What seeds the methods' generators (:func:`case_seed`): ``method_seed`` when given, else ``seed``."""
        return self.seed if self.method_seed is None else self.method_seed


@dataclass(frozen=True)
class Case:
    index: int
    train: torch.Tensor  # (n_train,) row indices
    validation: torch.Tensor  # (n_val,) row indices


def make_cases(rows: int, protocol: Protocol, sessions: tuple[str, ...] = ()) -> list[Case]:
    """Ten (``protocol.cases``) seeded draws of ``case_size`` rows without replacement.

    ``split = "random"``: the rows at random, the first ``n_train`` training. ``split = "sessions"`` (``sessions``:
    each row's session, :attr:`bench.data.datasets.Dataset.groups`): the sessions in a seeded order; the first
    ones, until they hold ``case_size − n_train`` rows, validate, and the case's validation rows are drawn from them;
    its training rows are drawn from the other sessions' rows. No session then holds rows of both kinds. Raises
    ``ValueError`` when there are no sessions, or when the sessions left after the validation ones hold fewer rows
    than a case trains on."""
    protocol.check(rows)
    generator = torch.Generator().manual_seed(protocol.seed)
    if protocol.split == SESSION_SPLIT:
        return _session_cases(rows, protocol, sessions, generator)
    cases = []
    for k in range(protocol.cases):
        draw = torch.randperm(rows, generator=generator, device="cpu")[: protocol.case_size]
        cases.append(Case(k, draw[: protocol.n_train], draw[protocol.n_train :]))
    return cases


def _session_cases(rows: int, protocol: Protocol, sessions: tuple[str, ...],
                   generator: torch.Generator) -> list[Case]:
    """:func:`make_cases` with whole sessions held out."""
    if len(sessions) != rows or len(set(sessions)) < 2:
        raise ValueError("--split sessions needs the data's measurement sessions (a 'session' or 'group' column, or "
                         "runs of rows with the wrist held still), at least two; these data have "
                         f"{len(set(sessions)) if len(sessions) == rows else 'no'} session(s)")
    names = sorted(set(sessions))
    members: dict[str, list[int]] = {name: [] for name in names}
    for row, name in enumerate(sessions):
        members[name].append(row)
    n_val = protocol.case_size - protocol.n_train
    cases = []
    for k in range(protocol.cases):
        order = [names[i] for i in torch.randperm(len(names), generator=generator).tolist()]
        held: list[str] = []
        count = 0
        while count < n_val and len(held) < len(order):
            held.append(order[len(held)])
            count += len(members[held[-1]])
        validation_rows = torch.tensor([row for name in held for row in members[name]])
        training_rows = torch.tensor([row for name in order[len(held):] for row in members[name]], dtype=torch.long)
        if len(training_rows) < protocol.n_train:
            raise ValueError(f"case {k}: after holding out {len(held)} session(s) for {n_val} validation rows, the "
                             f"other sessions hold {len(training_rows)} rows, fewer than the {protocol.n_train} a "
                             f"case trains on (lower --case-size)")
        validation = validation_rows[torch.randperm(len(validation_rows), generator=generator)[:n_val]]
        train = training_rows[torch.randperm(len(training_rows), generator=generator)[: protocol.n_train]]
        cases.append(Case(k, train, validation))
    return cases


def case_seed(protocol: Protocol, case: Case, repeat: int = 0) -> int:
    """The seed of the generator of every method on ``case`` (common random numbers: the same for each method),
    for its ``repeat``-th run (``--repeats``). Repeat 0 is the seed of a run without repeats; the others are
    drawn from a hash of the protocol's seed, the case and the repeat, so that no two runs share a stream. The seed
    is the protocol's :attr:`~Protocol.generator_seed`: ``--method-seed`` changes the methods' draws and leaves the
    cases (drawn by ``--seed``) as they are."""
    seed = protocol.generator_seed
    if repeat == 0:
        return seed * 1_000_003 + case.index
    digest = hashlib.sha256(f"calbench repeat {seed} {case.index} {repeat}".encode()).digest()
    return int.from_bytes(digest[:8], "little") >> 1  # below 2**63: any torch.Generator seed


def repeats_of(spec: str, protocol: Protocol) -> int:
    """How many runs of ``spec`` each case gets: ``protocol.repeats`` for a method that draws random numbers
    (the capability ``"stochastic"``), else 1 (a deterministic method gives the same run for every seed)."""
    if protocol.repeats == 1 or spec.strip() == BEFORE:
        return 1
    try:
        return protocol.repeats if "stochastic" in getattr(make(spec), "capabilities", ()) else 1
    except (ValueError, KeyError, TypeError):  # a spec that does not build: its one cell is recorded as failed
        return 1
