"""How a tuning fares when the machine changes: the measured G reshaped for a load inertia and a
coupling stiffness off by +-20 %, and the worst peaking and stability over those plants.

- Stiffness c -> a c: every mode of the mechanism moves by sqrt(a) in frequency, the rigid body
  stays. The measured gain-increase effect H = G / G_motor is stretched along the frequency axis:
  G_a(f) = G_motor(f) H(f / sqrt(a)). This needs no model and moves every resonance the measurement
  saw (a 1 kHz one as well as the first).
- Load inertia J_L -> b J_L: not a stretch (f_AR and f_R move differently and the low-frequency gain
  changes), so the two-mass model of the fitted lead (eq. 1's right factor with J_M from the motor
  data, J_L / J_M = (fP/fZ)^2 - 1, c = J_L wZ^2, d from DZ) gives the ratio
  G_b = G * H2(b J_L) / H2(J_L). Where the paper's lead fit (10..600 Hz) does not describe a two-mass
  system inside its band (a mode above it, e.g. near 1 kHz), a lead is fitted over the whole
  coherent band for this model. Where neither does, only the low-frequency inertia is known
  (``inertia.estimate_inertia``): G_b = G J_total / (J_total + (b - 1) J_L) -- the whole response
  scaled, which overstates the change where the load decouples.

Units: frequencies in Hz, G in (rad/s)/A, peaking in dB.
"""

from __future__ import annotations

import contextlib
import math
from dataclasses import dataclass

import numpy as np

from drive_emulator.contract.model import filter_chain_response, pi_response

from .fit import LeadFit, MotorData, fit_lead, motor_only_response
from .inertia import estimate_inertia
from .metrics import peak_db
from .pi_design import PIDesign
from .stability import integrators, nyquist

__all__ = ["PlantVariant", "Robustness", "assess", "plant_variants"]

SPREAD = 0.2  # +-20 % on load inertia and coupling stiffness
PEAKING_SLACK_DB = 1.0  # a varied plant may exceed the peaking target by this much
_TWO_MASS_BAND_HZ = (10.5, 570.0)  # a lead fit with both corners inside its 10..600 Hz band
_WIDE_FIT_HZ = 1800.0


@dataclass(frozen=True)
class PlantVariant:
    """A plausible neighbour of the measured plant.

    Attributes
    ----------
    name : str
        E.g. ``"J_L +20 %, c -20 %"``.
    G : numpy.ndarray
        Its plant response at the measured bins, (rad/s)/A.
    """

    name: str
    G: np.ndarray


def _two_mass_factor(f_hz: np.ndarray, J_M: float, J_L: float, c: float, d: float) -> np.ndarray:
    """Eq. 1's right factor J_M/(J_L+J_M) (J_L s^2 + d s + c) / (J_red s^2 + d s + c)."""
    s = 2j * np.pi * f_hz
    j_red = J_L * J_M / (J_L + J_M)
    return J_M / (J_L + J_M) * (J_L * s * s + d * s + c) / (j_red * s * s + d * s + c)


def _stretch(f_hz: np.ndarray, H: np.ndarray, factor: float) -> np.ndarray:
    """H(f / factor) by interpolation of log |H| and the unwrapped phase over log f (ends held)."""
    x = np.log(f_hz)
    at = np.log(f_hz / factor)
    magnitude = np.interp(at, x, np.log(np.abs(H)))
    phase = np.interp(at, x, np.unwrap(np.angle(H)))
    return np.exp(magnitude + 1j * phase)


