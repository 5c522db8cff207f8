"""What the drive and a host agree on over CAN: object addresses, units, COB-IDs and codes.

The drive (node, firmware) and the tuner import these from here; the EDS (``dbc/servostar-emu.eds``)
is generated from the same values. ``drive-model.md`` and the object dictionary's docstring describe
the objects.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

# --- COB-ID bases (CiA 301 predefined connection set; add the node id) ---
COB_NMT = 0x000
COB_EMCY = 0x080
COB_TPDO1 = 0x180  # statusword + velocity actual value, every 10 ms
COB_RPDO1 = 0x200  # controlword + target velocity, from a host
COB_VELOCITY_STREAM = 0x280  # TPDO2: counter, velocity error, velocity estimate at 4 kHz
COB_CURRENT_STREAM = 0x380  # TPDO3: counter, current command, actual current
COB_TPDO4 = 0x480  # not sent by this drive; another CiA 402 drive's fourth TPDO
COB_SDO_TX = 0x580  # drive -> host
COB_SDO_RX = 0x600  # host -> drive
COB_HEARTBEAT = 0x700

# --- identity and profile ---
DEVICE_TYPE_CIA402_SERVO = 0x00020192
"""0x1000: device profile 402 (low word), type servo drive (0x0002 in the high word)."""
MODE_PROFILE_POSITION = 1
"""0x6060 modes of operation: profile position (pp), the drive's profile generator moves to 0x607A."""
MODE_PROFILE_VELOCITY = 3
"""0x6060: profile velocity (pv), the velocity command 0x60FF; the power-on mode."""
MODE_CYCLIC_SYNC_POSITION = 8
"""0x6060: cyclic synchronous position (csp), a 0x607A target per SYNC, interpolated over 0x1006."""
MODE_CYCLIC_SYNC_VELOCITY = 9
"""0x6060: cyclic synchronous velocity (csv), a 0x60FF target per SYNC, interpolated over 0x1006."""
MODE_NAMES = {
    MODE_PROFILE_POSITION: "profile position",
    MODE_PROFILE_VELOCITY: "profile velocity",
    MODE_CYCLIC_SYNC_POSITION: "cyclic synchronous position",
    MODE_CYCLIC_SYNC_VELOCITY: "cyclic synchronous velocity",
}
"""The modes the drive runs (0x6060 value -> name)."""
POSITION_MODES = (MODE_PROFILE_POSITION, MODE_CYCLIC_SYNC_POSITION)
"""Modes that close the position loop in the firmware (``set_control_mode("position")``)."""
CYCLIC_MODES = (MODE_CYCLIC_SYNC_POSITION, MODE_CYCLIC_SYNC_VELOCITY)
"""Modes whose target takes effect at the next SYNC."""


def supported_drive_modes_bit(mode: int) -> int:
    """The 0x6502 bit of 0x6060 mode `mode` (CiA 402: bit 0 pp, 1 vl, 2 pv, 3 tq, 5 hm, 6 ip, 7 csp,
    8 csv, 9 cst: bit = mode - 1 for the standard modes 1..10)."""
    if not 1 <= mode <= 10:
        raise ValueError(f"mode {mode} has no 0x6502 bit (standard modes are 1..10)")
    return 1 << (mode - 1)


SUPPORTED_DRIVE_MODES = sum(supported_drive_modes_bit(m) for m in MODE_NAMES)
"""0x6502 supported drive modes: pp, pv, csp, csv (0x00000185)."""

STORE_SIGNATURE = int.from_bytes(b"save", "little")
"""Value written to 0x1010 sub1 to store all parameters (the ASCII bytes "save" in bus order)."""
RESTORE_SIGNATURE = int.from_bytes(b"load", "little")
"""Value written to 0x1011 sub1 to restore all default parameters."""


@dataclass(frozen=True)
class ObjectAddress:
    """Where an object lives: index, subindex and the parameter-table row it carries.

    Attributes
    ----------
    index, subindex : int
    parameter : str or None
        Name of the parameter-table row, None for a standard or session object.
    """

    index: int
    subindex: int
    parameter: str | None = None

    @property
    def key(self) -> tuple[int, int]:
        """(index, subindex): how the node's SDO handlers name the object."""
        return (self.index, self.subindex)


