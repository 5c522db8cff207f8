"""The drive's CAN object dictionary (CiA 301 / CiA 402 subset), generated from the parameter table.

The dictionary is a ``canopen.objectdictionary.ObjectDictionary``; the CAN node (server) and the host
(client, ``canopen.RemoteNode``) both use it, the host through the EDS file (CiA 306) that ``main``
writes to the package (``contract/data/servostar-emu.eds``) and to its published copy ``dbc/``.

Index layout
------------
Standard objects (CiA 301 communication profile, CiA 402 drive profile)::

    0x1000       device type            UNSIGNED32 ro  0x00020192 (CiA 402, servo drive)
    0x1001       error register         UNSIGNED8  ro
    0x1008       device name            VISIBLE_STRING const (longer than 4 bytes: segmented upload)
    0x1009       hardware version       VISIBLE_STRING const
    0x100A       software version       VISIBLE_STRING const
    0x1010 sub1  store parameters       UNSIGNED32 rw  write "save" to store all
    0x1011 sub1  restore defaults       UNSIGNED32 rw  write "load" to restore all
    0x1016 sub1  consumer heartbeat     UNSIGNED32 rw  bits 16-23 producer node id, bits 0-15 time in ms
    0x1017       producer heartbeat     UNSIGNED16 rw  ms, default 100
    0x1018 sub1-4 identity              UNSIGNED32 ro  vendor id, product code, revision, serial number
    0x1005, 0x1006, 0x1400-0x1403, 0x1600-0x1603, 0x1800-0x1803, 0x1A00-0x1A03: SYNC and PDOs (``pdo``)
    0x603F       error code             UNSIGNED16 ro
    0x6040       controlword            UNSIGNED16 rw
    0x6041       statusword             UNSIGNED16 ro
    0x605E       fault reaction option  INTEGER16  rw  limits.fault_reaction: 0 coast, 1 slow-down ramp
                                                           (0x6084), 2 quick-stop ramp (0x6085, default)
    0x6060       modes of operation     INTEGER8   rw  1 pp, 3 pv (default), 8 csp, 9 csv; else 0x06090030
    0x6061       modes display          INTEGER8   ro  the active mode
    0x6062       position demand        INTEGER32  ro  inc      the position loop's set-point
    0x6064       position actual        INTEGER32  ro  inc      the encoder position
    0x6065       following error window UNSIGNED32 rw  inc      position_loop.following_error_window (0 off)
    0x6066       following error time   UNSIGNED16 rw  ms       position_loop.following_error_time_s
    0x6067       position window        UNSIGNED32 rw  inc      position_loop.position_window
    0x6068       position window time   UNSIGNED16 rw  ms       position_loop.position_window_time_s
    0x606C       velocity actual value  INTEGER32  ro  vel
    0x6072       max torque             UNSIGNED16 rw  0.1 %    of the rated torque: limits.current
    0x6075       motor rated current    UNSIGNED32 ro  mA       plant [motor] i_rated (default i_max / 2)
    0x6076       motor rated torque     UNSIGNED32 ro  mNm      kt * i_rated
    0x6078       current actual value   INTEGER16  ro  0.1 %    of the rated current (0x6075)
    0x607A       target position        INTEGER32  rw  inc      pp set-point / csp target per SYNC
    0x607D sub1-2 software limits       INTEGER32  rw  inc      limits.position_min, limits.position_max
    0x607F       max profile velocity   UNSIGNED32 rw  vel      limits.velocity
    0x6081       profile velocity       UNSIGNED32 rw  vel      profile.velocity
    0x6083       profile acceleration   UNSIGNED32 rw  acc      profile.acceleration
    0x6084       profile deceleration   UNSIGNED32 rw  acc      profile.deceleration (also halt)
    0x6085       quick stop deceleration UNSIGNED32 rw acc      profile.quick_stop_deceleration
    0x6086       motion profile type    INTEGER16  rw  0 trapezoid, 3 jerk-limited (profile.jerk = 0x60A4)
    0x608F sub1-2 encoder resolution    UNSIGNED32 ro  2^20 increments per 1 motor revolution
    0x6096 sub1-2 velocity factor       UNSIGNED32 ro  4000 / 1: inc/s = vel x 4000
    0x6097 sub1-2 acceleration factor   UNSIGNED32 ro  4000 / 1: inc/s^2 = acc x 4000
    0x60A4 sub1  profile jerk           UNSIGNED32 rw  vel/s^2  the jerk when 0x6086 = 3
    0x60B1       velocity offset        INTEGER32  rw  vel      added in csp / csv
    0x60B2       torque offset          INTEGER16  rw  0.1 %    of the rated torque, added in csp / csv
    0x60F4       following error actual INTEGER32  ro  inc      position demand - actual
    0x60FF       target velocity        INTEGER32  rw  vel      pv command / csv target per SYNC
    0x6502       supported drive modes  UNSIGNED32 ro  0x185: bit 0 pp, 2 pv, 7 csp, 8 csv

Units (CiA 402 factor group: 0x608F, 0x6096, 0x6097): inc = one encoder increment at 2^20 per motor
revolution (2 pi / 2^20 rad), whatever the plant's encoder resolution; vel = one increment per 250 us
(S300 convention: 2 pi / 2^20 / 250e-6 rad/s, about 0.024 rad/s, = 4000 inc/s); acc = one vel per
second (about 0.024 rad/s^2); ms and mA as named. 0x60A9 (SI unit velocity) is not given: the bus unit
is not an SI unit times a power of ten. Every 0x60xx object but 0x605E, 0x6075, 0x6076, 0x608F, 0x6096,
0x6097 and 0x6502 is PDO-mappable.

Manufacturer objects generated from the parameter table: one RECORD per parameter group (the part of
the name before the first dot, see ``GROUP_INDEX``), sub0 = highest subindex (UNSIGNED8 const), the
fields from sub1 in table order, named by the part after the dot::

    0x2000 velocity_loop   0x2011..0x2014 filter1..filter4   0x2020 excitation   0x2030 limits
    0x2040 motor           0x2041 encoder                    0x2042 drive        0x2043 current_loop

float rows are REAL32, int rows INTEGER32, choice rows UNSIGNED8 (the position in ``choices``).
A group missing from ``GROUP_INDEX`` is an error at build time, so new groups are placed deliberately.
Appending a row to a group appends a subindex; inserting one in the middle moves the later subindices.

Manufacturer session and stream objects (defined by the CAN node)::

    0x2100 session             1 command UNSIGNED8 wo (0 none, 1 open, 2 commit, 3 abort), 2 state ro,
                               3 owner UNSIGNED8 ro (the 0x1016 producer that opened it; 0 = closed)
    0x2110 excitation_control  1 command UNSIGNED8 wo (0 stop, 1 start), 2 running ro, 3 end reason ro,
                               4 start tick UNSIGNED32 ro (the tick of the excitation's first sample)
    0x2120 stream              1 enable rw (0, 1), 2 decimation rw (1, 2, 4, 8), 3 include current rw,
                               4 frames sent UNSIGNED32 ro, 5 frames lost UNSIGNED32 ro (given up: the
                               bus took no frame for about 1 s), 6 start tick UNSIGNED32 ro (the tick of
                               the first sample since last enabled), 7 send waits UNSIGNED32 ro (frames
                               that waited for a full transmit queue), 8 send wait time UNSIGNED32 ro, ms
    0x2130 drive_status        1 state UNSIGNED8 ro, 2 faults UNSIGNED32 ro, 3 tick UNSIGNED32 ro,
                               4 last error VISIBLE_STRING ro (why the last refused write was refused)
    0x2140 load_torque         1 torque REAL32 rw, Nm: a diagnostic external torque at the load (the last
                               mass; the motor of a rigid plant), in the plant integration at every
                               current step; |torque| <= sub 2, else abort 0x06090031 / 0x06090032;
                               cleared to 0 by disable, fault or the host watchdog; 2 limit REAL32 ro,
                               Nm (the motor's peak torque kt * i_max); 3 mass UNSIGNED8 ro (0 = motor)
    0x2150 pdo_statistics      SYNC and RPDO counters of the PDO service (``pdo``)
"""

