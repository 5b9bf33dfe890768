"""Typed YAML loading into frozen dataclasses, with errors that name the file, the line and the field.

A schema is a tree of dataclasses. Field types understood: ``bool``, ``int``, ``float``, ``str``,
``Literal[...]``, ``X | None``, ``list[X]``, ``tuple[X, ...]``, ``tuple[X, Y]`` and nested dataclasses.
Ranges come from field metadata: ``field(default=..., metadata={"min": 0, "max": 1})``.
Unknown keys, wrong types, values out of range, NaN/Inf and missing required keys are errors; the
loader either returns a whole valid object or raises :class:`SchemaError` with a one-line message
``FILE:LINE: FIELD: what is wrong``. Nothing is half-loaded.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from pathlib import Path
from typing import Any, Literal, TypeVar, Union, get_args, get_origin

import yaml

T = TypeVar("T")

#: refuse files larger than this (a scenario is a few kB; this stops a runaway file early)
MAX_FILE_BYTES = 1 << 20


class SchemaError(ValueError):
    """A YAML file does not fit its schema; the message is one line: ``file:line: field: reason``."""


def _where(src: str, node: yaml.Node | None, path: str) -> str:
    line = f"{node.start_mark.line + 1}" if node is not None else "?"
    return f"{src}:{line}: {path or '<top>'}"


def _one_line(text: str) -> str:
    return " ".join(text.split())


def _fail(src: str, node: yaml.Node | None, path: str, msg: str) -> SchemaError:
    return SchemaError(_one_line(f"{_where(src, node, path)}: {msg}"))


def _scalar(src: str, node: yaml.Node, path: str) -> Any:
    if not isinstance(node, yaml.ScalarNode):
        raise _fail(src, node, path, "expected a single value, got a " + type(node).__name__[:-4].lower())
    return _construct(src, node)


def _construct(src: str, node: yaml.Node) -> Any:
    """The plain Python value of a composed node (safe tags only)."""
    try:
        return yaml.constructor.SafeConstructor().construct_object(node, deep=True)
    except yaml.YAMLError as exc:
        raise SchemaError(f"{src}:{node.start_mark.line + 1}: <yaml>: {_one_line(str(exc))}") from exc


def _convert(tp: Any, node: yaml.Node, src: str, path: str, meta: typing.Mapping[str, Any]) -> Any:
    origin = get_origin(tp)
    if origin in (Union, types.UnionType):
        args = tuple(a for a in get_args(tp) if a is not type(None))
        if isinstance(node, yaml.ScalarNode) and node.tag.endswith(":null"):
            return None
        if len(args) == 1:
            return _convert(args[0], node, src, path, meta)
        errors = []
        for a in args:
            try:
                return _convert(a, node, src, path, meta)
            except SchemaError as exc:
                errors.append(str(exc).rsplit(": ", 1)[-1])
        raise _fail(src, node, path, "; ".join(errors))
    if origin is Literal:
        value = _scalar(src, node, path)
        choices = get_args(tp)
        if value not in choices:
            raise _fail(src, node, path, f"{value!r} is not one of {', '.join(map(repr, choices))}")
        return value
    if origin in (list, tuple):
        if not isinstance(node, yaml.SequenceNode):
            raise _fail(src, node, path, "expected a list")
        args = get_args(tp)
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(node.value) != len(args):
                raise _fail(src, node, path, f"expected {len(args)} items, got {len(node.value)}")
            pairs = enumerate(zip(args, node.value, strict=True))
            return tuple(_convert(a, n, src, f"{path}[{i}]", meta) for i, (a, n) in pairs)
        item = args[0] if args else Any
        items = [_convert(item, n, src, f"{path}[{i}]", meta) for i, n in enumerate(node.value)]
        lo, hi = meta.get("min_items"), meta.get("max_items")
        if lo is not None and len(items) < lo:
            raise _fail(src, node, path, f"needs at least {lo} items, got {len(items)}")
        if hi is not None and len(items) > hi:
            raise _fail(src, node, path, f"allows at most {hi} items, got {len(items)}")
        return tuple(items) if origin is tuple else items
    if dataclasses.is_dataclass(tp) and isinstance(tp, type):
        return _load_dataclass(tp, node, src, path)
    if tp is Any:
        return _construct(src, node)
    value = _scalar(src, node, path)
    if tp is bool:
        if not isinstance(value, bool):
            raise _fail(src, node, path, f"expected true or false, got {value!r}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise _fail(src, node, path, f"expected a string, got {value!r}")
        return value
    if tp in (int, float):
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise _fail(src, node, path, f"expected a number, got {value!r}")
        if tp is int and not isinstance(value, int):
            raise _fail(src, node, path, f"expected a whole number, got {value!r}")
        if not math.isfinite(value):
            raise _fail(src, node, path, f"expected a finite number, got {value!r}")
        lo, hi = meta.get("min"), meta.get("max")
        if lo is not None and value < lo:
            raise _fail(src, node, path, f"{value!r} is below the minimum {lo!r}")
        if hi is not None and value > hi:
            raise _fail(src, node, path, f"{value!r} is above the maximum {hi!r}")
        return tp(value)
    raise TypeError(f"yamlschema: unsupported field type {tp!r} at {path}")


def _load_dataclass(cls: type[T], node: yaml.Node, src: str, path: str) -> T:
    if not isinstance(node, yaml.MappingNode):
        raise _fail(src, node, path, f"expected a mapping of {cls.__name__} fields")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    values: dict[str, Any] = {}
    for key_node, value_node in node.value:
        key = _scalar(src, key_node, path)
        name = key if isinstance(key, str) and key.isidentifier() else repr(key)
        sub = f"{path}.{name}" if path else name
        if key not in fields or not fields[key].init:
            known = ", ".join(n for n, f in fields.items() if f.init)
            raise _fail(src, key_node, sub, f"unknown field (known: {known})")
        if key in values:
            raise _fail(src, key_node, sub, "given twice")
        values[key] = _convert(hints[key], value_node, src, sub, fields[key].metadata)
    for name, f in fields.items():
        if f.init and name not in values and f.default is dataclasses.MISSING and (
            f.default_factory is dataclasses.MISSING
        ):
            raise _fail(src, node, f"{path}.{name}" if path else name, "required field is missing")
    try:
        obj = cls(**values)
    except (ValueError, TypeError) as exc:  # __post_init__ cross-field checks
        raise _fail(src, node, path, str(exc)) from exc
    return obj


def load_text(cls: type[T], text: str, src: str = "<string>") -> T:
    """Parse YAML ``text`` into ``cls``; ``src`` names the source in error messages."""
    try:
        node = yaml.compose(text, Loader=yaml.SafeLoader)
    except yaml.MarkedYAMLError as exc:
        mark, ctx = exc.problem_mark, exc.context_mark
        line = mark.line + 1 if mark is not None else "?"
        what = exc.problem or exc.context or "malformed YAML"
        if ctx is not None and mark is not None and ctx.line != mark.line:
            what += f" ({exc.context or 'started'} at line {ctx.line + 1})"
        raise SchemaError(_one_line(f"{src}:{line}: <yaml>: {what}")) from exc
    except yaml.reader.ReaderError as exc:
        line = text[: exc.position].count("\n") + 1
        what = f"{exc.reason} (character {exc.character!r})"
        raise SchemaError(_one_line(f"{src}:{line}: <yaml>: {what}")) from exc
    except yaml.YAMLError as exc:
        raise SchemaError(_one_line(f"{src}:?: <yaml>: {exc}")) from exc
    except RecursionError:  # PyYAML composes nested collections recursively
        raise SchemaError(f"{src}:?: <yaml>: nested too deep") from None
    if node is None:
        raise SchemaError(f"{src}:1: <top>: the file is empty")
    return _load_dataclass(cls, node, src, "")


def check_number(cls: type, name: str, value: float, where: str) -> float:
    """``value`` for the number field ``name`` of the dataclass ``cls`` (a flag overriding a file's value):
    finite, a whole number for an int field, within the field's ``min`` / ``max``; else SchemaError naming
    ``where`` (e.g. ``--duration``), the value and the range."""
    f = next((f for f in dataclasses.fields(cls) if f.name == name), None)
    if f is None:
        raise TypeError(f"check_number: {cls.__name__} has no field {name!r}")
    lo, hi = f.metadata.get("min"), f.metadata.get("max")
    rng = f" (allowed {lo!r} to {hi!r})" if lo is not None and hi is not None else ""
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise SchemaError(f"{where} {value!r}: expected a finite number{rng}")
    if f.type in (int, "int") and not float(value).is_integer():
        raise SchemaError(f"{where} {value!r}: expected a whole number{rng}")
    if (lo is not None and value < lo) or (hi is not None and value > hi):
        raise SchemaError(f"{where} {value!r}: out of range{rng}")
    return value


def read_bounded(path: Path, max_bytes: int) -> bytes | None:
    """The bytes of the file at ``path``, or None when it holds more than ``max_bytes`` (read no further:
    a device such as /dev/zero or a huge file is never read whole). OSError as ``open`` raises it."""
    with open(path, "rb") as f:
        raw = f.read(max_bytes + 1)
    return None if len(raw) > max_bytes else raw


class TextFileError(ValueError):
    """A text file that cannot be taken: ``line`` (1-based, 0 = the whole file) and the reason."""

    def __init__(self, line: int, reason: str) -> None:
        super().__init__(reason)
        self.line, self.reason = line, reason


def read_text_bounded(path: Path, max_bytes: int) -> str:
    """The UTF-8 text of the file at ``path``, read within ``max_bytes``; else TextFileError for a file that
    cannot be read (line 0, "cannot read: " and the reason), over the bound, not UTF-8, or holding a NUL byte
    (with the line)."""
    try:
        raw = read_bounded(path, max_bytes)
    except OSError as exc:
        raise TextFileError(0, f"cannot read: {exc.strerror or exc}") from exc
    if raw is None:
        raise TextFileError(0, f"larger than the {max_bytes} bytes allowed")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise TextFileError(raw[: exc.start].count(b"\n") + 1, f"not UTF-8 text (byte {exc.start})") from None
    if "\x00" in text:
        raise TextFileError(text[: text.index("\x00")].count("\n") + 1, "binary data (a NUL byte)")
    return text


def load_file(cls: type[T], path: str | Path) -> T:
    """Read and parse the YAML file at ``path`` into ``cls`` (see :func:`load_text`)."""
    p = Path(path)
    try:
        text = read_text_bounded(p, MAX_FILE_BYTES)
    except TextFileError as exc:
        raise SchemaError(f"{p}:{exc.line or '?'}: <file>: {exc.reason}") from exc
    return load_text(cls, text, str(p))
