"""The global search (tuner_host.search) against optima and rule checks computed without it: a
brute-force grid over Kp and Tn on a rigid motor, and the robustness rule read again on the truly
varied plants with contract.model, stability.nyquist and metrics (not the batch evaluator)."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import pytest
from conftest import plant_named

from drive_emulator.contract.filters import FIELDS_USED, FilterSpec
from drive_emulator.contract.model import filter_chain_response, pi_response, plant_response
from drive_emulator.contract.plant import Plant
from tuner_host.metrics import crossover_hz, loop_metrics, peak_db
from tuner_host.rule import (
    MAX_FILTER_BOOST_DB,
    MIN_FILTER_DAMPING,
    MIN_INTEGRAL_SHARE,
    PEAKING_SLACK_DB,
    VARIANT_FACTORS,
)
from tuner_host.search import SearchBudget, search, search_bins
from tuner_host.stability import integrators, nyquist
from tuner_host.strategies.robust import BIN_MARGIN_DB

TARGET_DB = 1.0
NOMINAL_TOLERANCE_DB = 1e-3  # a design placed on the target may touch it to rounding


def rule_plants(plant: Plant) -> list[Plant]:
    """The nominal plant and the rule's 4 truly varied plant files (load inertia, then stiffness)."""
    return [
        plant,
        *(plant.varied(load_inertia=a) for a in VARIANT_FACTORS),
        *(plant.varied(stiffness=a) for a in VARIANT_FACTORS),
    ]


def rule_problems(
    f_hz: np.ndarray,
    plants: Sequence[Plant],
    kp: float,
    tn_s: float,
    filters: Sequence[FilterSpec],
    target_db: float = TARGET_DB,
    nominal_slack_db: float = NOMINAL_TOLERANCE_DB,
    variant_slack_db: float = PEAKING_SLACK_DB,
) -> list[str]:
    """Where a design breaks the robustness rule, in words (empty: it keeps it), read one plant at a
    time with contract.model's responses, stability.nyquist and metrics; plants[0] is the nominal one."""
    problems = []
    F = filter_chain_response(tuple(filters), f_hz)
    C = pi_response(kp, tn_s, f_hz) * F
    L0 = None
    for i, plant in enumerate(plants):
        L = C * plant_response(plant, f_hz)
        L0 = L if i == 0 else L0
        if not nyquist(f_hz, L, integrators(tn_s)).stable:
            problems.append(f"{plant.name}: not stable")
            continue
        limit = target_db + (nominal_slack_db if i == 0 else variant_slack_db)
        if peak_db(L) > limit:
            problems.append(f"{plant.name}: peaking {peak_db(L):.3f} dB > {limit:.3f}")
    xo = crossover_hz(f_hz, L0)
    if not tn_s > 0:
        problems.append("integral off")
    elif not 1 / (2 * math.pi * tn_s) >= MIN_INTEGRAL_SHARE * xo:
        problems.append(
            f"integral corner {1 / (2 * math.pi * tn_s):.2f} Hz < {MIN_INTEGRAL_SHARE} x {xo:.1f} Hz"
        )
    for spec in filters:
        for name in FIELDS_USED[spec.type]:
            if name.startswith("D") and getattr(spec, name) < MIN_FILTER_DAMPING:
                problems.append(f"{spec.type}.{name} = {getattr(spec, name):.3f}")
    boost = 20 * np.log10(np.max(np.abs(F[f_hz >= xo]))) if np.any(f_hz >= xo) else 0.0
    if boost > MAX_FILTER_BOOST_DB:
        problems.append(f"filter boost {boost:.3f} dB above the crossover")
    return problems


