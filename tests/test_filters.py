"""Tests of drive_emulator.contract.filters against drive-model.md ("Current setpoint filters") and scipy."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.signal
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from drive_emulator.contract.filters import (
    FIELD_RANGES,
    FIELDS_USED,
    FILTER_FIELDS,
    FILTER_TYPES,
    FilterError,
    FilterSpec,
    continuous_tf,
    discrete_coefficients,
    discrete_response,
    filter_signal,
    prewarp_rad_s,
    validate_filter,
)

TS = 1.0 / 4000.0
FS = 1.0 / TS
NYQUIST_HZ = 0.5 * FS
TWO_PI = 2.0 * math.pi

# Hand-picked parameter sets per type: the paper's lag (fZ 146, fP 74), range edges, light/heavy damping.
FIXED_SPECS: list[FilterSpec] = [
    FilterSpec(),
    FilterSpec("off", fZ=1800.0, fP=1.0),
    FilterSpec("lag1", fZ=146.0, fP=74.0),
    FilterSpec("lag1", fZ=1800.0, fP=1.0),
    FilterSpec("lag1", fZ=1.0, fP=1800.0),
    FilterSpec("lag1", fZ=1800.0, fP=1800.0),
    FilterSpec("lag2", fZ=146.0, fP=74.0, DZ=0.5, DP=0.5),
    FilterSpec("lag2", fZ=1800.0, fP=1.0, DZ=0.01, DP=5.0),
    FilterSpec("lag2", fZ=1.0, fP=1800.0, DZ=5.0, DP=0.01),
    FilterSpec("lag2", fZ=600.0, fP=300.0, DZ=0.1, DP=0.7),
    FilterSpec("notch", fN=500.0, Dz=0.0, Dp=0.5),
    FilterSpec("notch", fN=1000.0, Dz=0.05, Dp=0.3),  # fs/4: b1 = a1 = 0
    FilterSpec("notch", fN=1800.0, Dz=0.0, Dp=0.01),
    FilterSpec("notch", fN=1.0, Dz=5.0, Dp=0.01),
    FilterSpec("lowpass1", fP=800.0),
    FilterSpec("lowpass1", fP=1.0),
    FilterSpec("lowpass1", fP=1800.0),
    FilterSpec("lowpass2", fP=400.0, DP=0.7),
    FilterSpec("lowpass2", fP=1800.0, DP=0.01),
    FilterSpec("lowpass2", fP=1.0, DP=5.0),
]


def _field(name: str) -> st.SearchStrategy[float]:
    lo, hi, _ = FIELD_RANGES[name]
    return st.floats(min_value=lo, max_value=hi, allow_nan=False, allow_infinity=False)


def _log_freq(lo: float = 1.0, hi: float = 1800.0) -> st.SearchStrategy[float]:
    # Log-uniform, so low frequencies are sampled as often as high ones; plus the exact edges.
    return st.one_of(
        st.sampled_from([lo, hi]),
        st.floats(min_value=math.log(lo), max_value=math.log(hi)).map(
            lambda v: min(hi, max(lo, math.exp(v)))
        ),
    )


@st.composite
def any_spec(draw: st.DrawFn, types: tuple[str, ...] = FILTER_TYPES) -> FilterSpec:
    """A valid spec of one of ``types``, every field anywhere in its range."""
    values = {
        name: (draw(_log_freq()) if name.startswith("f") else draw(_field(name))) for name in FILTER_FIELDS
    }
    return FilterSpec(draw(st.sampled_from(types)), **values)


HYPO = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def hand_formula(spec: FilterSpec, s: np.ndarray) -> np.ndarray:
    """drive-model.md's prototypes, written out directly (independent of continuous_tf)."""
    wZ, wP, wN = TWO_PI * spec.fZ, TWO_PI * spec.fP, TWO_PI * spec.fN
    if spec.type == "off":
        return np.ones_like(s)
    if spec.type == "lag1":
        return (s + wZ) / (s + wP) * wP / wZ
    if spec.type == "lag2":
        return (s**2 + 2 * spec.DZ * wZ * s + wZ**2) / (s**2 + 2 * spec.DP * wP * s + wP**2) * wP**2 / wZ**2
    if spec.type == "notch":
        return (s**2 + 2 * spec.Dz * wN * s + wN**2) / (s**2 + 2 * spec.Dp * wN * s + wN**2)
    if spec.type == "lowpass1":
        return wP / (s + wP)
    if spec.type == "lowpass2":
        return wP**2 / (s**2 + 2 * spec.DP * wP * s + wP**2)
    raise AssertionError(spec.type)


