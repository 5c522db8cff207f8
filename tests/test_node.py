"""Integration tests of the drive's CAN side: drive_emulator.node / emulator on python-can's virtual bus.

Every test runs a real drive (firmware thread + CANopen node) on a virtual bus of its own (a uuid
channel) and talks to it as a commissioning host would: ``canopen.BaseNode402`` with the committed EDS
(dbc/servostar-emu.eds), cantools with the committed DBC (dbc/servostar-emu.dbc), raw python-can frames
for the fuzzing, and a passive monitor bus that records every frame. The ``Bench`` fixture stops the
drives and shuts every bus and network down, also when a test fails.

The drives run paced at real time (the watchdog and heartbeat tests need wall-clock behaviour); the
numba kernel is compiled once and cached, so a drive starts in well under a second.
"""

from __future__ import annotations

import json
import logging
import os
import struct
import threading
import time
import tomllib
import uuid
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can
import canopen
import cantools
import numpy as np
import pytest
from can.interfaces.virtual import VirtualBus
from canopen.sdo.base import SdoVariable
from conftest import PLANTS
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st

from drive_emulator.contract import bus
from drive_emulator.contract.bus import DEVICE_TYPE_CIA402_SERVO, velocity_from_bus, velocity_to_bus
from drive_emulator.contract.excitation import EXCITATION_KINDS
from drive_emulator.contract.filters import FILTER_TYPES
from drive_emulator.contract.plant import load_plant, plant_from_dict
from drive_emulator.contract.resources import DBC_FILE, EDS_FILE
from drive_emulator.contract.stream import (
    COUNTER_MODULO,
    STREAM_SCALE_CURRENT,
    STREAM_SCALE_VELOCITY,
    decode_frames,
    frames_from_messages,
)
from drive_emulator.contract.timing import VELOCITY_LOOP_HZ
from drive_emulator.emulator import DriveEmulator, EmulatorRack
from drive_emulator.firmware import Firmware
from drive_emulator.object_dictionary import DEVICE_NAME, parameter_addresses
from drive_emulator.params import ParameterSpec, parameter_table

EDS = str(EDS_FILE)
DBC = DBC_FILE
PLANT = PLANTS / "montech-belt.toml"
RIGID_PLANT = PLANTS / "rigid-motor.toml"
NODE_ID = 1
HOST_ID = 0x7F
SDO_TIMEOUT_S = 2.0  # generous: the drive shares two CPUs with the host threads

TABLE = parameter_table(load_plant(PLANT))
SPECS = {spec.name: spec for spec in TABLE}
ADDRESS = parameter_addresses(TABLE)

# CiA 301 SDO abort codes
ABORT_NOT_IN_OD = 0x0602_0000
ABORT_NO_SUBINDEX = 0x0609_0011
ABORT_READONLY = 0x0601_0002
ABORT_WRITEONLY = 0x0601_0001
ABORT_LENGTH = 0x0607_0010
ABORT_INVALID_VALUE = 0x0609_0030
ABORT_TOO_HIGH = 0x0609_0031
ABORT_TOO_LOW = 0x0609_0032
ABORT_STORE = 0x0800_0020
ABORT_WRONG_STATE = 0x0800_0022

SAVE = 0x65766173  # "save"
LOAD = 0x64616F6C  # "load"
EMCY_OVERSPEED = 0x8400
EMCY_HEARTBEAT = 0x8130
STATE_CODE = {"disabled": 0, "enabled": 1, "fault": 2}  # 0x2130 sub1


# ---------------------------------------------------------------------------------------------- harness
class Monitor:
    """A passive bus handle on the channel that records every frame (a thread keeps its queue empty)."""

    def __init__(self, channel: str, keep: bool = True) -> None:
        self.bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
        self.keep = keep
        self.count = 0
        self._messages: list[can.Message] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="test-monitor", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            msg = self.bus.recv(0.02)
            if msg is None:
                continue
            with self._lock:
                self.count += 1
                if self.keep:
                    self._messages.append(msg)

    def messages(self) -> list[can.Message]:
        with self._lock:
            return list(self._messages)

    def wait(self, predicate: Callable[[can.Message], bool], count: int, timeout: float = 1.0) -> list:
        """The recorded frames matching `predicate`, once there are `count` of them (or after `timeout`)."""
        matching: list[can.Message] = []

        def enough() -> bool:
            matching[:] = [m for m in self.messages() if predicate(m)]
            return len(matching) >= count

        wait_for(enough, timeout)
        return matching

    def clear(self) -> None:
        with self._lock:
            self._messages.clear()

    def send(self, can_id: int, data: bytes) -> None:
        self.bus.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=False))

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self.bus.shutdown()


class Bench:
    """Everything on one virtual channel; ``close`` undoes it in reverse order, whatever failed."""

    def __init__(self, tmp_path: Path) -> None:
        self.tmp_path = tmp_path
        self.channel = f"test-node-{uuid.uuid4()}"
        self._cleanups: list[Callable[[], None]] = []

    def bus(self) -> can.BusABC:
        bus = can.Bus(interface="virtual", channel=self.channel, receive_own_messages=False)
        self._cleanups.append(bus.shutdown)
        return bus

    def monitor(self, keep: bool = True) -> Monitor:
        monitor = Monitor(self.channel, keep)
        self._cleanups.append(monitor.close)
        return monitor

    def host(self, *node_ids: int) -> tuple[canopen.Network, list[canopen.BaseNode402]]:
        network = canopen.Network()
        network.connect(interface="virtual", channel=self.channel)
        self._cleanups.append(network.disconnect)
        nodes = []
        for node_id in node_ids or (NODE_ID,):
            node = canopen.BaseNode402(node_id, EDS)
            network.add_node(node)
            node.sdo.RESPONSE_TIMEOUT = SDO_TIMEOUT_S
            nodes.append(node)
        return network, nodes

    def drive(
        self,
        node_id: int = NODE_ID,
        plant: Path = PLANT,
        param_file: Path | None = None,
        pacing: str | float = "realtime",
    ) -> DriveEmulator:
        if param_file is None:
            param_file = self.tmp_path / f"node{node_id}.params.json"
        drive = DriveEmulator.from_plant_file(plant, node_id=node_id, param_file=param_file)
        bus = self.bus()
        drive.start(bus, pacing=pacing)
        self._cleanups.append(drive.stop)
        return drive

    def rack(self, axes: list[DriveEmulator], pacing: str | float = "realtime") -> EmulatorRack:
        rack = EmulatorRack(axes)
        bus = self.bus()
        rack.start(bus, pacing)
        self._cleanups.append(rack.stop)
        return rack

    def close(self) -> None:
        errors = []
        for cleanup in reversed(self._cleanups):
            try:
                cleanup()
            except Exception as error:  # noqa: BLE001 - run every cleanup, report afterwards
                errors.append(error)
        self._cleanups.clear()
        if errors:
            raise errors[0]


@dataclass
class Rig:
    bench: Bench
    monitor: Monitor
    network: canopen.Network
    node: canopen.BaseNode402
    drive: DriveEmulator

    @property
    def firmware(self) -> Firmware:
        return self.drive.firmware


@pytest.fixture(autouse=True)
def fast_and_quiet(monkeypatch):
    """Notifier threads that notice a stop within 50 ms (canopen's default cycle is 1 s, which makes
    every teardown wait a second), and no BaseNode402 warning on every statusword read that no TPDO
    carries it (the tests use SDO on purpose)."""
    monkeypatch.setattr(canopen.Network, "NOTIFIER_CYCLE", 0.05)
    p402 = logging.getLogger("canopen.profiles.p402")
    level = p402.level
    p402.setLevel(logging.ERROR)
    yield
    p402.setLevel(level)


@pytest.fixture
def bench(tmp_path: Path):
    bench = Bench(tmp_path)
    try:
        yield bench
    finally:
        bench.close()


@pytest.fixture
def rig(bench: Bench) -> Rig:
    """Monitor first (it sees the boot-up), then the host, then the drive (montech-belt, node 1)."""
    monitor = bench.monitor()
    network, (node,) = bench.host()
    drive = bench.drive()
    return Rig(bench, monitor, network, node, drive)


# ---------------------------------------------------------------------------------------------- helpers
def wait_for(predicate: Callable[[], Any], timeout: float, interval: float = 0.005) -> bool:
    """Poll `predicate` until it is truthy or `timeout` s passed; return whether it became truthy."""
    end = time.monotonic() + timeout
    while True:
        if predicate():
            return True
        if time.monotonic() > end:
            return False
        time.sleep(interval)


def entry(node: canopen.RemoteNode, index: int, subindex: int = 0) -> SdoVariable:
    obj = node.sdo[index]
    return obj if isinstance(obj, SdoVariable) else obj[subindex]


def read(node: canopen.RemoteNode, index: int, subindex: int = 0) -> Any:
    return entry(node, index, subindex).raw


def write(node: canopen.RemoteNode, index: int, subindex: int, value: Any) -> None:
    entry(node, index, subindex).raw = value


def read_param(node: canopen.RemoteNode, name: str) -> Any:
    address = ADDRESS[name]
    return read(node, address.index, address.subindex)


