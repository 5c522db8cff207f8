"""Offline re-analysis of a captured commissioning session (``servo-tune replay``, ``servo-tune listen``).

A session log holds everything the live session computed from: the SDO transactions (values read from
and written to the drive) and the stream frames of every measurement. ``reconstruct_sessions`` finds,
for each node, each session (between the commissioning-session open and its commit or abort), and
replays it through the same functions the live session uses (``procedure``): a log recorded from a
live ``servo-tune tune`` gives bit for bit the same FRF arrays and result.

The SDO decoding here is passive (it reads both directions of a transfer); the canopen library only
implements the active client and server ends.
"""

from __future__ import annotations

import struct
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import canopen
import numpy as np
from canopen.objectdictionary import ODRecord, ODVariable

from drive_emulator.excitation import ExcitationSpec
from drive_emulator.object_dictionary import velocity_from_bus
from drive_emulator.stream import COB_VELOCITY_STREAM
from drive_emulator.timing import TS_V

from .client import DEFAULT_EDS, PARAMETER_INDICES, _choices
from .fit import MotorData
from .procedure import (
    STEP_SETTLE_S,
    Capture,
    back_off,
    build_report_skeleton,
    capture_from_frames,
    estimate,
    judge_verification,
    plan_tuning,
    set_report_result,
    step_from_frames,
)
from .stability import integrators

SDO_REQUEST, SDO_RESPONSE = 0x600, 0x580
SESSION_OPEN, SESSION_COMMIT, SESSION_ABORT = 1, 2, 3
MANUFACTURER_INDICES = range(0x2000, 0x6000)


class ReplayError(ValueError):
    """The log holds no measurement that can be replayed, or not a complete one."""


@dataclass(frozen=True)
class Frames:
    """The frames of a log as arrays (what ``logfile.CanLog`` provides)."""

    arbitration_id: np.ndarray
    data: np.ndarray  # (n, 8) uint8, zero padded
    dlc: np.ndarray
    timestamp: np.ndarray
    valid: np.ndarray  # bool: a classical data frame (not RTR, error or FD)

    @classmethod
    def from_log(cls, log) -> Frames:
        data = np.asarray(log.data, dtype=np.uint8)[:, :8]
        valid = ~(np.asarray(log.is_remote) | np.asarray(log.is_error) | np.asarray(log.is_fd))
        valid &= ~np.asarray(log.is_extended)
        return cls(
            np.asarray(log.arbitration_id), data, np.asarray(log.dlc), np.asarray(log.timestamp), valid
        )

    @classmethod
    def from_messages(cls, messages: Iterable) -> Frames:
        rows = list(messages)
        data = np.zeros((len(rows), 8), dtype=np.uint8)
        for i, m in enumerate(rows):
            payload = bytes(m.data)[:8]
            data[i, : len(payload)] = np.frombuffer(payload, dtype=np.uint8)
        return cls(
            np.array([m.arbitration_id for m in rows], dtype=np.int64),
            data,
            np.array([len(m.data) for m in rows], dtype=np.int64),
            np.array([m.timestamp for m in rows], dtype=float),
            np.array(
                [not (m.is_remote_frame or m.is_error_frame or m.is_fd or m.is_extended_id) for m in rows],
                dtype=bool,
            ),
        )


@dataclass(frozen=True)
class Transfer:
    """One SDO transfer seen on the bus."""

    kind: str  # "read" or "write"
    index: int
    subindex: int
    data: bytes
    ok: bool
    abort_code: int
    request_pos: int  # position of its first request frame in the log
    end_pos: int  # position of its last response frame


