"""The Nyquist count of tuner_host.stability against the roots of the closed-loop polynomial."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.signal
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from drive_emulator.contract.timing import TS_V
from tuner_host.stability import nyquist

F_GRID = np.geomspace(0.05, 0.999 / (2 * TS_V), 6000)


def discrete_loop(J: float, ratio: float, f_ar: float, d_z: float, kp: float, tn: float, delay: int):
    """Numerator and denominator (in z) of L = C(z) z^-delay G_zoh(z) for a two-mass velocity plant
    (ratio = J_L/J_M; 0 = rigid) with the drive's discrete PI C = Kp (1 + Ts/Tn / (1 - z^-1))."""
    s = np.poly1d([1.0, 0.0])
    if ratio == 0:
        num, den = np.poly1d([1.0 / J]), s
    else:  # 1/((J_M + J_L) s) (s^2/wZ^2 + 2 DZ s/wZ + 1) / (s^2/wP^2 + 2 DP s/wP + 1), eqs. 1-9
        wz = 2 * math.pi * f_ar
        wp = wz * math.sqrt(1 + ratio)
        d_p = d_z * math.sqrt(1 + ratio)
        num = np.poly1d([1 / wz**2, 2 * d_z / wz, 1.0]) * (1.0 / (J * (1 + ratio)))
        den = s * np.poly1d([1 / wp**2, 2 * d_p / wp, 1.0])
    numd, dend, _ = scipy.signal.cont2discrete((num.coeffs, den.coeffs), TS_V, method="zoh")
    gz_num, gz_den = np.poly1d(np.atleast_1d(np.squeeze(numd))), np.poly1d(dend)
    z = np.poly1d([1.0, 0.0])
    if tn > 0:  # C = Kp ((1 + ki) z - 1) / (z - 1)
        ki = TS_V / tn
        c_num, c_den = np.poly1d([kp * (1 + ki), -kp]), np.poly1d([1.0, -1.0])
    else:
        c_num, c_den = np.poly1d([kp]), np.poly1d([1.0])
    return c_num * gz_num, c_den * gz_den * z**delay


def unstable_roots(num: np.poly1d, den: np.poly1d) -> int:
    roots = (den + num).roots
    return int(np.count_nonzero(np.abs(roots) > 1 + 1e-9))


def response(num: np.poly1d, den: np.poly1d, f_hz: np.ndarray) -> np.ndarray:
    z = np.exp(2j * math.pi * f_hz * TS_V)
    return num(z) / den(z)


@settings(max_examples=150, deadline=None)
@given(
    ratio=st.sampled_from([0.0, 0.5, 2.9, 9.0]),
    f_ar=st.floats(30.0, 600.0),
    d_z=st.floats(0.005, 0.2),
    crossover_hz=st.floats(5.0, 800.0),
    tn_s=st.sampled_from([0.0, 0.002, 0.01, 0.05]),
    delay=st.sampled_from([1, 2]),
)
def test_nyquist_count_equals_closed_loop_roots(
    ratio: float, f_ar: float, d_z: float, crossover_hz: float, tn_s: float, delay: int
) -> None:
    J = 1.5e-4
    kp = 2 * math.pi * crossover_hz * J  # motor-only crossover; resonances and delays do the rest
    num, den = discrete_loop(J, ratio, f_ar, d_z, kp, tn_s, delay)
    # wide enough apart for a 6000-bin grid to follow arg(1 + L)
    assume(ratio == 0 or d_z * f_ar > 0.5)
    result = nyquist(F_GRID, response(num, den, F_GRID), 2 if tn_s > 0 else 1)
    assume(result.certified)
    assert result.unstable_poles == unstable_roots(num, den)


@pytest.mark.parametrize(("crossover_hz", "expected_unstable"), [(50.0, 0), (300.0, 0), (450.0, 2)])
def test_rigid_loop_becomes_unstable_with_gain(crossover_hz: float, expected_unstable: int) -> None:
    # two ticks of delay: past about 400 Hz crossover a complex pair leaves the unit circle
    J = 1.5e-4
    num, den = discrete_loop(J, 0.0, 0.0, 0.0, 2 * math.pi * crossover_hz * J, 0.01, 2)
    result = nyquist(F_GRID, response(num, den, F_GRID), 2)
    assert result.certified
    assert result.unstable_poles == unstable_roots(num, den) == expected_unstable
    assert result.stable == (expected_unstable == 0)


def test_conditionally_stable_loop_that_margins_misjudge() -> None:
    # A loop whose phase dips below -180 deg where |L| > 1 (a lag2 far too deep) and comes back: the
    # count must follow the roots whichever way it goes.
    J = 1.5e-4
    num, den = discrete_loop(J, 0.0, 0.0, 0.0, 2 * math.pi * 100 * J, 0.0, 1)
    wz, wp = 2 * math.pi * 40, 2 * math.pi * 8  # a deep lag2 (fZ 40 Hz, fP 8 Hz, D 0.05) in the loop
    lag = scipy.signal.cont2discrete(
        ([1 / wz**2, 2 * 0.05 / wz, 1], [1 / wp**2, 2 * 0.05 / wp, 1]), TS_V, method="bilinear"
    )
    lag_num, lag_den = np.poly1d(np.squeeze(lag[0])), np.poly1d(lag[1])
    num2, den2 = num * lag_num, den * lag_den
    result = nyquist(F_GRID, response(num2, den2, F_GRID), 1)
    assert result.certified
    assert result.unstable_poles == unstable_roots(num2, den2)


def test_not_certified_when_the_grid_is_too_short() -> None:
    J = 1.5e-4
    num, den = discrete_loop(J, 0.0, 0.0, 0.0, 2 * math.pi * 100 * J, 0.0, 1)
    f = np.geomspace(0.05, 50.0, 500)  # stops where |L| is still large
    result = nyquist(f, response(num, den, f), 1)
    assert not result.certified and not result.stable
    assert "highest bin" in result.reason


def test_bad_arguments() -> None:
    with pytest.raises(ValueError, match="integrators"):
        nyquist(F_GRID, np.ones(F_GRID.size, complex), 3)
    with pytest.raises(ValueError, match="same length"):
        nyquist(F_GRID, np.ones(3, complex), 1)


def test_loop_metrics_phase_starts_below_zero() -> None:
    # A type-2 loop whose lowest bin lies just past -180 deg (angle() gives +179 deg there) must
    # still read its true margins, not a phase margin shifted by a turn.
    from tuner_host.metrics import loop_metrics

    J = 1.5e-4
    num, den = discrete_loop(J, 0.0, 0.0, 0.0, 2 * math.pi * 100 * J, 0.002, 1)
    f = np.geomspace(1.0, 1990.0, 3000)
    L = response(num, den, f) / (1 + 1j * f / 20.0)  # a first-order lag at 20 Hz on top
    assert np.degrees(np.angle(L[0])) > 0  # the lowest bin wraps
    metrics = loop_metrics(f, L)
    phase = np.degrees(np.unwrap(np.angle(L)))
    phase -= 360.0  # the true phase, starting near -182 deg
    at_crossover = np.interp(metrics.crossover_hz, f, phase)
    assert metrics.phase_margin_deg == pytest.approx(180 + at_crossover, abs=0.5)
    assert -90 < metrics.phase_margin_deg < 90
