"""The fast loop evaluator: many controller designs on several plants at once, in numpy broadcasts.

Every strategy, the robustness check and the Nyquist check assess designs through here. A design is a
PI (Kp, Tn) and a chain of filter slots; a batch of c designs is evaluated on v plant responses (row 0
the nominal plant, rows 1.. its variants) at n frequency bins as one (c, v, n) open loop
L = C F G. Every reading follows the scalar functions' rules exactly, because it is the same code:
the Nyquist count is :func:`stability.count_unstable_poles` (which :func:`stability.nyquist` calls),
the crossings are :func:`metrics.fall_hz` (which :func:`metrics.crossover_hz` and
:func:`metrics.loop_metrics` call), the PI and filters are the contract's own, broadcast.

Invalid designs do not stop a batch: a filter row whose fields are out of the contract's ranges is
NaN (:func:`filter_batch`), so its loop is uncertified (not stable) on every plant, its peaking +inf and
its bandwidth, crossover and boost NaN; :func:`rule_violation` scores it with the large fixed
penalty of an unstable plant on every plant.

Units: frequencies in Hz, Kp in A/(rad/s), Tn in s, gains in dB.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from drive_emulator.contract.filters import coefficient_response, discrete_coefficients_batch
from drive_emulator.contract.model import pi_response
from drive_emulator.contract.timing import TS_V

from .metrics import closed_loop_db, fall_hz, loop_gain_db
from .rule import MAX_FILTER_BOOST_DB, MIN_FILTER_DAMPING, MIN_INTEGRAL_SHARE, PEAKING_SLACK_DB
from .stability import count_unstable_poles

__all__ = [
    "NOMINAL_PEAKING_TOLERANCE_DB",
    "NO_CROSSOVER_PENALTY",
    "UNSTABLE_PENALTY",
    "LoopAssessment",
    "assess_batch",
    "filter_batch",
    "integrators_batch",
    "pi_batch",
    "rule_violation",
]

NOMINAL_PEAKING_TOLERANCE_DB = 1e-3
"""The nominal peaking may exceed the target by this much (rounding of a design placed on the target)."""
UNSTABLE_PENALTY = 100.0
"""rule_violation's fixed part per plant whose loop is not certified stable (the graded parts are
O(1) per dB or per share of a rule, so one unstable plant outweighs any mix of them)."""
NO_CROSSOVER_PENALTY = 10.0
"""rule_violation's fixed part for a design whose |L| never falls through 0 dB on the grid."""

_CHUNK_BYTES = 1e6  # one (chunk, v, n) complex array: a few of them at once stay in the cache


def pi_batch(kp: np.ndarray, tn_s: np.ndarray, f_hz: np.ndarray) -> np.ndarray:
    """Responses of c velocity PIs, (c, n): row i is ``contract.model.pi_response(kp[i], tn_s[i], f_hz)``.

    Tn <= 0: proportional only (integral off)."""
    kp = np.asarray(kp, dtype=float)
    tn_s = np.asarray(tn_s, dtype=float)
    return pi_response(kp[:, None], tn_s[:, None], np.asarray(f_hz, dtype=float)[None, :])


def filter_batch(kind: str, params: Mapping[str, np.ndarray], f_hz: np.ndarray) -> np.ndarray:
    """Responses of c filters of one type, (c, n).

    Row i is ``contract.filters.discrete_response(FilterSpec(type=kind, **{k: params[k][i]}), f_hz,
    TS_V)``; `params` holds exactly the FilterSpec fields `kind` uses (``FIELDS_USED[kind]``), each of
    shape (c,). A row whose fields are not finite or outside ``FIELD_RANGES`` is NaN (see the module
    notes). ``off`` takes no fields and returns ones of shape (1, n), which broadcasts.
    """
    f_hz = np.asarray(f_hz, dtype=float)
    coefficients = discrete_coefficients_batch(kind, params, TS_V)
    response = np.empty((coefficients.shape[0], f_hz.size), dtype=complex)
    rows = _chunk_rows(f_hz.size)
    with np.errstate(invalid="ignore"):  # the NaN rows of invalid filters
        for lo in range(0, response.shape[0], rows):
            response[lo : lo + rows] = coefficient_response(coefficients[lo : lo + rows], f_hz, TS_V)
    return response


