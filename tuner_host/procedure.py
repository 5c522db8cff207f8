"""The tuning procedure as pure functions of what came over the bus.

Both the live session (``session``) and the offline replay of a captured log (``replay``) call these
functions with the same inputs -- the stream frames of each measurement and the values read from and
written to the drive -- so a replay computes bit for bit what the live session computed.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from drive_emulator.contract.bus import N_FILTER_SLOTS
from drive_emulator.contract.excitation import ExcitationSpec, excited_bins
from drive_emulator.contract.filters import FILTER_FIELDS, FilterSpec
from drive_emulator.contract.timing import TS_V

from .capture import decode_capture
from .fit import (
    FilterChoice,
    LeadFit,
    MotorData,
    choose_lag_filter,
    fit_lead,
    gain_increase_effect,
    motor_only_response,
    propose_hf_filter,
)
from .frf import LoopMeasurement, estimate_loop, regenerate_excitation
from .inertia import estimate_inertia, inertia_design
from .metrics import LoopMetrics, step_metrics
from .optimal import optimise
from .pi_design import PIDesign, design_pi, predict
from .report_json import Coherence, StepRecord, Strategy, filter_json
from .robustness import PlantVariant, assess, plant_variants
from .stability import nyquist

STRATEGIES = ("paper", "optimal", "inertia")
"""``paper``: the paper's sequential procedure; ``optimal``: filters and PI jointly, robust to +-20 %
load inertia and stiffness; ``inertia``: total inertia and a rigid-body rule, no filters."""


@dataclass(frozen=True)
class Capture:
    """The samples of one PRBS measurement: all whole periods the stream delivered after the excitation
    started (the first one is later dropped as transient).

    Attributes
    ----------
    tick, e, v, excitation : ndarray
        Absolute tick, velocity error (rad/s), velocity (rad/s), the regenerated excitation value.
    start_tick : int
        Tick of the excitation's first sample.
    period_ticks, periods : int
        PRBS period and the number of whole periods in the window.
    lost : int
        Samples missing in the window (counter gaps).
    spec : ExcitationSpec
    """

    tick: np.ndarray
    e: np.ndarray
    v: np.ndarray
    excitation: np.ndarray
    start_tick: int
    period_ticks: int
    periods: int
    lost: int
    spec: ExcitationSpec

    @property
    def expected(self) -> int:
        return self.periods * self.period_ticks


def capture_from_frames(
    frames: np.ndarray, stream_start: int, start_tick: int, spec: ExcitationSpec
) -> Capture:
    """Decode a measurement's stream frames and cut the window of whole PRBS periods.

    Parameters
    ----------
    frames : (n, 8) uint8
        Every stream frame of the measurement, in arrival order.
    stream_start : int
        The tick of the stream's first sample (0x2120 sub 6).
    start_tick : int
        The excitation's start tick (0x2110 sub 4).
    spec : ExcitationSpec
        The excitation's settings as the drive holds them.
    """
    decoded = decode_capture(frames, stream_start)
    n = (1 << spec.prbs_bits) - 1 if spec.kind == "prbs" else 0
    if n == 0:
        raise ValueError(f"a measurement needs a PRBS excitation (got {spec.kind!r})")
    periods = max(0, (int(decoded.tick[-1]) + 1 - start_tick) // (n * spec.prbs_divider))
    period_ticks = n * spec.prbs_divider
    end_tick = start_tick + periods * period_ticks
    keep = (decoded.tick >= start_tick) & (decoded.tick < end_tick)
    tick = decoded.tick[keep]
    return Capture(
        tick=tick,
        e=decoded.a[keep],
        v=decoded.b[keep],
        excitation=regenerate_excitation(spec, tick, start_tick),
        start_tick=start_tick,
        period_ticks=period_ticks,
        periods=periods,
        lost=periods * period_ticks - int(tick.size),
        spec=spec,
    )


MEASUREMENT_RETRIES = 2
"""A capture that loses too many samples is measured again with the same settings this many more times
before the session gives up (a replay skips such a capture exactly as the live session did)."""


def lost_too_much(capture: Capture, max_lost_share: float) -> bool:
    """More samples missing in the capture's window than `max_lost_share` of those expected?"""
    return capture.lost > max_lost_share * capture.expected