def plant_variants(
    f_hz: np.ndarray,
    G: np.ndarray,
    motor: MotorData,
    lead: LeadFit | None,
    coherence: np.ndarray | None = None,
    spread: float = SPREAD,
) -> tuple[PlantVariant, ...]:
    """The measured G with the load inertia and the coupling stiffness each at (1 - spread, 1,
    1 + spread), all combinations but the nominal one (8 plants).

    Parameters
    ----------
    f_hz : numpy.ndarray
        Bin frequencies, Hz, ascending.
    G : numpy.ndarray
        Measured plant, (rad/s)/A.
    motor : MotorData
    lead : LeadFit or None
        The fitted gain-increase effect (None: rigid).
    coherence : numpy.ndarray, optional
        Per-bin coherence (for the low-frequency inertia estimate).
    spread : float
        Relative change, 0 < spread < 1.
    """
    if not 0 < spread < 1:
        raise ValueError(f"spread must be in (0, 1) (got {spread:g})")
    f_hz = np.asarray(f_hz, dtype=float)
    G = np.asarray(G, dtype=complex)
    G_motor = motor_only_response(motor, f_hz)
    H = G / G_motor

    def inside(fit: LeadFit | None, top_hz: float) -> bool:
        return fit is not None and _TWO_MASS_BAND_HZ[0] < fit.fZ < fit.fP < top_hz

    two_mass = inside(lead, _TWO_MASS_BAND_HZ[1])
    if not two_mass:
        with contextlib.suppress(ValueError):
            wide = fit_lead(f_hz, H, coherence, f_max_hz=_WIDE_FIT_HZ)
            if inside(wide, 0.95 * _WIDE_FIT_HZ):
                lead, two_mass = wide, True
    if not two_mass:
        estimate = estimate_inertia(f_hz, G, coherence, motor)
        J_total, J_load = estimate.J_total, max(estimate.J_total - motor.J, 0.0)
    else:
        J_M = motor.J
        J_L = J_M * ((lead.fP / lead.fZ) ** 2 - 1)
        wz = 2 * math.pi * lead.fZ
        c = J_L * wz * wz
        d = 2 * lead.DZ * math.sqrt(J_L * c)
    variants = []
    for a in (1 - spread, 1.0, 1 + spread):  # stiffness
        G_a = G_motor * _stretch(f_hz, H, math.sqrt(a)) if a != 1.0 else G
        for b in (1 - spread, 1.0, 1 + spread):  # load inertia
            if a == 1.0 and b == 1.0:
                continue
            if b == 1.0:
                G_ab = G_a
            elif two_mass:
                G_ab = G_a * (
                    _two_mass_factor(f_hz, J_M, b * J_L, a * c, d)
                    / _two_mass_factor(f_hz, J_M, J_L, a * c, d)
                )
            else:
                G_ab = G_a * (J_total / (J_total + (b - 1) * J_load))
            name = ", ".join(
                part
                for part in (
                    f"J_L {100 * (b - 1):+.0f} %" if b != 1.0 else "",
                    f"c {100 * (a - 1):+.0f} %" if a != 1.0 else "",
                )
                if part
            )
            variants.append(PlantVariant(name, G_ab))
    return tuple(variants)


@dataclass(frozen=True)
class Robustness:
    """A design on the varied plants.

    Attributes
    ----------
    worst_peaking_db : float
        Largest max |T| over the variants (reliable bins), dB.
    worst_variant : str
    all_stable : bool
        Every variant's loop is stable by the Nyquist count.
    peaking_db : dict
        Variant name -> its peaking, dB (inf where unstable).
    """

    worst_peaking_db: float
    worst_variant: str
    all_stable: bool
    peaking_db: dict

    def holds(self, target_db: float, slack_db: float = PEAKING_SLACK_DB) -> bool:
        """Every variant stable and within `slack_db` of the peaking target."""
        return self.all_stable and self.worst_peaking_db <= target_db + slack_db

    def as_dict(self) -> dict:
        return {
            "worst_peaking_db": self.worst_peaking_db,
            "worst_variant": self.worst_variant,
            "all_stable": self.all_stable,
            "peaking_db": self.peaking_db,
        }


def assess(
    f_hz: np.ndarray,
    variants: tuple[PlantVariant, ...],
    design: PIDesign,
    coherence: np.ndarray | None = None,
    min_coherence: float = 0.5,
    kp: float | None = None,
) -> Robustness:
    """Peaking and Nyquist stability of `design` (its Kp, or `kp`) on each plant variant."""
    f_hz = np.asarray(f_hz, dtype=float)
    ok = np.ones(f_hz.shape, bool) if coherence is None else np.asarray(coherence) >= min_coherence
    controller = pi_response(design.Kp if kp is None else kp, design.Tn, f_hz)
    controller = controller * filter_chain_response(design.filters, f_hz)
    peaks, stable = {}, True
    for variant in variants:
        L = controller * variant.G
        if nyquist(f_hz, L, integrators(design.Tn)).stable:
            peaks[variant.name] = peak_db(L, ok)
        else:
            peaks[variant.name], stable = math.inf, False
    worst = max(peaks, key=peaks.get) if peaks else ""
    return Robustness(peaks.get(worst, -math.inf), worst, stable, peaks)
