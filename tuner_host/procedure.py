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
from .fit import MotorData, gain_increase_effect, motor_only_response
from .frf import LoopMeasurement, estimate_loop, regenerate_excitation
from .mechanics import MechanicsFit, fit_mechanics
from .metrics import LoopMetrics, step_metrics
from .pi_design import PIDesign, predict
from .report_json import Coherence, MotionCheck, Regime, RegimeCheck, StepRecord, Strategy
from .robustness import PlantVariant, assess, plant_variants
from .rule import VARIANT_FACTORS
from .stability import nyquist
from .strategies import DEFAULT_STRATEGY, STRATEGIES, TuningProblem
from .strategies.paper import PaperAnalysis, PaperResult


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
    """What the measured open loop leads to: the chosen strategy's design on the measured G, its
    assessment on the plant variants, and the original tuning's prediction on the same G.

    Attributes
    ----------
    freq_hz, G, coherence : numpy.ndarray
        The measured plant at the bins, (rad/s)/A, and its coherence.
    H : numpy.ndarray
        The gain-increase effect G / G_motor (the compliant load's share of G).
    result : PIDesign
        The strategy's design.
    before_L, before : numpy.ndarray, LoopMetrics
        The original tuning's loop on the measured G.
    strategy : str
        The strategy's name (``strategies.STRATEGIES``).
    variants : tuple of PlantVariant
        The plants the design was assessed on.
    mechanics : MechanicsFit
        The mass model fitted to G (the variants are built from it).
    lowest_resonance_hz : float or None
        The mass model's lowest anti-resonance, Hz (None: a rigid load).
    notes : tuple of str
        The strategy's notes and the robustness line, for the messages.
    details : Strategy
        report.json's ``strategy`` section.
    analysis : PaperAnalysis or None
        The paper's lead fit and filter choice (``paper`` strategy only).
    """

    freq_hz: np.ndarray
    G: np.ndarray
    coherence: np.ndarray
    H: np.ndarray
    result: PIDesign
    before_L: np.ndarray
    before: LoopMetrics
    strategy: str
    variants: tuple[PlantVariant, ...]
    mechanics: MechanicsFit | None  # None: no chain fits the measured G (``MAX_FIT_RESIDUAL``)
    lowest_resonance_hz: float | None
    notes: tuple[str, ...] = ()
    details: Strategy = field(default_factory=dict)
    analysis: PaperAnalysis | None = None


MAX_FIT_RESIDUAL = 0.2
"""A mechanics fit whose RMS relative error |G_model / G - 1| is larger does not describe the plant:
its variants are not used (the ``robust`` strategy then refuses; the others design without them)."""


def _mechanics(
    f_hz: np.ndarray,
    G: np.ndarray,
    motor: MotorData,
    coherence: np.ndarray,
    G_variance: np.ndarray | None,
) -> tuple[MechanicsFit | None, str]:
    """The fitted chain (None where the fit fails or does not describe G) and the console line."""
    try:
        mechanics = fit_mechanics(f_hz, G, motor, coherence, G_variance)
    except ValueError as error:  # too few reliable bins, a fit outside the plant's field ranges
        return None, f"mechanics: no chain fits the measured G ({error}); no plant variants"
    if not mechanics.residual <= MAX_FIT_RESIDUAL:
        return None, (
            f"mechanics: the best chain ({mechanics.masses} masses) misses the measured G by "
            f"{100 * mechanics.residual:.0f} % RMS (limit {100 * MAX_FIT_RESIDUAL:.0f} %); no plant variants"
        )
    return mechanics, mechanics.text()


