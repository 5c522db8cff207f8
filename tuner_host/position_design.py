"""The position loop's design (drive-model.md, "Position loop and feedforward"): Kv from the measured
velocity closed loop by the peaking rule, the feedforward from the identified inertia, as pure functions.

The position loop is a P controller on the position error at the velocity-loop tick, closed around the
measured velocity closed loop T (velocity command r to velocity estimate v). Because v is the backward
difference of the quantised position, theta_q = v Ts_v / (1 - z^-1) exactly, so the position open loop
cut at the position error e_p is known from the measured T alone, bin by bin::

    L_pos = Kv T Ts_v / (1 - exp(-j w Ts_v)),    T_pos = L_pos / (1 + L_pos)

and the same peaking rule as the velocity loop (max |T_pos| <= Mp) bounds Kv (``design_kv``).
Feedforward: kff_v = kff_a = 1 with J_ff the identified total inertia (``identified_inertia``,
``feedforward``); it does not change the loop's stability.

The position stage follows the signal path: this design, the measurement of the position loop that
judges it (``position_measure``), the move that verifies the cascade (``position_move``).

Units: Kv 1/s, inertia kg m^2, frequencies Hz, gains dB, phases deg.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from drive_emulator.contract.model import closed_loop_response
from drive_emulator.contract.timing import TS_V

from .metrics import fall_hz, loop_gain_db

__all__ = [
    "KV_MAX",
    "Feedforward",
    "PositionDesign",
    "design_kv",
    "feedforward",
    "identified_inertia",
    "position_closed_loop",
    "position_open_loop",
    "position_peaking_db",
    "predict_position",
    "rule_of_thumb_kv",
]

KV_MAX = 1e5
"""Largest position gain the design considers, 1/s (far above any loop the velocity loop can carry)."""
_BISECTION_STEPS = 60


def _integrator(freq_hz: np.ndarray) -> np.ndarray:
    """Ts_v / (1 - z^-1) at z = exp(j 2 pi f Ts_v): velocity estimate to quantised position, s."""
    z_inv = np.exp(-2j * np.pi * np.asarray(freq_hz, dtype=float) * TS_V)
    return TS_V / (1.0 - z_inv)


def position_open_loop(freq_hz: np.ndarray, T_velocity: np.ndarray, kv: float) -> np.ndarray:
    """The position open loop cut at the position error, L_pos = Kv T Ts_v / (1 - z^-1).

    Parameters
    ----------
    freq_hz : numpy.ndarray
        Bin frequencies, Hz (> 0: the integrator has its pole at 0 Hz).
    T_velocity : numpy.ndarray
        The velocity closed loop r -> v at those bins, complex, dimensionless.
    kv : float
        Position gain, 1/s.

    Returns
    -------
    numpy.ndarray
        L_pos, complex, dimensionless.
    """
    freq_hz = np.asarray(freq_hz, dtype=float)
    if np.any(freq_hz <= 0):
        raise ValueError("the position loop is read at frequencies above 0 Hz (its integrator's pole)")
    return kv * np.asarray(T_velocity) * _integrator(freq_hz)


def position_closed_loop(L_pos: np.ndarray) -> np.ndarray:
    """T_pos = L_pos / (1 + L_pos): position demand to quantised position."""
    return closed_loop_response(np.asarray(L_pos))


def position_peaking_db(
    freq_hz: np.ndarray, T_velocity: np.ndarray, kv: float, mask: np.ndarray | None = None
) -> float:
    """max |T_pos| in dB over `mask` (all bins if None) for position gain `kv` (1/s)."""
    T_pos = position_closed_loop(position_open_loop(freq_hz, T_velocity, kv))
    if mask is not None:
        T_pos = T_pos[mask]
    return float(20 * np.log10(np.max(np.abs(T_pos))))


@dataclass(frozen=True)
class PositionDesign:
    """A position gain and what the measured velocity loop predicts for it.

    Attributes
    ----------
    Kv : float
        Position gain, 1/s.
    peaking_db : float
        Predicted max |T_pos|, dB.
    bandwidth_hz : float
        Predicted lowest frequency where |T_pos| falls below -3 dB, Hz (NaN: not on the bins).
    crossover_hz : float
        Predicted frequency where |L_pos| falls through 0 dB, Hz.
    phase_margin_deg : float
        180 deg + the phase of L_pos at the crossover, deg.
    """

    Kv: float
    peaking_db: float
    bandwidth_hz: float
    crossover_hz: float
    phase_margin_deg: float

    def as_dict(self) -> dict[str, float]:
        return {name: float(getattr(self, name)) for name in self.__dataclass_fields__}


def predict_position(
    freq_hz: np.ndarray, T_velocity: np.ndarray, kv: float, mask: np.ndarray | None = None
) -> PositionDesign:
    """The figures of the position loop with gain `kv` (1/s) on the velocity closed loop `T_velocity`,
    read on the bins in `mask` (all if None)."""
    f = np.asarray(freq_hz, dtype=float)
    T = np.asarray(T_velocity)
    if mask is not None:
        f, T = f[mask], T[mask]
    L = position_open_loop(f, T, kv)
    t_db = 20 * np.log10(np.abs(position_closed_loop(L)))
    l_db = loop_gain_db(L)
    crossover = float(fall_hz(f, l_db, 0.0))
    if math.isfinite(crossover):
        phase = np.unwrap(np.angle(L))
        phase_deg = float(np.degrees(np.interp(crossover, f, phase)))
        margin = 180.0 + phase_deg
    else:
        margin = math.nan
    return PositionDesign(
        Kv=float(kv),
        peaking_db=float(t_db.max()),
        bandwidth_hz=float(fall_hz(f, t_db, -3.0)),
        crossover_hz=crossover,
        phase_margin_deg=margin,
    )


def design_kv(
    freq_hz: np.ndarray,
    T_velocity: np.ndarray,
    peaking_db: float,
    mask: np.ndarray | None = None,
    kv_max: float = KV_MAX,
) -> PositionDesign:
    """The largest position gain whose predicted max |T_pos| over the bins stays within `peaking_db`.

    Bisection on Kv between 0 (no position loop: T_pos = 0) and the first power of two (1/s) that
    breaks the rule; every bisection step evaluates the rule on all bins in `mask`.

    Parameters
    ----------
    freq_hz : numpy.ndarray
        Bin frequencies, Hz, ascending, > 0.
    T_velocity : numpy.ndarray
        Measured velocity closed loop r -> v at the bins.
    peaking_db : float
        Mp, dB (> 0: a P loop around an integrator keeps |T_pos| <= 1 at low gain).
    mask : numpy.ndarray of bool, optional
        The bins the rule is read on (e.g. the reliable ones, coherence >= ``frf.MIN_COHERENCE``).
    kv_max : float
        Upper bound of the search, 1/s.

    Returns
    -------
    PositionDesign

    Raises
    ------
    ValueError
        `peaking_db` not positive or no bin to read.
    """
    if not peaking_db > 0:
        raise ValueError(f"peaking_db must be > 0 dB (got {peaking_db})")
    f = np.asarray(freq_hz, dtype=float)
    T = np.asarray(T_velocity)
    if mask is not None:
        f, T = f[np.asarray(mask)], T[np.asarray(mask)]
    if f.size == 0:
        raise ValueError("design_kv needs at least one bin")

    def keeps(kv: float) -> bool:
        return position_peaking_db(f, T, kv) <= peaking_db

    lo, hi = 0.0, 1.0
    while keeps(hi):
        lo, hi = hi, 2.0 * hi
        if hi > kv_max:
            return predict_position(f, T, kv_max)
    for _ in range(_BISECTION_STEPS):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if keeps(mid) else (lo, mid)
        if hi - lo <= 1e-9 * hi:
            break
    return predict_position(f, T, lo)


def rule_of_thumb_kv(velocity_bandwidth_hz: float) -> float:
    """The rule-of-thumb position gain Kv = 2 pi f_bw / 4, 1/s (f_bw the velocity bandwidth, Hz)."""
    if not velocity_bandwidth_hz > 0:
        raise ValueError(f"velocity bandwidth must be > 0 Hz (got {velocity_bandwidth_hz})")
    return 2 * math.pi * velocity_bandwidth_hz / 4


@dataclass(frozen=True)
class Feedforward:
    """Velocity and acceleration feedforward as the drive takes them.

    Attributes
    ----------
    kff_v : float
        Share of the demand velocity added to the velocity command, 0..1.
    kff_a : float
        Share of the acceleration current kff_a J_ff / kt a_ref added after the filters, 0..1.
    J_ff : float
        Total inertia the acceleration feedforward assumes, kg m^2.
    """

    kff_v: float
    kff_a: float
    J_ff: float

    def params(self) -> dict[str, float]:
        """The drive's parameter rows."""
        return {
            "position_loop.kff_v": self.kff_v,
            "position_loop.kff_a": self.kff_a,
            "position_loop.J_ff": self.J_ff,
        }


def feedforward(J_total: float) -> Feedforward:
    """Full velocity and acceleration feedforward for the identified total inertia `J_total` (kg m^2):
    with the inertia exact the following error is left to the loops' delays and the compliance."""
    if not (math.isfinite(J_total) and J_total > 0):
        raise ValueError(f"the identified total inertia must be a positive number (got {J_total} kg m^2)")
    return Feedforward(kff_v=1.0, kff_a=1.0, J_ff=float(J_total))


def identified_inertia(mechanics, estimate: Callable[[], float]) -> tuple[float, str]:
    """The total inertia the session identified, kg m^2, and where it comes from: the chain of masses
    fitted to G (``mechanics.MechanicsFit``, its masses summed) or, without a fit, the rigid-body
    estimate of ``inertia.estimate_inertia`` (`estimate`, called only then)."""
    if mechanics is not None:
        return float(mechanics.plant().total_inertia), "mechanics fit (sum of the fitted masses)"
    return float(estimate()), "rigid-body estimate of the low-frequency G"
