"""The strategies through the whole session over the virtual bus (the bench runs every plant; these
are the properties that must hold whatever the figures)."""

from __future__ import annotations

import re

import numpy as np
import pytest
from conftest import PLANTS
from sessions import bench, tune
from test_replay import assert_same
from test_tuner_session import assert_restored

from drive_emulator.contract.plant import two_mass_parameters
from tuner_host.inertia import STEP_DB
from tuner_host.logfile import read_log
from tuner_host.replay import Frames, replay_frames
from tuner_host.session import TuneOptions, TuningError, TuningSession
from tuner_host.strategies import DEFAULT_STRATEGY
from tuner_host.verification import INERTIA_ATTEMPTS

TARGET_DB = 1.0


@pytest.fixture(scope="module")
def paper_montech(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("paper")
    report, firmware = tune(PLANTS / "montech-belt.toml", tmp, strategy="paper")
    return report, firmware, tmp


def test_paper_session_keeps_the_limit_and_reports_its_analysis(paper_montech) -> None:
    report, firmware, _ = paper_montech
    assert report["outcome"] == "tuned"
    assert report["verified"]["peaking_db"] <= TARGET_DB + 0.5
    strategy = report["strategy"]
    assert strategy["strategy"] == "paper"
    # the paper's design is what the session wrote, and its analysis is in the report
    assert (
        report["result"]["Kp"] == strategy["paper"]["Kp"]
        and report["result"]["Tn"] == strategy["paper"]["Tn"]
    )
    assert report["fit"]["order"] in ("lag1", "lag2") and report["fit"]["lead"] is not None
    assert any(m.startswith(f"filter choice: {report['fit']['order']}") for m in report["messages"])
    # the paper's design is not robust on the belt drive (test_strategies checks that on the real varied
    # plants), and the session's assessment says so
    assert strategy["robustness"]["holds"] is False
    # what the drive holds is what the report says
    assert float(firmware.get("velocity_loop.Kp")) == pytest.approx(report["result"]["Kp"], rel=1e-6)
    types = [f["type"] for f in report["result"]["filters"]]
    assert [firmware.get(f"filter{slot}.type") for slot in range(1, len(types) + 1)] == types


def test_paper_lead_fit_finds_the_resonances(paper_montech) -> None:
    """fZ and fP of the paper's lead fit within 5 % of the plant's f_AR and f_R (paper eqs. 1-2)."""
    report, firmware, _ = paper_montech
    load = firmware.plant.loads[0]
    tm = two_mass_parameters(firmware.plant.motor.J, load.J, load.c, load.d)
    lead = report["fit"]["lead"]
    assert lead["fZ"] == pytest.approx(tm.f_AR_hz, rel=0.05)
    assert lead["fP"] == pytest.approx(tm.f_R_hz, rel=0.05)


def test_replay_of_a_paper_session_gives_the_same_result(paper_montech) -> None:
    report, _, tmp = paper_montech
    log = read_log(tmp / "report" / "session.log")
    replayed = replay_frames(Frames.from_log(log), 1, TARGET_DB, strategy="paper")
    assert len(replayed) == 1
    assert_same(replayed[0], report)
    assert replayed[0]["strategy"] == report["strategy"]


def test_inertia_session_never_commits_a_failed_loop(tmp_path) -> None:
    # On the belt drive the rigid-body rule breaks the target (peaking near 31 dB predicted); each failed
    # verification lowers the stiffness one step (Kp down, Tn up), all INERTIA_ATTEMPTS fail, and the
    # session rolls back: the drive keeps its original parameters.
    with bench(PLANTS / "montech-belt.toml", tmp_path) as (drive, network, client):
        original = drive.firmware.params.as_dict(writable_only=True)
        session = TuningSession(network, client, TuneOptions(strategy="inertia"))
        with pytest.raises(TuningError, match="original parameters are in place"):
            session.run()
        firmware = drive.firmware
    report = session.report
    assert report["outcome"] == "rolled_back"
    assert report["verified"]["peaking_db"] > TARGET_DB + 0.5
    verifications = [m for m in report["messages"] if m.startswith("verification ")]
    numbered = [
        re.match(r"verification (\d+): peaking ([\d.]+) dB.*; (backing off|giving up)", m)
        for m in verifications
    ]
    assert all(numbered), verifications
    assert [int(m[1]) for m in numbered] == list(range(1, INERTIA_ATTEMPTS + 1)), verifications
    assert [m[3] for m in numbered] == ["backing off"] * (INERTIA_ATTEMPTS - 1) + ["giving up"]
    measured_db = [float(m[2]) for m in numbered]
    assert (np.diff(measured_db) < 0).all(), measured_db  # each step softer, less peaking
    # The first verification had the rule's gains after the stability guard; every one after it a step
    # softer: the last design is INERTIA_ATTEMPTS - 1 steps below the first.
    inertia = report["strategy"]["inertia"]
    steps_db = inertia["guard_steps_db"] + (INERTIA_ATTEMPTS - 1) * STEP_DB
    assert report["result"]["Kp"] == pytest.approx(inertia["rule"]["Kp"] * 10 ** (-steps_db / 20), rel=1e-9)
    assert report["result"]["Tn"] == pytest.approx(inertia["rule"]["Tn"] * 10 ** (steps_db / 20), rel=1e-9)
    assert_restored(firmware, original)


def test_friction_plant_tunes_at_a_velocity_offset_and_reports_the_coherence(tmp_path) -> None:
    plant = PLANTS / "two-mass-1to5-friction-backlash.toml"
    report, firmware = tune(plant, tmp_path / "offset", report=False, velocity_offset=20.0)
    assert report["outcome"] == "tuned"
    assert report["measurement"]["excitation"]["velocity_offset"] == 20.0
    at_offset = report["coherence"]
    assert at_offset["velocity_offset"] == 20.0
    assert any(m.startswith("coherence over") for m in report["messages"])
    # The offset given is used as it is: no regime check (the ranging ran at the offset too), and the
    # report says where the loop was measured (tests/test_nonlinear_session.py: the check by default).
    regime = report["regime"]
    assert regime["check"] is None and regime["regime"] == "moving" and regime["velocity_offset"] == 20.0
    assert regime["text"] in report["messages"]
    del firmware


def test_strategy_option_is_validated() -> None:
    from tuner_host.cli import build_parser

    with pytest.raises(SystemExit):
        build_parser().parse_args(["tune", "--strategy", "magic"])
    args = build_parser().parse_args(["tune", "--strategy", "paper"])
    assert args.strategy == "paper"
    assert build_parser().parse_args(["tune"]).strategy == DEFAULT_STRATEGY
