"""``python -m cangrip``: the same as the ``cangrip`` command."""

import sys

try:  # SIGINT while the command's modules load: one line, the conventional status, no traceback
    from cangrip.hil_sim.cli import main
except KeyboardInterrupt:
    print("cangrip: interrupted by SIGINT", file=sys.stderr)
    sys.exit(130)

if __name__ == "__main__":
    sys.exit(main())
