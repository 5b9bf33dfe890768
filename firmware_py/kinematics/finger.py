"""The finger's geometry and actuator limit, once: every default of the rig is taken from ``FINGER``.

The scenario (``hil_sim.scenario.FingerSetup``), the host's grasp geometry (``hil_sim.geometry``), the MCU's
model and gains (``firmware_py.model``, ``firmware_py.gains``), the plant (``hil_sim.plant.config``), the
``cangrip ik`` / ``workspace`` / ``console`` tools read their defaults here; the DBC's actuator-torque
range (dbc/gripper.dbc, ``ActuatorTorque_F*``) is a file and is checked against it by
tests/test_finger_spec.py. SI units: m, N·m.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class FingerSpec:
    """A planar finger of ``n_links`` equal links of ``link_m`` (m), driven at each joint with at most
    ``torque_limit_nm`` (N·m)."""

    link_m: float = 0.04
    n_links: int = 3
    torque_limit_nm: float = 0.5

    @property
    def reach_m(self) -> float:
        """The finger's reach (all links straight), m."""
        return self.n_links * self.link_m


#: the gripper's finger (the defaults everywhere)
FINGER = FingerSpec()
