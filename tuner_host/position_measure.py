"""The measurement of the position loop and its judgement (drive-model.md, "Position loop and
feedforward"): the position stage's loop of design, measurement, verdict and back-off, the position
step, and report.json's ``position`` section.

The position loop is measured with a PRBS x (rad) at the position demand (``estimate_position``): the
stream carries e = r - v and v, and r = e + v = Kv (theta_d + x - theta_q), so r / Kv is the position
error including the injection and x - r / Kv the position relative to the demand: no running sum is
needed (``position_loop_measurement``). ``PositionLoop`` designs Kv
(``position_design.design_kv``), judges each measured loop against the target + 0.5 dB and backs off;
the session (``session.TuningSession._position_stage``) and the replay run the same one.

Units: positions rad, velocities rad/s, Kv 1/s, frequencies Hz, gains dB, times s.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from drive_emulator.contract.timing import TS_V

from .frf import MIN_COHERENCE, LoopMeasurement, estimate_loop
from .metrics import fall_hz, loop_gain_db, peak_db, step_metrics
from .position_design import (
    Feedforward,
    PositionDesign,
    design_kv,
    position_closed_loop,
    position_open_loop,
    predict_position,
)

__all__ = [
    "BACK_OFF_DB",
    "IN_MOTION_MARGIN_S",
    "IN_MOTION_PERIODS",
    "POSITION_AMPLITUDE_QUANTUM",
    "POSITION_ATTEMPTS",
    "POSITION_SETTINGS",
    "POSITION_STEP_SETTLE_S",
    "PositionAttempt",
    "PositionLoop",
    "estimate_position",
    "position_loop_measurement",
    "position_section",
    "position_step",
    "position_text",
    "quantise_position_amplitude",
]

POSITION_ATTEMPTS = 3
"""Position-loop measurements (each after a back-off of Kv) before the session rolls back."""
BACK_OFF_DB = 1.0
"""A failed position-loop measurement lowers Kv by at least this, dB (more where the design on the
lowered target asks for more)."""
POSITION_STEP_SETTLE_S = 0.25  # the record of the position step, s
IN_MOTION_MARGIN_S = 0.5  # cruise left after a position-loop measurement in motion, s
IN_MOTION_PERIODS = 3  # PRBS periods averaged in a position-loop measurement in motion (+1 dropped)
POSITION_SETTINGS = (
    "position_loop.Kv",
    "position_loop.kff_v",
    "position_loop.kff_a",
    "position_loop.J_ff",
    "position_loop.position_window",
    "position_loop.position_window_time_s",
    "profile.velocity",
    "profile.acceleration",
    "profile.deceleration",
    "profile.jerk",
)
"""The drive's rows the position stage reads back (as REAL32) for its analysis and report."""
POSITION_AMPLITUDE_QUANTUM = 2.0**-20
"""Position excitation amplitudes are multiples of this, rad (exact in the drive's REAL32)."""


def quantise_position_amplitude(amplitude_rad: float) -> float:
    """`amplitude_rad` on the ``POSITION_AMPLITUDE_QUANTUM`` grid (at least one quantum)."""
    return max(1, round(amplitude_rad / POSITION_AMPLITUDE_QUANTUM)) * POSITION_AMPLITUDE_QUANTUM


def position_loop_measurement(
    tick: np.ndarray,
    e: np.ndarray,
    v: np.ndarray,
    excitation_rad: np.ndarray,
    kv: float,
    period_ticks: int,
    bins: np.ndarray,
    start_tick: int,
) -> LoopMeasurement:
    """The position loop measured with a periodic excitation x (rad) added to the position demand, at
    standstill (the demand held, no feedforward acting).

    r = e + v = Kv (theta_d + x - theta_q), so the position error including the injection is r / Kv
    and theta_q - theta_d = x - r / Kv: neither needs a running sum (a lost frame costs one sample).
    The estimator of ``frf.estimate_loop`` with x as the instrument then gives L = theta_q / e_p = L_pos
    and T = theta_q / x = T_pos.

    Parameters
    ----------
    tick, e, v : numpy.ndarray
        Stream samples (absolute tick, velocity error and velocity estimate, rad/s).
    excitation_rad : numpy.ndarray
        The injected position excitation at those ticks, rad.
    kv : float
        The position gain the drive holds, 1/s.
    period_ticks, bins, start_tick
        As for ``frf.estimate_loop``.
    """
    r = np.asarray(e, dtype=float) + np.asarray(v, dtype=float)
    e_p = r / kv
    x = np.asarray(excitation_rad, dtype=float)
    return estimate_loop(tick, e_p, x - e_p, x, period_ticks, bins, start_tick)