from __future__ import annotations

import argparse
import configparser
import io
import math
import re
import struct
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path

import canopen
from canopen.objectdictionary import ObjectDictionary, ODArray, ODRecord, ODVariable
from canopen.objectdictionary import datatypes as dt

from .contract.bus import (
    BUS_ENCODER_COUNTS,
    DEVICE_TYPE_CIA402_SERVO,
    MODE_CYCLIC_SYNC_POSITION,
    MODE_CYCLIC_SYNC_VELOCITY,
    MODE_PROFILE_POSITION,
    MODE_PROFILE_VELOCITY,
    STREAM_DECIMATIONS,
    SUPPORTED_DRIVE_MODES,
    VELOCITY_FACTOR,
    ObjectAddress,
    acceleration_to_bus,
    position_to_bus,
    velocity_to_bus,
)
from .contract.plant import Plant, load_plant
from .contract.resources import EDS_FILE, EDS_NAME, plant_file
from .params import ParameterRangeError, ParameterSpec, ParameterTypeError, parameter_table
from .pdo import pdo_objects

GROUP_INDEX: dict[str, int] = {
    "velocity_loop": 0x2000,
    "position_loop": 0x2001,
    "profile": 0x2002,
    "filter1": 0x2011,
    "filter2": 0x2012,
    "filter3": 0x2013,
    "filter4": 0x2014,
    "excitation": 0x2020,
    "limits": 0x2030,
    "motor": 0x2040,
    "encoder": 0x2041,
    "drive": 0x2042,
    "current_loop": 0x2043,
}
"""Object index of each parameter group's RECORD."""

DEVICE_NAME = "ServoStar-emu virtual servo drive (velocity loop tuning)"
HARDWARE_VERSION = "virtual"
SOFTWARE_VERSION = "0.1.0"
VENDOR_NAME = "servo-commissioning"
PRODUCT_NAME = "ServoStar-emu"
VENDOR_ID = 0x00000000  # no CiA-assigned vendor id: an emulator must not pose as a real vendor
PRODUCT_CODE = 0x00000300
REVISION_NUMBER = 0x00010000  # major revision 1 (high word), minor 0 (low word)
SERIAL_NUMBER = 0x00000001
BAUD_RATES = (125_000, 250_000, 500_000, 1_000_000)
"""Bit rates the drive supports, bit/s (DeviceInfo BaudRate_*)."""
N_RX_PDO = 4
N_TX_PDO = 4
HEARTBEAT_PRODUCER_MS = 100
_INT32_RANGE = (-(2**31), 2**31 - 1)
_REAL32_MAX = struct.unpack("<f", b"\xff\xff\x7f\x7f")[0]
_SUB0_NAME = "Highest sub-index supported"


