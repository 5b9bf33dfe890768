"""cangrip: hardware-in-the-loop simulation of a fault-tolerant multi-finger gripper's firmware over CAN.

The design card's folders are installed as sub-packages of this one namespace: ``cangrip.dbc`` (the wire
protocol), ``cangrip.firmware_py`` (one finger MCU), ``cangrip.host`` (the coordinator) and
``cangrip.hil_sim`` (the plant, the scenario schema, the wiring and the tools). Nothing else is
installed top-level.
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("cangrip")
except PackageNotFoundError:  # running from a checkout that was never installed
    __version__ = "0+unknown"

__all__ = ["__version__"]
