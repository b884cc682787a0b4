"""The configuration kit: nested tables, internal settings, vector ranges, printing."""

from __future__ import annotations

import tomllib
from dataclasses import dataclass
from typing import Any

import pytest

from companion.config import (
    ConfigError,
    check_section,
    option,
    section_from_dict,
    section_toml,
    section_values,
    table,
)


def _own_reader(data: dict[str, Any]) -> Inner:
    """A part's own reader: its errors name keys relative to its table."""
    if "size" in data and data["size"] < 0:
        raise ConfigError("size", "must be >= 0")
    return Inner(**data)


@dataclass(frozen=True)
class Inner:
    size: int = option(1, "a size")


@dataclass(frozen=True)
class Outer:
    rate_hz: float = option(5.0, "a rate", gt=0, lt=100)
    arm_m: tuple[float, float, float] = option((0.0, 0.0, 0.0), "a lever arm", finite=True)
    sigmas: tuple[float, float, float] = option((1.0, 1.0, 1.0), "per-axis sigmas", gt=0)
    queue: int = option(8, "set in code only", internal=True)
    inner: Inner = table(Inner, "a nested table")
    read: Inner = table(Inner, "a nested table with its own reader", parse=_own_reader,
                        commented=True)

    def __post_init__(self) -> None:
        check_section("outer", self)


@pytest.mark.parametrize(("data", "key"), [
    ({"rate_hz": 100}, "outer.rate_hz"),
    ({"arm_m": [0.0, float("inf"), 0.0]}, "outer.arm_m"),
    ({"sigmas": [1.0, 0.0, 1.0]}, "outer.sigmas"),
    ({"queue": 4}, "outer.queue"),
    ({"inner": {"sise": 1}}, "outer.inner.sise"),
    ({"inner": 3}, "outer.inner"),
    ({"read": {"size": -1}}, "outer.read.size"),
])
def test_errors_name_the_dotted_key(data, key):
    with pytest.raises(ConfigError) as info:
        section_from_dict("outer", Outer, data)
    assert info.value.key == key


def test_sections_built_in_code_are_checked_too():
    with pytest.raises(ConfigError) as info:
        Outer(sigmas=(1.0, -1.0, 1.0))
    assert info.value.key == "outer.sigmas"
    assert Outer(queue=4).queue == 4  # internal settings are made in code


def test_printed_table_reads_back_and_leaves_internal_settings_out():
    text = "\n".join(section_toml("outer", Outer))
    assert "queue" not in text
    assert "[outer.inner]\n# a size\nsize = 1" in text
    assert "[outer.read]\n# a size\n# size = 1" in text  # commented out
    assert section_from_dict("outer", Outer, tomllib.loads(text)["outer"]) == Outer()
    assert section_values(Outer()) == {"rate_hz": 5.0, "arm_m": (0.0, 0.0, 0.0),
                                       "sigmas": (1.0, 1.0, 1.0)}