def estimate_position(capture, kv: float) -> LoopMeasurement:
    """L_pos, T_pos and coherence of a position-injection PRBS capture (``procedure.Capture``) with the
    drive at gain `kv` (1/s): ``position_loop_measurement`` at the PRBS's excited bins."""
    from drive_emulator.contract.excitation import excited_bins

    return position_loop_measurement(
        capture.tick,
        capture.e,
        capture.v,
        capture.excitation,
        kv,
        capture.period_ticks,
        excited_bins(capture.spec),
        capture.start_tick,
    )


def position_step(
    tick: np.ndarray,
    e: np.ndarray,
    v: np.ndarray,
    kv: float,
    step_rad: float,
    step_tick: int,
    settle_ticks: int,
) -> dict:
    """A step of `step_rad` injected at the position demand at `step_tick` (no feedforward acts), read
    over `settle_ticks` from it: the position relative to the demand held before the step,
    theta_q - theta_d = x - r / Kv, and its figures (``metrics.step_metrics``)."""
    tick = np.asarray(tick, dtype=np.int64)
    window = (tick >= step_tick) & (tick < step_tick + settle_ticks)
    if not window.any():
        raise ValueError(f"the stream holds no sample of the position step at tick {step_tick}")
    r = np.asarray(e, dtype=float)[window] + np.asarray(v, dtype=float)[window]
    position = step_rad - r / kv
    t = (tick[window] - step_tick) * TS_V
    metrics = step_metrics(t, position, step_rad)
    return {
        "metrics": metrics.as_dict(),
        "step_rad": float(step_rad),
        "curve": {"t_s": t.tolist(), "position_rad": position.tolist()},
    }


@dataclass(frozen=True)
class PositionAttempt:
    """One position-loop measurement: the gain, the predicted and the measured figures, the verdict."""

    number: int
    Kv: float
    predicted: PositionDesign
    measured_peaking_db: float
    certain_peaking_db: float
    problem: str | None

    @property
    def accepted(self) -> bool:
        return self.problem is None

    def as_dict(self) -> dict:
        return {
            "number": self.number,
            "Kv": self.Kv,
            "predicted": self.predicted.as_dict(),
            "measured_peaking_db": self.measured_peaking_db,
            "certain_peaking_db": self.certain_peaking_db,
            "problem": self.problem,
        }


