"""The tuning report as people read it: the plots (PNG), one self-contained report.html and the console
table.

The input is a report.json dictionary (``report_json.Report``; what the keys hold and their units are
described there). Metric values may be missing (None), NaN or infinite (e.g. no phase crossover: gain
margin inf); they are shown as "—" (missing) or "∞". Optional curves (before, verified, step, gain
increase) that are missing or null simply leave out their lines or their plot. The HTML is the jinja2
template ``templates/report.html`` (autoescaped); this module computes what its tables show.
"""

from __future__ import annotations

import base64
import logging
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import jinja2
import matplotlib
import numpy as np

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from rich.table import Table  # noqa: E402

from drive_emulator.contract.filters import FIELDS_USED  # noqa: E402

from .metrics import crossover_hz, peaking_oval  # noqa: E402
from .report_json import complex_from_json, write_report_json  # noqa: E402
from .rule import VARIANT_FACTORS  # noqa: E402

__all__ = [
    "METRICS",
    "PLOT_NAMES",
    "POSITION_PLOT_NAMES",
    "console_table",
    "position_console_table",
    "write_html",
    "write_plots",
    "write_report",
]

log = logging.getLogger(__name__)

DPI = 150
FIGSIZE = (8.0, 6.0)
PLOT_NAMES: tuple[str, ...] = (
    "open_loop_bode",
    "closed_loop_bode",
    "nichols",
    "coherence",
    "gain_increase",
    "step_response",
)
POSITION_PLOT_NAMES: tuple[str, ...] = ("position_loop_bode", "position_move")
"""The position stage's plots, written where the report has a ``position`` section."""

# (key, label, format, unit) of the loop metrics M
METRICS: tuple[tuple[str, str, str, str], ...] = (
    ("bandwidth_hz", "Bandwidth (-3 dB)", "{:.1f}", "Hz"),
    ("peaking_db", "Peaking (max |T|)", "{:.2f}", "dB"),
    ("gain_margin_db", "Gain margin", "{:.1f}", "dB"),
    ("phase_margin_deg", "Phase margin", "{:.1f}", "°"),
    ("crossover_hz", "Crossover (|L| = 1)", "{:.1f}", "Hz"),
)
STEP_METRICS: tuple[tuple[str, str, str, float, str], ...] = (
    ("overshoot_pct", "Overshoot", "{:.1f}", 1.0, "%"),
    ("rise_time_s", "Rise time (10-90 %)", "{:.2f}", 1e3, "ms"),
    ("settling_time_s", "Settling time", "{:.2f}", 1e3, "ms"),
)
MISSING = "—"

COLORS = {"before": "tab:gray", "predicted": "tab:blue", "verified": "tab:red"}

_FACTORS = " and ".join(f"x{f:g}" for f in VARIANT_FACTORS)  # the rule's variants, one at a time


# --------------------------------------------------------------------------------------------------
# Small helpers
# --------------------------------------------------------------------------------------------------
def _get(d: Any, *keys: str) -> Any:
    """``d[k1][k2]...`` or None where anything on the way is missing."""
    for key in keys:
        if not isinstance(d, Mapping):
            return None
        d = d.get(key)
    return d


def _number(v: Any) -> float | None:
    """``v`` as float, or None when missing / not a number (NaN stays NaN, inf stays inf)."""
    if v is None or isinstance(v, bool):
        return None
    try:
        return float(v)
    except (TypeError, ValueError):
        return None


def _finite(v: Any) -> float | None:
    x = _number(v)
    return x if x is not None and math.isfinite(x) else None


def _fmt(v: Any, spec: str = "{:.4g}", unit: str = "", scale: float = 1.0) -> str:
    x = _number(v)
    if x is None:
        return MISSING if v is None else str(v)
    if math.isnan(x):
        return MISSING
    if math.isinf(x):
        return "∞" if x > 0 else "-∞"
    text = spec.format(x * scale)
    if not unit:
        return text
    return f"{text}{unit}" if unit in ("°", "%") else f"{text} {unit}"


def _array(v: Any) -> np.ndarray | None:
    if v is None:
        return None
    a = np.asarray(v, dtype=float).ravel()
    return a if a.size else None


def _complex(v: Any) -> np.ndarray | None:
    if v is None:
        return None
    z = complex_from_json(v)
    return z if z.size else None


def _db(z: np.ndarray) -> np.ndarray:
    with np.errstate(divide="ignore", invalid="ignore"):
        return 20.0 * np.log10(np.abs(z))


def _phase_deg(z: np.ndarray, ref_index: int = 0) -> np.ndarray:
    """Unwrapped phase in degrees, shifted by a multiple of 360 so the value at ``ref_index`` lies in
    (-360, 0]. NaN bins are bridged (the unwrap runs over the finite ones)."""
    phase = np.full(z.shape, np.nan)
    ok = np.isfinite(z)
    if not ok.any():
        return phase
    phase[ok] = np.degrees(np.unwrap(np.angle(z[ok])))
    ref_index = min(max(ref_index, 0), z.size - 1)
    ref = phase[ref_index] if ok[ref_index] else phase[ok][0]
    phase -= 360.0 * math.ceil(ref / 360.0)
    return phase


