"""The verification loop: measure the written design, judge it, back off, at most a few times.

One loop for the live session and the replay: ``VerificationLoop`` holds no bus and no log. It says
which design to verify next (``design``) and at what amplitude (``verification_amplitude``); it is told
what the verification measured (``record``: the measured loop, or ``LimitHit`` when the excitation
ended early) and decides. The live session (``session``) feeds it the measurements it takes over the
bus, the replay (``replay``) the ones the session's log holds, so the two make the same decisions by
construction.

The rules (drive-model.md, "The paper's procedure", step 6):

* a verification passes when the measured loop looks stable (``procedure.looks_stable``) and its
  peaking exceeds the target by at most ``MAX_PEAKING_EXCESS_DB``;
* a verification whose excitation hit the current or velocity limit failed (a loop far off its
  prediction: an oscillation);
* after a failure Kp goes down by ``BACK_OFF_DB`` (the ``inertia`` strategy lowers its stiffness one
  step: Kp down and Tn up by ``inertia.STEP_DB``), predicted again on the measured G;
* after ``VERIFY_ATTEMPTS`` failures (``INERTIA_ATTEMPTS`` for ``inertia``) the loop gives up.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from scipy.stats import norm

from drive_emulator.contract.model import closed_loop_response, filter_chain_response
from drive_emulator.contract.timing import TS_V

from .fit import MotorData
from .frf import LoopMeasurement
from .inertia import stiffness_step
from .metrics import LoopMetrics, loop_metrics, peak_db
from .pi_design import PIDesign, rescaled
from .procedure import looks_stable
from .stability import integrators

if TYPE_CHECKING:
    from .procedure import TuningPlan

VERIFY_ATTEMPTS = 3  # verifications (each after a back-off) before the session rolls back
INERTIA_ATTEMPTS = 6  # the inertia baseline steps its stiffness down like a vendor's tuner
MAX_PEAKING_EXCESS_DB = 0.5  # verified peaking above the target by more than this: back off
CONFIDENCE_PERCENT = 95.0  # the verified peaking is at least what it reads with this certainty
BACK_OFF_DB = 1.0  # Kp step of a back-off (the inertia strategy steps its stiffness by inertia.STEP_DB)

AMPLITUDE_QUANTUM = 1.0 / 64.0
"""Excitation amplitudes are multiples of this, exactly representable in REAL32: host and drive agree."""
VOLTAGE_SHARE = 0.6  # share of the current loop's voltage clamp a verification's current step may use


def quantise_amplitude(amplitude: float) -> float:
    """`amplitude` (rad/s) on the ``AMPLITUDE_QUANTUM`` grid, at least one quantum."""
    return max(AMPLITUDE_QUANTUM, round(amplitude / AMPLITUDE_QUANTUM) * AMPLITUDE_QUANTUM)


def verification_slew_bound(motor: MotorData, result: PIDesign) -> float:
    """Largest PRBS amplitude at the velocity command, rad/s, whose current steps stay linear.

    A PRBS edge moves the velocity error by twice the amplitude, and the current command by Kp times
    that through the filters' high-frequency gain (from -i to +i: twice the current peak). The current
    PI (its gain 2 pi f_c L, as the drive designs it) asks for that step times its gain in volts; past
    the clamp dc_bus / sqrt(3) the current slews instead and the measured loop is no longer the linear
    one. The bound keeps the step within `VOLTAGE_SHARE` of the clamp.
    """
    kp_current = 2 * math.pi * motor.current_loop_hz * motor.L
    v_clamp = motor.dc_bus_v / math.sqrt(3)
    f_high = np.linspace(0.25 / TS_V, 0.5 / TS_V, 64)
    hf_gain = float(np.max(np.abs(filter_chain_response(result.filters, f_high))))
    return VOLTAGE_SHARE * v_clamp / (kp_current * 2 * 2 * result.Kp * max(hf_gain, 1e-6))


def verification_amplitude(
    design: PIDesign,
    amplitude: float,
    current_share: float,
    current_limit: float,
    motor: MotorData,
    preload_current: float | None = None,
) -> float:
    """The PRBS amplitude (rad/s) that verifies `design`: the open-loop measurement's `amplitude`,
    unless the design's higher gain would draw more than `current_share` of `current_limit` (A) from
    it, or more than the friction current that keeps the coupling preloaded in motion
    (`preload_current`, A; ``procedure.linear_amplitude``), or its current steps would run the current
    loop into its voltage clamp."""
    peak_a = current_share * current_limit
    if preload_current is not None:
        peak_a = min(peak_a, preload_current)
    return quantise_amplitude(
        min(amplitude, peak_a / (2 * design.Kp), verification_slew_bound(motor, design))
    )


@dataclass(frozen=True)
class Verdict:
    """What a verification's measured loop says: accepted or not, its metrics, why in words."""

    accepted: bool
    metrics: LoopMetrics
    message: str


