"""The tuner's analysis core on data from the offline drive: FRF estimate, lead fit, filters, PI design.

Measurements are made as the tuner makes them: PRBS at the velocity command, P-only loop, filters off,
simulated with ``drive_emulator.simulate``; the analytic loop of ``drive_emulator.contract.model`` is the
reference they are checked against.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from conftest import KP_MEAS, PLANTS, prbs_measurement

from drive_emulator.contract.filters import FilterSpec
from drive_emulator.contract.model import open_loop_response, pi_response, plant_response
from drive_emulator.contract.plant import Plant, load_plant, plant_from_dict, two_mass_parameters
from tuner_host.fit import (
    MotorData,
    choose_lag_filter,
    fit_lead,
    gain_increase_effect,
    motor_only_response,
    propose_hf_filter,
)
from tuner_host.frf import estimate_loop, naive_open_loop, regenerate_excitation
from tuner_host.metrics import loop_metrics, peak_db
from tuner_host.pi_design import design_pi, predict

BITS = 11
N = (1 << BITS) - 1  # period, ticks (0.512 s, 1.95 Hz resolution)
MP_DB = 1.0
MAX_DB, MAX_DEG = 1.0, 5.0  # G accuracy bounds, 10 Hz .. 1 kHz, where coherence >= 0.9


def measured_G(meas) -> np.ndarray:
    # Filters off: F = 1, so G = L / C.
    return meas.L / pi_response(KP_MEAS, 0.0, meas.freq_hz)


def g_errors(f_hz, G, G_ref, coherence):
    sel = (f_hz >= 10.0) & (f_hz <= 1000.0) & (coherence >= 0.9)
    ratio = G[sel] / G_ref[sel]
    return 20 * np.log10(np.abs(ratio)), np.degrees(np.angle(ratio)), sel


@pytest.fixture(scope="module")
def montech_meas(montech):
    m = prbs_measurement(montech)
    return m, m.estimate()


# ------------------------------------------------------------------------------------------ frf


def test_regenerated_excitation_is_what_the_drive_injected(montech_meas):
    m, _ = montech_meas
    x = regenerate_excitation(m.spec, m.signals.tick, 0)
    np.testing.assert_array_equal(x, m.signals.excitation)


def test_measured_G_matches_the_analytic_model(montech_meas, montech):
    m, meas = montech_meas
    assert meas.periods_used == 5 and meas.samples_filled == 0
    G_ref = plant_response(montech, meas.freq_hz)
    db, deg, sel = g_errors(meas.freq_hz, measured_G(meas), G_ref, meas.coherence)
    band = (meas.freq_hz >= 10) & (meas.freq_hz <= 1000)
    assert sel.sum() >= 0.95 * band.sum()  # not vacuous: nearly every bin is coherent without noise
    print(f"\nG error 10 Hz..1 kHz: max {np.abs(db).max():.3f} dB, {np.abs(deg).max():.2f} deg")
    assert np.abs(db).max() < MAX_DB and np.abs(deg).max() < MAX_DEG
    # The closed loop is consistent with the open loop (excitation at the velocity command: T = L/(1+L)).
    np.testing.assert_allclose(meas.T, meas.L / (1 + meas.L), rtol=1e-9)


def test_instrument_estimator_is_unbiased_under_velocity_noise(montech):
    # Velocity noise enters v and, with the opposite sign, e: sum conj(E) V / sum |E|^2 gains a
    # -|S N|^2 term (biased towards -1 where |L| is small); the excitation is uncorrelated with it.
    # Many periods, so that the random error at the coherence >= 0.9 bins is well inside the bounds.
    noisy = dataclasses.replace(montech, drive=dataclasses.replace(montech.drive, velocity_noise=5.0))
    m = prbs_measurement(noisy, periods=200, amplitude=20.0)
    meas = m.estimate()
    s = m.signals
    naive = naive_open_loop(s.tick, s.e, s.v, N, m.bins, 0) / pi_response(KP_MEAS, 0.0, meas.freq_hz)
    G_ref = plant_response(montech, meas.freq_hz)
    db, deg, sel = g_errors(meas.freq_hz, measured_G(meas), G_ref, meas.coherence)
    ndb, ndeg, _ = g_errors(meas.freq_hz, naive, G_ref, meas.coherence)
    assert sel.sum() >= 10
    print(
        f"\nnoise 5 rad/s rms, {sel.sum()} coherent bins: instrument max {np.abs(db).max():.2f} dB "
        f"{np.abs(deg).max():.2f} deg, mean {db.mean():+.2f} dB; naive max {np.abs(ndb).max():.2f} dB "
        f"{np.abs(ndeg).max():.2f} deg, mean {ndb.mean():+.2f} dB"
    )
    assert np.abs(db).max() < MAX_DB and np.abs(deg).max() < MAX_DEG
    assert np.abs(ndb).max() > MAX_DB  # the naive estimate leaves the bounds ...
    assert np.sqrt(np.mean(ndb**2)) > 2 * np.sqrt(np.mean(db**2))  # ... by a bias, not by chance
    assert ndb.mean() < -0.3 and abs(db.mean()) < 0.15


def test_lost_samples_are_filled_from_their_phase(montech_meas, montech):
    m, _ = montech_meas
    n_ticks = m.signals.tick.size
    rng = np.random.default_rng(7)
    keep = np.ones(n_ticks, dtype=bool)
    lost = rng.choice(np.arange(2 * N, 3 * N), size=5, replace=False)  # scattered, period 2
    keep[lost] = False
    keep[4 * N + 100 : 4 * N + 400] = False  # a run of lost frames, period 4
    keep[N // 2] = False  # inside the skipped transient period: not counted
    meas = m.estimate(keep=keep)
    # the lost samples after the transient are filled from the same phase of the other periods
    assert meas.samples_filled == 5 + 300
    assert meas.periods_used == 5
    G_ref = plant_response(montech, meas.freq_hz)
    db, deg, sel = g_errors(meas.freq_hz, measured_G(meas), G_ref, meas.coherence)
    assert sel.sum() > 400
    assert np.abs(db).max() < MAX_DB and np.abs(deg).max() < MAX_DEG
    # 5 % of the samples lost at random, everywhere: still within the bounds
    keep = rng.random(n_ticks) > 0.05
    keep[: 2 * N] = True
    meas = m.estimate(keep=keep)
    assert meas.samples_filled > 0.03 * meas.periods_used * N
    db, deg, sel = g_errors(meas.freq_hz, measured_G(meas), G_ref, meas.coherence)
    assert sel.sum() > 400
    assert np.abs(db).max() < MAX_DB and np.abs(deg).max() < MAX_DEG


def test_periods_are_aligned_to_the_start_tick(montech_meas):
    m, ref = montech_meas
    s = m.signals
    shifted = s.tick + 12345  # the same record, streamed from a drive whose excitation began at 12345
    x = regenerate_excitation(m.spec, shifted, 12345)
    meas = estimate_loop(shifted, s.e, s.v, x, N, m.bins, 12345)
    np.testing.assert_allclose(meas.L, ref.L)
    np.testing.assert_allclose(meas.T, ref.T)
    # An excitation regenerated from a wrong start tick is a delayed instrument: L = V/E does not care
    # (the delay cancels in the ratio), T = V/X gets the delay's linear phase.
    x_late = regenerate_excitation(m.spec, s.tick + 300, 0)
    bad = estimate_loop(s.tick, s.e, s.v, x_late, N, m.bins, 0)
    np.testing.assert_allclose(bad.L, ref.L, rtol=1e-6)
    delay = np.exp(-2j * np.pi * ref.freq_hz * 300 * 2.5e-4)  # x read 300 ticks early
    np.testing.assert_allclose(bad.T, ref.T * delay, rtol=1e-6)


def test_too_few_periods_is_an_error(montech_meas):
    """A record that ends within the second period after the transient holds one whole period: refused."""
    m, _ = montech_meas
    keep = m.signals.tick - m.signals.tick[0] < 2 * N + N // 2
    with pytest.raises(ValueError, match="whole period"):
        m.estimate(keep=keep)


# ------------------------------------------------------------------------------------------ fit


def test_montech_lead_fit_finds_the_belt_resonances(montech_meas, montech):
    _, meas = montech_meas
    motor = MotorData.from_plant(montech)
    f = meas.freq_hz
    H = gain_increase_effect(measured_G(meas), motor_only_response(motor, f))
    fit = fit_lead(f, H, meas.coherence)
    load = montech.loads[0]
    tm = two_mass_parameters(montech.motor.J, load.J, load.c, load.d)  # 74.0 Hz, 146.1 Hz
    # The back-EMF acts through the current loop: its finite gain leaves a current deviation that
    # follows the motor speed, a torque ~ -(b_e + J_e s) omega on the motor only. That is extra apparent
    # motor inertia and damping: f_AR = sqrt(c/J_L) does not involve the motor, so fZ stays, while
    # f_R = sqrt(c (J_L + J_M)/(J_L J_M)) falls with a larger J_M and D_P rises. The analytic loop
    # model (same drive, ideal data) shows by how much; the measured data must show the same.
    H_model = plant_response(montech, f) / motor_only_response(motor, f)
    fit_model = fit_lead(f, H_model)
    shift_fz = fit_model.fZ / tm.f_AR_hz - 1
    shift_fp = fit_model.fP / tm.f_R_hz - 1
    print(
        f"\nmeasured lead: fZ {fit.fZ:.2f} Hz (f_AR {tm.f_AR_hz:.2f}), fP {fit.fP:.2f} Hz "
        f"(f_R {tm.f_R_hz:.2f}), DZ {fit.DZ:.4f} (D_Z {tm.D_Z:.4f}), DP {fit.DP:.4f} (D_P {tm.D_P:.4f}), "
        f"DC {fit.dc_gain_db:.2f} dB ({20 * math.log10(tm.low_freq_gain):.2f}), residual "
        f"{fit.residual_db:.3f} dB\nback-EMF shift (model): fZ {100 * shift_fz:+.2f} %, fP "
        f"{100 * shift_fp:+.2f} %, DP x{fit_model.DP / tm.D_P:.2f}"
    )
    assert abs(fit.fZ / tm.f_AR_hz - 1) < 0.05
    assert abs(fit.fP / tm.f_R_hz - 1) < 0.05
    # What the data really shows: the model's back-EMF shift (fP ~2.5 % low, D_P about doubled) ...
    assert abs(shift_fz) < 0.01 and -0.04 < shift_fp < -0.015 and fit_model.DP > 1.5 * tm.D_P
    # ... and the fit on measured data agrees with the fit on the model far better than 5 %.
    assert abs(fit.fZ / fit_model.fZ - 1) < 0.005
    assert abs(fit.fP / fit_model.fP - 1) < 0.005
    assert abs(fit.dc_gain_db - fit_model.dc_gain_db) < 0.2
    assert fit.residual_db < 1.0
    # Without the back-EMF (kt -> kt/100: the current loop sees no speed feedback) the ideal eqs. hold.
    weak = dataclasses.replace(montech, motor=dataclasses.replace(montech.motor, kt=0.009))
    fit_weak = fit_lead(f, plant_response(weak, f) / motor_only_response(MotorData.from_plant(weak), f))
    assert abs(fit_weak.fP / tm.f_R_hz - 1) < 0.002 and abs(fit_weak.DP / tm.D_P - 1) < 0.05


def _choice(plant: Plant):
    meas = prbs_measurement(plant).estimate()
    f = meas.freq_hz
    H = gain_increase_effect(measured_G(meas), motor_only_response(MotorData.from_plant(plant), f))
    fit = fit_lead(f, H, meas.coherence)
    return fit, choose_lag_filter(fit), meas


def test_choose_lag_filter_rigid_montech_1to9(montech):
    fit, choice, _ = _choice(load_plant(PLANTS / "rigid-motor.toml"))
    assert fit is None and choice.order == "none" and choice.filter is None

    fit, choice, _ = _choice(montech)
    drop = -fit.dc_gain_db
    print(f"\nmontech: gain drop {drop:.1f} dB, DZ {fit.DZ:.3f}: {choice.reason}")
    expected = "lag1" if drop < 15.0 and min(fit.DZ, fit.DP) >= 0.1 else "lag2"
    assert choice.order == expected == "lag2"  # 11 dB, but D_Z = 0.02 is lightly damped
    f = choice.filter
    assert f.type == "lag2" and f.fZ == pytest.approx(fit.fP) and f.fP == pytest.approx(fit.fZ)
    assert f.DZ == 0.5 and f.DP == 0.5 and f.fP < f.fZ
    # Well damped and small drop: first order.
    assert choose_lag_filter(dataclasses.replace(fit, DZ=0.3, DP=0.5)).order == "lag1"

    fit, choice, _ = _choice(load_plant(PLANTS / "two-mass-1to9.toml"))
    print(f"1:9: gain drop {-fit.dc_gain_db:.1f} dB: {choice.reason}")
    assert -fit.dc_gain_db > 15.0 and choice.order == "lag2"
    # The gain drop alone decides here, however well damped.
    assert choose_lag_filter(dataclasses.replace(fit, DZ=0.5, DP=1.0)).order == "lag2"


# ------------------------------------------------------------------------------------------ PI


@pytest.fixture(scope="module")
def montech_G(montech_meas):
    _, meas = montech_meas
    return meas.freq_hz, measured_G(meas), meas.coherence


def _assert_valid(design, mp=MP_DB):
    m = design.predicted
    assert m.peaking_db <= mp + 1e-3
    assert m.peaking_db >= mp - 0.05  # it touches
    assert m.gain_margin_db > 0 and m.phase_margin_deg > 0


def test_design_touches_the_peaking_limit(montech_G):
    f, G, coh = montech_G
    for mp in (0.5, 1.0, 3.0):
        d = design_pi(f, G, peaking_db=mp, coherence=coh)
        _assert_valid(d, mp)
        assert d.Tn > 0 and d.Kp < d.kp_only
        # The returned L is the loop the metrics describe.
        L, m = predict(f, G, d.Kp, d.Tn, d.filters)
        np.testing.assert_allclose(d.L, L)
        assert m.bandwidth_hz == pytest.approx(d.predicted.bandwidth_hz)


def test_p_only_gain_matches_a_brute_force_search(montech_G):
    f, G, coh = montech_G
    d = design_pi(f, G, coherence=coh)
    grid = np.geomspace(0.01, 1.0, 20001)  # 0.023 % steps
    peaks = np.array([peak_db(k * G) for k in grid])
    first_bad = int(np.argmax(peaks > MP_DB))
    kp_brute = grid[first_bad - 1]
    print(f"\nP-only Kp {d.kp_only:.5f}, brute force {kp_brute:.5f}")
    assert d.kp_only == pytest.approx(kp_brute, rel=0.01)


def test_lag_filter_widens_the_montech_loop(montech_G, montech):
    f, G, coh = montech_G
    motor = MotorData.from_plant(montech)
    fit = fit_lead(f, gain_increase_effect(G, motor_only_response(motor, f)), coh)
    lag = choose_lag_filter(fit).filter
    with_lag = design_pi(f, G, filters=(lag,), coherence=coh)
    _assert_valid(with_lag)
    # The best PI-only design at the same peaking, by brute force over Kp and Tn on the measured data.
    best_bw, best = 0.0, None
    for kp in np.geomspace(0.05, 0.3, 40):
        for tn in np.geomspace(2.5e-3, 0.2, 40):
            L, m = predict(f, G, kp, tn, ())
            feasible = m.peaking_db <= MP_DB and m.gain_margin_db > 0 and m.phase_margin_deg > 0
            if feasible and m.bandwidth_hz > best_bw:
                best_bw, best = m.bandwidth_hz, (kp, tn)
    pi_only = design_pi(f, G, coherence=coh)
    bw_lag, bw_pi = with_lag.predicted.bandwidth_hz, pi_only.predicted.bandwidth_hz
    ratio = bw_lag / best_bw
    print(
        f"\nmontech: PI only {bw_pi:.1f} Hz (grid best {best_bw:.1f} Hz at Kp {best[0]:.3f}, Tn "
        f"{best[1] * 1e3:.1f} ms); with {lag.type} {bw_lag:.1f} Hz: ratio {ratio:.2f} (vs design PI only "
        f"{bw_lag / bw_pi:.2f}); PM {with_lag.predicted.phase_margin_deg:.1f} deg, "
        f"GM {with_lag.predicted.gain_margin_db:.1f} dB"
    )
    assert ratio > 1.1
    assert pi_only.predicted.bandwidth_hz >= 0.9 * best_bw
    # Robust, not tuned to the nominal belt (drive-model.md pitfalls): load inertia and stiffness +-20 %.
    for scale in (0.8, 1.2):
        for field in ("J", "c"):
            load = dataclasses.replace(montech.loads[0], **{field: getattr(montech.loads[0], field) * scale})
            varied = dataclasses.replace(montech, loads=(load,))
            m = loop_metrics(f, open_loop_response(varied, with_lag.Kp, with_lag.Tn, (lag,), f))
            assert m.peaking_db < MP_DB + 1.5 and m.gain_margin_db > 3 and m.phase_margin_deg > 30, (
                field,
                scale,
                m,
            )


@pytest.mark.parametrize("plant_file, use_lag", [("montech-belt", True), ("rigid-motor", False)])
def test_prediction_agrees_with_the_analytic_model(plant_file, use_lag):
    plant = load_plant(PLANTS / f"{plant_file}.toml")
    meas = prbs_measurement(plant).estimate()
    f, G = meas.freq_hz, measured_G(meas)
    filters = ()
    if use_lag:
        fit = fit_lead(f, gain_increase_effect(G, motor_only_response(MotorData.from_plant(plant), f)))
        filters = (choose_lag_filter(fit).filter,)
    d = design_pi(f, G, filters=filters, coherence=meas.coherence)
    model = loop_metrics(f, open_loop_response(plant, d.Kp, d.Tn, filters, f))
    print(f"\n{plant_file}: predicted {d.predicted}\n  model {model}")
    assert d.predicted.bandwidth_hz == pytest.approx(model.bandwidth_hz, rel=0.05)
    assert abs(d.predicted.peaking_db - model.peaking_db) < 0.1
    assert abs(d.predicted.phase_margin_deg - model.phase_margin_deg) < 2.0


def test_unreliable_bins_are_left_out(montech_G):
    f, G, coh = montech_G
    clean = design_pi(f, G, coherence=coh)
    bad = G.copy()
    hit = np.arange(300, 1000, 97)
    bad[hit] *= 30.0  # outliers the measurement flags with a low coherence
    coh_bad = coh.copy()
    coh_bad[hit] = 0.1
    masked = design_pi(f, bad, coherence=coh_bad)
    assert masked.Kp == pytest.approx(clean.Kp, rel=1e-3) and masked.Tn == pytest.approx(clean.Tn, rel=1e-3)
    assert design_pi(f, bad).Kp < 0.5 * clean.Kp  # trusted, they would limit the gain


def _hf_plant() -> Plant:
    # A light, stiff load: a resonance far above the lag filter's range limits the P gain.
    jm = 1.5e-4
    jl = 0.5 * jm
    c = jl * (2 * math.pi * 500.0) ** 2
    return plant_from_dict(
        {
            "name": "hf",
            "motor": {"J": jm, "kt": 0.9, "R": 2.0, "L": 6e-3, "i_max": 15.0},
            "drive": {"current_loop_hz": 1200.0, "encoder_counts": 1048576, "dc_bus_v": 560.0},
            "load": [{"J": jl, "c": c, "d": 0.01 * 2 * math.sqrt(jl * c)}],
        }
    )


def test_hf_filter_only_where_it_helps(montech_G):
    f = np.arange(1, 1024) * 4000.0 / 2047
    G = plant_response(_hf_plant(), f)
    base = design_pi(f, G)
    spec = propose_hf_filter(f, G, None, (), design_pi, MP_DB)
    # Both trials at the 614 Hz peak widen the loop and stay stable detuned; the notch wins (clear
    # bandwidth 225 against 174 Hz): it takes out the resonance alone, where the low pass at 0.8 times
    # the peak costs phase at the crossover too.
    assert spec is not None and spec.type == "notch"
    better = design_pi(f, G, filters=(spec,))
    _assert_valid(better)
    print(
        f"\nHF resonance: {spec}; bandwidth {base.predicted.bandwidth_hz:.0f} -> "
        f"{better.predicted.bandwidth_hz:.0f} Hz"
    )
    assert better.predicted.bandwidth_hz > 1.05 * base.predicted.bandwidth_hz
    # The resonance as the data shows it (G = G_motor H, with the back-EMF), not at eq. 2's 866 Hz.
    H = G / motor_only_response(MotorData.from_plant(_hf_plant()), f)
    f_peak = f[np.argmax(np.abs(H))]
    assert abs(spec.fN / f_peak - 1) < 0.02
    # Rigid motor and the montech belt with its lag filter: nothing to gain.
    G_rigid = plant_response(load_plant(PLANTS / "rigid-motor.toml"), f)
    assert propose_hf_filter(f, G_rigid, None, (), design_pi, MP_DB) is None
    fm, Gm, coh = montech_G
    lag = FilterSpec(type="lag2", fZ=142.0, fP=74.0, DZ=0.5, DP=0.5)
    assert propose_hf_filter(fm, Gm, coh, (lag,), design_pi, MP_DB) is None


def test_motor_data_from_the_drive_objects(montech):
    from drive_emulator.firmware import Firmware

    motor = MotorData.from_parameters(Firmware(montech).params.as_dict())
    assert motor == MotorData.from_plant(montech)
    f = np.array([10.0, 100.0, 1000.0])
    rigid = load_plant(PLANTS / "rigid-motor.toml")
    np.testing.assert_allclose(motor_only_response(motor, f), plant_response(rigid, f), rtol=1e-12)
