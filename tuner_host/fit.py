"""Compliant-load analysis and current setpoint filter selection (Krah 2004, step 2).

The measured plant G (filtered current setpoint to velocity estimate) divided by the response of the
bare motor with the same drive leaves the *gain-increase effect* of the compliant load (the paper's
fig. 11/12, red curve). A second-order lead is fitted to it by least squares; its inverse is installed
as the lag filter. A further high-frequency resonance may be treated with a notch or a low pass.

Units: frequencies in Hz (``w = 2 pi f`` in rad/s), G in (rad/s)/A, gains in dB where named ``_db``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares
from scipy.signal import find_peaks

from drive_emulator.contract.filters import FilterSpec
from drive_emulator.contract.model import filter_chain_response, pi_response, plant_response
from drive_emulator.contract.plant import Plant, plant_from_dict

from .frf import MIN_COHERENCE
from .metrics import clear_bandwidth_bin, loop_metrics

__all__ = [
    "FilterChoice",
    "LeadFit",
    "MotorData",
    "choose_lag_filter",
    "fit_lead",
    "gain_increase_effect",
    "motor_only_response",
    "propose_hf_filter",
    "resonance_peaks",
]

_F_BOUNDS_HZ = (1.0, 1800.0)
_D_BOUNDS = (0.005, 2.0)


@dataclass(frozen=True)
class MotorData:
    """What a commissioning tool may know of a drive: its read-only objects, nothing of the load.

    Attributes
    ----------
    J : float
        Rotor inertia, kg m^2.
    kt : float
        Torque constant, Nm/A.
    R : float
        Winding resistance, ohm.
    L : float
        Winding inductance, H.
    i_max : float
        Peak current, A.
    encoder_counts : int
        Counts per revolution.
    dc_bus_v : float
        DC bus voltage, V.
    current_loop_hz : float
        Current PI design bandwidth, Hz.
    """

    J: float
    kt: float
    R: float
    L: float
    i_max: float
    encoder_counts: int
    dc_bus_v: float
    current_loop_hz: float

    PARAMETER_NAMES = (
        "motor.J",
        "motor.kt",
        "motor.R",
        "motor.L",
        "motor.i_max",
        "encoder.counts",
        "drive.dc_bus_v",
        "current_loop.bandwidth_hz",
    )
    """The drive's read-only objects the data comes from (``from_parameters``)."""

    @classmethod
    def from_parameters(cls, values: Mapping[str, object]) -> MotorData:
        """From the drive's read-only objects, by their names (``motor.J``, ``encoder.counts``, ...)."""
        return cls(
            J=float(values["motor.J"]),
            kt=float(values["motor.kt"]),
            R=float(values["motor.R"]),
            L=float(values["motor.L"]),
            i_max=float(values["motor.i_max"]),
            encoder_counts=int(values["encoder.counts"]),
            dc_bus_v=float(values["drive.dc_bus_v"]),
            current_loop_hz=float(values["current_loop.bandwidth_hz"]),
        )

    @classmethod
    def from_plant(cls, plant: Plant) -> MotorData:
        """The motor and drive data of `plant` (its loads are ignored)."""
        m, d = plant.motor, plant.drive
        return cls(m.J, m.kt, m.R, m.L, m.i_max, d.encoder_counts, d.dc_bus_v, d.current_loop_hz)

    def rigid_plant(self) -> Plant:
        """A plant of this motor alone (no load, no friction, no noise)."""
        return plant_from_dict(
            {
                "name": "motor-only",
                "motor": {"J": self.J, "kt": self.kt, "R": self.R, "L": self.L, "i_max": self.i_max},
                "drive": {
                    "current_loop_hz": self.current_loop_hz,
                    "encoder_counts": self.encoder_counts,
                    "dc_bus_v": self.dc_bus_v,
                },
            }
        )


