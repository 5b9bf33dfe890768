"""The run report: figures computed from the recorded candump log (so one and several processes agree).

Everything here reads the log through the DBC codec; node summaries (plant truth, host decisions) are
merged in when the nodes ran in this process or printed them. Time is the plant's SYNC clock: a frame's
time is the tick of the last SYNC before it divided by the control rate, whatever its timestamp says.
"""

from __future__ import annotations

import math
from collections import Counter, defaultdict
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
import numpy as np

from cangrip import dbc
from cangrip.dbc.candump import LogError, LogFrame, read_log
from cangrip.firmware_py.kinematics import fk
from cangrip.hil_sim.scenario import Scenario

#: candump-L frame bits on the wire, worst case with stuffing: 55 + 10 n for an 11-bit id (canframelen.h)
_BASE_BITS, _BITS_PER_BYTE = 55, 10


@dataclass
class FingerSeries:
    """What one finger's frames said over the run (times in s, positions in the finger's base frame)."""

    t_enc: list[float] = field(default_factory=list)
    q_meas: list[tuple[float, float, float]] = field(default_factory=list)
    t_host: list[float] = field(default_factory=list)
    tip_meas: list[tuple[float, float]] = field(default_factory=list)
    tip_goal: list[tuple[float, float]] = field(default_factory=list)  # TipReport: target or nearest point
    tip_target: list[tuple[float, float]] = field(default_factory=list)  # the host's TipTarget
    ik_status_counts: Counter[str] = field(default_factory=Counter)
    faults_seen: dict[str, float] = field(default_factory=dict)  # fault name -> first time
    blocked_seen: dict[int, float] = field(default_factory=dict)  # joint -> first time reported blocked
    states: Counter[str] = field(default_factory=Counter)


@dataclass
class LogData:
    """A decoded run log."""

    rate_hz: float
    frames: int = 0
    bits: int = 0
    ticks: int = 0
    rejected: Counter[str] = field(default_factory=Counter)
    bad_lines: int = 0
    fingers: dict[int, FingerSeries] = field(default_factory=lambda: defaultdict(FingerSeries))
    t_pose: list[float] = field(default_factory=list)
    pose: list[tuple[float, float, float]] = field(default_factory=list)
    plant_events: list[dict[str, Any]] = field(default_factory=list)


def read_run_log(path: str | Path, scenario: Scenario, proto: dbc.Protocol | None = None) -> LogData:
    """Decode a candump -L log of a run (stateless decode: CRC checked, sequence not)."""
    return log_from_frames(read_log(path), scenario, proto)