def _filters_from_params(params: Mapping[str, Any] | None) -> list[dict]:
    """The active filters of a drive parameter table (``filterN.type``, ``filterN.fZ``, ...)."""
    if not isinstance(params, Mapping):
        return []
    slots = sorted({k.split(".")[0] for k in params if k.startswith("filter") and k.endswith(".type")})
    out = []
    for slot in slots:
        kind = params.get(f"{slot}.type")
        if not kind or kind == "off":
            continue
        entry = {"type": kind}
        for field in FIELDS_USED.get(kind, ()):
            entry[field] = params.get(f"{slot}.{field}")
        out.append(entry)
    return out


def _param(params: Mapping[str, Any] | None, name: str) -> Any:
    if not isinstance(params, Mapping):
        return None
    for key in (f"velocity_loop.{name}", name):
        if key in params:
            return params[key]
    return None


def _filter_text(f: Mapping[str, Any]) -> str:
    kind = str(f.get("type", "?"))
    fields = FIELDS_USED.get(kind) or tuple(k for k in f if k != "type")
    parts = [kind]
    for field in fields:
        unit = "Hz" if field.startswith("f") else ""
        parts.append(f"{field} {_fmt(f.get(field), '{:.4g}', unit)}")
    return " ".join(parts)


def _filters_text(filters: Sequence[Mapping[str, Any]] | None, sep: str = "; ") -> str:
    filters = [f for f in (filters or []) if f and f.get("type") not in (None, "off")]
    return sep.join(_filter_text(f) for f in filters) if filters else "none"


def _tn_text(tn: Any) -> str:
    x = _number(tn)
    if x == 0.0:
        return "off"
    return _fmt(tn, "{:.2f}", "ms", 1e3)


def _kp_text(kp: Any) -> str:
    return _fmt(kp, "{:.4g}", "A/(rad/s)")


def _columns(report: Mapping[str, Any]) -> dict[str, dict[str, Any]]:
    """Metrics and settings of the three columns before / predicted / verified."""
    before_params = _get(report, "before", "params")
    result = report.get("result") or {}
    return {
        "before": {
            "metrics": _get(report, "before", "metrics") or {},
            "Kp": _param(before_params, "Kp"),
            "Tn": _param(before_params, "Tn"),
            "filters": _filters_from_params(before_params),
        },
        "predicted": {
            "metrics": report.get("predicted") or {},
            "Kp": result.get("Kp"),
            "Tn": result.get("Tn"),
            "filters": result.get("filters") or [],
        },
        "verified": {
            "metrics": report.get("verified") or {},
            "Kp": result.get("Kp"),
            "Tn": result.get("Tn"),
            "filters": result.get("filters") or [],
        },
    }


# --------------------------------------------------------------------------------------------------
# Plots
# --------------------------------------------------------------------------------------------------
def _loop_curves(report: Mapping[str, Any], which: str) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """(label, freq_hz, response) of the before / predicted / verified curves of L or T that exist."""
    curves = report.get("curves") or {}
    freq = _array(curves.get("freq_hz"))
    vfreq = _array(curves.get("verified_freq_hz"))
    if vfreq is None:
        vfreq = freq
    out = []
    names = ("before", "predicted", "verified") if which == "L" else ("predicted", "verified")
    for name in names:
        z = _complex(curves.get(f"{name}_{which}"))
        f = vfreq if name == "verified" else freq
        if z is None or f is None:
            continue
        if z.size != f.size:
            raise ValueError(f"curves.{name}_{which} has {z.size} points, its frequency grid {f.size}")
        out.append((name, f, z))
    return out


def _style(ax: Any, xlabel: str | None = None, ylabel: str | None = None) -> None:
    if xlabel:
        ax.set_xlabel(xlabel)
    if ylabel:
        ax.set_ylabel(ylabel)
    ax.grid(True, which="major", alpha=0.6)
    ax.grid(True, which="minor", alpha=0.2)


def _save(fig: Any, path: Path) -> Path:
    try:
        fig.savefig(path, dpi=DPI)
    finally:
        plt.close(fig)
    return path


def _ylim_db(ax: Any, arrays: Sequence[np.ndarray], low: float = -60.0, high: float = 60.0) -> None:
    values = np.concatenate([a[np.isfinite(a)] for a in arrays]) if arrays else np.array([])
    if values.size:
        lo = max(low, float(values.min()) - 3.0)
        hi = min(high, float(values.max()) + 3.0)
        if hi > lo:
            ax.set_ylim(lo, hi)


