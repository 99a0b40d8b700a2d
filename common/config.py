"""The one config loader: a TOML file (or a dict) into nested, typed dataclasses, strictly.

Every service's config and the policy's go through here, so they all check the same things:

- unknown tables and keys are refused, naming the key, its table and the file (a typo never silently
  falls back to a default);
- each value is checked against its dataclass field's annotation: ``bool`` is not an ``int``, an
  ``int`` is accepted for a ``float``, ``tuple[X, ...]`` / ``tuple[X, Y]`` / ``list[X]`` /
  ``dict[str, X]`` element by element, ``X | None``, ``Literal[...]``, a nested dataclass for a sub-table;
- after a dataclass is built, its own ``validate()`` (if it has one) runs, and a ``ValueError`` from it
  or from ``__post_init__`` comes back as a ``ConfigError`` naming the file and the table;
- overrides (command-line flags; ``None`` means "not given") are merged into the data before any of it.

A field whose ``metadata`` is ``INTERNAL`` is set by code (where a config came from, say) and may not be
written in a file.
"""

from __future__ import annotations

import dataclasses
import os
import tomllib
import types
import typing
from collections.abc import Mapping
from pathlib import Path
from typing import Any, TypeVar

T = TypeVar("T")

MAX_CONFIG_BYTES = 1 << 20  # a config is a few kB; anything this large is the wrong file
INTERNAL: Mapping[str, Any] = types.MappingProxyType({"config": "internal"})


class ConfigError(ValueError):
    """A config that cannot be used. ``file`` and ``key`` (a dotted path, ``merge.max_queue``) say where;
    both are also in the message."""

    def __init__(self, message: str, *, file: str = "", key: str = "") -> None:
        super().__init__(message)
        self.file = file
        self.key = key


def _where(file: str, table: str) -> str:
    return (f"{file}: " if file else "") + (f"[{table}] " if table else "")


def _join(table: str, key: str) -> str:
    return f"{table}.{key}" if table else key


def read_toml(path: str | os.PathLike[str], error: type[ConfigError] = ConfigError,
              max_bytes: int = MAX_CONFIG_BYTES) -> dict[str, Any]:
    """The tables of a TOML file; an unreadable, oversized or invalid file is an ``error`` naming it."""
    p = Path(path)
    try:
        with open(p, "rb") as fh:
            raw = fh.read(max_bytes + 1)
    except FileNotFoundError:
        raise error(f"{p}: no such config file", file=str(p)) from None
    except OSError as e:
        raise error(f"{p}: cannot read the config: {e.strerror or e}", file=str(p)) from None
    if len(raw) > max_bytes:
        raise error(f"{p}: config file larger than {max_bytes} bytes", file=str(p))
    try:
        return tomllib.loads(raw.decode("utf-8"))
    except UnicodeDecodeError as e:
        raise error(f"{p}: not UTF-8 text ({e.reason} at byte {e.start})", file=str(p)) from None
    except tomllib.TOMLDecodeError as e:
        raise error(f"{p}: not valid TOML: {e}", file=str(p)) from None


def merge_overrides(data: Mapping[str, Any], overrides: Mapping[str, Any] | None) -> dict[str, Any]:
    """``data`` with ``overrides`` laid over it: ``None`` values are skipped (a flag not given), a mapping
    merges into the sub-table of that name, and a dotted key (``"merge.merge_delay_ms"``) reaches into one."""
    out = dict(data)
    for k, v in (overrides or {}).items():
        if v is None:
            continue
        head, dot, rest = k.partition(".")
        if dot:
            v, k = {rest: v}, head
        if isinstance(v, Mapping) and not dataclasses.is_dataclass(v):
            base = out.get(k)
            out[k] = merge_overrides(base if isinstance(base, Mapping) else {}, v)
        else:
            out[k] = v
    return out


def from_dict(cls: type[T], data: Mapping[str, Any] | None, *, table: str = "", file: str = "",
              overrides: Mapping[str, Any] | None = None, error: type[ConfigError] = ConfigError) -> T:
    """Build dataclass ``cls`` from a table (``data``, ``None`` = empty) and ``overrides``. ``table``
    names it in messages (``"runner"``, ``"robot.sim"``; ``""`` for a file's top level); every problem
    is raised as ``error``."""
    if data is not None and not isinstance(data, Mapping):
        raise error(f"{_where(file, '')}[{table}] must be a table, not {_kind(data)}", file=file, key=table)
    return _build(cls, merge_overrides(data or {}, overrides), table, file, error)


def load(cls: type[T], path: str | os.PathLike[str] | None, *, table: str | None = None,
         overrides: Mapping[str, Any] | None = None, error: type[ConfigError] = ConfigError) -> T:
    """Read ``path`` (``None``: no file, defaults and overrides only) into ``cls``. With ``table``, the
    file holds that one table and nothing else (``[runner]``); without, its top level is ``cls``."""
    data: dict[str, Any] = read_toml(path, error) if path is not None else {}
    file = str(path) if path is not None else ""
    if table is None:
        return from_dict(cls, data, file=file, overrides=overrides, error=error)
    check_tables(data, (table,), file, error)
    return from_dict(cls, data.get(table), table=table, file=file, overrides=overrides, error=error)