def expected_prewarp(spec: FilterSpec) -> float:
    return {
        "lag1": TWO_PI * math.sqrt(spec.fZ * spec.fP),
        "lag2": TWO_PI * math.sqrt(spec.fZ * spec.fP),
        "notch": TWO_PI * spec.fN,
        "lowpass1": TWO_PI * spec.fP,
        "lowpass2": TWO_PI * spec.fP,
    }[spec.type]


def scipy_coefficients(spec: FilterSpec, ts: float = TS) -> np.ndarray:
    """The independent check: scipy's bilinear transform with fs = K/2, i.e. s = K (z-1)/(z+1)."""
    b, a = continuous_tf(spec)
    if spec.type == "off":
        return np.array([1.0, 0.0, 0.0, 0.0, 0.0])
    w0 = expected_prewarp(spec)
    K = w0 / math.tan(w0 * ts / 2)
    bz, az = scipy.signal.bilinear(b, a, fs=K / 2)
    bz = np.atleast_1d(bz) / az[0]
    az = np.atleast_1d(az) / az[0]
    bz = np.concatenate([bz, np.zeros(3 - len(bz))])
    az = np.concatenate([az, np.zeros(3 - len(az))])
    return np.array([bz[0], bz[1], bz[2], az[1], az[2]])


def db(h: np.ndarray) -> np.ndarray:
    return 20.0 * np.log10(np.abs(h))


def rounding_bound(spec: FilterSpec, f: np.ndarray | float, h: np.ndarray | complex) -> np.ndarray:
    """Absolute error bound of a response h evaluated from rounded [b0, b1, b2, a1, a2] at f (Hz).

    Well below Nyquist z^-1 -> 1 and B(z), A(z) become small differences of O(1) coefficients
    (e.g. |A| ~ 5e-8 for fP = 1 Hz, DP = 0.01 at 4 kHz), so double rounding alone costs
    eps (sum|b| + |h| sum|a|) / |A| (measured: at most 0.9 times that); allow 8 times it plus 1e-9 relative.
    """
    c = discrete_coefficients(spec, TS)
    zi = np.exp(-1j * TWO_PI * np.asarray(f, dtype=float) * TS)
    a_mag = np.abs(1.0 + zi * (c[3] + zi * c[4]))
    h_mag = np.abs(h)
    eps = np.finfo(float).eps
    return 1e-9 * h_mag + 8 * eps * (np.sum(np.abs(c[:3])) + h_mag * (1 + np.sum(np.abs(c[3:])))) / a_mag


# --------------------------------------------------------------------------- data tables


# The types' codes, the fields' order, ranges and units are checked against the published EDS
# (test_object_dictionary.py::test_eds_publishes_the_contract_tables).
def test_tables_match_contract() -> None:
    assert set(FIELD_RANGES) == set(FILTER_FIELDS)
    default = FilterSpec()
    assert default.type == "off"
    validate_filter(default)


@given(spec=any_spec(types=FILTER_TYPES[1:]), data=st.data())
@HYPO
def test_unused_fields_do_not_matter(spec: FilterSpec, data: st.DataObject) -> None:
    unused = [f for f in FILTER_FIELDS if f not in FIELDS_USED[spec.type]]
    changes = {name: data.draw(_log_freq() if name.startswith("f") else _field(name)) for name in unused}
    other = spec.with_changes(**changes)
    np.testing.assert_array_equal(discrete_coefficients(other, TS), discrete_coefficients(spec, TS))
    b1, a1 = continuous_tf(spec)
    b2, a2 = continuous_tf(other)
    np.testing.assert_array_equal(b1, b2)
    np.testing.assert_array_equal(a1, a2)