def _plot_open_loop(report: Mapping[str, Any], path: Path) -> Path | None:
    curves = _loop_curves(report, "L")
    if not curves:
        return None
    fig, (ax_m, ax_p) = plt.subplots(2, 1, sharex=True, figsize=FIGSIZE, layout="constrained")
    mags, phases = [], []
    for i, (name, f, L) in enumerate(curves):
        mag = _db(L)
        fc = _finite(crossover_hz(f, L))
        ref = int(np.argmin(np.abs(f - fc))) if fc else 0
        phase = _phase_deg(L, ref)
        mags.append(mag)
        phases.append(phase)
        color = COLORS[name]
        ax_m.semilogx(f, mag, color=color, label=name)
        ax_p.semilogx(f, phase, color=color, label=name)
        if fc:
            pm = float(np.interp(np.log10(fc), np.log10(f), phase)) + 180.0
            ax_m.plot([fc], [0.0], "o", color=color, ms=6, label=f"{name} crossover {fc:.1f} Hz")
            ax_p.plot([fc], [pm - 180.0], "o", color=color, ms=6)
            ax_p.annotate(
                f"PM {pm:.0f}°",
                (fc, pm - 180.0),
                textcoords="offset points",
                xytext=(8, 8 + 12 * i),
                color=color,
                fontsize=8,
            )
    ax_m.axhline(0.0, color="k", lw=0.9, ls="--", label="0 dB")
    ax_p.axhline(-180.0, color="k", lw=0.9, ls="--", label="-180°")
    _ylim_db(ax_m, mags)
    finite = np.concatenate([p[np.isfinite(p)] for p in phases])
    lo = max(-720.0, 90.0 * math.floor(min(float(finite.min()), -180.0) / 90.0)) if finite.size else -360.0
    hi = min(180.0, 90.0 * math.ceil(max(float(finite.max()), -90.0) / 90.0)) if finite.size else 0.0
    ax_p.set_ylim(lo, hi)
    ax_p.set_yticks(np.arange(lo, hi + 1.0, 90.0))
    _style(ax_m, ylabel="|L| [dB]")
    _style(ax_p, xlabel="Frequency [Hz]", ylabel="Phase of L [deg]")
    ax_m.legend(loc="lower left", fontsize=8, ncol=2)
    ax_p.legend(loc="lower left", fontsize=8, ncol=2)
    ax_m.set_title(f"Open loop L = V/E, node {report.get('node_id', '?')}")
    return _save(fig, path)


def _plot_closed_loop(report: Mapping[str, Any], path: Path) -> Path | None:
    curves = _loop_curves(report, "T")
    if not curves:
        return None
    target = _finite(_get(report, "target", "peaking_db"))
    fig, (ax_m, ax_p) = plt.subplots(2, 1, sharex=True, figsize=FIGSIZE, layout="constrained")
    mags = []
    for name, f, T in curves:
        mag = _db(T)
        mags.append(mag)
        phase = _phase_deg(T, 0)
        if np.isfinite(phase[0]) and phase[0] < -180.0:
            phase += 360.0  # T starts near 0 deg
        color = COLORS[name]
        bw = _finite(_get(report, name, "bandwidth_hz"))
        label = f"{name}" + (f" (bandwidth {bw:.1f} Hz)" if bw else "")
        ax_m.semilogx(f, mag, color=color, label=label)
        ax_p.semilogx(f, phase, color=color, label=name)
        if bw:
            ax_m.plot([bw], [-3.0], "o", color=color, ms=6)
    ax_m.axhline(-3.0, color="k", lw=0.9, ls="--", label="-3 dB")
    if target is not None:
        ax_m.axhline(target, color="tab:orange", lw=1.2, ls="-.", label=f"peaking target {target:g} dB")
        mags.append(np.array([target]))
    _ylim_db(ax_m, mags, low=-40.0, high=20.0)
    _style(ax_m, ylabel="|T| [dB]")
    _style(ax_p, xlabel="Frequency [Hz]", ylabel="Phase of T [deg]")
    ax_m.legend(loc="lower left", fontsize=8)
    ax_p.legend(loc="lower left", fontsize=8)
    ax_m.set_title("Closed loop T = V/R = L/(1+L)")
    return _save(fig, path)


def _plot_nichols(report: Mapping[str, Any], path: Path) -> Path | None:
    curves = [c for c in _loop_curves(report, "L") if c[0] != "before"]
    if not curves:
        return None
    target = _finite(_get(report, "target", "peaking_db"))
    fig, ax = plt.subplots(figsize=FIGSIZE, layout="constrained")
    gains = []
    for i, (name, f, L) in enumerate(curves):
        fc = _finite(crossover_hz(f, L))
        ref = int(np.argmin(np.abs(f - fc))) if fc else 0
        phase = _phase_deg(L, ref)
        gain = _db(L)
        inside = (phase >= -360.0) & (phase <= 0.0)
        gains.append(gain[inside])
        ax.plot(phase, gain, color=COLORS[name], label=f"{name} L")
        # frequency labels at a few decades along the curve
        for fmark in (10.0, 30.0, 100.0, 300.0, 1000.0):
            if f[0] <= fmark <= f[-1]:
                k = int(np.argmin(np.abs(np.log10(f) - np.log10(fmark))))
                if inside[k] and np.isfinite(gain[k]):
                    ax.plot(phase[k], gain[k], ".", color=COLORS[name], ms=7)
                    if i:
                        continue  # label the frequencies on the first curve only
                    ax.annotate(
                        f"{fmark:g} Hz",
                        (phase[k], gain[k]),
                        textcoords="offset points",
                        xytext=(4, 3),
                        fontsize=7,
                        color=COLORS[name],
                    )
    if target is not None and target > 0.0:
        _, ophase, ogain = peaking_oval(target)
        ax.fill(ophase, ogain, color="tab:orange", alpha=0.15)
        ax.plot(ophase, ogain, color="tab:orange", lw=1.5, label=f"peaking oval |T| = {target:g} dB")
        gains.append(ogain)
    ax.plot([-180.0], [0.0], "X", color="k", ms=10, label="critical point (-180°, 0 dB)")
    ax.axvline(-180.0, color="k", lw=0.7, ls=":")
    ax.axhline(0.0, color="k", lw=0.7, ls=":")
    ax.set_xlim(-360.0, 0.0)
    ax.set_xticks(np.arange(-360.0, 1.0, 45.0))
    _ylim_db(ax, gains, low=-40.0, high=40.0)
    _style(ax, xlabel="Open-loop phase [deg]", ylabel="Open-loop gain |L| [dB]")
    ax.legend(loc="upper left", fontsize=8)
    ax.set_title("Nichols chart of the open loop with the peaking oval")
    return _save(fig, path)


