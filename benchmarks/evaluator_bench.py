"""Speed of the batch loop evaluator (``tuner_host.evaluator``): designs evaluated per second.

A design is a PI and a chain of a lag2 and a notch, evaluated on montech and its four rule variants
(v = 5 plants) at n log-spaced bins: the PI and filter responses (``pi_batch``, ``filter_batch``), the
assessment (``assess_batch``: Nyquist count, peaking, bandwidth, crossover, filter boost) and the rule
(``rule_violation``), what a search pays per candidate, handed over 250 designs at a time. Median of
several runs on one core, and the peak memory the evaluation allocates (tracemalloc, numpy's arrays
included).

``python -m benchmarks.evaluator_bench`` prints the figures as JSON.
"""

from __future__ import annotations

import json
import statistics
import time
import tracemalloc
from pathlib import Path

import numpy as np

from drive_emulator.contract.model import plant_response
from drive_emulator.contract.plant import load_plant
from tuner_host.evaluator import assess_batch, filter_batch, integrators_batch, pi_batch, rule_violation
from tuner_host.rule import VARIANT_FACTORS

ROOT = Path(__file__).resolve().parent.parent
PLANT_FILE = ROOT / "plants" / "montech-belt.toml"
DESIGNS = 2000
POPULATION = 250  # designs per call, as a search hands them over (its (c, n) inputs bound the memory)
RUNS = 5
BINS = (1000, 2000)
PEAKING_TARGET_DB = 1.0


def _plants_response(f_hz: np.ndarray) -> np.ndarray:
    plant = load_plant(PLANT_FILE)
    plants = [
        plant,
        *(plant.varied(load_inertia=a) for a in VARIANT_FACTORS),
        *(plant.varied(stiffness=a) for a in VARIANT_FACTORS),
    ]
    return np.array([plant_response(p, f_hz) for p in plants])


def _designs(G: np.ndarray, f_hz: np.ndarray, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """Random PI + lag2 + notch designs around the plant's rigid-body gain (stable and unstable)."""
    J = 1.0 / (abs(G[0, 0]) * 2 * np.pi * f_hz[0])
    crossover_hz = np.exp(rng.uniform(np.log(5.0), np.log(300.0), DESIGNS))
    log_f = lambda lo, hi: np.exp(rng.uniform(np.log(lo), np.log(hi), DESIGNS))  # noqa: E731
    return {
        "kp": 2 * np.pi * crossover_hz * J,
        "tn": 1.0 / (2 * np.pi * crossover_hz * rng.uniform(0.05, 0.3, DESIGNS)),
        "fZ": log_f(20.0, 1500.0),
        "fP": log_f(20.0, 1500.0),
        "DZ": rng.uniform(0.1, 1.0, DESIGNS),
        "DP": rng.uniform(0.1, 1.0, DESIGNS),
        "fN": log_f(50.0, 1500.0),
        "Dz": rng.uniform(0.0, 0.5, DESIGNS),
        "Dp": rng.uniform(0.1, 1.0, DESIGNS),
    }


def _evaluate(f_hz: np.ndarray, G: np.ndarray, d: dict[str, np.ndarray]) -> np.ndarray:
    """The rule violation of every design, a search population (:data:`POPULATION`) at a time."""
    violation = []
    for lo in range(0, DESIGNS, POPULATION):
        p = {name: values[lo : lo + POPULATION] for name, values in d.items()}
        F = filter_batch("lag2", {k: p[k] for k in ("fZ", "fP", "DZ", "DP")}, f_hz)
        F *= filter_batch("notch", {k: p[k] for k in ("fN", "Dz", "Dp")}, f_hz)
        a = assess_batch(f_hz, pi_batch(p["kp"], p["tn"], f_hz), F, G, integrators_batch(p["tn"]))
        damping = np.minimum.reduce([p["DZ"], p["DP"], p["Dp"]])
        violation.append(rule_violation(a, p["tn"], damping, PEAKING_TARGET_DB))
    return np.concatenate(violation)


def designs_per_second() -> dict:
    """Designs per second and peak memory at v = 5 plants for each bin count in :data:`BINS`.

    The rate is per CPU second of this process (one core; numpy runs these ufuncs single-threaded), so
    that other load on the machine does not halve it; the wall-clock rate is beside it.

    Returns ``{"plants": 5, "designs": DESIGNS, "runs": RUNS, "n<bins>": {"designs_per_s": median,
    "runs_designs_per_s": [...], "wall_designs_per_s": median, "peak_mb": ...}, ...}``.
    """
    rng = np.random.default_rng(1)
    result: dict = {"plants": 1 + 2 * len(VARIANT_FACTORS), "designs": DESIGNS, "runs": RUNS}
    for n in BINS:
        f_hz = np.geomspace(1.0, 1990.0, n)
        G = _plants_response(f_hz)
        designs = _designs(G, f_hz, rng)
        _evaluate(f_hz, G, designs)  # warm up
        rates, wall_rates = [], []
        for _ in range(RUNS):
            cpu, wall = time.process_time(), time.perf_counter()
            _evaluate(f_hz, G, designs)
            rates.append(DESIGNS / (time.process_time() - cpu))
            wall_rates.append(DESIGNS / (time.perf_counter() - wall))
        tracemalloc.start()
        _evaluate(f_hz, G, designs)
        _, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        result[f"n{n}"] = {
            "designs_per_s": round(statistics.median(rates)),
            "runs_designs_per_s": [round(r) for r in rates],
            "wall_designs_per_s": round(statistics.median(wall_rates)),
            "peak_mb": round(peak / 2**20, 1),
        }
    return result


if __name__ == "__main__":
    print(json.dumps(designs_per_second(), indent=2))
