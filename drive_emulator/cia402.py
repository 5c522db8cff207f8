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
FAULT                       0x0008 (mask 0x004F)       off
==========================  =========================  ===========================

Bit 9 (remote) is always set; bit 7 (warning) and bit 11 (internal limit active) are supplied by the
node. Fault reset is the rising edge of controlword bit 7.
"""

from __future__ import annotations

from .contract.bus import (
    CW_FAULT_RESET,
    FAULT,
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


class Cia402StateMachine:
    """Device control: ``controlword(cw)`` applies one command, ``fault()`` forces the fault state."""

    def __init__(self) -> None:
        self.state = SWITCH_ON_DISABLED
        self.controlword = 0
        self.fault_reset_requested = False
        """Set on the rising edge of bit 7 in FAULT; the node clears the drive's faults and resets it."""

    @property
    def powered(self) -> bool:
        """Whether the power stage should be on."""
        return self.state in (OPERATION_ENABLED, QUICK_STOP_ACTIVE)

    def statusword(
        self, warning: bool = False, internal_limit: bool = False, target_reached: bool = False
    ) -> int:
        word = STATUSWORD_PATTERNS[self.state] | STATUS_REMOTE
        if self.state in (READY_TO_SWITCH_ON, SWITCHED_ON, OPERATION_ENABLED, QUICK_STOP_ACTIVE):
            word |= VOLTAGE_ENABLED
        if self.state in (READY_TO_SWITCH_ON, SWITCHED_ON, OPERATION_ENABLED):
            word |= 1 << 5  # the quick-stop bit is 1 while quick stop is NOT active
        if warning:
            word |= STATUS_WARNING
        if internal_limit:
            word |= STATUS_INTERNAL_LIMIT
        if target_reached:
            word |= STATUS_TARGET_REACHED
        return word

    def fault(self) -> None:
        self.state = FAULT

    def controlword_written(self, cw: int) -> None:
        """Apply controlword `cw` (UNSIGNED16)."""
        rising_reset = bool(cw & CW_FAULT_RESET) and not (self.controlword & CW_FAULT_RESET)
        self.controlword = cw & 0xFFFF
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
