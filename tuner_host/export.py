"""Exports of a tuning report for other tools: CSV, MATLAB .mat, python-control FRD data, CiA 306 DCF.

``servo-tune export REPORT --format csv|mat|frd|dcf --out FILE`` goes through :func:`export_report`;
``servo-tune params dump|load --file X.dcf`` through :func:`write_dcf` and :func:`read_dcf` (the one DCF
writer and reader).

What a report holds that is exported (``report_json``):

* the measured FRFs (:func:`measured_frfs`): the open loop as measured (``measurement.L``, P-only at
  ``measurement.kp``), the plant derived from it (``plant_frf.G`` = L / kp, (rad/s)/A), the verified
  open and closed loop with the tuned parameters (``curves.verified_L`` / ``verified_T``) and, after a
  position stage, the position loop (``position.curves.measured_L`` / ``measured_T``). The designed and
  predicted curves are not measurements and are not exported. Coherence is stored for the measured open
  loop (the plant shares it) and the position loop only; the verified loop's is NaN. The report holds no
  per-bin confidence intervals (``report_json.SCHEMA`` /2), so no band columns are written.
* the tuned parameters (:func:`tuned_parameters`): ``after_params``, the drive's writable parameters
  read back after a committed tuning.

Why ``--format frd`` writes an ``.npz`` and not a pickle of ``control.FrequencyResponseData``: a pickle
loads only with a python-control whose class layout matches the writer's and runs code on load; the
npz holds plain arrays (angular frequency in rad/s, complex response, coherence) that numpy reads
anywhere and that ``control.frd(response, omega)`` turns into the FRD (:func:`load_frd`). Writing it
needs no python-control; :func:`to_frd` and :func:`load_frd` do (the optional extra ``control``).

Every file is written to a temporary file beside it and renamed: a failure leaves the old file or none.

Units: frequencies in Hz (``omega`` in rad/s), magnitude in dB of the FRF's unit, phase in degrees in
(-180, 180], parameters in the units of the drive's object dictionary (SI).
"""

from __future__ import annotations

import configparser
import csv
import io
import json
import math
from collections.abc import Mapping
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import TYPE_CHECKING, Any

import canopen
import numpy as np
from canopen.objectdictionary import ODRecord, ODVariable
from canopen.objectdictionary import datatypes as dt

from drive_emulator.contract.bus import PARAMETER_INDICES

from .client import DEFAULT_EDS, parameter_choices
from .report_json import SCHEMA, Report, complex_from_json, write_bytes_atomic, write_text_atomic

if TYPE_CHECKING:
    import control

__all__ = [
    "FORMATS",
    "FRF_NAMES",
    "DcfContent",
    "ExportError",
    "MeasuredFrf",
    "dcf_text",
    "export_report",
    "frd_arrays",
    "frf_csv_text",
    "load_frd",
    "load_report",
    "mat_variables",
    "measured_frfs",
    "read_dcf",
    "to_frd",
    "tuned_parameters",
    "write_csv",
    "write_dcf",
    "write_frd",
    "write_mat",
]

FORMATS = ("csv", "mat", "frd", "dcf")
"""The formats of ``servo-tune export --format``."""

CSV_COLUMNS = (
    "frf",
    "unit",
    "frequency_Hz",
    "magnitude_dB",
    "phase_deg",
    "coherence",
    "real",
    "imag",
)
"""The CSV header: one row per FRF bin; magnitude in dB of ``unit``, phase in (-180, 180] deg."""


class ExportError(ValueError):
    """A report or parameter set that cannot be exported as asked; the message names what and why."""


@dataclass(frozen=True)
class MeasuredFrf:
    """One measured frequency response of a report.

    Attributes
    ----------
    name : str
        Identifier (a MATLAB variable name too): ``open_loop``, ``plant``, ``verified_open_loop``, ...
    description : str
        What it is and where in report.json it comes from.
    unit : str
        The unit of `H` (``1`` for a loop, ``(rad/s)/A`` for the plant).
    freq_hz : numpy.ndarray
        Frequencies, Hz, ascending.
    H : numpy.ndarray
        The complex response at `freq_hz`.
    coherence : numpy.ndarray
        Coherence per bin, 0..1; NaN where the report stores none.
    """

    name: str
    description: str
    unit: str
    freq_hz: np.ndarray
    H: np.ndarray
    coherence: np.ndarray


