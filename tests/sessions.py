"""Shared test helpers: an emulated drive and a host network on one in-process virtual bus."""

from __future__ import annotations

import uuid
from contextlib import contextmanager
from pathlib import Path

import can
import canopen

from drive_emulator.emulator import DriveEmulator
from drive_emulator.firmware import Firmware
from tuner_host.client import DriveClient
from tuner_host.session import TuneOptions, TuningSession


@contextmanager
def bench(plant_or_path, tmp_path: Path):
    """A free-running emulated drive (node 1) and a connected host network on one virtual channel."""
    channel = f"session-{uuid.uuid4().hex}"
    drive_bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    if isinstance(plant_or_path, Path):
        drive = DriveEmulator.from_plant_file(plant_or_path, 1, param_file=tmp_path / "params.json")
    else:
        drive = DriveEmulator(Firmware(plant_or_path), 1, param_file=tmp_path / "params.json")
    network = canopen.Network()
    drive.start(drive_bus, pacing="free")
    network.connect(interface="virtual", channel=channel, receive_own_messages=True)
    client = DriveClient(network, 1)
    try:
        yield drive, network, client
    finally:
        client.close()
        network.disconnect()
        drive.stop()
        drive_bus.shutdown()


def tune(plant_or_path, tmp_path: Path, **options) -> tuple[dict, Firmware]:
    with bench(plant_or_path, tmp_path) as (drive, network, client):
        session = TuningSession(network, client, TuneOptions(**options), report_dir=tmp_path / "report")
        report = session.run()
        return report, drive.firmware