def estimate(capture: Capture) -> LoopMeasurement:
    """L, T and coherence of a capture at the PRBS's excited bins."""
    bins = excited_bins(capture.spec)
    return estimate_loop(
        capture.tick, capture.e, capture.v, capture.excitation, capture.period_ticks, bins, capture.start_tick
    )


def filters_from_params(params: dict) -> tuple[FilterSpec, ...]:
    """The active filter slots in a parameter dictionary (``filterN.type`` etc.)."""
    filters = []
    for slot in range(1, N_FILTER_SLOTS + 1):
        kind = params.get(f"filter{slot}.type", "off")
        if kind != "off":
            fields = {name: float(params[f"filter{slot}.{name}"]) for name in FILTER_FIELDS}
            filters.append(FilterSpec().with_changes(type=kind, **fields))
    return tuple(filters)


@dataclass(frozen=True)
class TuningPlan:
    """What the measured open loop leads to (steps 3 and 4 of the paper's procedure, or another
    strategy's design on the same data).

    ``lead``, ``choice`` and ``hf_filter`` are the paper's analysis (computed for every strategy, so
    the report can compare); ``result`` is the chosen strategy's design, ``paper`` the paper's.
    """

    freq_hz: np.ndarray
    G: np.ndarray
    coherence: np.ndarray
    H: np.ndarray
    lead: LeadFit | None
    choice: FilterChoice
    hf_filter: FilterSpec | None
    result: PIDesign
    before_L: np.ndarray
    before: LoopMetrics
    strategy: str = "paper"
    paper: PIDesign | None = None
    variants: tuple[PlantVariant, ...] = ()
    notes: tuple[str, ...] = ()
    details: Strategy = field(default_factory=dict)


def plan_tuning(
    measurement: LoopMeasurement,
    kp_measure: float,
    motor: MotorData,
    peaking_db: float,
    backup: dict,
    strategy: str = "paper",
    progress: Callable[[float], None] | None = None,
) -> TuningPlan:
    """G = L / Kp (integral and filters off while measuring); the gain-increase effect and its lead
    fit; the lag filter by the paper's rule; a notch / low pass where a high-frequency resonance
    still limits; the PI by the peaking oval; the original tuning's prediction on the same G. Then
    the `strategy`'s design (``STRATEGIES``) and its robustness on the varied plants. `progress`
    is called with the optimiser's share done (0..1)."""
    if strategy not in STRATEGIES:
        raise ValueError(f"strategy must be one of {', '.join(STRATEGIES)} (got {strategy!r})")
    f = measurement.freq_hz
    G = measurement.L / kp_measure
    coherence = measurement.coherence
    H = gain_increase_effect(G, motor_only_response(motor, f))
    lead = fit_lead(f, H, coherence)
    choice = choose_lag_filter(lead)
    filters: list[FilterSpec] = [choice.filter] if choice.filter is not None else []
    hf = propose_hf_filter(f, G, coherence, tuple(filters), design_pi, peaking_db)
    if hf is not None:
        filters.append(hf)
    paper = design_pi(f, G, tuple(filters), peaking_db, coherence)
    before_L, before = predict(
        f,
        G,
        float(backup["velocity_loop.Kp"]),
        float(backup["velocity_loop.Tn"]),
        filters_from_params(backup),
    )
    variants = plant_variants(f, G, motor, lead, coherence)
    notes: list[str] = []
    details: Strategy = {"strategy": strategy}
    if strategy == "paper":
        result = paper
    elif strategy == "inertia":
        estimate = estimate_inertia(f, G, coherence, motor)
        result, rigid, steps = inertia_design(f, G, motor, estimate, peaking_db)
        notes.append(
            f"inertia: J_total {estimate.J_total:.3g} kg m^2 ({estimate.ratio:.2f} x the motor's) from "
            f"{estimate.bins} bins {estimate.band_hz[0]:.1f}-{estimate.band_hz[1]:.1f} Hz; rigid-body rule "
            f"Kp {rigid.Kp:.4g}, Tn {rigid.Tn * 1e3:.2f} ms"
            + (f"; stability guard lowered the stiffness by {steps} dB" if steps else "")
        )
        details["inertia"] = {
            **estimate.as_dict(),
            "rule": {"Kp": rigid.Kp, "Tn": rigid.Tn, "rigid_model": rigid.predicted.as_dict()},
            "guard_steps_db": steps,
        }
    else:
        optimal = optimise(f, G, coherence, lead, peaking_db, paper, variants, progress)
        best = optimal.best
        paper_robust = optimal.paper is not None and not optimal.paper.kp_reduced
        if paper_robust and best.design.predicted.bandwidth_hz < paper.predicted.bandwidth_hz:
            result = paper  # the -3 dB bandwidth is the figure compared: never below the paper's
            notes.append("optimal: no robust chain wider than the paper's; the paper's design is kept")
        else:
            result = best.design
            notes.append(
                f"optimal: chain {best.chain} ({', '.join(s.type for s in result.filters) or 'no filters'}), "
                f"predicted {result.predicted.bandwidth_hz:.1f} Hz against the paper's "
                f"{paper.predicted.bandwidth_hz:.1f} Hz"
                + ("; Kp lowered to stay robust" if best.kp_reduced else "")
            )
        details["optimal"] = {"tried": optimal.tried, "paper_robust": paper_robust}
    robustness = assess(f, variants, result, coherence)
    details["robustness"] = {**robustness.as_dict(), "holds": robustness.holds(peaking_db)}
    details["paper"] = {
        "filters": [filter_json(s) for s in paper.filters],
        "Kp": paper.Kp,
        "Tn": paper.Tn,
        "predicted": paper.predicted.as_dict(),
        "robustness": assess(f, variants, paper, coherence).as_dict(),
    }
    notes.append(
        f"robustness (J_L and c +-20 %): worst peaking {robustness.worst_peaking_db:.2f} dB "
        f"({robustness.worst_variant or '-'})" + ("" if robustness.all_stable else ", a variant is unstable")
    )
    return TuningPlan(
        f,
        G,
        coherence,
        H,
        lead,
        choice,
        hf,
        result,
        before_L,
        before,
        strategy,
        paper,
        variants,
        tuple(notes),
        details,
    )


