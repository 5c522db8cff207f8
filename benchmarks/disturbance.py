"""Disturbance rejection of a tuning: a step of the rated torque at the load, on the emulated drive.

``load_step_response`` runs the in-process firmware (``drive_emulator.firmware.Firmware``, the same
fixed-step loop the CAN node runs; its diagnostic load torque is object 0x2140 on the bus) with a
tuning's parameters, holds a velocity setpoint, applies the step and measures on the drive's velocity
estimate (what the loop controls):

- dip: the largest deviation |v - setpoint| after the step, rad/s;
- recovery time to 2 %: the time from the step until the deviation stays within 2 % of the dip for the
  rest of the record (band at least one encoder velocity quantum, which the estimate cannot resolve
  below); None when the record does not show that: the deviation is outside the band within the last
  quarter of the record (a weak integral, or none: a P-only loop keeps the steady deviation
  torque / (Kp kt));
- the steady deviation: the mean deviation over the last tenth of the record.

The firmware API rather than the CAN object: the step then lands on a known tick and the run takes a
few milliseconds (free-running, no bus threads); the object is the same input (``set_load_torque``).
The velocity estimate noise of the plant file is turned off for the measurement: the disturbance
response is a property of the loop, and the noise would only blur the 2 % band.
"""

from __future__ import annotations

import dataclasses
import math
import os
from collections.abc import Mapping

import numpy as np

from drive_emulator.contract.plant import Plant, load_plant
from drive_emulator.contract.timing import TS_V
from drive_emulator.firmware import Firmware

PEAK_TO_RATED = 3.0
"""Peak / rated torque of a typical servo motor: plant files give only the peak current i_max, so the
rated torque is taken as kt * i_max / 3."""
RECOVERY_BAND = 0.02  # of the dip
TUNING_PREFIXES = ("velocity_loop.", "filter")  # the parameters of a tuning; limits etc. stay at default


def rated_torque_nm(plant: Plant) -> float:
    """The rated torque of `plant`'s motor, Nm: kt * i_max / ``PEAK_TO_RATED``."""
    return plant.motor.kt * plant.motor.i_max / PEAK_TO_RATED


def load_step_response(
    plant_file: str | os.PathLike,
    params: Mapping[str, object],
    velocity_rad_s: float = 0.0,
    torque_nm: float | None = None,
    settle_s: float = 0.5,
    duration_s: float = 4.0,
) -> dict:
    """The response of the velocity loop tuned with `params` to a load torque step.

    Parameters
    ----------
    plant_file : path of the plant (TOML)
    params : the tuning, as a session writes it (``report["after_params"]``, ``params_after.json``):
        ``velocity_loop.Kp``, ``velocity_loop.Tn``, ``filterN.*``; other entries are ignored
    velocity_rad_s : the velocity setpoint held, rad/s
    torque_nm : the step, Nm at the load (the last mass); default: the rated torque
        (``rated_torque_nm``) against the direction of motion (negative at setpoint 0)
    settle_s : time at the setpoint before the step, s
    duration_s : time recorded after the step, s

    Returns
    -------
    dict
        ``torque_nm`` (the step used), ``rated_torque_nm``, ``velocity_rad_s``, ``dip_rad_s``,
        ``dip_time_s`` (after the step), ``recovery_s`` (None: not recovered in the record),
        ``band_rad_s``, ``steady_deviation_rad_s`` (signed), ``duration_s``, ``faults`` (latched
        during the run; a fault clears the load torque and ends the measurement early), ``method``.
    """
    plant = load_plant(plant_file)
    plant = dataclasses.replace(plant, drive=dataclasses.replace(plant.drive, velocity_noise=0.0))
    rated = rated_torque_nm(plant)
    torque = -math.copysign(rated, velocity_rad_s) if torque_nm is None else float(torque_nm)
    firmware = Firmware(plant, recorder_capacity=1 << 20)
    tuning = {name: value for name, value in params.items() if name.startswith(TUNING_PREFIXES)}
    firmware.set_parameters(tuning)
    firmware.enable()
    firmware.command_velocity(velocity_rad_s)
    firmware.run_for(settle_s)
    cursor = firmware.recorder.written
    firmware.set_load_torque(torque)
    n_ticks = round(duration_s / TS_V)
    firmware.run(n_ticks)
    signals, _, lost = firmware.recorder.read_since(cursor)
    assert lost == 0, "the recorder ring is too small for the record"
    deviation = np.asarray(signals.v) - velocity_rad_s
    faults = list(firmware.status().faults)
    firmware.disable()

    magnitude = np.abs(deviation)
    dip_index = int(np.argmax(magnitude))
    dip = float(magnitude[dip_index])
    quantum = 2.0 * math.pi / plant.drive.encoder_counts / TS_V  # one count per tick, rad/s
    band = max(RECOVERY_BAND * dip, quantum)
    outside = np.flatnonzero(magnitude > band)
    recovery: float | None = None
    if not faults and (outside.size == 0 or outside[-1] < 0.75 * deviation.size):
        # sample j is the estimate at j Ts_v after the step (sample 0: before the torque acted)
        recovery = 0.0 if outside.size == 0 else float((outside[-1] + 1) * TS_V)
    tail = deviation[-max(1, deviation.size // 10) :]
    return {
        "torque_nm": torque,
        "rated_torque_nm": rated,
        "velocity_rad_s": float(velocity_rad_s),
        "dip_rad_s": dip,
        "dip_time_s": dip_index * TS_V,
        "recovery_s": recovery,
        "band_rad_s": band,
        "steady_deviation_rad_s": float(np.mean(tail)),
        "duration_s": deviation.size * TS_V,
        "faults": faults,
        "method": "in-process firmware (Firmware.set_load_torque, the object 0x2140 on the bus)",
    }
