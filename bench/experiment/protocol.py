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

    def __post_init__(self) -> None:
        parse_model(self.model)
        if self.repeats < 1:
            raise ValueError(f"--repeats must be at least 1, got {self.repeats}")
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

    def check(self, rows: int, parameters: int | None = None) -> None:
        """Refuses a protocol that ``rows`` data rows cannot serve, or whose training share is
        too small to identify ``parameters`` free parameters (a case needs more training rows)."""
        if self.cases < 1:
            raise ValueError(f"--cases must be at least 1, got {self.cases}")
        if not math.isfinite(self.train_fraction) or not 0 < self.n_train < self.case_size:
            raise ValueError(f"a case of {self.case_size} samples with train fraction {self.train_fraction} "
                             f"leaves no training or no validation samples")
        if rows < self.case_size:
            raise ValueError(f"the data set has {rows} samples; a case needs {self.case_size} "
                             f"(set --case-size to at most {rows})")
        if parameters is not None and self.n_train <= parameters:
            raise ValueError(f"a case of {self.case_size} samples trains on {self.n_train} rows, too few for "
                             f"{parameters} free parameters (a case needs more training rows than parameters: "
                             f"--case-size at least {math.ceil((parameters + 1) / self.train_fraction)})")

    def describe(self) -> dict:
        """The protocol as plain data (the run manifest; a resumed run must match it)."""
        return {"cases": self.cases, "case_size": self.case_size, "train_fraction": self.train_fraction,
                "seed": self.seed, "stop": self.stop.describe(),
                "rankings": [rule.describe() for rule in self.rankings], "params": self.params.describe(),
                "model": self.model, **({"repeats": self.repeats} if self.repeats > 1 else {})}


@dataclass(frozen=True)
class Case:
    index: int
    train: torch.Tensor  # (n_train,) row indices
    validation: torch.Tensor  # (n_val,) row indices


def make_cases(rows: int, protocol: Protocol) -> list[Case]:
    """Ten (``protocol.cases``) seeded draws of ``case_size`` rows without replacement."""
    protocol.check(rows)
    generator = torch.Generator().manual_seed(protocol.seed)
    cases = []
    for k in range(protocol.cases):
        draw = torch.randperm(rows, generator=generator)[: protocol.case_size]
        cases.append(Case(k, draw[: protocol.n_train], draw[protocol.n_train :]))
    return cases


def case_seed(protocol: Protocol, case: Case, repeat: int = 0) -> int:
    """The seed of the generator of every method on ``case`` (common random numbers: the same for each method),
    for its ``repeat``-th run (``--repeats``). Repeat 0 is the seed of a run without repeats; the others are
    drawn from a hash of the protocol's seed, the case and the repeat, so that no two runs share a stream."""
    if repeat == 0:
        return protocol.seed * 1_000_003 + case.index
    digest = hashlib.sha256(f"calbench repeat {protocol.seed} {case.index} {repeat}".encode()).digest()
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