def certain_peaking_db(measurement: LoopMeasurement) -> float:
    """The largest |T| that the measurement shows with ``CONFIDENCE_PERCENT`` certainty over all its
    bins at once, dB: per bin |T| divided by 1 + z sigma, sigma the relative standard deviation of T
    from the period-to-period scatter (dT / T = dL / (L (1 + L))) and z the one-sided normal quantile
    shared among the bins (Bonferroni: the largest of hundreds of noisy bins is not a peak); the plain
    peaking where the measurement has no scatter."""
    L = measurement.L
    if measurement.L_variance is None:
        return peak_db(L)
    T = np.abs(closed_loop_response(L))
    z = float(norm.isf((1 - CONFIDENCE_PERCENT / 100) / L.size))
    with np.errstate(divide="ignore", invalid="ignore"):
        sigma = np.sqrt(measurement.L_variance) / (np.abs(L) * np.abs(1 + L))
    return float(20 * np.log10(np.max(T / (1 + z * np.nan_to_num(sigma, nan=0.0)))))


def judge_verification(measurement: LoopMeasurement, peaking_db: float, integrators: int) -> Verdict:
    """The measured loop keeps the target (within ``MAX_PEAKING_EXCESS_DB``, where the measurement is
    certain: ``certain_peaking_db``) and is stable (`integrators`: 2 with the PI's integral on, else
    1)?"""
    metrics = loop_metrics(measurement.freq_hz, measurement.L)
    stable = looks_stable(measurement.freq_hz, measurement.L, metrics, integrators)
    certain = certain_peaking_db(measurement)
    accepted = stable and certain - peaking_db <= MAX_PEAKING_EXCESS_DB
    message = f"peaking {metrics.peaking_db:.2f} dB"
    if certain < metrics.peaking_db - 0.05:
        message += f" (at least {certain:.2f} dB with {CONFIDENCE_PERCENT:g} % certainty over all bins)"
    message += "" if stable else " and the loop looks unstable"
    return Verdict(accepted, metrics, message)


def back_off(plan: TuningPlan, result: PIDesign) -> PIDesign:
    """Kp lower by ``BACK_OFF_DB``, the rest kept, predicted again on the measured G; the ``inertia``
    strategy lowers its stiffness one step instead (Kp down and Tn up, ``inertia.stiffness_step``)."""
    if plan.strategy == "inertia":
        return stiffness_step(result, plan.freq_hz, plan.G)
    return rescaled(result, plan.freq_hz, plan.G, 10 ** (-BACK_OFF_DB / 20), 1.0)


def attempts_for(strategy: str) -> int:
    """Verifications a `strategy`'s design gets before the session gives up."""
    return INERTIA_ATTEMPTS if strategy == "inertia" else VERIFY_ATTEMPTS


@dataclass(frozen=True)
class LimitHit:
    """A verification whose excitation ended early (0x2110 sub 3 names why: the current or velocity
    limit, mostly): the loop was far off its prediction."""

    reason: str


@dataclass(frozen=True)
class Attempt:
    """One verification: the design verified, the verdict on its measured loop (None when the
    excitation hit a limit) and why it failed (None when accepted)."""

    number: int
    design: PIDesign
    verdict: Verdict | None
    problem: str | None

    @property
    def accepted(self) -> bool:
        return self.problem is None


class VerificationLoop:
    """Measure, judge, back off: the session's verification, fed one measurement at a time.

    Parameters
    ----------
    plan : TuningPlan
        The measured G, the strategy and its design (the first one verified).
    peaking_db : float
        The target max |T|, dB.

    Attributes
    ----------
    design : PIDesign
        The design to verify next; once ``accepted``, the accepted one.
    attempts : list of Attempt
        The verifications so far.
    max_attempts : int
    """

    def __init__(self, plan: TuningPlan, peaking_db: float) -> None:
        self.plan = plan
        self.peaking_db = peaking_db
        self.design = plan.result
        self.attempts: list[Attempt] = []
        self.max_attempts = attempts_for(plan.strategy)

    @property
    def accepted(self) -> bool:
        return bool(self.attempts) and self.attempts[-1].accepted

    @property
    def done(self) -> bool:
        """Accepted, or out of attempts: no more verification."""
        return self.accepted or len(self.attempts) >= self.max_attempts

    def record(self, measured: LoopMeasurement | LimitHit) -> Attempt:
        """What the verification of ``design`` measured; judges it, and after a failure backs off
        (unless it was the last attempt)."""
        if self.done:
            raise RuntimeError("the verification is over: nothing more to record")
        design = self.design
        if isinstance(measured, LimitHit):
            verdict, problem = None, f"the excitation ended early ({measured.reason})"
        else:
            verdict = judge_verification(measured, self.peaking_db, integrators(design.Tn))
            problem = None if verdict.accepted else verdict.message
        attempt = Attempt(len(self.attempts) + 1, design, verdict, problem)
        self.attempts.append(attempt)
        if not self.done:
            self.design = back_off(self.plan, design)
        return attempt

    def message(self, attempt: Attempt) -> str:
        """``verification N: why it failed; what follows`` for the session's messages."""
        follows = "giving up" if attempt.number >= self.max_attempts else f"backing off by {BACK_OFF_DB:g} dB"
        return f"verification {attempt.number}: {attempt.problem}; {follows}"

    def failure(self) -> str:
        """Why the loop gave up, for the session's error."""
        last = self.attempts[-1]
        return (
            f"the verified loop keeps failing ({last.problem}; target "
            f"{self.peaking_db + MAX_PEAKING_EXCESS_DB:.2f} dB) after {len(self.attempts)} attempts"
        )
