"""The tuning session over CAN against the emulated drive: results on several plants, and rollback."""

from __future__ import annotations

import dataclasses
import errno
import json
import os
import re
import threading
import time
import uuid
from pathlib import Path

import can
import numpy as np
import pytest
from conftest import PLANTS
from sessions import VELOCITY_ONLY, bench, tune

from drive_emulator.contract import bus
from drive_emulator.contract.model import plant_response
from drive_emulator.contract.plant import load_plant
from drive_emulator.firmware import Firmware
from tuner_host.capture import StreamCapture
from tuner_host.pi_design import design_pi
from tuner_host.report_json import complex_from_json
from tuner_host.session import TuneOptions, TuningError, TuningSession


def assert_restored(firmware: Firmware, original: dict) -> None:
    """The drive ends with its original parameters, disabled, not exciting."""
    status = firmware.status()
    assert status.state in ("disabled", "fault")
    assert not status.exciting
    now = firmware.params.as_dict(writable_only=True)
    changed = {k: (original[k], now[k]) for k in original if now[k] != original[k]}
    assert not changed, changed


def test_measured_G_matches_the_analytic_model(montech_session):
    """The session's G (from L = V/E over CAN) against drive-model.md's loop: within 1 dB and 5 deg
    from 10 Hz to 1 kHz wherever the coherence is >= 0.9."""
    report, firmware = montech_session.report, montech_session.firmware
    f = np.array(report["plant_frf"]["freq_hz"])
    G = complex_from_json(report["plant_frf"]["G"])
    coherence = np.array(report["measurement"]["coherence"])
    band = (f >= 10) & (f <= 1000) & (coherence >= 0.9)
    assert band.sum() > 300
    ratio = G[band] / plant_response(firmware.plant, f[band])
    assert np.abs(20 * np.log10(np.abs(ratio))).max() < 1.0
    assert np.abs(np.degrees(np.angle(ratio))).max() < 5.0


def test_montech_session_outputs(montech_session):
    report, firmware, folder = montech_session.report, montech_session.firmware, montech_session.folder
    for name in (
        "report.json",
        "report.html",
        "session.log",
        "samples.npz",
        "params_before.json",
        "params_after.json",
        "open_loop_bode.png",
        "closed_loop_bode.png",
        "nichols.png",
        "coherence.png",
        "gain_increase.png",
        "step_response.png",
    ):
        assert (folder / name).exists(), name
    written = json.loads((folder / "report.json").read_text())
    for key in (
        "schema",
        "node_id",
        "plant",
        "target",
        "before",
        "measurement",
        "plant_frf",
        "result",
        "predicted",
        "verified",
        "outcome",
        "timing",
    ):
        assert key in written, key
    assert written["outcome"] == "tuned"
    assert set(written["verified"]["step"]) == {
        "overshoot_pct",
        "rise_time_s",
        "settling_time_s",
        "final_error",
    }
    # the CAN log is a candump -L file that python-can reads back, with both directions in it
    ids = {m.arbitration_id for m in can.LogReader(str(folder / "session.log"))}
    assert {0x601, 0x581, 0x281, 0x700 + written["host_node_id"], 0x701} <= ids
    assert written["host_node_id"] in range(0x40, 0x80)
    assert (
        f"host node id 0x{written['host_node_id']:02X} (chosen: no heartbeat of it on the bus)"
        in written["messages"]
    )
    # the drive holds what the report says, and is left disabled
    assert firmware.params.get("velocity_loop.Kp") == pytest.approx(report["result"]["Kp"], rel=1e-6)
    assert firmware.status().state == "disabled" and not firmware.status().exciting


