"""The run report: figures computed from the recorded candump log (so one and several processes agree).

Everything here reads the log through the DBC codec; node summaries (plant truth, host decisions) are
merged in when the nodes ran in this process or printed them. Time is the plant's SYNC clock: a frame's
time is the tick of the last SYNC before it divided by the control rate, whatever its timestamp says.

A run folder holds ``report.json``, the summary (:class:`Report`; its JSON Schema is
``report.schema.json`` beside this module, :func:`report_schema`), and ``series.csv``, the per-host-tick
series (the plant's truth and the host's plan in force, :data:`SERIES_COLUMNS`; :func:`read_series`).
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import types
import typing
from collections import Counter, defaultdict
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Self

import can
import numpy as np

from cangrip import dbc
from cangrip.dbc.candump import LogError, LogFrame, read_log
from cangrip.dbc.codec import load_profile
from cangrip.firmware_py.kinematics import fk
from cangrip.hil_sim.busload import message_s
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


def _decoded(items: Iterable[can.Message | LogFrame | LogError], proto: dbc.Protocol, data: LogData,
             scenario: Scenario) -> Iterator[dbc.Accepted]:
    """The accepted messages of a log, in order (an FD frame: the classic messages it bundles), counting
    frames, bad lines, rejections and the worst-case wire bits (FD: nominal-rate equivalent) into ``data``."""
    bitrate, data_bitrate = scenario.bus.bitrate, scenario.bus.data_bitrate
    for item in items:
        if isinstance(item, LogError):
            data.bad_lines += 1
            continue
        msg = item.msg if isinstance(item, LogFrame) else item
        data.frames += 1
        if msg.is_fd:
            data.bits += round(message_s(msg, bitrate, data_bitrate) * bitrate)
        else:
            data.bits += _BASE_BITS + _BITS_PER_BYTE * len(msg.data)
        res = proto.decode(msg)
        if isinstance(res, dbc.Rejected):
            data.rejected[res.reason.value] += 1
            continue
        if proto.parts:
            yield from proto.split(res)
        else:
            yield res


def log_from_frames(items: Iterable[can.Message | LogFrame | LogError], scenario: Scenario,
                    proto: dbc.Protocol | None = None) -> LogData:
    """What :func:`read_run_log` makes of a log, from its frames: the frames a run wrote to its log, in the
    log's order (``run_inprocess(frames=...)``), or the items of :func:`~cangrip.dbc.candump.read_log`
    (a ``LogError`` is a bad line). A frame's timestamp is not used: time is the SYNC tick."""
    proto = proto or load_profile(scenario.bus.protocol)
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
    for res in _decoded(items, proto, data, scenario):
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


#: outcomes of a run in which the object stays in the fingers (:func:`run_outcome`)
SUCCESS_OUTCOMES = ("carried", "held")


def run_outcome(report: dict[str, Any]) -> str:
    """What became of the object: "dropped" (the plant lost every contact), "released" (the host decided
    RELEASE: it set the object down), "held" (the host decided HOLD: kept still in the fingers) or
    "carried" (to the end of the plan in force, replanned or not). Only the first two are failures
    (:data:`SUCCESS_OUTCOMES`): ``cangrip run`` exits 3 for them."""
    actions = {d.get("action") for d in report.get("decisions", [])}
    if report.get("object", {}).get("dropped"):
        return "dropped"
    if "release" in actions:
        return "released"
    if "hold" in actions:
        return "held"
    return "carried"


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
    if isinstance(plant.get("collisions"), list):
        collisions = [dict(c) for c in plant["collisions"]]
    else:  # the log alone: the PlantEvent frames (Joint = the link), without depth and length
        collisions = [{"tick": e["tick"], "t_s": e["t_s"], "finger": e["finger"], "link": e["joint"],
                       "other": "unknown", "depth_m": None, "ticks": None}
                      for e in log.plant_events if e["event"] == "collision"]
    rejected = Counter(log.rejected)
    for node in summaries.values():
        if isinstance(node, dict) and isinstance(node.get("rejected"), dict):
            for reason, n in node["rejected"].items():
                rejected[f"rx:{reason}"] += int(n)
    report: dict[str, Any] = {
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
        "collisions": collisions,
        "nodes": summaries,
    }
    report["outcome"] = run_outcome(report)
    return report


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
    coll = report.get("collisions", [])
    lines.append(f"link collisions: {len(coll)}")
    for c in coll[:10]:
        depth = "" if c.get("depth_m") is None else f", {c['depth_m'] * 1e3:.3f} mm deep"
        lines.append(f"  t={c['t_s']:.3f} s finger {c['finger']} link {c['link']} into {c['other']}{depth}")
    if len(coll) > 10:
        lines.append(f"  ... and {len(coll) - 10} more (report.json)")
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------------------------
# the per-tick series beside the report