def _plot_coherence(report: Mapping[str, Any], path: Path) -> Path | None:
    f = _array(_get(report, "measurement", "freq_hz"))
    coh = _array(_get(report, "measurement", "coherence"))
    if f is None or coh is None:
        return None
    if f.size != coh.size:
        raise ValueError(f"measurement.coherence has {coh.size} points, measurement.freq_hz {f.size}")
    fig, ax = plt.subplots(figsize=FIGSIZE, layout="constrained")
    ax.semilogx(f, coh, color="tab:blue", lw=1.0, label="coherence")
    low = coh < 0.9
    if low.any():
        ax.semilogx(f[low], coh[low], ".", color="tab:red", ms=3, label=f"below 0.9 ({int(low.sum())} bins)")
    ax.axhline(0.9, color="tab:orange", ls="--", lw=1.2, label="0.9")
    ax.set_ylim(0.0, 1.05)
    _style(ax, xlabel="Frequency [Hz]", ylabel="Coherence [1]")
    ax.legend(loc="lower left", fontsize=8)
    exc = _get(report, "measurement", "excitation") or {}
    kind = exc.get("kind", "?")
    detail = f", {exc['prbs_bits']} bits / divider {exc.get('prbs_divider', 1)}" if "prbs_bits" in exc else ""
    ax.set_title(f"Measurement coherence ({kind}{detail}, amplitude {_fmt(exc.get('amplitude'))})")
    return _save(fig, path)


def _plot_gain_increase(report: Mapping[str, Any], path: Path) -> Path | None:
    gi = _get(report, "curves", "gain_increase")
    if not isinstance(gi, Mapping):
        return None
    f = _array(gi.get("freq_hz"))
    H = _complex(gi.get("H"))
    if f is None or H is None:
        return None
    if f.size != H.size:
        raise ValueError(f"curves.gain_increase.H has {H.size} points, its frequency grid {f.size}")
    fig, ax = plt.subplots(figsize=FIGSIZE, layout="constrained")
    mags = [_db(H)]
    ax.semilogx(f, mags[0], color="tab:blue", lw=1.0, label="gain-increase effect |H| (measured)")
    fit = _complex(gi.get("fit"))
    lead = _get(report, "fit", "lead")
    order = _get(report, "fit", "order")
    if fit is not None and fit.size == f.size:
        mags.append(_db(fit))
        label = "lead fit"
        if order and order != "none":
            label += f" (installed inverted as {order})"
        ax.semilogx(f, mags[-1], color="tab:red", lw=2.0, ls="--", label=label)
    if isinstance(lead, Mapping):
        for key, color in (("fZ", "tab:green"), ("fP", "tab:purple")):
            fx = _finite(lead.get(key))
            if fx:
                ax.axvline(fx, color=color, ls=":", lw=1.5, label=f"{key} = {fx:.1f} Hz")
        dc = _finite(lead.get("dc_gain_db"))
        if dc is not None:
            ax.axhline(dc, color="tab:gray", ls="-.", lw=1.0, label=f"DC gain {dc:.1f} dB")
    ax.axhline(0.0, color="k", lw=0.7)
    _ylim_db(ax, mags, low=-60.0, high=40.0)
    _style(ax, xlabel="Frequency [Hz]", ylabel="|H| [dB]")
    ax.legend(loc="best", fontsize=8)
    residual = _finite(_get(report, "fit", "residual_db"))
    extra = f", rms residual {residual:.2f} dB" if residual is not None else ""
    fitted = " and lead fit" if fit is not None else ""
    ax.set_title(f"Gain-increase effect of the compliant load{fitted}{extra}")
    return _save(fig, path)


def _plot_step(report: Mapping[str, Any], path: Path) -> Path | None:
    step = _get(report, "curves", "step")
    if not isinstance(step, Mapping):
        return None
    t = _array(step.get("t_s"))
    v = _array(step.get("v"))
    if t is None or v is None:
        return None
    r = _array(step.get("r"))
    fig, ax = plt.subplots(figsize=FIGSIZE, layout="constrained")
    if r is not None and r.size == t.size:
        ax.plot(t * 1e3, r, color="k", lw=1.2, ls="--", label="r (command)")
    ax.plot(t * 1e3, v, color="tab:red", lw=1.2, label="v (velocity)")
    sm = _get(report, "verified", "step") or {}
    title = ", ".join(
        f"{label} {_fmt(sm.get(key), spec, unit, scale)}" for key, label, spec, scale, unit in STEP_METRICS
    )
    _style(ax, xlabel="Time [ms]", ylabel="Velocity [rad/s]")
    ax.legend(loc="lower right", fontsize=8)
    ax.set_title(f"Velocity step response: {title}", fontsize=10)
    return _save(fig, path)