@pytest.mark.parametrize("plant_name", ["rigid-motor", "two-mass-1to9", "montech-belt"])
def test_verified_loop_keeps_the_target(plant_name, tmp_path, montech_session):
    """Verified peaking within 0.5 dB of the target, verified bandwidth within 10 % of the predicted;
    the default's design is never narrower than the best PI-only tuning on the same data (the peaking
    oval's), and on the compliant plants its filters widen the loop by more than 10 %."""
    if plant_name == "montech-belt":
        report = montech_session.report
    else:
        report, _ = tune(PLANTS / f"{plant_name}.toml", tmp_path, report=False)
    target = report["target"]["peaking_db"]
    verified, predicted = report["verified"], report["predicted"]
    assert report["outcome"] == "tuned"
    assert abs(verified["peaking_db"] - target) <= 0.5
    assert verified["bandwidth_hz"] == pytest.approx(predicted["bandwidth_hz"], rel=0.10)
    assert verified["gain_margin_db"] > 0 and verified["phase_margin_deg"] > 0
    f = np.array(report["plant_frf"]["freq_hz"])
    G = complex_from_json(report["plant_frf"]["G"])
    coherence = np.array(report["measurement"]["coherence"])
    pi_only = design_pi(f, G, (), target, coherence)
    ratio = predicted["bandwidth_hz"] / pi_only.predicted.bandwidth_hz
    print(f"{plant_name}: bandwidth of the design / best PI-only = {ratio:.2f}")
    assert ratio > (1.0 if plant_name == "rigid-motor" else 1.1)
    if plant_name != "rigid-motor":
        assert report["result"]["filters"]


def test_measured_G_with_velocity_noise(tmp_path):
    """With noise on the velocity estimate the excitation-instrument estimate stays within bounds."""
    plant = load_plant(PLANTS / "montech-belt.toml")
    noisy = dataclasses.replace(plant, drive=dataclasses.replace(plant.drive, velocity_noise=0.05))
    # At a bin of coherence 0.9 the phase error of an average over P periods has a standard deviation
    # of about sqrt((1 - 0.9) / (2 P 0.9)) rad: 4.8 deg at 8 periods, so a few bins near the threshold
    # broke 5 deg in about a third of the runs. 64 periods of a 10-bit PRBS (3.9 Hz resolution) bring it
    # to 1.7 deg.
    report, _ = tune(noisy, tmp_path, report=False, dry_run=True, periods=64, prbs_bits=10)
    f = np.array(report["plant_frf"]["freq_hz"])
    G = complex_from_json(report["plant_frf"]["G"])
    coherence = np.array(report["measurement"]["coherence"])
    band = (f >= 10) & (f <= 1000) & (coherence >= 0.9)
    assert band.sum() > 100
    ratio = G[band] / plant_response(noisy, f[band])
    assert np.abs(20 * np.log10(np.abs(ratio))).max() < 1.0
    assert np.abs(np.degrees(np.angle(ratio))).max() < 5.0
    assert report["outcome"] == "dry_run"


# ---------------------------------------------------------------------------------------------- rollback
def _run_with(
    tmp_path: Path, sabotage, plant=PLANTS / "montech-belt.toml"
) -> tuple[Exception, Firmware, dict]:
    """Run a session while `sabotage(drive, client, session)` strikes from another thread once the
    session's first measurement is under way; return the error, the firmware and its original values."""
    with bench(plant, tmp_path) as (drive, network, client):
        original = drive.firmware.params.as_dict(writable_only=True)
        session = TuningSession(network, client, TuneOptions(), report_dir=tmp_path / "report")

        def strike() -> None:
            deadline = time.monotonic() + 30
            while not drive.firmware.exciting and time.monotonic() < deadline:
                time.sleep(0.001)
            sabotage(drive, client, session)

        thread = threading.Thread(target=strike, daemon=True)
        thread.start()
        with pytest.raises(TuningError) as error:
            session.run()
        thread.join(5)
        time.sleep(0.2)
        return error.value, drive.firmware, original


def test_rollback_on_a_drive_fault(tmp_path):
    error, firmware, original = _run_with(
        tmp_path, lambda drive, client, session: drive.firmware.raise_fault(bus.FAULT_OVERSPEED)
    )
    assert "fault" in str(error) and "restored" in str(error)
    assert "drive disabled, excitation off (read back)" in str(error)
    assert_restored(firmware, original)


def test_rollback_on_a_heartbeat_gap(tmp_path):
    """The host's heartbeat stops mid-session: the drive's watchdog disables it and restores the
    session snapshot; the session fails and says so."""

    def gap(drive, client, session):
        client.stop_heartbeat()
        client.start_heartbeat = lambda *a, **k: None  # it stays silent

    error, firmware, original = _run_with(tmp_path, gap)
    assert firmware.status().faults == ("host_heartbeat_lost",)
    assert_restored(firmware, original)
    # the host's rollback reads the drive back over the working bus: it confirms what the watchdog did
    assert "the original parameters are in place" in str(error), str(error)


