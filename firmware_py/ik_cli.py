"""`cangrip ik`: the paper's inverse kinematics for one target from flags, or a JSON-lines batch (SI units).

Batch format (public, one JSON object per line). Input keys: ``l`` (m), ``q_prev`` (3 numbers, rad),
``blocked`` (3 booleans), ``target`` ([x, y], m); optional ``limits`` (3 entries ``[lo, hi]`` in rad, ``null``
for a missing stop or a missing bound; absent = no stops), ``tol`` (relative to l), ``phi`` (θ*, rad),
``obstacles`` (``{"discs": [[x, y, r], ...], "capsules": [[ax, ay, bx, by, r], ...], "margin": m,
"link_radius": m}``, every key optional; finger base frame, m).
Output keys: ``status``, ``pattern`` ("010"), ``q``, ``dq`` (rad), ``tip`` ([x, y], m), ``distance`` (m),
``elbows`` ([[x1, y1], [x2, y2]], m); with ``obstacles`` also ``collision_free`` (bool) and ``clearance`` (m,
``null`` when no obstacle is given). A bad line gives ``{"error": "line N: ..."}`` in its place; the
other lines still run, and the exit status is then 2. A line is at most ``MAX_LINE_BYTES`` of UTF-8 and
its JSON at most ``MAX_DEPTH`` deep. ``--out`` is written under a temporary name and renamed when done.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any, BinaryIO

from cangrip.firmware_py.kinematics import FINGER, IKResult, Obstacles, solve

HELP = "inverse kinematics with blocked joints and stops: one target from flags or a JSON-lines batch"

#: the longest batch line taken, bytes (a longer one is an error line, read past without holding it)
MAX_LINE_BYTES = 64 * 1024
#: the deepest JSON nesting taken in a batch line
MAX_DEPTH = 32
#: an overlong line is read past up to this many bytes; beyond, the input is refused whole
MAX_SKIP_BYTES = 16 * 1024 * 1024


def add_link_argument(parser: argparse.ArgumentParser) -> None:
    """``--l``: the link length, m (default: the shared ``FINGER``'s); for `cangrip ik` and `workspace`."""
    parser.add_argument("--l", type=float, default=FINGER.link_m, help=f"link length in m (default {FINGER.link_m:g})")


def add_angles_argument(parser: argparse.ArgumentParser, flag: str, default: list[float], which: str) -> None:
    """``flag T1 T2 T3``: ``which`` joint angles, rad (default ``default``)."""
    parser.add_argument(flag, type=float, nargs=3, default=default, metavar=("T1", "T2", "T3"),
                        help=f"{which} joint angles in rad (default {' '.join(f'{v:g}' for v in default)})")


def add_limit_argument(parser: argparse.ArgumentParser) -> None:
    """``--limit J LO HI`` (repeatable): joint stops, read by :func:`flag_limits`."""
    parser.add_argument(
        "--limit",
        nargs=3,
        action="append",
        metavar=("J", "LO", "HI"),
        default=[],
        help="stops of joint J (1-3) in rad; 'none' for a missing bound; repeatable",
    )


def flag_limits(specs: list[list[str]]) -> list[tuple[float | None, float | None] | None]:
    """The stops of ``--limit`` flags per joint (None: no stop given); ValueError names a bad flag."""
    lims: list[tuple[float | None, float | None] | None] = [None, None, None]
    for j_s, lo_s, hi_s in specs:
        if j_s not in ("1", "2", "3"):
            raise ValueError(f"--limit: joint must be 1, 2 or 3, got {j_s!r}")
        lo = None if lo_s.lower() == "none" else float(lo_s)
        hi = None if hi_s.lower() == "none" else float(hi_s)
        if lo is not None and hi is not None and lo > hi:
            raise ValueError(f"--limit {j_s}: lo {lo} > hi {hi}")
        lims[int(j_s) - 1] = (lo, hi)
    return lims


def configure(parser: argparse.ArgumentParser) -> None:
    """Add the `cangrip ik` arguments."""
    parser.add_argument("--batch", metavar="IN.jsonl", help="JSON-lines input ('-' for stdin)")
    parser.add_argument("--out", metavar="FILE", help="write the JSON lines here instead of stdout")
    add_link_argument(parser)
    add_angles_argument(parser, "--q-prev", [0.0, 0.0, 0.0], "previous")
    parser.add_argument("--target", type=float, nargs=2, metavar=("X", "Y"), help="tip target in m")
    parser.add_argument(
        "--blocked", default="000", help="blocked joints, joint 1 first, e.g. 010 (default 000)"
    )
    add_limit_argument(parser)
    parser.add_argument(
        "--tol", type=float, default=1e-9, help="length tolerance relative to l (default 1e-9)"
    )
    parser.add_argument("--phi", type=float, default=None, help="imposed orientation θ* = t1+t2+t3 in rad")
    parser.add_argument("--disc", type=float, nargs=3, action="append", default=[], metavar=("X", "Y", "R"),
                        help="an obstacle disc (base frame, m) the links keep clear of; repeatable")
    parser.add_argument("--margin", type=float, default=0.0,
                        help="clearance (m) preferred from the --disc obstacles (default 0)")
    parser.add_argument(
        "--tie-break",
        choices=("paper", "min_displacement"),
        default="paper",
        help="between patterns of the minimal size (default paper)",
    )


def result_json(res: IKResult, obstacles: bool = False) -> dict[str, Any]:
    """The public output object of one solve (with ``obstacles``: ``collision_free`` and ``clearance`` too)."""
    out: dict[str, Any] = {
        "status": res.status,
        "pattern": res.pattern,
        "q": list(res.q),
        "dq": list(res.dq),
        "tip": list(res.tip),
        "distance": res.distance,
        "elbows": [list(res.m1), list(res.m2)],
    }
    if obstacles:
        out["collision_free"] = res.collision_free
        out["clearance"] = res.clearance if math.isfinite(res.clearance) else None
    return out


def _finite(x: object, what: str) -> float:
    """A JSON number as a finite float (an integer too large for a float is refused, not an OverflowError)."""
    if isinstance(x, bool) or not isinstance(x, int | float):
        raise ValueError(f"{what} must be a number, got {_short(x)}")
    try:
        v = float(x)
    except OverflowError:
        raise ValueError(f"{what} = {_short(x)} is too large for a float") from None
    if not math.isfinite(v):
        raise ValueError(f"{what} must be finite, got {v}")
    return v


def _short(x: object) -> str:
    text = repr(x)
    return text if len(text) <= 40 else text[:37] + "..."


def _numbers(v: object, n: int, what: str) -> list[float]:
    if not isinstance(v, list) or len(v) != n:
        raise ValueError(f"{what} must be a list of {n} numbers")
    return [_finite(x, f"{what}[{i}]") for i, x in enumerate(v)]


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
        b = [None if x is None else _finite(x, f"limits[{j}][{i}]") for i, x in enumerate(pair)]
        out.append((b[0], b[1]))
    return out


def _obstacles(v: object) -> Obstacles:
    if not isinstance(v, dict):
        raise ValueError("obstacles must be an object with discs, capsules, margin, link_radius")
    unknown = set(v) - {"discs", "capsules", "margin", "link_radius"}
    if unknown:
        raise ValueError(f"obstacles: unknown key {sorted(unknown)[0]!r}")
    groups = []
    for key, n in (("discs", 3), ("capsules", 5)):
        items = v.get(key, [])
        if not isinstance(items, list):
            raise ValueError(f"obstacles.{key} must be a list")
        groups.append([_numbers(it, n, f"obstacles.{key}[{i}]") for i, it in enumerate(items)])
    return Obstacles.of(groups[0], groups[1], _finite(v.get("margin", 0.0), "obstacles.margin"),
                        _finite(v.get("link_radius", 0.0), "obstacles.link_radius"))


def solve_line(obj: object) -> dict[str, Any]:
    """Solve one parsed input object; raises ValueError/KeyError with what is wrong."""
    if not isinstance(obj, dict):
        raise ValueError("a line must be a JSON object")
    for key in ("l", "q_prev", "blocked", "target"):
        if key not in obj:
            raise KeyError(key)
    length = _finite(obj["l"], "l")
    bl = obj["blocked"]
    if not isinstance(bl, list) or len(bl) != 3 or not all(isinstance(b, bool) for b in bl):
        raise ValueError(f"blocked must be a list of 3 booleans, got {_short(bl)}")
    tol = _finite(obj.get("tol", 1e-9), "tol")
    phi = obj.get("phi")
    obs = _obstacles(obj["obstacles"]) if "obstacles" in obj else None
    res = solve(
        _numbers(obj["q_prev"], 3, "q_prev"),
        length,
        _numbers(obj["target"], 2, "target"),
        limits=_limits(obj["limits"]) if obj.get("limits") is not None else None,
        blocked=(bl[0], bl[1], bl[2]),
        phi=None if phi is None else _finite(phi, "phi"),
        tol=tol,
        obstacles=obs,
    )
    return result_json(res, obs is not None)


def _lines(src: BinaryIO) -> Iterator[bytes | None]:
    """The lines of ``src`` (bytes, without the newline); None for one longer than ``MAX_LINE_BYTES``, which
    is read past in bounded chunks (never held whole)."""
    while True:
        line = src.readline(MAX_LINE_BYTES + 1)
        if not line:
            return
        if len(line) > MAX_LINE_BYTES and not line.endswith(b"\n"):
            skipped = len(line)
            while (rest := src.readline(MAX_LINE_BYTES)) and not rest.endswith(b"\n"):
                skipped += len(rest)
                if skipped > MAX_SKIP_BYTES:  # an endless line (/dev/zero): not a JSON-lines input at all
                    raise ValueError(f"no end of line within {MAX_SKIP_BYTES} bytes: not a JSON-lines input")
            yield None
            continue
        yield line.rstrip(b"\r\n")


def _depth(obj: object, limit: int) -> bool:
    """True when ``obj`` nests at most ``limit`` lists / objects deep."""
    stack: list[tuple[object, int]] = [(obj, 1)]
    while stack:
        o, d = stack.pop()
        if isinstance(o, dict | list):
            if d > limit:
                return False
            stack.extend((v, d + 1) for v in (o.values() if isinstance(o, dict) else o))
    return True


def parse_line(raw: bytes | None) -> object:
    """One batch line as a JSON value; ValueError names what is wrong (size, UTF-8, JSON, depth)."""
    if raw is None:
        raise ValueError(f"longer than {MAX_LINE_BYTES} bytes")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ValueError(f"not UTF-8 (byte {exc.start + 1})") from None
    if text.count("[") + text.count("{") > 4 * MAX_DEPTH and not _depth_ok_fast(text):
        raise ValueError(f"JSON nested deeper than {MAX_DEPTH}")
    try:
        obj = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ValueError(f"not valid JSON ({exc.msg} at column {exc.colno})") from None
    except RecursionError:
        raise ValueError(f"JSON nested deeper than {MAX_DEPTH}") from None
    if not _depth(obj, MAX_DEPTH):
        raise ValueError(f"JSON nested deeper than {MAX_DEPTH}")
    return obj


def _depth_ok_fast(text: str) -> bool:
    """The bracket depth of ``text`` outside strings stays within ``MAX_DEPTH`` (before ``json.loads``
    recurses into it)."""
    depth = 0
    in_str = esc = False
    for ch in text:
        if in_str:
            if esc:
                esc = False
            elif ch == "\\":
                esc = True
            elif ch == '"':
                in_str = False
        elif ch == '"':
            in_str = True
        elif ch in "[{":
            depth += 1
            if depth > MAX_DEPTH:
                return False
        elif ch in "]}":
            depth -= 1
    return True


def run_batch(lines: BinaryIO, out: IO[str]) -> int:
    """One output line per input line, in order; returns the number of bad lines."""
    bad = 0
    for n, line in enumerate(_lines(lines), start=1):
        try:
            rec = solve_line(parse_line(line))
        except KeyError as exc:
            bad += 1
            rec = {"error": f"line {n}: missing key {exc.args[0]!r}"}
        except (ValueError, TypeError) as exc:
            bad += 1
            rec = {"error": f"line {n}: {exc}"}
        out.write(json.dumps(rec) + "\n")
    return bad


@contextlib.contextmanager
def _output(path: str | None) -> Iterator[IO[str]]:
    """Standard output, or ``path`` written under a temporary name in its folder and renamed on success
    (an error leaves any earlier file of that name as it was)."""
    if path is None:
        yield sys.stdout
        return
    folder = Path(path).resolve().parent
    fd, tmp = tempfile.mkstemp(prefix=f".{Path(path).name}.", suffix=".tmp", dir=folder)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            yield f
        os.replace(tmp, path)
    finally:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)


