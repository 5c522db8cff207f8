"""``robust``, the default: the widest tuning that keeps the robustness rule on the measured plant and
its variants, by a global search (``tuner_host.search``) over several filter structures.

The design is made on the measured G (the bins with coherence >= ``MIN_COHERENCE`` bound the peaking,
every bin carries the Nyquist count) and on the problem's plant variants (load inertia and stiffness
varied), under the rule of ``tuner_host.robustness``: nominal max |T| <= target, every variant stable
and within ``PEAKING_SLACK_DB`` of the target, the integral corner at least ``MIN_INTEGRAL_SHARE`` x
the crossover, filter dampings >= ``MIN_FILTER_DAMPING``, no filter boost above the crossover.

Structures tried, smallest first, each seeded with the winners of the smaller ones it contains: the
PI alone; one lag2 (its corners and dampings free, it covers notch- and low-pass-like shapes as well
as the lag that cancels a gain increase, and has the largest budget); a lag2 with a notch or a
low pass; and, when the measured G shows two resonances or more, two lag2 sections (one per mode).
The widest feasible design is kept, its bandwidth read ``BANDWIDTH_MARGIN_DB`` above -3 dB (so that a
|T| grazing -3 dB does not count what follows), and its filters' boost above the crossover checked
again on a grid 8 times as dense as the bins (``dense_boost_db``).

The global stage and the refinement run on a subset of the bins (``search.search_bins``: thinned in
log f, finer near a resonance or dip; the bins where the refined design peaks between them are added),
then each structure's winner is moved to its gain edge and judged on all bins. A structure whose
global stage ends below ``search.RIVAL_SHARE`` of the widest design found so far is not refined.
Budgets are counts of generations and designs, so a replay computes the same design.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable

import numpy as np

from drive_emulator.contract.model import filter_chain_response

from ..frf import MIN_COHERENCE
from ..metrics import peak_db
from ..pi_design import PIDesign, predict
from ..rule import MAX_FILTER_BOOST_DB, MIN_INTEGRAL_SHARE
from ..search import SearchBudget, SearchResult, search, search_bins
from . import StrategyResult, TuningProblem

__all__ = ["RobustStrategy", "structures_for"]

BUDGET = SearchBudget(
    population=24, generations=10, seeds=(0,), refine_iterations=20, polish_seeds=3, polish_iterations=8
)
"""Per structure, on the thinned bins (then moved to the gain edge on all of them)."""
LAG2_BUDGET = SearchBudget(
    population=32, generations=40, seeds=(0, 1), refine_iterations=30, polish_seeds=4, polish_iterations=10
)
"""For the single lag2, the structure that most often wins and that the larger ones start from."""
BANDWIDTH_MARGIN_DB = 0.25
"""The search maximises the bandwidth read where |T| first falls through -3 dB + this: a |T| that dips
to within a few hundredths of a dB of -3 dB and rises again (a wide notch above the crossover does that)
would count the plateau after the dip as bandwidth, and the verification, a tenth of a dB off, reads
the dip (the rigid motor: 811 Hz predicted, 322 Hz verified). The reported bandwidth is still the -3 dB
one."""
BIN_MARGIN_DB = 0.01
"""The design keeps every peaking limit by this much on the bins: a peak of |T| with half-power
width w read at bins df apart may rise between them by up to 10 log10(1 + (df / w)^2), which is
under 0.01 dB for w >= 22 df (a T whose peaking is a few dB, at a crossover of tens of bins)."""


def dense_boost_db(f_hz: np.ndarray, result: SearchResult, oversampling: int = 8) -> float:
    """The filter chain's largest gain above the crossover, dB, on a grid `oversampling` times as dense
    as the bins (log-spaced from the crossover to the highest bin); 0 without filters."""
    if not result.filters:
        return 0.0
    f = np.geomspace(result.crossover_hz, f_hz[-1], oversampling * f_hz.size)
    return float(20 * np.log10(np.max(np.abs(filter_chain_response(result.filters, f)))))


def structures_for(resonances: int) -> tuple[tuple[str, ...], ...]:
    """The filter structures to search, smallest first, for a plant with `resonances` prominent
    resonance peaks in its measured G. A lag2 with free corners and dampings also takes the shapes of
    a notch or a low pass, so those come only as a second slot."""
    structures: list[tuple[str, ...]] = [(), ("lag2",), ("lag2", "notch"), ("lag2", "lowpass2")]
    if resonances >= 2:
        structures.append(("lag2", "lag2"))
    return tuple(structures)


def _contained(small: tuple[str, ...], big: tuple[str, ...]) -> bool:
    """Every kind of `small` is in `big` as often (so `big` can reproduce a design of `small`)."""
    return all(small.count(kind) <= big.count(kind) for kind in set(small))


def _resonance_count(f_hz: np.ndarray, G: np.ndarray, trusted: np.ndarray) -> int:
    from scipy.signal import find_peaks

    y = 20 * np.log10(np.abs(G[trusted]) * f_hz[trusted])
    peaks, _ = find_peaks(y, prominence=3.0)
    return int(peaks.size)


class RobustStrategy:
    """The widest PI and filters that keep the robustness rule on the varied plants (a global search)."""

    name = "robust"

    def design(
        self, problem: TuningProblem, progress: Callable[[float], None] | None = None
    ) -> StrategyResult:
        if not problem.variants:
            # the rule is judged on the variants: without them no design can be called robust
            raise ValueError(
                "the robust strategy needs the plant variants of a mechanics model of G, and no chain "
                "fits the measurement; tune with --strategy paper"
            )
        start = time.thread_time()
        f = np.asarray(problem.f_hz, dtype=float)
        G = np.asarray(problem.G, dtype=complex)
        trusted = np.asarray(problem.coherence, dtype=float) >= MIN_COHERENCE
        plants = np.vstack([G, *(v.G for v in problem.variants)])
        mask = search_bins(f, plants)
        structures = structures_for(_resonance_count(f, G, trusted))
        target_db = problem.peaking_db - BIN_MARGIN_DB
        results: list[SearchResult] = []
        for k, structure in enumerate(structures):
            earlier = [r for r in results if _contained(r.structure, structure)]
            budget = LAG2_BUDGET if structure == ("lag2",) else BUDGET
            rival = max((r.design_bandwidth_hz for r in results if r.feasible), default=0.0)
            results.append(
                search(
                    f,
                    plants,
                    structure,
                    target_db,
                    trusted,
                    budget,
                    mask,
                    earlier,
                    rival,
                    BANDWIDTH_MARGIN_DB,
                )
            )
            if progress is not None:
                progress((k + 1) / len(structures))
        feasible = [r for r in results if r.feasible]
        if not feasible:
            raise ValueError(
                "no design of the PI and filters keeps the robustness rule on the measured plant and its "
                "variants (least violation "
                f"{min(r.violation for r in results):.3g})"
            )
        # the boost is read on the bins; between them a lightly damped filter may rise over the limit
        feasible = [r for r in feasible if dense_boost_db(f, r) <= MAX_FILTER_BOOST_DB + 1e-3]
        if not feasible:
            raise ValueError("every design found boosts the gain above the crossover between the bins")
        best = max(feasible, key=lambda r: r.design_bandwidth_hz)
        L, metrics = predict(f, G, best.Kp, best.Tn, best.filters)
        metrics = dataclasses.replace(metrics, peaking_db=peak_db(L, trusted))
        design = PIDesign(best.Kp, best.Tn, best.filters, L, metrics, best.Kp)
        seconds = time.thread_time() - start
        worst = int(np.argmax(best.peaking_db[1:])) + 1 if best.peaking_db.size > 1 else 0
        variant_name = problem.variants[worst - 1].name if worst else "-"
        corner_hz = 1 / (2 * math.pi * best.Tn)
        notes = (
            f"robust: {' + '.join(('PI', *best.structure))} chosen of {len(structures)} structures "
            f"({sum(r.evaluations for r in results)} designs evaluated in {seconds:.2f} s); predicted "
            f"bandwidth {best.bandwidth_hz:.1f} Hz",
            f"robust: worst variant peaking {best.peaking_db[worst]:.2f} dB ({variant_name}), nominal "
            f"{best.peaking_db[0]:.2f} dB; integral corner {corner_hz:.1f} Hz = "
            f"{best.integral_share:.2f} x the crossover {best.crossover_hz:.1f} Hz (rule: >= "
            f"{MIN_INTEGRAL_SHARE:g})",
        )
        details = {
            "robust": {
                "chosen": list(best.structure),
                "search_bins": int(mask.sum()),
                "bins": int(f.size),
                "evaluations": sum(r.evaluations for r in results),
                "search_s": seconds,
                "structures": [r.as_dict() for r in results],
            }
        }
        return StrategyResult(design, notes, details)
