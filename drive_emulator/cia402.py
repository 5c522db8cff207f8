"""The CiA 402 device control state machine (controlword 0x6040 -> statusword 0x6041).

Only the logic: the node feeds it controlwords and the firmware's fault state, and it says whether the
power stage should be on. States and statusword patterns follow CiA 402 (IEC 61800-7-201):

==========================  =========================  ===========================
state                       statusword (mask 0x006F)   power stage
==========================  =========================  ===========================
SWITCH ON DISABLED          0x0040 (mask 0x004F)       off
READY TO SWITCH ON          0x0021                     off
SWITCHED ON                 0x0023                     off
OPERATION ENABLED           0x0027                     on
QUICK STOP ACTIVE           0x0007                     on (velocity command 0)
FAULT REACTION ACTIVE       0x000F (mask 0x004F)       on (braking on the 0x605E ramp)
FAULT                       0x0008 (mask 0x004F)       off
==========================  =========================  ===========================

Bit 9 (remote) is always set; bit 7 (warning) and bit 11 (internal limit active) are supplied by the
node. Fault reset is the rising edge of controlword bit 7, in FAULT only. A fault the firmware brakes for
(the fault reaction, 0x605E) is FAULT REACTION ACTIVE until the motor stands still and the firmware
switches the power stage off, then FAULT; the controlword changes nothing meanwhile (no disable, no fault
reset: the reaction is the drive's own and runs to its end).

``ModeControl`` runs the modes of operation (0x6060) on the firmware: what a target, a controlword's
operation-mode bits (4 new set-point, 5 change set immediately, 6 relative, 8 halt) and a SYNC do in
each mode, and the statusword's mode bits (10, 11, 12, 13):

====  ======================  ===============================================  ==========================
mode  target                  takes effect                                     statusword bits 10 / 12 / 13
====  ======================  ===============================================  ==========================
1 pp  0x607A (bit 6 relative) rising edge of bit 4: at once if bit 5 or idle,    target reached (position
                              else buffered (one set-point) until the move ends  window) / set-point
                                                                                 acknowledge / following err.
3 pv  0x60FF                  at once (the velocity command)                   velocity reached / speed 0 /
                                                                                 -
8 csp 0x607A                  at the next SYNC: ``cyclic_position(target, T)``  - / follows the command /
                                                                                 following error
9 csv 0x60FF                  at the next SYNC: ``cyclic_velocity(target, T)``  - / follows the command / -
====  ======================  ===============================================  ==========================

Set-point handshake (pp): the drive sets bit 12 when it takes a set-point on bit 4's rising edge and
clears it once bit 4 is 0 again and no set-point waits in the buffer; a set-point the drive cannot take
(the buffer is full, not OPERATION ENABLED) is not acknowledged. A set-point the firmware refuses (outside
the software limits or the travel window) is not acknowledged either: bit 11 is set until the next one is
taken, and the controlword's SDO write is aborted (0x06090031 / 0x06090032), or, written by RPDO, the EMCY
0x8612 (reference limit) is sent. Halt (bit 8) stops a pp move with the profile
deceleration (``firmware.halt``; the move does not resume when bit 8 clears: send a new set-point) and
ramps the pv velocity command to 0 with 0x6084 (0x60FF again when bit 8 clears); bit 10 then says the
motor stands still (|velocity| < 0.5 rad/s, also pv bit 12 "speed 0"). Quick stop
in the position modes decelerates with 0x6085 (``firmware.quick_stop``). T, the interpolation period,
is the SYNC period 0x1006 when it is set, else the time between the last two SYNCs (drive time), else
1 ms.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from .contract import bus
from .contract.bus import (
    CW_FAULT_RESET,
    FAULT,
    FAULT_REACTION_ACTIVE,
    OPERATION_ENABLED,
    QUICK_STOP_ACTIVE,
    READY_TO_SWITCH_ON,
    STATUS_INTERNAL_LIMIT,
    STATUS_REMOTE,
    STATUS_TARGET_REACHED,
    STATUS_WARNING,
    STATUSWORD_PATTERNS,
    SWITCH_ON_DISABLED,
    SWITCHED_ON,
    VOLTAGE_ENABLED,
)
from .contract.timing import TS_V
from .kernel import STANDSTILL_RAD_S
from .params import ParameterRangeError

if TYPE_CHECKING:
    from .firmware import DriveStatus, Firmware


class Cia402StateMachine:
    """Device control: ``controlword(cw)`` applies one command, ``fault()`` forces the fault state."""

    def __init__(self) -> None:
        self.state = SWITCH_ON_DISABLED
        self.controlword = 0
        self.fault_reset_requested = False
        """Set on the rising edge of bit 7 in FAULT; the node clears the drive's faults and resets it."""

    @property
    def powered(self) -> bool:
        """Whether the host's commands keep the power stage on (in FAULT REACTION ACTIVE the firmware
        holds it on by itself until standstill)."""
        return self.state in (OPERATION_ENABLED, QUICK_STOP_ACTIVE)

    def statusword(
        self,
        warning: bool = False,
        internal_limit: bool = False,
        target_reached: bool = False,
        mode_bits: int = 0,
    ) -> int:
        """The statusword of the state, with the flags and the operation-mode bits 12, 13 (`mode_bits`)."""
        word = STATUSWORD_PATTERNS[self.state] | STATUS_REMOTE
        on = (READY_TO_SWITCH_ON, SWITCHED_ON, OPERATION_ENABLED, QUICK_STOP_ACTIVE, FAULT_REACTION_ACTIVE)
        if self.state in on:
            word |= VOLTAGE_ENABLED
        if self.state in (READY_TO_SWITCH_ON, SWITCHED_ON, OPERATION_ENABLED):
            word |= 1 << 5  # the quick-stop bit is 1 while quick stop is NOT active
        if warning:
            word |= STATUS_WARNING
        if internal_limit:
            word |= STATUS_INTERNAL_LIMIT
        if target_reached:
            word |= STATUS_TARGET_REACHED
        return word | (mode_bits & (bus.STATUS_OPERATION_MODE_12 | bus.STATUS_OPERATION_MODE_13))

    def fault(self, reacting: bool = False) -> None:
        """A fault latched: FAULT, or FAULT REACTION ACTIVE while the firmware brakes (`reacting`)."""
        self.state = FAULT_REACTION_ACTIVE if reacting else FAULT

    def controlword_written(self, cw: int) -> None:
        """Apply controlword `cw` (UNSIGNED16)."""
        rising_reset = bool(cw & CW_FAULT_RESET) and not (self.controlword & CW_FAULT_RESET)
        self.controlword = cw & 0xFFFF
        if self.state == FAULT_REACTION_ACTIVE:
            return  # the reaction runs to its end; a fault reset needs a new rising edge in FAULT
        if self.state == FAULT:
            if rising_reset:
                self.fault_reset_requested = True
                self.state = SWITCH_ON_DISABLED
            return
        low = cw & 0x0F
        disable_voltage = not (cw & 0x02)
        quick_stop = (cw & 0x06) == 0x02  # bit 1 set, bit 2 clear
        if disable_voltage:
            self.state = SWITCH_ON_DISABLED
        elif quick_stop:
            self.state = QUICK_STOP_ACTIVE if self.state == OPERATION_ENABLED else SWITCH_ON_DISABLED
        elif (low & 0x07) == 0x06:  # shutdown
            if self.state in (SWITCH_ON_DISABLED, SWITCHED_ON, OPERATION_ENABLED):
                self.state = READY_TO_SWITCH_ON
        elif low == 0x07 and self.state in (READY_TO_SWITCH_ON, OPERATION_ENABLED):  # switch on / disable op.
            self.state = SWITCHED_ON
        elif low == 0x0F and self.state in (READY_TO_SWITCH_ON, SWITCHED_ON, QUICK_STOP_ACTIVE):
            self.state = OPERATION_ENABLED  # enable operation (also straight from READY TO SWITCH ON)


