"""The configuration kit every part's section is written with (the ground floor: no imports).

A section is a frozen dataclass whose fields are made by ``option``: the field metadata carries
the option's documentation and its range, so ``section_from_dict`` validates a TOML table
against it and ``section_toml`` prints every default with its meaning; neither can drift from
the code. Errors are ``ConfigError`` naming the dotted key and why.
"""

from __future__ import annotations

import math
import textwrap
from dataclasses import MISSING, field, fields
from typing import Any, get_type_hints


class ConfigError(ValueError):
    """A configuration value is wrong: ``key`` is the dotted TOML key, the message says why."""

    def __init__(self, key: str, reason: str) -> None:
        super().__init__(f"{key}: {reason}")
        self.key = key
        self.reason = reason


def option(default: Any, doc: str, **check: Any) -> Any:
    """A documented option; ``check`` may hold ``min``, ``max``, ``choices``, ``gt``."""
    return field(default=default, metadata={"doc": doc, **check})


def _coerce(key: str, value: Any, kind: Any) -> Any:
    """Check one value against its annotated type (ints are accepted where floats are)."""
    if kind is bool:
        if not isinstance(value, bool):
            raise ConfigError(key, f"{value!r} is not true/false")
        return value
    if kind is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(key, f"{value!r} is not an integer")
        return value
    if kind is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(key, f"{value!r} is not a number")
        return float(value)
    if kind is str:
        if not isinstance(value, str):
            raise ConfigError(key, f"{value!r} is not a string")
        return value
    if kind == tuple[float, float, float]:
        if not isinstance(value, list | tuple) or len(value) != 3:
            raise ConfigError(key, f"{value!r} is not a list of 3 numbers")
        return tuple(_coerce(key, v, float) for v in value)
    if kind == dict[str, Any]:
        if not isinstance(value, dict):
            raise ConfigError(key, f"{value!r} is not a table")
        return dict(value)
    raise TypeError(f"{key}: unsupported option type {kind}")


def _check_range(key: str, value: Any, meta: Any) -> None:
    if "choices" in meta and value not in meta["choices"]:
        raise ConfigError(key, f"{value!r} is not one of {', '.join(meta['choices'])}")
    if isinstance(value, int | float) and not isinstance(value, bool):
        if any(k in meta for k in ("gt", "min", "max")) and not math.isfinite(value):
            raise ConfigError(key, f"{value!r} is not finite")
        if "gt" in meta and not value > meta["gt"]:
            raise ConfigError(key, f"{value!r} must be > {meta['gt']}")
        if "min" in meta and value < meta["min"]:
            raise ConfigError(key, f"{value!r} must be >= {meta['min']}")
        if "max" in meta and value > meta["max"]:
            raise ConfigError(key, f"{value!r} must be <= {meta['max']}")


def section_from_dict(name: str, cls: type, data: Any) -> Any:
    """Build one section dataclass from a TOML table, naming ``name.key`` in any error."""
    if not isinstance(data, dict):
        raise ConfigError(name, "must be a table")
    hints = get_type_hints(cls)
    known = {f.name: f for f in fields(cls)}
    for key in data:
        if key not in known:
            raise ConfigError(f"{name}.{key}", f"unknown option (known: {', '.join(known)})")
    kwargs = {}
    for key, value in data.items():
        dotted = f"{name}.{key}"
        value = _coerce(dotted, value, hints[key])
        _check_range(dotted, value, known[key].metadata)
        kwargs[key] = value
    return cls(**kwargs)


def toml_value(value: Any) -> str:
    """``value`` written as TOML (nan as ``nan``, tuples as arrays)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return "nan" if math.isnan(value) else repr(value)
    if isinstance(value, int):
        return str(value)
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, list | tuple):
        return "[" + ", ".join(toml_value(v) for v in value) + "]"
    raise TypeError(f"cannot write {value!r} as TOML")


def comment(text: str) -> list[str]:
    """``text`` as wrapped TOML comment lines."""
    return ["# " + line for line in textwrap.wrap(text, 96)]


def section_toml(name: str, cls: type) -> list[str]:
    """The ``[name]`` table of ``cls``'s defaults, each key under its documentation."""
    lines = [f"[{name}]"]
    tables: list[str] = []
    for f in fields(cls):
        default = f.default_factory() if f.default is MISSING else f.default
        doc = f.metadata["doc"]
        if "choices" in f.metadata:
            doc += f" ({' | '.join(f.metadata['choices'])})"
        if isinstance(default, dict):
            tables += [*comment(doc), f"[{name}.{f.name}]", ""]
            continue
        lines += [*comment(doc), f"{f.name} = {toml_value(default)}"]
    return [*lines, "", *tables]
