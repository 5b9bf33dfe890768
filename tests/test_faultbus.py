"""Tests of dbc/faultbus.py: each fault kind seen from a real receiver on a python-can virtual channel."""

from __future__ import annotations

import math
from collections.abc import Sequence

import can
import pytest

from cangrip.dbc.faultbus import (
    BitFlip,
    BusOff,
    Delay,
    Drop,
    Duplicate,
    FaultBus,
    FaultRule,
    Foreign,
    Masquerade,
    WrongLength,
)
from cangrip.dbc.transport import make_bus

pytestmark = pytest.mark.usefixtures("no_leaks")

ID_A, ID_B = 0x100, 0x101


class FakeClock:
    """A settable time source (s) so delays and bus-off are exact."""

    def __init__(self) -> None:
        self.now = 1000.0

    def __call__(self) -> float:
        return self.now


def frame(i: int, arb: int = ID_A) -> can.Message:
    return can.Message(arbitration_id=arb, data=i.to_bytes(8, "little"), is_extended_id=False)


def idx(msg: can.Message) -> int:
    return int.from_bytes(bytes(msg.data[:8]).ljust(8, b"\0"), "little")


def drain(bus: can.BusABC) -> list[can.Message]:
    out = []
    while (m := bus.recv(timeout=0.0)) is not None:
        out.append(m)
    return out


def run_send(channel: str, rules: Sequence[FaultRule], frames: Sequence[can.Message], seed: int = 1,
             clock: FakeClock | None = None) -> tuple[FaultBus, list[can.Message]]:
    """Send frames through a FaultBus; return it and what a plain receiver on the channel got."""
    rx = make_bus(f"virtual:{channel}")
    fb = FaultBus(make_bus(f"virtual:{channel}"), rules, seed=seed, **({"clock": clock} if clock else {}))
    try:
        for f in frames:
            fb.send(f)
        return fb, drain(rx)
    finally:
        fb.shutdown()
        rx.shutdown()


def frames_of(n: int, arb: int = ID_A) -> list[can.Message]:
    return [frame(i, arb) for i in range(n)]


# ---------------------------------------------------------------------------------------- drop


def test_random_drop_rate_is_binomial_and_the_log_names_exactly_the_missing_frames(vchannel: str) -> None:
    n, p = 2000, 0.2
    fb, got = run_send(vchannel, [Drop(p=p)], frames_of(n))
    received = {idx(m) for m in got}
    missing = set(range(n)) - received
    logged = {int.from_bytes(e.data, "little") for e in fb.events("drop")}
    assert logged == missing and fb.counts["drop"] == len(missing)
    sigma = math.sqrt(n * p * (1 - p))
    assert abs(len(missing) - n * p) < 5 * sigma
    assert [idx(m) for m in got] == sorted(received)  # order kept


def test_burst_drops_exactly_n_consecutive_frames(vchannel: str) -> None:
    fb, got = run_send(vchannel, [Drop(at={10, 40}, burst=5)], frames_of(60))
    assert [idx(m) for m in got] == [i for i in range(60) if not (10 <= i < 15 or 40 <= i < 45)]
    assert fb.counts["drop"] == 10


def test_id_filter_corrupts_only_that_message(vchannel: str) -> None:
    mixed = [frame(i, ID_A if i % 2 else ID_B) for i in range(100)]
    fb, got = run_send(vchannel, [Drop(p=1.0, ids={ID_B})], mixed)
    assert [idx(m) for m in got] == list(range(1, 100, 2))
    assert {m.arbitration_id for m in got} == {ID_A} and fb.counts["drop"] == 50


# ---------------------------------------------------------------------------------------- duplicate


def test_duplicates_follow_their_original(vchannel: str) -> None:
    fb, got = run_send(vchannel, [Duplicate(at={3, 7}, copies=2)], frames_of(10))
    assert [idx(m) for m in got] == [0, 1, 2, 3, 3, 3, 4, 5, 6, 7, 7, 7, 8, 9]
    assert fb.counts["duplicate"] == 2


# ---------------------------------------------------------------------------------------- delay


def test_delay_by_16_frames_releases_right_after_the_16th_later_frame(vchannel: str) -> None:
    fb, got = run_send(vchannel, [Delay(at={5}, frames=16)], frames_of(30))
    order = [idx(m) for m in got]
    expect = [i for i in range(30) if i != 5]
    expect.insert(expect.index(21) + 1, 5)
    assert order == expect
    assert fb.counts["delay"] == 1 and fb.counts["release"] == 1


