"""The mechanics fit (tuner_host.mechanics), the period scatter of the measurement (frf.L_variance) and
the plant variants built from the fit (robustness.plant_variants) against the truly varied plants.

The analytic G (``drive_emulator.contract.model.plant_response``) at the PRBS bins is a perfect
measurement; the noisy ones are built per period as the emulator's velocity noise enters the loop
(v = T x + S n, e = x - v) and go through the host's estimator; the emulator's own run
(``conftest.prbs_measurement``) adds its quantisation.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from conftest import KP_MEAS, plant_named, prbs_measurement

from drive_emulator.contract.excitation import ExcitationSpec, excitation_sequence, excited_bins
from drive_emulator.contract.model import filter_chain_response, pi_response, plant_response
from drive_emulator.contract.plant import Load, Plant, two_mass_parameters
from drive_emulator.contract.timing import TS_V
from tuner_host.fit import MotorData, choose_lag_filter, fit_lead, gain_increase_effect, motor_only_response
from tuner_host.frf import estimate_loop
from tuner_host.mechanics import fit_mechanics
from tuner_host.metrics import peak_db
from tuner_host.pi_design import design_pi
from tuner_host.robustness import assess, plant_variants
from tuner_host.rule import VARIANT_FACTORS
from tuner_host.stability import integrators, nyquist

MASSES = {
    "rigid-motor": 1,
    "montech-belt": 2,
    "two-mass-1to9": 2,
    "two-mass-1to48": 2,
    "two-mass-1to1-stiff": 2,
    "stiff-1khz-resonance": 2,
    "three-mass-chain": 3,
}
VARIANT_PLANTS = (
    "montech-belt",
    "two-mass-1to9",
    "three-mass-chain",
    "stiff-1khz-resonance",
    "two-mass-1to48",
)
AMPLITUDE = 15.0  # rad/s, the PRBS at the velocity command


def _bits(stem: str) -> int:
    return 12 if stem == "two-mass-1to48" else 11  # the session's finer grid for the 12 Hz mode


def _spec(bits: int) -> ExcitationSpec:
    return ExcitationSpec(kind="prbs", amplitude=AMPLITUDE, prbs_bits=bits, prbs_divider=1)


def _bins_hz(bits: int) -> np.ndarray:
    return excited_bins(_spec(bits)) / (((1 << bits) - 1) * TS_V)


def _truth(plant: Plant) -> list[float]:
    """J_M, then J, c, d per load."""
    return [plant.motor.J, *(x for ld in plant.loads for x in (ld.J, ld.c, ld.d))]


def _fitted(fit) -> list:
    return [fit.J_M, *(c[k] for c in fit.couplings() for k in ("J_L", "c", "d"))]


# ------------------------------------------------------------------------------------ exact data
@pytest.mark.parametrize(("stem", "masses"), MASSES.items())
def test_fit_recovers_the_plant_from_its_analytic_response(stem: str, masses: int) -> None:
    plant = plant_named(stem)
    f = _bins_hz(_bits(stem))
    G = plant_response(plant, f)
    fit = fit_mechanics(f, G, MotorData.from_plant(plant))
    assert fit.masses == masses
    np.testing.assert_allclose([v.value for v in _fitted(fit)], _truth(plant), rtol=1e-4)
    # the fitted plant is a contract Plant whose drive model gives the data back
    np.testing.assert_allclose(plant_response(fit.plant(), f), G, rtol=1e-5)
    # the pairs are those of the closed form (eqs. 1-9) for two masses
    if masses == 2:
        ld = plant.loads[0]
        closed = two_mass_parameters(plant.motor.J, ld.J, ld.c, ld.d)
        (pair,) = fit.pairs()
        for key, value in (
            ("anti_resonance_hz", closed.f_AR_hz),
            ("resonance_hz", closed.f_R_hz),
            ("D_Z", closed.D_Z),
            ("D_P", closed.D_P),
        ):
            assert pair[key].value == pytest.approx(value, rel=1e-3), key
    report = fit.as_dict()
    assert report["masses"] == masses and len(report["couplings"]) == masses - 1
    assert fit.text().startswith(f"mechanics: {masses} mass")


@pytest.mark.parametrize("damping", [0.02, 0.125])
def test_fit_recovers_a_plant_whose_resonance_is_above_the_band(damping: float) -> None:
    """A 1:24 load with its anti-resonance at 700 Hz: the resonance (3.5 kHz) lies above the Nyquist
    frequency, so G never shows the motor alone; with J_M held at the datum the fit is the plant (a
    free J_M slid into a valley of near-equal fits with J_M 20-50 % low and the c variants 1-8 dB off)."""
    rigid = plant_named("rigid-motor")
    J_L = 24 * rigid.motor.J
    c = J_L * (2 * np.pi * 700.0) ** 2
    plant = dataclasses.replace(rigid, loads=(Load(J=J_L, c=c, d=2 * damping * np.sqrt(J_L * c)),))
    f = _bins_hz(11)
    G = plant_response(plant, f)
    fit = fit_mechanics(f, G, MotorData.from_plant(plant))
    assert fit.masses == 2
    np.testing.assert_allclose([v.value for v in _fitted(fit)], _truth(plant), rtol=1e-4)
    varied = [plant.varied(load_inertia=a) for a in VARIANT_FACTORS]
    varied += [plant.varied(stiffness=a) for a in VARIANT_FACTORS]
    for variant, truth in zip(plant_variants(f, G, fit), varied, strict=True):
        np.testing.assert_allclose(variant.G, plant_response(truth, f), rtol=1e-4)


# ----------------------------------------------------------------------------- noisy measurements
def _noisy_measurement(plant: Plant, periods: int, noise: float, rng: np.random.Generator, bits: int = 11):
    """The host's estimate from `periods` PRBS periods (plus one skipped) of a P-only loop (KP_MEAS)
    with white noise of `noise` rad/s rms on the velocity estimate, fed back as in the drive."""
    n = (1 << bits) - 1
    spec = _spec(bits)
    x = excitation_sequence(spec).value_at(np.arange(n))
    f_all = np.arange(n // 2 + 1) / (n * TS_V)
    L = np.zeros(f_all.size, complex)
    L[1:] = KP_MEAS * plant_response(plant, f_all[1:])
    T = np.ones(f_all.size, complex)  # DC: the integrator of the plant makes T(0) = 1, S(0) = 0
    S = np.zeros(f_all.size, complex)
    T[1:], S[1:] = L[1:] / (1 + L[1:]), 1 / (1 + L[1:])
    X = np.fft.rfft(x)
    v, e = [], []
    for _ in range(periods + 1):
        N = np.fft.rfft(rng.normal(0.0, noise, n))
        V = T * X + S * N
        v.append(np.fft.irfft(V, n))
        e.append(np.fft.irfft(X - V, n))
    tick = np.arange((periods + 1) * n)
    return estimate_loop(
        tick, np.concatenate(e), np.concatenate(v), np.tile(x, periods + 1), n, excited_bins(spec), 0
    )


def test_L_variance_is_the_scatter_of_the_averaged_L() -> None:
    # Over independent measurements, the empirical E|L - L_true|^2 per bin matches the mean of the
    # variance each one estimated from its own periods.
    plant = plant_named("montech-belt")
    rng = np.random.default_rng(3)
    runs = [_noisy_measurement(plant, 6, 0.5, rng) for _ in range(200)]
    truth = KP_MEAS * plant_response(plant, runs[0].freq_hz)
    empirical = np.mean([np.abs(m.L - truth) ** 2 for m in runs], axis=0)
    estimated = np.mean([m.L_variance for m in runs], axis=0)
    ratio = empirical / estimated
    assert np.median(ratio) == pytest.approx(1.0, abs=0.1)
    assert np.quantile(ratio, 0.05) > 0.6 and np.quantile(ratio, 0.95) < 1.5


def _fit_noisy(plant: Plant, periods: int, rng: np.random.Generator):
    m = _noisy_measurement(plant, periods, NOISE, rng)
    return fit_mechanics(
        m.freq_hz, m.L / KP_MEAS, MotorData.from_plant(plant), m.coherence, m.L_variance / KP_MEAS**2
    )


NOISE = 0.3  # rad/s rms: J_L, c, d known to a few per cent from 4 periods
TRIALS = 40


@pytest.mark.parametrize("stem", ["montech-belt", "three-mass-chain"])
def test_intervals_cover_the_truth_and_shrink_with_more_periods(stem: str) -> None:
    plant = plant_named(stem)
    rng = np.random.default_rng(7)
    truth = _truth(plant)
    closed = [
        value
        for pair in fit_mechanics(
            _bins_hz(11), plant_response(plant, _bins_hz(11)), MotorData.from_plant(plant)
        ).pairs()
        for value in pair.values()
    ]
    hits = np.zeros(len(truth) + len(closed))
    widths4 = []
    for _ in range(TRIALS):
        fit = _fit_noisy(plant, 4, rng)
        assert fit.masses == len(plant.loads) + 1
        quantities = [*_fitted(fit), *(v for pair in fit.pairs() for v in pair.values())]
        hits += [q.contains(t) for q, t in zip(quantities, [*truth, *(c.value for c in closed)], strict=True)]
        widths4.append([np.log(q.hi / q.lo) for q in quantities])
    coverage = hits / TRIALS
    assert np.all(coverage >= 0.85), coverage
    widths16 = [
        [np.log(q.hi / q.lo) for q in (*_fitted(f), *(v for p in f.pairs() for v in p.values()))]
        for f in (_fit_noisy(plant, 16, rng) for _ in range(5))
    ]
    # four times the periods: half the width (1 / sqrt(periods)), give or take the scatter of 5 fits
    ratio = np.mean(widths16, axis=0) / np.mean(widths4, axis=0)
    assert np.all((ratio > 0.35) & (ratio < 0.65)), ratio


# ---------------------------------------------------------------------------------------- variants
def _paper_design(f: np.ndarray, G: np.ndarray, coherence: np.ndarray, motor: MotorData):
    """The paper's lag filter and PI on the measured nominal plant (a fixed, reasonable design)."""
    lead = fit_lead(f, gain_increase_effect(G, motor_only_response(motor, f)), coherence)
    choice = choose_lag_filter(lead)
    return design_pi(f, G, (choice.filter,) if choice.filter else (), 1.0, coherence)


