"""Frequency responses of the velocity loop from a periodic excitation (Krah 2004, step 1).

The drive streams the velocity error e and the velocity estimate v per velocity tick (Ts_v = 1/4000 s);
the host regenerates the excitation x the drive injected at the velocity command, so x is known exactly
and serves as the *instrument* of the estimator: velocity noise enters both e and v (e = r - v) and
biases a naive V/E, but it is uncorrelated with x.

Units: velocities and the excitation in rad/s, frequencies in Hz, ticks are velocity ticks.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from drive_emulator.contract.excitation import ExcitationSpec, excitation_sequence
from drive_emulator.contract.timing import TS_V

__all__ = ["MIN_COHERENCE", "LoopMeasurement", "estimate_loop", "naive_open_loop", "regenerate_excitation"]

MIN_COHERENCE = 0.5
"""Bins below this coherence are not relied on (designs, fits, peaking readings, robustness)."""


@dataclass(frozen=True)
class LoopMeasurement:
    """Open and closed loop measured at the excited bins.

    Attributes
    ----------
    freq_hz : numpy.ndarray
        Excited bin frequencies m / (N Ts_v), Hz, ascending as given.
    L : numpy.ndarray
        Open loop V/E (velocity error to velocity estimate), complex, dimensionless.
    T : numpy.ndarray
        Closed loop V/X (excitation at the velocity command to velocity estimate), complex.
    coherence : numpy.ndarray
        0..1, between the excitation and v at each bin over the periods used.
    periods_used : int
        Whole periods averaged.
    samples_filled : int
        Samples lost on the bus and filled with the mean of their phase over the other periods.
    L_variance : numpy.ndarray or None
        Variance E|L - L_true|^2 of the averaged L per bin, from the period-to-period scatter (the
        delta method on the ratio of sums, pooled over neighbouring bins, see :func:`estimate_loop`);
        None where not measured.
    """

    freq_hz: np.ndarray
    L: np.ndarray
    T: np.ndarray
    coherence: np.ndarray
    periods_used: int
    samples_filled: int
    L_variance: np.ndarray | None = None


def regenerate_excitation(spec: ExcitationSpec, tick: np.ndarray, start_tick: int) -> np.ndarray:
    """The excitation the drive injected at each of `tick` (absolute velocity ticks).

    Parameters
    ----------
    spec : ExcitationSpec
        The drive's excitation settings (read back from it).
    tick : numpy.ndarray
        Absolute velocity-tick indices of the received samples, >= `start_tick`.
    start_tick : int
        Tick at which the excitation started (its sample 0).

    Returns
    -------
    numpy.ndarray
        Excitation values, rad/s (velocity injection) or A (current injection), shape of `tick`.
    """
    return excitation_sequence(spec).value_at(np.asarray(tick, dtype=np.int64) - int(start_tick))


def _period_spectra(
    tick: np.ndarray,
    signals: tuple[np.ndarray, ...],
    period_ticks: int,
    bins: np.ndarray,
    start_tick: int,
    skip_periods: int,
) -> tuple[list[np.ndarray], int, int]:
    """DFTs at `bins` of each whole period of each signal: ([shape (P, n_bins)] per signal, P, filled).

    A sample lost on the bus is filled with the mean of the same phase in the other periods: the
    signals are periodic in steady state, so that is their best estimate, and the period average the
    estimator forms is the one of the received samples. Dropping every period with a hole instead
    would discard nearly everything at a few per cent of random loss.
    """
    n = int(period_ticks)
    if n < 2:
        raise ValueError(f"period_ticks must be >= 2 (got {period_ticks})")
    bins = np.asarray(bins, dtype=np.int64)
    if bins.size == 0 or bins.min() < 0 or bins.max() > n // 2:
        raise ValueError(f"bins must lie in 0 .. {n // 2} for a period of {n} ticks")
    tick = np.asarray(tick, dtype=np.int64)
    rel = tick - int(start_tick)
    keep = rel >= skip_periods * n  # before the excitation, or in the transient
    # Duplicated ticks (a re-sent frame) would count twice: keep the first of each.
    rel_kept, first = np.unique(rel[keep], return_index=True)
    values = [np.asarray(s, dtype=float)[keep][first] for s in signals]
    if rel_kept.size == 0:
        raise ValueError(
            f"no samples after the {skip_periods} skipped period(s) of {n} ticks from tick {start_tick}"
        )
    # whole periods up to the last received tick (a period cut short by the end of the record is not used)
    periods = (int(rel_kept[-1]) + 1) // n - skip_periods
    if periods < 1:
        return [np.zeros((0, bins.size), dtype=complex) for _ in values], 0, 0
    inside = rel_kept < (skip_periods + periods) * n
    row = rel_kept[inside] // n - skip_periods
    col = rel_kept[inside] % n
    filled = periods * n - int(inside.sum())
    spectra = []
    for x in values:
        grid = np.full((periods, n), np.nan)
        grid[row, col] = x[inside]
        if filled:
            with np.errstate(invalid="ignore"):
                phase_mean = np.nanmean(grid, axis=0)
            empty = np.isnan(phase_mean)
            if empty.all():
                raise ValueError("no sample of the period was received")
            if empty.any():  # a phase lost in every period: interpolate along the period (circularly)
                idx = np.arange(n)
                phase_mean[empty] = np.interp(idx[empty], idx[~empty], phase_mean[~empty], period=n)
            grid = np.where(np.isnan(grid), phase_mean[None, :], grid)
        # rfft then pick: one O(N log N) pass per period beats a direct DFT at ~N/2 bins.
        spectra.append(np.fft.rfft(grid, axis=1)[:, bins])
    return spectra, periods, filled


_POOLED_BINS = 9  # the scatter of a bin and its 4 neighbours either side


def _neighbour_mean(x: np.ndarray, width: int) -> np.ndarray:
    """Mean of `x` over a window of `width` bins centred on each (fewer at the ends)."""
    kernel = np.ones(width)
    return np.convolve(x, kernel, "same") / np.convolve(np.ones(x.size), kernel, "same")


def estimate_loop(
    tick: np.ndarray,
    e: np.ndarray,
    v: np.ndarray,
    excitation: np.ndarray,
    period_ticks: int,
    bins: np.ndarray,
    start_tick: int,
    skip_periods: int = 1,
) -> LoopMeasurement:
    """Open loop L = V/E and closed loop T = V/X from streamed samples, with x as the instrument.

    The record is cut into whole periods aligned to `start_tick` (period p covers ticks
    ``start_tick + p N .. start_tick + p N + N - 1``); the first `skip_periods` are skipped (transient);
    a sample lost on the bus is filled with the mean of its phase over the other periods.
    Per period p and bin m::

        L = sum_p conj(X_p) V_p / sum_p conj(X_p) E_p
        T = sum_p conj(X_p) V_p / sum_p |X_p|^2
        coherence = |sum_p conj(X_p) V_p|^2 / (sum_p |X_p|^2 sum_p |V_p|^2)

    Noise on the velocity estimate is uncorrelated with x, so it averages out of both sums; a naive
    sum conj(E) V / sum |E|^2 picks up -|S N|^2 in the numerator (the noise enters e with the opposite
    sign) and is biased towards -1 where |L| is small.

    The variance of L comes from how the periods scatter about it: with a_p = conj(X_p) V_p and
    b_p = conj(X_p) E_p, L = mean(a) / mean(b), and to first order (the delta method)
    ``var L = sum_p |a_p - L b_p|^2 / (P (P - 1) |mean b|^2)``; for noise n on the velocity estimate
    a_p - L b_p = conj(X_p) N_p, so this is the noise's scatter seen through the excitation.

    Parameters
    ----------
    tick : numpy.ndarray
        Absolute velocity-tick index of each sample (int), ascending, possibly with gaps (lost frames).
    e, v : numpy.ndarray
        Velocity error and velocity estimate at those ticks, rad/s.
    excitation : numpy.ndarray
        Excitation value at those ticks (regenerated by the host, see :func:`regenerate_excitation`),
        rad/s at the velocity command.
    period_ticks : int
        Excitation period N, ticks.
    bins : numpy.ndarray
        Excited DFT bins m within one period (0 < m <= N/2), e.g. from ``excited_bins``.
    start_tick : int
        Absolute tick at which the excitation started.
    skip_periods : int
        Leading periods discarded as transient.

    Returns
    -------
    LoopMeasurement

    Raises
    ------
    ValueError
        If fewer than 2 usable periods remain, or the arguments are inconsistent.
    """
    tick = np.asarray(tick)
    for name, arr in (("e", e), ("v", v), ("excitation", excitation)):
        if np.shape(arr) != tick.shape:
            raise ValueError(f"{name} has shape {np.shape(arr)}, tick has {tick.shape}")
    (X, E, V), used, filled = _period_spectra(
        tick, (excitation, e, v), period_ticks, bins, start_tick, skip_periods
    )
    if used < 2:
        raise ValueError(
            f"only {used} whole period(s) of {period_ticks} ticks after skipping {skip_periods}; "
            "need at least 2"
        )
    s_xv = np.sum(np.conj(X) * V, axis=0)
    s_xe = np.sum(np.conj(X) * E, axis=0)
    s_xx = np.sum(np.abs(X) ** 2, axis=0)
    s_vv = np.sum(np.abs(V) ** 2, axis=0)
    with np.errstate(divide="ignore", invalid="ignore"):
        coherence = np.where(s_xx * s_vv > 0, np.abs(s_xv) ** 2 / (s_xx * s_vv), 0.0)
    freq = np.asarray(bins, dtype=float) / (int(period_ticks) * TS_V)
    L = s_xv / s_xe
    scatter = np.sum(np.abs(np.conj(X) * V - L * (np.conj(X) * E)) ** 2, axis=0)
    with np.errstate(divide="ignore", invalid="ignore"):
        L_variance = scatter * used / ((used - 1) * np.abs(s_xe) ** 2)
        # From a few periods one bin's variance is itself uncertain (2 (P - 1) degrees of freedom), and
        # a bin that looks quiet by chance would dominate a weighted fit. The noise on the velocity
        # estimate seen through the excitation, var L / |1 + L|^2, is smooth in frequency even where
        # L is not: it is pooled over the neighbouring bins.
        loop = np.abs(1 + L) ** 2
        L_variance = loop * _neighbour_mean(L_variance / loop, _POOLED_BINS)
    return LoopMeasurement(
        freq_hz=freq,
        L=L,
        T=s_xv / s_xx,
        coherence=np.clip(coherence, 0.0, 1.0),
        periods_used=used,
        samples_filled=filled,
        L_variance=L_variance,
    )


def naive_open_loop(
    tick: np.ndarray,
    e: np.ndarray,
    v: np.ndarray,
    period_ticks: int,
    bins: np.ndarray,
    start_tick: int,
    skip_periods: int = 1,
) -> np.ndarray:
    """The biased cross-spectral estimate sum conj(E_p) V_p / sum |E_p|^2 (for comparison only).

    Same period handling as :func:`estimate_loop`; returns the complex open loop at `bins`.
    """
    (E, V), used, _ = _period_spectra(np.asarray(tick), (e, v), period_ticks, bins, start_tick, skip_periods)
    if used < 2:
        raise ValueError(f"only {used} usable whole period(s); need at least 2")
    return np.sum(np.conj(E) * V, axis=0) / np.sum(np.abs(E) ** 2, axis=0)
