"""The reference the tuning suite is judged against: per plant file, with perfect knowledge of the
plant, the widest tuning of the PI and one lag2 that keeps the robustness rule.

The issue calls it "PI + lag2": a lag2 with free corners and dampings covers the lag that cancels a
gain increase as well as notch- and low-pass-like shapes on one mode; the PI alone is searched too
and the wider kept. The rule is the tuner's (``tuner_host.robustness``): nominal max |T| <= target;
with every load inertia at x0.8 and x1.25 and every coupling stiffness at x0.8 and x1.25 (one at a
time, ``Plant.varied``) Nyquist-stable and max |T| <= target + 1 dB; the integral corner at least
crossover / 10; filter dampings >= 0.1; no filter boost above the crossover.

The plants' G come from ``drive_emulator.contract.model.plant_response`` on a dense log grid
(``GRID_BINS`` bins, 0.5-1999 Hz: 0.1 % apart, a twentieth of the half-power width of the suite's most
lightly damped resonance; each result records its peaking read again on a grid twice as dense). A
plant with friction or backlash is taken by its linear part (Coulomb friction and backlash 0: the
flanks in contact, the plant in motion). The search is ``tuner_host.search`` (differential
evolution on a thinned grid, several seeds, the best judged and refined on the whole grid).

The results are cached in ``benchmarks/results/reference.json`` by the sha256 of the plant file and
of ``RULE_VERSION``, so ``make bench`` computes a reference only when a plant or the rule changes.
``python -m benchmarks.reference`` computes every suite plant's again and prints the table.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import sys
import time
from pathlib import Path

import numpy as np

from drive_emulator.contract.model import plant_response
from drive_emulator.contract.plant import Plant, load_plant
from tuner_host.rule import (
    MAX_FILTER_BOOST_DB,
    MIN_FILTER_DAMPING,
    MIN_INTEGRAL_SHARE,
    PEAKING_SLACK_DB,
    VARIANT_FACTORS,
)
from tuner_host.search import SearchBudget, SearchResult, assess_design, search, search_bins

ROOT = Path(__file__).resolve().parent.parent
PLANTS = ROOT / "drive_emulator" / "plants"
CACHE = ROOT / "benchmarks" / "results" / "reference.json"
PEAKING_DB = 1.0
"""The target max |T| of the suite (the session's default), dB."""
GRID_HZ = (0.5, 1999.0)
GRID_BINS = 8400
STRUCTURES: tuple[tuple[str, ...], ...] = ((), ("lag2",))
BUDGET = SearchBudget(population=60, generations=150, seeds=(0, 1, 2, 3, 4), refine_iterations=80)
RULE_VERSION = (
    f"reference v1: target {PEAKING_DB} dB, slack {PEAKING_SLACK_DB} dB, factors {VARIANT_FACTORS}, "
    f"integral share {MIN_INTEGRAL_SHARE}, damping {MIN_FILTER_DAMPING}, boost {MAX_FILTER_BOOST_DB} dB, "
    f"grid {GRID_HZ} x {GRID_BINS}, structures {STRUCTURES}, budget {BUDGET}"
)


def grid(bins: int = GRID_BINS) -> np.ndarray:
    """The reference's frequency grid, Hz (log-spaced)."""
    return np.geomspace(*GRID_HZ, bins)


def linear_part(plant: Plant) -> Plant:
    """`plant` with its Coulomb friction and backlash set to 0 (what the loop sees in motion)."""
    motor = dataclasses.replace(plant.motor, coulomb=0.0)
    loads = tuple(dataclasses.replace(ld, coulomb=0.0, backlash=0.0) for ld in plant.loads)
    return dataclasses.replace(plant, motor=motor, loads=loads)


def rule_plants(plant: Plant) -> list[Plant]:
    """The nominal (linear) plant and the rule's 4 variants: load inertia, then stiffness, at each factor."""
    linear = linear_part(plant)
    return [
        linear,
        *(linear.varied(load_inertia=f) for f in VARIANT_FACTORS),
        *(linear.varied(stiffness=f) for f in VARIANT_FACTORS),
    ]


def plant_matrix(plant: Plant, f_hz: np.ndarray) -> np.ndarray:
    """G of the nominal plant and its variants at `f_hz`, (5, n), (rad/s)/A."""
    return np.vstack([plant_response(p, f_hz) for p in rule_plants(plant)])


def reference_design(
    plant: Plant,
    peaking_db: float = PEAKING_DB,
    budget: SearchBudget = BUDGET,
    bins: int = GRID_BINS,
) -> dict:
    """The widest robust PI + lag2 (or PI alone) for `plant`: the JSON-ready record of the cache."""
    start = time.process_time()
    f = grid(bins)
    G = plant_matrix(plant, f)
    mask = search_bins(f, G)
    results: list[SearchResult] = []
    for structure in STRUCTURES:
        earlier = [r for r in results if r.feasible]
        results.append(search(f, G, structure, peaking_db, None, budget, mask, earlier))
    feasible = [r for r in results if r.feasible]
    if not feasible:
        raise RuntimeError(f"{plant.name}: no design keeps the rule")
    best = max(feasible, key=lambda r: r.bandwidth_hz)
    # the grid check: the same design read on a grid twice as dense
    f2 = grid(2 * bins)
    dense = assess_design(f2, plant_matrix(plant, f2), best.Kp, best.Tn, best.filters, peaking_db)
    return {
        "plant": plant.name,
        "bandwidth_hz": best.bandwidth_hz,
        "Kp": best.Kp,
        "Tn": best.Tn,
        "structure": list(best.structure),
        "filters": best.as_dict()["filters"],
        "nominal_peaking_db": float(best.peaking_db[0]),
        "worst_variant_peaking_db": float(np.max(best.peaking_db[1:])),
        "crossover_hz": best.crossover_hz,
        "integral_share": best.integral_share,
        "filter_boost_db": best.filter_boost_db,
        "dense_grid_peaking_change_db": float(np.max(np.abs(dense.peaking_db - best.peaking_db))),
        "dense_grid_bandwidth_hz": dense.bandwidth_hz,
        "dense_grid_feasible": dense.feasible,
        "by_structure": {
            "+".join(("PI", *r.structure)): r.bandwidth_hz if r.feasible else None for r in results
        },
        "evaluations": sum(r.evaluations for r in results),
        "seconds": time.process_time() - start,
    }


def cache_key(path: Path) -> str:
    """sha256 of the plant file's bytes and of ``RULE_VERSION``."""
    digest = hashlib.sha256(Path(path).read_bytes())
    digest.update(RULE_VERSION.encode())
    return digest.hexdigest()


def _read_cache() -> dict:
    return json.loads(CACHE.read_text()) if CACHE.exists() else {}


def reference_for(path: Path, recompute: bool = False) -> dict:
    """The cached reference of the plant file at `path`, computed (and stored) if missing or asked."""
    path = Path(path)
    key = cache_key(path)
    cache = _read_cache()
    if recompute or key not in cache:
        cache = {k: v for k, v in cache.items() if v.get("file") != path.name}  # older versions go
        cache[key] = {"file": path.name, "rule": RULE_VERSION, **reference_design(load_plant(path))}
        CACHE.parent.mkdir(parents=True, exist_ok=True)
        CACHE.write_text(
            json.dumps(dict(sorted(cache.items(), key=lambda kv: kv[1]["file"])), indent=2) + "\n"
        )
    return cache[key]


def reference_bandwidth_hz(stem: str) -> float:
    """The reference bandwidth of the suite plant ``<stem>.toml``, Hz (from the cache)."""
    return float(reference_for(PLANTS / f"{stem}.toml")["bandwidth_hz"])


def table(records: list[dict]) -> list[str]:
    head = ("plant", "ref Hz", "structure", "Kp", "Tn ms", "filter", "nom dB", "worst dB", "corner/xo", "s")
    body = []
    for r in records:
        filt = r["filters"][0] if r["filters"] else None
        body.append(
            (
                r["plant"],
                f"{r['bandwidth_hz']:.1f}",
                "+".join(("PI", *r["structure"])),
                f"{r['Kp']:.4g}",
                f"{r['Tn'] * 1e3:.2f}",
                "-" if filt is None else " ".join(f"{k} {v:.3g}" for k, v in filt.items() if k != "type"),
                f"{r['nominal_peaking_db']:.2f}",
                f"{r['worst_variant_peaking_db']:.2f}",
                f"{r['integral_share']:.3f}",
                f"{r['seconds']:.0f}",
            )
        )
    widths = [max(len(str(x)) for x in col) for col in zip(head, *body, strict=True)]
    line = lambda cells: "| " + " | ".join(f"{c:<{w}}" for c, w in zip(cells, widths, strict=True)) + " |"  # noqa: E731
    return [line(head), "|" + "|".join("-" * (w + 2) for w in widths) + "|", *(line(b) for b in body)]


def main(argv: list[str] | None = None) -> int:
    """Compute every suite plant's reference again (or the named stems'), store and print them."""
    stems = argv if argv else sorted(p.stem for p in PLANTS.glob("*.toml"))
    records = []
    for stem in stems:
        record = reference_for(PLANTS / f"{stem}.toml", recompute=True)
        records.append(record)
        print(f"{stem}: {record['bandwidth_hz']:.1f} Hz ({record['seconds']:.0f} s)", flush=True)
    print()
    for row in table(records):
        print(row)
    print(
        f"\nfilter: the lag2's fields (Hz, 1); corner/xo: integral corner 1/(2 pi Tn) over the crossover; "
        f"peaking nominal and worst variant, dB; s: process time. Cache: {CACHE}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
