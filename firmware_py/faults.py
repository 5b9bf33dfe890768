"""The finger MCU's fault policy: which latched faults stop it and which mean zero torque.

The bits themselves are the DBC's (``Fault``: latched, ``Limit``: currently limiting, ``NodeState``), from
:mod:`cangrip.dbc.enums`: one definition, what the wire carries.
"""

from __future__ import annotations

from cangrip.dbc.enums import Fault

__all__ = ["STOPPING_FAULTS", "ZERO_TORQUE_FAULTS"]


#: Latched faults that stop normal operation (state FAULT). JOINT_BLOCKED is latched but does not stop
#: the finger: the paper's point is to keep working with the joint frozen.
STOPPING_FAULTS = (
    Fault.SENSOR_FAULT
    | Fault.TRANSDUCER_FAULT
    | Fault.CONFIG_REFUSED
    | Fault.INTERNAL
)

#: Latched faults whose safe action is zero torque (the position measurement cannot be trusted).
ZERO_TORQUE_FAULTS = Fault.SENSOR_FAULT | Fault.INTERNAL
