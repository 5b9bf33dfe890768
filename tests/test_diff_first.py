"""`cangrip diff` leads with the first divergence: two real runs that differ from a known tick, events
compared as multisets within a tick window, the simulated clock, strict JSON."""

from __future__ import annotations

import json
import random
from pathlib import Path
from typing import Any

import can
import pytest
import yaml

from cangrip import dbc
from cangrip.dbc.candump import LogFrame, format_line, read_log
from cangrip.hil_sim import cli

P = dbc.load_protocol()
QUICK = Path(__file__).resolve().parents[1] / "hil_sim" / "scenarios" / "quick.yaml"
SEIZE_A_S, SEIZE_B_S = 0.3, 0.4  # quick.yaml's seizure, and 0.1 s later


def _strict(text: str) -> Any:
    def no_constant(name: str) -> None:
        raise AssertionError(f"not strict JSON: {name}")
    return json.loads(text, parse_constant=no_constant)


def _diff(*argv: str, capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    rc = cli.main(["diff", *argv])
    out = capsys.readouterr()
    return rc, out.out, out.err


# ---------------------------------------------------------------------------------------------- two real runs


@pytest.fixture(scope="module")
def two_runs(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, dict[str, Any]]:
    """quick.yaml cut to 0.5 s, and a copy whose seizure comes 0.1 s later: the same run up to the first."""
    root = tmp_path_factory.mktemp("runs")
    sc = yaml.safe_load(QUICK.read_text())
    assert sc["faults"][0]["at_s"] == SEIZE_A_S and sc["faults"][0]["kind"] == "seize"
    sc["duration_s"] = 0.5
    sc["trajectory"]["end_s"] = 0.45
    logs = []
    for name, at_s in (("a", SEIZE_A_S), ("b", SEIZE_B_S)):
        sc["faults"][0]["at_s"] = at_s
        path = root / f"{name}.yaml"
        path.write_text(yaml.safe_dump(sc))
        out = root / name
        assert cli.main(["run", str(path), "--out", str(out), "--no-plot", "--no-progress"]) == 0
        logs.append(out / "run.log")
    return logs[0], logs[1], sc


def _first_differing_tick(a: Path, b: Path) -> int:
    """Brute force, without the DBC's decoding: the first SYNC tick whose frames not sent by the host differ
    as multisets of (id, data bytes) between the logs."""
    sync_id = P.messages["SYNC"].frame_id
    host = {m.frame_id for m in P.messages.values() if m.sender == "Host"}

    def ticks(path: Path) -> list[list[tuple[int, bytes]]]:
        out: list[list[tuple[int, bytes]]] = []
        for e in read_log(path):
            assert isinstance(e, LogFrame)
            if e.msg.arbitration_id == sync_id:
                out.append([])
            if out and e.msg.arbitration_id not in host:
                out[-1].append((e.msg.arbitration_id, bytes(e.msg.data)))
        return out

    ta, tb = ticks(a), ticks(b)
    for k, (fa, fb) in enumerate(zip(ta, tb, strict=False)):
        if sorted(fa) != sorted(fb):
            return k
    raise AssertionError("the logs do not differ")


def test_two_runs_that_differ_from_one_tick_print_that_tick_first(
        two_runs: tuple[Path, Path, dict[str, Any]], capsys: pytest.CaptureFixture[str]) -> None:
    a, b, sc = two_runs
    rate = sc["control_rate_hz"]
    expected = round(SEIZE_A_S * rate)  # the scenario says: the first seizure, at 0.3 s x 250 Hz = tick 75
    assert _first_differing_tick(a, b) == expected  # and the bytes of the two logs agree
    rc, out, _ = _diff(str(a), str(b), capsys=capsys)
    assert rc == 1
    head = out.splitlines()[0]
    assert head.startswith(f"first divergence: tick {expected} ({expected / rate:g} s) at {rate:g} Hz from "
                           f"{a.parent / 'scenario.yaml'} (beside A): ")
    # the seizure is A's plant event of that tick, which B does not have (its seizure comes 25 ticks later)
    assert "PlantEvent only in A: Event=fault_applied Finger=2 Joint=2 Kind=seize" in head
    rc, out, _ = _diff(str(a), str(b), "--json", capsys=capsys)
    js = _strict(out)
    first = js["first_divergence"]
    assert rc == 1 and first["tick"] == expected and first["seconds"] == pytest.approx(SEIZE_A_S)
    assert first["key"] == "PlantEvent" and first["b"] is None and js["clock"]["rate_hz"] == rate
    rows = js["divergences"]
    assert [r["key"] for r in rows] == js["failing"] and rows[0] == first
    assert [r["tick"] for r in rows] == sorted(r["tick"] for r in rows)  # earliest first
    assert all(r["tick"] >= expected for r in rows)
    assert {r["key"] for r in rows} == {s["signal"] for s in js["signals"] if not s["ok"]} | \
        {m["name"] for m in js["unmatched"]}
    for r in rows:
        assert r["seconds"] == pytest.approx(r["tick"] / rate)
    # B's seizure is there too, 0.1 s later: PlantEvent counts one seizure only in each log
    pe = next(m for m in js["unmatched"] if m["name"] == "PlantEvent")
    assert pe["only_in_a"] >= 1 and pe["only_in_b"] >= 1
    # the logs compared the other way round: the same tick first, the event now only in B
    rc, out, _ = _diff(str(b), str(a), "--json", capsys=capsys)
    first = _strict(out)["first_divergence"]
    assert rc == 1 and first["tick"] == expected and first["a"] is None and "Kind=seize" in first["b"]


def test_a_run_against_itself_has_no_divergence(two_runs: tuple[Path, Path, dict[str, Any]],
                                                capsys: pytest.CaptureFixture[str]) -> None:
    a, _, _ = two_runs
    rc, out, _ = _diff(str(a), str(a), "--json", capsys=capsys)
    js = _strict(out)
    assert rc == 0 and js["first_divergence"] is None and js["divergences"] == [] and js["events_matched"] > 0


# ---------------------------------------------------------------------------------------------- events


def _event(k: int, finger: int, event: dbc.PlantEventKind = dbc.PlantEventKind.SLIP, *,
           tick: int | None = None) -> can.Message:
    """A PlantEvent of tick k (its Tick signal k unless told)."""
    return P.encoder("PlantEvent").encode({"Event": int(event), "Finger": finger, "Joint": 0, "Kind": 0,
                                           "Tick": k if tick is None else tick}, timestamp=k * 0.004)


def _sync(k: int) -> can.Message:
    return P.encoder("SYNC").encode({"Tick": k}, timestamp=k * 0.004)


def _log(path: Path, ticks: dict[int, list[can.Message]], n_ticks: int = 6) -> Path:
    """SYNC k then that tick's frames, for k < n_ticks."""
    lines = []
    for k in range(n_ticks):
        lines += [format_line(_sync(k)), *(format_line(m) for m in ticks.get(k, []))]
    path.write_text("".join(x + "\n" for x in lines))
    return path


def _json(*argv: str, capsys: pytest.CaptureFixture[str]) -> tuple[int, dict[str, Any]]:
    rc, out, _ = _diff(*argv, "--json", capsys=capsys)
    return rc, _strict(out)


def test_the_same_events_in_another_order_are_no_difference(tmp_path: Path,
                                                            capsys: pytest.CaptureFixture[str]) -> None:
    events = [_event(2, f, e) for f in (1, 2, 3) for e in (dbc.PlantEventKind.SLIP, dbc.PlantEventKind.CONTACT_LOST)]
    shuffled = list(events)
    random.Random(5).shuffle(shuffled)
    assert [bytes(m.data) for m in shuffled] != [bytes(m.data) for m in events]
    a = _log(tmp_path / "a.log", {2: events})
    b = _log(tmp_path / "b.log", {2: shuffled})
    rc, js = _json(str(a), str(b), capsys=capsys)
    assert rc == 0 and js["events_matched"] == 6 and js["failing"] == []
    # one event of finger 3 replaced by another of finger 2: one only in A, one only in B, at tick 2
    c = _log(tmp_path / "c.log", {2: [*events[:4], _event(2, 2, dbc.PlantEventKind.CONTACT_MADE), events[5]]})
    rc, js = _json(str(a), str(c), capsys=capsys)
    assert rc == 1 and js["events_matched"] == 5
    # left over in the same tick on both sides, the two are compared signal by signal: the changed signals
    assert set(js["failing"]) == {"PlantEvent.Event", "PlantEvent.Finger"}
    first = js["first_divergence"]
    assert first["tick"] == 2 and first["seconds"] == pytest.approx(2 * P.control_period_s)


def test_an_event_a_tick_later_matches_only_within_the_window(tmp_path: Path,
                                                              capsys: pytest.CaptureFixture[str]) -> None:
    a = _log(tmp_path / "a.log", {1: [_event(1, 1)], 3: [_event(3, 2)]})
    b = _log(tmp_path / "b.log", {1: [_event(1, 1)], 4: [_event(4, 2)]})  # finger 2's slip 1 tick later
    rc, out, _ = _diff(str(a), str(b), capsys=capsys)
    assert rc == 1
    assert out.splitlines()[0].startswith("first divergence: tick 3 (0.012 s) at 250 Hz from the DBC's "
                                          "ControlPeriodMs (4 ms): PlantEvent only in A: Event=slip Finger=2 ")
    rc, js = _json(str(a), str(b), capsys=capsys)
    assert js["unmatched"][0]["only_in_a"] == 1 and js["unmatched"][0]["only_in_b"] == 1
    rc, js = _json(str(a), str(b), "--event-window", "1", capsys=capsys)
    assert rc == 0 and js["events_matched"] == 2 and js["event_window"] == 1  # its Tick signal moved by 1 too
    c = _log(tmp_path / "c.log", {1: [_event(1, 1)], 5: [_event(5, 2)]})  # 2 ticks later
    rc, js = _json(str(a), str(c), "--event-window", "1", capsys=capsys)
    assert rc == 1 and js["first_divergence"]["tick"] == 3
    assert _json(str(a), str(c), "--event-window", "2", capsys=capsys)[0] == 0
    # the window moves the frame and its tick together, not a Tick signal alone
    d = _log(tmp_path / "d.log", {1: [_event(1, 1)], 3: [_event(3, 2, tick=4)]})
    rc, js = _json(str(a), str(d), capsys=capsys)
    assert rc == 1 and js["failing"] == ["PlantEvent.Tick"]


def test_a_changed_event_value_is_named_by_its_signal(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    enc = P.encoder("ConfigAck", 1)

    def ack(value: float) -> can.Message:
        return enc.encode({"ParamId": int(dbc.ParamId.OMEGA), "Index": 0, "Result": 0, "Value": value},
                          timestamp=0.004)

    a = _log(tmp_path / "a.log", {1: [ack(30.0)]})
    b = _log(tmp_path / "b.log", {1: [ack(20.0)]})
    rc, out, _ = _diff(str(a), str(b), capsys=capsys)
    assert rc == 1
    assert "tick 1 (0.004 s)" in out.splitlines()[0] and "ConfigAck_F1.Value A=30.0 B=20.0 (tol 0)" in out


def test_inside_a_tick_the_earliest_frame_comes_first(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    def status(state: int) -> can.Message:
        return P.encoder("Status", 1).encode({"State": state, "IkStatus": 0, "Faults": 0, "Limits": 0,
                                              "MovedPattern": 7, "BlockedMask": 0, "TargetSeq": 0,
                                              "Distance": 0.0})

    def heartbeat(state: int) -> can.Message:
        return P.encoder("Heartbeat", 1).encode({"State": state, "Faults": 0})

    # tick 2: Status_F1 then Heartbeat_F1 change (the names sort the other way); tick 3: a PlantEvent
    # (its name sorts between them): the rows go by tick, then by the place of the frame in its tick
    a = _log(tmp_path / "a.log", {2: [status(2), heartbeat(2)], 3: [_event(3, 1)]})
    b = _log(tmp_path / "b.log", {2: [status(3), heartbeat(3)],
                                  3: [_event(3, 1, dbc.PlantEventKind.CONTACT_LOST)]})
    rc, out, _ = _diff(str(a), str(b), capsys=capsys)
    assert rc == 1 and "Status_F1.State A=2 B=3 (tol 0)" in out.splitlines()[0]
    rc, js = _json(str(a), str(b), capsys=capsys)
    assert [(r["tick"], r["key"]) for r in js["divergences"]] == [
        (2, "Status_F1.State"), (2, "Heartbeat_F1.State"), (3, "PlantEvent.Event")]


# ---------------------------------------------------------------------------------------------- the clock


def test_seconds_come_from_the_scenario_beside_the_log(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    a = _log(tmp_path / "a" / "run.log", {3: [_event(3, 1)]})
    b = _log(tmp_path / "b" / "run.log", {3: [_event(3, 2)]})
    rc, js = _json(str(a), str(b), capsys=capsys)
    assert js["clock"]["rate_hz"] == 250 and "ControlPeriodMs" in js["clock"]["source"]
    assert js["first_divergence"]["seconds"] == pytest.approx(3 * 0.004)
    (tmp_path / "b" / "scenario.yaml").write_text("name: b\ncontrol_rate_hz: 1000\n")
    rc, js = _json(str(a), str(b), capsys=capsys)
    assert js["clock"] == {"rate_hz": 1000, "source": f"{tmp_path / 'b' / 'scenario.yaml'} (beside B)"}
    assert js["first_divergence"]["seconds"] == pytest.approx(3 / 1000)
    (tmp_path / "a" / "scenario.yaml").write_text("name: a\ncontrol_rate_hz: 500\n")
    rc, out, err = _diff(str(a), str(b), capsys=capsys)
    assert out.startswith(f"first divergence: tick 3 (0.006 s) at 500 Hz from {tmp_path / 'a' / 'scenario.yaml'} "
                          "(beside A)") and "500 Hz and 1000 Hz" in err
    # a scenario.yaml that is not one: said on stderr, the other clock used, the diff still done
    (tmp_path / "a" / "scenario.yaml").write_text("control_rate_hz: fast\n")
    rc, out, err = _diff(str(a), str(b), capsys=capsys)
    assert rc == 1 and "not used for the clock" in err and "at 1000 Hz" in out.splitlines()[0]


@pytest.mark.parametrize(("window", "needle"), [("-1", ">= 0 ticks"), ("x", "whole number"), ("1.5", "whole")])
def test_bad_event_window_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str], window: str,
                                 needle: str) -> None:
    a = _log(tmp_path / "a.log", {})
    rc, out, err = _diff(str(a), str(a), "--event-window", window, capsys=capsys)
    assert rc == 2 and needle in err and len(err.strip().splitlines()) == 1 and out == ""
