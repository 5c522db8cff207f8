"""One thread runs the drive (issue 14, "real time with a master"): the rack's firmware thread receives the
frames itself between chunks (no notifier thread), answers each SYNC at the tick boundary after it read
it, and keeps running when a frame's handler or the bus fails.

A stock canopen host on an in-process virtual bus; the drive paced in real time (and free-running).
"""

from __future__ import annotations

import gc
import threading
import time
import uuid
from collections.abc import Iterator

import can
import canopen
import pytest
from conftest import PLANTS

from drive_emulator.contract.resources import EDS_FILE
from drive_emulator.emulator import DriveEmulator, EmulatorRack

NODE = 1
SYNC_COB = 0x080


def _wait_for(predicate, timeout: float) -> bool:
    end = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > end:
            return False
        time.sleep(0.005)
    return True


class Bench:
    def __init__(self, pacing: str) -> None:
        self.channel = f"rack-receiver-{uuid.uuid4()}"
        self.bus = can.Bus(interface="virtual", channel=self.channel, receive_own_messages=False)
        self.axis = DriveEmulator.from_plant_file(PLANTS / "montech-belt.toml", NODE)
        self.rack = EmulatorRack([self.axis])
        before = set(threading.enumerate())
        self.rack.start(self.bus, pacing)
        self.started = [t for t in threading.enumerate() if t not in before]
        self.network = canopen.Network()
        self.network.connect(interface="virtual", channel=self.channel)
        self.node = canopen.RemoteNode(NODE, str(EDS_FILE))
        self.node.sdo.RESPONSE_TIMEOUT = 2.0
        self.network.add_node(self.node)

    def close(self) -> None:
        self.network.disconnect()
        self.rack.stop()
        self.bus.shutdown()


@pytest.fixture(params=["realtime", "free"])
def bench(request) -> Iterator[Bench]:
    b = Bench(request.param)
    try:
        yield b
    finally:
        b.close()


def test_the_firmware_thread_is_the_drives_only_thread_and_answers_every_sync(bench: Bench) -> None:
    assert [t.name for t in bench.started] == ["drive-firmware"]  # no notifier: one thread runs the drive
    node = bench.node
    node.nmt.state = "PRE-OPERATIONAL"
    assert _wait_for(lambda: bench.axis.node.nmt_state == "PRE-OPERATIONAL", 2.0)
    node.tpdo.read()
    tpdo = node.tpdo[4]
    tpdo.clear()
    tpdo.add_variable(0x6064)
    tpdo.trans_type = 1
    tpdo.enabled = True
    tpdo.save()
    answers: list[float] = []
    bench.network.subscribe(tpdo.cob_id, lambda can_id, data, timestamp: answers.append(timestamp))
    seen: list[tuple[str, int]] = []
    firmware = bench.axis.firmware
    bench.axis.node.add_sync_handler(lambda: seen.append((threading.current_thread().name, firmware.tick)))
    node.nmt.state = "OPERATIONAL"
    assert _wait_for(lambda: bench.axis.node.nmt_state == "OPERATIONAL", 2.0)
    n = 60
    for _ in range(n):
        bench.network.send_message(SYNC_COB, b"")
        time.sleep(0.003)
    assert _wait_for(lambda: len(answers) == n and len(seen) == n, 2.0), (len(answers), len(seen))
    assert {name for name, _ in seen} == {"drive-firmware"}  # answered by the drive's own thread
    assert bench.axis.node.pdo.statistics.syncs_received == n
    timer = bench.rack.sync_timer.summary()
    assert timer["syncs"] == n
    assert timer["drive_ticks_late_max"] == 0  # taken at the boundary after it was read
    # the drive's clock advanced between the SYNCs: each was answered at a later tick
    ticks = [tick for _, tick in seen]
    assert ticks == sorted(ticks) and ticks[-1] > ticks[0]


def test_a_failing_frame_handler_does_not_stop_the_drive(bench: Bench) -> None:
    failures: list[int] = []

    def broken(can_id: int, data: bytes, timestamp: float) -> None:
        failures.append(can_id)
        raise RuntimeError("a handler's bug")

    bench.rack.network.subscribe(0x123, broken)
    bench.network.send_message(0x123, b"\x01")
    assert _wait_for(lambda: failures == [0x123], 2.0)
    tick = bench.axis.firmware.tick
    assert bench.node.sdo[0x1000].raw is not None  # the drive still answers
    assert _wait_for(lambda: bench.axis.firmware.tick > tick, 2.0)
    assert bench.rack.error is None