def plan_tuning(
    measurement: LoopMeasurement,
    kp_measure: float,
    motor: MotorData,
    peaking_db: float,
    backup: dict,
    strategy: str = DEFAULT_STRATEGY,
    progress: Callable[[float], None] | None = None,
) -> TuningPlan:
    """G = L / Kp (integral and filters off while measuring), its plant variants, the `strategy`'s
    design (``strategies.STRATEGIES``; no other strategy is run) and its robustness on the variants, the
    original tuning's prediction on the same G. `progress` is passed to the strategy (share done, 0..1)."""
    if strategy not in STRATEGIES:
        raise ValueError(f"strategy must be one of {', '.join(STRATEGIES)} (got {strategy!r})")
    f = measurement.freq_hz
    G = measurement.L / kp_measure
    coherence = measurement.coherence
    H = gain_increase_effect(G, motor_only_response(motor, f))
    G_variance = None if measurement.L_variance is None else measurement.L_variance / kp_measure**2
    mechanics, mechanics_note = _mechanics(f, G, motor, coherence, G_variance)
    variants = plant_variants(f, G, mechanics) if mechanics is not None else ()
    before_L, before = predict(
        f,
        G,
        float(backup["velocity_loop.Kp"]),
        float(backup["velocity_loop.Tn"]),
        filters_from_params(backup),
    )
    problem = TuningProblem(f, G, coherence, motor, peaking_db, mechanics, variants)
    outcome = STRATEGIES[strategy].design(problem, progress)
    result = outcome.design
    robustness = assess(f, variants, result, coherence)
    details: Strategy = {
        "strategy": strategy,
        **outcome.details,
        "robustness": {**robustness.as_dict(), "holds": robustness.holds(peaking_db)},
    }
    factors = " and ".join(f"x{f:g}" for f in VARIANT_FACTORS)
    if not variants:
        robustness_note = "robustness: not assessed (no plant variants without a mechanics model)"
    else:
        robustness_note = (
            f"robustness (J_L and c {factors}): worst peaking {robustness.worst_peaking_db:.2f} dB "
            f"({robustness.worst_variant or '-'})"
            + ("" if robustness.all_stable else ", a variant is unstable")
        )
    return TuningPlan(
        freq_hz=f,
        G=G,
        coherence=coherence,
        H=H,
        result=result,
        before_L=before_L,
        before=before,
        strategy=strategy,
        variants=variants,
        mechanics=mechanics,
        lowest_resonance_hz=None
        if mechanics is None
        else min((p["anti_resonance_hz"].value for p in mechanics.pairs()), default=None),
        notes=(mechanics_note, *outcome.notes, robustness_note),
        details=details,
        analysis=outcome.analysis if isinstance(outcome, PaperResult) else None,
    )


MAX_PRBS_BITS = 14  # 0.24 Hz resolution, 4 s periods
RANGING_BITS_LESS = 2  # the ranging's PRBS is this many bits shorter than the measurement's
RANGING_COHERENCE = 0.98  # the ranging ends at this median coherence (10..1000 Hz): good data


def bits_for(lowest_hz: float | None, bits: int) -> int:
    """PRBS bits (at least `bits`) whose frequency resolution is about a tenth of `lowest_hz`."""
    needed = bits
    while (
        lowest_hz is not None and needed < MAX_PRBS_BITS and 1 / (((1 << needed) - 1) * TS_V) > lowest_hz / 10
    ):
        needed += 1
    return needed


def resolution_bits(plan: TuningPlan, bits: int) -> int:
    """PRBS bits whose frequency resolution is about a tenth of the lowest resonance found (or `bits`)."""
    return bits_for(plan.lowest_resonance_hz, bits)


def ranging_resolution(
    ranging: LoopMeasurement, kp_measure: float, motor: MotorData, bits: int, nonlinear: bool = False
) -> tuple[int, str]:
    """The PRBS bits for the open-loop measurement, from the ranging's last (coarse) measurement, and
    why: the chain fitted to it (``mechanics``) and the resolution for its lowest anti-resonance
    (``bits_for``); where no chain fits the coarse grid, a mode lies below its first bins, and one bit
    more halves the bin spacing, unless the ranging is `nonlinear` (the regime check found friction or
    backlash at work: that is why no chain fits) or its median coherence is below
    ``RANGING_COHERENCE`` (noise, lost frames: a longer PRBS with fewer periods would not help)."""
    f = ranging.freq_hz
    G = ranging.L / kp_measure
    G_variance = None if ranging.L_variance is None else ranging.L_variance / kp_measure**2
    mechanics, _ = _mechanics(f, G, motor, ranging.coherence, G_variance)
    if mechanics is None and nonlinear:
        return bits, "no chain fits the ranging at standstill (friction or backlash): resolution kept"
    band = (f >= COHERENCE_BAND_HZ[0]) & (f <= COHERENCE_BAND_HZ[1])
    if mechanics is None and not np.median(ranging.coherence[band]) >= RANGING_COHERENCE:
        return bits, "no chain fits the ranging, whose coherence is low: resolution kept"
    if mechanics is None:
        needed = min(bits + 1, MAX_PRBS_BITS)
        return needed, f"no chain fits the ranging's {f[0]:.1f} Hz grid (a mode below its first bins?)"
    lowest = min((p["anti_resonance_hz"].value for p in mechanics.pairs()), default=None)
    if lowest is None:
        return bits, "the ranging shows a rigid chain"
    return bits_for(lowest, bits), f"the ranging shows an anti-resonance near {lowest:.1f} Hz"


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
    excitation) keeps it high; ``regime_check`` compares the response at two amplitudes for that.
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


