"""Packaging: ``dbc/`` publishes the packaged files, and a wheel installed outside the source tree runs
the tuner without the ``emulator`` extra (and says what ``demo`` is missing) and the emulator with it."""

from __future__ import annotations

import json
import math
import os
import re
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
from conftest import ROOT

from drive_emulator import object_dictionary
from drive_emulator.contract.plant import PlantFileError, load_plant
from drive_emulator.contract.resources import DATA_DIR, PLANTS_DIR, packaged_plants, plant_file

EMULATOR_INSTALL = "pip install 'servo-commissioning[emulator]'"
# What a wheel build must not see from the work tree: environments, caches, outputs, old build folders.
NOT_SOURCE = shutil.ignore_patterns(
    ".git", ".venv", "out", "build", "*.egg-info", "__pycache__", ".*_cache", ".hypothesis", ".cache"
)


def test_published_copy_equals_packaged() -> None:
    published = {path.name: path.read_bytes() for path in (ROOT / "dbc").iterdir()}
    packaged = {path.name: path.read_bytes() for path in DATA_DIR.iterdir()}
    assert sorted(published) == sorted(packaged) == ["servostar-emu.dbc", "servostar-emu.eds"]
    for name, content in packaged.items():
        assert published[name] == content, f"dbc/{name} differs from drive_emulator/contract/data/{name}"


def _without_times(eds: Path) -> list[str]:
    return [
        line
        for line in eds.read_text().splitlines()
        if not re.match(r"(Creation|Modification)(Date|Time)=", line)
    ]


def test_eds_writer_writes_the_packaged_and_the_published_copy(tmp_path: Path, monkeypatch) -> None:
    packaged, published = tmp_path / "data" / "servostar-emu.eds", tmp_path / "dbc" / "servostar-emu.eds"
    published.parent.mkdir()
    monkeypatch.setattr(object_dictionary, "EDS_FILE", packaged)
    monkeypatch.setattr(object_dictionary, "PUBLISHED_EDS", published)
    assert object_dictionary.main([]) == 0
    assert published.read_bytes() == packaged.read_bytes()
    assert _without_times(packaged) == _without_times(DATA_DIR / "servostar-emu.eds")


def test_plant_named_without_a_path_is_the_packaged_file(monkeypatch) -> None:
    monkeypatch.chdir(ROOT)
    assert "montech-belt" in packaged_plants() and "rigid-motor" in packaged_plants()
    assert plant_file("rigid-motor") == plant_file("rigid-motor.toml") == PLANTS_DIR / "rigid-motor.toml"
    assert load_plant(plant_file("rigid-motor")).name == "rigid-motor"
    assert plant_file("plants/rigid-motor.toml") == Path("plants/rigid-motor.toml")
    with pytest.raises(PlantFileError, match="no-such-plant: no such plant file.*packaged: montech-belt"):
        plant_file("no-such-plant")


class Venv:
    """A virtual environment in `folder`; its commands run in `cwd` with no path into the source tree."""

    def __init__(self, folder: Path, cwd: Path) -> None:
        subprocess.run([sys.executable, "-m", "venv", str(folder)], check=True)
        self.bin, self.cwd = folder / "bin", cwd
        self.env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
        self.env["PYTHONNOUSERSITE"] = "1"

    def run(self, *command: str, timeout: float = 600.0) -> subprocess.CompletedProcess[str]:
        program = str(self.bin / command[0])
        return subprocess.run(
            [program, *command[1:]],
            cwd=self.cwd,
            env=self.env,
            capture_output=True,
            text=True,
            timeout=timeout,
        )

    def check(self, *command: str) -> str:
        done = self.run(*command)
        assert done.returncode == 0, (
            f"{' '.join(command)}: exit {done.returncode}\n{done.stdout}\n{done.stderr}"
        )
        return done.stdout


# The first frame on can.Bus(interface="servostar_emu") with a packaged plant by name, as a user writes it.
OPEN_EMULATOR_BUS = (
    "import can\n"
    "with can.Bus(interface='servostar_emu', channel='rigid-motor') as bus:\n"
    "    frame = bus.recv(10.0)\n"
    "print(hex(frame.arbitration_id), bytes(frame.data).hex())"
)


def _packaged_files(root: Path) -> set[str]:
    """The package-data files of the source tree, as wheel member names."""
    patterns = ("drive_emulator/contract/data/*", "drive_emulator/plants/*.toml", "tuner_host/templates/*")
    return {path.relative_to(root).as_posix() for pattern in patterns for path in root.glob(pattern)}


