"""gripper.dbc itself: clean for cantools, id layout, attributes, ranges, enums, E2E data IDs, generator."""

from __future__ import annotations

import subprocess
import sys
import warnings
from collections.abc import Mapping
from enum import IntEnum, IntFlag
from pathlib import Path

import cantools
import pytest

from cangrip import dbc
from cangrip.dbc import generate

ROOT = Path(__file__).resolve().parents[1]
DBC_PATH = ROOT / "dbc" / "gripper.dbc"


@pytest.fixture(scope="module")
def db() -> cantools.database.can.Database:
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        loaded = cantools.database.load_file(str(DBC_PATH), strict=True)
    assert isinstance(loaded, cantools.database.can.Database)
    return loaded


def test_cantools_dump_is_clean() -> None:
    proc = subprocess.run([sys.executable, "-m", "cantools", "dump", str(DBC_PATH)], capture_output=True,
                          text=True, timeout=120, check=False)
    assert proc.returncode == 0
    assert proc.stderr == ""
    assert "TipTarget_F8" in proc.stdout and "Cycle time:     20 ms" in proc.stdout


def test_committed_dbc_is_what_the_generator_writes() -> None:
    assert DBC_PATH.read_text(encoding="ascii") == generate.render()


def test_id_layout_names_and_count(db: cantools.database.can.Database) -> None:
    assert len(db.messages) == 5 + 17 * 8  # 17 per finger: FaultDetail, the SecOC companion Auth_Fn, Obstacle
    for msg in db.messages:
        assert not msg.is_extended_frame and msg.frame_id <= 0x7FF
        node, cmd = msg.frame_id >> 5, msg.frame_id & 0x1F
        if node == 0:
            assert "_F" not in msg.name
        else:
            assert 1 <= node <= 8 and msg.name.endswith(f"_F{node}")
            base = msg.name.rsplit("_F", 1)[0]
            # same cmd for the same base name on every finger
            first = db.get_message_by_name(f"{base}_F1")
            assert first.frame_id & 0x1F == cmd
    assert db.get_message_by_name("TipTarget_F1").frame_id == (1 << 5) | 5
    assert db.get_message_by_name("SYNC").frame_id == 0x001


def test_fingers_share_one_layout(db: cantools.database.can.Database) -> None:
    def layout(name: str) -> list[tuple[object, ...]]:
        m = db.get_message_by_name(name)
        return [(s.name, s.start, s.length, s.is_signed, s.scale, s.offset, s.minimum, s.maximum, s.unit,
                 dict(s.choices or {}), s.is_float) for s in m.signals] + [(m.length, m.cycle_time)]

    bases = {m.name.rsplit("_F", 1)[0] for m in db.messages if m.frame_id >> 5}
    assert len(bases) == 17
    for base in bases:
        for n in range(2, 9):
            assert layout(f"{base}_F{n}") == layout(f"{base}_F1"), (base, n)


def test_senders_receivers_and_timing_attributes(db: cantools.database.can.Database) -> None:
    nodes = {n.name for n in db.nodes}
    assert nodes == {"Plant", "Host", *(f"Finger{n}" for n in range(1, 9))}
    for msg in db.messages:
        assert msg.senders and set(msg.senders) <= nodes, msg.name
        assert msg.dbc is not None
        attrs = msg.dbc.attributes
        assert "GenMsgCycleTime" in attrs and "GenMsgSendType" in attrs, msg.name
        cyclic = attrs["GenMsgSendType"].value == 0
        assert cyclic == (int(attrs["GenMsgCycleTime"].value) > 0), msg.name
        for sig in msg.signals:
            assert sig.receivers and set(sig.receivers) <= nodes, (msg.name, sig.name)
            assert msg.senders[0] not in sig.receivers
    assert db.get_message_by_name("SYNC").cycle_time == 4
    assert db.get_message_by_name("Heartbeat_F3").cycle_time == 100
    assert db.get_message_by_name("TipTarget_F3").cycle_time == 20


def test_every_signal_has_a_real_range_and_unit(db: cantools.database.can.Database) -> None:
    for msg in db.messages:
        for sig in msg.signals:
            where = f"{msg.name}.{sig.name}"
            assert sig.minimum is not None and sig.maximum is not None and sig.minimum < sig.maximum, where
            assert sig.byte_order == "little_endian", where
            if sig.scale != 1:
                assert sig.unit, where
                # the range ends are exact raws, so saturation lands exactly on them
                for end in (sig.minimum, sig.maximum):
                    assert abs(end / sig.scale - round(end / sig.scale)) < 1e-6, where


def test_resolutions_match_the_physics(db: cantools.database.can.Database) -> None:
    sig = db.get_message_by_name("Encoders_F1").get_signal_by_name("Q1")
    assert (sig.scale, sig.length, sig.unit) == (1e-4, 16, "rad")
    sig = db.get_message_by_name("TipTarget_F1").get_signal_by_name("X")
    assert (sig.scale, sig.unit) == (1e-5, "m") and (sig.maximum or 0) >= 3 * 0.04  # the finger's reach
    sig = db.get_message_by_name("ActuatorTorque_F1").get_signal_by_name("T1")
    assert (sig.scale, sig.minimum, sig.maximum, sig.unit) == (2e-5, -0.5, 0.5, "N*m")
    sig = db.get_message_by_name("ForceSetpoint_F1").get_signal_by_name("Fx")
    assert sig.scale == 1e-3 and (sig.maximum or 0) >= 10


