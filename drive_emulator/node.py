"""The drive's CANopen node: the object dictionary on the bus, NMT, heartbeat, EMCY, CiA 402, streaming.

Built on the ``canopen`` library's ``LocalNode`` (SDO server, NMT slave, heartbeat producer, EMCY
producer) with the object dictionary generated from the parameter table (``object_dictionary``). This
module adds what a servo drive does on top:

- every manufacturer object reads and writes the firmware's parameter table; a refused write answers
  with the CiA 301 abort code of the reason and changes nothing;
- CiA 402 device control and the modes of operation (``cia402``: profile position and velocity, cyclic
  synchronous position and velocity at the SYNC), targets, actual values, the profile objects;
  a target refused by the software limits is an SDO abort, or by RPDO / at a SYNC the EMCY 0x8612;
- EMCY on every latched fault, with the CiA code and the error register; EMCY 0x0000 on fault reset;
- only classical 11-bit data frames are CANopen for the drive (``DriveNetwork``): an extended (29-bit),
  remote, error or FD frame never reaches NMT, SDO, the heartbeat consumer or RPDO1; in NMT STOPPED
  SDO requests are not answered (CiA 301);
- a heartbeat consumer (0x1016) for the commissioning host, on exactly 0x700 + producer with one data
  byte: when its heartbeat stops, the drive stops the stream, and if it is enabled, exciting or in a
  commissioning session, it stops the excitation, restores the session's snapshot and latches the
  fault ``host_heartbeat_lost`` (EMCY 0x8130), which brakes to standstill before it disables (the fault
  reaction, 0x605E: FAULT REACTION ACTIVE, then FAULT); the diagnostic load torque (0x2140) is
  cleared in any state;
- the commissioning session (0x2100): open (only with the watchdog armed, and not while one is open)
  snapshots the tunable parameters and makes the 0x1016 producer its owner (sub 3), who alone the
  watchdog then watches (0x1016 is locked); commit keeps, abort restores;
- the sample stream (0x2120, frames of ``stream``); CiA 301 PDOs and the SYNC consumer (``pdo``: TPDO1
  statusword + velocity actual and RPDO1 controlword + target velocity by default), the stream and
  every valid TPDO together within ``MAX_STREAM_BUS_SHARE`` of the bus;
- the heartbeat producer (0x1017) on the drive's own timer: the firmware thread sends it, no cyclic
  task of the bus;
- a transmit path that never drops a frame because the transmit queue is full: the firmware thread
  waits for the bus (the drive's clock lags; the waits are counted), and gives frames up only when the
  bus stays unusable for ``BUS_UNUSABLE_S``;
- store (0x1010 "save") and restore defaults (0x1011 "load") to a parameter file, written atomically.

In a rack (``emulator.EmulatorRack``) the firmware thread itself receives and handles the frames between
chunks and calls ``service()``; a node on a network with python-can's notifier thread (tests) handles them
there, and they reach the firmware through its lock, that is between two velocity ticks.
"""

from __future__ import annotations

import contextlib
import functools
import json
import logging
import math
import os
import struct
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import can
import canopen
import numpy as np
from canopen.network import MessageListener
from canopen.nmt import NmtSlave
from canopen.sdo import SdoAbortedError, SdoServer
from canopen.sdo.constants import ABORT_APPLICATION_DEVICE_STATE as ABORT_WRONG_STATE
from canopen.sdo.constants import (
    ABORT_GENERAL_ERROR,
    ABORT_INVALID_COMMAND_SPECIFIER,
    ABORT_INVALID_VALUE,
    ABORT_STORE_APPLICATION,
    ABORT_VALUE_TOO_HIGH,
    ABORT_VALUE_TOO_LOW,
    ABORT_WRITE_READONLY,
)
from canopen.sdo.constants import ABORT_PARAMETER_INCOMPATIBLE as ABORT_PDO_INCOMPATIBLE

from . import cia402
from .contract import bus
from .contract.bus import (
    acceleration_from_bus,
    acceleration_to_bus,
    position_from_bus,
    position_to_bus,
    velocity_from_bus,
    velocity_to_bus,
)
from .contract.stream import frame_bits_worst_case, pack_current_frames, pack_velocity_frames, stream_bus_load
from .firmware import CommandError, DriveStatus, Firmware
from .object_dictionary import (
    build_object_dictionary,
    decode_value,
    encode_value,
    parameter_addresses,
    shortest_real32,
)
from .pacing import BoundaryAction
from .params import (
    DeviceStateError,
    ParameterError,
    ParameterRangeError,
    ReadOnlyParameterError,
)
from .pdo import PdoAbort, PdoService, default_configuration

logger = logging.getLogger(__name__)

TX_QUEUE_S = 0.005  # bus time the transmit queue holds before the sender waits
SEND_TIMEOUT_S = 0.001  # one attempt to hand a frame to the CAN interface
SEND_RETRY_S = 0.0005  # pause before the next attempt when the transmit queue is full (ENOBUFS)
BUS_UNUSABLE_S = 1.0  # a bus that takes no frame for this long is unusable: frames are given up
NOTIFIER_CYCLE_S = 0.1  # the receive thread notices a stop within this time
MAX_STREAM_BUS_SHARE = 0.60
"""The bus share the drive's own frames may take: the stream plus every valid TPDO (``pdo``)."""

# EMCY per fault bit: (CiA error code, error register bits besides bit 0 "generic")
EMCY_CODES = {
    bus.FAULT_OVERSPEED: (0x8400, 1 << 5),  # velocity speed controller; device profile specific
    bus.FAULT_CURRENT_CLAMP: (0x2310, 1 << 1),  # continuous over-current at the outputs; current
    bus.FAULT_BAD_STATE: (0x6100, 1 << 7),  # internal software; manufacturer specific
    bus.FAULT_HOST_HEARTBEAT: (0x8130, 1 << 4),  # life guard / heartbeat error; communication
    bus.FAULT_FOLLOWING_ERROR: (bus.EMCY_FOLLOWING_ERROR, 1 << 5),  # CiA 402 following error; profile
    bus.FAULT_TRAVEL_WINDOW: (0xFF01, 1 << 7),  # left the tuning travel window; manufacturer specific
}
EXCITATION_END_CODES = {name: code for code, name in bus.EXCITATION_END_NAMES.items()}
DRIVE_STATE_CODES = {name: code for code, name in bus.DRIVE_STATE_NAMES.items()}


@dataclass
class SendCounters:
    """What a transmit path sent, waited and gave up.

    Attributes
    ----------
    frames, bits : int
        Frames sent and their bit times (worst-case stuffing).
    waits : int
        Frames that found the transmit queue full and waited for it.
    wait_s : float
        Time spent waiting for the transmit queue, s.
    lost : int
        Frames given up because the bus was unusable (no frame taken for ``BUS_UNUSABLE_S``).
    """

    frames: int = 0
    bits: int = 0
    waits: int = 0
    wait_s: float = 0.0
    lost: int = 0


class BaseFrameListener(MessageListener):
    """canopen's listener for the drive: only classical base data frames are CANopen for it. canopen's
    own listener drops remote and error frames; 29-bit and FD frames are dropped here, before NMT, SDO,
    the heartbeat consumer or RPDO1 could take an extended id 0x000 or 0x601 for theirs."""

    def on_message_received(self, msg: can.Message) -> None:
        if msg.is_extended_id or msg.is_fd:
            return
        super().on_message_received(msg)


