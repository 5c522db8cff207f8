"""servo-tune export and params dump/load as DCF: every file is read back by the tool that owns its format
(csv, scipy.io.loadmat, python-control, canopen's DCF import) and compared with report.json computed
independently here; bad input is refused naming the thing and the allowed values, and nothing is
half-written."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import canopen
import numpy as np
import pytest
import scipy.io
from conftest import drive_on_bus

from tuner_host import export, report_json
from tuner_host.cli import main as servo_tune
from tuner_host.client import DEFAULT_EDS

# the measured FRFs of a velocity-only tuning and where report.json holds them: (section, freq, H)
VELOCITY_FRFS = {
    "open_loop": (("measurement",), "freq_hz", "L"),
    "plant": (("plant_frf",), "freq_hz", "G"),
    "verified_open_loop": (("curves",), "verified_freq_hz", "verified_L"),
    "verified_closed_loop": (("curves",), "verified_freq_hz", "verified_T"),
}


@pytest.fixture(scope="module")
def report_dir(montech_session) -> Path:
    return montech_session.folder


@pytest.fixture(scope="module")
def report(report_dir) -> dict:
    return json.loads((report_dir / "report.json").read_text())


def _frf(report: dict, name: str) -> tuple[np.ndarray, np.ndarray]:
    """(f_hz, H) of FRF `name` straight from report.json's lists."""
    where, f_key, h_key = VELOCITY_FRFS[name]
    section = report
    for key in where:
        section = section[key]
    H = np.array(section[h_key]["re"], dtype=float) + 1j * np.array(section[h_key]["im"], dtype=float)
    return np.array(section[f_key], dtype=float), H


def test_csv_holds_each_measured_frf_with_units_and_reads_back(report_dir, report, tmp_path):
    """Header with units; per FRF and bin: frequency, 20 log10 |H|, atan2 phase, coherence (the
    measurement's for the open loop and the plant, NaN for the verified loop: not stored), re/im."""
    out = tmp_path / "frf.csv"
    assert servo_tune(["export", str(report_dir), "--format", "csv", "--out", str(out)]) == 0
    with out.open(newline="") as file:
        reader = csv.DictReader(file)
        assert reader.fieldnames == [
            "frf", "unit", "frequency_Hz", "magnitude_dB", "phase_deg", "coherence", "real", "imag"
        ]  # fmt: skip
        rows = list(reader)
    by_name: dict[str, list[dict]] = {}
    for row in rows:
        by_name.setdefault(row["frf"], []).append(row)
    assert list(by_name) == list(VELOCITY_FRFS)  # no position stage in this session
    coherence = np.array(report["measurement"]["coherence"])
    for name, frf_rows in by_name.items():
        f_hz, H = _frf(report, name)
        assert len(frf_rows) == f_hz.size, name
        assert {row["unit"] for row in frf_rows} == {"(rad/s)/A" if name == "plant" else "1"}
        for k, row in enumerate(frf_rows):
            re, im = H[k].real, H[k].imag
            assert float(row["frequency_Hz"]) == f_hz[k]
            assert (float(row["real"]), float(row["imag"])) == (re, im)
            assert float(row["magnitude_dB"]) == pytest.approx(20 * math.log10(math.hypot(re, im)), abs=1e-9)
            assert float(row["phase_deg"]) == pytest.approx(math.degrees(math.atan2(im, re)), abs=1e-9)
            if name in ("open_loop", "plant"):
                assert float(row["coherence"]) == coherence[k]
            else:
                assert math.isnan(float(row["coherence"]))


