"""tuner_host.report_json: the codec, the typed sections of a report built from a real design, the
schema version written in one place, and the module's place as a leaf of tuner_host."""

from __future__ import annotations

import ast
import json
import math
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from conftest import KP_MEAS, ROOT, prbs_measurement

from tuner_host import report_json
from tuner_host.fit import MotorData
from tuner_host.metrics import loop_metrics, step_metrics
from tuner_host.procedure import Capture, coherence_summary, plan_tuning
from tuner_host.report_json import (
    SCHEMA,
    Before,
    Coherence,
    Excitation,
    Fit,
    Lead,
    LoopMetricsJson,
    Measurement,
    PaperDesign,
    PlantFrf,
    Report,
    Result,
    StepCurve,
    StepMetricsJson,
    Target,
    Verified,
    build_measure_report,
    build_report_skeleton,
    complex_from_json,
    complex_to_json,
    dumps,
    set_report_result,
    to_json_safe,
)

PACKAGE = ROOT / "tuner_host"
BACKUP = {"velocity_loop.Kp": 0.05, "velocity_loop.Tn": 0.01}


# ---------------------------------------------------------------------------------------------- codec
def test_complex_codec_round_trip_is_exact_through_json_text():
    rng = np.random.default_rng(3)
    z = rng.standard_normal(257) * 1e-3 + 1j * rng.standard_normal(257) * 1e5
    z[[0, -1]] = [np.pi + 1j * np.e, -0.0 - 0.0j]
    back = complex_from_json(json.loads(json.dumps(complex_to_json(z))))
    assert back.dtype == complex
    np.testing.assert_array_equal(back.view(float), z.view(float))  # bit for bit, both parts


def test_complex_codec_turns_non_finite_into_null_and_back_into_nan():
    z = np.array([1 + 1j, complex(np.nan, 2.0), complex(3.0, np.inf)])
    text = json.dumps(to_json_safe(complex_to_json(z)), allow_nan=False)
    assert json.loads(text) == {"re": [1.0, None, 3.0], "im": [1.0, 2.0, None]}
    back = complex_from_json(json.loads(text))
    assert back[0] == 1 + 1j and math.isnan(back[1].real) and math.isnan(back[2].imag)


def test_complex_from_json_refuses_a_malformed_array():
    with pytest.raises(ValueError, match="'re' has 2 values but 'im' has 1"):
        complex_from_json({"re": [1.0, 2.0], "im": [1.0]})
    with pytest.raises(ValueError, match="needs the form"):
        complex_from_json([1.0, 2.0])


# ------------------------------------------------------------------------------ a report of a real design
@pytest.fixture(scope="module")
def designed(montech) -> tuple[Report, dict]:
    """report.json of the paper strategy's design (the one whose report has every section) on an
    offline PRBS measurement of montech-belt, verified by a second measurement with the design, plus
    the arrays it was built from."""
    m = prbs_measurement(montech)
    measurement = m.estimate()
    s = m.signals
    capture = Capture(s.tick, s.e, s.v, s.excitation, int(s.tick[0]), m.period_ticks, 6, 0, m.spec)
    motor = MotorData.from_plant(montech)
    plan = plan_tuning(measurement, KP_MEAS, motor, 1.0, BACKUP, "paper")
    report = build_report_skeleton(
        node_id=1,
        plant="montech-belt",
        identity={"vendor": "test"},
        peaking_db=1.0,
        motor=motor,
        backup=BACKUP,
        measurement=measurement,
        capture=capture,
        kp=KP_MEAS,
        velocity_offset=0.0,
        plan=plan,
        coherence=coherence_summary(measurement, 0.0),
    )
    verified = prbs_measurement(
        montech, plan.result.Kp, plan.result.Tn, plan.result.filters, seed=2
    ).estimate()
    t = np.arange(400) * 2.5e-4
    v = 5.0 * (1 - np.exp(-t / 3e-3))
    step = {
        "metrics": step_metrics(t, v, 5.0).as_dict(),
        "curve": {"t_s": t.tolist(), "v": v.tolist(), "r": [5.0] * t.size},
        "ticks": t.size,
    }
    verdict = SimpleNamespace(metrics=loop_metrics(verified.freq_hz, verified.L))
    set_report_result(report, plan.result, verdict, verified, step)
    report["outcome"] = "tuned"
    return report, {"G": plan.G, "L": measurement.L, "verified_T": verified.T, "result": plan.result}


def _keys(typed: type) -> set[str]:
    return set(typed.__annotations__)


