"""assistance-fusion: fuses the operator's command with the active task model into a reference for the arm.

Run it with ``python -m services.assistance_fusion`` (or ``teleassist serve assistance-fusion``); the loop is in
:mod:`services.assistance_fusion.service`.
"""

from services.assistance_fusion.service import SERVICE, Config, main

__all__ = ["SERVICE", "Config", "main"]
