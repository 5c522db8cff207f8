"""The host's view of a drive: typed access to its object dictionary over CAN (canopen's SDO client).

Everything goes through the EDS (``dbc/servostar-emu.eds``) and the bus: parameter names are the EDS's
record and sub-object names (``velocity_loop.Kp`` is record ``velocity_loop``, sub ``Kp``), choices are
decoded with the EDS's value descriptions. The same class works against a real drive that speaks this
object dictionary. It reads what a tool may know of a drive (motor data, timing, limits) and nothing
of the load.
"""

from __future__ import annotations

import contextlib
import queue
import random
import re
import struct
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import can
import canopen
from canopen.nmt import NMT_STATES
from canopen.objectdictionary import ODRecord, ODVariable
from canopen.sdo import SdoClient
from canopen.sdo.constants import (
    ABORT_APPLICATION_DEVICE_STATE,
    REQUEST_DOWNLOAD,
    REQUEST_SEGMENT_DOWNLOAD,
    REQUEST_SEGMENT_UPLOAD,
    REQUEST_UPLOAD,
    RESPONSE_ABORTED,
    RESPONSE_DOWNLOAD,
    RESPONSE_SEGMENT_DOWNLOAD,
    RESPONSE_SEGMENT_UPLOAD,
    RESPONSE_UPLOAD,
)

from drive_emulator.contract import bus
from drive_emulator.contract.bus import ObjectAddress, velocity_from_bus, velocity_to_bus
from drive_emulator.contract.resources import EDS_FILE

from .fit import MotorData

DEFAULT_EDS = EDS_FILE
"""The EDS a tuner loads unless told otherwise: the packaged copy of ``dbc/servostar-emu.eds``."""
HOST_ID_RANGE = range(0x40, 0x80)  # where a tuner picks its own node id when none is given
HOST_ID_LISTEN_S = 0.3  # how long the tuner listens for the heartbeats of the nodes on the bus
SDO_RESPONSE_TIMEOUT_S = 1.0  # canopen's default is 0.3 s
FAULT_REACTION_WAIT_S = 5.0  # how long a host waits for the drive's fault reaction (braking) to end
FAULT_REACTION_POLL_S = 0.02
_HEARTBEAT_OPERATIONAL = {name: code for code, name in NMT_STATES.items()}["OPERATIONAL"]
# the watchdog and the session command: refused (device state) while another host's session is open,
# and then the refusal names the session's owner
_SESSION_GUARDED = (bus.CONSUMER_HEARTBEAT_TIME.index, bus.SESSION_COMMAND.index)


class DriveError(RuntimeError):
    """The drive refused something or is in a state the host cannot work with."""


def check_node_id(node_id: int, what: str = "node id") -> int:
    """A CANopen node id, 1..127."""
    if not 1 <= node_id <= 127:
        raise ValueError(f"{what} must be 1..127 (got {node_id})")
    return node_id


# the answer each request of an expedited or segmented transfer expects (command specifier, bits 7..5)
_ANSWER_TO = {
    REQUEST_DOWNLOAD: RESPONSE_DOWNLOAD,
    REQUEST_UPLOAD: RESPONSE_UPLOAD,
    REQUEST_SEGMENT_DOWNLOAD: RESPONSE_SEGMENT_DOWNLOAD,
    REQUEST_SEGMENT_UPLOAD: RESPONSE_SEGMENT_UPLOAD,
}