def _brute_force_pi(f_hz: np.ndarray, plant: Plant) -> tuple[float, float, float]:
    """The widest (-3 dB) PI on `plant` keeping the rule, over a fine grid of Kp and Tn."""
    G = plant_response(plant, f_hz)
    best = (0.0, 0.0, 0.0)
    for kp in np.geomspace(0.12, 0.24, 161):
        for tn in np.geomspace(4e-3, 2e-2, 121):
            L = pi_response(kp, tn, f_hz) * G
            if peak_db(L) > TARGET_DB + NOMINAL_TOLERANCE_DB:
                continue
            if 1 / (2 * math.pi * tn) < MIN_INTEGRAL_SHARE * crossover_hz(f_hz, L):
                continue
            if not nyquist(f_hz, L, 2).stable:
                continue
            bandwidth = loop_metrics(f_hz, L).bandwidth_hz
            if bandwidth > best[0]:
                best = (bandwidth, kp, tn)
    return best


def test_search_finds_the_brute_force_optimum_of_a_pi_on_a_rigid_motor() -> None:
    plant = plant_named("rigid-motor")
    f = np.geomspace(0.5, 1999.0, 1200)
    G = np.vstack([plant_response(p, f) for p in rule_plants(plant)])
    result = search(f, G, (), TARGET_DB, None, SearchBudget(30, 40, (0,), 40))
    brute, kp, tn = _brute_force_pi(f, plant)
    assert 380.0 < brute < 430.0  # the grid brackets the optimum (it is not on the grid's edge)
    assert 0.12 < kp < 0.24 and 4e-3 < tn < 2e-2
    assert result.feasible
    # the grid's steps are 0.43 % in Kp and 1.3 % in Tn: the search may be a little wider, never narrower
    assert brute * 0.995 <= result.bandwidth_hz <= brute * 1.01
    assert rule_problems(f, rule_plants(plant), result.Kp, result.Tn, result.filters) == []
    assert loop_metrics(f, pi_response(result.Kp, result.Tn, f) * G[0]).bandwidth_hz == pytest.approx(
        result.bandwidth_hz, rel=1e-9
    )


BELT_TARGET_DB = TARGET_DB - BIN_MARGIN_DB  # as the robust strategy: read on a denser grid, a design
# on the edge of the rule may peak a hair higher between the bins it was searched on


@pytest.fixture(scope="module")
def belt() -> tuple[np.ndarray, list[Plant], object]:
    """PI + lag2 searched on the belt drive and its truly varied plants."""
    plant = plant_named("montech-belt")
    f = np.geomspace(0.5, 1999.0, 3000)
    plants = rule_plants(plant)
    G = np.vstack([plant_response(p, f) for p in plants])
    result = search(f, G, ("lag2",), BELT_TARGET_DB, None, SearchBudget(30, 30, (0,), 30), search_bins(f, G))
    return f, plants, result


def test_search_design_keeps_the_rule_on_the_truly_varied_plants(belt) -> None:
    f, plants, result = belt
    assert result.feasible
    assert [s.type for s in result.filters] == ["lag2"]
    # read again on a grid twice as dense, with the scalar functions
    dense = np.geomspace(0.5, 1999.0, 6000)
    assert rule_problems(dense, plants, result.Kp, result.Tn, result.filters) == []
    # the assessment it reports is the design's
    L0 = (
        pi_response(result.Kp, result.Tn, f)
        * filter_chain_response(result.filters, f)
        * plant_response(plants[0], f)
    )
    assert result.bandwidth_hz == pytest.approx(loop_metrics(f, L0).bandwidth_hz, rel=1e-9)
    assert result.peaking_db[0] == pytest.approx(peak_db(L0), abs=1e-9)
    # the lag2 does what a lag filter on this plant must: the belt's gain increase is what limits the PI
    pi_alone = search(
        f,
        np.vstack([plant_response(p, f) for p in plants]),
        (),
        TARGET_DB,
        None,
        SearchBudget(30, 30, (0,), 30),
    )
    assert result.bandwidth_hz > 1.3 * pi_alone.bandwidth_hz


def test_search_is_deterministic(belt) -> None:
    f, plants, result = belt
    G = np.vstack([plant_response(p, f) for p in plants])
    again = search(f, G, ("lag2",), BELT_TARGET_DB, None, SearchBudget(30, 30, (0,), 30), search_bins(f, G))
    assert (again.Kp, again.Tn, again.filters) == (result.Kp, result.Tn, result.filters)
