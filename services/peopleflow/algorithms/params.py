"""Stage parameters: dataclass defaults overridden by a site file table (e.g. [tracking])."""

from __future__ import annotations

import dataclasses
from typing import Any, TypeVar

T = TypeVar("T")


def from_dict(cls: type[T], d: dict[str, Any] | None) -> T:
    """Build `cls` from a table, keeping defaults for missing keys.

    Unknown keys are ignored so that one site table can hold the parameters of several
    classes (e.g. [clustering] for legs and people). A value of the wrong type raises
    ValueError naming the key.
    """
    d = d or {}
    kwargs = {}
    for f in dataclasses.fields(cls):  # type: ignore[arg-type]
        if f.name not in d:
            continue
        default = getattr(cls, f.name, None)
        value = d[f.name]
        try:
            if isinstance(default, bool):
                value = bool(value)
            elif isinstance(default, int | float) and not isinstance(value, bool):
                value = type(default)(value)
            elif isinstance(default, tuple):
                value = tuple(value)
        except (TypeError, ValueError):
            raise ValueError(f"{cls.__name__}.{f.name}: bad value {value!r}") from None
        kwargs[f.name] = value
    return cls(**kwargs)
