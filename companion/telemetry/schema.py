"""The shipped JSON Schemas and a small validator for the subset of JSON Schema they use.

Supported keywords: type (name or list), const, enum, properties, required,
additionalProperties (bool or schema), items, minItems, maxItems, minimum, maximum, pattern.
Anything else in a schema is a ``ValueError`` so the validator never silently ignores a rule.
A dependency-free validator keeps the ground monitor and the tests off ``jsonschema``.

A received payload is bounded before it is parsed: its size (``topics.MAX_PAYLOAD_BYTES``) and
its nesting (``MAX_NESTING``), since Python's recursive JSON parser raises RecursionError on a
few kilobytes of brackets.
"""

from __future__ import annotations

import json
import re
from functools import cache
from importlib import resources
from typing import Any

from companion.telemetry import topics

_ANNOTATIONS = {"$schema", "$id", "title", "description"}
_KEYWORDS = {
    "type", "const", "enum", "properties", "required", "additionalProperties", "items",
    "minItems", "maxItems", "minimum", "maximum", "pattern",
}
_TYPES = {
    "object": lambda v: isinstance(v, dict),
    "array": lambda v: isinstance(v, list),
    "string": lambda v: isinstance(v, str),
    "boolean": lambda v: isinstance(v, bool),
    "null": lambda v: v is None,
    "integer": lambda v: isinstance(v, int) and not isinstance(v, bool),
    "number": lambda v: isinstance(v, (int, float)) and not isinstance(v, bool),
}
# The schemas nest objects and arrays two levels deep; deeper is invalid whatever the schema.
MAX_NESTING = 8
_STRUCTURE = re.compile(r'[\[\]{}"\\]')  # what the nesting scan looks at
# schema file per topic name (the events topic carries "event" payloads)
_FILES = {"state": "state", "fix": "fix", "health": "health", "events": "event", "status": "status"}


@cache
def load_schema(topic_name: str) -> dict[str, Any]:
    """The JSON Schema shipped for ``topic_name`` (a key of ``topics.TOPICS``)."""
    if topic_name not in _FILES:
        raise KeyError(f"no schema for topic {topic_name!r}")
    text = resources.files("companion.telemetry").joinpath(
        "schemas", f"{_FILES[topic_name]}.json"
    ).read_text(encoding="utf-8")
    return json.loads(text)


def validate(instance: Any, schema: dict[str, Any], path: str = "$") -> list[str]:
    """Every violation of ``schema`` by ``instance`` as ``"<json path>: <why>"``; [] if valid."""
    unknown = set(schema) - _KEYWORDS - _ANNOTATIONS
    if unknown:
        raise ValueError(f"{path}: unsupported schema keywords {sorted(unknown)}")
    errors: list[str] = []
    if "type" in schema:
        names = schema["type"] if isinstance(schema["type"], list) else [schema["type"]]
        if not any(_TYPES[name](instance) for name in names):
            return [f"{path}: {_kind(instance)} is not of type {'/'.join(names)}"]
    if "const" in schema and instance != schema["const"]:
        errors.append(f"{path}: {instance!r} is not {schema['const']!r}")
    if "enum" in schema and instance not in schema["enum"]:
        errors.append(f"{path}: {instance!r} is not one of {schema['enum']}")
    if isinstance(instance, dict):
        errors += _validate_object(instance, schema, path)
    if isinstance(instance, list):
        if len(instance) < schema.get("minItems", 0):
            errors.append(f"{path}: {len(instance)} items, fewer than {schema['minItems']}")
        if "maxItems" in schema and len(instance) > schema["maxItems"]:
            errors.append(f"{path}: {len(instance)} items, more than {schema['maxItems']}")
        if "items" in schema:
            for i, item in enumerate(instance):
                errors += validate(item, schema["items"], f"{path}[{i}]")
    if _TYPES["number"](instance):
        if "minimum" in schema and instance < schema["minimum"]:
            errors.append(f"{path}: {instance} < minimum {schema['minimum']}")
        if "maximum" in schema and instance > schema["maximum"]:
            errors.append(f"{path}: {instance} > maximum {schema['maximum']}")
    if isinstance(instance, str) and "pattern" in schema:
        if not re.search(schema["pattern"], instance):
            errors.append(f"{path}: {instance!r} does not match {schema['pattern']!r}")
    return errors


def _validate_object(instance: dict, schema: dict[str, Any], path: str) -> list[str]:
    required = schema.get("required", ())
    errors = [f"{path}: missing {key!r}" for key in required if key not in instance]
    properties = schema.get("properties", {})
    extra = schema.get("additionalProperties", True)
    for key, value in instance.items():
        if key in properties:
            errors += validate(value, properties[key], f"{path}.{key}")
        elif extra is False:
            errors.append(f"{path}: unexpected property {key!r}")
        elif isinstance(extra, dict):
            errors += validate(value, extra, f"{path}.{key}")
    return errors


def _kind(value: Any) -> str:
    for name in ("null", "boolean", "integer", "number", "string", "array", "object"):
        if _TYPES[name](value):
            return name
    return type(value).__name__


def decode_message(topic_name: str, payload: bytes) -> tuple[Any, list[str]]:
    """Decode a received payload and validate it against its topic's schema.

    Returns ``(value, errors)``: the parsed JSON (or the status word) and the violations.
    """
    if topic_name not in topics.TOPICS and topic_name != topics.BRIDGE:
        return None, [f"unknown topic {topic_name!r}"]
    if len(payload) > topics.MAX_PAYLOAD_BYTES:
        return None, [f"payload of {len(payload)} bytes, more than {topics.MAX_PAYLOAD_BYTES}"]
    try:
        text = payload.decode("utf-8")
    except UnicodeDecodeError:
        return None, ["payload is not UTF-8"]
    if topic_name == topics.BRIDGE:
        return text, [] if text in ("0", "1") else [f"bridge state {text!r} is not 0 or 1"]
    if topic_name == topics.STATUS.name:
        value: Any = text
    elif _nests_deeper(text, MAX_NESTING):
        return None, [f"payload nests deeper than {MAX_NESTING} levels"]
    else:
        try:
            value = json.loads(text, parse_constant=_reject_constant)
        except ValueError as exc:
            return None, [f"payload is not JSON: {exc}"]
    return value, validate(value, load_schema(topic_name))


def _nests_deeper(text: str, limit: int) -> bool:
    """True when JSON ``text`` opens more than ``limit`` arrays/objects at once (brackets inside
    strings do not count); it stops at the first level too many, so a hostile payload costs
    little."""
    depth, in_string, escaped_at = 0, False, -1
    for match in _STRUCTURE.finditer(text):
        char, at = match.group(), match.start()
        if at == escaped_at:
            continue  # the character after a backslash inside a string
        if in_string:
            if char == "\\":
                escaped_at = at + 1
            elif char == '"':
                in_string = False
        elif char == '"':
            in_string = True
        elif char in "[{":
            depth += 1
            if depth > limit:
                return True
        elif char in "]}":
            depth -= 1
    return False


def _reject_constant(name: str) -> Any:
    """NaN and Infinity are not JSON (RFC 8259); Python's parser accepts them unless told not to."""
    raise ValueError(f"{name} is not valid JSON")
