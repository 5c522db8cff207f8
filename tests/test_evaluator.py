"""tuner_host.evaluator against the scalar functions it batches and against independent computations:
the contract's filters and PI row by row, the closed-loop eigenvalues of the drive's discrete loop on
real plants (the Nyquist count), loop_metrics and a brute-force reading (bandwidth, crossover),
peak_db (peaking), and the robustness rule checked part by part."""

from __future__ import annotations

import dataclasses
import functools
import math

import numpy as np
import pytest
from conftest import plant_named
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from drive_emulator.contract.filters import (
    FIELD_RANGES,
    FIELDS_USED,
    FILTER_TYPES,
    FilterError,
    FilterSpec,
    discrete_coefficients,
    discrete_response,
)
from drive_emulator.contract.model import lifted_current_loop, pi_response, plant_response
from drive_emulator.contract.plant import Plant
from drive_emulator.contract.timing import TS_V
from tuner_host import evaluator
from tuner_host.evaluator import (
    NOMINAL_PEAKING_TOLERANCE_DB,
    UNSTABLE_PENALTY,
    LoopAssessment,
    assess_batch,
    filter_batch,
    integrators_batch,
    pi_batch,
    rule_violation,
)
from tuner_host.metrics import loop_metrics, peak_db
from tuner_host.rule import (
    MAX_FILTER_BOOST_DB,
    MIN_FILTER_DAMPING,
    MIN_INTEGRAL_SHARE,
    PEAKING_SLACK_DB,
    VARIANT_FACTORS,
)
from tuner_host.stability import nyquist

F_GRID = np.geomspace(1.0, 1999.0, 3000)
PLANTS = (
    "montech-belt",
    "rigid-motor",
    "two-mass-1to9",
    "two-mass-1to48",
    "stiff-1khz-resonance",
    "three-mass-chain",
)
HYPO = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
DAMPINGS = ("DZ", "DP", "Dz", "Dp")


# ------------------------------------------------------------------------------------------ helpers
def rule_plants(plant: Plant) -> list[Plant]:
    """The nominal plant and the rule's four variants (load inertia, then stiffness, at each factor)."""
    return [
        plant,
        *(plant.varied(load_inertia=a) for a in VARIANT_FACTORS),
        *(plant.varied(stiffness=a) for a in VARIANT_FACTORS),
    ]


@functools.cache
def plant_set(name: str) -> tuple[tuple[Plant, ...], np.ndarray]:
    plants = tuple(rule_plants(plant_named(name)))
    return plants, np.array([plant_response(p, F_GRID) for p in plants])


def kp_for(G: np.ndarray, crossover_hz: float) -> float:
    """Kp giving a rigid-body crossover near `crossover_hz` (J from |G| at the lowest bin)."""
    J = 1.0 / (abs(G[0]) * 2 * math.pi * F_GRID[0])
    return 2 * math.pi * crossover_hz * J


def closed_loop_unstable_poles(plant: Plant, kp: float, tn_s: float, filters: list[FilterSpec]) -> int:
    """Eigenvalues of the drive's whole discrete velocity loop outside the unit circle.

    The loop tick by tick (drive-model.md): the lifted current loop and plant X' = Phi X + Gamma u_prev
    (u_prev: the current setpoint of the previous tick, the computation delay), the velocity estimate
    (theta - theta_prev) / Ts_v, the PI on e = -v with its sum, the filter biquads in transposed
    direct form II. The closed-loop matrix is read column by column from one tick of unit states."""
    phi, gamma = lifted_current_loop(plant)
    m = phi.shape[0]
    coefficients = [discrete_coefficients(spec, TS_V) for spec in filters]

    def tick(x: np.ndarray) -> np.ndarray:
        X, u_prev, theta_prev, sum_prev, states = x[:m], x[m], x[m + 1], x[m + 2], x[m + 3 :]
        theta = X[1]
        e = -(theta - theta_prev) / TS_V
        error_sum = sum_prev + e
        y = kp * (e + (TS_V / tn_s * error_sum if tn_s > 0 else 0.0))
        new_states = np.empty_like(states)
        for j, (b0, b1, b2, a1, a2) in enumerate(coefficients):
            s1, s2 = states[2 * j], states[2 * j + 1]
            x_in, y = y, b0 * y + s1
            new_states[2 * j] = b1 * x_in - a1 * y + s2
            new_states[2 * j + 1] = b2 * x_in - a2 * y
        return np.concatenate([phi @ X + gamma * u_prev, [y, theta, error_sum], new_states])

    size = m + 3 + 2 * len(filters)
    A = np.column_stack([tick(column) for column in np.eye(size)])
    # the motor angle's own pole at z = 1 (a velocity loop does not hold position) stays on the circle
    return int(np.count_nonzero(np.abs(np.linalg.eigvals(A)) > 1 + 1e-8))


