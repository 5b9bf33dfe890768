"""The command line every generated documentation page shares: write the page, or ``--check`` it (CI).

Used by ``tools/gen_cli_docs.py``, ``tools/gen_dbc_docs.py`` and ``tools/gen_scenario_docs.py``.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def page_main(page: Path, render: Callable[[], str], *, description: str, script: str,
              argv: list[str] | None = None) -> int:
    """Write ``page`` from ``render()``; with ``--check``, exit 1 (one line naming the page) when it is stale."""
    ap = argparse.ArgumentParser(description=description)
    ap.add_argument("--check", action="store_true", help="fail when the page is stale instead of writing it")
    args = ap.parse_args(argv)
    text = render()
    if args.check:
        if not page.exists() or page.read_text(encoding="utf-8") != text:
            print(f"{page.relative_to(ROOT)} is stale: run python tools/{script}", file=sys.stderr)
            return 1
        return 0
    page.write_text(text, encoding="utf-8")
    return 0
