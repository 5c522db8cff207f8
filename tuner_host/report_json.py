"""report.json: its schema version, its sections, the complex-array codec and the writers of its content.

The tune, measure and replay paths build the report through :func:`build_report_skeleton`,
:func:`set_report_result` and :func:`build_measure_report`; ``report`` (plots, HTML, console table)
and anyone reading a report.json file read it by the keys typed here.

The sections are ``TypedDict`` rather than dataclasses: the report *is* a JSON document, filled in
steps by the session (outcome, messages, timing are added last) and read back from disk by other
tools, so a dict typed by its keys is the same object in memory, in the file and after ``json.load``
(no conversion step that could drift from the file, and the file's key order is the build order).

Units: all quantities SI, frequencies in Hz, Kp in A/(rad/s), Tn in s (0 = integral off); complex
arrays are stored as ``{"re": [...], "im": [...]}``. report.json never holds NaN or Infinity:
:func:`to_json_safe` turns them into null.

This module is a leaf: of ``tuner_host`` it imports only the leaf modules ``fit``, ``frf``, ``metrics``
and ``pi_design`` (none of which import back).
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol, TypedDict

import numpy as np

from drive_emulator.contract.filters import FIELDS_USED
from drive_emulator.contract.timing import TS_V

if TYPE_CHECKING:  # only types: report.json's writer pulls in none of the analysis
    from drive_emulator.contract.excitation import ExcitationSpec
    from drive_emulator.contract.filters import FilterSpec

    from .fit import FilterChoice, LeadFit, MotorData
    from .frf import LoopMeasurement
    from .metrics import LoopMetrics
    from .pi_design import PIDesign

__all__ = [
    "SCHEMA",
    "Position",
    "Report",
    "StepRecord",
    "build_measure_report",
    "build_report_skeleton",
    "complex_from_json",
    "complex_to_json",
    "dumps",
    "filter_json",
    "set_report_result",
    "to_json_safe",
    "write_bytes_atomic",
    "write_report_json",
    "write_text_atomic",
]

SCHEMA = "servo-tune.report/2"
"""The schema version every report.json carries in its ``schema`` key.