def chain(filters: list[FilterSpec]) -> np.ndarray:
    F = np.ones(F_GRID.size, complex)
    for spec in filters:
        F = F * discrete_response(spec, F_GRID, TS_V)
    return F


def first_fall_brute_force(y: np.ndarray, level: float) -> float:
    """The first fall of `y` through `level`, linear in y over log f: a plain loop over the bins."""
    for i in range(len(y) - 1):
        if y[i] >= level > y[i + 1]:
            t = (level - y[i]) / (y[i + 1] - y[i])
            return math.exp(math.log(F_GRID[i]) + t * (math.log(F_GRID[i + 1]) - math.log(F_GRID[i])))
    return math.nan


def _log_uniform(lo: float, hi: float) -> st.SearchStrategy[float]:
    return st.floats(math.log(lo), math.log(hi)).map(lambda v: min(hi, max(lo, math.exp(v))))


def _field(name: str, min_damping: float = 0.0) -> st.SearchStrategy[float]:
    lo, hi, _ = FIELD_RANGES[name]
    if name.startswith("f"):
        return _log_uniform(lo, hi)
    return st.floats(max(lo, min_damping), hi)


@st.composite
def filter_batches(draw: st.DrawFn, kinds: tuple[str, ...] = FILTER_TYPES[1:], min_damping: float = 0.0):
    kind = draw(st.sampled_from(kinds))
    c = draw(st.integers(1, 6))
    fields = FIELDS_USED[kind]
    params = {
        name: np.array(draw(st.lists(_field(name, min_damping), min_size=c, max_size=c))) for name in fields
    }
    return kind, params


def specs_of(kind: str, params: dict[str, np.ndarray]) -> list[FilterSpec]:
    c = len(next(iter(params.values())))
    return [FilterSpec(kind, **{name: float(values[i]) for name, values in params.items()}) for i in range(c)]


@st.composite
def designs(draw: st.DrawFn):
    """A plant, a PI (P only at times) and one filter of any type with dampings >= 0.1 (light enough
    for resonances, not so light that 3000 bins cannot follow arg(1 + L))."""
    name = draw(st.sampled_from(PLANTS))
    _, G = plant_set(name)
    kp = kp_for(G[0], draw(_log_uniform(3.0, 600.0)))
    tn = draw(st.sampled_from([0.0, 0.002, 0.01, 0.1]))
    kind, params = draw(filter_batches(kinds=FILTER_TYPES, min_damping=0.1).filter(lambda b: True))
    filters = [] if kind == "off" else specs_of(kind, params)[:1]
    return name, kp, tn, filters


# --------------------------------------------------------------------------------- pi and filters
@given(batch=filter_batches())
@HYPO
def test_filter_batch_equals_discrete_response_row_by_row(batch) -> None:
    kind, params = batch
    F = filter_batch(kind, params, F_GRID)
    specs = specs_of(kind, params)
    assert F.shape == (len(specs), F_GRID.size)
    for row, spec in zip(F, specs, strict=True):
        np.testing.assert_allclose(row, discrete_response(spec, F_GRID, TS_V), rtol=1e-12, atol=1e-14)


