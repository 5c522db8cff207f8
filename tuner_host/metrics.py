"""The figures of a velocity loop read from its sampled responses (drive-model.md, "Loop definitions").

Open loop L = V/E, closed loop T = L/(1+L), both sampled on an ascending frequency grid (Hz). Every
"where does the curve fall through a level" reading goes through one function, :func:`first_falls`
(row-wise, so that the batch evaluator reads many loops with the same rule); the readings differ only
in how they place the frequency between the two bins around it. The step figures are read from a
sampled step response.

Units: frequencies in Hz, gains in dB, phases in degrees, times in s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from drive_emulator.contract.model import closed_loop_response

__all__ = [
    "CLEAR_LEVEL_DB",
    "LoopMetrics",
    "StepMetrics",
    "clear_bandwidth",
    "clear_bandwidth_bin",
    "closed_loop_db",
    "crossover_hz",
    "fall_hz",
    "first_fall",
    "first_falls",
    "loop_gain_db",
    "loop_metrics",
    "peak_db",
    "peaking_oval",
    "step_metrics",
]

CLEAR_LEVEL_DB = -2.5
"""The level of the clear bandwidth: |T| at -2.5 dB, clear of the grazing jumps of the -3 dB point."""


def first_falls(y: np.ndarray, level: float) -> np.ndarray:
    """Per row of `y` (..., n): index i of the first sample pair where it falls through `level`
    (y[i] >= level > y[i+1]), -1 where it never does; a NaN sample falls through nothing."""
    y = np.asarray(y, dtype=float)
    if y.shape[-1] < 2:
        return np.full(y.shape[:-1], -1)
    falls = (y[..., :-1] >= level) & (y[..., 1:] < level)
    return np.where(falls.any(axis=-1), falls.argmax(axis=-1), -1)


def first_fall(y: np.ndarray, level: float) -> int | None:
    """Index i of the first sample pair (i, i+1) where `y` falls through `level` (y[i] >= level > y[i+1]).

    None if it never does on the samples; a NaN sample falls through nothing.
    """
    i = int(first_falls(y, level))
    return None if i < 0 else i


def fall_hz(f_hz: np.ndarray, y: np.ndarray, level: float) -> np.ndarray:
    """Per row of `y` (..., n) sampled at `f_hz` (n,): the frequency where it first falls through
    `level` (:func:`first_falls`), placed between the two bins linear in y over log f; NaN where it
    never falls. Shape ``y.shape[:-1]``."""
    f_hz = np.asarray(f_hz, dtype=float)
    y = np.asarray(y, dtype=float)
    if y.shape[-1] < 2:
        return np.full(y.shape[:-1], np.nan)
    i = first_falls(y, level)
    falls = i >= 0
    i = np.where(falls, i, 0)[..., None]
    y0 = np.take_along_axis(y, i, axis=-1)[..., 0]
    y1 = np.take_along_axis(y, i + 1, axis=-1)[..., 0]
    log_f = np.log(f_hz)
    i = i[..., 0]
    with np.errstate(divide="ignore", invalid="ignore"):  # the rows that never fall are dropped
        t = np.where(falls, (level - y0) / (y1 - y0), 0.0)
    return np.where(falls, np.exp(log_f[i] + t * (log_f[i + 1] - log_f[i])), np.nan)


def loop_gain_db(L: np.ndarray) -> np.ndarray:
    """|L| in dB; NaN where |L| is 0 or not finite (such a bin is no crossing)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        l_db = 20 * np.log10(np.abs(L))
    return np.where(np.isfinite(l_db), l_db, np.nan)


def closed_loop_db(L: np.ndarray) -> np.ndarray:
    """|T| = |L / (1 + L)| in dB."""
    return 20 * np.log10(np.abs(closed_loop_response(np.asarray(L))))


