"""A tuning's point-to-point move on the emulated drive: following error, settling, overshoot and the
load's residual vibration (issue 14's bench row and its must-hold comparison).

``move_response`` runs the in-process firmware (``drive_emulator.firmware.Firmware``, the fixed-step
loop the CAN node runs) with a session's parameters, switches to position mode, commands the move the
session verified (profile position: ``Firmware.move_to``, the same profile generator) and reads:

- the following error theta_ref - theta_q from the drive's recorder (its own demand and encoder
  position, not the tuner's reconstruction), peak and RMS from the profile's start to its end, rad;
- the settling time: from the profile's end until |e_p| stays within the position window, s;
- the overshoot of the motor position past the target after the profile's end, rad;
- the load-side residual vibration: the peak deviation of the last mass's angle (the emulator's plant
  state, ``Firmware.plant_state``: a diagnostic the tuner never reads) from its final rest over the
  ``RESIDUAL_S`` after the profile's end, rad.

``rule_of_thumb`` sets the comparison the issue asks for: Kv = 2 pi f_bw / 4 (f_bw the verified
velocity bandwidth) and no feedforward.
"""

from __future__ import annotations

import dataclasses
import math
import os
from collections.abc import Mapping

import numpy as np

from drive_emulator.contract.plant import load_plant
from drive_emulator.contract.timing import TS_V
from drive_emulator.firmware import Firmware
from tuner_host.position_design import rule_of_thumb_kv
from tuner_host.position_move import DEFAULT_POSITION_WINDOW_RAD

TUNING_PREFIXES = ("velocity_loop.", "filter", "position_loop.", "profile.")
RESIDUAL_S = 0.4  # the record after the profile's end, s
REST_S = 0.1  # the last part of it: the load's final rest, s


def rule_of_thumb(params: Mapping[str, object], velocity_bandwidth_hz: float) -> dict:
    """`params` with Kv = 2 pi f_bw / 4 and no velocity or acceleration feedforward."""
    return {
        **params,
        "position_loop.Kv": rule_of_thumb_kv(velocity_bandwidth_hz),
        "position_loop.kff_v": 0.0,
        "position_loop.kff_a": 0.0,
    }


def move_response(plant_file: str | os.PathLike, params: Mapping[str, object], distance_rad: float) -> dict:
    """The move of `distance_rad` (relative, rad) with the tuning `params` (``report["after_params"]``)
    on the plant of `plant_file`, from rest; velocity noise off (the figures are the loop's).

    Returns
    -------
    dict
        ``following_error_peak_rad``, ``following_error_rms_rad``, ``settling_time_s`` (NaN: not within
        the record), ``overshoot_rad``, ``load_residual_rad``, ``duration_s``, ``Kv``, ``kff_v``,
        ``kff_a``.
    """
    plant = load_plant(plant_file)
    plant = dataclasses.replace(plant, drive=dataclasses.replace(plant.drive, velocity_noise=0.0))
    firmware = Firmware(plant, recorder_capacity=1 << 16)
    firmware.set_parameters({k: v for k, v in params.items() if k.startswith(TUNING_PREFIXES)})
    firmware.enable()
    firmware.run(2000)  # settle at rest
    firmware.set_control_mode("position")
    firmware.run(400)
    before = firmware.recorder.written
    duration = firmware.move_to(distance_rad, relative=True)
    n_profile = math.ceil(duration / TS_V)
    firmware.run(n_profile)
    masses = (firmware.plant_state().size - 1) // 2
    load = []
    for _ in range(round(RESIDUAL_S / TS_V)):
        firmware.run(1)
        load.append(firmware.plant_state()[masses])  # the last mass's angle
    rec = firmware.recorder.snapshot(firmware.recorder.written - before)
    e_p = rec.theta_ref - rec.theta
    during = slice(0, n_profile + 1)
    after = slice(n_profile, None)
    window = float(params.get("position_loop.position_window") or DEFAULT_POSITION_WINDOW_RAD)
    outside = np.flatnonzero(np.abs(e_p[after]) > window)
    settled = 0 if outside.size == 0 else int(outside[-1]) + 1
    settling = settled * TS_V if settled < e_p[after].size else math.nan
    target = rec.theta_ref[-1]
    past = (rec.theta[after] - target) * math.copysign(1.0, distance_rad)
    load = np.asarray(load)
    rest = float(np.mean(load[-round(REST_S / TS_V) :]))
    return {
        "following_error_peak_rad": float(np.max(np.abs(e_p[during]))),
        "following_error_rms_rad": float(np.sqrt(np.mean(e_p[during] ** 2))),
        "settling_time_s": float(settling),
        "overshoot_rad": max(0.0, float(past.max())),
        "load_residual_rad": float(np.max(np.abs(load - rest))),
        "duration_s": float(duration),
        "Kv": float(firmware.params.get("position_loop.Kv")),
        "kff_v": float(firmware.params.get("position_loop.kff_v")),
        "kff_a": float(firmware.params.get("position_loop.kff_a")),
    }


