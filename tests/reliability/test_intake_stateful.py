"""Stateful property test of a finger's command intake (the MCU's receiver + its pure frame-level program).

Hypothesis interleaves valid host commands, drops, duplicates, delayed (held) frames, 1-2-bit corruptions,
clears and the passing of control ticks, and checks them against a small model of what must happen:

- the receiver follows the documented sequence check, modelled on the counters: a frame 1-3 counts
  after the reference within the 0.1 s age deadline is accepted; a repeated or older one, and any frame
  older than the deadline since the reference, is rejected; after such a silence a frame ahead of the
  newest accepted counter re-synchronises the reference forward, one that is not (a repeat or older)
  never moves it backwards: only a run of 3 consecutive in-sequence such frames does (a restarted
  sender), and only then may a repeat pass (counted as the documented residual, not asserted);
- a corrupted (1-2 bits) frame is rejected; no frame is ever accepted twice, and the program executes
  exactly the accepted TipTarget/ForceSetpoint commands;
- the watchdog is fed by accepted commands only: more than 0.2 s (+ 2 ticks) without one latches
  COMMAND_TIMEOUT, less never does; the latch holds through every command but CLEAR_FAULTS.
"""

from __future__ import annotations

import can
from hypothesis import HealthCheck, settings
from hypothesis import strategies as st
from hypothesis.stateful import RuleBasedStateMachine, initialize, invariant, precondition, rule

from cangrip import dbc
from cangrip.dbc import Accepted, NodeCommand, NodeState
from cangrip.firmware_py.kinematics import fk
from cangrip.firmware_py.node import MCU_FRAMES, McuProgram

PROTO = dbc.load_protocol()
Q0 = (0.3, 0.5, 0.4)  # the constant encoder reading, rad (the finger holds still)
TIP = fk(Q0, 0.04)[2]
STREAMS = ("TipTarget", "ForceSetpoint")
DT = PROTO.control_period_s
TIMEOUT_TICKS = round(0.2 / DT)
MAX_AGE_S = 0.1  # the receiver's age deadline of the 20 ms command frames (docs/protocol.md)


