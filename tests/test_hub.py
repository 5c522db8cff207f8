"""`drive-emulator run` as a process: hub mode (python-can-remote on 127.0.0.1) and its clean stop.

The drive's heartbeat is sent by its firmware thread, not by a cyclic task of the bus: python-can-remote
0.3's cyclic task cannot be modified, so every NMT state change used to stop the heartbeat or make the
hub drop the drive. Ctrl-C (SIGINT) and SIGTERM end `drive-emulator run` with status 0 and no traceback.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

from sessions import ENV, hub_and_drive

from tuner_host.logfile import read_log
from tuner_host.replay import Frames, replay_frames


def servo_tune(url: str, report: Path) -> subprocess.CompletedProcess:
    command = ["-m", "tuner_host", "tune", "--interface", "remote", "--channel", url]
    return subprocess.run(
        [sys.executable, *command, "--report", str(report), "--json"],
        capture_output=True,
        text=True,
        timeout=240,
        env=ENV,
    )


def test_two_tunes_in_a_row_over_the_hub_then_ctrl_c(tmp_path: Path) -> None:
    """`make hub`, `drive-emulator run --interface remote` and two `servo-tune tune` runs in a row, as
    processes over python-can-remote on 127.0.0.1 (the cross-process bus for machines without vcan;
    each NMT start used to break the hub's cyclic heartbeat): both tune within the target, rc 0, and
    each tuner's log replays offline to its result; then SIGINT ends the emulator with rc 0 and no
    traceback."""
    processes: list[subprocess.Popen] = []
    with hub_and_drive(tmp_path, processes=processes) as url:
        for run in (1, 2):
            tuner = servo_tune(url, tmp_path / f"report{run}")
            assert tuner.returncode == 0, f"run {run}: {tuner.stderr}"
            report = json.loads(tuner.stdout)
            assert report["outcome"] == "tuned", f"run {run}"
            assert abs(report["verified"]["peaking_db"] - 1.0) <= 0.5, f"run {run}"
            log = read_log(tmp_path / f"report{run}" / "session.log")
            (replayed,) = replay_frames(Frames.from_log(log), 1, 1.0)
            assert replayed["result"] == report["result"], f"run {run}"
        drive = processes[1]
        drive.send_signal(signal.SIGINT)
        returncode = drive.wait(20)
    stderr = (tmp_path / "drive-emulator.err").read_text()
    assert returncode == 0, stderr
    assert "Traceback" not in stderr, stderr
    assert "stopping (drives disabled)" in stderr


def test_sigterm_ends_the_emulator_cleanly(tmp_path: Path) -> None:
    """SIGTERM (what a service manager or `kill` sends) ends `drive-emulator run` as Ctrl-C does."""
    command = ["-m", "drive_emulator", "run", "--interface", "virtual", "--channel", f"t-{uuid.uuid4().hex}"]
    with (tmp_path / "err").open("w") as err:
        drive = subprocess.Popen(
            [sys.executable, *command, "--param-file", str(tmp_path / "p.json")],
            stdout=subprocess.DEVNULL,
            stderr=err,
            env=ENV,
        )
    try:
        deadline = time.monotonic() + 30
        while "Ctrl-C stops" not in (tmp_path / "err").read_text() and time.monotonic() < deadline:
            assert drive.poll() is None, (tmp_path / "err").read_text()
            time.sleep(0.1)
        drive.send_signal(signal.SIGTERM)
        returncode = drive.wait(20)
    finally:
        if drive.poll() is None:
            drive.kill()
            drive.wait(10)
    stderr = (tmp_path / "err").read_text()
    assert returncode == 0, stderr
    assert "Traceback" not in stderr and "stopping (drives disabled)" in stderr, stderr