REGIME_Z_LIMIT = 2 * 1.645
REGIME_MIN_EFFECT_DB = 0.5  # 90th-percentile difference that counts as a dependence, dB ...
REGIME_MIN_EFFECT_DEG = 3.0  # ... or deg: a change smaller than both would not change the tuning
"""The regime check's limit on the 90th percentile of the normalised difference (magnitude or phase):
twice the 1.645 that noise and quantisation alone give (the 90th percentile of |N(0, 1)|), a margin for
variances estimated from two periods."""
REGIME_MIN_BINS = 20  # fewer coherent bins in both measurements: no comparison
_P90 = 90.0


def quantisation_variance(measurement: LoopMeasurement, amplitude: float, quantum_rad_s: float) -> np.ndarray:
    """|dL / L|^2 per bin that the encoder's velocity quantisation leaves in L, expected value.

    The position is quantised in steps of ``quantum_rad_s * Ts_v``; its error (uniform, variance
    step^2 / 12) differenced into the velocity estimate has E|N_v|^2 = N q^2 sin^2(pi f Ts_v) / 3 per
    bin of an N-sample period. It enters e and v alike (e = r - v), so dL / L = N_v X / (V E); with
    V = T X, E = T X / L and |X|^2 = A^2 N (a +-A PRBS) that is q sin(pi f Ts_v) |1 + L|^2 / (sqrt(3) A
    |L|). At standstill the error repeats every period (it follows the periodic position), so the
    period-to-period scatter does not show it.
    """
    L = measurement.L
    sine = np.sin(np.pi * measurement.freq_hz * TS_V)
    with np.errstate(divide="ignore", invalid="ignore"):
        return (quantum_rad_s * sine) ** 2 * np.abs(1 + L) ** 4 / (3 * amplitude**2 * np.abs(L) ** 2)


