"""The Nyquist count of tuner_host.stability against the roots of the closed-loop polynomial."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.signal
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from drive_emulator.contract.timing import TS_V
from tuner_host.stability import count_unstable_poles, nyquist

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


def _unwrap_count(L: np.ndarray, k: int) -> int:
    """Z of one loop by np.unwrap of arg(1 + L) over the bins (the half-turn rule), the branch at the
    lowest bin chosen as nyquist() documents: an independent reading of count_unstable_poles."""
    asymptote = -k * math.pi / 2
    phi = np.angle(L[0])
    phi += 2 * math.pi * np.round((asymptote - phi) / (2 * math.pi))
    arg = np.unwrap(np.angle(1 + L))
    start = phi + (math.pi - np.mod(math.pi - (arg[0] - phi), 2 * math.pi))
    change = start + arg[-1] - arg[0] - asymptote
    return int(np.round(-(2 * change - k * math.pi) / (2 * math.pi)))


def test_batch_count_equals_the_closed_loop_roots_and_an_unwrapped_phase_on_random_loops() -> None:
    # Random two-mass loops with random gains, integrals and delays (stable and unstable alike), all
    # counted in one batch call as the evaluator does; each against the roots of 1 + L and against
    # np.unwrap of arg(1 + L) on the same grid.
    rng = np.random.default_rng(7)
    loops, ks, roots = [], [], []
    while len(loops) < 300:
        ratio = float(rng.choice([0.0, 0.5, 2.9, 9.0]))
        f_ar, d_z = float(rng.uniform(30, 600)), float(rng.uniform(0.02, 0.2))
        if ratio and d_z * f_ar <= 0.5:
            continue  # too sharp for the grid to follow arg(1 + L)
        tn = float(rng.choice([0.0, 0.002, 0.01, 0.05]))
        J = 1.5e-4
        kp = 2 * math.pi * float(np.exp(rng.uniform(np.log(5), np.log(1500)))) * J
        num, den = discrete_loop(J, ratio, f_ar, d_z, kp, tn, int(rng.integers(1, 3)))
        L = response(num, den, F_GRID)
        if not abs(L[-1]) < 0.5:
            continue
        loops.append(L)
        ks.append(2 if tn > 0 else 1)
        roots.append(unstable_roots(num, den))
    L = np.array(loops)
    count = count_unstable_poles(L, np.array(ks))
    certified = count.fault == 0
    assert certified.mean() > 0.9 and 0 < np.count_nonzero(count.unstable_poles > 0) < len(loops)
    unwrapped = [_unwrap_count(row, k) for row, k in zip(L, ks, strict=True)]
    assert np.array_equal(count.unstable_poles[certified], np.array(unwrapped)[certified])
    assert np.array_equal(count.unstable_poles[certified], np.array(roots)[certified])


def test_batch_count_follows_the_unwrap_rule_on_coarse_random_paths() -> None:
    # Random paths of L on short grids, from |L| ~ 10^2..10^4 at the integrators' phase down to
    # |L| < 0.5, with phase steps of up to about half a turn: 1 + L crosses the negative real axis
    # many times, either way. On (loops, plants, bins) arrays the count equals np.unwrap's.
    rng = np.random.default_rng(11)
    c, v, n = 40, 5, 60
    k = rng.integers(1, 3, (c, v))
    log_r = np.linspace(rng.uniform(2, 4, (c, v)), rng.uniform(-6, -1, (c, v)), n, axis=-1)
    log_r += rng.normal(0, 0.3, (c, v, n))
    log_r[..., -1] = -1.0
    steps = rng.normal(-0.2, rng.uniform(0.1, 1.0, (c, v, 1)), (c, v, n))
    turn = -k[..., None] * math.pi / 2 + rng.uniform(-1.2, 1.2, (c, v, 1)) + np.cumsum(steps, axis=-1)
    L = 10.0**log_r * np.exp(1j * turn)
    count = count_unstable_poles(L, k)
    unwrapped = np.array([[_unwrap_count(L[i, j], int(k[i, j])) for j in range(v)] for i in range(c)])
    certified = count.fault == 0
    assert np.count_nonzero(certified) > 150
    assert len(set(unwrapped[certified])) > 3  # many windings, both ways
    assert np.array_equal(count.unstable_poles[certified], unwrapped[certified])
