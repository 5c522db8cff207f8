"""CiA 301 PDOs and SYNC of the drive (drive_emulator.pdo), with the stock canopen library as the master.

Every test runs a paced drive (montech-belt, node 1) on a virtual bus of its own and configures it as
a CANopen master does: ``canopen.RemoteNode`` with the committed EDS, ``node.tpdo.read()``,
``clear(); add_variable(...); save()``, ``network.sync.start(...)``; raw SDO where a test needs one
refused write on its own. A passive monitor records every frame on the bus in order (SYNCs and TPDOs).
"""

from __future__ import annotations

import json
import math
import struct
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can
import canopen
import pytest
from conftest import PLANTS

from drive_emulator.contract import bus
from drive_emulator.contract.bus import velocity_from_bus, velocity_to_bus
from drive_emulator.contract.resources import EDS_FILE
from drive_emulator.emulator import DriveEmulator
from drive_emulator.pdo import default_configuration

PLANT = PLANTS / "montech-belt.toml"
NODE = 1
SDO_TIMEOUT_S = 2.0

ABORT_CANNOT_MAP = 0x0604_0041
ABORT_TOO_LONG = 0x0604_0042
ABORT_INCOMPATIBLE = 0x0604_0043
ABORT_INVALID_VALUE = 0x0609_0030
ABORT_WRONG_STATE = 0x0800_0022
SAVE = 0x65766173  # "save"
LOAD = 0x64616F6C  # "load"
FRAME_BITS_8_BYTES = 44 + 64 + (34 + 64 - 1) // 4 + 3  # classical frame, worst-case stuffing, with IFS


class Monitor:
    """A passive handle on the channel that records every frame with its arrival time."""

    def __init__(self, channel: str) -> None:
        self.bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
        self._frames: list[tuple[float, can.Message]] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="test-pdo-monitor", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            msg = self.bus.recv(0.02)
            if msg is not None:
                with self._lock:
                    self._frames.append((time.monotonic(), msg))

    def arrivals(self, can_id: int) -> list[float]:
        """Monotonic arrival times of the frames with `can_id`."""
        with self._lock:
            return [t for t, m in self._frames if m.arbitration_id == can_id]

    def frames(self, can_id: int | None = None) -> list[can.Message]:
        with self._lock:
            return [m for _, m in self._frames if can_id is None or m.arbitration_id == can_id]

    def clear(self) -> None:
        with self._lock:
            self._frames.clear()

    def send(self, can_id: int, data: bytes) -> None:
        self.bus.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=False))

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self.bus.shutdown()


@dataclass
class Rig:
    drive: DriveEmulator
    network: canopen.Network
    node: canopen.RemoteNode
    monitor: Monitor
    param_file: Path

    def restart_drive(self) -> None:
        """A new drive process on the same parameter file (power cycle)."""
        self.drive.stop()
        self._bus.shutdown()
        self._start_drive()

    def _start_drive(self) -> None:
        self._bus = can.Bus(interface="virtual", channel=self.channel, receive_own_messages=False)
        self.drive = DriveEmulator.from_plant_file(PLANT, NODE, param_file=self.param_file)
        self.drive.start(self._bus, pacing=self.pacing)

    channel: str = ""
    _bus: Any = None
    pacing: str | float = "realtime"


@pytest.fixture(autouse=True)
def fast_notifier(monkeypatch):
    """Notifier threads that notice a stop within 50 ms (canopen's default is 1 s per teardown)."""
    monkeypatch.setattr(canopen.Network, "NOTIFIER_CYCLE", 0.05)


@pytest.fixture
def rig(tmp_path: Path) -> Iterator[Rig]:
    channel = f"test-pdo-{uuid.uuid4()}"
    monitor = Monitor(channel)
    network = canopen.Network()
    network.connect(interface="virtual", channel=channel)
    node = canopen.RemoteNode(NODE, str(EDS_FILE))
    node.sdo.RESPONSE_TIMEOUT = SDO_TIMEOUT_S
    network.add_node(node)
    rig = Rig(None, network, node, monitor, tmp_path / "params.json", channel)  # type: ignore[arg-type]
    rig._start_drive()
    try:
        yield rig
    finally:
        network.disconnect()
        rig.drive.stop()
        rig._bus.shutdown()
        monitor.close()


# ---------------------------------------------------------------------------------------------- helpers
def wait_for(predicate: Callable[[], Any], timeout: float) -> bool:
    end = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > end:
            return False
        time.sleep(0.005)
    return True


