"""Tests of tuner_host.report: report.json, the PNGs, the self-contained report.html, the console table."""

from __future__ import annotations

import base64
import copy
import json
import math
import re
import struct

import numpy as np
import pytest
from rich.console import Console

from tuner_host.metrics import crossover_hz, peaking_oval
from tuner_host.report import PLOT_NAMES, console_table, write_html, write_plots, write_report
from tuner_host.report_json import complex_from_json, complex_to_json, to_json_safe

TS_V = 1.0 / 4000.0
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"

# Montech-belt-like two-mass plant (drive-model.md): f_AR ~ 74 Hz, f_R ~ 147 Hz
J_M, J_L, C_K, D_K, KT = 1.5e-4, 4.4e-4, 95.0, 0.08, 0.9


def _two_mass_factor(s: np.ndarray) -> np.ndarray:
    j_red = J_L * J_M / (J_L + J_M)
    return J_M / (J_L + J_M) * (J_L * s**2 + D_K * s + C_K) / (j_red * s**2 + D_K * s + C_K)


def _plant(f: np.ndarray) -> np.ndarray:
    """G: current setpoint -> velocity estimate, with 1.5 Ts_v of delay and the current loop's lag."""
    s = 2j * np.pi * f
    current_loop = 1.0 / (1.0 + s / (2 * np.pi * 1200.0))
    return KT / (J_M * s) * _two_mass_factor(s) * current_loop * np.exp(-1.5 * s * TS_V)


def _pi(f: np.ndarray, kp: float, tn: float) -> np.ndarray:
    s = 2j * np.pi * f
    return kp * (1.0 + 1.0 / (s * tn)) if tn > 0 else kp * np.ones_like(s)


def _lag1(f: np.ndarray, fz: float, fp: float) -> np.ndarray:
    s = 2j * np.pi * f
    wz, wp = 2 * np.pi * fz, 2 * np.pi * fp
    return (s + wz) / (s + wp) * wp / wz


def _lead2(f: np.ndarray, fz: float, fp: float, dz: float, dp: float, dc_db: float) -> np.ndarray:
    s = 2j * np.pi * f
    wz, wp = 2 * np.pi * fz, 2 * np.pi * fp
    shape = (s**2 + 2 * dz * wz * s + wz**2) / (s**2 + 2 * dp * wp * s + wp**2) * wp**2 / wz**2
    return 10 ** (dc_db / 20) * shape


def _metrics(f: np.ndarray, L: np.ndarray) -> dict:
    """bandwidth, peaking, margins and crossover of L on the grid f (drive-model.md definitions)."""
    T = L / (1 + L)
    t_db = 20 * np.log10(np.abs(T))
    below = np.nonzero(t_db < -3.0)[0]
    phase = np.degrees(np.unwrap(np.angle(L)))
    phase -= 360.0 * np.ceil(phase[0] / 360.0)
    fc = crossover_hz(f, L)
    pm = 180.0 + float(np.interp(np.log10(fc), np.log10(f), phase)) if fc else None
    k180 = np.nonzero((phase[:-1] > -180.0) & (phase[1:] <= -180.0))[0]
    gm = -20 * np.log10(np.abs(L[k180[0]])) if k180.size else math.inf
    return {
        "bandwidth_hz": float(f[below[0]]) if below.size else None,
        "peaking_db": float(t_db.max()),
        "gain_margin_db": float(gm),
        "phase_margin_deg": pm,
        "crossover_hz": fc,
    }