def log_from_frames(items: Iterable[can.Message | LogFrame | LogError], scenario: Scenario,
                    proto: dbc.Protocol | None = None) -> LogData:
    """What :func:`read_run_log` makes of a log, from its frames: the frames a run wrote to its log, in the
    log's order (``run_inprocess(frames=...)``), or the items of :func:`~cangrip.dbc.candump.read_log`
    (a ``LogError`` is a bad line). A frame's timestamp is not used: time is the SYNC tick."""
    proto = proto or dbc.load_protocol()
    rate = scenario.control_rate_hz
    link = scenario.fingers.link_length_m
    data = LogData(rate_hz=rate)
    tick = 0
    last_target: dict[int, tuple[float, float]] = {}
    #: TipTargets heard in the current tick: in force from the next SYNC on, as the MCU applies them, so the
    #: figures do not depend on how a multi-process log interleaves the host's and the MCUs' frames
    pending_target: dict[int, tuple[float, float]] = {}
    last_goal: dict[int, tuple[float, float]] = {}
    last_q: dict[int, tuple[float, float, float]] = {}
    last_seq: dict[int, int] = {}
    for item in items:
        if isinstance(item, LogError):
            data.bad_lines += 1
            continue
        msg = item.msg if isinstance(item, LogFrame) else item
        data.frames += 1
        data.bits += _BASE_BITS + _BITS_PER_BYTE * len(msg.data)
        res = proto.decode(msg)
        if isinstance(res, dbc.Rejected):
            data.rejected[res.reason.value] += 1
            continue
        v, f = res.values, res.finger
        if res.base == "SYNC":
            last_target.update(pending_target)
            pending_target.clear()
            tick = int(v["Tick"] or 0)
            data.ticks = max(data.ticks, tick + 1)
            continue
        t = tick / rate
        if res.base == "ObjectPose":
            data.t_pose.append(t)
            data.pose.append((float(v["X"] or 0.0), float(v["Y"] or 0.0), float(v["Theta"] or 0.0)))
        elif res.base == "PlantEvent":
            data.plant_events.append({
                "t_s": int(v["Tick"] or 0) / rate, "tick": int(v["Tick"] or 0),
                "event": dbc.PlantEventKind(int(v["Event"] or 0)).name.lower(),
                "finger": int(v["Finger"] or 0), "joint": int(v["Joint"] or 0),
                "kind": _enum_name(dbc.FaultKind, v["Kind"]),
            })
        elif f is None:
            continue
        elif res.base == "Encoders":
            qs = (v["Q1"], v["Q2"], v["Q3"])
            if all(q is not None for q in qs):
                q = (float(qs[0]), float(qs[1]), float(qs[2]))  # type: ignore[arg-type]
                last_q[f] = q
                s = data.fingers[f]
                s.t_enc.append(t)
                s.q_meas.append(q)
        elif res.base == "TipTarget":
            pending_target[f] = (float(v["X"] or 0.0), float(v["Y"] or 0.0))
        elif res.base == "TipReport":
            last_goal[f] = (float(v["X"] or 0.0), float(v["Y"] or 0.0))
        elif res.base == "Status":
            s = data.fingers[f]
            s.states[_enum_name(dbc.NodeState, v["State"])] += 1
            seq = int(v["TargetSeq"] or 0)
            ik = _enum_name(dbc.IkStatus, v["IkStatus"])
            if ik != "no_target" and last_seq.get(f) != seq:
                s.ik_status_counts[ik] += 1
            last_seq[f] = seq
            for bit in dbc.Fault:
                if int(v["Faults"] or 0) & bit and bit.name:
                    s.faults_seen.setdefault(bit.name, t)
            for j in range(3):
                if int(v["BlockedMask"] or 0) & (1 << j):
                    s.blocked_seen.setdefault(j + 1, t)
            if f in last_q and f in last_goal:
                _m1, _m2, tip = fk(last_q[f], link)
                s.t_host.append(t)
                s.tip_meas.append((float(tip[0]), float(tip[1])))
                s.tip_goal.append(last_goal[f])
                s.tip_target.append(last_target.get(f, last_goal[f]))
    return data


def _enum_name(enum: Any, value: float | None) -> str:
    try:
        return str(enum(int(value or 0)).name).lower()
    except ValueError:
        return f"unknown_{value}"


def desired_pose(scenario: Scenario, times: np.ndarray) -> np.ndarray:
    """The scenario's planned object pose (x, y, θ) at ``times`` (n, 3), before any re-planning."""
    from cangrip.host.scenario_map import trajectory_from_scenario

    traj = trajectory_from_scenario(scenario)
    poses, _vel, _acc = traj.evaluate(np.asarray(times, dtype=float))
    return np.asarray(poses, dtype=float)


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(x)))) if len(x) else 0.0