def write_param(node: canopen.RemoteNode, name: str, value: Any) -> None:
    """Write a table value (a choice by name) through SDO."""
    spec = SPECS[name]
    raw = spec.choices.index(value) if spec.kind is str else value
    address = ADDRESS[name]
    write(node, address.index, address.subindex, raw)


def abort_code(action: Callable[[], Any]) -> int:
    with pytest.raises(canopen.SdoAbortedError) as info:
        action()
    return info.value.code


def same_value(spec: ParameterSpec, bus_value: Any, table_value: Any) -> bool:
    """Whether an SDO value equals a table value: choice position, exact int, REAL32-rounded float."""
    if spec.kind is str:
        return bus_value == spec.choices.index(table_value)
    if spec.kind is int:
        return bus_value == table_value
    return np.float32(bus_value) == np.float32(table_value)


def last_error(node: canopen.RemoteNode) -> str:
    return read(node, 0x2130, 4)


def wait_emcy(node: canopen.RemoteNode, code: int, timeout: float, since: int = 0) -> canopen.emcy.EmcyError:
    """The first EMCY `code` in the host's EMCY log after entry `since`, waiting up to `timeout` s.

    Polls ``node.emcy.log`` rather than ``emcy.wait``: wait() only sees EMCYs that arrive after it was
    entered, and the drive may be faster than the test thread."""
    found: list[canopen.emcy.EmcyError] = []

    def seen() -> bool:
        found[:] = [e for e in node.emcy.log[since:] if e.code == code]
        return bool(found)

    assert wait_for(seen, timeout), f"no EMCY 0x{code:04X} within {timeout} s (log: {node.emcy.log})"
    return found[0]


def enable(node: canopen.BaseNode402) -> None:
    node.state = "OPERATION ENABLED"


def start_prbs(node: canopen.BaseNode402, amplitude: float = 1.0) -> None:
    """Enable the drive and start a small PRBS at the velocity command through SDO."""
    write_param(node, "excitation.kind", "prbs")
    write_param(node, "excitation.amplitude", amplitude)
    enable(node)
    write(node, 0x2110, 1, 1)
    assert read(node, 0x2110, 2) == 1, "the PRBS did not start"


def other_value(spec: ParameterSpec, current: Any) -> Any:
    """A valid value different from `current`: the next choice, or the maximum (the minimum if at it)."""
    if spec.kind is str:
        return spec.choices[(spec.choices.index(current) + 1) % len(spec.choices)]
    value = spec.maximum if current != spec.maximum else spec.minimum
    return int(value) if spec.kind is int else float(value)


# ---------------------------------------------------------------------------------------------- 1. table
def test_every_parameter_reads_the_firmware_value(rig: Rig) -> None:
    assert parameter_addresses(rig.firmware.params.specs) == ADDRESS
    for spec in rig.firmware.params.specs:
        value = read_param(rig.node, spec.name)
        assert same_value(spec, value, rig.firmware.get(spec.name)), (spec.name, value)


def test_every_writable_parameter_is_written_through_sdo(rig: Rig) -> None:
    writable = [spec for spec in rig.firmware.params.specs if spec.writable]
    assert len(writable) > 50
    for spec in writable:
        before = rig.firmware.get(spec.name)
        new = other_value(spec, before)
        assert new != before
        if spec.name == "limits.position_max":  # min <= max is kept: the min written before goes back
            rig.firmware.set_parameter("limits.position_min", rig.firmware.params.spec(spec.name).minimum)
        write_param(rig.node, spec.name, new)
        after = rig.firmware.get(spec.name)
        if spec.kind is float:
            assert np.float32(after) == np.float32(new), spec.name
            assert after == pytest.approx(new, rel=1e-7), spec.name  # the value meant, not REAL32 noise
        else:
            assert after == new, spec.name
        assert same_value(spec, read_param(rig.node, spec.name), new), spec.name


def test_read_only_parameters_refuse_writes(rig: Rig) -> None:
    read_only = [spec for spec in rig.firmware.params.specs if not spec.writable]
    assert {"motor.J", "encoder.counts", "velocity_loop.rate_hz"} <= {spec.name for spec in read_only}
    for spec in read_only:
        before = rig.firmware.get(spec.name)
        address = ADDRESS[spec.name]
        value = int(before) + 1 if spec.kind is int else float(before) * 2.0
        code = abort_code(lambda a=address, v=value: write(rig.node, a.index, a.subindex, v))
        assert code == ABORT_READONLY, (spec.name, hex(code))
        assert rig.firmware.get(spec.name) == before
        assert same_value(spec, read_param(rig.node, spec.name), before)


# ---------------------------------------------------------------------------------------------- 2. aborts
def test_abort_codes_of_unknown_objects_and_access(rig: Rig) -> None:
    node, fw = rig.node, rig.firmware
    assert abort_code(lambda: node.sdo.upload(0x5FFF, 0)) == ABORT_NOT_IN_OD
    assert abort_code(lambda: node.sdo.download(0x5FFF, 0, b"\x00\x00\x00\x00")) == ABORT_NOT_IN_OD
    assert abort_code(lambda: node.sdo.upload(0x2000, 0x7F)) == ABORT_NO_SUBINDEX
    j_before = fw.get("motor.J")
    assert abort_code(lambda: write_param(node, "motor.J", 1e-3)) == ABORT_READONLY
    assert fw.get("motor.J") == j_before
    assert abort_code(lambda: read(node, 0x2100, 1)) == ABORT_WRITEONLY
    assert abort_code(lambda: read(node, 0x2110, 1)) == ABORT_WRITEONLY
    kp = fw.get("velocity_loop.Kp")
    assert abort_code(lambda: node.sdo.download(0x2000, 1, b"\x01\x02")) == ABORT_LENGTH
    assert abort_code(lambda: node.sdo.download(0x2000, 1, b"\x01\x02\x03\x04\x05\x06")) == ABORT_LENGTH
    assert fw.get("velocity_loop.Kp") == kp
    assert np.float32(read_param(node, "velocity_loop.Kp")) == np.float32(kp)


def test_abort_codes_of_refused_values_name_the_parameter(rig: Rig) -> None:
    node, fw = rig.node, rig.firmware
    kp = fw.get("velocity_loop.Kp")
    assert abort_code(lambda: write_param(node, "velocity_loop.Kp", 1000.0)) == ABORT_TOO_HIGH
    assert fw.get("velocity_loop.Kp") == kp
    assert "velocity_loop.Kp" in last_error(node)
    assert "range" in last_error(node)

    assert abort_code(lambda: write_param(node, "limits.overspeed", -1.0)) == ABORT_TOO_LOW
    assert abort_code(lambda: write_param(node, "velocity_loop.Kp", -1.0)) == ABORT_TOO_LOW
    assert fw.get("velocity_loop.Kp") == kp
    assert "velocity_loop.Kp" in last_error(node)
    assert np.float32(read_param(node, "velocity_loop.Kp")) == np.float32(kp)

    kind_address = ADDRESS["excitation.kind"]
    code = abort_code(lambda: write(node, kind_address.index, kind_address.subindex, len(EXCITATION_KINDS)))
    assert code == ABORT_INVALID_VALUE
    assert fw.get("excitation.kind") == "off"
    assert "excitation.kind" in last_error(node)
    type_address = ADDRESS["filter3.type"]
    assert (
        abort_code(lambda: write(node, type_address.index, type_address.subindex, 255)) == ABORT_INVALID_VALUE
    )
    assert fw.get("filter3.type") == "off"
    assert "filter3.type" in last_error(node)

    assert abort_code(lambda: write(node, 0x2120, 2, 3)) == ABORT_INVALID_VALUE
    assert read(node, 0x2120, 2) == 1
    assert "decimation" in last_error(node)
    assert abort_code(lambda: write(node, 0x6060, 0, 2)) == ABORT_INVALID_VALUE  # vl: not in 0x6502
    assert read(node, 0x6061, 0) == 3


def test_abort_code_of_excitation_settings_while_exciting(rig: Rig) -> None:
    node, fw = rig.node, rig.firmware
    start_prbs(node)
    assert fw.exciting
    code = abort_code(lambda: write_param(node, "excitation.kind", "chirp"))
    assert code == ABORT_WRONG_STATE
    assert fw.get("excitation.kind") == "prbs"
    assert read_param(node, "excitation.kind") == EXCITATION_KINDS.index("prbs")
    assert "excitation.kind" in last_error(node)
    assert abort_code(lambda: write_param(node, "excitation.amplitude", 2.0)) == ABORT_WRONG_STATE
    assert fw.get("excitation.amplitude") == 1.0
    assert "excitation.amplitude" in last_error(node)
    assert fw.exciting  # a refused write does not disturb the running excitation
    write_param(node, "velocity_loop.Kp", 0.06)  # the loop's own settings stay writable
    assert fw.get("velocity_loop.Kp") == 0.06
    write(node, 0x2110, 1, 0)
    assert read(node, 0x2110, 2) == 0
    write_param(node, "excitation.kind", "chirp")  # and the excitation settings again once stopped
    assert fw.get("excitation.kind") == "chirp"


