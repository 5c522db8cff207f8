"""Current setpoint filters of the virtual drive.

The contract is ``drive-model.md``, section "Current setpoint filters": each filter is a continuous
prototype F(s) with unity DC gain, discretised by the Tustin (bilinear) transform at the velocity
loop's sample time with prewarping, so that the discrete response equals the prototype exactly at
one chosen frequency (sqrt(wZ wP) for the lag filters, wN for the notch, wP for the low passes).

All frequencies named ``f*`` are in Hz, ``w* = 2 pi f*`` in rad/s, sample times in s. The discrete
sections are biquads with coefficients ``[b0, b1, b2, a1, a2]`` (a0 normalised to 1), run in
transposed direct form II exactly as :func:`filter_signal` does.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass
from numbers import Real
from typing import Any

import numpy as np

__all__ = [
    "FIELD_RANGES",
    "FIELDS_USED",
    "FILTER_FIELDS",
    "FILTER_TYPES",
    "FilterError",
    "FilterSpec",
    "coefficient_response",
    "continuous_tf",
    "discrete_coefficients",
    "discrete_coefficients_batch",
    "discrete_response",
    "filter_signal",
    "prewarp_rad_s",
    "validate_filter",
]

FILTER_TYPES: tuple[str, ...] = ("off", "lag1", "lag2", "notch", "lowpass1", "lowpass2")
FILTER_FIELDS: tuple[str, ...] = ("fZ", "fP", "DZ", "DP", "fN", "Dz", "Dp")

# Allowed ranges (inclusive) and units; the drive's parameter table reads this, so keep it as data.
FIELD_RANGES: dict[str, tuple[float, float, str]] = {
    "fZ": (1.0, 1800.0, "Hz"),
    "fP": (1.0, 1800.0, "Hz"),
    "fN": (1.0, 1800.0, "Hz"),
    "DZ": (0.01, 5.0, "1"),
    "DP": (0.01, 5.0, "1"),
    "Dz": (0.0, 5.0, "1"),  # Dz = 0 is a true notch (zero gain at fN)
    "Dp": (0.01, 5.0, "1"),
}

# Which fields each filter type reads; the others are kept (and validated) but have no effect.
FIELDS_USED: dict[str, tuple[str, ...]] = {
    "off": (),
    "lag1": ("fZ", "fP"),
    "lag2": ("fZ", "fP", "DZ", "DP"),
    "notch": ("fN", "Dz", "Dp"),
    "lowpass1": ("fP",),
    "lowpass2": ("fP", "DP"),
}

_TWO_PI = 2.0 * math.pi


class FilterError(ValueError):
    """An invalid filter specification or discretisation request.

    The message names the offending field and its allowed range, e.g.
    ``filter field 'fZ' = 2500.0 Hz is out of range [1, 1800] Hz``.
    """


def _unit_suffix(unit: str) -> str:
    # Dimensionless fields carry the unit "1", which reads badly after a number.
    return "" if unit == "1" else f" {unit}"


def _range_text(field: str) -> str:
    lo, hi, unit = FIELD_RANGES[field]
    return f"[{lo:g}, {hi:g}]{_unit_suffix(unit)}"


@dataclass(frozen=True)
class FilterSpec:
    """One current setpoint filter section.

    Parameters
    ----------
    type : str
        One of :data:`FILTER_TYPES`.
    fZ, fP : float
        Zero and pole frequency of the lag filters, Hz; ``fP`` is also the low passes' corner, Hz.
    DZ, DP : float
        Damping of the second-order lag's zero and pole pair (``DP`` also for ``lowpass2``), 1.
    fN : float
        Notch centre frequency, Hz.
    Dz, Dp : float
        Damping of the notch's zero and pole pair, 1; the gain at fN is Dz/Dp.

    Notes
    -----
    Construction does not validate (so that a parameter table can hold and report a bad entry);
    use :func:`validate_filter`, or :meth:`with_changes`, which always validates. Integer values are
    stored as floats so that equal specs compare and hash equal.
    """

    type: str = "off"
    fZ: float = 100.0
    fP: float = 100.0
    DZ: float = 0.5
    DP: float = 0.5
    fN: float = 500.0
    Dz: float = 0.0
    Dp: float = 0.5

    def __post_init__(self) -> None:
        for name in FILTER_FIELDS:
            value = getattr(self, name)
            # Coerce ints / numpy scalars; leave anything else for validate_filter to reject.
            if isinstance(value, Real) and not isinstance(value, bool) and type(value) is not float:
                object.__setattr__(self, name, float(value))

    def with_changes(self, **changes: Any) -> FilterSpec:
        """Return a new, validated spec with some fields replaced; ``self`` is left unchanged.

        Parameters
        ----------
        **changes
            New values for ``type`` and/or any of :data:`FILTER_FIELDS` (Hz for ``f*``, 1 for ``D*``).

        Raises
        ------
        FilterError
            For an unknown field name, or if the resulting spec is invalid.
        """
        known = ("type", *FILTER_FIELDS)
        for name in changes:
            if name not in known:
                raise FilterError(f"unknown filter field {name!r}; known fields: {', '.join(known)}")
        new = dataclasses.replace(self, **changes)
        validate_filter(new)
        return new


def validate_filter(spec: FilterSpec) -> None:
    """Check that ``spec`` has a known type and every field finite and in range.

    All fields are checked, also those the type does not use, so that a stored spec stays valid
    when only its type is changed later.

    Raises
    ------
    FilterError
        Naming the field and its allowed range.
    """
    if not isinstance(spec.type, str) or spec.type not in FILTER_TYPES:
        raise FilterError(f"filter field 'type' = {spec.type!r} is not one of: {', '.join(FILTER_TYPES)}")
    for name in FILTER_FIELDS:
        value = getattr(spec, name)
        lo, hi, unit = FIELD_RANGES[name]
        if isinstance(value, bool) or not isinstance(value, Real):
            raise FilterError(
                f"filter field {name!r} = {value!r} is not a number; allowed range {_range_text(name)}"
            )
        value = float(value)
        if not math.isfinite(value):
            raise FilterError(
                f"filter field {name!r} = {value!r}{_unit_suffix(unit)} is not finite; "
                f"allowed range {_range_text(name)}"
            )
        if not lo <= value <= hi:
            raise FilterError(
                f"filter field {name!r} = {value!r}{_unit_suffix(unit)} is out of range {_range_text(name)}"
            )


def _prototype(kind: str, p: Mapping[str, Any]) -> tuple[list[Any], list[Any]]:
    """Coefficients of F(s) = b(s)/a(s) for the fields `p` of a `kind` filter, highest power first.

    Each coefficient is a float or an array broadcast over the fields' arrays (a batch of filters)."""
    if kind == "off":
        return [1.0], [1.0]
    if kind == "lag1":
        wZ, wP = _TWO_PI * p["fZ"], _TWO_PI * p["fP"]
        # (s + wZ)/(s + wP) * wP/wZ: the factor makes the DC gain 1
        k = wP / wZ
        return [k, k * wZ], [1.0, wP]
    if kind == "lag2":
        wZ, wP = _TWO_PI * p["fZ"], _TWO_PI * p["fP"]
        k = (wP / wZ) ** 2
        return [k, k * 2.0 * p["DZ"] * wZ, k * wZ * wZ], [1.0, 2.0 * p["DP"] * wP, wP * wP]
    if kind == "notch":
        wN = _TWO_PI * p["fN"]
        return [1.0, 2.0 * p["Dz"] * wN, wN * wN], [1.0, 2.0 * p["Dp"] * wN, wN * wN]
    wP = _TWO_PI * p["fP"]
    if kind == "lowpass1":
        return [wP], [1.0, wP]
    if kind == "lowpass2":
        return [wP * wP], [1.0, 2.0 * p["DP"] * wP, wP * wP]
    raise FilterError(f"filter type {kind!r} is not one of: {', '.join(FILTER_TYPES)}")


