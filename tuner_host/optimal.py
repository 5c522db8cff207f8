"""A joint optimisation of the filter slots and the PI on the measured G (one step past the paper).

The paper's procedure is sequential: the lag filter from the lead fit, then the PI by the peaking
oval. Here the filter parameters are searched jointly, the PI for each candidate chain still by the
peaking oval (``design_pi``: the largest gain with max |T| <= Mp), so that the search is over the
filters only and every candidate keeps the peaking limit on the nominal data by construction.

The objective is the bandwidth at the -2.5 dB point of |T| (drive-model.md: the -3 dB one jumps where
|T| grazes it); the -3 dB bandwidth is reported. A candidate counts only if it is robust: on the
measured G reshaped for +-20 % load inertia and coupling stiffness (``robustness.plant_variants``)
every loop is stable by the Nyquist count and its peaking stays within 1 dB of the target. A
candidate that is not is given the largest Kp (Tn kept) for which it is.

Candidates without the integral (the oval leaves no room for it) are not accepted.

Chains searched (two of the four slots at most, the others stay free for the user):
the paper's chain as it is; none; lag2; notch; lowpass2; lag2 + notch; lag2 + lowpass2. Continuous
parameters by bounded Nelder-Mead in log-frequency and damping, from the paper's values and the
resonance peaks of the measured G.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import minimize

from drive_emulator.contract.filters import FilterSpec
from drive_emulator.contract.timing import TS_V

from .fit import LeadFit, resonance_peaks
from .metrics import clear_bandwidth, peak_db
from .pi_design import PIDesign, design_pi, rescaled
from .report_json import OptimiserRow, filter_json
from .robustness import PlantVariant, Robustness, assess
from .stability import nyquist

__all__ = ["OptimalResult", "optimise", "robust_design"]

_F_LO, _F_HI = 1.0, 1800.0
_MAX_EVALUATIONS = 25  # per chain; each is one PI design (~15 ms on the search grid)


@dataclass(frozen=True)
class Candidate:
    """One evaluated filter chain."""

    chain: str
    design: PIDesign
    robustness: Robustness
    clear_bandwidth_hz: float
    kp_reduced: bool


def robust_design(
    f_hz: np.ndarray,
    G: np.ndarray,
    filters: Sequence[FilterSpec],
    peaking_db: float,
    coherence: np.ndarray | None,
    variants: tuple[PlantVariant, ...],
) -> tuple[PIDesign, Robustness, bool]:
    """The peaking-oval PI for `filters`, made robust if it is not: Kp lower and Tn longer by the same
    factor (the loop's shape kept, its crossover lower), bisected to the largest robust factor.

    Returns the design (predicted on the nominal G), its robustness and whether it was lowered.
    Raises ValueError if no factor down to 1/100 is robust.
    """
    design = design_pi(f_hz, G, tuple(filters), peaking_db, coherence)
    robustness = assess(f_hz, variants, design, coherence)
    if robustness.holds(peaking_db):
        return design, robustness, False
    ok = np.ones(f_hz.shape, bool) if coherence is None else np.asarray(coherence) >= 0.5

    def lowered(scale: float) -> PIDesign:
        candidate = rescaled(design, f_hz, G, scale, 1 / scale)
        metrics = dataclasses.replace(candidate.predicted, peaking_db=peak_db(candidate.L, ok))
        return dataclasses.replace(candidate, predicted=metrics)

    def robust(candidate: PIDesign) -> bool:
        return candidate.predicted.peaking_db <= peaking_db + 1e-3 and assess(
            f_hz, variants, candidate, coherence
        ).holds(peaking_db)

    lo, hi = 1e-2, 1.0  # scale: lo robust (checked), hi not
    if not robust(lowered(lo)):
        raise ValueError("no robust gain for this filter chain")
    while hi / lo > 1.02:
        mid = math.sqrt(lo * hi)
        if robust(lowered(mid)):
            lo = mid
        else:
            hi = mid
    design = lowered(lo)
    return design, assess(f_hz, variants, design, coherence), True


@dataclass(frozen=True)
class OptimalResult:
    """The best robust candidate and what was tried.

    Attributes
    ----------
    best : Candidate
    paper : Candidate or None
        The paper's chain as evaluated here (None if it has no robust Kp).
    tried : list of dict
        One row per chain: its best filters, bandwidths, robustness, evaluations.
    """

    best: Candidate
    paper: Candidate | None
    tried: list[dict] = field(default_factory=list)


def _resonances_hz(
    f_hz: np.ndarray, G: np.ndarray, coherence: np.ndarray | None, limit: int = 2
) -> list[float]:
    """The `limit` most prominent resonances of the measured G inside the filters' range, Hz."""
    f_peaks, prominence = resonance_peaks(f_hz, G, coherence)
    return [float(f) for f in f_peaks[np.argsort(prominence)[::-1][:limit]] if _F_LO < f < _F_HI]


# Each chain: a builder from a parameter vector, the start vector, and the bounds.
_Builder = Callable[[np.ndarray], tuple[FilterSpec, ...]]


def _lag2(x: np.ndarray) -> FilterSpec:
    fz, fp = math.exp(x[0]), math.exp(x[1])
    fz, fp = max(fz, fp * 1.01), min(fp, fz / 1.01)
    return FilterSpec(type="lag2", fZ=fz, fP=fp, DZ=float(x[2]), DP=float(x[3]))


def _notch(x: np.ndarray) -> FilterSpec:
    dz, dp = float(x[1]), float(x[2])
    return FilterSpec(type="notch", fN=math.exp(x[0]), Dz=min(dz, 0.9 * dp), Dp=dp)


def _lowpass2(x: np.ndarray) -> FilterSpec:
    return FilterSpec(type="lowpass2", fP=math.exp(x[0]), DP=float(x[1]))


_LAG2_BOUNDS = [(math.log(_F_LO), math.log(_F_HI))] * 2 + [(0.2, 1.5), (0.2, 1.5)]
_NOTCH_BOUNDS = [(math.log(20.0), math.log(_F_HI)), (0.02, 0.5), (0.2, 1.0)]
_LOWPASS_BOUNDS = [(math.log(50.0), math.log(_F_HI)), (0.4, 1.5)]


def _chains(
    paper_filters: tuple[FilterSpec, ...], lead: LeadFit | None, resonances: list[float]
) -> list[tuple[str, _Builder, np.ndarray, list]]:
    lag = next((s for s in paper_filters if s.type in ("lag1", "lag2")), None)
    if lag is not None:
        lag_x = [math.log(lag.fZ), math.log(lag.fP), 0.5, 0.5]
    elif lead is not None and lead.fP > lead.fZ:
        lag_x = [math.log(lead.fP), math.log(lead.fZ), 0.5, 0.5]
    else:
        lag_x = None
    lag_fz = math.exp(lag_x[0]) if lag_x else 0.0
    high = [f for f in resonances if f > 1.5 * lag_fz] or resonances
    f_res = high[0] if high else 0.8 / (2 * TS_V)  # 0.8 of the Nyquist frequency
    notch_x = [math.log(min(f_res, _F_HI)), 0.1, 0.5]
    lowpass_x = [math.log(min(0.8 * f_res, _F_HI)), 0.7]
    alone = [
        ("notch", lambda x: (_notch(x),), np.array(notch_x), _NOTCH_BOUNDS),
        ("lowpass2", lambda x: (_lowpass2(x),), np.array(lowpass_x), _LOWPASS_BOUNDS),
    ]
    if lag_x is None:
        return alone
    return alone + [
        ("lag2", lambda x: (_lag2(x),), np.array(lag_x), _LAG2_BOUNDS),
        (
            "lag2+notch",
            lambda x: (_lag2(x[:4]), _notch(x[4:])),
            np.array(lag_x + notch_x),
            _LAG2_BOUNDS + _NOTCH_BOUNDS,
        ),
        (
            "lag2+lowpass2",
            lambda x: (_lag2(x[:4]), _lowpass2(x[4:])),
            np.array(lag_x + lowpass_x),
            _LAG2_BOUNDS + _LOWPASS_BOUNDS,
        ),
    ]


def _initial_simplex(x0: np.ndarray, bounds: list) -> np.ndarray:
    """x0 and one vertex per coordinate: +-20 % in frequency (log), +-0.15 in damping, inside bounds."""
    simplex = [x0]
    for i, (lo, hi) in enumerate(bounds):
        step = 0.2 if lo < 0 or hi > 3 else 0.15  # log-frequency coordinates have wide bounds
        vertex = x0.copy()
        vertex[i] = x0[i] + step if x0[i] + step <= hi else x0[i] - step
        simplex.append(vertex)
    return np.clip(np.array(simplex), [b[0] for b in bounds], [b[1] for b in bounds])


def optimise(
    f_hz: np.ndarray,
    G: np.ndarray,
    coherence: np.ndarray | None,
    lead: LeadFit | None,
    peaking_db: float,
    paper: PIDesign,
    variants: tuple[PlantVariant, ...],
    progress: Callable[[float], None] | None = None,
) -> OptimalResult:
    """The robust filter chain and PI with the widest clear bandwidth on the measured G.

    Parameters
    ----------
    f_hz, G, coherence
        The measured plant at the excited bins.
    lead : LeadFit or None
        The lead fit (starting values of the lag filter).
    peaking_db : float
        Mp, dB.
    paper : PIDesign
        The paper's procedure's design on the same data (its chain is a candidate as it is).
    variants : tuple of PlantVariant
        The plants the result must stay robust on.
    progress : callable, optional
        Called with the share done, 0..1.

    Returns
    -------
    OptimalResult
        ``best`` is never narrower (clear bandwidth) than the paper's chain when that is robust.
    """
    f_hz = np.asarray(f_hz, dtype=float)
    G = np.asarray(G, dtype=complex)
    # The search runs on at most about 512 bins (every other one of an 11-bit grid); each chain's best
    # is then judged on all of them.
    search = slice(None, None, max(2, f_hz.size // 512))
    coarse = (
        f_hz[search],
        G[search],
        None if coherence is None else np.asarray(coherence)[search],
        tuple(PlantVariant(v.name, v.G[search]) for v in variants),
    )
    full = (f_hz, G, coherence, variants)

    def evaluate(chain: str, filters: tuple[FilterSpec, ...], grid: tuple = full) -> Candidate | None:
        f, g, coh, plants = grid
        try:
            design, robustness, reduced = robust_design(f, g, filters, peaking_db, coh, plants)
        except ValueError:
            return None
        # a velocity loop without its integral is no tuning (steady-state error under load)
        if design.Tn <= 0 or not nyquist(f, design.L, 2).stable:
            return None
        return Candidate(chain, design, robustness, clear_bandwidth(f, design.L), reduced)

    candidates: list[Candidate] = []
    tried: list[dict] = []
    paper_candidate = evaluate("paper", paper.filters)
    for c in (paper_candidate, evaluate("none", ())):
        if c is not None:
            candidates.append(c)
            tried.append(_row(c, 1))
    chains = _chains(paper.filters, lead, _resonances_hz(f_hz, G, coherence))
    for n, (name, build, x0, bounds) in enumerate(chains):
        best_x: list = []
        evaluations = [0]

        def cost(
            x: np.ndarray, name=name, build=build, bounds=bounds, best_x=best_x, evaluations=evaluations
        ):
            evaluations[0] += 1
            x = np.clip(x, [b[0] for b in bounds], [b[1] for b in bounds])
            try:
                filters = build(x)
            except ValueError:  # outside a filter's valid range
                return 0.0
            candidate = evaluate(name, filters, coarse)
            if candidate is None:
                return 0.0
            if not best_x or candidate.clear_bandwidth_hz > best_x[1]:
                best_x[:] = [filters, candidate.clear_bandwidth_hz]
            return -candidate.clear_bandwidth_hz

        minimize(
            cost,
            x0,
            method="Nelder-Mead",
            bounds=bounds,
            options={
                "initial_simplex": _initial_simplex(x0, bounds),
                "maxfev": _MAX_EVALUATIONS,
                "xatol": 1e-3,
                "fatol": 0.05,
            },
        )
        judged = evaluate(name, best_x[0]) if best_x else None
        if judged is not None:
            candidates.append(judged)
            tried.append(_row(judged, evaluations[0]))
        if progress is not None:
            progress((n + 1) / len(chains))
    if not candidates:
        raise ValueError("no filter chain has a robust PI on this data")
    best = max(candidates, key=lambda c: c.clear_bandwidth_hz)
    return OptimalResult(best, paper_candidate, tried)


def _row(candidate: Candidate, evaluations: int) -> OptimiserRow:
    return {
        "chain": candidate.chain,
        "filters": [filter_json(s) for s in candidate.design.filters],
        "Kp": candidate.design.Kp,
        "Tn": candidate.design.Tn,
        "bandwidth_hz": candidate.design.predicted.bandwidth_hz,
        "clear_bandwidth_hz": candidate.clear_bandwidth_hz,
        "peaking_db": candidate.design.predicted.peaking_db,
        "robust_worst_peaking_db": candidate.robustness.worst_peaking_db,
        "kp_lowered_for_robustness": candidate.kp_reduced,
        "evaluations": evaluations,
    }
