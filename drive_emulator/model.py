"""The analytic linear loop of drive-model.md: G, C, F, L = C F G and T = L / (1 + L) as frequency responses.

G is everything from the filtered current setpoint to the velocity estimate: the one-tick computation
delay, the current setpoint held for four current steps, the 16 kHz current PI with its one-step voltage
delay, the plant, the encoder sample and the backward difference. It is computed by *lifting*: the
current loop and plant are linear at 16 kHz, so four steps with a constant reference compose into one
linear system at the velocity tick, ``X[k+1] = Phi X[k] + Gamma i_ref``, and

    G(z) = (1 - z^-1) / Ts_v * C_theta (z I - Phi)^-1 Gamma * z^-1.

Linear means: couplings in contact (no backlash), no Coulomb friction, no clamps, no quantisation.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .current_loop import design_current_loop
from .dynamics import continuous_matrices, zoh_discretize
from .filters import FilterSpec, discrete_response
from .plant import Plant
from .timing import STEPS_PER_TICK, TS_I, TS_V


def lifted_current_loop(plant: Plant) -> tuple[np.ndarray, np.ndarray]:
    """The closed current loop and plant over one velocity tick, as ``(Phi, Gamma)``.

    State ``[x (i, theta.., omega..), current-PI error sum, voltage of the previous step]``; input the
    current reference, held over the tick.
    """
    a, bu, _ = continuous_matrices(plant)
    ad, bd = zoh_discretize(a, bu[:, None], TS_I)
    bd = bd[:, 0]
    design = design_current_loop(plant)
    kp, ki = design.kp_v_per_a, design.integral_gain
    nx = ad.shape[0]
    n = nx + 2
    az = np.zeros((n, n))
    bz = np.zeros(n)
    # x' = Ad x + Bd u_prev
    az[:nx, :nx] = ad
    az[:nx, nx + 1] = bd
    # sum' = sum + (i_ref - i)
    az[nx, nx] = 1.0
    az[nx, 0] = -1.0
    bz[nx] = 1.0
    # u' = Kp ((i_ref - i) + ki * sum') = Kp ((1 + ki)(i_ref - i) + ki sum)
    az[nx + 1, 0] = -kp * (1.0 + ki)
    az[nx + 1, nx] = kp * ki
    bz[nx + 1] = kp * (1.0 + ki)
    phi = np.linalg.matrix_power(az, STEPS_PER_TICK)
    gamma = sum(np.linalg.matrix_power(az, j) @ bz for j in range(STEPS_PER_TICK))
    return phi, gamma


def plant_response(plant: Plant, f_hz: np.ndarray) -> np.ndarray:
    """G(e^{j w Ts_v}): velocity estimate per filtered current setpoint, (rad/s)/A, at `f_hz`."""
    phi, gamma = lifted_current_loop(plant)
    f_hz = np.asarray(f_hz, dtype=float)
    z = np.exp(1j * 2 * np.pi * f_hz * TS_V)
    identity = np.eye(phi.shape[0])
    theta = np.array([np.linalg.solve(zk * identity - phi, gamma)[1] for zk in z.ravel()]).reshape(z.shape)
    return (1.0 - 1.0 / z) / TS_V * theta / z


def pi_response(kp: float, tn_s: float, f_hz: np.ndarray) -> np.ndarray:
    """The discrete velocity PI ``Kp (e + Ts_v/Tn sum e)`` = ``Kp (1 + Ts_v/Tn / (1 - z^-1))``.

    Tn = 0: proportional only."""
    z = np.exp(1j * 2 * np.pi * np.asarray(f_hz, dtype=float) * TS_V)
    integral = TS_V / tn_s / (1.0 - 1.0 / z) if tn_s > 0 else 0.0
    return kp * (1.0 + integral)


def filter_chain_response(filters: list[FilterSpec] | tuple[FilterSpec, ...], f_hz: np.ndarray) -> np.ndarray:
    """F: the product of the filter slots' discrete responses."""
    response = np.ones(np.shape(f_hz), dtype=complex)
    for spec in filters:
        response = response * discrete_response(spec, np.asarray(f_hz, dtype=float), TS_V)
    return response


def open_loop_response(
    plant: Plant, kp: float, tn_s: float, filters: list[FilterSpec] | tuple[FilterSpec, ...], f_hz: np.ndarray
) -> np.ndarray:
    """L = C F G at `f_hz` (velocity error to velocity estimate)."""
    return pi_response(kp, tn_s, f_hz) * filter_chain_response(filters, f_hz) * plant_response(plant, f_hz)


def closed_loop_response(open_loop: np.ndarray) -> np.ndarray:
    """T = L / (1 + L)."""
    return open_loop / (1.0 + open_loop)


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


def _crossing(f_hz: np.ndarray, y: np.ndarray, level: float) -> int | None:
    """Index i of the first sample pair (i, i+1) where y falls through `level`."""
    below = np.flatnonzero((y[:-1] >= level) & (y[1:] < level))
    return int(below[0]) if below.size else None


def _interpolate_log_f(f_hz: np.ndarray, y: np.ndarray, i: int, level: float) -> float:
    t = (level - y[i]) / (y[i + 1] - y[i])
    return float(np.exp(np.log(f_hz[i]) + t * (np.log(f_hz[i + 1]) - np.log(f_hz[i]))))


def loop_metrics(f_hz: np.ndarray, open_loop: np.ndarray) -> LoopMetrics:
    """Bandwidth, peaking, margins and crossover from L sampled on an ascending grid `f_hz` (Hz).

    The grid must be fine enough to follow the phase (it is unwrapped along the grid).
    """
    f_hz = np.asarray(f_hz, dtype=float)
    t_db = 20 * np.log10(np.abs(closed_loop_response(open_loop)))
    l_db = 20 * np.log10(np.abs(open_loop))
    phase = np.degrees(np.unwrap(np.angle(open_loop)))
    # A loop with integrators and lags starts between -360 and 0 deg; angle() may have put a lowest
    # bin just past -180 deg at +179 deg, which would shift every reading by a turn.
    phase -= 360.0 * np.ceil(phase[0] / 360.0)
    i = _crossing(f_hz, t_db, -3.0)
    bandwidth = _interpolate_log_f(f_hz, t_db, i, -3.0) if i is not None else float("nan")
    i = _crossing(f_hz, l_db, 0.0)
    if i is None:
        crossover, phase_margin = float("nan"), float("nan")
    else:
        crossover = _interpolate_log_f(f_hz, l_db, i, 0.0)
        phase_margin = 180.0 + float(np.interp(np.log(crossover), np.log(f_hz[i : i + 2]), phase[i : i + 2]))
    i = _crossing(f_hz, phase, -180.0)
    if i is None:
        gain_margin = float("inf")
    else:
        f180 = _interpolate_log_f(f_hz, phase, i, -180.0)
        gain_margin = -float(np.interp(np.log(f180), np.log(f_hz[i : i + 2]), l_db[i : i + 2]))
    return LoopMetrics(bandwidth, float(t_db.max()), gain_margin, phase_margin, crossover)