def motor_only_response(motor: MotorData, f_hz: np.ndarray) -> np.ndarray:
    """G of the bare motor with this drive, (rad/s)/A, at `f_hz` (Hz).

    A rigid body with the drive's delays, current loop and back-EMF: the analytic
    ``drive_emulator.contract.model.plant_response`` of :meth:`MotorData.rigid_plant`.
    """
    return plant_response(motor.rigid_plant(), np.asarray(f_hz, dtype=float))


def gain_increase_effect(G: np.ndarray, G_motor: np.ndarray) -> np.ndarray:
    """H = G / G_motor: the compliant load's effect on the plant (1 for a rigid motor), complex."""
    return np.asarray(G) / np.asarray(G_motor)


def _lead(f_hz: np.ndarray, g: float, fZ: float, fP: float, DZ: float, DP: float) -> np.ndarray:
    s = 2j * np.pi * np.asarray(f_hz, dtype=float)
    wZ, wP = 2 * np.pi * fZ, 2 * np.pi * fP
    return g * (s * s + 2 * DZ * wZ * s + wZ * wZ) / (s * s + 2 * DP * wP * s + wP * wP)


@dataclass(frozen=True)
class LeadFit:
    """A second-order lead ``g (s^2 + 2 DZ wZ s + wZ^2) / (s^2 + 2 DP wP s + wP^2)`` fitted to H.

    Attributes
    ----------
    fZ, fP : float
        Zero (anti-resonance) and pole (resonance) frequency, Hz; fZ < fP for a lead.
    DZ, DP : float
        Damping of the zero and pole pair, 1.
    dc_gain_db : float
        20 log10(g wZ^2 / wP^2), dB: minus the gain drop.
    residual_db : float
        RMS log-magnitude residual over the fit band (bins used), dB.
    """

    fZ: float
    fP: float
    DZ: float
    DP: float
    dc_gain_db: float
    residual_db: float

    @property
    def hf_gain(self) -> float:
        """g, the high-frequency gain, 1."""
        return 10 ** (self.dc_gain_db / 20) * (self.fP / self.fZ) ** 2

    def response(self, f_hz: np.ndarray) -> np.ndarray:
        """The continuous lead at s = j 2 pi f, complex, for `f_hz` in Hz."""
        return _lead(f_hz, self.hf_gain, self.fZ, self.fP, self.DZ, self.DP)