def peak_db(L: np.ndarray, mask: np.ndarray | None = None) -> float:
    """The peaking max |L / (1 + L)| in dB over `mask` (all bins if None); -inf if the mask is empty."""
    L = np.asarray(L) if mask is None else np.asarray(L)[mask]
    if L.size == 0:
        return -math.inf
    return float(20 * np.log10(np.max(np.abs(closed_loop_response(L)))))


def crossover_hz(f_hz: np.ndarray, L: np.ndarray) -> float:
    """The lowest frequency where |L| falls through 1 (0 dB), Hz; NaN if it never does on the grid."""
    return float(fall_hz(f_hz, loop_gain_db(L), 0.0))


def clear_bandwidth_bin(f_hz: np.ndarray, L: np.ndarray) -> float:
    """The first bin where |T| is below the clear level (-2.5 dB, clear of the -3 dB grazing pitfall),
    Hz; NaN if it never falls. Read on the bins, not interpolated like ``clear_bandwidth``:
    the paper's procedure compares candidates by it (a > 5 % wider bin)."""
    i = first_fall(closed_loop_db(L), CLEAR_LEVEL_DB)
    return float(f_hz[i + 1]) if i is not None else float("nan")


def clear_bandwidth(f_hz: np.ndarray, L: np.ndarray, level_db: float = CLEAR_LEVEL_DB) -> float:
    """The lowest frequency where |T| falls below `level_db`, Hz, linear in dB over f; 0 if never.

    The optimiser's figure of merit: linear in f (not log f) and 0 rather than NaN, so that chains
    compare with ``max`` and a loop that never falls ranks last.
    """
    f_hz = np.asarray(f_hz, dtype=float)
    t_db = closed_loop_db(L)
    i = first_fall(t_db, level_db)
    if i is None:
        return 0.0
    share = (t_db[i] - level_db) / (t_db[i] - t_db[i + 1])
    return float(f_hz[i] + share * (f_hz[i + 1] - f_hz[i]))


@dataclass(frozen=True)
class LoopMetrics:
    """Key figures of a velocity loop (drive-model.md, "Loop definitions"). NaN/inf where not defined.

    Attributes
    ----------
    bandwidth_hz : float
        Lowest frequency where |T| falls below -3 dB.
    peaking_db : float
        max |T|, dB.
    gain_margin_db : float
        -|L| in dB where the phase of L first crosses -180 deg (inf if it never does on the grid).
    phase_margin_deg : float
        180 deg + phase of L where |L| first falls through 1.
    crossover_hz : float
        That frequency.
    """

    bandwidth_hz: float
    peaking_db: float
    gain_margin_db: float
    phase_margin_deg: float
    crossover_hz: float

    def as_dict(self) -> dict[str, float]:
        return {name: float(getattr(self, name)) for name in self.__dataclass_fields__}


def loop_metrics(f_hz: np.ndarray, open_loop: np.ndarray) -> LoopMetrics:
    """Bandwidth, peaking, margins and crossover from L sampled on an ascending grid `f_hz` (Hz).

    The grid must be fine enough to follow the phase (it is unwrapped along the grid).
    """
    f_hz = np.asarray(f_hz, dtype=float)
    t_db = closed_loop_db(open_loop)
    l_db = loop_gain_db(open_loop)
    phase = np.degrees(np.unwrap(np.angle(open_loop)))
    # A loop with integrators and lags starts between -360 and 0 deg; angle() may have put a lowest
    # bin just past -180 deg at +179 deg, which would shift every reading by a turn.
    phase -= 360.0 * np.ceil(phase[0] / 360.0)
    bandwidth = float(fall_hz(f_hz, t_db, -3.0))
    i = first_fall(l_db, 0.0)
    if i is None:
        crossover, phase_margin = float("nan"), float("nan")
    else:
        crossover = float(fall_hz(f_hz, l_db, 0.0))
        phase_margin = 180.0 + float(np.interp(np.log(crossover), np.log(f_hz[i : i + 2]), phase[i : i + 2]))
    i = first_fall(phase, -180.0)
    if i is None:
        gain_margin = float("inf")
    else:
        f180 = float(fall_hz(f_hz, phase, -180.0))
        gain_margin = -float(np.interp(np.log(f180), np.log(f_hz[i : i + 2]), l_db[i : i + 2]))
    return LoopMetrics(bandwidth, float(t_db.max()), gain_margin, phase_margin, crossover)


