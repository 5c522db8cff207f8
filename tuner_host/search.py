"""The global search for the widest tuning that keeps the robustness rule, on given plant responses.

The plants are the rows of G: row 0 the nominal plant, the others the rule's variants (load inertia
and coupling stiffness at x0.8 and x1.25, one at a time). A structure is a tuple of filter kinds,
e.g. ``()``, ``("lag2",)`` or ``("lag2", "notch")``; the search finds the PI and the filter parameters
with the widest nominal bandwidth (read at -3 dB, or ``bandwidth_margin_db`` above it) among the
designs that keep the whole rule
(``evaluator.rule_violation`` == 0): nominal max |T| <= target, every variant Nyquist-stable with
max |T| <= target + ``PEAKING_SLACK_DB``, the integral corner 1 / (2 pi Tn) at least
``MIN_INTEGRAL_SHARE`` x the crossover, filter dampings >= ``MIN_FILTER_DAMPING`` and no filter boost
above the crossover.

Parameters searched (all bounded):

- the crossover the P part aims at, f_c (log): Kp = 1 / |F G_0| at f_c, so the gain follows whatever
  the filters do to |F G_0| and the bounds need no knowledge of the plant;
- the integral corner as a share of the P part's crossover (the first 0 dB fall of |Kp F G_0|, the
  crossover the rule reads, to the small lift of the integral), so Tn is tied to what the rule bounds;
- each filter's frequencies (log, inside the drive's range) and dampings (log, ``MIN_FILTER_DAMPING``
  to ``MAX_DAMPING``).

scipy's ``differential_evolution`` runs vectorised (``updating="deferred"``): each generation is one
call of the batch evaluator. Several seeds; the population may start from physics (the resonance peaks
and anti-resonance dips of G_0: a lag2 with its zero pair on the resonance and its poles on or
above the anti-resonance, a notch or lag2 on a resonance, a low pass below it; a lag2 as a wide dip
below the crossover, a phase lead whose gain returns to 1 above it; a wide notch above it), each at
the best gain of a scan, so that a short budget finds the basin; the physics members nearest to
feasibility are first polished by compass searches of their own, side by side.

The search may run on a subset of the bins (``search_bins``: thinned in log f, finer near a
resonance or dip). The best of the winners is refined there by a batched compass search (each move
of a coordinate tried with a few gain moves with it); where its |T| peaks between the search bins
on all bins, those bins join them and the refinement goes on with finer steps (up to
``_PEAK_ROUNDS`` rounds). Only then is it moved to the edge of feasibility in gain on all bins and
judged there: a design called feasible keeps the rule on every bin. A structure whose global stage
ends below ``RIVAL_SHARE`` of a rival's bandwidth is not refined.

Every budget is in generations and evaluations, never in seconds: for the same inputs and seeds
the result is the same, bit for bit (a replay of a session computes its design again).

Units: Hz, s, A/(rad/s), dB.
"""

from __future__ import annotations

import itertools
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.optimize import differential_evolution
from scipy.signal import find_peaks
from scipy.stats import qmc

from drive_emulator.contract.filters import FIELD_RANGES, FilterSpec
from drive_emulator.contract.model import closed_loop_response
from drive_emulator.contract.timing import TS_V

from .evaluator import LoopAssessment, assess_batch, filter_batch, pi_batch, rule_violation
from .metrics import closed_loop_db, fall_hz, loop_gain_db
from .rule import MIN_FILTER_DAMPING, MIN_INTEGRAL_SHARE

__all__ = [
    "FILTER_PARAMETERS",
    "MAX_DAMPING",
    "RIVAL_SHARE",
    "SearchBudget",
    "SearchResult",
    "assess_design",
    "search",
    "search_bins",
]