def make_report(*, verified: bool = True, step: bool = True, before: bool = True) -> dict:
    rng = np.random.default_rng(7)
    f = np.linspace(2000.0 / 512, 2000.0, 512)  # the measured bins up to Nyquist
    G = _plant(f)
    kp_meas = 0.05
    L_meas = _pi(f, kp_meas, 0.0) * G * (1 + 0.02 * rng.standard_normal(f.size))
    kp0, tn0 = 0.06, 0.02
    kp1, tn1 = 0.205, 0.03
    F = _lag1(f, 146.0, 74.0)
    before_L = _pi(f, kp0, tn0) * G
    pred_L = _pi(f, kp1, tn1) * F * G
    pred_T = pred_L / (1 + pred_L)
    ver_L = pred_L * (1 + 0.03 * rng.standard_normal(f.size)) * np.exp(-0.02j)
    ver_T = ver_L / (1 + ver_L)
    H = _two_mass_factor(2j * np.pi * f)
    H_fit = _lead2(f, 74.5, 147.0, 0.19, 0.38, 20 * np.log10(J_M / (J_L + J_M)))
    coherence = np.clip(1 - 0.02 * np.abs(rng.standard_normal(f.size)) - 0.5 * (np.abs(f - 74) < 6), 0, 1)

    t = np.arange(0, 0.06, TS_V)
    wn, zeta = 2 * np.pi * 60.0, 0.55
    wd = wn * math.sqrt(1 - zeta**2)
    r = np.where(t >= 0.005, 10.0, 0.0)
    tt = np.clip(t - 0.005, 0, None)
    v = r * (
        1 - np.exp(-zeta * wn * tt) * (np.cos(wd * tt) + zeta / math.sqrt(1 - zeta**2) * np.sin(wd * tt))
    )

    before_metrics = _metrics(f, before_L)
    before_metrics["gain_margin_db"] = math.inf  # as from a drive with no phase crossover
    verified_metrics = _metrics(f, ver_L)
    verified_metrics["gain_margin_db"] = math.nan  # e.g. not measurable
    verified_metrics["step"] = {"overshoot_pct": 12.7, "rise_time_s": 0.00431, "settling_time_s": 0.0187}

    report = {
        "schema": "servo-tune.report/2",
        "node_id": 3,
        "plant": "montech-belt",
        "target": {"peaking_db": 1.0},
        "before": {
            "params": {
                "velocity_loop.Kp": kp0,
                "velocity_loop.Tn": tn0,
                "filter1.type": "lowpass1",
                "filter1.fP": 800.0,
                "filter2.type": "off",
            },
            "metrics": before_metrics,
        },
        "after_params": {
            "velocity_loop.Kp": kp1,
            "velocity_loop.Tn": tn1,
            "filter1.type": "lag1",
            "filter1.fZ": 146.0,
            "filter1.fP": 74.0,
            "filter2.type": "off",
        },
        "measurement": {
            "kp": kp_meas,
            "excitation": {"kind": "prbs", "amplitude": 0.8, "prbs_bits": 11, "prbs_divider": 1},
            "samples": 16384,
            "lost_samples": 0,
            "duration_s": 4.096,
            "freq_hz": f.tolist(),
            "L": complex_to_json(L_meas),
            "coherence": coherence.tolist(),
        },
        "plant_frf": {"freq_hz": f.tolist(), "G": complex_to_json(L_meas / kp_meas)},
        "fit": {
            "lead": {"fZ": 74.5, "fP": 147.0, "DZ": 0.19, "DP": 0.38, "dc_gain_db": -11.9},
            "order": "lag1",
            "residual_db": 0.34,
        },
        "result": {"Kp": kp1, "Tn": tn1, "filters": [{"type": "lag1", "fZ": 146.0, "fP": 74.0}]},
        "predicted": _metrics(f, pred_L),
        "verified": verified_metrics,
        "outcome": "tuned",
        "timing": {"wall_s": 41.3, "drive_time_s": 12.5},
        "curves": {
            "freq_hz": f.tolist(),
            "before_L": complex_to_json(before_L) if before else None,
            "predicted_L": complex_to_json(pred_L),
            "predicted_T": complex_to_json(pred_T),
            "verified_L": complex_to_json(ver_L) if verified else None,
            "verified_T": complex_to_json(ver_T) if verified else None,
            "verified_freq_hz": None,
            "gain_increase": {"freq_hz": f.tolist(), "H": complex_to_json(H), "fit": complex_to_json(H_fit)},
            "step": {"t_s": t.tolist(), "v": v.tolist(), "r": r.tolist()} if step else None,
        },
        "messages": ["Kp backed off by 10 % after the verification showed 1.3 dB peaking"],
    }
    return report


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    report = make_report()
    out = tmp_path_factory.mktemp("report")
    return report, write_report(report, out)


