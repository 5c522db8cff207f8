"""Shared test fixtures and helpers: repository paths, the plants, one live montech session per run,
the offline PRBS measurement, a CPU hog per core, a stepped drive node with a canopen CiA 402 host
(``axis``), and a check after every test that it left no python-can virtual channel and no thread
behind.

Helpers without a lifetime (paths, :func:`prbs_measurement`) are plain names, imported with
``from conftest import ...`` (parametrize lists need them at collection time); whatever has a lifetime
(a session, processes, the leak check) is a fixture. The emulated drive with a host network on one
virtual channel is :func:`sessions.bench`, a context manager rather than a fixture: tests choose its
plant, pacing and receive queue and close it mid-test to read the drive afterwards. The drive alone on
a channel, for a command line to connect to, is :func:`drive_on_bus`, a context manager as well.
"""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING

import canopen
import numpy as np
import pytest
from can.interfaces import virtual

from drive_emulator.contract.excitation import ExcitationSpec, excited_bins
from drive_emulator.contract.filters import FilterSpec
from drive_emulator.contract.plant import Plant, load_plant
from drive_emulator.contract.timing import TS_V

if TYPE_CHECKING:
    from drive_emulator.emulator import DriveEmulator
    from drive_emulator.firmware import Firmware
    from drive_emulator.node import DriveNode

ROOT = Path(__file__).resolve().parent.parent
PLANTS = ROOT / "plants"
KP_MEAS = 0.05
"""The P-only measuring gain of the offline measurements, A/(rad/s) (the drive's default Kp)."""

# A pure-Python busy loop: one per core keeps every core fully busy for as long as it runs.
_BUSY_LOOP = "while True:\n    pass\n"
# How long a thread or channel a test opened may take to go after the test (threads that are stopping:
# a notifier's reader, a drive's firmware thread finishing its chunk on a loaded machine).
_LEAK_GRACE_S = 5.0


def plant_named(stem: str) -> Plant:
    """The plant of ``plants/<stem>.toml``."""
    return load_plant(PLANTS / f"{stem}.toml")


@contextmanager
def drive_on_bus(tmp_path: Path) -> Iterator[tuple[str, DriveEmulator]]:
    """A free-running emulated drive (node 1, rigid motor) alone on a fresh virtual channel, for a
    command line to connect to; yields the channel and the drive (``with drive_on_bus(tmp_path) as
    (channel, drive)``; :func:`sessions.bench` adds a host network)."""
    import uuid

    import can

    from drive_emulator.emulator import DriveEmulator

    channel = f"faults-{uuid.uuid4().hex}"
    bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    drive = DriveEmulator.from_plant_file(PLANTS / "rigid-motor.toml", 1, tmp_path / "p.json")
    drive.start(bus, pacing="free")
    try:
        yield channel, drive
    finally:
        drive.stop()
        bus.shutdown()


@pytest.fixture(scope="session")
def montech() -> Plant:
    """The default plant, montech-belt."""
    return plant_named("montech-belt")


# --------------------------------------------------------------------------------------------- leak check
def _open_buses() -> dict:
    """Open python-can virtual buses per channel (each bus has one receive queue on its channel)."""
    return {channel: len(queues) for channel, queues in list(virtual.channels.items())}


def _leaks(threads_before: set[threading.Thread], channels_before: dict) -> tuple[list[str], list]:
    threads = [t.name for t in threading.enumerate() if t not in threads_before and t.is_alive()]
    opened = [c for c, n in _open_buses().items() if n > channels_before.get(c, 0)]
    return threads, sorted(opened, key=str)


@pytest.fixture(autouse=True)
def no_leaked_threads_or_virtual_channels() -> Iterator[None]:
    """After each test: no thread it started still runs and no python-can virtual bus it opened is
    still open (not shut down), on a new channel or an old one, after a grace period for what is
    stopping."""
    threads_before, channels_before = set(threading.enumerate()), _open_buses()
    yield
    deadline = time.monotonic() + _LEAK_GRACE_S
    threads, channels = _leaks(threads_before, channels_before)
    while (threads or channels) and time.monotonic() < deadline:
        time.sleep(0.05)
        threads, channels = _leaks(threads_before, channels_before)
    assert not threads, f"threads left running: {threads}"
    assert not channels, f"virtual channels left open: {channels}"


# ------------------------------------------------------------------------------ two workers (make test)
@pytest.hookimpl(tryfirst=True)  # before xdist reads the groups
def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """``make test`` runs two workers with ``--dist loadgroup``: a module's tests form one group (its
    module fixtures are built once), the modules that read the live montech session form one group (it
    runs once), and a test with CPU hogs is marked ``cpu_hogs``: make runs those alone afterwards, so no
    hog shares the machine with another test's wall-clock deadline."""
    sharing = {item.module.__name__ for item in items if "montech_session" in item.fixturenames}
    for item in items:
        module = item.module.__name__
        item.add_marker(pytest.mark.xdist_group("montech_session" if module in sharing else module))
        if "cpu_hogs" in item.fixturenames:
            item.add_marker(pytest.mark.cpu_hogs)


