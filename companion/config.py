"""The configuration kit every part's section is written with (the ground floor: it imports
nothing of companion).

A section is a dataclass whose fields are made by ``option`` (a value) or ``table`` (a nested
section): the field metadata carries the option's documentation and its range, so
``section_from_dict`` validates a TOML table against it, ``check_section`` applies the same
checks to a section built in code, and ``section_toml`` prints every default with its meaning;
none of them can drift from the code. Errors are ``ConfigError`` naming the dotted key and why.
"""

from __future__ import annotations

import math
import textwrap
from collections.abc import Callable
from dataclasses import Field, field, fields
from functools import cache
from typing import Any, get_type_hints


class ConfigError(ValueError):
    """A configuration value is wrong: ``key`` is the dotted TOML key, the message says why."""

    def __init__(self, key: str, reason: str) -> None:
        super().__init__(f"{key}: {reason}")
        self.key = key
        self.reason = reason


def option(default: Any, doc: str, **check: Any) -> Any:
    """A documented option. ``check`` may hold ``min``, ``max``, ``gt``, ``lt`` and ``finite``
    (for a vector: each component), ``choices``, and ``internal=True`` for a setting made in
    code only (kept out of the TOML file: ``section_from_dict`` refuses it, ``section_toml``
    does not print it)."""
    return field(default=default, metadata={"doc": doc, **check})


def table(cls: type, doc: str, parse: Callable[[dict[str, Any]], Any] | None = None,
          commented: bool = False) -> Any:
    """A nested section ``[section.name]`` holding a ``cls`` (default ``cls()``).

    ``parse`` reads the table instead of ``section_from_dict`` for a part with a reader of its
    own; the ``ConfigError`` keys it raises are relative to the table. ``commented`` prints the
    defaults as comments: for a table whose keys are best left out unless needed.
    """
    return field(default_factory=cls,
                 metadata={"doc": doc, "table": cls, "parse": parse, "commented": commented})


def _dotted(name: str, key: str) -> str:
    return f"{name}.{key}" if name else key


@cache
def _hints(cls: type) -> dict[str, Any]:
    return get_type_hints(cls)


def _options(cls: type) -> list[Field]:
    """The fields of ``cls`` that are values of its TOML table (no nested tables, no internal)."""
    return [f for f in fields(cls) if "table" not in f.metadata and not f.metadata.get("internal")]


def check_type(key: str, value: Any, kind: Any) -> Any:
    """``value`` checked against its annotated type (ints are accepted where floats are, lists
    where vectors are), in the type the section holds."""
    if kind is bool:
        if not isinstance(value, bool):
            raise ConfigError(key, f"{value!r} must be true or false")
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
        return tuple(check_type(key, v, float) for v in value)
    raise TypeError(f"{key}: unsupported option type {kind}")


def _check_range(key: str, value: Any, meta: Any) -> None:
    if "choices" in meta and value not in meta["choices"]:
        raise ConfigError(key, f"{value!r} is not one of {', '.join(meta['choices'])}")
    for v in value if isinstance(value, tuple) else (value,):
        if not isinstance(v, int | float) or isinstance(v, bool):
            continue
        if any(k in meta for k in ("gt", "lt", "min", "max", "finite")) and not math.isfinite(v):
            raise ConfigError(key, f"{v!r} is not finite")
        if "gt" in meta and not v > meta["gt"]:
            raise ConfigError(key, f"{v!r} must be > {meta['gt']}")
        if "lt" in meta and not v < meta["lt"]:
            raise ConfigError(key, f"{v!r} must be < {meta['lt']}")
        if "min" in meta and v < meta["min"]:
            raise ConfigError(key, f"{v!r} must be >= {meta['min']}")
        if "max" in meta and v > meta["max"]:
            raise ConfigError(key, f"{v!r} must be <= {meta['max']}")


def check_section(name: str, section: Any) -> None:
    """The checks of ``section_from_dict`` on a section built in code (its ``__post_init__``),
    so a section is valid however it was made; ``name`` "" leaves the keys relative."""
    hints = _hints(type(section))
    for f in _options(type(section)):
        key, value = _dotted(name, f.name), getattr(section, f.name)
        check_type(key, value, hints[f.name])
        _check_range(key, value, f.metadata)


def section_from_dict(name: str, cls: type, data: Any) -> Any:
    """Build section ``cls`` from its TOML table, naming ``name.key`` in any error; its nested
    tables are built under ``name.field`` (``name`` "": ``cls`` is the whole file)."""
    if not isinstance(data, dict):
        raise ConfigError(name, "must be a table")
    known = {f.name: f for f in fields(cls) if not f.metadata.get("internal")}
    kwargs = {}
    for key, value in data.items():
        dotted = _dotted(name, key)
        if key not in known:
            what = "option" if name else "section"
            raise ConfigError(dotted, f"unknown {what} (known: {', '.join(known)})")
        meta = known[key].metadata
        if "table" in meta:
            kwargs[key] = _table_from_dict(dotted, meta, value)
        else:
            kwargs[key] = check_type(dotted, value, _hints(cls)[key])
            _check_range(dotted, kwargs[key], meta)
    return cls(**kwargs)


def _table_from_dict(name: str, meta: Any, data: Any) -> Any:
    if meta["parse"] is None:
        return section_from_dict(name, meta["table"], data)
    if not isinstance(data, dict):
        raise ConfigError(name, "must be a table")
    try:
        return meta["parse"](data)
    except ConfigError as exc:
        raise ConfigError(f"{name}.{exc.key}", exc.reason) from exc


def section_values(section: Any) -> dict[str, Any]:
    """The values of ``section``'s own TOML table (what ``section_from_dict`` takes back), e.g.
    for a recording's META: no internal settings, no nested tables."""
    return {f.name: getattr(section, f.name) for f in _options(type(section))}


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
    return ["# " + line for line in textwrap.wrap(text, 96, break_on_hyphens=False)]


def section_toml(name: str, cls: type, commented: bool = False) -> list[str]:
    """The ``[name]`` table of ``cls``'s defaults, each key under its documentation, then its
    nested tables under theirs (``name`` "": only the tables, the whole file)."""
    lines = [f"[{name}]"] if name else []
    tables: list[str] = []
    for f in fields(cls):
        meta = f.metadata
        if meta.get("internal"):
            continue
        if "table" in meta:
            tables += [*comment(meta["doc"]),
                       *section_toml(_dotted(name, f.name), meta["table"], meta["commented"])]
            continue
        doc = meta["doc"] + (f" ({' | '.join(meta['choices'])})" if "choices" in meta else "")
        lines += [*comment(doc), f"{'# ' if commented else ''}{f.name} = {toml_value(f.default)}"]
    return [*lines, "", *tables] if name else tables
