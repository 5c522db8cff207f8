"""How a tuning fares when the machine changes: the measured G moved by the fitted mechanics model
for a load inertia and a coupling stiffness off by the rule's factors, and the worst peaking and
stability over those plants.

A variant is ``G_measured * G_model(varied) / G_model(nominal)`` with the model the chain fitted to
the measurement (``mechanics.fit_mechanics``) and ``Plant.varied`` on it: every modelled mode moves
as the true one would (the higher ones of a three-mass fit too), and whatever the measurement shows
that the model lacks stays.

Units: frequencies in Hz, G in (rad/s)/A, peaking in dB.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from drive_emulator.contract.model import filter_chain_response, pi_response, plant_response
from drive_emulator.contract.plant import Plant

from .evaluator import assess_batch
from .frf import MIN_COHERENCE
from .mechanics import MechanicsFit
from .pi_design import PIDesign
from .rule import PEAKING_SLACK_DB, VARIANT_FACTORS
from .stability import integrators

__all__ = ["PlantVariant", "Robustness", "assess", "plant_variants"]


@dataclass(frozen=True)
class PlantVariant:
    """A plausible neighbour of the measured plant.

    Attributes
    ----------
    name : str
        E.g. ``"J_L x0.8"`` or ``"c x1.25"``.
    G : numpy.ndarray
        Its plant response at the measured bins, (rad/s)/A.
    """

    name: str
    G: np.ndarray


def plant_variants(f_hz: np.ndarray, G: np.ndarray, fit: MechanicsFit) -> tuple[PlantVariant, ...]:
    """The measured G with the load inertia, then the coupling stiffness, at each of
    ``VARIANT_FACTORS`` (one at a time), moved by the fitted model: G * G_model(varied) / G_model.

    A rigid fit (one mass) has no coupling: its J_M above the drive's motor datum is a rigidly
    coupled load, and the load-inertia variants scale that (the payload changes; with J_M at the
    datum they are the measurement itself); there are no stiffness variants.

    Parameters
    ----------
    f_hz : numpy.ndarray
        Bin frequencies, Hz.
    G : numpy.ndarray
        Measured plant, (rad/s)/A.
    fit : MechanicsFit
        The chain fitted to G.

    Returns
    -------
    tuple of PlantVariant
        Named ``"J_L x0.8"``, ..., ``"c x1.25"``: 4 plants, 2 for a rigid fit.
    """
    f_hz = np.asarray(f_hz, dtype=float)
    G = np.asarray(G, dtype=complex)
    nominal = fit.plant()
    varied: list[tuple[str, Plant]] = []
    if fit.masses == 1:
        load = max(nominal.motor.J - fit.motor.J, 0.0)
        for a in VARIANT_FACTORS:
            motor = dataclasses.replace(nominal.motor, J=fit.motor.J + a * load)
            varied.append((f"J_L x{a:g}", dataclasses.replace(nominal, motor=motor)))
    else:
        varied += [(f"J_L x{a:g}", nominal.varied(load_inertia=a)) for a in VARIANT_FACTORS]
        varied += [(f"c x{a:g}", nominal.varied(stiffness=a)) for a in VARIANT_FACTORS]
    G_model = plant_response(nominal, f_hz)
    return tuple(PlantVariant(name, G * (plant_response(plant, f_hz) / G_model)) for name, plant in varied)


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
        """Every variant stable and within `slack_db` of the peaking target (False: none assessed)."""
        return bool(self.peaking_db) and self.all_stable and self.worst_peaking_db <= target_db + slack_db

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
    min_coherence: float = MIN_COHERENCE,
    kp: float | None = None,
) -> Robustness:
    """Peaking and Nyquist stability of `design` (its Kp, or `kp`) on each plant variant (the batch
    evaluator's readings for one design). No variants: nothing is assessed, and ``holds`` is False."""
    f_hz = np.asarray(f_hz, dtype=float)
    if not variants:
        return Robustness(math.nan, "", False, {})
    trusted = None if coherence is None else np.asarray(coherence) >= min_coherence
    pi = np.atleast_2d(pi_response(design.Kp if kp is None else kp, design.Tn, f_hz))
    F = np.atleast_2d(filter_chain_response(design.filters, f_hz))
    plants = np.vstack([v.G for v in variants])
    judged = assess_batch(f_hz, pi, F, plants, integrators(design.Tn), trusted)
    peaks = {v.name: float(judged.peaking_db[0, i]) for i, v in enumerate(variants)}
    worst = max(peaks, key=peaks.get)
    return Robustness(peaks[worst], worst, bool(np.all(judged.stable[0])), peaks)