def sdo_transfers(frames: Frames, node_id: int) -> list[Transfer]:
    """Decode the SDO transfers of `node_id` (expedited and segmented, both directions)."""
    req_id, resp_id = SDO_REQUEST + node_id, SDO_RESPONSE + node_id
    positions = np.flatnonzero(
        frames.valid
        & ((frames.arbitration_id == req_id) | (frames.arbitration_id == resp_id))
        & (frames.dlc == 8)
    )
    transfers: list[Transfer] = []
    pending: dict | None = None
    for pos in positions:
        data = bytes(frames.data[pos])
        command = data[0]
        if frames.arbitration_id[pos] == req_id:
            ccs = command >> 5
            if ccs == 1:  # initiate download
                index, sub = struct.unpack_from("<HB", data, 1)
                if command & 0x02:  # expedited
                    size = 4 - ((command >> 2) & 3) if command & 0x01 else 4
                    pending = {
                        "kind": "write",
                        "index": index,
                        "sub": sub,
                        "data": data[4 : 4 + size],
                        "start": pos,
                        "segmented": False,
                    }
                else:
                    pending = {
                        "kind": "write",
                        "index": index,
                        "sub": sub,
                        "data": b"",
                        "start": pos,
                        "segmented": True,
                    }
            elif ccs == 0 and pending and pending["kind"] == "write" and pending["segmented"]:
                size = 7 - ((command >> 1) & 7)
                pending["data"] += data[1 : 1 + size]
                pending["last"] = bool(command & 0x01)
            elif ccs == 2:  # initiate upload
                index, sub = struct.unpack_from("<HB", data, 1)
                pending = {
                    "kind": "read",
                    "index": index,
                    "sub": sub,
                    "data": b"",
                    "start": pos,
                    "segmented": False,
                }
            elif ccs == 4 and pending:  # the client aborted
                transfers.append(_transfer(pending, pos, False, struct.unpack_from("<I", data, 4)[0]))
                pending = None
            continue
        if pending is None:
            continue
        scs = command >> 5
        if scs == 4:  # abort
            transfers.append(_transfer(pending, pos, False, struct.unpack_from("<I", data, 4)[0]))
            pending = None
        elif pending["kind"] == "write":
            if scs == 3 and not pending["segmented"] or scs == 1 and pending.get("last"):
                transfers.append(_transfer(pending, pos, True, 0))
                pending = None
        elif scs == 2:  # initiate upload response
            if command & 0x02:
                size = 4 - ((command >> 2) & 3) if command & 0x01 else 4
                pending["data"] = data[4 : 4 + size]
                transfers.append(_transfer(pending, pos, True, 0))
                pending = None
            else:
                pending["segmented"] = True
        elif scs == 0 and pending["segmented"]:
            size = 7 - ((command >> 1) & 7)
            pending["data"] += data[1 : 1 + size]
            if command & 0x01:
                transfers.append(_transfer(pending, pos, True, 0))
                pending = None
    return transfers


def _transfer(pending: dict, end: int, ok: bool, code: int) -> Transfer:
    return Transfer(
        pending["kind"],
        pending["index"],
        pending["sub"],
        bytes(pending["data"]),
        ok,
        code,
        int(pending["start"]),
        int(end),
    )


class ObjectNames:
    """Names and decoding of the drive's objects, from the EDS (as the live client sees them)."""

    def __init__(self, eds: str | Path = DEFAULT_EDS) -> None:
        self.od = canopen.import_od(str(eds))
        self._by_address: dict[tuple[int, int], tuple[str, ODVariable]] = {}
        for index in self.od:
            obj = self.od[index]
            if isinstance(obj, ODVariable):
                self._by_address[(index, 0)] = (f"0x{index:04X}", obj)
            else:
                for sub in obj.values():
                    # manufacturer records by their names (as the client calls them), standard ones by number
                    manufacturer = MANUFACTURER_INDICES.start <= index < MANUFACTURER_INDICES.stop
                    name = f"{obj.name}.{sub.name}" if manufacturer else f"0x{index:04X}.{sub.subindex}"
                    self._by_address[(index, sub.subindex)] = (name, sub)
        self._writable = {
            f"{self.od[index].name}.{sub.name}"
            for index in self.od
            if index in PARAMETER_INDICES and isinstance(self.od[index], ODRecord)
            for sub in self.od[index].values()
            if sub.subindex and sub.writable
        }

    def writable(self, name: str) -> bool:
        """A writable parameter of the table (what the live session backs up)."""
        return name in self._writable

    def decode(self, transfer: Transfer) -> tuple[str, object, object]:
        """(name, value as the client reads it, raw value) of a transfer's data."""
        name, var = self._by_address.get((transfer.index, transfer.subindex), (None, None))
        if var is None:
            return f"0x{transfer.index:04X}.{transfer.subindex}", transfer.data, transfer.data
        raw = var.decode_raw(transfer.data)
        choices = _choices(var)
        value = choices.get(int(raw), int(raw)) if choices else raw
        return name, value, raw