@pytest.mark.parametrize("filter_type", FILTER_TYPES)
def test_every_used_field_changes_the_filter(filter_type: str) -> None:
    # FIELDS_USED names each field the type's response reads (and "off" none): changing one changes it
    f_hz = np.geomspace(1.0, 1900.0, 400)
    base = FilterSpec(filter_type, fZ=146.0, fP=74.0, DZ=0.5, DP=0.4, fN=300.0, Dz=0.05, Dp=0.5)
    response = discrete_response(base, f_hz, TS)
    for name in FIELDS_USED[filter_type]:
        changed = discrete_response(base.with_changes(**{name: 1.3 * getattr(base, name)}), f_hz, TS)
        assert not np.allclose(changed, response), f"{filter_type}: {name} is listed as used, changes nothing"


# --------------------------------------------------------------------------- continuous prototype


def _check_prototype(spec: FilterSpec) -> None:
    b, a = continuous_tf(spec)
    assert b.ndim == a.ndim == 1
    assert a[0] == 1.0  # monic denominators, as written in drive-model.md
    order = {"off": 0, "lag1": 1, "lowpass1": 1}.get(spec.type, 2)
    assert len(a) == order + 1
    s = 1j * TWO_PI * np.array([0.3, 7.0, 74.0, 105.0, 333.0, 1000.0, 1799.0, 5000.0])
    np.testing.assert_allclose(np.polyval(b, s) / np.polyval(a, s), hand_formula(spec, s), rtol=1e-12)


@pytest.mark.parametrize("spec", FIXED_SPECS, ids=repr)
def test_continuous_tf_equals_hand_formula(spec: FilterSpec) -> None:
    _check_prototype(spec)


@given(spec=any_spec())
@HYPO
def test_continuous_tf_equals_hand_formula_hypothesis(spec: FilterSpec) -> None:
    _check_prototype(spec)


def test_continuous_tf_off_and_prewarp() -> None:
    b, a = continuous_tf(FilterSpec("off"))
    assert b.tolist() == [1.0] and a.tolist() == [1.0]
    assert math.isnan(prewarp_rad_s(FilterSpec("off")))
    assert prewarp_rad_s(FilterSpec("lag1", fZ=146.0, fP=74.0)) == pytest.approx(TWO_PI * math.sqrt(146 * 74))
    assert prewarp_rad_s(FilterSpec("lag2", fZ=400.0, fP=100.0)) == pytest.approx(TWO_PI * 200.0)
    assert prewarp_rad_s(FilterSpec("notch", fN=321.0)) == pytest.approx(TWO_PI * 321.0)
    assert prewarp_rad_s(FilterSpec("lowpass1", fP=55.0)) == pytest.approx(TWO_PI * 55.0)
    assert prewarp_rad_s(FilterSpec("lowpass2", fP=66.0)) == pytest.approx(TWO_PI * 66.0)


# --------------------------------------------------------------------------- discretisation vs scipy


def _check_against_scipy(spec: FilterSpec) -> None:
    ours = discrete_coefficients(spec, TS)
    assert ours.shape == (5,)
    ref = scipy_coefficients(spec)
    # rtol 1e-9; the small atol only matters for coefficients that are 0 up to rounding (fN = fs/4).
    np.testing.assert_allclose(ours, ref, rtol=1e-9, atol=1e-12)
    if spec.type in ("off", "lag1", "lowpass1"):
        assert ours[2] == 0.0 and ours[4] == 0.0
    f = np.concatenate([[0.0], np.geomspace(0.1, NYQUIST_HZ * 0.999, 400), [NYQUIST_HZ]])
    _, h_ref = scipy.signal.freqz(ours[:3], [1.0, ours[3], ours[4]], worN=f, fs=FS)
    _, h_scipy_design = scipy.signal.freqz(ref[:3], [1.0, ref[3], ref[4]], worN=f, fs=FS)
    h = discrete_response(spec, f, TS)
    scale = max(1.0, float(np.max(np.abs(h_ref))))
    np.testing.assert_allclose(h, h_ref, rtol=1e-9, atol=1e-12 * scale)
    np.testing.assert_allclose(h, h_scipy_design, rtol=1e-7, atol=1e-10 * scale)


