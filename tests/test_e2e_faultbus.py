"""E2E against the project's fault-injecting bus on a real python-can virtual bus: delayed, reordered,
duplicated and dropped TipTarget frames; stale or repeated frames accepted must be 0."""

from __future__ import annotations

import uuid

import can
import pytest

from cangrip import dbc
from cangrip.dbc.faultbus import Delay, Drop, Duplicate, FaultBus

PROTO = dbc.load_protocol()
PERIOD_S = 0.02


@pytest.mark.parametrize("delay_frames", [1, 2, 15, 16, 17, 32, 48, 100])
def test_delayed_duplicated_dropped_frames_never_accepted_stale(delay_frames: int) -> None:
    channel = f"e2e-{uuid.uuid4()}"
    info = PROTO.info("TipTarget", 1)
    rules = [Delay(frames=delay_frames, p=0.04, ids=frozenset({info.frame_id})),
             Duplicate(p=0.04, ids=frozenset({info.frame_id})),
             Drop(p=0.04, ids=frozenset({info.frame_id}))]
    enc = PROTO.encoder("TipTarget", 1)
    rx = PROTO.receiver({info.name})
    newest = -1  # highest frame index accepted so far: the truth of what is fresh
    stale_accepted = repeated_accepted = fresh_accepted = fresh_seen = 0
    n = 1500
    with can.Bus(interface="virtual", channel=channel, receive_own_messages=False) as plain, \
            FaultBus(can.Bus(interface="virtual", channel=channel), rules, seed=delay_frames) as faulty:
        for k in range(n):
            # the frame index travels in X (10 um steps), so the test knows each frame's age
            faulty.send(enc.encode({"X": (k % 30000) * 1e-5, "Y": 0.05, "Phi": None}))
            while (msg := plain.recv(timeout=0)) is not None:
                index = msg.data[2] | msg.data[3] << 8  # raw X
                got = rx.receive(msg, now=k * PERIOD_S)
                fresh = index > newest
                fresh_seen += fresh
                if isinstance(got, dbc.Accepted):
                    assert round(got.values["X"] / 1e-5) == index  # type: ignore[operator]
                    if index < newest:
                        stale_accepted += 1
                    elif index == newest:
                        repeated_accepted += 1
                    else:
                        fresh_accepted += 1
                        newest = index
        injected = dict(faulty.counts)
    print(f"\ndelay {delay_frames}: injected {injected}; fresh accepted {fresh_accepted}/{fresh_seen}, "
          f"rejected { {r.value: c for r, c in rx.rejected.items()} }")
    assert all(injected.get(kind, 0) > 20 for kind in ("delay", "duplicate", "drop"))
    assert stale_accepted == 0
    assert repeated_accepted == 0
    assert fresh_accepted >= 0.99 * fresh_seen  # the checks do not throw away the live stream