# ------------------------------------------------------------------------------------ the report
def load_report(source: str | Path) -> tuple[Report, Path]:
    """report.json of `source` (a report folder or its report.json) and the file's path.

    Raises
    ------
    ExportError
        If there is no such folder or file, or it is not a servo-tune report.
    """
    path = Path(source)
    if path.is_dir():
        path = path / "report.json"
    if not path.is_file():
        raise ExportError(f"no report at {source}: expected a report folder or its report.json")
    try:
        report = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise ExportError(f"{path} is not a readable report.json: {error}") from None
    family = SCHEMA.rsplit("/", 1)[0] + "/"  # servo-tune.report/<any version>
    if not isinstance(report, dict) or not str(report.get("schema", "")).startswith(family):
        raise ExportError(f"{path} is not a servo-tune report (no 'schema': '{family}...')")
    return report, path


# (name, description, unit, where: (section path to the dict that holds them), freq key, H key,
#  coherence key or None); in this order in every export
_FRF_SOURCES = (
    ("open_loop", "open loop L as measured (P only, measurement.kp)", "1", ("measurement",), "freq_hz", "L",
     "coherence"),
    ("plant", "plant G = L / kp, (rad/s)/A (plant_frf.G)", "(rad/s)/A", ("plant_frf",), "freq_hz", "G", None),
    ("verified_open_loop", "open loop L with the tuned parameters (curves.verified_L)", "1", ("curves",),
     "verified_freq_hz", "verified_L", None),
    ("verified_closed_loop", "closed loop T with the tuned parameters (curves.verified_T)", "1",
     ("curves",), "verified_freq_hz", "verified_T", None),
    ("position_open_loop", "position open loop (position.curves.measured_L)", "1", ("position", "curves"),
     "freq_hz", "measured_L", "coherence"),
    ("position_closed_loop", "position closed loop (position.curves.measured_T)", "1",
     ("position", "curves"), "freq_hz", "measured_T", "coherence"),
)  # fmt: skip
FRF_NAMES = tuple(source[0] for source in _FRF_SOURCES)


def _section(report: Mapping[str, Any], path: tuple[str, ...]) -> Mapping[str, Any] | None:
    node: Any = report
    for key in path:
        node = node.get(key) if isinstance(node, Mapping) else None
    return node if isinstance(node, Mapping) else None


def measured_frfs(report: Report) -> list[MeasuredFrf]:
    """The measured FRFs that `report` holds, in the order of ``FRF_NAMES``.

    The plant shares the measured open loop's coherence (G is L / kp, the same bins).

    Raises
    ------
    ExportError
        If it holds none, or one whose arrays do not match its frequencies.
    """
    frfs: list[MeasuredFrf] = []
    for name, description, unit, where, f_key, h_key, c_key in _FRF_SOURCES:
        section = _section(report, where)
        if section is None or section.get(h_key) is None or section.get(f_key) is None:
            continue
        f_hz = np.array([np.nan if v is None else v for v in section[f_key]], dtype=float)
        H = complex_from_json(section[h_key])
        if name == "plant":
            measurement = report.get("measurement") or {}
            coherence_list = measurement.get("coherence")
        else:
            coherence_list = section.get(c_key) if c_key else None
        if coherence_list is None:
            coherence = np.full(f_hz.shape, np.nan)
        else:
            coherence = np.array([np.nan if v is None else v for v in coherence_list], dtype=float)
        if not (H.shape == f_hz.shape == coherence.shape) or f_hz.size == 0:
            raise ExportError(
                f"FRF '{name}' ({description}): {f_hz.size} frequencies, {H.size} values and "
                f"{coherence.size} coherences (they must be the same, and not none)"
            )
        if not (np.all(np.isfinite(f_hz)) and f_hz[0] > 0 and np.all(np.diff(f_hz) > 0)):
            raise ExportError(f"FRF '{name}': the frequencies must be finite, > 0 Hz and ascending")
        frfs.append(MeasuredFrf(name, description, unit, f_hz, H, coherence))
    if not frfs:
        keys = ", ".join(".".join((*where, h_key)) for _, _, _, where, _, h_key, _ in _FRF_SOURCES)
        raise ExportError(f"the report holds no measured FRF (looked for {keys})")
    return frfs


