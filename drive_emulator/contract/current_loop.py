"""The q-axis current controller: its design from the motor constants (drive-model.md, "Timing")."""

from __future__ import annotations

import math
from dataclasses import dataclass

from .plant import Plant
from .timing import TS_I


@dataclass(frozen=True)
class CurrentLoopDesign:
    """Current PI parameters as the drive computes them from R, L and the design bandwidth.

    Attributes
    ----------
    kp_v_per_a : float
        Proportional gain Kp_i = 2 pi f L, V/A.
    ti_s : float
        Integral time Ti_i = L / R, s (pole-zero cancellation of the winding's L/R time constant).
    voltage_limit_v : float
        Output clamp dc_bus_v / sqrt(3), V (the largest phase voltage amplitude of space-vector PWM).
    bandwidth_hz : float
        The design bandwidth f = current_loop_hz, Hz.
    """

    kp_v_per_a: float
    ti_s: float
    voltage_limit_v: float
    bandwidth_hz: float

    @property
    def integral_gain(self) -> float:
        """Ts_i / Ti_i: the weight of the running error sum in u = Kp_i (e + Ts_i/Ti_i sum e)."""
        return TS_I / self.ti_s


def design_current_loop(plant: Plant) -> CurrentLoopDesign:
    """Design the current PI of `plant`'s motor: Kp_i = 2 pi f L, Ti_i = L / R."""
    motor = plant.motor
    f_hz = plant.drive.current_loop_hz
    return CurrentLoopDesign(
        kp_v_per_a=2.0 * math.pi * f_hz * motor.L,
        ti_s=motor.L / motor.R,
        voltage_limit_v=plant.drive.dc_bus_v / math.sqrt(3.0),
        bandwidth_hz=f_hz,
    )