def fit_lead(
    f_hz: np.ndarray,
    H: np.ndarray,
    coherence: np.ndarray | None = None,
    f_min_hz: float = 10.0,
    f_max_hz: float = 600.0,
    min_coherence: float = 0.8,
    flat_db: float = 1.5,
) -> LeadFit | None:
    """Least-squares fit of a second-order lead to the gain-increase effect H.

    Minimises the coherence-weighted residual of the complex logarithm, ``log H_model - log H``
    (log-magnitude and wrapped phase), with ``scipy.optimize.least_squares`` over ln g, ln fZ, ln fP,
    DZ, DP (bounds 1..1800 Hz, D in [0.005, 2]). Starts at the notch (min |H|) and the peak (max |H|)
    of the data, from a few damping guesses (lightly damped modes give narrow valleys of the cost).

    Parameters
    ----------
    f_hz : numpy.ndarray
        Bin frequencies, Hz.
    H : numpy.ndarray
        G / G_motor at those bins, complex.
    coherence : numpy.ndarray, optional
        Per-bin coherence 0..1 (weights); None: all 1.
    f_min_hz, f_max_hz : float
        Fit band, Hz.
    min_coherence : float
        Bins below are not used.
    flat_db : float
        If |H| varies by less than this over the band (peak to peak, dB), there is no compliant load.

    Returns
    -------
    LeadFit or None
        None when H is flat (no compliant load to compensate).

    Raises
    ------
    ValueError
        If fewer than 8 usable bins lie in the band.
    """
    f_hz = np.asarray(f_hz, dtype=float)
    H = np.asarray(H, dtype=complex)
    coh = np.ones(f_hz.shape) if coherence is None else np.asarray(coherence, dtype=float)
    use = (f_hz >= f_min_hz) & (f_hz <= f_max_hz) & (coh >= min_coherence) & np.isfinite(H) & (H != 0)
    if np.count_nonzero(use) < 8:
        raise ValueError(
            f"only {np.count_nonzero(use)} bins with coherence >= {min_coherence} in "
            f"{f_min_hz:g}..{f_max_hz:g} Hz; need at least 8 to fit a lead"
        )
    f, h, w = f_hz[use], H[use], np.sqrt(coh[use])
    mag_db = 20 * np.log10(np.abs(h))
    if np.ptp(mag_db) < flat_db:
        return None
    log_h = np.log(h)

    def residual(x: np.ndarray) -> np.ndarray:
        model = np.log(_lead(f, math.exp(x[0]), math.exp(x[1]), math.exp(x[2]), x[3], x[4]))
        d = model - log_h
        # Wrap the phase difference: log() branches may differ by 2 pi between model and data.
        return np.concatenate([w * d.real, w * np.angle(np.exp(1j * d.imag))])

    f_notch, f_peak = float(f[np.argmin(mag_db)]), float(f[np.argmax(mag_db)])
    if f_peak <= f_notch:  # not a lead-shaped response: start from a generic ratio
        f_peak = min(2.0 * f_notch, _F_BOUNDS_HZ[1])
    g0 = float(np.abs(h[-1]))  # the lead's high-frequency gain is what remains at the band's top
    lo = [-np.inf, math.log(_F_BOUNDS_HZ[0]), math.log(_F_BOUNDS_HZ[0]), _D_BOUNDS[0], _D_BOUNDS[0]]
    hi = [np.inf, math.log(_F_BOUNDS_HZ[1]), math.log(_F_BOUNDS_HZ[1]), _D_BOUNDS[1], _D_BOUNDS[1]]
    best = None
    for d0 in (0.02, 0.1, 0.4):
        x0 = [math.log(g0), math.log(f_notch), math.log(f_peak), d0, 2 * d0]
        x0 = np.clip(x0, np.array(lo) + 1e-9, np.array(hi) - 1e-9)
        sol = least_squares(residual, x0, bounds=(lo, hi), x_scale=[1.0, 0.1, 0.1, 0.05, 0.05])
        if best is None or sol.cost < best.cost:
            best = sol
    g, fZ, fP = math.exp(best.x[0]), math.exp(best.x[1]), math.exp(best.x[2])
    DZ, DP = float(best.x[3]), float(best.x[4])
    model_db = 20 * np.log10(np.abs(_lead(f, g, fZ, fP, DZ, DP)))
    return LeadFit(
        fZ=fZ,
        fP=fP,
        DZ=DZ,
        DP=DP,
        dc_gain_db=float(20 * np.log10(g * (fZ / fP) ** 2)),
        residual_db=float(np.sqrt(np.mean((model_db - mag_db) ** 2))),
    )


@dataclass(frozen=True)
class FilterChoice:
    """The lag filter to install.

    Attributes
    ----------
    order : str
        ``"none"``, ``"lag1"`` or ``"lag2"``.
    filter : FilterSpec or None
        The filter (None for ``"none"``).
    reason : str
        Why, with the gain drop (dB) and damping that decided it.
    """

    order: str
    filter: FilterSpec | None
    reason: str


