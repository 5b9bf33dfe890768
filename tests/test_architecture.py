"""The layer contract of docs/architecture.md, read from the source: one namespace, arrows only downward.

Every module of the ``cangrip`` package is placed in one layer (bottom first). A module may import
modules of its own layer or of a layer below; the three node layers (firmware, plant, host) sit side by
side and never import each other; the import graph (function-level imports included) has no cycle, so
no import is deferred into a function to dodge one. Every Python file of the repository imports the
project only as ``cangrip.*``.
"""

from __future__ import annotations

import ast
import fnmatch
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
#: the design card's folders, installed as cangrip.<folder>
FOLDERS = ("dbc", "firmware_py", "host", "hil_sim")

#: (layer, module patterns), bottom first; a module is in the first layer one of whose patterns it matches
LAYERS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("protocol", ("cangrip.dbc", "cangrip.dbc.errors", "cangrip.dbc.enums", "cangrip.dbc.e2e", "cangrip.dbc.codec",
                  "cangrip.dbc.secoc", "cangrip.dbc.generate", "cangrip.dbc.candump", "cangrip.dbc.logs")),
    ("transport", ("cangrip.dbc.transport", "cangrip.dbc.virtual", "cangrip.dbc.remote", "cangrip.dbc.asyncbus",
                   "cangrip.dbc.faultbus")),
    ("shared", ("cangrip.hil_sim.yamlschema", "cangrip.hil_sim.scenario", "cangrip.hil_sim.geometry",
                "cangrip.hil_sim.jsonout",
                "cangrip.firmware_py.kinematics", "cangrip.firmware_py.kinematics.*", "cangrip.firmware_py.gains")),
    ("firmware", ("cangrip.firmware_py", "cangrip.firmware_py.blockdetect", "cangrip.firmware_py.control",
                  "cangrip.firmware_py.estimator", "cangrip.firmware_py.faults", "cangrip.firmware_py.interp",
                  "cangrip.firmware_py.identify",
                  "cangrip.firmware_py.model", "cangrip.firmware_py.statemachine", "cangrip.firmware_py.wire",
                  "cangrip.firmware_py.node")),
    ("plant", ("cangrip.hil_sim.plant", "cangrip.hil_sim.plant.*", "cangrip.hil_sim.plant_map",
               "cangrip.hil_sim.plant_node")),
    ("host", ("cangrip.host", "cangrip.host.forces", "cangrip.host.planner",
              "cangrip.host.trajectory", "cangrip.host.supervisor", "cangrip.host.scenario_map",
              "cangrip.host.outbox", "cangrip.host.arming", "cangrip.host.decisions", "cangrip.host.stream",
              "cangrip.host.node")),
    # the public API (cangrip's __all__) and the pytest plugin sit on top, with the other tools
    ("tools", ("cangrip.hil_sim.api", "cangrip.hil_sim.rig", "cangrip.hil_sim.pytest_plugin", "cangrip.*",
               "cangrip")),
)
#: layers that sit side by side: none of them imports another
SIDE_BY_SIDE = ("firmware", "plant", "host")


def _modules() -> dict[str, Path]:
    """Module name -> file, for every module of the package (the folders as installed)."""
    out: dict[str, Path] = {}
    for pkg, folder in [("cangrip", ROOT / "cangrip")] + [(f"cangrip.{f}", ROOT / f) for f in FOLDERS]:
        for p in folder.rglob("*.py"):
            rel = p.relative_to(folder).with_suffix("")
            if pkg == "cangrip" and rel.parts[0] in FOLDERS:  # the symlinks into the folders
                continue
            parts = [] if rel.parts == ("__init__",) else list(rel.parts)
            if parts and parts[-1] == "__init__":
                parts.pop()
            out[".".join([pkg, *parts])] = p
    return out


MODULES = _modules()


def _imports(name: str, path: Path) -> list[tuple[int, str]]:
    """(line, module) of every import of a project module in ``path``, function-level ones included."""
    tree = ast.parse(path.read_text("utf-8"), str(path))
    is_pkg = path.name == "__init__.py"
    found: list[tuple[int, str]] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = name.split(".") if is_pkg else name.split(".")[:-1]
                base = base[: len(base) - node.level + 1]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            # ``from pkg import sub`` imports the module pkg.sub; ``from mod import name`` imports mod
            targets = [f"{mod}.{a.name}" if f"{mod}.{a.name}" in MODULES else mod for a in node.names]
        else:
            continue
        for t in targets:
            if t in MODULES and t != name:
                found.append((node.lineno, t))
    return found


GRAPH = {m: _imports(m, p) for m, p in MODULES.items()}


def layer_of(module: str) -> int:
    for i, (_, patterns) in enumerate(LAYERS):
        if any(fnmatch.fnmatchcase(module, pat) for pat in patterns):
            return i
    raise AssertionError(f"{module}: in no layer of tests/test_architecture.py")


def test_every_module_is_in_a_layer_and_the_modules_are_found() -> None:
    assert {"cangrip", "cangrip.dbc.codec", "cangrip.firmware_py.node", "cangrip.host.node",
            "cangrip.hil_sim.plant.plant"} <= set(MODULES)
    for m in MODULES:
        layer_of(m)


def test_arrows_only_downward_and_side_by_side_nodes_apart() -> None:
    names = [n for n, _ in LAYERS]
    side = {names.index(n) for n in SIDE_BY_SIDE}
    bad = []
    for m, imports in GRAPH.items():
        a = layer_of(m)
        for line, t in imports:
            b = layer_of(t)
            wrong_way = b > a and not (a in side and b in side)
            across = a != b and a in side and b in side
            if wrong_way or across:
                bad.append(f"{MODULES[m].relative_to(ROOT)}:{line}: {m} ({names[a]}) imports {t} ({names[b]})")
    assert not bad, "\n".join(bad)


def test_no_import_cycle() -> None:
    """Depth-first search over the whole graph; a cycle is printed as a path of modules."""
    state: dict[str, int] = {}
    stack: list[str] = []
    cycles: list[str] = []

    def visit(m: str) -> None:
        state[m] = 1
        stack.append(m)
        for _, t in GRAPH[m]:
            if state.get(t) == 1:
                cycles.append(" -> ".join([*stack[stack.index(t):], t]))
            elif t not in state:
                visit(t)
        stack.pop()
        state[m] = 2

    for m in sorted(GRAPH):
        if m not in state:
            visit(m)
    # a package's __init__ re-exporting its submodules, imported by a sibling, is no cycle; but a
    # submodule importing its own package's __init__ while that re-exports it is one
    assert not cycles, "\n".join(cycles)


def _tracked_python_files() -> list[Path]:
    out = subprocess.run(["git", "ls-files", "*.py"], cwd=ROOT, capture_output=True, text=True, check=False)
    if out.returncode != 0:  # not a git checkout (an sdist): every .py file below the root
        return [p for p in ROOT.rglob("*.py") if ".venv" not in p.parts]
    return [ROOT / f for f in out.stdout.split()]


def test_no_code_imports_the_old_top_level_names() -> None:
    bad = []
    for p in _tracked_python_files():
        if not p.exists() or (p.parent == ROOT / "cangrip" and p.is_symlink()):
            continue
        for node in ast.walk(ast.parse(p.read_text("utf-8"), str(p))):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                     else [node.module or ""] if isinstance(node, ast.ImportFrom) and not node.level else [])
            for old in FOLDERS:
                if any(n == old or n.startswith(old + ".") for n in names):
                    bad.append(f"{p.relative_to(ROOT)}:{node.lineno}: imports {old!r} (use cangrip.{old})")
    assert not bad, "\n".join(bad)