def peaking_oval(peaking_db: float, n: int = 721) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The Nichols-chart contour |L/(1+L)| = M for M = 10^(peaking_db/20) > 1.

    In the L-plane these points form the circle with center -M^2/(M^2-1) and radius M/(M^2-1); it
    lies wholly in Re L < 0, so its phase stays within (-270, -90) deg. Returns ``(L, phase_deg,
    gain_db)``, a closed curve of ``n`` points (first = last), phase in (-360, 0].
    """
    if not (math.isfinite(peaking_db) and peaking_db > 0.0):
        raise ValueError(f"the peaking oval needs a peaking > 0 dB, got {peaking_db!r}")
    if n < 8:
        raise ValueError(f"the peaking oval needs at least 8 points, got {n}")
    M = 10.0 ** (peaking_db / 20.0)
    center = -(M * M) / (M * M - 1.0)
    radius = M / (M * M - 1.0)

    def chart(theta: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        L = center + radius * np.exp(1j * theta)
        return L, np.mod(np.degrees(np.angle(L)), 360.0) - 360.0, 20.0 * np.log10(np.abs(L))

    # uniform in the circle's angle crowds the far side and thins the near side on the chart: place the
    # points evenly by arc length on the Nichols chart (deg and dB), each still exactly on the circle
    theta_fine = np.linspace(0.0, 2.0 * np.pi, 20 * n + 1)
    _, p_fine, g_fine = chart(theta_fine)
    arc = np.concatenate(([0.0], np.cumsum(np.hypot(np.diff(p_fine), np.diff(g_fine)))))
    theta = np.interp(np.linspace(0.0, arc[-1], n), arc, theta_fine)
    theta[0], theta[-1] = 0.0, 0.0  # closed: first = last
    return chart(theta)


@dataclass(frozen=True)
class StepMetrics:
    """Figures of a step response from 0 to `target`.

    Attributes
    ----------
    overshoot_pct : float
        (max y - target) / target, percent (0 if it never exceeds the target).
    rise_time_s : float
        10 % to 90 % of the target, s.
    settling_time_s : float
        Time after the step from which y stays within +-`band` of the target, s.
    final_error : float
        Mean of y - target over the last 10 % of the record.
    """

    overshoot_pct: float
    rise_time_s: float
    settling_time_s: float
    final_error: float

    def as_dict(self) -> dict[str, float]:
        return {name: float(getattr(self, name)) for name in self.__dataclass_fields__}


def step_metrics(t_s: np.ndarray, y: np.ndarray, target: float, band: float = 0.02) -> StepMetrics:
    """Step-response figures of `y` (sampled at `t_s`, the step at t_s[0]) towards `target`.

    Read on the samples (no interpolation): the rise runs from the first sample at or above 10 % to
    the first at or above 90 %; the settling time is the sample after the last one outside the band.
    """
    t_s = np.asarray(t_s, dtype=float) - t_s[0]
    y = np.asarray(y, dtype=float) / target
    overshoot = max(0.0, float(y.max()) - 1.0) * 100.0
    above_10 = np.flatnonzero(y >= 0.1)
    above_90 = np.flatnonzero(y >= 0.9)
    rise = float(t_s[above_90[0]] - t_s[above_10[0]]) if above_90.size and above_10.size else float("nan")
    outside = np.flatnonzero(np.abs(y - 1.0) > band)
    if outside.size == 0:
        settling = 0.0
    elif outside[-1] == y.size - 1:
        settling = float("nan")  # never settled within the record
    else:
        settling = float(t_s[outside[-1] + 1])
    tail = max(1, y.size // 10)
    return StepMetrics(overshoot, rise, settling, float(np.mean(y[-tail:] - 1.0) * target))