def test_filter_batch_off_is_one_row_of_ones() -> None:
    np.testing.assert_array_equal(filter_batch("off", {}, F_GRID), np.ones((1, F_GRID.size)))


@pytest.mark.parametrize("kind", FILTER_TYPES[1:])
def test_filter_batch_rows_outside_the_field_ranges_are_nan(kind: str) -> None:
    good = FilterSpec(kind, fZ=146.0, fP=74.0, DZ=0.5, DP=0.4, fN=300.0, Dz=0.05, Dp=0.5)
    rows = [{name: getattr(good, name) for name in FIELDS_USED[kind]}]
    for name in FIELDS_USED[kind]:
        lo, hi, _ = FIELD_RANGES[name]
        for bad in (hi * 1.01, lo - 0.005, math.nan, math.inf):
            rows.append({**rows[0], name: bad})
    params = {name: np.array([row[name] for row in rows]) for name in FIELDS_USED[kind]}
    F = filter_batch(kind, params, F_GRID)
    np.testing.assert_allclose(F[0], discrete_response(good, F_GRID, TS_V), rtol=1e-12)
    assert np.all(np.isnan(F[1:]))


def test_filter_batch_wants_exactly_the_fields_the_type_uses() -> None:
    with pytest.raises(FilterError, match="takes the fields"):
        filter_batch("lag1", {"fZ": np.array([100.0])}, F_GRID)
    with pytest.raises(FilterError, match="takes the fields"):
        filter_batch("lag1", {"fZ": np.array([100.0]), "fP": np.array([50.0]), "DZ": np.array([1.0])}, F_GRID)
    with pytest.raises(FilterError, match="not one of"):
        filter_batch("lag3", {}, F_GRID)


def test_pi_batch_equals_pi_response_and_the_pi_formula() -> None:
    rng = np.random.default_rng(3)
    kp = rng.uniform(0.01, 2.0, 8)
    tn = np.array([0.0, -1.0, 1e-3, 0.05, 0.0, 2.0, 1e-4, 0.3])
    P = pi_batch(kp, tn, F_GRID)
    assert P.shape == (8, F_GRID.size)
    z = np.exp(2j * np.pi * F_GRID * TS_V)
    for row, k, t in zip(P, kp, tn, strict=True):
        np.testing.assert_array_equal(row, pi_response(k, t, F_GRID))
        # Kp (e + Ts/Tn sum e): the sum is z / (z - 1); Tn <= 0 is P only
        expected = k * (1 + TS_V / t * z / (z - 1)) if t > 0 else np.full(F_GRID.size, k)
        np.testing.assert_allclose(row, expected, rtol=1e-12)


# ------------------------------------------------------------------------------------ stability
DEEP_LAG = [FilterSpec("lag2", fZ=40.0, fP=8.0, DZ=0.3, DP=0.3)]
CONDITIONAL_SWEEP_HZ = np.geomspace(0.5, 20000.0, 40)  # rigid-body crossovers before the lag's -28 dB
LOW_LAG = [FilterSpec("lowpass1", fP=5.0)]  # with the PI: L's phase at the lowest bin is past -180 deg


def _stability_cases() -> list[tuple[str, int, float, float, list[FilterSpec]]]:
    """(plant, variant row, kp, tn, filters): P, PI and PI with a low lag (a lowest bin whose phase
    angle() wraps to about +172 deg) across gains on every plant and variant; the rigid motor with a
    deep lag (conditionally stable)."""
    cases = []
    for name in PLANTS:
        _, G = plant_set(name)
        for row in range(G.shape[0]):
            for fc in (3.0, 10.0, 30.0, 60.0, 120.0, 250.0):
                for tn, filters in ((0.0, []), (0.01, []), (0.01, LOW_LAG)):
                    cases.append((name, row, kp_for(G[0], fc), tn, filters))
    _, G = plant_set("rigid-motor")
    for fc in CONDITIONAL_SWEEP_HZ:
        cases.append(("rigid-motor", 0, kp_for(G[0], fc), 0.0, DEEP_LAG))
    return cases