def _plot_position_loop(report: Mapping[str, Any], path: Path) -> Path | None:
    """The position stage's open and closed loop: measured L_pos and T_pos, and L_pos predicted from the
    verified velocity loop (``position_design.position_open_loop``)."""
    curves = _get(report, "position", "curves")
    if not isinstance(curves, Mapping):
        return None
    f = _array(curves.get("freq_hz"))
    L = _complex(curves.get("measured_L"))
    T = _complex(curves.get("measured_T"))
    if f is None or L is None or T is None:
        return None
    fp = _array(curves.get("predicted_freq_hz"))
    Lp = _complex(curves.get("predicted_L"))
    fig, (ax_l, ax_t) = plt.subplots(2, 1, figsize=FIGSIZE, sharex=True, layout="constrained")
    if fp is not None and Lp is not None:
        ax_l.semilogx(fp, _db(Lp), color=COLORS["predicted"], lw=1.2, label="L_pos predicted")
        ax_t.semilogx(fp, _db(Lp / (1 + Lp)), color=COLORS["predicted"], lw=1.2, label="T_pos predicted")
    ax_l.semilogx(f, _db(L), color=COLORS["verified"], lw=1.0, ls="--", label="L_pos measured")
    ax_t.semilogx(f, _db(T), color=COLORS["verified"], lw=1.0, ls="--", label="T_pos measured")
    target = _number(_get(report, "position", "target_peaking_db"))
    if target is not None:
        ax_t.axhline(target, color="k", lw=0.8, ls=":", label=f"target {target:g} dB")
    ax_t.axhline(-3.0, color="gray", lw=0.8, ls=":")
    _ylim_db(ax_l, [_db(L)])
    ax_t.set_ylim(-30, 6)
    _style(ax_l, ylabel="|L_pos| [dB]")
    _style(ax_t, xlabel="Frequency [Hz]", ylabel="|T_pos| [dB]")
    ax_l.legend(loc="lower left", fontsize=8)
    ax_t.legend(loc="lower left", fontsize=8)
    kv = _number(_get(report, "position", "Kv"))
    ax_l.set_title(f"Position loop, Kv = {_fmt(kv, '{:.4g}', '1/s')}", fontsize=10)
    return _save(fig, path)


def _plot_position_move(report: Mapping[str, Any], path: Path) -> Path | None:
    """The verification move: demand and position, and the following error."""
    move = _get(report, "position", "move")
    curve = move.get("curve") if isinstance(move, Mapping) else None
    if not isinstance(curve, Mapping):
        return None
    t = _array(curve.get("t_s"))
    demand = _array(curve.get("demand_rad"))
    position = _array(curve.get("position_rad"))
    error = _array(curve.get("following_error_rad"))
    if t is None or demand is None or position is None or error is None:
        return None
    fig, (ax_p, ax_e) = plt.subplots(2, 1, figsize=FIGSIZE, sharex=True, layout="constrained")
    ax_p.plot(t * 1e3, demand, color="k", lw=1.2, ls="--", label="demand")
    ax_p.plot(t * 1e3, position, color="tab:red", lw=1.0, label="position (encoder)")
    ax_e.plot(t * 1e3, error * 1e3, color="tab:red", lw=1.0, label="following error")
    window = _number(move.get("position_window_rad"))
    if window is not None:
        for sign in (1, -1):
            ax_e.axhline(sign * window * 1e3, color="gray", lw=0.8, ls=":")
    _style(ax_p, ylabel="Position [rad]")
    _style(ax_e, xlabel="Time [ms]", ylabel="Following error [mrad]")
    ax_p.legend(loc="lower right", fontsize=8)
    ax_p.set_title(
        f"Move of {_fmt(move.get('distance_rad'), '{:.3g}', 'rad')}: following error peak "
        f"{_fmt(move.get('following_error_peak_rad'), '{:.3g}', 'mrad', 1e3)}, RMS "
        f"{_fmt(move.get('following_error_rms_rad'), '{:.3g}', 'mrad', 1e3)}",
        fontsize=10,
    )
    return _save(fig, path)


_PLOTTERS = {
    "open_loop_bode": _plot_open_loop,
    "closed_loop_bode": _plot_closed_loop,
    "nichols": _plot_nichols,
    "coherence": _plot_coherence,
    "gain_increase": _plot_gain_increase,
    "step_response": _plot_step,
    "position_loop_bode": _plot_position_loop,
    "position_move": _plot_position_move,
}