def test_rollback_on_lost_samples(tmp_path, monkeypatch):
    """The host loses 20 % of the stream frames: the measurement is tried 3 times, then refused and
    everything restored."""
    rng = np.random.default_rng(1)
    receive, stop = StreamCapture.on_message_received, StreamCapture.stop
    captures = []

    def lossy(self, msg):
        if rng.random() > 0.2:
            receive(self, msg)

    def counted_stop(self):
        captures.append(1)
        return stop(self)

    monkeypatch.setattr(StreamCapture, "on_message_received", lossy)
    monkeypatch.setattr(StreamCapture, "stop", counted_stop)
    error, firmware, original = _run_with(tmp_path, lambda *a: None)
    assert "lost samples" in str(error) and "in measurement ranging after 3 tries" in str(error)
    assert len(captures) == 3
    assert_restored(firmware, original)


def test_a_measurement_that_lost_samples_once_is_measured_again(tmp_path, monkeypatch):
    """The host drops 20 % of the stream in the first open-loop capture only: that measurement is
    repeated with the same settings, the session ends tuned and its messages say so."""
    rng = np.random.default_rng(2)
    receive, stop, capture = StreamCapture.on_message_received, StreamCapture.stop, TuningSession._capture
    lossy = {"armed": False, "done": False}

    def first_open_loop_lossy(self, name, *args, **kwargs):
        lossy["armed"] = name == "open_loop" and not lossy["done"]
        return capture(self, name, *args, **kwargs)

    def dropping(self, msg):
        if not (lossy["armed"] and rng.random() < 0.2):
            receive(self, msg)

    def stop_once(self):
        lossy["done"] |= lossy["armed"]
        lossy["armed"] = False
        return stop(self)

    monkeypatch.setattr(TuningSession, "_capture", first_open_loop_lossy)
    monkeypatch.setattr(StreamCapture, "on_message_received", dropping)
    monkeypatch.setattr(StreamCapture, "stop", stop_once)
    report, firmware = tune(PLANTS / "rigid-motor.toml", tmp_path, report=False)
    assert lossy["done"]
    assert report["outcome"] == "tuned"
    again = [m for m in report["messages"] if "measuring again" in m]
    assert len(again) == 1, report["messages"]
    assert re.fullmatch(
        r"measurement open_loop lost \d+ of \d+ samples \((1\d|2\d)\.\d %\); measuring again \(try 2 of 3\)",
        again[0],
    ), again
    assert report["measurement"]["lost_samples"] == 0


def test_counter_progression_leaves_out_stray_and_repeated_frames_not_gaps():
    """One frame far ahead or behind the counter's progression, and a repeated counter, are left out;
    a real gap (lost samples) is kept, also across the counter's wrap."""
    from tuner_host.capture import CounterProgression

    counters = [16380, 16381, 9000, 16382, 16383, 16383, 0, 16000, 1, 2, 40, 41, 42]
    expected = [16380, 16381, 16382, 16383, 0, 1, 2, 40, 41, 42]
    progression = CounterProgression()
    kept = []
    for counter in counters:
        kept.extend(progression.keep(counter, counter))
    assert kept == expected
    assert progression.foreign == 3  # 9000, the repeated 16383, 16000
    assert progression.advance == (42 - 16380) % 16384


def test_a_stray_sender_does_not_keep_a_stalled_stream_alive():
    """The drive's stream stops while another sender goes on repeating a frame on its id: the capture
    reports the stall (after stall_s), it does not wait for ever on frames it leaves out."""
    capture = StreamCapture(1)
    capture.start()
    capture.anchor(0)
    frame = can.Message(arbitration_id=0x281, data=bytes(8), is_extended_id=False)  # counter 0
    capture.on_message_received(frame)
    stop = threading.Event()

    def stray_sender() -> None:  # for 3 s at most, so that a capture fooled by it fails, not hangs
        deadline = time.monotonic() + 3.0
        while not stop.wait(0.01) and time.monotonic() < deadline:
            capture.on_message_received(frame)

    sender = threading.Thread(target=stray_sender, daemon=True)
    sender.start()
    try:
        start = time.monotonic()
        assert capture.wait_for_tick(100, stall_s=0.3) is False
        assert time.monotonic() - start < 2.0
    finally:
        stop.set()
        sender.join(1.0)
    assert capture.stop().shape[0] == 1


