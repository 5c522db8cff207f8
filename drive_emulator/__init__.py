"""A virtual ServoStar-style servo drive on CAN: firmware, CANopen node and the drive contract.

``drive_emulator.contract`` is what a host needs (installed with the package); the firmware needs the
``emulator`` extra (numba). Importing this package loads neither.
"""

from __future__ import annotations

from importlib.util import find_spec

EMULATOR_INSTALL = "pip install 'servo-commissioning[emulator]'"
"""The command that installs what the emulated drive needs beyond the tuner."""


def emulator_missing() -> str | None:
    """Why the emulated drive cannot run in this environment (one line with the fix), or None if it can.

    The firmware's kernel is compiled with numba, which only the ``emulator`` extra installs.
    """
    if find_spec("numba") is None:
        return f"the emulated drive needs numba, which is not installed; install it with: {EMULATOR_INSTALL}"
    return None