def test_mat_has_one_struct_per_frf_read_back_by_loadmat(report_dir, report, tmp_path):
    out = tmp_path / "frf.mat"
    assert servo_tune(["export", str(report_dir / "report.json"), "--format", "mat", "--out", str(out)]) == 0
    mat = scipy.io.loadmat(out, simplify_cells=True)
    assert set(VELOCITY_FRFS) | {"report_info"} <= set(mat)
    for name in VELOCITY_FRFS:
        f_hz, H = _frf(report, name)
        np.testing.assert_array_equal(mat[name]["f_hz"], f_hz)
        np.testing.assert_array_equal(mat[name]["H"], H)
        assert np.iscomplexobj(mat[name]["H"])
    np.testing.assert_array_equal(mat["open_loop"]["coherence"], report["measurement"]["coherence"])
    np.testing.assert_array_equal(mat["plant"]["coherence"], report["measurement"]["coherence"])
    assert mat["plant"]["unit"] == "(rad/s)/A"
    assert mat["report_info"]["node_id"] == report["node_id"]
    assert mat["report_info"]["outcome"] == report["outcome"] == "tuned"


def test_frd_data_load_into_python_control_with_the_reports_margins(report_dir, report, tmp_path):
    """control.frd of the written npz is the report's FRF at omega = 2 pi f, and control's margins of
    the verified open loop are report.json's ``verified`` margins within one bin: both place a crossing
    between the same two bins, so they differ by at most the change across that bin (of the phase for
    the phase margin, of the gain for the gain margin, of f for the crossover)."""
    import control

    out = tmp_path / "frf.npz"
    assert servo_tune(["export", str(report_dir), "--format", "frd", "--out", str(out)]) == 0
    frds = export.load_frd(out)
    assert list(frds) == list(VELOCITY_FRFS)
    for name, frd in frds.items():
        f_hz, H = _frf(report, name)
        assert isinstance(frd, control.FrequencyResponseData)
        np.testing.assert_allclose(frd.omega, 2 * np.pi * f_hz, rtol=1e-15)
        np.testing.assert_array_equal(frd.frdata[0, 0], H)

    f_hz, L = _frf(report, "verified_open_loop")
    gm, pm, _, w180, wc, _ = control.stability_margins(frds["verified_open_loop"])
    gm_db, crossover_hz, f180_hz = 20 * math.log10(gm), wc / (2 * math.pi), w180 / (2 * math.pi)
    i = int(np.searchsorted(f_hz, crossover_hz)) - 1  # the bins around the gain crossover
    j = int(np.searchsorted(f_hz, f180_hz)) - 1  # ... and around the phase crossover
    phase_step_deg = abs(math.degrees(np.angle(L[i + 1] / L[i])))
    gain_step_db = abs(20 * math.log10(abs(L[j + 1]) / abs(L[j])))
    verified = report["verified"]
    assert f_hz[i] <= verified["crossover_hz"] <= f_hz[i + 1]
    assert crossover_hz == pytest.approx(verified["crossover_hz"], abs=f_hz[i + 1] - f_hz[i])
    assert pm == pytest.approx(verified["phase_margin_deg"], abs=phase_step_deg)
    assert gm_db == pytest.approx(verified["gain_margin_db"], abs=gain_step_db)
    # the same FRDs straight from the report (no file)
    direct = export.to_frd(report)["verified_open_loop"]
    np.testing.assert_array_equal(direct.frdata[0, 0], L)


def test_a_position_stage_adds_its_measured_loops(report):
    """position.curves (freq_hz, coherence, measured_L, measured_T) become position_open_loop and
    position_closed_loop with their own coherence, after the velocity FRFs."""
    f_hz = np.array([5.0, 10.0, 20.0])
    L = np.array([4 - 1j, 1 - 2j, 0.1 - 0.3j])
    curves = {
        "freq_hz": f_hz.tolist(),
        "coherence": [0.9, 0.8, 0.7],
        "measured_L": {"re": L.real.tolist(), "im": L.imag.tolist()},
        "measured_T": {"re": (L / (1 + L)).real.tolist(), "im": (L / (1 + L)).imag.tolist()},
    }
    frfs = {frf.name: frf for frf in export.measured_frfs({**report, "position": {"curves": curves}})}
    assert list(frfs) == [*VELOCITY_FRFS, "position_open_loop", "position_closed_loop"]
    np.testing.assert_array_equal(frfs["position_open_loop"].H, L)
    np.testing.assert_allclose(frfs["position_closed_loop"].H, L / (1 + L), rtol=1e-15)
    for name in ("position_open_loop", "position_closed_loop"):
        np.testing.assert_array_equal(frfs[name].freq_hz, f_hz)
        np.testing.assert_array_equal(frfs[name].coherence, [0.9, 0.8, 0.7])


