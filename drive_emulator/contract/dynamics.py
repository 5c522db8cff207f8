"""The plant's linear dynamics, integrated exactly over one current-loop step.

State vector (SI): ``x = [i_q, theta_0 .. theta_{n-1}, omega_0 .. omega_{n-1}]`` with the motor as mass 0.
Inputs, each held constant over a step (zero-order hold): the phase voltage ``u`` (V) and one external
torque per mass (Nm), through which the firmware applies Coulomb friction and the backlash offsets.

Why it is exact: between two current-loop samples the inputs are constant, so the linear ODE
``dx/dt = A x + B w`` has the closed-form solution ``x(Ts) = e^{A Ts} x(0) + (int_0^Ts e^{A t} dt) B w``.
Both matrices are taken from one matrix exponential of the augmented matrix ``[[A, B], [0, 0]] Ts``
(Van Loan), computed once per plant and mode by ``scipy.linalg.expm`` (Pade with scaling and squaring,
accurate to about machine precision). There is no truncation error per step; what remains is rounding.

The nonlinear parts are made piecewise linear so they keep this exactness:

- Backlash: each coupling with a gap is either in contact (spring and damper act, plus a constant offset
  torque +-c*gap/2 supplied through the torque inputs) or inside the gap (spring and damper absent).
  Each combination is its own linear *mode* with its own matrices. The mode is chosen at the start of a
  step from the twist of the couplings; only the step in which contact opens or closes is approximated.
- Coulomb friction: an external torque per step, chosen implicitly by the firmware so that the
  velocity at the end of the step obeys the friction law (see ``firmware``).
- A disabled power stage: the inverter conducts no current, so the current state is held at zero
  (its row of ``A`` removed); this is a mode as well.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg

from .plant import Plant, mechanical_state_space
from .timing import TS_I


def continuous_matrices(
    plant: Plant, in_contact: np.ndarray | None = None, powered: bool = True
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Continuous-time electromechanical model ``dx/dt = A x + Bu u + Bt tau``.

    Parameters
    ----------
    plant : Plant
        The plant.
    in_contact : ndarray of bool, shape (n_masses - 1,), optional
        Which couplings transmit force (False: inside a backlash gap). Default: all.
    powered : bool
        False models a disabled power stage: the current stays at zero.

    Returns
    -------
    A : ndarray, shape (nx, nx)
    Bu : ndarray, shape (nx,)
        Input vector of the phase voltage, (A/s)/V.
    Bt : ndarray, shape (nx, n_masses)
        Input matrix of the external torques, one per mass, (rad/s^2)/Nm.
    """
    n = plant.n_masses
    mech_a, mech_b, _ = mechanical_state_space(plant, in_contact)
    nx = 1 + 2 * n
    a = np.zeros((nx, nx))
    a[1:, 1:] = mech_a
    motor = plant.motor
    a[1:, 0] = mech_b[:, 0] * motor.kt  # torque kt i on the motor
    if powered:
        a[0, 0] = -motor.R / motor.L
        a[0, 1 + n] = -motor.kt / motor.L  # back-EMF, ke = kt in SI
    bu = np.zeros(nx)
    if powered:
        bu[0] = 1.0 / motor.L
    bt = np.zeros((nx, n))
    bt[1 + n :, :] = np.diag(1.0 / plant.inertias())
    return a, bu, bt


def zoh_discretize(a: np.ndarray, b: np.ndarray, ts: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact zero-order-hold discretisation: ``(e^{A ts}, int_0^ts e^{A t} dt B)`` from one expm."""
    nx, nu = a.shape[0], b.shape[1]
    aug = np.zeros((nx + nu, nx + nu))
    aug[:nx, :nx] = a
    aug[:nx, nx:] = b
    phi = scipy.linalg.expm(aug * ts)
    return phi[:nx, :nx], phi[:nx, nx:]


@dataclass(frozen=True)
class DiscreteModes:
    """The plant's discrete models at Ts_i, one per (power stage, backlash contact) mode.

    Mode index ``m = powered + 2 * sum_j contact_j 2^j`` over the couplings with backlash, j in the
    order of ``backlash_couplings``.

    Attributes
    ----------
    ad : ndarray, shape (n_modes, nx, nx)
    bu : ndarray, shape (n_modes, nx)
    bt : ndarray, shape (n_modes, nx, n_masses)
    backlash_couplings : ndarray of int64
        Indices of the couplings with a gap.
    """

    ad: np.ndarray
    bu: np.ndarray
    bt: np.ndarray
    backlash_couplings: np.ndarray


def discretize_plant(plant: Plant, ts: float = TS_I) -> DiscreteModes:
    """Discretise every mode of `plant` exactly at step `ts` (s)."""
    gaps = np.flatnonzero(plant.backlash() > 0.0).astype(np.int64)
    n_modes = 2 * (1 << gaps.size)
    nx = 1 + 2 * plant.n_masses
    ad = np.empty((n_modes, nx, nx))
    bu = np.empty((n_modes, nx))
    bt = np.empty((n_modes, nx, plant.n_masses))
    for mode in range(n_modes):
        powered = bool(mode & 1)
        contact = np.ones(plant.n_masses - 1, dtype=bool)
        for j, coupling in enumerate(gaps):
            contact[coupling] = bool((mode >> (j + 1)) & 1)
        a, b_u, b_t = continuous_matrices(plant, contact, powered)
        phi, gamma = zoh_discretize(a, np.column_stack([b_u, b_t]), ts)
        ad[mode], bu[mode], bt[mode] = phi, gamma[:, 0], gamma[:, 1:]
    return DiscreteModes(ad=ad, bu=bu, bt=bt, backlash_couplings=gaps)