def settle(monitor: Monitor, quiet_s: float = 0.2, timeout: float = 5.0) -> None:
    """Wait until the monitor received no SYNC or TPDO1 for `quiet_s` (what was queued has arrived)."""
    end = time.monotonic() + timeout
    count = -1
    while time.monotonic() < end:
        now = len(monitor.frames(0x80)) + len(monitor.frames(0x181))
        if now == count:
            return
        count = now
        time.sleep(quiet_s)


def abort_code(action: Callable[[], Any]) -> int:
    with pytest.raises(canopen.SdoAbortedError) as info:
        action()
    return info.value.code


def sdo(node: canopen.RemoteNode, index: int, subindex: int = 0):
    obj = node.sdo[index]
    return obj if isinstance(obj, canopen.sdo.base.SdoVariable) else obj[subindex]


def last_error(node: canopen.RemoteNode) -> str:
    return sdo(node, 0x2130, 4).raw


def pdo_snapshot(node: canopen.RemoteNode) -> dict[tuple[int, int], int]:
    """Every PDO and SYNC object's value, read by SDO."""
    values = {(0x1005, 0): sdo(node, 0x1005).raw, (0x1006, 0): sdo(node, 0x1006).raw}
    for n in range(4):
        for index, subs in (
            (0x1400 + n, (1, 2)),
            (0x1800 + n, (1, 2, 3, 5)),
            (0x1600 + n, range(9)),
            (0x1A00 + n, range(9)),
        ):
            for sub in subs:
                values[(index, sub)] = sdo(node, index, sub).raw
    return values


def operational(rig: Rig) -> None:
    rig.node.nmt.state = "OPERATIONAL"
    assert wait_for(lambda: rig.drive.node.nmt_state == "OPERATIONAL", 1.0)


def pre_operational(rig: Rig) -> None:
    rig.node.nmt.state = "PRE-OPERATIONAL"
    assert wait_for(lambda: rig.drive.node.nmt_state == "PRE-OPERATIONAL", 1.0)


def statistics(node: canopen.RemoteNode) -> dict[str, int]:
    names = (
        "syncs_received",
        "syncs_late",
        "sync_latency_max_us",
        "sync_tick_lag_max",
        "rpdo_length_errors",
        "rpdo_refused",
        "pdo_frames_sent",
    )
    return {name: sdo(node, 0x2150, k).raw for k, name in enumerate(names, start=1)}


def enable_drive(node: canopen.RemoteNode) -> None:
    for word in (bus.CW_SHUTDOWN, bus.CW_SWITCH_ON, bus.CW_ENABLE_OPERATION):
        sdo(node, 0x6040).raw = word


# ------------------------------------------------------------------------------------ defaults and master
def test_the_stock_master_reads_the_shipped_pdos(rig: Rig) -> None:
    node = rig.node
    node.tpdo.read()
    node.rpdo.read()
    t1, r1 = node.tpdo[1], node.rpdo[1]
    assert (t1.cob_id, t1.enabled, t1.rtr_allowed, t1.trans_type) == (0x181, True, False, 255)
    assert (t1.inhibit_time, t1.event_timer) == (100, 10)  # 10 ms in 100 us, 10 ms
    assert [(v.index, v.subindex, v.length) for v in t1.map] == [(0x6041, 0, 16), (0x606C, 0, 32)]
    assert (r1.cob_id, r1.enabled, r1.trans_type) == (0x201, True, 255)
    assert [(v.index, v.length) for v in r1.map] == [(0x6040, 16), (0x60FF, 32)]
    for n, base in ((2, 0x280), (3, 0x380), (4, 0x480)):  # TPDO2/3 are the stream's COB-IDs
        assert (node.tpdo[n].cob_id, node.tpdo[n].enabled, len(node.tpdo[n].map)) == (base + NODE, False, 0)
    for n in (2, 3, 4):
        assert (node.rpdo[n].cob_id, node.rpdo[n].enabled) == (0x100 + 0x100 * n + NODE, False)
    assert (sdo(node, 0x1005).raw, sdo(node, 0x1006).raw) == (0x80, 0)

    # TPDO1 as it always was: statusword + velocity actual, event-driven, one frame per 10 ms
    operational(rig)
    rig.monitor.clear()
    time.sleep(1.0)
    frames = rig.monitor.frames(0x181)
    assert 50 <= len(frames) <= 101, len(frames)  # at most one per 10 ms (a loaded machine: fewer)
    statusword, velocity = struct.unpack("<Hi", frames[-1].data)
    assert len(frames[-1].data) == 6
    assert statusword == sdo(node, 0x6041).raw
    assert velocity == pytest.approx(velocity_to_bus(rig.drive.firmware.status().velocity), abs=50)


