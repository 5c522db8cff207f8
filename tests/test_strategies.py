"""The tuning strategies on the analytic plant responses: inertia estimate and rigid-body rule, the
paper's procedure on the truly varied plants, and the interface: plan_tuning runs the chosen strategy
only, and the registry, the CLI and the report agree on the names.

The analytic G (``drive_emulator.contract.model.plant_response``) at the PRBS bins stands in for a perfect
measurement; the sessions over CAN are in test_strategy_sessions.py.
"""

from __future__ import annotations

import dataclasses
from types import SimpleNamespace

import numpy as np
import pytest
from conftest import KP_MEAS, plant_named, prbs_measurement
from rich.console import Console

from drive_emulator.contract.excitation import ExcitationSpec, excited_bins
from drive_emulator.contract.model import filter_chain_response, pi_response, plant_response
from drive_emulator.contract.plant import Plant
from drive_emulator.simulate import simulate
from tuner_host import report_json
from tuner_host.fit import MotorData
from tuner_host.frf import LoopMeasurement
from tuner_host.inertia import estimate_inertia, inertia_design
from tuner_host.metrics import loop_metrics, peak_db
from tuner_host.procedure import plan_tuning
from tuner_host.report import console_table
from tuner_host.rule import PEAKING_SLACK_DB
from tuner_host.stability import nyquist
from tuner_host.strategies import DEFAULT_STRATEGY, STRATEGIES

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
    """plan_tuning of the paper's and the inertia strategy on every linear plant of the suite (the
    robust default has its own tests)."""
    out = {}
    for stem in ("rigid-motor", *COMPLIANT, "stiff-1khz-resonance"):
        plant = plant_named(stem)
        m = _measurement(plant, _bits(stem))
        for strategy in ("paper", "inertia"):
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


# ---------------------------------------------------------------------------------- the paper's design
def _varied(plant: Plant, inertia: float, stiffness: float) -> Plant:
    """The plant with its (last) load's inertia and every coupling's stiffness scaled."""
    loads = list(plant.loads)
    loads[-1] = dataclasses.replace(loads[-1], J=loads[-1].J * inertia)
    loads = [dataclasses.replace(ld, c=ld.c * stiffness) for ld in loads]
    return dataclasses.replace(plant, loads=tuple(loads))


def _worst_peaking_db_on_the_truly_varied_plants(plant: Plant, design, f: np.ndarray) -> float:
    """Max |T| of `design` on `plant` with J_L and c at -20, 0, +20 % combined (the real plants), dB."""
    controller = pi_response(design.Kp, design.Tn, f) * filter_chain_response(design.filters, f)
    return max(
        peak_db(controller * plant_response(_varied(plant, inertia, stiffness), f))
        for inertia in (0.8, 1.0, 1.2)
        for stiffness in (0.8, 1.0, 1.2)
    )


@pytest.mark.parametrize("stem", [*COMPLIANT, "stiff-1khz-resonance"])
def test_the_paper_design_is_judged_not_robust_where_the_varied_plant_breaks_it(plans, stem: str) -> None:
    # On every compliant plant of the suite the paper's design, put on the real plants with J_L and c
    # at +-20 %, peaks more than the robustness slack (1 dB) above the target: the assessment on the
    # variants of the model fitted to the measurement says so too.
    design = plans[stem, "paper"].result
    worst_db = _worst_peaking_db_on_the_truly_varied_plants(plant_named(stem), design, _bins(_bits(stem)))
    assert worst_db > MP_DB + PEAKING_SLACK_DB
    assert plans[stem, "paper"].details["robustness"]["holds"] is False


# ------------------------------------------------------------------------------------- the interface
def _report(plan, m: LoopMeasurement, motor: MotorData) -> dict:
    """report.json's skeleton of `plan` (the capture facts are placeholders)."""
    from tuner_host.procedure import coherence_summary
    from tuner_host.report_json import build_report_skeleton

    capture = SimpleNamespace(spec=ExcitationSpec(kind="prbs"), tick=np.zeros(1), lost=0, expected=1)
    return build_report_skeleton(
        node_id=1,
        plant=None,
        identity={},
        peaking_db=MP_DB,
        motor=motor,
        backup=BACKUP,
        measurement=m,
        capture=capture,
        kp=KP_MEAS,
        velocity_offset=0.0,
        plan=plan,
        coherence=coherence_summary(m),
    )