MAX_DAMPING = FIELD_RANGES["DP"][1]
"""Upper bound of every filter damping searched: the drive's."""
FILTER_PARAMETERS: dict[str, tuple[tuple[str, str], ...]] = {
    "lag1": (("fZ", "frequency"), ("fP", "frequency")),
    "lag2": (("fZ", "frequency"), ("fP", "frequency"), ("DZ", "damping"), ("DP", "damping")),
    "notch": (("fN", "frequency"), ("Dz", "damping"), ("Dp", "damping")),
    "lowpass1": (("fP", "frequency"),),
    "lowpass2": (("fP", "frequency"), ("DP", "damping")),
}
"""The FilterSpec fields each filter kind is searched over, and whether a field is a frequency (log)
or a damping."""
_F_MAX_HZ = FIELD_RANGES["fP"][1]  # the drive's filter frequency range
_CROSSOVER_MAX_HZ = 0.25 / TS_V  # half the Nyquist frequency: no velocity loop crosses over higher
_SHARE_RANGE = (1.02 * MIN_INTEGRAL_SHARE, 0.3)  # 2 % clear of the rule for the integral's own lift
_SEED_SHARE = 1.05 * MIN_INTEGRAL_SHARE  # physics seeds: clear of the rule after the integral's lift
_GAIN_OFFSETS = np.array([-0.02, 0.0, 0.01, 0.03])  # ln f_c moves of the compass
_FILTER_FLOOR_BINS = 4.0  # the lowest filter frequency searched, in units of the lowest bin's
_INTEGRATORS = 2  # the rigid body's and the PI's (the integral is always on)
_REFINE_STEP = 0.02  # the refinement's first compass step, share of each coordinate's bounds
_PEAK_ROUNDS = 3  # refinements on the search bins, each with the bins where |T| peaks between them
RIVAL_SHARE = 0.95
"""A structure whose global stage ends below this share of the widest bandwidth already found is not
refined (the costliest stage, which on the benchmark plants gains a few per cent at most)."""


@dataclass(frozen=True)
class SearchBudget:
    """How much searching: differential evolution's population and generations per seed, the seeds,
    the compass refinement's iterations on the search bins (a third of them in each later round), and
    per seed the physics members polished by a compass search of their own and its iterations (a
    narrow feasible basin that the evolution's random steps miss). Counts only, never seconds."""

    population: int = 40
    generations: int = 60
    seeds: tuple[int, ...] = (0,)
    refine_iterations: int = 40
    polish_seeds: int = 2
    polish_iterations: int = 15


@dataclass(frozen=True)
class SearchResult:
    """The widest design found for one structure.

    Attributes
    ----------
    structure : tuple of str
        The filter kinds searched.
    Kp, Tn : float
        PI gain, A/(rad/s), and integral time, s.
    filters : tuple of FilterSpec
    feasible : bool
        The design keeps the rule on all bins given (``violation == 0``).
    violation : float
        ``evaluator.rule_violation`` of the design (0 when feasible).
    bandwidth_hz, crossover_hz, filter_boost_db : float
        Nominal -3 dB bandwidth and 0 dB crossover, Hz; the filter chain's largest gain above the
        crossover, dB.
    design_bandwidth_hz : float
        The bandwidth the search maximised, Hz: the first fall of |T| through -3 dB plus the search's
        ``bandwidth_margin_db`` (``bandwidth_hz`` without a margin).
    peaking_db : numpy.ndarray
        Max |T| on each plant (row of G), dB; inf where unstable.
    stable : numpy.ndarray
        Nyquist-stable on each plant.
    aim_hz, share : float
        The design's first two search coordinates: the crossover Kp aims at (|Kp F G_0| = 1 there)
        and the integral corner's share of the P part's crossover (a larger structure starts from
        them, ``earlier`` of :func:`search`).
    evaluations : int
        Designs evaluated (all seeds and the refinement).
    seconds : float
        CPU time of the search in its thread, s (reported, never used to stop it).
    """

    structure: tuple[str, ...]
    Kp: float
    Tn: float
    filters: tuple[FilterSpec, ...]
    feasible: bool
    violation: float
    bandwidth_hz: float
    crossover_hz: float
    filter_boost_db: float
    design_bandwidth_hz: float
    peaking_db: np.ndarray
    stable: np.ndarray
    aim_hz: float
    share: float
    evaluations: int
    seconds: float

    @property
    def integral_share(self) -> float:
        """Integral corner 1 / (2 pi Tn) over the crossover."""
        return 1.0 / (2 * math.pi * self.Tn * self.crossover_hz) if self.Tn > 0 else 0.0

    def as_dict(self) -> dict:
        return {
            "structure": list(self.structure),
            "Kp": self.Kp,
            "Tn": self.Tn,
            "filters": [
                {"type": s.type, **{k: getattr(s, k) for k, _ in FILTER_PARAMETERS[s.type]}}
                for s in self.filters
            ],
            "feasible": self.feasible,
            "violation": self.violation,
            "bandwidth_hz": self.bandwidth_hz,
            "design_bandwidth_hz": self.design_bandwidth_hz,
            "crossover_hz": self.crossover_hz,
            "integral_share": self.integral_share,
            "filter_boost_db": self.filter_boost_db,
            "peaking_db": [float(p) for p in self.peaking_db],
            "stable": [bool(s) for s in self.stable],
            "evaluations": self.evaluations,
            "seconds": self.seconds,
        }