def test_delay_counts_only_frames_of_the_filtered_id(vchannel: str) -> None:
    mixed = [frame(i, ID_A if i % 2 else ID_B) for i in range(40)]  # even i: ID_B
    fb, got = run_send(vchannel, [Delay(at={0}, frames=3, ids={ID_B})], mixed)
    assert fb.counts["delay"] == 1
    order = [idx(m) for m in got]
    # frame 0 (ID_B) comes back after three later ID_B frames: 2, 4, 6
    assert order.index(0) == order.index(6) + 1


def test_delay_by_time_holds_until_the_clock_passes(vchannel: str) -> None:
    clock = FakeClock()
    rx = make_bus(f"virtual:{vchannel}")
    fb = FaultBus(make_bus(f"virtual:{vchannel}"), [Delay(at={0}, seconds=0.5)], seed=0, clock=clock)
    try:
        fb.send(frame(0))
        fb.send(frame(1))
        assert [idx(m) for m in drain(rx)] == [1]
        clock.now += 0.4
        fb.recv(timeout=0.0)  # any call into the bus services the held frames
        assert drain(rx) == []
        clock.now += 0.2
        fb.recv(timeout=0.0)
        assert [idx(m) for m in drain(rx)] == [0]
        assert fb.events("release")[0].t_s == pytest.approx(1000.6)
    finally:
        fb.shutdown()
        rx.shutdown()


# ---------------------------------------------------------------------------------------- corruption


def test_bit_flips_change_1_to_3_bits_of_exactly_the_logged_frames(vchannel: str) -> None:
    n = 500
    fb, got = run_send(vchannel, [BitFlip(p=0.3)], frames_of(n))
    assert len(got) == n
    dist = [sum(bin(a ^ b).count("1") for a, b in zip(m.data, frame(i).data, strict=True))
            for i, m in enumerate(got)]
    changed = [d for d in dist if d]
    assert len(changed) == fb.counts["bitflip"] > 0
    assert set(changed) == {1, 2, 3}
    flipped_total = sum(len(e.detail.removeprefix("bits ").split(",")) for e in fb.events("bitflip"))
    assert flipped_total == sum(dist)


def test_wrong_length_truncates_or_extends_to_0_15_bytes(vchannel: str) -> None:
    n = 400
    fb, got = run_send(vchannel, [WrongLength(p=0.5)], frames_of(n))
    assert len(got) == n
    wrong = [(i, m) for i, m in enumerate(got) if len(m.data) != 8]
    assert len(wrong) == fb.counts["wrong_length"] > 0
    lengths = {len(m.data) for _, m in wrong}
    assert lengths <= set(range(16)) - {8} and min(lengths) < 8 < max(lengths)
    for i, m in wrong:  # the bytes that remain are the original ones
        k = min(8, len(m.data))
        assert bytes(m.data[:k]) == bytes(frame(i).data[:k])
        assert m.dlc == len(m.data)


def test_foreign_frames_and_floods_are_extra_frames_of_the_kinds_asked(vchannel: str) -> None:
    fb, got = run_send(vchannel, [Foreign(at={2}, count=50, kind="mixed"), Foreign(at={5}, kind="remote")],
                       frames_of(10))
    originals = [m for m in got if m.arbitration_id == ID_A and not m.is_remote_frame and not m.is_error_frame
                 and len(m.data) == 8]
    foreign = [m for m in got if m not in originals]
    assert [idx(m) for m in originals] == list(range(10))
    assert len(foreign) == 51 == fb.counts["foreign"]
    kinds = {"remote" if m.is_remote_frame else "error" if m.is_error_frame else "random_id" for m in foreign}
    assert kinds == {"remote", "error", "random_id"}
    # the flood follows frame 2, the remote frame follows frame 5
    pos2 = next(k for k, m in enumerate(got) if m in originals and idx(m) == 2)
    assert all(m in foreign for m in got[pos2 + 1 : pos2 + 51])
    pos5 = next(k for k, m in enumerate(got) if m in originals and idx(m) == 5)
    assert got[pos5 + 1].is_remote_frame