#: the series file of a run folder, beside report.json
SERIES_FILE = "series.csv"
#: the per-finger columns of series.csv, ``f{finger}_`` + name (SI units; booleans 0/1)
SERIES_FINGER_COLUMNS = ("q1_rad", "q2_rad", "q3_rad", "tip_x_m", "tip_y_m", "normal_force_N", "force_x_N",
                         "force_y_N", "contact", "slipping", "seized1", "seized2", "seized3")
#: the columns of series.csv for ``fingers`` fingers, in order: the tick, its time, the true object pose, the
#: plant's dropped flag, each finger's truth, and the host's plan in force (empty where the plant or the host
#: gave no value for that tick)
def series_columns(fingers: int) -> list[str]:
    """The column names of series.csv for a run of ``fingers`` fingers (see :data:`SERIES_FINGER_COLUMNS`)."""
    cols = ["tick", "t_s", "object_x_m", "object_y_m", "object_theta_rad", "dropped"]
    for i in range(1, fingers + 1):
        cols += [f"f{i}_{c}" for c in SERIES_FINGER_COLUMNS]
    return [*cols, "plan_x_m", "plan_y_m", "plan_theta_rad"]


def _truth_row(rec: Mapping[str, Any], n: int) -> dict[str, Any]:
    row: dict[str, Any] = {}
    pose = rec.get("object_pose") or [None] * 3
    row.update(object_x_m=pose[0], object_y_m=pose[1], object_theta_rad=pose[2], dropped=rec.get("dropped"))
    for i in range(n):
        def at(key: str, k: int | None = None, i: int = i) -> Any:
            v = rec.get(key)
            if not isinstance(v, list) or i >= len(v):
                return None
            return v[i] if k is None else (v[i][k] if isinstance(v[i], list) and k < len(v[i]) else None)

        p = f"f{i + 1}_"
        for j in range(3):
            row[f"{p}q{j + 1}_rad"] = at("q_rad", j)
            row[f"{p}seized{j + 1}"] = at("seized", j)
        row.update({f"{p}tip_x_m": at("tips_w_m", 0), f"{p}tip_y_m": at("tips_w_m", 1),
                    f"{p}normal_force_N": at("normal_force_N"), f"{p}force_x_N": at("force_on_object_w_N", 0),
                    f"{p}force_y_N": at("force_on_object_w_N", 1), f"{p}contact": at("contact"),
                    f"{p}slipping": at("slipping")})
    return row


def series_rows(scenario: Scenario, summaries: Mapping[str, Any]) -> list[dict[str, Any]]:
    """The rows of series.csv from the node summaries (JSON-able dicts): one per tick on which the plant
    recorded its truth (``plant.truth``) or the host its plan in force (``host.plan_in_force``), in tick
    order; an empty list when the summaries hold neither."""
    rate = scenario.control_rate_hz
    n = scenario.fingers.count
    rows: dict[int, dict[str, Any]] = {}
    for rec in (summaries.get("plant") or {}).get("truth") or []:
        k = int(rec["tick"])
        rows.setdefault(k, {"tick": k, "t_s": k / rate}).update(_truth_row(rec, n))
    for t, x, y, th in (summaries.get("host") or {}).get("plan_in_force") or []:
        k = round(t * rate)
        rows.setdefault(k, {"tick": k, "t_s": k / rate}).update(plan_x_m=x, plan_y_m=y, plan_theta_rad=th)
    return [rows[k] for k in sorted(rows)]