def _chunk_rows(n: int, plants: int = 1) -> int:
    """Designs per chunk: the (designs, plants, n) temporaries stay in the cache."""
    return max(1, int(_CHUNK_BYTES // (16 * plants * n)))


def integrators_batch(tn_s: np.ndarray) -> np.ndarray:
    """:func:`stability.integrators` per design: 2 where Tn > 0 (the PI's and the rigid body's), else 1."""
    return np.where(np.asarray(tn_s, dtype=float) > 0, 2, 1)


@dataclass(frozen=True)
class LoopAssessment:
    """c designs on v plants (row 0 the nominal plant), from :func:`assess_batch`.

    Attributes
    ----------
    peaking_db : numpy.ndarray
        (c, v) max |T| over the trusted bins, dB; +inf where the loop is not certified stable.
    stable : numpy.ndarray
        (c, v) bool: the Nyquist count (:func:`stability.nyquist`'s rule) certifies no unstable pole.
    bandwidth_hz : numpy.ndarray
        (c,) on the nominal plant: the first -3 dB fall of |T| (:func:`metrics.loop_metrics`' rule), NaN
        where |T| never falls through -3 dB on the grid. A design without crossover is infeasible
        (:func:`rule_violation`) whatever this reads.
    crossover_hz : numpy.ndarray
        (c,) on the nominal plant: the first 0 dB fall of |L| (:func:`metrics.crossover_hz`), NaN where
        none.
    filter_boost_db : numpy.ndarray
        (c,) max 20 log10 |F| over the bins at or above the crossover, dB; NaN where no crossover.
    unstable_poles : numpy.ndarray
        (c, v) int: the Nyquist count Z, -1 where the data cannot certify it.
    """

    peaking_db: np.ndarray
    stable: np.ndarray
    bandwidth_hz: np.ndarray
    crossover_hz: np.ndarray
    filter_boost_db: np.ndarray
    unstable_poles: np.ndarray


def assess_batch(
    f_hz: np.ndarray,
    pi: np.ndarray,
    F: np.ndarray,
    G: np.ndarray,
    integrators: np.ndarray | int,
    trusted: np.ndarray | None = None,
) -> LoopAssessment:
    """Assess c designs (PI responses `pi` and filter chains `F`) on v plants `G`.

    Parameters
    ----------
    f_hz : numpy.ndarray
        (n,) ascending bins, Hz, reaching low and high enough for the Nyquist count
        (:func:`stability.nyquist`).
    pi, F : numpy.ndarray
        (c, n) PI and filter-chain responses (:func:`pi_batch`, products of :func:`filter_batch`);
        either may have one row (broadcast over the designs).
    G : numpy.ndarray
        (v, n) plant responses, (rad/s)/A; row 0 is the nominal plant.
    integrators : numpy.ndarray or int
        Poles at z = 1 per design, (c,) or one for all (:func:`integrators_batch`).
    trusted : numpy.ndarray, optional
        (n,) bool: the bins the peaking is read on (all if None). The Nyquist count and the crossings
        use every bin.
    """
    f_hz = np.asarray(f_hz, dtype=float)
    G = np.atleast_2d(np.asarray(G, dtype=complex))
    pi, F = np.atleast_2d(pi), np.atleast_2d(F)
    c, v, n = max(pi.shape[0], F.shape[0]), G.shape[0], f_hz.size
    k = np.broadcast_to(np.asarray(integrators), (c,))
    trusted = None if trusted is None else np.asarray(trusted, dtype=bool)
    if trusted is not None and trusted.all():
        trusted = None  # the same bins: no gather
    chunk = _chunk_rows(n, v)
    parts = []
    for lo in range(0, c, chunk):
        rows = slice(lo, min(lo + chunk, c))
        pi_part = pi if pi.shape[0] == 1 else pi[rows]
        F_part = F if F.shape[0] == 1 else F[rows]
        controller = np.broadcast_to(pi_part * F_part, (rows.stop - rows.start, n))
        parts.append(_assess_chunk(f_hz, controller, F_part, G, k[rows], trusted))
    fields = [np.concatenate(column) for column in zip(*parts, strict=True)]
    return LoopAssessment(*fields)


def _assess_chunk(
    f_hz: np.ndarray,
    controller: np.ndarray,
    F: np.ndarray,
    G: np.ndarray,
    integrators: np.ndarray,
    trusted: np.ndarray | None,
) -> tuple[np.ndarray, ...]:
    """:func:`assess_batch` on a few designs (controller C = pi F, (c, n)), its fields in order."""
    L = controller[:, None, :] * G[None, :, :]
    count = count_unstable_poles(L, integrators[:, None])
    stable = count.stable
    L_trusted = L if trusted is None else L[..., trusted]
    peaking = np.where(stable, _peak_db(L_trusted), math.inf)
    nominal = L[:, 0, :]
    with np.errstate(invalid="ignore"):  # the NaN rows of invalid filters read as no crossing
        bandwidth = fall_hz(f_hz, closed_loop_db(nominal), -3.0)
        crossover = fall_hz(f_hz, loop_gain_db(nominal), 0.0)
    above = f_hz[None, :] >= crossover[:, None]  # all False where the crossover is NaN
    with np.errstate(divide="ignore"):
        boost = 10 * np.log10(np.max(np.where(above, np.abs(F) ** 2, 0.0), axis=-1))
    boost = np.where(np.isnan(crossover), np.nan, boost)
    return peaking, stable, bandwidth, crossover, boost, count.unstable_poles


def _peak_db(L: np.ndarray) -> np.ndarray:
    """max |L / (1 + L)| over the last axis in dB (:func:`metrics.peak_db` per loop, -inf if no bins)."""
    if L.shape[-1] == 0:
        return np.full(L.shape[:-1], -math.inf)
    # |T|^2 = |L|^2 / (|L|^2 + 2 Re L + 1), in place: this runs on every (design, plant, bin)
    re, im = L.real, L.imag
    t2 = re * re
    t2 += im * im
    den = 2.0 * re
    den += 1.0
    den += t2
    t2 /= den
    return 10 * np.log10(t2.max(axis=-1))


def rule_violation(
    a: LoopAssessment, tn_s: np.ndarray, min_damping: np.ndarray, peaking_db: float
) -> np.ndarray:
    """How far each design is from keeping the robustness rule (issue 13), (c,) >= 0.

    Exactly 0 where the design keeps every part of it: nominal peaking <= `peaking_db` + 1e-3 dB,
    every plant certified stable, every variant (rows 1..) peaking <= `peaking_db` +
    PEAKING_SLACK_DB, Tn > 0 with the integral corner 1 / (2 pi Tn) >= MIN_INTEGRAL_SHARE x the
    crossover, the least filter damping >= MIN_FILTER_DAMPING and the filter boost above crossover
    <= MAX_FILTER_BOOST_DB. Otherwise the sum of the normalised shortfalls, so that a search can
    climb out of infeasible regions:

    - per stable plant, peaking over its limit, in dB;
    - per plant not certified stable, :data:`UNSTABLE_PENALTY` + its unstable poles (at least 1);
    - the integral corner's shortfall as a share of the required one (1 with the integral off);
      :data:`NO_CROSSOVER_PENALTY` instead where |L| never falls through 0 dB (no crossover, no
      bandwidth: infeasible);
    - the damping shortfall as a share of MIN_FILTER_DAMPING (1 for a NaN damping);
    - the boost over its limit, in dB.

    Parameters
    ----------
    a : LoopAssessment
    tn_s : numpy.ndarray
        (c,) integral times, s (<= 0: integral off).
    min_damping : numpy.ndarray
        (c,) the least damping (DZ, DP, Dz, Dp) among each design's filters in use; +inf for a design
        without damped filters.
    peaking_db : float
        The peaking target, dB.
    """
    tn_s = np.asarray(tn_s, dtype=float)
    stable = a.stable
    limit = np.full(stable.shape[1], peaking_db + PEAKING_SLACK_DB)
    limit[0] = peaking_db + NOMINAL_PEAKING_TOLERANCE_DB
    over = np.where(stable, np.maximum(a.peaking_db - limit, 0.0), 0.0).sum(axis=1)
    unstable = np.where(stable, 0.0, UNSTABLE_PENALTY + np.maximum(a.unstable_poles, 1)).sum(axis=1)
    corner_hz = np.where(tn_s > 0, 1.0 / (2 * math.pi * np.where(tn_s > 0, tn_s, 1.0)), 0.0)
    required_hz = MIN_INTEGRAL_SHARE * a.crossover_hz
    integral = np.where(
        np.isnan(a.crossover_hz), NO_CROSSOVER_PENALTY, np.maximum(1.0 - corner_hz / required_hz, 0.0)
    )
    damping = np.maximum(1.0 - np.asarray(min_damping, dtype=float) / MIN_FILTER_DAMPING, 0.0)
    damping = np.where(np.isnan(damping), 1.0, damping)  # an unknown damping counts as damping 0
    boost = np.nan_to_num(np.maximum(a.filter_boost_db - MAX_FILTER_BOOST_DB, 0.0), nan=0.0)
    return over + unstable + integral + damping + boost