/2: ``fit`` (the paper's lead fit) and ``strategy.paper`` are present only where the ``paper``
strategy ran; ``curves.gain_increase.fit`` is null otherwise; ``strategy.optimal`` is gone; new
``mechanics`` (the chain fitted to G with 95 % intervals, ``mechanics.MechanicsFit.as_dict``) and
``regime`` (where the loop was measured) sections; the optional ``position`` section (issue 14: the
position stage of ``--loops velocity,position``)."""


# ---------------------------------------------------------------------------------------- sections
class ComplexArray(TypedDict):
    re: list[float]
    im: list[float]


FilterJson = dict[str, str | float]
"""A filter slot: ``{"type": ..., <the fields that type uses>: float}`` (``filter_json``)."""


class LoopMetricsJson(TypedDict):
    """``metrics.LoopMetrics.as_dict``."""

    bandwidth_hz: float
    peaking_db: float
    gain_margin_db: float
    phase_margin_deg: float
    crossover_hz: float


class StepMetricsJson(TypedDict):
    """``metrics.StepMetrics.as_dict``."""

    overshoot_pct: float
    rise_time_s: float
    settling_time_s: float
    final_error: float


class StepCurve(TypedDict):
    t_s: list[float]
    v: list[float]
    r: list[float]


class StepRecord(TypedDict):
    """A verification step (``procedure.step_from_frames``): its figures, its curve, its length."""

    metrics: StepMetricsJson
    curve: StepCurve
    ticks: int


class Target(TypedDict):
    peaking_db: float


class Before(TypedDict):
    params: dict[str, Any]
    metrics: LoopMetricsJson


class Excitation(TypedDict):
    kind: str
    amplitude: float
    prbs_bits: int
    prbs_divider: int
    injection: str
    velocity_offset: float


class Measurement(TypedDict):
    kp: float
    excitation: Excitation
    samples: int
    lost_samples: int
    duration_s: float
    periods_used: int
    freq_hz: list[float]
    L: ComplexArray
    coherence: list[float]


class PlantFrf(TypedDict):
    freq_hz: list[float]
    G: ComplexArray


class Lead(TypedDict):
    fZ: float
    fP: float
    DZ: float
    DP: float
    dc_gain_db: float


class Fit(TypedDict):
    lead: Lead | None
    order: str
    residual_db: float | None


class GainIncrease(TypedDict):
    freq_hz: list[float]
    H: ComplexArray
    fit: ComplexArray | None


class Curves(TypedDict, total=False):
    freq_hz: list[float]
    before_L: ComplexArray
    gain_increase: GainIncrease
    predicted_L: ComplexArray
    predicted_T: ComplexArray
    verified_L: ComplexArray
    verified_T: ComplexArray
    verified_freq_hz: list[float]
    step: StepCurve


class PaperDesign(TypedDict):
    """The paper's design and its robustness (``paper`` strategy only)."""

    filters: list[FilterJson]
    Kp: float
    Tn: float
    predicted: LoopMetricsJson
    robustness: dict[str, Any]


class Strategy(TypedDict, total=False):
    """The strategy's decisions (``procedure.TuningPlan.details``): its name, the strategy's own section
    (``paper``, ``inertia``, ``robust``: whichever ran) and the design's robustness on the variants."""

    strategy: str
    paper: PaperDesign
    inertia: dict[str, Any]
    robust: dict[str, Any]
    robustness: dict[str, Any]


class Coherence(TypedDict):
    band_hz: list[float]
    median: float
    share_below_0_9: float
    lowest: float
    lowest_hz: float
    velocity_offset: float
    text: str


class RegimeCheck(TypedDict, total=False):
    """The amplitude comparison (``procedure.regime_check``): 90th percentiles over the coherent bins."""

    compared: str
    amplitudes: list[float]
    bins: int
    z_limit: float
    difference_db_p90: float
    difference_deg_p90: float
    uncertainty_db_p90: float
    uncertainty_deg_p90: float
    z_magnitude_p90: float
    z_phase_p90: float
    depends: bool | None
    text: str


class MotionCheck(TypedDict):
    """The amplitude chosen in motion (``procedure.linear_amplitude``): currents in A, amplitudes in
    rad/s."""

    amplitude: float
    friction_current: float
    current_peak: float
    chosen_amplitude: float
    text: str


class Regime(TypedDict, total=False):
    """Where the loop was measured, designed and verified (``procedure.regime_section``)."""

    check: RegimeCheck | None
    depends_on_regime: bool | None
    regime: str
    velocity_offset: float
    velocity_min: float | None
    amplitude: float
    motion: MotionCheck | None
    text: str


class Result(TypedDict):
    Kp: float
    Tn: float
    filters: list[FilterJson]


class Verified(LoopMetricsJson):
    step: StepMetricsJson


class Timing(TypedDict, total=False):
    wall_s: float
    drive_time_s: float
    drive_time_elapsed_s: float
    travel_rad: float


class Position(TypedDict, total=False):
    """The position stage (``--loops velocity,position``; ``position_measure.position_section``): the
    gains written (Kv 1/s, kff_v, kff_a, J_ff kg m^2 and where J_ff came from), the position loop predicted
    from the verified velocity loop and measured (``predicted``: ``position_design.PositionDesign``;
    ``measured``: peaking_db, certain_peaking_db, bandwidth_hz, crossover_hz), every measurement's
    verdict (``attempts``), the curves (``freq_hz``, ``coherence``, ``measured_L``, ``measured_T``,
    ``predicted_L`` on ``predicted_freq_hz``), the position step (``step``: metrics, step_rad, curve),
    the move (``move``: start_tick, duration_s, distance_rad, following_error_peak_rad,
    following_error_rms_rad, settling_time_s, overshoot_rad, overshoot_pct, match_rms_rad, profile,
    position_window_rad, curve), the drive's rows as read back (``settings``) and one line (``text``).
    A replay of a session that stopped inside the stage holds ``problem`` only."""

    Kv: float
    kff_v: float
    kff_a: float
    J_ff: float
    J_ff_source: str
    target_peaking_db: float
    predicted: dict[str, float]
    measured: dict[str, float]
    attempts: list[dict[str, Any]]
    curves: dict[str, Any]
    step: dict[str, Any]
    move: dict[str, Any]
    settings: dict[str, float]
    text: str
    problem: str


class Report(TypedDict, total=False):
    """report.json. The skeleton sets ``schema`` .. ``coherence``; the result ``result``,
    ``predicted``, ``verified``; the session or the replay the rest."""

    schema: str
    node_id: int
    plant: str | None
    identity: dict[str, Any]
    target: Target
    before: Before
    measurement: Measurement
    plant_frf: PlantFrf
    fit: Fit  # paper strategy only
    curves: Curves
    motor: dict[str, Any]
    strategy: Strategy
    mechanics: dict[str, Any] | None  # mechanics.MechanicsFit.as_dict; None: no chain fits G
    coherence: Coherence
    regime: Regime
    result: Result
    predicted: LoopMetricsJson
    verified: Verified | None
    outcome: str
    after_params: dict[str, Any] | None
    messages: list[str]
    host_node_id: int
    timing: Timing
    replay: dict[str, Any]
    position: Position  # only with the position stage (issue 14)


# ------------------------------------------------------------------- what the writers read
class CaptureFacts(Protocol):
    """What the report reads of a measurement's capture (``procedure.Capture``)."""

    @property
    def spec(self) -> ExcitationSpec: ...
    @property
    def tick(self) -> np.ndarray: ...
    @property
    def lost(self) -> int: ...
    @property
    def expected(self) -> int: ...


class PaperAnalysisFacts(Protocol):
    """What the report reads of the paper's analysis (``strategies.paper.PaperAnalysis``)."""

    @property
    def lead(self) -> LeadFit | None: ...
    @property
    def choice(self) -> FilterChoice: ...


class MechanicsFacts(Protocol):
    def as_dict(self) -> dict[str, Any]: ...


class PlanFacts(Protocol):
    """What the report reads of a tuning plan (``procedure.TuningPlan``)."""

    @property
    def G(self) -> np.ndarray: ...
    @property
    def H(self) -> np.ndarray: ...
    @property
    def analysis(self) -> PaperAnalysisFacts | None: ...
    @property
    def mechanics(self) -> MechanicsFacts | None: ...
    @property
    def before_L(self) -> np.ndarray: ...
    @property
    def before(self) -> LoopMetrics: ...
    @property
    def details(self) -> Strategy: ...


class JudgedFacts(Protocol):
    """What the report reads of a verification's verdict: the measured loop's metrics."""

    @property
    def metrics(self) -> LoopMetrics: ...


# ----------------------------------------------------------------------------------------- codec
def complex_to_json(z: np.ndarray) -> ComplexArray:
    """A complex array as ``{"re": [...], "im": [...]}`` (plain Python floats, exact)."""
    a = np.asarray(z, dtype=complex).ravel()
    return {"re": a.real.tolist(), "im": a.imag.tolist()}


def complex_from_json(d: Mapping[str, Any] | np.ndarray) -> np.ndarray:
    """The complex array of ``{"re": [...], "im": [...]}``; null entries (NaN/inf in JSON) become NaN.

    A complex array passed in is returned as such (so callers may hold either form).
    """
    if isinstance(d, np.ndarray):
        return d.astype(complex)
    if not isinstance(d, Mapping) or "re" not in d or "im" not in d:
        raise ValueError(
            f"a complex array needs the form {{'re': [...], 'im': [...]}}, got {type(d).__name__}"
        )
    re = np.array([np.nan if v is None else v for v in d["re"]], dtype=float)
    im = np.array([np.nan if v is None else v for v in d["im"]], dtype=float)
    if re.shape != im.shape:
        raise ValueError(f"complex array: 're' has {re.size} values but 'im' has {im.size}")
    return re + 1j * im


def to_json_safe(obj: Any) -> Any:
    """``obj`` in plain JSON types: NaN/inf -> None, numpy scalars and arrays -> Python, complex arrays
    -> ``{"re", "im"}``, tuples -> lists, Paths -> str, mapping keys -> str."""
    if obj is None or isinstance(obj, (bool, str)):
        return obj
    if isinstance(obj, np.bool_):
        return bool(obj)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        value = float(obj)
        return value if math.isfinite(value) else None
    if isinstance(obj, (complex, np.complexfloating)):
        return {"re": to_json_safe(obj.real), "im": to_json_safe(obj.imag)}
    if isinstance(obj, np.ndarray):
        if np.iscomplexobj(obj):
            return to_json_safe(complex_to_json(obj))
        return [to_json_safe(v) for v in obj.tolist()]
    if isinstance(obj, Mapping):
        return {str(k): to_json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple, set, frozenset)):
        return [to_json_safe(v) for v in obj]
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"cannot write a {type(obj).__name__} to JSON")