# Addresses of the standard and session objects, for the node and the host.
DEVICE_TYPE = ObjectAddress(0x1000, 0)
ERROR_REGISTER = ObjectAddress(0x1001, 0)
MANUFACTURER_DEVICE_NAME = ObjectAddress(0x1008, 0)
MANUFACTURER_HARDWARE_VERSION = ObjectAddress(0x1009, 0)
MANUFACTURER_SOFTWARE_VERSION = ObjectAddress(0x100A, 0)
STORE_PARAMETERS = ObjectAddress(0x1010, 1)
RESTORE_DEFAULT_PARAMETERS = ObjectAddress(0x1011, 1)
CONSUMER_HEARTBEAT_TIME = ObjectAddress(0x1016, 1)
PRODUCER_HEARTBEAT_TIME = ObjectAddress(0x1017, 0)
IDENTITY_VENDOR_ID = ObjectAddress(0x1018, 1)
IDENTITY_PRODUCT_CODE = ObjectAddress(0x1018, 2)
IDENTITY_REVISION = ObjectAddress(0x1018, 3)
IDENTITY_SERIAL = ObjectAddress(0x1018, 4)
ERROR_CODE = ObjectAddress(0x603F, 0)
CONTROLWORD = ObjectAddress(0x6040, 0)
STATUSWORD = ObjectAddress(0x6041, 0)
MODES_OF_OPERATION = ObjectAddress(0x6060, 0)
MODES_OF_OPERATION_DISPLAY = ObjectAddress(0x6061, 0)
POSITION_DEMAND_VALUE = ObjectAddress(0x6062, 0)
POSITION_ACTUAL_VALUE = ObjectAddress(0x6064, 0)
FOLLOWING_ERROR_WINDOW = ObjectAddress(0x6065, 0, "position_loop.following_error_window")
FOLLOWING_ERROR_TIME_OUT = ObjectAddress(0x6066, 0, "position_loop.following_error_time_s")
POSITION_WINDOW = ObjectAddress(0x6067, 0, "position_loop.position_window")
POSITION_WINDOW_TIME = ObjectAddress(0x6068, 0, "position_loop.position_window_time_s")
VELOCITY_ACTUAL_VALUE = ObjectAddress(0x606C, 0)
MAX_TORQUE = ObjectAddress(0x6072, 0, "limits.current")
MOTOR_RATED_CURRENT = ObjectAddress(0x6075, 0)
MOTOR_RATED_TORQUE = ObjectAddress(0x6076, 0)
CURRENT_ACTUAL_VALUE = ObjectAddress(0x6078, 0)
TARGET_POSITION = ObjectAddress(0x607A, 0)
SOFTWARE_POSITION_LIMIT_MIN = ObjectAddress(0x607D, 1, "limits.position_min")
SOFTWARE_POSITION_LIMIT_MAX = ObjectAddress(0x607D, 2, "limits.position_max")
MAX_PROFILE_VELOCITY = ObjectAddress(0x607F, 0, "limits.velocity")
PROFILE_VELOCITY = ObjectAddress(0x6081, 0, "profile.velocity")
PROFILE_ACCELERATION = ObjectAddress(0x6083, 0, "profile.acceleration")
PROFILE_DECELERATION = ObjectAddress(0x6084, 0, "profile.deceleration")
QUICK_STOP_DECELERATION = ObjectAddress(0x6085, 0, "profile.quick_stop_deceleration")
MOTION_PROFILE_TYPE = ObjectAddress(0x6086, 0)
FAULT_REACTION_OPTION_CODE = ObjectAddress(0x605E, 0, "limits.fault_reaction")
POSITION_ENCODER_INCREMENTS = ObjectAddress(0x608F, 1)
POSITION_ENCODER_REVOLUTIONS = ObjectAddress(0x608F, 2)
VELOCITY_FACTOR_NUMERATOR = ObjectAddress(0x6096, 1)
VELOCITY_FACTOR_DIVISOR = ObjectAddress(0x6096, 2)
ACCELERATION_FACTOR_NUMERATOR = ObjectAddress(0x6097, 1)
ACCELERATION_FACTOR_DIVISOR = ObjectAddress(0x6097, 2)
PROFILE_JERK = ObjectAddress(0x60A4, 1, "profile.jerk")
VELOCITY_OFFSET = ObjectAddress(0x60B1, 0)
TORQUE_OFFSET = ObjectAddress(0x60B2, 0)
FOLLOWING_ERROR_ACTUAL_VALUE = ObjectAddress(0x60F4, 0)
TARGET_VELOCITY = ObjectAddress(0x60FF, 0)
SUPPORTED_DRIVE_MODES_OBJECT = ObjectAddress(0x6502, 0)
SESSION_COMMAND = ObjectAddress(0x2100, 1)
SESSION_STATE = ObjectAddress(0x2100, 2)
SESSION_OWNER = ObjectAddress(0x2100, 3)
EXCITATION_COMMAND = ObjectAddress(0x2110, 1)
EXCITATION_RUNNING = ObjectAddress(0x2110, 2)
EXCITATION_END_REASON = ObjectAddress(0x2110, 3)
EXCITATION_START_TICK = ObjectAddress(0x2110, 4)
STREAM_ENABLE = ObjectAddress(0x2120, 1)
STREAM_DECIMATION = ObjectAddress(0x2120, 2)
STREAM_INCLUDE_CURRENT = ObjectAddress(0x2120, 3)
STREAM_FRAMES_SENT = ObjectAddress(0x2120, 4)
STREAM_FRAMES_LOST = ObjectAddress(0x2120, 5)
STREAM_START_TICK = ObjectAddress(0x2120, 6)
STREAM_SEND_WAITS = ObjectAddress(0x2120, 7)
STREAM_SEND_WAIT_MS = ObjectAddress(0x2120, 8)
DRIVE_STATUS_STATE = ObjectAddress(0x2130, 1)
DRIVE_STATUS_FAULTS = ObjectAddress(0x2130, 2)
DRIVE_STATUS_TICK = ObjectAddress(0x2130, 3)
DRIVE_STATUS_LAST_ERROR = ObjectAddress(0x2130, 4)
LOAD_TORQUE = ObjectAddress(0x2140, 1)  # diagnostic load torque, Nm (REAL32 rw)
LOAD_TORQUE_LIMIT = ObjectAddress(0x2140, 2)  # its bound, the motor's peak torque kt * i_max, Nm
LOAD_TORQUE_MASS = ObjectAddress(0x2140, 3)  # the mass it acts on, 0 = motor (the last: the load)

