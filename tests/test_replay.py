"""Replay of captured session logs: identical results offline, tolerance to damaged logs, playback."""

from __future__ import annotations

import json
import threading
import time
import uuid
from pathlib import Path

import can
import numpy as np
import pytest
from sessions import tune

from tuner_host.cli import analyse_frames, main, play
from tuner_host.logfile import read_log
from tuner_host.replay import Frames, ReplayError
from tuner_host.report import complex_from_json

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def live(tmp_path_factory):
    """A live session on the default plant, with its report and CAN log."""
    tmp = tmp_path_factory.mktemp("live")
    report, _ = tune(ROOT / "plants" / "montech-belt.toml", tmp)
    return report, tmp / "report" / "session.log", tmp


def replay(path: Path, **kwargs) -> dict:
    log = read_log(path)
    reports = analyse_frames(Frames.from_log(log), kwargs.get("node_id"), 1.0, {})
    assert len(reports) == 1
    return reports[0]


def assert_same(replayed: dict, live: dict) -> None:
    """Bit for bit: the result and every FRF array."""
    assert replayed["result"] == live["result"]
    for section, key in (("measurement", "L"), ("plant_frf", "G")):
        np.testing.assert_array_equal(
            complex_from_json(replayed[section][key]), complex_from_json(live[section][key])
        )
    assert replayed["measurement"]["coherence"] == live["measurement"]["coherence"]
    assert replayed["measurement"]["freq_hz"] == live["measurement"]["freq_hz"]
    assert replayed["fit"] == live["fit"]
    assert replayed["verified"] == live["verified"]
    assert replayed["outcome"] == live["outcome"]


def test_replay_of_the_candump_log_is_bit_for_bit(live):
    report, log, _ = live
    assert_same(replay(log), report)


def test_replay_command_writes_the_same_report(live, tmp_path, capsys):
    report, log, _ = live
    assert main(["replay", str(log), "--node-id", "1", "--report", str(tmp_path / "r"), "--json"]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed["result"] == report["result"]
    written = json.loads((tmp_path / "r" / "report.json").read_text())
    assert written["result"] == report["result"] and (tmp_path / "r" / "nichols.png").exists()


@pytest.mark.parametrize("suffix", [".asc", ".blf"])
def test_replay_of_python_can_formats(live, tmp_path, suffix):
    """The same traffic written by python-can's Logger as asc / blf replays to the same result."""
    report, log, _ = live
    path = tmp_path / f"session{suffix}"
    with can.Logger(str(path)) as writer:
        for message in can.LogReader(str(log)):
            writer.on_message_received(message)
    assert_same(replay(path), report)


def _damaged(lines: list[str], rng: np.random.Generator) -> list[str]:
    """Each oddity of the field mixed in, with real foreign traffic."""
    out = ["# captured on the machine", ""]
    for i, line in enumerate(lines):
        out.append(line)
        if i % 997 == 0:
            out.append("(1700000000.000000) vcan0 123#DEADBEEF")  # another node's traffic
            out.append("(1700000000.000001) vcan0 18FF50E5#0102030405060708")  # J1939, extended
            out.append("(1700000000.000002) vcan0 7E8##1" + "11" * 12)  # CAN FD
            out.append("(1700000000.000003) vcan0 20000080#0000000000000000")  # error frame
            out.append("(1700000000.000004) vcan0 321#R")  # RTR
        if i % 4001 == 0:
            out.append("DROPCOUNT: dropped 3 CAN frame(s) on 'vcan0' socket (total drops 3)")
            out.append("this is not a frame \x00\xff")
            out.append("(1699999999.000000) vcan0 555#00")  # a timestamp that goes backwards
    out.append(lines[-1][: len(lines[-1]) // 2])  # a truncated last line
    return out


def test_replay_of_a_damaged_log(live, tmp_path):
    report, log, _ = live
    lines = log.read_text().splitlines()
    damaged = tmp_path / "damaged.log"
    damaged.write_text("\n".join(_damaged(lines, np.random.default_rng(1))) + "\n")
    parsed = read_log(damaged)
    assert parsed.problems, "the broken lines are reported"
    assert sum(d.count for d in parsed.dropcounts) > 0
    replayed = replay(damaged, node_id=1)
    assert_same(replayed, report)
    assert replayed["replay"]["foreign_frames"] > 0 if "foreign_frames" in replayed["replay"] else True


def test_replay_reports_lost_stream_frames(live, tmp_path):
    """5 % of the stream frames removed: the loss is reported per measurement; the result stays close."""
    report, log, _ = live
    rng = np.random.default_rng(2)
    lines = [ln for ln in log.read_text().splitlines() if not (" 281#" in ln and rng.random() < 0.05)]
    cut = tmp_path / "lossy.log"
    cut.write_text("\n".join(lines) + "\n")
    replayed = replay(cut)
    shares = [m["lost_share"] for m in replayed["replay"]["measurements"]]
    assert all(0.02 < s < 0.08 for s in shares), shares
    assert replayed["result"]["Kp"] == pytest.approx(report["result"]["Kp"], rel=0.05)
    lost = [m["lost"] for m in replayed["replay"]["measurements"]]
    assert replayed["measurement"]["lost_samples"] == lost[-2]  # the open-loop one


def test_a_log_without_a_measurement_says_so(tmp_path, capsys):
    empty = tmp_path / "foreign.log"
    empty.write_text("(1700000000.000000) vcan0 123#DEADBEEF\n(1700000000.100000) vcan0 124#00\n")
    with pytest.raises(ReplayError, match="no measurement"):
        replay(empty)
    assert main(["replay", str(empty)]) == 2
    assert "no measurement" in capsys.readouterr().err
    assert main(["replay", str(tmp_path / "missing.log")]) == 2


def test_playback_to_a_listener_equals_the_offline_replay(live, capsys):
    """Playback onto one virtual bus, `servo-tune listen` on another handle of it: the listener's
    result equals the live (and so the offline) one."""
    report, log, _ = live
    channel = f"play-{uuid.uuid4().hex}"
    outcome: dict = {}

    def listen() -> None:
        outcome["code"] = main(
            [
                "listen",
                "--interface",
                "virtual",
                "--channel",
                channel,
                "--node-id",
                "1",
                "--duration",
                "120",
                "--json",
            ]
        )

    listener = threading.Thread(target=listen)
    listener.start()
    time.sleep(1.0)  # the listener's bus is open
    play(read_log(log), "virtual", channel, 50.0)
    listener.join(150)
    assert outcome.get("code") == 0
    listened = json.loads(capsys.readouterr().out)
    assert listened["result"] == report["result"]
    assert listened["verified"] == json.loads(json.dumps(report["verified"]))
