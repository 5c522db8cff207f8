"""Velocity PI design on the measured plant (Krah 2004, step 3: the peaking oval in the Nichols chart).

Everything here works on data: G measured at the excited bins (filtered current setpoint to velocity
estimate, (rad/s)/A), not on a model. The loop is L = C F G with the drive's discrete PI C and filter
chain F, and T = L / (1 + L).

Units: Kp in A/(rad/s), Tn in s, frequencies in Hz, peaking in dB.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from drive_emulator.contract.filters import FilterSpec
from drive_emulator.contract.model import filter_chain_response, pi_response
from drive_emulator.contract.timing import TS_V

from .frf import MIN_COHERENCE
from .metrics import LoopMetrics, loop_metrics, peak_db

__all__ = ["PIDesign", "design_pi", "predict", "rescaled"]

_TOL_DB = 1e-4  # bisection target accuracy on the peaking, dB (well inside the 1e-3 dB promise)


@dataclass(frozen=True)
class PIDesign:
    """A velocity PI design and its predicted loop.

    Attributes
    ----------
    Kp : float
        Proportional gain, A/(rad/s).
    Tn : float
        Integral time, s (0: integral off).
    filters : tuple of FilterSpec
        The current setpoint filters the design assumes.
    L : numpy.ndarray
        Predicted open loop C F G at the measured bins, complex.
    predicted : LoopMetrics
        ``loop_metrics`` of L on the full grid; ``peaking_db`` is the max |T| over the reliable bins
        (coherence >= min_coherence), the quantity the design constrains.
    kp_only : float
        Kp of step 1 (integral off, touching the lower side of the oval), A/(rad/s).
    """

    Kp: float
    Tn: float
    filters: tuple[FilterSpec, ...]
    L: np.ndarray
    predicted: LoopMetrics
    kp_only: float


def predict(
    f_hz: np.ndarray, G: np.ndarray, Kp: float, Tn: float, filters: Sequence[FilterSpec] = ()
) -> tuple[np.ndarray, LoopMetrics]:
    """Open loop L = C F G and its metrics.

    Parameters
    ----------
    f_hz : numpy.ndarray
        Ascending bin frequencies, Hz (fine enough to follow the phase).
    G : numpy.ndarray
        Plant, (rad/s)/A, at `f_hz`.
    Kp, Tn : float
        PI gain, A/(rad/s), and integral time, s (0 = off).
    filters : sequence of FilterSpec
        Current setpoint filters.

    Returns
    -------
    L : numpy.ndarray
        Complex open loop.
    metrics : LoopMetrics
        Bandwidth (-3 dB), peaking, margins, crossover.
    """
    f_hz = np.asarray(f_hz, dtype=float)
    L = pi_response(Kp, Tn, f_hz) * filter_chain_response(tuple(filters), f_hz) * np.asarray(G)
    return L, loop_metrics(f_hz, L)


def rescaled(
    design: PIDesign, f_hz: np.ndarray, G: np.ndarray, kp_factor: float, tn_factor: float = 1.0
) -> PIDesign:
    """`design` with Kp times `kp_factor` and Tn times `tn_factor` (Tn = 0 stays off), filters kept,
    predicted again on `G` (a back-off, a stiffness step)."""
    kp = design.Kp * kp_factor
    tn = design.Tn * tn_factor if design.Tn > 0 else 0.0
    L, metrics = predict(f_hz, G, kp, tn, design.filters)
    return PIDesign(kp, tn, design.filters, L, metrics, design.kp_only)


def _first_exceedance(
    fn, lo: float, hi: float, ratio: float, limit: float, rel_tol: float = 1e-7
) -> tuple[float, float] | None:
    """Scan x = lo, lo ratio, ... up to hi for the first x with fn(x) > limit; bisect (in log x) to it.

    Returns (x_ok, x_bad) bracketing the crossing to `rel_tol`, or None if fn stays <= limit up to
    hi. A scan (not doubling) so that a narrow band of Kp where the loop first touches is not jumped
    over.
    """
    x_ok, x = lo, lo
    while True:
        x = min(x * ratio, hi)
        if fn(x) > limit:
            break
        x_ok = x
        if x >= hi:
            return None
    x_bad = x
    while x_bad / x_ok > 1 + rel_tol:
        mid = math.sqrt(x_ok * x_bad)
        if fn(mid) > limit:
            x_bad = mid
        else:
            x_ok = mid
    return x_ok, x_bad


def design_pi(
    f_hz: np.ndarray,
    G: np.ndarray,
    filters: Sequence[FilterSpec] = (),
    peaking_db: float = 1.0,
    coherence: np.ndarray | None = None,
    min_coherence: float = MIN_COHERENCE,
    tn_min_s: float = 2.5e-4,
    tn_max_s: float = 10.0,
) -> PIDesign:
    """Kp and Tn for the largest loop gain with max |T| <= `peaking_db`, on the measured G.

    1. Integral off: raise Kp until max |T| reaches Mp (the Nichols curve touches the *lower* side of
       the peaking oval, where |L| < 1). Kp is scanned upward from a small stable value in steps of
       2 % and then bisected: the closed loop changes continuously with Kp, and as long as the curve
       stays outside the oval (which contains -1) it cannot cross -1, so the loop stays stable all the
       way (a doubling search could jump over the first touch into an unstable region).
    2. Lower Tn (raise the integral Ts_v/Tn from 0) until the max of |T| over the bins where |L| > 1
       reaches Mp (the curve touches the *upper* side), bounded by `tn_min_s`.
    3. The integral's lag near crossover lifts the lower side too: while the overall max |T| exceeds Mp,
       lower Kp (2 % steps, then bisection on Kp) and redo step 2. The result never has a predicted
       max |T| above Mp (+1e-3 dB) or a negative gain or phase margin.

    Bins with coherence below `min_coherence` are left out of the constraint (unreliable data) but
    kept in L, so ``loop_metrics`` still follows the phase along the whole grid (PRBS bins, ~2 Hz
    apart up to 2 kHz). The bandwidth reported is the -3 dB one of ``loop_metrics``; the design does
    not optimise it directly (so the grazing jump of drive-model.md's pitfalls cannot steer it).

    Parameters
    ----------
    f_hz : numpy.ndarray
        Ascending bin frequencies, Hz.
    G : numpy.ndarray
        Measured plant, (rad/s)/A.
    filters : sequence of FilterSpec
        Current setpoint filters to design with.
    peaking_db : float
        Mp, the peaking limit max |T|, dB (> 0).
    coherence : numpy.ndarray, optional
        Per-bin coherence of the measurement, 0..1.
    min_coherence : float
        Reliability threshold for the constraint.
    tn_min_s, tn_max_s : float
        Range of Tn, s (the drive's). If even Tn = `tn_max_s` lifts the upper side above Mp, the
        integral stays off (Tn = 0).

    Returns
    -------
    PIDesign

    Raises
    ------
    ValueError
        If no reliable bin remains, max |T| never reaches the limit (G unbounded), or no Kp down to
        1/1000 of step 1's meets the limit with the integral on.
    """
    f_hz = np.asarray(f_hz, dtype=float)
    G = np.asarray(G, dtype=complex)
    filters = tuple(filters)
    if not peaking_db > 0:
        raise ValueError(f"peaking_db must be > 0 dB (got {peaking_db:g})")
    ok = np.isfinite(G) & (G != 0)
    if coherence is not None:
        ok &= np.asarray(coherence, dtype=float) >= min_coherence
    if not np.any(ok):
        raise ValueError(f"no bin with coherence >= {min_coherence} to design on")
    mp = float(peaking_db)
    # Precompute the pieces of L = Kp (1 + ki I) F G; ki = Ts_v / Tn.
    FG = filter_chain_response(filters, f_hz) * G
    z = np.exp(1j * 2 * np.pi * f_hz * TS_V)
    integ = 1.0 / (1.0 - 1.0 / z)
    fg_ok, integ_ok = FG[ok], integ[ok]

    def loop(kp: float, ki: float, on_ok: bool = True) -> np.ndarray:
        return kp * (1.0 + ki * (integ_ok if on_ok else integ)) * (fg_ok if on_ok else FG)

    # Step 1: P only, upward from a gain where |L| << 1 above the lowest bins.
    kp0 = 1e-3 / float(np.max(np.abs(fg_ok[fg_ok.size // 8 :]) if fg_ok.size > 8 else np.abs(fg_ok)))
    bracket = _first_exceedance(lambda kp: peak_db(loop(kp, 0.0)), kp0, kp0 * 1e8, 1.02, mp - _TOL_DB)
    if bracket is None:
        raise ValueError("max |T| never reaches the peaking limit: the measured G looks unbounded")
    kp1 = bracket[0]

    ki_max, ki_min = TS_V / tn_min_s, TS_V / tn_max_s

    def upper_peak(kp: float, ki: float) -> float:
        L = loop(kp, ki)
        return peak_db(L, np.abs(L) > 1.0)

    def step2(kp: float) -> float:
        """Largest ki (smallest Tn) with the upper-side peak <= Mp."""
        if upper_peak(kp, ki_max) <= mp - _TOL_DB:
            return ki_max
        if upper_peak(kp, ki_min) > mp - _TOL_DB:
            return 0.0
        # ki to 1e-4: its lower end is kept, so the coarser bracket only errs on the safe side
        br = _first_exceedance(lambda ki: upper_peak(kp, ki), ki_min, ki_max, 1.1, mp - _TOL_DB, 1e-4)
        return ki_max if br is None else br[0]

    def overall(kp: float) -> tuple[float, float]:
        ki = step2(kp)
        return peak_db(loop(kp, ki)), ki

    def acceptable(kp: float) -> bool:
        peak, ki = overall(kp)
        if peak > mp + 0.5 * _TOL_DB:
            return False
        m = loop_metrics(f_hz, loop(kp, ki, on_ok=False))
        return bool(m.gain_margin_db > 0 and not m.phase_margin_deg <= 0)

    # Step 3: lower Kp until the overall peak holds with the integral on; then bisect back up.
    kp_bad, kp = kp1, kp1
    if not acceptable(kp):
        while True:
            kp *= 0.98
            if acceptable(kp):
                break
            kp_bad = kp
            if kp < kp1 * 1e-3:
                raise ValueError("no Kp meets the peaking limit with the integral on")
        lo = kp
        while kp_bad / lo > 1 + 1e-5:
            mid = math.sqrt(lo * kp_bad)
            if acceptable(mid):
                lo = mid
            else:
                kp_bad = mid
        kp = lo
    ki = step2(kp)
    tn = TS_V / ki if ki > 0 else 0.0
    L, metrics = predict(f_hz, G, kp, tn, filters)
    metrics = dataclasses.replace(metrics, peaking_db=peak_db(L, ok))
    return PIDesign(Kp=kp, Tn=tn, filters=filters, L=L, predicted=metrics, kp_only=kp1)