def tuned_parameters(report: Report) -> dict[str, float | int | str]:
    """The tuned parameters of `report`: ``after_params``, the drive's writable parameters read back after
    the tuning was committed (choices by name, SI units).

    Raises
    ------
    ExportError
        If the report is not of a committed tuning (outcome other than ``tuned``, or no after_params).
    """
    outcome = report.get("outcome")
    parameters = report.get("after_params")
    if outcome != "tuned" or not isinstance(parameters, Mapping) or not parameters:
        raise ExportError(
            f"the report holds no tuned parameters (outcome {outcome!r}): a DCF is written from the "
            "after_params of a report with outcome 'tuned'"
        )
    return dict(parameters)


# -------------------------------------------------------------------------------------------- CSV
def frf_csv_text(frfs: list[MeasuredFrf]) -> str:
    """The FRFs as CSV (header ``CSV_COLUMNS``): one row per bin, magnitude 20 log10 |H| in dB of the
    FRF's unit, phase angle(H) in degrees in (-180, 180], coherence (NaN where none is stored), H's real
    and imaginary parts (exact: ``repr`` of the float)."""
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(CSV_COLUMNS)
    for frf in frfs:
        with np.errstate(divide="ignore", invalid="ignore"):  # |H| = 0 -> -inf dB, NaN stays NaN
            magnitude_db = 20.0 * np.log10(np.abs(frf.H))
        phase_deg = np.degrees(np.angle(frf.H))
        for k in range(frf.freq_hz.size):
            writer.writerow(
                (
                    frf.name,
                    frf.unit,
                    *(
                        _csv_number(x)
                        for x in (
                            frf.freq_hz[k],
                            magnitude_db[k],
                            phase_deg[k],
                            frf.coherence[k],
                            frf.H[k].real,
                            frf.H[k].imag,
                        )
                    ),
                )
            )
    return buffer.getvalue()


def _csv_number(x: float) -> str:
    value = float(x)
    if math.isnan(value):
        return "NaN"  # pandas, numpy and MATLAB's readtable read NaN
    return repr(value) if math.isfinite(value) else ("Inf" if value > 0 else "-Inf")


def write_csv(report: Report, path: str | Path) -> Path:
    """Write the measured FRFs of `report` to `path` as CSV (:func:`frf_csv_text`); returns `path`."""
    write_text_atomic(Path(path), frf_csv_text(measured_frfs(report)))
    return Path(path)


# ----------------------------------------------------------------------------------------- MATLAB
def _report_info(report: Report) -> dict[str, Any]:
    return {
        "schema": str(report.get("schema")),
        "node_id": int(report.get("node_id") or 0),
        "plant": str(report.get("plant") or ""),
        "outcome": str(report.get("outcome") or ""),
    }


def mat_variables(report: Report) -> dict[str, Any]:
    """The MATLAB variables of `report`: one struct per measured FRF (``f_hz`` Hz, ``H`` complex,
    ``coherence``, ``unit``, ``description``; column vectors) and ``report_info`` (schema, node_id,
    plant, outcome)."""
    variables: dict[str, Any] = {
        frf.name: {
            "f_hz": frf.freq_hz,
            "H": frf.H,
            "coherence": frf.coherence,
            "unit": frf.unit,
            "description": frf.description,
        }
        for frf in measured_frfs(report)
    }
    variables["report_info"] = _report_info(report)
    return variables


def write_mat(report: Report, path: str | Path) -> Path:
    """Write :func:`mat_variables` of `report` to `path` (MATLAB 5 .mat, ``scipy.io.savemat``)."""
    from scipy.io import savemat

    buffer = io.BytesIO()
    savemat(buffer, mat_variables(report), oned_as="column")
    write_bytes_atomic(path, buffer.getvalue())
    return Path(path)


# ------------------------------------------------------------------------------- python-control
def frd_arrays(report: Report) -> dict[str, np.ndarray]:
    """The FRD data of `report`'s measured FRFs as npz arrays: ``names`` and, per name,
    ``<name>_omega_rad_s`` (2 pi f), ``<name>_response`` (complex), ``<name>_coherence`` and
    ``<name>_unit``; ``control.frd(d[name + "_response"], d[name + "_omega_rad_s"])`` is the FRD."""
    frfs = measured_frfs(report)
    arrays: dict[str, np.ndarray] = {"names": np.array([frf.name for frf in frfs])}
    for frf in frfs:
        arrays[f"{frf.name}_omega_rad_s"] = 2.0 * np.pi * frf.freq_hz
        arrays[f"{frf.name}_response"] = frf.H
        arrays[f"{frf.name}_coherence"] = frf.coherence
        arrays[f"{frf.name}_unit"] = np.array(frf.unit)
    return arrays