@dataclass(frozen=True)
class _Entry:
    """One standard or session variable, as data."""

    name: str
    data_type: int
    access: str
    default: int | float | str | None = 0
    description: str = ""
    unit: str = ""
    minimum: int | float | None = None
    maximum: int | float | None = None
    values: Mapping[int, str] = field(default_factory=dict)
    pdo: bool = False


@dataclass(frozen=True)
class _Compound:
    """A RECORD or ARRAY of standard or session variables; sub0 is added when built."""

    name: str
    entries: tuple[_Entry, ...]
    array: bool = False


def _u8_flag(name: str, access: str, description: str) -> _Entry:
    return _Entry(
        name, dt.UNSIGNED8, access, 0, description, minimum=0, maximum=1, values={0: "no", 1: "yes"}
    )


def _standard_objects(table: Iterable[ParameterSpec], plant: Plant) -> dict[int, _Entry | _Compound]:
    """The standard and session objects (the CiA 402 ones from ``_cia402_objects``); 0x2140's range
    follows the motor's peak torque."""
    peak_torque_nm = plant.motor.kt * plant.motor.i_max
    u32 = dt.UNSIGNED32
    return {
        0x1000: _Entry("Device type", u32, "ro", DEVICE_TYPE_CIA402_SERVO, "CiA 402 servo drive"),
        0x1001: _Entry("Error register", dt.UNSIGNED8, "ro", 0, "CiA 301 error register bits"),
        0x1008: _Entry("Manufacturer device name", dt.VISIBLE_STRING, "const", DEVICE_NAME),
        0x1009: _Entry("Manufacturer hardware version", dt.VISIBLE_STRING, "const", HARDWARE_VERSION),
        0x100A: _Entry("Manufacturer software version", dt.VISIBLE_STRING, "const", SOFTWARE_VERSION),
        0x1010: _Compound(
            "Store parameters",
            (_Entry("Save all parameters", u32, "rw", 1, 'write "save" (0x65766173) to store all'),),
            array=True,
        ),
        0x1011: _Compound(
            "Restore default parameters",
            (_Entry("Restore all default parameters", u32, "rw", 1, 'write "load" (0x64616F6C)'),),
            array=True,
        ),
        0x1016: _Compound(
            "Consumer heartbeat time",
            (
                _Entry(
                    "Consumer heartbeat time 1",
                    u32,
                    "rw",
                    0,
                    "bits 16-23 node id of the producer, bits 0-15 time in ms (0 = off)",
                ),
            ),
            array=True,
        ),
        0x1017: _Entry(
            "Producer heartbeat time", dt.UNSIGNED16, "rw", HEARTBEAT_PRODUCER_MS, "0 = off", "ms"
        ),
        0x1018: _Compound(
            "Identity object",
            (
                _Entry("Vendor-ID", u32, "ro", VENDOR_ID),
                _Entry("Product code", u32, "ro", PRODUCT_CODE),
                _Entry("Revision number", u32, "ro", REVISION_NUMBER),
                _Entry("Serial number", u32, "ro", SERIAL_NUMBER),
            ),
        ),
        0x2100: _Compound(
            "session",
            (
                _Entry(
                    "command",
                    dt.UNSIGNED8,
                    "wo",
                    0,
                    "commissioning session: 0=none, 1=open, 2=commit, 3=abort",
                    minimum=0,
                    maximum=3,
                    values={0: "none", 1: "open", 2: "commit", 3: "abort"},
                ),
                _Entry("state", dt.UNSIGNED8, "ro", 0, "commissioning session state: 0=closed, 1=open"),
                _Entry(
                    "owner",
                    dt.UNSIGNED8,
                    "ro",
                    0,
                    "node id of the host that opened the session (the 0x1016 producer), 0 = closed",
                ),
            ),
        ),
        0x2110: _Compound(
            "excitation_control",
            (
                _Entry(
                    "command",
                    dt.UNSIGNED8,
                    "wo",
                    0,
                    "0=stop, 1=start",
                    minimum=0,
                    maximum=1,
                    values={0: "stop", 1: "start"},
                ),
                _u8_flag("running", "ro", "1 while an excitation runs"),
                _Entry(
                    "end_reason",
                    dt.UNSIGNED8,
                    "ro",
                    0,
                    "why the last excitation ended: 0=none, 1=complete, 2=max duration, 3=limit, 4=stopped",
                ),
                _Entry("start_tick", u32, "ro", 0, "velocity tick of the excitation's first sample"),
            ),
        ),
        0x2120: _Compound(
            "stream",
            (
                _u8_flag("enable", "rw", "1 = send the measurement stream"),
                _Entry(
                    "decimation",
                    dt.UNSIGNED8,
                    "rw",
                    1,
                    "velocity ticks per stream sample: 1, 2, 4 or 8",
                    minimum=min(STREAM_DECIMATIONS),
                    maximum=max(STREAM_DECIMATIONS),
                ),
                _u8_flag("include_current", "rw", "1 = the stream carries the current too"),
                _Entry("frames_sent", u32, "ro", 0, "stream, TPDO and heartbeat frames sent"),
                _Entry("frames_lost", u32, "ro", 0, "frames given up: the bus took no frame for about 1 s"),
                _Entry(
                    "start_tick",
                    u32,
                    "ro",
                    0,
                    "velocity tick of the first sample since the stream was last enabled",
                ),
                _Entry("send_waits", u32, "ro", 0, "frames that waited for a full transmit queue"),
                _Entry("send_wait_ms", u32, "ro", 0, "time spent waiting for the transmit queue", "ms"),
            ),
        ),
        0x2130: _Compound(
            "drive_status",
            (
                _Entry("state", dt.UNSIGNED8, "ro", 0, "drive state code"),
                _Entry("faults", u32, "ro", 0, "latched fault bits"),
                _Entry("tick", u32, "ro", 0, "velocity ticks since start (250 us each)"),
                _Entry(
                    "last_error", dt.VISIBLE_STRING, "ro", "none", "why the last refused write was refused"
                ),
            ),
        ),
        0x2140: _Compound(
            "load_torque",
            (
                _Entry(
                    "torque",
                    dt.REAL32,
                    "rw",
                    0.0,
                    "diagnostic external torque at the load (last mass, the motor if rigid), positive in the "
                    "direction of positive velocity, acting at every current step; |torque| <= limit. "
                    "Cleared to 0 when the drive disables, faults or the host watchdog trips",
                    "Nm",
                    -peak_torque_nm,
                    peak_torque_nm,
                ),
                _Entry("limit", dt.REAL32, "ro", peak_torque_nm, "the motor's peak torque kt * i_max", "Nm"),
                _Entry(
                    "mass", dt.UNSIGNED8, "ro", plant.n_masses - 1, "mass the torque acts on (0 = the motor)"
                ),
            ),
        ),
    } | _cia402_objects(table, plant)