def dumps(report: Report, indent: int = 1) -> str:
    """report.json's text: strict JSON (no NaN or Infinity)."""
    return json.dumps(to_json_safe(report), indent=indent, allow_nan=False)


def filter_json(spec: FilterSpec) -> FilterJson:
    """A filter as report.json shows it: its type and the fields that type uses."""
    return {"type": spec.type, **{name: float(getattr(spec, name)) for name in FIELDS_USED[spec.type]}}


# --------------------------------------------------------------------------------------- writers
def _measurement(
    measurement: LoopMeasurement, capture: CaptureFacts, kp: float, velocity_offset: float
) -> Measurement:
    spec = capture.spec
    return {
        "kp": kp,
        "excitation": {
            "kind": spec.kind,
            "amplitude": spec.amplitude,
            "prbs_bits": spec.prbs_bits,
            "prbs_divider": spec.prbs_divider,
            "injection": "velocity",
            "velocity_offset": velocity_offset,
        },
        "samples": int(capture.tick.size),
        "lost_samples": int(capture.lost),
        "duration_s": float(capture.expected * TS_V),
        "periods_used": measurement.periods_used,
        "freq_hz": measurement.freq_hz.tolist(),
        "L": complex_to_json(measurement.L),
        "coherence": measurement.coherence.tolist(),
    }