def _prewarp(kind: str, p: Mapping[str, Any]) -> Any:
    """The Tustin match frequency of :func:`prewarp_rad_s` for fields `p` (floats or arrays), rad/s."""
    if kind in ("lag1", "lag2"):
        return _TWO_PI * np.sqrt(p["fZ"] * p["fP"])
    if kind == "notch":
        return _TWO_PI * p["fN"]
    if kind in ("lowpass1", "lowpass2"):
        return _TWO_PI * p["fP"]
    return math.nan


def _tustin(kind: str, p: Mapping[str, Any], ts: float) -> np.ndarray:
    """``[b0, b1, b2, a1, a2]`` of the prewarped Tustin map of the prototype, shape (..., 5).

    Substitutes s = K (z - 1)/(z + 1) with K = w0 / tan(w0 ts / 2); no range checks here."""
    if kind == "off":
        return np.array([1.0, 0.0, 0.0, 0.0, 0.0])
    w0 = _prewarp(kind, p)
    K = w0 / np.tan(0.5 * w0 * ts)
    b, a = _prototype(kind, p)
    order = len(a) - 1
    # Pad the numerator to the denominator's order (low passes have a constant numerator).
    b = [0.0] * (order + 1 - len(b)) + b
    if order == 1:
        # (c1 s + c0)/(d1 s + d0) with s = K (z-1)/(z+1), times (z+1)/(z+1):
        # [(c1 K + c0) + (c0 - c1 K) z^-1] / [(d1 K + d0) + (d0 - d1 K) z^-1]
        c1, c0 = b
        d1, d0 = a
        a0 = d1 * K + d0
        coeffs = [(c1 * K + c0) / a0, (c0 - c1 * K) / a0, 0.0, (d0 - d1 * K) / a0, 0.0]
    else:
        # (c2 s^2 + c1 s + c0)/(d2 s^2 + d1 s + d0), times (z+1)^2/(z+1)^2, per power of z^-1:
        # z^0: c2 K^2 + c1 K + c0;  z^-1: 2 (c0 - c2 K^2);  z^-2: c2 K^2 - c1 K + c0
        c2, c1, c0 = b
        d2, d1, d0 = a
        K2 = K * K
        a0 = d2 * K2 + d1 * K + d0
        coeffs = [
            (c2 * K2 + c1 * K + c0) / a0,
            2.0 * (c0 - c2 * K2) / a0,
            (c2 * K2 - c1 * K + c0) / a0,
            2.0 * (d0 - d2 * K2) / a0,
            (d2 * K2 - d1 * K + d0) / a0,
        ]
    return np.stack(np.broadcast_arrays(*coeffs), axis=-1).astype(float)


