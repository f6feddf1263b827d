"""The registry of identification methods.

``@register("name")`` on a frozen dataclass makes it a method; a name clash raises.
Third parties add methods without touching this repository through the entry-point
group ``calbench.optimizers``: each entry point names a module or a class, loading
it registers the method. Specs (``"pso:swarm_size=50"``, ``"lm>bipso"``), which build
configured optimizers from these names, are :mod:`optimizers.spec`'s business.
"""

from __future__ import annotations

import importlib
import pkgutil
import warnings
from importlib.metadata import entry_points
from typing import Any, TypeVar

ENTRY_POINT_GROUP = "calbench.optimizers"

_REGISTRY: dict[str, type] = {}
_loaded = False
Method = TypeVar("Method", bound=type)


def register(name: str, paper_id: str | None = None, capabilities: frozenset[str] | set[str] = frozenset()):
    """Class decorator: registers a frozen dataclass of hyper-parameters under ``name``.

    Args:
        name: the method's name in specs (``calbench run --methods NAME:setting=value``).
        paper_id: the paper's id (``"M2"``) of a method of the paper, else ``None``.
        capabilities: what the method declares (``"stochastic"``, ``"anytime"``, ``"batched"``, ...): the conformance
            kit and the runners read them, never the name.

    Returns: the decorator, which returns the class unchanged but for ``name``, ``paper_id`` and ``capabilities``.

    >>> from dataclasses import dataclass
    >>> from optimizers import make, register
    >>> @register("doctest-start", capabilities={"anytime"})
    ... @dataclass(frozen=True)
    ... class StaysAtTheStart:  # returns its start: a method that does nothing, for this example
    ...     step: float = 1.0
    ...     def minimize(self, problem, x0, stop, generator):
    ...         from optimizers import Progress
    ...         progress = Progress(problem, stop, x0)
    ...         progress.record(x0, progress.losses[0])
    ...         return progress.result()
    >>> make("doctest-start:step=0.5")
    StaysAtTheStart(step=0.5)
    >>> StaysAtTheStart.name, sorted(StaysAtTheStart.capabilities)
    ('doctest-start', ['anytime'])
    >>> del _REGISTRY["doctest-start"]  # this example's method leaves the registry as it found it
    """

    def decorate(cls: Method) -> Method:
        params = getattr(cls, "__dataclass_params__", None)  # what @dataclass sets
        if params is None or not params.frozen:
            raise TypeError(f"method {name!r}: {cls.__qualname__} must be a frozen dataclass")
        if not callable(getattr(cls, "minimize", None)):
            raise TypeError(f"method {name!r}: {cls.__qualname__} has no minimize()")
        existing = _REGISTRY.get(name)
        if existing is not None and existing is not cls:
            raise ValueError(
                f"optimizer name {name!r} is already registered by "
                f"{existing.__module__}.{existing.__qualname__}; pick another name for "
                f"{cls.__module__}.{cls.__qualname__}"
            )
        method: Any = cls  # the class attributes that register sets, which no type declares
        method.name, method.paper_id = name, paper_id
        if capabilities or not hasattr(cls, "capabilities"):  # a Cascade derives its own from its stages
            method.capabilities = frozenset(capabilities)
        _REGISTRY[name] = cls
        return cls

    return decorate


def _load() -> None:
    """Imports the built-in methods (every module of ``optimizers.methods``) and the entry points, once."""
    global _loaded
    if _loaded:
        return
    _loaded = True
    # deferred: the built-in methods register on first use, after this module (they import it)
    from optimizers import methods

    for info in sorted(pkgutil.iter_modules(methods.__path__), key=lambda m: m.name):
        importlib.import_module(f"{methods.__name__}.{info.name}")
    for ep in entry_points(group=ENTRY_POINT_GROUP):
        try:
            ep.load()
        except Exception as err:  # a broken third-party plug-in must not take the suite down

            warnings.warn(f"plug-in {ep.name!r} ({ep.value}) failed to load: {err}", stacklevel=2)


def available() -> dict[str, type]:
    """Every registered method, name → class."""
    _load()
    return dict(_REGISTRY)


def paper_methods() -> list[str]:
    """The registered methods of the paper (Table 4), in M1…M9 order."""
    ids = {paper_id: name for name, cls in available().items() if (paper_id := getattr(cls, "paper_id", None))}
    return [ids[k] for k in sorted(ids, key=lambda k: int(k[1:]))]


def describe(name: str) -> str:
    """The first line of the method's docstring."""
    doc = (lookup(name).__doc__ or "").strip()
    return doc.splitlines()[0] if doc else ""


def lookup(name: str) -> type:
    methods = available()
    if name not in methods:
        raise KeyError(f"unknown method {name!r}; known methods: {', '.join(sorted(methods))}")
    return methods[name]