# ------------------------------------------------------------------------------------------- processes
@pytest.fixture
def cpu_hogs() -> Iterator[list[subprocess.Popen]]:
    """One busy-loop process per core (``os.cpu_count()``), killed at teardown whatever the test did."""
    hogs: list[subprocess.Popen] = []
    try:
        for _ in range(os.cpu_count() or 1):
            hogs.append(subprocess.Popen([sys.executable, "-c", _BUSY_LOOP], stdin=subprocess.DEVNULL))
        yield hogs
    finally:
        for hog in hogs:
            hog.kill()
        for hog in hogs:
            hog.wait(timeout=10)


# ---------------------------------------------------------------------------------------- live session
@dataclasses.dataclass(frozen=True)
class LiveSession:
    """A finished tuning session over the virtual bus."""

    report: dict
    """What ``TuningSession.run`` returned."""
    firmware: object
    """The emulated drive's firmware after the session (``drive_emulator.firmware.Firmware``)."""
    folder: Path
    """The report folder: report.json, the plots, ``session.log`` (candump -L) and the rest."""

    @property
    def log(self) -> Path:
        return self.folder / "session.log"


@pytest.fixture(scope="session")
def montech_session(tmp_path_factory) -> LiveSession:
    """One live tuning session on montech-belt with the default options over the virtual bus, per test
    run: the session tests read its report and outputs, the replay tests its CAN log."""
    from sessions import tune

    tmp = tmp_path_factory.mktemp("montech-session")
    report, firmware = tune(PLANTS / "montech-belt.toml", tmp)
    return LiveSession(report, firmware, tmp / "report")


# ----------------------------------------------------------------------------------- PRBS measurement
@dataclasses.dataclass(frozen=True)
class PrbsMeasurement:
    """A P(I) loop measured offline with a PRBS at the velocity command, as the tuner measures it: the
    firmware's run (``drive_emulator.simulate``) and the excitation it injected."""

    plant: Plant
    spec: ExcitationSpec
    run: object
    """``drive_emulator.simulate.SimulationResult``: signals, status, parameters."""

    @property
    def signals(self):
        return self.run.signals

    @property
    def period_ticks(self) -> int:
        return (1 << self.spec.prbs_bits) - 1

    @property
    def bins(self) -> np.ndarray:
        return excited_bins(self.spec)

    def capture(self):
        """The record as the session's ``procedure.Capture`` (every whole period, nothing lost)."""
        from tuner_host.frf import regenerate_excitation
        from tuner_host.procedure import Capture

        s = self.signals
        start = int(s.tick[0])
        return Capture(
            tick=s.tick,
            e=s.e,
            v=s.v,
            excitation=regenerate_excitation(self.spec, s.tick, start),
            start_tick=start,
            period_ticks=self.period_ticks,
            periods=s.tick.size // self.period_ticks,
            lost=0,
            spec=self.spec,
        )

    def estimate(self, keep: np.ndarray | None = None, tick: np.ndarray | None = None):
        """The host's estimate (``tuner_host.frf.estimate_loop``, the regenerated PRBS as instrument)
        of the samples selected by `keep`, at `tick` (the recorded ticks unless given)."""
        from tuner_host.frf import estimate_loop, regenerate_excitation

        s = self.signals
        tick = s.tick if tick is None else tick
        sel = slice(None) if keep is None else keep
        x = regenerate_excitation(self.spec, tick[sel], int(tick[0]))
        return estimate_loop(tick[sel], s.e[sel], s.v[sel], x, self.period_ticks, self.bins, int(tick[0]))


def prbs_measurement(
    plant: Plant,
    kp: float = KP_MEAS,
    tn: float = 0.0,
    filters: Sequence[FilterSpec] = (),
    bits: int = 11,
    periods: int = 6,
    amplitude: float = 15.0,
    seed: int = 1,
    velocity_offset: float = 0.0,
) -> PrbsMeasurement:
    """Run the offline firmware on `plant` for `periods` PRBS periods (the first is the transient the
    estimate skips) with gains `kp` (A/(rad/s)), `tn` (s, 0: integral off) and `filters` in the slots,
    at `velocity_offset` rad/s (in motion: the excitation starts with a step to it)."""
    period = (1 << bits) - 1
    spec = ExcitationSpec(kind="prbs", amplitude=amplitude, prbs_bits=bits, prbs_divider=1)
    settings: dict[str, object] = {
        "excitation.kind": "prbs",
        "excitation.amplitude": amplitude,
        "excitation.prbs_bits": bits,
        "excitation.prbs_divider": 1,
        "excitation.velocity_offset": velocity_offset,
        # the drive stops the excitation after max_duration_s (default 60 s); the regenerated one would not
        "excitation.max_duration_s": periods * period * TS_V + 1.0,
        "velocity_loop.Kp": kp,
        "velocity_loop.Tn": tn,
    }
    for slot, spec_ in enumerate(filters, start=1):
        settings.update({f"filter{slot}.{k}": v for k, v in dataclasses.asdict(spec_).items()})
    from drive_emulator.simulate import simulate

    run = simulate(plant, periods * period * TS_V, settings, seed=seed)
    assert run.status.state == "enabled" and run.status.excitation_end == "none", run.status
    return PrbsMeasurement(plant, spec, run)


