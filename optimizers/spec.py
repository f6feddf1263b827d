"""Method specs: the text that names a configured optimizer, as the CLI and the records use it.

A spec is ``name`` (a registered method), ``name:key=value,...`` (hyper-parameters;
``;`` also separates them) or ``first>second`` (a :class:`~optimizers.cascade.Cascade`
of two specs, even budget split): ``pso:swarm_size=50``, ``lm>bipso:inertia=0.6``.
:func:`make` builds the optimizer, :func:`spec_name` gives the name it is reported
under, :func:`parse_methods` reads a comma list of specs (``--methods``). This module
sits above the registry and the cascade, which know nothing of specs.
"""

from __future__ import annotations

import dataclasses
import math
import re
import typing

from optimizers.cascade import Cascade
from optimizers.registry import available, lookup, paper_methods

_SEPARATOR_SPACE = re.compile(r"\s*([:,;=>])\s*")
_SETTING = re.compile(r"[A-Za-z_]\w*\s*=")
_SCALARS = (bool, int, float, str)


def make(spec: str):
    """A configured optimizer from a spec: ``name``, ``name:key=value,...`` or ``first>second``.

    Raises ``KeyError`` for an unknown method, ``ValueError`` for a malformed spec, an
    unknown setting, one that takes no scalar (a cascade's stage), a value of the wrong type
    or a non-finite float setting (``inf``, ``nan``).
    """
    spec = spec.strip()
    if ">" in spec:
        parts = spec.split(">")
        if len(parts) != 2 or not all(p.strip() for p in parts):
            raise ValueError(f"cascade spec {spec!r} must be 'first>second'")
        return Cascade(make(parts[0]), make(parts[1]))
    name, _, settings = spec.partition(":")
    name = name.strip()
    cls = lookup(name)
    overrides = {}
    fields = {f.name: f for f in dataclasses.fields(cls)}
    for item in filter(None, (s.strip() for s in settings.split(";" if ";" in settings else ","))):
        key, eq, value = item.partition("=")
        if not eq or key.strip() not in fields:
            raise ValueError(
                f"method {name!r}: bad setting {item!r}; settings are {', '.join(sorted(fields)) or 'none'}"
            )
        overrides[key.strip()] = _typed(cls, name, fields[key.strip()], _parse_value(value.strip()))
    return cls(**overrides)


def _parse_value(text: str):
    for convert in (int, float):
        try:
            return convert(text)
        except ValueError:
            pass
    return {"true": True, "false": False}.get(text.lower(), text)


def _typed(cls: type, method: str, setting: dataclasses.Field, value):
    """``value`` checked against the one scalar type (bool, int, float, str) the setting takes
    (:func:`_scalar_type`); an int is taken for a float, and a float must be finite."""
    expected = _scalar_type(cls, setting)
    if expected is None:
        raise ValueError(f"method {method!r}: setting {setting.name} cannot be set in a spec "
                         f"(it takes no number, bool or string)")
    if expected is float and type(value) is int:
        return float(value)
    if type(value) is not expected:
        raise ValueError(f"method {method!r}: setting {setting.name} takes {expected.__name__} values "
                         f"(default {setting.default!r}), got {value!r}")
    if isinstance(value, float) and not math.isfinite(value):
        raise ValueError(f"method {method!r}: setting {setting.name} must be a finite number "
                         f"(default {setting.default!r}), got {value!r}")
    return value


def _scalar_type(cls: type, setting: dataclasses.Field) -> type | None:
    """The type of the setting's default if it is a scalar; for a default of ``None``, the one
    scalar of its annotation (``population: int | None = None`` takes ints); else ``None``."""
    if type(setting.default) in _SCALARS:
        return type(setting.default)
    try:
        hint = typing.get_type_hints(cls)[setting.name]
    except Exception:  # a plug-in's annotations may name what is not importable here
        return None
    scalars = [t for t in (typing.get_args(hint) or (hint,)) if t in _SCALARS]
    return scalars[0] if len(scalars) == 1 else None


def spec_name(optimizer) -> str:
    """The name a configured optimizer is reported under: its registered name, or
    ``first>second`` for an unregistered :class:`~optimizers.cascade.Cascade`."""
    return optimizer.name


def parse_methods(text: str) -> list[str]:
    """The specs of a method list: ``"paper"`` (the paper's methods, M1…M9; every registered
    method if none is), ``"all"`` (the paper's, then the others by name) or a comma list of specs.

    A comma followed by ``key=value`` continues the settings of the spec before it, so the form
    ``calbench methods`` prints is one spec: ``"lm,pso:swarm_size=20,inertia=0.5,amlm"`` is
    ``["lm", "pso:swarm_size=20,inertia=0.5", "amlm"]``. Specs come back with the spaces around
    ``: , ; = >`` removed. Each is checked by :func:`make`, so a bad one fails before any run.
    Raises ``ValueError`` for an empty list, a setting that follows no ``name:``, and a method
    given twice (the same spec, or two specs that configure the same optimizer, such as
    ``pso`` and ``pso:swarm_size=100``, which would give identical records).
    """
    if text.strip() == "paper":
        return paper_methods() or sorted(available())
    if text.strip() == "all":
        paper = paper_methods()
        return paper + sorted(set(available()) - set(paper))
    specs: list[str] = []
    for piece in filter(None, (p.strip() for p in text.split(","))):
        if _SETTING.match(piece):
            if not specs or ":" not in specs[-1].rpartition(">")[2]:
                raise ValueError(f"method list {text!r}: setting {piece!r} follows no method with settings; "
                                 f"write settings as name:key=value,...")
            specs[-1] += "," + piece
        else:
            specs.append(piece)
    if not specs:
        raise ValueError(f"the method list {text!r} names no method; give 'paper', 'all' or a comma list of specs")
    specs = [_SEPARATOR_SPACE.sub(r"\1", spec) for spec in specs]
    configured: dict[str, object] = {}
    for spec in specs:
        if spec in configured:
            raise ValueError(f"method {spec!r} is given twice in the method list {text!r}")
        optimizer = make(spec)
        same = next((earlier for earlier, other in configured.items() if other == optimizer), None)
        if same is not None:
            raise ValueError(f"methods {same!r} and {spec!r} configure the same optimizer (the same settings); "
                             f"give it once")
        configured[spec] = optimizer
    return specs
