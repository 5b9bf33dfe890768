"""The caches that make `cangrip run` start fast are correct: the parsed-DBC cache, numba's kernel cache, and
the report made from the frames kept in memory instead of from run.log read again."""

from __future__ import annotations

import asyncio
import dataclasses
import json
import os
import shutil
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import can
import cantools
import pytest

from cangrip.dbc import codec
from cangrip.hil_sim import cli
from cangrip.hil_sim.jsonout import dumps_strict
from cangrip.hil_sim.launcher import run_inprocess
from cangrip.hil_sim.plant.plant import c_kernel_available
from cangrip.hil_sim.report import build_report, log_from_frames, read_run_log
from cangrip.hil_sim.scenario import BusFault, load_scenario

ROOT = Path(__file__).resolve().parent.parent


# ------------------------------------------------------------------------------------------ the DBC cache
@pytest.fixture
def dbc_copy(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[Path]:
    """A copy of gripper.dbc, the DBC cache in tmp_path/cache, and no Protocol remembered in the process."""
    monkeypatch.setenv(codec.CACHE_DIR_ENV, str(tmp_path / "cache"))
    path = tmp_path / "copy.dbc"
    shutil.copyfile(codec.DEFAULT_DBC, path)
    codec._load.cache_clear()
    yield path
    codec._load.cache_clear()


def entries(folder: Path) -> list[Path]:
    return sorted((folder / "dbc").glob("*.pickle")) if (folder / "dbc").is_dir() else []


def cantools_parse(path: Path) -> codec.Protocol:
    """The independent truth: the Protocol of a fresh cantools parse of the file, no cache involved."""
    return codec.Protocol(cantools.database.load_file(str(path), database_format="dbc", strict=True), path)


def same_tables(a: codec.Protocol, b: codec.Protocol) -> bool:
    return (a.messages == b.messages and a._by_id == b._by_id and a.control_period_s == b.control_period_s
            and a.bitrate == b.bitrate and a.max_fingers == b.max_fingers)


def test_a_loaded_dbc_is_cached_and_read_back_without_parsing(dbc_copy: Path, tmp_path: Path,
                                                               monkeypatch: pytest.MonkeyPatch) -> None:
    first = codec.load_protocol(dbc_copy)
    assert len(entries(tmp_path / "cache")) == 1
    assert same_tables(first, cantools_parse(dbc_copy))
    codec._load.cache_clear()

    def no_parse(*_a: object, **_k: object) -> None:
        raise AssertionError("parsed again")

    monkeypatch.setattr(cantools.database, "load", no_parse)
    second = codec.load_protocol(dbc_copy)
    assert second is not first and same_tables(second, first)
    assert second.path == dbc_copy.resolve()
    frame = first.encoder("TipTarget", 2).encode({"X": 0.01, "Y": -0.02, "Phi": None})
    assert second.decode(frame) == first.decode(frame)


def test_an_edited_dbc_is_parsed_again_and_replaces_its_entry(dbc_copy: Path, tmp_path: Path) -> None:
    codec.load_protocol(dbc_copy)
    old = entries(tmp_path / "cache")
    text = dbc_copy.read_text(encoding="cp1252")
    edited = text.replace("SG_ Theta : 32|16@1- (0.0001,0) [-3.2767|3.2767]",
                          "SG_ Theta : 32|16@1- (0.0002,0) [-3.2767|3.2767]")
    assert edited != text
    dbc_copy.write_text(edited, encoding="cp1252")
    codec._load.cache_clear()
    proto = codec.load_protocol(dbc_copy)
    theta = next(s for s in proto.info("ObjectPose").signals if s.name == "Theta")
    assert theta.scale == 0.0002
    assert same_tables(proto, cantools_parse(dbc_copy))
    new = entries(tmp_path / "cache")
    assert len(new) == 1 and new != old  # the old version's entry is gone


def test_the_cache_keeps_the_newest_dbcs_only(dbc_copy: Path, tmp_path: Path) -> None:
    for k in range(codec._CACHE_KEEP + 3):
        other = tmp_path / f"other-{k}.dbc"
        shutil.copyfile(dbc_copy, other)
        codec.load_protocol(other)
    kept = entries(tmp_path / "cache")
    assert len(kept) == codec._CACHE_KEEP
    assert any(e.name.startswith(f"other-{codec._CACHE_KEEP + 2}-") for e in kept)  # the last one written


def test_a_corrupt_entry_is_a_miss_and_is_rewritten(dbc_copy: Path, tmp_path: Path) -> None:
    codec.load_protocol(dbc_copy)
    (entry,) = entries(tmp_path / "cache")
    entry.write_bytes(b"not a pickle")
    codec._load.cache_clear()
    assert same_tables(codec.load_protocol(dbc_copy), cantools_parse(dbc_copy))
    assert entry.read_bytes() != b"not a pickle"


def test_a_cache_folder_that_cannot_be_made_only_costs_the_parse(dbc_copy: Path, tmp_path: Path,
                                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    monkeypatch.setenv(codec.CACHE_DIR_ENV, str(blocker / "cache"))  # under a regular file: even root cannot
    assert same_tables(codec.load_protocol(dbc_copy), cantools_parse(dbc_copy))


def test_an_empty_cache_variable_turns_the_cache_off(dbc_copy: Path, tmp_path: Path,
                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(codec.CACHE_DIR_ENV, "")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    codec.load_protocol(dbc_copy)
    assert not (tmp_path / "xdg").exists() and not (tmp_path / "home").exists()


def test_a_bad_dbc_is_still_one_clear_error(dbc_copy: Path) -> None:
    dbc_copy.write_text("BO_ not a dbc\n", encoding="cp1252")
    with pytest.raises(codec.DbcError, match="not a valid DBC"):
        codec.load_protocol(dbc_copy)


# ------------------------------------------------------------------------------------- the kernel cache
PLANT_TICKS = """
import json, sys
from cangrip.hil_sim.plant import _kernel
from cangrip.hil_sim.plant_map import build_plant
from cangrip.hil_sim.scenario import BusFault, load_scenario
plant = build_plant(load_scenario("default"))[0]
assert plant.kernel == sys.argv[1], plant.kernel
for _ in range(5):
    plant._integrate()
st = _kernel.integrate.stats
print(json.dumps({"q": plant.q.tolist(), "qd": plant.qd.tolist(), "pose": plant.obj_pose.tolist(),
                  "cache": type(_kernel.integrate._cache).__name__,
                  "hits": sum(st.cache_hits.values()), "misses": sum(st.cache_misses.values())}))
"""


def plant_ticks(env: dict[str, str], kernel: str = "numba") -> dict[str, object]:
    env = dict(os.environ, PYTHONPATH=str(ROOT), CANGRIP_KERNEL=kernel, **env)
    p = subprocess.run([sys.executable, "-c", PLANT_TICKS, kernel], env=env,
                       capture_output=True, text=True, timeout=600, check=False)
    assert p.returncode == 0, p.stderr[-2000:]
    out: dict[str, object] = json.loads(p.stdout.strip().splitlines()[-1])
    return out


@pytest.mark.slow
def test_the_kernel_is_compiled_once_cached_and_runs_without_a_writable_cache(tmp_path: Path) -> None:
    """A fresh numba cache folder: the first process compiles and writes it, the second loads it; with no
    writable folder at all the kernel is compiled in memory. All three step the plant alike (numba's kernel,
    forced by CANGRIP_KERNEL=numba; the C kernel, where it is built, steps it alike too, calling no numba
    kernel)."""
    env = {"NUMBA_CACHE_DIR": str(tmp_path / "numba")}
    first = plant_ticks(env)
    assert first["misses"] == 1 and first["hits"] == 0
    assert list((tmp_path / "numba").rglob("*.nbi")), "no index written"
    second = plant_ticks(env)
    assert second["hits"] == 1 and second["misses"] == 0
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    nowhere = plant_ticks({"NUMBA_CACHE_DIR": str(blocker / "numba"),
                           "NUMBA_CACHE_LOCATOR_CLASSES": "UserProvidedCacheLocator"})  # no fallback folder
    assert nowhere["cache"] == "NullCache"
    runs = [second, nowhere]
    if c_kernel_available():
        ck = plant_ticks({"NUMBA_CACHE_DIR": str(tmp_path / "numba-c")}, kernel="c")
        assert ck["hits"] == ck["misses"] == 0  # numba's kernel never called
        runs.append(ck)
    for run in runs:
        assert (run["q"], run["qd"], run["pose"]) == (first["q"], first["qd"], first["pose"])


# ----------------------------------------------------------------------------------- report from memory
def test_the_report_from_the_kept_frames_equals_the_report_from_the_log(tmp_path: Path) -> None:
    sc = load_scenario("quick")
    frames: list[can.Message] = []
    summaries, wall = asyncio.run(run_inprocess(sc, tmp_path, progress=False, frames=frames))
    from_log = read_run_log(tmp_path / "run.log", sc)
    from_memory = log_from_frames(frames, sc)
    assert from_log.frames == len((tmp_path / "run.log").read_text().splitlines()) == len(frames) > 0
    assert from_memory == from_log
    report = {k: build_report(sc, log, wall_s=wall, summaries=summaries) for k, log in
              (("log", from_log), ("memory", from_memory))}
    assert dumps_strict(report["memory"]) == dumps_strict(report["log"])


def test_cangrip_runs_report_json_is_the_report_of_its_log(tmp_path: Path) -> None:
    out = tmp_path / "out"
    assert cli.main(["run", "quick", "--out", str(out), "--no-progress", "--no-plot"]) == 0
    written = json.loads((out / "report.json").read_text())
    sc = load_scenario(out / "scenario.yaml")
    again = json.loads(dumps_strict(build_report(sc, read_run_log(out / "run.log", sc), wall_s=written["wall_s"],
                                                 summaries=written["nodes"], mode=written["mode"])))
    # report.json's nodes no longer carry the host's plan in force (it is in series.csv), so the figures
    # against it cannot be rebuilt from report.json alone: every other figure must be the log's
    plan = ("plan_rms_error_m", "plan_max_error_m")
    assert {k: v for k, v in written["object"].items() if k not in plan} == again.pop("object")
    assert {k: v for k, v in written.items() if k not in ("complete", "series", "object")} == again


def test_frames_are_not_kept_for_a_run_with_bus_faults(tmp_path: Path) -> None:
    """Such a run's log is written by hil_sim.reliability: asking for its frames is an error, not an empty list."""
    sc = dataclasses.replace(load_scenario("quick"), bus_faults=[BusFault(kind="drop", node="finger1", rate=0.1)])
    with pytest.raises(ValueError, match="bus faults"):
        asyncio.run(run_inprocess(sc, tmp_path, progress=False, frames=[]))