def _boundary_cases() -> list[tuple[str, int, float, float, list[FilterSpec]]]:
    """PI designs 1 % either side of each nominal plant's stability limit in Kp (bisected on the
    closed-loop eigenvalues)."""
    cases = []
    for name in PLANTS:
        plants, G = plant_set(name)
        lo, hi = kp_for(G[0], 1.0), kp_for(G[0], 2000.0)
        assert closed_loop_unstable_poles(plants[0], lo, 0.01, []) == 0
        assert closed_loop_unstable_poles(plants[0], hi, 0.01, []) > 0
        for _ in range(40):
            mid = math.sqrt(lo * hi)
            if closed_loop_unstable_poles(plants[0], mid, 0.01, []) == 0:
                lo = mid
            else:
                hi = mid
        cases += [(name, 0, lo / 1.01, 0.01, []), (name, 0, hi * 1.01, 0.01, [])]
    return cases


def _check_against_eigenvalues(cases) -> tuple[int, int, int]:
    certified = stable_count = 0
    for name, row, kp, tn, filters in cases:
        plants, G = plant_set(name)
        a = assess_batch(
            F_GRID,
            pi_batch(np.array([kp]), np.array([tn]), F_GRID),
            chain(filters)[None],
            G,
            2 if tn > 0 else 1,
        )
        truth = closed_loop_unstable_poles(plants[row], kp, tn, filters)
        poles = int(a.unstable_poles[0, row])
        # certified where |L| < 0.5 at the top bin and L at the lowest bin is within 90 deg of the
        # integrators' asymptote (-90 deg per integrator)
        L = pi_response(kp, tn, F_GRID) * chain(filters) * G[row]
        asymptote = -math.pi / 2 * (2 if tn > 0 else 1)
        assert (poles >= 0) == (abs(L[-1]) < 0.5 and (L[0] * np.exp(-1j * asymptote)).real > 0)
        if poles >= 0:
            certified += 1
            assert poles == truth, (name, row, kp, tn, filters)
        assert bool(a.stable[0, row]) == (poles == truth == 0), (name, row, kp, tn, filters)
        stable_count += int(truth == 0)
    return certified, stable_count, len(cases)


def test_assess_stability_equals_the_closed_loop_eigenvalues_on_real_plants() -> None:
    certified, stable, total = _check_against_eigenvalues(_stability_cases())
    # the count certifies most loops (the others are reported not stable), and both outcomes occur
    assert certified >= 0.75 * total
    assert 0.2 * total < stable < 0.8 * total


def test_the_deep_lag_sweep_holds_a_conditionally_stable_loop() -> None:
    # the eigenvalues go stable -> unstable -> stable -> unstable with Kp on the rigid motor with the
    # deep lag: the comparison above covers loops that are stable only between two gains
    plants, G = plant_set("rigid-motor")
    truth = [
        closed_loop_unstable_poles(plants[0], kp_for(G[0], fc), 0.0, DEEP_LAG) for fc in CONDITIONAL_SWEEP_HZ
    ]
    stable = np.array(truth) == 0
    runs = np.flatnonzero(np.diff(stable.astype(int)))  # where stability changes along the sweep
    assert stable[0] and not stable[-1] and runs.size == 3


def test_assess_stability_equals_the_closed_loop_eigenvalues_near_the_boundary() -> None:
    certified, stable, total = _check_against_eigenvalues(_boundary_cases())
    assert certified == total
    assert stable == total // 2


@given(design=designs())
@HYPO
def test_assess_stability_equals_nyquist_per_loop(design) -> None:
    name, kp, tn, filters = design
    _, G = plant_set(name)
    a = assess_batch(
        F_GRID, pi_batch(np.array([kp]), np.array([tn]), F_GRID), chain(filters)[None], G, 2 if tn else 1
    )
    controller = pi_response(kp, tn, F_GRID) * chain(filters)
    for row in range(G.shape[0]):
        result = nyquist(F_GRID, controller * G[row], 2 if tn > 0 else 1)
        assert a.stable[0, row] == result.stable
        assert a.unstable_poles[0, row] == result.unstable_poles


