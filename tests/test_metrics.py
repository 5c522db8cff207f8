"""tuner_host.metrics against independent computations: the analytic second-order loop, scipy root
finding, and the one crossing function on its edge cases."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.optimize

from tuner_host.metrics import (
    CLEAR_LEVEL_DB,
    clear_bandwidth,
    crossover_hz,
    first_fall,
    loop_metrics,
    peak_db,
    step_metrics,
)

# The loop L = wn^2 / (s (s + 2 zeta wn)) closes to the standard second order T = wn^2 / (s^2 + 2 zeta
# wn s + wn^2), whose figures are known in closed form.
F_N, ZETA = 50.0, 0.3
W_N = 2 * math.pi * F_N


def _second_order_open_loop(f_hz: np.ndarray, delay_s: float = 0.0) -> np.ndarray:
    s = 2j * np.pi * f_hz
    return W_N**2 / (s * (s + 2 * ZETA * W_N)) * np.exp(-s * delay_s)


def _level_frequency_hz(level_db: float) -> float:
    """Where |T| of the second order falls to `level_db`: with x = w/wn, |T|^-2 = (1-x^2)^2 + (2 zeta x)^2,
    a quadratic in x^2 (its larger root is the falling side)."""
    m2 = 10 ** (level_db / 10)
    b = 4 * ZETA**2 - 2
    x2 = (-b + math.sqrt(b * b - 4 * (1 - 1 / m2))) / 2
    return F_N * math.sqrt(x2)


@pytest.fixture(scope="module")
def dense_grid() -> np.ndarray:
    return np.geomspace(1.0, 2000.0, 40000)


# ------------------------------------------------------------------------------------- first_fall
@pytest.mark.parametrize(
    ("y", "expected"),
    [
        ([3.0, 2.0, 1.5], None),  # stays above
        ([-1.0, -2.0, -3.0], None),  # always below: never falls *through*
        ([-1.0, 1.0, 2.0], None),  # rises only
        ([1.0, -1.0, -2.0], 0),  # falls at the first pair
        ([2.0, 1.0, 0.5, -0.5], 2),  # falls at the last pair
        ([1.0, 0.0, -1.0], 1),  # exact hit: 0 is not below 0, the fall is the next pair
        ([0.0, -1.0], 0),  # starting exactly at the level counts as at/above it
        ([1.0, -1.0, 1.0, -1.0], 0),  # the first of several
        ([1.0, np.nan, -1.0, 1.0, -1.0], 3),  # a NaN sample falls through nothing
        ([5.0], None),  # one sample: no pair
    ],
)
def test_first_fall_edge_cases(y, expected):
    assert first_fall(np.array(y), 0.0) == expected


def test_crossover_on_an_exact_bin_hit_is_that_bin():
    f = np.array([10.0, 20.0, 40.0, 80.0])
    L = np.array([4.0, 2.0, 1.0, 0.5])  # |L| = 1 exactly at 40 Hz, below it from 80 Hz on
    assert crossover_hz(f, L) == pytest.approx(40.0, rel=1e-12)


def test_crossover_between_bins_is_linear_in_db_over_log_f():
    # +20 dB at 10 Hz, -20 dB at 1 kHz: 0 dB half way in log f, at 100 Hz (505 Hz if linear in f)
    assert crossover_hz(np.array([10.0, 1000.0]), np.array([10.0, 0.1])) == pytest.approx(100.0, rel=1e-12)


def test_crossover_without_crossing_is_nan():
    f = np.geomspace(1, 100, 50)
    assert math.isnan(crossover_hz(f, np.full(f.size, 0.5 + 0j)))
    assert math.isnan(crossover_hz(f, np.full(f.size, 2.0 + 0j)))


def test_clear_bandwidth_interpolates_in_f_and_is_zero_without_a_fall():
    f = np.array([100.0, 200.0, 300.0])
    # |T| in dB: -1, -2 (above -2.5), -3 (below): the fall is between 200 and 300 Hz, half a dB into
    # the one-dB step -> 200 + 0.5 * 100
    t_db = np.array([-1.0, -2.0, -3.0])
    T = 10 ** (t_db / 20)
    L = T / (1 - T)
    assert clear_bandwidth(f, L) == pytest.approx(250.0, rel=1e-9)
    assert clear_bandwidth(f, np.full(3, 1e6 + 0j)) == 0.0


# ----------------------------------------------------------------------------------- loop metrics
def test_loop_metrics_of_the_second_order_loop_match_the_closed_form(dense_grid):
    f = dense_grid
    m = loop_metrics(f, _second_order_open_loop(f))
    assert m.bandwidth_hz == pytest.approx(_level_frequency_hz(-3.0), rel=1e-5)
    peak = 1 / (2 * ZETA * math.sqrt(1 - ZETA**2))  # resonance peak M_r of the second order
    assert m.peaking_db == pytest.approx(20 * math.log10(peak), abs=1e-4)
    # |L| = 1: w^2 = wn^2 (sqrt(1 + 4 zeta^4) - 2 zeta^2); phase margin atan(2 zeta / that ratio)
    ratio = math.sqrt(math.sqrt(1 + 4 * ZETA**4) - 2 * ZETA**2)
    assert m.crossover_hz == pytest.approx(F_N * ratio, rel=1e-5)
    assert m.phase_margin_deg == pytest.approx(math.degrees(math.atan(2 * ZETA / ratio)), abs=1e-3)
    assert m.gain_margin_db == math.inf  # the phase tends to -180 deg but never reaches it
    assert peak_db(_second_order_open_loop(f)) == pytest.approx(m.peaking_db, abs=0.0)


def test_clear_bandwidth_of_the_second_order_loop_matches_the_closed_form(dense_grid):
    L = _second_order_open_loop(dense_grid)
    assert clear_bandwidth(dense_grid, L) == pytest.approx(_level_frequency_hz(CLEAR_LEVEL_DB), rel=1e-5)


def test_gain_margin_of_the_delayed_loop_against_root_finding(dense_grid):
    delay = 1e-3
    f = dense_grid
    m = loop_metrics(f, _second_order_open_loop(f, delay))

    def phase_rad(w: float) -> float:  # -90 deg - atan(w / (2 zeta wn)) - w delay
        return -math.pi / 2 - math.atan(w / (2 * ZETA * W_N)) - w * delay

    w180 = scipy.optimize.brentq(lambda w: phase_rad(w) + math.pi, 1.0, 2 * math.pi * 2000)
    gain = W_N**2 / (w180 * math.hypot(w180, 2 * ZETA * W_N))
    assert m.gain_margin_db == pytest.approx(-20 * math.log10(gain), abs=1e-3)


def test_a_loop_that_never_reaches_0_db_has_no_crossover_or_phase_margin(dense_grid):
    m = loop_metrics(dense_grid, 1e-3 * _second_order_open_loop(dense_grid))
    assert math.isnan(m.crossover_hz) and math.isnan(m.phase_margin_deg)


# ----------------------------------------------------------------------------------- step metrics
def _second_order_step(t: np.ndarray) -> np.ndarray:
    wd = W_N * math.sqrt(1 - ZETA**2)
    phi = math.acos(ZETA)
    return 1 - np.exp(-ZETA * W_N * t) / math.sqrt(1 - ZETA**2) * np.sin(wd * t + phi)


def test_step_metrics_of_the_second_order_step_match_the_closed_form():
    dt = 1e-6
    t = np.arange(0.0, 0.5, dt)
    target = 5.0
    m = step_metrics(t, target * _second_order_step(t), target)
    assert m.overshoot_pct == pytest.approx(
        100 * math.exp(-math.pi * ZETA / math.sqrt(1 - ZETA**2)), abs=1e-6
    )

    def y_minus(level: float):
        return lambda x: float(_second_order_step(np.array([x]))[0]) - level

    t_peak = math.pi / (W_N * math.sqrt(1 - ZETA**2))  # y rises monotonically up to its first peak
    t10 = scipy.optimize.brentq(y_minus(0.1), 0.0, t_peak)
    t90 = scipy.optimize.brentq(y_minus(0.9), t10, t_peak)
    assert m.rise_time_s == pytest.approx(t90 - t10, abs=2 * dt)
    # |y - 1| peaks at t_k = k pi / wd with exactly exp(-zeta wn t_k): the last peak above the 2 % band,
    # then the root of |y - 1| = 0.02 after it is where the response settles
    wd = W_N * math.sqrt(1 - ZETA**2)
    k = max(k for k in range(1, 100) if math.exp(-ZETA * W_N * k * math.pi / wd) > 0.02)
    tk = k * math.pi / wd
    back_at_target = tk + (math.pi - math.acos(ZETA)) / wd  # |y - 1| falls monotonically to 0 here
    side = 1.0 if k % 2 else -1.0  # odd peaks overshoot, even ones undershoot
    settle = scipy.optimize.brentq(y_minus(1 + side * 0.02), tk, back_at_target)
    assert m.settling_time_s == pytest.approx(settle, abs=2 * dt)
    assert m.final_error == pytest.approx(0.0, abs=1e-9)


def test_step_metrics_of_a_record_that_never_settles():
    t = np.linspace(0.0, 0.1, 1001)
    y = 1 + 0.5 * np.cos(2 * np.pi * 50 * t)  # oscillates about the target to the end of the record
    assert math.isnan(step_metrics(t, y, 1.0).settling_time_s)