def choose_lag_filter(
    fit: LeadFit | None, gain_drop_limit_db: float = 15.0, damping_limit: float = 0.1
) -> FilterChoice:
    """The paper's rule: first-order lag for a small gain drop and a well damped load, else second order.

    The filter is the inverse of the fitted lead: filter fZ = fit fP, filter fP = fit fZ (so fP < fZ,
    a lag), DZ = DP = 0.5; the DC gain is ignored (the filters have unity DC gain).

    Parameters
    ----------
    fit : LeadFit or None
        From :func:`fit_lead`; None (flat H, rigid load) gives ``"none"``.
    gain_drop_limit_db : float
        Gain drop -dc_gain_db below which a first-order lag suffices (paper: 15 dB).
    damping_limit : float
        "Well damped": the fitted anti-resonance damping DZ (the lighter of the two, paper eq. 9)
        at or above this, 1.

    Returns
    -------
    FilterChoice
    """
    if fit is None:
        return FilterChoice("none", None, "no compliant load: the gain-increase effect is flat")
    drop = -fit.dc_gain_db
    if drop <= 0.0 or fit.fP <= fit.fZ:
        return FilterChoice(
            "none",
            None,
            f"fitted response is not a lead (fZ {fit.fZ:.1f} Hz, fP {fit.fP:.1f} Hz, "
            f"gain drop {drop:.1f} dB)",
        )
    damped = min(fit.DZ, fit.DP) >= damping_limit
    order = "lag1" if drop < gain_drop_limit_db and damped else "lag2"
    lo, hi = _F_BOUNDS_HZ
    spec = FilterSpec(type=order, fZ=float(np.clip(fit.fP, lo, hi)), fP=float(np.clip(fit.fZ, lo, hi)))
    spec = spec.with_changes(DZ=0.5, DP=0.5)  # validates
    reason = (
        f"gain drop {drop:.1f} dB ({'<' if drop < gain_drop_limit_db else '>='} {gain_drop_limit_db:g} dB), "
        f"damping DZ {fit.DZ:.3f} ({'well' if damped else 'lightly'} damped, limit {damping_limit:g}): "
        f"{order} fZ {spec.fZ:.1f} Hz, fP {spec.fP:.1f} Hz"
    )
    return FilterChoice(order, spec, reason)


DesignFn = Callable[..., object]
"""``design_fn(f_hz, G, filters=..., peaking_db=..., coherence=...)`` returning an object with
``.L`` and ``.predicted.bandwidth_hz`` (e.g. ``tuner_host.pi_design.design_pi``)."""


def resonance_peaks(
    f_hz: np.ndarray,
    G: np.ndarray,
    coherence: np.ndarray | None,
    filters: Sequence[FilterSpec] = (),
    min_prominence_db: float = 3.0,
    min_coherence: float = MIN_COHERENCE,
) -> tuple[np.ndarray, np.ndarray]:
    """Resonances: the prominent local peaks of |G F| f (the rigid body's integrator divided out)
    over the bins with coherence >= `min_coherence`; their frequencies (Hz) and prominences (dB)."""
    coh = np.ones(f_hz.shape) if coherence is None else np.asarray(coherence, dtype=float)
    ok = coh >= min_coherence
    y = 20 * np.log10(np.abs(G[ok] * filter_chain_response(tuple(filters), f_hz[ok])) * f_hz[ok])
    peaks, properties = find_peaks(y, prominence=min_prominence_db)
    return f_hz[ok][peaks], properties["prominences"]