def _log_db_features(f_hz: np.ndarray, G: np.ndarray, prominence_db: float) -> np.ndarray:
    """Frequencies of the prominent peaks and dips of |G| f (the rigid body divided out), Hz."""
    y = 20 * np.log10(np.abs(G) * f_hz)
    peaks, _ = find_peaks(y, prominence=prominence_db)
    dips, _ = find_peaks(-y, prominence=prominence_db)
    return np.sort(f_hz[np.concatenate([peaks, dips])])


def search_bins(
    f_hz: np.ndarray,
    G: np.ndarray,
    log_step: float = 0.02,
    halo: float = 0.12,
    prominence_db: float = 3.0,
    halo_step: float = 0.004,
) -> np.ndarray:
    """A subset of the bins to search on: thinned to a spacing of `log_step` in ln f, plus the bins
    within +-`halo` (relative) of a prominent peak or dip of |G| f on any plant (row of `G`), where a
    lightly damped mode turns the phase fast, thinned there to `halo_step` (a mode of damping 0.02 is
    still 10 bins wide at half power). Boolean mask over `f_hz`; first and last bin kept."""
    f_hz = np.asarray(f_hz, dtype=float)
    log_f = np.log(f_hz)
    near = np.zeros(f_hz.size, bool)
    for row in np.atleast_2d(G):
        for f0 in _log_db_features(f_hz, row, prominence_db):
            near |= np.abs(f_hz / f0 - 1.0) <= halo
    keep = np.zeros(f_hz.size, bool)
    keep[[0, -1]] = True
    for bins, step in ((np.arange(f_hz.size), log_step), (np.flatnonzero(near), halo_step)):
        last = -np.inf
        for i in bins:
            if log_f[i] - last >= step:
                keep[i], last = True, log_f[i]
    return keep


def _damping(x: np.ndarray) -> np.ndarray:
    """Dampings from their coordinates ln D, inside the searched range despite rounding of exp."""
    return np.clip(np.exp(x), MIN_FILTER_DAMPING, MAX_DAMPING)


class _Space:
    """The search coordinates of a structure and how they map to designs.

    x = [ln f_c, integral share, then per filter its fields: ln f for frequencies, ln D for dampings
    (a damping's effect goes with its ratio, like a frequency's)].
    """

    def __init__(self, structure: tuple[str, ...], f_hz: np.ndarray) -> None:
        for kind in structure:
            if kind not in FILTER_PARAMETERS:
                raise ValueError(f"unknown filter kind {kind!r}; searchable: {', '.join(FILTER_PARAMETERS)}")
        self.structure = structure
        # filter corners two octaves clear of the lowest bin: lightly damped poles near it turn arg L
        # faster than the bins there can follow (the Nyquist count would not hold)
        f_lo = max(_FILTER_FLOOR_BINS * float(f_hz[0]), FIELD_RANGES["fP"][0])
        f_hi = min(float(f_hz[-1]), _F_MAX_HZ)
        self.bounds: list[tuple[float, float]] = [
            (math.log(1.5 * float(f_hz[0])), math.log(min(_CROSSOVER_MAX_HZ, 0.5 * float(f_hz[-1])))),
            _SHARE_RANGE,
        ]
        self.fields: list[tuple[int, str, str]] = []  # (slot, field, kind of coordinate)
        for slot, kind in enumerate(structure):
            for name, what in FILTER_PARAMETERS[kind]:
                self.fields.append((slot, name, what))
                if what == "frequency":
                    self.bounds.append((math.log(f_lo), math.log(f_hi)))
                else:
                    self.bounds.append((math.log(MIN_FILTER_DAMPING), math.log(MAX_DAMPING)))

    @property
    def lower(self) -> np.ndarray:
        return np.array([b[0] for b in self.bounds])

    @property
    def upper(self) -> np.ndarray:
        return np.array([b[1] for b in self.bounds])

    def filter_params(self, X: np.ndarray) -> list[dict[str, np.ndarray]]:
        """Per slot, the FilterSpec fields of every candidate (rows of X)."""
        params: list[dict[str, np.ndarray]] = [{} for _ in self.structure]
        for column, (slot, name, what) in enumerate(self.fields, start=2):
            params[slot][name] = np.exp(X[:, column]) if what == "frequency" else _damping(X[:, column])
        return params

    def min_damping(self, X: np.ndarray) -> np.ndarray:
        columns = [c for c, (_, _, what) in enumerate(self.fields, start=2) if what == "damping"]
        return np.min(_damping(X[:, columns]), axis=1) if columns else np.full(X.shape[0], np.inf)

    def encode(self, f_c_hz: float, share: float, filters: Sequence[FilterSpec]) -> np.ndarray:
        """The coordinates of a design given in natural units (clipped into the bounds)."""
        x = [math.log(f_c_hz), share]  # every filter field is searched in log
        x += [math.log(float(getattr(filters[slot], name))) for slot, name, _ in self.fields]
        return np.clip(np.array(x), self.lower, self.upper)

    def filters(self, x: np.ndarray) -> tuple[FilterSpec, ...]:
        params = self.filter_params(x[None, :])
        return tuple(
            FilterSpec(type=kind, **{k: float(v[0]) for k, v in p.items()})
            for kind, p in zip(self.structure, params, strict=True)
        )


