"""The host's arming of each finger: stop, clear, ConfigWrites, their acks, start, the resends, and re-arming."""

from __future__ import annotations

import enum
import logging
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from cangrip import dbc
from cangrip.dbc import Accepted, ConfigResult, NodeCommand, NodeState
from cangrip.host.outbox import Batch
from cangrip.host.scenario_map import ConfigItem
from cangrip.host.supervisor import EventKind, FingerView, Presence, SupervisorEvent

#: ``note(finger, kind, detail, level)``: a node-management event of finger 1..8 (0: the whole system)
EventSink = Callable[[int, str, str, int], None]


class Arm(enum.Enum):
    """The host's node management of one finger."""

    WAITING = "waiting"  # not heard from (or lost / reset): arm it when it is alive
    CONFIGURING = "configuring"  # stop + clear + ConfigWrites sent, waiting for every ConfigAck
    STARTING = "starting"  # start sent, waiting for the finger to report operational
    RUNNING = "running"  # operational, streamed
    FAILED = "failed"  # refused its configuration or never acked / started: left out
    LOST = "lost"  # heartbeat lost while armed: left out, even when it comes back (no auto-resume)
    RELEASED = "released"  # stopped after a RELEASE


@dataclass
class FingerArming:
    """Where one finger is in its arming: the step, since when (simulated s), the ConfigWrites not acked yet
    ((param, index) -> value), resends of the current step, arming cycles begun, why it failed."""

    arm: Arm = Arm.WAITING
    since_s: float = 0.0
    pending: dict[tuple[int, int], float] = field(default_factory=dict)
    retries: int = 0
    cycles: int = 0
    failure: str = ""
    calibrated: bool = False  # the calibrate command was sent (scenario ``calibrate``)