class DriveNetwork(canopen.Network):
    """The drive's side of the bus: canopen's Network with ``BaseFrameListener`` in and, out, a transmit
    path (``transmit``) that waits for a full transmit queue instead of dropping the frame.

    Parameters
    ----------
    bus : can.BusABC
        The bus (it belongs to the caller; ``disconnect`` is not used).
    bitrate : float
        Bit rate, bit/s: the sender keeps to what the bus carries.
    """

    NOTIFIER_CYCLE = NOTIFIER_CYCLE_S

    def __init__(self, bus: can.BusABC, bitrate: float = 1e6) -> None:
        super().__init__(bus)
        self.listeners = [BaseFrameListener(self)]
        self.bitrate = float(bitrate)
        self.counters = SendCounters()
        """Frames of canopen's services (SDO answers, EMCY, boot-up); the nodes count their own."""
        # re-entrant: a node's service holds it from collecting its frames to sending them (``service``)
        self.send_lock = threading.RLock()
        self.drained_at: float | None = None
        """``time.monotonic`` of the rack's last read that found no frame waiting (None: none yet, or a
        notifier thread reads as frames come): a held-up rack reads what waits before its CAN service."""
        self.read_at: float | None = None
        """``time.perf_counter`` when the frame being handled was read, set by the rack's receiver for each
        frame: every node takes a SYNC at the same moment (None: the handler's own moment)."""
        self._bus_free_at = 0.0
        self._unusable = False

    def send_message(self, can_id: int, data: bytes, remote: bool = False) -> None:
        """canopen's sender (SDO, EMCY, boot-up) through ``transmit``.

        Raises
        ------
        can.CanError
            If the bus is unusable and the frame was given up.
        """
        message = can.Message(arbitration_id=can_id, data=data, is_extended_id=False, is_remote_frame=remote)
        if not self.transmit([message], self.counters):
            raise can.CanError(f"frame 0x{can_id:03X} not sent: the bus takes no frames")
        self.check()

    def transmit(self, messages: list[can.Message], counters: SendCounters) -> int:
        """Send `messages` in order, no faster than the bit rate allows; return how many were sent.

        Like a CAN controller whose transmit queue is full, the sender waits: for the bit time of the
        frames ahead (beyond ``TX_QUEUE_S`` of them), and, when the interface refuses a frame (SocketCAN
        ENOBUFS under CPU load), until it takes it. Only waiting ``BUS_UNUSABLE_S`` since the call's first
        refused frame (so that a bus taking a frame now and then cannot hold the firmware thread longer)
        makes it give frames up (``counters.lost``); then each call tries its first frame once, and gives
        up the rest at once if that fails too, until a frame goes out again. In real time the stream
        never waits (it needs 54 % of 1 Mbit/s); a free-running drive slows down to what the bus carries
        instead of flooding it.
        """
        sent = 0
        first_refusal: float | None = None  # of this call: a call waits at most BUS_UNUSABLE_S in all
        with self.send_lock:
            for message in messages:
                bits = frame_bits_worst_case(len(message.data))
                now = time.monotonic()
                self._bus_free_at = max(self._bus_free_at, now) + bits / self.bitrate
                backlog = self._bus_free_at - now
                if backlog > TX_QUEUE_S:
                    time.sleep(backlog - TX_QUEUE_S)
                ok, first_refusal = self._send_waiting(message, counters, first_refusal)
                if not ok:
                    counters.lost += len(messages) - sent
                    return sent
                sent += 1
                counters.frames += 1
                counters.bits += bits
        return sent

    def _send_waiting(
        self, message: can.Message, counters: SendCounters, first_refusal: float | None
    ) -> tuple[bool, float | None]:
        """Hand `message` to the interface, waiting while its transmit queue is full; False if given up.

        `first_refusal` is the time of the calling batch's first refused frame (None: none yet), returned
        updated: a bus that takes a frame now and then must not hold the firmware thread (watchdog, SDO)
        for longer than ``BUS_UNUSABLE_S`` in one batch."""
        assert self.bus is not None
        waiting_since: float | None = None
        while True:
            try:
                self.bus.send(message, timeout=SEND_TIMEOUT_S)
            except can.CanError:
                now = time.monotonic()
                if self._unusable:
                    return False, first_refusal
                if waiting_since is None:
                    waiting_since = now
                    counters.waits += 1
                first_refusal = now if first_refusal is None else first_refusal
                if now - first_refusal >= BUS_UNUSABLE_S:
                    counters.wait_s += now - waiting_since
                    self._unusable = True
                    logger.warning("the bus took no frame for %.1f s: frames are given up", BUS_UNUSABLE_S)
                    return False, first_refusal
                time.sleep(SEND_RETRY_S)
                continue
            if waiting_since is not None:
                counters.wait_s += time.monotonic() - waiting_since
            if self._unusable:
                logger.warning("the bus takes frames again")
                self._unusable = False
            return True, first_refusal


class TimerHeartbeatNmtSlave(NmtSlave):
    """canopen's NMT slave with the heartbeat producer (0x1017) on the drive's own timer: the firmware
    thread sends each heartbeat with the NMT state of the moment (``heartbeat_due``), like a drive's
    timer interrupt, instead of a cyclic task of the bus (python-can-remote 0.3's cannot be modified:
    the first NMT command stopped the heartbeat, the second made the hub drop the drive)."""

    def __init__(self, node_id: int, local_node: canopen.LocalNode) -> None:
        super().__init__(node_id, local_node)
        self._period_s = 0.0
        self._next_at = 0.0

    def start_heartbeat(self, heartbeat_time_ms: int) -> None:
        self._heartbeat_time_ms = heartbeat_time_ms
        self._next_at = time.monotonic() + heartbeat_time_ms / 1000.0
        self._period_s = heartbeat_time_ms / 1000.0

    def stop_heartbeat(self) -> None:
        self._period_s = 0.0

    def update_heartbeat(self) -> None:
        """Nothing to update: each heartbeat carries the state at the time it is sent."""

    def heartbeat_due(self, now: float) -> bool:
        """Whether a heartbeat is due at `now` (monotonic s); if so, the next one is scheduled."""
        period = self._period_s
        if period <= 0.0 or now < self._next_at:
            return False
        self._next_at += period
        if self._next_at <= now:  # late by more than a period (the thread was held up): no burst
            self._next_at = now + period
        return True


class RobustSdoServer(SdoServer):
    """canopen's SDO server, hardened for garbage on the bus: frames of the wrong length are ignored,
    an abort before any transfer names index 0, and nothing raises into the receive thread. In NMT
    STOPPED no request is answered (CiA 301: SDO is not available in STOPPED)."""

    def on_request(self, can_id: int, data: bytes, timestamp: float) -> None:
        if len(data) != 8:  # CiA 301: SDO frames always carry 8 bytes
            return
        if self._node.nmt.state == "STOPPED":
            return
        try:
            super().on_request(can_id, data, timestamp)
        except Exception:  # noqa: BLE001 - a malformed request must never stop the node
            logger.debug("SDO request dropped", exc_info=True)

    def segmented_upload(self, command: int) -> None:
        if self._buffer is None:  # a segment request without an initiate
            raise SdoAbortedError(ABORT_INVALID_COMMAND_SPECIFIER)
        super().segmented_upload(command)

    def segmented_download(self, command: int, request: bytes) -> None:
        if self._buffer is None:
            raise SdoAbortedError(ABORT_INVALID_COMMAND_SPECIFIER)
        super().segmented_download(command, request)

    def block_download(self, data: bytes) -> None:
        # not supported (CiA 301 allows that): answer with an abort, without canopen's error log
        _, self._index, self._subindex = struct.unpack_from("<BHB", data)
        raise SdoAbortedError(ABORT_INVALID_COMMAND_SPECIFIER)

    def abort(self, abort_code: int = ABORT_GENERAL_ERROR) -> None:
        if self._index is None:
            self._index, self._subindex = 0, 0
        super().abort(abort_code)