def write_plots(report: dict, out_dir: Path, *, strict: bool = False) -> dict[str, Path]:
    """Write the PNGs whose data exist; returns {name: path} (names in :data:`PLOT_NAMES` and
    :data:`POSITION_PLOT_NAMES`).

    A plot whose data are missing is left out. A plot that fails on malformed data is logged and left
    out too, so a long tuning run still gets its report; ``strict=True`` raises instead.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    written: dict[str, Path] = {}
    for name in (*PLOT_NAMES, *POSITION_PLOT_NAMES):
        try:
            path = _PLOTTERS[name](report, out_dir / f"{name}.png")
        except Exception:
            plt.close("all")
            if strict:
                raise
            log.warning("report: plot %s failed", name, exc_info=True)
            continue
        if path is not None:
            written[name] = path
    return written


# --------------------------------------------------------------------------------------------------
# HTML
# --------------------------------------------------------------------------------------------------
_CAPTIONS = {
    "open_loop_bode": "Open-loop Bode plot |L| and phase: before, predicted and verified.",
    "closed_loop_bode": "Closed-loop Bode plot |T| and phase with the -3 dB line and the peaking target.",
    "nichols": "Nichols chart of the open loop with the peaking oval |T| = target.",
    "coherence": "Coherence of the open-loop measurement.",
    "gain_increase": "Gain-increase effect of the compliant load (and the paper's lead fit, paper fig. 12).",
    "step_response": "Verified velocity step response.",
    "position_loop_bode": "Position loop: |L_pos| and |T_pos| measured (PRBS at the position demand) and "
    "predicted from the verified velocity loop.",
    "position_move": "The jerk-limited verification move: demand, position and following error.",
}

_TEMPLATES = jinja2.Environment(
    loader=jinja2.PackageLoader("tuner_host", "templates"),
    autoescape=True,
    trim_blocks=True,
    lstrip_blocks=True,
    keep_trailing_newline=True,
    undefined=jinja2.StrictUndefined,
)


def _table(header: Sequence[str], rows: Sequence[Sequence[str]], num_from: int = 1) -> dict[str, Any]:
    """A table for the template: cells from column `num_from` on are numbers (right-aligned)."""
    return {"header": list(header), "rows": [list(row) for row in rows], "num_from": num_from}


def _value_text(v: Any) -> str:
    if isinstance(v, (float, np.floating)) or (isinstance(v, (int, np.integer)) and not isinstance(v, bool)):
        return _fmt(v, "{:.6g}")
    return MISSING if v is None else str(v)


def _summary_table(report: Mapping[str, Any]) -> dict[str, Any]:
    timing = report.get("timing") or {}
    rows = [
        ("Node", _value_text(report.get("node_id"))),
        ("Plant", _value_text(report.get("plant"))),
        ("Schema", _value_text(report.get("schema"))),
        ("Peaking target", _fmt(_get(report, "target", "peaking_db"), "{:.2f}", "dB")),
        ("Wall time", _fmt(timing.get("wall_s"), "{:.1f}", "s")),
        ("Drive time", _fmt(timing.get("drive_time_s"), "{:.1f}", "s")),
    ]
    return _table(("Item", "Value"), rows, num_from=9)


def _metrics_table(cols: Mapping[str, Mapping[str, Any]]) -> dict[str, Any]:
    names = ("before", "predicted", "verified")
    rows = [
        [label] + [_fmt(cols[n]["metrics"].get(key), spec, unit) for n in names]
        for key, label, spec, unit in METRICS
    ]
    rows.append(["Kp"] + [_kp_text(cols[n]["Kp"]) for n in names])
    rows.append(["Tn"] + [_tn_text(cols[n]["Tn"]) for n in names])
    rows.append(["Filters"] + [_filters_text(cols[n]["filters"]) for n in names])
    return _table(("Quantity", "Before", "Predicted", "Verified"), rows)


def _step_table(report: Mapping[str, Any]) -> dict[str, Any] | None:
    step = _get(report, "verified", "step")
    if not isinstance(step, Mapping):
        return None
    rows = [[label, _fmt(step.get(key), spec, unit, scale)] for key, label, spec, scale, unit in STEP_METRICS]
    return _table(("Quantity", "Verified"), rows)


def _result_filters_table(report: Mapping[str, Any]) -> dict[str, Any] | None:
    rows = []
    for i, f in enumerate((report.get("result") or {}).get("filters") or [], start=1):
        kind = str(f.get("type", "?"))
        fields = FIELDS_USED.get(kind) or tuple(k for k in f if k != "type")
        text = ", ".join(
            f"{k} = {_fmt(f.get(k), '{:.4g}', 'Hz' if k.startswith('f') else '')}" for k in fields
        )
        rows.append([str(i), kind, text])
    return _table(("Slot", "Type", "Parameters"), rows, num_from=9) if rows else None


def _fit_table(report: Mapping[str, Any]) -> dict[str, Any] | None:
    """The paper's lead fit (None where the paper's analysis did not run)."""
    fit = report.get("fit")
    if not isinstance(fit, Mapping):
        return None
    lead = fit.get("lead")
    rows = [["Order", _value_text(fit.get("order"))]]
    if isinstance(lead, Mapping):
        rows += [
            ["Lead fZ", _fmt(lead.get("fZ"), "{:.1f}", "Hz")],
            ["Lead fP", _fmt(lead.get("fP"), "{:.1f}", "Hz")],
            ["Lead DZ", _fmt(lead.get("DZ"), "{:.3g}")],
            ["Lead DP", _fmt(lead.get("DP"), "{:.3g}")],
            ["DC gain", _fmt(lead.get("dc_gain_db"), "{:.2f}", "dB")],
        ]
    else:
        rows.append(["Lead", "no lead fitted"])
    rows.append(["Residual (rms)", _fmt(fit.get("residual_db"), "{:.2f}", "dB")])
    return _table(("Item", "Value"), rows, num_from=9)


def _measurement_table(report: Mapping[str, Any]) -> dict[str, Any]:
    meas = report.get("measurement") or {}
    rows = [
        ["Kp during measurement", _kp_text(meas.get("kp"))],
        ["Samples", _value_text(meas.get("samples"))],
        ["Lost samples", _value_text(meas.get("lost_samples"))],
        ["Duration", _fmt(meas.get("duration_s"), "{:.2f}", "s")],
    ]
    coh = _array(meas.get("coherence"))
    if coh is not None:
        rows.append(["Bins with coherence < 0.9", f"{int(np.sum(coh < 0.9))} of {coh.size}"])
    for k, v in (meas.get("excitation") or {}).items():
        rows.append([f"Excitation {k}", _value_text(v)])
    coherence = report.get("coherence") or {}
    if coherence.get("text"):
        rows.append(["Linearity", str(coherence["text"])])
    regime = report.get("regime") or {}
    if (regime.get("check") or {}).get("text"):
        rows.append(["Regime check", str(regime["check"]["text"])])
    if regime.get("text"):
        rows.append(["Regime", str(regime["text"])])
    return _table(("Item", "Value"), rows, num_from=9)


def _parameters_table(report: Mapping[str, Any]) -> dict[str, Any] | None:
    before = _get(report, "before", "params") or {}
    after = report.get("after_params") or {}
    rows = []
    for name in sorted(set(before) | set(after)):
        b, a = before.get(name), after.get(name)
        rows.append([name, _value_text(b), _value_text(a), "changed" if b != a else ""])
    return _table(("Parameter", "Before", "After", ""), rows, num_from=9) if rows else None


def _robustness_text(robustness: Mapping[str, Any] | None) -> str:
    if not isinstance(robustness, Mapping):
        return "-"
    worst = _fmt(robustness.get("worst_peaking_db"), "{:.2f}", "dB")
    text = f"worst {worst} ({robustness.get('worst_variant')})"
    return text + ("" if robustness.get("all_stable", True) else ", a variant unstable")


def _strategy_table(strategy: Mapping[str, Any]) -> dict[str, Any]:
    """The strategy's decisions and its robustness (and the paper's design where that ran)."""
    robustness = strategy.get("robustness") or {}
    rows = [
        ["Strategy", _value_text(strategy.get("strategy"))],
        [f"Result on J_L and c {_FACTORS}", _robustness_text(robustness)],
        ["Robust (within 1 dB of the target, all stable)", _value_text(robustness.get("holds"))],
    ]
    paper = strategy.get("paper")
    if isinstance(paper, Mapping):
        rows.append(
            [
                "Paper's design",
                f"{_fmt(_get(paper, 'predicted', 'bandwidth_hz'), '{:.1f}', 'Hz')}, "
                f"{_filters_text(paper.get('filters'))}; {_robustness_text(paper.get('robustness'))}",
            ]
        )
    inertia = strategy.get("inertia")
    if isinstance(inertia, Mapping):
        band = inertia.get("band_hz") or [None, None]
        rows += [
            [
                "Total inertia",
                f"{_fmt(inertia.get('J_total'), '{:.4g}', 'kg m^2')} "
                f"({_fmt(inertia.get('ratio'), '{:.2f}')} x J_M)",
            ],
            [
                "Inertia band",
                f"{_fmt(band[0], '{:.1f}')}-{_fmt(band[1], '{:.1f}', 'Hz')}, {inertia.get('bins')} bins",
            ],
            ["Stability guard", f"{inertia.get('guard_steps_db')} dB below the rigid rule"],
        ]
    return _table(("Item", "Value"), rows, num_from=9)


POSITION_ROWS: tuple[tuple[str, str, str, float, str], ...] = (
    ("Kv", "Position gain Kv", "{:.4g}", 1.0, "1/s"),
    ("kff_v", "Velocity feedforward kff_v", "{:.3g}", 1.0, ""),
    ("kff_a", "Acceleration feedforward kff_a", "{:.3g}", 1.0, ""),
    ("J_ff", "Feedforward inertia J_ff", "{:.4g}", 1.0, "kg m^2"),
)
MOVE_ROWS: tuple[tuple[str, str, str, float, str], ...] = (
    ("distance_rad", "Move distance", "{:.4g}", 1.0, "rad"),
    ("following_error_peak_rad", "Following error, peak", "{:.3g}", 1e3, "mrad"),
    ("following_error_rms_rad", "Following error, RMS", "{:.3g}", 1e3, "mrad"),
    ("settling_time_s", "Settling into the position window", "{:.1f}", 1e3, "ms"),
    ("overshoot_rad", "Overshoot", "{:.3g}", 1e3, "mrad"),
)


def _position_table(report: Mapping[str, Any]) -> dict[str, Any] | None:
    """The position stage: gains, predicted and measured loop figures, the move."""
    position = report.get("position")
    if not isinstance(position, Mapping) or "Kv" not in position:
        return None
    rows = [
        [label, _fmt(position.get(key), spec, unit, scale)] for key, label, spec, scale, unit in POSITION_ROWS
    ]
    predicted, measured = position.get("predicted") or {}, position.get("measured") or {}
    for key, label, spec, unit in (
        ("peaking_db", "Peaking (max |T_pos|)", "{:.2f}", "dB"),
        ("bandwidth_hz", "Position bandwidth (-3 dB)", "{:.1f}", "Hz"),
        ("crossover_hz", "Crossover (|L_pos| = 1)", "{:.1f}", "Hz"),
    ):
        rows.append(
            [
                label,
                f"{_fmt(predicted.get(key), spec, unit)} predicted, "
                f"{_fmt(measured.get(key), spec, unit)} measured",
            ]
        )
    move = position.get("move") or {}
    rows += [[label, _fmt(move.get(key), spec, unit, scale)] for key, label, spec, scale, unit in MOVE_ROWS]
    step = (position.get("step") or {}).get("metrics") or {}
    rows += [
        [f"Position step: {label.lower()}", _fmt(step.get(key), spec, unit, scale)]
        for key, label, spec, scale, unit in STEP_METRICS
    ]
    return _table(("Quantity", "Value"), rows)


def position_console_table(report: dict) -> Table | None:
    """The position stage as a console table (None without one)."""
    table = _position_table(report)
    if table is None:
        return None
    out = Table(title=f"Position loop, node {report.get('node_id', '?')}")
    out.add_column("Quantity", style="bold")
    out.add_column("Value", justify="right")
    for row in table["rows"]:
        out.add_row(*row)
    return out


def _figures(plots: Mapping[str, Path]) -> list[dict[str, str]]:
    """The plots in :data:`PLOT_NAMES` order (any others after), as base64 PNG data."""
    order = (*PLOT_NAMES, *POSITION_PLOT_NAMES)
    names = [n for n in order if n in plots] + [n for n in plots if n not in order]
    return [
        {
            "name": name,
            "caption": _CAPTIONS.get(name, name),
            "data": base64.b64encode(Path(plots[name]).read_bytes()).decode("ascii"),
        }
        for name in names
    ]


def write_html(report: dict, plots: dict[str, Path], path: Path) -> None:
    """One self-contained HTML file: inline CSS, the PNGs embedded as base64 data URIs, the tables."""
    title = f"Servo tuning report — node {report.get('node_id', '?')}"
    if report.get("plant"):
        title += f" ({report['plant']})"
    cols = _columns(report)
    result = report.get("result") or {}
    strategy = report.get("strategy")
    strategy = strategy if isinstance(strategy, Mapping) else None
    gains = [
        ["Kp", _kp_text(cols["before"]["Kp"]), _kp_text(result.get("Kp"))],
        ["Tn", _tn_text(cols["before"]["Tn"]), _tn_text(result.get("Tn"))],
    ]
    html = _TEMPLATES.get_template("report.html").render(
        title=title,
        outcome=str(report.get("outcome", "?")),
        summary=_summary_table(report),
        metrics=_metrics_table(cols),
        figures=_figures(plots),
        step=_step_table(report),
        gains=_table(("Gain", "Before", "Result"), gains),
        filters=_result_filters_table(report),
        fit=_fit_table(report),
        measurement=_measurement_table(report),
        parameters=_parameters_table(report),
        strategy=None if strategy is None else _strategy_table(strategy),
        position=_position_table(report),
        messages=[str(m) for m in report.get("messages") or []],
    )
    Path(path).write_text(html, encoding="utf-8")


def write_report(report: dict, out_dir: Path) -> dict[str, Path]:
    """Write report.json, the PNGs and report.html into ``out_dir``; returns {"json", "html", plot names}."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    json_path = write_report_json(report, out_dir / "report.json")
    plots = write_plots(report, out_dir)
    html_path = out_dir / "report.html"
    write_html(report, plots, html_path)
    return {"json": json_path, **plots, "html": html_path}


