"""Tests of drive_emulator.contract.excitation: PRBS, chirp, multisine, step, playback and validation."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.signal
from hypothesis import given, settings
from hypothesis import strategies as st

from drive_emulator.contract import excitation as ex
from drive_emulator.contract.excitation import (
    FIELD_RANGES,
    PRBS_TAPS,
    TS_V,
    ExcitationError,
    ExcitationSequence,
    ExcitationSpec,
    excitation_sequence,
    excited_bins,
    validate_excitation,
)

PRBS_LENGTHS = list(range(6, 17))


def reference_lfsr(n: int, taps: tuple[int, ...]) -> tuple[list[int], list[tuple[int, ...]]]:
    """Plain bit-by-bit Fibonacci LFSR: positions 1..n, seed all ones, output position n, feed position 1."""
    reg = [1] * n  # reg[p - 1] is the bit at position p
    outputs: list[int] = []
    states: list[tuple[int, ...]] = []
    for _ in range(2**n - 1):
        states.append(tuple(reg))
        outputs.append(reg[n - 1])
        fb = 0
        for t in taps:
            fb ^= reg[t - 1]
        reg = [fb] + reg[:-1]
    assert reg == [1] * n, "the register must be back at the seed after 2^n - 1 shifts"
    return outputs, states


def fmt_range(name: str) -> str:
    lo, hi, _unit = FIELD_RANGES[name]
    return f"[{lo:g}, {hi:g}]"


# ----------------------------------------------------------------------------------------------- constants


# The kinds' codes, the field ranges and TS_V are checked against the published EDS
# (test_object_dictionary.py::test_eds_publishes_the_contract_tables).
def test_prbs_taps_and_validated_fields() -> None:
    assert sorted(PRBS_TAPS) == PRBS_LENGTHS
    for n, taps in PRBS_TAPS.items():
        assert taps[0] == n and all(1 <= t <= n for t in taps) and len(set(taps)) == len(taps)
    assert set(FIELD_RANGES) == {
        "amplitude",
        "prbs_bits",
        "prbs_divider",
        "chirp_f0_hz",
        "chirp_f1_hz",
        "chirp_duration_s",
        "ms_f_lo_hz",
        "ms_f_hi_hz",
        "ms_period_s",
        "step_delay_s",
    }
    assert FIELD_RANGES["prbs_bits"][:2] == (min(PRBS_TAPS), max(PRBS_TAPS))
    validate_excitation(ExcitationSpec())  # the defaults are valid


# ----------------------------------------------------------------------------------------------------- PRBS


@pytest.mark.parametrize("n", PRBS_LENGTHS)
def test_prbs_matches_reference_lfsr_and_is_maximal(n: int) -> None:
    outputs, states = reference_lfsr(n, PRBS_TAPS[n])
    assert len(set(states)) == 2**n - 1  # every non-zero state exactly once
    assert (0,) * n not in set(states)
    bits = ex.prbs_bits(n)
    assert len(bits) == 2**n - 1
    np.testing.assert_array_equal(bits, np.array(outputs, dtype=np.uint8))
    assert int(bits.sum()) == 2 ** (n - 1)


@pytest.mark.parametrize("n", PRBS_LENGTHS)
def test_prbs_autocorrelation_is_two_valued(n: int) -> None:
    bits = ex.prbs_bits(n)
    pm = 2.0 * bits.astype(np.float64) - 1.0
    big_n = len(pm)
    r = np.fft.ifft(np.abs(np.fft.fft(pm)) ** 2).real  # circular autocorrelation
    assert r[0] == pytest.approx(big_n, abs=1e-6)
    np.testing.assert_allclose(r[1:], -1.0, atol=1e-6)
    if n <= 8:  # direct check, no FFT
        direct = np.array([np.dot(pm, np.roll(pm, tau)) for tau in range(big_n)])
        assert direct[0] == big_n and np.all(direct[1:] == -1.0)


@pytest.mark.parametrize("n", PRBS_LENGTHS)
def test_prbs_sequence_values_mean_peak(n: int) -> None:
    amp = 0.7
    seq = excitation_sequence(ExcitationSpec(kind="prbs", amplitude=amp, prbs_bits=n))
    chips = 2**n - 1
    assert seq.end == "repeat"
    assert seq.period_ticks == chips == len(seq.samples)
    assert seq.samples.dtype == np.float64
    assert abs(seq.samples.mean()) < 1e-12 * amp
    assert abs(seq.samples.sum()) < 1e-12 * amp * chips
    assert seq.peak == pytest.approx(amp * (1.0 + 1.0 / chips), rel=1e-14)
    assert seq.peak == np.max(np.abs(seq.samples))
    bits = ex.prbs_bits(n)
    np.testing.assert_allclose(seq.samples, np.where(bits == 1, amp, -amp) - amp / chips, rtol=0, atol=1e-15)
    assert int(np.count_nonzero(seq.samples > 0)) == 2 ** (n - 1)


@pytest.mark.parametrize("divider", [1, 2, 3, 7, 64])
def test_prbs_divider_holds_chips(divider: int) -> None:
    base = excitation_sequence(ExcitationSpec(kind="prbs", amplitude=1.5, prbs_bits=7))
    seq = excitation_sequence(ExcitationSpec(kind="prbs", amplitude=1.5, prbs_bits=7, prbs_divider=divider))
    assert seq.period_ticks == 127 * divider == len(seq.samples)
    held = seq.samples.reshape(127, divider)
    for col in range(divider):
        np.testing.assert_array_equal(held[:, col], base.samples)
    k = np.arange(3 * seq.period_ticks)
    np.testing.assert_array_equal(seq.value_at(k), base.value_at(k // divider))
    assert abs(seq.samples.mean()) < 1e-12


@pytest.mark.parametrize("n", PRBS_LENGTHS)
def test_prbs_spectrum_is_flat(n: int) -> None:
    seq = excitation_sequence(ExcitationSpec(kind="prbs", amplitude=2.0, prbs_bits=n))
    mag = np.abs(np.fft.fft(seq.samples))
    nonzero = mag[1:]
    assert np.ptp(nonzero) <= 1e-9 * nonzero.max()
    # |X| = A sqrt(N + 1) for the mean-free +-A m-sequence
    assert nonzero.mean() == pytest.approx(2.0 * math.sqrt(2**n), rel=1e-9)
    assert mag[0] < 1e-9 * nonzero.max()


def test_prbs_excited_bins() -> None:
    bins = excited_bins(ExcitationSpec(kind="prbs", amplitude=1.0, prbs_bits=6))
    np.testing.assert_array_equal(bins, np.arange(1, 32))
    spec = ExcitationSpec(kind="prbs", amplitude=1.0, prbs_bits=6, prbs_divider=4)
    bins = excited_bins(spec)
    n = 63 * 4
    power = np.abs(np.fft.rfft(excitation_sequence(spec).samples)) ** 2
    nulls = np.setdiff1d(np.arange(1, n // 2 + 1), bins)
    np.testing.assert_array_equal(nulls, [63, 126])  # sinc nulls of the chip hold
    assert np.all(power[bins] > 1e-6 * power.max())
    assert np.all(power[nulls] < 1e-20 * power.max())
    assert np.all(bins < n / 2) and bins[0] == 1


# ---------------------------------------------------------------------------------------------------- chirp


@pytest.mark.parametrize(
    ("f0", "f1", "duration", "log"),
    [
        (10.0, 1000.0, 2.0, False),
        (10.0, 1000.0, 2.0, True),
        (1999.0, 0.1, 0.5, False),
        (1999.0, 0.1, 0.5, True),
        (0.1, 1999.0, 3.00013, True),
        (5.0, 400.0, 0.01, False),
    ],
)
def test_chirp_matches_scipy(f0: float, f1: float, duration: float, log: bool) -> None:
    amp = 3.0
    spec = ExcitationSpec(
        kind="chirp", amplitude=amp, chirp_f0_hz=f0, chirp_f1_hz=f1, chirp_duration_s=duration, chirp_log=log
    )
    seq = excitation_sequence(spec)
    length = round(duration / TS_V)
    assert len(seq.samples) == length
    assert seq.end == "stop" and seq.period_ticks is None
    t = np.arange(length) * TS_V
    method = "logarithmic" if log else "linear"
    want = amp * scipy.signal.chirp(t, f0=f0, t1=duration, f1=f1, method=method, phi=-90)
    np.testing.assert_allclose(seq.samples, want, rtol=0, atol=1e-9 * amp)
    assert seq.peak == np.max(np.abs(seq.samples)) <= amp


def test_chirp_definition_by_formula() -> None:
    spec = ExcitationSpec(
        kind="chirp", amplitude=1.0, chirp_f0_hz=20.0, chirp_f1_hz=200.0, chirp_duration_s=1.0
    )
    t = np.arange(4000) * TS_V
    phi = 2 * np.pi * (20.0 * t + 180.0 * t**2 / 2.0)
    np.testing.assert_allclose(excitation_sequence(spec).samples, np.sin(phi), atol=1e-9)
    log_spec = spec.with_changes(chirp_log=True)
    phi_log = 2 * np.pi * 20.0 / math.log(10.0) * (np.exp(t * math.log(10.0)) - 1.0)
    np.testing.assert_allclose(excitation_sequence(log_spec).samples, np.sin(phi_log), atol=1e-9)


def test_chirp_stops_after_the_end() -> None:
    seq = excitation_sequence(ExcitationSpec(kind="chirp", amplitude=1.0, chirp_duration_s=0.1))
    n = len(seq.samples)
    assert n == 400
    k = np.arange(2 * n)
    v = seq.value_at(k)
    np.testing.assert_array_equal(v[:n], seq.samples)
    assert np.all(v[n:] == 0.0)
    assert seq.value_at(n + 10**9) == 0.0
    assert seq.value_at(n - 1) == seq.samples[-1] != 0.0


def test_chirp_nyquist_for_custom_tick() -> None:
    spec = ExcitationSpec(kind="chirp", amplitude=1.0, chirp_f0_hz=10.0, chirp_f1_hz=600.0)
    with pytest.raises(ExcitationError, match="chirp_f1_hz"):
        excitation_sequence(spec, ts=1e-3)
    assert len(excitation_sequence(spec, ts=1e-4).samples) == 20000


# ------------------------------------------------------------------------------------------------ multisine


def schroeder(m_count: int) -> np.ndarray:
    i = np.arange(1, m_count + 1)
    return -np.pi * i * (i - 1) / m_count


def crest(x: np.ndarray) -> float:
    return float(np.max(np.abs(x)) / np.sqrt(np.mean(x**2)))


@pytest.mark.parametrize(
    ("lo", "hi", "period"),
    [(10.0, 1000.0, 1.0), (1.0, 50.0, 0.5), (100.0, 1999.0, 0.25), (0.1, 30.0, 10.0), (333.3, 333.9, 5.0)],
)
def test_multisine_band(lo: float, hi: float, period: float) -> None:
    amp = 1.25
    spec = ExcitationSpec(kind="multisine", amplitude=amp, ms_f_lo_hz=lo, ms_f_hi_hz=hi, ms_period_s=period)
    seq = excitation_sequence(spec)
    n = round(period / TS_V)
    assert seq.end == "repeat" and seq.period_ticks == n == len(seq.samples)
    bins = excited_bins(spec)
    freqs = bins / (n * TS_V)
    assert np.all(freqs >= lo - 1e-9) and np.all(freqs <= hi + 1e-9)
    # band edges: the next bins outside are outside the band
    assert (bins[0] - 1) / (n * TS_V) < lo and (bins[-1] + 1) / (n * TS_V) > hi
    np.testing.assert_array_equal(bins, np.arange(bins[0], bins[-1] + 1))
    # power only at the chosen bins
    spectrum = np.fft.rfft(seq.samples)
    mag = np.abs(spectrum)
    others = np.setdiff1d(np.arange(len(mag)), bins)
    assert np.all(mag[others] < 1e-9 * mag.max())
    np.testing.assert_allclose(mag[bins], mag[bins].mean(), rtol=1e-9)
    # Schroeder phases (the scaling is a positive real factor, so it leaves the phases alone)
    unit = spectrum[bins] / mag[bins]
    np.testing.assert_allclose(unit, np.exp(1j * schroeder(len(bins))), atol=1e-9)
    # exact peak
    assert np.max(np.abs(seq.samples)) == amp
    assert seq.peak == amp
    assert abs(seq.samples.mean()) < 1e-12


def test_multisine_matches_direct_sum() -> None:
    spec = ExcitationSpec(kind="multisine", amplitude=2.0, ms_f_lo_hz=40.0, ms_f_hi_hz=200.0, ms_period_s=0.1)
    n = 400
    m = np.arange(4, 21)  # 40 .. 200 Hz at 10 Hz resolution
    np.testing.assert_array_equal(excited_bins(spec), m)
    k = np.arange(n)[:, None]
    x = np.cos(2 * np.pi * m[None, :] * k / n + schroeder(len(m))[None, :]).sum(axis=1)
    x *= 2.0 / np.max(np.abs(x))
    np.testing.assert_allclose(excitation_sequence(spec).samples, x, rtol=0, atol=1e-12)


@pytest.mark.parametrize(("lo", "hi"), [(10.0, 1000.0), (1.0, 100.0), (50.0, 60.0)])
def test_multisine_crest_factor_beats_zero_phase(lo: float, hi: float) -> None:
    spec = ExcitationSpec(kind="multisine", amplitude=1.0, ms_f_lo_hz=lo, ms_f_hi_hz=hi, ms_period_s=1.0)
    seq = excitation_sequence(spec)
    bins = excited_bins(spec)
    n = len(seq.samples)
    spectrum = np.zeros(n // 2 + 1, dtype=complex)
    spectrum[bins] = 1.0
    zero_phase = np.fft.irfft(spectrum, n)
    assert crest(seq.samples) < crest(zero_phase)
    if len(bins) >= 10:
        assert crest(seq.samples) < 0.6 * crest(zero_phase)
        assert crest(seq.samples) < 2.0  # Schroeder: close to the sine's sqrt(2) for many bins


def test_multisine_list_mode_rounding_and_dedup() -> None:
    freqs = (35.6, 10.2, 9.9, 20.0, 20.4, 10.0)
    spec = ExcitationSpec(kind="multisine", amplitude=1.0, ms_period_s=1.0, ms_freqs=freqs)
    np.testing.assert_array_equal(excited_bins(spec), [10, 20, 36])
    spec2 = spec.with_changes(ms_period_s=0.5)  # 2 Hz resolution
    np.testing.assert_array_equal(excited_bins(spec2), [5, 10, 18])
    seq = excitation_sequence(spec2)
    assert len(seq.samples) == 2000
    mag = np.abs(np.fft.rfft(seq.samples))
    others = np.setdiff1d(np.arange(len(mag)), [5, 10, 18])
    assert np.all(mag[others] < 1e-9 * mag.max())
    np.testing.assert_allclose(mag[[5, 10, 18]], mag[5], rtol=1e-9)
    unit = np.fft.rfft(seq.samples)[[5, 10, 18]] / mag[[5, 10, 18]]
    np.testing.assert_allclose(unit, np.exp(1j * schroeder(3)), atol=1e-9)
    assert seq.peak == 1.0
    # the band fields are ignored in list mode
    other_band = spec2.with_changes(ms_f_lo_hz=500.0, ms_f_hi_hz=600.0)
    np.testing.assert_array_equal(excitation_sequence(other_band).samples, seq.samples)
    # a list is accepted and stored as a tuple
    assert ExcitationSpec(kind="multisine", ms_freqs=[10.0, 20.0]).ms_freqs == (10.0, 20.0)


def test_multisine_list_mode_errors() -> None:
    with pytest.raises(ExcitationError, match=r"ms_freqs.*\[0\.1, 1999\]"):
        validate_excitation(ExcitationSpec(kind="multisine", amplitude=1.0, ms_period_s=1.0, ms_freqs=(0.3,)))
    with pytest.raises(ExcitationError, match=r"ms_freqs.*Nyquist"):
        excitation_sequence(ExcitationSpec(kind="multisine", amplitude=1.0, ms_freqs=(600.0,)), ts=1e-3)
    with pytest.raises(ExcitationError, match=r"ms_freqs\[1\].*\[0\.1, 1999\]"):
        validate_excitation(ExcitationSpec(kind="multisine", ms_freqs=(10.0, 2500.0)))
    with pytest.raises(ExcitationError, match=r"ms_freqs\[0\].*\[0\.1, 1999\]"):
        validate_excitation(ExcitationSpec(kind="multisine", ms_freqs=(math.nan,)))
    with pytest.raises(ExcitationError, match=r"ms_freqs.*\[0, 64\]"):
        validate_excitation(ExcitationSpec(kind="multisine", ms_freqs=tuple(float(f) for f in range(1, 66))))
    assert len(excited_bins(ExcitationSpec(kind="multisine", ms_freqs=tuple(range(10, 74))))) == 64


def test_multisine_band_nyquist_for_custom_tick() -> None:
    spec = ExcitationSpec(kind="multisine", amplitude=1.0, ms_f_lo_hz=100.0, ms_f_hi_hz=1500.0)
    with pytest.raises(ExcitationError, match=r"ms_f_hi_hz.*Nyquist"):
        excitation_sequence(spec, ts=1e-3)
    with pytest.raises(ExcitationError, match="ms_period_s"):
        excitation_sequence(spec.with_changes(ms_period_s=0.01), ts=0.004)  # 2.5 -> 2 ticks < 4
    with pytest.raises(ExcitationError, match="'ts'"):
        excitation_sequence(spec, ts=0.0)


def test_multisine_period_is_rounded_to_ticks() -> None:
    spec = ExcitationSpec(
        kind="multisine", amplitude=1.0, ms_f_lo_hz=10.0, ms_f_hi_hz=100.0, ms_period_s=0.10011
    )
    seq = excitation_sequence(spec)
    assert seq.period_ticks == 400  # round(0.10011 * 4000) = 400
    np.testing.assert_array_equal(excited_bins(spec), np.arange(1, 11))


@settings(max_examples=40, deadline=None)
@given(
    lo=st.floats(0.1, 1500.0),
    width=st.floats(5.0, 400.0),
    period=st.floats(0.2, 2.0),
    amp=st.floats(1e-3, 1e4),
)
def test_multisine_peak_property(lo: float, width: float, period: float, amp: float) -> None:
    spec = ExcitationSpec(
        kind="multisine", amplitude=amp, ms_f_lo_hz=lo, ms_f_hi_hz=min(lo + width, 1999.0), ms_period_s=period
    )
    seq = excitation_sequence(spec)
    assert np.max(np.abs(seq.samples)) == amp == seq.peak
    bins = excited_bins(spec)
    assert len(bins) >= 1 and np.all(np.diff(bins) == 1)
    assert np.all(2 * bins < seq.period_ticks) and bins[0] >= 1


# ------------------------------------------------------------------------------- step, off, playback


def test_step() -> None:
    spec = ExcitationSpec(kind="step", amplitude=4.5, step_delay_s=0.01)
    seq = excitation_sequence(spec)
    assert seq.end == "hold" and seq.period_ticks is None
    assert len(seq.samples) == 41 and seq.peak == 4.5
    v = seq.value_at(np.arange(200))
    assert np.all(v[:40] == 0.0)
    assert np.all(v[40:] == 4.5)
    assert seq.value_at(10**9) == 4.5
    assert seq.value_at(39) == 0.0 and seq.value_at(40) == 4.5
    immediate = excitation_sequence(spec.with_changes(step_delay_s=0.0))
    np.testing.assert_array_equal(immediate.samples, [4.5])
    assert immediate.value_at(0) == 4.5
    rounded = excitation_sequence(spec.with_changes(step_delay_s=0.010_124))  # 40.496 ticks -> 40
    assert len(rounded.samples) == 41


def test_off() -> None:
    seq = excitation_sequence(ExcitationSpec())
    assert seq.samples.shape == (0,) and seq.end == "stop" and seq.peak == 0.0 and seq.period_ticks is None
    v = seq.value_at(np.arange(10))
    assert v.shape == (10,) and np.all(v == 0.0)
    assert excited_bins(ExcitationSpec()).size == 0
    assert excited_bins(ExcitationSpec(kind="chirp", amplitude=1.0)).size == 0
    assert excited_bins(ExcitationSpec(kind="step", amplitude=1.0)).size == 0


@pytest.mark.parametrize(
    "spec",
    [
        ExcitationSpec(kind="prbs", amplitude=1.0, prbs_bits=6, prbs_divider=3),
        ExcitationSpec(kind="multisine", amplitude=1.0, ms_period_s=0.05, ms_f_lo_hz=20.0, ms_f_hi_hz=400.0),
    ],
)
def test_repeat_wraps(spec: ExcitationSpec) -> None:
    seq = excitation_sequence(spec)
    p = seq.period_ticks
    assert p == len(seq.samples)
    k = np.arange(p)
    np.testing.assert_array_equal(seq.value_at(k), seq.samples)
    for wrap in (1, 2, 1000):
        np.testing.assert_array_equal(seq.value_at(k + wrap * p), seq.samples)
    grid = np.array([[0, p], [2 * p + 1, 5]])
    v = seq.value_at(grid)
    assert v.shape == (2, 2)
    assert v[0, 0] == v[0, 1] == seq.samples[0] and v[1, 0] == seq.samples[1] and v[1, 1] == seq.samples[5]
    assert np.ndim(seq.value_at(3)) == 0 and seq.value_at(3) == seq.samples[3]


def test_value_at_rejects_bad_indices() -> None:
    seq = excitation_sequence(ExcitationSpec(kind="prbs", amplitude=1.0, prbs_bits=6))
    with pytest.raises(ValueError, match=">= 0"):
        seq.value_at(-1)
    with pytest.raises(TypeError):
        seq.value_at(np.array([1.5]))
    with pytest.raises(ValueError):
        ExcitationSequence(np.zeros(3), "loop", 0.0, None)


# ------------------------------------------------------------------------------------------ reproducibility

SPECS = [
    ExcitationSpec(kind="prbs", amplitude=0.5, prbs_bits=11, prbs_divider=2),
    ExcitationSpec(kind="chirp", amplitude=0.5, chirp_log=True),
    ExcitationSpec(kind="multisine", amplitude=0.5, ms_f_lo_hz=5.0, ms_f_hi_hz=1500.0, ms_period_s=2.0),
    ExcitationSpec(kind="multisine", amplitude=0.5, ms_freqs=(12.0, 77.0, 345.0)),
    ExcitationSpec(kind="step", amplitude=0.5, step_delay_s=0.3),
]


@pytest.mark.parametrize("spec", SPECS)
def test_reproducible(spec: ExcitationSpec) -> None:
    a = excitation_sequence(spec)
    ex._prbs_bits_cached.cache_clear()
    twin = ExcitationSpec(**{f: getattr(spec, f) for f in spec.__dataclass_fields__})
    assert twin == spec and hash(twin) == hash(spec)
    b = excitation_sequence(twin)
    assert np.array_equal(a.samples, b.samples)
    assert (a.end, a.peak, a.period_ticks) == (b.end, b.peak, b.period_ticks)
    np.testing.assert_array_equal(excited_bins(spec), excited_bins(twin))
    assert not a.samples.flags.writeable
    with pytest.raises(ValueError):
        a.samples[0] = 1.0


@pytest.mark.parametrize(
    ("spec", "changes"),
    [
        (SPECS[0], {"amplitude": 0.6}),
        (SPECS[0], {"prbs_bits": 12}),
        (SPECS[0], {"prbs_divider": 3}),
        (SPECS[1], {"chirp_f1_hz": 999.0}),
        (SPECS[1], {"chirp_log": False}),
        (SPECS[1], {"chirp_duration_s": 2.5}),
        (SPECS[2], {"ms_f_hi_hz": 1400.0}),
        (SPECS[2], {"ms_period_s": 1.0}),
        (SPECS[3], {"ms_freqs": (12.0, 78.0, 345.0)}),
        (SPECS[4], {"step_delay_s": 0.2}),
    ],
)
def test_different_spec_gives_different_sequence(spec: ExcitationSpec, changes: dict) -> None:
    a = excitation_sequence(spec).samples
    b = excitation_sequence(spec.with_changes(**changes)).samples
    assert not np.array_equal(a, b)


# ----------------------------------------------------------------------------------------------- validation


def _out_of_range_cases() -> list[tuple[str, object]]:
    cases: list[tuple[str, object]] = []
    for name, (lo, hi, _unit) in FIELD_RANGES.items():
        if name in ("prbs_bits", "prbs_divider"):
            cases += [(name, int(lo) - 1), (name, int(hi) + 1)]
        else:
            below = lo - 1e-3 if lo > 0 else -1e-9
            cases += [(name, below), (name, hi * 1.001 + 1e-6), (name, math.nan), (name, math.inf)]
    return cases


@pytest.mark.parametrize("kind", ["off", "prbs", "chirp", "multisine", "step"])
@pytest.mark.parametrize(("name", "value"), _out_of_range_cases())
def test_out_of_range_field_names_field_and_range(kind: str, name: str, value: object) -> None:
    spec = ExcitationSpec(kind=kind, amplitude=1.0)
    with pytest.raises(ExcitationError) as info:
        spec.with_changes(**{name: value})
    msg = str(info.value)
    assert f"'{name}'" in msg
    assert fmt_range(name) in msg
    assert info.value.field == name
    with pytest.raises(ExcitationError):
        excitation_sequence(ExcitationSpec(**{"kind": kind, "amplitude": 1.0, name: value}))


def test_error_message_format() -> None:
    with pytest.raises(ExcitationError) as info:
        validate_excitation(ExcitationSpec(kind="prbs", prbs_bits=20))
    assert str(info.value) == "excitation field 'prbs_bits' = 20 is out of range [6, 16]"
    assert isinstance(info.value, ValueError)


def test_range_limits_are_inclusive() -> None:
    for name, (lo, hi, _unit) in FIELD_RANGES.items():
        for value in (lo, hi):
            validate_excitation(ExcitationSpec(**{name: value}))


@pytest.mark.parametrize(("name", "value"), [("prbs_bits", 10.5), ("prbs_divider", 2.5), ("prbs_bits", True)])
def test_integer_fields(name: str, value: object) -> None:
    with pytest.raises(ExcitationError, match=rf"'{name}'.*{re_range(name)}"):
        ExcitationSpec(kind="prbs", amplitude=1.0).with_changes(**{name: value})


def re_range(name: str) -> str:
    return fmt_range(name).replace("[", r"\[").replace("]", r"\]").replace(".", r"\.")


@pytest.mark.parametrize("log", [False, True])
def test_chirp_f0_equal_f1(log: bool) -> None:
    spec = ExcitationSpec(kind="chirp", amplitude=1.0, chirp_f0_hz=50.0, chirp_f1_hz=50.0, chirp_log=log)
    with pytest.raises(ExcitationError, match=rf"chirp_f1_hz.*chirp_f0_hz.*{re_range('chirp_f1_hz')}"):
        validate_excitation(spec)
    # cross-field rules only apply to the active kind
    validate_excitation(ExcitationSpec(kind="prbs", chirp_f0_hz=50.0, chirp_f1_hz=50.0))


def test_multisine_empty_band_and_order() -> None:
    empty = ExcitationSpec(kind="multisine", amplitude=1.0, ms_f_lo_hz=10.2, ms_f_hi_hz=10.8, ms_period_s=1.0)
    with pytest.raises(ExcitationError, match=rf"ms_f_lo_hz.*ms_f_hi_hz.*{re_range('ms_f_hi_hz')}"):
        validate_excitation(empty)
    assert list(excited_bins(empty.with_changes(ms_period_s=5.0))) == [51, 52, 53, 54]  # 0.2 Hz resolution
    reversed_band = ExcitationSpec(kind="multisine", amplitude=1.0, ms_f_lo_hz=500.0, ms_f_hi_hz=100.0)
    with pytest.raises(ExcitationError, match=rf"ms_f_lo_hz.*{re_range('ms_f_lo_hz')}"):
        validate_excitation(reversed_band)
    with pytest.raises(ExcitationError, match="ms_f_lo_hz"):
        validate_excitation(ExcitationSpec(kind="multisine", ms_f_lo_hz=5.0, ms_f_hi_hz=5.0))
    # cross-field rules only apply to the active kind
    validate_excitation(ExcitationSpec(kind="step", ms_f_lo_hz=500.0, ms_f_hi_hz=100.0))


@pytest.mark.parametrize("kind", ["sine", "", "PRBS", None, 3])
def test_wrong_kind(kind: object) -> None:
    with pytest.raises(ExcitationError) as info:
        validate_excitation(ExcitationSpec(kind=kind))  # type: ignore[arg-type]
    msg = str(info.value)
    assert "'kind'" in msg and "'multisine'" in msg and "'off'" in msg


def test_other_validation() -> None:
    with pytest.raises(ExcitationError, match="chirp_log"):
        validate_excitation(ExcitationSpec(chirp_log="yes"))  # type: ignore[arg-type]
    with pytest.raises(ExcitationError, match="amplitude"):
        validate_excitation(ExcitationSpec(amplitude="1"))  # type: ignore[arg-type]
    with pytest.raises(ExcitationError, match="unknown excitation field 'amp'"):
        ExcitationSpec().with_changes(amp=1.0)
    with pytest.raises(ExcitationError):
        validate_excitation("prbs")  # type: ignore[arg-type]
    with pytest.raises(ExcitationError, match=r"prbs_bits.*\[6, 16\]"):
        ex.prbs_bits(5)


def test_with_changes_returns_new_validated_spec() -> None:
    base = ExcitationSpec()
    new = base.with_changes(kind="prbs", amplitude=2.0, prbs_bits=8)
    assert (new.kind, new.amplitude, new.prbs_bits) == ("prbs", 2.0, 8)
    assert base == ExcitationSpec() and base is not new
    with pytest.raises(ExcitationError):
        new.with_changes(prbs_divider=0)
    assert new.prbs_divider == 1
    with pytest.raises(AttributeError):
        new.amplitude = 3.0  # type: ignore[misc]