def _flag(name: str, raw: object) -> bool:
    """A 0/1 object's value; anything else is refused (value too high)."""
    value = int(raw)
    if value not in (0, 1):
        raise ParameterRangeError(name, f"{name} must be 0 or 1 (got {value})", value > 1)
    return bool(value)


def _abort_for(error: Exception) -> int:
    if isinstance(error, ReadOnlyParameterError):
        return ABORT_WRITE_READONLY
    if isinstance(error, DeviceStateError | CommandError):
        return ABORT_WRONG_STATE
    if isinstance(error, ParameterRangeError) and error.too_high is not None:
        return ABORT_VALUE_TOO_HIGH if error.too_high else ABORT_VALUE_TOO_LOW
    return ABORT_INVALID_VALUE


def _clamp(value: int, bits: int) -> int:
    """`value` clamped to a signed integer of `bits` bits."""
    high = (1 << (bits - 1)) - 1
    return max(-high - 1, min(high, int(value)))


def _int32_position(rad: float) -> int:
    """A position in rad as INTEGER32 increments, wrapping around like an encoder counter (a long pv run
    passes 2^31 increments, 2048 revolutions)."""
    units = round(float(rad) / bus.POSITION_UNIT_RAD) if math.isfinite(rad) else 0
    return (units + 2**31) % 2**32 - 2**31