def test_wheel_installs_and_runs_outside_the_source_tree(tmp_path: Path) -> None:
    source, work = tmp_path / "source", tmp_path / "work"
    shutil.copytree(ROOT, source, symlinks=True, ignore=NOT_SOURCE)  # a build writes build/ and egg-info
    work.mkdir()
    venv = Venv(tmp_path / "venv", work)
    venv.check("pip", "wheel", "--quiet", "--no-deps", "--wheel-dir", str(tmp_path / "dist"), str(source))
    (wheel,) = (tmp_path / "dist").glob("servo_commissioning-*.whl")
    with zipfile.ZipFile(wheel) as archive:
        members = set(archive.namelist())
    assert _packaged_files(ROOT) <= members, "package data missing from the wheel"
    assert {f"drive_emulator/plants/{name}.toml" for name in ("montech-belt", "rigid-motor")} <= members

    # without the extra: the tuner imports and runs, the emulated drive says what it lacks
    venv.check("pip", "install", "--quiet", str(wheel))
    assert "demo" in venv.check("servo-tune", "--help")
    where = venv.check(
        "python",
        "-c",
        "import importlib.util, tuner_host.cli, tuner_host.session\n"
        "from tuner_host.client import DEFAULT_EDS\n"
        "assert importlib.util.find_spec('numba') is None, 'numba is installed'\n"
        "print(tuner_host.__file__, DEFAULT_EDS, DEFAULT_EDS.is_file())",
    ).split()
    assert where[2] == "True", f"no EDS at {where[1]}"
    assert all(Path(path).is_relative_to(tmp_path / "venv") for path in where[:2]), where
    for command in (
        ("servo-tune", "demo"),
        ("drive-emulator", "simulate", "--duration", "0.1", "--out", "x.npz"),
    ):
        done = venv.run(*command)
        lines = done.stderr.strip().splitlines()
        assert done.returncode == 2 and len(lines) == 1, f"{command}: exit {done.returncode}\n{done.stderr}"
        assert "numba" in lines[0] and EMULATOR_INSTALL in lines[0], lines[0]
    # python-can finds the interface by its entry point, and it says what it lacks
    done = venv.run("python", "-c", OPEN_EMULATOR_BUS)
    assert done.returncode == 1, f"exit {done.returncode}\n{done.stdout}\n{done.stderr}"
    last = done.stderr.strip().splitlines()[-1]
    assert last.startswith("can.exceptions.CanInterfaceNotImplementedError: servostar_emu:"), last
    assert "numba" in last and EMULATOR_INSTALL in last, last

    # with the extra: the demo tunes the packaged default plant, the emulator simulates one by name
    venv.check("pip", "install", "--quiet", f"{wheel}[emulator]")
    report = json.loads(venv.check("servo-tune", "demo", "--json", "--report", "report"))
    assert (report["plant"], report["outcome"]) == ("montech-belt", "tuned")
    assert report["result"]["Kp"] > 0 and report["result"]["Tn"] > 0
    verified = report["verified"]
    assert math.isfinite(verified["bandwidth_hz"]) and verified["bandwidth_hz"] > 0
    assert abs(verified["peaking_db"] - report["target"]["peaking_db"]) < 0.5
    assert (work / "report" / "report.html").is_file()  # the packaged template
    assert {"open_loop_bode.png", "closed_loop_bode.png"} <= {p.name for p in (work / "report").glob("*.png")}

    simulate = ("simulate", "--plant", "rigid-motor", "--duration", "0.2", "--out", "sim.npz", "--quiet")
    out = venv.check("drive-emulator", *simulate, "--excitation", "prbs", "--amplitude", "1")
    assert out.startswith("rigid-motor: 0.200 s of drive time") and out.strip().endswith("wrote sim.npz"), out
    with np.load(work / "sim.npz") as signals:
        metadata = json.loads(str(signals["metadata"]))
        assert signals["v"].shape == (800,)  # 0.2 s at 4 kHz
    assert (metadata["plant"], metadata["final_state"]) == ("rigid-motor", "enabled")
    assert Path(metadata["plant_file"]).is_relative_to(tmp_path / "venv"), metadata["plant_file"]

    # any python-can program opens the emulated drive by the interface's name: node 1 boots on it
    first = venv.check("python", "-c", OPEN_EMULATOR_BUS).split()
    assert first == ["0x701", "00"], first
    assert not list(work.glob("*.params.json"))  # the parameter file is temporary, not in the folder

    # the offline replay a host without the emulator runs: the demo's log, numba gone again
    venv.check("pip", "uninstall", "--quiet", "--yes", "numba")
    replayed = json.loads(venv.check("servo-tune", "replay", "report/session.log", "--json"))
    replayed = replayed[0] if isinstance(replayed, list) else replayed
    assert replayed["outcome"] == "tuned"
    assert replayed["result"]["Kp"] == report["result"]["Kp"]