def _worst_prediction_error_db(plant: Plant, f: np.ndarray, G: np.ndarray, coherence, G_variance) -> float:
    motor = MotorData.from_plant(plant)
    fit = fit_mechanics(f, G, motor, coherence, G_variance)
    variants = plant_variants(f, G, fit)
    design = _paper_design(f, G, coherence, motor)
    predicted = assess(f, variants, design, coherence)
    controller = pi_response(design.Kp, design.Tn, f) * filter_chain_response(design.filters, f)
    trusted = coherence >= 0.5
    assert [v.name for v in variants] == [f"J_L x{a:g}" for a in VARIANT_FACTORS] + [
        f"c x{a:g}" for a in VARIANT_FACTORS
    ]
    worst = 0.0
    for name in predicted.peaking_db:
        kind, factor = name.split(" x")
        varied = plant.varied(**{"load_inertia" if kind == "J_L" else "stiffness": float(factor)})
        L = controller * plant_response(varied, f)
        stable = nyquist(f, L, integrators(design.Tn)).stable
        assert np.isfinite(predicted.peaking_db[name]) == stable, name
        if stable:
            worst = max(worst, abs(predicted.peaking_db[name] - peak_db(L, trusted)))
    return worst


@pytest.mark.parametrize("stem", VARIANT_PLANTS)
def test_variants_predict_the_truly_varied_plant_from_the_analytic_measurement(stem: str) -> None:
    plant = plant_named(stem)
    f = _bins_hz(_bits(stem))
    assert _worst_prediction_error_db(plant, f, plant_response(plant, f), np.ones(f.size), None) <= 0.5