def regime_check(
    first: LoopMeasurement,
    first_amplitude: float,
    second: LoopMeasurement,
    second_amplitude: float,
    quantum_rad_s: float,
) -> RegimeCheck:
    """Does the response depend on the excitation amplitude (friction, backlash)? Two measurements at
    standstill on the same PRBS grid, at two amplitudes, compared bin by bin.

    A linear loop gives the same L at every amplitude, up to what each measurement's own uncertainty
    allows: the period-to-period scatter (``LoopMeasurement.L_variance``) and the quantisation error
    that repeats with the period (``quantisation_variance``). Per coherent bin of 10..1000 Hz the
    difference ln(L2 / L1) is split into magnitude (real part) and phase (imaginary part), each
    divided by its standard deviation sqrt(s^2 / 2), s^2 the sum of both measurements' relative
    variances; for a linear loop each is about |N(0, 1)|. The response depends on the regime when the
    90th percentile over the bins of either exceeds ``REGIME_Z_LIMIT`` and the difference itself is
    over ``REGIME_MIN_EFFECT_DB`` or ``REGIME_MIN_EFFECT_DEG``.
    """
    if first.freq_hz.shape != second.freq_hz.shape or np.any(first.freq_hz != second.freq_hz):
        raise ValueError("the regime check compares two measurements on the same frequency grid")
    f = first.freq_hz
    band = (f >= COHERENCE_BAND_HZ[0]) & (f <= COHERENCE_BAND_HZ[1])
    band &= (first.coherence >= LOW_COHERENCE) & (second.coherence >= LOW_COHERENCE)
    check: RegimeCheck = {
        "compared": "amplitude",
        "amplitudes": [first_amplitude, second_amplitude],
        "bins": int(np.count_nonzero(band)),
        "z_limit": REGIME_Z_LIMIT,
    }
    if check["bins"] < REGIME_MIN_BINS:
        check["depends"] = None
        check["text"] = (
            f"regime check: only {check['bins']} coherent bins at both amplitudes "
            f"({first_amplitude:g} and {second_amplitude:g} rad/s): not compared"
        )
        return check
    ratio = second.L[band] / first.L[band]
    variance = quantisation_variance(first, first_amplitude, quantum_rad_s)[band]
    variance = variance + quantisation_variance(second, second_amplitude, quantum_rad_s)[band]
    for m in (first, second):
        if m.L_variance is not None:
            variance = variance + m.L_variance[band] / np.abs(m.L[band]) ** 2
    sigma = np.sqrt(variance / 2)  # of each of ln|ratio| and its angle
    magnitude, phase = np.abs(np.log(np.abs(ratio))), np.abs(np.angle(ratio))
    with np.errstate(divide="ignore", invalid="ignore"):
        z_magnitude, z_phase = magnitude / sigma, phase / sigma
    check.update(
        {
            "difference_db_p90": float(np.percentile(20 / np.log(10) * magnitude, _P90)),
            "difference_deg_p90": float(np.percentile(np.degrees(phase), _P90)),
            "uncertainty_db_p90": float(np.percentile(20 / np.log(10) * sigma, _P90)),
            "uncertainty_deg_p90": float(np.percentile(np.degrees(sigma), _P90)),
            "z_magnitude_p90": float(np.percentile(z_magnitude, _P90)),
            "z_phase_p90": float(np.percentile(z_phase, _P90)),
        }
    )
    significant = max(check["z_magnitude_p90"], check["z_phase_p90"]) > REGIME_Z_LIMIT
    # and large enough to matter: measuring in motion costs travel, and a change below the design's
    # own acceptance (the verification's 0.5 dB) would not change the tuning
    large = (
        check["difference_db_p90"] > REGIME_MIN_EFFECT_DB
        or check["difference_deg_p90"] > REGIME_MIN_EFFECT_DEG
    )
    check["depends"] = bool(significant and large)
    check["text"] = (
        f"regime check: at {second_amplitude:g} against {first_amplitude:g} rad/s the loop differs by "
        f"{check['difference_db_p90']:.2f} dB / {check['difference_deg_p90']:.1f} deg (90th percentile of "
        f"{check['bins']} coherent bins), {max(check['z_magnitude_p90'], check['z_phase_p90']):.1f} times "
        f"its uncertainty ({check['uncertainty_db_p90']:.2f} dB / {check['uncertainty_deg_p90']:.1f} deg; "
        f"limit {REGIME_Z_LIMIT:.2f}): "
        + (
            "the response depends on the amplitude (friction or backlash)"
            if check["depends"]
            else "the response does not depend on the amplitude"
        )
    )
    return check


def regime_pair(standstill: list[tuple[float, LoopMeasurement]]) -> tuple[int, int] | None:
    """Which two of the short standstill measurements (amplitude, measurement; in the order measured)
    the regime check compares: the last one and the latest before it at another amplitude (None: all
    at one amplitude)."""
    if not standstill:
        return None
    last = len(standstill) - 1
    for k in range(last - 1, -1, -1):
        if standstill[k][0] != standstill[last][0]:
            return k, last
    return None


MOTION_HALVINGS = 4
"""In motion, the amplitude is halved at most this many times to keep the coupling preloaded."""
MOTION_SETTLE_S = 0.35
"""s: a measurement in motion starts with a velocity step that rings in the lightly damped modes (and
sweeps the backlash); this long is left out of the amplitude check (the open loop's first period, a
transient dropped anyway, is longer)."""


def settle_periods(capture_period_ticks: int) -> int:
    """Whole PRBS periods that cover ``MOTION_SETTLE_S``."""
    return math.ceil(MOTION_SETTLE_S / (capture_period_ticks * TS_V))


