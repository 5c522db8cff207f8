"""The default strategy (``robust``) against the reference of benchmarks/reference.py: real sessions
over the virtual bus on four suite plants, and random two-mass plants on their analytic G. Every
design is judged on the truly varied plant files (``Plant.varied`` through contract.model) with the
scalar functions (test_search.rule_problems), not with the search's batch evaluator."""

from __future__ import annotations

import math

import pytest
from conftest import KP_MEAS, PLANTS, plant_named
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from sessions import tune
from test_search import rule_problems
from test_strategies import BACKUP, _measurement

from benchmarks.reference import grid, reference_bandwidth_hz, reference_design, rule_plants
from drive_emulator.contract.filters import FilterSpec
from drive_emulator.contract.plant import Load, Plant
from tuner_host.fit import MotorData
from tuner_host.procedure import plan_tuning
from tuner_host.search import SearchBudget
from tuner_host.strategies import DEFAULT_STRATEGY
from tuner_host.verification import MAX_PEAKING_EXCESS_DB

TARGET_DB = 1.0
SESSION_PLANTS = ("montech-belt", "two-mass-1to9", "stiff-1khz-resonance", "rigid-motor")


def test_the_default_strategy_is_robust() -> None:
    assert DEFAULT_STRATEGY == "robust"


@pytest.mark.parametrize("stem", SESSION_PLANTS)
def test_default_session_reaches_the_reference_and_keeps_the_rule(tmp_path, stem: str) -> None:
    report, firmware = tune(PLANTS / f"{stem}.toml", tmp_path, report=False)
    assert report["outcome"] == "tuned"
    assert report["strategy"]["strategy"] == "robust"
    reference = reference_bandwidth_hz(stem)
    assert report["verified"]["bandwidth_hz"] >= 0.95 * reference, (report["verified"], reference)
    # the design the drive holds keeps the rule on the truly varied plants, read on a dense grid (the
    # nominal one within the verification's allowance: the design was made on measured data)
    result = report["result"]
    filters = tuple(FilterSpec(**f) for f in result["filters"])
    assert float(firmware.get("velocity_loop.Kp")) == pytest.approx(result["Kp"], rel=1e-6)
    plants = rule_plants(plant_named(stem))
    problems = rule_problems(
        grid(), plants, result["Kp"], result["Tn"], filters, nominal_slack_db=MAX_PEAKING_EXCESS_DB
    )
    assert problems == []


# ------------------------------------------------------------------------------- random two-mass plants
_REFERENCE_BUDGET = SearchBudget(population=40, generations=60, seeds=(0, 1), refine_iterations=40)


def _two_mass(ratio: float, f_ar_hz: float, damping: float) -> Plant:
    """The suite's motor and drive with one load: J_L = ratio J_M, anti-resonance `f_ar_hz`, coupling
    damping ratio D_Z = `damping`."""
    motor_plant = plant_named("rigid-motor")
    J_L = ratio * motor_plant.motor.J
    c = J_L * (2 * math.pi * f_ar_hz) ** 2
    d = 2 * damping * math.sqrt(J_L * c)
    return Plant(
        f"two-mass {ratio:.3g} {f_ar_hz:.0f} Hz D {damping:.3g}",
        motor_plant.motor,
        motor_plant.drive,
        (Load(J=J_L, c=c, d=d),),
    )


@settings(max_examples=6, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(
    ratio=st.floats(0.5, 50.0),
    f_ar_hz=st.floats(10.0, 800.0),
    damping=st.floats(0.005, 0.2),
)
def test_default_on_random_two_mass_plants_keeps_the_rule_and_reaches_the_reference(
    ratio: float, f_ar_hz: float, damping: float
) -> None:
    plant = _two_mass(ratio, f_ar_hz, damping)
    bits = 12 if f_ar_hz < 20 else 11  # the session's finer grid for a low mode
    m = _measurement(plant, bits)
    plan = plan_tuning(m, KP_MEAS, MotorData.from_plant(plant), TARGET_DB, BACKUP)
    assert plan.strategy == "robust"
    design = plan.result
    # truly varied plants: stable, within target + 1 dB (the nominal too: a design on the bins may
    # peak between them), the integral on with its corner at least the rule's share of the crossover
    f = grid()
    problems = rule_problems(
        f, rule_plants(plant), design.Kp, design.Tn, design.filters, nominal_slack_db=1.0
    )
    assert problems == []
    reference = reference_design(plant, TARGET_DB, _REFERENCE_BUDGET, bins=2000)
    assert design.predicted.bandwidth_hz >= 0.9 * reference["bandwidth_hz"], (design.predicted, reference)
