"""The verification loop (``tuner_host.verification``): measure, judge, back off, give up; and that the
live session and the replay of its log run the same loop."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import KP_MEAS, PLANTS, plant_named

from drive_emulator.contract.excitation import ExcitationSpec, excited_bins
from drive_emulator.contract.model import plant_response
from tuner_host import verification
from tuner_host.fit import MotorData
from tuner_host.frf import LoopMeasurement
from tuner_host.logfile import read_log
from tuner_host.procedure import TuningPlan, plan_tuning
from tuner_host.replay import Frames, ReplayError, replay_frames
from tuner_host.session import TuningError
from tuner_host.verification import (
    BACK_OFF_DB,
    INERTIA_ATTEMPTS,
    VERIFY_ATTEMPTS,
    LimitHit,
    VerificationLoop,
)

TARGET_DB = 1.0
BACKUP = {"velocity_loop.Kp": 0.05, "velocity_loop.Tn": 0.01}
STEP = 10 ** (-BACK_OFF_DB / 20)


def _loop_measurement(f_hz: np.ndarray, L: np.ndarray) -> LoopMeasurement:
    return LoopMeasurement(
        freq_hz=f_hz, L=L, T=L / (1 + L), coherence=np.ones(f_hz.size), periods_used=4, samples_filled=0
    )


@pytest.fixture(scope="module", params=["paper", "inertia"])
def plan(request) -> TuningPlan:
    """The rigid motor's plan from a perfect P-only measurement (L = Kp G at the 11-bit PRBS bins)."""
    plant = plant_named("rigid-motor")
    spec = ExcitationSpec(kind="prbs", amplitude=1.0, prbs_bits=11, prbs_divider=1)
    f = excited_bins(spec) * 4000.0 / ((1 << 11) - 1)
    measured = _loop_measurement(f, KP_MEAS * plant_response(plant, f))
    return plan_tuning(measured, KP_MEAS, MotorData.from_plant(plant), TARGET_DB, BACKUP, request.param)


def _as_predicted(plan: TuningPlan, loop: VerificationLoop) -> LoopMeasurement:
    """What a verification of the loop's next design measures on a plant that is exactly the measured G."""
    return _loop_measurement(plan.freq_hz, loop.design.L)


def _peaking_too_high(plan: TuningPlan, loop: VerificationLoop) -> LoopMeasurement:
    """A stable measured loop whose peaking (3.6 dB) lies 2.6 dB above the target, whatever the
    back-offs so far: 1.3 times the first design's predicted gain."""
    return _loop_measurement(plan.freq_hz, 1.3 * plan.result.L)


def test_a_loop_as_predicted_passes_the_first_verification(plan):
    loop = VerificationLoop(plan, TARGET_DB)
    attempt = loop.record(_as_predicted(plan, loop))
    assert attempt.accepted and attempt.number == 1 and attempt.verdict.accepted
    assert loop.done and loop.accepted
    assert loop.design is plan.result  # the design verified is the one kept
    assert len(loop.attempts) == 1


def test_each_failed_verification_backs_off_kp_by_back_off_db(plan):
    loop = VerificationLoop(plan, TARGET_DB)
    kp, tn = plan.result.Kp, plan.result.Tn
    for number in (1, 2):
        attempt = loop.record(_peaking_too_high(plan, loop))
        assert not attempt.accepted and attempt.problem == "peaking 3.60 dB"  # stable, too peaky
        assert attempt.design.Kp == kp  # the attempt holds the design it verified
        kp, tn = kp * STEP, tn / STEP if plan.strategy == "inertia" else tn
        assert loop.design.Kp == pytest.approx(kp, rel=1e-12)
        assert loop.design.Tn == pytest.approx(tn, rel=1e-12)  # inertia: Tn up as Kp goes down
        assert loop.design.filters == plan.result.filters
        assert f"verification {number}: " in loop.message(attempt)
    # the next design verified as predicted is accepted, backed off twice
    assert loop.record(_as_predicted(plan, loop)).accepted
    assert loop.accepted and loop.design.Kp == pytest.approx(plan.result.Kp * STEP**2, rel=1e-12)


def test_an_unstable_measured_loop_fails_the_verification(plan):
    """The predicted loop with its sign inverted (positive feedback): its peaking (-0.01 dB) is within
    the target, but the loop is unstable."""
    loop = VerificationLoop(plan, TARGET_DB)
    attempt = loop.record(_loop_measurement(plan.freq_hz, -plan.result.L))
    assert not attempt.accepted and attempt.problem == "peaking -0.01 dB and the loop looks unstable"
    assert loop.design.Kp == pytest.approx(plan.result.Kp * STEP, rel=1e-12)


def test_the_loop_gives_up_after_its_attempts(plan):
    loop = VerificationLoop(plan, TARGET_DB)
    attempts = INERTIA_ATTEMPTS if plan.strategy == "inertia" else VERIFY_ATTEMPTS
    assert loop.max_attempts == attempts
    for _ in range(attempts):
        assert not loop.done
        loop.record(_peaking_too_high(plan, loop))
    assert loop.done and len(loop.attempts) == attempts and not loop.accepted
    assert loop.message(loop.attempts[-1]).endswith("giving up")
    assert f"after {attempts} attempts" in loop.failure()
    with pytest.raises(RuntimeError):
        loop.record(_as_predicted(plan, loop))


def test_a_limit_hit_is_a_failed_verification(plan):
    loop = VerificationLoop(plan, TARGET_DB)
    attempt = loop.record(LimitHit("limit"))
    assert not attempt.accepted and attempt.verdict is None
    assert attempt.problem == "the excitation ended early (limit)"
    assert loop.design.Kp == pytest.approx(plan.result.Kp * STEP, rel=1e-12)
    for _ in range(loop.max_attempts - 1):
        loop.record(LimitHit("limit"))
    assert loop.done and len(loop.attempts) == loop.max_attempts and not loop.accepted


def test_the_replay_runs_the_live_sessions_verification_loop(tmp_path, monkeypatch):
    """A session whose every verification fails (the loop's peaking rule tightened below any loop's
    0 dB) backs off and rolls back; its log replays to the same attempts under the same rule, and
    under the usual rule the replay refuses it: its loop accepts the first verification, which the
    session (by its rule) did not."""
    from sessions import tune

    monkeypatch.setattr(verification, "MAX_PEAKING_EXCESS_DB", -TARGET_DB - 1.0)
    with pytest.raises(TuningError, match=f"after {VERIFY_ATTEMPTS} attempts"):
        tune(PLANTS / "rigid-motor.toml", tmp_path, strategy="paper")  # its first design is in the report
    live = json.loads((tmp_path / "report" / "report.json").read_text())
    attempts = [m for m in live["messages"] if m.startswith("verification ")]
    assert len(attempts) == VERIFY_ATTEMPTS and "backing off" in attempts[0]
    # the design of the last verification: backed off twice
    assert live["result"]["Kp"] == pytest.approx(live["strategy"]["paper"]["Kp"] * STEP**2, rel=1e-12)
    frames = Frames.from_log(read_log(tmp_path / "report" / "session.log"))

    (replayed,) = replay_frames(frames, 1, TARGET_DB, strategy="paper")
    assert replayed["outcome"] == live["outcome"] == "rolled_back"
    assert [m for m in replayed["messages"] if m.startswith("verification ")] == attempts
    assert replayed["result"] == live["result"] and replayed["verified"] == live["verified"]

    monkeypatch.undo()
    with pytest.raises(ReplayError, match="the replay accepts verification 1 .* the session measured again"):
        replay_frames(frames, 1, TARGET_DB, strategy="paper")
