"""Stage parameters: dataclass defaults overridden by a site file table (e.g. [tracking])."""

from __future__ import annotations

from typing import Any, TypeVar

from ..config import coerce, field_types

T = TypeVar("T")


def from_dict(cls: type[T], d: dict[str, Any] | None) -> T:
    """Build `cls` from a table, keeping defaults for missing keys.

    Keys that are not fields of `cls` are ignored: one table may feed several classes
    ([fusion.foreground] is ForegroundParams and BackgroundParams; [fusion] also holds its
    sub-tables), so unknown keys are refused where a table's classes are known together,
    when config.py loads the site file. A value of the wrong type (e.g. "false" for a bool:
    TOML has real booleans) raises ValueError naming the key.
    """
    fields = field_types(cls)
    kwargs = {}
    for key, value in (d or {}).items():
        if key in fields:
            try:
                kwargs[key] = coerce(value, fields[key])
            except ValueError as e:
                raise ValueError(f"{cls.__name__}.{key}: {e}") from None
    return cls(**kwargs)