@dataclass
class Measurement:
    """One stream window of a session, with the drive's settings when it started."""

    stream_start: int
    frames: np.ndarray
    settings: dict
    start_tick: int | None  # None: no excitation (a step)
    target_velocity: float | None
    position: int  # log position of its end


@dataclass
class SessionLog:
    """What one session did, in order."""

    node_id: int
    reads: dict = field(default_factory=dict)  # first value read of each object
    backup: dict = field(default_factory=dict)
    kp_measure: float | None = None
    measurements: list[Measurement] = field(default_factory=list)
    outcome_command: int | None = None  # 2 commit, 3 abort
    saved: bool = False
    lost_frames: dict = field(default_factory=dict)


def find_nodes(frames: Frames) -> list[int]:
    """Nodes that answered SDO requests in the log."""
    ids = frames.arbitration_id[frames.valid]
    return sorted({int(i) - SDO_RESPONSE for i in np.unique(ids) if SDO_RESPONSE < i <= SDO_RESPONSE + 127})


def split_sessions(frames: Frames, node_id: int, names: ObjectNames) -> list[SessionLog]:
    """Walk the node's transfers and stream frames and cut them into sessions."""
    transfers = sdo_transfers(frames, node_id)
    stream_positions = np.flatnonzero(
        frames.valid & (frames.arbitration_id == COB_VELOCITY_STREAM + node_id) & (frames.dlc == 8)
    )
    sessions: list[SessionLog] = []
    current: SessionLog | None = None
    state: dict = {}
    stream_open: dict | None = None
    for t in transfers:
        name, value, raw = names.decode(t)
        if t.kind == "read" and t.ok:
            state[name] = value
            if current is not None:
                current.reads.setdefault(name, value)
                if names.writable(name) and "wrote_kp" not in state:
                    current.backup.setdefault(name, value)  # the session's backup (read_all)
                if name == "velocity_loop.Kp" and current.kp_measure is None and "wrote_kp" in state:
                    current.kp_measure = float(value)
            if name == "stream.start_tick" and stream_open is not None:
                stream_open["stream_start"] = int(value)
            if name == "excitation_control.start_tick" and stream_open is not None:
                stream_open["start_tick"] = int(value)
            continue
        if not (t.kind == "write" and t.ok):
            continue
        state[name] = value
        if name == "session.command":
            if raw == SESSION_OPEN:
                current = SessionLog(node_id)
                sessions.append(current)
                state.pop("wrote_kp", None)
            elif current is not None and raw in (SESSION_COMMIT, SESSION_ABORT):
                current.outcome_command = int(raw)
                current = None
            continue
        if current is None:
            continue
        if name == "velocity_loop.Kp":
            state["wrote_kp"] = True
        if name == "0x1010.1":
            current.saved = True
        if name == "stream.enable":
            if raw == 1:
                stream_open = {
                    "open_pos": t.request_pos,
                    "settings": dict(state),
                    "stream_start": None,
                    "start_tick": None,
                    "target": None,
                }
            elif stream_open is not None:
                window = stream_positions[
                    (stream_positions > stream_open["open_pos"]) & (stream_positions < t.end_pos)
                ]
                if stream_open["stream_start"] is not None and window.size:
                    current.measurements.append(
                        Measurement(
                            stream_start=stream_open["stream_start"],
                            frames=frames.data[window],
                            settings=stream_open["settings"],
                            start_tick=stream_open["start_tick"],
                            target_velocity=stream_open["target"],
                            position=t.end_pos,
                        )
                    )
                stream_open = None
        elif name == "0x60FF" and stream_open is not None and stream_open["target"] is None:
            stream_open["target"] = velocity_from_bus(int(raw))
    return sessions


def _spec(settings: dict) -> ExcitationSpec:
    return ExcitationSpec(
        kind=str(settings["excitation.kind"]),
        amplitude=float(settings["excitation.amplitude"]),
        prbs_bits=int(settings["excitation.prbs_bits"]),
        prbs_divider=int(settings["excitation.prbs_divider"]),
    )