PARAMETER_INDICES = range(0x2000, 0x2100)
"""Where the parameter table's records live (one RECORD per group)."""


# --- the host watchdog (0x1016 sub 1) ---
def consumer_heartbeat_entry(producer_id: int, time_ms: int) -> int:
    """The 0x1016 sub-entry that watches node `producer_id` with timeout `time_ms` (0 = off)."""
    if not 0 <= producer_id <= 0xFF or not 0 <= time_ms <= 0xFFFF:
        raise ValueError("producer id must fit 8 bits and the time 16 bits")
    return (producer_id << 16) | time_ms


def split_consumer_heartbeat_entry(entry: int) -> tuple[int, int]:
    """(producer node id, time in ms) of a 0x1016 sub-entry."""
    return (entry >> 16) & 0xFF, entry & 0xFFFF


# --- the commissioning session (0x2100) ---
SESSION_CLOSED, SESSION_OPEN = 0, 1  # sub 2, state
SESSION_CMD_NONE, SESSION_CMD_OPEN, SESSION_CMD_COMMIT, SESSION_CMD_ABORT = 0, 1, 2, 3  # sub 1

# --- the current setpoint filters: records filter1..filter4 (0x2011..0x2014) ---
N_FILTER_SLOTS = 4

# --- the stream (0x2120) ---
STREAM_DECIMATIONS = (1, 2, 4, 8)
"""Allowed 0x2120 sub 2 values: every d-th velocity tick is streamed."""

# --- drive state (0x2130 sub 1), fault bits (sub 2), excitation end reasons (0x2110 sub 3) ---
STATE_DISABLED, STATE_ENABLED, STATE_FAULT = 0, 1, 2
STATE_FAULT_REACTION = 3  # a fault is latched and the drive brakes on a ramp before it disables
DRIVE_STATE_NAMES = {
    STATE_DISABLED: "disabled",
    STATE_ENABLED: "enabled",
    STATE_FAULT: "fault",
    STATE_FAULT_REACTION: "fault_reaction",
}

FAULT_OVERSPEED = 1
FAULT_CURRENT_CLAMP = 2
FAULT_BAD_STATE = 4
FAULT_HOST_HEARTBEAT = 8
FAULT_FOLLOWING_ERROR = 16  # |position demand - actual| over the window longer than the time-out
FAULT_TRAVEL_WINDOW = 32  # the motor left the travel window armed for a commissioning session
FAULT_NAMES = {
    FAULT_OVERSPEED: "overspeed",
    FAULT_CURRENT_CLAMP: "current_clamp_time",
    FAULT_BAD_STATE: "bad_plant_state",
    FAULT_HOST_HEARTBEAT: "host_heartbeat_lost",
    FAULT_FOLLOWING_ERROR: "following_error",
    FAULT_TRAVEL_WINDOW: "travel_window",
}
"""Latched fault bits, as the bit mask in 0x2130 sub 2 -> name."""
BRAKING_FAULTS = FAULT_HOST_HEARTBEAT | FAULT_FOLLOWING_ERROR | FAULT_TRAVEL_WINDOW
"""Supervision faults: the power stage, the current loop and the feedback still work, so the fault
reaction (0x605E) may brake on a ramp first. The others (overspeed: the velocity loop that would brake is
the suspect; current clamped too long; non-finite plant state) switch the power stage off at once."""
FAULT_REACTION_CHOICES = ("coast", "slow_down_ramp", "quick_stop_ramp")
"""0x605E fault reaction option code (CiA 402) = position here: 0 disable drive, the motor coasts; 1 slow
down on the slow-down ramp (0x6084), 2 on the quick-stop ramp (0x6085), then disable."""