def test_a_stray_frame_on_the_stream_id_is_left_out(tmp_path):
    """Another sender puts one frame with a far-off counter on 0x281 during a measurement: the capture
    leaves it out (and says so) instead of failing with nearly every sample "lost"."""
    with bench(PLANTS / "rigid-motor.toml", tmp_path) as (drive, network, client):
        session = TuningSession(network, client, TuneOptions(dry_run=True))

        def strike() -> None:
            deadline = time.monotonic() + 30
            while not drive.firmware.exciting and time.monotonic() < deadline:
                time.sleep(0.001)
            time.sleep(0.05)
            counter = (drive.firmware.status().tick + 8000) % 16384
            # from the host's own bus handle: it receives its own frames, as from another sender
            data = [counter & 0xFF, counter >> 8, *[0] * 6]
            network.bus.send(can.Message(arbitration_id=0x281, data=data, is_extended_id=False))

        thread = threading.Thread(target=strike, daemon=True)
        thread.start()
        report = session.run()
        thread.join(5)
    assert report["outcome"] == "dry_run"
    stray = [m for m in report["messages"] if m.startswith("frames left out on the stream id 0x281")]
    assert stray == [
        "frames left out on the stream id 0x281: 1 (they did not continue the tick counter: another sender)"
    ], report["messages"]


def test_measure_reports_the_present_loop_and_changes_nothing(tmp_path):
    """``measure``: the loop with the drive's present gains, measured against the analytic model of
    that loop; the drive keeps its parameters and ends disabled."""
    with bench(PLANTS / "montech-belt.toml", tmp_path) as (drive, network, client):
        original = drive.firmware.params.as_dict(writable_only=True)
        report = TuningSession(network, client, TuneOptions(measure_only=True)).run()
        assert_restored(drive.firmware, original)
        plant = drive.firmware.plant
    from drive_emulator.contract.model import open_loop_response
    from tuner_host.metrics import loop_metrics

    f = np.geomspace(1, 1999, 4000)
    expected = loop_metrics(
        f, open_loop_response(plant, original["velocity_loop.Kp"], original["velocity_loop.Tn"], [], f)
    )
    measured = report["verified"]
    assert report["outcome"] == "measured"
    assert measured["bandwidth_hz"] == pytest.approx(expected.bandwidth_hz, rel=0.05)
    assert measured["peaking_db"] == pytest.approx(expected.peaking_db, abs=0.3)
    assert measured["phase_margin_deg"] == pytest.approx(expected.phase_margin_deg, abs=3.0)


