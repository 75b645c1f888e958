"""Configuration files: TOML and JSON, dotted ``--set`` overrides, strict conversion to dataclasses.

A malformed file never half-applies: every error is a :class:`ConfigError` whose one-line
message names the key, the bad value and what is expected, and nothing is started until
the whole file converted. What is refused, and where:

- reading (:func:`load_toml`, :func:`load_json`): a missing or unreadable file, one larger
  than :data:`MAX_FILE_BYTES`, bytes that are not UTF-8, bad syntax, and tables or arrays
  nested deeper than :data:`MAX_NESTING`;
- converting (:func:`from_dict`): unknown and missing keys, wrong types, numbers that are
  not finite (NaN, inf) anywhere, dates in free-form tables, integers beyond 64 bits,
  strings with a NUL character, and values outside a field's :func:`limited` range or
  count.
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime
import enum
import json
import math
import reprlib
import tomllib
import types
import typing
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

__all__ = [
    "MAX_FILE_BYTES",
    "MAX_NESTING",
    "ConfigError",
    "Limits",
    "apply_overrides",
    "from_dict",
    "in_file",
    "limited",
    "load_json",
    "load_toml",
    "parse_override",
    "show",
    "to_dict",
]

MAX_FILE_BYTES = 1 << 20  # configs and calibrations are a few kB
MAX_NESTING = 32  # tables and arrays inside one another; the deepest real file has 5
_LIMITS = "strictdata.limits"  # the field metadata key of a Limits
_INT64 = 1 << 63

_SHORT = reprlib.Repr()  # values in messages: one short line, however large the value
_SHORT.maxstring, _SHORT.maxother, _SHORT.maxlong = 60, 60, 40
_SHORT.maxlist = _SHORT.maxtuple = 6
_SHORT.maxdict, _SHORT.maxlevel = 4, 2


class ConfigError(ValueError):
    """A config file or override is malformed; the message names the key and the fix."""


def show(value: Any) -> str:
    """``repr(value)`` cut to one short line, for messages."""
    return _SHORT.repr(value)


@contextlib.contextmanager
def in_file(what: str, path: str | Path) -> Iterator[None]:
    """Prefix the ConfigErrors raised inside with ``"{what} {path}: "`` (same error type)."""
    try:
        yield
    except ConfigError as error:
        raise type(error)(f"{what} {path}: {error}") from None


def load_toml(path: str | Path, what: str = "config file") -> dict[str, Any]:
    """Read a TOML file into a dict; ConfigError naming ``what`` and the file on any problem."""
    return _load(Path(path), what, "TOML", tomllib.loads)


def load_json(path: str | Path, what: str = "file") -> dict[str, Any]:
    """Read a JSON file holding one object; ConfigError naming ``what`` and the file."""
    data = _load(Path(path), what, "JSON", json.loads)
    if not isinstance(data, dict):
        raise ConfigError(f"{what} {path} must hold a JSON object {{...}}, got {show(data)}")
    return data


def _load(path: Path, what: str, syntax: str, parse: Callable[[str], Any]) -> Any:
    try:
        with path.open("rb") as handle:
            raw = handle.read(MAX_FILE_BYTES + 1)
    except FileNotFoundError:
        raise ConfigError(f"{what} {path} does not exist") from None
    except OSError as error:
        raise ConfigError(f"{what} {path} cannot be read: {error.strerror or error}") from None
    if len(raw) > MAX_FILE_BYTES:
        raise ConfigError(
            f"{what} {path} is larger than {MAX_FILE_BYTES >> 10} KiB: give the right file"
        )
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as error:
        raise ConfigError(
            f"{what} {path} is not UTF-8 text (byte {error.start}): give the right file, "
            "or save it as UTF-8"
        ) from None
    try:
        data = parse(text)
    except RecursionError:  # nested far deeper than MAX_NESTING
        raise _nesting_error(what, path, "the document") from None
    except (tomllib.TOMLDecodeError, json.JSONDecodeError) as error:
        raise ConfigError(f"{what} {path} is not valid {syntax}: {error}") from None
    except ValueError:  # the only other: an integer of more than 4300 digits
        raise ConfigError(f"{what} {path} is not valid {syntax}: a number too long") from None
    where = _too_deep(data)
    if where:
        raise _nesting_error(what, path, where)
    return data


def _nesting_error(what: str, path: Path, where: str) -> ConfigError:
    where = where if len(where) <= 80 else where[:77] + "..."
    return ConfigError(
        f"{what} {path}: {where} nests tables or arrays more than {MAX_NESTING} deep; flatten it"
    )


def _too_deep(data: Any) -> str:
    """The key path of the first value nested deeper than MAX_NESTING ("" if none)."""
    stack = [(data, "", 0)]
    while stack:
        value, key, depth = stack.pop()
        if isinstance(value, dict | list) and depth == MAX_NESTING:
            return key or "the document"
        for child_key, child in _children(value, key):
            stack.append((child, child_key, depth + 1))
    return ""


def _children(value: Any, key: str) -> list[tuple[str, Any]]:
    """The items of a table or array with their key paths (``a.b``, ``a[2]``)."""
    if isinstance(value, dict):
        return [(_join(key, _name(k)), v) for k, v in value.items()]
    if isinstance(value, list | tuple):
        return [(f"{key}[{i}]", v) for i, v in enumerate(value)]
    return []


def _join(where: str, name: str) -> str:
    return f"{where}.{name}" if where else name


def _name(key: Any) -> str:
    """A key as it reads in a key path: bare if it is a plain name, else quoted and short."""
    text = str(key)
    return text if text.isidentifier() and len(text) <= 60 else show(text)


def parse_override(text: str) -> tuple[list[str], Any]:
    """Split ``a.b.c=value`` into its key path and value (a TOML literal, else a string)."""
    key, sep, raw = text.partition("=")
    key = key.strip()
    if not sep or not key or any(not part for part in key.split(".")):
        raise ConfigError(
            f"--set {show(text)}: expected KEY=VALUE with a dotted key, "
            "e.g. --set sim.rs.line_time_us=18.7"
        )
    try:
        value = tomllib.loads(f"v = {raw.strip()}")["v"]
    except (tomllib.TOMLDecodeError, ValueError, RecursionError):
        value = raw.strip()
    return key.split("."), value


def apply_overrides(config: dict[str, Any], overrides: list[str]) -> dict[str, Any]:
    """Return a copy of ``config`` with each ``key=value`` override applied."""
    result = _deep_copy(config)
    for text in overrides:
        path, value = parse_override(text)
        node = result
        for depth, part in enumerate(path[:-1]):
            child = node.setdefault(part, {})
            if not isinstance(child, dict):
                where = ".".join(path[: depth + 1])
                raise ConfigError(f"--set {show(text)}: {where} is a value, not a section")
            node = child
        node[path[-1]] = value
    return result


def _deep_copy(config: dict[str, Any]) -> dict[str, Any]:
    return {k: _deep_copy(v) if isinstance(v, dict) else v for k, v in config.items()}


@dataclasses.dataclass(frozen=True)
class Limits:
    """What :func:`from_dict` accepts for a number field, or for a tuple field's items.

    ``low`` and ``high`` bound the value (None: unbounded), ``counts`` the number of items
    of a tuple (empty: any); ``unit`` and ``note`` go into the message.
    """

    low: float | None = None
    high: float | None = None
    unit: str = ""
    counts: tuple[int, ...] = ()
    note: str = ""

    def check(self, value: Any, key: str) -> None:
        """ConfigError naming ``key`` if ``value`` (or an item of it) is outside these limits."""
        if not isinstance(value, tuple | list):
            self._check_number(value, key)
            return
        if self.counts and len(value) not in self.counts:
            *rest, last = self.counts
            counts = f"{', '.join(map(str, rest))} or {last}" if rest else str(last)
            raise ConfigError(
                f"{key} = {show(value)} has {len(value)} items; give {counts}{self.note}"
            )
        for i, item in enumerate(value):
            self._check_number(item, f"{key}[{i}]")

    def _check_number(self, value: Any, key: str) -> None:
        if self.low is None and self.high is None:
            return  # a count only; _convert refuses non-finite numbers
        low = -math.inf if self.low is None else self.low
        high = math.inf if self.high is None else self.high
        if isinstance(value, int | float) and not low <= value <= high:
            problem = "is out of range" if math.isfinite(value) else "is not a finite number"
            raise ConfigError(f"{key} = {show(value)} {problem}: {self._range()}{self.note}")

    def _range(self) -> str:
        unit = f" {self.unit}" if self.unit else ""
        if self.low is None:
            return f"at most {self.high:.12g}{unit}"
        if self.high is None:
            return f"at least {self.low:.12g}{unit}"
        return f"set it between {self.low:.12g} and {self.high:.12g}{unit}"


def limited(
    default: Any = dataclasses.MISSING,
    *,
    low: float | None = None,
    high: float | None = None,
    unit: str = "",
    counts: tuple[int, ...] = (),
    note: str = "",
) -> Any:
    """A dataclass field (with ``default``, if given) that :func:`from_dict` keeps in limits."""
    limits = Limits(low, high, unit, counts, note)
    return dataclasses.field(default=default, metadata={_LIMITS: limits})


def from_dict(cls: type, data: dict[str, Any] | None, where: str) -> Any:
    """Build dataclass ``cls`` from ``data``; every problem is a ConfigError naming the key.

    Nested dataclass fields take nested tables. Ints are accepted for float fields;
    lists for tuple fields. ``where`` is the dotted prefix of the keys in messages
    (``sim.rs``; "" for a whole file).
    """
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(f"{where or 'the document'} must be a table, got {show(data)}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields), key=str)
    if unknown:
        raise ConfigError(
            f"unknown key {_join(where, _name(unknown[0]))}; known keys"
            + (f" of {where}" if where else "")
            + f": {', '.join(sorted(fields))}"
        )
    missing = [name for name, f in fields.items() if name not in data and _required(f)]
    if missing:
        raise ConfigError(f"missing key {_join(where, missing[0])}")
    kwargs = {}
    for name, value in data.items():
        key = _join(where, name)
        limits = fields[name].metadata.get(_LIMITS)
        if limits is not None:
            limits.check(value, key)
        kwargs[name] = _convert(hints[name], value, key)
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as error:
        raise ConfigError(f"{where}: {error}" if where else str(error)) from None


def _required(f: dataclasses.Field) -> bool:
    no_default = f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
    return f.init and no_default


def _convert(hint: Any, value: Any, key: str) -> Any:
    origin = typing.get_origin(hint)
    args = typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        options = [a for a in args if a is not type(None)]
        errors = []
        for option in options:
            try:
                return _convert(option, value, key)
            except ConfigError as error:
                errors.append(str(error))
        raise ConfigError(errors[0])
    if dataclasses.is_dataclass(hint):
        return from_dict(hint, value, key)
    if origin is tuple:
        return _convert_tuple(args, value, key)
    if origin is list:
        if not isinstance(value, list):
            raise ConfigError(f"{key} must be a list, got {show(value)}")
        return [_convert(args[0], v, f"{key}[{i}]") for i, v in enumerate(value)]
    if origin is dict or hint is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"{key} must be a table, got {show(value)}")
        if args:
            return {k: _convert(args[1], v, _join(key, _name(k))) for k, v in value.items()}
        return _plain(value, key)
    if hint is Any:
        return _plain(value, key)
    return _convert_scalar(hint, value, key)


def _convert_tuple(args: tuple, value: Any, key: str) -> tuple:
    if not isinstance(value, list | tuple):
        raise ConfigError(f"{key} must be a list, got {show(value)}")
    if args and args[-1] is not Ellipsis:  # tuple[float, float, float]: exactly that many
        if len(value) != len(args):
            raise ConfigError(f"{key} must be a list of {len(args)}, got {show(value)}")
        return tuple(
            _convert(a, v, f"{key}[{i}]") for i, (a, v) in enumerate(zip(args, value, strict=True))
        )
    item = args[0] if args else Any
    return tuple(_convert(item, v, f"{key}[{i}]") for i, v in enumerate(value))


def _convert_scalar(hint: Any, value: Any, key: str) -> Any:
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{key} must be a number, got {show(value)}")
        if not math.isfinite(value):
            raise ConfigError(f"{key} = {show(value)} is not a finite number; give a number")
        return float(value)
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{key} must be an integer, got {show(value)}")
        if not -_INT64 <= value < _INT64:
            raise ConfigError(f"{key} = {show(value)} is out of range for an integer")
        return value
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{key} must be true or false, got {show(value)}")
        return value
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(f"{key} must be a string, got {show(value)}")
        if "\0" in value:
            raise ConfigError(f"{key} = {show(value)} contains a NUL character; remove it")
        return value
    if isinstance(hint, type) and issubclass(hint, enum.Enum):
        try:
            return hint(value)
        except (TypeError, ValueError):
            choices = ", ".join(repr(m.value) for m in hint)
            raise ConfigError(f"{key} must be one of {choices}, got {show(value)}") from None
    return value


def _plain(value: Any, key: str) -> Any:
    """``value`` (free-form data) if it is plain JSON data with finite numbers; else ConfigError.

    Free-form tables are recorded with the session (JSON), so TOML's dates are refused too.
    """
    stack = [(value, key)]
    while stack:
        item, where = stack.pop()
        if isinstance(item, float) and not math.isfinite(item):
            raise ConfigError(f"{where} = {show(item)} is not a finite number; give a number")
        if isinstance(item, datetime.date | datetime.time):
            raise ConfigError(f"{where} = {item} is a date or time; give it as a string")
        stack.extend((child, child_key) for child_key, child in _children(item, where))
    return value


def to_dict(instance: Any) -> dict[str, Any]:
    """Plain-data form of a config dataclass (enums as values, tuples as lists)."""

    def plain(value: Any) -> Any:
        if dataclasses.is_dataclass(value):
            return {f.name: plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
        if isinstance(value, tuple | list):
            return [plain(v) for v in value]
        if isinstance(value, enum.Enum):
            return value.value
        return value

    return plain(instance)
