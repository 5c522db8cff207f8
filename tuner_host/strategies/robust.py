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
The widest feasible design is kept.

The global stage runs on a subset of the bins (``search.search_bins``: thinned in log f, every bin
near a resonance or dip kept), each structure's winner is judged and refined on all bins. Budgets are
counts of generations and designs, so a replay computes the same design.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable

import numpy as np

from ..frf import MIN_COHERENCE
from ..metrics import peak_db
from ..pi_design import PIDesign, predict
from ..rule import MIN_INTEGRAL_SHARE
from ..search import SearchBudget, SearchResult, search, search_bins
from . import StrategyResult, TuningProblem

__all__ = ["RobustStrategy", "structures_for"]

"""Bins below this coherence do not bound the peaking (unreliable data)."""
BUDGET = SearchBudget(population=24, generations=25, seeds=(0,), refine_iterations=20)
"""Per structure, on the thinned bins (then refined on all of them)."""
LAG2_BUDGET = SearchBudget(population=32, generations=40, seeds=(0, 1), refine_iterations=40)
"""For the single lag2, the structure that most often wins and that the larger ones start from."""
BIN_MARGIN_DB = 0.01
"""The design keeps every peaking limit by this much on the bins: a peak of |T| with half-power
width w read at bins df apart may rise between them by up to 10 log10(1 + (df / w)^2), which is
under 0.01 dB for w >= 22 df (a T whose peaking is a few dB, at a crossover of tens of bins)."""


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
            results.append(search(f, plants, structure, target_db, trusted, budget, mask, earlier))
            if progress is not None:
                progress((k + 1) / len(structures))
        feasible = [r for r in results if r.feasible]
        if not feasible:
            raise ValueError(
                "no design of the PI and filters keeps the robustness rule on the measured plant and its "
                "variants (least violation "
                f"{min(r.violation for r in results):.3g})"
            )
        best = max(feasible, key=lambda r: r.bandwidth_hz)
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