def _row_default(table: Iterable[ParameterSpec], name: str) -> float:
    """Default of table row `name` as float, 0 if the table has no such row."""
    spec = next((s for s in table if s.name == name), None)
    return 0.0 if spec is None else float(spec.default)


def _cia402_objects(table: Iterable[ParameterSpec], plant: Plant) -> dict[int, _Entry | _Compound]:
    """The CiA 402 drive-profile objects (0x603F..0x6502); units in the module docstring. The objects
    that carry a parameter-table row take its default, converted to bus units."""
    table = list(table)
    motor = plant.motor
    i8, i16, i32 = dt.INTEGER8, dt.INTEGER16, dt.INTEGER32
    u16, u32 = dt.UNSIGNED16, dt.UNSIGNED32
    vel = "bus velocity units (2 pi / 2^20 / 250 us rad/s)"
    acc = "bus velocity units per second (2 pi / 2^20 / 250 us rad/s^2)"
    pos = "increments (2^20 per motor revolution)"

    def position_row(name: str) -> int:
        return position_to_bus(_row_default(table, name))

    def window_row(name: str) -> int:  # UNSIGNED32 increments; a window wider than UNSIGNED32 is "off"
        return min(position_to_bus(min(_row_default(table, name), 1e4)), 2**32 - 1)

    def ms_row(name: str) -> int:
        return min(round(_row_default(table, name) * 1000.0), 0xFFFF)

    def acc_row(name: str) -> int:
        return acceleration_to_bus(_row_default(table, name))

    modes = {MODE_PROFILE_POSITION: "pp", MODE_PROFILE_VELOCITY: "pv"}
    modes |= {MODE_CYCLIC_SYNC_POSITION: "csp", MODE_CYCLIC_SYNC_VELOCITY: "csv"}
    mode_text = ", ".join(f"{code} = {name}" for code, name in modes.items())
    jerk = _row_default(table, "profile.jerk")
    reaction = next(spec for spec in table if spec.name == "limits.fault_reaction")
    return {
        0x603F: _Entry("Error code", dt.UNSIGNED16, "ro", 0, "last error code (CiA 402)", pdo=True),
        0x6040: _Entry("Controlword", u16, "rw", 0, "CiA 402 controlword", pdo=True),
        0x6041: _Entry("Statusword", u16, "ro", 0, "CiA 402 statusword", pdo=True),
        0x605E: _Entry(
            "Fault reaction option code",
            i16,
            "rw",
            reaction.choices.index(reaction.default),
            "reaction to a supervision fault (travel window, following error, host heartbeat lost): "
            "0 = disable drive (coast), 1 = slow down on 0x6084, 2 = slow down on 0x6085, then disable. "
            "Another value is refused with abort 0x06090030",
            minimum=0,
            maximum=len(reaction.choices) - 1,
            values=dict(enumerate(reaction.choices)),
        ),
        0x6060: _Entry(
            "Modes of operation",
            i8,
            "rw",
            MODE_PROFILE_VELOCITY,
            f"{mode_text} (0x6502); another value is refused with abort 0x06090030",
            values=modes,
            pdo=True,
        ),
        0x6061: _Entry(
            "Modes of operation display",
            i8,
            "ro",
            MODE_PROFILE_VELOCITY,
            "active mode",
            values=modes,
            pdo=True,
        ),
        0x6062: _Entry("Position demand value", i32, "ro", 0, f"position set-point, {pos}", "inc", pdo=True),
        0x6064: _Entry("Position actual value", i32, "ro", 0, f"encoder position, {pos}", "inc", pdo=True),
        0x6065: _Entry(
            "Following error window",
            u32,
            "rw",
            window_row("position_loop.following_error_window"),
            f"|position demand - actual| above it longer than 0x6066 faults (EMCY 0x8611); 0 = off; {pos}",
            "inc",
            pdo=True,
        ),
        0x6066: _Entry(
            "Following error time out",
            u16,
            "rw",
            ms_row("position_loop.following_error_time_s"),
            "how long the following error may exceed 0x6065",
            "ms",
            pdo=True,
        ),
        0x6067: _Entry(
            "Position window",
            u32,
            "rw",
            window_row("position_loop.position_window"),
            f"target reached (statusword bit 10) within it for 0x6068; {pos}",
            "inc",
            pdo=True,
        ),
        0x6068: _Entry(
            "Position window time",
            u16,
            "rw",
            ms_row("position_loop.position_window_time_s"),
            "time in the position window before target reached",
            "ms",
            pdo=True,
        ),
        0x606C: _Entry("Velocity actual value", i32, "ro", 0, vel, "inc/250us", pdo=True),
        0x6072: _Entry(
            "Max torque",
            u16,
            "rw",
            round(1000.0 * _row_default(table, "limits.current") / motor.i_rated),
            "current command clamp (limits.current) as torque, per mille of the rated torque (0x6076)",
            "0.001",
            pdo=True,
        ),
        0x6075: _Entry(
            "Motor rated current", u32, "ro", round(motor.i_rated * 1000.0), "plant [motor] i_rated", "mA"
        ),
        0x6076: _Entry(
            "Motor rated torque", u32, "ro", round(motor.rated_torque * 1000.0), "kt * rated current", "mNm"
        ),
        0x6078: _Entry(
            "Current actual value", i16, "ro", 0, "per mille of the rated current (0x6075)", "0.001", pdo=True
        ),
        0x607A: _Entry(
            "Target position",
            i32,
            "rw",
            0,
            f"pp: set-point taken on controlword bit 4; csp: the target of the next SYNC; {pos}. Outside "
            "0x607D: abort 0x06090031 / 0x06090032, by RPDO EMCY 0x8612",
            "inc",
            pdo=True,
        ),
        0x607D: _Compound(
            "Software position limit",
            (
                _Entry(
                    "Min position limit",
                    i32,
                    "rw",
                    position_row("limits.position_min"),
                    f"lowest target (limits.position_min), {pos}",
                    "inc",
                    pdo=True,
                ),
                _Entry(
                    "Max position limit",
                    i32,
                    "rw",
                    position_row("limits.position_max"),
                    f"highest target (limits.position_max), {pos}",
                    "inc",
                    pdo=True,
                ),
            ),
            array=True,
        ),
        0x607F: _Entry(
            "Max profile velocity",
            u32,
            "rw",
            velocity_to_bus(_row_default(table, "limits.velocity")),
            f"largest velocity command, {vel}",
            "inc/250us",
            pdo=True,
        ),
        0x6081: _Entry(
            "Profile velocity",
            u32,
            "rw",
            velocity_to_bus(_row_default(table, "profile.velocity")),
            f"pp cruise velocity (profile.velocity), {vel}",
            "inc/250us",
            pdo=True,
        ),
        0x6083: _Entry(
            "Profile acceleration",
            u32,
            "rw",
            acc_row("profile.acceleration"),
            f"pp acceleration (profile.acceleration), {acc}",
            "inc/250us/s",
            pdo=True,
        ),
        0x6084: _Entry(
            "Profile deceleration",
            u32,
            "rw",
            acc_row("profile.deceleration"),
            f"pp deceleration and halt (profile.deceleration), {acc}",
            "inc/250us/s",
            pdo=True,
        ),
        0x6085: _Entry(
            "Quick stop deceleration",
            u32,
            "rw",
            acc_row("profile.quick_stop_deceleration"),
            f"quick stop in the position modes (profile.quick_stop_deceleration), {acc}",
            "inc/250us/s",
            pdo=True,
        ),
        0x6086: _Entry(
            "Motion profile type",
            i16,
            "rw",
            3 if jerk > 0 else 0,
            "0 = trapezoid (profile.jerk 0), 3 = jerk-limited with the jerk of 0x60A4 sub 1 (0: trapezoid)",
            values={0: "linear ramp (trapezoidal profile)", 3: "jerk-limited ramp"},
            pdo=True,
        ),
        0x608F: _Compound(
            "Position encoder resolution",
            (
                _Entry("Encoder increments", u32, "ro", BUS_ENCODER_COUNTS, "position units per revolutions"),
                _Entry("Motor revolutions", u32, "ro", 1, "a position unit is 1/2^20 motor revolution"),
            ),
            array=True,
        ),
        0x6096: _Compound(
            "Velocity factor",
            (
                _Entry("Numerator", u32, "ro", VELOCITY_FACTOR[0], "increments per s = velocity x 4000 / 1"),
                _Entry(
                    "Divisor", u32, "ro", VELOCITY_FACTOR[1], "the velocity unit is 1 increment per 250 us"
                ),
            ),
            array=True,
        ),
        0x6097: _Compound(
            "Acceleration factor",
            (
                _Entry(
                    "Numerator", u32, "ro", VELOCITY_FACTOR[0], "increments per s^2 = acceleration x 4000 / 1"
                ),
                _Entry("Divisor", u32, "ro", VELOCITY_FACTOR[1], "1 velocity unit per second"),
            ),
            array=True,
        ),
        0x60A4: _Compound(
            "Profile jerk",
            (
                _Entry(
                    "Profile jerk 1",
                    u32,
                    "rw",
                    acceleration_to_bus(jerk),
                    "jerk of the jerk-limited profile (0x6086 = 3), bus velocity units per s^2",
                    "inc/250us/s^2",
                    pdo=True,
                ),
            ),
            array=True,
        ),
        0x60B1: _Entry(
            "Velocity offset",
            i32,
            "rw",
            0,
            f"added to the velocity command in csp / csv, {vel}",
            "inc/250us",
            pdo=True,
        ),
        0x60B2: _Entry(
            "Torque offset",
            i16,
            "rw",
            0,
            "added to the current command in csp / csv, per mille of the rated torque (0x6076)",
            "0.001",
            pdo=True,
        ),
        0x60F4: _Entry(
            "Following error actual value", i32, "ro", 0, f"position demand - actual, {pos}", "inc", pdo=True
        ),
        0x60FF: _Entry(
            "Target velocity",
            i32,
            "rw",
            0,
            f"pv: the velocity command; csv: the target of the next SYNC; {vel}",
            "inc/250us",
            pdo=True,
        ),
        0x6502: _Entry(
            "Supported drive modes",
            u32,
            "ro",
            SUPPORTED_DRIVE_MODES,
            "bit 0 pp, bit 2 pv, bit 7 csp, bit 8 csv",
        ),
    }


