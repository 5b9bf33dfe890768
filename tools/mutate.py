#!/usr/bin/env python3
"""Mutation run of the safety paths: small AST mutants of a module, each tested by the module's own tests.

Usage (from the repository root, with the project's venv)::

    .venv/bin/python tools/mutate.py                       # every module below, 2 workers
    .venv/bin/python tools/mutate.py --module dbc/e2e.py    # one module (repeatable)
    .venv/bin/python tools/mutate.py --list                 # the mutants, without running anything
    .venv/bin/python tools/mutate.py --show 3f2a9c01de      # the diff of one mutant
    .venv/bin/python tools/mutate.py --only 3f2a9c01de ...  # run only these mutants

How it works. Modules are named by FILE PATH (``dbc/e2e.py``), never by import name. Each worker makes a
full copy of the repository tree in a temporary directory (no ``.git``, ``.venv`` or caches) and, for
each mutant, writes the mutated source over the file in ITS copy and runs the module's mapped test files
there with ``pytest -x -q -p no:randomly`` (``PYTHONPATH`` = the copy, plus a directory in which
``cangrip`` is a link to the copy, so the tests import the copy whether they say ``dbc.e2e`` or
``cangrip.dbc.e2e``; the editable install of the working tree comes after ``PYTHONPATH``). The working
tree is never written to; the temporary copies are deleted at the end, on Ctrl-C and on SIGTERM, and the
test processes (each in its own process group) are killed. Before a module's mutants run, two checks:
the unmutated copy must pass its tests (else the run stops) and a sanity mutant (the module raising at
import) must be killed (else the tests do not import the copy and the run stops).

A mutant is *killed* when pytest fails (or the collection breaks), or when it runs past the per-mutant
timeout (a hang: "timeout"); it *survives* when the tests pass. Mutants judged equivalent (no test can
tell them from the original, or the difference is harmless by design) are listed in
``tools/mutants-equivalent.txt`` by a stable id (a hash of the module, the enclosing function, the line's
code without its comment, the operator and the mutation), each with a one-line reason; they still run, and one that gets
killed is counted as killed with a warning (the file is wrong about it). Score = killed / (mutants -
equivalent).

Operators: comparison boundary (``<`` / ``<=``, ``>`` / ``>=``) and negation (``<`` -> ``>=`` ...,
``==`` / ``!=``, ``is`` / ``is not``, ``in`` / ``not in``); arithmetic and bitwise (``+`` / ``-``, ``*`` /
``/``, ``//`` -> ``*``, ``&`` / ``|``, ``^`` -> ``|``, ``<<`` / ``>>``, also in ``+=`` etc.); numeric
constants (an int n -> n+1, n-1, 0; a float x -> 2x, x/2; 0.0 -> 1.0); boolean (``and`` / ``or``,
``not`` removed, ``True`` / ``False``); return (``return x`` -> ``return None``, a boolean return
negated); a statement that sets state removed (an assignment to an attribute or an item, an augmented
one, a bare call such as ``hist.append(x)`` -> ``pass``); ``abs()`` removed; unary minus (and ``~``)
removed; ``min`` / ``max`` swapped. Not mutated: docstrings, f-strings and other strings, annotations,
``assert`` statements, imports.
"""

from __future__ import annotations

import argparse
import ast
import contextlib
import copy
import datetime as _dt
import difflib
import hashlib
import io
import json
import os
import queue
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
import tokenize
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
EQUIVALENT_FILE = REPO / "tools" / "mutants-equivalent.txt"
#: pytest as every mutant runs it (in the copy's root); the test files are appended
PYTEST = ("-m", "pytest", "-x", "-q", "-p", "no:randomly", "-p", "no:cacheprovider", "--hypothesis-seed=0")
#: not copied into the temporary trees
COPY_IGNORE = (".git", ".venv", "__pycache__", ".pytest_cache", ".hypothesis", ".mypy_cache", ".ruff_cache",
               "*.egg-info", "build", "dist", "mutants")


@dataclass(frozen=True)
class Target:
    """One mutated module: its test files (run in this order, fastest first) and the code mutated."""

    tests: tuple[str, ...]
    #: qualified names mutated (a function, a class with all its methods, or a module-level name); None = all
    scope: tuple[str, ...] | None = None
    note: str = ""

    def present_tests(self, root: Path) -> tuple[str, ...]:
        """The mapped test files that exist under ``root`` (a ``*_mutants.py`` file may not be written yet)."""
        return tuple(t for t in self.tests if (root / t).is_file())


