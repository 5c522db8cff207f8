"""``inertia``: the baseline most drives ship -- the total inertia from the low-frequency part of G and
a rigid-body rule, no filters (the maths in ``tuner_host.inertia``)."""

from __future__ import annotations

from collections.abc import Callable

from ..inertia import estimate_inertia, inertia_design
from . import StrategyResult, TuningProblem

__all__ = ["InertiaStrategy"]


class InertiaStrategy:
    """The total inertia and a rigid-body rule with a stability guard, no filters (a vendor's baseline)."""

    name = "inertia"

    def design(
        self, problem: TuningProblem, progress: Callable[[float], None] | None = None
    ) -> StrategyResult:
        f, G, motor = problem.f_hz, problem.G, problem.motor
        estimate = estimate_inertia(f, G, problem.coherence, motor)
        design, rigid, steps = inertia_design(f, G, motor, estimate, problem.peaking_db)
        note = (
            f"inertia: J_total {estimate.J_total:.3g} kg m^2 ({estimate.ratio:.2f} x the motor's) from "
            f"{estimate.bins} bins {estimate.band_hz[0]:.1f}-{estimate.band_hz[1]:.1f} Hz; rigid-body rule "
            f"Kp {rigid.Kp:.4g}, Tn {rigid.Tn * 1e3:.2f} ms"
            + (f"; stability guard lowered the stiffness by {steps} dB" if steps else "")
        )
        details = {
            "inertia": {
                **estimate.as_dict(),
                "rule": {"Kp": rigid.Kp, "Tn": rigid.Tn, "rigid_model": rigid.predicted.as_dict()},
                "guard_steps_db": steps,
            }
        }
        return StrategyResult(design, (note,), details)