@pytest.fixture
def drive_node(tmp_path: Path) -> Iterator[Callable[[Path], object]]:
    """A factory: ``drive_node(plant_file)`` is a booted ``DriveNode`` on a virtual bus of its own, its
    firmware stepped by the test (no firmware thread); shut down after the test."""
    import uuid

    import can

    from drive_emulator.firmware import Firmware
    from drive_emulator.node import DriveNetwork, DriveNode

    made: list[tuple[DriveNode, DriveNetwork, can.BusABC]] = []

    def make(plant_file: Path) -> DriveNode:
        drive_bus = can.Bus(interface="virtual", channel=f"test-node-{uuid.uuid4()}")
        fw = Firmware(load_plant(plant_file))
        fw.prepare()
        network = DriveNetwork(drive_bus)
        network.NOTIFIER_CYCLE = 0.05
        network.connect()
        drive = DriveNode(fw, 1, network, tmp_path / f"params{len(made)}.json")
        drive.boot()
        made.append((drive, network, drive_bus))
        return drive

    try:
        yield make
    finally:
        for drive, network, drive_bus in made:
            drive.shutdown()
            network.notifier.stop(1.0)
            drive_bus.shutdown()


AXIS_PLANT = PLANTS / "montech-belt.toml"
AXIS_NODE_ID = 1


@dataclasses.dataclass
class Axis:
    """A drive node on a virtual bus of its own, its firmware stepped by the test, and a stock canopen
    ``BaseNode402`` host talking to it over SDO on the committed EDS (the ``axis`` fixture)."""

    firmware: Firmware
    node: DriveNode
    host: canopen.BaseNode402

    def run(self, seconds: float, chunk_ticks: int = 8) -> None:
        """Step the drive `seconds` of drive time in chunks, serving the node between them."""
        ticks = max(1, round(seconds * 4000))
        while ticks > 0:
            n = min(chunk_ticks, ticks)
            self.firmware.run(n)
            self.node.service()
            ticks -= n

    def run_until(self, predicate: Callable[[], bool], seconds: float, step_s: float = 0.005) -> float:
        """Step until `predicate` holds (drive time s it took), at most `seconds`; fails otherwise."""
        t = 0.0
        while not predicate():
            assert t < seconds, f"not within {seconds} s of drive time"
            self.run(step_s)
            t += step_s
        return t

    def read(self, index: int, subindex: int = 0):
        obj = self.host.sdo[index]
        return (obj if subindex == 0 and not hasattr(obj, "subindices") else obj[subindex]).raw

    def write(self, index: int, subindex: int, value) -> None:
        obj = self.host.sdo[index]
        (obj if subindex == 0 and not hasattr(obj, "subindices") else obj[subindex]).raw = value

    def statusword(self) -> int:
        return self.read(0x6041)

    def abort(self, index: int, subindex: int, value) -> int:
        with pytest.raises(canopen.SdoAbortedError) as info:
            self.write(index, subindex, value)
        return info.value.code

    def enable(self, mode: int) -> None:
        self.write(0x6060, 0, mode)
        for cw in (0x06, 0x07, 0x0F):
            self.write(0x6040, 0, cw)
        assert self.statusword() & 0x6F == 0x27, hex(self.statusword())


@pytest.fixture
def axis(tmp_path: Path) -> Iterator[Axis]:
    """``Axis`` on montech-belt, node ``AXIS_NODE_ID``; shut down after the test."""
    import uuid

    import can

    from drive_emulator.contract.resources import EDS_FILE
    from drive_emulator.firmware import Firmware
    from drive_emulator.node import DriveNetwork, DriveNode

    channel = f"test-cia402-{uuid.uuid4()}"
    drive_bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    firmware = Firmware(load_plant(AXIS_PLANT))
    firmware.prepare()
    network = DriveNetwork(drive_bus)
    network.NOTIFIER_CYCLE = 0.05
    network.connect()
    node = DriveNode(firmware, AXIS_NODE_ID, network, tmp_path / "params.json")
    node.boot()
    host_network = canopen.Network()
    host_network.NOTIFIER_CYCLE = 0.05
    host_network.connect(interface="virtual", channel=channel)
    host = canopen.BaseNode402(AXIS_NODE_ID, str(EDS_FILE))
    host_network.add_node(host)
    host.sdo.RESPONSE_TIMEOUT = 2.0
    try:
        yield Axis(firmware, node, host)
    finally:
        host_network.disconnect()
        node.shutdown()
        network.notifier.stop(1.0)
        drive_bus.shutdown()
