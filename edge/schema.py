"""Declared schemas: frozen dataclasses whose field types (with msgspec constraints) are
the schema. `convert(data, cls, words)` checks a parsed file against them in one call
and raises SchemaError, one line naming the field ("loop.tick_hz must be in [0.01,
1000], got 0"). msgspec does the typing and the bounds (strict: no bool for a number, no
string for a number); this module adds what msgspec leaves to the caller: unknown keys
are refused (a typo must not pass unseen), `required` keys must be present even where
the dataclass has a default, and NaN or infinity anywhere is refused with its key.
No torch; msgspec imports in ~10 ms and adds ~3 MB (pydantic: ~20 ms, ~6 MB, measured
here on the 2-core hosts).
"""
from __future__ import annotations

import math
import re
import typing
from dataclasses import fields, is_dataclass

import msgspec

TEXT = (1, 200)            # characters of a name or a text field


class SchemaError(ValueError):
    """A document that does not match its declared schema (one line naming the key)."""


# How a document's kind of file says a type, and what it got.
TOML_WORDS = {"float": "a number", "int": "an integer", "bool": "true or false",
              "str": "a string", "object": "a table", "array": "a list",
              "bool | int | float | str": "a string, number or bool",
              "object | null": "a table or nothing"}
JSON_WORDS = dict(TOML_WORDS, object="an object", array="an array",
                  **{"object | null": "an object or null"})
_GOT = {"str": "a string", "int": "an int", "float": "a float", "bool": "a bool",
        "array": "a list", "object": "a table", "null": "null"}


def convert(data, cls, words: dict = TOML_WORDS, required: bool = False, prefix: str = ""):
    """data (parsed JSON or TOML) as a cls instance, or SchemaError. required: every
    dataclass field must be given, defaults or not. prefix: put before every key."""
    problem = _bad_value(data, prefix.rstrip(".")) or _keys(data, cls, prefix, required)
    if problem:
        raise SchemaError(problem)
    try:
        return msgspec.convert(data, cls, strict=True)
    except msgspec.ValidationError as e:
        raise SchemaError(_one_line(str(e), data, cls, words, prefix)) from None


def _keys(data, cls, prefix: str, required: bool) -> str | None:
    """The first unknown (or, with required, missing) key of cls's nested dataclasses."""
    if not isinstance(data, dict):
        return None                      # msgspec names the wrong type
    names, hints = [f.name for f in fields(cls)], typing.get_type_hints(cls)
    extra = [k for k in data if k not in names]
    if extra:
        return f"unknown key {prefix}{extra[0]} (known: {', '.join(names)})"
    for f in fields(cls):
        if f.name not in data:
            if required:
                return f"missing {prefix}{f.name}"
            continue
        inner = _dataclass_in(hints[f.name])
        if inner is not None:
            why = _keys(data[f.name], inner, f"{prefix}{f.name}.", required)
            if why:
                return why
    return None


def _dataclass_in(hint):
    """The dataclass a field holds (directly or as `X | None`), else None."""
    if is_dataclass(hint):
        return hint
    return next((a for a in typing.get_args(hint) if is_dataclass(a)), None)


def _bad_value(x, key: str) -> str | None:
    """The first NaN or infinity (TOML has both) or text that is not Unicode (JSON's lone
    surrogates: msgspec raises UnicodeEncodeError on them) anywhere in the document."""
    if isinstance(x, float) and not math.isfinite(x):
        return f"{key} must be finite, got {x}"
    if isinstance(x, str) and not _unicode(x):
        return f"{key or 'a key'} is not valid Unicode text"
    items = x.items() if isinstance(x, dict) else enumerate(x) if isinstance(x, list) else ()
    for k, v in items:
        if not _unicode(str(k)):
            return f"a key in {key or 'the document'} is not valid Unicode text"
        why = _bad_value(v, f"{key}.{k}" if key else str(k))
        if why:
            return why
    return None


def _unicode(text: str) -> bool:
    try:
        text.encode("utf-8")
    except UnicodeEncodeError:
        return False
    return True


def _one_line(msg: str, data, cls, words: dict, prefix: str) -> str:
    """msgspec's "Expected `float` >= 0.01 - at `$.loop.tick_hz`" in the document's own
    words: "loop.tick_hz must be in [0.01, 1000], got 0"."""
    text, _, at = msg.partition(" - at `$")
    path = re.sub(r"\[[^\]]*\]", "", at.rstrip("`").lstrip("."))
    key = prefix + path if path else prefix.rstrip(".")
    if m := re.fullmatch(r"Object missing required field `(\w+)`", text):
        return f"missing {key + '.' if key else ''}{m.group(1)}"
    if m := re.fullmatch(r"Expected `([^`]+)`, got `(\w+)`", text):
        return (f"{key or 'the document'} must be {words.get(m.group(1), m.group(1))}, "
                f"got {_GOT.get(m.group(2), m.group(2))}")
    if m := re.fullmatch(r"Expected `array` of length (\d+)(?:, got (\d+))?", text):
        return f"{key} must have {m.group(1)} items" + (f", got {m.group(2)}" if m.group(2) else "")
    hint = _hint(cls, path) if path else None
    if text.startswith("Expected `str` "):
        return f"{key} must be {TEXT[0]} to {TEXT[1]} characters"
    if text.startswith("Invalid enum value"):
        return f"{key} must be one of {', '.join(map(str, _choices(hint)))}"
    if re.match(r"Expected `(float|int)` [<>]", text) and hint is not None:
        v = _value(data, path)
        return f"{key} must be {bounds(_meta(hint), v)}, got {v!r}"
    return f"{key}.{text}" if key else text    # a __post_init__ rule, named by its field


def _hint(cls, path: str):
    """The declared type (Annotated kept) at a dotted path below cls, or None."""
    hint = cls
    for name in path.split("."):
        inner = _dataclass_in(typing.get_args(hint)[0] if typing.get_origin(hint) is
                              typing.Annotated else hint)
        if inner is None:
            return hint                      # inside a mapping or a list: its item type
        hint = typing.get_type_hints(inner, include_extras=True).get(name)
    return hint


def _meta(hint):
    """The msgspec.Meta of an Annotated type, looking through tuple[X, ...]."""
    while typing.get_origin(hint) is not typing.Annotated:
        hint = typing.get_args(hint)[0]
    return hint.__metadata__[0]


def _choices(hint) -> tuple:
    if typing.get_origin(hint) is typing.Literal:
        return typing.get_args(hint)
    return next((c for a in typing.get_args(hint) if (c := _choices(a))), ())


def _value(data, path: str):
    for k in path.split("."):
        data = data[k] if isinstance(data, dict) else data
    return data


def bounds(meta: msgspec.Meta, v) -> str:
    """A rate or a fraction (upper bound <= 1000) reads as its interval; any other number as
    the side it broke: "> 0", ">= 1", "at most 3600"."""
    lo = meta.gt if meta.gt is not None else meta.ge
    hi = meta.lt if meta.lt is not None else meta.le
    if lo is not None and hi is not None and hi <= 1000:
        return (f"in {'(' if meta.gt is not None else '['}{lo:g}, {hi:g}"
                f"{')' if meta.lt is not None else ']'}")
    low = lo is not None and isinstance(v, (int, float)) and (v <= lo if meta.gt is not None
                                                              else v < lo)
    return (f"> {lo:g}" if meta.gt is not None else f">= {lo:g}") if low else f"at most {hi:g}"