# ------------------------------------------------------------------------------- readings on a batch
@functools.cache
def montech_batch() -> tuple[np.ndarray, np.ndarray, np.ndarray, list[list[FilterSpec]], LoopAssessment]:
    """66 designs on montech and its variants. 60 random ones: crossovers 10-150 Hz, integral corners
    from crossover / 3 to / 30 and off, no filter, a lag2 or a lowpass2 (dampings 0.05-0.7). Then a
    design that keeps the rule (20 Hz, corner at crossover / 8) and five that each break one part of it
    alone: the nominal peaking (30 Hz, corner / 5), the integral corner (/ 15) and the integral (off),
    the damping (a lightly damped lag2 zero far above crossover), the boost (a resonant low pass there)."""
    _, G = plant_set("montech-belt")
    rng = np.random.default_rng(11)
    c = 60
    fc = np.exp(rng.uniform(math.log(10.0), math.log(150.0), c))
    share = rng.choice([0.0, 1 / 30, 1 / 12, 1 / 8, 1 / 5, 1 / 3], c)
    filters = []
    for i in range(c):
        kind = ("off", "lag2", "lowpass2")[i % 3]
        d = float(rng.choice([0.05, 0.12, 0.3, 0.7]))
        if kind == "lag2":
            filters.append([FilterSpec("lag2", fZ=2.0 * fc[i], fP=1.5 * fc[i], DZ=d, DP=0.5)])
        elif kind == "lowpass2":
            filters.append([FilterSpec("lowpass2", fP=float(rng.uniform(2.0, 8.0)) * fc[i], DP=d)])
        else:
            filters.append([])
    light_zero = FilterSpec("lag2", fZ=800.0, fP=790.0, DZ=0.05, DP=0.8)
    resonant_low_pass = FilterSpec("lowpass2", fP=1500.0, DP=0.3)
    for f, corner_share, extra in (
        (20.0, 1 / 8, []),
        (30.0, 1 / 5, []),
        (20.0, 1 / 15, []),
        (20.0, 0.0, []),
        (20.0, 1 / 8, [light_zero]),
        (20.0, 1 / 8, [resonant_low_pass]),
    ):
        fc, share = np.append(fc, f), np.append(share, corner_share)
        filters.append(extra)
    kp = np.array([kp_for(G[0], f) for f in fc])
    tn = np.where(share > 0, 1 / (2 * math.pi * np.maximum(share, 1e-9) * fc), 0.0)
    F = np.array([chain(f) for f in filters])
    a = assess_batch(F_GRID, pi_batch(kp, tn, F_GRID), F, G, integrators_batch(tn))
    return kp, tn, F, filters, a


def test_bandwidth_and_crossover_equal_loop_metrics_and_a_brute_force_reading() -> None:
    kp, tn, F, _, a = montech_batch()
    _, G = plant_set("montech-belt")
    for i in range(kp.size):
        L = pi_response(kp[i], tn[i], F_GRID) * F[i] * G[0]
        metrics = loop_metrics(F_GRID, L)
        t_db = 20 * np.log10(np.abs(L / (1 + L)))
        np.testing.assert_allclose(a.bandwidth_hz[i], metrics.bandwidth_hz, rtol=1e-12)
        np.testing.assert_allclose(a.bandwidth_hz[i], first_fall_brute_force(t_db, -3.0), rtol=1e-9)
        np.testing.assert_allclose(a.crossover_hz[i], metrics.crossover_hz, rtol=1e-12)
        np.testing.assert_allclose(
            a.crossover_hz[i], first_fall_brute_force(20 * np.log10(np.abs(L)), 0.0), rtol=1e-9
        )