MAX_PRBS_BITS = 14  # 0.24 Hz resolution, 4 s periods


def resolution_bits(plan: TuningPlan, bits: int) -> int:
    """PRBS bits whose frequency resolution is about a tenth of the lowest resonance found (or `bits`)."""
    if plan.lead is None:
        return bits
    wanted_hz = plan.lead.fZ / 10
    needed = bits
    while needed < MAX_PRBS_BITS and 1 / (((1 << needed) - 1) * TS_V) > wanted_hz:
        needed += 1
    return needed


def looks_stable(f_hz: np.ndarray, L: np.ndarray, metrics: LoopMetrics, integrators: int) -> bool:
    """Stable by the Nyquist count on the discrete L (``stability.nyquist``), and with positive gain
    and phase margins (a conditionally stable loop is not accepted either). A loop that never reaches
    0 dB on the grid (a low measuring gain) has no phase margin to read and needs only the count."""
    if not nyquist(f_hz, L, integrators).stable or not metrics.gain_margin_db > 0:
        return False
    return math.isnan(metrics.phase_margin_deg) or metrics.phase_margin_deg > 0


COHERENCE_BAND_HZ = (10.0, 1000.0)
LOW_COHERENCE = 0.9


def coherence_summary(measurement: LoopMeasurement, velocity_offset: float = 0.0) -> Coherence:
    """The coherence over 10..1000 Hz, and what it says.

    With the periodic PRBS the coherence measures how alike the periods are: noise and responses that
    do not repeat lower it. A nonlinear but repeatable response (friction, backlash under a periodic
    excitation) keeps it high; ``nonlinearity_check`` compares the response at two offsets for that.
    """
    f, coherence = measurement.freq_hz, measurement.coherence
    band = (f >= COHERENCE_BAND_HZ[0]) & (f <= COHERENCE_BAND_HZ[1])
    values = coherence[band] if np.any(band) else coherence
    freqs = f[band] if np.any(band) else f
    low = float(np.mean(values < LOW_COHERENCE))
    lowest = int(np.argmin(values))
    summary = {
        "band_hz": list(COHERENCE_BAND_HZ),
        "median": float(np.median(values)),
        "share_below_0_9": low,
        "lowest": float(values[lowest]),
        "lowest_hz": float(freqs[lowest]),
        "velocity_offset": velocity_offset,
    }
    text = (
        f"coherence over {COHERENCE_BAND_HZ[0]:g}-{COHERENCE_BAND_HZ[1]:g} Hz: "
        f"median {summary['median']:.3f}, "
        f"{100 * low:.0f} % of bins below {LOW_COHERENCE}, lowest {summary['lowest']:.2f} at "
        f"{summary['lowest_hz']:.0f} Hz"
    )
    if low > 0.1:
        text += (
            "; the response varies from period to period (noise, or a nonlinearity that does not "
            "repeat: stick-slip around standstill)" + ("" if velocity_offset else ": try a velocity offset")
        )
    summary["text"] = text
    return summary


