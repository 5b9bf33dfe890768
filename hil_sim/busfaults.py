"""A scenario's ``bus_faults`` -> FaultBus rules per node and scripted node actions (bus-off, crash, flood).

Each fault acts on the frames a node *sends* (every frame on a bus has exactly one sender, so dropping it
there loses it for every receiver, as the bus would), in simulated time: a fault with ``at_s`` and
``duration_s`` is active in ``[at_s, at_s + duration_s)`` (no duration: from ``at_s`` to the end), one
with neither for the whole run. ``node: ""`` puts a rate fault on every node.

| kind | effect | rate | count |
|---|---|---|---|
| drop | a frame is lost | per frame | - |
| burst | bursts of lost frames | per frame (0 = one burst at at_s) | burst length |
| duplicate | a frame goes out count+1 times | per frame | extra copies |
| delay | a frame is held back behind count later frames | per frame | frames |
| bitflip | 1..count bits of the data flipped | per frame | bits (1-3) |
| length | the data truncated or extended to 0-15 bytes | per frame | - |
| foreign | count foreign frames (random ids, remote, error) after a frame | per frame | frames |
| flood | count foreign frames into the node's receive queue at at_s | - | frames |
| busoff | the node is bus-off (its sends fail) for duration_s from at_s, then recovers | - | - |
| crash | the node's process dies at at_s; with duration_s it restarts (boots fresh) after that | - | - |
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Literal

from cangrip.dbc.faultbus import BitFlip, Delay, Drop, Duplicate, FaultRule, Foreign, ForeignKind, WrongLength
from cangrip.hil_sim.scenario import BusFault, Scenario

ActionKind = Literal["crash", "restart", "bus_off", "flood", "stall_reader"]


@dataclass(frozen=True)
class Action:
    """Something done to a node at SYNC tick ``tick``.

    :param kind: ``crash`` (the node's task is cancelled and its bus closed: silent at once),
        ``restart`` (a fresh node on a fresh bus: boots as after power-up), ``bus_off`` (its FaultBus goes
        bus-off for ``param`` s, silent when ``silent``), ``flood`` (``count`` foreign frames of kind
        ``flood_kind`` into the node's reader), ``stall_reader`` (a bus on the channel whose
        ``count``-frame queue nobody reads, from this tick on).
    :param node: "host", "plant" or "finger1".."finger8".
    """

    tick: int
    kind: ActionKind
    node: str = ""
    param: float = 0.0
    count: int = 0
    silent: bool = False
    flood_kind: ForeignKind = "mixed"

__all__ = ["bus_fault_plan", "describe", "node_names"]


def node_names(scenario: Scenario) -> list[str]:
    """The node names a bus fault may name: host, plant, finger1..fingerN."""
    return ["host", "plant", *(f"finger{i}" for i in range(1, scenario.fingers.count + 1))]


def _window(f: BusFault, end_s: float) -> tuple[float, float] | None:
    if f.at_s == 0.0 and f.duration_s == 0.0:
        return None
    return (f.at_s, f.at_s + f.duration_s if f.duration_s > 0 else end_s + 1.0)


def _rule(f: BusFault, end_s: float, dt_s: float) -> FaultRule:
    w = _window(f, end_s)
    if f.kind == "drop":
        return Drop(p=f.rate, window=w)
    if f.kind == "burst":
        if f.rate > 0:
            return Drop(p=f.rate, burst=max(1, f.count), window=w)
        # one burst: the first frame sent in the tick of at_s starts it
        return Drop(p=1.0, burst=max(1, f.count), window=(f.at_s, f.at_s + dt_s))
    if f.kind == "duplicate":
        return Duplicate(p=f.rate, copies=max(1, f.count), window=w)
    if f.kind == "delay":
        return Delay(p=f.rate, frames=max(1, f.count), window=w)
    if f.kind == "bitflip":
        return BitFlip(p=f.rate, min_bits=1, max_bits=min(3, max(1, f.count)), window=w)
    if f.kind == "length":
        return WrongLength(p=f.rate, window=w)
    if f.kind == "foreign":
        return Foreign(p=f.rate, count=max(1, f.count), kind="mixed", window=w)
    raise ValueError(f"bus fault kind {f.kind!r} is not a rate fault")


def bus_fault_plan(scenario: Scenario) -> tuple[dict[str, list[FaultRule]], list[Action]]:
    """FaultBus rules per node name and the actions by SYNC tick, for ``hil_sim.reliability.run_system``.

    :raises ValueError: a fault names a node that does not exist, or an action fault names no node
        (the message names the fault by its index in ``bus_faults``).
    """
    names = node_names(scenario)
    rate = scenario.control_rate_hz
    end_s = scenario.duration_s
    rules: dict[str, list[FaultRule]] = {}
    actions: list[Action] = []
    for i, f in enumerate(scenario.bus_faults):
        where = f"bus_faults[{i}] ({f.kind})"
        if f.node and f.node not in names:
            raise ValueError(f"{where}: node {f.node!r} is not one of {', '.join(names)}")
        tick = round(f.at_s * rate)
        if f.kind in ("busoff", "crash", "flood"):
            if not f.node:
                raise ValueError(f"{where}: needs a node")
            if f.kind == "busoff":
                actions.append(Action(tick=tick, kind="bus_off", node=f.node, param=f.duration_s or end_s))
            elif f.kind == "flood":
                actions.append(Action(tick=tick, kind="flood", node=f.node, count=max(1, f.count)))
            else:
                actions.append(Action(tick=tick, kind="crash", node=f.node))
                if f.duration_s > 0:
                    actions.append(Action(tick=round((f.at_s + f.duration_s) * rate), kind="restart",
                                          node=f.node))
            continue
        for node in [f.node] if f.node else names:
            rules.setdefault(node, []).append(_rule(f, end_s, 1.0 / rate))
    return rules, sorted(actions, key=lambda a: a.tick)


def describe(faults: Mapping[str, Sequence[FaultRule]], actions: Sequence[Action]) -> list[str]:
    """One line per planned fault, for the run's log and report."""
    out = [f"{node}: {type(r).__name__} p={r.p} window={r.window}" for node, rs in faults.items() for r in rs]
    out += [f"{a.node}: {a.kind} at tick {a.tick}" for a in actions]
    return out
