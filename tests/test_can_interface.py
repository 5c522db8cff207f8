"""The emulated drive as the python-can interface ``servostar_emu``, used as a user writes it:
``can.Bus(interface="servostar_emu", channel=...)``, a canopen ``Network.connect`` with those arguments,
a ``can.Notifier``, python-can's own ``can.logger`` program."""

from __future__ import annotations

import importlib.metadata
import re
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import can
import canopen
import numpy as np
import pytest
from can.interfaces import virtual
from conftest import PLANTS, ROOT, plant_named

import drive_emulator
from drive_emulator.contract.bus import DEVICE_TYPE_CIA402_SERVO, LOAD_TORQUE_LIMIT, STORE_SIGNATURE
from drive_emulator.contract.plant import load_plant
from drive_emulator.contract.resources import EDS_FILE, PLANTS_DIR, packaged_plants
from drive_emulator.object_dictionary import HEARTBEAT_PRODUCER_MS

INTERFACE = "servostar_emu"
BOOT_UP, PRE_OPERATIONAL = 0x00, 0x7F  # NMT states in the heartbeat's data byte


def _frames(bus: can.BusABC, can_id: int, count: int, timeout_s: float = 5.0) -> list[can.Message]:
    """The next `count` frames with `can_id` on `bus` (fails after `timeout_s`)."""
    frames: list[can.Message] = []
    deadline = time.monotonic() + timeout_s
    while len(frames) < count:
        assert time.monotonic() < deadline, f"{len(frames)} of {count} frames 0x{can_id:X} in {timeout_s} s"
        message = bus.recv(0.5)
        if message is not None and message.arbitration_id == can_id:
            frames.append(message)
    return frames