TARGETS: dict[str, Target] = {
    "dbc/e2e.py": Target(("tests/test_e2e_mutants.py", "tests/test_e2e.py")),
    "dbc/codec.py": Target(
        ("tests/test_codec_mutants.py", "tests/test_codec.py", "tests/test_codec_fuzz.py"),
        ("MIN_AUTO_AGE_S", "_E2E_REASON", "_decode", "_reject_unknown", "_malformed", "Protocol.decode",
         "Receiver"),
        "the receive checks only: frame type, id, length, CRC, range, enum, finiteness, the E2E sequence "
        "and age set-up (the load-time table building and the encoder are not mutated)"),
    "firmware_py/blockdetect.py": Target(("tests/test_blockdetect_mutants.py", "tests/test_mcu_blockdetect.py")),
    "firmware_py/statemachine.py": Target(
        ("tests/test_statemachine_mutants.py", "tests/test_mcu_statemachine.py", "tests/test_mcu_core.py"),
        ("DEFAULT_WATCHDOG_S", "WATCHDOG_SLACK_S", "DEFAULT_HOLD_FRACTION", "McuConfig.hold_cap_nm",
         "McuStateMachine", "FingerCore.on_command"),
        "the life cycle: latching, the watchdog, clear (McuStateMachine, FingerCore.on_command and the "
        "watchdog / hold constants; not the control tick nor check_config)"),
}


# ---------------------------------------------------------------------------------------------- mutants
@dataclass(frozen=True)
class Mutant:
    """One mutation of one node: the byte span of the original replaced by ``text``."""

    module: str  # path relative to the repository, e.g. "dbc/e2e.py"
    qualname: str  # enclosing function / class / module-level name
    line: int
    start: int  # byte offsets into the module's source
    end: int
    text: str  # replacement source for [start, end)
    op: str  # operator name, e.g. "cmp-boundary"
    before: str  # the original node, unparsed
    after: str  # the mutated node, unparsed
    line_text: str  # the original line without its comment, stripped
    id: str  # stable id (see _mutant_id)

    @property
    def where(self) -> str:
        return f"{self.module}:{self.line}"

    def describe(self) -> str:
        return f"[{self.op}] {self.before}  ->  {self.after}"


_CMP: dict[type[ast.cmpop], tuple[tuple[str, type[ast.cmpop]], ...]] = {
    ast.Lt: (("cmp-boundary", ast.LtE), ("cmp-negate", ast.GtE)),
    ast.LtE: (("cmp-boundary", ast.Lt), ("cmp-negate", ast.Gt)),
    ast.Gt: (("cmp-boundary", ast.GtE), ("cmp-negate", ast.LtE)),
    ast.GtE: (("cmp-boundary", ast.Gt), ("cmp-negate", ast.Lt)),
    ast.Eq: (("cmp-negate", ast.NotEq),),
    ast.NotEq: (("cmp-negate", ast.Eq),),
    ast.Is: (("cmp-negate", ast.IsNot),),
    ast.IsNot: (("cmp-negate", ast.Is),),
    ast.In: (("cmp-negate", ast.NotIn),),
    ast.NotIn: (("cmp-negate", ast.In),),
}
_ARITH: dict[type[ast.operator], type[ast.operator]] = {
    ast.Add: ast.Sub, ast.Sub: ast.Add, ast.Mult: ast.Div, ast.Div: ast.Mult, ast.FloorDiv: ast.Mult,
    ast.Mod: ast.FloorDiv, ast.Pow: ast.Mult, ast.BitAnd: ast.BitOr, ast.BitOr: ast.BitAnd,
    ast.BitXor: ast.BitOr, ast.LShift: ast.RShift, ast.RShift: ast.LShift,
}
_BITWISE = (ast.BitAnd, ast.BitOr, ast.BitXor, ast.LShift, ast.RShift)
_STATE_CALLS = frozenset({"append", "appendleft", "clear", "add", "discard", "remove", "pop", "update", "extend",
                          "setdefault", "insert", "reset", "sort"})


def _is_str(node: ast.AST) -> bool:
    return isinstance(node, ast.JoinedStr) or (isinstance(node, ast.Constant) and isinstance(node.value, str))


def _is_docstring(node: ast.stmt) -> bool:
    return isinstance(node, ast.Expr) and isinstance(node.value, ast.Constant) and isinstance(node.value.value, str)


def _boolish(node: ast.expr) -> bool:
    return (isinstance(node, (ast.Compare, ast.BoolOp)) or (isinstance(node, ast.UnaryOp)
            and isinstance(node.op, ast.Not)) or (isinstance(node, ast.Constant) and isinstance(node.value, bool))
            or (isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id == "bool"))