def propose_hf_filter(
    f_hz: np.ndarray,
    G: np.ndarray,
    coherence: np.ndarray | None,
    filters: Sequence[FilterSpec],
    design_fn: DesignFn,
    peaking_db: float = 1.0,
    min_prominence_db: float = 3.0,
    min_coherence: float = MIN_COHERENCE,
) -> FilterSpec | None:
    """A notch or a second-order low pass at a high-frequency resonance, if it widens the loop.

    Resonances are the prominent local peaks of |G F| f (the integrator of the rigid body divided
    out) over the coherent bins; those "well above the first" resonance (above 1.5 times the fZ of a
    lag filter in `filters`, which treats the first one; all peaks if there is none) are candidates.
    For each, a notch (fN at the peak, Dz 0.1, Dp 0.5) and a lowpass2 (fP at 0.8 times the peak,
    DP 0.7) are tried after `filters`. The best candidate is kept only if
    ``design_fn`` with it gives a bandwidth > 5 % higher at the same peaking limit, compared at the
    -2.5 dB point of |T| (clear of the grazing jumps of the -3 dB one, drive-model.md), and if the
    design stays stable with the filter's frequency detuned by +-15 % (a plant mode that moves must
    not break it).

    Parameters
    ----------
    f_hz : numpy.ndarray
        Bin frequencies, Hz, ascending.
    G : numpy.ndarray
        Measured plant, (rad/s)/A.
    coherence : numpy.ndarray or None
        Per-bin coherence (None: all reliable).
    filters : sequence of FilterSpec
        Filters already chosen (e.g. the lag filter).
    design_fn : callable
        The PI design, see :data:`DesignFn`.
    peaking_db : float
        Peaking limit max |T|, dB.

    Returns
    -------
    FilterSpec or None
    """
    f_hz = np.asarray(f_hz, dtype=float)
    G = np.asarray(G, dtype=complex)
    filters = tuple(filters)
    f_peaks, prominence = resonance_peaks(f_hz, G, coherence, filters, min_prominence_db, min_coherence)
    if f_peaks.size == 0:
        return None
    # The first resonance is the lag filter's business (its fZ is the fitted resonance fP).
    lag_fz = [spec.fZ for spec in filters if spec.type in ("lag1", "lag2")]
    above = f_peaks > 1.5 * max(lag_fz) if lag_fz else np.ones(f_peaks.shape, dtype=bool)
    if not above.any():
        return None

    def design(chain: tuple[FilterSpec, ...]):
        return design_fn(f_hz, G, filters=chain, peaking_db=peaking_db, coherence=coherence)

    base = design(filters)
    # Only a resonance that comes near 0 dB with the design's gains can limit the loop (noise makes
    # many small peaks far below it); of those, the most prominent few.
    loop_db = 20 * np.log10(np.abs(np.interp(f_peaks, f_hz, np.abs(base.L))))
    relevant = np.flatnonzero(above & (loop_db > _RELEVANT_LOOP_DB))
    candidates_hz = f_peaks[relevant[np.argsort(prominence[relevant])[::-1][:_MAX_CANDIDATES]]]
    best_bw, best = clear_bandwidth_bin(f_hz, base.L), None
    for fk in candidates_hz:
        trials = []
        if fk <= _F_BOUNDS_HZ[1]:
            trials.append(FilterSpec(type="notch", fN=float(fk), Dz=0.1, Dp=0.5))
        trials.append(FilterSpec(type="lowpass2", fP=float(min(0.8 * fk, _F_BOUNDS_HZ[1])), DP=0.7))
        for spec in trials:
            d = design((*filters, spec))
            bw = clear_bandwidth_bin(f_hz, d.L)
            if not (bw > 1.05 * best_bw) or not _robust(f_hz, G, d, spec, filters):
                continue
            best_bw, best = bw, spec
    return best


_RELEVANT_LOOP_DB = -15.0  # |L| at a resonance peak below this cannot touch the peaking oval
_MAX_CANDIDATES = 3


def _robust(f_hz: np.ndarray, G: np.ndarray, design, spec: FilterSpec, filters: tuple) -> bool:
    """Stable (positive margins) with `spec` detuned by +-15 % and the design's gains kept."""
    key = "fN" if spec.type == "notch" else "fP"
    for scale in (0.85, 1.15):
        detuned = spec.with_changes(**{key: min(getattr(spec, key) * scale, _F_BOUNDS_HZ[1])})
        L = pi_response(design.Kp, design.Tn, f_hz) * filter_chain_response((*filters, detuned), f_hz) * G
        m = loop_metrics(f_hz, L)
        if not (m.gain_margin_db > 0 and m.phase_margin_deg > 0):
            return False
    return True