def _cell(v: Any) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return ""
    if isinstance(v, bool):
        return "1" if v else "0"
    return repr(float(v)) if isinstance(v, float) else str(v)


def write_series(path: str | Path, scenario: Scenario, summaries: Mapping[str, Any]) -> int:
    """Write series.csv (:func:`series_columns`, one row per :func:`series_rows` entry; a value the run did
    not give, or a non-finite one, is an empty cell); returns the number of rows."""
    rows = series_rows(scenario, summaries)
    cols = series_columns(scenario.fingers.count)
    with open(path, "w", encoding="ascii", newline="") as fh:
        w = csv.writer(fh, lineterminator="\n")
        w.writerow(cols)
        for r in rows:
            w.writerow([_cell(r.get(c)) for c in cols])
    return len(rows)


def read_series(path: str | Path) -> dict[str, np.ndarray]:
    """series.csv as column name -> float array (an empty cell is NaN; booleans are 0.0 / 1.0)."""
    with open(path, encoding="ascii", newline="") as fh:
        reader = csv.reader(fh)
        header = next(reader)
        data = [[float(c) if c else math.nan for c in row] for row in reader]
    arr = np.asarray(data, dtype=float).reshape(len(data), len(header))
    return {name: arr[:, i] for i, name in enumerate(header)}


#: per-tick lists moved out of the node summaries into series.csv: node -> key
SERIES_KEYS = {"plant": "truth", "host": "plan_in_force"}


def without_series(summaries: Mapping[str, Any]) -> dict[str, Any]:
    """The node summaries without the per-tick lists that go to series.csv (:data:`SERIES_KEYS`); the
    summaries handed in are not changed."""
    out = dict(summaries)
    for node, key in SERIES_KEYS.items():
        s = out.get(node)
        if isinstance(s, dict) and key in s:
            out[node] = {k: v for k, v in s.items() if k != key}
    return out


# ---------------------------------------------------------------------------------------------------------------
# the typed report (report.json)


def report_schema() -> dict[str, Any]:
    """The JSON Schema (draft 2020-12) of report.json, shipped as ``cangrip/hil_sim/report.schema.json``."""
    text = resources.files("cangrip.hil_sim").joinpath("report.schema.json").read_text("utf-8")
    return dict(json.loads(text))


#: the metadata of a field that report.json leaves out when it has no value (None)
_OMIT = types.MappingProxyType({"omit_none": True})


def _convert(tp: Any, value: Any) -> Any:
    """``value`` (from JSON) as type ``tp`` (a report dataclass, list/dict/tuple of them, or a plain type)."""
    if value is None:
        return None
    origin = typing.get_origin(tp)
    if origin in (types.UnionType, typing.Union):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        return _convert(args[0], value) if len(args) == 1 else value
    if dataclasses.is_dataclass(tp) and isinstance(tp, type):
        return _from_dict(tp, value)
    if origin is list:
        (arg,) = typing.get_args(tp)
        return [_convert(arg, v) for v in value]
    if origin is dict:
        _k, arg = typing.get_args(tp)
        return {k: _convert(arg, v) for k, v in value.items()}
    if tp is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    return value


def _from_dict(cls: type[Any], d: Mapping[str, Any]) -> Any:
    if not isinstance(d, Mapping):
        raise ValueError(f"{cls.__name__}: expected a JSON object, got {type(d).__name__}")
    hints = typing.get_type_hints(cls)
    known = {f.name for f in dataclasses.fields(cls)}
    kwargs = {name: _convert(hints[name], d[name]) for name in known if name in d}
    extra = {k: v for k, v in d.items() if k not in known}
    if extra and "extra" in known:
        kwargs["extra"] = extra
    try:
        return cls(**kwargs)
    except TypeError as exc:
        raise ValueError(f"{cls.__name__}: {exc}") from None