@dataclass(frozen=True)
class _Batch:
    """What one evaluator call says of a batch of candidates."""

    kp: np.ndarray
    tn: np.ndarray
    assessment: LoopAssessment
    violation: np.ndarray
    objective: np.ndarray
    bandwidth_hz: np.ndarray  # the one maximised (at -3 dB + the problem's margin), NaN where none


class _Problem:
    """The plants on one grid and the rule's target; evaluates batches of coordinates."""

    def __init__(
        self,
        space: _Space,
        f_hz: np.ndarray,
        G: np.ndarray,
        trusted: np.ndarray | None,
        peaking_db: float,
        bandwidth_margin_db: float = 0.0,
    ) -> None:
        self.space, self.f_hz, self.G, self.trusted, self.peaking_db = space, f_hz, G, trusted, peaking_db
        self.bandwidth_margin_db = bandwidth_margin_db
        self.log_f = np.log(f_hz)
        self.abs_g0 = np.abs(G[0])
        self.evaluations = 0

    def subset(self, mask: np.ndarray) -> _Problem:
        """The same problem on the bins `mask` (boolean over this problem's bins)."""
        trusted = None if self.trusted is None else self.trusted[mask]
        return _Problem(
            self.space, self.f_hz[mask], self.G[:, mask], trusted, self.peaking_db, self.bandwidth_margin_db
        )

    def peak_bins(self, x: np.ndarray) -> np.ndarray:
        """The bins where |T| of the design at x peaks on each plant (over the trusted bins, if given),
        each with its two neighbours: indices."""
        batch = self.evaluate(x)
        F = self.chain(self.space.filter_params(x[None, :]), 1)
        L = pi_batch(batch.kp, batch.tn, self.f_hz) * F * self.G
        t = np.abs(closed_loop_response(L))
        if self.trusted is not None:
            t = np.where(self.trusted, t, 0.0)
        peaks = np.argmax(t, axis=-1)
        return np.unique(np.clip(peaks[:, None] + np.arange(-1, 2), 0, self.f_hz.size - 1))

    def evaluate(self, X: np.ndarray) -> _Batch:
        """The candidates at coordinates X (one per row)."""
        X = np.atleast_2d(X)
        c = X.shape[0]
        params = self.space.filter_params(X)
        F = self.chain(params, c)
        # Kp from the crossover aimed at: |Kp F G_0| = 1 at f_c (ln |F G_0| interpolated in ln f
        # between the two bins around f_c)
        j = np.clip(np.searchsorted(self.log_f, X[:, 0]), 1, self.f_hz.size - 1)
        rows = np.arange(c)
        below = np.log(np.abs(F[rows, j - 1]) * self.abs_g0[j - 1])
        above = np.log(np.abs(F[rows, j]) * self.abs_g0[j])
        t = (X[:, 0] - self.log_f[j - 1]) / (self.log_f[j] - self.log_f[j - 1])
        kp = np.exp(-(below + t * (above - below)))
        # Tn from the P part's own crossover, the first 0 dB fall of |Kp F G_0| (f_c where none)
        crossover_p = fall_hz(self.f_hz, loop_gain_db(kp[:, None] * F * self.G[0]), 0.0)
        crossover_p = np.where(np.isnan(crossover_p), np.exp(X[:, 0]), crossover_p)
        tn = 1.0 / (2 * math.pi * X[:, 1] * crossover_p)
        return self.assess(kp, tn, F, self.space.min_damping(X))

    def chain(self, params: list[dict[str, np.ndarray]], c: int) -> np.ndarray:
        """The filter chains' responses, (c, n)."""
        F = np.ones((c, self.f_hz.size), complex)
        for kind, p in zip(self.space.structure, params, strict=True):
            F = F * filter_batch(kind, p, self.f_hz)
        return F

    def assess(self, kp: np.ndarray, tn: np.ndarray, F: np.ndarray, min_damping: np.ndarray) -> _Batch:
        pi = pi_batch(kp, tn, self.f_hz)
        assessment = assess_batch(self.f_hz, pi, F, self.G, _INTEGRATORS, self.trusted)
        violation = rule_violation(assessment, tn, min_damping, self.peaking_db)
        bandwidth = assessment.bandwidth_hz
        if self.bandwidth_margin_db > 0:
            # read where |T| first falls through -3 dB + the margin: a |T| that dips to just above
            # -3 dB and rises again would count its plateau, which the next measurement may not show
            with np.errstate(invalid="ignore"):
                t_db = closed_loop_db(pi * F * self.G[0])
                bandwidth = fall_hz(self.f_hz, t_db, -3.0 + self.bandwidth_margin_db)
        objective = np.where(violation > 0, violation, -np.nan_to_num(bandwidth, nan=0.0))
        self.evaluations += kp.size
        return _Batch(kp, tn, assessment, violation, objective, bandwidth)

    def objective(self, X_columns: np.ndarray) -> np.ndarray:
        """differential_evolution's vectorised call: X has one candidate per column."""
        return self.evaluate(X_columns.T).objective

    def compass(
        self, X: np.ndarray, iterations: int, step_share: float = _REFINE_STEP
    ) -> tuple[np.ndarray, np.ndarray]:
        """Batched compass searches, one from each row of X, side by side: every coordinate +- its
        step, each such point with its crossover coordinate also moved by each of ``_GAIN_OFFSETS``
        (a filter change needs its gain changed with it at the edge of feasibility), all searches'
        trials in one call; each moves to its best improvement, else halves its steps and gain moves
        (near the edge a small move needs a small gain move). Returns the best points and their
        objectives."""
        lower, upper = self.space.lower, self.space.upper
        X = np.array(np.atleast_2d(X), dtype=float)
        count, n = X.shape
        m = _GAIN_OFFSETS.size
        step = np.tile(step_share * (upper - lower), (count, 1))
        shrink = np.ones(count)
        best = self.evaluate(X).objective.copy()
        active = np.ones(count, bool)
        directions = np.concatenate([np.eye(n), -np.eye(n)])
        gain_moves = np.tile(_GAIN_OFFSETS, 2 * n)
        for _ in range(iterations):
            rows = np.flatnonzero(active)
            if rows.size == 0:
                break
            trial = np.repeat(X[rows, None, :] + directions[None] * step[rows, None, :], m, axis=1)
            trial[:, :, 0] += shrink[rows, None] * gain_moves[None]
            trial = np.clip(trial, lower, upper)
            values = self.evaluate(trial.reshape(-1, n)).objective.reshape(rows.size, -1)
            k = np.argmin(values, axis=1)
            value = values[np.arange(rows.size), k]
            better = value < best[rows]
            X[rows[better]] = trial[better, k[better]]
            best[rows[better]] = value[better]
            worse = rows[~better]
            step[worse] /= 2
            shrink[worse] /= 2
            active[worse[np.all(step[worse] < 1e-5 * (upper - lower), axis=1)]] = False
        return X, best

    def best_gains(self, X: np.ndarray, points: int = 64, rounds: int = 3) -> np.ndarray:
        """Each row of X with its crossover coordinate replaced by the best of `points` spread over
        its bounds, then of 16 around the best (or least infeasible) one, `rounds` times in all (one
        evaluator call each); rows with no feasible one are kept."""
        lo, hi = self.space.bounds[0]
        c = X.shape[0]
        out = X.copy()
        a, b = np.full(c, lo), np.full(c, hi)
        for n_points in (points, *([16] * (rounds - 1))):
            grid = a[:, None] + (b - a)[:, None] * np.linspace(0.0, 1.0, n_points)[None, :]
            trial = np.repeat(X, n_points, axis=0)
            trial[:, 0] = grid.ravel()
            objective = self.evaluate(trial).objective.reshape(c, n_points)
            k = np.argmin(objective, axis=1)
            centre = grid[np.arange(c), k]
            better = objective[np.arange(c), k] < 0
            out[better, 0] = centre[better]
            step = (b - a) / (n_points - 1)
            a, b = np.maximum(centre - step, lo), np.minimum(centre + step, hi)
        return out

    def gain_edge(self, x: np.ndarray, span: float = 0.3, points: int = 16, rounds: int = 3) -> np.ndarray:
        """x with its crossover coordinate moved to the edge of feasibility: the highest f_c, scanning
        up from a feasible x (down from an infeasible one) by up to `span` in ln f_c, `points` at a
        time, each round inside the last round's bracket. x itself if nothing on the way is feasible."""
        lo_bound, hi_bound = self.space.bounds[0]
        feasible_at = float(self.evaluate(x).violation[0]) == 0
        ok = x[0] if feasible_at else None
        a, b = (x[0], min(x[0] + span, hi_bound)) if feasible_at else (max(x[0] - span, lo_bound), x[0])
        for _ in range(rounds):
            trial = np.repeat(x[None, :], points, axis=0)
            trial[:, 0] = np.linspace(a, b, points)
            feasible = self.evaluate(trial).violation == 0
            if feasible_at:
                # the feasible run that starts at the bracket's low end
                run = np.flatnonzero(~feasible)
                last = (run[0] - 1) if run.size else points - 1
            else:
                run = np.flatnonzero(feasible)
                last = run[-1] if run.size else -1
            if last < 0:
                break
            ok, feasible_at = trial[last, 0], True
            a, b = ok, trial[min(last + 1, points - 1), 0]
            if b <= a:
                break
        if ok is None:
            return x
        x = x.copy()
        x[0] = ok
        return x


