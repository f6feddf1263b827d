"""Models on a device: the one place that moves a measurement model (and what it holds) to a GPU or back.

The kinematics follow their inputs (``x.new_zeros``, ``device=x.device``), so a model whose tensors are on a device
computes there. The bench builds every model on the CPU, where the data are read, and :func:`moved` copies the ones
a method fits to the device of ``--device``; the records are computed from CPU copies again (the methods' results
come back with :meth:`optimizers.Result.to`), so files, numpy and scipy only ever see CPU tensors.
"""

from __future__ import annotations

import dataclasses
from typing import Any, TypeVar

import torch

Value = TypeVar("Value")


def moved(value: Value, device: torch.device | str) -> Value:
    """``value`` with every tensor it holds on ``device``: a tensor is copied there (itself where it is there
    already); a tuple, list or named tuple item by item; a dataclass (a model, a pose set, a parameter mask) field
    by field through :func:`dataclasses.replace`, so its ``__post_init__`` rebuilds the derived fields and its
    cached properties are computed again on the device; anything else (numbers, strings, robot tables, functions)
    is shared as it is. A value without a tensor on another device comes back unchanged (the same object)."""
    device = torch.device(device)
    return _moved(value, device)


def _moved(value: Any, device: torch.device) -> Any:
    if isinstance(value, torch.Tensor):
        return value if value.device == device else value.to(device)
    if isinstance(value, (tuple, list)):
        items = [_moved(item, device) for item in value]
        if all(new is old for new, old in zip(items, value)):
            return value
        return type(value)(*items) if hasattr(value, "_fields") else type(value)(items)
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        fields = [field.name for field in dataclasses.fields(value) if field.init]
        changes = {name: _moved(getattr(value, name), device) for name in fields}
        if all(changes[name] is getattr(value, name) for name in fields):
            return value
        return dataclasses.replace(value, **changes)
    return value