def _png_size(data: bytes) -> tuple[int, int]:
    assert data[:8] == PNG_MAGIC
    assert data[12:16] == b"IHDR"
    return struct.unpack(">II", data[16:24])


# ---------------------------------------------------------------------------------------------- JSON
def test_complex_json_round_trip_is_exact():
    z = np.array([1.0 + 2.0j, -0.1 + 1e-300j, 3.14159265358979 - 2.718281828459045j, 0j])
    d = complex_to_json(z)
    assert set(d) == {"re", "im"}
    assert all(type(x) is float for x in d["re"] + d["im"])
    back = complex_from_json(json.loads(json.dumps(d)))
    assert back.dtype == complex
    np.testing.assert_array_equal(back, z)
    with pytest.raises(ValueError):
        complex_from_json({"re": [1.0, 2.0], "im": [1.0]})


def test_to_json_safe_converts_numpy_and_non_finite():
    obj = {
        "a": np.float64(1.5),
        "b": np.int32(7),
        "c": np.array([1.0, np.nan, np.inf]),
        "d": (np.bool_(True), -np.inf),
        "e": np.array([1 + 1j, np.nan + 0j]),
        5: None,
    }
    safe = to_json_safe(obj)
    text = json.dumps(safe, allow_nan=False)  # raises on any NaN/inf left
    assert json.loads(text) == {
        "a": 1.5,
        "b": 7,
        "c": [1.0, None, None],
        "d": [True, None],
        "e": {"re": [1.0, None], "im": [1.0, 0.0]},
        "5": None,
    }
    assert type(safe["b"]) is int and type(safe["d"][0]) is bool


def test_report_json_round_trip(written):
    report, paths = written
    text = paths["json"].read_text()
    assert "NaN" not in text and "Infinity" not in text
    loaded = json.loads(text)
    assert loaded["schema"] == "servo-tune.report/2"
    assert loaded["node_id"] == 3
    np.testing.assert_array_equal(
        complex_from_json(loaded["measurement"]["L"]), complex_from_json(report["measurement"]["L"])
    )
    np.testing.assert_array_equal(
        complex_from_json(loaded["curves"]["predicted_L"]), complex_from_json(report["curves"]["predicted_L"])
    )
    assert loaded["before"]["metrics"]["gain_margin_db"] is None  # was inf
    assert loaded["verified"]["gain_margin_db"] is None  # was NaN
    assert loaded["verified"]["phase_margin_deg"] == pytest.approx(report["verified"]["phase_margin_deg"])
    assert loaded["curves"]["verified_freq_hz"] is None
    # everything but the non-finite values survives unchanged
    expected = to_json_safe(report)
    assert loaded == expected


# ---------------------------------------------------------------------------------------------- PNGs
def test_every_plot_is_a_valid_png(written):
    _, paths = written
    for name in PLOT_NAMES:
        assert name in paths, name
        path = paths[name]
        assert path.name == f"{name}.png"
        data = path.read_bytes()
        assert len(data) > 10_000, (name, len(data))
        width, height = _png_size(data)
        assert (width, height) == (1200, 900), name  # 8 x 6 in at 150 dpi


def test_plots_close_their_figures(tmp_path):
    import matplotlib.pyplot as plt

    plt.close("all")
    write_plots(make_report(), tmp_path, strict=True)
    assert plt.get_fignums() == []


def test_crossover_helper():
    f = np.logspace(0, 3, 400)
    L = 1.0 / (1j * f / 50.0)  # integrator through 0 dB at 50 Hz
    assert crossover_hz(f, L) == pytest.approx(50.0, rel=1e-6)
    assert crossover_hz(f, 10 * L) == pytest.approx(500.0, rel=1e-6)
    assert math.isnan(crossover_hz(f, 0.001 * L))