def _to_dict(obj: Any) -> Any:
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        out: dict[str, Any] = {}
        for f in dataclasses.fields(obj):
            v = getattr(obj, f.name)
            if f.name == "extra":
                out.update(v)
            elif not (v is None and f.metadata.get("omit_none")):
                out[f.name] = _to_dict(v)
        return out
    if isinstance(obj, list | tuple):
        return [_to_dict(v) for v in obj]
    if isinstance(obj, dict):
        return {k: _to_dict(v) for k, v in obj.items()}
    return obj


class _Record:
    """from_dict / to_dict for the report's dataclasses (the JSON object of report.json, key for key)."""

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Self:
        """Build it from its JSON object (as report.json holds it). :raises ValueError: a key is missing."""
        return typing.cast(Self, _from_dict(cls, d))

    def to_dict(self) -> dict[str, Any]:
        """Its JSON object, as report.json holds it (keys without a value left out, as there)."""
        return typing.cast(dict[str, Any], _to_dict(self))


@dataclass(frozen=True)
class FingerReport(_Record):
    """One finger over the run, from its frames in the log (m; counts are Status frames)."""

    finger: int
    #: the measured tip (forward kinematics of the Encoders) against the MCU's TipReport goal, m
    tip_rms_error_m: float
    tip_max_error_m: float
    #: the measured tip against the host's TipTarget in force, m
    target_rms_error_m: float
    target_max_error_m: float
    #: Status.Faults bit names seen during the run (sorted)
    faults: list[str]
    #: joints (1..3) Status.BlockedMask reported blocked
    blocked_joints: list[int]
    #: IK outcome name -> new targets with that outcome
    ik_status_counts: dict[str, int]
    #: node state name -> Status frames in that state
    states: dict[str, int]


@dataclass(frozen=True)
class ObjectReport(_Record):
    """The object over the run, from its ObjectPose frames (m, rad)."""

    #: against the scenario's original plan
    pose_rms_error_m: float
    pose_max_error_m: float
    theta_rms_error_rad: float
    #: the plant dropped the object (its summary; False when it is not in the report)
    dropped: bool
    #: the last ObjectPose (x m, y m, θ rad); absent without ObjectPose
    final_pose: list[float] | None = field(default=None, metadata=_OMIT)
    #: against the host's plan in force (the held pose after HOLD, the new plan after REPLAN); absent
    #: without the host's summary
    plan_rms_error_m: float | None = field(default=None, metadata=_OMIT)
    plan_max_error_m: float | None = field(default=None, metadata=_OMIT)


@dataclass(frozen=True)
class BusReport(_Record):
    """The bus over the run, from the log."""

    frames: int
    #: frame bits on the wire, worst case with stuffing
    bits: int
    load_percent: float
    bitrate: int
    #: frames rejected by the log's decoder and by the nodes' receivers
    rejected: int
    #: reason -> frames (``rx:REASON``: counted by a node's receiver)
    rejected_by_reason: dict[str, int]
    bad_log_lines: int
    #: node -> fault kind -> frames, for bus faults (scenario ``bus_faults``)
    faults_injected_by_node: dict[str, dict[str, int]]


@dataclass(frozen=True)
class FaultInjected(_Record):
    """A fault put into the run: a plant fault (its PlantEvent) or a scripted bus action."""

    t_s: float
    tick: int
    #: "fault_applied" (plant) or "bus_fault"
    event: str
    kind: str
    finger: int
    joint: int
    #: the node a bus action concerned (bus faults only)
    node: str | None = field(default=None, metadata=_OMIT)


@dataclass(frozen=True)
class FaultDetected(_Record):
    """A fault a finger reported: a Status.Faults bit or a blocked joint, first time seen."""

    finger: int
    #: the Faults bit name, or ``blocked_joint_J``
    fault: str
    t_s: float
    tick: int
    #: the joint (blocked joints only)
    joint: int | None = field(default=None, metadata=_OMIT)
    #: time since the last fault injected into that finger before it, s (absent when none was)
    latency_s: float | None = field(default=None, metadata=_OMIT)