def test_a_loop_that_never_reaches_0_db_has_nan_bandwidth_and_crossover() -> None:
    _, G = plant_set("montech-belt")
    f = F_GRID[F_GRID > 500.0]  # |L| is below 1 on all of it
    G = np.array([plant_response(plant_set("montech-belt")[0][0], f)])
    a = assess_batch(f, pi_batch(np.array([1e-3]), np.array([0.01]), f), np.ones((1, f.size)), G, 2)
    assert np.isnan(a.crossover_hz[0]) and np.isnan(a.bandwidth_hz[0]) and np.isnan(a.filter_boost_db[0])


def test_peaking_equals_peak_db_on_the_trusted_bins_and_inf_where_unstable() -> None:
    kp, tn, F, _, _ = montech_batch()
    _, G = plant_set("montech-belt")
    trusted = np.random.default_rng(5).random(F_GRID.size) < 0.7
    P = pi_batch(kp, tn, F_GRID)
    for mask in (None, trusted):
        a = assess_batch(F_GRID, P, F, G, integrators_batch(tn), mask)
        assert np.isinf(a.peaking_db[~a.stable]).all() and (a.peaking_db[~a.stable] > 0).all()
        assert 0 < a.stable.sum() < a.stable.size
        for i, j in zip(*np.nonzero(a.stable), strict=True):
            L = P[i] * F[i] * G[j]
            assert a.peaking_db[i, j] == pytest.approx(peak_db(L, mask), abs=1e-9)


def test_filter_boost_is_the_largest_filter_gain_at_or_above_crossover() -> None:
    _, _, F, _, a = montech_batch()
    for i in range(F.shape[0]):
        above = a.crossover_hz[i] <= F_GRID
        expected = float(np.max(20 * np.log10(np.abs(F[i][above]))))
        assert a.filter_boost_db[i] == pytest.approx(expected, abs=1e-9)
    assert (a.filter_boost_db > MAX_FILTER_BOOST_DB).any() and (
        a.filter_boost_db <= MAX_FILTER_BOOST_DB
    ).any()


def test_chunks_do_not_change_the_result(monkeypatch: pytest.MonkeyPatch) -> None:
    kp, tn, F, _, _ = montech_batch()
    _, G = plant_set("montech-belt")
    # P and PI designs mixed within each chunk, some PIs with the low lag (where the integrator count
    # decides the branch of the lowest bin's phase)
    tn = np.where(np.arange(tn.size) % 3 == 0, 0.0, tn)
    F = np.where((np.arange(tn.size) % 3 == 1)[:, None], F * chain(LOW_LAG), F)
    mask = np.random.default_rng(2).random(F_GRID.size) < 0.8

    def assess(chunk_bytes: float) -> LoopAssessment:
        monkeypatch.setattr(evaluator, "_CHUNK_BYTES", chunk_bytes)
        return assess_batch(F_GRID, pi_batch(kp, tn, F_GRID), F, G, integrators_batch(tn), mask)

    whole = assess(1e12)
    for chunk_bytes in (1.0, 7 * 16 * G.size):  # one design per chunk, seven
        part = assess(chunk_bytes)
        for name in LoopAssessment.__dataclass_fields__:
            np.testing.assert_array_equal(getattr(part, name), getattr(whole, name))


def test_one_row_of_pi_or_filter_broadcasts_over_the_designs() -> None:
    kp, tn, F, _, _ = montech_batch()
    _, G = plant_set("montech-belt")
    P = pi_batch(kp[:1], tn[:1], F_GRID)
    by_row = assess_batch(F_GRID, np.repeat(P, kp.size, axis=0), F, G, integrators_batch(tn[0]))
    broadcast = assess_batch(F_GRID, P, F, G, integrators_batch(tn[0]))
    for name in LoopAssessment.__dataclass_fields__:
        np.testing.assert_array_equal(getattr(broadcast, name), getattr(by_row, name))


# --------------------------------------------------------------------------------------- the rule
TARGET_DB = 1.0