ENUMS: list[tuple[type[IntEnum] | type[IntFlag], str, str]] = [
    (dbc.NodeState, "Status_F1", "State"), (dbc.NodeState, "Heartbeat_F1", "State"),
    (dbc.IkStatus, "Status_F1", "IkStatus"), (dbc.NodeCommand, "NodeCommand_F1", "Command"),
    (dbc.FaultKind, "PlantEvent", "Kind"), (dbc.PlantEventKind, "PlantEvent", "Event"),
    (dbc.ParamId, "ConfigWrite_F1", "ParamId"), (dbc.ParamId, "ConfigAck_F1", "ParamId"),
    (dbc.ConfigResult, "ConfigAck_F1", "Result"), (dbc.Fault, "Status_F1", "Faults"),
    (dbc.Fault, "Heartbeat_F1", "Faults"), (dbc.Limit, "Status_F1", "Limits"),
    (dbc.JointMask, "Status_F1", "MovedPattern"), (dbc.JointMask, "Status_F1", "BlockedMask"),
]


@pytest.mark.parametrize(("enum", "message", "signal"), ENUMS)
def test_python_enums_match_the_val_tables(enum: type[IntEnum], message: str, signal: str,
                                           db: cantools.database.can.Database) -> None:
    table: Mapping[int, object] = db.get_message_by_name(message).get_signal_by_name(signal).choices or {}
    choices = {int(k): str(v) for k, v in table.items()}
    upper = enum in (dbc.Fault, dbc.Limit)  # fault / limit bits are upper case in the DBC, like moteus'
    assert choices == {m.value: m.name if upper else m.name.lower() for m in enum}


def test_fault_inject_kinds_are_plant_event_kinds_but_none(db: cantools.database.can.Database) -> None:
    def kinds(message: str) -> Mapping[int, object]:
        return db.get_message_by_name(message).get_signal_by_name("Kind").choices or {}

    inject, event = kinds("FaultInject"), kinds("PlantEvent")
    assert {0: "none", **inject} == dict(event)


def _data_ids(msg: cantools.database.can.Message) -> list[int] | None:
    assert msg.dbc is not None
    text = msg.dbc.attributes["E2EDataIDs"].value if "E2EDataIDs" in msg.dbc.attributes else ""
    return [int(x) for x in str(text).split(",")] if text else None


def test_e2e_on_exactly_the_command_frames(db: cantools.database.can.Database) -> None:
    for msg in db.messages:
        receivers = {r for s in msg.signals for r in s.receivers}
        is_command = (msg.senders[0] == "Host" and receivers != {"Host"}) or \
            (msg.senders[0].startswith("Finger") and receivers == {"Plant"})
        # (Auth_Fn, the SecOC companion of a command, carries no E2E header: its MAC covers the command)
        is_command = is_command and not msg.name.startswith("Auth_F")
        # (HostTick, which closes the host's batch for the lockstep clock, is protected too: a corrupted
        # one must be rejected and counted by the plant, not taken for another tick)
        ids = _data_ids(msg)
        assert (ids is not None) == is_command, msg.name
        if ids is not None:
            assert len(ids) == 16 and all(0 <= d <= 255 for d in ids)
            names = [s.name for s in msg.signals]
            assert names[:2] == ["CRC", "Counter"]
            crc, ctr = msg.signals[0], msg.signals[1]
            assert (crc.start, crc.length, ctr.start, ctr.length) == (0, 8, 8, 8)


def test_data_ids_differ_between_frames_for_every_counter(db: cantools.database.can.Database) -> None:
    lists = [ids for m in db.messages if (ids := _data_ids(m)) is not None]
    assert len(lists) == 6 * 8 + 2  # per finger 6 (Obstacle the 6th), FaultInject, HostTick
    for counter in range(16):
        column = [ids[counter] for ids in lists]
        assert len(set(column)) == len(column), counter


def test_default_rates_fit_60_percent_for_three_fingers(db: cantools.database.can.Database) -> None:
    # independent of hil_sim.busload: 55 + 10 n bits per frame, rates from the attributes, ticks at 250 Hz
    total = 0.0
    for msg in db.messages:
        node = msg.frame_id >> 5
        if node > 3 or not msg.cycle_time:
            continue
        total += (55 + 10 * msg.length) * 1000 / msg.cycle_time
    assert total / 1e6 == pytest.approx(0.4308)
    assert total / 1e6 <= 0.60


def test_the_committed_enums_are_what_the_generator_writes() -> None:
    """dbc/enums.py is generated from the same tables as the DBC (python -m cangrip.dbc.generate)."""
    assert generate.ENUMS_PATH.read_text(encoding="ascii") == generate.render_enums()