EXC_END_NONE = 0
EXC_END_COMPLETE = 1  # a chirp reached its end
EXC_END_DURATION = 2  # excitation.max_duration_s
EXC_END_LIMIT = 3  # velocity limit exceeded or current command clamped
EXC_END_STOPPED = 4  # stopped by command, disable or fault
EXCITATION_END_NAMES = {
    EXC_END_NONE: "none",
    EXC_END_COMPLETE: "complete",
    EXC_END_DURATION: "max_duration",
    EXC_END_LIMIT: "limit",
    EXC_END_STOPPED: "stopped",
}
"""0x2110 sub 3 code -> why the excitation ended."""

# --- CiA 402 device control: states, statusword patterns (0x6041), controlword bits (0x6040) ---
SWITCH_ON_DISABLED = "SWITCH ON DISABLED"
READY_TO_SWITCH_ON = "READY TO SWITCH ON"
SWITCHED_ON = "SWITCHED ON"
OPERATION_ENABLED = "OPERATION ENABLED"
QUICK_STOP_ACTIVE = "QUICK STOP ACTIVE"
FAULT = "FAULT"
FAULT_REACTION_ACTIVE = "FAULT REACTION ACTIVE"

STATUSWORD_PATTERNS = {
    SWITCH_ON_DISABLED: 0x0040,
    READY_TO_SWITCH_ON: 0x0021,
    SWITCHED_ON: 0x0023,
    OPERATION_ENABLED: 0x0027,
    QUICK_STOP_ACTIVE: 0x0007,
    FAULT: 0x0008,
    FAULT_REACTION_ACTIVE: 0x000F,
}
STATUS_REMOTE = 1 << 9
STATUS_WARNING = 1 << 7
STATUS_TARGET_REACHED = 1 << 10  # pp: in the position window; pv: velocity reached; halt: standstill
STATUS_INTERNAL_LIMIT = 1 << 11  # current clamp, or a target refused by the software limits
STATUS_OPERATION_MODE_12 = 1 << 12  # pp: set-point acknowledge; pv: speed 0; csp/csv: follows command
STATUS_OPERATION_MODE_13 = 1 << 13  # pp/csp: following error
STATUS_SET_POINT_ACKNOWLEDGE = STATUS_OPERATION_MODE_12
STATUS_SPEED_ZERO = STATUS_OPERATION_MODE_12
STATUS_FOLLOWS_COMMAND = STATUS_OPERATION_MODE_12
STATUS_FOLLOWING_ERROR = STATUS_OPERATION_MODE_13
VOLTAGE_ENABLED = 1 << 4

CW_NEW_SET_POINT = 1 << 4  # pp: a rising edge takes 0x607A as the new set-point
CW_CHANGE_SET_IMMEDIATELY = 1 << 5  # pp: 1 = the new set-point replaces the running move at once
CW_RELATIVE = 1 << 6  # pp: 0x607A is relative to the present position demand
CW_FAULT_RESET = 1 << 7
CW_HALT = 1 << 8  # pp/pv: stop with the profile deceleration (pv: 0x6084)
# controlword commands a host sends (CiA 402 device control; the drive decodes them by their bits)
CW_DISABLE_VOLTAGE = 0x00  # to SWITCH ON DISABLED (power stage off)
CW_SHUTDOWN = 0x06  # to READY TO SWITCH ON
CW_SWITCH_ON = 0x07  # to SWITCHED ON
CW_ENABLE_OPERATION = 0x0F  # to OPERATION ENABLED

# --- EMCY codes of the position modes (CiA 402) ---
EMCY_FOLLOWING_ERROR = 0x8611  # following error (the fault following_error)
EMCY_REFERENCE_LIMIT = 0x8612  # reference limit: a target by RPDO outside the software limits, refused

