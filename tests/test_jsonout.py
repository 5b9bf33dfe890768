"""Strict JSON out of results: NaN and infinities become null, and the report says where."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass

import numpy as np

from cangrip.hil_sim.jsonout import dumps_strict, to_jsonable


@dataclass
class _Fig:
    rms_m: float
    worst: tuple[float, ...]


def test_non_finite_values_are_null_and_listed_by_path() -> None:
    report = {"object": _Fig(rms_m=math.inf, worst=(1.0, math.nan)), "series": np.array([0.5, -np.inf]), "n": 3}
    text = dumps_strict(report)
    value = json.loads(text, parse_constant=lambda c: (_ for _ in ()).throw(AssertionError(c)))  # no NaN/Infinity
    assert value["object"] == {"rms_m": None, "worst": [1.0, None]} and value["series"] == [0.5, None]
    assert value["n"] == 3
    assert value["non_finite"] == ["object.rms_m: inf", "object.worst[1]: nan", "series[1]: -inf"]


def test_finite_values_are_unchanged_and_the_list_is_empty() -> None:
    assert json.loads(dumps_strict({"a": 1.5, "b": [1, 2]})) == {"a": 1.5, "b": [1, 2], "non_finite": []}
    assert to_jsonable({"x": math.nan}) == {"x": None}


def test_non_finite_paths_through_dataclasses_dicts_sequences_and_arrays() -> None:
    """Every non-finite leaf is named by its path, written out by hand here: fields and keys with a dot,
    indices in brackets, numpy arrays and scalars like lists and floats."""
    import dataclasses

    import numpy as np

    @dataclasses.dataclass
    class Leaf:
        x: float
        y: list[object]
        z: dict[str, object]

    bad: list[str] = []
    out = to_jsonable({"a": Leaf(float("nan"), [1.0, float("inf"), np.float64("nan"), 3],
                                 {"k": (float("-inf"),), "d": np.array([1.0, np.nan])})}, bad)
    assert out == {"a": {"x": None, "y": [1.0, None, None, 3], "z": {"k": [None], "d": [1.0, None]}}}
    assert bad == ["a.x: nan", "a.y[1]: inf", "a.y[2]: nan", "a.z.k[0]: -inf", "a.z.d[1]: nan"]