def _identity(reads: dict) -> dict:
    return {
        "device_type": int(reads.get("0x1000", 0)),
        "device_name": str(reads.get("0x1008", "")),
        "software_version": str(reads.get("0x100A", "")),
        "vendor_id": int(reads.get("0x1018.1", 0)),
        "product_code": int(reads.get("0x1018.2", 0)),
        "revision": int(reads.get("0x1018.3", 0)),
        "serial": int(reads.get("0x1018.4", 0)),
    }


def _filters_off(settings: dict) -> bool:
    return all(settings.get(f"filter{slot}.type", "off") == "off" for slot in range(1, 5))


def replay_session(
    session: SessionLog, peaking_db: float = 1.0, max_lost_share: float = 0.05, strategy: str = "paper"
) -> dict:
    """Re-run a session's analysis from its log with the session's `strategy` and target (they do not
    travel over the bus); returns a report like the live one."""
    if session.kp_measure is None:
        raise ReplayError(f"node {session.node_id}: the session never set a measuring gain")
    prbs = [m for m in session.measurements if m.start_tick is not None]
    if not prbs:
        raise ReplayError(f"node {session.node_id}: the session holds no measurement")
    captures: list[tuple[Measurement, Capture]] = []
    messages: list[str] = []
    for m in prbs:
        capture = capture_from_frames(m.frames, m.stream_start, m.start_tick, _spec(m.settings))
        share = capture.lost / capture.expected if capture.expected else 1.0
        session.lost_frames[m.position] = (capture.lost, share)
        captures.append((m, capture))
    # the open-loop measurement: the last one with the measuring gain, integral and filters off
    open_loop = [
        (m, c)
        for m, c in captures
        if float(m.settings.get("velocity_loop.Tn", 1.0)) == 0.0
        and _filters_off(m.settings)
        and float(m.settings["velocity_loop.Kp"]) == session.kp_measure
    ]
    if not open_loop:
        raise ReplayError(f"node {session.node_id}: no open-loop measurement (integral and filters off)")
    m_open, c_open = open_loop[-1]
    verifications = [(m, c) for m, c in captures if captures.index((m, c)) > captures.index((m_open, c_open))]
    for m, c in [(m_open, c_open), *verifications]:
        if c.lost > max_lost_share * c.expected:
            messages.append(f"measurement at tick {m.start_tick}: {c.lost} of {c.expected} samples lost")
    motor = MotorData.from_parameters(session.reads)
    measurement = estimate(c_open)
    plan = plan_tuning(measurement, session.kp_measure, motor, peaking_db, session.backup, strategy)
    report = build_report_skeleton(
        node_id=session.node_id,
        plant=None,
        identity=_identity(session.reads),
        peaking_db=peaking_db,
        motor=motor,
        backup=session.backup,
        measurement=measurement,
        capture=c_open,
        kp=session.kp_measure,
        velocity_offset=float(m_open.settings.get("excitation.velocity_offset", 0.0)),
        plan=plan,
    )
    result = plan.result
    set_report_result(report, result)
    steps = [m for m in session.measurements if m.start_tick is None and m.target_velocity]
    verdict = None
    for i, (m, c) in enumerate(verifications):
        verified = estimate(c)
        verdict = judge_verification(
            verified, peaking_db, integrators(float(m.settings.get("velocity_loop.Tn", 0.0)))
        )
        later_steps = [s for s in steps if s.position > m.position]
        step = None
        if later_steps:
            s = later_steps[0]
            step = step_from_frames(s.frames, s.stream_start, s.target_velocity, round(STEP_SETTLE_S / TS_V))
        set_report_result(report, result, verdict, verified, step)
        if verdict.accepted:
            break
        messages.append(f"verification {i + 1}: {verdict.message}; backing off Kp by 1 dB")
        result = back_off(plan, result)
    if session.outcome_command == SESSION_COMMIT:
        outcome = "tuned"
    elif verifications:
        outcome = "rolled_back"
    else:
        outcome = "dry_run"
    report["outcome"] = outcome
    report["messages"] = [*plan.notes, *messages]
    report["replay"] = {
        "measurements": [
            {
                "start_tick": m.start_tick,
                "samples": int(c.tick.size),
                "lost": int(c.lost),
                "lost_share": float(c.lost / c.expected) if c.expected else None,
            }
            for m, c in captures
        ],
        "saved": session.saved,
    }
    return report
