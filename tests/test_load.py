"""Tuning sessions with every core busy: no stream sample may be lost at the source (issue 11, item 4).

A CPU hog per core runs for the whole session (``cpu_hogs``), and the host's receive queue holds only
a few frames, so a host slowed by the load fills it and the drive's sends meet a full queue, as on a
loaded SocketCAN bus (ENOBUFS). The drive's time is its own: when it cannot send a stream frame it
waits (its clock lags) and the session still gets every sample.
"""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

import pytest
from conftest import PLANTS
from sessions import VELOCITY_ONLY, bench

from drive_emulator.contract import bus
from tuner_host.client import DriveClient
from tuner_host.session import TuneOptions, TuningSession

# the host's receive queue, frames: with 8 the drive of today's code (1 ms send timeout) dropped about
# 160 of 36,000 stream frames per session on 2 busy cores, with 64 none
HOST_RX_FRAMES = 8


def _read(client: DriveClient, address: bus.ObjectAddress) -> int:
    """A stream counter by SDO (the tuner reads none of them: DriveClient has no method for it)."""
    return int(client.node.sdo.get_variable(address.index, address.subindex).raw)


@pytest.mark.parametrize("pacing", ["realtime", "free"])
def test_session_with_a_cpu_hog_per_core_tunes_with_no_sample_lost(
    pacing: str, cpu_hogs: list[subprocess.Popen], tmp_path: Path
) -> None:
    drive_bench = bench(PLANTS / "montech-belt.toml", tmp_path, pacing, host_rx_frames=HOST_RX_FRAMES)
    with drive_bench as (drive, network, client):
        options = TuneOptions(loops=VELOCITY_ONLY)
        session = TuningSession(network, client, options, report_dir=tmp_path / "report")
        report = session.run()
        frames_lost = _read(client, bus.STREAM_FRAMES_LOST)  # given up: the bus took none for about 1 s
        send_waits = _read(client, bus.STREAM_SEND_WAITS)  # found the transmit queue full and waited
        recorder_overflow = drive.node.recorder_overflow
    assert all(hog.poll() is None for hog in cpu_hogs), "a CPU hog ended before the session did"
    assert report["outcome"] == "tuned", report["messages"]
    lost = {name: capture.lost for name, capture in session.state.captures.items()}
    assert set(lost) >= {"open_loop", "verify"}
    assert lost == dict.fromkeys(lost, 0)
    assert report["measurement"]["lost_samples"] == 0
    # a capture measured again because it lost samples leaves a message; none may have been needed
    assert not [m for m in report["messages"] if re.search(r"lost \d+ of \d+ samples", m)]
    assert frames_lost == 0
    # the load did what it is for: the drive met a full queue (about 60 to 120 times per session)
    assert send_waits > 0
    assert recorder_overflow == 0
