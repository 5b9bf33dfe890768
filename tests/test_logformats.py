"""Tests of dbc/logs.py and the tools reading through it: every log format python-can has, round trips of a
run's log through each, the tools on converted logs, corrupt and binary input, ``cangrip run --log``.

The truth for a run's frames is python-can's own candump -L reader (``can.CanutilsLogReader``) on the run.log
``cangrip run`` wrote; every converted file is written and read by the real writers and readers (python-can's
for ASC, BLF, TRC, CSV, SQLite, MF4; this project's for candump -L and classic candump).
"""

from __future__ import annotations

import io
import itertools
import re
from collections.abc import Iterator
from pathlib import Path

import can
import pytest

from cangrip.dbc.candump import LogError, LogFrame, parse_classic_line
from cangrip.dbc.logs import FORMATS, LogReadError, open_log, write_log
from cangrip.hil_sim import cli

#: per format: the largest timestamp error after a round trip, s, and whether stamps are relative to the
#: first frame (the format's resolution, docs/replay.md's table)
RESOLUTION = {"candump": (0.5e-6, False), "classic": (0.5e-6, False), "asc": (0.5e-6, True),
              "blf": (1.5e-9, True), "trc": (0.5e-6, False), "csv": (0.0, False), "db": (0.0, False),
              "mf4": (0.5e-6, False)}


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A quick run's output folder, written with ``--log field.blf`` beside run.log."""
    out = tmp_path_factory.mktemp("logs") / "run"
    assert cli.main(["run", "quick", "--out", str(out), "--no-plot", "--no-progress", "--log", "field.blf"]) == 0
    return out


@pytest.fixture(scope="module")
def truth(run_dir: Path) -> list[can.Message]:
    with can.CanutilsLogReader(str(run_dir / "run.log")) as reader:
        return list(reader)


def _frames(path: Path | str) -> list[can.Message]:
    return [e.msg for e in open_log(path) if isinstance(e, LogFrame)]


def _same_frames(got: list[can.Message], want: list[can.Message], name: str) -> None:
    tol, relative = RESOLUTION[name]
    assert len(got) == len(want)
    for a, b in zip(got, want, strict=True):
        assert (a.arbitration_id, a.is_extended_id, a.is_remote_frame, a.is_error_frame, a.is_fd, a.dlc,
                bytes(a.data)) == (b.arbitration_id, b.is_extended_id, b.is_remote_frame, b.is_error_frame,
                                   b.is_fd, b.dlc, bytes(b.data))
    t0a, t0b = (got[0].timestamp, want[0].timestamp) if relative else (0.0, 0.0)
    worst = max(abs((a.timestamp - t0a) - (b.timestamp - t0b)) for a, b in zip(got, want, strict=True))
    assert worst <= tol + 1e-12, f"{name}: timestamps off by {worst:.3g} s"


@pytest.mark.parametrize("name", list(FORMATS))
def test_a_run_log_round_trips_through_every_format(run_dir: Path, truth: list[can.Message], tmp_path: Path,
                                                     name: str) -> None:
    fmt = FORMATS[name]
    if fmt.needs:
        pytest.importorskip(fmt.needs)
    path = tmp_path / f"conv{fmt.ext}"
    result = write_log(_frames(run_dir / "run.log"), path)
    assert result.written == len(truth) and not result.dropped
    reader = open_log(path)
    items = list(reader)
    assert reader.format is not None and reader.format.name == name
    assert not [e for e in items if isinstance(e, LogError)]
    _same_frames([e.msg for e in items if isinstance(e, LogFrame)], truth, name)