# --------------------------------------------------------------------------------------------------
# Console
# --------------------------------------------------------------------------------------------------
def console_table(report: dict) -> Table:
    """The final table, columns before / predicted / verified, rows bandwidth, peaking, gain margin,
    phase margin, crossover, filter, Kp, Tn."""
    cols = _columns(report)
    names = ("before", "predicted", "verified")
    outcome = report.get("outcome", "?")
    caption = f"outcome: {outcome}"
    if outcome == "rolled_back":
        caption += " (the drive keeps the original parameters)"
    elif outcome == "dry_run":
        caption += " (nothing written to the drive)"
    strategy = report.get("strategy") or {}
    if strategy.get("robustness"):
        caption += f"; J_L and c {_FACTORS}: {_robustness_text(strategy['robustness'])}"
    regime = report.get("regime") or {}
    if regime.get("text"):
        caption += f"\n{regime['text']}"
    title = f"Velocity loop, node {report.get('node_id', '?')}"
    if strategy.get("strategy"):
        title += f", strategy {strategy['strategy']}"
    table = Table(title=title, caption=caption)
    table.add_column("Quantity", style="bold")
    for n in names:
        table.add_column(n.capitalize(), justify="right")
    for key, label, spec, unit in METRICS:
        table.add_row(label, *(_fmt(cols[n]["metrics"].get(key), spec, unit) for n in names))
    table.add_row("Filter", *(_filters_text(cols[n]["filters"], sep="\n") for n in names))
    table.add_row("Kp", *(_kp_text(cols[n]["Kp"]) for n in names))
    table.add_row("Tn", *(_tn_text(cols[n]["Tn"]) for n in names))
    return table