def test_a_designed_report_survives_dumps_and_loads(designed):
    report, arrays = designed
    loaded = json.loads(dumps(report))
    assert loaded == to_json_safe(report)
    np.testing.assert_array_equal(complex_from_json(loaded["plant_frf"]["G"]), arrays["G"])
    np.testing.assert_array_equal(complex_from_json(loaded["measurement"]["L"]), arrays["L"])
    np.testing.assert_array_equal(complex_from_json(loaded["curves"]["verified_T"]), arrays["verified_T"])
    assert loaded["result"]["Kp"] == arrays["result"].Kp and loaded["result"]["Tn"] == arrays["result"].Tn
    assert [f["type"] for f in loaded["result"]["filters"]] == [s.type for s in arrays["result"].filters]


def test_a_designed_report_has_exactly_the_typed_sections(designed):
    report, _ = designed
    loaded = json.loads(dumps(report))
    assert set(loaded) <= _keys(Report)
    for key, typed in (
        ("target", Target),
        ("before", Before),
        ("measurement", Measurement),
        ("plant_frf", PlantFrf),
        ("fit", Fit),
        ("coherence", Coherence),
        ("result", Result),
        ("predicted", LoopMetricsJson),
        ("verified", Verified),
    ):
        assert set(loaded[key]) == _keys(typed), key
    assert set(loaded["before"]["metrics"]) == _keys(LoopMetricsJson)
    assert set(loaded["measurement"]["excitation"]) == _keys(Excitation)
    assert set(loaded["fit"]["lead"]) == _keys(Lead)
    assert set(loaded["verified"]["step"]) == _keys(StepMetricsJson)
    assert set(loaded["curves"]["step"]) == _keys(StepCurve)
    assert set(loaded["curves"]) == _keys(report_json.Curves)
    assert set(loaded["strategy"]["paper"]) == _keys(PaperDesign)
    assert set(loaded["strategy"]) <= _keys(report_json.Strategy)


def test_the_measure_report_has_the_tuning_measurement_section(designed, montech):
    report, _ = designed
    designed_motor = MotorData.from_plant(montech)
    m = report["measurement"]
    capture = SimpleNamespace(
        spec=SimpleNamespace(**m["excitation"]), tick=np.zeros(m["samples"]), lost=0, expected=10
    )
    measurement = SimpleNamespace(
        freq_hz=np.asarray(m["freq_hz"]),
        L=complex_from_json(m["L"]),
        T=complex_from_json(m["L"]),
        coherence=np.asarray(m["coherence"]),
        periods_used=m["periods_used"],
    )
    step = {"metrics": report["verified"]["step"], "curve": report["curves"]["step"], "ticks": 1}
    measured = build_measure_report(
        node_id=1,
        plant=None,
        identity={},
        peaking_db=1.0,
        motor=designed_motor,
        backup=BACKUP,
        measurement=measurement,
        capture=capture,
        kp=0.05,
        velocity_offset=0.0,
        metrics=loop_metrics(measurement.freq_hz, measurement.L),
        step=step,
    )
    loaded = json.loads(dumps(measured))
    assert loaded["schema"] == SCHEMA and loaded["outcome"] == "measured"
    assert set(loaded["measurement"]) == set(report["measurement"]) == _keys(Measurement)
    assert loaded["before"]["metrics"] == {k: v for k, v in loaded["verified"].items() if k != "step"}


# --------------------------------------------------------------------------------------- the one owner
def _string_constants(path: Path) -> list[str]:
    return [
        n.value
        for n in ast.walk(ast.parse(path.read_text()))
        if isinstance(n, ast.Constant) and isinstance(n.value, str)
    ]


def test_the_schema_version_is_written_in_one_place():
    holders = sorted(
        p.name for p in PACKAGE.glob("*.py") if any("servo-tune.report/" in s for s in _string_constants(p))
    )
    assert holders == ["report_json.py"]
    assert SCHEMA.startswith("servo-tune.report/")


def _tuner_imports(module: str) -> set[str]:
    """The tuner_host modules `module` imports anywhere in its source (function-level imports too)."""
    tree = ast.parse((PACKAGE / f"{module}.py").read_text())
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            if node.level == 1 and node.module:
                found.add(node.module.split(".")[0])
            elif node.level == 1:
                found.update(a.name for a in node.names)
            elif node.module and node.module.startswith("tuner_host."):
                found.add(node.module.split(".")[1])
        elif isinstance(node, ast.Import):
            found.update(a.name.split(".")[1] for a in node.names if a.name.startswith("tuner_host."))
    return found


def _reached(module: str) -> set[str]:
    seen: set[str] = set()
    todo = [module]
    while todo:
        for name in _tuner_imports(todo.pop()) - seen:
            seen.add(name)
            todo.append(name)
    return seen


def test_report_json_is_a_leaf_and_nothing_it_imports_imports_back():
    reached = _reached("report_json")
    assert "report_json" not in reached  # no cycle through it
    assert reached <= {"fit", "frf", "metrics", "pi_design"}, reached