def write_frd(report: Report, path: str | Path) -> Path:
    """Write :func:`frd_arrays` of `report` to `path` (numpy .npz, no pickled objects)."""
    buffer = io.BytesIO()
    np.savez(buffer, **frd_arrays(report))
    write_bytes_atomic(path, buffer.getvalue())
    return Path(path)


def _control():
    try:
        import control
    except ImportError:
        raise ImportError(
            "python-control is not installed: pip install 'servo-commissioning[control]'"
        ) from None
    return control


def to_frd(report: Report) -> dict[str, control.FrequencyResponseData]:
    """The measured FRFs of `report` as python-control FRDs (frequencies in rad/s), by name."""
    control = _control()
    return {
        frf.name: control.frd(frf.H, 2.0 * np.pi * frf.freq_hz, name=frf.name)
        for frf in measured_frfs(report)
    }


def load_frd(path: str | Path) -> dict[str, control.FrequencyResponseData]:
    """The FRDs of a file written by :func:`write_frd`, by name."""
    control = _control()
    with np.load(path, allow_pickle=False) as data:
        return {
            str(name): control.frd(data[f"{name}_response"], data[f"{name}_omega_rad_s"], name=str(name))
            for name in data["names"]
        }


# ---------------------------------------------------------------------------------------- CiA 306 DCF
@dataclass(frozen=True)
class DcfContent:
    """What :func:`read_dcf` reads of a DCF.

    Attributes
    ----------
    node_id : int or None
        ``[DeviceComissioning] NodeID``.
    bitrate_bit_s : int or None
        ``[DeviceComissioning] Baudrate`` (kbit/s in the file), bit/s.
    parameters : dict
        The writable parameters of the parameter table (``group.field``, objects 0x2000..0x20FF) that
        have a ``ParameterValue``; choices by name.
    """

    node_id: int | None
    bitrate_bit_s: int | None
    parameters: dict[str, float | int | str]


def _parameter_variable(od: canopen.ObjectDictionary, name: str) -> ODVariable:
    group, _, field = name.partition(".")
    try:
        record = od[group]
        variable = record[field] if isinstance(record, ODRecord) else None
    except KeyError:
        variable = None
    if variable is None or record.index not in PARAMETER_INDICES:
        raise ExportError(f"the EDS has no parameter '{name}' (a group.field of objects 0x2000..0x20FF)")
    if not variable.writable:
        raise ExportError(f"parameter '{name}' is read-only: a DCF holds the writable parameters")
    return variable


def _parameter_value_text(variable: ODVariable, name: str, value: object) -> str:
    """`value` as the ``ParameterValue`` of `variable`: a choice's code, an integer in decimal, a float
    as its shortest exact decimal."""
    choices = parameter_choices(variable)
    if choices:
        codes = {text: code for code, text in choices.items()}
        if value not in codes:
            raise ExportError(f"parameter '{name}' = {value!r} is none of {', '.join(codes)}")
        return str(codes[value])
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ExportError(f"parameter '{name}' must be a number (got {value!r})")
    if variable.data_type in dt.FLOAT_TYPES:
        if not math.isfinite(value):
            raise ExportError(f"parameter '{name}' must be finite (got {value!r})")
        return repr(float(value))
    if not float(value).is_integer():
        raise ExportError(f"parameter '{name}' must be an integer (got {value!r})")
    return str(int(value))  # decimal: canopen writes a negative one as "0x-5", which it cannot read


