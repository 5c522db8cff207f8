"""The tuning strategies: each one module behind one interface.

A strategy gets the measured plant and what the drive knows (:class:`TuningProblem`) and returns a
controller design with its notes and report details (:class:`StrategyResult`). The procedure
(``procedure.plan_tuning``) builds the problem, calls the chosen strategy only, and assesses its design
on the plant variants; the session, the replay and the CLI pick strategies by name from
:data:`STRATEGIES`.

Units: frequencies in Hz, G in (rad/s)/A, peaking in dB.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

if TYPE_CHECKING:
    from ..fit import MotorData
    from ..mechanics import MechanicsFit
    from ..pi_design import PIDesign
    from ..robustness import PlantVariant

__all__ = ["DEFAULT_STRATEGY", "STRATEGIES", "Strategy", "StrategyResult", "TuningProblem"]


@dataclass(frozen=True)
class TuningProblem:
    """What every strategy designs from.

    Attributes
    ----------
    f_hz : numpy.ndarray
        Bin frequencies, Hz, ascending.
    G : numpy.ndarray
        Measured plant (L / Kp while measuring), (rad/s)/A.
    coherence : numpy.ndarray
        Per-bin coherence of the measurement.
    motor : MotorData
        The drive's motor and current-loop data.
    peaking_db : float
        Target max |T|, dB.
    mechanics : MechanicsFit or None
        The two- or three-mass model fitted to G (None where no fit was made).
    variants : tuple of PlantVariant
        The plants the robustness rule is checked on (load inertia and stiffness varied).
    """

    f_hz: np.ndarray
    G: np.ndarray
    coherence: np.ndarray
    motor: MotorData
    peaking_db: float
    mechanics: MechanicsFit | None
    variants: tuple[PlantVariant, ...]


@dataclass(frozen=True)
class StrategyResult:
    """A strategy's design.

    Attributes
    ----------
    design : PIDesign
        Kp, Tn, filters and the prediction on the measured G.
    notes : tuple of str
        Lines for the session's messages.
    details : dict
        JSON-ready decisions, merged into report.json's ``strategy`` section.
    """

    design: PIDesign
    notes: tuple[str, ...] = ()
    details: dict[str, Any] = field(default_factory=dict)


class Strategy(Protocol):
    """A tuning strategy; the first line of its class docstring is its one-line description (CLI help)."""

    name: str

    def design(
        self, problem: TuningProblem, progress: Callable[[float], None] | None = None
    ) -> StrategyResult: ...


# The strategy modules import the types above, so they are imported after them.
from .inertia import InertiaStrategy  # noqa: E402
from .paper import PaperStrategy  # noqa: E402
from .robust import RobustStrategy  # noqa: E402

STRATEGIES: dict[str, Strategy] = {s.name: s for s in (RobustStrategy(), PaperStrategy(), InertiaStrategy())}
"""Every strategy by its name."""
DEFAULT_STRATEGY = "robust"
"""The strategy a session uses unless told otherwise."""
