"""Plain, strict JSON values from the project's results (dataclasses, enums, numpy values, containers).

JSON has no NaN or infinity: a non-finite number becomes ``null``, and its path is added to the list the
caller passes as ``non_finite`` (a report says which figures had no finite value, instead of writing
``Infinity``, which is not JSON).
"""

from __future__ import annotations

import dataclasses
import enum
import json
import math
from typing import Any

__all__ = ["dumps_strict", "to_jsonable"]


def to_jsonable(obj: Any, non_finite: list[str] | None = None, path: str = "") -> Any:
    """Dataclasses, enums, numpy values and containers -> plain JSON values; a non-finite float -> None,
    its path (``a.b[2]``) appended to ``non_finite`` when given."""
    return _convert(obj, non_finite, path)


#: a value's path, built only when a non-finite value needs it: a str (the root's) or (parent, ".", key) /
#: (parent, "[", index)
_Path = Any


def _path_str(path: _Path) -> str:
    if isinstance(path, str):
        return path
    parent, kind, key = path
    head = _path_str(parent)
    return f"{head}.{key}".lstrip(".") if kind == "." else f"{head}[{key}]"


def _convert(obj: Any, non_finite: list[str] | None, path: _Path) -> Any:
    t = type(obj)
    if t is float:  # the common leaves first, by exact type (an IntEnum or numpy scalar is not one)
        if math.isfinite(obj):
            return obj
        if non_finite is not None:
            non_finite.append(f"{_path_str(path)}: {obj}")
        return None
    if t is int or t is str or t is bool or obj is None:
        return obj
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: _convert(getattr(obj, f.name), non_finite, (path, ".", f.name))
                for f in dataclasses.fields(obj)}
    if isinstance(obj, enum.Enum):
        return obj.name.lower() if isinstance(obj.name, str) else obj.value
    if isinstance(obj, dict):
        return {str(_convert(k, None, "")): _convert(v, non_finite, (path, ".", k)) for k, v in obj.items()}
    if isinstance(obj, list | tuple | set | frozenset):
        return [_convert(v, non_finite, (path, "[", i)) for i, v in enumerate(obj)]
    if hasattr(obj, "tolist"):
        return _convert(obj.tolist(), non_finite, path)
    if isinstance(obj, float) and not math.isfinite(obj):
        if non_finite is not None:
            non_finite.append(f"{_path_str(path)}: {obj}")
        return None
    if isinstance(obj, float | int | str | bool):
        return obj
    return str(obj)


def dumps_strict(obj: Any, **kw: Any) -> str:
    """``json.dumps`` of :func:`to_jsonable` (``allow_nan=False``); a mapping gains ``"non_finite"``: the
    paths of the values written as null because they were NaN or infinite (empty when none)."""
    bad: list[str] = []
    value = to_jsonable(obj, bad)
    if isinstance(value, dict):
        value["non_finite"] = bad
    return json.dumps(value, allow_nan=False, **kw)