def dcf_text(
    parameters: Mapping[str, float | int | str],
    node_id: int,
    file_name: str,
    bitrate_bit_s: float | None = None,
    eds: str | Path = DEFAULT_EDS,
) -> str:
    """The DCF (CiA 306) of a drive with `parameters`: the EDS with each parameter's ``ParameterValue``,
    ``[DeviceComissioning]`` (NodeID, NodeName, Baudrate in kbit/s where known, NetNumber,
    CANopenManager) and FileInfo naming the DCF (`file_name`) and the EDS it came from (LastEDS).

    Raises
    ------
    ExportError
        For a node id outside 1..127, a name the EDS has not, a read-only parameter or a value that does
        not fit its object.
    """
    if not 1 <= node_id <= 127:
        raise ExportError(f"node id must be 1..127 (got {node_id})")
    od = canopen.import_od(str(eds))
    text = Path(eds).read_text(encoding="utf-8")
    dcf = configparser.RawConfigParser(inline_comment_prefixes=(";",))  # as canopen reads an EDS
    dcf.optionxform = str  # type: ignore[assignment,method-assign]  # keys keep their case
    dcf.read_string(text)
    for name, value in parameters.items():
        variable = _parameter_variable(od, name)
        section = f"{variable.index:04X}sub{variable.subindex:X}"  # canopen's section names
        if not dcf.has_section(section):
            raise ExportError(f"the EDS {eds} has no section [{section}] for parameter '{name}'")
        dcf.set(section, "ParameterValue", _parameter_value_text(variable, name, value))
    now = datetime.now()
    dcf.set("FileInfo", "FileName", file_name)
    dcf.set("FileInfo", "LastEDS", Path(eds).name)
    dcf.set("FileInfo", "ModificationDate", now.strftime("%m-%d-%Y"))  # CiA 306: mm-dd-yyyy, hh:mmAM
    dcf.set("FileInfo", "ModificationTime", now.strftime("%I:%M%p"))
    dcf.set("FileInfo", "ModifiedBy", "servo-tune")
    commissioning = {
        "NodeID": str(node_id),
        "NodeName": f"{dcf.get('DeviceInfo', 'ProductName', fallback='drive')} node {node_id}",
        "NetNumber": "0",
        "CANopenManager": "0",
    }
    if bitrate_bit_s:
        commissioning["Baudrate"] = str(round(bitrate_bit_s / 1000))
    dcf.remove_section("DeviceComissioning")  # an EDS has none; a DCF read as EDS gets a fresh one
    dcf.add_section("DeviceComissioning")  # CiA 306's spelling
    for key, value in commissioning.items():
        dcf.set("DeviceComissioning", key, value)
    buffer = io.StringIO()
    dcf.write(buffer, space_around_delimiters=False)
    return buffer.getvalue()


def write_dcf(
    parameters: Mapping[str, float | int | str],
    path: str | Path,
    node_id: int,
    bitrate_bit_s: float | None = None,
    eds: str | Path = DEFAULT_EDS,
) -> Path:
    """Write :func:`dcf_text` to `path` (which must end in .dcf: canopen imports by the suffix)."""
    path = Path(path)
    if path.suffix.lower() != ".dcf":
        raise ExportError(f"a DCF file name must end in .dcf (got {path.name})")
    write_text_atomic(path, dcf_text(parameters, node_id, path.name, bitrate_bit_s, eds))
    return path


def read_dcf(path: str | Path) -> DcfContent:
    """The node id, bit rate and parameter values of a DCF, read with ``canopen.import_od``.

    Raises
    ------
    ExportError
        If the file is missing, not named .dcf, or not a DCF canopen can read.
    """
    path = Path(path)
    if path.suffix.lower() != ".dcf":
        raise ExportError(f"a DCF file name must end in .dcf (got {path.name})")
    if not path.is_file():
        raise ExportError(f"no DCF at {path}")
    try:
        od = canopen.import_od(str(path))
    except (configparser.Error, ValueError, KeyError) as error:
        raise ExportError(f"{path} is not a DCF canopen can read: {error}") from None
    parameters: dict[str, float | int | str] = {}
    for index in od:
        record = od[index]
        if index not in PARAMETER_INDICES or not isinstance(record, ODRecord):
            continue
        for variable in record.values():
            if not variable.subindex or not variable.writable or variable.value is None:
                continue
            choices = parameter_choices(variable)
            name = f"{record.name}.{variable.name}"
            if choices:
                if variable.value not in choices:
                    raise ExportError(f"{path}: '{name}' = {variable.value} is no choice code ({choices})")
                parameters[name] = choices[variable.value]
            else:
                parameters[name] = variable.value
    return DcfContent(od.node_id, od.bitrate, parameters)


# --------------------------------------------------------------------------------------- export
def export_report(source: str | Path, format: str, out: str | Path) -> Path:
    """Export the report at `source` (folder or report.json) as `format` (one of ``FORMATS``) to `out`.

    Raises
    ------
    ExportError
        For an unknown format, a missing or foreign report, a report without the data the format needs.
    """
    if format not in FORMATS:
        raise ExportError(f"unknown export format {format!r} (allowed: {', '.join(FORMATS)})")
    report, _ = load_report(source)
    if format == "csv":
        return write_csv(report, out)
    if format == "mat":
        return write_mat(report, out)
    if format == "frd":
        return write_frd(report, out)
    return write_dcf(tuned_parameters(report), out, int(report["node_id"]))