def _lead(lead: LeadFit | None) -> Lead | None:
    if lead is None:
        return None
    return {"fZ": lead.fZ, "fP": lead.fP, "DZ": lead.DZ, "DP": lead.DP, "dc_gain_db": lead.dc_gain_db}


def build_report_skeleton(
    *,
    node_id: int,
    plant: str | None,
    identity: dict[str, Any],
    peaking_db: float,
    motor: MotorData,
    backup: dict[str, Any],
    measurement: LoopMeasurement,
    capture: CaptureFacts,
    kp: float,
    velocity_offset: float,
    plan: PlanFacts,
    coherence: Coherence,
) -> Report:
    """report.json up to the result: target, before, measurement, plant FRF, fit (the paper's analysis,
    where it ran), curves, strategy."""
    f = measurement.freq_hz
    analysis = plan.analysis
    lead = None if analysis is None else analysis.lead
    report: Report = {
        "schema": SCHEMA,
        "node_id": node_id,
        "plant": plant,
        "identity": identity,
        "target": {"peaking_db": peaking_db},
        "before": {"params": backup, "metrics": plan.before.as_dict()},
        "measurement": _measurement(measurement, capture, kp, velocity_offset),
        "plant_frf": {"freq_hz": f.tolist(), "G": complex_to_json(plan.G)},
    }
    if analysis is not None:
        report["fit"] = {
            "lead": _lead(lead),
            "order": analysis.choice.order,
            "residual_db": None if lead is None else lead.residual_db,
        }
    report |= {
        "curves": {
            "freq_hz": f.tolist(),
            "before_L": complex_to_json(plan.before_L),
            "gain_increase": {
                "freq_hz": f.tolist(),
                "H": complex_to_json(plan.H),
                "fit": complex_to_json(lead.response(f)) if lead is not None else None,
            },
        },
        "motor": motor.__dict__,
        "strategy": plan.details,
        "mechanics": None if plan.mechanics is None else plan.mechanics.as_dict(),
        "coherence": coherence,
    }
    return report