@pytest.mark.parametrize("spec", FIXED_SPECS, ids=repr)
def test_coefficients_match_scipy_bilinear(spec: FilterSpec) -> None:
    _check_against_scipy(spec)


@given(spec=any_spec())
@HYPO
def test_coefficients_match_scipy_bilinear_hypothesis(spec: FilterSpec) -> None:
    _check_against_scipy(spec)


def test_off_is_identity() -> None:
    c = discrete_coefficients(FilterSpec("off"), TS)
    assert c.tolist() == [1.0, 0.0, 0.0, 0.0, 0.0]
    h = discrete_response(FilterSpec("off"), np.array([0.0, 10.0, 1999.0]), TS)
    np.testing.assert_array_equal(h, np.ones(3))
    x = np.random.default_rng(1).standard_normal(50)
    np.testing.assert_array_equal(filter_signal(c, x), x)


def test_discrete_response_shapes() -> None:
    spec = FilterSpec("lowpass2", fP=300.0, DP=0.6)
    assert discrete_response(spec, np.zeros((3, 4)), TS).shape == (3, 4)
    h0 = discrete_response(spec, 0.0, TS)
    assert np.ndim(h0) == 0 and h0 == pytest.approx(1.0)


# --------------------------------------------------------------------------- Tustin with prewarp


def _check_prewarp(spec: FilterSpec) -> None:
    w0 = expected_prewarp(spec)
    assert prewarp_rad_s(spec) == pytest.approx(w0, rel=1e-15)
    h_d = discrete_response(spec, w0 / TWO_PI, TS)
    h_c = hand_formula(spec, 1j * w0)
    # Exact match at the prewarp frequency, up to rounding of the coefficients.
    assert abs(h_d - h_c) <= rounding_bound(spec, w0 / TWO_PI, h_c)
    # The Tustin map in full: H(e^{jwT}) = F(j K tan(w T / 2)) at every frequency below Nyquist.
    K = w0 / math.tan(w0 * TS / 2)
    f = np.geomspace(0.1, NYQUIST_HZ * 0.99, 300)
    h_d = discrete_response(spec, f, TS)
    h_c = hand_formula(spec, 1j * K * np.tan(np.pi * f * TS))
    assert np.all(np.abs(h_d - h_c) <= rounding_bound(spec, f, h_c))


@pytest.mark.parametrize("spec", [s for s in FIXED_SPECS if s.type != "off"], ids=repr)
def test_discrete_equals_continuous_at_prewarp(spec: FilterSpec) -> None:
    _check_prewarp(spec)


@given(spec=any_spec(types=FILTER_TYPES[1:]))
@HYPO
def test_discrete_equals_continuous_at_prewarp_hypothesis(spec: FilterSpec) -> None:
    _check_prewarp(spec)


def _low_frequency_error_db(spec: FilterSpec) -> float:
    """Largest |dB| difference between discrete and prototype well below every corner of the filter."""
    used = [getattr(spec, name) for name in FIELDS_USED[spec.type] if name.startswith("f")]
    f_top = min([*used, prewarp_rad_s(spec) / TWO_PI]) / 10.0
    f = np.geomspace(f_top / 100.0, f_top, 50)
    return float(np.max(np.abs(db(discrete_response(spec, f, TS)) - db(hand_formula(spec, 1j * TWO_PI * f)))))


@st.composite
def moderate_spec(draw: st.DrawFn) -> FilterSpec:
    # Prewarping at w0 scales the low-frequency axis by (w0 T/2)/tan(w0 T/2): 0.8 % at 200 Hz but
    # 78 % at 1800 Hz, so "close well below w0" holds only for w0 well below Nyquist; the full
    # frequency warping is checked exactly above for every w0.
    spec = draw(any_spec(types=FILTER_TYPES[1:]))
    f_max = 200.0
    if spec.type in ("lag1", "lag2"):
        fz = draw(_log_freq(1.0, 1800.0))
        fp = draw(_log_freq(1.0, min(1800.0, f_max**2 / fz)))
        return spec.with_changes(fZ=fz, fP=fp)
    if spec.type == "notch":
        return spec.with_changes(fN=draw(_log_freq(1.0, f_max)))
    return spec.with_changes(fP=draw(_log_freq(1.0, f_max)))


