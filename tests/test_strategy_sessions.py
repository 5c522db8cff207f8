"""The strategies through the whole session over the virtual bus (the bench runs every plant; these
are the properties that must hold whatever the figures)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from sessions import tune
from test_replay import assert_same

from tuner_host.cli import analyse_frames
from tuner_host.logfile import read_log
from tuner_host.replay import Frames
from tuner_host.session import TuningError

PLANTS = Path(__file__).resolve().parent.parent / "plants"
TARGET_DB = 1.0


@pytest.fixture(scope="module")
def optimal_montech(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("optimal")
    report, firmware = tune(PLANTS / "montech-belt.toml", tmp, strategy="optimal")
    return report, firmware, tmp


def test_optimal_session_keeps_the_limit_and_is_robust(optimal_montech) -> None:
    report, firmware, _ = optimal_montech
    assert report["outcome"] == "tuned"
    assert report["verified"]["peaking_db"] <= TARGET_DB + 0.5
    strategy = report["strategy"]
    assert strategy["strategy"] == "optimal"
    assert strategy["robustness"]["holds"]
    paper = strategy["paper"]
    if strategy["optimal"]["paper_robust"]:
        assert report["predicted"]["bandwidth_hz"] >= paper["predicted"]["bandwidth_hz"]
    # what the drive holds is what the report says
    assert float(firmware.get("velocity_loop.Kp")) == pytest.approx(report["result"]["Kp"], rel=1e-6)
    types = [f["type"] for f in report["result"]["filters"]]
    assert [firmware.get(f"filter{slot}.type") for slot in range(1, len(types) + 1)] == types


def test_replay_of_an_optimal_session_gives_the_same_result(optimal_montech) -> None:
    report, _, tmp = optimal_montech
    log = read_log(tmp / "report" / "session.log")
    replayed = analyse_frames(Frames.from_log(log), 1, TARGET_DB, {}, strategy="optimal")
    assert len(replayed) == 1
    assert_same(replayed[0], report)


def test_inertia_session_never_commits_a_failed_loop(tmp_path) -> None:
    # On the belt drive the rigid-body rule breaks the target; the stiffness steps down, and when the
    # verification still fails, the session rolls back to the original parameters.
    plant = PLANTS / "montech-belt.toml"
    try:
        report, firmware = tune(plant, tmp_path, strategy="inertia")
    except TuningError as error:
        assert "original parameters are in place" in str(error)
        report = json.loads((tmp_path / "report" / "report.json").read_text())
        assert report["outcome"] == "rolled_back"
        assert report["verified"]["peaking_db"] > TARGET_DB + 0.5
        assert any("verification 1" in m for m in report["messages"])
        return
    # or it was tuned within the target, and narrower than the paper's prediction on the same data
    assert report["verified"]["peaking_db"] <= TARGET_DB + 0.5
    assert report["verified"]["bandwidth_hz"] < report["strategy"]["paper"]["predicted"]["bandwidth_hz"]
    assert report["result"]["filters"] == []
    del firmware


def test_friction_plant_tunes_at_a_velocity_offset_and_reports_the_coherence(tmp_path) -> None:
    plant = PLANTS / "two-mass-1to5-friction-backlash.toml"
    report, firmware = tune(plant, tmp_path / "offset", velocity_offset=20.0)
    assert report["outcome"] == "tuned"
    assert report["measurement"]["excitation"]["velocity_offset"] == 20.0
    at_offset = report["coherence"]
    assert at_offset["velocity_offset"] == 20.0
    assert any(m.startswith("coherence over") for m in report["messages"])
    # The session measured once without the offset too. The PRBS is periodic, so the coherence stays
    # high at standstill as well; the friction and backlash show in the response, and the report says so.
    check = report["nonlinearity"]
    assert check["difference_db_max"] > 1.0
    assert check["coherence_median_standstill"] > 0.9
    assert "does not show the friction and backlash" in check["text"]
    assert check["text"] in report["messages"]
    print(check["text"])
    del firmware


def test_strategy_option_is_validated() -> None:
    from tuner_host.cli import build_parser

    with pytest.raises(SystemExit):
        build_parser().parse_args(["tune", "--strategy", "magic"])
    args = build_parser().parse_args(["tune", "--strategy", "optimal"])
    assert args.strategy == "optimal"
    assert build_parser().parse_args(["tune"]).strategy == "paper"