# ---------------------------------------------------------------------------------------------- Nichols oval
@pytest.mark.parametrize("mp_db", [0.5, 1.0, 2.3, 6.0])
def test_peaking_oval_is_the_constant_peaking_contour(mp_db):
    L, phase_deg, gain_db = peaking_oval(mp_db)
    M = 10 ** (mp_db / 20)
    np.testing.assert_allclose(np.abs(L / (1 + L)), M, rtol=0, atol=1e-9)
    # the phase/dB mapping describes the same points
    L2 = 10 ** (gain_db / 20) * np.exp(1j * np.radians(phase_deg))
    np.testing.assert_allclose(np.abs(L2 / (1 + L2)), M, rtol=0, atol=1e-9)
    np.testing.assert_allclose(L2, L, atol=1e-9)
    assert np.all((phase_deg > -360) & (phase_deg <= 0))
    assert phase_deg.min() < -180 < phase_deg.max()  # it encloses the critical point's phase
    assert gain_db.min() < 0 < gain_db.max()  # ... and its gain
    assert L[0] == L[-1]
    # the oval is continuous on the Nichols chart (no wrap jumps)
    assert np.max(np.abs(np.diff(phase_deg))) < 5.0


def test_peaking_oval_rejects_no_peaking():
    for bad in (0.0, -1.0, math.nan):
        with pytest.raises(ValueError):
            peaking_oval(bad)


# ---------------------------------------------------------------------------------------------- HTML
def test_html_is_self_contained_with_one_data_uri_per_plot(written):
    report, paths = written
    text = paths["html"].read_text(encoding="utf-8")
    uris = re.findall(r'src="data:image/png;base64,([A-Za-z0-9+/=]+)"', text)
    plots = [n for n in PLOT_NAMES if n in paths]
    assert len(plots) == 6
    assert len(uris) == len(plots)
    assert text.count("data:image/png;base64,") == len(plots)
    embedded = {base64.b64decode(u) for u in uris}
    assert embedded == {paths[n].read_bytes() for n in plots}
    lowered = text.lower()
    assert 'src="http' not in lowered and "<link" not in lowered and "url(" not in lowered
    assert "<script" not in lowered
    assert "<style>" in text


def test_html_shows_metrics_gains_filters_fit_and_messages(written):
    report, paths = written
    text = paths["html"].read_text(encoding="utf-8")
    for column in ("predicted", "verified"):
        m = report[column]
        assert f"{m['bandwidth_hz']:.1f} Hz" in text
        assert f"{m['peaking_db']:.2f} dB" in text
        assert f"{m['phase_margin_deg']:.1f}°" in text
        assert f"{m['crossover_hz']:.1f} Hz" in text
    assert f"{report['predicted']['gain_margin_db']:.1f} dB" in text
    assert "∞" in text  # before gain margin inf
    assert "—" in text  # verified gain margin NaN
    assert "0.205 A/(rad/s)" in text and "30.00 ms" in text and "20.00 ms" in text
    assert "lag1" in text and "fZ = 146 Hz" in text and "fP = 74 Hz" in text
    assert "-11.90 dB" in text and "0.34 dB" in text  # fit DC gain and residual
    assert "12.7%" in text and "4.31 ms" in text and "18.70 ms" in text  # step metrics
    assert "Kp backed off by 10 %" in text
    assert "montech-belt" in text


def test_html_escapes_messages(tmp_path):
    report = make_report()
    report["messages"] = ["rolled back because <peaking> & margin"]
    write_html(report, {}, tmp_path / "r.html")
    text = (tmp_path / "r.html").read_text(encoding="utf-8")
    assert "&lt;peaking&gt; &amp; margin" in text and "<peaking>" not in text
    assert "data:image/png" not in text


# ---------------------------------------------------------------------------------------------- console
def test_console_table_rows_and_rendering():
    report = make_report()
    table = console_table(report)
    assert [c.header for c in table.columns] == ["Quantity", "Before", "Predicted", "Verified"]
    labels = list(table.columns[0].cells)
    assert len(labels) == table.row_count == 8
    for word in ("Bandwidth", "Peaking", "Gain margin", "Phase margin", "Crossover", "Filter", "Kp", "Tn"):
        assert sum(word in label for label in labels) == 1, word
    console = Console(record=True, width=140)
    console.print(table)
    out = console.export_text()
    for column in ("before", "predicted", "verified"):
        m = report[column] if column != "before" else report["before"]["metrics"]
        assert f"{m['bandwidth_hz']:.1f} Hz" in out
        assert f"{m['peaking_db']:.2f} dB" in out
        assert f"{m['crossover_hz']:.1f} Hz" in out
    assert "0.06 A/(rad/s)" in out and "0.205 A/(rad/s)" in out
    assert "20.00 ms" in out and "30.00 ms" in out
    assert "lowpass1 fP 800 Hz" in out and "lag1 fZ 146 Hz fP 74 Hz" in out
    assert "∞" in out and "—" in out