def _identity(kind: str, f_hz: float) -> FilterSpec:
    """A filter of `kind` that passes everything (or, for the low passes, as near as the range allows)."""
    if kind in ("lag1", "lag2"):
        return FilterSpec(type=kind, fZ=f_hz, fP=f_hz, DZ=0.7, DP=0.7)
    if kind == "notch":
        return FilterSpec(type="notch", fN=f_hz, Dz=1.0, Dp=1.0)
    return FilterSpec(type=kind, fP=_F_MAX_HZ, DP=0.5)


def _from_earlier(space: _Space, earlier: SearchResult) -> np.ndarray:
    """An earlier result of a smaller structure as coordinates of `space`: its filters in the slots of
    the same kind (in order), pass-through filters in the others."""
    pool = list(earlier.filters)
    filters = []
    for kind in space.structure:
        match = next((s for s in pool if s.type == kind), None)
        if match is not None:
            pool.remove(match)
        filters.append(match or _identity(kind, 0.5 * _F_MAX_HZ))
    return space.encode(earlier.aim_hz, earlier.share, filters)


def _seed_population(problem: _Problem, population: int, seed: int) -> tuple[np.ndarray, int]:
    """A Latin hypercube over the bounds with up to half of its members replaced by physics.

    Per filter slot a choice among: a lag2 on an anti-resonance / resonance pair of G_0 (zeros on
    the resonance, poles on the anti-resonance: the gain increase cancelled), a lag2 or notch on a
    resonance, a low pass below it, a lag2 shaped as a wide dip below the PI alone's crossover
    (zeros and poles at one frequency, the poles far more damped: a phase lead whose gain returns to
    1 above it), and a wide half-depth notch above that crossover. The combinations in a seeded
    order, each then given the best crossover of a scan (``_Problem.best_gains``). Returns the
    population and how many of its first rows are physics."""
    space, f_hz, G0 = problem.space, problem.f_hz, problem.G[0]
    n = len(space.bounds)
    sampler = qmc.LatinHypercube(d=n, rng=np.random.default_rng(seed))
    X = qmc.scale(sampler.random(population), space.lower, space.upper)
    if not space.structure:
        X[0] = problem.best_gains(
            space.encode(math.sqrt(np.prod(np.exp(space.bounds[0]))), _SEED_SHARE, ())[None]
        )[0]
        return X, 1
    y = 20 * np.log10(np.abs(G0) * f_hz)
    peaks, peak_props = find_peaks(y, prominence=3.0)
    dips, _ = find_peaks(-y, prominence=3.0)
    f_peaks = list(f_hz[peaks[np.argsort(peak_props["prominences"])[::-1]]])
    f_dips = list(f_hz[dips])
    # the crossover of the PI alone, where the wide dips are placed
    pi_space = _Space((), f_hz)
    pi_alone = _Problem(
        pi_space, f_hz, problem.G, problem.trusted, problem.peaking_db, problem.bandwidth_margin_db
    )
    x_pi = pi_alone.best_gains(pi_space.encode(f_hz[f_hz.size // 2], _SEED_SHARE, ())[None])[0]
    problem.evaluations += pi_alone.evaluations
    f_pi = float(np.exp(x_pi[0]))
    options: dict[str, list[FilterSpec]] = {kind: [] for kind in FILTER_PARAMETERS}
    for fr in f_peaks[:3]:
        below = [fd for fd in f_dips if fd < fr]
        if below:
            # the gain increase cancelled wholly, or in part (the poles between the dip and the peak)
            options["lag2"].append(FilterSpec(type="lag2", fZ=fr, fP=below[-1], DZ=0.3, DP=0.3))
            partial = math.sqrt(fr * below[-1])
            options["lag2"].append(FilterSpec(type="lag2", fZ=fr, fP=partial, DZ=0.3, DP=0.6))
            options["lag1"].append(FilterSpec(type="lag1", fZ=fr, fP=below[-1]))
        options["lag2"].append(FilterSpec(type="lag2", fZ=fr, fP=0.8 * fr, DZ=0.1, DP=0.5))
        options["notch"].append(FilterSpec(type="notch", fN=fr, Dz=0.1, Dp=0.5))
        options["lowpass2"].append(FilterSpec(type="lowpass2", fP=0.6 * fr, DP=0.5))
        options["lowpass1"].append(FilterSpec(type="lowpass1", fP=0.6 * fr))
    for share, dz, dp in ((0.05, 1.0, 4.0), (0.15, 1.5, MAX_DAMPING), (0.35, 2.5, MAX_DAMPING)):
        options["lag2"].append(FilterSpec(type="lag2", fZ=share * f_pi, fP=share * f_pi, DZ=dz, DP=dp))
    # a wide half-depth notch above the crossover: phase lead below it, |L| falling faster above it
    options["notch"].append(FilterSpec(type="notch", fN=1.5 * f_pi, Dz=1.0, Dp=2.0))
    for kind in space.structure:
        if not options[kind]:
            options[kind].append(_identity(kind, 0.5 * _F_MAX_HZ))
    combinations = list(itertools.product(*(options[kind] for kind in space.structure)))
    order = np.random.default_rng(seed + 7919).permutation(len(combinations))[: population // 2]
    physics = np.array([space.encode(f_pi, _SEED_SHARE, combinations[k]) for k in order])
    X[: len(physics)] = problem.best_gains(physics)
    return X, len(physics)


def search(
    f_hz: np.ndarray,
    G: np.ndarray,
    structure: tuple[str, ...],
    peaking_db: float,
    trusted: np.ndarray | None = None,
    budget: SearchBudget = SearchBudget(),
    search_mask: np.ndarray | None = None,
    earlier: Sequence[SearchResult] = (),
    rival_hz: float = 0.0,
    bandwidth_margin_db: float = 0.0,
) -> SearchResult:
    """The widest design of `structure` that keeps the robustness rule on every row of `G`.

    Parameters
    ----------
    f_hz : numpy.ndarray
        Ascending bin frequencies, Hz (from low, where the integrators dominate, to near the Nyquist
        frequency, for the Nyquist count).
    G : numpy.ndarray
        (v, n) plant responses, (rad/s)/A: row 0 nominal, the others the rule's variants.
    structure : tuple of str
        Filter kinds, in slot order (``FILTER_PARAMETERS``' keys).
    peaking_db : float
        The target max |T| on the nominal plant, dB.
    trusted : numpy.ndarray, optional
        Bins the peaking is read on (all if None); the Nyquist count uses every bin.
    budget : SearchBudget
    search_mask : numpy.ndarray, optional
        Bins the global stage and the refinement run on (e.g. ``search_bins``); all if None. The
        refinement adds the bins where the design's |T| peaks between them; the final gain edge and
        the judgement read all bins.
    earlier : sequence of SearchResult
        Results of smaller structures (e.g. the PI alone before the PI + lag2): each joins every
        seed's first population, its missing filters passing everything, so a larger structure never
        ends narrower than one it contains.
    rival_hz : float
        The widest bandwidth already found (e.g. by another structure), Hz: when the global stage's
        best ends below ``RIVAL_SHARE`` x this, its refinement is skipped (it is still moved to its
        gain edge and judged on all bins).
    bandwidth_margin_db : float
        The search maximises the nominal bandwidth read at -3 dB + this, dB (0: the -3 dB bandwidth
        itself, as the benchmarks' reference reads it).

    Returns
    -------
    SearchResult
        The best over the seeds; ``feasible`` False if no design found keeps the rule (then the one
        with the least violation).
    """
    start = time.thread_time()
    f_hz = np.asarray(f_hz, dtype=float)
    G = np.atleast_2d(np.asarray(G, dtype=complex))
    structure = tuple(structure)
    space = _Space(structure, f_hz)
    full = _Problem(space, f_hz, G, trusted, peaking_db, bandwidth_margin_db)
    mask = np.ones(f_hz.size, bool) if search_mask is None else np.array(search_mask, bool)
    coarse = full.subset(mask)
    evaluations = 0  # of the coarse problems replaced
    winners = []
    polished: set[bytes] = set()
    for seed in budget.seeds:
        init, n_physics = _seed_population(coarse, budget.population, seed)
        # the physics members nearest to (or furthest into) feasibility, polished on their own
        physics_objective = coarse.evaluate(init[:n_physics]).objective
        best_physics = init[np.argsort(physics_objective, kind="stable")[: budget.polish_seeds]]
        fresh = [x for x in best_physics if x.tobytes() not in polished]  # another seed's already
        polished.update(x.tobytes() for x in fresh)
        if fresh:
            winners.extend(coarse.compass(np.array(fresh), budget.polish_iterations)[0])
        for k, result in enumerate(r for r in earlier if r.feasible):
            init[-1 - k] = _from_earlier(space, result)
        result = differential_evolution(
            coarse.objective,
            space.bounds,
            init=init,
            maxiter=budget.generations,
            popsize=budget.population,
            mutation=(0.5, 1.0),
            recombination=0.7,
            tol=0.0,
            atol=0.0,
            polish=False,
            vectorized=True,
            updating="deferred",
            rng=np.random.default_rng(seed),
        )
        winners.append(result.x)
    # refine the best winner on the search bins; where its |T| peaks between them on all bins, those
    # bins join the search bins and the refinement goes on from there with finer steps
    starts = [_from_earlier(space, r) for r in earlier if r.feasible]
    candidates = np.array(winners + starts)
    judged = coarse.evaluate(candidates).objective
    order = np.argsort(judged, kind="stable")
    x, step_share, iterations = candidates[order[0]], _REFINE_STEP, budget.refine_iterations
    behind = -float(judged[order[0]]) < RIVAL_SHARE * rival_hz
    for _ in range(0 if behind else _PEAK_ROUNDS):
        x = coarse.compass(x, iterations, step_share)[0][0]
        peaks = full.peak_bins(x)
        if mask[peaks].all():
            break
        mask[peaks] = True
        evaluations += coarse.evaluations
        coarse, step_share, iterations = full.subset(mask), step_share / 4, iterations // 3
    # then to its gain edge on all bins; the next winners only if it breaks the rule there
    for point in (x, *candidates[order[1:]]):
        x = full.gain_edge(point)
        if float(full.evaluate(x).violation[0]) == 0:
            break
    # the earlier results keep the rule on all bins: a larger structure never ends narrower
    finals = np.array([x, *starts])
    x = finals[int(np.argmin(full.evaluate(finals).objective))]
    return _result(
        structure,
        full.evaluate(x),
        x,
        space.filters(x),
        evaluations + coarse.evaluations + full.evaluations,
        time.thread_time() - start,
    )


def _result(
    structure: tuple[str, ...],
    batch: _Batch,
    x: np.ndarray | None,
    filters: tuple[FilterSpec, ...],
    evaluations: int,
    seconds: float,
) -> SearchResult:
    a = batch.assessment
    return SearchResult(
        structure=structure,
        Kp=float(batch.kp[0]),
        Tn=float(batch.tn[0]),
        filters=filters,
        feasible=bool(batch.violation[0] == 0),
        violation=float(batch.violation[0]),
        bandwidth_hz=float(a.bandwidth_hz[0]),
        crossover_hz=float(a.crossover_hz[0]),
        filter_boost_db=float(a.filter_boost_db[0]),
        design_bandwidth_hz=float(batch.bandwidth_hz[0]),
        peaking_db=np.asarray(a.peaking_db[0], dtype=float),
        stable=np.asarray(a.stable[0], dtype=bool),
        aim_hz=math.nan if x is None else float(np.exp(x[0])),
        share=math.nan if x is None else float(x[1]),
        evaluations=evaluations,
        seconds=seconds,
    )


def assess_design(
    f_hz: np.ndarray,
    G: np.ndarray,
    Kp: float,
    Tn: float,
    filters: Sequence[FilterSpec],
    peaking_db: float,
    trusted: np.ndarray | None = None,
) -> SearchResult:
    """One given design (Kp, Tn, filters) on the plants `G` (row 0 nominal) under the rule, as a
    ``SearchResult`` (its structure the filters' kinds)."""
    f_hz = np.asarray(f_hz, dtype=float)
    G = np.atleast_2d(np.asarray(G, dtype=complex))
    filters = tuple(filters)
    structure = tuple(s.type for s in filters)
    space = _Space(structure, f_hz)
    problem = _Problem(space, f_hz, G, trusted, peaking_db)
    params = [{name: np.array([getattr(s, name)]) for name, _ in FILTER_PARAMETERS[s.type]} for s in filters]
    dampings = [
        p[name][0]
        for p, s in zip(params, filters, strict=True)
        for name, what in FILTER_PARAMETERS[s.type]
        if what == "damping"
    ]
    min_damping = np.array([min(dampings) if dampings else np.inf])
    batch = problem.assess(
        np.array([float(Kp)]), np.array([float(Tn)]), problem.chain(params, 1), min_damping
    )
    return _result(structure, batch, None, filters, 1, 0.0)
