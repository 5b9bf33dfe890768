"""``RigClock``: the console owns the simulated time of a lockstep rig in its own process.

The plant of such a rig (``BenchRig(..., gate=gate)``) waits at ``hil_sim.rig``'s gate before each tick's
SYNC, the mechanism :class:`cangrip.hil_sim.rig.Rig` uses for ``step`` / ``run_for``: while it waits, every
other node has answered the last tick and no clock runs. The clock lets it run a given number of ticks (as
fast as the nodes answer, or paced at ``speed`` times real time), stops it early (a ``run until`` condition
met at a host tick), or lets it run freely until :meth:`pause`.

``tick`` is the number of ticks run: the plant waits at the start of this tick; ``t_s = tick / rate``.
"""

from __future__ import annotations

import asyncio
import math
from typing import Any

from cangrip.hil_sim.rig import Gate

#: a paced run raises the gate this often, wall s
PACE_S = 0.01


class RigClock:
    """The gate of a lockstep plant, held by the console.

    :param gate: the gate the rig's plant waits at (``BenchRig(..., gate=gate)``).
    :param rate_hz: control ticks per simulated s.
    :param end_tick: the tick the plant's run ends before (its duration).
    """

    def __init__(self, gate: Gate, rate_hz: float, end_tick: int) -> None:
        self.gate = gate
        self.rate_hz = rate_hz
        self.end_tick = end_tick
        #: real-time multiple of paced runs (``run``, ``run for``, ``run until``); None: as fast as the nodes answer
        self.speed: float | None = 1.0
        #: True while running freely (``run`` without arguments) until :meth:`pause`
        self.free = False
        self._plant: asyncio.Task[Any] | None = None
        self._pacer: asyncio.Task[None] | None = None

    def attach(self, plant: asyncio.Task[Any]) -> None:
        """The plant's task (its end ends every wait)."""
        self._plant = plant

    @property
    def plant(self) -> asyncio.Task[Any] | None:
        """The plant's task (None before :meth:`attach`)."""
        return self._plant

    @property
    def tick(self) -> int:
        """The ticks run so far (the plant waits, or will next wait, at the start of this tick)."""
        return self.gate.limit

    @property
    def t_s(self) -> float:
        return self.tick / self.rate_hz

    @property
    def ended(self) -> bool:
        return self._plant is not None and self._plant.done()

    def _stop_pacer(self) -> None:
        if self._pacer is not None:
            self._pacer.cancel()
            self._pacer = None

    def allow(self, limit: int, *, paced: bool = False) -> None:
        """Let the plant run to tick ``limit`` (capped at the end), at once or paced at ``speed``."""
        self._stop_pacer()
        limit = min(limit, self.end_tick)
        if not paced or self.speed is None:
            self.gate.allow(max(limit, self.gate.limit))
            return
        self._pacer = asyncio.get_running_loop().create_task(self._pace(limit, self.speed), name="console-pacer")

    async def _pace(self, limit: int, speed: float) -> None:
        loop = asyncio.get_running_loop()
        start, t0 = self.gate.limit, loop.time()
        while self.gate.limit < limit:
            due = start + math.floor((loop.time() - t0) * self.rate_hz * speed)
            if due > self.gate.limit:
                self.gate.allow(min(due, limit))
            await asyncio.sleep(PACE_S)

    def stop_at(self, tick: int) -> None:
        """Stop the plant at the start of ``tick`` at the latest (a condition met: nothing runs past it)."""
        self._stop_pacer()
        self.free = False
        self.gate.limit = min(self.gate.limit, tick)

    async def parked(self) -> None:
        """Until the plant waits at the gate (or its run has ended)."""
        if self._plant is None:
            return
        await self.gate.parked(self._plant)
        if self.gate.at is not None:  # a limit lowered after the plant passed it: it waits where it is
            self.gate.limit = self.gate.at

    async def advance(self, ticks: int, *, paced: bool = False) -> None:
        """Run ``ticks`` more ticks and wait until the plant waits again."""
        self.free = False
        self.allow(self.tick + ticks, paced=paced)
        await self.parked()

    def run_free(self) -> None:
        """Run until :meth:`pause` (or the end), paced at ``speed``."""
        self.allow(self.end_tick, paced=True)
        self.free = True

    async def pause(self) -> None:
        """Stop the plant at its next tick's start and wait until it waits there."""
        self._stop_pacer()
        self.free = False
        self.gate.limit = 0  # the gate stops it at whatever tick it reaches next
        await self.parked()

    def close(self) -> None:
        """Release the plant for good (it ends at its gate): before the rig stops."""
        self._stop_pacer()
        self.free = False
        self.gate.close()
