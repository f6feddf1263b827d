"""Which parameters the methods estimate: ``--params``, ``--fix`` and ``--free``.

* ``--params all`` (default): every parameter of the layout (27 for the IRB 120 cable model).
* ``--params base``: the base parameters of the case (:mod:`kinematics.identifiability`): QR with
  column pivoting of the training Jacobian at the case's start (nominal DH, pre-fitted port),
  the dependent and the unidentifiable parameters fixed at their start values. The set is
  computed per case from its training rows only, so it uses nothing a method could not see;
  on the IRB 120 cable problem it keeps 20 of 27.
* ``--fix a,b`` holds the named parameters at their start values; ``--free a,b`` estimates only
  the named ones. Either combines with ``--params base`` (the base set of the columns left free).

Every method sees the reduced :class:`optimizers.Problem` (:meth:`~optimizers.Problem.masked`), so
no method changes; results are mapped back to the full vector (:meth:`ParameterMask.embed`), and
params.csv names what was fixed in each row.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # the module imports without torch: reports describe a selection
    import torch

    from optimizers import ParameterMask

ALL, BASE = "all", "base"
PARAMETER_SETS = (ALL, BASE)


@dataclass(frozen=True)
class ParameterSelection:
    """``params``: ``"all"`` or ``"base"``; ``fix`` / ``free``: parameter names (at most one of them)."""

    params: str = ALL
    fix: tuple[str, ...] = ()
    free: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if self.params not in PARAMETER_SETS:
            raise ValueError(f"--params must be one of {', '.join(PARAMETER_SETS)}, got {self.params!r}")
        if self.fix and self.free:
            raise ValueError("--fix and --free exclude each other: name the parameters to fix, or those to estimate")

    @classmethod
    def parse(cls, params: str = ALL, fix: str = "", free: str = "") -> ParameterSelection:
        """From the flags' comma lists."""
        split = lambda text: tuple(n.strip() for n in (text or "").split(",") if n.strip())  # noqa: E731
        return cls(params, split(fix), split(free))

    @classmethod
    def from_description(cls, doc: dict) -> ParameterSelection:
        """Inverse of :meth:`describe` (``{}``, as in an older env.json: every parameter)."""
        return cls(doc.get("params", ALL), tuple(doc.get("fix", ())), tuple(doc.get("free", ())))

    @property
    def is_all(self) -> bool:
        return self.params == ALL and not self.fix and not self.free

    def check(self, names: tuple[str, ...]) -> None:
        """Refuses names that are not parameters of the layout, repeated names, or fixing everything."""
        for flag, listed in (("--fix", self.fix), ("--free", self.free)):
            unknown = [n for n in listed if n not in names]
            if unknown:
                raise ValueError(f"{flag}: no parameter named {', '.join(unknown)}; the parameters are "
                                 f"{', '.join(names)}")
            if len(set(listed)) != len(listed):
                raise ValueError(f"{flag} names a parameter twice: {', '.join(listed)}")
        if self.fix and set(self.fix) >= set(names):
            raise ValueError("--fix fixes every parameter: nothing is left to estimate")

    def user_free(self, names: tuple[str, ...]) -> list[bool]:
        """The parameters ``--fix``/``--free`` leave free (before ``--params base``). Names are checked
        once for the whole data set (:meth:`check`); a per-session parameter that a case lacks is
        simply not there to fix."""
        if self.free:
            return [n in self.free for n in names]
        return [n not in self.fix for n in names]

    def mask(self, model, x0: torch.Tensor) -> ParameterMask:
        """The mask of this selection for ``model`` (a measurement model) starting at ``x0: (p,)``."""
        # deferred: the reports read the parameter selection without torch; the mask loads the identifiability analysis
        from kinematics.identifiability import model_identifiability
        from optimizers import ParameterMask

        names = model.layout.names
        free = self.user_free(names)
        if self.params == BASE:
            columns = [i for i, f in enumerate(free) if f]
            ident = model_identifiability(model, x0, free=tuple(free))
            free = [False] * len(names)
            for i in ident.base:
                free[columns[i]] = True
        return ParameterMask(tuple(free), x0)

    def describe(self) -> dict:
        """Plain data (the protocol, the manifest)."""
        return {"params": self.params, "fix": list(self.fix), "free": list(self.free)}

    def sentence(self) -> str:
        """The selection in words (reports)."""
        if self.is_all:
            return "every parameter estimated"
        parts = ["the base parameters of each case (QR with column pivoting of its training Jacobian at the start)"
                 if self.params == BASE else "the parameters"]
        if self.fix:
            parts.append(f"with {', '.join(self.fix)} fixed at their start values")
        if self.free:
            parts.append(f"among {', '.join(self.free)} only")
        return " ".join(parts) + " estimated; the others held at their start values"


def fixed_names(names: tuple[str, ...], mask: ParameterMask) -> str:
    """The fixed parameters of ``mask``, space-separated (params.csv's ``fixed`` column)."""
    return " ".join(n for n, f in zip(names, mask.free) if not f)
