"""Validation of config values against the config dataclasses' own field types (pydantic).

The sections stay plain frozen dataclasses; pydantic reads their annotations (``int``, ``float``, ``bool``,
``Literal[...]`` choices, ``tuple[float, ...]``, ``str | None``) and checks a merged mapping against them.
Values are checked as TOML gives them (JSON types, strict): ``true``/``false`` for a bool (not ``2``),
an integer for an ``int`` (not ``2.5``), a number for a ``float``, a list for a tuple, one of the listed
strings for a choice. Every problem becomes one :class:`ConfigError` line naming the key, the value
given and what is allowed.
"""
from __future__ import annotations

import difflib
import json
from dataclasses import fields, is_dataclass
from functools import lru_cache
from typing import Any

from pydantic import TypeAdapter, ValidationError

from schemas.errors import ConfigError

# what an annotation allows, in words, by pydantic's error type
_EXPECTED = {
    "int_type": "an integer", "int_parsing": "an integer", "int_from_float": "an integer",
    "float_type": "a number", "float_parsing": "a number",
    "bool_type": "true or false", "bool_parsing": "true or false",
    "string_type": "a string",
    "tuple_type": "a list, e.g. [1, 2]", "list_type": "a list, e.g. [1, 2]",
    "dataclass_type": "a table of keys", "model_type": "a table of keys", "dict_type": "a table of keys",
}


@lru_cache(maxsize=None)
def _adapter(cls: type) -> TypeAdapter:
    return TypeAdapter(cls)


def section_values(obj: Any) -> dict[str, Any]:
    """A dataclass instance as a nested dict of its current values (sections become dicts)."""
    return {f.name: section_values(getattr(obj, f.name)) if is_dataclass(getattr(obj, f.name)) else getattr(obj, f.name)
            for f in fields(obj)}


def check_known_keys(obj: Any, values: dict[str, Any], where: str, prefix: str = "") -> None:
    """Raise ConfigError for the first key of ``values`` that ``obj`` (a config dataclass) does not have."""
    known = {f.name for f in fields(obj)}
    for key, value in values.items():
        dotted = f"{prefix}{key}"
        if key not in known:
            close = difflib.get_close_matches(str(key), sorted(known), n=1)
            hint = f" (did you mean {prefix}{close[0]}?)" if close else ""
            section = f"[{prefix[:-1]}]" if prefix else "the config"
            raise ConfigError(f"{where}: unknown config key {dotted!r}{hint}; known keys of {section}: "
                              f"{', '.join(sorted(known))}")
        current = getattr(obj, key)
        if is_dataclass(current):
            if not isinstance(value, dict):
                raise ConfigError(f"{where}: {dotted} is a section; give a table of keys, not {value!r}")
            check_known_keys(current, value, where, f"{dotted}.")


def _merged(base: dict[str, Any], values: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for key, value in values.items():
        out[key] = _merged(base[key], value) if isinstance(base.get(key), dict) and isinstance(value, dict) else value
    return out


def _one_line(err: dict, where: str, prefix: str) -> str:
    key = prefix + "".join(f"[{p}]" if isinstance(p, int) else ("." if i else "") + str(p)
                           for i, p in enumerate(err["loc"]))
    if err["type"] == "literal_error":
        expected = "one of " + err["ctx"]["expected"].replace(" or ", ", ")
    else:
        expected = _EXPECTED.get(err["type"], err["msg"][0].lower() + err["msg"][1:])
    return f"{where}: {key}: got {err['input']!r}, expected {expected}"


def validated(cls: type, values: dict[str, Any], where: str, prefix: str = "") -> Any:
    """An instance of dataclass ``cls`` built from ``values``, checked against its field types.

    ``prefix`` (e.g. ``"train."``) is put before the keys named in errors.
    """
    try:
        text = json.dumps(values)
    except (TypeError, ValueError) as exc:  # TOML dates and times have no place in the config
        raise ConfigError(f"{where}: {exc}; config values are numbers, strings, booleans and lists") from None
    try:
        return _adapter(cls).validate_json(text, strict=True)
    except ValidationError as exc:
        raise ConfigError(_one_line(exc.errors()[0], where, prefix)) from None


def apply_values(obj: Any, values: dict[str, Any], where: str) -> Any:
    """Return a copy of config dataclass ``obj`` with ``values`` (nested dicts for sections) applied and checked."""
    check_known_keys(obj, values, where)
    return validated(type(obj), _merged(section_values(obj), values), where)


def revalidated(obj: Any, section: str) -> Any:
    """Check a config dataclass built in code (``replace(...)``, a checkpoint's dict) against its field types."""
    return validated(type(obj), section_values(obj), "config", f"{section}." if section else "")