@pytest.mark.parametrize("name", list(STRATEGIES))
def test_plan_tuning_runs_the_chosen_strategy_only(monkeypatch, name: str) -> None:
    # Every other strategy's design raises; the chosen one is called exactly once, and the plan and
    # its report say which ran (the paper's analysis -- report.json's fit and strategy.paper -- exists
    # only where the paper's procedure ran).
    calls = []
    for other, strategy in STRATEGIES.items():
        if other == name:
            design = strategy.design
            monkeypatch.setattr(strategy, "design", lambda *a, design=design: calls.append(1) or design(*a))
        else:

            def refuse(*args, other=other):
                raise AssertionError(f"plan_tuning called the {other} strategy")

            monkeypatch.setattr(strategy, "design", refuse)
    plant = plant_named("two-mass-1to9")
    m, motor = _measurement(plant), MotorData.from_plant(plant)
    plan = plan_tuning(m, KP_MEAS, motor, MP_DB, BACKUP, name)
    assert calls == [1]
    assert plan.strategy == plan.details["strategy"] == name
    assert (plan.analysis is not None) is (name == "paper")
    report = _report(plan, m, motor)
    assert report["strategy"]["strategy"] == name
    assert set(report["strategy"]) <= set(report_json.Strategy.__annotations__), report["strategy"].keys()
    assert ("fit" in report) is ("paper" in report["strategy"]) is (name == "paper")
    assert (report["curves"]["gain_increase"]["fit"] is not None) is (name == "paper")
    console = Console(record=True, width=140)
    console.print(console_table({**report, "outcome": "dry_run"}))
    assert f"strategy {name}" in console.export_text()


def test_the_registry_the_cli_and_the_session_agree(capsys) -> None:
    from tuner_host.cli import build_parser, strategy_help
    from tuner_host.session import TuneOptions

    assert DEFAULT_STRATEGY == "robust" and {"robust", "paper", "inertia"} == set(STRATEGIES)
    assert all(strategy.name == name for name, strategy in STRATEGIES.items())
    parser = build_parser()
    assert parser.parse_args(["tune"]).strategy == DEFAULT_STRATEGY == TuneOptions().strategy
    for name in STRATEGIES:
        assert parser.parse_args(["tune", "--strategy", name]).strategy == name
        assert parser.parse_args(["replay", "x.log", "--strategy", name]).strategy == name
    with pytest.raises(SystemExit):
        parser.parse_args(["tune", "--strategy", "magic"])
    offered = ", ".join(f"'{name}'" for name in STRATEGIES)
    assert f"(choose from {offered})" in capsys.readouterr().err
    text = strategy_help("the tuning strategy")
    assert f"(default {DEFAULT_STRATEGY})" in text
    assert all(f"{name} = " in text for name in STRATEGIES), text


def test_unknown_strategy_is_refused() -> None:
    plant = plant_named("rigid-motor")
    with pytest.raises(ValueError, match=f"strategy must be one of {', '.join(STRATEGIES)}"):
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


@pytest.mark.parametrize("how", ["fails", "misses"])
def test_without_a_mechanics_model_paper_still_designs_and_nothing_claims_robustness(
    monkeypatch, how
) -> None:
    # A chain that cannot be fitted (too few reliable bins, a fit outside the plant ranges) or that
    # misses G by more than MAX_FIT_RESIDUAL gives no variants: the paper's design is still made, its
    # robustness is reported as not assessed (never "holds"), report.json's mechanics is null; the
    # robust strategy, which needs the variants, refuses.
    import tuner_host.procedure as procedure

    real_fit = procedure.fit_mechanics

    def broken(*args):
        if how == "fails":
            raise ValueError("only 3 reliable bins")
        return dataclasses.replace(real_fit(*args), residual=2 * procedure.MAX_FIT_RESIDUAL)

    monkeypatch.setattr(procedure, "fit_mechanics", broken)
    plant = plant_named("montech-belt")
    m, motor = _measurement(plant), MotorData.from_plant(plant)
    plan = plan_tuning(m, KP_MEAS, motor, MP_DB, BACKUP, "paper")
    assert plan.mechanics is None and plan.variants == ()
    assert plan.details["robustness"]["holds"] is False
    assert plan.notes[0].startswith("mechanics:") and "no plant variants" in plan.notes[0]
    assert any("not assessed" in note for note in plan.notes)
    assert _report(plan, m, motor)["mechanics"] is None
    with pytest.raises(ValueError, match="variants"):
        plan_tuning(m, KP_MEAS, motor, MP_DB, BACKUP, "robust")
