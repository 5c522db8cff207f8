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
    # one batched solve of (z I - Phi) x = Gamma for every frequency
    systems = z.reshape(-1, 1, 1) * identity - phi
    rhs = np.broadcast_to(gamma.astype(complex), (systems.shape[0], gamma.size))[..., None]
    theta = np.linalg.solve(systems, rhs)[:, 1, 0].reshape(z.shape)
    return (1.0 - 1.0 / z) / TS_V * theta / z


def pi_response(kp: float | np.ndarray, tn_s: float | np.ndarray, f_hz: np.ndarray) -> np.ndarray:
    """The discrete velocity PI ``Kp (e + Ts_v/Tn sum e)`` = ``Kp (1 + Ts_v/Tn / (1 - z^-1))``.

    Tn <= 0: proportional only. `kp` and `tn_s` may be arrays that broadcast against `f_hz` (shape
    (c, 1) against (n,) gives c controllers' responses, (c, n))."""
    z = np.exp(1j * 2 * np.pi * np.asarray(f_hz, dtype=float) * TS_V)
    tn_s = np.asarray(tn_s, dtype=float)
    integral_on = tn_s > 0
    with np.errstate(divide="ignore", invalid="ignore"):  # f = 0 is the sum's pole; P only drops the term
        integral = TS_V / np.where(integral_on, tn_s, 1.0) * (1.0 / (1.0 - 1.0 / z))
    return kp * (1.0 + np.where(integral_on, integral, 0.0))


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