# ---------------------------------------------------------------------------------------------- 3. name
def test_device_name_by_segmented_upload(rig: Rig) -> None:
    assert len(DEVICE_NAME) > 4
    rig.monitor.clear()
    assert rig.node.sdo[0x1008].raw == DEVICE_NAME
    assert rig.node.sdo.upload(0x1008, 0) == DEVICE_NAME.encode("ascii")
    assert read(rig.node, 0x1000) == DEVICE_TYPE_CIA402_SERVO
    n_segments = -(-len(DEVICE_NAME) // 7)
    responses = rig.monitor.wait(lambda m: m.arbitration_id == 0x580 + NODE_ID, 2 * (1 + n_segments) + 1)
    initiate = [m for m in responses if m.data[1:4] == bytes([0x08, 0x10, 0x00])]
    assert len(initiate) == 2
    assert initiate[0].data[0] & 0xE0 == 0x40 and not initiate[0].data[0] & 0x02  # segmented, not expedited
    assert struct.unpack_from("<I", initiate[0].data, 4)[0] == len(DEVICE_NAME)
    segments = [m for m in responses if m.data[0] & 0xE0 == 0x00]
    assert len(segments) == 2 * n_segments
    assert segments[n_segments - 1].data[0] & 0x01  # the last segment says so
    assert b"".join(bytes(m.data[1:]) for m in segments[:n_segments]).startswith(DEVICE_NAME.encode())


# ---------------------------------------------------------------------------------------------- 4. CiA 402
def test_cia402_state_machine_and_target_velocity(rig: Rig) -> None:
    node, fw = rig.node, rig.firmware
    assert node.state == "SWITCH ON DISABLED"
    assert read(node, 0x6061) == 3  # profile velocity
    node.state = "OPERATION ENABLED"
    assert fw.status().state == "enabled"
    assert read(node, 0x2130, 1) == STATE_CODE["enabled"]
    assert read(node, 0x6041) & 0x6F == 0x27

    target = velocity_to_bus(30.0)
    write(node, 0x60FF, 0, target)
    assert read(node, 0x60FF) == target
    tolerance = max(2, round(0.02 * target))

    def settled() -> bool:  # 0x606C on target, and the last 50 ms of the recorder too (past the overshoot)
        recent = fw.recorder.snapshot(200).v
        near = np.abs(recent - velocity_from_bus(target)) <= 0.02 * velocity_from_bus(target)
        return abs(read(node, 0x606C) - target) <= tolerance and bool(np.all(near))

    assert wait_for(settled, timeout=3.0), (read(node, 0x606C), target)
    assert wait_for(lambda: read(node, 0x6041) & (1 << 10), timeout=2.0)  # target reached

    node.state = "SWITCH ON DISABLED"
    assert fw.status().state == "disabled"
    assert read(node, 0x2130, 1) == STATE_CODE["disabled"]
    assert node.state == "SWITCH ON DISABLED"


def test_target_velocity_beyond_the_limit_is_refused(rig: Rig) -> None:
    limit = float(rig.firmware.get("limits.velocity"))
    assert read(rig.node, 0x607F) == velocity_to_bus(limit)
    too_fast = velocity_to_bus(limit) + 10
    assert abort_code(lambda: write(rig.node, 0x60FF, 0, too_fast)) == ABORT_TOO_HIGH
    assert abort_code(lambda: write(rig.node, 0x60FF, 0, -too_fast)) == ABORT_TOO_LOW
    assert read(rig.node, 0x60FF) == 0


# ---------------------------------------------------------------------------------------------- 5. heartbeat
def test_boot_up_then_heartbeats_at_the_producer_period(rig: Rig) -> None:
    assert read(rig.node, 0x1017) == 100
    time.sleep(1.15)
    frames = [m for m in rig.monitor.messages() if m.arbitration_id == 0x700 + NODE_ID]
    assert frames, "no boot-up or heartbeat"
    assert list(frames[0].data) == [0x00], "the first NMT error-control frame must be the boot-up"
    beats = [m.timestamp for m in frames[1:] if list(m.data) == [0x7F]]
    assert len(beats) == len(frames) - 1, [bytes(m.data) for m in frames]
    window = [t for t in beats if beats[0] <= t < beats[0] + 1.0]
    assert 7 <= len(window) <= 13, len(window)
    assert 0.07 <= float(np.median(np.diff(beats))) <= 0.13

    write(rig.node, 0x1017, 0, 50)
    rig.monitor.clear()
    time.sleep(0.55)
    beats = [m.timestamp for m in rig.monitor.messages() if m.arbitration_id == 0x700 + NODE_ID]
    window = [t for t in beats if beats[0] <= t < beats[0] + 0.5]
    assert 7 <= len(window) <= 13, len(window)


# ---------------------------------------------------------------------------------------------- 6. EMCY
def test_overspeed_sends_emcy_and_fault_reset_clears_it(rig: Rig) -> None:
    node, fw = rig.node, rig.firmware
    write_param(node, "limits.overspeed", 5.0)
    node.state = "OPERATION ENABLED"
    write(node, 0x60FF, 0, velocity_to_bus(20.0))
    emcy = wait_emcy(node, EMCY_OVERSPEED, timeout=3.0)
    assert emcy.register & 0x01 and emcy.register & (1 << 5)
    assert fw.status().state == "fault" and "overspeed" in fw.status().faults
    assert read(node, 0x1001) == emcy.register != 0
    assert read(node, 0x603F) == EMCY_OVERSPEED
    assert read(node, 0x2130, 1) == STATE_CODE["fault"]
    assert read(node, 0x2130, 2) & bus.FAULT_OVERSPEED
    assert node.state == "FAULT"
    write(node, 0x6040, 0, 0x0F)  # enable operation is ignored in FAULT
    assert node.state == "FAULT" and fw.status().state == "fault"

    # the motor still coasts above 5 rad/s (no friction): raise the threshold before resetting
    write(node, 0x60FF, 0, 0)
    write_param(node, "limits.overspeed", 400.0)
    n_log = len(node.emcy.log)
    node.state = "SWITCH ON DISABLED"  # controlword 0x80: rising edge of bit 7
    wait_emcy(node, 0x0000, timeout=2.0, since=n_log)
    assert node.emcy.active == []
    assert fw.status().state == "disabled" and fw.status().faults == ()
    assert read(node, 0x1001) == 0
    assert read(node, 0x603F) == 0
    assert node.state == "SWITCH ON DISABLED"
    node.state = "OPERATION ENABLED"  # enabling works again
    assert fw.status().state == "enabled"


# ---------------------------------------------------------------------------------------------- 7. store
def test_store_and_restore_parameters(bench: Bench) -> None:
    param_file = bench.tmp_path / "stored" / "axis1.params.json"
    network, (node,) = bench.host()
    drive = bench.drive(param_file=param_file)
    default_kp = SPECS["velocity_loop.Kp"].default
    write_param(node, "velocity_loop.Kp", 0.123)
    write_param(node, "filter1.type", "notch")
    assert not param_file.exists()
    assert abort_code(lambda: write(node, 0x1010, 1, 0x12345678)) == ABORT_STORE
    assert not param_file.exists()
    write(node, 0x1010, 1, SAVE)
    stored = json.loads(param_file.read_text())
    assert stored["parameters"]["velocity_loop.Kp"] == 0.123
    assert stored["parameters"]["filter1.type"] == "notch"
    assert stored["node_id"] == NODE_ID
    assert "motor.J" not in stored["parameters"]  # only the tunable parameters are stored

    drive.stop()
    drive = bench.drive(param_file=param_file)
    assert drive.firmware.get("velocity_loop.Kp") == 0.123
    assert np.float32(read_param(node, "velocity_loop.Kp")) == np.float32(0.123)
    assert read_param(node, "filter1.type") == FILTER_TYPES.index("notch")

    assert abort_code(lambda: write(node, 0x1011, 1, SAVE)) == ABORT_STORE
    assert drive.firmware.get("velocity_loop.Kp") == 0.123
    write(node, 0x1011, 1, LOAD)
    assert drive.firmware.get("velocity_loop.Kp") == default_kp
    assert drive.firmware.get("filter1.type") == "off"
    assert np.float32(read_param(node, "velocity_loop.Kp")) == np.float32(default_kp)
    restored = json.loads(param_file.read_text())
    assert restored["parameters"]["velocity_loop.Kp"] == default_kp
    assert restored["parameters"] == {s.name: s.default for s in TABLE if s.writable}
    assert sorted(p.name for p in param_file.parent.iterdir()) == [param_file.name]  # no temp files left


def test_nmt_reset_node_reloads_the_stored_parameters(rig: Rig) -> None:
    node, fw = rig.node, rig.firmware
    write_param(node, "velocity_loop.Kp", 0.3)
    write(node, 0x1010, 1, SAVE)
    write_param(node, "velocity_loop.Kp", 0.4)
    node.state = "OPERATION ENABLED"
    rig.monitor.clear()
    node.nmt.send_command(0x81)  # reset node
    assert wait_for(lambda: fw.get("velocity_loop.Kp") == 0.3, timeout=1.0), fw.get("velocity_loop.Kp")
    assert fw.status().state == "disabled"
    assert wait_for(
        lambda: any(list(m.data) == [0] for m in rig.monitor.messages() if m.arbitration_id == 0x701), 1.0
    )
    assert node.state == "SWITCH ON DISABLED"


def test_nmt_reset_node_without_stored_parameters_restores_the_defaults(rig: Rig) -> None:
    assert not rig.drive.param_file.exists()
    write_param(rig.node, "velocity_loop.Kp", 0.3)
    rig.node.nmt.send_command(0x81)
    default = SPECS["velocity_loop.Kp"].default
    booted = wait_for(lambda: rig.drive.node.nmt_state == "PRE-OPERATIONAL", timeout=1.0)
    assert booted and wait_for(lambda: rig.firmware.get("velocity_loop.Kp") == default, timeout=1.0), (
        f"Kp is {rig.firmware.get('velocity_loop.Kp')} after the reset, not the default {default}"
    )


# ---------------------------------------------------------------------------------------------- 8. watchdog
def configure_host_heartbeat(network: canopen.Network, node: canopen.RemoteNode, timeout_ms: int = 200):
    task = network.send_periodic(0x700 + HOST_ID, [0x05], 0.05)
    entry_value = (HOST_ID << 16) | timeout_ms
    write(node, 0x1016, 1, entry_value)
    assert read(node, 0x1016, 1) == entry_value
    return task


def test_host_heartbeat_loss_stops_the_excitation(rig: Rig) -> None:
    node, fw = rig.node, rig.firmware
    task = configure_host_heartbeat(rig.network, node)
    try:
        start_prbs(node)
        time.sleep(0.5)  # heartbeats every 50 ms keep the 200 ms watchdog quiet
        assert fw.exciting and fw.status().state == "enabled"
        n_log = len(node.emcy.log)
    finally:
        task.stop()
    stopped_at = time.monotonic()
    assert wait_for(lambda: not fw.exciting, timeout=0.6), "the excitation still runs 600 ms after the loss"
    reaction = time.monotonic() - stopped_at
    assert reaction > 0.1, f"the watchdog fired {reaction:.3f} s after the last heartbeat (timeout 200 ms)"
    emcy = wait_emcy(node, EMCY_HEARTBEAT, timeout=1.0, since=n_log)
    assert emcy.register & 0x01 and emcy.register & (1 << 4)
    # the fault reaction holds the standstill for 10 ms before it disables (test_fault_reaction.py)
    assert wait_for(lambda: fw.status().state == "fault", timeout=1.0)
    status = fw.status()
    assert status.state == "fault" and status.faults == ("host_heartbeat_lost",)
    assert status.excitation_end == "stopped"
    assert read(node, 0x2110, 2) == 0
    assert read(node, 0x2130, 1) == STATE_CODE["fault"]
    assert read(node, 0x2130, 2) == bus.FAULT_HOST_HEARTBEAT
    assert node.state == "FAULT"
    assert abort_code(lambda: write(node, 0x2110, 1, 1)) == ABORT_WRONG_STATE  # cannot restart it


def test_no_watchdog_reaction_while_idle(rig: Rig) -> None:
    task = configure_host_heartbeat(rig.network, rig.node)
    time.sleep(0.15)
    task.stop()
    time.sleep(0.4)  # the heartbeat is lost, but the drive is disabled, not exciting, no session open
    assert rig.firmware.status().state == "disabled"
    assert all(e.code != EMCY_HEARTBEAT for e in rig.node.emcy.log)


def session_changes(node: canopen.RemoteNode) -> None:
    write_param(node, "velocity_loop.Kp", 0.2)
    write_param(node, "filter2.type", "notch")
    write_param(node, "filter2.fN", 320.0)
    write_param(node, "filter2.Dz", 0.05)


SESSION_PARAMS = ("velocity_loop.Kp", "filter2.type", "filter2.fN", "filter2.Dz")
SESSION_NEW = {"velocity_loop.Kp": 0.2, "filter2.type": "notch", "filter2.fN": 320.0, "filter2.Dz": 0.05}


@pytest.fixture
def host_heartbeat(rig: Rig):
    """The watchdog armed on HOST_ID (200 ms) and that host's heartbeat running (50 ms) during the test."""
    task = configure_host_heartbeat(rig.network, rig.node)
    yield task
    task.stop()


def test_commissioning_session_abort_and_commit(rig: Rig, host_heartbeat) -> None:
    node, fw = rig.node, rig.firmware
    before = {name: fw.get(name) for name in SESSION_PARAMS}
    assert read(node, 0x2100, 2) == 0
    assert abort_code(lambda: write(node, 0x2100, 1, 2)) == ABORT_WRONG_STATE  # commit without a session
    assert abort_code(lambda: write(node, 0x2100, 1, 4)) == ABORT_INVALID_VALUE

    write(node, 0x2100, 1, 1)
    assert read(node, 0x2100, 2) == 1
    session_changes(node)
    assert {name: fw.get(name) for name in SESSION_PARAMS} == SESSION_NEW
    assert fw.params.filter_spec(2).type == "notch"
    write(node, 0x2100, 1, 3)  # abort
    assert read(node, 0x2100, 2) == 0
    assert {name: fw.get(name) for name in SESSION_PARAMS} == before
    assert np.float32(read_param(node, "velocity_loop.Kp")) == np.float32(before["velocity_loop.Kp"])
    assert fw.params.filter_spec(2).type == "off"

    write(node, 0x2100, 1, 1)
    session_changes(node)
    write(node, 0x2100, 1, 2)  # commit
    assert read(node, 0x2100, 2) == 0
    assert {name: fw.get(name) for name in SESSION_PARAMS} == SESSION_NEW
    assert abort_code(lambda: write(node, 0x2100, 1, 3)) == ABORT_WRONG_STATE  # nothing left to abort
    assert {name: fw.get(name) for name in SESSION_PARAMS} == SESSION_NEW


def test_a_host_still_beating_is_not_lost_while_a_slow_store_holds_the_drive_up(rig, monkeypatch) -> None:
    """The firmware thread is the drive's receiver: while a store to a slow disk holds it up (0.5 s, beyond
    the 200 ms watchdog), the host's heartbeats wait unread, behind foreign frames; they are not a lost
    host."""
    node, fw = rig.node, rig.firmware
    task = configure_host_heartbeat(rig.network, node)
    try:
        start_prbs(node)
        time.sleep(0.3)
        assert fw.exciting
        real_fsync = os.fsync
        monkeypatch.setattr("drive_emulator.node.os.fsync", lambda fd: (time.sleep(0.5), real_fsync(fd)))
        saving = threading.Thread(target=write, args=(node, 0x1010, 1, SAVE))
        saving.start()
        time.sleep(0.3)
        for _ in range(400):  # foreign traffic queued with the heartbeats: more than one read's batch
            rig.network.send_message(0x123, b"\x00")
        saving.join(5)
        time.sleep(0.4)
        assert fw.exciting and fw.status().faults == (), fw.status().faults
    finally:
        task.stop()


def test_session_is_restored_when_the_host_heartbeat_stops(rig: Rig) -> None:
    node, fw = rig.node, rig.firmware
    before = {name: fw.get(name) for name in SESSION_PARAMS}
    task = configure_host_heartbeat(rig.network, node)
    try:
        write(node, 0x2100, 1, 1)
        session_changes(node)
        time.sleep(0.4)
        assert {name: fw.get(name) for name in SESSION_PARAMS} == SESSION_NEW
        assert read(node, 0x2100, 2) == 1
        n_log = len(node.emcy.log)
    finally:
        task.stop()
    restored = lambda: {name: fw.get(name) for name in SESSION_PARAMS} == before  # noqa: E731
    assert wait_for(restored, timeout=0.6), {name: fw.get(name) for name in SESSION_PARAMS}
    assert read(node, 0x2100, 2) == 0
    wait_emcy(node, EMCY_HEARTBEAT, timeout=1.0, since=n_log)
    assert fw.status().faults == ("host_heartbeat_lost",)
    assert np.float32(read_param(node, "velocity_loop.Kp")) == np.float32(before["velocity_loop.Kp"])


# ---------------------------------------------------------------------------------------------- 9. DBC
def test_dbc_decodes_every_frame_and_the_stream_matches_the_recorder(rig: Rig) -> None:
    node, fw, db = rig.node, rig.firmware, cantools.database.load_file(DBC)
    node.state = "OPERATION ENABLED"
    write(node, 0x60FF, 0, velocity_to_bus(20.0))
    start_prbs(node, amplitude=2.0)
    rig.network.nmt.send_command(0x01)  # NMT start, all nodes
    assert wait_for(lambda: node.nmt.state == "OPERATIONAL", timeout=1.0)
    assert rig.drive.node.nmt_state == "OPERATIONAL"
    tick_before = read(node, 0x2130, 3)
    write(node, 0x2120, 1, 1)
    start_tick = read(node, 0x2120, 6)  # the tick of the first streamed sample
    assert start_tick >= tick_before
    time.sleep(0.6)
    write(node, 0x2120, 1, 0)
    frames_sent = read(node, 0x2120, 4)
    assert read(node, 0x2120, 5) == 0  # no send buffer overflow
    time.sleep(0.1)
    messages = rig.monitor.messages()

    ids = {m.arbitration_id for m in messages}
    known = {message.frame_id for message in db.messages}
    assert ids <= known, sorted(hex(i) for i in ids - known)
    assert {0x181, 0x281, 0x581, 0x601, 0x701} <= ids
    for msg in messages:
        decoded = db.decode_message(msg.arbitration_id, msg.data)
        assert decoded, hex(msg.arbitration_id)
    heartbeats = [db.decode_message(0x701, m.data)["NmtState"] for m in messages if m.arbitration_id == 0x701]
    assert "operational" in [str(state) for state in heartbeats]
    tpdo1 = [db.decode_message(0x181, m.data) for m in messages if m.arbitration_id == 0x181]
    assert tpdo1[-1]["Statusword"] & 0x6F == 0x27

    stream_messages = [m for m in messages if m.arbitration_id == 0x281]
    payload = frames_from_messages(messages, NODE_ID)
    assert payload.shape == (len(stream_messages), 8)
    assert 0.8 * 0.6 * VELOCITY_LOOP_HZ < len(stream_messages) <= frames_sent
    counter0 = int(payload[0].view("<u8")[0]) % COUNTER_MODULO
    first_tick = tick_before + (counter0 - tick_before) % COUNTER_MODULO
    assert first_tick == start_tick
    stream = decode_frames(payload, STREAM_SCALE_VELOCITY, 1, first_tick=first_tick)
    assert stream.lost == 0 and np.all(np.diff(stream.tick) == 1)

    recorded = fw.recorder.snapshot()
    at = np.searchsorted(recorded.tick, stream.tick)
    assert np.array_equal(recorded.tick[at], stream.tick), "stream ticks not in the recorder"
    by_dbc = [db.decode_message(0x281, m.data) for m in stream_messages]
    counter = np.array([d["StreamCounter"] for d in by_dbc])
    e = np.array([d["VelocityError"] for d in by_dbc], dtype=float)
    v = np.array([d["Velocity"] for d in by_dbc], dtype=float)
    assert np.array_equal(counter, stream.tick % COUNTER_MODULO)
    assert not any(d["VelocityErrorSaturated"] or d["VelocitySaturated"] for d in by_dbc)
    tolerance = 0.5 * STREAM_SCALE_VELOCITY + 1e-9
    assert np.max(np.abs(e - recorded.e[at])) <= tolerance
    assert np.max(np.abs(v - recorded.v[at])) <= tolerance
    assert np.max(np.abs(stream.a - recorded.e[at])) <= tolerance
    assert np.max(np.abs(stream.b - recorded.v[at])) <= tolerance
    assert np.ptp(recorded.v[at]) > 1.0 and np.ptp(recorded.e[at]) > 0.1  # the motor moved: not all zeros

    # injected loss: a run of 100 frames and about 1 % more at random, not the first frame
    n = len(payload)
    keep = np.ones(n, dtype=bool)
    keep[n // 3 : n // 3 + 100] = False
    rng = np.random.default_rng(7)
    keep[rng.choice(np.arange(1, n), size=n // 100, replace=False)] = False
    keep[0] = True
    dropped = int(np.count_nonzero(~keep))
    assert dropped >= 0.05 * n - 1
    lossy = decode_frames(payload[keep], STREAM_SCALE_VELOCITY, 1, first_tick=first_tick)
    assert np.array_equal(lossy.tick, stream.tick[keep])
    assert lossy.lost == int(stream.tick[keep][-1] - stream.tick[0] + 1) - int(np.count_nonzero(keep))
    assert np.array_equal(lossy.b, stream.b[keep])
    relative = decode_frames(payload[keep], STREAM_SCALE_VELOCITY, 1)
    assert np.array_equal(relative.tick - relative.tick[0], stream.tick[keep] - stream.tick[0])


def test_stream_at_decimation_and_nmt_stop(rig: Rig) -> None:
    node = rig.node
    write(node, 0x2120, 2, 4)
    write(node, 0x2120, 3, 1)  # velocity + current at decimation 4: 27 % of 1 Mbit/s
    assert abort_code(lambda: write(node, 0x2120, 2, 1)) == ABORT_INVALID_VALUE  # 108 %: refused
    assert read(node, 0x2120, 2) == 4
    assert "bus" in last_error(node)
    write(node, 0x2120, 1, 1)
    node.nmt.state = "OPERATIONAL"
    time.sleep(0.3)
    node.nmt.state = "STOPPED"
    time.sleep(0.1)
    messages = rig.monitor.messages()
    velocity = frames_from_messages(messages, NODE_ID, 0x280)
    current = frames_from_messages(messages, NODE_ID, 0x380)
    assert 0.5 * 0.3 * VELOCITY_LOOP_HZ / 4 < len(velocity) < 3 * 0.3 * VELOCITY_LOOP_HZ / 4
    assert len(current) == len(velocity)
    v_stream = decode_frames(velocity, STREAM_SCALE_VELOCITY, 4)
    i_stream = decode_frames(current, STREAM_SCALE_CURRENT, 4)
    assert v_stream.lost == 0 and np.all(np.diff(v_stream.tick) == 4)
    assert np.array_equal(v_stream.tick, i_stream.tick)
    rig.monitor.clear()
    time.sleep(0.2)  # STOPPED: no PDOs any more, heartbeats only
    late = rig.monitor.messages()
    assert not [m for m in late if m.arbitration_id in (0x181, 0x281, 0x381)]
    heartbeats = [list(m.data) for m in late if m.arbitration_id == 0x700 + NODE_ID]
    assert heartbeats and all(state == [0x04] for state in heartbeats)  # STOPPED


# ---------------------------------------------------------------------------------------------- 10. fuzz
FUZZ_COB_IDS = (0x000, 0x081, 0x181, 0x201, 0x281, 0x301, 0x381, 0x401, 0x481, 0x501, 0x581, 0x601, 0x701)
SDO_COMMANDS = (
    0x40,
    0x23,
    0x27,
    0x2B,
    0x2F,
    0x22,
    0x21,
    0x20,
    0x60,
    0x70,
    0x00,
    0x10,
    0x01,
    0x80,
    0xA0,
    0xC0,
)
FUZZ_INDICES = tuple(sorted({a.index for a in ADDRESS.values()})) + (
    0x1000,
    0x1001,
    0x1008,
    0x1016,
    0x1018,
    0x2100,
    0x2110,
    0x2120,
    0x2130,
    0x6040,
    0x6041,
    0x6060,
    0x606C,
    0x607F,
    0x60FF,
)

# ERROR records that are known and harmless; any other ERROR fails the fuzz (none are left).
KNOWN_ERROR_SIGNATURES: tuple[tuple[str, str], ...] = ()


def is_known_error(record: logging.LogRecord) -> bool:
    return any(record.name == name and text in record.getMessage() for name, text in KNOWN_ERROR_SIGNATURES)


def sdo_request(command: int, index: int, subindex: int, data: bytes) -> tuple[int, bytes]:
    return 0x600 + NODE_ID, struct.pack("<BHB", command, index, subindex) + data


def raw_sdo(monitor: Monitor, command: int, index: int, subindex: int, data: bytes = bytes(4)) -> bytes:
    """One SDO request in raw frames; the server's response to that object (8 bytes)."""
    n_before = len(monitor.messages())
    monitor.send(*sdo_request(command, index, subindex, data))
    address = struct.pack("<HB", index, subindex)

    def answer(m: can.Message) -> bool:
        return m.arbitration_id == 0x580 + NODE_ID and m.data[1:4] == address

    end = time.monotonic() + SDO_TIMEOUT_S
    while time.monotonic() < end:
        responses = [m for m in monitor.messages()[n_before:] if answer(m)]
        if responses:
            return bytes(responses[0].data)
        time.sleep(0.005)
    raise AssertionError(f"no SDO response for 0x{index:04X} sub {subindex}")


raw_frames = st.tuples(st.sampled_from(FUZZ_COB_IDS + (0x700 + HOST_ID,)), st.binary(max_size=8))
nmt_frames = st.tuples(
    st.just(0x000),
    st.tuples(
        st.sampled_from((0x01, 0x02, 0x80, 0x81, 0x82)) | st.integers(0, 255),
        st.sampled_from((0, NODE_ID, 2)) | st.integers(0, 255),
    ).map(bytes),
)
sdo_frames = st.builds(
    sdo_request,
    st.sampled_from(SDO_COMMANDS) | st.integers(0, 255),
    st.sampled_from(FUZZ_INDICES) | st.integers(0, 0xFFFF),
    st.integers(0, 12) | st.integers(0, 255),
    st.binary(min_size=4, max_size=4),
)


@st.composite
def valid_writes(draw) -> tuple[int, bytes]:
    """An expedited SDO download of a valid value to a writable numeric parameter."""
    spec = draw(st.sampled_from([s for s in TABLE if s.writable and s.kind is not str]))
    address = ADDRESS[spec.name]
    if spec.kind is int:
        data = struct.pack("<i", draw(st.integers(int(spec.minimum), int(spec.maximum))))
    else:
        data = struct.pack("<f", draw(st.floats(spec.minimum, spec.maximum)))  # REAL32 may round out
    return sdo_request(0x23, address.index, address.subindex, data)


fuzz_examples = st.lists(
    st.one_of(raw_frames, nmt_frames, sdo_frames, sdo_frames, valid_writes()), min_size=1, max_size=25
)


def test_fuzzing_keeps_the_drive_running_and_its_parameters(bench: Bench, caplog) -> None:
    caplog.set_level(logging.ERROR)
    sender = bench.monitor()  # sends the fuzz; its reader thread records what comes back
    drive = bench.drive()
    fw = drive.firmware
    assert wait_for(lambda: drive.pacing_stats.ticks > 0, timeout=2.0)
    # arm the host-heartbeat consumer, so that the 0x77F frames reach the drive's watchdog
    consumer = struct.pack("<I", (HOST_ID << 16) | 200)
    assert raw_sdo(sender, 0x23, 0x1016, 1, consumer)[0] == 0x60
    assert raw_sdo(sender, 0x40, 0x1016, 1)[4:] == consumer

    initial = fw.params.as_dict()
    written: list[dict[str, Any]] = []
    original = fw.set_parameters

    def recording_set_parameters(changes):
        original(changes)
        written.append(dict(changes))  # only the writes that succeeded

    @settings(
        max_examples=100,
        deadline=None,
        database=None,
        phases=[Phase.generate],  # the drive carries state between examples: no replay or shrinking
        suppress_health_check=list(HealthCheck),
    )
    @given(frames=fuzz_examples)
    def fuzz(frames: list[tuple[int, bytes]]) -> None:
        before = drive.pacing_stats.ticks
        for can_id, data in frames:
            sender.send(can_id, data)
            time.sleep(0.0005)
        time.sleep(0.004)
        assert drive._rack is not None and drive._rack.error is None
        assert drive._rack._thread is not None and drive._rack._thread.is_alive()
        # ticking goes on (within 1 s: a loaded machine may hold the thread up for a few ms)
        assert wait_for(lambda: drive.pacing_stats.ticks > before, 1.0), "the firmware thread stopped ticking"

    fw.set_parameters = recording_set_parameters
    try:
        fuzz()
        time.sleep(0.3)  # let the drive handle what is still queued
    finally:
        fw.set_parameters = original

    # the SDO server still answers: a fresh expedited upload of the device type (in PRE-OPERATIONAL: the
    # fuzz may have left the drive in STOPPED, where SDO is not available)
    sender.send(0x000, bytes([0x80, NODE_ID]))
    response = raw_sdo(sender, 0x40, 0x1000, 0)
    assert response[0] == 0x43 and struct.unpack_from("<I", response, 4)[0] == DEVICE_TYPE_CIA402_SERVO

    # no parameter changed except through a write the firmware accepted, and each holds the last one
    final = fw.params.as_dict()
    expected = dict(initial)
    for changes in written:
        expected.update({name: SPECS[name].coerce(value) for name, value in changes.items()})
    changed = {name for name in final if final[name] != initial[name]}
    assert changed <= {name for changes in written for name in changes}
    assert final == expected
    assert written, "the fuzz made no valid write: the check above proved nothing"

    unexpected = [r for r in caplog.records if r.levelno >= logging.ERROR and not is_known_error(r)]
    assert not unexpected, [(r.name, r.getMessage()) for r in unexpected]


def errors_after(bench: Bench, caplog, frames: list[tuple[int, bytes]]) -> list[tuple[str, str]]:
    """ERROR records from canopen / drive_emulator after sending `frames` to a running drive."""
    caplog.set_level(logging.ERROR)
    sender = bench.monitor()
    drive = bench.drive()
    for can_id, data in frames:
        sender.send(can_id, data)
    time.sleep(0.2)
    assert drive._rack is not None and drive._rack.error is None
    return [
        (r.name, r.getMessage())
        for r in caplog.records
        if r.levelno >= logging.ERROR and r.name.startswith(("canopen", "drive_emulator"))
    ]


def test_short_nmt_frames_log_no_error(bench: Bench, caplog) -> None:
    assert errors_after(bench, caplog, [(0x000, b""), (0x000, b"\x01")]) == []


def test_sdo_segment_without_initiate_logs_no_error(bench: Bench, caplog) -> None:
    frames = [sdo_request(0x60, 0, 0, bytes(4)), sdo_request(0x00, 0, 0, bytes(4))]
    assert errors_after(bench, caplog, frames) == []


def test_sdo_block_download_logs_no_error(bench: Bench, caplog) -> None:
    assert errors_after(bench, caplog, [sdo_request(0xC0, 0x2000, 1, bytes(4))]) == []


def test_garbage_sdo_requests_are_answered_with_aborts(bench: Bench) -> None:
    sender = bench.monitor()
    network, (node,) = bench.host()
    drive = bench.drive()
    kp = drive.firmware.get("velocity_loop.Kp")
    sender.send(0x601, b"\x23\x00\x20\x01")  # DLC 4: ignored (SDO frames carry 8 bytes)
    sender.send(*sdo_request(0xE0, 0x2000, 1, bytes(4)))  # invalid command specifier
    responses = sender.wait(lambda m: m.arbitration_id == 0x581, 1)
    time.sleep(0.1)
    responses = [m for m in sender.messages() if m.arbitration_id == 0x581]
    assert len(responses) == 1 and responses[0].data[0] == 0x80
    assert struct.unpack_from("<I", responses[0].data, 4)[0] == 0x0504_0001
    assert drive.firmware.get("velocity_loop.Kp") == kp
    assert read(node, 0x1000) == DEVICE_TYPE_CIA402_SERVO  # and the server is still in order


# ---------------------------------------------------------------------------------------------- 11. rack
def heavy_rigid_plant(tmp_path: Path):
    """rigid-motor.toml with a rotor twice as heavy, so that motor.J differs between the axes."""
    data = tomllib.loads(RIGID_PLANT.read_text())
    data["name"] = "rigid-motor-heavy"
    data["motor"]["J"] = 3.0e-4
    return plant_from_dict(data, source=str(tmp_path / "rigid-motor-heavy.toml"))


def test_two_axes_on_one_bus_answer_with_their_own_values(bench: Bench) -> None:
    montech, rigid = load_plant(PLANT), heavy_rigid_plant(bench.tmp_path)
    axis1 = DriveEmulator(Firmware(montech), 1, bench.tmp_path / "axis1.json")
    axis2 = DriveEmulator(Firmware(rigid), 2, bench.tmp_path / "axis2.json")
    monitor = bench.monitor()
    network, (node1, node2) = bench.host(1, 2)
    bench.rack([axis1, axis2])
    assert np.float32(read_param(node1, "motor.J")) == np.float32(montech.motor.J)
    assert np.float32(read_param(node2, "motor.J")) == np.float32(rigid.motor.J)
    assert read_param(node1, "motor.J") != read_param(node2, "motor.J")
    assert node1.sdo[0x1008].raw == node2.sdo[0x1008].raw == DEVICE_NAME

    write_param(node2, "velocity_loop.Kp", 0.08)
    assert axis2.firmware.get("velocity_loop.Kp") == 0.08
    assert axis1.firmware.get("velocity_loop.Kp") == SPECS["velocity_loop.Kp"].default
    assert np.float32(read_param(node1, "velocity_loop.Kp")) == np.float32(SPECS["velocity_loop.Kp"].default)
    assert np.float32(read_param(node2, "velocity_loop.Kp")) == np.float32(0.08)

    node2.state = "OPERATION ENABLED"
    write(node2, 0x60FF, 0, velocity_to_bus(10.0))
    assert wait_for(lambda: abs(read(node2, 0x606C) - velocity_to_bus(10.0)) <= 10, timeout=3.0)
    assert read(node1, 0x606C) == 0 and axis1.firmware.status().state == "disabled"
    assert read(node1, 0x6041) & 0x4F == 0x40
    assert axis2.firmware.status().tick > 0 and axis1.firmware.status().tick > 0
    ids = {m.arbitration_id for m in monitor.messages()}
    assert {0x701, 0x702, 0x581, 0x582} <= ids


# ---------------------------------------------------------------------------------------------- 12. issue 11
def send_extended(monitor: Monitor, can_id: int, data: bytes) -> None:
    monitor.bus.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=True))


def responses_after(monitor: Monitor, since: int, can_id: int = 0x580 + NODE_ID) -> list[can.Message]:
    return [m for m in monitor.messages()[since:] if m.arbitration_id == can_id]


def test_extended_frames_are_not_canopen(rig: Rig) -> None:
    """29-bit frames never reach NMT, SDO or RPDO1: an extended id 0 `81 00` does not reset the drive,
    `01 00` does not start it, an extended 0x601 write is neither answered nor executed."""
    node, fw, monitor = rig.node, rig.firmware, rig.monitor
    answers = len(responses_after(monitor, 0))
    write_param(node, "velocity_loop.Kp", 0.3)
    # the monitor's reader may lag on a loaded machine: count from after the write's own answer
    assert wait_for(lambda: len(responses_after(monitor, 0)) > answers, timeout=2.0)
    n = len(monitor.messages())
    send_extended(monitor, 0x000, b"\x81\x00")  # reset node, all nodes
    send_extended(monitor, 0x000, b"\x01\x00")  # start, all nodes
    send_extended(monitor, 0x601, sdo_request(0x23, 0x2000, 1, struct.pack("<f", 0.2))[1])
    send_extended(monitor, 0x201, struct.pack("<Hi", 0x0F, 1000))  # RPDO1: enable, 24 rad/s
    time.sleep(0.3)
    assert fw.get("velocity_loop.Kp") == 0.3
    assert rig.drive.node.nmt_state == "PRE-OPERATIONAL"
    assert fw.status().state == "disabled"
    assert responses_after(monitor, n) == []
    assert [bytes(m.data) for m in responses_after(monitor, n, 0x701) if m.data[0] == 0] == []  # no boot-up


def test_watchdog_counts_only_base_heartbeats_of_one_byte(rig: Rig) -> None:
    """Once the host's own heartbeat stops, 29-bit frames on 0x77F and two-byte frames on 0x77F do not
    keep the watchdog quiet: the drive restores the session and latches host_heartbeat_lost."""
    node, fw, monitor = rig.node, rig.firmware, rig.monitor
    before = {name: fw.get(name) for name in SESSION_PARAMS}
    task = configure_host_heartbeat(rig.network, node)
    try:
        write(node, 0x2100, 1, 1)
        session_changes(node)
    finally:
        task.stop()
    end = time.monotonic() + 1.0
    while time.monotonic() < end and fw.status().state != "fault":
        send_extended(monitor, 0x700 + HOST_ID, b"\x05")
        monitor.send(0x700 + HOST_ID, b"\x05\x00")
        time.sleep(0.05)
    assert fw.status().faults == ("host_heartbeat_lost",)
    assert {name: fw.get(name) for name in SESSION_PARAMS} == before


def test_sdo_in_nmt_stopped_is_neither_answered_nor_executed(rig: Rig) -> None:
    """CiA 301: no SDO in STOPPED. A write of Kp gets no answer and changes nothing; after the NMT
    command to PRE-OPERATIONAL the same object answers with the old value."""
    node, fw, monitor = rig.node, rig.firmware, rig.monitor
    kp = fw.get("velocity_loop.Kp")
    node.nmt.state = "STOPPED"
    assert wait_for(lambda: rig.drive.node.nmt_state == "STOPPED", timeout=1.0)
    n = len(monitor.messages())
    monitor.send(*sdo_request(0x23, 0x2000, 1, struct.pack("<f", 0.2)))
    monitor.send(*sdo_request(0x40, 0x1000, 0, bytes(4)))
    time.sleep(0.3)
    assert responses_after(monitor, n) == []
    assert fw.get("velocity_loop.Kp") == kp
    node.nmt.state = "PRE-OPERATIONAL"
    assert wait_for(lambda: rig.drive.node.nmt_state == "PRE-OPERATIONAL", timeout=1.0)
    assert np.float32(read_param(node, "velocity_loop.Kp")) == np.float32(kp)


def test_session_open_needs_the_armed_watchdog(rig: Rig) -> None:
    """0x2100 sub 1 = 1 is refused (wrong state, with the reason) while 0x1016 has no producer or no time."""
    node = rig.node
    assert abort_code(lambda: write(node, 0x2100, 1, 1)) == ABORT_WRONG_STATE
    assert "0x1016" in last_error(node) and "watchdog" in last_error(node)
    write(node, 0x1016, 1, HOST_ID << 16)  # a producer, but time 0: not armed
    assert abort_code(lambda: write(node, 0x2100, 1, 1)) == ABORT_WRONG_STATE
    write(node, 0x1016, 1, 200)  # a time, but no producer
    assert abort_code(lambda: write(node, 0x2100, 1, 1)) == ABORT_WRONG_STATE
    assert read(node, 0x2100, 2) == 0 and read(node, 0x2100, 3) == 0


def test_second_session_is_refused_and_the_first_snapshot_kept(rig: Rig, host_heartbeat) -> None:
    """A second open while one is open is refused with the owner in the reason; the abort restores the
    values from before the first open, not the session's present ones."""
    node, fw = rig.node, rig.firmware
    before = {name: fw.get(name) for name in SESSION_PARAMS}
    write(node, 0x2100, 1, 1)
    assert read(node, 0x2100, 3) == HOST_ID
    session_changes(node)
    assert abort_code(lambda: write(node, 0x2100, 1, 1)) == ABORT_WRONG_STATE
    assert "already open" in last_error(node) and f"0x{HOST_ID:02X}" in last_error(node)
    assert read(node, 0x2100, 3) == HOST_ID
    write(node, 0x2100, 1, 3)  # abort
    assert {name: fw.get(name) for name in SESSION_PARAMS} == before
    assert read(node, 0x2100, 2) == 0 and read(node, 0x2100, 3) == 0


def test_watchdog_cannot_be_repointed_during_a_session(rig: Rig, host_heartbeat) -> None:
    """While a session is open, every 0x1016 write is refused (wrong state, with the reason), so no other
    host can take over or disarm the watchdog; after the commit 0x1016 is writable again."""
    node = rig.node
    armed = (HOST_ID << 16) | 200
    write(node, 0x2100, 1, 1)
    for value in ((0x40 << 16) | 200, 0, (HOST_ID << 16) | 5000):
        assert abort_code(lambda value=value: write(node, 0x1016, 1, value)) == ABORT_WRONG_STATE
        assert read(node, 0x1016, 1) == armed
    assert "session" in last_error(node) and f"0x{HOST_ID:02X}" in last_error(node)
    write(node, 0x2100, 1, 2)  # commit
    assert read(node, 0x2100, 3) == 0
    write(node, 0x1016, 1, 0)
    assert read(node, 0x1016, 1) == 0


class NoCyclicTasksBus(VirtualBus):
    """A bus without cyclic send tasks (python-can-remote 0.3's cannot be modified)."""

    def _send_periodic_internal(self, *args, **kwargs):
        raise can.CanOperationError("this bus has no cyclic send tasks")


def test_heartbeat_is_sent_by_the_drive_not_a_bus_cyclic_task(bench: Bench) -> None:
    """The drive boots and beats on a bus without cyclic tasks; each heartbeat carries the NMT state
    after two NMT starts, and a 0x1017 write changes the period."""
    monitor = bench.monitor()
    network, (node,) = bench.host()
    drive = DriveEmulator.from_plant_file(PLANT, NODE_ID, bench.tmp_path / "p.json")
    bus = NoCyclicTasksBus(channel=bench.channel, receive_own_messages=False)
    drive.start(bus, pacing="realtime")
    bench._cleanups += [bus.shutdown, drive.stop]
    for command in ("OPERATIONAL", "PRE-OPERATIONAL", "OPERATIONAL"):
        node.nmt.state = command
        time.sleep(0.15)
    monitor.clear()
    time.sleep(0.55)
    beats = [m for m in monitor.messages() if m.arbitration_id == 0x700 + NODE_ID]
    assert 3 <= len(beats) <= 7 and all(list(m.data) == [0x05] for m in beats), [bytes(m.data) for m in beats]
    write(node, 0x1017, 0, 25)
    monitor.clear()
    time.sleep(0.5)
    beats = [m for m in monitor.messages() if m.arbitration_id == 0x700 + NODE_ID]
    assert 12 <= len(beats) <= 28, len(beats)
    write(node, 0x1017, 0, 0)  # off
    time.sleep(0.05)
    monitor.clear()
    time.sleep(0.3)
    assert not [m for m in monitor.messages() if m.arbitration_id == 0x700 + NODE_ID]


class RefusingBus(VirtualBus):
    """A virtual bus whose send() raises can.CanOperationError (as SocketCAN's ENOBUFS) on a pattern of
    calls: `refuse(call_number)`, counted over every call, retries included."""

    def __init__(self, channel: str, refuse: Callable[[int], bool]) -> None:
        super().__init__(channel=channel, receive_own_messages=False)
        self.refuse = refuse
        self.calls = 0
        self.refused = 0

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.calls += 1
        if self.refuse(self.calls):
            self.refused += 1
            raise can.CanOperationError("Failed to transmit: No buffer space available [Error Code 105]")
        super().send(msg, timeout)


def refusing_drive(bench: Bench, refuse: Callable[[int], bool]) -> tuple[DriveEmulator, RefusingBus]:
    drive = DriveEmulator.from_plant_file(PLANT, NODE_ID, bench.tmp_path / "p.json")
    bus = RefusingBus(bench.channel, refuse)
    drive.start(bus, pacing="realtime")
    bench._cleanups += [bus.shutdown, drive.stop]
    return drive, bus


def test_a_full_transmit_queue_delays_the_stream_but_loses_nothing(bench: Bench) -> None:
    """Bursts of 13 refused sends in every 97 (ENOBUFS under load): the drive waits and sends again, so
    every stream tick from the start tick on arrives exactly once and in order; 0 frames lost, and the
    waits are counted (0x2120 sub 7 and 8)."""
    monitor = bench.monitor()
    network, (node,) = bench.host()
    drive, bus = refusing_drive(bench, lambda call: call % 97 < 13)
    node.nmt.state = "OPERATIONAL"
    assert wait_for(lambda: drive.node.nmt_state == "OPERATIONAL", timeout=1.0)
    write(node, 0x2120, 1, 1)
    start_tick = read(node, 0x2120, 6)
    time.sleep(1.0)
    write(node, 0x2120, 1, 0)
    time.sleep(0.1)
    payload = frames_from_messages(monitor.messages(), NODE_ID)
    stream = decode_frames(payload, STREAM_SCALE_VELOCITY, 1, first_tick=start_tick)
    assert len(stream) > 0.5 * VELOCITY_LOOP_HZ
    assert stream.lost == 0
    assert np.array_equal(stream.tick, start_tick + np.arange(len(stream)))
    assert read(node, 0x2120, 5) == 0
    assert bus.refused > 100
    assert read(node, 0x2120, 7) == drive.node.counters.waits > 0
    assert read(node, 0x2120, 8) >= 1


def test_an_unusable_bus_does_not_hang_the_drive(bench: Bench) -> None:
    """A bus that takes no frame at all: after about 1 s of waiting the drive gives frames up (counted
    as lost), keeps ticking, and its watchdog still restores the session and latches the fault."""
    network, (node,) = bench.host()
    refusing = threading.Event()
    drive, bus = refusing_drive(bench, lambda call: refusing.is_set())
    fw = drive.firmware
    before = {name: fw.get(name) for name in SESSION_PARAMS}
    task = configure_host_heartbeat(network, node)
    try:
        write(node, 0x2100, 1, 1)
        session_changes(node)
        node.nmt.state = "OPERATIONAL"
        enable(node)
        write(node, 0x2120, 1, 1)
        refusing.set()
    finally:
        task.stop()
    assert wait_for(lambda: fw.status().faults == ("host_heartbeat_lost",), timeout=5.0)
    assert {name: fw.get(name) for name in SESSION_PARAMS} == before
    ticks = drive.pacing_stats.ticks
    assert wait_for(lambda: drive.pacing_stats.ticks > ticks + 400, timeout=2.0), "the firmware stopped"
    assert drive._rack.error is None
    counters = drive.node.counters
    assert counters.lost > 0 and counters.waits >= 1
    assert counters.wait_s >= 0.9  # it waited about BUS_UNUSABLE_S before giving frames up


class TricklingBus(can.BusABC):
    """Takes one frame every `period_s` and refuses the others (ENOBUFS)."""

    def __init__(self, period_s: float) -> None:
        super().__init__(channel="trickle")
        self.period_s, self.last_taken = period_s, time.monotonic()

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if time.monotonic() - self.last_taken < self.period_s:
            raise can.CanOperationError("Failed to transmit: No buffer space available [Error Code 105]")
        self.last_taken = time.monotonic()

    def _recv_internal(self, timeout):
        return None, False


def test_a_bus_that_takes_a_frame_now_and_then_cannot_hold_the_drive() -> None:
    """A bus taking one frame every 0.4 s: one batch waits about BUS_UNUSABLE_S in all, not 0.4 s per
    frame (10 frames would hold the firmware thread, its watchdog and SDO for 4 s)."""
    from drive_emulator.node import BUS_UNUSABLE_S, DriveNetwork, SendCounters

    bus = TricklingBus(0.4)
    network = DriveNetwork(bus)
    counters = SendCounters()
    messages = [can.Message(arbitration_id=0x281, data=bytes(8), is_extended_id=False)] * 10
    start = time.monotonic()
    sent = network.transmit(messages, counters)
    took = time.monotonic() - start
    bus.shutdown()
    assert took < BUS_UNUSABLE_S + 0.3, took
    assert sent <= 3 and counters.lost == len(messages) - sent


def stream_on(rig: Rig) -> int:
    """NMT start and the stream enabled; the start tick."""
    rig.node.nmt.state = "OPERATIONAL"
    assert wait_for(lambda: rig.drive.node.nmt_state == "OPERATIONAL", timeout=1.0)
    write(rig.node, 0x2120, 1, 1)
    return read(rig.node, 0x2120, 6)


def test_watchdog_stops_the_stream(rig: Rig) -> None:
    """The host dies with the stream on: the stream stops within the watchdog time (200 ms, plus a
    generous margin for a loaded machine) and stays off."""
    node, monitor = rig.node, rig.monitor
    task = configure_host_heartbeat(rig.network, node)
    try:
        write(node, 0x2100, 1, 1)
        stream_on(rig)
        assert monitor.wait(lambda m: m.arbitration_id == 0x281, 100, timeout=2.0)
    finally:
        task.stop()
    stopped_at = time.time()  # the virtual bus stamps frames with time.time()
    assert wait_for(lambda: rig.firmware.status().state == "fault", timeout=2.0)
    time.sleep(0.1)
    last = max(m.timestamp for m in monitor.messages() if m.arbitration_id == 0x281)
    assert last - stopped_at < 0.2 + 0.5, f"stream frames {last - stopped_at:.3f} s after the host died"
    assert read(node, 0x2120, 1) == 0
    monitor.clear()
    time.sleep(0.3)
    assert not [m for m in monitor.messages() if m.arbitration_id == 0x281]


def test_stream_enable_always_restarts_with_a_fresh_start_tick(rig: Rig) -> None:
    """Writing 1 to an enabled stream restarts it: a later start tick (sub 6), and the first frame after
    the write's answer carries exactly that tick."""
    node, monitor = rig.node, rig.monitor
    first = stream_on(rig)
    time.sleep(0.3)
    n = len(monitor.messages())
    write(node, 0x2120, 1, 1)
    second = read(node, 0x2120, 6)
    assert second >= first + 0.2 * VELOCITY_LOOP_HZ
    time.sleep(0.1)
    after = monitor.messages()[n:]
    address = struct.pack("<HB", 0x2120, 1)
    answer = next(i for i, m in enumerate(after) if m.arbitration_id == 0x581 and m.data[1:4] == address)
    payload = frames_from_messages(after[answer + 1 :], NODE_ID)
    counter = int(payload[0].view("<u8")[0]) % COUNTER_MODULO
    assert counter == second % COUNTER_MODULO
    assert decode_frames(payload, STREAM_SCALE_VELOCITY, 1, first_tick=second).lost == 0


def test_cia402_fault_reset_clears_host_heartbeat_lost(rig: Rig) -> None:
    """After the watchdog latched host_heartbeat_lost, 0x6040 = 0x00 then 0x80 over SDO clears it: EMCY
    0x0000 is sent, the fault bits, 0x1001 and 0x603F read 0, and the drive enables again."""
    node, fw = rig.node, rig.firmware
    task = configure_host_heartbeat(rig.network, node)
    try:
        enable(node)
        time.sleep(0.2)  # monitoring starts with the first heartbeat received
    finally:
        task.stop()
    wait_emcy(node, EMCY_HEARTBEAT, timeout=2.0)
    assert fw.status().faults == ("host_heartbeat_lost",) and read(node, 0x603F) == EMCY_HEARTBEAT
    assert wait_for(lambda: fw.status().state == "fault", timeout=1.0)  # a reset only once in FAULT
    n_log = len(node.emcy.log)
    write(node, 0x6040, 0, 0x00)
    write(node, 0x6040, 0, 0x80)
    wait_emcy(node, 0x0000, timeout=2.0, since=n_log)
    assert fw.status().state == "disabled" and fw.status().faults == ()
    assert read(node, 0x2130, 2) == 0 and read(node, 0x1001) == 0 and read(node, 0x603F) == 0
    enable(node)
    assert fw.status().state == "enabled"


@pytest.mark.parametrize(("index", "subindex"), [(0x2120, 1), (0x2120, 3), (0x2110, 1)])
def test_flags_accept_only_0_and_1(rig: Rig, index: int, subindex: int) -> None:
    """Stream enable, include current and the excitation command refuse 2..255 (value too high, with the
    reason in the last error) and change nothing."""
    node = rig.node
    write_param(node, "excitation.kind", "prbs")
    write_param(node, "excitation.amplitude", 1.0)
    enable(node)
    for value in (2, 255):
        assert abort_code(lambda value=value: write(node, index, subindex, value)) == ABORT_TOO_HIGH
        assert f"must be 0 or 1 (got {value})" in last_error(node)
    assert read(node, 0x2120, 1) == 0 and read(node, 0x2120, 3) == 0 and read(node, 0x2110, 2) == 0


def test_a_session_is_watched_from_its_opening(rig: Rig) -> None:
    """A host that opens a session and dies before its first heartbeat: the watchdog runs from the
    opening on, so the drive restores the session and latches host_heartbeat_lost."""
    node, fw = rig.node, rig.firmware
    before = {name: fw.get(name) for name in SESSION_PARAMS}
    write(node, 0x1016, 1, (HOST_ID << 16) | 200)  # armed, but no heartbeat of HOST_ID ever comes
    write(node, 0x2100, 1, 1)
    session_changes(node)
    assert wait_for(lambda: fw.status().faults == ("host_heartbeat_lost",), timeout=2.0)
    assert {name: fw.get(name) for name in SESSION_PARAMS} == before


def test_nmt_reset_communication_aborts_the_session_and_disarms_the_watchdog(
    rig: Rig, host_heartbeat
) -> None:
    """NMT reset communication gives 0x1016 its power-on value 0; the open session, which the watchdog
    then no longer guards, is aborted (its snapshot restored)."""
    node, fw = rig.node, rig.firmware
    before = {name: fw.get(name) for name in SESSION_PARAMS}
    write(node, 0x2100, 1, 1)
    session_changes(node)
    enable(node)
    write(node, 0x2120, 1, 1)
    node.nmt.send_command(0x82)
    assert wait_for(lambda: rig.drive.node.nmt_state == "PRE-OPERATIONAL", timeout=1.0)
    assert wait_for(lambda: {name: fw.get(name) for name in SESSION_PARAMS} == before, timeout=1.0)
    assert read(node, 0x1016, 1) == 0
    assert read(node, 0x2100, 2) == 0 and read(node, 0x2100, 3) == 0
    # the tuner lost the drive: nothing it wrote or started may go on
    assert fw.status().state == "disabled" and read(node, 0x2120, 1) == 0