def _least_damping(filters: list[FilterSpec]) -> float:
    used = [getattr(s, name) for s in filters for name in FIELDS_USED[s.type] if name in DAMPINGS]
    return min(used, default=math.inf)


def test_rule_violation_is_zero_exactly_where_every_part_of_the_rule_holds() -> None:
    kp, tn, F, filters, a = montech_batch()
    _, G = plant_set("montech-belt")
    damping = np.array([_least_damping(f) for f in filters])
    violation = rule_violation(a, tn, damping, TARGET_DB)
    parts = []
    for i in range(kp.size):
        loops = [pi_response(kp[i], tn[i], F_GRID) * F[i] * g for g in G]
        crossover = loop_metrics(F_GRID, loops[0]).crossover_hz
        above = crossover <= F_GRID
        parts.append(
            (
                peak_db(loops[0]) <= TARGET_DB + 1e-3,
                all(nyquist(F_GRID, L, 2 if tn[i] > 0 else 1).stable for L in loops),
                all(peak_db(L) <= TARGET_DB + 1.0 for L in loops[1:]),
                tn[i] > 0 and 1 / (2 * math.pi * tn[i]) >= 0.1 * crossover,
                damping[i] >= 0.1,
                bool(np.max(20 * np.log10(np.abs(F[i][above]))) <= 0.1),
            )
        )
    parts = np.array(parts)
    np.testing.assert_array_equal(violation == 0, parts.all(axis=1))
    assert (violation >= 0).all()
    # some designs keep every part; every part fails on some design; the nominal peaking, the
    # integral, the damping and the boost each fail alone on some (the last designs of the batch)
    assert parts.all(axis=1).any()
    assert (~parts).any(axis=0).all()
    alone = ~parts & (parts.sum(axis=1, keepdims=True) == parts.shape[1] - 1)
    assert alone[:, [0, 3, 4, 5]].any(axis=0).all()


def _passing() -> tuple[LoopAssessment, dict]:
    """One design on five plants that keeps every part of the rule, each close to its limit."""
    v = 5
    a = LoopAssessment(
        peaking_db=np.array(
            [[TARGET_DB + 0.9 * NOMINAL_PEAKING_TOLERANCE_DB] + [TARGET_DB + 0.999] * (v - 1)]
        ),
        stable=np.ones((1, v), bool),
        bandwidth_hz=np.array([150.0]),
        crossover_hz=np.array([100.0]),
        filter_boost_db=np.array([0.099]),
        unstable_poles=np.zeros((1, v), int),
    )
    corner_hz = 1.001 * MIN_INTEGRAL_SHARE * 100.0
    return a, {"tn_s": np.array([1 / (2 * math.pi * corner_hz)]), "min_damping": np.array([0.1001])}


def test_rule_violation_of_a_design_just_inside_every_limit_is_zero() -> None:
    a, args = _passing()
    assert rule_violation(a, peaking_db=TARGET_DB, **args)[0] == 0.0


def _unstable(a: LoopAssessment, row: int, poles: int) -> LoopAssessment:
    stable, peaking, count = a.stable.copy(), a.peaking_db.copy(), a.unstable_poles.copy()
    stable[0, row], peaking[0, row], count[0, row] = False, math.inf, poles
    return dataclasses.replace(a, stable=stable, peaking_db=peaking, unstable_poles=count)


def _peaking(a: LoopAssessment, row: int, value: float) -> LoopAssessment:
    peaking = a.peaking_db.copy()
    peaking[0, row] = value
    return dataclasses.replace(a, peaking_db=peaking)


