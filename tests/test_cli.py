"""The drive-emulator command line: simulate writes the recorded signals; bad input gives clear errors."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np

from drive_emulator.cli import main
from drive_emulator.excitation import ExcitationSpec, excitation_sequence

ROOT = Path(__file__).resolve().parent.parent
PLANT = str(ROOT / "plants" / "montech-belt.toml")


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
            f"2:{ROOT / 'plants' / 'rigid-motor.toml'}",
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