def _split_name(name: str) -> tuple[str, str]:
    group, _, field_name = name.partition(".")
    if not field_name:
        raise ValueError(f"parameter '{name}' has no group part (group.field)")
    return group, field_name


def parameter_addresses(table: Iterable[ParameterSpec]) -> dict[str, ObjectAddress]:
    """Assign each table row its (index, subindex): the group's RECORD, fields from sub1 in table order.

    Raises
    ------
    ValueError
        For a group without an index in ``GROUP_INDEX``, a duplicate name or more than 254 fields.
    """
    addresses: dict[str, ObjectAddress] = {}
    next_subindex: dict[str, int] = {}
    for spec in table:
        group, _ = _split_name(spec.name)
        if group not in GROUP_INDEX:
            raise ValueError(
                f"parameter group '{group}' ({spec.name}) has no object index: add it to GROUP_INDEX"
            )
        if spec.name in addresses:
            raise ValueError(f"parameter '{spec.name}' appears twice in the table")
        subindex = next_subindex.get(group, 1)
        if subindex > 0xFE:
            raise ValueError(f"parameter group '{group}' has more than 254 fields")
        next_subindex[group] = subindex + 1
        addresses[spec.name] = ObjectAddress(GROUP_INDEX[group], subindex, spec.name)
    return addresses