def _stores_state(stmt: ast.stmt) -> bool:
    """An assignment whose target is an attribute or an item (not a plain local name), or a state call."""
    targets: list[ast.expr] = []
    if isinstance(stmt, ast.Assign):
        targets = list(stmt.targets)
    elif isinstance(stmt, (ast.AugAssign, ast.AnnAssign)):
        targets = [stmt.target]
    elif isinstance(stmt, ast.Expr) and isinstance(stmt.value, ast.Call):
        f = stmt.value.func
        return isinstance(f, ast.Attribute) and f.attr in _STATE_CALLS
    flat: list[ast.expr] = []
    while targets:
        t = targets.pop()
        if isinstance(t, (ast.Tuple, ast.List)):
            targets.extend(t.elts)
        else:
            flat.append(t)
    return any(isinstance(t, (ast.Attribute, ast.Subscript)) for t in flat)


def _num_variants(value: int | float) -> list[int | float]:
    if isinstance(value, int):
        out: list[int | float] = [value + 1, value - 1, 0]
    elif value == 0.0:
        out = [1.0]
    else:
        out = [value * 2.0, value * 0.5]
    seen: list[int | float] = []
    for v in out:
        if v != value and v not in seen:
            seen.append(v)
    return seen


def _expr_mutations(node: ast.AST) -> Iterator[tuple[str, ast.expr]]:
    """(operator, replacement expression) for one expression node."""
    if isinstance(node, ast.Compare):
        for i, op in enumerate(node.ops):
            for name, new_op in _CMP.get(type(op), ()):
                new = copy.deepcopy(node)
                new.ops[i] = new_op()
                yield name, new
    elif isinstance(node, ast.BinOp) and type(node.op) in _ARITH and not (_is_str(node.left) or _is_str(node.right)):
        new_b = copy.deepcopy(node)
        new_b.op = _ARITH[type(node.op)]()
        yield ("bitwise" if isinstance(node.op, _BITWISE) else "arith"), new_b
    elif isinstance(node, ast.BoolOp):
        new_o = copy.deepcopy(node)
        new_o.op = ast.Or() if isinstance(node.op, ast.And) else ast.And()
        yield "bool-andor", new_o
    elif isinstance(node, ast.UnaryOp):
        if isinstance(node.op, ast.Not):
            yield "not-removal", copy.deepcopy(node.operand)
        elif isinstance(node.op, ast.USub):
            yield "neg-removal", copy.deepcopy(node.operand)
        elif isinstance(node.op, ast.Invert):
            yield "invert-removal", copy.deepcopy(node.operand)
    elif isinstance(node, ast.Constant):
        v = node.value
        if isinstance(v, bool):
            yield "bool-const", ast.Constant(not v)
        elif isinstance(v, (int, float)):
            for nv in _num_variants(v):
                yield "const", ast.Constant(nv)
    elif isinstance(node, ast.Call) and isinstance(node.func, ast.Name):
        if node.func.id == "abs" and len(node.args) == 1 and not node.keywords:
            yield "abs-removal", copy.deepcopy(node.args[0])
        elif node.func.id in ("min", "max"):
            new_c = copy.deepcopy(node)
            assert isinstance(new_c.func, ast.Name)
            new_c.func.id = "max" if node.func.id == "min" else "min"
            yield "minmax", new_c


def _stmt_mutations(stmt: ast.stmt, in_function: bool, returns_bool: bool) -> Iterator[tuple[str, str]]:
    """(operator, replacement source) for one statement."""
    if isinstance(stmt, ast.Return) and stmt.value is not None:
        if not (isinstance(stmt.value, ast.Constant) and stmt.value.value is None):
            yield "return-none", "return None"
        if returns_bool or _boolish(stmt.value):
            yield "return-negate", f"return not ({ast.unparse(stmt.value)})"
    if isinstance(stmt, ast.AugAssign) and type(stmt.op) in _ARITH:
        new = copy.deepcopy(stmt)
        new.op = _ARITH[type(stmt.op)]()
        yield ("bitwise" if isinstance(stmt.op, _BITWISE) else "arith"), ast.unparse(new)
    if in_function and not _is_docstring(stmt) and _stores_state(stmt):
        yield "stmt-removal", "pass"