def test_a_bus_that_fails_to_receive_leaves_the_drive_running(bench: Bench) -> None:
    bus = bench.rack.network.bus
    calls = [0]

    def failing(timeout=None):
        calls[0] += 1
        raise can.CanOperationError("the adapter is gone")

    bus.recv = failing  # the instance attribute shadows the method
    try:
        tick = bench.axis.firmware.tick
        assert _wait_for(lambda: calls[0] > 3 and bench.axis.firmware.tick > tick + 40, 2.0)
        assert isinstance(bench.rack.bus_error, can.CanOperationError)
        assert bench.rack.error is None
    finally:
        del bus.recv
    assert bench.node.sdo[0x1000].raw is not None  # receives again


def test_two_axes_take_one_sync_at_the_same_tick() -> None:
    """Every node of a rack takes a SYNC at the moment the rack read it: the same tick on both axes."""
    channel = f"rack-receiver-{uuid.uuid4()}"
    bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    axes = [DriveEmulator.from_plant_file(PLANTS / "montech-belt.toml", node_id) for node_id in (1, 2)]
    rack = EmulatorRack(axes).start(bus, "realtime")
    host = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    try:
        seen: dict[int, list[int]] = {1: [], 2: []}
        for axis in axes:
            firmware = axis.firmware
            axis.node.add_sync_handler(lambda f=firmware, n=axis.node_id: seen[n].append(f.tick))
        host.send(can.Message(arbitration_id=0x000, data=[0x01, 0x00], is_extended_id=False))  # NMT start all
        assert _wait_for(lambda: all(axis.node.nmt_state == "OPERATIONAL" for axis in axes), 2.0)
        n = 300
        for k in range(n):
            host.send(can.Message(arbitration_id=SYNC_COB, data=b"", is_extended_id=False))
            time.sleep(0.0007 + 0.0001 * (k % 5))  # every phase against the tick boundaries
        assert _wait_for(lambda: len(seen[1]) == n and len(seen[2]) == n, 2.0), (len(seen[1]), len(seen[2]))
        assert seen[1] == seen[2]
        assert len(set(seen[1])) == n  # and each SYNC at a tick of its own
        assert rack.sync_timer.count == n  # one answer time per SYNC, the worse of the two nodes'
    finally:
        rack.stop()
        host.shutdown()
        bus.shutdown()


def test_a_drive_in_its_own_process_collects_its_garbage_between_syncs(monkeypatch) -> None:
    """``start(own_process=True)``: the collector's automatic passes are off while the drive runs; the
    firmware thread collects after its SYNC answers (the young generation stays near its threshold) and
    runs the status callback there, every STATUS_PERIOD_S; both come back at stop."""
    from drive_emulator.emulator import STATUS_PERIOD_S

    channel = f"rack-receiver-{uuid.uuid4()}"
    bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    axis = DriveEmulator.from_plant_file(PLANTS / "montech-belt.toml", NODE)
    rack = EmulatorRack([axis])
    calls: list[str] = []
    rack.status_callback = lambda: calls.append(threading.current_thread().name)
    host = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    try:
        rack.start(bus, "realtime", own_process=True)
        assert not gc.isenabled()
        host.send(can.Message(arbitration_id=0x000, data=[0x01, 0x00], is_extended_id=False))
        assert _wait_for(lambda: axis.node.nmt_state == "OPERATIONAL", 2.0)
        young = []
        for _ in range(600):
            host.send(can.Message(arbitration_id=SYNC_COB, data=b"", is_extended_id=False))
            garbage = [[] for _ in range(20)]  # containers the collector must see
            for item in garbage:
                item.append(item)  # cycles: only the collector frees them
            del garbage
            time.sleep(0.002)
            young.append(gc.get_count()[0])
        threshold = gc.get_threshold()[0]
        assert max(young[100:]) < 3 * threshold, max(young)  # collected all along
        assert len(calls) >= int(1.2 / STATUS_PERIOD_S) - 1 and set(calls) == {"drive-firmware"}
    finally:
        rack.stop()
        host.shutdown()
        bus.shutdown()
    assert gc.isenabled() and gc.get_freeze_count() == 0