@pytest.mark.parametrize("stem", VARIANT_PLANTS)
def test_variants_predict_the_truly_varied_plant_from_the_emulator_measurement(stem: str) -> None:
    plant = plant_named(stem)
    m = prbs_measurement(plant, bits=_bits(stem)).estimate()
    error_db = _worst_prediction_error_db(
        plant, m.freq_hz, m.L / KP_MEAS, m.coherence, m.L_variance / KP_MEAS**2
    )
    assert error_db <= 0.5


def test_rigid_fit_varies_the_rigidly_coupled_load() -> None:
    # A rigid fit's J_M above the motor datum is payload: the variants scale it, nothing else.
    plant = plant_named("rigid-motor")
    f = _bins_hz(11)
    motor = MotorData.from_plant(plant)
    heavy = dataclasses.replace(plant, motor=dataclasses.replace(plant.motor, J=3 * motor.J))
    G = plant_response(heavy, f)
    fit = fit_mechanics(f, G, motor)
    assert fit.masses == 1 and fit.J_M.value == pytest.approx(3 * motor.J, rel=1e-6)
    variants = plant_variants(f, G, fit)
    assert [v.name for v in variants] == [f"J_L x{a:g}" for a in VARIANT_FACTORS]
    for variant, a in zip(variants, VARIANT_FACTORS, strict=True):
        payload = dataclasses.replace(plant, motor=dataclasses.replace(plant.motor, J=motor.J * (1 + 2 * a)))
        np.testing.assert_allclose(variant.G, plant_response(payload, f), rtol=1e-6)


