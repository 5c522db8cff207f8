"""``paper``: Krah 2004's sequential procedure (steps 3 and 4), kept for comparison.

The gain-increase effect H = G / G_motor and its lead fit; the lag filter by the paper's rule (the
fitted lead installed inverted); a notch or low pass where a high-frequency resonance still limits;
the PI by the peaking oval.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

from drive_emulator.contract.filters import FilterSpec

from ..fit import (
    FilterChoice,
    LeadFit,
    choose_lag_filter,
    fit_lead,
    gain_increase_effect,
    motor_only_response,
    propose_hf_filter,
)
from ..pi_design import design_pi
from ..report_json import filter_json
from ..robustness import assess
from . import StrategyResult, TuningProblem

__all__ = ["PaperAnalysis", "PaperResult", "PaperStrategy"]


@dataclass(frozen=True)
class PaperAnalysis:
    """The paper's analysis of G, which the report shows (fit table, lead fit of H).

    Attributes
    ----------
    lead : LeadFit or None
        The lead fitted to H (None: nothing to fit, a rigid load).
    choice : FilterChoice
        The lag filter by the paper's rule and why.
    hf_filter : FilterSpec or None
        The notch / low pass for a high-frequency resonance, if one was needed.
    """

    lead: LeadFit | None
    choice: FilterChoice
    hf_filter: FilterSpec | None


@dataclass(frozen=True)
class PaperResult(StrategyResult):
    """The paper's design and its analysis."""

    analysis: PaperAnalysis = field(kw_only=True)


class PaperStrategy:
    """Krah 2004's procedure: lead fit of the gain-increase effect, lag filter, hf filter, PI by the oval."""

    name = "paper"

    def design(self, problem: TuningProblem, progress: Callable[[float], None] | None = None) -> PaperResult:
        f, G, coherence = problem.f_hz, problem.G, problem.coherence
        lead = fit_lead(f, gain_increase_effect(G, motor_only_response(problem.motor, f)), coherence)
        choice = choose_lag_filter(lead)
        filters: list[FilterSpec] = [choice.filter] if choice.filter is not None else []
        hf = propose_hf_filter(f, G, coherence, tuple(filters), design_pi, problem.peaking_db)
        if hf is not None:
            filters.append(hf)
        design = design_pi(f, G, tuple(filters), problem.peaking_db, coherence)
        notes = [f"filter choice: {choice.order} ({choice.reason})"]
        if hf is not None:
            notes.append(f"the paper's procedure adds a {hf.type} for a high-frequency resonance")
        details = {
            "paper": {
                "filters": [filter_json(s) for s in design.filters],
                "Kp": design.Kp,
                "Tn": design.Tn,
                "predicted": design.predicted.as_dict(),
                "robustness": assess(f, problem.variants, design, coherence).as_dict(),
            }
        }
        return PaperResult(design, tuple(notes), details, analysis=PaperAnalysis(lead, choice, hf))
