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


def _noisy_closed_loop(noise_rad_s: float, seed: int):
    """The montech plant's PI loop (crossover near 30 Hz, about 2.5 dB of peaking) measured offline with
    a small PRBS and `noise_rad_s` of velocity noise, and its exact max |T|, dB."""
    import dataclasses

    from conftest import prbs_measurement

    from drive_emulator.contract.model import closed_loop_response, open_loop_response

    plant = plant_named("montech-belt")
    plant = dataclasses.replace(plant, drive=dataclasses.replace(plant.drive, velocity_noise=noise_rad_s))
    kp, tn = 0.15, 0.02
    m = prbs_measurement(plant, kp=kp, tn=tn, bits=10, periods=5, amplitude=0.5, seed=seed).estimate()
    f = np.geomspace(0.5, 1999.0, 20000)
    exact = 20 * np.log10(np.max(np.abs(closed_loop_response(open_loop_response(plant, kp, tn, [], f)))))
    return m, float(exact)


def test_certain_peaking_is_not_lifted_by_noise_and_equals_the_peaking_without_it():
    """With velocity noise the largest of a thousand noisy bins reads well above the loop's true
    peaking; ``certain_peaking_db`` (each bin discounted by its scatter, Bonferroni over the bins)
    stays at or below the truth and near it, on every seed; without noise it is the plain peaking."""
    from tuner_host.metrics import peak_db

    for seed in (1, 2, 3):
        m, exact = _noisy_closed_loop(0.1, seed)
        plain, certain = peak_db(m.L), verification.certain_peaking_db(m)
        print(seed, exact, plain, certain)
        assert plain > exact + 0.5  # the noise matters here
        assert exact - 1.0 < certain <= exact + 0.1
    m, exact = _noisy_closed_loop(0.0, 1)
    assert verification.certain_peaking_db(m) == pytest.approx(peak_db(m.L), abs=0.02)
    assert peak_db(m.L) == pytest.approx(exact, abs=0.1)


def test_backing_off_a_design_with_filters_rewrites_them_from_the_measuring_loop(tmp_path, monkeypatch):
    """Every verification fails (the rule tightened below any loop's 0 dB): each back-off writes the
    filters again, which slot by slot under the written gain would pass through loops predicted
    unstable; the session first takes the integral off and the gain down to the measuring Kp, so every
    back-off is written and verified until the attempts run out."""
    from sessions import tune

    from tuner_host.client import DriveClient

    writes: list[tuple[str, object]] = []
    set_one = DriveClient.set

    def recorded(self, name, value):
        writes.append((name, value))
        return set_one(self, name, value)

    monkeypatch.setattr(DriveClient, "set", recorded)
    monkeypatch.setattr(verification, "MAX_PEAKING_EXCESS_DB", -TARGET_DB - 1.0)
    with pytest.raises(TuningError, match=f"after {VERIFY_ATTEMPTS} attempts"):
        tune(PLANTS / "montech-belt.toml", tmp_path)
    live = json.loads((tmp_path / "report" / "report.json").read_text())
    assert live["result"]["filters"]
    attempts = [m for m in live["messages"] if m.startswith("verification ")]
    assert len(attempts) == VERIFY_ATTEMPTS
    # every filter write happens at the measuring gain with the integral off (as G was measured)
    kp_measure = next(v for n, v in writes if n == "velocity_loop.Kp")
    filter_writes = [k for k, (n, _) in enumerate(writes) if n.startswith("filter1.")]
    designs = [k for k, (n, v) in enumerate(writes) if n == "velocity_loop.Kp" and v != kp_measure]
    assert len(designs) >= VERIFY_ATTEMPTS
    for k in filter_writes:
        kp = [v for n, v in writes[:k] if n == "velocity_loop.Kp"][-1]
        tn = [v for n, v in writes[:k] if n == "velocity_loop.Tn"][-1]
        assert kp == kp_measure and tn == 0.0, (k, kp, tn)