class Intake(RuleBasedStateMachine):
    """Finger 1's receiver and program against the model."""

    @initialize()
    def boot(self) -> None:
        self.prog = McuProgram(PROTO, 1)
        self.rx = PROTO.receiver(PROTO.names(MCU_FRAMES, [1]) | {"SYNC"})
        self.enc = {b: PROTO.encoder(b, 1) for b in (*STREAMS, "NodeCommand")}
        self.sync = PROTO.encoder("SYNC")
        self.sensors = PROTO.encoder("Encoders", 1)
        self.tick = 0
        self.prog.boot()
        # model
        self.accepted = {b: 0 for b in STREAMS}
        self.executed: dict[str, set[bytes]] = {b: set() for b in STREAMS}
        self.ref: dict[str, int] = {}
        self.newest: dict[str, int] = {}  # the receiver's newest accepted (or backward-adopted) counter
        self.high: dict[str, int] = {}  # the newest counter ever accepted
        self.run: dict[str, tuple[int, int]] = {}  # (last counter, length) of consecutive rejected frames
        self.window = {b: False for b in STREAMS}
        self.residual = 0
        self.ref_tick: dict[str, int] = {}
        self.held: dict[str, list[can.Message]] = {b: [] for b in STREAMS}
        self.fed_tick = 0  # the SYNC tick at which the last accepted command was applied
        self.latched = False
        self._step()
        self._command(NodeCommand.START)
        self._step()
        assert self.prog.state == NodeState.OPERATIONAL

    # ---- plumbing --------------------------------------------------------------------------------

    def _receive(self, msg: can.Message) -> bool:
        res = self.rx.receive(msg, now=self.prog.now_s)
        if isinstance(res, Accepted):
            self.prog.on_accepted(res)
            self.fed_tick = self.tick + 1  # applied (and feeding the watchdog) at the next SYNC
            return True
        self.prog.on_rejected(res)
        return False

    def _step(self) -> None:
        self.tick += 1
        for msg in (self.sync.encode({"Tick": self.tick}),
                    self.sensors.encode({"Q1": Q0[0], "Q2": Q0[1], "Q3": Q0[2], "Transducer1": 0,
                                         "Transducer2": 0, "Transducer3": 0})):
            res = self.rx.receive(msg, now=self.tick * DT)
            assert isinstance(res, Accepted)
            self.prog.on_accepted(res)
        overdue = self.tick - self.fed_tick
        if overdue > TIMEOUT_TICKS + 2:
            self.latched = True
        elif overdue >= TIMEOUT_TICKS - 1 and self.prog.state == NodeState.TIMEOUT:
            self.latched = True  # the model allows either within a tick or two of the timeout

    def _command(self, cmd: NodeCommand) -> bool:
        return self._receive(self.enc["NodeCommand"].encode({"Command": int(cmd)}))

    def _frame(self, base: str) -> can.Message:
        if base == "TipTarget":
            return self.enc[base].encode({"X": float(TIP[0]), "Y": float(TIP[1]), "Phi": None})
        return self.enc[base].encode({"Fx": 0.0, "Fy": 0.0})

    # ---- the model of the receiver's sequence check (docs/protocol.md, E2E) --------------------------

    def _aged(self, base: str) -> bool:
        # the receiver's own arithmetic: now - t_ref > max_age_s, times tick * DT (simulated s)
        return base in self.ref and self.tick * DT - self.ref_tick[base] * DT > MAX_AGE_S

    def _expect(self, base: str, counter: int) -> str:
        """What the documented check must do with ``counter`` now: accept, reject or either."""
        ref = self.ref.get(base)
        if ref is None:
            return "either"
        if self._aged(base):
            return "reject"  # stale: older than the age deadline since the reference
        delta = (counter - ref) & 0xFF
        if delta == 0 or delta >= 128:
            return "reject"  # repeated or older
        return "accept" if delta <= 3 else "either"  # longer gaps: accepted if the elapsed time explains them

    def _extend_run(self, base: str, counter: int) -> int:
        last, n = self.run.get(base, (None, 0))
        n = n + 1 if last is not None and 1 <= ((counter - last) & 0xFF) <= 3 else 1
        self.run[base] = (counter, n)
        return n

    @staticmethod
    def _ahead(counter: int, of: int | None) -> bool:
        return of is None or 1 <= ((counter - of) & 0xFF) < 128

    def _deliver(self, base: str, msg: can.Message) -> None:
        counter = msg.data[1]
        want = self._expect(base, counter)
        aged = self._aged(base)
        ok = self._receive(msg)
        assert want != "accept" or ok, f"{base} counter {counter} (reference {self.ref.get(base)}) refused"
        assert want != "reject" or not ok, f"{base} counter {counter} (reference {self.ref.get(base)}) accepted"
        if ok:
            key = bytes(msg.data)
            if self._ahead(counter, self.high.get(base)):
                self.window[base] = False
                self.high[base] = counter
            if self.window[base]:
                self.residual += key in self.executed[base]
            else:
                assert key not in self.executed[base], "a frame accepted twice"
            self.executed[base].add(key)
            self.accepted[base] += 1
            self.ref[base], self.ref_tick[base], self.newest[base] = counter, self.tick, counter
            self.run.pop(base, None)
        elif aged:  # after a silence: forward re-sync, or (not ahead) only a run of 3 moves it backwards
            if self._ahead(counter, self.newest.get(base)):
                self.ref[base], self.ref_tick[base] = counter, self.tick
                self.run.pop(base, None)
            elif self._extend_run(base, counter) >= 3:
                # adopted a counter not newer than the newest accepted one (what a restarted sender
                # needs): until a newer frame is accepted, repeats may pass; counted, not asserted
                self.window[base] = True
                self.ref[base], self.ref_tick[base], self.newest[base] = counter, self.tick, counter
                self.run.pop(base, None)
        elif base in self.ref and (counter - self.ref[base]) & 0xFF:
            self._extend_run(base, counter)  # a wrong sequence (not a repeat) may begin a restart run

    # ---- rules -----------------------------------------------------------------------------------

    @rule(base=st.sampled_from(STREAMS))
    def valid(self, base: str) -> None:
        self._deliver(base, self._frame(base))

    @rule(base=st.sampled_from(STREAMS))
    def drop(self, base: str) -> None:
        self.held[base].append(self._frame(base))

    @precondition(lambda self: any(self.executed.values()))
    @rule(data=st.data())
    def duplicate(self, data: st.DataObject) -> None:
        base = data.draw(st.sampled_from([b for b in STREAMS if self.executed[b]]))
        frames = sorted(self.executed[base])
        msg = can.Message(arbitration_id=PROTO.info(base, 1).frame_id, data=data.draw(st.sampled_from(frames)),
                          is_extended_id=False)
        self._deliver(base, msg)

    @precondition(lambda self: any(self.held.values()))
    @rule(data=st.data())
    def delayed(self, data: st.DataObject) -> None:
        base = data.draw(st.sampled_from([b for b in STREAMS if self.held[b]]))
        msg = self.held[base].pop(data.draw(st.integers(0, len(self.held[base]) - 1)))
        self._deliver(base, msg)

    @rule(base=st.sampled_from(STREAMS), bits=st.lists(st.integers(0, 63), min_size=1, max_size=2, unique=True))
    def corrupt(self, base: str, bits: list[int]) -> None:
        msg = self._frame(base)
        data = bytearray(msg.data)
        for b in {b % (8 * len(data)) for b in bits}:
            data[b // 8] ^= 1 << (b % 8)
        bad = can.Message(arbitration_id=msg.arbitration_id, data=data, is_extended_id=False)
        assert not self._receive(bad), f"a {len(bits)}-bit corruption was accepted"

    @rule()
    def clear(self) -> None:
        if self._command(NodeCommand.CLEAR_FAULTS):
            self._step()  # applied at this SYNC
            self.latched = False

    @rule(n=st.integers(1, 60))
    def ticks(self, n: int) -> None:
        for _ in range(n):
            self._step()

    # ---- invariants ----------------------------------------------------------------------------

    @invariant()
    def executed_once(self) -> None:
        c = self.prog.summary.commands
        pending = sum(1 for a in self.prog._queue if a.base in STREAMS)
        assert c["target"] + c["force"] + pending == sum(self.accepted.values()), "executed != accepted"

    @invariant()
    def watchdog(self) -> None:
        st_ = self.prog.state
        if self.latched:
            assert st_ == NodeState.TIMEOUT, f"overdue by {self.tick - self.fed_tick} ticks but {st_.name}"
        elif self.tick - self.fed_tick < TIMEOUT_TICKS - 1:
            assert st_ == NodeState.OPERATIONAL, f"{st_.name} though fed {self.tick - self.fed_tick} ticks ago"


Intake.TestCase.settings = settings(max_examples=40, stateful_step_count=30, deadline=None,
                                    suppress_health_check=[HealthCheck.too_slow])
TestIntake = Intake.TestCase