#: a single target farther than this many reaches is most likely typed in millimetres: warn (the answer stands)
UNITS_HINT_REACHES = 10


def _single(args: argparse.Namespace) -> str:
    """The output line of the flags' one target; ValueError names a bad flag."""
    if args.target is None:
        raise ValueError("give --target X Y or --batch IN.jsonl")
    if len(args.blocked) != 3 or set(args.blocked) - {"0", "1"}:
        raise ValueError(f"--blocked must be 3 digits 0/1 (joint 1 first), got {args.blocked!r}")
    reach = 3 * args.l
    away = math.hypot(*args.target)
    if math.isfinite(away) and away > UNITS_HINT_REACHES * reach:  # the console speaks mm, this command m
        print(f"cangrip ik: warning: --target {args.target[0]:g} {args.target[1]:g} is {away / reach:.0f} times the "
              f"finger's reach ({reach:g} m): targets are in metres here (the console's are in mm)", file=sys.stderr)
    res = solve(
        args.q_prev,
        args.l,
        args.target,
        limits=flag_limits(args.limit) if args.limit else None,
        blocked=tuple(c == "1" for c in args.blocked),
        phi=args.phi,
        tol=args.tol,
        tie_break=args.tie_break,
        obstacles=Obstacles.of(discs=args.disc, margin=args.margin) if args.disc else None,
    )
    return json.dumps(result_json(res, bool(args.disc))) + "\n"


def main(args: argparse.Namespace) -> int:
    """Run `cangrip ik`; exit status 0, or 2 for bad input (bad batch lines are reported in place). A bad
    flag, a missing batch file or a bad ``--out`` stops before anything is written."""
    src: BinaryIO | None = None
    try:
        line = ""
        if args.batch:
            src = sys.stdin.buffer if args.batch == "-" else open(args.batch, "rb")  # noqa: SIM115
        else:
            line = _single(args)
        if args.out is not None and (Path(args.out).is_dir() or not Path(args.out).resolve().parent.is_dir()):
            raise ValueError(f"--out {args.out}: not a file in an existing folder")
        with _output(args.out) as out:
            if src is not None:
                return 2 if run_batch(src, out) else 0
            out.write(line)
            return 0
    except ValueError as exc:
        print(f"cangrip ik: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"cangrip ik: {exc.filename or args.batch}: {exc.strerror or exc}", file=sys.stderr)
        return 2
    finally:
        if src is not None and src is not sys.stdin.buffer:
            src.close()