def parameter_data_type(spec: ParameterSpec) -> int:
    """CANopen data type of a table row: REAL32 for float, INTEGER32 for int, UNSIGNED8 for a choice."""
    if spec.kind is str:
        return dt.UNSIGNED8
    if spec.kind is int:
        return dt.INTEGER32
    if spec.kind is float:
        return dt.REAL32
    raise TypeError(f"parameter '{spec.name}' has unsupported kind {spec.kind!r}")


def encode_value(spec: ParameterSpec, value: object) -> int | float:
    """Table value -> OD raw value (before packing): choice -> its position, float, int.

    A float stays a Python float; canopen packs it into REAL32 on the bus. No range check: the node
    applies the table's exact rule (``ParameterSpec.coerce``) itself.

    Raises
    ------
    ParameterTypeError, ParameterRangeError
        If the value has the wrong type, is not one of the choices, or does not fit the data type.
    """
    if spec.kind is str:
        if not isinstance(value, str):
            raise ParameterTypeError(spec.name, f"parameter '{spec.name}' must be {spec.range_text()}")
        if value not in spec.choices:
            raise ParameterRangeError(spec.name, f"'{value}' is not {spec.range_text()}", None)
        return spec.choices.index(value)
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ParameterTypeError(spec.name, f"parameter '{spec.name}' must be a number")
    if spec.kind is int:
        if not float(value).is_integer():
            raise ParameterTypeError(spec.name, f"parameter '{spec.name}' must be an integer")
        number = int(value)
        if not _INT32_RANGE[0] <= number <= _INT32_RANGE[1]:
            raise ParameterRangeError(spec.name, f"{number} does not fit INTEGER32", number > 0)
        return number
    number_f = float(value)
    if not math.isfinite(number_f) or abs(number_f) > _REAL32_MAX:
        raise ParameterRangeError(spec.name, f"{number_f!r} does not fit REAL32", None)
    return number_f


