"""The whole velocity loop: simulated measurements against the analytic model of drive-model.md."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import scipy.signal
from conftest import PLANTS, prbs_measurement

from drive_emulator.contract import model
from drive_emulator.contract.excitation import ExcitationSpec, excitation_sequence
from drive_emulator.contract.filters import FilterSpec
from drive_emulator.contract.plant import load_plant
from drive_emulator.contract.timing import TS_V
from drive_emulator.simulate import simulate
from tuner_host.metrics import loop_metrics, step_metrics


def _prbs_measurement(plant, kp, filters=(), amplitude=20.0):
    """The P-only loop measured with an 11-bit PRBS, 6 periods after the transient: frequencies below
    1 kHz, the host's estimate of L there."""
    m = prbs_measurement(plant, kp, filters=filters, periods=7, amplitude=amplitude).estimate()
    below = m.freq_hz < 1000.0
    return m.freq_hz[below], m.L[below]


def test_measured_open_loop_matches_analytic_model(montech):
    """A PRBS run of the firmware (quantised encoder, 16 kHz current loop, exact plant) measures the
    analytic L = C F G below 1 kHz within 0.5 dB and 5 degrees."""
    kp = 0.05
    f_hz, measured = _prbs_measurement(montech, kp)
    analytic = model.open_loop_response(montech, kp, 0.0, [], f_hz)
    ratio = measured / analytic
    assert np.abs(20 * np.log10(np.abs(ratio))).max() < 0.5
    assert np.abs(np.degrees(np.angle(ratio))).max() < 5.0
    # the measurement resolves the resonance: the anti-resonance notch and the resonance peak
    band = (f_hz > 40) & (f_hz < 120)
    assert f_hz[band][np.argmin(np.abs(measured[band]))] == pytest.approx(74.0, abs=3.0)
    band = (f_hz > 120) & (f_hz < 200)
    assert f_hz[band][np.argmax(np.abs(measured[band]))] == pytest.approx(146.0, abs=3.0)


def test_model_is_exact_with_a_fine_encoder(montech):
    """With quantisation made negligible, measurement and model agree to rounding level: the lifted
    model reproduces the time-stepped firmware's linear dynamics, including every delay."""
    fine = dataclasses.replace(montech, drive=dataclasses.replace(montech.drive, encoder_counts=1 << 40))
    f_hz, measured = _prbs_measurement(fine, 0.05, amplitude=2.0)
    ratio = measured / model.open_loop_response(fine, 0.05, 0.0, [], f_hz)
    assert np.abs(20 * np.log10(np.abs(ratio))).max() < 0.01
    assert np.abs(np.degrees(np.angle(ratio))).max() < 0.05


def test_filter_chain_in_the_loop_matches_filter_design(montech):
    """All four slots active: the loop's measured L includes F exactly as filters.discrete_response."""
    filters = (
        FilterSpec(type="lag2", fZ=146.0, fP=74.0, DZ=0.5, DP=0.5),
        FilterSpec(type="notch", fN=600.0, Dz=0.1, Dp=0.5),
        FilterSpec(type="lowpass2", fP=900.0, DP=0.7),
        FilterSpec(type="lag1", fZ=300.0, fP=200.0),
    )
    fine = dataclasses.replace(montech, drive=dataclasses.replace(montech.drive, encoder_counts=1 << 40))
    f_hz, measured = _prbs_measurement(fine, 0.05, filters=filters, amplitude=2.0)
    ratio = measured / model.open_loop_response(fine, 0.05, 0.0, filters, f_hz)
    assert np.abs(20 * np.log10(np.abs(ratio))).max() < 0.01
    assert np.abs(np.degrees(np.angle(ratio))).max() < 0.05


def test_plant_response_against_continuous_approximation():
    """Independent check of the lifted G on the rigid motor: the continuous-time loop (current PI with
    back-EMF, transport delays of the one-step voltage delay, the one-tick computation delay, both
    zero-order holds and the backward difference) agrees with it well below the sampling rates.

    The back-EMF shows as extra apparent inertia: at low frequency the current PI's integral rejects
    ke*omega, i = -(Ti/Kp_i) ke s omega, so J_eff = J + kt ke Ti / Kp_i (drive-model.md, "Timing")."""
    plant = load_plant(PLANTS / "rigid-motor.toml")
    motor = plant.motor
    f_hz = np.array([2.0, 5.0, 10.0, 20.0, 50.0, 100.0, 200.0, 300.0])
    s = 2j * np.pi * f_hz
    kp_i, ti = 2 * np.pi * plant.drive.current_loop_hz * motor.L, motor.L / motor.R
    ts_i = 1 / 16000.0

    def zoh(ts):
        return (1 - np.exp(-s * ts)) / (s * ts)

    pi_i = kp_i * (1 + 1 / (ti * s)) * np.exp(-s * ts_i) * zoh(ts_i)  # voltage delay + its hold
    current = pi_i / (motor.L * s + motor.R + pi_i + motor.kt**2 / (motor.J * s))
    omega = motor.kt * current / (motor.J * s)
    continuous = omega * np.exp(-s * TS_V) * zoh(TS_V) * (1 - np.exp(-s * TS_V)) / (s * TS_V)
    lifted = model.plant_response(plant, f_hz)
    ratio = lifted / continuous
    assert np.abs(20 * np.log10(np.abs(ratio))).max() < 0.2
    # the continuous approximation of the sampled current loop is off by about half a current-loop
    # step of delay (3.5 deg at 300 Hz); below 100 Hz that is under 1.5 deg
    assert np.abs(np.degrees(np.angle(ratio[f_hz <= 100.0]))).max() < 1.5
    # the apparent inertia at low frequency
    j_eff = motor.J + motor.kt**2 * ti / kp_i
    low = f_hz <= 5.0
    np.testing.assert_allclose(np.abs(lifted[low]), motor.kt / (j_eff * 2 * np.pi * f_hz[low]), rtol=0.02)