class _Walker:
    """Every mutable node of a module with its enclosing qualified name (skipping what is not mutated)."""

    def __init__(self) -> None:
        self.found: list[tuple[ast.AST, str, bool, bool]] = []  # node, qualname, in_function, returns_bool

    def module(self, tree: ast.Module) -> None:
        for stmt in tree.body:
            if _is_docstring(stmt) or isinstance(stmt, (ast.Import, ast.ImportFrom)):
                continue
            if isinstance(stmt, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
                self.stmt(stmt, stmt.name, False, False)
                continue
            names = [t.id for t in self._targets(stmt) if isinstance(t, ast.Name)]
            self.stmt(stmt, ".".join(names) if names else "<module>", False, False)

    @staticmethod
    def _targets(stmt: ast.stmt) -> list[ast.expr]:
        if isinstance(stmt, ast.Assign):
            return list(stmt.targets)
        if isinstance(stmt, (ast.AnnAssign, ast.AugAssign)):
            return [stmt.target]
        return []

    @staticmethod
    def _flat(targets: list[ast.expr]) -> list[ast.expr]:
        out: list[ast.expr] = []
        todo = list(targets)
        while todo:
            t = todo.pop(0)
            if isinstance(t, (ast.Tuple, ast.List, ast.Starred)):
                todo[:0] = t.elts if not isinstance(t, ast.Starred) else [t.value]
            else:
                out.append(t)
        return out

    def stmt(self, stmt: ast.stmt, qual: str, in_function: bool, returns_bool: bool) -> None:
        if isinstance(stmt, (ast.Import, ast.ImportFrom, ast.Assert, ast.Global, ast.Nonlocal, ast.Pass)):
            return
        if _is_docstring(stmt):
            return
        if isinstance(stmt, (ast.FunctionDef, ast.AsyncFunctionDef)):
            rb = (isinstance(stmt.returns, ast.Name) and stmt.returns.id == "bool") or (
                isinstance(stmt.returns, ast.Constant) and stmt.returns.value == "bool")
            for d in stmt.args.defaults + [d for d in stmt.args.kw_defaults if d is not None]:
                self.expr(d, qual)
            for s in stmt.body:
                self.stmt(s, qual, True, rb)
            return
        if isinstance(stmt, ast.ClassDef):
            for s in stmt.body:
                if isinstance(s, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
                    self.stmt(s, f"{qual}.{s.name}", False, False)
                elif isinstance(s, ast.Assign) and any(isinstance(t, ast.Name) and t.id == "__slots__"
                                                       for t in s.targets):
                    continue
                else:
                    self.stmt(s, qual, False, False)
            return
        self.found.append((stmt, qual, in_function, returns_bool))
        for name, value in ast.iter_fields(stmt):
            if name in ("annotation", "returns", "type_comment", "decorator_list"):
                continue
            if name == "target" and isinstance(stmt, (ast.AnnAssign, ast.AugAssign, ast.For)):
                for t in self._flat([value]):
                    if isinstance(t, ast.Subscript):
                        self.expr(t.slice, qual)
                continue  # a store target
            if name == "targets":
                for t in self._flat(value):
                    if isinstance(t, ast.Subscript):  # the index of an item store, e.g. payload[1] = ...
                        self.expr(t.slice, qual)
                continue
            items = value if isinstance(value, list) else [value]
            for item in items:
                if isinstance(item, ast.stmt):
                    self.stmt(item, qual, in_function, returns_bool)
                elif isinstance(item, ast.expr):
                    self.expr(item, qual)
                elif isinstance(item, ast.ExceptHandler):
                    for s in item.body:
                        self.stmt(s, qual, in_function, returns_bool)
                elif isinstance(item, ast.withitem):
                    self.expr(item.context_expr, qual)
                elif isinstance(item, ast.match_case):
                    for s in item.body:
                        self.stmt(s, qual, in_function, returns_bool)

    def expr(self, node: ast.expr, qual: str) -> None:
        if isinstance(node, ast.JoinedStr):
            return
        if isinstance(node, ast.Lambda):
            self.expr(node.body, qual)
            return
        self.found.append((node, qual, False, False))
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.expr):
                self.expr(child, qual)
            elif isinstance(child, ast.comprehension):
                self.expr(child.iter, qual)
                for cond in child.ifs:
                    self.expr(cond, qual)
            elif isinstance(child, ast.keyword):
                self.expr(child.value, qual)


def _code_of_line(line: str) -> str:
    """The line without its comment and surrounding blanks (so that editing a comment keeps the ids)."""
    cut = len(line)
    try:
        for tok in tokenize.generate_tokens(io.StringIO(line).readline):
            if tok.type == tokenize.COMMENT:
                cut = tok.start[1]
                break
    except (tokenize.TokenError, SyntaxError):  # a line of a longer statement: the comment came first anyway
        pass
    return line[:cut].strip()


def _in_scope(qual: str, scope: tuple[str, ...] | None) -> bool:
    return scope is None or any(qual == s or qual.startswith(s + ".") for s in scope)


def _mutant_id(module: str, qual: str, line_text: str, op: str, before: str, after: str, k: int) -> str:
    key = "\0".join((module, qual, line_text, op, before, after, str(k)))
    return hashlib.sha1(key.encode()).hexdigest()[:10]


def mutants_of(module: str, source: str, scope: tuple[str, ...] | None) -> list[Mutant]:
    """Every mutant of ``source`` (the text of ``module``) inside ``scope``, in source order."""
    tree = ast.parse(source)
    src_b = source.encode()
    lines = [raw.decode() for raw in src_b.splitlines()]
    starts = [0]
    for raw in src_b.splitlines(keepends=True):
        starts.append(starts[-1] + len(raw))
    walker = _Walker()
    walker.module(tree)
    original_dump = ast.dump(tree)
    out: list[Mutant] = []
    seen: dict[tuple[str, ...], int] = {}
    for node, qual, in_function, returns_bool in walker.found:
        if not _in_scope(qual, scope):
            continue
        assert isinstance(node, (ast.expr, ast.stmt))
        if node.end_lineno is None or node.end_col_offset is None:
            continue
        start = starts[node.lineno - 1] + node.col_offset
        end = starts[node.end_lineno - 1] + node.end_col_offset
        before = ast.unparse(node)
        cands: list[tuple[str, str, str]] = []  # op, replacement text, after (display)
        if isinstance(node, ast.stmt):
            for op, text in _stmt_mutations(node, in_function, returns_bool):
                cands.append((op, text, text))
            if isinstance(node, ast.Return):
                before = ast.unparse(node)
        else:
            for op, new in _expr_mutations(node):
                after = ast.unparse(new)
                cands.append((op, f"({after})", after))
        line_text = _code_of_line(lines[node.lineno - 1])
        for op, text, after in cands:
            new_src_b = src_b[:start] + text.encode() + src_b[end:]
            try:
                new_tree = ast.parse(new_src_b)
            except SyntaxError:
                continue  # not viable (should not happen)
            if ast.dump(new_tree) == original_dump:
                continue
            base = (qual, line_text, op, before, after)
            k = seen.get(base, 0)
            seen[base] = k + 1
            out.append(Mutant(module, qual, node.lineno, start, end, text, op, before, after, line_text,
                              _mutant_id(module, qual, line_text, op, before, after, k)))
    out.sort(key=lambda m: (m.start, m.end))
    return out


def apply(source: str, m: Mutant) -> str:
    b = source.encode()
    return (b[:m.start] + m.text.encode() + b[m.end:]).decode()


def load_equivalents(path: Path) -> dict[str, str]:
    """id -> reason from the equivalents file (``<id> <reason>`` lines; ``#`` lines are comments)."""
    out: dict[str, str] = {}
    if not path.exists():
        return out
    for n, raw in enumerate(path.read_text().splitlines(), 1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        mid, _, reason = line.partition(" ")
        if len(mid) != 10 or not reason.strip():
            raise SystemExit(f"{path}:{n}: expected '<10-hex id> <reason>', got {raw!r}")
        out[mid] = reason.strip()
    return out


# ---------------------------------------------------------------------------------------------- running
@dataclass
class Result:
    mutant: Mutant
    status: str  # "killed", "timeout", "survived", "error"
    seconds: float
    tail: str = ""


@dataclass
class Workspace:
    """A temporary full copy of the repository tree for one worker."""

    root: Path
    tree: Path = field(init=False)
    env: dict[str, str] = field(init=False)

    def __post_init__(self) -> None:
        self.tree = self.root / "tree"
        shutil.copytree(REPO, self.tree, ignore=shutil.ignore_patterns(*COPY_IGNORE), symlinks=True)
        alias = self.root / "alias"
        alias.mkdir()
        (alias / "cangrip").symlink_to(self.tree, target_is_directory=True)
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join([str(self.tree), str(alias)]
                                            + ([env["PYTHONPATH"]] if env.get("PYTHONPATH") else []))
        env["PYTHONDONTWRITEBYTECODE"] = "1"  # a mutant of the same size in the same second: no stale .pyc
        env["PYTHONHASHSEED"] = "0"
        self.env = env


class Runner:
    def __init__(self, jobs: int, timeout_s: float | None, verbose: bool) -> None:
        self.jobs = jobs
        self.timeout_s = timeout_s
        self.verbose = verbose
        self._tmp = Path(tempfile.mkdtemp(prefix="cangrip-mutate-"))
        self._procs: set[subprocess.Popen[bytes]] = set()
        self._lock = threading.Lock()
        self.stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self.spaces = [Workspace(self._tmp / f"w{i}") for i in range(jobs)]
        #: the snapshot every mutant is made from (the working tree may change during a long run)
        self.root = self.spaces[0].tree
        #: the unmutated text of every mutated module, read before any worker writes: a worker must never
        #: take its "original" from a copy, where another worker may have a mutant in place
        self.pristine = {mod: (self.root / mod).read_text() for mod in TARGETS}

    def close(self) -> None:
        self.stop.set()
        self.kill_all()
        for t in self._threads:  # they end as soon as their pytest is killed
            t.join(30.0)
        shutil.rmtree(self._tmp, ignore_errors=True)

    def kill_all(self) -> None:
        with self._lock:
            procs = list(self._procs)
        for p in procs:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(p.pid, signal.SIGKILL)  # our own child's process group

    def pytest(self, ws: Workspace, module: str, source: str, tests: tuple[str, ...],
               timeout_s: float) -> tuple[str, float, str]:
        """Run ``tests`` in ``ws`` with ``module`` replaced by ``source``; (status, seconds, output tail)."""
        path = ws.tree / module
        original = self.pristine[module]
        for other, text in self.pristine.items():  # every other module of this copy is the original one
            if other != module and (ws.tree / other).read_text() != text:
                raise RuntimeError(f"{ws.tree / other} is not the original source: the runner is broken")
        hyp = ws.tree / ".hypothesis"
        if hyp.exists():
            shutil.rmtree(hyp)  # no example database carried from one mutant to the next
        t0 = time.monotonic()
        try:
            path.write_text(source)
            proc = subprocess.Popen([sys.executable, *PYTEST, *tests], cwd=ws.tree, env=ws.env,
                                    stdout=subprocess.PIPE, stderr=subprocess.STDOUT, start_new_session=True)
            with self._lock:
                self._procs.add(proc)
            if self.stop.is_set():
                os.killpg(proc.pid, signal.SIGKILL)
            try:
                out, _ = proc.communicate(timeout=timeout_s)
                status = "survived" if proc.returncode == 0 else "killed"
                if proc.returncode in (4, 5):  # usage error / no tests collected: the runner's fault
                    status = "error"
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                out, _ = proc.communicate()
                status = "timeout"
            finally:
                with self._lock:
                    self._procs.discard(proc)
        finally:
            path.write_text(original)
        tail = "\n".join(out.decode(errors="replace").strip().splitlines()[-15:])
        return status, time.monotonic() - t0, tail

    def _run_threads(self, threads: list[threading.Thread]) -> None:
        """Start the threads and wait for them all; joined in short steps so that Ctrl-C still reaches the
        main thread, and kept in ``_threads`` for :meth:`close`."""
        self._threads = threads
        for t in threads:
            t.start()
        while any(t.is_alive() for t in threads):
            for t in threads:
                t.join(0.2)

    def preflight(self, module: str, target: Target) -> float:
        """The unmutated copy passes, the sanity mutant is killed; returns the baseline seconds."""
        source = self.pristine[module]
        insane = source + '\nraise RuntimeError("tools/mutate.py sanity mutant: this copy is imported")\n'
        results: dict[str, tuple[str, float, str]] = {}

        def run(key: str, ws: Workspace, src: str) -> None:
            results[key] = self.pytest(ws, module, src, target.present_tests(ws.tree), 900.0)

        threads = [threading.Thread(target=run, args=("base", self.spaces[0], source), daemon=True)]
        ws2 = self.spaces[1] if len(self.spaces) > 1 else None
        if ws2 is not None:
            threads.append(threading.Thread(target=run, args=("sanity", ws2, insane), daemon=True))
        self._run_threads(threads)
        if ws2 is None:
            run("sanity", self.spaces[0], insane)
        status, secs, tail = results["base"]
        if status != "survived":
            raise SystemExit(f"{module}: the unmutated tests do not pass in the copy ({status}):\n{tail}")
        s_status, _, s_tail = results["sanity"]
        if s_status != "killed" or "sanity mutant" not in s_tail:
            raise SystemExit(f"{module}: the sanity mutant was not killed ({s_status}): the tests do not import "
                             f"the copy's {module}\n{s_tail}")
        return secs

    def run(self, module: str, target: Target, mutants: list[Mutant], progress: list[int]) -> list[Result]:
        baseline = self.preflight(module, target)
        timeout = self.timeout_s or max(30.0, 5.0 * baseline)
        tests = " ".join(target.present_tests(self.root))
        log(f"{module}: {len(mutants)} mutants, tests {tests}; baseline {baseline:.1f} s, "
            f"timeout {timeout:.0f} s per mutant")
        source = self.pristine[module]
        todo: queue.Queue[Mutant] = queue.Queue()
        for m in mutants:
            todo.put(m)
        results: list[Result] = []
        errors: list[BaseException] = []

        def worker(ws: Workspace) -> None:
            try:
                while not self.stop.is_set():
                    try:
                        m = todo.get_nowait()
                    except queue.Empty:
                        return
                    status, secs, tail = self.pytest(ws, module, apply(source, m),
                                                    target.present_tests(ws.tree), timeout)
                    if self.stop.is_set():
                        return
                    with self._lock:
                        results.append(Result(m, status, secs, tail))
                        progress[0] += 1
                        n = progress[0]
                    mark = {"survived": "SURVIVED", "error": "ERROR"}.get(status, status)
                    log(f"[{n}/{progress[1]}] {m.where} {m.describe()}  {mark} ({secs:.1f} s) {m.id}")
                    if status == "error" or (self.verbose and status == "survived"):
                        log(tail)
            except BaseException as exc:  # re-raised in the main thread
                errors.append(exc)
                self.stop.set()

        threads = [threading.Thread(target=worker, args=(ws,), daemon=True) for ws in self.spaces]
        self._run_threads(threads)
        if errors:
            raise errors[0]
        if self.stop.is_set():
            raise KeyboardInterrupt
        order = {m.id: i for i, m in enumerate(mutants)}
        return sorted(results, key=lambda r: order[r.mutant.id])


def log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


# ---------------------------------------------------------------------------------------------- report
def report(per_module: dict[str, list[Result]], equivalents: dict[str, str], command: str, revision: str) -> str:
    lines = [f"Mutation run of {_dt.date.today().isoformat()} at commit {revision}: `{command}`", "",
             "| module | mutants | killed | (timeouts) | equivalent | survived | score |",
             "|---|---:|---:|---:|---:|---:|---:|"]
    survivors: list[Result] = []
    wrong_equiv: list[Result] = []
    errors: list[Result] = []
    for module, results in per_module.items():
        killed = sum(r.status in ("killed", "timeout") for r in results)
        timeouts = sum(r.status == "timeout" for r in results)
        equiv = [r for r in results if r.status == "survived" and r.mutant.id in equivalents]
        surv = [r for r in results if r.status == "survived" and r.mutant.id not in equivalents]
        errors += [r for r in results if r.status == "error"]
        wrong_equiv += [r for r in results if r.status in ("killed", "timeout") and r.mutant.id in equivalents]
        survivors += surv
        denom = len(results) - len(equiv)
        score = f"{100.0 * killed / denom:.1f} %" if denom else "-"
        lines.append(f"| {module} | {len(results)} | {killed} | {timeouts} | {len(equiv)} | {len(surv)} | {score} |")
    lines += ["", f"Survivors ({len(survivors)}):" if survivors else "Survivors: none."]
    for r in survivors:
        lines.append(f"- {r.mutant.where} `{r.mutant.describe()}` ({r.mutant.id}, in {r.mutant.qualname})")
    if wrong_equiv:
        lines += ["", "Listed as equivalent but KILLED (remove them from the equivalents file):"]
        lines += [f"- {r.mutant.where} `{r.mutant.describe()}` ({r.mutant.id})" for r in wrong_equiv]
    if errors:
        lines += ["", "Runner errors (pytest exit 4/5):"]
        lines += [f"- {r.mutant.where} `{r.mutant.describe()}` ({r.mutant.id})" for r in errors]
    return "\n".join(lines)


def equivalent_stub(m: Mutant) -> str:
    """An entry of the equivalents file (no line number: the id does not depend on it either)."""
    return f"# {m.module} {m.qualname}: {m.line_text}\n#   {m.describe()}\n{m.id} <reason>"


def plan(root: Path, modules: list[str]) -> dict[str, list[Mutant]]:
    """The mutants of each module as its source under ``root`` stands."""
    return {mod: mutants_of(mod, (root / mod).read_text(), TARGETS[mod].scope) for mod in modules}


def git_revision() -> str:
    try:
        rev = subprocess.run(["git", "-C", str(REPO), "rev-parse", "--short", "HEAD"], capture_output=True,
                             text=True, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(REPO), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return rev + ("+uncommitted changes" if dirty else "")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--module", action="append", choices=sorted(TARGETS), help="module path (repeatable); "
                    "default: all")
    ap.add_argument("--list", action="store_true", help="list the mutants (id, place, mutation) and exit")
    ap.add_argument("--show", nargs="+", metavar="ID", help="print the diff of these mutants and exit")
    ap.add_argument("--only", nargs="+", metavar="ID", help="run only these mutants")
    ap.add_argument("--jobs", type=int, default=2, help="parallel workers (default 2)")
    ap.add_argument("--timeout", type=float, default=None,
                    help="seconds per mutant (default: max(30, 5 x the unmutated run))")
    ap.add_argument("--equivalents", type=Path, default=EQUIVALENT_FILE, help="the equivalents file")
    ap.add_argument("--json", type=Path, help="also write every result to this JSON file")
    ap.add_argument("--stubs", action="store_true", help="print an equivalents-file stub for each survivor")
    ap.add_argument("-v", "--verbose", action="store_true", help="print pytest's output for survivors")
    args = ap.parse_args(argv)
    modules = args.module or list(TARGETS)
    equivalents = load_equivalents(args.equivalents)
    per_module = plan(REPO, modules)
    every = {m.id: m for ms in per_module.values() for m in ms}
    if len(every) != sum(map(len, per_module.values())):
        raise SystemExit("internal error: two mutants share an id")
    if args.list:
        for mod, ms in per_module.items():
            print(f"## {mod}: {len(ms)} mutants ({sum(m.id in equivalents for m in ms)} listed as equivalent)")
            for m in ms:
                flag = "  [equivalent]" if m.id in equivalents else ""
                print(f"{m.id} {m.where} {m.describe()}{flag}")
        return 0
    if args.show:
        for mid in args.show:
            shown = every.get(mid)
            if shown is None:
                raise SystemExit(f"no mutant {mid} in {', '.join(modules)}")
            src = (REPO / shown.module).read_text()
            sys.stdout.writelines(difflib.unified_diff(src.splitlines(True), apply(src, shown).splitlines(True),
                                                       f"a/{shown.module}", f"b/{shown.module} ({mid} {shown.op})",
                                                       n=2))
        return 0
    if args.module is None:
        stale = sorted(set(equivalents) - set(every))
        if stale:
            log(f"warning: {len(stale)} id(s) in {args.equivalents.name} match no mutant (code changed?): "
                f"{' '.join(stale)}")
    if args.only:
        unknown = [i for i in args.only if i not in every]
        if unknown:
            raise SystemExit(f"no mutant {' '.join(unknown)} in {', '.join(modules)}")
        wanted = set(args.only)
        per_module = {mod: [m for m in ms if m.id in wanted] for mod, ms in per_module.items()}
        per_module = {mod: ms for mod, ms in per_module.items() if ms}
    if args.jobs < 1:
        raise SystemExit("--jobs must be >= 1")
    runner: Runner | None = None

    def on_signal(signum: int, _frame: object) -> None:
        raise KeyboardInterrupt

    old_term = signal.signal(signal.SIGTERM, on_signal)
    old_int = signal.signal(signal.SIGINT, on_signal)  # also when started with SIGINT ignored (a background job)
    results: dict[str, list[Result]] = {}
    revision = git_revision()
    t0 = time.monotonic()
    try:
        runner = Runner(args.jobs, args.timeout, args.verbose)
        snap = plan(runner.root, list(per_module))  # the same mutants, from the snapshot the workers copied
        per_module = {mod: [m for m in snap[mod] if m.id in {x.id for x in ms}] for mod, ms in per_module.items()}
        progress = [0, sum(map(len, per_module.values()))]
        for mod, ms in per_module.items():
            results[mod] = runner.run(mod, TARGETS[mod], ms, progress)
    except KeyboardInterrupt:
        log("interrupted: test processes killed, temporary copies removed (the working tree was never written)")
        return 130
    finally:
        if runner is not None:
            runner.close()
        signal.signal(signal.SIGTERM, old_term)
        signal.signal(signal.SIGINT, old_int)
    words = list(argv if argv is not None else sys.argv[1:])
    if args.only and len(args.only) > 5 and "--only" in words:  # the report names the run, not every id
        i = words.index("--only")
        words[i + 1:i + 1 + len(args.only)] = [f"<{len(args.only)} ids>"]
    command = ".venv/bin/python tools/mutate.py " + " ".join(words)
    print(report(results, equivalents, command.strip(), revision))
    print(f"\n{progress[1]} mutants in {time.monotonic() - t0:.0f} s with {args.jobs} worker(s)")
    if args.stubs:
        print("\n# stubs for the equivalents file:")
        for rs in results.values():
            for r in rs:
                if r.status == "survived" and r.mutant.id not in equivalents:
                    print(equivalent_stub(r.mutant))
    if args.json:
        args.json.write_text(json.dumps([{"id": r.mutant.id, "module": r.mutant.module, "line": r.mutant.line,
                                          "qualname": r.mutant.qualname, "op": r.mutant.op,
                                          "before": r.mutant.before, "after": r.mutant.after,
                                          "status": r.status, "equivalent": r.mutant.id in equivalents,
                                          "seconds": round(r.seconds, 2)}
                                         for rs in results.values() for r in rs], indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