def _until(predicate, timeout_s: float = 5.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        assert time.monotonic() < deadline, f"not within {timeout_s} s"
        time.sleep(0.02)


def _temporary_folders() -> set[Path]:
    return set(Path(tempfile.gettempdir()).glob(f"{INTERFACE}-*"))


def _assert_closed() -> None:
    """Nothing of a bus that was shut down runs or is open: checked at once, not after the autouse
    fixture's grace period (a handle garbage-collected then would hide one that shutdown left open)."""
    assert not [c for c in virtual.channels if str(c).startswith(f"{INTERFACE}-")], list(virtual.channels)
    assert not [t.name for t in threading.enumerate() if t.name == "drive-firmware"]


def test_the_entry_point_names_the_bus_class() -> None:
    (entry,) = [e for e in importlib.metadata.entry_points(group="can.interface") if e.name == INTERFACE]
    assert entry.value == "drive_emulator.can_interface:EmulatorBus"
    assert can.interfaces.BACKENDS[INTERFACE] == ("drive_emulator.can_interface", "EmulatorBus")
    found = can.detect_available_configs(INTERFACE)
    assert [c["channel"] for c in found] == packaged_plants() and {c["interface"] for c in found} == {
        INTERFACE
    }


def test_a_plant_file_channel_boots_node_1_and_sends_its_heartbeat(monkeypatch) -> None:
    monkeypatch.chdir(ROOT)
    folders = _temporary_folders()
    with can.Bus(interface=INTERFACE, channel="plants/montech-belt.toml") as bus:
        frames = _frames(bus, 0x701, 6)
    _assert_closed()
    assert [bytes(f.data) for f in frames] == [bytes([BOOT_UP])] + [bytes([PRE_OPERATIONAL])] * 5
    assert {f.channel for f in frames} == {"plants/montech-belt.toml"} and all(f.is_rx for f in frames)
    # the producer's period (0x1017) on the wall clock: the drive runs in real time
    periods_ms = np.diff([f.timestamp for f in frames[1:]]) * 1000.0
    assert np.median(periods_ms) == pytest.approx(HEARTBEAT_PRODUCER_MS, abs=10.0), periods_ms
    assert _temporary_folders() == folders  # the parameter folder went with the bus
    assert not list(PLANTS.glob("*.params.json"))  # nothing beside the plant file


def test_canopen_network_reads_the_device_type_and_sees_the_boot_up() -> None:
    network = canopen.Network()
    node = canopen.RemoteNode(1, str(EDS_FILE))
    network.add_node(node)
    states: list[int] = []
    node.nmt.add_heartbeat_callback(states.append)  # before connect: the boot-up is the first frame
    network.connect(interface=INTERFACE, channel="montech-belt")
    try:
        _until(lambda: len(states) >= 2)
        assert states[:2] == [BOOT_UP, PRE_OPERATIONAL]
        assert node.sdo[0x1000].raw == DEVICE_TYPE_CIA402_SERVO
        assert node.sdo[0x1017].raw == HEARTBEAT_PRODUCER_MS
        seen = len(states)
        node.nmt.state = "RESET"  # NMT reset node: the drive boots again
        _until(lambda: BOOT_UP in states[seen:])
        assert node.sdo[0x1000].raw == DEVICE_TYPE_CIA402_SERVO
    finally:
        network.disconnect()
    _assert_closed()  # canopen's disconnect shuts the bus down


def test_a_notifier_listener_sees_the_heartbeat() -> None:
    bus = can.Bus(interface=INTERFACE, channel="rigid-motor", node_id=5)
    reader = can.BufferedReader()
    notifier = can.Notifier(bus, [reader])
    try:
        heartbeats = []
        deadline = time.monotonic() + 5.0
        while len(heartbeats) < 3 and time.monotonic() < deadline:
            message = reader.get_message(0.5)
            if message is not None and message.arbitration_id == 0x705:
                heartbeats.append(bytes(message.data))
        assert heartbeats == [bytes([BOOT_UP]), bytes([PRE_OPERATIONAL]), bytes([PRE_OPERATIONAL])]
    finally:
        notifier.stop()
        bus.shutdown()
    _assert_closed()
    bus.shutdown()  # a second time: nothing happens
    with pytest.raises(can.CanOperationError, match="closed bus"):
        bus.send(can.Message(arbitration_id=0x000, data=[0x01, 0x05], is_extended_id=False))


def test_several_axes_each_run_their_own_plant(tmp_path: Path) -> None:
    # the packaged plants share one motor: axis 2 gets a copy of rigid-motor with a smaller peak current
    weaker = tmp_path / "weaker-motor.toml"
    text = (PLANTS / "rigid-motor.toml").read_text()
    assert text.count("i_max = 15.0") == 1
    weaker.write_text(text.replace("i_max = 15.0", "i_max = 9.0"))
    network = canopen.Network()
    nodes = {node_id: network.add_node(node_id, str(EDS_FILE)) for node_id in (1, 2)}
    network.connect(interface=INTERFACE, channel=f"1:montech-belt,2:{weaker}")
    try:
        for node_id, plant in ((1, plant_named("montech-belt")), (2, load_plant(weaker))):
            # 0x2140 sub 2 is the motor's peak torque kt * i_max: it tells the plants apart on the bus
            peak_nm = nodes[node_id].sdo[LOAD_TORQUE_LIMIT.index][LOAD_TORQUE_LIMIT.subindex].raw
            assert peak_nm == pytest.approx(plant.motor.kt * plant.motor.i_max, rel=1e-6), node_id
        assert network.bus.rack.axes[1].firmware.plant.motor.i_max == 9.0
    finally:
        network.disconnect()


@pytest.mark.parametrize(("pacing", "low", "high"), [("realtime", 0.8, 1.2), ("free", 3.0, float("inf"))])
def test_pacing_sets_the_drive_time_per_wall_second(pacing: str, low: float, high: float) -> None:
    with can.Bus(interface=INTERFACE, channel="rigid-motor", pacing=pacing) as bus:
        time.sleep(1.0)
    stats = bus.rack.pacing_stats  # the wall time is summed when the firmware thread stops
    assert low <= stats.drive_s / stats.wall_s <= high, stats


def test_parameters_are_stored_in_a_temporary_folder_or_in_param_dir(tmp_path: Path) -> None:
    for param_dir in (None, tmp_path):
        network = canopen.Network()
        node = network.add_node(1, str(EDS_FILE))
        node.sdo.RESPONSE_TIMEOUT = 5.0  # the store's fsync under a loaded disk (canopen's default: 0.3 s)
        network.connect(interface=INTERFACE, channel="montech-belt", param_dir=param_dir, pacing="free")
        stored = network.bus.rack.axes[0].param_file
        try:
            node.sdo[0x1010][1].raw = STORE_SIGNATURE  # 0x1010 "save": aborted if nowhere to store
            assert stored.is_file() and stored.name == "montech-belt.node1.params.json"
        finally:
            network.disconnect()
        _assert_closed()
        assert stored.is_file() == (param_dir is not None), stored
    assert stored.parent == tmp_path
    assert not list(PLANTS_DIR.glob("*.params.json"))


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        (
            {"channel": "no-such-plant"},
            "no-such-plant: no such plant file, nor a packaged plant of that name "
            r"\(packaged: montech-belt, rigid-motor",
        ),
        ({"channel": "1:montech-belt,rigid-motor"}, "several axes is ID:PLANT,ID:PLANT"),
        ({"channel": "1:montech-belt,1:rigid-motor"}, r"node ids must be distinct \(got \[1, 1\]\)"),
        ({"channel": "1:montech-belt", "node_id": 3}, "names its node ids: node_id=3"),
        ({"channel": "montech-belt", "node_id": 0}, r"node id 0 is out of range \[1, 127\]"),
        ({"channel": "montech-belt", "pacing": "fast"}, "pacing must be 'free', 'realtime' or a factor"),
        ({"channel": "montech-belt", "bitrate": -1}, "bitrate must be > 0"),
    ],
)
def test_a_bad_channel_or_keyword_is_refused_with_nothing_left_open(kwargs: dict, message: str) -> None:
    folders = _temporary_folders()
    with pytest.raises(can.CanInitializationError, match=f"^{INTERFACE}: .*{message}"):
        can.Bus(interface=INTERFACE, **kwargs)
    assert _temporary_folders() == folders
    _assert_closed()