@pytest.mark.parametrize("lowest_hz", [None, 500.0, 40.0, 12.0, 9.0, 3.0, 0.1])
def test_bits_for_gives_the_shortest_prbs_with_a_tenth_of_the_lowest_mode(lowest_hz):
    from tuner_host.procedure import MAX_PRBS_BITS, bits_for

    bits = bits_for(lowest_hz, 11)
    if lowest_hz is None:
        assert bits == 11
        return
    # the smallest register length from 11 on whose bin spacing 1 / (N Ts) is at most lowest / 10
    resolution = {b: 1 / (((1 << b) - 1) * TS_V) for b in range(11, MAX_PRBS_BITS + 1)}
    fine = [b for b, df in resolution.items() if df <= lowest_hz / 10]
    assert bits == (min(fine) if fine else MAX_PRBS_BITS)


def test_ranging_resolution_measures_finer_where_a_mode_hides_below_the_ranging_bins():
    """The ranging's 9-bit grid (7.8 Hz bins) shows the 1:9 plant's anti-resonance (40 Hz: 11 bits
    are fine enough), not the 1:48 plant's at 12 Hz (no chain fits its first bins): one bit more; at
    standstill with friction (``nonlinear``) a failed fit says nothing about the resolution."""
    from tuner_host.procedure import ranging_resolution

    results = {}
    for stem in ("two-mass-1to9", "two-mass-1to48"):
        plant = plant_named(stem)
        m = prbs_measurement(plant, bits=9, periods=3, amplitude=10.0).estimate()
        motor = MotorData.from_plant(plant)
        results[stem] = (
            ranging_resolution(m, KP_MEAS, motor, 11),
            ranging_resolution(m, KP_MEAS, motor, 11, nonlinear=True),
        )
    (bits_19, why_19), _ = results["two-mass-1to9"]
    assert bits_19 == 11 and "anti-resonance near 40" in why_19
    (bits_148, why_148), (bits_148_nonlinear, _) = results["two-mass-1to48"]
    assert bits_148 == 12 and "no chain fits" in why_148
    assert bits_148_nonlinear == 11
