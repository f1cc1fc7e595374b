"""assistance-fusion: fuses the operator's command with the active task model into a reference for the arm.

Run it with ``python -m teleassist_services.assistance_fusion`` (or ``teleassist serve assistance-fusion``); the loop
is in
:mod:`teleassist_services.assistance_fusion.service`.
"""

from teleassist_services.assistance_fusion.service import SERVICE, Config, main

__all__ = ["SERVICE", "Config", "main"]