def test_tpdo_remapped_by_the_master_is_sent_as_mapped(rig: Rig) -> None:
    node = rig.node
    node.tpdo.read()
    tpdo = node.tpdo[1]
    tpdo.clear()
    tpdo.add_variable(0x6041)
    tpdo.add_variable(0x6078)
    tpdo.add_variable(0x60FF)
    tpdo.trans_type = 254
    tpdo.event_timer = 20
    tpdo.inhibit_time = 0
    tpdo.enabled = True
    tpdo.save()
    # read back from the drive (read() clears the local map first)
    node.tpdo.read()
    tpdo = node.tpdo[1]
    mapped = [(v.index, v.subindex, v.length) for v in tpdo.map]
    assert mapped == [(0x6041, 0, 16), (0x6078, 0, 16), (0x60FF, 0, 32)]
    assert (tpdo.trans_type, tpdo.event_timer, tpdo.enabled) == (254, 20, True)

    sdo(node, 0x60FF).raw = 1234  # the target velocity: what the drive holds, not what it does
    operational(rig)
    assert tpdo.wait_for_reception(1.0) is not None
    time.sleep(0.1)
    frame = rig.monitor.frames(0x181)[-1]
    assert len(frame.data) == 8
    statusword, current, target = struct.unpack("<Hhi", frame.data)
    assert target == 1234 and statusword == sdo(node, 0x6041).raw
    assert tpdo["Target velocity"].raw == 1234  # the master decodes it with the mapping it saved


def test_rpdo_remapped_by_the_master_writes_its_object(rig: Rig) -> None:
    node = rig.node
    node.rpdo.read()
    rpdo = node.rpdo[2]
    rpdo.clear()
    rpdo.add_variable(0x60FF)
    rpdo.trans_type = 255
    rpdo.enabled = True
    rpdo.save()
    assert (sdo(node, 0x1401, 1).raw, sdo(node, 0x1601, 0).raw) == (0x301, 1)
    operational(rig)
    rpdo["Target velocity"].raw = velocity_to_bus(20.0)
    rpdo.transmit()
    assert wait_for(lambda: sdo(node, 0x60FF).raw == velocity_to_bus(20.0), 1.0)


def test_rpdo1_enables_the_drive_and_sets_the_velocity_in_one_frame(rig: Rig) -> None:
    node = rig.node
    operational(rig)
    for word in (bus.CW_SHUTDOWN, bus.CW_SWITCH_ON):
        sdo(node, 0x6040).raw = word
    target = velocity_to_bus(30.0)
    rig.monitor.send(0x201, struct.pack("<Hi", bus.CW_ENABLE_OPERATION, target))
    assert wait_for(lambda: rig.drive.firmware.status().state == "enabled", 1.0)
    assert wait_for(lambda: abs(rig.drive.firmware.status().velocity - 30.0) < 3.0, 2.0)


def _frame_times(rig: Rig, can_id: int, seconds: float) -> tuple[list[float], float]:
    """The send times of the `can_id` frames during `seconds` of wall time, and the drive time that
    passed meanwhile (a loaded machine holds the drive up, and it catches up later)."""
    tick = rig.drive.firmware.status().tick
    rig.monitor.clear()
    time.sleep(seconds)
    stamps = [m.timestamp for m in rig.monitor.frames(can_id)]
    return stamps, (rig.drive.firmware.status().tick - tick) * 250e-6


