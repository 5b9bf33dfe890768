"""`cangrip ik`: the paper's inverse kinematics for one target from flags, or a JSON-lines batch (SI units).

Batch format (public, one JSON object per line). Input keys: ``l`` (m), ``q_prev`` (3 numbers, rad),
``blocked`` (3 booleans), ``target`` ([x, y], m); optional ``limits`` (3 entries ``[lo, hi]`` in rad, ``null``
for a missing stop or a missing bound; absent = no stops), ``tol`` (relative to l), ``phi`` (θ*, rad).
Output keys: ``status``, ``pattern`` ("010"), ``q``, ``dq`` (rad), ``tip`` ([x, y], m), ``distance`` (m),
``elbows`` ([[x1, y1], [x2, y2]], m). A bad line gives ``{"error": "line N: ..."}`` in its place; the
other lines still run, and the exit status is then 2.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from typing import IO, Any

from cangrip.firmware_py.kinematics import IKResult, solve

HELP = "inverse kinematics with blocked joints and stops: one target from flags or a JSON-lines batch"


def configure(parser: argparse.ArgumentParser) -> None:
    """Add the `cangrip ik` arguments."""
    parser.add_argument("--batch", metavar="IN.jsonl", help="JSON-lines input ('-' for stdin)")
    parser.add_argument("--out", metavar="FILE", help="write the JSON lines here instead of stdout")
    parser.add_argument("--l", type=float, default=0.04, help="link length in m (default 0.04)")
    parser.add_argument(
        "--q-prev",
        type=float,
        nargs=3,
        default=[0.0, 0.0, 0.0],
        metavar=("T1", "T2", "T3"),
        help="previous joint angles in rad (default 0 0 0)",
    )
    parser.add_argument("--target", type=float, nargs=2, metavar=("X", "Y"), help="tip target in m")
    parser.add_argument(
        "--blocked", default="000", help="blocked joints, joint 1 first, e.g. 010 (default 000)"
    )
    parser.add_argument(
        "--limit",
        nargs=3,
        action="append",
        metavar=("J", "LO", "HI"),
        default=[],
        help="stops of joint J (1-3) in rad; 'none' for a missing bound; repeatable",
    )
    parser.add_argument(
        "--tol", type=float, default=1e-9, help="length tolerance relative to l (default 1e-9)"
    )
    parser.add_argument("--phi", type=float, default=None, help="imposed orientation θ* = t1+t2+t3 in rad")
    parser.add_argument(
        "--tie-break",
        choices=("paper", "min_displacement"),
        default="paper",
        help="between patterns of the minimal size (default paper)",
    )


def result_json(res: IKResult) -> dict[str, Any]:
    """The public output object of one solve."""
    return {
        "status": res.status,
        "pattern": res.pattern,
        "q": list(res.q),
        "dq": list(res.dq),
        "tip": list(res.tip),
        "distance": res.distance,
        "elbows": [list(res.m1), list(res.m2)],
    }


def _numbers(v: object, n: int, what: str) -> list[float]:
    if not isinstance(v, list) or len(v) != n:
        raise ValueError(f"{what} must be a list of {n} numbers")
    out = []
    for x in v:
        if isinstance(x, bool) or not isinstance(x, int | float) or not math.isfinite(x):
            raise ValueError(f"{what} must be a list of {n} finite numbers, got {v!r}")
        out.append(float(x))
    return out


def _limits(v: object) -> list[tuple[float | None, float | None] | None]:
    if not isinstance(v, list) or len(v) != 3:
        raise ValueError("limits must be a list of 3 entries [lo, hi] or null")
    out: list[tuple[float | None, float | None] | None] = []
    for j, pair in enumerate(v):
        if pair is None:
            out.append(None)
            continue
        if not isinstance(pair, list) or len(pair) != 2:
            raise ValueError(f"limits[{j}] must be [lo, hi] or null")
        b: list[float | None] = []
        for x in pair:
            if x is not None and (isinstance(x, bool) or not isinstance(x, int | float)):
                raise ValueError(f"limits[{j}] bounds must be numbers or null, got {pair!r}")
            b.append(None if x is None else float(x))
        out.append((b[0], b[1]))
    return out


def solve_line(obj: object) -> dict[str, Any]:
    """Solve one parsed input object; raises ValueError/KeyError with what is wrong."""
    if not isinstance(obj, dict):
        raise ValueError("a line must be a JSON object")
    for key in ("l", "q_prev", "blocked", "target"):
        if key not in obj:
            raise KeyError(key)
    length = obj["l"]
    if isinstance(length, bool) or not isinstance(length, int | float):
        raise ValueError(f"l must be a number, got {length!r}")
    bl = obj["blocked"]
    if not isinstance(bl, list) or len(bl) != 3 or not all(isinstance(b, bool) for b in bl):
        raise ValueError(f"blocked must be a list of 3 booleans, got {bl!r}")
    tol = obj.get("tol", 1e-9)
    if isinstance(tol, bool) or not isinstance(tol, int | float):
        raise ValueError(f"tol must be a number, got {tol!r}")
    phi = obj.get("phi")
    if phi is not None and (isinstance(phi, bool) or not isinstance(phi, int | float)):
        raise ValueError(f"phi must be a number or null, got {phi!r}")
    res = solve(
        _numbers(obj["q_prev"], 3, "q_prev"),
        float(length),
        _numbers(obj["target"], 2, "target"),
        limits=_limits(obj["limits"]) if obj.get("limits") is not None else None,
        blocked=(bl[0], bl[1], bl[2]),
        phi=None if phi is None else float(phi),
        tol=float(tol),
    )
    return result_json(res)


def run_batch(lines: IO[str], out: IO[str]) -> int:
    """One output line per input line, in order; returns the number of bad lines."""
    bad = 0
    for n, line in enumerate(lines, start=1):
        try:
            try:
                obj = json.loads(line)
            except json.JSONDecodeError as exc:
                raise ValueError(f"not valid JSON ({exc.msg} at column {exc.colno})") from None
            rec = solve_line(obj)
        except KeyError as exc:
            bad += 1
            rec = {"error": f"line {n}: missing key {exc.args[0]!r}"}
        except (ValueError, TypeError) as exc:
            bad += 1
            rec = {"error": f"line {n}: {exc}"}
        out.write(json.dumps(rec) + "\n")
    return bad


def _flag_limits(specs: list[list[str]]) -> list[tuple[float | None, float | None] | None]:
    lims: list[tuple[float | None, float | None] | None] = [None, None, None]
    for j_s, lo_s, hi_s in specs:
        j = int(j_s)
        if j not in (1, 2, 3):
            raise ValueError(f"--limit: joint must be 1, 2 or 3, got {j_s}")

        def val(s: str) -> float | None:
            return None if s.lower() == "none" else float(s)

        lims[j - 1] = (val(lo_s), val(hi_s))
    return lims


def main(args: argparse.Namespace) -> int:
    """Run `cangrip ik`; exit status 0, or 2 for bad input (bad batch lines are reported in place)."""
    out: IO[str] = open(args.out, "w", encoding="utf-8") if args.out else sys.stdout  # noqa: SIM115
    try:
        if args.batch:
            src: IO[str] = sys.stdin if args.batch == "-" else open(args.batch, encoding="utf-8")  # noqa: SIM115
            try:
                return 2 if run_batch(src, out) else 0
            finally:
                if src is not sys.stdin:
                    src.close()
        if args.target is None:
            print("cangrip ik: give --target X Y or --batch IN.jsonl", file=sys.stderr)
            return 2
        try:
            if len(args.blocked) != 3 or set(args.blocked) - {"0", "1"}:
                raise ValueError(f"--blocked must be 3 digits 0/1 (joint 1 first), got {args.blocked!r}")
            res = solve(
                args.q_prev,
                args.l,
                args.target,
                limits=_flag_limits(args.limit) if args.limit else None,
                blocked=tuple(c == "1" for c in args.blocked),
                phi=args.phi,
                tol=args.tol,
                tie_break=args.tie_break,
            )
        except ValueError as exc:
            print(f"cangrip ik: {exc}", file=sys.stderr)
            return 2
        out.write(json.dumps(result_json(res)) + "\n")
        return 0
    finally:
        if out is not sys.stdout:
            out.close()