MIXED = [
    can.Message(timestamp=1.0, arbitration_id=0x123, data=b"\x01\x02\x03", is_extended_id=False),
    can.Message(timestamp=1.000250, arbitration_id=0x1ABCDEF0, data=bytes(range(8)), is_extended_id=True),
    can.Message(timestamp=1.5, arbitration_id=0x0C4, is_remote_frame=True, dlc=5, is_extended_id=False),
    can.Message(timestamp=1.75, arbitration_id=0x80, data=bytes(8), is_error_frame=True, dlc=8),
    can.Message(timestamp=2.0, arbitration_id=0x321, data=bytes(range(12)), is_fd=True, bitrate_switch=True,
                is_extended_id=False),
]
#: what each format keeps of MIXED (indices), and what it does not hold (write_log's dropped reasons)
KEPT = {"candump": ([0, 1, 2, 3, 4], {}), "classic": ([0, 1, 2, 3, 4], {}), "asc": ([0, 1, 2, 4], {}),
        "blf": ([0, 1, 2, 3, 4], {}), "mf4": ([0, 1, 2, 3, 4], {}),
        "trc": ([0, 1], {"error frame": 1, "remote frame": 1, "CAN FD frame": 1}),
        "csv": ([0, 1, 2, 3], {"CAN FD frame": 1}), "db": ([0, 1, 2, 3], {"CAN FD frame": 1})}


@pytest.mark.parametrize("name", list(FORMATS))
def test_flags_dlc_and_fd_survive_where_the_format_holds_them(tmp_path: Path, name: str) -> None:
    fmt = FORMATS[name]
    if fmt.needs:
        pytest.importorskip(fmt.needs)
    path = tmp_path / f"mixed{fmt.ext}"
    result = write_log(MIXED, path)
    kept, dropped = KEPT[name]
    assert dict(result.dropped) == dropped and result.written == len(MIXED) - sum(dropped.values())
    got = _frames(path)
    if name == "asc":  # an ASC error frame keeps no id and no data: only that it was one, and when
        errs = [m for m in got if m.is_error_frame]
        assert len(errs) == 1 and abs(errs[0].timestamp - (MIXED[3].timestamp - MIXED[0].timestamp)) < 1e-6
        got = [m for m in got if not m.is_error_frame]
    _same_frames(got, [MIXED[i] for i in kept], name)
    if name in ("candump", "blf", "asc", "mf4"):
        fd = next(m for m in got if m.is_fd)
        assert fd.bitrate_switch and not fd.error_state_indicator


def test_classic_candump_as_candump_prints_it_is_read() -> None:
    """Lines in the shapes can-utils' candump prints (lib.c snprintf_long_canframe, candump.c)."""
    text = [" (1436509052.249713)  vcan0  123   [4]  DE AD BE EF",
            "  can1  12345678   [2]  11 22   '.\"'",
            "  vcan0  0C4   [5]  remote request",
            "  vcan0  RX B E  321  [12]  00 01 02 03 04 05 06 07 08 09 0A 0B",
            "  vcan0  20000080   [8]  00 00 00 00 00 00 00 00   ERRORFRAME",
            "\tbus-error",
            "",
            "  vcan0  123   [3]  11 22"]
    items = list(open_log(text))
    frames = [e for e in items if isinstance(e, LogFrame)]
    errors = [e for e in items if isinstance(e, LogError)]
    assert [f.line_no for f in frames] == [1, 2, 3, 4, 5] and [e.line_no for e in errors] == [8]
    assert "[3] but 2 data bytes" in errors[0].reason
    m = [f.msg for f in frames]
    assert (m[0].timestamp, m[0].arbitration_id, bytes(m[0].data)) == (1436509052.249713, 0x123, b"\xde\xad\xbe\xef")
    assert frames[1].interface == "can1" and m[1].is_extended_id and m[1].timestamp == 0.0
    assert m[2].is_remote_frame and m[2].dlc == 5
    assert m[3].is_fd and m[3].bitrate_switch and m[3].error_state_indicator and len(m[3].data) == 12
    assert m[4].is_error_frame and m[4].arbitration_id == 0x80
    with pytest.raises(ValueError, match="3 \\(standard\\) or 8"):
        parse_classic_line("  vcan0  1234   [1]  00")