@pytest.mark.parametrize(
    "spec", [s for s in FIXED_SPECS if s.type != "off" and prewarp_rad_s(s) < TWO_PI * 250]
)
def test_close_well_below_prewarp(spec: FilterSpec) -> None:
    assert _low_frequency_error_db(spec) < 0.1


@given(spec=moderate_spec())
@HYPO
def test_close_well_below_prewarp_hypothesis(spec: FilterSpec) -> None:
    assert prewarp_rad_s(spec) <= TWO_PI * 200.0 * (1 + 1e-12)
    assert _low_frequency_error_db(spec) < 0.1


# --------------------------------------------------------------------------- DC and Nyquist gains


def _check_dc_and_nyquist(spec: FilterSpec) -> None:
    h_dc = discrete_response(spec, 0.0, TS)
    assert h_dc == pytest.approx(1.0, rel=1e-8, abs=0)  # unity (0 dB) DC gain, phase 0
    c = discrete_coefficients(spec, TS)
    assert (c[0] + c[1] + c[2]) / (1 + c[3] + c[4]) == pytest.approx(1.0, rel=1e-8)
    # z = -1 is s = infinity under Tustin: the prototype's high-frequency gain.
    h_inf = {
        "off": 1.0,
        "lag1": spec.fP / spec.fZ,
        "lag2": (spec.fP / spec.fZ) ** 2,
        "notch": 1.0,
        "lowpass1": 0.0,
        "lowpass2": 0.0,
    }[spec.type]
    h_nyq = discrete_response(spec, NYQUIST_HZ, TS)
    assert abs(h_nyq - h_inf) <= 1e-8 * h_inf + 1e-12
    # Evaluated at exactly z = -1 from the coefficients, too (no rounding of exp(j pi)).
    assert (c[0] - c[1] + c[2]) / (1 - c[3] + c[4]) == pytest.approx(h_inf, rel=1e-8, abs=1e-12)


@pytest.mark.parametrize("spec", FIXED_SPECS, ids=repr)
def test_dc_gain_and_nyquist_gain(spec: FilterSpec) -> None:
    _check_dc_and_nyquist(spec)


@given(spec=any_spec())
@HYPO
def test_dc_gain_and_nyquist_gain_hypothesis(spec: FilterSpec) -> None:
    _check_dc_and_nyquist(spec)


# --------------------------------------------------------------------------- characteristic frequencies


def _fine_grid(f_center: float, span: float) -> np.ndarray:
    # 0.02 % log spacing: far finer than the 0.5 % tolerance
    lo, hi = f_center / span, min(f_center * span, NYQUIST_HZ * 0.999)
    n = int(math.log(hi / lo) / 2e-4) + 2
    return np.geomspace(lo, hi, n)


def _check_lag_peak(spec: FilterSpec) -> None:
    f0 = math.sqrt(spec.fZ * spec.fP)
    f = _fine_grid(f0, math.sqrt(spec.fZ / spec.fP) * 1.5)
    phase = np.unwrap(np.angle(discrete_response(spec, f, TS)))
    assert phase.max() < 1e-9  # a lag filter only lags
    f_peak = f[np.argmin(phase)]
    assert abs(f_peak / f0 - 1.0) < 0.005


@pytest.mark.parametrize(
    "spec",
    [
        FilterSpec("lag1", fZ=146.0, fP=74.0),
        FilterSpec("lag1", fZ=1800.0, fP=1.0),
        FilterSpec("lag1", fZ=1800.0, fP=1000.0),
        FilterSpec("lag2", fZ=146.0, fP=74.0, DZ=0.5, DP=0.5),
        FilterSpec("lag2", fZ=1800.0, fP=1.0, DZ=0.01, DP=0.01),
        FilterSpec("lag2", fZ=1800.0, fP=900.0, DZ=1.0, DP=1.0),
    ],
    ids=repr,
)
def test_lag_phase_peak_at_geometric_mean(spec: FilterSpec) -> None:
    _check_lag_peak(spec)