def test_flood_on_a_quiet_bus_in_both_directions(vchannel: str) -> None:
    peer = make_bus(f"virtual:{vchannel}")
    fb = FaultBus(make_bus(f"virtual:{vchannel}"), seed=9)
    try:
        fb.flood(100, "remote", id_pool=[0x7E0, 0x7E1])
        sent = drain(peer)
        assert len(sent) == 100
        assert all(m.is_remote_frame and m.arbitration_id in (0x7E0, 0x7E1) for m in sent)
        fb.flood(30, "mixed", direction="recv")
        heard = drain(fb)
        assert len(heard) == 30 and drain(peer) == []
        assert fb.counts["foreign"] == 130 and len(fb.events("foreign", direction="recv")) == 30
    finally:
        fb.shutdown()
        peer.shutdown()


def test_masquerade_moves_exactly_the_chosen_frames_to_the_other_id(vchannel: str) -> None:
    fb, got = run_send(vchannel, [Masquerade(at={1, 4}, ids={ID_A}, to_id=ID_B)], frames_of(6))
    assert [(m.arbitration_id, idx(m)) for m in got] == [
        (ID_A, 0), (ID_B, 1), (ID_A, 2), (ID_A, 3), (ID_B, 4), (ID_A, 5)]
    assert fb.counts["masquerade"] == 2


# ---------------------------------------------------------------------------------------- directions


def test_faults_on_receive_hit_only_the_faulty_node(vchannel: str) -> None:
    tx = make_bus(f"virtual:{vchannel}")
    clean = make_bus(f"virtual:{vchannel}")
    fb = FaultBus(make_bus(f"virtual:{vchannel}"), [Drop(at={1}, direction="recv"),
                                                   Duplicate(at={0}, direction="recv")], seed=3)
    try:
        for f in frames_of(4):
            tx.send(f)
        assert [idx(m) for m in drain(fb)] == [0, 0, 2, 3]
        assert [idx(m) for m in drain(clean)] == [0, 1, 2, 3]
        assert {e.direction for e in fb.log} == {"recv"}
    finally:
        for b in (tx, clean, fb):
            b.shutdown()


def test_both_directions_keep_separate_counts(vchannel: str) -> None:
    peer = make_bus(f"virtual:{vchannel}")
    fb = FaultBus(make_bus(f"virtual:{vchannel}"), [Drop(at={0}, direction="both")], seed=0)
    try:
        fb.send(frame(0))
        fb.send(frame(1))
        peer.send(frame(10))
        peer.send(frame(11))
        assert [idx(m) for m in drain(peer)] == [1]
        assert [idx(m) for m in drain(fb)] == [11]
        assert [(e.direction, int.from_bytes(e.data, "little")) for e in fb.events("drop")] == [
            ("send", 0), ("recv", 10)]
    finally:
        fb.shutdown()
        peer.shutdown()


# ---------------------------------------------------------------------------------------- determinism


MIXED = [Drop(p=0.05, burst=3), Duplicate(p=0.05), Delay(p=0.03, frames=16), BitFlip(p=0.1),
         WrongLength(p=0.05), Foreign(p=0.02, count=4, kind="mixed")]


def _signature(got: list[can.Message]) -> list[tuple[int, bytes, bool, bool]]:
    return [(m.arbitration_id, bytes(m.data), m.is_remote_frame, m.is_error_frame) for m in got]


def test_same_seed_same_fault_sequence_other_seed_other_sequence(vchannel: str) -> None:
    runs = []
    for k, seed in enumerate((11, 11, 12)):
        fb, got = run_send(f"{vchannel}-{k}", MIXED, frames_of(400), seed=seed, clock=FakeClock())
        runs.append((_signature(got), fb.log, fb.counts))
    assert runs[0] == runs[1]
    assert runs[0][0] != runs[2][0]
    assert sum(runs[0][2].values()) > 20  # the sequence is not trivially empty


# ---------------------------------------------------------------------------------------- bus-off