def linear_amplitude(capture: Capture, kp: float) -> MotionCheck:
    """The amplitude, rad/s, at which a loop measured in motion stays linear, from a short P-only
    measurement in motion at the capture's amplitude (`kp`: the measuring gain, A/(rad/s)).

    In motion the friction on the load side preloads the coupling and the gear flanks stay in contact
    while the excitation's torque stays below that preload; the capture's mean current (Kp times the
    mean velocity error, after ``MOTION_SETTLE_S``) is the friction of the whole chain and its peak
    the excitation's. The amplitude is halved (at most ``MOTION_HALVINGS`` times) until the peak
    scaled with it is at most the friction current."""
    steady = capture.tick >= capture.start_tick + settle_periods(capture.period_ticks) * capture.period_ticks
    e = capture.e[steady]
    if e.size == 0:
        raise ValueError("the measurement in motion ended before its settling time")
    friction_a = kp * abs(float(np.mean(e)))
    peak_a = kp * float(np.max(np.abs(e - np.mean(e))))
    amplitude = capture.spec.amplitude
    halvings = 0
    while halvings < MOTION_HALVINGS and peak_a / 2**halvings > friction_a:
        halvings += 1
    chosen = float(np.float32(amplitude / 2**halvings))
    text = (
        f"in motion at {amplitude:g} rad/s: friction current {friction_a:.3f} A, excitation current "
        f"peak {peak_a:.3f} A: "
        + (
            "the excitation stays below the friction preload"
            if halvings == 0
            else f"amplitude {chosen:g} rad/s keeps the excitation below the friction preload"
            + ("" if peak_a / 2**halvings <= friction_a else f" as nearly as {MOTION_HALVINGS} halvings go")
        )
    )
    return {
        "amplitude": amplitude,
        "friction_current": friction_a,
        "current_peak": peak_a,
        "chosen_amplitude": chosen,
        "text": text,
    }


def velocity_sign_kept(capture: Capture, velocity_offset: float) -> float:
    """The smallest velocity in the offset's direction over the capture's analysed periods (the first
    one is the transient), rad/s: > 0 when friction kept its sign throughout."""
    steady = capture.tick >= capture.start_tick + capture.period_ticks
    return float(np.min(np.sign(velocity_offset) * capture.v[steady]))


def regime_section(
    check: RegimeCheck | None,
    velocity_offset: float,
    velocity_min: float | None,
    amplitude: float,
    motion: MotionCheck | None = None,
) -> Regime:
    """report.json's ``regime``: what was compared, the decision, the offset the loop was measured,
    designed and verified at (``velocity_min``: the smallest velocity in its direction during the
    open-loop measurement, ``velocity_sign_kept``), the open-loop measurement's `amplitude` and, in
    motion, the check that chose it (``linear_amplitude``)."""
    regime: Regime = {
        "check": check,
        "depends_on_regime": None if check is None else check.get("depends"),
        "regime": "moving" if velocity_offset else "standstill",
        "velocity_offset": velocity_offset,
        "velocity_min": velocity_min,
        "amplitude": amplitude,
        "motion": motion,
    }
    if velocity_offset:
        text = (
            f"regime: measured, designed and verified in motion at {velocity_offset:g} rad/s "
            f"(lowest velocity while measuring {velocity_min:.1f} rad/s), at an amplitude of "
            f"{amplitude:g} rad/s"
        )
    else:
        text = "regime: measured, designed and verified at standstill"
    if check is None or check.get("depends") is None:
        text += " (no amplitude comparison)"
    elif check["depends"] != bool(velocity_offset):
        text += " as the velocity offset given says (the check " + (
            "found a dependence)" if check["depends"] else "found none)"
        )
    regime["text"] = text
    return regime


STEP_SETTLE_S = 0.5  # s: the window of a verification step read from the stream


def step_from_frames(
    frames: np.ndarray, stream_start: int, size: float, settle_ticks: int, base: float = 0.0
) -> StepRecord:
    """Step-response figures from the stream of a velocity step from `base` to `size` rad/s (the
    metrics are those of the step's height, size - base)."""
    decoded = decode_capture(frames, stream_start)
    r = decoded.a + decoded.b  # e + v = r
    at_step = np.abs(r - size) < 0.02 * abs(size - base)
    moved = np.flatnonzero(at_step)
    start = int(moved[0]) if moved.size else 0
    # up to the command's return to zero (a fast drive may run past the settle time meanwhile)
    back = np.flatnonzero(~at_step[start:])
    stop = start + (int(back[0]) if back.size else at_step.size - start)
    window = slice(start, min(stop, start + settle_ticks))
    t = (decoded.tick[window] - decoded.tick[start]) * TS_V
    metrics = step_metrics(t, decoded.b[window] - base, size - base)
    return {
        "metrics": metrics.as_dict(),
        "curve": {"t_s": t.tolist(), "v": decoded.b[window].tolist(), "r": r[window].tolist()},
        "ticks": int(decoded.tick[-1] - decoded.tick[0]) + 1,
    }