def test_paper_lag_filter_peak_at_105_hz() -> None:
    # drive-model.md: fP = 74 Hz, fZ = 146 Hz, largest phase lag "at 105 Hz"; the paper rounds,
    # sqrt(146 * 74) = 103.9 Hz.
    spec = FilterSpec("lag1", fZ=146.0, fP=74.0)
    f = _fine_grid(105.0, 3.0)
    f_peak = f[np.argmin(np.angle(discrete_response(spec, f, TS)))]
    assert f_peak == pytest.approx(math.sqrt(146.0 * 74.0), rel=0.005)
    assert f_peak == pytest.approx(105.0, rel=0.015)


@st.composite
def lag_spec(draw: st.DrawFn) -> FilterSpec:
    fz = draw(_log_freq(1.5, 1800.0))
    fp = draw(_log_freq(1.0, fz / 1.5))  # a real lag, fP < fZ, with a phase dip deep enough to locate
    if draw(st.booleans()):
        return FilterSpec("lag1", fZ=fz, fP=fp)
    # DZ == DP; above D ~ sqrt(2) each quadratic splits into two real corners a factor ~4 D^2 apart and
    # for fZ/fP small the lag then has two separate peaks, so the contract's claim is for D <= 1.
    d = draw(st.floats(min_value=0.01, max_value=1.0))
    return FilterSpec("lag2", fZ=fz, fP=fp, DZ=d, DP=d)


@given(spec=lag_spec())
@HYPO
def test_lag_phase_peak_at_geometric_mean_hypothesis(spec: FilterSpec) -> None:
    _check_lag_peak(spec)


def _check_notch(spec: FilterSpec) -> None:
    f = _fine_grid(spec.fN, 3.0)
    gain = np.abs(discrete_response(spec, f, TS))
    assert f[np.argmin(gain)] == pytest.approx(spec.fN, rel=0.005)
    h_n = discrete_response(spec, spec.fN, TS)
    expected = spec.Dz / spec.Dp
    assert abs(abs(h_n) - expected) <= rounding_bound(spec, spec.fN, expected)
    assert gain.min() >= abs(h_n) - rounding_bound(spec, spec.fN, expected)


@pytest.mark.parametrize(
    "spec",
    [
        FilterSpec("notch", fN=500.0, Dz=0.0, Dp=0.5),
        FilterSpec("notch", fN=1800.0, Dz=0.02, Dp=0.2),
        FilterSpec("notch", fN=3.0, Dz=0.1, Dp=5.0),
        FilterSpec("notch", fN=1000.0, Dz=0.3, Dp=0.31),
    ],
    ids=repr,
)
def test_notch_minimum_at_fn(spec: FilterSpec) -> None:
    _check_notch(spec)


@given(fn=_log_freq(), dp=_field("Dp"), ratio=st.floats(min_value=0.0, max_value=0.8))
@HYPO
def test_notch_minimum_at_fn_hypothesis(fn: float, dp: float, ratio: float) -> None:
    _check_notch(FilterSpec("notch", fN=fn, Dz=dp * ratio, Dp=dp))  # Dz < Dp: a dip, not a peak


def test_notch_with_dz_above_dp_peaks_at_fn() -> None:
    spec = FilterSpec("notch", fN=300.0, Dz=1.0, Dp=0.25)
    assert abs(discrete_response(spec, 300.0, TS)) == pytest.approx(4.0, rel=1e-9)


@given(fp=_log_freq())
@HYPO
def test_lowpass1_corner(fp: float) -> None:
    spec = FilterSpec("lowpass1", fP=fp)
    h = discrete_response(spec, fp, TS)
    assert db(h) == pytest.approx(-3.0103, abs=1e-4)
    assert math.degrees(np.angle(h)) == pytest.approx(-45.0, abs=1e-7)
    assert abs(h - (1 - 1j) / 2) <= rounding_bound(spec, fp, 1 / math.sqrt(2))