def shortest_real32(value: float) -> float:
    """The shortest decimal that packs to the same REAL32 as `value`, or `value` if not a REAL32."""
    (single,) = struct.unpack("<f", struct.pack("<f", value))
    if single != value or not math.isfinite(value):
        return value  # more precise than REAL32 (not off the bus): keep it exactly
    for digits in range(1, 10):  # 9 significant digits always identify a REAL32
        candidate = float(f"{value:.{digits}g}")
        if struct.pack("<f", candidate) == struct.pack("<f", value):
            return candidate
    return value


def decode_value(spec: ParameterSpec, raw: object) -> float | int | str:
    """OD raw value -> table value: choice position -> its name, REAL32 -> float, INTEGER32 -> int.

    A REAL32 off the bus decodes to the shortest decimal with the same REAL32, so a table value with
    up to 7 significant digits (``0.01``) comes back exactly, not as ``0.009999999776``, and the node's
    range check sees the value the host meant.

    Raises
    ------
    ParameterTypeError, ParameterRangeError
        If `raw` has the wrong type or is not a choice position.
    """
    if isinstance(raw, bool) or not isinstance(raw, int | float):
        raise ParameterTypeError(spec.name, f"raw value of '{spec.name}' must be a number (got {raw!r})")
    if spec.kind is str:
        if not float(raw).is_integer() or not 0 <= raw < len(spec.choices):
            raise ParameterRangeError(spec.name, f"{raw!r} is not a choice position of '{spec.name}'", None)
        return spec.choices[int(raw)]
    if spec.kind is int:
        if not float(raw).is_integer():
            raise ParameterTypeError(spec.name, f"raw value of '{spec.name}' must be an integer")
        return int(raw)
    return shortest_real32(float(raw))


def _encoded_range(spec: ParameterSpec) -> tuple[int | float, int | float]:
    """(min, max) of a row in OD raw values; an off value outside the range widens it."""
    if spec.kind is str:
        return 0, len(spec.choices) - 1
    assert spec.minimum is not None and spec.maximum is not None
    low, high = spec.minimum, spec.maximum
    if spec.off_value is not None:
        low, high = min(low, spec.off_value), max(high, spec.off_value)
    cast = int if spec.kind is int else float
    return cast(low), cast(high)


def _variable(index: int, subindex: int, entry: _Entry) -> ODVariable:
    var = ODVariable(entry.name, index, subindex)
    var.data_type = entry.data_type
    var.access_type = entry.access
    var.default = entry.default
    var.value = entry.default
    var.description = entry.description
    var.unit = entry.unit
    var.min, var.max = entry.minimum, entry.maximum
    var.pdo_mappable = entry.pdo
    for value, text in entry.values.items():
        var.add_value_description(value, text)
    if isinstance(entry.default, int) and entry.default < 0:
        var.default_raw = str(entry.default)  # export_od writes "0x-5" for a negative default otherwise
    return var


def _sub0(index: int, highest: int) -> ODVariable:
    return _variable(index, 0, _Entry(_SUB0_NAME, dt.UNSIGNED8, "const", highest))


def _parameter_entry(spec: ParameterSpec) -> _Entry:
    description = spec.description
    values: dict[int, str] = {}
    if spec.kind is str:
        values = dict(enumerate(spec.choices))
        description = f"{description}: " + ", ".join(f"{i}={c}" for i, c in values.items())
    if re.search(r"\s;", description):  # canopen's EDS reader cuts " ;..." as an inline comment
        raise ValueError(f"description of '{spec.name}' contains ' ;' (an EDS comment)")
    low, high = _encoded_range(spec)
    return _Entry(
        _split_name(spec.name)[1],
        parameter_data_type(spec),
        "rw" if spec.writable else "ro",
        encode_value(spec, spec.default),
        description,
        spec.unit,
        low,
        high,
        values,
    )


