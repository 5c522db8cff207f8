"""The tuning strategies on the analytic plant responses: inertia estimate and rigid-body rule, the
plant variants against the truly varied plants, the joint optimiser against the paper's procedure.

The analytic G (``drive_emulator.contract.model.plant_response``) at the PRBS bins stands in for a perfect
measurement; the sessions over CAN are in test_strategy_sessions.py.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from conftest import KP_MEAS, plant_named, prbs_measurement

from drive_emulator.contract.excitation import ExcitationSpec, excited_bins
from drive_emulator.contract.model import filter_chain_response, pi_response, plant_response
from drive_emulator.contract.plant import Plant
from drive_emulator.simulate import simulate
from tuner_host.fit import MotorData
from tuner_host.frf import LoopMeasurement
from tuner_host.inertia import estimate_inertia, inertia_design
from tuner_host.metrics import loop_metrics, peak_db
from tuner_host.procedure import STRATEGIES, plan_tuning
from tuner_host.robustness import PEAKING_SLACK_DB, plant_variants
from tuner_host.stability import nyquist

MP_DB = 1.0
COMPLIANT = ("two-mass-1to1-stiff", "two-mass-1to9", "two-mass-1to48", "montech-belt", "three-mass-chain")
BACKUP = {"velocity_loop.Kp": 0.05, "velocity_loop.Tn": 0.01}


def _bins(bits: int = 11) -> np.ndarray:
    spec = ExcitationSpec(kind="prbs", amplitude=1.0, prbs_bits=bits, prbs_divider=1)
    return excited_bins(spec) * 4000.0 / ((1 << bits) - 1)


def _measurement(plant: Plant, bits: int = 11) -> LoopMeasurement:
    """A perfect P-only open-loop measurement of `plant` (L = Kp G at the excited bins)."""
    f = _bins(bits)
    L = KP_MEAS * plant_response(plant, f)
    return LoopMeasurement(
        freq_hz=f, L=L, T=L / (1 + L), coherence=np.ones(f.size), periods_used=4, samples_filled=0
    )


def _bits(stem: str) -> int:
    return 12 if stem == "two-mass-1to48" else 11  # the session's finer grid for the 12 Hz mode


@pytest.fixture(scope="module")
def plans() -> dict:
    """plan_tuning of every strategy on every linear plant of the suite."""
    out = {}
    for stem in ("rigid-motor", *COMPLIANT, "stiff-1khz-resonance"):
        plant = plant_named(stem)
        m = _measurement(plant, _bits(stem))
        for strategy in STRATEGIES:
            out[stem, strategy] = plan_tuning(
                m, KP_MEAS, MotorData.from_plant(plant), MP_DB, BACKUP, strategy
            )
    return out


# ------------------------------------------------------------------------------------------ inertia
@pytest.mark.parametrize("stem", ["rigid-motor", "two-mass-1to9", "two-mass-1to48", "montech-belt"])
def test_inertia_estimate_is_the_total_inertia(stem: str) -> None:
    plant = plant_named(stem)
    m = _measurement(plant, _bits(stem))
    estimate = estimate_inertia(m.freq_hz, m.L / KP_MEAS, m.coherence, MotorData.from_plant(plant))
    total = float(np.sum(plant.inertias()))
    # below the anti-resonance the load moves with the motor; the lowest bins lie at f_AR / 6 or lower
    assert estimate.J_total == pytest.approx(total, rel=0.06)
    assert estimate.bins >= 2


def test_inertia_rule_on_a_rigid_motor_is_the_peaking_design(plans) -> None:
    # On a rigid body the rigid-body rule is exact: the same design as the paper's (no filter).
    inertia, paper = plans["rigid-motor", "inertia"].result, plans["rigid-motor", "paper"].result
    assert inertia.filters == () and paper.filters == ()
    assert inertia.Kp == pytest.approx(paper.Kp, rel=0.03)
    assert inertia.predicted.peaking_db == pytest.approx(MP_DB, abs=0.05)


# Whether the paper's design is wider than the rigid-body rule's, per compliant plant. The rule ignores the
# resonance; its stability guard steps it down until the Nyquist count is 0. On the light loads (total
# inertia 2 and 4 times the motor's: the guard takes 0 and 4 dB) it stays a loop of high gain, peaking
# 12 and 31 dB at the resonance, whose -3 dB point lies beyond the paper's; on the heavy ones (6 to 50
# times: 12 to 25 dB) the guard leaves it narrower than the paper's, and still peaking 27 to 45 dB.
PAPER_WIDER_THAN_INERTIA = {
    "two-mass-1to1-stiff": False,
    "two-mass-1to9": True,
    "two-mass-1to48": True,
    "montech-belt": False,
    "three-mass-chain": True,
}


@pytest.mark.parametrize(("stem", "paper_wider"), PAPER_WIDER_THAN_INERTIA.items())
def test_paper_beats_inertia_on_compliant_plants(plans, stem: str, paper_wider: bool) -> None:
    # On the true plant the paper's design keeps the target and the rule breaks it, by 10 dB or more.
    paper, inertia = plans[stem, "paper"].result, plans[stem, "inertia"].result
    assert paper.predicted.peaking_db <= MP_DB + 1e-3
    assert inertia.predicted.peaking_db > MP_DB + 10.0, inertia.predicted
    assert (paper.predicted.bandwidth_hz > inertia.predicted.bandwidth_hz) is paper_wider, (
        paper.predicted,
        inertia.predicted,
    )


def test_inertia_guard_makes_the_rule_stable() -> None:
    # The rule's gain on the 1:9 plant (its rigid model believes 10 x the motor's inertia and the
    # load decouples above f_R) is unstable; the guard steps it down until the Nyquist count is 0.
    plant = plant_named("two-mass-1to9")
    m = _measurement(plant)
    G = m.L / KP_MEAS
    motor = MotorData.from_plant(plant)
    estimate = estimate_inertia(m.freq_hz, G, m.coherence, motor)
    design, rigid, steps = inertia_design(m.freq_hz, G, motor, estimate, MP_DB)
    rule_L = pi_response(rigid.Kp, rigid.Tn, m.freq_hz) * G
    assert not nyquist(m.freq_hz, rule_L, 2).stable
    assert steps > 0 and nyquist(m.freq_hz, design.L, 2).stable
    assert design.Kp == pytest.approx(rigid.Kp * 10 ** (-steps / 20), rel=1e-9)
    assert design.Tn == pytest.approx(rigid.Tn * 10 ** (steps / 20), rel=1e-9)


# -------------------------------------------------------------------------------------- robustness
def _varied(plant: Plant, inertia: float, stiffness: float) -> Plant:
    """The plant with its (last) load's inertia and every coupling's stiffness scaled."""
    loads = list(plant.loads)
    loads[-1] = dataclasses.replace(loads[-1], J=loads[-1].J * inertia)
    loads = [dataclasses.replace(ld, c=ld.c * stiffness) for ld in loads]
    return dataclasses.replace(plant, loads=tuple(loads))


@pytest.mark.parametrize("stem", ["montech-belt", "two-mass-1to9", "stiff-1khz-resonance"])
def test_variants_follow_the_truly_varied_plant(stem: str) -> None:
    # The measured G reshaped for +-20 % must look like the plant that really changed: its
    # resonance peak at the same bin (within 2 %) and the response within 2 dB away from the peak.
    plant = plant_named(stem)
    m = _measurement(plant)
    G = m.L / KP_MEAS
    plan = plan_tuning(m, KP_MEAS, MotorData.from_plant(plant), MP_DB, BACKUP)
    variants = {v.name: v.G for v in plant_variants(m.freq_hz, G, MotorData.from_plant(plant), plan.lead)}
    f = m.freq_hz
    for name, (inertia, stiffness) in {"c -20 %": (1.0, 0.8), "c +20 %": (1.0, 1.2)}.items():
        truth = plant_response(_varied(plant, inertia, stiffness), f)
        peak = np.argmax(np.abs(truth) * f)
        assert f[np.argmax(np.abs(variants[name]) * f)] == pytest.approx(f[peak], rel=0.02), name
        away = np.abs(f - f[peak]) > 0.15 * f[peak]
        error_db = np.abs(20 * np.log10(np.abs(variants[name][away] / truth[away])))
        assert np.quantile(error_db, 0.95) < 2.0, (name, np.quantile(error_db, 0.95))


def test_variant_count_and_names() -> None:
    plant = plant_named("montech-belt")
    m = _measurement(plant)
    plan = plan_tuning(m, KP_MEAS, MotorData.from_plant(plant), MP_DB, BACKUP)
    names = [v.name for v in plant_variants(m.freq_hz, m.L / KP_MEAS, MotorData.from_plant(plant), plan.lead)]
    assert len(names) == 8 and len(set(names)) == 8
    assert "J_L +20 %, c -20 %" in names
    with pytest.raises(ValueError, match="spread"):
        plant_variants(m.freq_hz, m.L, MotorData.from_plant(plant), plan.lead, spread=1.5)


# ------------------------------------------------------------------------------------------ optimal
def _worst_peaking_db_on_the_truly_varied_plants(plant: Plant, design, f: np.ndarray) -> float:
    """Max |T| of `design` on `plant` with J_L and c at -20, 0, +20 % (the real plants), dB."""
    controller = pi_response(design.Kp, design.Tn, f) * filter_chain_response(design.filters, f)
    return max(
        peak_db(controller * plant_response(_varied(plant, inertia, stiffness), f))
        for inertia in (0.8, 1.0, 1.2)
        for stiffness in (0.8, 1.0, 1.2)
    )


@pytest.mark.parametrize("stem", ["rigid-motor", *COMPLIANT, "stiff-1khz-resonance"])
def test_optimal_keeps_the_target_and_claims_robustness(plans, stem: str) -> None:
    optimal = plans[stem, "optimal"]
    assert optimal.result.predicted.peaking_db <= MP_DB + 1e-3
    assert optimal.details["robustness"]["holds"]


def test_optimal_is_never_narrower_than_the_paper_when_that_is_robust(plans) -> None:
    # The rigid motor is the suite's plant where the paper's design is robust (no resonance to move):
    # there the optimiser keeps at least the paper's bandwidth.
    paper, optimal = plans["rigid-motor", "paper"], plans["rigid-motor", "optimal"]
    assert optimal.details["optimal"]["paper_robust"] is True
    assert optimal.result.predicted.bandwidth_hz >= paper.result.predicted.bandwidth_hz - 1e-9


@pytest.mark.parametrize("stem", [*COMPLIANT, "stiff-1khz-resonance"])
def test_the_paper_design_is_judged_not_robust_where_the_varied_plant_breaks_it(plans, stem: str) -> None:
    # On every compliant plant of the suite the paper's design, put on the real plants with J_L and c
    # at +-20 %, peaks more than the robustness slack (1 dB) above the target: the optimiser, which
    # sees only the measurement reshaped for the variation, says so too.
    design = plans[stem, "paper"].result
    worst_db = _worst_peaking_db_on_the_truly_varied_plants(plant_named(stem), design, _bins(_bits(stem)))
    assert worst_db > MP_DB + PEAKING_SLACK_DB
    assert plans[stem, "optimal"].details["optimal"]["paper_robust"] is False


@pytest.mark.parametrize(
    "stem", ["montech-belt", "two-mass-1to9", "stiff-1khz-resonance", "two-mass-1to1-stiff"]
)
def test_optimal_keeps_the_peaking_on_the_truly_varied_plants(plans, stem: str) -> None:
    # The independent check of the robustness claim: the optimal tuning on the real plants with
    # J_L and c at +-20 % (not the reshaped data the optimiser saw) stays stable and within 1 dB
    # (plus 0.3 dB for what the reshaping cannot know).
    plant = plant_named(stem)
    design = plans[stem, "optimal"].result
    f = _bins()
    controller = pi_response(design.Kp, design.Tn, f) * filter_chain_response(design.filters, f)
    for inertia in (0.8, 1.0, 1.2):
        for stiffness in (0.8, 1.0, 1.2):
            L = controller * plant_response(_varied(plant, inertia, stiffness), f)
            assert nyquist(f, L, 2).stable, (inertia, stiffness)
    assert _worst_peaking_db_on_the_truly_varied_plants(plant, design, f) <= MP_DB + 1.0 + 0.3


def test_optimal_widens_the_1khz_resonance_plant(plans) -> None:
    # The paper's lag filter cannot treat a mode above its fit band; a low pass or notch can.
    optimal, paper = (
        plans["stiff-1khz-resonance", "optimal"].result,
        plans["stiff-1khz-resonance", "paper"].result,
    )
    assert optimal.predicted.bandwidth_hz > 2 * paper.predicted.bandwidth_hz
    assert any(s.type in ("notch", "lowpass2") for s in optimal.filters)


def test_unknown_strategy_is_refused() -> None:
    plant = plant_named("rigid-motor")
    with pytest.raises(ValueError, match="strategy must be one of paper, optimal, inertia"):
        plan_tuning(_measurement(plant), KP_MEAS, MotorData.from_plant(plant), MP_DB, BACKUP, "magic")


def test_nyquist_rejects_what_the_phase_margin_alone_would_pass() -> None:
    # A P-only loop on the 1:9 plant at a high gain crosses 0 dB three times round the resonance. Its
    # first crossing reads a phase margin of about 86 deg, so a check of the phase margin passes it (the
    # tuner's loop_metrics reads the same; its gain margin, -11 dB, would not); the loop is unstable
    # (the firmware's velocity step never settles) and the Nyquist count says so. At the measuring gain
    # the same loop is stable by both.
    plant = plant_named("two-mass-1to9")
    dense = np.geomspace(1.0, 1999.0, 40000)  # the crossings by brute force on a dense grid
    for kp, unstable in ((1.5, True), (KP_MEAS, False)):
        L = kp * plant_response(plant, dense)
        crossings = np.flatnonzero(np.diff(np.sign(np.abs(L) - 1.0)))
        phase_deg = np.degrees(np.unwrap(np.angle(L)))  # from -90 deg (the integrator) at 1 Hz
        first_margin_deg = 180.0 + phase_deg[crossings[0]]
        assert first_margin_deg > 45.0, (kp, first_margin_deg)
        f = _bins()
        metrics = loop_metrics(f, kp * plant_response(plant, f))  # on the bins the tuner measures
        assert metrics.phase_margin_deg > 45.0, (kp, metrics)
        assert metrics.phase_margin_deg == pytest.approx(first_margin_deg, abs=0.5), (kp, metrics)
        assert (metrics.gain_margin_db < 0.0) is unstable, (kp, metrics)
        assert nyquist(f, kp * plant_response(plant, f), 1).stable is not unstable, kp
        run = simulate(plant, 1.0, {"velocity_loop.Kp": kp, "velocity_loop.Tn": 0.0}, velocity=1.0)
        swing = float(np.abs(run.signals.v[-400:] - 1.0).max())  # the last 0.1 s
        assert (swing > 10.0) if unstable else (swing < 0.05), (kp, swing)


# ------------------------------------------------------------------------------ verification amplitude
def _measured_peak_db(
    plant: Plant, kp: float, tn: float, notch: dict, amplitude: float
) -> tuple[float, float]:
    """Closed-loop PRBS measurement with the offline firmware: measured and analytic max |T|, dB."""
    from drive_emulator.contract.filters import FilterSpec
    from drive_emulator.contract.model import open_loop_response

    filters = [FilterSpec().with_changes(**notch)]
    m = prbs_measurement(plant, kp, tn, filters, amplitude=amplitude).estimate()
    return peak_db(m.L), peak_db(open_loop_response(plant, kp, tn, filters, m.freq_hz))


def test_verification_amplitude_keeps_the_current_loop_out_of_its_voltage_clamp() -> None:
    # A notch design of high gain on the belt drive: without a lag filter every PRBS edge is a large
    # current step. At the session's bound the measured loop is the linear one; at 3 x the bound the
    # current loop slews at its voltage clamp and the "measured" peaking is far off.
    from drive_emulator.contract.filters import FilterSpec
    from tuner_host.pi_design import PIDesign
    from tuner_host.verification import verification_slew_bound

    plant = plant_named("montech-belt")
    notch = {"type": "notch", "fN": 155.0, "Dz": 0.076, "Dp": 0.8}
    kp, tn = 0.295, 0.0485
    design = PIDesign(kp, tn, (FilterSpec().with_changes(**notch),), np.zeros(1), None, kp)
    bound = verification_slew_bound(MotorData.from_plant(plant), design)
    measured, analytic = _measured_peak_db(plant, kp, tn, notch, bound)
    assert measured == pytest.approx(analytic, abs=0.3)
    measured_big, _ = _measured_peak_db(plant, kp, tn, notch, 3 * bound)
    assert measured_big > analytic + 1.0