def check_tables(data: Mapping[str, Any], known: typing.Iterable[str], file: str = "",
                 error: type[ConfigError] = ConfigError) -> None:
    """Refuse top-level tables and keys of a file other than ``known``."""
    known = list(known)
    for k in data:
        if k not in known:
            raise error(f"{_where(file, '')}unknown table [{k}] (known: {', '.join(known)})", file=file, key=k)


def _hints(cls: type) -> dict[str, Any]:
    hints = _HINTS.get(cls)
    if hints is None:
        hints = _HINTS[cls] = typing.get_type_hints(cls)
    return hints


_HINTS: dict[type, dict[str, Any]] = {}


def file_fields(cls: type) -> list[dataclasses.Field[Any]]:
    """The fields of dataclass ``cls`` that a config file may set."""
    return [f for f in dataclasses.fields(cls) if f.init and f.metadata.get("config") != "internal"]


def _build(cls: type[T], data: Mapping[str, Any], table: str, file: str, error: type[ConfigError]) -> T:
    fields = {f.name: f for f in file_fields(cls)}
    for k, v in data.items():
        if k not in fields:
            what = f"unknown table [{_join(table, k)}]" if isinstance(v, Mapping) else f"unknown key {k!r}"
            raise error(f"{_where(file, table)}{what} (known: {', '.join(fields)})", file=file, key=_join(table, k))
    missing = [n for n, f in fields.items() if n not in data and f.default is dataclasses.MISSING
               and f.default_factory is dataclasses.MISSING]
    if missing:
        raise error(f"{_where(file, table)}missing key {missing[0]!r}", file=file, key=_join(table, missing[0]))
    hints = _hints(cls)
    kwargs = {k: _value(hints[k], v, table, k, file, error) for k, v in data.items()}
    try:
        obj = cls(**kwargs)
        validate = getattr(obj, "validate", None)
        if callable(validate):
            validate()
    except ConfigError as e:
        if e.file:  # already placed (a nested load inside __post_init__)
            raise
        raise error(f"{_where(file, table)}{e}", file=file, key=e.key or table) from None
    except (ValueError, TypeError) as e:
        raise error(f"{_where(file, table)}{e}", file=file, key=table) from None
    return obj


def _kind(v: Any) -> str:
    if isinstance(v, bool):
        return f"{str(v).lower()} (a boolean)"
    if isinstance(v, Mapping):
        return "a table"
    if isinstance(v, list | tuple):
        return "a list"
    return f"{v!r} ({type(v).__name__})"


def _value(tp: Any, v: Any, table: str, key: str, file: str, error: type[ConfigError]) -> Any:
    """``v`` checked against (and, for numbers, lists and tables, converted to) annotation ``tp``."""
    path = _join(table, key)

    def bad(what: str) -> ConfigError:
        return error(f"{_where(file, table)}{key} must be {what}, not {_kind(v)}", file=file, key=path)

    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if tp is Any or tp is object:
        return v
    if origin in (typing.Union, types.UnionType):
        if v is None and type(None) in args:
            return None
        first: ConfigError | None = None
        for a in args:
            if a is type(None):
                continue
            try:
                return _value(a, v, table, key, file, error)
            except ConfigError as e:
                first = first or e
        raise first or bad("set")
    if origin is typing.Literal:
        if v in args and not (isinstance(v, bool) and not any(isinstance(a, bool) for a in args)):
            return v
        raise bad("one of " + ", ".join(repr(a) for a in args))
    if tp is bool:
        if isinstance(v, bool):
            return v
        raise bad("true or false")
    if tp is int:
        if isinstance(v, int) and not isinstance(v, bool):
            return v
        raise bad("an integer")
    if tp is float:
        if isinstance(v, int | float) and not isinstance(v, bool):
            return float(v)
        raise bad("a number")
    if tp is str:
        if isinstance(v, str):
            return v
        raise bad("a string")
    if dataclasses.is_dataclass(tp) and isinstance(tp, type):
        if isinstance(v, tp):
            return v
        if not isinstance(v, Mapping):
            raise bad("a table")
        return _build(tp, v, path, file, error)
    if origin in (tuple, list):
        if not isinstance(v, list | tuple):
            raise bad("a list")
        if origin is list or (len(args) == 2 and args[1] is Ellipsis):
            item = args[0] if args else Any
            out = [_value(item, x, table, f"{key}[{i}]", file, error) for i, x in enumerate(v)]
        else:
            if len(v) != len(args):
                raise bad(f"a list of {len(args)}")
            out = [_value(a, x, table, f"{key}[{i}]", file, error) for i, (a, x) in enumerate(zip(args, v, strict=True))]
        return out if origin is list else tuple(out)
    if origin is dict:
        if not isinstance(v, Mapping):
            raise bad("a table")
        kt, vt = args if args else (Any, Any)
        out_d = {}
        for k, x in v.items():
            if kt is str and not isinstance(k, str):
                raise bad("a table with string keys")
            out_d[k] = _value(vt, x, path, k, file, error) if dataclasses.is_dataclass(vt) else \
                _value(vt, x, table, f"{key}.{k}", file, error)
        return out_d
    if isinstance(tp, type):  # any other class: the value must already be one
        if isinstance(v, tp):
            return v
        raise bad(f"a {tp.__name__}")
    return v


__all__ = ["ConfigError", "INTERNAL", "MAX_CONFIG_BYTES", "check_tables", "file_fields", "from_dict", "load",
           "merge_overrides", "read_toml"]