def test_bus_off_refuses_sends_and_receives_then_recovers(vchannel: str) -> None:
    clock = FakeClock()
    peer = make_bus(f"virtual:{vchannel}")
    fb = FaultBus(make_bus(f"virtual:{vchannel}"), [BusOff(at={3}, duration_s=0.2)], seed=0, clock=clock)
    try:
        for i in range(3):
            fb.send(frame(i))
        assert fb.state == can.BusState.ACTIVE
        with pytest.raises(can.CanOperationError, match="bus-off"):
            fb.send(frame(3))  # the 4th send trips it and is lost
        assert fb.bus_off and fb.state == can.BusState.ERROR
        clock.now += 0.1
        with pytest.raises(can.CanOperationError):
            fb.send(frame(4))
        peer.send(frame(99))
        assert fb.recv(timeout=0.0) is None  # a bus-off node hears nothing either
        clock.now += 0.1
        fb.send(frame(5))
        assert not fb.bus_off and fb.state == can.BusState.ACTIVE
        assert [idx(m) for m in drain(peer)] == [0, 1, 2, 5]
        assert fb.counts["bus_off"] == 1 and fb.counts["recovered"] == 1
        assert fb.counts["bus_off_tx"] == 2 and fb.counts["bus_off_rx"] == 1
        recovered = fb.events("recovered")[0].t_s - fb.events("bus_off")[0].t_s
        assert recovered == pytest.approx(0.2)
    finally:
        fb.shutdown()
        peer.shutdown()


def test_silent_bus_off_loses_frames_without_error(vchannel: str) -> None:
    clock = FakeClock()
    peer = make_bus(f"virtual:{vchannel}")
    fb = FaultBus(make_bus(f"virtual:{vchannel}"), seed=0, clock=clock)
    try:
        fb.go_bus_off(1.0, silent=True)
        fb.send(frame(0))
        clock.now += 1.0
        fb.send(frame(1))
        assert [idx(m) for m in drain(peer)] == [1]
        assert fb.counts["bus_off_tx"] == 1
    finally:
        fb.shutdown()
        peer.shutdown()


# ---------------------------------------------------------------------------------------- bad config


@pytest.mark.parametrize(
    "make",
    [
        lambda: Drop(p=1.5),
        lambda: Drop(burst=0),
        lambda: Delay(frames=3, seconds=1.0),
        lambda: Delay(),
        lambda: BitFlip(min_bits=3, max_bits=1),
        lambda: WrongLength(lengths=(8,)),
        lambda: Foreign(kind="bogus"),  # type: ignore[arg-type]
        lambda: BusOff(direction="recv"),
        lambda: Masquerade(to_id=0x800, to_extended=False),
        lambda: Duplicate(direction="sideways"),  # type: ignore[arg-type]
    ],
)
def test_bad_rule_is_a_one_line_value_error_naming_the_rule(make: object) -> None:
    with pytest.raises(ValueError) as info:
        make()  # type: ignore[operator]
    assert "\n" not in str(info.value) and str(info.value).split(":")[0] in {
        "Drop", "Delay", "BitFlip", "WrongLength", "Foreign", "BusOff", "Duplicate", "Masquerade"}


def test_rule_window_limits_triggers_to_its_time_span(vchannel: str) -> None:
    """A windowed rule fires only inside [start, end) of the bus's clock; a burst begun inside runs on."""
    from cangrip.dbc.faultbus import Drop, FaultBus

    now = [0.0]
    tx = FaultBus(can.Bus(interface="virtual", channel=vchannel), [Drop(p=1.0, window=(1.0, 2.0)),
                                                                  Drop(p=1.0, burst=3, window=(5.0, 5.5))],
                  seed=1, clock=lambda: now[0])
    rx = can.Bus(interface="virtual", channel=vchannel)
    try:
        got = []
        for i in range(80):
            now[0] = i * 0.1  # 0.0 .. 7.9 s
            tx.send(can.Message(arbitration_id=0x100, data=[i], is_extended_id=False))
            m = rx.recv(0)
            if m is not None:
                got.append(m.data[0])
        lost = sorted(set(range(80)) - set(got))
        # 1.0 <= t < 2.0: frames 10-19 by the first rule. The second fires at 5.0 (a burst of 50, 51, 52) and
        # again at 5.3, inside its window (53, 54, 55: the burst runs on past 5.5); 5.6 and later pass.
        assert lost == [*range(10, 20), *range(50, 56)]
        assert tx.counts["drop"] == len(lost)
    finally:
        tx.shutdown()
        rx.shutdown()
    with pytest.raises(ValueError, match="window"):
        Drop(p=0.5, window=(2.0, 1.0))
