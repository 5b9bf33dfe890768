"""Scenario files: shipped ones load, malformed ones fail with FILE:LINE: FIELD: reason and nothing else."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cangrip.hil_sim.scenario import Scenario, builtin_scenarios, load_scenario
from cangrip.hil_sim.yamlschema import SchemaError, load_file, load_text

ERROR_RE = re.compile(r"^[^\n]+:(\d+|\?): [^\n]+: [^\n]+$")


def test_every_shipped_scenario_loads() -> None:
    names = builtin_scenarios()
    assert "default" in names
    for name in names:
        sc = load_scenario(name)
        assert isinstance(sc, Scenario)
        for f in sc.faults:
            assert 1 <= f.finger <= sc.fingers.count


def test_empty_mapping_is_all_defaults() -> None:
    assert load_text(Scenario, "{}") == Scenario()


@pytest.mark.parametrize(
    ("text", "line", "field", "words"),
    [
        ("duration_s: -1\n", 1, "duration_s", "below the minimum"),
        ("name: x\nfingers:\n  count: 9\n", 3, "fingers.count", "above the maximum"),
        ("faults:\n  - {at_s: 1, kind: seizee, finger: 1}\n", 2, "faults[0].kind", "is not one of"),
        ("seed: 1\nfoo: 1\n", 2, "foo", "unknown field"),
        ("duration_s: .nan\n", 1, "duration_s", "finite"),
        ("duration_s: fast\n", 1, "duration_s", "expected a number"),
        ("fingers: 3\n", 1, "fingers", "expected a mapping"),
        ("faults:\n  - {kind: seize, finger: 1}\n", 2, "faults[0].at_s", "required field is missing"),
        ("seed: 1\nseed: 2\n", 2, "seed", "given twice"),
        ("object:\n  size_m: [1, 2, 3]\n", 2, "object.size_m", "expected 2 items"),
        ("gravity: 1\n", 1, "gravity", "true or false"),
        ("fingers: {count: 2.5}\n", 1, "fingers.count", "whole number"),
    ],
)
def test_malformed_field_names_line_and_field(text: str, line: int, field: str, words: str) -> None:
    with pytest.raises(SchemaError) as info:
        load_text(Scenario, text, "bad.yaml")
    msg = str(info.value)
    assert msg.startswith(f"bad.yaml:{line}: {field}: "), msg
    assert words in msg
    assert "\n" not in msg


def test_yaml_syntax_error_names_line() -> None:
    with pytest.raises(SchemaError, match=r"^s\.yaml:4: <yaml>: .*at line 3\)$"):
        load_text(Scenario, "name: a\nseed: 1\nfingers: {count: 3\n", "s.yaml")


def test_bad_files(tmp_path: Path) -> None:
    missing = tmp_path / "nope.yaml"
    with pytest.raises(SchemaError, match=r"nope\.yaml:\?: <file>: cannot read"):
        load_file(Scenario, missing)
    binary = tmp_path / "bin.yaml"
    binary.write_bytes(b"name: a\n\x00\x01\x02garbage")
    with pytest.raises(SchemaError, match=r"bin\.yaml:2: <file>: binary"):
        load_file(Scenario, binary)
    latin = tmp_path / "latin.yaml"
    latin.write_bytes(b"name: a\ndescription: caf\xe9\n")
    with pytest.raises(SchemaError, match=r"latin\.yaml:2: <file>: not UTF-8"):
        load_file(Scenario, latin)
    empty = tmp_path / "empty.yaml"
    empty.write_text("")
    with pytest.raises(SchemaError, match=r"empty\.yaml:1: <top>: the file is empty"):
        load_file(Scenario, empty)
    huge = tmp_path / "huge.yaml"
    huge.write_text("description: " + "x" * (2 << 20) + "\n")
    with pytest.raises(SchemaError, match="larger than"):
        load_file(Scenario, huge)


@settings(max_examples=400, deadline=None)
@given(st.one_of(st.text(max_size=300), st.binary(max_size=300).map(lambda b: b.decode("latin-1"))))
def test_fuzz_loader_raises_only_schema_errors(text: str) -> None:
    try:
        load_text(Scenario, text, "fuzz.yaml")
    except SchemaError as exc:
        assert ERROR_RE.match(str(exc)), str(exc)


@settings(max_examples=300, deadline=None)
@given(
    st.dictionaries(
        st.sampled_from(["duration_s", "seed", "mode", "fingers", "faults", "gravity", "object", "zz"]),
        st.recursive(
            st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=5),
            lambda inner: st.lists(inner, max_size=3)
            | st.dictionaries(st.text(max_size=4), inner, max_size=3),
            max_leaves=6,
        ),
        max_size=5,
    )
)
def test_fuzz_structured_values(doc: dict[str, object]) -> None:
    import yaml

    try:
        sc = load_text(Scenario, yaml.safe_dump(doc), "fuzz.yaml")
    except SchemaError as exc:
        assert ERROR_RE.match(str(exc)), str(exc)
    else:
        assert isinstance(sc, Scenario)


def test_unsafe_tag_is_refused() -> None:
    with pytest.raises(SchemaError, match=r"^t\.yaml:1: <yaml>: .*python/object"):
        load_text(Scenario, "name: !!python/object:os.system x\n", "t.yaml")


def test_trajectory_file_is_relative_to_the_scenario_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    (tmp_path / "sub").mkdir()
    sc_path = tmp_path / "sub" / "s.yaml"
    sc_path.write_text("trajectory: {kind: file, path: paths/traj.csv}\n")
    monkeypatch.chdir(tmp_path)  # run from elsewhere
    sc = load_scenario(sc_path)
    assert sc.trajectory.path == str(tmp_path / "sub" / "paths" / "traj.csv")
    absolute = tmp_path / "abs.yaml"
    absolute.write_text(f"trajectory: {{kind: file, path: {tmp_path / 'x.csv'}}}\n")
    assert load_scenario(absolute).trajectory.path == str(tmp_path / "x.csv")


def test_an_endless_scenario_file_is_refused_after_the_bound() -> None:
    with pytest.raises(SchemaError, match=r"/dev/zero:\?: <file>: larger than the \d+ bytes allowed"):
        load_file(Scenario, "/dev/zero")