def _fields(spec: FilterSpec) -> dict[str, float]:
    return {name: getattr(spec, name) for name in FILTER_FIELDS}


def continuous_tf(spec: FilterSpec) -> tuple[np.ndarray, np.ndarray]:
    """Continuous prototype F(s) = b(s)/a(s) of ``spec`` (drive-model.md).

    Parameters
    ----------
    spec : FilterSpec
        Validated on entry.

    Returns
    -------
    b, a : numpy.ndarray
        Polynomial coefficients in s (s in rad/s), highest power first. ``off`` gives ``([1], [1])``.
        The low passes' numerators are the constant only (``[wP]`` and ``[wP^2]``).
    """
    validate_filter(spec)
    b, a = _prototype(spec.type, _fields(spec))
    return np.array(b, dtype=float), np.array(a, dtype=float)


def prewarp_rad_s(spec: FilterSpec) -> float:
    """Frequency at which the Tustin discretisation matches the prototype exactly, rad/s.

    sqrt(wZ wP) for ``lag1``/``lag2`` (where the lag filter's phase lag peaks), wN for ``notch``,
    wP for the low passes, and nan for ``off`` (nothing to discretise).
    """
    validate_filter(spec)
    return float(_prewarp(spec.type, _fields(spec)))


def _check_ts(ts: float) -> float:
    try:
        value = float(ts)
    except (TypeError, ValueError):
        raise FilterError(f"sample time ts = {ts!r} s is not a number") from None
    if not (math.isfinite(value) and value > 0.0):
        raise FilterError(f"sample time ts = {ts!r} s must be finite and > 0")
    return value


def discrete_coefficients(spec: FilterSpec, ts: float) -> np.ndarray:
    """Tustin-with-prewarping discretisation of ``spec`` at sample time ``ts``.

    Substitutes s = K (z - 1)/(z + 1) with K = w0 / tan(w0 ts / 2), w0 = :func:`prewarp_rad_s`,
    into the prototype of :func:`continuous_tf`.

    Parameters
    ----------
    spec : FilterSpec
        Validated on entry.
    ts : float
        Sample time, s (the velocity loop's 1/4000 s in the drive).

    Returns
    -------
    numpy.ndarray
        Shape (5,): ``[b0, b1, b2, a1, a2]`` with a0 = 1, for
        H(z) = (b0 + b1 z^-1 + b2 z^-2) / (1 + a1 z^-1 + a2 z^-2). First-order types have
        b2 = a2 = 0; ``off`` gives ``[1, 0, 0, 0, 0]``.

    Raises
    ------
    FilterError
        If the spec is invalid, ts is not a positive number, or w0 ts/2 >= pi/2 (w0 at or above
        the Nyquist frequency pi/ts, where tan() has no finite positive value).
    """
    validate_filter(spec)
    ts = _check_ts(ts)
    if spec.type != "off":
        w0 = prewarp_rad_s(spec)
        if 0.5 * w0 * ts >= 0.5 * math.pi:
            raise FilterError(
                f"filter {spec.type!r}: prewarp frequency {w0 / _TWO_PI:g} Hz is at or above the Nyquist "
                f"frequency {0.5 / ts:g} Hz of ts = {ts:g} s"
            )
    return _tustin(spec.type, _fields(spec), ts)