def test_console_table_marks_integral_off_and_missing_values():
    report = make_report()
    report["result"]["Tn"] = 0.0
    report["verified"] = None
    out_console = Console(record=True, width=140)
    out_console.print(console_table(report))
    out = out_console.export_text()
    assert "off" in out
    assert out.count("—") >= 5  # all verified metrics missing


# ---------------------------------------------------------------------------------------------- missing data
def test_a_report_without_the_papers_analysis_leaves_out_its_sections(tmp_path):
    # Only the paper strategy fits a lead: without it there is no "fit" section, the gain-increase plot
    # shows the measured H alone, and the strategy table has no row of the paper's design -- which
    # appears where the paper's procedure ran.
    robustness = {"worst_peaking_db": 1.8, "worst_variant": "c x0.8", "all_stable": True, "holds": True}
    report = make_report()
    del report["fit"]
    report["curves"]["gain_increase"]["fit"] = None
    report["strategy"] = {"strategy": "robust", "robustness": robustness}
    paths = write_report(copy.deepcopy(report), tmp_path / "robust")
    text = paths["html"].read_text(encoding="utf-8")
    assert "gain_increase" in paths and "Gain-increase fit" not in text and "Lead fZ" not in text
    assert "Paper&#39;s design" not in text and "robust" in text
    report["strategy"]["paper"] = {
        "filters": [{"type": "lag1", "fZ": 146.0, "fP": 74.0}],
        "Kp": 0.1,
        "Tn": 0.02,
        "predicted": {"bandwidth_hz": 61.5},
        "robustness": robustness,
    }
    text = write_report(copy.deepcopy(report), tmp_path / "paper")["html"].read_text(encoding="utf-8")
    assert "Paper&#39;s design" in text and "61.5 Hz" in text


def test_missing_optional_curves_give_a_report(tmp_path):
    report = make_report(verified=False, step=False, before=False)
    del report["curves"]["gain_increase"]
    report["fit"] = {"lead": None, "order": "none", "residual_db": None}
    report["verified"] = {k: None for k in report["predicted"]} | {"step": None}
    report["outcome"] = "rolled_back"
    paths = write_report(copy.deepcopy(report), tmp_path)
    assert {"open_loop_bode", "closed_loop_bode", "nichols", "coherence"} <= set(paths)
    assert "step_response" not in paths and "gain_increase" not in paths
    assert not (tmp_path / "step_response.png").exists()
    assert not (tmp_path / "gain_increase.png").exists()
    n_plots = sum(1 for n in PLOT_NAMES if n in paths)
    text = paths["html"].read_text(encoding="utf-8")
    assert text.count("data:image/png;base64,") == n_plots == 4
    assert "rolled_back" in text and "no lead fitted" in text
    for name in paths:
        assert paths[name].exists()
    loaded = json.loads(paths["json"].read_text())
    assert loaded["curves"]["verified_L"] is None and loaded["curves"]["step"] is None


def test_no_curves_at_all_still_writes_json_and_html(tmp_path):
    report = make_report()
    report["curves"] = None
    report["measurement"]["coherence"] = None
    paths = write_report(report, tmp_path)
    assert set(paths) == {"json", "html"}
    assert "data:image/png" not in paths["html"].read_text(encoding="utf-8")


def test_strict_plotting_reports_malformed_curves(tmp_path):
    report = make_report()
    report["curves"]["predicted_L"] = complex_to_json(np.ones(3))  # wrong length for the grid
    with pytest.raises(ValueError, match="predicted_L"):
        write_plots(report, tmp_path, strict=True)
    plots = write_plots(report, tmp_path)  # lenient: the other plots are still written
    assert "coherence" in plots and "open_loop_bode" not in plots