class ArmingSequence:
    """Arms every finger that is alive and keeps track of it (docs/host.md, docs/mcu.md).

    Per host tick (:meth:`step`): a waiting finger that is alive gets stop, clear, stop and its
    ConfigWrites; once every ConfigAck came back with the value written it gets start; once it reports
    operational it runs. ConfigWrites without ack and a start without the state are resent after
    ``config_timeout_s`` (simulated s), ``config_retries`` times, then the finger is left out (FAILED).

    :param fingers: the finger numbers (1..8).
    :param finger_config: each finger's ConfigWrites, in order.
    :param default_config: the list for a finger without one of its own.
    :param config_timeout_s: wait for ConfigAcks (and for the start) before resending, s.
    :param config_retries: resends before a finger is left out.
    :param rearm_recovered: re-arm a finger whose heartbeat comes back after a loss (else it stays lost).
    :param note: where the node-management events go.
    :param calibrate: each finger gets NodeCommand calibrate when it first reports operational.
    """

    def __init__(self, fingers: Sequence[int], finger_config: Mapping[int, tuple[ConfigItem, ...]],
                 default_config: tuple[ConfigItem, ...], *, config_timeout_s: float, config_retries: int,
                 rearm_recovered: bool, note: EventSink, calibrate: bool = False) -> None:
        self.fingers = tuple(fingers)
        self.finger_config = finger_config
        self.default_config = default_config
        self.config_timeout_s = config_timeout_s
        self.config_retries = config_retries
        self.rearm_recovered = rearm_recovered
        #: send each finger NodeCommand calibrate once it first runs (the scenario's ``calibrate``)
        self.calibrate = calibrate
        self._note = note
        self.by_finger = {f: FingerArming() for f in self.fingers}
        #: every finger running or left out (set once: the boot is over)
        self.operating = False

    def __getitem__(self, finger: int) -> FingerArming:
        return self.by_finger[finger]

    def running(self, finger: int) -> bool:
        """The finger is armed and running."""
        return self.by_finger[finger].arm is Arm.RUNNING

    def streamed(self, finger: int, view: FingerView) -> bool:
        """The finger gets set-points: started or running, alive, and not in FAULT or TIMEOUT."""
        a = self.by_finger[finger]
        return (a.arm in (Arm.STARTING, Arm.RUNNING) and view.presence is Presence.ALIVE
                and view.state not in (NodeState.FAULT, NodeState.TIMEOUT))

    def _retry(self, f: int, a: FingerArming, t: float, failed: str, failure: str) -> bool:
        """The finger's step timed out at ``t``: True when it is to be resent (a retry counted, the step's clock
        restarted); False when its retries are spent: then it is FAILED with ``failure`` (event ``failed``)."""
        if a.retries >= self.config_retries:
            a.arm, a.failure = Arm.FAILED, failure
            self._note(f, failed, a.failure, logging.ERROR)
            return False
        a.retries += 1
        a.since_s = t
        return True

    def step(self, batch: Batch, t_s: float, views: Mapping[int, FingerView], *, may_arm: bool) -> None:
        """One host tick of node management at simulated time ``t_s`` (s); commands go into ``batch``.
        ``may_arm``: a waiting finger may be armed now (not while the object is being released)."""
        t = t_s
        for f in self.fingers:
            a, v = self.by_finger[f], views[f]
            if a.arm is Arm.WAITING and v.presence is Presence.ALIVE and may_arm:
                batch.command(f, NodeCommand.STOP)
                batch.command(f, NodeCommand.CLEAR_FAULTS)
                # a finger latched in TIMEOUT/FAULT refuses the first STOP and CLEAR returns it to where it
                # was (operational): this STOP brings it to PREOP for the ConfigWrites. It also covers a
                # restarted host, whose first command the finger's E2E re-sync drops (docs/reliability.md).
                batch.command(f, NodeCommand.STOP)
                a.pending = {}
                items = self.finger_config.get(f, self.default_config)
                for it in items:
                    batch.put("ConfigWrite", f, {"ParamId": int(it.param), "Index": it.index, "Value": it.value})
                    a.pending[(int(it.param), it.index)] = it.value
                a.arm, a.since_s, a.retries, a.failure = Arm.CONFIGURING, t, 0, ""
                a.cycles += 1
                self._note(f, "configure", f"stop, clear, stop, {len(items)} ConfigWrites", logging.INFO)
            elif a.arm is Arm.CONFIGURING:
                if a.failure:
                    a.arm = Arm.FAILED
                    self._note(f, "config_failed", a.failure, logging.ERROR)
                elif not a.pending:
                    batch.command(f, NodeCommand.START)
                    a.arm, a.since_s, a.retries = Arm.STARTING, t, 0
                    self._note(f, "start", "every ConfigAck ok: start", logging.INFO)
                elif t - a.since_s > self.config_timeout_s + 1e-9 and self._retry(
                        f, a, t, "config_failed", f"{len(a.pending)} ConfigAcks missing after {a.retries} resends"):
                    for (pid, idx), val in a.pending.items():
                        batch.put("ConfigWrite", f, {"ParamId": pid, "Index": idx, "Value": val})
                    self._note(f, "config_resend", f"{len(a.pending)} ConfigWrites without ack", logging.INFO)
            elif a.arm is Arm.STARTING:
                if v.state is NodeState.OPERATIONAL and v.state_s is not None and v.state_s > a.since_s:
                    a.arm = Arm.RUNNING
                    self._note(f, "running", "reports operational", logging.INFO)
                    if self.calibrate and not a.calibrated:
                        batch.command(f, NodeCommand.CALIBRATE)  # once per boot: the scenario's ``calibrate``
                        a.calibrated = True
                        self._note(f, "calibrate", "NodeCommand calibrate (identification excitation)",
                                   logging.INFO)
                elif t - a.since_s > self.config_timeout_s + 1e-9 and self._retry(
                        f, a, t, "start_failed", f"not operational after {a.retries + 1} starts"):
                    batch.command(f, NodeCommand.START)
        if not self.operating and all(
                self.by_finger[f].arm in (Arm.RUNNING, Arm.FAILED)
                or views[f].presence is Presence.LOST for f in self.fingers):
            self.operating = True
            self._note(0, "operating", "every finger running or left out", logging.INFO)

    def on_ack(self, res: Accepted) -> None:
        """A ConfigAck: the write it answers is done, or the finger's arming fails (refused, other value)."""
        assert res.finger is not None
        a = self.by_finger.get(res.finger)
        if a is None or a.arm is not Arm.CONFIGURING:
            return
        key = (int(res.values["ParamId"] or 0), int(res.values["Index"] or 0))
        if key not in a.pending:
            return
        want = a.pending[key]
        result = ConfigResult(int(res.values["Result"] or 0))
        got = res.values["Value"]
        if result is not ConfigResult.OK:
            a.failure = f"{dbc.ParamId(key[0]).name.lower()}[{key[1]}] = {want:g} refused: {result.name.lower()}"
        elif got is None or not math.isclose(got, float(np.float32(want)), rel_tol=1e-6, abs_tol=1e-12):
            a.failure = f"{dbc.ParamId(key[0]).name.lower()}[{key[1]}] acked {got} instead of {want:g}"
        else:
            del a.pending[key]

    def on_supervision(self, e: SupervisorEvent) -> None:
        """A supervision event: a finger lost while armed is marked lost (no automatic resume); one that
        reset (or, with ``rearm_recovered``, came back) is armed again."""
        a = self.by_finger[e.finger]
        armed = a.arm in (Arm.CONFIGURING, Arm.STARTING, Arm.RUNNING)
        if e.kind is EventKind.LOST and armed:
            a.arm = Arm.LOST  # marked; it carries nothing and is not resumed when it comes back
        elif (e.kind is EventKind.RESET and (armed or a.arm is Arm.LOST)) or (
                e.kind is EventKind.RECOVERED and a.arm is Arm.LOST and self.rearm_recovered):
            a.arm = Arm.WAITING  # re-armed now that it is alive: stop, clear, configure, start
            self._note(e.finger, "rearm", f"after {e.kind.value}: stop, clear, configure, start", logging.INFO)

    def release(self, batch: Batch) -> None:
        """Stop every started or running finger (after a RELEASE's ramp): they are RELEASED."""
        for f in self.fingers:
            if self.by_finger[f].arm in (Arm.STARTING, Arm.RUNNING):
                batch.command(f, NodeCommand.STOP)
                self.by_finger[f].arm = Arm.RELEASED