def _decoded(argv: list[str], capsys: pytest.CaptureFixture[str]) -> list[str]:
    """cangrip decode's frame lines without the line/record number, the timestamp and the channel."""
    assert cli.main(["decode", *argv]) == 0
    out = capsys.readouterr().out.splitlines()
    body = [re.sub(r"^(line|record) \d+: [0-9.]+ \S+ ", "", line) for line in out[:-1]]
    assert all(not b.startswith(("line ", "record ")) for b in body)
    return [*body, out[-1]]


def test_decode_of_asc_blf_trc_made_from_a_run_decodes_the_same_frames(
        run_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    want = _decoded([str(run_dir / "run.log")], capsys)
    assert len(want) > 3000 and "0 rejected" in want[-1]
    frames = _frames(run_dir / "run.log")
    for ext in (".asc", ".trc", ".txt", ".csv"):
        write_log(frames, tmp_path / f"conv{ext}")
    for path in [run_dir / "field.blf", *(tmp_path / f"conv{e}" for e in (".asc", ".trc", ".txt", ".csv"))]:
        assert _decoded([str(path)], capsys) == want, path.name
    monkey_stdin = io.StringIO((tmp_path / "conv.asc").read_text())
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr("sys.stdin", monkey_stdin)
        assert _decoded(["-"], capsys) == want  # an ASC file on standard input, found by its header


def test_diff_of_a_run_log_and_its_blf_reports_no_difference(run_dir: Path,
                                                             capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["diff", str(run_dir / "run.log"), str(run_dir / "field.blf"), "--all"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[-1].endswith("no signal out of tolerance") and " 0 bad lines" in out[-1]


def test_run_log_flag_adds_the_file_and_keeps_run_log(run_dir: Path, truth: list[can.Message]) -> None:
    assert {"field.blf", "report.json", "run.log", "scenario.yaml"} <= {p.name for p in run_dir.iterdir()}
    assert not [p for p in run_dir.iterdir() if p.name.startswith(".partial-")]
    _same_frames(_frames(run_dir / "field.blf"), truth, "blf")


@pytest.mark.parametrize(("name", "needle"), [("x.foo", "unknown log extension '.foo'"),
                                              ("sub/x.asc", "without a folder"),
                                              ("run.log", "the run writes that file itself"),
                                              ("noext", "unknown log extension")])
def test_run_log_flag_refuses_a_bad_name_before_anything_runs(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                              name: str, needle: str) -> None:
    out = tmp_path / "never"
    assert cli.main(["run", "quick", "--out", str(out), "--no-plot", "--log", name]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and needle in err[0] and not out.exists()


# ---------------------------------------------------------------------------------------- bad input


def test_truncated_blf_gives_its_frames_then_names_the_record_where_it_was_cut(
        run_dir: Path, tmp_path: Path, truth: list[can.Message], capsys: pytest.CaptureFixture[str]) -> None:
    data = (run_dir / "field.blf").read_bytes()
    cut = tmp_path / "cut.blf"
    cut.write_bytes(data[: len(data) // 2])
    items = list(open_log(cut))
    frames = [e for e in items if isinstance(e, LogFrame)]
    assert isinstance(items[-1], LogError) and "truncated" in items[-1].reason
    assert items[-1].unit == "record" and items[-1].line_no == len(frames) + 1
    assert 0 < len(frames) < len(truth)
    _same_frames([f.msg for f in frames], truth[: len(frames)], "blf")
    assert cli.main(["decode", str(cut)]) == 0  # the frames before the cut are decoded, the cut is named
    assert f"record {len(frames) + 1}: MALFORMED RECORD (Vector BLF: truncated" in capsys.readouterr().out
    header_only = tmp_path / "header.blf"  # the file header, no frame: the cut named, then no frame (exit 1)
    header_only.write_bytes(data[:144])
    assert cli.main(["decode", str(header_only)]) == 1
    out, err = capsys.readouterr()
    assert "record 1: MALFORMED RECORD (Vector BLF: truncated" in out and "no CAN frame in it" in err
    stub = tmp_path / "stub.blf"  # not even a whole file header: no BLF file at all (exit 2)
    stub.write_bytes(data[:40])
    assert cli.main(["decode", str(stub)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "stub.blf: not a Vector BLF (binary) file" in err[0]


def test_a_corrupt_line_in_asc_trc_csv_is_named_and_the_rest_is_read(run_dir: Path, tmp_path: Path,
                                                                      truth: list[can.Message]) -> None:
    frames = _frames(run_dir / "run.log")[:40]
    corrupt = {".asc": " 0.000100 1  ZZZ             Rx   d 3 00 00 00", ".trc": "     17         0.002 DT  1 "
               "    004E Rx -  3    GG 00 00", ".csv": "0.5,0x2e,0,0"}
    for ext, bad in corrupt.items():
        path = tmp_path / f"c{ext}"
        write_log(frames, path)
        lines = path.read_text().splitlines()
        first_frame = next(i for i, e in enumerate(open_log(path)) if isinstance(e, LogFrame))
        at = [e.line_no for e in open_log(path) if isinstance(e, LogFrame)][first_frame + 10]
        lines.insert(at, bad)  # after the 11th frame: the corrupt line is line at + 1
        path.write_text("\n".join(lines) + "\n")
        items = list(open_log(path))
        errors = [e for e in items if isinstance(e, LogError)]
        assert [(e.line_no, e.line) for e in errors] == [(at + 1, bad.strip())], ext
        _same_frames([e.msg for e in items if isinstance(e, LogFrame)], truth[:40], ext[1:])


def test_garbage_asc_is_no_frame_exit_1(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "garbage.asc"
    path.write_text("date Mon Jan 01 00:00:00.000 2024\nthe quick brown fox\n 1.0 jumps over\n" * 20)
    assert cli.main(["decode", str(path)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no CAN frame in it (read as Vector ASC" in err[0]


def test_a_binary_file_where_text_is_expected_is_one_line_exit_2(run_dir: Path, tmp_path: Path,
                                                                  capsys: pytest.CaptureFixture[str]) -> None:
    fake = tmp_path / "field.log"
    fake.write_bytes((run_dir / "field.blf").read_bytes())
    runs = [["decode", str(fake)], ["diff", str(run_dir / "run.log"), str(fake)],
            ["replay", str(fake), "--bus", "virtual:logs-binary", "--fast"],
            ["replay", str(fake), "--drive", "--out", str(tmp_path / "drv")]]
    for argv in runs:
        assert cli.main(argv) == 2, argv
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and f"{fake}: a binary file, not a text log (it is Vector BLF" in err[0], argv
    assert not (tmp_path / "drv").exists()
    with pytest.raises(LogReadError, match="cannot be read from a stream"):
        list(open_log(io.StringIO("x"), fmt="blf"))


def test_readers_stream_the_log(run_dir: Path) -> None:
    """The first frames come out before the source ends: an endless ASC / TRC / candump stream is read lazily."""
    path = run_dir / "stream.asc"
    write_log(_frames(run_dir / "run.log")[:3], path)
    head = path.read_text().splitlines(keepends=True)[:-1]  # without "End TriggerBlock"
    body = [line for line in head if line.startswith(" ") and "Start" not in line]

    def endless() -> Iterator[str]:
        yield from head
        yield from itertools.cycle(body)

    got = list(itertools.islice(open_log(endless(), fmt="asc"), 1000))
    assert len(got) == 1000 and all(isinstance(e, LogFrame) for e in got)
    line = "(0000000001.000000) vcan0 001#00000000\n"
    assert len(list(itertools.islice(open_log(itertools.repeat(line)), 1000))) == 1000