def test_a_parameter_file_refused_at_boot_leaves_nothing_open(tmp_path: Path) -> None:
    # refused by the node's boot, after the channel's handles and the nodes were made
    (tmp_path / "montech-belt.node1.params.json").write_text("{not json")
    with pytest.raises(can.CanInitializationError, match="montech-belt.node1.params.json: cannot load"):
        can.Bus(interface=INTERFACE, channel="montech-belt", param_dir=tmp_path)
    _assert_closed()


def test_a_malformed_plant_file_is_named(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[motor]\nkt = 'x'\n")
    with pytest.raises(can.CanInitializationError, match=f"{INTERFACE}: .*bad.toml"):
        can.Bus(interface=INTERFACE, channel=str(bad))


def test_without_numba_the_bus_says_how_to_install_it(monkeypatch) -> None:
    real = drive_emulator.find_spec
    monkeypatch.setattr(drive_emulator, "find_spec", lambda name: None if name == "numba" else real(name))
    with pytest.raises(
        can.CanInterfaceNotImplementedError, match="numba.*" + re.escape(drive_emulator.EMULATOR_INSTALL)
    ):
        can.Bus(interface=INTERFACE, channel="montech-belt")


def test_python_can_logger_prints_the_drive_frames(tmp_path: Path) -> None:
    logger = subprocess.Popen(
        [
            sys.executable,
            "-u",
            "-X",
            "faulthandler",
            "-m",
            "can.logger",
            "-i",
            INTERFACE,
            "-c",
            "montech-belt",
        ],  # noqa: E501
        cwd=tmp_path,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        # as from a terminal: a CI job started in the background (`nohup ... &`) ignores SIGINT, and a
        # Python started with it ignored never raises KeyboardInterrupt
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    heartbeats: list[str] = []
    try:
        assert logger.stdout is not None
        for line in logger.stdout:  # it logs until interrupted; the firmware's compile can take seconds
            if "ID:      701" in line:
                heartbeats.append(line)
            if len(heartbeats) == 3:
                break
    finally:
        logger.send_signal(signal.SIGINT)
        try:
            rest, _ = logger.communicate(timeout=90.0)
        except subprocess.TimeoutExpired:  # hung on the way out: its threads' stacks (faulthandler) say where
            logger.send_signal(signal.SIGABRT)
            rest, _ = logger.communicate(timeout=30.0)
            pytest.fail(f"can.logger did not exit 90 s after SIGINT:\n{rest[-6000:]}")
    assert len(heartbeats) == 3, rest
    data = [line.split("DL:  1")[1].split()[0] for line in heartbeats]
    assert data == ["00", "7f", "7f"], heartbeats
    assert logger.returncode == 0, rest
    assert not list(tmp_path.iterdir())  # no parameter file in the working folder
