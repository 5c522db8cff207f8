"""Shared test helpers: an emulated drive and a host network on one in-process virtual bus."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
import uuid
from contextlib import contextmanager
from pathlib import Path

import can
import canopen

from drive_emulator.emulator import DriveEmulator
from drive_emulator.firmware import Firmware
from tuner_host.client import DriveClient
from tuner_host.session import TuneOptions, TuningSession

VELOCITY_ONLY = ("velocity",)
"""``TuneOptions.loops`` of the test sessions that check the velocity loop: the library's default, the
cascade, adds the position stage (1 to 3 s a session on the suite plants, 6 to 10 s without it)."""


@contextmanager
def bench(plant_or_path, tmp_path: Path, pacing: str | float = "free", host_rx_frames: int = 0):
    """An emulated drive (node 1, free-running unless `pacing` says otherwise) and a connected host
    network on one virtual channel. `host_rx_frames` > 0 bounds the host's receive queue: a send to a
    full queue waits, then fails (like a SocketCAN send with ENOBUFS when the reader lags)."""
    channel = f"session-{uuid.uuid4().hex}"
    drive_bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    if isinstance(plant_or_path, Path):
        drive = DriveEmulator.from_plant_file(plant_or_path, 1, param_file=tmp_path / "params.json")
    else:
        drive = DriveEmulator(Firmware(plant_or_path), 1, param_file=tmp_path / "params.json")
    network = canopen.Network()
    drive.start(drive_bus, pacing=pacing)
    network.connect(
        interface="virtual", channel=channel, receive_own_messages=True, rx_queue_size=host_rx_frames
    )
    client = DriveClient(network, 1)
    try:
        yield drive, network, client
    finally:
        client.close()
        network.disconnect()
        drive.stop()
        drive_bus.shutdown()


def tune(plant_or_path, tmp_path: Path, report: bool = True, **options) -> tuple[dict, Firmware]:
    """A whole session with `options` (``TuneOptions``) on a bench; its report and the drive's firmware.
    The loops are ``VELOCITY_ONLY`` unless `options` name them (``loops=("velocity", "position")`` for
    the cascade). With `report` the session writes its folder ``tmp_path / "report"`` (report.json, the
    plots, the CAN log); ``report=False`` saves the plotting (about 3 s) where a test reads only the
    report."""
    options = {"loops": VELOCITY_ONLY, **options}
    with bench(plant_or_path, tmp_path) as (drive, network, client):
        folder = tmp_path / "report" if report else None
        report_ = TuningSession(network, client, TuneOptions(**options), report_dir=folder).run()
        return report_, drive.firmware


# ---------------------------------------------------------------------------------------------- processes
ENV = {**os.environ, "PYTHONUNBUFFERED": "1"}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextmanager
def hub_and_drive(
    tmp_path: Path, axes: dict[int, Path] | None = None, processes: list[subprocess.Popen] | None = None
):
    """A python-can-remote hub on 127.0.0.1 and `drive-emulator run` on it (node 1 on its default
    plant, or the `axes` node id -> plant file), as two processes; yields the hub's URL. `processes`,
    if given, receives the hub's and the drive's Popen. Both are stopped with SIGINT (then killed) at
    the end; the drive's stderr is in tmp_path / "drive-emulator.err"."""
    port = free_port()
    url = f"ws://127.0.0.1:{port}/"
    hub_cmd = ["-m", "can_remote", "-i", "virtual", "-c", f"hub{port}", "-H", "127.0.0.1", "-p", str(port)]
    drive_cmd = ["-m", "drive_emulator", "run", "--interface", "remote", "--channel", url]
    for node, plant in (axes or {}).items():
        drive_cmd += ["--axis", f"{node}:{plant}"]
    if not axes:
        drive_cmd += ["--param-file", str(tmp_path / "p.json")]
    procs = [] if processes is None else processes
    drive_err = tmp_path / "drive-emulator.err"
    try:
        procs.append(
            subprocess.Popen(
                [sys.executable, *hub_cmd], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=ENV
            )
        )
        time.sleep(1.5)
        with drive_err.open("w") as err:  # a file: its status lines never fill a pipe
            drive = subprocess.Popen(
                [sys.executable, *drive_cmd], stdout=subprocess.DEVNULL, stderr=err, text=True, env=ENV
            )
        procs.append(drive)
        time.sleep(3.0)
        assert drive.poll() is None, drive_err.read_text()
        yield url
    finally:
        for proc in reversed(procs):
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(10)
