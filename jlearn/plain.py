"""Frozen dataclasses from plain data (dicts, lists): a config read back from YAML or from a
job's metadata (`dataclasses.asdict`-like dicts) as the dataclass it was made from."""

from __future__ import annotations

import dataclasses
from typing import Any, Dict


def field_default(cls: type, name: str, default: Any = None,
                  missing: Any = dataclasses.MISSING) -> Any:
    """The value of field `name` in instance `default`, else the class's declared default
    (`missing` when it has none)."""
    if default is not None:
        return getattr(default, name)
    f = {g.name: g for g in dataclasses.fields(cls)}[name]
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return missing


def _tuples(x: Any) -> Any:
    if isinstance(x, (list, tuple)):
        return tuple(_tuples(v) for v in x)
    return x


def build(cls: type, data: Dict[str, Any], default: Any = None) -> Any:
    """Instantiate `cls` from plain `data` (nested dataclasses and tuples of them); fields
    absent from `data` keep their value in `default` (or the declared default)."""
    kw = {}
    for f in dataclasses.fields(cls):
        if not f.init or f.name not in data:
            continue
        v = data[f.name]
        dv = field_default(cls, f.name, default)
        if dataclasses.is_dataclass(dv) and not isinstance(dv, type) and isinstance(v, dict):
            v = build(type(dv), v, dv)
        elif isinstance(dv, tuple) and dv and dataclasses.is_dataclass(dv[0]) and isinstance(
                v, (list, tuple)):
            v = tuple(build(type(dv[0]), e) for e in v)
        else:
            v = _tuples(v)
        kw[f.name] = v
    if default is not None:
        return dataclasses.replace(default, **kw)
    return cls(**kw)