def discrete_coefficients_batch(kind: str, params: Mapping[str, Any], ts: float) -> np.ndarray:
    """:func:`discrete_coefficients` for many filters of one type at once.

    Parameters
    ----------
    kind : str
        One of :data:`FILTER_TYPES`.
    params : mapping
        Exactly the fields :data:`FIELDS_USED` lists for `kind` (Hz for ``f*``, 1 for ``D*``), each an
        array of one shape (c,) (or broadcastable to a common one).
    ts : float
        Sample time, s.

    Returns
    -------
    numpy.ndarray
        Shape (c, 5), row i equal to ``discrete_coefficients(FilterSpec(kind, **row i of params), ts)``.
        A row whose fields are not finite, out of :data:`FIELD_RANGES` or put the prewarp frequency
        at or above Nyquist is NaN (a batch holds candidates a search may place anywhere). ``off``
        gives one row ``[1, 0, 0, 0, 0]`` of shape (1, 5), to broadcast.

    Raises
    ------
    FilterError
        For an unknown type, a bad ts, or fields missing from or foreign to `kind`.
    """
    if kind not in FILTER_TYPES:
        raise FilterError(f"filter type {kind!r} is not one of: {', '.join(FILTER_TYPES)}")
    ts = _check_ts(ts)
    used = FIELDS_USED[kind]
    if set(params) != set(used):
        raise FilterError(
            f"a {kind!r} filter takes the fields ({', '.join(used)}), got ({', '.join(params)})"
        )
    if kind == "off":
        return _tustin(kind, {}, ts)[None, :]
    values = np.broadcast_arrays(*(np.atleast_1d(np.asarray(params[name], float)) for name in used))
    arrays = dict(zip(used, values, strict=True))
    valid = np.ones(arrays[used[0]].shape, bool)
    for name, value in arrays.items():
        lo, hi, _ = FIELD_RANGES[name]
        valid &= np.isfinite(value) & (value >= lo) & (value <= hi)
    # invalid rows get harmless fields for the arithmetic, then NaN
    safe = {name: np.where(valid, value, FIELD_RANGES[name][0]) for name, value in arrays.items()}
    valid &= 0.5 * _prewarp(kind, safe) * ts < 0.5 * math.pi
    coefficients = _tustin(kind, safe, ts)
    coefficients[~valid] = np.nan
    return coefficients


def coefficient_response(coefficients: np.ndarray, f_hz: np.ndarray, ts: float) -> np.ndarray:
    """H(z) at z = exp(j 2 pi f ts) of biquads ``[b0, b1, b2, a1, a2]``, shape (..., 5).

    The result has shape ``coefficients.shape[:-1] + f_hz.shape`` (one response per biquad)."""
    c = np.asarray(coefficients, dtype=float)
    f_hz = np.asarray(f_hz, dtype=float)
    b0, b1, b2, a1, a2 = (v.reshape(v.shape + (1,) * f_hz.ndim) for v in np.moveaxis(c, -1, 0))
    zi = np.exp(-1j * _TWO_PI * f_hz * ts)  # z^-1
    return (b0 + zi * (b1 + zi * b2)) / (1.0 + zi * (a1 + zi * a2))


def discrete_response(spec: FilterSpec, f_hz: np.ndarray, ts: float) -> np.ndarray:
    """Complex frequency response of the discretised filter.

    Parameters
    ----------
    spec : FilterSpec
        The filter.
    f_hz : array_like
        Frequencies, Hz (any shape; the result has the same shape).
    ts : float
        Sample time, s.

    Returns
    -------
    numpy.ndarray
        H(z) at z = exp(j 2 pi f ts), complex, dimensionless.
    """
    return coefficient_response(discrete_coefficients(spec, ts), f_hz, ts)


def filter_signal(coefficients: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Run one biquad section over a signal, as the firmware does (reference implementation).

    Transposed direct form II, states starting at 0, per sample::

        y  = b0 x + s1
        s1 = b1 x - a1 y + s2
        s2 = b2 x - a2 y

    Parameters
    ----------
    coefficients : array_like
        ``[b0, b1, b2, a1, a2]`` as from :func:`discrete_coefficients`.
    x : array_like
        Input samples (1-D), e.g. a current setpoint in A.

    Returns
    -------
    numpy.ndarray
        Output samples, same length and units as ``x``.
    """
    c = np.asarray(coefficients, dtype=float)
    if c.shape != (5,):
        raise FilterError(f"coefficients must have shape (5,) [b0, b1, b2, a1, a2], got {c.shape}")
    b0, b1, b2, a1, a2 = (float(v) for v in c)
    xs = np.asarray(x, dtype=float)
    if xs.ndim != 1:
        raise FilterError(f"x must be 1-D, got shape {xs.shape}")
    y = np.empty_like(xs)
    s1 = s2 = 0.0
    # Plain floats in the loop: several times faster than indexing numpy scalars.
    for n, xn in enumerate(xs.tolist()):
        yn = b0 * xn + s1
        s1 = b1 * xn - a1 * yn + s2
        s2 = b2 * xn - a2 * yn
        y[n] = yn
    return y