def _choice_code(variable, name: str) -> int:
    """A choice's code as the EDS describes it (``0=off, 1=lag1, ...``)."""
    listed = variable.description.split(": ")[-1]
    codes = {text: int(code) for code, text in (item.split("=") for item in listed.split(", "))}
    return codes[name]


def test_dcf_of_the_tuned_parameters_imports_into_canopen(report_dir, report, tmp_path):
    """canopen.import_od reads the DCF: node id, and every tuned parameter's ParameterValue equal to
    report.json's after_params (floats exact, choices by the EDS's code); read_dcf gives them back."""
    out = tmp_path / "tuned.dcf"
    assert servo_tune(["export", str(report_dir), "--format", "dcf", "--out", str(out)]) == 0
    od = canopen.import_od(str(out))
    assert od.node_id == report["node_id"]
    tuned = report["after_params"]
    assert tuned["velocity_loop.Kp"] == pytest.approx(report["result"]["Kp"], rel=1e-6)  # REAL32 on the bus
    for name, value in tuned.items():
        group, _, field = name.partition(".")
        variable = od[group][field]
        if isinstance(value, str):
            assert variable.value == _choice_code(variable, value), name
        else:
            assert variable.value == value, name
    assert export.read_dcf(out).parameters == tuned
    # the EDS's other content is kept: an object without a tuned value has no ParameterValue
    assert (
        od[0x1000].value is None and od[0x1000].default == canopen.import_od(str(DEFAULT_EDS))[0x1000].default
    )


def test_params_dump_and_load_read_and_write_dcf(tmp_path, capsys):
    """params dump --file X.dcf writes the drive's writable parameters (canopen reads them back equal to
    the firmware's, to REAL32 precision); load --file of an edited DCF sets the drive; JSON stays."""
    with drive_on_bus(tmp_path) as (channel, drive):
        bus = ["--interface", "virtual", "--channel", channel]
        dumped = tmp_path / "drive.dcf"
        assert servo_tune(["params", "dump", "--file", str(dumped), *bus]) == 0
        firmware = drive.firmware.params.as_dict(writable_only=True)
        od = canopen.import_od(str(dumped))
        assert od.node_id == 1 and od.bitrate == 1_000_000
        content = export.read_dcf(dumped)
        assert set(content.parameters) == set(firmware)
        for name, value in firmware.items():
            assert content.parameters[name] == (
                value if isinstance(value, str) else pytest.approx(value, rel=1e-7)
            )

        edited = {**content.parameters, "velocity_loop.Kp": 0.125, "filter1.type": "lag1"}
        export.write_dcf(edited, tmp_path / "edited.dcf", node_id=1)
        assert servo_tune(["params", "load", "--file", str(tmp_path / "edited.dcf"), *bus]) == 0
        now = drive.firmware.params.as_dict(writable_only=True)
        assert now["velocity_loop.Kp"] == pytest.approx(0.125) and now["filter1.type"] == "lag1"

        as_json = tmp_path / "drive.json"
        assert servo_tune(["params", "dump", "--file", str(as_json), *bus]) == 0
        assert json.loads(as_json.read_text())["parameters"]["velocity_loop.Kp"] == pytest.approx(0.125)
    assert "loaded" in capsys.readouterr().out


# --------------------------------------------------------------------------------------------- bad input
def _without_frfs(report: dict, folder: Path) -> Path:
    stripped = {
        k: v for k, v in report.items() if k not in ("measurement", "plant_frf", "curves", "position")
    }
    folder.mkdir()
    (folder / "report.json").write_text(json.dumps(stripped))
    return folder