@given(fp=_log_freq(), dp=_field("DP"))
@HYPO
def test_lowpass2_corner(fp: float, dp: float) -> None:
    spec = FilterSpec("lowpass2", fP=fp, DP=dp)
    h = discrete_response(spec, fp, TS)
    expected = -1j / (2.0 * dp)  # -90 deg, gain 1/(2 DP)
    tol = rounding_bound(spec, fp, expected)
    assert abs(h - expected) <= tol
    assert math.degrees(np.angle(h)) == pytest.approx(-90.0, abs=math.degrees(2 * tol / abs(expected)))
    assert tol < 1e-6 * abs(expected)  # the bound itself is tight enough to mean something


# --------------------------------------------------------------------------- filter_signal


@pytest.mark.parametrize("spec", FIXED_SPECS, ids=repr)
def test_filter_signal_matches_lfilter(spec: FilterSpec) -> None:
    c = discrete_coefficients(spec, TS)
    x = np.random.default_rng(42).standard_normal(3000)
    y = filter_signal(c, x)
    y_ref = scipy.signal.lfilter(c[:3], [1.0, c[3], c[4]], x)
    assert y.shape == x.shape
    np.testing.assert_allclose(y, y_ref, rtol=1e-9, atol=1e-9 * float(np.max(np.abs(y_ref))))


@given(spec=any_spec(), seed=st.integers(0, 2**32 - 1))
@settings(max_examples=40, deadline=None)
def test_filter_signal_matches_lfilter_hypothesis(spec: FilterSpec, seed: int) -> None:
    c = discrete_coefficients(spec, TS)
    x = np.random.default_rng(seed).uniform(-10.0, 10.0, 500)
    y_ref = scipy.signal.lfilter(c[:3], [1.0, c[3], c[4]], x)
    np.testing.assert_allclose(
        filter_signal(c, x), y_ref, rtol=1e-9, atol=1e-9 * float(np.max(np.abs(y_ref)))
    )


def test_filter_signal_recursion_by_hand() -> None:
    c = np.array([0.5, 0.25, 0.125, -0.5, 0.25])
    y = filter_signal(c, np.array([1.0, 0.0, 0.0, 2.0]))
    # y0 = 0.5; y1 = 0.25 + 0.5*0.5 = 0.5; y2 = 0.125 + 0.5*0.5 - 0.25*0.5 = 0.25;
    # y3 = 2*0.5 + (0.5*0.25 - 0.25*0.5) = 1.0
    np.testing.assert_allclose(y, [0.5, 0.5, 0.25, 1.0], rtol=0, atol=1e-15)


def test_filter_signal_step_settles_to_dc_gain() -> None:
    c = discrete_coefficients(FilterSpec("lag2", fZ=146.0, fP=74.0), TS)
    y = filter_signal(c, np.ones(4000))
    assert y[0] == pytest.approx(c[0])
    assert y[-1] == pytest.approx(1.0, abs=1e-9)


def test_filter_signal_rejects_bad_shapes() -> None:
    with pytest.raises(FilterError):
        filter_signal(np.ones(4), np.ones(3))
    with pytest.raises(FilterError):
        filter_signal(np.array([1.0, 0, 0, 0, 0]), np.ones((2, 2)))


# --------------------------------------------------------------------------- validation


def _bad_values(name: str) -> list[float]:
    lo, hi, _ = FIELD_RANGES[name]
    return [lo - max(1e-3, abs(lo) * 0.01), hi * 1.01, math.nan, math.inf, -math.inf]


def _range_text(name: str) -> str:
    lo, hi, unit = FIELD_RANGES[name]
    return f"[{lo:g}, {hi:g}]" + ("" if unit == "1" else f" {unit}")


@pytest.mark.parametrize("name", FILTER_FIELDS)
@pytest.mark.parametrize("type_", ["off", "lag2", "notch"])
def test_out_of_range_field_raises_with_field_and_range(name: str, type_: str) -> None:
    for bad in _bad_values(name):
        spec = FilterSpec(type_, **{name: bad})
        for call in (
            lambda s=spec: validate_filter(s),
            lambda s=spec: discrete_coefficients(s, TS),
            lambda s=spec: continuous_tf(s),
            lambda s=spec, b=bad: FilterSpec(type_).with_changes(**{name: b}),
        ):
            with pytest.raises(FilterError) as err:
                call()
            msg = str(err.value)
            assert f"'{name}'" in msg
            assert _range_text(name) in msg


