"""The baseline most drives ship: estimate the total inertia, tune the velocity PI for a rigid body.

A vendor's auto-tuner of this kind knows its own drive (current loop, sample times, delays) and the
motor, and measures one more number: the inertia the motor drives. It then sets Kp and Tn for a rigid
body of that inertia and installs no filter. Done well, as here:

- the inertia comes from the low-frequency part of the same measured G, where the load still moves
  with the motor: the drive's rigid-body model (current loop, delays and back-EMF included, which
  matter: the back-EMF's pole kt^2 / (R J) lies near 40 Hz for a heavy load) is fitted to the lowest
  bins, over the band where G stays within 0.5 dB and 5 deg of it (at most a decade);
- the bandwidth rule is the same peaking criterion the paper uses, applied to the drive's exact
  rigid-body model ``motor_only_response`` with J = J_total: the largest gain for which a rigid
  body would keep max |T| <= Mp;
- the stability guard every vendor has (oscillation detection, here predicted on the measured G by
  the Nyquist count before anything is written): "stiffness" lowered in 1 dB steps -- Kp down and
  Tn up together, so the rigid rule's shape is kept -- until the loop is stable.

Units: J in kg m^2, Kp in A/(rad/s), Tn in s, frequencies in Hz.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import minimize_scalar

from .fit import MotorData, motor_only_response
from .pi_design import PIDesign, design_pi, predict, rescaled
from .stability import integrators, nyquist

__all__ = ["InertiaEstimate", "estimate_inertia", "inertia_design", "stiffness_step"]

STEP_DB = 1.0  # one "stiffness" step: of the stability guard and of a failed verification (back_off)
_FLAT_DB, _FLAT_DEG = 0.5, 5.0
_MAX_GUARD_STEPS = 60


@dataclass(frozen=True)
class InertiaEstimate:
    """Total inertia seen by the motor at low frequency.

    Attributes
    ----------
    J_total : float
        kg m^2.
    ratio : float
        J_total / J_M, 1 (1 = the motor alone).
    band_hz : tuple of float
        Lowest and highest bin used, Hz.
    bins : int
        Bins used.
    spread_db : float
        Largest deviation of G from the fitted rigid model over the band, dB.
    """

    J_total: float
    ratio: float
    band_hz: tuple[float, float]
    bins: int
    spread_db: float

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


def _rigid_fit(f_hz: np.ndarray, G: np.ndarray, motor: MotorData) -> float:
    """J of the rigid model that matches G best (log-magnitude least squares) at these bins."""

    def cost(log_j: float) -> float:
        model = motor_only_response(dataclasses.replace(motor, J=math.exp(log_j)), f_hz)
        return float(np.sum(np.log(np.abs(G / model)) ** 2))

    guess = math.log(float(np.median(motor.J * np.abs(motor_only_response(motor, f_hz) / G))))
    return math.exp(minimize_scalar(cost, bracket=(guess - 0.5, guess + 0.5)).x)


def estimate_inertia(
    f_hz: np.ndarray,
    G: np.ndarray,
    coherence: np.ndarray | None,
    motor: MotorData,
    min_coherence: float = 0.8,
) -> InertiaEstimate:
    """J_total: the rigid-body model (the drive's own, with its current loop and back-EMF) fitted to
    the flat low-frequency part of G.

    The rigid model is first fitted to the three lowest coherent bins; the band then runs upward
    while G stays within 0.5 dB and 5 deg of that model (at most a decade), and the model is fitted
    again to the whole band.

    Parameters
    ----------
    f_hz : numpy.ndarray
        Bin frequencies, Hz, ascending.
    G : numpy.ndarray
        Measured plant, (rad/s)/A.
    coherence : numpy.ndarray or None
        Per-bin coherence (None: all reliable).
    motor : MotorData
        Motor inertia J_M and the drive's data.
    min_coherence : float
        Bins below are skipped.

    Raises
    ------
    ValueError
        If fewer than 3 coherent bins lie in the lowest decade.
    """
    f_hz = np.asarray(f_hz, dtype=float)
    G = np.asarray(G, dtype=complex)
    coh = np.ones(f_hz.shape) if coherence is None else np.asarray(coherence, dtype=float)
    usable = np.flatnonzero((coh >= min_coherence) & np.isfinite(G) & (G != 0))
    usable = usable[f_hz[usable] <= 10 * f_hz[usable[0]]] if usable.size else usable
    if usable.size < 3:
        raise ValueError(
            f"only {usable.size} bins with coherence >= {min_coherence} in the lowest decade; "
            "need 3 to estimate the inertia"
        )
    first = _rigid_fit(f_hz[usable[:3]], G[usable[:3]], motor)
    ratio = G[usable] / motor_only_response(dataclasses.replace(motor, J=first), f_hz[usable])
    flat = (np.abs(20 * np.log10(np.abs(ratio))) <= _FLAT_DB) & (
        np.abs(np.degrees(np.angle(ratio))) <= _FLAT_DEG
    )
    n = 3 + int(np.argmin(flat[3:])) if not np.all(flat[3:]) else usable.size
    band = usable[:n]
    J_total = _rigid_fit(f_hz[band], G[band], motor)
    error = G[band] / motor_only_response(dataclasses.replace(motor, J=J_total), f_hz[band])
    return InertiaEstimate(
        J_total=J_total,
        ratio=J_total / motor.J,
        band_hz=(float(f_hz[band[0]]), float(f_hz[band[-1]])),
        bins=int(band.size),
        spread_db=float(np.max(np.abs(20 * np.log10(np.abs(error))))),
    )


def stiffness_step(design: PIDesign, f_hz: np.ndarray, G: np.ndarray, steps: int = 1) -> PIDesign:
    """`design` with Kp lower and Tn longer by `steps` times 1 dB, predicted again on G."""
    scale = 10 ** (-STEP_DB * steps / 20)
    return rescaled(design, f_hz, G, scale, 1 / scale)


def inertia_design(
    f_hz: np.ndarray, G: np.ndarray, motor: MotorData, estimate: InertiaEstimate, peaking_db: float
) -> tuple[PIDesign, PIDesign, int]:
    """The rigid-body tuning for `estimate` and what it gives on the measured G.

    Returns
    -------
    design : PIDesign
        Kp, Tn (no filters) after the stability guard, predicted on the measured `G`.
    rigid : PIDesign
        The rule's design as its rigid model predicts it.
    guard_steps : int
        1 dB stiffness steps the guard took (0: the rule's gains are predicted stable).
    """
    f_hz = np.asarray(f_hz, dtype=float)
    rigid_motor = dataclasses.replace(motor, J=estimate.J_total)
    rigid = design_pi(f_hz, motor_only_response(rigid_motor, f_hz), (), peaking_db)
    L, metrics = predict(f_hz, G, rigid.Kp, rigid.Tn, ())
    design = PIDesign(rigid.Kp, rigid.Tn, (), L, metrics, rigid.kp_only)
    steps = 0
    while not nyquist(f_hz, design.L, integrators(design.Tn)).stable:
        steps += 1
        if steps > _MAX_GUARD_STEPS:
            raise ValueError(f"no stable rigid-body gain within {_MAX_GUARD_STEPS} dB of the rule's")
        design = stiffness_step(design, f_hz, G)
    return design, rigid, steps