def test_loop_metrics_against_brute_force():
    """Bandwidth, peaking, margins of a known continuous loop (integrator with delay), computed by
    loop_metrics on a grid, against direct root finding with scipy."""
    k, delay = 2 * np.pi * 100.0, 1e-3
    f = np.geomspace(1, 2000, 20000)
    w = 2 * np.pi * f
    open_loop = k / (1j * w) * np.exp(-1j * w * delay)
    metrics = loop_metrics(f, open_loop)
    # crossover where k/w = 1, phase margin 90 - w delay
    assert metrics.crossover_hz == pytest.approx(100.0, rel=1e-4)
    assert metrics.phase_margin_deg == pytest.approx(90.0 - np.degrees(k * delay), rel=1e-3)
    w180 = np.pi / 2 / delay
    assert metrics.gain_margin_db == pytest.approx(-20 * np.log10(k / w180), abs=1e-3)

    def t_mag(wx):
        return abs(k / (1j * wx) * np.exp(-1j * wx * delay) / (1 + k / (1j * wx) * np.exp(-1j * wx * delay)))

    w3 = scipy.optimize.brentq(lambda wx: 20 * np.log10(t_mag(wx)) + 3.0, 2 * np.pi * 50, 2 * np.pi * 400)
    assert metrics.bandwidth_hz == pytest.approx(w3 / (2 * np.pi), rel=1e-3)
    peak = -scipy.optimize.minimize_scalar(lambda wx: -t_mag(wx), bounds=(1, w3), method="bounded").fun
    assert metrics.peaking_db == pytest.approx(20 * np.log10(peak), abs=1e-3)


def test_step_response_with_default_tuning(montech):
    """The drive's default gains give a stable, well-damped step on the default plant:
    overshoot below 25 %, 2 % settling within 0.2 s, no steady-state error (integral on)."""
    run = simulate(montech, 0.6, velocity=10.0)
    sig = run.signals
    m = step_metrics(sig.time_s, sig.v, 10.0)
    assert run.status.state == "enabled"
    assert 0.0 < m.overshoot_pct < 25.0
    assert m.settling_time_s < 0.2
    assert abs(m.final_error) < 0.05
    # and the linear model predicts the same overshoot: the closed loop T from the analytic model
    f = np.fft.rfftfreq(2400 * 8, TS_V)[1:]
    kp, tn = run.parameters["velocity_loop.Kp"], run.parameters["velocity_loop.Tn"]
    t_resp = model.closed_loop_response(model.open_loop_response(montech, kp, tn, [], f))
    # impulse response via inverse FFT of T (periodic extension long enough to decay), then the step
    spectrum = np.concatenate([[1.0], t_resp])
    impulse = np.fft.irfft(spectrum, n=2400 * 8)
    predicted = np.cumsum(impulse)[: sig.v.size] * 10.0
    predicted_overshoot = (predicted.max() / 10.0 - 1.0) * 100.0
    assert m.overshoot_pct == pytest.approx(predicted_overshoot, abs=2.0)


def test_chirp_measurement_agrees_with_model(montech):
    """A log chirp gives the same L through a windowless ratio of spectra (H1 with the known input)."""
    spec = ExcitationSpec(kind="chirp", amplitude=20.0, chirp_f0_hz=5, chirp_f1_hz=1500, chirp_duration_s=8)
    settings = {
        "velocity_loop.Kp": 0.05,
        "velocity_loop.Tn": 0.0,
        "excitation.kind": "chirp",
        "excitation.amplitude": 20.0,
        "excitation.chirp_f0_hz": 5.0,
        "excitation.chirp_f1_hz": 1500.0,
        "excitation.chirp_duration_s": 8.0,
        "excitation.chirp_mode": "log",
    }
    run = simulate(montech, 8.5, settings)
    assert run.status.excitation_end == "complete"
    sig = run.signals
    np.testing.assert_array_equal(
        sig.excitation[: excitation_sequence(dataclasses.replace(spec, chirp_log=True)).samples.size],
        excitation_sequence(dataclasses.replace(spec, chirp_log=True)).samples,
    )
    f, s_ev = scipy.signal.csd(sig.e, sig.v, fs=1 / TS_V, nperseg=8192)
    _, s_ee = scipy.signal.welch(sig.e, fs=1 / TS_V, nperseg=8192)
    band = (f > 20) & (f < 1000) & (np.abs(f - 74) > 10)  # skip the anti-resonance where E carries little
    estimate = s_ev[band] / s_ee[band]
    analytic = model.open_loop_response(montech, 0.05, 0.0, [], f[band])
    assert np.median(np.abs(20 * np.log10(np.abs(estimate / analytic)))) < 0.5