class PositionLoop:
    """Design, measure, judge, back off: the position stage's loop, fed one measurement at a time (the
    session and the replay run the same one).

    Parameters
    ----------
    freq_hz, T_velocity, coherence : numpy.ndarray
        The accepted velocity verification's measured closed loop.
    peaking_db : float
        The target Mp, dB: the measured position peaking may exceed it by ``MAX_PEAKING_EXCESS_DB``.
    """

    def __init__(self, freq_hz: np.ndarray, T_velocity: np.ndarray, coherence: np.ndarray, peaking_db: float):
        self.freq_hz = np.asarray(freq_hz, dtype=float)
        self.T = np.asarray(T_velocity)
        self.mask = np.asarray(coherence) >= MIN_COHERENCE
        self.peaking_db = peaking_db
        self.target_db = peaking_db
        self.design = design_kv(self.freq_hz, self.T, peaking_db, self.mask)
        self.attempts: list[PositionAttempt] = []

    @property
    def Kv(self) -> float:
        """The gain to measure next (float32: the drive's REAL32)."""
        return float(np.float32(self.design.Kv))

    @property
    def accepted(self) -> bool:
        return bool(self.attempts) and self.attempts[-1].accepted

    @property
    def done(self) -> bool:
        return self.accepted or len(self.attempts) >= POSITION_ATTEMPTS

    def record(self, measured: LoopMeasurement, kv_held: float) -> PositionAttempt:
        """Judge the measured position loop of gain `kv_held` (as the drive holds it); after a failure the
        target of the next design is lowered by the measured excess over the prediction."""
        from .verification import MAX_PEAKING_EXCESS_DB, certain_peaking_db

        if self.done:
            raise RuntimeError("the position stage is over: nothing more to record")
        predicted = predict_position(self.freq_hz, self.T, kv_held, self.mask)
        reliable = measured.coherence >= MIN_COHERENCE
        plain = peak_db(measured.L, reliable)
        certain = certain_peaking_db(measured)
        problem = None
        if certain - self.peaking_db > MAX_PEAKING_EXCESS_DB:
            problem = (
                f"measured position peaking {certain:.2f} dB, above the target {self.peaking_db:g} dB + "
                f"{MAX_PEAKING_EXCESS_DB:g} dB (predicted {predicted.peaking_db:.2f} dB at Kv "
                f"{kv_held:.4g} 1/s)"
            )
        attempt = PositionAttempt(len(self.attempts) + 1, kv_held, predicted, plain, certain, problem)
        self.attempts.append(attempt)
        if not self.done:
            self.target_db -= max(certain - predicted.peaking_db, 0.25)
            lowered = design_kv(self.freq_hz, self.T, max(self.target_db, 0.05), self.mask)
            stepped = 10 ** (-BACK_OFF_DB / 20) * kv_held  # at least one step down
            self.design = (
                lowered
                if lowered.Kv <= stepped
                else predict_position(self.freq_hz, self.T, stepped, self.mask)
            )
        return attempt

    def message(self, attempt: PositionAttempt) -> str:
        follows = "giving up" if attempt.number >= POSITION_ATTEMPTS else f"Kv lowered to {self.Kv:.4g} 1/s"
        return f"position loop {attempt.number}: {attempt.problem}; {follows}"

    def failure(self) -> str:
        last = self.attempts[-1]
        return f"the position loop keeps failing ({last.problem}) after {len(self.attempts)} attempts"


def position_text(section: dict) -> str:
    """One console line of the position stage."""
    move = section["move"]
    return (
        f"position: Kv {section['Kv']:.4g} 1/s, measured peaking {section['measured']['peaking_db']:.2f} dB "
        f"(bandwidth {section['measured']['bandwidth_hz']:.1f} Hz); move of {move['distance_rad']:.3g} rad: "
        f"following error peak {1e3 * move['following_error_peak_rad']:.3g} mrad, RMS "
        f"{1e3 * move['following_error_rms_rad']:.3g} mrad, settled in "
        f"{1e3 * move['settling_time_s']:.0f} ms, "
        f"overshoot {1e3 * move['overshoot_rad']:.3g} mrad"
    )


def position_section(
    loop: PositionLoop,
    measured: LoopMeasurement,
    ff: Feedforward,
    J_source: str,
    step: dict,
    move: dict,
    held: dict[str, float],
) -> dict:
    """report.json's ``position`` section (``report_json.Position``) of an accepted position stage."""
    from .report_json import complex_to_json

    accepted = loop.attempts[-1]
    reliable = measured.coherence >= MIN_COHERENCE
    L = measured.L
    f = measured.freq_hz
    t_db = 20 * np.log10(np.abs(position_closed_loop(L[reliable])))
    figures = {
        "peaking_db": float(peak_db(L, reliable)),
        "certain_peaking_db": accepted.certain_peaking_db,
        "bandwidth_hz": float(fall_hz(f[reliable], t_db, -3.0)),
        "crossover_hz": float(fall_hz(f[reliable], loop_gain_db(L[reliable]), 0.0)),
    }
    section = {
        "Kv": accepted.Kv,
        "kff_v": ff.kff_v,
        "kff_a": ff.kff_a,
        "J_ff": ff.J_ff,
        "J_ff_source": J_source,
        "target_peaking_db": loop.peaking_db,
        "predicted": accepted.predicted.as_dict(),
        "measured": figures,
        "attempts": [a.as_dict() for a in loop.attempts],
        "curves": {
            "freq_hz": f.tolist(),
            "coherence": measured.coherence.tolist(),
            "measured_L": complex_to_json(L),
            "measured_T": complex_to_json(position_closed_loop(L)),
            "predicted_L": complex_to_json(position_open_loop(loop.freq_hz, loop.T, accepted.Kv)),
            "predicted_freq_hz": loop.freq_hz.tolist(),
        },
        "step": step,
        "move": move,
        "settings": held,
    }
    section["text"] = position_text(section)
    return section