BREAKS = {
    "nominal peaking": lambda a, x: (_peaking(a, 0, TARGET_DB + 1.1 * NOMINAL_PEAKING_TOLERANCE_DB), x),
    "variant 1 peaking": lambda a, x: (_peaking(a, 1, TARGET_DB + PEAKING_SLACK_DB + 1e-4), x),
    "variant 4 peaking": lambda a, x: (_peaking(a, 4, TARGET_DB + PEAKING_SLACK_DB + 1e-4), x),
    "nominal unstable": lambda a, x: (_unstable(a, 0, 2), x),
    "variant 3 not certified": lambda a, x: (_unstable(a, 3, -1), x),
    "integral off": lambda a, x: (a, {**x, "tn_s": np.array([0.0])}),
    "integral corner low": lambda a, x: (a, {**x, "tn_s": x["tn_s"] * 1.01}),
    "no crossover": lambda a, x: (
        dataclasses.replace(a, crossover_hz=np.array([math.nan]), bandwidth_hz=np.array([math.nan])),
        x,
    ),
    "damping": lambda a, x: (a, {**x, "min_damping": np.array([0.999 * MIN_FILTER_DAMPING])}),
    "damping unknown": lambda a, x: (a, {**x, "min_damping": np.array([math.nan])}),
    "boost": lambda a, x: (dataclasses.replace(a, filter_boost_db=np.array([MAX_FILTER_BOOST_DB + 1e-4])), x),
}


@pytest.mark.parametrize("rule", BREAKS)
def test_rule_violation_is_positive_when_one_part_breaks(rule: str) -> None:
    a, args = BREAKS[rule](*_passing())
    assert rule_violation(a, peaking_db=TARGET_DB, **args)[0] > 0.0


def test_rule_violation_grades_each_part_and_weighs_instability_most() -> None:
    a, args = _passing()

    def score(a: LoopAssessment, **changes) -> float:
        return float(rule_violation(a, peaking_db=TARGET_DB, **{**args, **changes})[0])

    assert 0 < score(_peaking(a, 0, TARGET_DB + 0.5)) < score(_peaking(a, 0, TARGET_DB + 1.0))
    assert 0 < score(_peaking(a, 2, TARGET_DB + 1.5)) < score(_peaking(a, 2, TARGET_DB + 2.5))
    tn = args["tn_s"]
    assert 0 < score(a, tn_s=tn * 2) < score(a, tn_s=tn * 4) < score(a, tn_s=np.array([0.0]))
    assert 0 < score(a, min_damping=np.array([0.08])) < score(a, min_damping=np.array([0.02]))
    boosted = dataclasses.replace(a, filter_boost_db=np.array([0.5]))
    assert 0 < score(boosted) < score(dataclasses.replace(a, filter_boost_db=np.array([3.0])))
    everything_else = _peaking(_peaking(boosted, 0, TARGET_DB + 3.0), 1, TARGET_DB + 4.0)
    assert score(everything_else, tn_s=np.array([0.0]), min_damping=np.array([0.01])) < UNSTABLE_PENALTY
    assert score(_unstable(a, 2, 1)) > UNSTABLE_PENALTY
    assert score(_unstable(a, 2, 4)) > score(_unstable(a, 2, 2))
    assert score(_unstable(_unstable(a, 2, 2), 3, 2)) > 2 * UNSTABLE_PENALTY


def test_an_invalid_filter_scores_like_an_unstable_design_on_every_plant() -> None:
    _, G = plant_set("montech-belt")
    F = filter_batch(
        "lag2",
        {
            "fZ": np.array([100.0, 100.0]),
            "fP": np.array([80.0, 2500.0]),
            "DZ": np.array([0.5, 0.5]),
            "DP": np.array([0.5, 0.5]),
        },
        F_GRID,
    )
    kp, tn = np.full(2, kp_for(G[0], 30.0)), np.full(2, 0.02)
    a = assess_batch(F_GRID, pi_batch(kp, tn, F_GRID), F, G, integrators_batch(tn))
    assert a.stable[0].all() and not a.stable[1].any()
    assert np.isinf(a.peaking_db[1]).all() and np.isnan(a.crossover_hz[1]) and np.isnan(a.bandwidth_hz[1])
    violation = rule_violation(a, tn, np.full(2, 0.5), TARGET_DB)
    assert violation[1] > G.shape[0] * UNSTABLE_PENALTY