def test_event_tpdo_keeps_the_inhibit_time_and_the_event_timer(rig: Rig) -> None:
    node = rig.node
    node.tpdo.read()
    tpdo = node.tpdo[1]
    tpdo.clear()
    tpdo.add_variable(0x6064)  # position actual: changes at every tick while the axis turns
    tpdo.trans_type, tpdo.inhibit_time, tpdo.event_timer = 254, 50, 0  # at most every 5 ms
    tpdo.save()
    operational(rig)
    enable_drive(node)
    sdo(node, 0x60FF).raw = velocity_to_bus(30.0)
    time.sleep(0.3)
    stamps, _ = _frame_times(rig, 0x181, 1.0)
    gaps = [b - a for a, b in zip(stamps, stamps[1:], strict=False)]
    assert 50 <= len(stamps) <= 201, len(stamps)  # on change, once per 5 ms (checked every 1 ms)
    # the inhibit time runs from when the frame was collected: a send held up on a loaded machine may
    # shorten the gap on the wire now and then, the 99 % shortest gaps keep it
    assert sorted(gaps)[len(gaps) // 100] >= 0.0045, sorted(gaps)[:5]
    # the event timer alone: the statusword of a standing, disabled drive never changes
    pre_operational(rig)
    tpdo.clear()
    tpdo.add_variable(0x6041)
    tpdo.trans_type, tpdo.inhibit_time, tpdo.event_timer = 255, 0, 20
    tpdo.save()
    operational(rig)
    sdo(node, 0x6040).raw = bus.CW_DISABLE_VOLTAGE
    time.sleep(0.2)
    stamps, drive_s = _frame_times(rig, 0x181, 1.0)
    assert abs(len(stamps) - drive_s / 0.020) <= 3, (len(stamps), drive_s)  # every 20 ms of drive time


# --------------------------------------------------------------------------------------------- SYNC
def test_sync_cyclic_tpdo_answers_every_sync(rig: Rig) -> None:
    node = rig.node
    node.tpdo.read()
    tpdo = node.tpdo[1]
    tpdo.trans_type = 1
    tpdo.save()
    operational(rig)
    rig.monitor.clear()
    sdo(node, 0x2150, 1).raw = 0  # reset the statistics
    rig.network.sync.start(0.001)
    time.sleep(1.0)
    rig.network.sync.stop()
    # one TPDO per SYNC (once the drive and the monitor have handled what is queued), never before it
    settle(rig.monitor)
    assert len(rig.monitor.frames(0x181)) == len(rig.monitor.frames(0x80))
    frames = rig.monitor.frames()
    syncs = [m for m in frames if m.arbitration_id == 0x80]
    assert len(syncs) > 500
    order = [m.arbitration_id for m in frames if m.arbitration_id in (0x80, 0x181)]
    ahead = 0
    for can_id in order:
        ahead += 1 if can_id == 0x80 else -1
        assert ahead >= 0, "a TPDO before its SYNC"
    stats = statistics(node)
    assert stats["syncs_received"] == len(syncs)
    assert stats["syncs_late"] <= stats["syncs_received"]
    assert stats["sync_latency_max_us"] > 0

    # every 3rd SYNC: a third of the frames
    pre_operational(rig)
    tpdo.trans_type = 3
    tpdo.save()
    operational(rig)
    rig.monitor.clear()
    rig.network.sync.start(0.001)
    time.sleep(0.6)
    rig.network.sync.stop()
    settle(rig.monitor)
    n_syncs, n_tpdos = len(rig.monitor.frames(0x80)), len(rig.monitor.frames(0x181))
    assert n_syncs // 3 <= n_tpdos <= n_syncs // 3 + 1


def test_a_sync_is_answered_on_arrival_not_at_the_next_chunk(rig: Rig) -> None:
    # at 1/50 of real time the firmware thread runs a chunk of 4 ticks every 50 ms of wall time: an
    # answer sent between chunks would come 25 ms late on average; the SYNC's own comes at once
    rig.pacing = 0.02
    rig.restart_drive()
    node = rig.node
    assert wait_for(lambda: rig.drive.node is not None and rig.drive.node.nmt_state == "PRE-OPERATIONAL", 2)
    node.tpdo.read()
    node.tpdo[1].trans_type = 1
    node.tpdo[1].save()
    operational(rig)
    delays = []
    for _ in range(20):
        n = len(rig.monitor.arrivals(0x181))
        sent = time.monotonic()
        rig.monitor.send(0x80, b"")
        assert wait_for(lambda n=n: len(rig.monitor.arrivals(0x181)) > n, 1.0)
        delays.append(rig.monitor.arrivals(0x181)[n] - sent)
        time.sleep(0.013)
    delays.sort()
    assert delays[len(delays) // 2] < 0.008, delays


def test_synchronous_rpdo_takes_effect_at_the_next_sync_after_its_tpdos_were_sampled(rig: Rig) -> None:
    """CiA 301: at a SYNC the synchronous TPDOs carry the values at the SYNC and the RPDOs received
    before it are actuated; the drive samples and sends first, so what the RPDO and the SYNC handlers
    change is in the next SYNC's TPDO."""
    node = rig.node
    node.rpdo.read()
    rpdo = node.rpdo[1]
    rpdo.trans_type = 1
    rpdo.save()
    node.tpdo.read()
    tpdo = node.tpdo[1]
    tpdo.clear()
    tpdo.add_variable(0x60FF)
    tpdo.trans_type = 1
    tpdo.save()
    # a SYNC handler sees the RPDO of its SYNC applied; what it writes is in the next SYNC's TPDO
    seen: list[int] = []
    drive_node = rig.drive.node

    def handler() -> None:
        value = struct.unpack("<i", drive_node.local.get_data(0x60FF, 0))[0]
        seen.append(value)
        drive_node.local.set_data(0x60FF, 0, struct.pack("<i", value + 1), check_writable=True)

    drive_node.add_sync_handler(handler)
    operational(rig)
    rig.monitor.send(0x201, struct.pack("<Hi", 0, 500))
    time.sleep(0.2)
    assert sdo(node, 0x60FF).raw == 0, "a synchronous RPDO must wait for the SYNC"
    assert seen == []
    rig.monitor.clear()
    rig.monitor.send(0x80, b"")
    assert wait_for(lambda: len(rig.monitor.frames(0x181)) == 1, 1.0)
    assert wait_for(lambda: seen == [500], 1.0), seen
    assert struct.unpack("<i", rig.monitor.frames(0x181)[0].data)[0] == 0  # sampled before the actuation
    assert sdo(node, 0x60FF).raw == 501
    rig.monitor.send(0x80, b"")
    assert wait_for(lambda: len(rig.monitor.frames(0x181)) == 2, 1.0)
    assert struct.unpack("<i", rig.monitor.frames(0x181)[1].data)[0] == 501
    assert seen == [500, 501]


def test_acyclic_synchronous_tpdo_goes_out_at_a_sync_after_a_change(rig: Rig) -> None:
    node = rig.node
    node.tpdo.read()
    tpdo = node.tpdo[1]
    tpdo.clear()
    tpdo.add_variable(0x60FF)
    tpdo.trans_type = 0
    tpdo.save()
    operational(rig)

    def sync_and_count() -> int:
        rig.monitor.send(0x80, b"")
        time.sleep(0.05)
        return len(rig.monitor.frames(0x181))

    rig.monitor.clear()
    assert [sync_and_count() for _ in range(3)] == [1, 1, 1]  # the first SYNC: its data are new
    sdo(node, 0x60FF).raw = 77
    time.sleep(0.05)
    assert len(rig.monitor.frames(0x181)) == 1  # a change alone sends nothing
    assert [sync_and_count() for _ in range(2)] == [2, 2]
    assert struct.unpack("<i", rig.monitor.frames(0x181)[-1].data)[0] == 77


def test_rpdo_dummy_entries_skip_their_bytes_and_rpdos_wait_for_operational(rig: Rig) -> None:
    node = rig.node
    sdo(node, 0x1601, 1).raw = 0x00050008  # UNSIGNED8 dummy
    sdo(node, 0x1601, 2).raw = 0x60FF0020
    sdo(node, 0x1601, 0).raw = 2
    sdo(node, 0x1401, 1).raw = 0x00000301
    assert abort_code(lambda: setattr(sdo(node, 0x1A01, 1), "raw", 0x00050008)) == ABORT_CANNOT_MAP
    rig.monitor.send(0x301, bytes([0xAA]) + struct.pack("<i", 900))
    time.sleep(0.1)
    assert sdo(node, 0x60FF).raw == 0, "an RPDO in PRE-OPERATIONAL must be ignored"
    operational(rig)
    rig.monitor.send(0x301, bytes([0xAA]) + struct.pack("<i", 900))
    assert wait_for(lambda: sdo(node, 0x60FF).raw == 900, 1.0)


# ---------------------------------------------------------------------------------------------- bad input
def test_bad_mappings_are_refused_and_change_nothing(rig: Rig) -> None:
    node = rig.node
    sdo(node, 0x1800, 1).raw = 0xC0000181  # TPDO1 invalid: the mapping may change
    sdo(node, 0x1A00, 0).raw = 0
    before = pdo_snapshot(node)

    cases = [
        ((0x1A00, 1), 0x20000120, ABORT_CANNOT_MAP, "cannot be mapped"),  # velocity_loop.Kp: no PDO
        ((0x1A00, 1), 0x5FFF0010, ABORT_CANNOT_MAP, "no such object"),
        ((0x1A00, 1), 0x60410008, ABORT_CANNOT_MAP, "16 bits"),  # statusword with a wrong length
        ((0x1600 + 1, 1), 0x60410010, ABORT_CANNOT_MAP, "not writable"),  # RPDO2: statusword is ro
        ((0x1A00, 0), 9, 0x0609_0031, "at most 8"),
        ((0x1800, 2), 252, ABORT_INVALID_VALUE, "transmission type 252"),  # RTR-only: no RTR here
        ((0x1800, 1), 0x00000181, ABORT_INVALID_VALUE, "RTR"),  # bit 30 = 0: RTR allowed
        ((0x1800, 1), 0x60000181, ABORT_INVALID_VALUE, "29-bit"),
        ((0x1801, 1), 0x40000601, ABORT_INVALID_VALUE, "restricted"),  # the drive's SDO request COB-ID
    ]
    for (index, sub), value, code, reason in cases:
        assert abort_code(lambda i=index, s=sub, v=value: setattr(sdo(node, i, s), "raw", v)) == code, hex(
            value
        )
        assert reason in last_error(node), (hex(value), last_error(node))
        assert pdo_snapshot(node) == before, hex(value)

    # a mapping over 64 bits: the entries are taken, the number of entries refused
    for sub, entry in enumerate((0x606C0020, 0x60FF0020, 0x60410010), start=1):
        sdo(node, 0x1A00, sub).raw = entry
    assert abort_code(lambda: setattr(sdo(node, 0x1A00, 0), "raw", 3)) == ABORT_TOO_LONG
    assert "80 bits" in last_error(node)
    assert sdo(node, 0x1A00, 0).raw == 0 and sdo(node, 0x1800, 1).raw == 0xC0000181
    # and by the stock master's save(): the same abort
    node.tpdo.read()
    node.tpdo[1].clear()
    for index in (0x606C, 0x60FF, 0x6041):
        node.tpdo[1].add_variable(index)
    node.tpdo[1].enabled = True
    assert abort_code(node.tpdo[1].save) == ABORT_TOO_LONG

    # a valid PDO: its COB-ID cannot change, its mapping and type only once it is invalid
    rpdo1 = sdo(node, 0x1400, 1).raw
    assert abort_code(lambda: setattr(sdo(node, 0x1400, 1), "raw", 0x301)) == ABORT_INVALID_VALUE
    assert abort_code(lambda: setattr(sdo(node, 0x1600, 0), "raw", 1)) == ABORT_WRONG_STATE
    assert abort_code(lambda: setattr(sdo(node, 0x1400, 2), "raw", 1)) == ABORT_WRONG_STATE
    assert sdo(node, 0x1400, 1).raw == rpdo1 and sdo(node, 0x1600, 0).raw == 2
    # entries change only while sub 0 = 0
    sdo(node, 0x1400, 1).raw = rpdo1 | 0x80000000
    assert abort_code(lambda: setattr(sdo(node, 0x1600, 1), "raw", 0x60FF0020)) == ABORT_WRONG_STATE
    assert sdo(node, 0x1600, 1).raw == 0x60400010


def test_pdo_changes_in_operational_are_refused(rig: Rig) -> None:
    node = rig.node
    node.tpdo.read()
    before = pdo_snapshot(node)
    operational(rig)
    for (index, sub), value in (
        ((0x1800, 1), 0xC0000181),
        ((0x1A00, 0), 0),
        ((0x1800, 2), 1),
        ((0x1400, 1), 0x80000201),
        ((0x1005, 0), 0x81),
        ((0x1006, 0), 1000),
    ):
        code = abort_code(lambda i=index, s=sub, v=value: setattr(sdo(node, i, s), "raw", v))
        assert code == ABORT_WRONG_STATE, hex(index)
        assert "OPERATIONAL" in last_error(node)
    node.tpdo[1].trans_type = 1
    assert abort_code(node.tpdo[1].save) == ABORT_WRONG_STATE
    pre_operational(rig)
    assert pdo_snapshot(node) == before


def test_stream_cob_ids_and_the_bus_load_rule(rig: Rig) -> None:
    node = rig.node
    sdo(node, 0x2120, 1).raw = 1  # stream on (0x281, velocity only, decimation 1: 54 % of 1 Mbit/s)
    sdo(node, 0x1A01, 1).raw = 0x60410010
    sdo(node, 0x1A01, 0).raw = 1
    sdo(node, 0x1801, 3).raw = 100  # inhibit 10 ms: 100 frames/s at most
    assert abort_code(lambda: setattr(sdo(node, 0x1801, 1), "raw", 0x40000281)) == ABORT_INCOMPATIBLE
    assert "stream" in last_error(node) and sdo(node, 0x1801, 1).raw == 0xC0000281
    # TPDO2 on another COB-ID is fine while the stream runs
    sdo(node, 0x1801, 1).raw = 0x40000290
    sdo(node, 0x1801, 1).raw = 0xC0000290
    # and the stream cannot start while a TPDO uses its COB-ID
    sdo(node, 0x2120, 1).raw = 0
    sdo(node, 0x1801, 1).raw = 0x40000281
    assert abort_code(lambda: setattr(sdo(node, 0x2120, 1), "raw", 1)) == ABORT_INCOMPATIBLE
    assert sdo(node, 0x2120, 1).raw == 0 and "0x281" in last_error(node)
    sdo(node, 0x1801, 1).raw = 0xC0000281

    # bus load: the stream (4000 frames/s of 8 bytes) + TPDO1 (100 frames/s of 6 bytes, inhibit 10 ms)
    # + an 8-byte TPDO4 at every 1 ms SYNC must stay within 60 % of 1 Mbit/s
    stream = 4000 * FRAME_BITS_8_BYTES / 1e6
    tpdo1 = 100 * (44 + 48 + (34 + 48 - 1) // 4 + 3) / 1e6
    tpdo4 = 1000 * FRAME_BITS_8_BYTES / 1e6
    assert stream + tpdo1 + tpdo4 > 0.60 > stream / 2 + tpdo1 + tpdo4  # decimation 1 too much, 2 fits
    sdo(node, 0x1006, 0).raw = 1000
    for sub, entry in enumerate((0x606C0020, 0x60FF0020), start=1):
        sdo(node, 0x1A03, sub).raw = entry
    sdo(node, 0x1A03, 0).raw = 2
    sdo(node, 0x1803, 2).raw = 1
    sdo(node, 0x2120, 1).raw = 1
    assert abort_code(lambda: setattr(sdo(node, 0x1803, 1), "raw", 0x40000481)) == ABORT_INCOMPATIBLE
    assert "60 %" in last_error(node) and sdo(node, 0x1803, 1).raw == 0xC0000481
    sdo(node, 0x2120, 2).raw = 2  # decimation 2: room for it
    sdo(node, 0x1803, 1).raw = 0x40000481
    # now the stream cannot go back to decimation 1, and a faster SYNC is refused
    assert abort_code(lambda: setattr(sdo(node, 0x2120, 2), "raw", 1)) == ABORT_INVALID_VALUE
    assert "TPDOs" in last_error(node) and sdo(node, 0x2120, 2).raw == 2
    assert abort_code(lambda: setattr(sdo(node, 0x1006, 0), "raw", 250)) == ABORT_INCOMPATIBLE
    assert sdo(node, 0x1006, 0).raw == 1000


# ------------------------------------------------------------------------------------- runtime refusals
def test_short_and_refused_rpdos_change_nothing(rig: Rig) -> None:
    node = rig.node
    operational(rig)
    for word in (bus.CW_SHUTDOWN, bus.CW_SWITCH_ON):
        sdo(node, 0x6040).raw = word
    rig.monitor.send(0x201, struct.pack("<Hh", bus.CW_ENABLE_OPERATION, 100))  # 4 bytes of 6
    time.sleep(0.1)
    assert statistics(node)["rpdo_length_errors"] == 1
    assert rig.drive.firmware.status().state == "disabled" and sdo(node, 0x60FF).raw == 0
    # a target beyond the velocity limit: refused, and the controlword of the same frame not applied
    limit = velocity_from_bus(sdo(node, 0x607F).raw)
    rig.monitor.send(0x201, struct.pack("<Hi", bus.CW_ENABLE_OPERATION, velocity_to_bus(2 * limit)))
    assert wait_for(lambda: statistics(node)["rpdo_refused"] == 1, 1.0)
    assert "RPDO1: 0x60FF sub 0 refused" in last_error(node)
    assert rig.drive.firmware.status().state == "disabled" and sdo(node, 0x60FF).raw == 0


def test_a_refused_rpdo_field_undoes_the_fields_written_before_it(rig: Rig) -> None:
    """RPDO2 = 0x60B1 (velocity offset) + 0x607A with the target beyond 0x607D sub 2: the frame is all
    or nothing, so 0x60B1 keeps its value (written back), 0x607A too, and EMCY 0x8612 is sent."""
    node = rig.node
    inc_rad = 2 * math.pi / 2**20  # one position increment, from its definition
    sdo(node, 0x607D, 2).raw = round(10.0 / inc_rad)  # software limit max 10 rad
    sdo(node, 0x60B1).raw = 77  # an offset other than the default: the undo must restore this one
    sdo(node, 0x1601, 0).raw = 0
    sdo(node, 0x1601, 1).raw = (0x60B1 << 16) | 32
    sdo(node, 0x1601, 2).raw = (0x607A << 16) | 32
    sdo(node, 0x1601, 0).raw = 2
    sdo(node, 0x1401, 2).raw = 255
    sdo(node, 0x1401, 1).raw = 0x301
    target_before = sdo(node, 0x607A).raw
    operational(rig)
    rig.monitor.clear()
    rig.monitor.send(0x301, struct.pack("<ii", 1000, round(100.0 / inc_rad)))
    assert wait_for(lambda: statistics(node)["rpdo_refused"] == 1, 1.0)
    assert "RPDO2: 0x607A sub 0 refused" in last_error(node)
    assert sdo(node, 0x60B1).raw == 77, "the velocity offset of the refused frame stayed"
    assert sdo(node, 0x607A).raw == target_before
    assert wait_for(lambda: rig.monitor.frames(0x80 + NODE), 1.0)
    emcy = rig.monitor.frames(0x80 + NODE)[0]
    assert struct.unpack_from("<H", emcy.data)[0] == 0x8612
    # the same frame within the limit is applied whole
    rig.monitor.send(0x301, struct.pack("<ii", 1000, round(5.0 / inc_rad)))
    assert wait_for(lambda: sdo(node, 0x60B1).raw == 1000, 1.0)
    assert sdo(node, 0x607A).raw == round(5.0 / inc_rad)


# ------------------------------------------------------------------------------------- store / restore
def _remap_tpdo1(node: canopen.RemoteNode) -> None:
    node.tpdo.read()
    node.tpdo[1].clear()
    node.tpdo[1].add_variable(0x6078)
    node.tpdo[1].trans_type = 5
    node.tpdo[1].save()


def _reset_communication(rig: Rig) -> None:
    boot_ups = len([m for m in rig.monitor.frames(0x700 + NODE) if bytes(m.data) == b"\x00"])
    rig.node.nmt.send_command(0x82)
    assert wait_for(
        lambda: len([m for m in rig.monitor.frames(0x700 + NODE) if bytes(m.data) == b"\x00"]) > boot_ups, 1.0
    )
    assert wait_for(lambda: rig.drive.node.nmt_state == "PRE-OPERATIONAL", 1.0)


def test_reset_communication_restores_the_defaults_or_the_stored_set(rig: Rig) -> None:
    node = rig.node
    defaults = pdo_snapshot(node)
    _remap_tpdo1(node)
    remapped = pdo_snapshot(node)
    assert remapped != defaults
    _reset_communication(rig)
    assert pdo_snapshot(node) == defaults  # nothing stored: the defaults

    _remap_tpdo1(node)
    sdo(node, 0x1010, 1).raw = SAVE
    assert json.loads(rig.param_file.read_text())["pdo"]["tpdo"][0]["entries"][0] == 0x60780010
    _reset_communication(rig)
    assert pdo_snapshot(node) == remapped  # the stored set
    rig.restart_drive()
    assert wait_for(lambda: rig.drive.node is not None and rig.drive.node.nmt_state == "PRE-OPERATIONAL", 2)
    assert pdo_snapshot(node) == remapped  # power on: the stored set

    # restore defaults: stored now, effective at the next reset (CiA 301)
    sdo(node, 0x1011, 1).raw = LOAD
    assert pdo_snapshot(node) == remapped
    _reset_communication(rig)
    assert pdo_snapshot(node) == defaults


def test_a_bad_stored_pdo_configuration_is_refused_at_boot(tmp_path: Path) -> None:
    config = default_configuration(NODE)
    config["tpdo"][0]["entries"][:3] = [0x606C0020, 0x60FF0020, 0x60410010]
    config["tpdo"][0]["n_mapped"] = 3  # 80 bits: no drive could have stored it
    param_file = tmp_path / "params.json"
    param_file.write_text(json.dumps({"schema": "servostar-emu.params/1", "parameters": {}, "pdo": config}))
    drive_bus = can.Bus(interface="virtual", channel=f"test-pdo-{uuid.uuid4()}")
    drive = DriveEmulator.from_plant_file(PLANT, NODE, param_file=param_file)
    try:
        with pytest.raises(ValueError, match="TPDO1: the mapping has 80 bits"):
            drive.start(drive_bus, pacing="free")
    finally:
        drive.stop()
        drive_bus.shutdown()
