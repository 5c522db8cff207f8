"""The command lines: drive-emulator's simulate writes the recorded signals, bad input gives clear errors;
servo-tune refuses bad options before sending, refuses a faulted drive and clears its faults on request."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
import uuid
from pathlib import Path

import can
import numpy as np
import pytest
from conftest import PLANTS, drive_on_bus

from drive_emulator.cli import main
from drive_emulator.contract.excitation import ExcitationSpec, excitation_sequence

PLANT = str(PLANTS / "montech-belt.toml")


def test_simulate_writes_every_channel(tmp_path):
    out = tmp_path / "run.npz"
    code = main(
        [
            "simulate",
            "--plant",
            PLANT,
            "--duration",
            "0.5",
            "--excitation",
            "prbs",
            "--amplitude",
            "5",
            "--set",
            "excitation.prbs_bits=9",
            "--set",
            "velocity_loop.Tn=0",
            "--out",
            str(out),
            "--quiet",
        ]
    )
    assert code == 0
    data = np.load(out)
    for channel in ("tick", "r", "e", "v", "i_cmd", "i", "theta", "excitation"):
        assert data[channel].shape == (2000,), channel
    np.testing.assert_array_equal(data["tick"], np.arange(2000))
    meta = json.loads(str(data["metadata"]))
    assert meta["parameters"]["velocity_loop.Tn"] == 0.0 and meta["plant"] == "montech-belt"
    # the recorded excitation is the documented sequence of those settings
    sequence = excitation_sequence(ExcitationSpec(kind="prbs", amplitude=5.0, prbs_bits=9))
    np.testing.assert_array_equal(data["excitation"], sequence.value_at(np.arange(2000)))
    np.testing.assert_allclose(data["e"], data["r"] - data["v"])


def test_out_of_range_setting_is_refused_with_the_range(tmp_path, capsys):
    code = main(
        [
            "simulate",
            "--plant",
            PLANT,
            "--duration",
            "0.1",
            "--set",
            "filter1.fZ=5000",
            "--out",
            str(tmp_path / "x.npz"),
        ]
    )
    assert code == 2
    err = capsys.readouterr().err
    assert "filter1.fZ" in err and "[1, 1800] Hz" in err
    assert not (tmp_path / "x.npz").exists()


def test_unknown_parameter_and_bad_plant(tmp_path, capsys):
    assert main(["simulate", "--plant", PLANT, "--duration", "0.1", "--set", "nope=1", "--out", "x.npz"]) == 2
    assert "unknown parameter 'nope'" in capsys.readouterr().err
    bad = tmp_path / "bad.toml"
    text = Path(PLANT).read_text()
    bad.write_text(text.replace("J = 1.5e-4", "J = -1.5e-4", 1))
    assert text != bad.read_text()
    assert main(["simulate", "--plant", str(bad), "--duration", "0.1", "--out", "x.npz"]) == 2
    err = capsys.readouterr().err
    assert "bad.toml" in err and "motor.J" in err


def test_python_dash_m_entry_point(tmp_path):
    out = tmp_path / "m.npz"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "drive_emulator",
            "simulate",
            "--plant",
            PLANT,
            "--duration",
            "0.05",
            "--velocity",
            "5",
            "--out",
            str(out),
            "--quiet",
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    assert "state enabled" in proc.stdout
    assert np.load(out)["v"][-1] > 1.0  # it accelerated towards the command


def test_run_reports_an_interface_that_cannot_be_opened(capsys):
    code = main(["run", "--interface", "no-such-interface", "--channel", "x", "--plant", PLANT])
    assert code == 2
    err = capsys.readouterr().err
    assert "cannot open CAN interface 'no-such-interface' channel 'x'" in err


def test_run_rejects_a_bad_axis_spec(capsys):
    assert main(["run", "--interface", "virtual", "--channel", "x", "--axis", "one:plant.toml"]) == 2
    assert "--axis expects ID:PLANT" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("priority", "refusal", "message"),
    [
        (100, None, "--realtime-priority must be in [1, 99] (got 100)"),
        (50, PermissionError(1, "Operation not permitted"), "--realtime-priority 50: not permitted"),
    ],
)
def test_run_refuses_a_realtime_priority_it_cannot_take(priority, refusal, message, capsys, monkeypatch):
    calls = []

    def sched_setscheduler(pid, policy, param):
        calls.append((pid, policy, param.sched_priority))
        if refusal is not None:
            raise refusal

    monkeypatch.setattr("drive_emulator.cli.os.sched_setscheduler", sched_setscheduler)
    argv = ["run", "--interface", "virtual", "--channel", f"rt-{uuid.uuid4()}", "--realtime-priority"]
    assert main([*argv, str(priority)]) == 2
    assert message in capsys.readouterr().err
    assert calls == ([] if refusal is None else [(0, os.SCHED_FIFO, priority)])  # range checked first


def test_run_refuses_a_realtime_priority_for_a_free_running_drive(capsys, monkeypatch):
    calls = []
    monkeypatch.setattr("drive_emulator.cli.os.sched_setscheduler", lambda *a: calls.append(a))
    argv = ["run", "--interface", "virtual", "--channel", f"rt-{uuid.uuid4()}", "--pacing", "free"]
    assert main([*argv, "--realtime-priority", "50"]) == 2
    assert "--realtime-priority needs a paced run (--pacing realtime or a factor)" in capsys.readouterr().err
    assert calls == []


def test_run_refuses_cpus_this_machine_has_not(capsys, monkeypatch):
    calls = []
    monkeypatch.setattr("drive_emulator.cli.os.sched_setaffinity", lambda *a: calls.append(a))
    argv = ["run", "--interface", "virtual", "--channel", f"rt-{uuid.uuid4()}", "--cpus"]
    for text, message in (("999", "--cpus must be CPUs of"), ("a,b", "--cpus expects comma-separated CPU")):
        assert main([*argv, text]) == 2
        assert message in capsys.readouterr().err
    assert calls == []


def test_cpus_pins_the_drive(monkeypatch):
    from drive_emulator.cli import _set_cpus

    calls = []
    monkeypatch.setattr("drive_emulator.cli.os.sched_setaffinity", lambda *a: calls.append(a))
    first = min(os.sched_getaffinity(0))
    _set_cpus(str(first))
    assert calls == [(0, {first})]


def test_realtime_priority_sets_sched_fifo_for_the_drives_threads(monkeypatch):
    from drive_emulator.cli import _set_realtime_priority

    calls = []
    monkeypatch.setattr("drive_emulator.cli.os.sched_setscheduler", lambda *a: calls.append(a))
    _set_realtime_priority(50)
    assert [(pid, policy, param.sched_priority) for pid, policy, param in calls] == [(0, os.SCHED_FIFO, 50)]


def test_run_stops_cleanly_on_ctrl_c(tmp_path):
    """The command prints its status line, and SIGINT disables the drive and exits 0."""
    import signal
    import time

    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "drive_emulator",
            "run",
            "--interface",
            "virtual",
            "--channel",
            "cli-test",
            "--axis",
            f"1:{PLANT}",
            "--axis",
            f"2:{PLANTS / 'rigid-motor.toml'}",
            "--param-file",
            str(tmp_path / "p.json"),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        time.sleep(4.0)
        assert proc.poll() is None, proc.stderr.read()
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=30)
    finally:
        proc.kill()
    assert proc.returncode == 0, err
    assert "node(s) 1, 2 on virtual:cli-test" in err
    assert "#1 switch on disabled" in err and "#2 switch on disabled" in err and "bus" in err
    assert "stopping (drives disabled)" in err


# ---------------------------------------------------------------------------------------------- servo-tune
def _servo_tune(argv: list[str]) -> int:
    from tuner_host.cli import main as servo_tune

    return servo_tune(argv)


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["tune", "--node-id", "0"], "--node-id: node id must be 1..127 (got 0)"),
        (["tune", "--node-id", "128"], "--node-id: node id must be 1..127 (got 128)"),
        (["tune", "--node-id", "-1"], "--node-id: node id must be 1..127 (got -1)"),
        (["tune", "--node-id", "one"], "--node-id: expected an integer 1..127 (got 'one')"),
        (["tune", "--peaking-db", "nan"], "--peaking-db: must be a number in (0, 10] dB (got 'nan')"),
        (["tune", "--peaking-db", "inf"], "--peaking-db: must be a number in (0, 10] dB (got 'inf')"),
        (["tune", "--peaking-db", "0"], "--peaking-db: must be a number in (0, 10] dB (got '0')"),
        (["tune", "--peaking-db", "-1"], "--peaking-db: must be a number in (0, 10] dB (got '-1')"),
        (["tune", "--peaking-db", "1e9"], "--peaking-db: must be a number in (0, 10] dB (got '1e9')"),
        (["tune", "--velocity-offset", "nan"], "--velocity-offset: must be a number in [-2000, 2000] rad/s"),
        (["tune", "--bitrate", "0"], "--bitrate: must be a number in [10000, 1e+06] bit/s (got '0')"),
        (["tune", "--host-id", "1"], "--host-id must differ from the drive's node id (1)"),
        (["tune", "--node-id", "127", "--host-id", "127"], "--host-id must differ from the drive's node id"),
        (["tune", "--host-id", "0x80"], "--host-id: node id must be 1..127 (got 128)"),
        (["tune", "--watchdog-ms", "50"], "--watchdog-ms: must be a number in [100, 60000] ms (got '50')"),
        (["demo", "--watchdog-ms", "nan"], "--watchdog-ms: must be a number in [100, 60000] ms (got 'nan')"),
        (["measure", "--peaking-db", "nan"], "--peaking-db: must be a number in (0, 10] dB"),
        (["reset", "--node-id", "0"], "--node-id: node id must be 1..127 (got 0)"),
        (["params", "get", "--node-id", "128"], "--node-id: node id must be 1..127 (got 128)"),
        (["replay", "x.log", "--speed", "0"], "--speed: must be a number in (0, 1000] (got '0')"),
        (["replay", "x.log", "--peaking-db", "nan"], "--peaking-db: must be a number in (0, 10] dB"),
        (["listen", "--duration", "-5"], "--duration: must be a number in (0, 1e+06] s (got '-5')"),
    ],
)
def test_servo_tune_refuses_bad_options_before_sending(argv, message, capsys):
    """Node ids outside 1..127, non-finite or absurd numbers, a host id equal to the node id: argparse
    refuses them with the allowed range, before a bus is opened (nothing reaches the bus)."""
    channel = f"options-{uuid.uuid4().hex}"
    listener = can.Bus(interface="virtual", channel=channel)
    try:
        bus = [] if argv[0] in ("replay", "listen") else ["--interface", "virtual", "--channel", channel]
        with pytest.raises(SystemExit) as exit_:
            _servo_tune([*argv, *bus])
        assert exit_.value.code == 2
        assert message in capsys.readouterr().err
        assert listener.recv(0.2) is None
    finally:
        listener.shutdown()


def latch_host_heartbeat_lost(channel: str, drive) -> None:
    """A host arms node 1's watchdog on its heartbeat, opens a session and goes silent: the drive
    latches host_heartbeat_lost."""
    import canopen

    from tuner_host.client import DriveClient

    network = canopen.Network()
    network.connect(interface="virtual", channel=channel)
    client = DriveClient(network, 1, host_node_id=0x50)
    try:
        client.wait_for_node()
        client.arm_watchdog(200)
        client.start_heartbeat(0.02)
        client.set_operational()
        client.open_session()
        client.stop_heartbeat()
        deadline = time.monotonic() + 10
        while drive.firmware.status().state != "fault" and time.monotonic() < deadline:
            time.sleep(0.02)
    finally:
        client.close()
        network.disconnect()
    assert drive.firmware.status().faults == ("host_heartbeat_lost",)


def test_a_faulted_drive_is_refused_and_reset_or_clear_faults_clears_it(tmp_path, capsys):
    """host_heartbeat_lost latched: `tune` fails at once naming it and both ways to clear it, and
    changes nothing; `reset` shows and clears it (rc 0, drive disabled); latched again, `tune
    --clear-faults` clears it and tunes."""
    with drive_on_bus(tmp_path) as (channel, drive):
        bus = ["--interface", "virtual", "--channel", channel]
        latch_host_heartbeat_lost(channel, drive)
        before = drive.firmware.params.as_dict(writable_only=True)
        assert _servo_tune(["tune", *bus]) == 3
        err = capsys.readouterr().err
        assert "node 1 has latched faults (host_heartbeat_lost; error code 0x8130" in err
        assert "clear them with `servo-tune reset` or tune with --clear-faults; nothing was changed" in err
        assert drive.firmware.params.as_dict(writable_only=True) == before
        assert drive.firmware.status().faults == ("host_heartbeat_lost",)
        assert _servo_tune(["params", "state", *bus]) == 0  # shows, changes nothing
        assert (
            "node 1: state fault; faults: host_heartbeat_lost; error code 0x8130" in capsys.readouterr().out
        )
        assert drive.firmware.status().faults == ("host_heartbeat_lost",)

        assert _servo_tune(["reset", *bus]) == 0
        out = capsys.readouterr().out
        assert "node 1: state fault; faults: host_heartbeat_lost; error code 0x8130" in out
        assert "commissioning session: closed" in out
        assert "node 1: no fault latched; state disabled" in out
        assert drive.firmware.status().state == "disabled" and drive.firmware.status().faults == ()

        latch_host_heartbeat_lost(channel, drive)
        assert _servo_tune(["tune", "--clear-faults", "--json", *bus]) == 0
        report = json.loads(capsys.readouterr().out)
        assert report["outcome"] == "tuned"
        assert any(
            m.startswith("faults cleared by the CiA 402 fault reset: host_heartbeat_lost")
            for m in report["messages"]
        )


def test_reset_says_when_a_fault_stays(tmp_path, capsys, monkeypatch):
    """A fault the drive does not clear (its cause persists): `reset` says so and exits non-zero."""
    with drive_on_bus(tmp_path) as (channel, drive):
        latch_host_heartbeat_lost(channel, drive)
        monkeypatch.setattr(drive.firmware, "clear_faults", lambda: None)
        assert _servo_tune(["reset", "--interface", "virtual", "--channel", channel]) == 1
        assert "node 1: the faults did not clear: host_heartbeat_lost" in capsys.readouterr().out


def test_watchdog_ms_reaches_the_session_options():
    from tuner_host.cli import _options, build_parser

    parser = build_parser()
    assert _options(parser.parse_args(["tune", "--watchdog-ms", "2500"])).watchdog_ms == 2500
    assert _options(parser.parse_args(["demo"])).watchdog_ms == 1000