def build_object_dictionary(plant: Plant, node_id: int = 1) -> ObjectDictionary:
    """The object dictionary of a drive running `plant`'s motor (layout in the module docstring).

    Raises
    ------
    ValueError
        If a parameter group has no index in ``GROUP_INDEX`` or an object index is used twice.
    """
    table = parameter_table(plant)
    od = ObjectDictionary()
    od.node_id = node_id
    info = od.device_information
    info.vendor_name = VENDOR_NAME
    info.vendor_number = VENDOR_ID
    info.product_name = PRODUCT_NAME
    info.product_number = PRODUCT_CODE
    info.revision_number = REVISION_NUMBER
    info.order_code = PRODUCT_NAME
    info.allowed_baudrates = set(BAUD_RATES)
    info.simple_boot_up_master = False
    info.simple_boot_up_slave = True
    info.granularity = 8  # PDO mapping is configurable (CiA 306), in whole bytes (whole objects)
    # not dynamic PDO mapping: CiA 306's "dynamic channels" are CiA 405 network variables
    info.dynamic_channels_supported = False
    info.group_messaging = False
    info.nr_of_RXPDO = N_RX_PDO
    info.nr_of_TXPDO = N_TX_PDO
    info.LSS_supported = False
    od.comments = "Generated by drive_emulator.object_dictionary from the parameter table; do not edit."

    objects: dict[int, ODVariable | ODRecord | ODArray] = {}
    for index, item in _standard_objects(table, plant).items():
        if isinstance(item, _Entry):
            objects[index] = _variable(index, 0, item)
        else:
            compound = (ODArray if item.array else ODRecord)(item.name, index)
            compound.add_member(_sub0(index, len(item.entries)))
            for subindex, entry in enumerate(item.entries, start=1):
                compound.add_member(_variable(index, subindex, entry))
            objects[index] = compound
    for index, pdo_object in pdo_objects(node_id).items():  # 0x1005, 0x1006, 0x1400-0x1A03, 0x2150
        if index in objects:
            raise ValueError(f"index 0x{index:04X} of the PDO service is already used")
        objects[index] = pdo_object

    addresses = parameter_addresses(table)
    records: dict[int, ODRecord] = {}
    for spec in table:
        address = addresses[spec.name]
        if address.index in objects:
            raise ValueError(f"index 0x{address.index:04X} of group '{spec.group}' is already used")
        record = records.setdefault(address.index, ODRecord(spec.group, address.index))
        record.add_member(_variable(address.index, address.subindex, _parameter_entry(spec)))
    for index, record in records.items():
        record.add_member(_sub0(index, max(record.subindices)))
        objects[index] = record

    for index in sorted(objects):
        od.add_object(objects[index])
    return od


def _eds_text(od: ObjectDictionary) -> str:
    buffer = io.StringIO()
    canopen.export_od(od, buffer, "eds")
    return buffer.getvalue()


def write_eds(path: str | Path, plant: Plant) -> None:
    """Write the EDS (CiA 306) of a drive running `plant` to `path`.

    canopen's export writes FileInfo times with the month in place of the minutes (``%I:%m%p``) and
    keeps the first export's date for the whole process, so FileInfo is rewritten here.
    """
    od = build_object_dictionary(plant)
    eds = configparser.RawConfigParser()
    eds.optionxform = str  # type: ignore[assignment,method-assign]  # keep key case, as canopen does
    eds.read_string(_eds_text(od))
    now = datetime.now()
    file_info = {
        "FileName": Path(path).name,
        "FileVersion": "1",
        "FileRevision": "0",
        "EdsVersion": "4.0",
        "Description": f"{PRODUCT_NAME}: virtual CiA 402 servo drive of servo-commissioning",
        "CreationDate": now.strftime("%m-%d-%Y"),
        "CreationTime": now.strftime("%I:%M%p"),
        "CreatedBy": "drive_emulator.object_dictionary",
        "ModificationDate": now.strftime("%m-%d-%Y"),
        "ModificationTime": now.strftime("%I:%M%p"),
        "ModifiedBy": "drive_emulator.object_dictionary",
    }
    eds.remove_section("FileInfo")
    # canopen writes the BaudRate_* keys in set order; sort them so regenerating gives the same file
    device_info = dict(eds.items("DeviceInfo"))
    rates = sorted((k for k in device_info if k.startswith("BaudRate_")), key=lambda k: int(k[9:]))
    eds["DeviceInfo"] = {k: v for k, v in device_info.items() if k not in rates} | {
        k: device_info[k] for k in rates
    }
    sections = {"FileInfo": file_info} | {name: dict(eds.items(name)) for name in eds.sections()}
    out = configparser.RawConfigParser()
    out.optionxform = str  # type: ignore[assignment,method-assign]
    out.read_dict(sections)
    with open(path, "w", encoding="ascii", newline="\n") as file:
        out.write(file, space_around_delimiters=False)


PUBLISHED_EDS = Path(__file__).resolve().parent.parent / "dbc" / EDS_NAME
"""The published copy of the EDS in a clone (``dbc/`` beside the package); an installed package has none."""


def main(argv: list[str] | None = None) -> int:
    """Command line: ``python -m drive_emulator.object_dictionary [--out FILE] [--plant PLANT]``.

    Without ``--out`` (in a clone only: an installed package is not rewritten) it writes the packaged
    EDS and copies the same bytes to ``dbc/`` (one write, so the two cannot differ even in their times).
    """
    parser = argparse.ArgumentParser(description="Write the drive's EDS file (CiA 306).")
    parser.add_argument(
        "--out", help=f"EDS file to write (default: the packaged {EDS_NAME} and its copy in dbc/)"
    )
    parser.add_argument(
        "--plant",
        default="montech-belt",
        help="a packaged plant or a plant file (TOML); default montech-belt",
    )
    args = parser.parse_args(argv)
    if args.out is None and not PUBLISHED_EDS.parent.is_dir():
        parser.error("not in a clone (no dbc/ beside the package): name the file to write with --out")
    out = Path(args.out) if args.out else EDS_FILE
    out.parent.mkdir(parents=True, exist_ok=True)
    write_eds(out, load_plant(plant_file(args.plant)))
    print(f"wrote {out}")
    if args.out is None:
        PUBLISHED_EDS.write_bytes(out.read_bytes())
        print(f"wrote {PUBLISHED_EDS}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
