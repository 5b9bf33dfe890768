"""Diagnostic for people: ``python -m cangrip.hil_sim.vcan`` says whether vcan0/vcan1 and can-utils are usable."""

from __future__ import annotations

from cangrip.hil_sim.vcan import missing_tools, vcan_skip_reason


def main() -> int:
    """Print one line per interface and one for can-utils; exit 0 if vcan0 is usable, else 1."""
    for name in ("vcan0", "vcan1"):
        reason = vcan_skip_reason(name)
        print(reason if reason is not None else f"{name}: usable")
    missing = missing_tools()
    print(f"can-utils: {'all present' if not missing else 'missing ' + ', '.join(missing)}")
    return 0 if vcan_skip_reason("vcan0") is None else 1


if __name__ == "__main__":
    raise SystemExit(main())