@dataclass(frozen=True)
class Decision(_Record):
    """One of the host's fault decisions (docs/host.md)."""

    tick: int
    t_s: float
    #: "continue", "replan", "hold" or "release"
    action: str
    reason: str
    trigger: str
    scale: float
    #: the fingers that carry load, in finger order
    active: list[bool]
    #: the normal-force limit per finger from then on, N
    f_max_n: list[float]
    #: wall time the planner took, s (diagnostic: not part of the deterministic run)
    wall_s: float
    #: the host tick it took effect
    applied_tick: int


@dataclass(frozen=True)
class Collision(_Record):
    """A link of a finger penetrating the object or another finger's link (``hil_sim.plant.collision``)."""

    #: the first tick of the episode
    tick: int
    t_s: float
    finger: int
    #: 1..3, from the base
    link: int
    #: what it penetrates: "object", or "finger J" (a link of finger J); "unknown" from the log alone
    other: str
    #: the deepest penetration of the episode, m (None from the log alone)
    depth_m: float | None
    #: ticks it lasted (None from the log alone)
    ticks: int | None


@dataclass(frozen=True)
class SeriesInfo(_Record):
    """Where the run's per-tick series is: a CSV file beside report.json (:func:`read_series`)."""

    file: str
    rows: int
    columns: list[str]


@dataclass(frozen=True)
class Report(_Record):
    """A run's report: what report.json holds (its schema: :func:`report_schema`).

    Times are simulated s on the plant's SYNC clock unless named ``wall``; lengths m, angles rad.
    ``nodes`` holds each node's own summary as it returned it (their keys are not part of the stable
    report: see docs/api.md).
    """

    scenario: str
    seed: int
    #: how the nodes ran, e.g. "in-process virtual bus", "processes on socketcan:vcan0"
    mode: str
    #: the scenario's clock: "lockstep" or "realtime"
    clock: str
    duration_s: float
    wall_s: float
    #: duration_s / wall_s (null if the run took no wall time)
    speed_x_realtime: float | None
    ticks: int
    fingers: list[FingerReport]
    object: ObjectReport
    bus: BusReport
    faults_injected: list[FaultInjected]
    faults_detected: list[FaultDetected]
    decisions: list[Decision]
    nodes: dict[str, Any]
    #: link collision episodes (the plant's summary, or the log's PlantEvent frames); empty in a report
    #: written before they were checked
    collisions: list[Collision] = field(default_factory=list)
    #: paths of the figures written as null because they were not finite
    non_finite: list[str] = field(default_factory=list)
    #: what became of the object: "carried", "held" (the host's HOLD), "released" (its RELEASE) or
    #: "dropped"; ``cangrip run`` exits 3 for the last two
    outcome: str = "carried"
    #: False when the run was interrupted (``cangrip run``; absent from a report built otherwise)
    complete: bool | None = field(default=None, metadata=_OMIT)
    #: the signal that interrupted it
    interrupted_by: str | None = field(default=None, metadata=_OMIT)
    #: the series file beside it
    series: SeriesInfo | None = field(default=None, metadata=_OMIT)

    @classmethod
    def load(cls, path: str | Path) -> Self:
        """Read a report.json. :raises ValueError: it is not one (the message names the file)."""
        p = Path(path)
        try:
            return cls.from_dict(json.loads(p.read_text("utf-8")))
        except (OSError, ValueError) as exc:
            raise ValueError(f"{p}: not a cangrip report: {exc}") from None

    def finger(self, n: int) -> FingerReport:
        """The report of finger ``n`` (1-based). :raises KeyError: no such finger."""
        for f in self.fingers:
            if f.finger == n:
                return f
        raise KeyError(f"no finger {n} in the report (fingers {[f.finger for f in self.fingers]})")

    @property
    def actions(self) -> list[str]:
        """The host's decisions' actions, in order (e.g. ``["continue"]``)."""
        return [d.action for d in self.decisions]