class DriveNode:
    """One axis on the bus: `firmware` as CANopen node `node_id` on `network`.

    Parameters
    ----------
    firmware : Firmware
    node_id : int
        1..127.
    network : DriveNetwork
        Connected network shared by all axes of the process; its bit rate limits the stream's bus load.
    param_file : Path | None
        Where 0x1010 stores the tunable parameters; loaded at boot when it exists.
    """

    def __init__(
        self,
        firmware: Firmware,
        node_id: int,
        network: DriveNetwork,
        param_file: Path | None = None,
    ) -> None:
        if not 1 <= node_id <= 127:
            raise ValueError(f"node id {node_id} is out of range [1, 127]")
        self.firmware = firmware
        self.node_id = node_id
        self.network = network
        self.param_file = Path(param_file) if param_file is not None else None
        self.bitrate = network.bitrate
        self.od = build_object_dictionary(firmware.plant, node_id)
        self.local = canopen.LocalNode(node_id, self.od)
        self.local.sdo = RobustSdoServer(bus.COB_SDO_RX + node_id, bus.COB_SDO_TX + node_id, self.local)
        # the heartbeat producer on the drive's timer; 0x1017 writes reach the new NMT slave
        self.local._write_callbacks.remove(self.local.nmt.on_write)
        self.local.nmt = TimerHeartbeatNmtSlave(node_id, self.local)
        self.local.add_write_callback(self.local.nmt.on_write)
        self.local.add_read_callback(self._on_read)
        self.local.add_write_callback(self._on_write)
        self._lock = threading.RLock()
        self.cia = cia402.Cia402StateMachine()
        self.modes = cia402.ModeControl(firmware)
        self._profile_type = 0  # 0x6086 as written (0 trapezoid, 3 jerk-limited) and 0x60A4 sub 1, rad/s^3
        self._jerk = 0.0
        self.at_tick_boundary: Callable[[float, BoundaryAction, float], bool] | None = None
        """The drive's clock (``Pacer.at_boundary``, set by the rack): runs a SYNC's answer in the firmware
        thread at the tick boundary that followed the SYNC's arrival. None: answered on arrival."""
        self._sdo_writing = False  # inside an SDO download (a refusal is an abort, not an EMCY)
        self._error_code = 0
        self._emcy_fault_bits = 0  # the latched faults already announced by EMCY (one EMCY per fault)
        self._last_error = ""
        self._params_at = {
            (address.index, address.subindex): firmware.params.spec(name)
            for name, address in parameter_addresses(firmware.params.specs).items()
        }
        self._readers: dict[tuple[int, int], Callable[[], object]] = {}
        self._writers: dict[tuple[int, int], Callable[[object], None]] = {}
        self._register_objects()
        # host heartbeat consumer
        self._consumer_id = 0
        self._consumer_time_s = 0.0
        self._host_last_seen: float | None = None
        # commissioning session
        self._session_snapshot: dict | None = None
        self._session_owner = 0
        # the node's own state at session open: mode of operation (0x6060), 0x6086 and 0x60A4 sub 1
        self._session_mode = bus.MODE_PROFILE_VELOCITY
        self._session_profile = (0, 0.0)
        # excitation
        self._excitation_start_tick = 0
        # stream
        self._stream_enabled = False
        self._stream_decimation = 1
        self._stream_current = False
        self._stream_start_tick = 0
        self._cursor = firmware.recorder.written
        self.counters = SendCounters()
        """The frames of the firmware thread and of the SYNC answers: stream, TPDOs, heartbeat."""
        self.recorder_overflow = 0
        # CiA 301 PDOs and SYNC (pdo.py); their objects are read and written through the service
        self._pdo_writing = False  # inside an RPDO's writes: a refusal cannot abort (see _guard_reference)
        self.pdo = PdoService(self, network.bitrate, MAX_STREAM_BUS_SHARE)
        for key in self.pdo.objects():
            self._readers[key] = functools.partial(self.pdo.read, *key)
            self._writers[key] = functools.partial(self._write_pdo_object, *key)
        firmware.add_listener(self._on_firmware_event)
        network.add_node(self.local)
        # NMT goes through _on_nmt, which checks the frame before canopen's NMT slave sees it
        network.unsubscribe(0, self.local.nmt.on_command)
        self.pdo.subscribe()
        network.subscribe(0, self._on_nmt)
        self.add_sync_handler(self._on_sync)  # the cyclic modes take their target at each SYNC

    # ------------------------------------------------------------------ boot and shutdown
    def boot(self) -> None:
        """Load the stored parameters (if any), send the boot-up message, enter pre-operational."""
        self._load_param_file()
        self.local.nmt.send_command(0x82)  # reset communication: state initialising, boot-up sent
        self.local.nmt.send_command(0x80)  # pre-operational, heartbeat producer starts (0x1017)

    def shutdown(self) -> None:
        """Switch the drive off (a running fault reaction too: its ticks stop), send the final heartbeat
        state, leave the network."""
        with self._lock:
            self.firmware.power_off()
            self.cia.state = bus.SWITCH_ON_DISABLED
        self.local.nmt.stop_heartbeat()
        self.network.transmit([self._heartbeat()], self.counters)  # the last heartbeat
        self.pdo.unsubscribe()
        self.network.unsubscribe(0, self._on_nmt)
        self._unsubscribe_consumer()
        self.network.subscribe(0, self.local.nmt.on_command)  # as remove_network() expects to find it
        self.local.remove_network()
        self.network.nodes.pop(self.node_id, None)

    @property
    def nmt_state(self) -> str:
        return self.local.nmt.state

    # ------------------------------------------------------------------ object access
    def _register_objects(self) -> None:
        fw = self.firmware
        r, w = self._readers, self._writers
        r[bus.ERROR_REGISTER.key] = self._error_register
        r[bus.ERROR_CODE.key] = lambda: self._error_code
        r[bus.CONTROLWORD.key] = lambda: self.cia.controlword
        w[bus.CONTROLWORD.key] = self._write_controlword
        r[bus.STATUSWORD.key] = self.statusword
        self._register_cia402_objects()
        r[bus.STORE_PARAMETERS.key] = lambda: 1  # saves on command
        w[bus.STORE_PARAMETERS.key] = self._write_store
        r[bus.RESTORE_DEFAULT_PARAMETERS.key] = lambda: 1
        w[bus.RESTORE_DEFAULT_PARAMETERS.key] = self._write_restore
        r[bus.CONSUMER_HEARTBEAT_TIME.key] = lambda: bus.consumer_heartbeat_entry(
            self._consumer_id, round(self._consumer_time_s * 1000)
        )
        w[bus.CONSUMER_HEARTBEAT_TIME.key] = self._write_consumer
        r[bus.SESSION_COMMAND.key] = lambda: bus.SESSION_CMD_NONE
        w[bus.SESSION_COMMAND.key] = self._write_session
        r[bus.SESSION_STATE.key] = lambda: (
            bus.SESSION_OPEN if self._session_snapshot is not None else bus.SESSION_CLOSED
        )
        r[bus.SESSION_OWNER.key] = lambda: self._session_owner
        r[bus.EXCITATION_COMMAND.key] = lambda: int(fw.exciting)
        w[bus.EXCITATION_COMMAND.key] = self._write_excitation
        r[bus.EXCITATION_RUNNING.key] = lambda: int(fw.exciting)
        r[bus.EXCITATION_END_REASON.key] = lambda: EXCITATION_END_CODES[fw.status().excitation_end]
        r[bus.EXCITATION_START_TICK.key] = lambda: self._excitation_start_tick & 0xFFFFFFFF
        r[bus.STREAM_ENABLE.key] = lambda: int(self._stream_enabled)
        w[bus.STREAM_ENABLE.key] = lambda raw: self._configure_stream(enabled=_flag("stream.enable", raw))
        r[bus.STREAM_DECIMATION.key] = lambda: self._stream_decimation
        w[bus.STREAM_DECIMATION.key] = lambda raw: self._configure_stream(decimation=int(raw))
        r[bus.STREAM_INCLUDE_CURRENT.key] = lambda: int(self._stream_current)
        w[bus.STREAM_INCLUDE_CURRENT.key] = lambda raw: self._configure_stream(
            include_current=_flag("stream.include_current", raw)
        )
        r[bus.STREAM_FRAMES_SENT.key] = lambda: self.counters.frames & 0xFFFFFFFF
        r[bus.STREAM_FRAMES_LOST.key] = lambda: self.frames_lost & 0xFFFFFFFF
        r[bus.STREAM_START_TICK.key] = lambda: self._stream_start_tick & 0xFFFFFFFF
        r[bus.STREAM_SEND_WAITS.key] = lambda: self.counters.waits & 0xFFFFFFFF
        r[bus.STREAM_SEND_WAIT_MS.key] = lambda: round(self.counters.wait_s * 1000.0) & 0xFFFFFFFF
        r[bus.DRIVE_STATUS_STATE.key] = lambda: DRIVE_STATE_CODES[fw.status().state]
        r[bus.DRIVE_STATUS_FAULTS.key] = lambda: fw.status().fault_bits
        r[bus.DRIVE_STATUS_TICK.key] = lambda: fw.status().tick & 0xFFFFFFFF
        r[bus.DRIVE_STATUS_LAST_ERROR.key] = lambda: self._last_error[:255] or "none"
        r[bus.LOAD_TORQUE.key] = lambda: fw.load_torque_nm
        w[bus.LOAD_TORQUE.key] = self._write_load_torque
        r[bus.LOAD_TORQUE_LIMIT.key] = lambda: fw.peak_torque_nm
        r[bus.LOAD_TORQUE_MASS.key] = lambda: fw.plant.n_masses - 1

    def _on_read(self, index: int, subindex: int, od: object) -> object | None:
        spec = self._params_at.get((index, subindex))
        if spec is not None:
            return encode_value(spec, self.firmware.get(spec.name))
        reader = self._readers.get((index, subindex))
        return reader() if reader is not None else None

    def _on_write(
        self, index: int, subindex: int, od: canopen.objectdictionary.ODVariable, data: bytes
    ) -> None:
        key = (index, subindex)
        spec = self._params_at.get(key)
        writer = self._writers.get(key)
        if spec is None and writer is None:
            return  # plain stored objects (0x1017 is handled by canopen's NMT slave)
        try:
            raw = od.decode_raw(data)
        except Exception:  # noqa: BLE001 - undecodable bytes of the right length
            raise SdoAbortedError(ABORT_INVALID_VALUE) from None
        with self._lock:
            self._sdo_writing = not self._pdo_writing  # an RPDO's refused target: EMCY, not an abort
            try:
                if spec is not None:
                    self._set_parameters({spec.name: decode_value(spec, raw)})
                else:
                    writer(raw)
            except SdoAbortedError:
                raise
            except (ParameterError, CommandError, ValueError) as error:
                self._last_error = str(error)
                raise SdoAbortedError(_abort_for(error)) from None
            finally:
                self._sdo_writing = False

    def _set_parameters(self, changes: dict) -> None:
        self.firmware.set_parameters(changes)

    def _write_load_torque(self, raw: object) -> None:
        torque = shortest_real32(float(raw))  # the decimal the host meant, as for REAL32 parameters
        peak = self.firmware.peak_torque_nm
        if np.float32(abs(torque)) == np.float32(peak):
            torque = math.copysign(peak, torque)  # the limit as read back in REAL32 (sub 2) is allowed
        if torque != 0.0 and self.firmware.status().state != "enabled":
            # over the bus only into a controlled machine: a disabled axis would run away under it
            raise CommandError("cannot apply a load torque: the drive is not enabled (only 0 is accepted)")
        self.firmware.set_load_torque(torque)

    # ------------------------------------------------------------------ CiA 402
    def _register_cia402_objects(self) -> None:
        """The CiA 402 objects (units in ``object_dictionary``): the modes, targets, actual values and the
        objects that carry parameter-table rows in bus units."""
        fw, modes, motor = self.firmware, self.modes, self.firmware.plant.motor
        r, w = self._readers, self._writers
        r[bus.MODES_OF_OPERATION.key] = lambda: modes.mode
        w[bus.MODES_OF_OPERATION.key] = self._write_mode
        r[bus.MODES_OF_OPERATION_DISPLAY.key] = lambda: modes.mode
        r[bus.SUPPORTED_DRIVE_MODES_OBJECT.key] = lambda: bus.SUPPORTED_DRIVE_MODES
        # the light accessor: these go out in SYNC TPDOs, a status() costs 10-20 us
        r[bus.POSITION_DEMAND_VALUE.key] = lambda: _int32_position(fw.position_feedback()[1])
        r[bus.POSITION_ACTUAL_VALUE.key] = lambda: _int32_position(fw.position_feedback()[0])
        r[bus.FOLLOWING_ERROR_ACTUAL_VALUE.key] = lambda: _int32_position(fw.position_feedback()[2])
        r[bus.VELOCITY_ACTUAL_VALUE.key] = lambda: velocity_to_bus(fw.status().velocity)
        r[bus.CURRENT_ACTUAL_VALUE.key] = lambda: _clamp(
            round(1000.0 * fw.status().current / motor.i_rated), 16
        )
        r[bus.MOTOR_RATED_CURRENT.key] = lambda: round(motor.i_rated * 1000.0)
        r[bus.MOTOR_RATED_TORQUE.key] = lambda: round(motor.rated_torque * 1000.0)
        r[bus.TARGET_VELOCITY.key] = lambda: velocity_to_bus(modes.target_velocity)
        w[bus.TARGET_VELOCITY.key] = self._write_target_velocity
        r[bus.TARGET_POSITION.key] = lambda: _int32_position(modes.target_position)
        w[bus.TARGET_POSITION.key] = self._write_target_position
        r[bus.VELOCITY_OFFSET.key] = lambda: velocity_to_bus(modes.velocity_offset)
        w[bus.VELOCITY_OFFSET.key] = lambda raw: modes.set_offsets(velocity=velocity_from_bus(int(raw)))
        r[bus.TORQUE_OFFSET.key] = lambda: _clamp(round(1000.0 * modes.current_offset / motor.i_rated), 16)
        w[bus.TORQUE_OFFSET.key] = lambda raw: modes.set_offsets(current=int(raw) / 1000.0 * motor.i_rated)
        r[bus.MAX_TORQUE.key] = lambda: min(
            round(1000.0 * float(fw.get("limits.current")) / motor.i_rated), 0xFFFF
        )
        w[bus.MAX_TORQUE.key] = lambda raw: self._set_parameters(
            {"limits.current": int(raw) / 1000.0 * motor.i_rated}
        )
        r[bus.MOTION_PROFILE_TYPE.key] = lambda: self._profile_shape()[0]
        w[bus.MOTION_PROFILE_TYPE.key] = self._write_profile_type
        r[bus.POSITION_ENCODER_INCREMENTS.key] = lambda: bus.BUS_ENCODER_COUNTS
        r[bus.POSITION_ENCODER_REVOLUTIONS.key] = lambda: 1
        for numerator, divisor in (
            (bus.VELOCITY_FACTOR_NUMERATOR, bus.VELOCITY_FACTOR_DIVISOR),
            (bus.ACCELERATION_FACTOR_NUMERATOR, bus.ACCELERATION_FACTOR_DIVISOR),
        ):
            r[numerator.key] = lambda: bus.VELOCITY_FACTOR[0]
            r[divisor.key] = lambda: bus.VELOCITY_FACTOR[1]
        # objects that carry a table row: (address, to bus units, from bus units)
        ms = (lambda s: min(round(float(s) * 1000.0), 0xFFFF), lambda raw: int(raw) / 1000.0)
        window = (lambda x: min(position_to_bus(min(float(x), 1e4)), 0xFFFFFFFF), position_from_bus)
        position = (lambda x: _int32_position(float(x)), position_from_bus)
        velocity = (lambda x: velocity_to_bus(float(x)), velocity_from_bus)
        acceleration = (lambda x: acceleration_to_bus(float(x)), acceleration_from_bus)
        rows = {
            bus.FOLLOWING_ERROR_WINDOW: window,
            bus.FOLLOWING_ERROR_TIME_OUT: ms,
            bus.POSITION_WINDOW: window,
            bus.POSITION_WINDOW_TIME: ms,
            bus.SOFTWARE_POSITION_LIMIT_MIN: position,
            bus.SOFTWARE_POSITION_LIMIT_MAX: position,
            bus.MAX_PROFILE_VELOCITY: velocity,
            bus.PROFILE_VELOCITY: velocity,
            bus.PROFILE_ACCELERATION: acceleration,
            bus.PROFILE_DECELERATION: acceleration,
            bus.QUICK_STOP_DECELERATION: acceleration,
        }
        reaction = fw.params.spec(bus.FAULT_REACTION_OPTION_CODE.parameter)  # 0x605E: the choice's position
        rows[bus.FAULT_REACTION_OPTION_CODE] = (
            lambda x: reaction.choices.index(x),
            lambda raw: decode_value(reaction, raw),
        )
        for address, (to_bus, from_bus) in rows.items():
            name = address.parameter
            r[address.key] = lambda name=name, to_bus=to_bus: to_bus(fw.get(name))
            w[address.key] = lambda raw, name=name, from_bus=from_bus: self._set_parameters(
                {name: from_bus(raw)}
            )
        r[bus.PROFILE_JERK.key] = lambda: acceleration_to_bus(self._profile_shape()[1])
        w[bus.PROFILE_JERK.key] = self._write_jerk

    def _profile_shape(self) -> tuple[int, float]:
        """(0x6086, 0x60A4 sub 1 in rad/s^3): a jerk in ``profile.jerk`` (also one written there through
        0x2002) is type 3 with that jerk; ``profile.jerk`` 0 is type 0, or type 3 with jerk 0 when that
        was written (a trapezoid as well)."""
        jerk_row = float(self.firmware.get("profile.jerk"))
        if jerk_row > 0:
            return 3, jerk_row
        if self._profile_type == 3 and self._jerk > 0:  # profile.jerk was set to 0 elsewhere
            return 0, self._jerk
        return self._profile_type, self._jerk

    def _write_profile_type(self, raw: object) -> None:
        kind = int(raw)
        if kind not in (0, 3):
            raise ParameterRangeError(
                "motion_profile_type",
                f"motion profile type {kind} is not 0 (trapezoid) or 3 (jerk-limited)",
                None,
            )
        jerk = self._profile_shape()[1]
        self._set_parameters({"profile.jerk": jerk if kind == 3 else 0.0})
        self._profile_type, self._jerk = kind, jerk

    def _write_jerk(self, raw: object) -> None:
        jerk = acceleration_from_bus(int(raw))
        kind = self._profile_shape()[0]
        if kind == 3:
            self._set_parameters({"profile.jerk": jerk})
        self._profile_type, self._jerk = kind, jerk

    @property
    def _operation_enabled(self) -> bool:
        return self.cia.state == bus.OPERATION_ENABLED

    def statusword(self) -> int:
        status = self.firmware.status()
        self._sync_fault_reaction_end(status)
        reached, limit, bits = self.modes.status_bits(status, self._operation_enabled)
        return self.cia.statusword(internal_limit=limit, target_reached=reached, mode_bits=bits)

    def _sync_fault_reaction_end(self, status: DriveStatus) -> None:
        """FAULT REACTION ACTIVE -> FAULT once the firmware has switched off, also before its
        ``fault_reaction_end`` event (the firmware thread's, sent after the tick) has arrived: a master
        that read the end in 0x2130 and resets at once is not ignored."""
        if self.cia.state == bus.FAULT_REACTION_ACTIVE and status.state == "fault":
            self.cia.fault()

    def _write_controlword(self, raw: object) -> None:
        self._sync_fault_reaction_end(self.firmware.status())
        was_powered = self.cia.powered
        old, old_state = self.cia.controlword, self.cia.state
        self.cia.controlword_written(int(raw))
        if self.cia.fault_reset_requested:
            self.cia.fault_reset_requested = False
            self.firmware.clear_faults()
            self._error_code = 0
            self._emcy_fault_bits = 0
            with contextlib.suppress(can.CanError):
                self.local.emcy.reset(0)
        if self.cia.powered and not was_powered:
            try:
                self.firmware.enable()
                self.modes.enabled()
            except CommandError:
                self.firmware.disable()
                self.cia.fault()
                raise
        elif was_powered and not self.cia.powered:
            self.firmware.disable()
        if self.cia.state == bus.QUICK_STOP_ACTIVE:
            if old_state != bus.QUICK_STOP_ACTIVE:  # on entering: decelerate (position modes) or stop
                self.modes.quick_stop()
            return
        self._guard_reference(
            lambda: self.modes.controlword(old, self.cia.controlword, self._operation_enabled)
        )

    def _write_mode(self, raw: object) -> None:
        self.modes.set_mode(int(raw), self._operation_enabled)

    def _write_target_velocity(self, raw: object) -> None:
        self.modes.write_target_velocity(velocity_from_bus(int(raw)), self._operation_enabled)

    def _write_target_position(self, raw: object) -> None:
        relative = (
            bool(self.cia.controlword & bus.CW_RELATIVE) and self.modes.mode == bus.MODE_PROFILE_POSITION
        )
        self._guard_reference(lambda: self.modes.write_target_position(position_from_bus(int(raw)), relative))

    def _guard_reference(self, action: Callable[[], None]) -> None:
        """Run `action`; a target the limits refuse raises on (an SDO abort) and, outside an SDO
        download (an RPDO, a SYNC, a buffered set-point), also sends the EMCY 0x8612 reference limit."""
        try:
            action()
        except ParameterRangeError as error:
            if not self._sdo_writing:
                self._send_reference_limit(error)
            raise

    def _send_reference_limit(self, error: Exception) -> None:
        self._last_error = str(error)
        payload = struct.pack("<BI", 0, self.firmware.status().tick & 0xFFFFFFFF)
        with contextlib.suppress(can.CanError):
            self.local.emcy.send(bus.EMCY_REFERENCE_LIMIT, self._error_register() | 1, payload)

    def _sync_period_s(self) -> float:
        """The communication cycle period 0x1006 in s (0 when not set)."""
        return self.pdo.sync_period_s or 0.0

    def _on_sync(self, *_: object) -> None:
        """SYNC handler (after the RPDOs of this SYNC): the cyclic modes take their target."""
        with self._lock:
            try:
                self._guard_reference(lambda: self.modes.sync(self._sync_period_s(), self._operation_enabled))
            except (ParameterError, CommandError) as error:
                self._last_error = str(error)

    def _service_modes(self) -> None:
        with self._lock:
            try:
                self._guard_reference(lambda: self.modes.service(self._operation_enabled))
            except (ParameterError, CommandError) as error:
                self._last_error = str(error)

    def _error_register(self) -> int:
        bits = self.firmware.status().fault_bits
        register = 0
        for bit, (_, reg) in EMCY_CODES.items():
            if bits & bit:
                register |= 1 | reg
        return register

    def _on_firmware_event(self, event: str, status: DriveStatus) -> None:
        if event == "fault_reaction_end":
            with self._lock:
                self.cia.fault()  # FAULT REACTION ACTIVE -> FAULT: the power stage is off
        if event == "fault":
            with self._lock:
                self.cia.fault(reacting=status.state == "fault_reaction")
                # a fault during the fault reaction adds a bit: only the new one is announced (and is
                # 0x603F); the fault reset (controlword) starts over
                new_bits = status.fault_bits & ~self._emcy_fault_bits
                self._emcy_fault_bits |= status.fault_bits
            register = self._error_register()
            for bit, (code, _) in EMCY_CODES.items():
                if new_bits & bit:
                    self._error_code = code
                    payload = struct.pack("<BI", status.fault_bits & 0xFF, status.tick & 0xFFFFFFFF)
                    with contextlib.suppress(can.CanError):  # an unusable bus: counted in network.counters
                        self.local.emcy.send(code, register, payload)

    # ------------------------------------------------------------------ store / restore
    def _write_store(self, raw: object) -> None:
        if int(raw) != bus.STORE_SIGNATURE:
            raise SdoAbortedError(ABORT_STORE_APPLICATION)
        self._store()

    def _write_restore(self, raw: object) -> None:
        if int(raw) != bus.RESTORE_SIGNATURE:
            raise SdoAbortedError(ABORT_STORE_APPLICATION)
        defaults = {spec.name: spec.default for spec in self.firmware.params.specs if spec.writable}
        self.firmware.set_parameters(defaults)
        # the PDO defaults are stored and take effect at the next reset (CiA 301), not under a master
        self._store(pdo_configuration=default_configuration(self.node_id))

    def _store(self, pdo_configuration: dict | None = None) -> None:
        """``save_parameters`` for 0x1010 / 0x1011: a file that cannot be written (a full disk) is refused
        with abort 0x08000020 and its reason in the last error (0x2130 sub 4)."""
        try:
            if pdo_configuration is None:
                self.save_parameters()
            else:
                self.save_parameters(pdo_configuration)
        except OSError as error:
            self._last_error = f"cannot store the parameters in {self.param_file}: {error.strerror or error}"
            raise SdoAbortedError(ABORT_STORE_APPLICATION) from None

    def save_parameters(self, pdo_configuration: dict | None = None) -> None:
        """Write the tunable parameters and the PDO configuration (`pdo_configuration`, default the
        present one) to the parameter file, atomically (temp file + rename)."""
        if self.param_file is None:
            raise SdoAbortedError(ABORT_STORE_APPLICATION)
        content = {
            "schema": "servostar-emu.params/1",
            "node_id": self.node_id,
            "plant": self.firmware.plant.name,
            "parameters": self.firmware.params.as_dict(writable_only=True),
            "pdo": self.pdo.configuration() if pdo_configuration is None else pdo_configuration,
        }
        self.param_file.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=self.param_file.parent, prefix=self.param_file.name, suffix=".tmp")
        try:
            with os.fdopen(fd, "w") as handle:
                json.dump(content, handle, indent=2)
                handle.flush()
                os.fsync(handle.fileno())
            os.replace(tmp, self.param_file)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise

    def _load_param_file(self) -> None:
        if self.param_file is None or not self.param_file.exists():
            return
        try:
            content = json.loads(self.param_file.read_text())
            values = content["parameters"]
            stored_pdo = content.get("pdo")  # absent in files of earlier versions: the running set stays
            if stored_pdo is not None:
                self.pdo.check_configuration(stored_pdo)  # before anything changes
            self.firmware.set_parameters(values)
            if stored_pdo is not None:
                with self._lock:
                    self.pdo.load(stored_pdo)
        except (OSError, ValueError, KeyError, TypeError, AttributeError) as error:
            raise ValueError(f"{self.param_file}: cannot load the stored parameters: {error}") from None

    # ------------------------------------------------------------------ host heartbeat
    def _write_consumer(self, raw: object) -> None:
        value = int(raw)
        producer, time_ms = bus.split_consumer_heartbeat_entry(value)
        if self._session_snapshot is not None:
            raise DeviceStateError(
                "consumer_heartbeat",
                f"0x1016 cannot change while the commissioning session of host 0x{self._session_owner:02X} "
                "is open (commit or abort it first)",
            )
        if producer == self.node_id or producer > 127:
            raise ParameterRangeError(
                "consumer_heartbeat",
                f"producer node id {producer} is not valid (1..127, not the drive's own {self.node_id})",
                None,
            )
        self._unsubscribe_consumer()
        if producer != self._consumer_id:
            self._host_last_seen = None  # monitoring starts with the first heartbeat received
        self._consumer_id = producer
        self._consumer_time_s = time_ms / 1000.0
        if self._watchdog_armed:
            self.network.subscribe(bus.COB_HEARTBEAT + producer, self._on_host_heartbeat)

    @property
    def _watchdog_armed(self) -> bool:
        return self._consumer_id != 0 and self._consumer_time_s > 0

    def _unsubscribe_consumer(self) -> None:
        if self._watchdog_armed:
            self.network.unsubscribe(bus.COB_HEARTBEAT + self._consumer_id, self._on_host_heartbeat)

    def _on_host_heartbeat(self, can_id: int, data: bytes, timestamp: float) -> None:
        if len(data) == 1:  # a heartbeat carries exactly the NMT state byte
            self._host_last_seen = time.monotonic()

    def _check_host_heartbeat(self, now: float) -> None:
        last = self._host_last_seen
        if last is None or self._consumer_time_s <= 0 or now - last <= self._consumer_time_s:
            return
        self._host_last_seen = None  # one reaction per loss; monitoring resumes with the next heartbeat
        with self._lock:
            if self._stream_enabled:
                logger.warning("node %d: host heartbeat lost, stream off", self.node_id)
                self._stream_enabled = False
            if self.firmware.load_torque_nm != 0.0:  # whatever the state: nobody watches the machine
                logger.warning("node %d: host heartbeat lost, load torque cleared", self.node_id)
                self.firmware.set_load_torque(0.0)
            status = self.firmware.status()
            in_session = self._session_snapshot is not None
            if not (status.state == "enabled" or status.exciting or in_session):
                return
            logger.warning(
                "node %d: host heartbeat lost, fault (the fault reaction brakes, then disables)", self.node_id
            )
            self.firmware.stop_excitation()
            if in_session:
                self._restore_session()
            self.firmware.raise_fault(bus.FAULT_HOST_HEARTBEAT)

    # ------------------------------------------------------------------ commissioning session
    def _write_session(self, raw: object) -> None:
        command = int(raw)
        if command == bus.SESSION_CMD_OPEN:
            if self._session_snapshot is not None:
                raise DeviceStateError(
                    "session",
                    f"a commissioning session of host 0x{self._session_owner:02X} is already open "
                    "(commit or abort it first)",
                )
            if not self._watchdog_armed:
                raise DeviceStateError(
                    "session",
                    "a commissioning session needs the host heartbeat watchdog: arm 0x1016 sub 1 "
                    "(producer node id << 16 | time in ms, both non-zero) first",
                )
            if self._host_last_seen is None:  # watched from now on, even before the first heartbeat
                self._host_last_seen = time.monotonic()
            self._session_snapshot = self.firmware.params.as_dict(writable_only=True)
            self._session_mode = self.modes.mode
            self._session_profile = (self._profile_type, self._jerk)
            self._session_owner = self._consumer_id
            # the tuning moves stay within limits.travel_window around where the session opened
            self.firmware.set_travel_window(self.firmware.status().position)
        elif command in (bus.SESSION_CMD_COMMIT, bus.SESSION_CMD_ABORT):
            if self._session_snapshot is None:
                raise DeviceStateError("session", "no commissioning session is open")
            if command == bus.SESSION_CMD_ABORT:
                self._restore_session()
            self._close_session()
        elif command != bus.SESSION_CMD_NONE:
            raise ParameterRangeError("session", f"session command {command} is not 0..3", None)

    def _restore_session(self) -> None:
        """Put back what the session changed: the parameters, the mode of operation and the profile
        type / jerk (0x6086 / 0x60A4) of the session's opening, stopping any motion the session started;
        only then is the travel window disarmed."""
        assert self._session_snapshot is not None
        self.firmware.stop_excitation()  # the excitation settings cannot change while it runs
        self.firmware.set_parameters(self._session_snapshot)
        enabled = self._operation_enabled
        was_position = self.modes.mode in bus.POSITION_MODES
        # nothing the session commanded goes on: the velocity target is 0, whatever mode comes back
        self.modes.target_velocity = 0.0
        try:
            # leaving a position mode for pv / csv stops a move: entering velocity mode commands 0
            self.modes.set_mode(self._session_mode, enabled)
            if enabled and self._session_mode not in bus.POSITION_MODES:
                self.firmware.command_velocity(0.0)  # also pv -> pv: the session's 0x60FF stops
            if enabled and self._session_mode in bus.POSITION_MODES and was_position:
                self.modes.pending, self.modes.moving = None, False
                self.firmware.halt()  # a profile the session started decelerates to standstill
        except (ParameterError, CommandError) as error:  # the excitation was stopped: not expected
            self._last_error = f"session abort: mode {self._session_mode} not restored: {error}"
        self._profile_type, self._jerk = self._session_profile
        self._close_session()

    def _close_session(self) -> None:
        self._session_snapshot = None
        self._session_owner = 0
        self.firmware.set_travel_window(None)

    # ------------------------------------------------------------------ excitation and stream
    def _write_excitation(self, raw: object) -> None:
        if _flag("excitation_control.command", raw):
            # the start and its tick in one hold of the lock: a chunk the drive thread ran in between
            # would make the tick late by the chunk, and the host's regenerated excitation with it
            with self.firmware.lock:
                self.firmware.start_excitation()
                self._excitation_start_tick = self.firmware.tick
        else:
            self.firmware.stop_excitation()

    def _configure_stream(
        self, enabled: bool | None = None, decimation: int | None = None, include_current: bool | None = None
    ) -> None:
        new_decimation = self._stream_decimation if decimation is None else decimation
        new_current = self._stream_current if include_current is None else include_current
        if new_decimation not in bus.STREAM_DECIMATIONS:
            raise ParameterRangeError(
                "stream.decimation", f"decimation {new_decimation} is not 1, 2, 4 or 8", None
            )
        load = stream_bus_load(self.bitrate, new_decimation, new_current)
        tpdo_load = self.pdo.tpdo_bus_load()
        if load + tpdo_load > MAX_STREAM_BUS_SHARE:
            raise ParameterRangeError(
                "stream",
                f"the stream would load the {self.bitrate / 1e3:g} kbit/s bus to {load * 100:.0f} % "
                f"and the TPDOs to {tpdo_load * 100:.0f} % more (at most {MAX_STREAM_BUS_SHARE * 100:.0f} % "
                "in all): raise the decimation",
                None,
            )
        if enabled and not self._stream_enabled:
            clash = sorted(self.pdo.valid_tpdo_can_ids() & self._stream_can_ids())
            if clash:
                self._last_error = (
                    f"the stream cannot start: a valid TPDO uses its COB-ID 0x{clash[0]:03X} "
                    "(make that TPDO invalid, COB-ID bit 31 = 1, first)"
                )
                raise SdoAbortedError(ABORT_PDO_INCOMPATIBLE)
        if enabled:  # (re)start: stream from the next tick on, and say which tick that is
            with self._lock, self.firmware.lock:
                self._cursor = self.firmware.recorder.written
                self._stream_start_tick = self.firmware.status().tick
        self._stream_decimation = new_decimation
        self._stream_current = new_current
        if enabled is not None:
            self._stream_enabled = enabled

    def _stream_can_ids(self) -> frozenset[int]:
        """The COB-IDs of the stream (TPDO2 and TPDO3 of the predefined connection set)."""
        return frozenset((bus.COB_VELOCITY_STREAM + self.node_id, bus.COB_CURRENT_STREAM + self.node_id))

    def _stream_cob_ids(self) -> frozenset[int]:
        """The stream's COB-IDs while it runs (no TPDO may be enabled on them), else none."""
        return self._stream_can_ids() if self._stream_enabled else frozenset()

    def _stream_bus_load(self) -> float:
        """The bus share the stream takes as configured now (0 while it is off)."""
        if not self._stream_enabled:
            return 0.0
        return stream_bus_load(self.bitrate, self._stream_decimation, self._stream_current)

    # ------------------------------------------------------------------ PDO and SYNC
    def add_sync_handler(self, handler: Callable[[], None]) -> None:
        """Call `handler()` at each SYNC in OPERATIONAL, under the node's and the firmware's lock, after
        the RPDOs of that SYNC were applied and before the SYNC TPDOs are sampled (``PdoService``)."""
        self.pdo.add_sync_handler(handler)

    def _write_pdo_object(self, index: int, subindex: int, raw: object) -> None:
        try:
            self.pdo.write(index, subindex, int(raw))
        except PdoAbort as error:
            self._last_error = str(error)
            raise SdoAbortedError(error.code) from None

    def _stored_pdo_configuration(self) -> dict | None:
        """The PDO configuration of the parameter file (None: no file or none in it; a bad one is
        reported in the last error)."""
        if self.param_file is None or not self.param_file.exists():
            return None
        try:
            stored = json.loads(self.param_file.read_text()).get("pdo")
            if stored is not None:
                self.pdo.check_configuration(stored)
            return stored
        except (OSError, ValueError, AttributeError) as error:
            self._last_error = f"{self.param_file}: the stored PDO configuration is not used: {error}"
            return None

    def _on_nmt(self, can_id: int, data: bytes, timestamp: float) -> None:
        if len(data) != 2 or data[1] not in (0, self.node_id):
            return
        self.local.nmt.on_command(can_id, data, timestamp)
        if data[0] == 0x81:  # reset node: power-on values (defaults, then the stored set), boot again
            with self._lock:
                self.firmware.disable()
                self.cia.state = bus.SWITCH_ON_DISABLED
                self.firmware.stop_excitation()
                self._reset_communication()
                with contextlib.suppress(CommandError):
                    self.firmware.set_control_mode("velocity")
                self.modes.reset()  # power-on mode (pv), targets and offsets
                self._profile_type, self._jerk = 0, 0.0
                defaults = {spec.name: spec.default for spec in self.firmware.params.specs if spec.writable}
                self.firmware.set_parameters(defaults)
                self.local.data_store.clear()  # 0x1017 and other stored communication values
            try:
                self._load_param_file()
            except ValueError as error:
                self._last_error = str(error)
            self.local.nmt.send_command(0x82)
            self.local.nmt.send_command(0x80)
        elif data[0] == 0x82:
            with self._lock:
                self._reset_communication()
            self.local.nmt.send_command(0x82)
            self.local.nmt.send_command(0x80)
        elif data[0] == 0x02 and self.cia.powered:  # NMT stop: no more control over the bus
            with self._lock:
                self.firmware.disable()
                self.cia.state = bus.SWITCH_ON_DISABLED

    def _reset_communication(self) -> None:
        """Power-on values of the communication objects: the watchdog disarmed (0x1016 = 0), so an open
        session, which the watchdog no longer guards, is aborted (its snapshot restored)."""
        if self._session_snapshot is not None:
            self._restore_session()
            # the host that was tuning no longer holds the drive: nothing it wrote or runs may go on
            self.firmware.disable()
            self.cia.state = bus.SWITCH_ON_DISABLED
            self._stream_enabled = False
        self._unsubscribe_consumer()
        self._consumer_id, self._consumer_time_s, self._host_last_seen = 0, 0.0, None
        dropped = self.pdo.reset(self._stored_pdo_configuration())  # the stored PDO set, or the defaults
        if dropped:
            self._last_error = "reset communication: " + "; ".join(dropped)

    def _heartbeat(self) -> can.Message:
        return can.Message(
            arbitration_id=bus.COB_HEARTBEAT + self.node_id,
            data=[self.local.nmt._state],
            is_extended_id=False,
        )

    def service(self) -> None:
        """Between chunks: host watchdog, heartbeat, the stream and the event TPDOs (OPERATIONAL only)."""
        now = time.monotonic()
        self._check_host_heartbeat(now)
        self._service_modes()
        # the frames are collected under the node's lock and the bus's send lock is taken before that is
        # released: the host's SDO write that disables the stream is answered only after the frames already
        # collected went out (no stream frame follows that answer), while a SYNC, an RPDO or an SDO request
        # need not wait for the sending, only the SYNC's own TPDOs for the bus
        send_lock = self.network.send_lock
        with self._lock:
            messages = self._collect_messages()
            if self.local.nmt.heartbeat_due(now):
                messages.append(self._heartbeat())
            if not messages:
                return
            send_lock.acquire()
        try:
            self.network.transmit(messages, self.counters)
        finally:
            send_lock.release()

    def _collect_messages(self) -> list[can.Message]:
        signals, self._cursor, lost = self.firmware.recorder.read_since(self._cursor)
        self.recorder_overflow += lost
        messages: list[can.Message] = []
        if self.local.nmt.state != "OPERATIONAL" or len(signals) == 0:
            return messages
        if self._stream_enabled:
            keep = signals.tick % self._stream_decimation == 0
            ticks = signals.tick[keep]
            velocity = pack_velocity_frames(ticks, signals.e[keep], signals.v[keep])
            current = (
                pack_current_frames(ticks, signals.i_cmd[keep], signals.i[keep])
                if self._stream_current
                else None
            )
            for j in range(ticks.size):
                messages.append(
                    can.Message(
                        arbitration_id=bus.COB_VELOCITY_STREAM + self.node_id,
                        data=velocity[j].tobytes(),
                        is_extended_id=False,
                    )
                )
                if current is not None:
                    messages.append(
                        can.Message(
                            arbitration_id=bus.COB_CURRENT_STREAM + self.node_id,
                            data=current[j].tobytes(),
                            is_extended_id=False,
                        )
                    )
        messages += self.pdo.event_messages(int(signals.tick[-1]), time.monotonic())  # event TPDOs
        return messages

    @property
    def frames_sent(self) -> int:
        return self.counters.frames

    @property
    def frames_lost(self) -> int:
        """This node's frames given up, and those of the bus's canopen services (SDO, EMCY, boot-up)."""
        return self.counters.lost + self.network.counters.lost

    @property
    def bits_sent(self) -> int:
        return self.counters.bits
