"""arm-simulation: steps a simulated robot (planar probe or Baxter) at a fixed rate and publishes its state.

Run it with ``python -m teleassist_services.arm_simulation`` or ``teleassist serve arm-simulation``; the loop and the
wiring
are in :mod:`teleassist_services.arm_simulation.service`.
"""

from teleassist_services.arm_simulation.service import SERVICE, ArmSimulation, Config, main

__all__ = ["SERVICE", "ArmSimulation", "Config", "main"]
