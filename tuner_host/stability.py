"""Closed-loop stability of a sampled velocity loop by the Nyquist criterion on its frequency response.

Margins alone can be fooled: a loop whose phase crosses -180 deg several times, or that never reaches
0 dB on the grid, has margins that say little. The Nyquist criterion counts the closed-loop poles
outside the unit circle from the open loop L(e^{j w Ts}) alone, so it holds for measured data too.

The discrete loop L(z) = C(z) F(z) G(z) has `integrators` poles at z = 1 (the rigid body's, and the
PI's when the integral is on) and none outside the unit circle (a passive mechanism). Going round the
unit circle counter-clockwise, with a small detour outside it around z = 1, the exterior of the circle
holds Z closed-loop poles with

    Z = -(2 D - k pi) / (2 pi)

where D is the change of arg(1 + L) from w = 0+ to the Nyquist frequency and k the number of
integrators (the detour turns L by -k pi; the lower half of the circle mirrors the upper one).
Stable: Z = 0, i.e. arg(1 + L) goes from -k 90 deg at w = 0+ to 0 at Nyquist without winding round.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["NyquistCount", "NyquistResult", "count_unstable_poles", "integrators", "nyquist"]

_TOP_GAIN = 0.5  # |L| at the highest bin below this: 1 + L cannot wind round 0 on the way to Nyquist


def integrators(tn_s: float) -> int:
    """Poles at z = 1 of the velocity loop: the rigid body's, and the PI's when Tn > 0 (s)."""
    return 2 if tn_s > 0 else 1


@dataclass(frozen=True)
class NyquistResult:
    """Outcome of :func:`nyquist`.

    Attributes
    ----------
    unstable_poles : int
        Closed-loop poles outside the unit circle (Z), or -1 if the data cannot certify it.
    certified : bool
        The grid reaches far enough at both ends for the count to hold.
    reason : str
        Why not certified (empty when certified).
    """

    unstable_poles: int
    certified: bool
    reason: str = ""

    @property
    def stable(self) -> bool:
        return self.certified and self.unstable_poles == 0


@dataclass(frozen=True)
class NyquistCount:
    """Outcome of :func:`count_unstable_poles`, one entry per loop (arrays of the loops' shape).

    Attributes
    ----------
    unstable_poles : numpy.ndarray
        Z per loop, int; -1 where the data cannot certify it.
    fault : numpy.ndarray
        Why not certified, int: 0 certified, :data:`NONFINITE`, :data:`TOP_GAIN` or :data:`LOW_PHASE`.
    low_phase_rad : numpy.ndarray
        arg L at the lowest bin on the branch nearest the integrators' asymptote, rad.
    """

    unstable_poles: np.ndarray
    fault: np.ndarray
    low_phase_rad: np.ndarray

    @property
    def stable(self) -> np.ndarray:
        return (self.fault == 0) & (self.unstable_poles == 0)


NONFINITE, TOP_GAIN, LOW_PHASE = 1, 2, 3  # NyquistCount.fault codes


def count_unstable_poles(L: np.ndarray, integrators: np.ndarray | int) -> NyquistCount:
    """The Nyquist count of :func:`nyquist` for many loops at once.

    Parameters
    ----------
    L : numpy.ndarray
        Open loops (..., n) on one ascending grid (as for :func:`nyquist`), complex.
    integrators : numpy.ndarray or int
        Poles at z = 1 per loop (1 or 2), broadcast to ``L.shape[:-1]``.
    """
    L = np.asarray(L, dtype=complex)
    k = np.broadcast_to(np.asarray(integrators), L.shape[:-1])
    asymptote = -k * math.pi / 2
    with np.errstate(invalid="ignore"):  # non-finite loops are flagged, their arithmetic dropped
        # w = 0+ to the lowest bin: from the asymptote to arg L(f_min) at infinite |L| (the branch of
        # arg L nearest the asymptote), then along the ray to 1 + L(f_min).
        phi = np.angle(L[..., 0])
        phi = phi + 2 * math.pi * np.round((asymptote - phi) / (2 * math.pi))
        ends = L[..., [0, -1]]
        first, last = np.moveaxis(np.arctan2(ends.imag, 1.0 + ends.real), -1, 0)  # arg(1 + L)
        start = phi + _wrap(first - phi)
        change = start + last - first + 2 * math.pi * _cut_crossings(L) - asymptote
        winding = (2 * change - k * math.pi) / (2 * math.pi)  # counter-clockwise turns of the contour
    fault = np.select(
        [
            ~_finite(L),
            ~(np.abs(L[..., -1]) < _TOP_GAIN),
            ~(np.abs(phi - asymptote) < math.pi / 2),
        ],
        [NONFINITE, TOP_GAIN, LOW_PHASE],
        0,
    )
    poles = np.where(fault == 0, np.round(-np.where(fault == 0, winding, 0.0)), -1).astype(int)
    return NyquistCount(poles, fault, phi)


def nyquist(f_hz: np.ndarray, L: np.ndarray, integrators: int) -> NyquistResult:
    """Count the closed-loop poles outside the unit circle from the sampled open loop.

    Parameters
    ----------
    f_hz : numpy.ndarray
        Ascending bin frequencies, Hz, from low (where |L| is large or its phase still that of the
        integrators) up to near the Nyquist frequency of the velocity loop.
    L : numpy.ndarray
        Open loop at `f_hz`, complex (dense enough that arg(1 + L) moves less than half a turn
        between neighbouring bins).
    integrators : int
        Poles of L at z = 1: 1 for a P controller on an integrating plant, 2 with the PI's integral.

    Returns
    -------
    NyquistResult

    Notes
    -----
    Below the lowest bin L is taken to keep its phase there while its magnitude grows to infinity
    (the integrators dominate at w -> 0): 1 + L then runs along a ray from infinity in direction
    arg L(f_min), without winding. Above the highest bin |L| < 0.5 is required, so 1 + L stays in the
    right half plane up to Nyquist; otherwise the result is not certified. The count itself is
    :func:`count_unstable_poles`.
    """
    f_hz = np.asarray(f_hz, dtype=float)
    L = np.asarray(L, dtype=complex)
    if integrators not in (1, 2):
        raise ValueError(f"integrators must be 1 or 2 (got {integrators})")
    if f_hz.ndim != 1 or f_hz.shape != L.shape or f_hz.size < 2:
        raise ValueError("f_hz and L must be 1-D arrays of the same length >= 2")
    count = count_unstable_poles(L, integrators)
    fault = int(count.fault)
    if fault == NONFINITE:
        return NyquistResult(-1, False, "L has non-finite bins")
    if fault == TOP_GAIN:
        return NyquistResult(
            -1, False, f"|L| at the highest bin ({f_hz[-1]:.0f} Hz) is {abs(L[-1]):.2f}, not < {_TOP_GAIN}"
        )
    if fault == LOW_PHASE:
        return NyquistResult(
            -1,
            False,
            f"the phase of L at the lowest bin ({math.degrees(float(count.low_phase_rad)):.0f} deg) is not "
            f"within 90 deg of the integrators' {math.degrees(-integrators * math.pi / 2):.0f} deg",
        )
    return NyquistResult(int(count.unstable_poles), True)


def _cut_crossings(L: np.ndarray) -> np.ndarray:
    """Net counter-clockwise crossings of the negative real axis by 1 + L from bin to bin, per loop
    (the last axis the bins): minus the 2 pi jumps of their principal argument (``arctan2``,
    in [-pi, pi]) that np.unwrap's rule (a step of more than half a turn is a wrap) takes out.

    Under that rule a step wraps exactly when its two points lie on opposite sides of the branch cut
    (by the sign bit of Im L, as arctan2 reads it: +0 above, -0 below) and the segment between them meets
    the real axis left of 0. Only the few steps where the sign of Im L changes are looked at: no arctan2
    over all bins.
    """
    n = L.shape[-1]
    flat = L.reshape(-1, n)
    below = np.signbit(flat.imag)
    loop, i = np.nonzero(below[:, 1:] != below[:, :-1])
    z0, z1 = flat[loop, i], flat[loop, i + 1]
    x0, y0, x1, y1 = 1.0 + z0.real, z0.imag, 1.0 + z1.real, z1.imag
    upward = below[loop, i]  # from below the cut to above it (arg jumps from -pi to +pi)
    # with x0 and x1 of opposite signs the segment meets the axis at (x0 y1 - y0 x1) / (y1 - y0)
    left = np.where((x0 < 0) == (x1 < 0), x0 < 0, (x0 * y1 - y0 * x1 < 0) == upward)
    counts = np.bincount(loop[left], np.where(upward[left], -1.0, 1.0), minlength=flat.shape[0])
    return counts.reshape(L.shape[:-1])


def _finite(L: np.ndarray) -> np.ndarray:
    """Every bin of each loop finite: max - min of the real and imaginary parts is NaN or inf where one
    is not (two reductions instead of a boolean array over all bins)."""
    parts = np.ascontiguousarray(L).view(float)
    with np.errstate(invalid="ignore"):  # inf - inf
        return np.isfinite(parts.max(axis=-1) - parts.min(axis=-1))


def _wrap(angle: np.ndarray) -> np.ndarray:
    """`angle` wrapped to (-pi, pi]."""
    return math.pi - np.mod(math.pi - angle, 2 * math.pi)