def build_report(scenario: Scenario, log: LogData, *, wall_s: float, summaries: dict[str, Any] | None = None,
                 bitrate: int | None = None, mode: str = "in-process") -> dict[str, Any]:
    """The report.json content (see the README for the keys)."""
    summaries = summaries or {}
    duration = log.ticks / log.rate_hz if log.ticks else 0.0
    fingers = []
    for i in range(1, scenario.fingers.count + 1):
        s = log.fingers.get(i, FingerSeries())
        err = np.hypot(*(np.asarray(s.tip_meas) - np.asarray(s.tip_goal)).T) if s.tip_meas else np.zeros(0)
        to_target = (np.hypot(*(np.asarray(s.tip_meas) - np.asarray(s.tip_target)).T) if s.tip_meas
                     else np.zeros(0))
        fingers.append({
            "finger": i,
            "tip_rms_error_m": _rms(err),
            "tip_max_error_m": float(err.max()) if len(err) else 0.0,
            "target_rms_error_m": _rms(to_target),
            "target_max_error_m": float(to_target.max()) if len(to_target) else 0.0,
            "faults": sorted(s.faults_seen),
            "blocked_joints": sorted(s.blocked_seen),
            "ik_status_counts": dict(sorted(s.ik_status_counts.items())),
            "states": dict(sorted(s.states.items())),
        })
    obj: dict[str, Any] = {"pose_rms_error_m": 0.0, "pose_max_error_m": 0.0, "theta_rms_error_rad": 0.0,
                           "dropped": False}
    if log.pose:
        t = np.asarray(log.t_pose)
        actual = np.asarray(log.pose)
        want = desired_pose(scenario, t)
        d = np.hypot(actual[:, 0] - want[:, 0], actual[:, 1] - want[:, 1])
        dth = np.angle(np.exp(1j * (actual[:, 2] - want[:, 2])))
        obj.update(pose_rms_error_m=_rms(d), pose_max_error_m=float(d.max()), theta_rms_error_rad=_rms(dth),
                   final_pose=[float(x) for x in actual[-1]])
        plan = np.asarray((summaries.get("host") or {}).get("plan_in_force") or [], dtype=float)
        if len(plan):  # against the plan in force (the held pose after HOLD, the new plan after REPLAN)
            tp = plan[:, 0]
            live = t >= tp[0]
            ref = np.stack([np.interp(t[live], tp, plan[:, k]) for k in (1, 2, 3)], axis=1)
            dp = np.hypot(actual[live, 0] - ref[:, 0], actual[live, 1] - ref[:, 1])
            obj.update(plan_rms_error_m=_rms(dp), plan_max_error_m=float(dp.max()) if len(dp) else 0.0)
    plant = summaries.get("plant") or {}
    if "dropped" in plant:
        obj["dropped"] = bool(plant["dropped"])
    rate_bits = bitrate or scenario.bus.bitrate
    injected = [e for e in log.plant_events if e["event"] == "fault_applied"]
    bus_faults = summaries.get("bus_faults") or {}
    for a in bus_faults.get("actions_done", []):
        kind, _, node = str(a["action"]).partition(" ")
        finger = int(node.removeprefix("finger")) if node.startswith("finger") else 0
        injected.append({"t_s": a["t_s"], "tick": a["tick"], "event": "bus_fault", "kind": kind, "node": node,
                         "finger": finger, "joint": 0})
    injected.sort(key=lambda e: e["t_s"])
    detected = []
    for i in range(1, scenario.fingers.count + 1):
        s = log.fingers.get(i, FingerSeries())
        for name, t0 in s.faults_seen.items():
            detected.append({"finger": i, "fault": name, "t_s": t0, "tick": round(t0 * log.rate_hz)})
        for j, t0 in s.blocked_seen.items():
            detected.append({"finger": i, "fault": f"blocked_joint_{j}", "joint": j, "t_s": t0,
                             "tick": round(t0 * log.rate_hz)})
    for d_ in detected:
        inj = [e for e in injected if e["finger"] == d_["finger"] and e["t_s"] <= d_["t_s"]]
        if inj:
            d_["latency_s"] = d_["t_s"] - inj[-1]["t_s"]
    host = summaries.get("host") or {}
    rejected = Counter(log.rejected)
    for node in summaries.values():
        if isinstance(node, dict) and isinstance(node.get("rejected"), dict):
            for reason, n in node["rejected"].items():
                rejected[f"rx:{reason}"] += int(n)
    return {
        "scenario": scenario.name,
        "seed": scenario.seed,
        "mode": mode,
        "clock": scenario.mode,
        "duration_s": duration,
        "wall_s": wall_s,
        "speed_x_realtime": duration / wall_s if wall_s > 0 else math.inf,
        "ticks": log.ticks,
        "fingers": fingers,
        "object": obj,
        "bus": {
            "frames": log.frames,
            "bits": log.bits,
            "load_percent": 100.0 * log.bits / duration / rate_bits if duration else 0.0,
            "bitrate": rate_bits,
            "rejected": sum(rejected.values()),
            "rejected_by_reason": dict(sorted(rejected.items())),
            "bad_log_lines": log.bad_lines,
            "faults_injected_by_node": bus_faults.get("injected", {}),
        },
        "faults_injected": injected,
        "faults_detected": sorted(detected, key=lambda d: d["t_s"]),
        "decisions": host.get("decisions", []),
        "nodes": summaries,
    }