# --- units on the bus: position (0x607A ...), velocity (0x606C, 0x607F, 0x60FF ...), acceleration ---
BUS_ENCODER_COUNTS = 2**20
BUS_VELOCITY_PERIOD_S = 250e-6
VELOCITY_UNIT_RAD_S = 2.0 * math.pi / BUS_ENCODER_COUNTS / BUS_VELOCITY_PERIOD_S
"""One bus velocity unit in rad/s: one increment of 2^20 per 250 us (S300 convention)."""
_INT32_RANGE = (-(2**31), 2**31 - 1)


def velocity_to_bus(rad_s: float) -> int:
    """Velocity in rad/s -> bus velocity units (increments of 2^20/rev per 250 us), rounded.

    Raises
    ------
    ValueError
        If the velocity is not finite or does not fit INTEGER32.
    """
    return _int32_units(rad_s, VELOCITY_UNIT_RAD_S, "velocity", "rad/s")


def _int32_units(value: float, unit: float, quantity: str, si_unit: str) -> int:
    """`value` in whole bus units of size `unit`, rounded; ValueError naming `quantity` if it is not
    finite or does not fit INTEGER32."""
    if not math.isfinite(value):
        raise ValueError(f"{quantity} {value!r} is not finite")
    units = round(value / unit)
    if not _INT32_RANGE[0] <= units <= _INT32_RANGE[1]:
        raise ValueError(f"{quantity} {value:g} {si_unit} does not fit INTEGER32 bus units")
    return int(units)


def velocity_from_bus(units: int) -> float:
    """Bus velocity units -> rad/s."""
    return int(units) * VELOCITY_UNIT_RAD_S


# position: increments of 2^20 per motor revolution (0x6062, 0x6064, 0x607A, 0x607D, 0x60F4, 0x6065, 0x6067)
POSITION_UNIT_RAD = 2.0 * math.pi / BUS_ENCODER_COUNTS
"""One bus position unit (increment) in rad."""
_UINT32_MAX = 2**32 - 1


def position_to_bus(rad: float) -> int:
    """Position in rad -> bus position units (increments of 2^20 per revolution), rounded.

    Raises
    ------
    ValueError
        If the position is not finite or does not fit INTEGER32 (about +-2048 revolutions).
    """
    return _int32_units(rad, POSITION_UNIT_RAD, "position", "rad")


def position_from_bus(units: int) -> float:
    """Bus position units -> rad."""
    return int(units) * POSITION_UNIT_RAD


def acceleration_to_bus(rad_s2: float) -> int:
    """Acceleration (or jerk, per s more) in rad/s^2 -> UNSIGNED32 bus units: one bus velocity unit per
    second (0x6083, 0x6084, 0x6085; 0x60A4 sub 1: one bus velocity unit per s^2), rounded.

    Raises
    ------
    ValueError
        If the value is negative, not finite or does not fit UNSIGNED32.
    """
    if not math.isfinite(rad_s2) or rad_s2 < 0:
        raise ValueError(f"acceleration {rad_s2!r} must be finite and >= 0")
    units = round(rad_s2 / VELOCITY_UNIT_RAD_S)
    if units > _UINT32_MAX:
        raise ValueError(f"acceleration {rad_s2:g} rad/s^2 does not fit UNSIGNED32 bus units")
    return int(units)


def acceleration_from_bus(units: int) -> float:
    """Bus acceleration units (bus velocity units per second) -> rad/s^2 (per s^3 for a jerk)."""
    return int(units) * VELOCITY_UNIT_RAD_S


def jerk_to_bus(rad_s3: float) -> int:
    """Jerk in rad/s^3 -> 0x60A4 sub 1 UNSIGNED32 units (one bus velocity unit per s^2), rounded.

    Raises
    ------
    ValueError
        If the jerk is negative, not finite or does not fit UNSIGNED32.
    """
    try:
        return acceleration_to_bus(rad_s3)
    except ValueError:
        raise ValueError(
            f"jerk {rad_s3!r} rad/s^3 must be finite, >= 0 and fit UNSIGNED32 bus units"
        ) from None


def jerk_from_bus(units: int) -> float:
    """0x60A4 sub 1 bus units (bus velocity units per s^2) -> rad/s^3."""
    return acceleration_from_bus(units)


VELOCITY_FACTOR = (round(1.0 / BUS_VELOCITY_PERIOD_S), 1)
"""0x6096 velocity factor (numerator, divisor): the bus velocity unit in increments per second
(4000 / 1: one increment per 250 us); 0x6097 acceleration factor likewise (increments per s^2)."""