def position_row(stem: str, report: dict, plant_file: str | os.PathLike) -> dict:
    """The bench row of a cascade session's `report` on `stem`: the tuner's figures, and the drive's own
    move with the tuning (``move_response``) and with the rule of thumb."""
    position = report.get("position") or {}
    row: dict = {"plant": stem, "outcome": report.get("outcome", "failed"), "error": report.get("error")}
    params = report.get("after_params")
    if not position or not params:
        return row
    distance = position["move"]["distance_rad"]
    tuned = move_response(plant_file, params, distance)
    rule = move_response(plant_file, rule_of_thumb(params, report["verified"]["bandwidth_hz"]), distance)
    row.update(
        Kv=position["Kv"],
        J_ff=position["J_ff"],
        predicted_peaking_db=position["predicted"]["peaking_db"],
        # the plain measured peak is what the prediction predicts; the certain one is a lower bound (each
        # bin discounted by its period-to-period scatter) that only the session's accept rule reads
        measured_peaking_db=position["measured"]["peaking_db"],
        certain_peaking_db=position["measured"]["certain_peaking_db"],
        position_bandwidth_hz=position["measured"]["bandwidth_hz"],
        distance_rad=distance,
        tuner_following_error_rms_rad=position["move"]["following_error_rms_rad"],
        tuned=tuned,
        rule_of_thumb=rule,
        rms_ratio=rule["following_error_rms_rad"] / tuned["following_error_rms_rad"],
    )
    return row


def position_table(rows: list[dict]) -> list[str]:
    """The position rows as a markdown table (README)."""

    def n(value: float | None, spec: str, scale: float = 1.0) -> str:
        return "-" if value is None or not math.isfinite(value) else format(value * scale, spec)

    lines = [
        "| plant | Kv 1/s | T_pos peak dB (pred / meas, certain) | move rad | e_p peak / RMS mrad | "
        "settling ms | overshoot mrad | load residual mrad | rule-of-thumb RMS mrad | ratio |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        if "tuned" not in r:
            lines.append(
                f"| {r['plant']} | {r['outcome']}: {r.get('error') or 'no position stage'} |||||||||"
            )
            continue
        t, rule = r["tuned"], r["rule_of_thumb"]
        lines.append(
            f"| {r['plant']} | {r['Kv']:.0f} | {r['predicted_peaking_db']:.2f} / "
            f"{r['measured_peaking_db']:.2f}, {r['certain_peaking_db']:.2f} | "
            f"{r['distance_rad']:.2f} | {n(t['following_error_peak_rad'], '.3g', 1e3)} / "
            f"{n(t['following_error_rms_rad'], '.3g', 1e3)} | {n(t['settling_time_s'], '.0f', 1e3)} | "
            f"{n(t['overshoot_rad'], '.3g', 1e3)} | {n(t['load_residual_rad'], '.3g', 1e3)} | "
            f"{n(rule['following_error_rms_rad'], '.3g', 1e3)} | {r['rms_ratio']:.0f} |"
        )
    return lines