def format_summary(report: dict[str, Any]) -> str:
    """A plain-text summary table of a report, for the terminal."""
    lines = [
        f"scenario {report['scenario']} (seed {report['seed']}, {report['clock']}, {report['mode']}): "
        f"{report['duration_s']:.2f} s simulated in {report['wall_s']:.1f} s wall "
        f"({report['speed_x_realtime']:.2f}x real time), {report['ticks']} ticks",
        "",
        f"{'finger':>6}  {'tip rms mm':>10}  {'tip max mm':>10}  {'target rms mm':>13}  "
        f"{'faults':<28} ik outcomes",
    ]
    for f in report["fingers"]:
        faults = ",".join(f["faults"]) or "-"
        if f["blocked_joints"]:
            faults += f" (blocked {','.join(map(str, f['blocked_joints']))})"
        ik = " ".join(f"{k}={v}" for k, v in f["ik_status_counts"].items()) or "-"
        lines.append(f"{f['finger']:>6}  {f['tip_rms_error_m'] * 1e3:>10.3f}  {f['tip_max_error_m'] * 1e3:>10.3f}  "
                     f"{f['target_rms_error_m'] * 1e3:>13.3f}  {faults:<28} {ik}")
    o, b = report["object"], report["bus"]
    lines += [
        "",
        f"object: pose rms error {o['pose_rms_error_m'] * 1e3:.3f} mm, max {o['pose_max_error_m'] * 1e3:.3f} mm "
        f"(against the original plan), theta rms {o['theta_rms_error_rad'] * 1e3:.2f} mrad, "
        f"dropped: {'YES' if o['dropped'] else 'no'}",
        *([f"        against the plan in force: rms {o['plan_rms_error_m'] * 1e3:.3f} mm, "
           f"max {o['plan_max_error_m'] * 1e3:.3f} mm"] if "plan_rms_error_m" in o else []),
        f"bus: {b['frames']} frames, load {b['load_percent']:.1f} % of {b['bitrate'] / 1e6:g} Mbit/s, "
        f"rejected {b['rejected']}" + (f" {b['rejected_by_reason']}" if b["rejected"] else ""),
        f"faults injected: {len(report['faults_injected'])}, detected: {len(report['faults_detected'])}",
    ]
    for d in report["faults_detected"]:
        lat = f", {d['latency_s'] * 1e3:.0f} ms after injection" if "latency_s" in d else ""
        lines.append(f"  t={d['t_s']:.3f} s finger {d['finger']}: {d['fault']}{lat}")
    lines.append(f"decisions: {len(report['decisions'])}")
    for d in report["decisions"]:
        lines.append(f"  t={float(d.get('t_s', 0.0)):.3f} s {d.get('action', '?')}: {d.get('reason', '')}")
    return "\n".join(lines)