def nonlinearity_check(
    at_offset: LoopMeasurement, at_standstill: LoopMeasurement, velocity_offset: float
) -> dict:
    """The same excitation at the velocity offset and at standstill: how friction and backlash show.

    A PRBS is periodic, and the response of a time-invariant system to it -- linear or not -- is
    periodic too, so the coherence (period-to-period consistency) stays high even where friction
    changes sign every few milliseconds. What changes is the response itself: the two loops are
    compared in magnitude (dB) over 10..1000 Hz, the standstill one interpolated onto the other's grid.
    """
    f = at_offset.freq_hz
    band = (f >= COHERENCE_BAND_HZ[0]) & (f <= COHERENCE_BAND_HZ[1])
    db_offset = 20 * np.log10(np.abs(at_offset.L[band]))
    db_still = np.interp(f[band], at_standstill.freq_hz, 20 * np.log10(np.abs(at_standstill.L)))
    difference = np.abs(db_still - db_offset)
    worst = int(np.argmax(difference))
    summary = {
        "velocity_offset": velocity_offset,
        "coherence_median_offset": coherence_summary(at_offset)["median"],
        "coherence_median_standstill": coherence_summary(at_standstill)["median"],
        "difference_db_median": float(np.median(difference)),
        "difference_db_max": float(difference[worst]),
        "difference_max_hz": float(f[band][worst]),
    }
    summary["text"] = (
        f"at standstill the loop differs from the one at {velocity_offset:g} rad/s by up to "
        f"{summary['difference_db_max']:.1f} dB at {summary['difference_max_hz']:.0f} Hz (median "
        f"{summary['difference_db_median']:.2f} dB over "
        f"{COHERENCE_BAND_HZ[0]:g}-{COHERENCE_BAND_HZ[1]:g} Hz); "
        f"the coherence is {summary['coherence_median_standstill']:.3f} at standstill and "
        f"{summary['coherence_median_offset']:.3f} at the offset"
        + (
            ": the periodic PRBS makes even a nonlinear response repeat each period, so the coherence "
            "does not show the friction and backlash; the change of the response does"
            if summary["difference_db_max"] > 1.0
            else ": the response does not depend on the offset (no nonlinearity to speak of)"
        )
    )
    return summary


STEP_SETTLE_S = 0.5  # s: the window of a verification step read from the stream


def step_from_frames(frames: np.ndarray, stream_start: int, size: float, settle_ticks: int) -> StepRecord:
    """Step-response figures from the stream of a velocity step of `size` rad/s."""
    decoded = decode_capture(frames, stream_start)
    r = decoded.a + decoded.b  # e + v = r
    at_step = np.abs(r - size) < 0.02 * abs(size)
    moved = np.flatnonzero(at_step)
    start = int(moved[0]) if moved.size else 0
    # up to the command's return to zero (a fast drive may run past the settle time meanwhile)
    back = np.flatnonzero(~at_step[start:])
    stop = start + (int(back[0]) if back.size else at_step.size - start)
    window = slice(start, min(stop, start + settle_ticks))
    t = (decoded.tick[window] - decoded.tick[start]) * TS_V
    metrics = step_metrics(t, decoded.b[window], size)
    return {
        "metrics": metrics.as_dict(),
        "curve": {"t_s": t.tolist(), "v": decoded.b[window].tolist(), "r": r[window].tolist()},
        "ticks": int(decoded.tick[-1] - decoded.tick[0]) + 1,
    }