def test_cli_demo_json_and_errors(tmp_path, capsys):
    from tuner_host.cli import main

    assert main(["demo", "--json", "--report", str(tmp_path / "r")]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["outcome"] == "tuned" and out["plant"] == "montech-belt"
    assert (tmp_path / "r" / "report.html").exists()
    # no node on an empty bus: a clear message and a non-zero exit
    assert main(["tune", "--interface", "virtual", "--channel", f"empty-{uuid.uuid4().hex}"]) == 3
    assert "no node 1 on the bus" in capsys.readouterr().err
    assert main(["tune", "--interface", "no-such-interface", "--channel", "x"]) == 2
    assert "cannot open CAN interface 'no-such-interface'" in capsys.readouterr().err


def test_params_commands(tmp_path, capsys):
    """params get / set / dump / load / save / restore against the emulated drive."""
    from tuner_host.cli import main

    # the CLI opens its own network on the drive's channel
    channel = f"params-{uuid.uuid4().hex}"
    drive_bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    from drive_emulator.emulator import DriveEmulator

    drive = DriveEmulator.from_plant_file(PLANTS / "montech-belt.toml", 1, tmp_path / "stored.json")
    drive.start(drive_bus, pacing="realtime")
    bus = ["--interface", "virtual", "--channel", channel]
    try:
        assert main(["params", "set", "velocity_loop.Kp=0.07", "filter1.type=lag1", *bus]) == 0
        assert drive.firmware.get("velocity_loop.Kp") == pytest.approx(0.07)
        assert drive.firmware.get("filter1.type") == "lag1"
        assert main(["params", "get", "velocity_loop.Kp", "filter1.type", *bus]) == 0
        out = capsys.readouterr().out
        assert "velocity_loop.Kp = 0.07" in out and "filter1.type = lag1" in out
        assert main(["params", "dump", "--file", str(tmp_path / "dump.json"), *bus]) == 0
        assert main(["params", "set", "velocity_loop.Kp=1000", *bus]) == 2  # refused, with the reason
        assert "out of range" in capsys.readouterr().err
        assert main(["params", "set", "velocity_loop.Kp=0.02", *bus]) == 0
        assert main(["params", "load", "--file", str(tmp_path / "dump.json"), *bus]) == 0
        assert drive.firmware.get("velocity_loop.Kp") == pytest.approx(0.07)
        assert main(["params", "save", *bus]) == 0
        assert json.loads((tmp_path / "stored.json").read_text())["parameters"][
            "velocity_loop.Kp"
        ] == pytest.approx(0.07)
        assert main(["params", "restore", *bus]) == 0
        assert drive.firmware.get("velocity_loop.Kp") == 0.05
    finally:
        drive.stop()
        drive_bus.shutdown()


# ---------------------------------------------------------------------------------------------- full disks
def test_a_full_disk_stops_the_session_log_not_the_host(tmp_path, monkeypatch):
    """The session log's writes fail with ENOSPC after 3000 frames (mid-measurement): the host's
    receive thread goes on, so the tuner itself rolls back (no watchdog fault), reads the drive's state
    back and names the file and the reason."""
    from can.io.canutils import CanutilsLogWriter

    write = CanutilsLogWriter.on_message_received
    written = [0]

    def filling(self, msg):
        written[0] += 1
        if written[0] > 3000:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))  # a file object's error: no file name
        write(self, msg)

    monkeypatch.setattr(CanutilsLogWriter, "on_message_received", filling)
    error, firmware, original = _run_with(tmp_path, lambda *a: None)
    text = str(error)
    assert f"cannot write {tmp_path / 'report' / 'session.log'}: No space left on device" in text
    assert "drive disabled, excitation off (read back)" in text
    assert_restored(firmware, original)
    assert firmware.status().faults == ()  # the tuner's rollback, not its watchdog


def test_a_full_disk_after_the_commit_says_the_tuning_is_in_the_drive(tmp_path, monkeypatch):
    """report.json hits a full disk after the commit (half of it fits): the message names the file and
    the reason and says that the new tuning IS in the drive; report.json is never left truncated."""
    write_text = Path.write_text

    def full(self, data, *args, **kwargs):
        if "report.json" in self.name:
            write_text(self, data[: len(data) // 2], *args, **kwargs)  # what fitted
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return write_text(self, data, *args, **kwargs)

    monkeypatch.setattr(Path, "write_text", full)
    folder = tmp_path / "report"
    with bench(PLANTS / "rigid-motor.toml", tmp_path) as (drive, network, client):
        session = TuningSession(network, client, TuneOptions(loops=VELOCITY_ONLY), report_dir=folder)
        with pytest.raises(TuningError) as error:
            session.run()
        firmware = drive.firmware
    text = str(error.value)
    assert f"cannot write {folder / 'report.json'}: No space left on device" in text
    assert "the new tuning IS in the drive: committed" in text
    assert session.report["outcome"] == "tuned"
    assert firmware.get("velocity_loop.Kp") == pytest.approx(session.report["result"]["Kp"], rel=1e-6)
    assert firmware.status().state == "disabled"
    assert not (folder / "report.json").exists()  # no truncated file, nor a temporary one
    assert [p.name for p in folder.iterdir() if p.name.startswith(".")] == []


def test_save_that_the_drive_refuses_names_the_drives_reason(tmp_path, monkeypatch):
    """--save with the drive's parameter store failing (its disk full): the message gives the drive's
    reason (0x2130 sub 4) and says the new tuning is in the drive but not stored."""
    from drive_emulator.node import DriveNode

    def full(self):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(self.param_file))

    monkeypatch.setattr(DriveNode, "save_parameters", full)
    with bench(PLANTS / "rigid-motor.toml", tmp_path) as (drive, network, client):
        with pytest.raises(TuningError) as error:
            TuningSession(network, client, TuneOptions(save=True, loops=VELOCITY_ONLY)).run()
        firmware = drive.firmware
    text = str(error.value)
    assert "the drive refused storing the parameters (0x1010)" in text and "No space left on device" in text
    assert "the new tuning IS in the drive: committed (not stored" in text
    assert firmware.status().state == "disabled"