def _set_verified(
    report: Report, metrics: LoopMetrics, measurement: LoopMeasurement, step: StepRecord
) -> None:
    report["verified"] = {**metrics.as_dict(), "step": step["metrics"]}
    curves = report["curves"]
    curves["verified_L"] = complex_to_json(measurement.L)
    curves["verified_T"] = complex_to_json(measurement.T)
    curves["verified_freq_hz"] = measurement.freq_hz.tolist()
    curves["step"] = step["curve"]


def set_report_result(
    report: Report,
    result: PIDesign,
    verdict: JudgedFacts | None = None,
    measurement: LoopMeasurement | None = None,
    step: StepRecord | None = None,
) -> None:
    """The result, its prediction and (after a verification) what was measured."""
    report["result"] = {"Kp": result.Kp, "Tn": result.Tn, "filters": [filter_json(s) for s in result.filters]}
    report["predicted"] = result.predicted.as_dict()
    report["curves"]["predicted_L"] = complex_to_json(result.L)
    report["curves"]["predicted_T"] = complex_to_json(result.L / (1 + result.L))
    if verdict is None or measurement is None or step is None:
        report["verified"] = None
        return
    _set_verified(report, verdict.metrics, measurement, step)


def build_measure_report(
    *,
    node_id: int,
    plant: str | None,
    identity: dict[str, Any],
    peaking_db: float,
    motor: MotorData,
    backup: dict[str, Any],
    measurement: LoopMeasurement,
    capture: CaptureFacts,
    kp: float,
    velocity_offset: float,
    metrics: LoopMetrics,
    step: StepRecord,
) -> Report:
    """report.json of ``servo-tune measure``: the present loop measured with the drive's parameters
    (``metrics`` of that loop) as "before" and "verified", the same measurement section as a tuning's,
    nothing designed."""
    report: Report = {
        "schema": SCHEMA,
        "node_id": node_id,
        "plant": plant,
        "identity": identity,
        "target": {"peaking_db": peaking_db},
        "before": {"params": backup, "metrics": metrics.as_dict()},
        "measurement": _measurement(measurement, capture, kp, velocity_offset),
        "curves": {"freq_hz": measurement.freq_hz.tolist()},
        "motor": motor.__dict__,
    }
    _set_verified(report, metrics, measurement, step)
    report["outcome"] = "measured"
    return report


# ---------------------------------------------------------------------------------------- files
def _write_atomic(path: str | Path, content: str | bytes) -> None:
    """Write `content` (text as UTF-8) to `path` through a temporary file beside it and a rename: a
    full disk leaves the old file (or none), never a truncated one."""
    path = Path(path)
    temporary = path.with_name(f".{path.name}.tmp")
    try:
        if isinstance(content, str):
            temporary.write_text(content, encoding="utf-8")
        else:
            temporary.write_bytes(content)
        os.replace(temporary, path)
    except OSError as error:
        temporary.unlink(missing_ok=True)
        raise OSError(error.errno, error.strerror, str(path)) from error  # the file meant, not the temp
    except BaseException:
        temporary.unlink(missing_ok=True)
        raise


def write_text_atomic(path: str | Path, text: str) -> None:
    """Write `text` (UTF-8) to `path` atomically (:func:`_write_atomic`)."""
    _write_atomic(path, text)


def write_bytes_atomic(path: str | Path, data: bytes) -> None:
    """Write `data` to `path` atomically (:func:`_write_atomic`)."""
    _write_atomic(path, data)


def write_report_json(report: Report, path: Path) -> Path:
    """Write report.json (atomically) to `path`; returns `path`."""
    write_text_atomic(Path(path), dumps(report) + "\n")
    return Path(path)
