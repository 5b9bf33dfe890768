"""The console tests' harness: a script run on a bus with a peer, and a minimal lockstep plant.

Imported by the console test files as ``from console_harness import ...`` (tests/ is on the path, as for
``oracles``).
"""

from __future__ import annotations

import io
from collections.abc import Callable, Sequence

import can
import cantools

from cangrip import dbc
from cangrip.dbc.asyncbus import AsyncBus
from cangrip.hil_sim.console import Console

#: the DBC as cantools reads it from the file (not through the project's codec): the tests' truth
DB = cantools.database.load_file(str(dbc.DEFAULT_DBC))
#: called for each frame a host tick's batch holds before its HostTick: (tick, message name, frame)
OnFrame = Callable[[int, str, can.Message], None]


async def run_script(bus: can.BusABC, peer: can.BusABC, script: str, *, strict: bool = False, host: bool = False,
                     before: Sequence[can.Message] = (), after: Sequence[can.Message] = (), then: str = ""
                     ) -> tuple[int, str, str, list[can.Message]]:
    """Run ``script`` in a console on ``bus`` (no plant: wall clock), the peer sending ``before`` first and
    ``after`` once the script ran, then run ``then``; returns status, stdout, stderr and the frames the peer
    got. Both buses are shut down."""
    out, err = io.StringIO(), io.StringIO()
    try:
        async with Console(bus, out=out, err=err, strict=strict, host=host, sync_timeout_s=0.05) as c:
            for m in before:
                peer.send(m)
            status = await c.run_lines(script.splitlines(), "s.txt")
            for m in after:
                peer.send(m)
            if then:
                status |= await c.run_lines(then.splitlines(), "s.txt")
        got: list[can.Message] = []
        while (rx := peer.recv(timeout=0.0)) is not None:
            got.append(rx)
        return status, out.getvalue(), err.getvalue(), got
    finally:
        bus.shutdown()
        peer.shutdown()


async def mini_plant(bus: can.BusABC, ticks: int, on_frame: OnFrame) -> None:
    """SYNC(k) every tick; on host ticks (k % 5 == 0) wait for HostTick(k) (asserting its Tick), handing every
    frame of the batch, HostTick included, to ``on_frame``."""
    sync = dbc.load_protocol().encoder("SYNC")
    async with AsyncBus(bus, shutdown_bus=False) as ab:
        for k in range(ticks):
            await ab.send(sync.encode({"Tick": k}))
            if k % 5:
                continue
            while True:
                m = await ab.recv(timeout_s=5.0)
                assert m is not None, f"no HostTick({k})"
                name = DB.get_message_by_frame_id(m.arbitration_id).name
                on_frame(k, name, m)
                if name == "HostTick":
                    assert DB.decode_message(m.arbitration_id, bytes(m.data))["Tick"] == k
                    break