def test_error_message_example() -> None:
    with pytest.raises(FilterError) as err:
        validate_filter(FilterSpec("lag1", fZ=2500.0))
    assert str(err.value) == "filter field 'fZ' = 2500.0 Hz is out of range [1, 1800] Hz"
    assert isinstance(err.value, ValueError)


@pytest.mark.parametrize("name", FILTER_FIELDS)
def test_range_edges_are_valid(name: str) -> None:
    lo, hi, _ = FIELD_RANGES[name]
    for value in (lo, hi):
        for type_ in FILTER_TYPES:
            spec = FilterSpec(type_).with_changes(**{name: value})
            validate_filter(spec)
            assert np.all(np.isfinite(discrete_coefficients(spec, TS)))


@pytest.mark.parametrize("bad", ["lag3", "", "LAG1", None, 1])
def test_unknown_type_raises(bad: object) -> None:
    with pytest.raises(FilterError) as err:
        validate_filter(FilterSpec(bad))  # type: ignore[arg-type]
    assert "'type'" in str(err.value)
    assert all(t in str(err.value) for t in FILTER_TYPES)
    with pytest.raises(FilterError):
        FilterSpec("lag1").with_changes(type=bad)


@pytest.mark.parametrize("bad", ["100", None, True, [1.0]])
def test_non_numeric_field_raises(bad: object) -> None:
    with pytest.raises(FilterError) as err:
        validate_filter(FilterSpec("lag1", fP=bad))  # type: ignore[arg-type]
    assert "'fP'" in str(err.value) and "[1, 1800] Hz" in str(err.value)


def test_with_changes_unknown_field() -> None:
    spec = FilterSpec("lag1", fZ=146.0, fP=74.0)
    with pytest.raises(FilterError) as err:
        spec.with_changes(fz=100.0)
    msg = str(err.value)
    assert "'fz'" in msg
    assert all(name in msg for name in FILTER_FIELDS)


def test_with_changes_leaves_original_unchanged() -> None:
    spec = FilterSpec("lag1", fZ=146.0, fP=74.0)
    before = FilterSpec("lag1", fZ=146.0, fP=74.0)
    new = spec.with_changes(type="lag2", fZ=300, DZ=0.7)
    assert spec == before
    assert new == FilterSpec("lag2", fZ=300.0, fP=74.0, DZ=0.7)
    assert isinstance(new.fZ, float)
    with pytest.raises(FilterError):
        spec.with_changes(fP=0.5)
    assert spec == before
    with pytest.raises(AttributeError):
        spec.fZ = 1.0  # type: ignore[misc]


def test_nyquist_check() -> None:
    ok = FilterSpec("lowpass1", fP=1800.0)
    discrete_coefficients(ok, TS)
    with pytest.raises(FilterError, match="Nyquist"):
        discrete_coefficients(ok, 1.0 / 3000.0)  # fP above the 1500 Hz Nyquist frequency
    with pytest.raises(FilterError, match="Nyquist"):
        discrete_coefficients(ok, 1.0 / 3600.0)  # exactly at Nyquist: w0 ts/2 = pi/2
    with pytest.raises(FilterError, match="Nyquist"):
        discrete_coefficients(FilterSpec("lag1", fZ=1800.0, fP=1800.0), 1.0 / 3000.0)
    # lag1 prewarps at sqrt(fZ fP) = 1200 Hz, below 1500 Hz, though fZ is above it
    discrete_coefficients(FilterSpec("lag1", fZ=1800.0, fP=800.0), 1.0 / 3000.0)
    # off has nothing to discretise
    assert discrete_coefficients(FilterSpec("off"), 1.0 / 100.0)[0] == 1.0
    for bad_ts in (0.0, -TS, math.nan, math.inf):
        with pytest.raises(FilterError):
            discrete_coefficients(ok, bad_ts)