class MatchingSdoClient(SdoClient):
    """canopen's SDO client that takes only the answer to its own request.

    Every client of a node shares the node's one SDO channel (``COB_SDO_RX`` / ``COB_SDO_TX`` + id):
    another tool talking to the same drive -- a second tuner reading whether a session is open, an
    observer -- gets its answers there too, and canopen takes the first frame on the channel as the
    answer. This client skips frames that cannot be the answer: another command specifier, or an
    initiate answer or abort that names another object than the transfer's. So a second tuner's reads
    (and the abort of its refused write) neither fail nor mislead the session that holds the drive.
    """

    def __init__(self, rx_cobid: int, tx_cobid: int, od) -> None:
        super().__init__(rx_cobid, tx_cobid, od)
        self._expected: tuple[int, bytes] | None = None  # answer's command specifier, transfer's object

    def request_response(self, sdo_request):
        command = sdo_request[0] & 0xE0
        if command in (REQUEST_DOWNLOAD, REQUEST_UPLOAD):
            self._expected = (_ANSWER_TO[command], bytes(sdo_request[1:4]))
        elif command in _ANSWER_TO and self._expected is not None:
            self._expected = (_ANSWER_TO[command], self._expected[1])
        else:
            self._expected = None  # block transfers and aborts: canopen's own handling
        return super().request_response(sdo_request)

    def read_response(self):
        if self._expected is None:
            return super().read_response()
        answer, multiplexer = self._expected
        deadline = time.monotonic() + self.RESPONSE_TIMEOUT
        while True:
            try:
                response = self.responses.get(block=True, timeout=max(0.0, deadline - time.monotonic()))
            except queue.Empty:
                raise canopen.SdoCommunicationError("No SDO response received") from None
            command, names_ours = response[0] & 0xE0, response[1:4] == multiplexer
            if command == RESPONSE_ABORTED and names_ours:
                (abort_code,) = struct.unpack_from("<L", response, 4)
                raise canopen.SdoAbortedError(abort_code)
            segment = answer in (RESPONSE_SEGMENT_UPLOAD, RESPONSE_SEGMENT_DOWNLOAD)  # names no object
            if command == answer and (segment or names_ours):
                return response
            # another client's answer on the shared channel: wait on for ours


class _HeartbeatIds(can.Listener):
    """The node ids whose heartbeat (11-bit ``COB_HEARTBEAT`` + 1..127, 1 byte) is heard."""

    def __init__(self) -> None:
        self.ids: set[int] = set()

    def on_message_received(self, msg: can.Message) -> None:
        node = msg.arbitration_id - bus.COB_HEARTBEAT
        if not msg.is_extended_id and 1 <= node <= 127 and len(msg.data) == 1:
            self.ids.add(node)


def choose_host_id(
    network: canopen.Network, target_node_id: int, listen_s: float = HOST_ID_LISTEN_S, rng=random
) -> int:
    """A free node id for this tuner: one of ``HOST_ID_RANGE`` at random that no node heard on the bus
    within `listen_s` uses (another tuner's heartbeat included) and that is not the target node.

    Random, so that two tuners started together rarely pick the same id even when neither heard the
    other yet."""
    heard = _HeartbeatIds()
    network.notifier.add_listener(heard)
    try:
        time.sleep(listen_s)
    finally:
        network.notifier.remove_listener(heard)
    free = [n for n in HOST_ID_RANGE if n not in heard.ids and n != target_node_id]
    if not free:
        raise DriveError(
            f"no free host node id in 0x{HOST_ID_RANGE[0]:02X}..0x{HOST_ID_RANGE[-1]:02X}: "
            "every one sends a heartbeat; give one with --host-id"
        )
    return rng.choice(free)


@dataclass(frozen=True)
class DriveState:
    state: str
    faults: tuple[str, ...]
    tick: int
    last_error: str


