"""``python -m cangrip``: the same as the ``cangrip`` command."""

import sys

from cangrip.hil_sim.cli import main

if __name__ == "__main__":
    sys.exit(main())