SPEED_ZERO_RAD_S = STANDSTILL_RAD_S
"""pv statusword bit 12 (speed = 0) and the halted pp bit 10: |velocity| below this, rad/s (~5 rpm), the
firmware's standstill that ends a fault reaction."""
VELOCITY_REACHED_SHARE = 0.01
"""pv bit 10 (target reached): |velocity - target| within 1 % of the target (at least 0.01 rad/s)."""
DEFAULT_SYNC_PERIOD_S = 0.001
"""The interpolation period before 0x1006 is set and two SYNCs were seen."""
_CONTROL_MODE = {
    bus.MODE_PROFILE_POSITION: "position",
    bus.MODE_PROFILE_VELOCITY: "velocity",
    bus.MODE_CYCLIC_SYNC_POSITION: "position",
    bus.MODE_CYCLIC_SYNC_VELOCITY: "velocity",
}


class ModeControl:
    """The modes of operation on `firmware` (table in the module docstring), SI units throughout.

    The node converts bus units, holds its lock around every call and sends the EMCYs; this class keeps
    the targets, the set-point handshake and the SYNC timing, and calls the firmware. A method that
    raises has changed nothing.
    """

    def __init__(self, firmware: Firmware) -> None:
        self.firmware = firmware
        self.reset()

    def reset(self) -> None:
        """Power-on values: pv, targets 0, no set-point, no offsets."""
        self.mode = bus.MODE_PROFILE_VELOCITY
        self.target_velocity = 0.0
        self.target_position = 0.0
        self.velocity_offset = 0.0
        self.current_offset = 0.0
        self.acknowledged = False
        self.bit4 = False  # controlword bit 4 (new set-point) as last written
        self.pending: tuple[float, bool] | None = None  # the buffered pp set-point (target, relative)
        self.moving = False  # a pp move was started and has not been reported done yet
        self.halted = False
        self.limit_hit = False  # a target was refused by the limits: statusword bit 11
        self._last_sync_tick: int | None = None
        self._sync_interval_s = 0.0

    # ------------------------------------------------------------------ limits
    def check_position(self, target_rad: float) -> None:
        """Raise ``ParameterRangeError("target_position", ...)`` if `target_rad` is outside the software
        limits (0x607D) or the armed travel window (the firmware's rule)."""
        self.firmware.check_target(target_rad)

    def check_velocity(self, name: str, velocity: float) -> None:
        limit = float(self.firmware.get("limits.velocity"))
        if abs(velocity) > limit:
            raise ParameterRangeError(
                name, f"{name} {velocity:g} rad/s is out of range [-{limit:g}, {limit:g}] rad/s", velocity > 0
            )

    # ------------------------------------------------------------------ mode
    def set_mode(self, mode: int, operation_enabled: bool) -> None:
        """Switch to `mode`; refused (ParameterRangeError, abort 0x06090030) unless it is in 0x6502, and
        by the firmware (CommandError) while it excites. Entering a position mode holds the present
        position (bumpless); entering pv commands 0x60FF; entering csp / csv sets 0x607A / 0x60FF to the
        present position / velocity demand."""
        if mode not in _CONTROL_MODE:
            supported = ", ".join(f"{m} ({name})" for m, name in bus.MODE_NAMES.items())
            raise ParameterRangeError(
                "modes_of_operation", f"mode {mode} is not supported (0x6502: {supported})", None
            )
        if mode == self.mode:
            return
        self.firmware.set_control_mode(_CONTROL_MODE[mode])  # may refuse: then nothing changed
        self.mode = mode
        self.pending, self.moving, self.acknowledged = None, False, False
        self._last_sync_tick = None
        if operation_enabled and mode == bus.MODE_PROFILE_VELOCITY:
            self.firmware.command_velocity(0.0 if self.halted else self.target_velocity)
        self._cyclic_target_from_demand()

    def enabled(self) -> None:
        """The power stage just came on (OPERATION ENABLED): hold the position or command 0x60FF."""
        self.pending, self.moving, self.acknowledged = None, False, False
        self._last_sync_tick = None
        if self.mode in bus.POSITION_MODES:  # hold the present position (the demand follows the encoder)
            self.firmware.set_control_mode("position")
        if self.mode == bus.MODE_PROFILE_VELOCITY:
            self.firmware.command_velocity(0.0 if self.halted else self.target_velocity)
        elif self.mode == bus.MODE_CYCLIC_SYNC_VELOCITY:
            self.firmware.command_velocity(0.0)  # until the first SYNC brings a target
        self._cyclic_target_from_demand()

    def _cyclic_target_from_demand(self) -> None:
        """Entering (or enabling in) a cyclic mode: its target becomes the present demand, so a SYNC
        before the master's first target holds still instead of taking a stale 0x607A / 0x60FF (a pp
        move's relative distance, say)."""
        if self.mode == bus.MODE_CYCLIC_SYNC_POSITION:
            self.target_position = float(self.firmware.status().position_demand)
        elif self.mode == bus.MODE_CYCLIC_SYNC_VELOCITY:
            self.target_velocity = float(self.firmware.status().velocity_demand)

    def quick_stop(self) -> None:
        """QUICK STOP ACTIVE: decelerate (position modes: 0x6085) or command velocity 0."""
        self.pending, self.moving = None, False
        if self.mode in bus.POSITION_MODES:
            self.firmware.quick_stop()
        else:
            self.firmware.command_velocity(0.0)

    # ------------------------------------------------------------------ targets
    def write_target_velocity(self, velocity: float, operation_enabled: bool) -> None:
        self.check_velocity("target_velocity", velocity)
        self.target_velocity = velocity
        if operation_enabled and self.mode == bus.MODE_PROFILE_VELOCITY and not self.halted:
            self.firmware.command_velocity(velocity)

    def write_target_position(self, target_rad: float, relative: bool) -> None:
        """Store 0x607A; an absolute target outside the software limits is refused."""
        if not relative:
            self.check_position(target_rad)
        self.target_position = target_rad

    def set_offsets(self, velocity: float | None = None, current: float | None = None) -> None:
        """0x60B1 (rad/s) and 0x60B2 (as current, A): the firmware's cyclic offsets; None keeps one."""
        new_velocity = self.velocity_offset if velocity is None else velocity
        new_current = self.current_offset if current is None else current
        self.firmware.set_offsets(velocity_rad_s=new_velocity, current_a=new_current)
        self.velocity_offset, self.current_offset = new_velocity, new_current

    # ------------------------------------------------------------------ controlword
    def controlword(self, old: int, new: int, operation_enabled: bool) -> None:
        """The operation-mode bits of controlword `new` (after `old`). A set-point the firmware refuses
        raises its ParameterRangeError after the handshake state was updated (not acknowledged)."""
        halt = bool(new & bus.CW_HALT)
        halt_edge = halt and not self.halted
        self.halted = halt
        if operation_enabled and halt_edge:
            if self.mode == bus.MODE_PROFILE_POSITION:
                self.pending, self.moving = None, False
                self.firmware.halt()
            elif self.mode == bus.MODE_PROFILE_VELOCITY:
                self.firmware.halt()  # the velocity command ramps to 0 with 0x6084
        elif (
            operation_enabled and not halt and (old & bus.CW_HALT) and self.mode == bus.MODE_PROFILE_VELOCITY
        ):
            self.firmware.command_velocity(self.target_velocity)
        if self.mode != bus.MODE_PROFILE_POSITION:
            self.acknowledged = False
            return
        self.bit4 = bool(new & bus.CW_NEW_SET_POINT)
        rising = self.bit4 and not (old & bus.CW_NEW_SET_POINT)
        if not self.bit4:
            self.acknowledged = self.pending is not None  # cleared once the buffer is free
        if not rising or not operation_enabled or halt:
            return
        relative = bool(new & bus.CW_RELATIVE)
        immediately = bool(new & bus.CW_CHANGE_SET_IMMEDIATELY)
        if self.moving and not immediately and not self._profile_done():
            if self.pending is not None:
                return  # the one buffer is full: not acknowledged
            if not relative:
                self.check_position(self.target_position)
            self.pending = (self.target_position, relative)
            self.acknowledged = True
            return
        self._start_move(self.target_position, relative)
        self.acknowledged = True

    def _start_move(self, target: float, relative: bool) -> None:
        try:
            self.firmware.move_to(target, relative=relative)
        except ParameterRangeError:
            self.limit_hit = True
            raise
        self.limit_hit = False
        self.moving = True

    def _profile_done(self) -> bool:
        return self.firmware.status().profile_done

    # ------------------------------------------------------------------ SYNC and service
    def sync(self, period_s: float, operation_enabled: bool) -> None:
        """A SYNC (after its RPDO data were applied): the cyclic modes hand this SYNC's target to the
        firmware, interpolated over `period_s` (0: the measured SYNC interval)."""
        tick = self.firmware.tick
        if self._last_sync_tick is not None and tick > self._last_sync_tick:
            self._sync_interval_s = (tick - self._last_sync_tick) * TS_V
        self._last_sync_tick = tick
        if not operation_enabled or self.mode not in bus.CYCLIC_MODES:
            return
        period = period_s if period_s > 0 else (self._sync_interval_s or DEFAULT_SYNC_PERIOD_S)
        if self.mode == bus.MODE_CYCLIC_SYNC_POSITION:
            try:
                self.firmware.cyclic_position(self.target_position, period)
            except ParameterRangeError:
                self.limit_hit = True
                raise
            self.limit_hit = False
        else:
            self.firmware.cyclic_velocity(self.target_velocity, period)

    def service(self, operation_enabled: bool) -> None:
        """Between chunks: start the buffered pp set-point once the running move has ended."""
        if self.mode != bus.MODE_PROFILE_POSITION or not self.moving or not self._profile_done():
            return
        pending, self.pending, self.moving = self.pending, None, False
        self.acknowledged = self.acknowledged and self.bit4  # the buffer is free again
        if pending is not None and operation_enabled:
            self._start_move(*pending)

    # ------------------------------------------------------------------ statusword
    def status_bits(self, status: DriveStatus, operation_enabled: bool) -> tuple[bool, bool, int]:
        """(target reached, internal limit, bits 12-13) for the statusword in the present mode."""
        limit = status.clamp_ticks > 0 or self.limit_hit
        bits = 0
        reached = False
        following = self._following_error(status)
        standstill = abs(status.velocity) < SPEED_ZERO_RAD_S
        if self.mode == bus.MODE_PROFILE_POSITION:
            if self.acknowledged:
                bits |= bus.STATUS_SET_POINT_ACKNOWLEDGE
            if following:
                bits |= bus.STATUS_FOLLOWING_ERROR
            # halted: the motor stands still; else the move ended in the position window
            reached = standstill if self.halted else (self.pending is None and status.in_position_window)
        elif self.mode == bus.MODE_PROFILE_VELOCITY:
            target = 0.0 if self.halted else self.target_velocity
            reached = abs(status.velocity - target) < VELOCITY_REACHED_SHARE * max(1.0, abs(target))
            if standstill:
                bits |= bus.STATUS_SPEED_ZERO
        else:
            if operation_enabled:
                bits |= bus.STATUS_FOLLOWS_COMMAND
            if self.mode == bus.MODE_CYCLIC_SYNC_POSITION and following:
                bits |= bus.STATUS_FOLLOWING_ERROR
        return reached, limit, bits

    def _following_error(self, status: DriveStatus) -> bool:
        """|following error| above the window (0x6065, 0 = off), or the following-error fault latched."""
        if status.fault_bits & bus.FAULT_FOLLOWING_ERROR:
            return True
        window = float(self.firmware.get("position_loop.following_error_window"))
        return window > 0 and abs(status.following_error) > window