class DriveClient:
    """Node `node_id` on `network`, seen through the EDS.

    Parameters
    ----------
    network : canopen.Network
        Connected network.
    node_id : int
    eds : path of the EDS
    host_node_id : int, optional
        The host's own node id: its heartbeat is what the drive's watchdog (0x1016) watches. None:
        chosen by ``choose_host_id`` when the watchdog is armed (a client that only reads and writes
        parameters needs none).
    """

    def __init__(
        self,
        network: canopen.Network,
        node_id: int,
        eds: str | Path = DEFAULT_EDS,
        host_node_id: int | None = None,
    ) -> None:
        check_node_id(node_id)
        if host_node_id is not None:
            check_node_id(host_node_id, "the host id")
            if host_node_id == node_id:
                raise ValueError(f"the host id must differ from the drive's node id ({node_id})")
        self.network = network
        self.node_id = node_id
        self.host_node_id = host_node_id
        self.node = canopen.BaseNode402(node_id, str(eds))
        sdo = MatchingSdoClient(
            bus.COB_SDO_RX + node_id, bus.COB_SDO_TX + node_id, self.node.object_dictionary
        )
        self.node.sdo, self.node.sdo_channels = sdo, [sdo]
        # a busy bus (the 4 kHz stream) can queue an SDO answer behind many frames on a slow host
        sdo.RESPONSE_TIMEOUT = SDO_RESPONSE_TIMEOUT_S
        network.add_node(self.node)
        self._heartbeat_task = None
        self._seen = threading.Event()
        network.subscribe(bus.COB_HEARTBEAT + node_id, self._on_heartbeat)

    def _object(self, address: ObjectAddress) -> canopen.sdo.base.Variable:
        """The SDO variable at `address` (a standard or session object of ``contract.bus``)."""
        variable = self.node.sdo.get_variable(address.index, address.subindex)
        if variable is None:
            raise DriveError(f"the EDS has no object 0x{address.index:04X} sub {address.subindex}")
        return variable

    # ------------------------------------------------------------------ presence
    def _on_heartbeat(self, can_id: int, data: bytes, timestamp: float) -> None:
        self._seen.set()

    def wait_for_node(self, timeout_s: float = 2.0) -> None:
        """Wait for the node's boot-up or heartbeat; fall back to reading its device type."""
        if self._seen.wait(timeout_s):
            return
        try:
            self._object(bus.DEVICE_TYPE).raw  # noqa: B018 - a node without heartbeat still answers SDO
        except (canopen.SdoCommunicationError, canopen.SdoAbortedError):
            raise DriveError(
                f"no node {self.node_id} on the bus: no boot-up or heartbeat within {timeout_s:g} s "
                "and no SDO answer"
            ) from None

    def identity(self) -> dict[str, object]:
        """Device type, name, software version and the identity object."""
        read = self._read
        return {
            "device_type": int(read(bus.DEVICE_TYPE)),
            "device_name": str(read(bus.MANUFACTURER_DEVICE_NAME)),
            "software_version": str(read(bus.MANUFACTURER_SOFTWARE_VERSION)),
            "vendor_id": int(read(bus.IDENTITY_VENDOR_ID)),
            "product_code": int(read(bus.IDENTITY_PRODUCT_CODE)),
            "revision": int(read(bus.IDENTITY_REVISION)),
            "serial": int(read(bus.IDENTITY_SERIAL)),
        }

    def _read(self, address: ObjectAddress) -> object:
        return self._object(address).raw

    def check_device_type(self) -> None:
        """Raise DriveError unless the node is a CiA 402 servo drive (0x1000, one expedited read)."""
        device_type = int(self._read(bus.DEVICE_TYPE))
        if device_type != bus.DEVICE_TYPE_CIA402_SERVO:
            raise DriveError(
                f"node {self.node_id} is not a CiA 402 servo drive (device type 0x{device_type:08X})"
            )

    # ------------------------------------------------------------------ host heartbeat and watchdog
    def start_heartbeat(self, period_s: float = 0.05) -> None:
        """Send the host's heartbeat (operational) every `period_s`, from a thread of this process.

        Not with the bus's cyclic transmission: an adapter's hardware cyclic task, or a network
        hub's, keeps sending after the host process died, and the drive's watchdog would never see
        the host go silent.
        """
        self.stop_heartbeat()
        host_id = self.ensure_host_id()
        stop = threading.Event()

        def beat() -> None:
            while True:  # the first beat at once: the drive's watchdog starts with it
                # a full queue, a closing bus, any failure of one send: the next beat tries again (this
                # thread ends only with the host, or the drive's watchdog would act on a live host)
                with contextlib.suppress(Exception):
                    self.network.send_message(bus.COB_HEARTBEAT + host_id, [_HEARTBEAT_OPERATIONAL])
                if stop.wait(period_s):
                    return

        thread = threading.Thread(target=beat, name="host-heartbeat", daemon=True)
        thread.start()
        self._heartbeat_task = (stop, thread)

    def stop_heartbeat(self) -> None:
        if self._heartbeat_task is not None:
            stop, thread = self._heartbeat_task
            stop.set()
            thread.join(1.0)
            self._heartbeat_task = None

    def ensure_host_id(self) -> int:
        """The host's node id; chosen now (``choose_host_id``) if none was given."""
        if self.host_node_id is None:
            self.host_node_id = choose_host_id(self.network, self.node_id)
        return self.host_node_id

    def arm_watchdog(self, timeout_ms: int) -> None:
        """Make the drive watch the host's heartbeat (0x1016): silence for `timeout_ms` disables it."""
        host_id = self.ensure_host_id()
        value = bus.consumer_heartbeat_entry(host_id, int(timeout_ms))
        self._write_refusable(
            bus.CONSUMER_HEARTBEAT_TIME, value, f"arming the watchdog (0x1016) on host 0x{host_id:02X}"
        )

    def disarm_watchdog(self) -> None:
        self._write_refusable(bus.CONSUMER_HEARTBEAT_TIME, 0, "disarming the watchdog (0x1016)")

    def _write_refusable(self, address: ObjectAddress, value: int | float, what: str) -> None:
        """Write an object; a refusal raises DriveError with the drive's reason (0x2130 sub 4).

        The watchdog and session objects are refused while another host's session is open: the reason
        then comes from the owner (0x2100 sub 3, one frame), not the last-error text, whose segmented
        upload on the shared SDO channel would break a transfer of the session's owner."""
        try:
            self._object(address).raw = value
        except canopen.SdoAbortedError as error:
            guarded = address.index in _SESSION_GUARDED and error.code == ABORT_APPLICATION_DEVICE_STATE
            owner = self.session_owner() if guarded else None
            reason = f"a commissioning session of host 0x{owner:02X} is open" if owner else self.last_error()
            raise DriveError(f"the drive refused {what}: {reason} ({error})") from None

    # ------------------------------------------------------------------ parameters
    def _variable(self, name: str) -> canopen.sdo.base.Variable:
        group, _, field = name.partition(".")
        try:
            return self.node.sdo[group][field]
        except KeyError:
            raise DriveError(f"the drive has no parameter '{name}'") from None

    def get(self, name: str) -> float | int | str:
        """Read parameter `name` (``group.field``); choices come back as their names."""
        var = self._variable(name)
        raw = var.raw
        choices = parameter_choices(var.od)
        if choices:
            return choices.get(int(raw), int(raw))
        return raw

    def set(self, name: str, value: float | int | str) -> None:
        """Write parameter `name`; a refused write raises DriveError with the drive's reason."""
        var = self._variable(name)
        if isinstance(value, str):
            lookup = {text: code for code, text in parameter_choices(var.od).items()}
            if value not in lookup:
                raise DriveError(f"parameter '{name}' has no choice {value!r} (allowed: {', '.join(lookup)})")
            value = lookup[value]
        try:
            var.raw = value
        except canopen.SdoAbortedError as error:
            raise DriveError(f"the drive refused {name} = {value!r}: {self.last_error()} ({error})") from None

    def set_many(self, values: Mapping[str, float | int | str]) -> None:
        for name, value in values.items():
            self.set(name, value)

    def writable_names(self) -> list[str]:
        """Every writable parameter of the table, as ``group.field``."""
        names = []
        for index in self.node.object_dictionary:
            obj = self.node.object_dictionary[index]
            if index in bus.PARAMETER_INDICES and isinstance(obj, ODRecord):
                names += [f"{obj.name}.{sub.name}" for sub in obj.values() if sub.subindex and sub.writable]
        return names

    def read_all(self) -> dict[str, float | int | str]:
        """All writable parameters (the backup a session restores)."""
        return {name: self.get(name) for name in self.writable_names()}

    def motor_data(self) -> MotorData:
        """The drive's read-only motor and timing data: what a tool may know, nothing of the load."""
        return MotorData.from_parameters(
            {name: self._variable(name).raw for name in MotorData.PARAMETER_NAMES}
        )

    def save(self) -> None:
        """Store the parameters in the drive (0x1010 "save"); a refusal names the drive's reason."""
        self._write_refusable(bus.STORE_PARAMETERS, bus.STORE_SIGNATURE, "storing the parameters (0x1010)")

    def restore_defaults(self) -> None:
        """Restore the factory defaults (0x1011 "load")."""
        self._object(bus.RESTORE_DEFAULT_PARAMETERS).raw = bus.RESTORE_SIGNATURE

    # ------------------------------------------------------------------ session
    def open_session(self) -> None:
        """Open the commissioning session (the drive snapshots its parameters; its owner is the
        watchdog's producer, this host)."""
        self._write_refusable(
            bus.SESSION_COMMAND, bus.SESSION_CMD_OPEN, "opening the commissioning session (0x2100)"
        )

    def commit_session(self) -> None:
        self._object(bus.SESSION_COMMAND).raw = bus.SESSION_CMD_COMMIT

    def abort_session(self) -> None:
        """The drive restores the parameters it had when the session opened."""
        self._object(bus.SESSION_COMMAND).raw = bus.SESSION_CMD_ABORT

    def session_open(self) -> bool:
        return int(self._read(bus.SESSION_STATE)) == bus.SESSION_OPEN

    def session_owner(self) -> int | None:
        """The host node id that holds the open session (0x2100 sub 3; 0 when closed); None for a drive
        without the object."""
        try:
            return int.from_bytes(
                self.node.sdo.upload(bus.SESSION_OWNER.index, bus.SESSION_OWNER.subindex)[:1], "little"
            )
        except canopen.SdoAbortedError:
            return None

    def check_no_session(self) -> None:
        """Raise DriveError when another host's commissioning session is open on the drive."""
        if self.session_open():
            owner = self.session_owner()
            host = "another host" if owner is None else f"host 0x{owner:02X}"
            raise DriveError(f"node {self.node_id} is in a commissioning session of {host}")

    # ------------------------------------------------------------------ state and commands
    def status(self, with_text: bool = True) -> DriveState:
        """State, faults, tick and (`with_text`) the last-error text, a segmented upload: a tuner that
        does not hold the session yet reads without it."""
        bits = int(self._read(bus.DRIVE_STATUS_FAULTS))
        return DriveState(
            state=bus.DRIVE_STATE_NAMES[int(self._read(bus.DRIVE_STATUS_STATE))],
            faults=tuple(name for bit, name in bus.FAULT_NAMES.items() if bits & bit),
            tick=int(self._read(bus.DRIVE_STATUS_TICK)),
            last_error=str(self._read(bus.DRIVE_STATUS_LAST_ERROR)) if with_text else "",
        )

    def wait_fault_reaction_end(self, timeout_s: float = FAULT_REACTION_WAIT_S) -> DriveState:
        """The drive's state once its fault reaction has ended (state ``fault_reaction``: a fault is
        latched and the drive brakes to standstill before it disables; a fault reset is ignored
        meanwhile), read every 20 ms for up to `timeout_s`; the last state read if it still runs."""
        deadline = time.monotonic() + timeout_s
        status = self.status(with_text=False)
        while status.state == "fault_reaction" and time.monotonic() < deadline:
            time.sleep(FAULT_REACTION_POLL_S)
            status = self.status(with_text=False)
        return status

    def last_error(self) -> str:
        try:
            return str(self._read(bus.DRIVE_STATUS_LAST_ERROR))
        except (canopen.SdoCommunicationError, canopen.SdoAbortedError):
            return "no answer"

    def set_operational(self) -> None:
        self.node.nmt.state = "OPERATIONAL"

    def enable(self) -> None:
        """CiA 402 to OPERATION ENABLED (profile velocity mode)."""
        self._object(bus.MODES_OF_OPERATION).raw = bus.MODE_PROFILE_VELOCITY
        self._controlword_path([bus.CW_SHUTDOWN, bus.CW_SWITCH_ON, bus.CW_ENABLE_OPERATION])
        if self.status().state != "enabled":
            raise DriveError(f"the drive did not enable: {self.status()}")

    def disable(self) -> None:
        """CiA 402 to SWITCH ON DISABLED (power stage off)."""
        self._object(bus.CONTROLWORD).raw = bus.CW_DISABLE_VOLTAGE

    def reset_fault(self) -> None:
        """The CiA 402 fault reset: controlword bit 7 rising (0x00, then 0x80); the drive stays disabled."""
        self._controlword_path([bus.CW_DISABLE_VOLTAGE, bus.CW_FAULT_RESET, bus.CW_DISABLE_VOLTAGE])

    def clear_faults(self) -> DriveState:
        """The fault reset (after the fault reaction has ended), then the drive's state read back."""
        self.wait_fault_reaction_end()
        self.reset_fault()
        return self.status()

    def error_code(self) -> int:
        """The CiA 402 error code (0x603F; 0 when there is none)."""
        return int(self._read(bus.ERROR_CODE))

    def _controlword_path(self, words: list[int]) -> None:
        controlword = self._object(bus.CONTROLWORD)
        for word in words:
            controlword.raw = word

    def set_velocity(self, velocity_rad_s: float) -> float:
        """Target velocity (0x60FF, S300 units on the bus); returns the velocity commanded, rad/s."""
        units = velocity_to_bus(velocity_rad_s)
        self._object(bus.TARGET_VELOCITY).raw = units
        return velocity_from_bus(units)

    def velocity_actual(self) -> float:
        """The drive's velocity actual value (0x606C), rad/s."""
        return velocity_from_bus(int(self._read(bus.VELOCITY_ACTUAL_VALUE)))

    # ------------------------------------------------------------------ position modes (issue 14)
    def set_mode(self, mode: int) -> None:
        """Modes of operation (0x6060; ``bus.MODE_*``), confirmed by the display (0x6061). Entering a
        position mode while enabled holds the present position (bumpless)."""
        self._write_refusable(bus.MODES_OF_OPERATION, mode, f"mode {mode} (0x6060)")
        shown = int(self._read(bus.MODES_OF_OPERATION_DISPLAY))
        if shown != mode:
            raise DriveError(f"the drive shows mode {shown} (0x6061) after mode {mode} was written")

    def mode(self) -> int:
        """The mode the drive runs (0x6061)."""
        return int(self._read(bus.MODES_OF_OPERATION_DISPLAY))

    def set_jerk_limited(self, jerk_limited: bool) -> None:
        """Motion profile type (0x6086): 3 jerk-limited with the jerk of 0x60A4, 0 trapezoid."""
        self._write_refusable(bus.MOTION_PROFILE_TYPE, 3 if jerk_limited else 0, "the profile type (0x6086)")

    def statusword(self) -> int:
        return int(self._read(bus.STATUSWORD))

    def move_relative(self, distance_rad: float, timeout_s: float = 2.0) -> float:
        """Profile position (mode 1) set-point by the CiA 402 handshake: 0x607A, then the controlword
        with new set-point (bit 4), change set immediately (bit 5) and relative (bit 6); once the drive
        acknowledges (statusword bit 12), bit 4 back to 0. Returns the distance commanded (the bus's
        increments), rad. A refused target (outside the software limits or the travel window) raises
        DriveError with the drive's reason."""
        units = bus.position_to_bus(distance_rad)
        self._write_refusable(
            bus.TARGET_POSITION, units, f"the target position {distance_rad:g} rad (0x607A)"
        )
        base = bus.CW_ENABLE_OPERATION | bus.CW_CHANGE_SET_IMMEDIATELY | bus.CW_RELATIVE
        self._write_refusable(bus.CONTROLWORD, base | bus.CW_NEW_SET_POINT, "the new set-point (0x6040)")
        acknowledged = wait_until(
            lambda: bool(self.statusword() & bus.STATUS_SET_POINT_ACKNOWLEDGE), timeout_s
        )
        self._object(bus.CONTROLWORD).raw = base
        if not acknowledged:
            raise DriveError(f"the drive did not acknowledge the set-point within {timeout_s:g} s")
        return bus.position_from_bus(units)

    def target_reached(self) -> bool:
        """Statusword bit 10 (profile position: the move ended and the position is in its window)."""
        return bool(self.statusword() & bus.STATUS_TARGET_REACHED)

    def position_actual(self) -> float:
        """The position actual value (0x6064), rad."""
        return bus.position_from_bus(int(self._read(bus.POSITION_ACTUAL_VALUE)))

    def set_load_torque(self, torque_nm: float) -> None:
        """Apply the drive's diagnostic load torque at the load (0x2140 sub 1), Nm; 0 removes it.

        Bounded by the motor's peak torque (``load_torque_limit``); the drive clears it itself when it
        disables, faults or its host watchdog trips. A refusal raises DriveError with the reason."""
        self._write_refusable(bus.LOAD_TORQUE, float(torque_nm), f"the load torque {torque_nm:g} Nm (0x2140)")

    def load_torque(self) -> float:
        """The diagnostic load torque in force (0x2140 sub 1), Nm."""
        return float(self._read(bus.LOAD_TORQUE))

    def load_torque_limit(self) -> float:
        """The bound of the load torque, the motor's peak torque kt * i_max (0x2140 sub 2), Nm."""
        return float(self._read(bus.LOAD_TORQUE_LIMIT))

    def start_excitation(self) -> int:
        """Start the configured excitation; returns the tick of its first sample."""
        try:
            self._object(bus.EXCITATION_COMMAND).raw = 1  # start
        except canopen.SdoAbortedError as error:
            raise DriveError(f"the drive refused the excitation: {self.last_error()} ({error})") from None
        return int(self._read(bus.EXCITATION_START_TICK))

    def stop_excitation(self) -> None:
        self._object(bus.EXCITATION_COMMAND).raw = 0

    def excitation_running(self) -> bool:
        return bool(self._read(bus.EXCITATION_RUNNING))

    def excitation_end_reason(self) -> str:
        return bus.EXCITATION_END_NAMES[int(self._read(bus.EXCITATION_END_REASON))]

    def configure_stream(self, enabled: bool, decimation: int = 1) -> None:
        self._object(bus.STREAM_DECIMATION).raw = decimation
        self._object(bus.STREAM_ENABLE).raw = int(enabled)

    def stream_start_tick(self) -> int:
        """The tick of the stream's first sample since it was enabled (0x2120 sub 6)."""
        return int(self._read(bus.STREAM_START_TICK))

    def close(self) -> None:
        self.stop_heartbeat()
        self.network.unsubscribe(bus.COB_HEARTBEAT + self.node_id, self._on_heartbeat)
        self.network.nodes.pop(self.node_id, None)


def parameter_choices(od_variable: ODVariable) -> dict[int, str]:
    """A choice parameter's codes and names: the EDS has no field for them, so the drive lists them in the
    object's description as ``0=off, 1=lag1, ...`` (canopen's value descriptions, where present, win)."""
    if od_variable.value_descriptions:
        return dict(od_variable.value_descriptions)
    return {int(code): text for code, text in _CHOICE.findall(od_variable.description or "")}


_CHOICE = re.compile(r"(\d+)=([A-Za-z_][A-Za-z0-9_]*)")


def wait_until(predicate, timeout_s: float, poll_s: float = 0.01) -> bool:
    """Poll `predicate` until true or `timeout_s` passes."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(poll_s)
    return bool(predicate())