@pytest.mark.parametrize("fmt", ["csv", "mat", "frd"])
def test_a_report_without_frfs_is_refused_naming_what_is_missing(fmt, report, tmp_path, capsys):
    out = tmp_path / f"out.{fmt}"
    code = servo_tune(
        ["export", str(_without_frfs(report, tmp_path / "r")), "--format", fmt, "--out", str(out)]
    )
    assert code == 2
    err = capsys.readouterr().err
    assert "holds no measured FRF" in err and "measurement.L" in err and "curves.verified_L" in err
    assert not out.exists() and list(tmp_path.iterdir()) == [tmp_path / "r"]


def test_missing_report_unknown_format_and_untuned_dcf_are_refused(report, report_dir, tmp_path, capsys):
    out = tmp_path / "out.csv"
    assert servo_tune(["export", str(tmp_path / "nothing"), "--format", "csv", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert f"no report at {tmp_path / 'nothing'}" in err and "report folder or its report.json" in err

    with pytest.raises(SystemExit) as exit_:
        servo_tune(["export", str(report_dir), "--format", "xlsx", "--out", str(out)])
    assert exit_.value.code == 2
    assert "invalid choice: 'xlsx' (choose from 'csv', 'mat', 'frd', 'dcf')" in capsys.readouterr().err
    with pytest.raises(
        export.ExportError, match=r"unknown export format 'xlsx' \(allowed: csv, mat, frd, dcf\)"
    ):
        export.export_report(report_dir, "xlsx", out)

    folder = tmp_path / "dry"
    folder.mkdir()
    (folder / "report.json").write_text(json.dumps({**report, "outcome": "dry_run"}))
    dcf = tmp_path / "out.dcf"
    assert servo_tune(["export", str(folder), "--format", "dcf", "--out", str(dcf)]) == 2
    err = capsys.readouterr().err
    assert "no tuned parameters (outcome 'dry_run')" in err and "outcome 'tuned'" in err
    assert servo_tune(["export", str(report_dir), "--format", "dcf", "--out", str(tmp_path / "x.txt")]) == 2
    assert "must end in .dcf (got x.txt)" in capsys.readouterr().err
    assert not out.exists() and not dcf.exists() and not (tmp_path / "x.txt").exists()


def test_dcf_writer_refuses_unknown_read_only_and_ill_typed_parameters(report, tmp_path):
    tuned = report["after_params"]
    out = tmp_path / "p.dcf"
    for bad, message in [
        ({"velocity_loop.nope": 1.0}, "the EDS has no parameter 'velocity_loop.nope'"),
        ({"motor.J": 1e-4}, "parameter 'motor.J' is read-only"),
        ({"filter1.type": "bandpass"}, "'bandpass' is none of off, lag1, lag2, notch"),
        ({"velocity_loop.Kp": "fast"}, "parameter 'velocity_loop.Kp' must be a number"),
        ({"velocity_loop.Kp": math.nan}, "parameter 'velocity_loop.Kp' must be finite"),
    ]:
        with pytest.raises(export.ExportError, match=message):
            export.write_dcf({**tuned, **bad}, out, node_id=1)
        assert not out.exists()
    with pytest.raises(export.ExportError, match=r"node id must be 1..127 \(got 0\)"):
        export.write_dcf(tuned, out, node_id=0)


def test_a_failed_write_leaves_the_old_file_and_no_temporary(report_dir, tmp_path, monkeypatch):
    """The .mat is written to a temporary file and renamed: a failing rename keeps the old file whole,
    removes the temporary and names the file meant."""
    out = tmp_path / "frf.mat"
    out.write_bytes(b"old")

    def failing_replace(source, target):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(report_json.os, "replace", failing_replace)  # the one atomic writer
    with pytest.raises(OSError, match=str(out)):
        export.export_report(report_dir, "mat", out)
    assert out.read_bytes() == b"old"
    assert list(tmp_path.iterdir()) == [out]
