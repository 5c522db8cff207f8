"""Offline re-analysis of a captured commissioning session (``servo-tune replay``, ``servo-tune listen``).

A session log holds everything the live session computed from: the SDO transactions (values read from
and written to the drive) and the stream frames of every measurement. ``LogReplay`` walks a log chunk
by chunk (memory: one chunk plus the open session's measurements), finds for each node each session
(between the commissioning-session open and its commit or abort) and hands it over when it ends;
``replay_session`` re-runs it through the same functions the live session uses (``procedure``): a log
recorded from a live ``servo-tune tune`` gives bit for bit the same FRF arrays and result.

Damage is repaired where the log itself says how, and refused otherwise (``ReplayError``):

* stream frames: the live capture keeps the frames that continue the 14-bit tick counter
  (``capture.CounterProgression``); frames it would leave out are put back at their tick when that
  tick is a hole of the window (frames out of order) and dropped when the same frame is there already
  (exact duplicates); what lies outside the window stays out, as it would have live;
* SDO frames: an exact repeat of the previous frame in the same direction is dropped (a duplicate or
  the client's retry); an answer without request, a request left unanswered, a segment out of
  sequence are counted, and a session that holds one is refused (its settings are not certain);
* the live rule on lost samples (``procedure.lost_too_much``): a measurement that lost too much and is
  followed by a repeat with the same settings was measured again live and is skipped; one that lost
  too much without a repeat is refused (the live session would have measured it again);
* the design is checked against what the session wrote before each verification (Kp, Tn, filters as
  the drive's REAL32), and the verdicts against what the session did next (back off, commit): the
  logged verifications go through the live session's own loop (``verification.VerificationLoop``), so
  a session that verified again after an accepted verification or after its last attempt is refused;
* a session without its commit or abort is incomplete and refused.

The SDO decoding here is passive (it reads both directions of a transfer); the canopen library only
implements the active client and server ends.
"""

from __future__ import annotations

import struct
from collections.abc import Callable, Container, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import canopen
import numpy as np
from canopen.objectdictionary import ODRecord, ODVariable
from canopen.sdo.constants import REQUEST_DOWNLOAD

from drive_emulator.contract import bus
from drive_emulator.contract.bus import COB_VELOCITY_STREAM, ObjectAddress, velocity_from_bus
from drive_emulator.contract.excitation import ExcitationSpec
from drive_emulator.contract.filters import FILTER_FIELDS, FilterSpec
from drive_emulator.contract.stream import COUNTER_MODULO
from drive_emulator.contract.timing import TS_V

from .capture import CounterProgression, _nearest_agreeing, decode_capture
from .client import DEFAULT_EDS, parameter_choices
from .fit import MotorData
from .inertia import estimate_inertia
from .pi_design import PIDesign
from .position_design import feedforward, identified_inertia
from .position_measure import (
    POSITION_SETTINGS,
    POSITION_STEP_SETTLE_S,
    PositionLoop,
    estimate_position,
    position_section,
    position_step,
)
from .position_move import analyse_streamed_move, move_record, planned_move
from .procedure import (
    MEASUREMENT_RETRIES,
    RANGING_BITS_LESS,
    STEP_SETTLE_S,
    Capture,
    capture_from_frames,
    coherence_summary,
    estimate,
    linear_amplitude,
    lost_too_much,
    plan_tuning,
    ranging_resolution,
    regime_check,
    regime_pair,
    regime_section,
    step_from_frames,
    velocity_sign_kept,
)
from .report_json import Report, build_report_skeleton, set_report_result
from .strategies import DEFAULT_STRATEGY
from .verification import LimitHit, VerificationLoop

MANUFACTURER_INDICES = range(0x2000, 0x6000)  # CiA 301's manufacturer-specific profile area
MAX_WINDOW_FRAMES = 1 << 19
"""Stream frames kept of one measurement window (131 s at 4 kHz, 4 MiB): a session's longest
measurement (14-bit PRBS, 5 periods, about 20 s) fits many times; a stream left on longer (a dead
host's) is not a measurement and is not kept."""
MAX_PROBLEMS_KEPT = 20  # SDO problems kept per session for the messages (all are counted)
# settings a repeated measurement has in common with the one it repeats
_SETTING_PREFIXES = ("excitation.", "velocity_loop.", "filter")
# function codes (COB-ID bits 10..7) of a node's own CANopen frames
_OWN_FUNCTIONS = np.array(
    [
        cob >> 7
        for cob in (
            bus.COB_EMCY,
            bus.COB_TPDO1,
            bus.COB_RPDO1,
            bus.COB_VELOCITY_STREAM,
            bus.COB_CURRENT_STREAM,
            bus.COB_TPDO4,
            bus.COB_SDO_TX,
            bus.COB_SDO_RX,
            bus.COB_HEARTBEAT,
        )
    ]
)
# the live session's own ending before its abort: target velocity 0, then disabled (``ended_as_dry_run``)
_DRY_RUN_ENDING = [bus.TARGET_VELOCITY, bus.CONTROLWORD]


class ReplayError(ValueError):
    """The log cannot be replayed as the live session ran: the message says what was found."""


class NotATuningSession(ReplayError):
    """A complete session that holds no tuning measurement (e.g. ``servo-tune measure``): nothing to
    replay, and nothing wrong with the log."""


@dataclass(frozen=True)
class Frames:
    """A chunk of a log's frames as arrays (what ``logfile.CanLog`` provides), in log order."""

    arbitration_id: np.ndarray
    data: np.ndarray  # (n, 8) uint8, zero padded
    dlc: np.ndarray
    timestamp: np.ndarray
    valid: np.ndarray  # bool: a classical base data frame (not extended, RTR, error or FD)
    line: np.ndarray | None = None  # the log's line numbers (None: position + 1)

    def __len__(self) -> int:
        return int(self.arbitration_id.shape[0])

    @classmethod
    def from_log(cls, log) -> Frames:
        data = np.asarray(log.data, dtype=np.uint8)[:, :8]
        valid = ~(np.asarray(log.is_remote) | np.asarray(log.is_error) | np.asarray(log.is_fd))
        valid &= ~np.asarray(log.is_extended)
        return cls(
            np.asarray(log.arbitration_id),
            data,
            np.asarray(log.dlc),
            np.asarray(log.timestamp),
            valid,
            np.asarray(log.line),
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
    line: int = 0  # the log line of its first request frame


@dataclass
class _Pending:
    kind: str
    index: int
    sub: int
    start: int
    line: int
    data: bytes = b""
    segmented: bool = False
    initiated: bool = False  # the server answered the initiate (segmented transfers)
    toggle: int = 0
    last: bool = False  # the client sent the last download segment


class SdoDecoder:
    """One node's SDO transfers, decoded frame by frame from both directions (expedited and segmented).

    Never raises on the bus's content: a frame that does not fit the transfer in progress ends it as a
    problem (``problems``: log line and what was wrong). An exact repeat of the previous frame in the
    same direction, with nothing from the other side between, is dropped (``duplicates``): a copied
    line, or the client's retry of a request that timed out.
    """

    def __init__(self, node_id: int) -> None:
        self.node_id = node_id
        self.pending: _Pending | None = None
        self.problems: list[tuple[int, str]] = []
        self.n_problems = 0  # all problems (``problems`` may be emptied by its reader)
        self.duplicates = 0
        self._last_frame: bytes | None = None
        self._last_request: bool | None = None
        # an initiate answer logged just before its own request (a host that logs its own frames as
        # they come back, e.g. python-can's virtual bus, can see the drive's answer first): held for
        # one frame, applied if that frame is its request, a problem otherwise
        self._early: tuple[int, int, bytes] | None = None

    def _problem(self, line: int, text: str) -> None:
        self.n_problems += 1
        self.problems.append((line, text))

    def feed(
        self, pos: int, line: int, request: bool, data: bytes
    ) -> tuple[_Pending | None, Transfer | None]:
        """One SDO frame of the node (8 bytes); returns (a transfer that starts here, one that ends here)."""
        if request == self._last_request and data == self._last_frame:
            self.duplicates += 1
            return None, None
        self._last_request, self._last_frame = request, data
        early, self._early = self._early, None
        if early is not None:
            if request and data[0] >> 5 in (1, 2) and data[1:4] == early[2][1:4]:
                started, _ = self._request(pos, line, data)
                return started, self._response(pos, early[1], early[2])
            self._problem(early[1], f"SDO answer 0x{early[2][0]:02X} without a request")
        return self._request(pos, line, data) if request else (None, self._response(pos, line, data))

    def _unanswered(self, line: int) -> None:
        p = self.pending
        if p is not None:
            self._problem(
                p.line, f"SDO {p.kind} of 0x{p.index:04X}.{p.sub} has no answer (next request on line {line})"
            )
        self.pending = None

    def _request(self, pos: int, line: int, data: bytes) -> tuple[_Pending | None, Transfer | None]:
        command = data[0]
        ccs = command >> 5
        p = self.pending
        if ccs in (1, 2):  # initiate download (write) / upload (read)
            self._unanswered(line)
            index, sub = struct.unpack_from("<HB", data, 1)
            p = _Pending("write" if ccs == 1 else "read", index, sub, pos, line)
            if ccs == 1:
                if command & 0x02:  # expedited
                    size = 4 - ((command >> 2) & 3) if command & 0x01 else 4
                    p.data = data[4 : 4 + size]
                else:
                    p.segmented = True
            self.pending = p
            return p, None
        if ccs == 4:  # the client aborted
            if p is None:
                return None, None
            self.pending = None
            return None, self._done(p, pos, False, struct.unpack_from("<I", data, 4)[0])
        if ccs == 0 and p is not None and p.kind == "write" and p.segmented and p.initiated and not p.last:
            if (command >> 4) & 1 != p.toggle:
                return None, self._broken(line, "download segment with the wrong toggle bit")
            size = 7 - ((command >> 1) & 7)
            p.data += data[1 : 1 + size]
            p.last = bool(command & 0x01)
            return None, None
        if ccs == 3 and p is not None and p.kind == "read" and p.segmented:
            if (command >> 4) & 1 != p.toggle:
                return None, self._broken(line, "upload segment request with the wrong toggle bit")
            return None, None
        self._unanswered(line)
        self._problem(line, f"SDO request 0x{command:02X} outside a transfer")
        return None, None

    def _broken(self, line: int, text: str) -> None:
        p = self.pending
        where = f" of 0x{p.index:04X}.{p.sub} (begun on line {p.line})" if p is not None else ""
        self._problem(line, f"SDO {text}{where}")
        self.pending = None

    def _response(self, pos: int, line: int, data: bytes) -> Transfer | None:
        command = data[0]
        scs = command >> 5
        p = self.pending
        if p is None:
            if scs in (2, 3, 4):  # an initiate answer or abort: its request may be the next frame
                self._early = (pos, line, data)
                return None
            self._problem(line, f"SDO answer 0x{command:02X} without a request")
            return None
        if scs == 4:  # abort
            self.pending = None
            return self._done(p, pos, False, struct.unpack_from("<I", data, 4)[0])
        initiate = (p.kind == "write" and scs == 3) or (p.kind == "read" and scs == 2)
        if initiate:
            if p.initiated or struct.unpack_from("<HB", data, 1) != (p.index, p.sub):
                return self._broken(line, f"answer 0x{command:02X} does not fit the transfer")
            if p.kind == "write":
                if not p.segmented:
                    self.pending = None
                    return self._done(p, pos, True, 0)
                p.initiated = True
                return None
            if command & 0x02:  # expedited upload
                size = 4 - ((command >> 2) & 3) if command & 0x01 else 4
                p.data = data[4 : 4 + size]
                self.pending = None
                return self._done(p, pos, True, 0)
            p.segmented = p.initiated = True
            return None
        segment = (p.kind == "write" and scs == 1) or (p.kind == "read" and scs == 0)
        if not (segment and p.initiated) or (command >> 4) & 1 != p.toggle:
            return self._broken(line, f"answer 0x{command:02X} out of sequence")
        p.toggle ^= 1
        if p.kind == "write":
            if not p.last:
                return None
        else:
            size = 7 - ((command >> 1) & 7)
            p.data += data[1 : 1 + size]
            if not command & 0x01:
                return None
        self.pending = None
        return self._done(p, pos, True, 0)

    @staticmethod
    def _done(p: _Pending, end: int, ok: bool, code: int) -> Transfer:
        return Transfer(p.kind, p.index, p.sub, bytes(p.data), ok, code, p.start, end, p.line)


class ObjectNames:
    """Names and decoding of the drive's objects, from the EDS (as the live client sees them)."""

    def __init__(self, eds: str | Path = DEFAULT_EDS) -> None:
        self.od = canopen.import_od(str(eds))
        self._by_address: dict[tuple[int, int], tuple[str, ODVariable]] = {}
        for index in self.od:
            obj = self.od[index]
            if isinstance(obj, ODVariable):
                self._by_address[(index, 0)] = (_standard_name(ObjectAddress(index, 0)), obj)
            else:
                for sub in obj.values():
                    # manufacturer records by their names (as the client calls them), standard ones by number
                    manufacturer = MANUFACTURER_INDICES.start <= index < MANUFACTURER_INDICES.stop
                    name = f"{obj.name}.{sub.name}" if manufacturer else f"0x{index:04X}.{sub.subindex}"
                    self._by_address[(index, sub.subindex)] = (name, sub)
        self._writable = {
            f"{self.od[index].name}.{sub.name}"
            for index in self.od
            if index in bus.PARAMETER_INDICES and isinstance(self.od[index], ODRecord)
            for sub in self.od[index].values()
            if sub.subindex and sub.writable
        }

    def writable(self, name: str) -> bool:
        """A writable parameter of the table (what the live session backs up)."""
        return name in self._writable

    def decode(self, transfer: Transfer) -> tuple[str, object, object] | None:
        """(name, value as the client reads it, raw value) of a transfer's data; None when the data
        does not decode as the object's type (a wrong length, say)."""
        name, var = self._by_address.get((transfer.index, transfer.subindex), (None, None))
        if var is None:
            return f"0x{transfer.index:04X}.{transfer.subindex}", transfer.data, transfer.data
        try:
            raw = var.decode_raw(transfer.data)
            choices = parameter_choices(var)
            value = choices.get(int(raw), int(raw)) if choices else raw
        except (canopen.objectdictionary.ObjectDictionaryError, struct.error, ValueError, TypeError):
            return None
        return name, value, raw


@dataclass
class Measurement:
    """One stream window of a session, with the drive's settings when it started."""

    stream_start: int
    frames: np.ndarray  # in log order, as the window holds them
    settings: dict
    start_tick: int | None  # None: no excitation (a step)
    target_velocity: float | None
    position: int  # log position of its end
    line: int = 0  # log line of its stream enable
    end_reason: object = None  # the excitation's end reason, when the session read it
    overflow: int = 0  # frames beyond MAX_WINDOW_FRAMES, not kept
    target_position: int | None = None  # a profile position set-point written in it (0x607A, increments)

    @property
    def position_injection(self) -> bool:
        """An excitation at the position demand (the position stage's loop measurement or step)."""
        return self.start_tick is not None and self.settings.get("excitation.injection") == "position"

    def same_settings(self, other: Measurement) -> bool:
        """The same excitation, gains and filters: the live session's repeat of a lossy capture."""

        def key(m: Measurement) -> dict:
            return {k: v for k, v in m.settings.items() if k.startswith(_SETTING_PREFIXES)}

        return key(self) == key(other)

    @property
    def ended_early(self) -> bool:
        """The excitation ended before the session stopped it (the live session did not use it)."""
        return self.end_reason not in (None, "none", 0)


@dataclass
class SessionLog:
    """What one session did, in order."""

    node_id: int
    line: int = 0  # log line of its open
    reads: dict = field(default_factory=dict)  # first value read of each object
    backup: dict = field(default_factory=dict)
    kp_measure: float | None = None
    measurements: list[Measurement] = field(default_factory=list)
    outcome_command: int | None = None  # 2 commit, 3 abort
    saved: bool = False
    host_id: int | None = None
    design_writes: int = 0  # gain and filter writes after the last PRBS measurement
    last_writes: list[ObjectAddress] = field(default_factory=list)  # the objects of the last two writes
    sdo_problems: list[tuple[int, str]] = field(default_factory=list)
    sdo_problem_count: int = 0
    sdo_duplicates: int = 0
    missing: list[str] = field(default_factory=list)  # what a session cut by the log's end lacks

    @property
    def ended_as_dry_run(self) -> bool:
        """The live session's own ending (target velocity 0, then disabled) came before the abort; a
        rollback disables without it, so a failure is never mistaken for a dry run."""
        return self.last_writes == _DRY_RUN_ENDING


class _NodeTracker:
    """One node's SDO decoder and session state machine, fed in log order."""

    def __init__(self, node_id: int, names: ObjectNames) -> None:
        self.node_id = node_id
        self.names = names
        self.decoder = SdoDecoder(node_id)
        self.state: dict = {}
        self.current: SessionLog | None = None
        self.window: dict | None = None
        self.finished: list[SessionLog] = []
        self.host_id: int | None = None
        self._problems_seen = 0
        self._duplicates_seen = 0

    # ---------------------------------------------------------------- stream frames of the open window
    def collect(self, data: np.ndarray) -> None:
        w = self.window
        if w is None or not data.shape[0]:
            return
        room = MAX_WINDOW_FRAMES - w["kept"]
        if data.shape[0] > room:
            w["overflow"] += data.shape[0] - max(room, 0)
            data = data[: max(room, 0)]
        if data.shape[0]:
            w["frames"].append(np.array(data, copy=True))
            w["kept"] += data.shape[0]

    # ---------------------------------------------------------------- SDO frames
    def sdo(self, pos: int, line: int, request: bool, data: bytes) -> None:
        started, done = self.decoder.feed(pos, line, request, data)
        self._account()
        if (
            started is not None
            and self.current is not None
            and self.window is None
            and (
                started.kind == "write"
                and ObjectAddress(started.index, started.sub) == bus.STREAM_ENABLE
                and started.data[:1] == b"\x01"
            )
        ):
            # the live capture starts before the enable request is sent
            self.window = {
                "open_pos": started.start,
                "line": started.line,
                "frames": [],
                "kept": 0,
                "overflow": 0,
                "confirmed": False,
                "stream_start": None,
                "start_tick": None,
                "target": None,
                "settings": None,
                "end_reason": None,
                "target_position": None,
            }
        if done is not None:
            self._transfer(done)

    def _account(self) -> None:
        """Move the decoder's new problems and duplicates into the open session."""
        problems = self.decoder.problems
        if len(problems) > self._problems_seen and self.current is not None:
            new = problems[self._problems_seen :]
            self.current.sdo_problem_count += len(new)
            room = MAX_PROBLEMS_KEPT - len(self.current.sdo_problems)
            self.current.sdo_problems.extend(new[: max(room, 0)])
        self._problems_seen = len(problems)
        if len(problems) > 10 * MAX_PROBLEMS_KEPT:  # bounded: only the counts matter outside sessions
            del problems[:]
            self._problems_seen = 0
        if self.current is not None:
            self.current.sdo_duplicates += self.decoder.duplicates - self._duplicates_seen
        self._duplicates_seen = self.decoder.duplicates

    def _transfer(self, t: Transfer) -> None:
        decoded = self.names.decode(t)
        if decoded is None:
            if self.current is not None:
                self.current.sdo_problem_count += 1
                if len(self.current.sdo_problems) < MAX_PROBLEMS_KEPT:
                    self.current.sdo_problems.append(
                        (
                            t.line,
                            f"SDO {t.kind} of 0x{t.index:04X}.{t.subindex}: {len(t.data)} data bytes "
                            "do not decode",
                        )
                    )
            return
        name, value, raw = decoded
        address = ObjectAddress(t.index, t.subindex)
        state, current, w = self.state, self.current, self.window
        if t.kind == "read" and t.ok:
            state[name] = value
            if current is not None:
                current.reads.setdefault(name, value)
                if self.names.writable(name) and "wrote_kp" not in state:
                    current.backup.setdefault(name, value)  # the session's backup (read_all)
                if name == "velocity_loop.Kp" and current.kp_measure is None and "wrote_kp" in state:
                    current.kp_measure = float(value)
            if w is not None:
                if address == bus.STREAM_START_TICK:
                    w["stream_start"] = int(value)
                elif address == bus.EXCITATION_START_TICK:
                    w["start_tick"] = int(value)
                elif address == bus.EXCITATION_END_REASON:
                    w["end_reason"] = value
            return
        if address == bus.STREAM_ENABLE and w is not None and not w["confirmed"] and not t.ok:
            self.window = None  # the drive refused the stream: the live session stopped there
            return
        if not (t.kind == "write" and t.ok):
            return
        state[name] = value
        if address == bus.SESSION_COMMAND:
            if raw == bus.SESSION_CMD_OPEN:
                if current is not None:
                    self._cut(f"its commit or abort (the next session opens on line {t.line})")
                self.current = SessionLog(self.node_id, line=t.line, host_id=self.host_id)
                state.pop("wrote_kp", None)
            elif current is not None and raw in (bus.SESSION_CMD_COMMIT, bus.SESSION_CMD_ABORT):
                current.outcome_command = int(raw)
                self._end()
            return
        if current is not None:
            current.last_writes = [*current.last_writes[-1:], address]
        if address == bus.CONSUMER_HEARTBEAT_TIME:
            producer, _ = bus.split_consumer_heartbeat_entry(int(raw))
            if producer:
                self.host_id = producer
                if current is not None:
                    current.host_id = producer
        if current is None:
            return
        if name == "velocity_loop.Kp":
            state["wrote_kp"] = True
        if name.startswith(("velocity_loop.", "filter")) and current.measurements:
            current.design_writes += 1
        if address == bus.STORE_PARAMETERS:
            current.saved = True
        if address == bus.STREAM_ENABLE and w is not None:
            if raw == 1 and not w["confirmed"]:
                w["confirmed"] = True
                w["settings"] = dict(state)
            elif raw == 0:
                self._close_window(t)
        elif address == bus.TARGET_VELOCITY and w is not None and w["confirmed"] and w["target"] is None:
            w["target"] = velocity_from_bus(int(raw))
        elif (
            address == bus.TARGET_POSITION
            and w is not None
            and w["confirmed"]
            and w["target_position"] is None
        ):
            w["target_position"] = int(raw)

    def _close_window(self, t: Transfer) -> None:
        w, self.window = self.window, None
        if w is None or not w["confirmed"] or w["stream_start"] is None:
            return
        # a window whose frames are all missing stays a measurement (refused later): left out, an earlier
        # measurement with the same settings would stand in for it
        if not w["frames"]:
            frames = np.zeros((0, 8), dtype=np.uint8)
        else:
            frames = np.concatenate(w["frames"]) if len(w["frames"]) > 1 else w["frames"][0]
        if w["start_tick"] is not None:  # a PRBS measurement: later gain and filter writes are the design's
            self.current.design_writes = 0
        self.current.measurements.append(
            Measurement(
                stream_start=w["stream_start"],
                frames=frames,
                settings=w["settings"],
                start_tick=w["start_tick"],
                target_velocity=w["target"],
                position=t.end_pos,
                line=w["line"],
                end_reason=w["end_reason"],
                overflow=w["overflow"],
                target_position=w["target_position"],
            )
        )

    def _end(self) -> None:
        self.finished.append(self.current)
        self.current = None
        self.window = None

    def _cut(self, what: str) -> None:
        current = self.current
        if self.window is not None and self.window["confirmed"]:
            current.missing.append(
                f"the end of the measurement whose stream was enabled on line {self.window['line']}"
            )
        if self.decoder.pending is not None:
            p = self.decoder.pending
            current.missing.append(
                f"the answer to the SDO {p.kind} of 0x{p.index:04X}.{p.sub} on line {p.line}"
            )
        current.missing.append(what)
        self._end()

    def finish(self) -> None:
        if self.current is not None:
            self._cut("its commit or abort (the log ends first)")


class LogReplay:
    """Walks a log's frames in order, chunk by chunk, and hands over each session when it ends.

    Memory: the chunk, and the open session's measurement windows (each at most MAX_WINDOW_FRAMES).

    Parameters
    ----------
    node_id : int, optional
        Only this node's sessions (default: every node that SDO traffic shows).
    names : ObjectNames, optional
    """

    def __init__(self, node_id: int | None = None, names: ObjectNames | None = None) -> None:
        self.node_id = node_id
        self.names = names or ObjectNames()
        self.trackers: dict[int, _NodeTracker] = {}
        self.frames = 0
        self.foreign_frames = 0  # frames of no node's session traffic (other senders, non-CANopen)
        self._position = 0

    def feed(self, frames: Frames) -> list[SessionLog]:
        """The next chunk of the log; returns the sessions that ended in it."""
        n = len(frames)
        base = self._position
        self._position += n
        self.frames += n
        ids = np.asarray(frames.arbitration_id)
        usable = np.asarray(frames.valid) & (np.asarray(frames.dlc) == 8)
        sdo = usable & (
            ((ids > bus.COB_SDO_TX) & (ids <= bus.COB_SDO_TX + 127))
            | ((ids > bus.COB_SDO_RX) & (ids <= bus.COB_SDO_RX + 127))
        )
        if self.node_id is not None:
            sdo &= (ids & 0x7F) == self.node_id
        stream = usable & (ids > COB_VELOCITY_STREAM) & (ids <= COB_VELOCITY_STREAM + 127)
        lines = frames.line if frames.line is not None else np.arange(base + 1, base + n + 1)
        cursor: dict[int, int] = {}  # per node: chunk index from which its stream frames are still to collect
        stream_rows: dict[int, np.ndarray] = {}

        def rows_of(node: int) -> np.ndarray:
            if node not in stream_rows:
                stream_rows[node] = np.flatnonzero(stream & (ids == COB_VELOCITY_STREAM + node))
            return stream_rows[node]

        def flush(tracker: _NodeTracker, upto: int) -> None:
            if tracker.window is None:
                cursor[tracker.node_id] = upto
                return
            rows = rows_of(tracker.node_id)
            start = max(cursor.get(tracker.node_id, 0), tracker.window["open_pos"] - base + 1)
            lo, hi = np.searchsorted(rows, [start, upto])
            tracker.collect(frames.data[rows[lo:hi]])
            cursor[tracker.node_id] = upto

        data = frames.data
        for row in np.flatnonzero(sdo).tolist():
            node = int(ids[row]) & 0x7F
            tracker = self.trackers.get(node)
            if tracker is None:
                tracker = self.trackers[node] = _NodeTracker(node, self.names)
            flush(tracker, row)
            request = int(ids[row]) > bus.COB_SDO_RX
            tracker.sdo(base + row, int(lines[row]), request, data[row].tobytes())
        for tracker in self.trackers.values():
            flush(tracker, n)
        self.foreign_frames += self._foreign(frames)
        done = []
        for tracker in self.trackers.values():
            done += tracker.finished
            del tracker.finished[:]
        return done

    def nothing_replayed(self) -> str:
        """Why the frames fed so far gave no session to replay, in words."""
        if not self.trackers:
            return "no node answered an SDO request in the log: it holds no measurement"
        broken = [
            f"node {node}: {t.decoder.n_problems} SDO frames out of order or missing"
            for node, t in sorted(self.trackers.items())
            if t.decoder.n_problems
        ]
        return "the log holds no complete measurement of a tuning session" + (
            f" ({'; '.join(broken)})" if broken else ""
        )

    def finish(self) -> list[SessionLog]:
        """The end of the log: the sessions still open, incomplete."""
        done = []
        for tracker in self.trackers.values():
            tracker.finish()
            done += tracker.finished
            del tracker.finished[:]
        return done

    def _foreign(self, frames: Frames) -> int:
        ids = np.asarray(frames.arbitration_id)[np.asarray(frames.valid)]
        nodes = np.array(sorted(self.trackers), dtype=np.int64)
        own = (ids == 0) | (np.isin(ids & 0x7F, nodes) & np.isin(ids >> 7, _OWN_FUNCTIONS))
        hosts = [bus.COB_HEARTBEAT + t.host_id for t in self.trackers.values() if t.host_id]
        if hosts:
            own |= np.isin(ids, hosts)
        return int(len(frames) - ids.size + np.count_nonzero(~own))


# ------------------------------------------------------------------------------------ stream windows
TRACK_TICKS = 256
"""A stream frame within this many ticks of the last trusted one continues the track (a jump farther
is trusted when the next frame continues from it: lost frames; else it is an outlier)."""


@dataclass(frozen=True)
class WindowRepair:
    """What ordering a window's stream frames changed."""

    reordered: int = 0  # frames moved to their tick's place
    duplicates: int = 0  # exact repeats of a frame present, dropped
    left_out: int = 0  # frames left out (another frame holds their tick, or before the stream started)
    unordered: int = 0  # frames sharing a tick with a different in-track frame: the window kept log order

    def text(self) -> str:
        parts = []
        if self.reordered:
            parts.append(f"{self.reordered} stream frames put back in tick order")
        if self.duplicates:
            parts.append(f"{self.duplicates} duplicate stream frames dropped")
        if self.left_out:
            parts.append(f"{self.left_out} stream frames left out (their tick is another frame's)")
        if self.unordered:
            parts.append(
                f"{self.unordered} stream frames share a tick with a different frame: the window is taken "
                "in log order, as the live capture would"
            )
        return ", ".join(parts)


def _counters(frames: np.ndarray) -> np.ndarray:
    return (frames[:, 0].astype(np.int64) | (frames[:, 1].astype(np.int64) << 8)) & (COUNTER_MODULO - 1)


def _live_kept(counter: list[int]) -> list[int]:
    """Indices of the frames the live capture keeps from this arrival order (``CounterProgression``)."""
    progression = CounterProgression()
    kept: list[int] = []
    for i, c in enumerate(counter):
        kept.extend(progression.keep(c, i))
    return kept


def _resolve_ticks(counter: list[int], stream_start: int) -> tuple[np.ndarray, np.ndarray]:
    """Each frame's absolute tick (the one nearest the last trusted frame's that agrees with its
    counter) and whether it is trusted as in the track (``TRACK_TICKS``)."""
    n = len(counter)
    ticks = np.empty(n, dtype=np.int64)
    trusted = np.zeros(n, dtype=bool)
    reference = stream_start - 1
    for i, c in enumerate(counter):
        tick = _nearest_agreeing(reference, c)
        ticks[i] = tick
        continues = abs(tick - reference) <= TRACK_TICKS
        if not continues and i + 1 < n:  # a jump: trusted when the next frame continues from it
            continues = abs(_nearest_agreeing(tick, counter[i + 1]) - tick) <= TRACK_TICKS
        if continues:
            reference = tick
            trusted[i] = True
    return ticks, trusted


def _moved(order: list[int]) -> int:
    """Frames out of place: the count minus the longest increasing run of log positions in `order`."""
    from bisect import bisect_left

    tails: list[int] = []
    for position in order:
        k = bisect_left(tails, position)
        if k == len(tails):
            tails.append(position)
        else:
            tails[k] = position
    return len(order) - len(tails)


def order_window(frames: np.ndarray, stream_start: int) -> tuple[np.ndarray, WindowRepair]:
    """A window's stream frames as the live capture kept them, with displaced frames put back.

    The live capture keeps, in arrival order, the frames that continue the counter's progression
    (``capture.CounterProgression``); a drive sends in tick order, so arrival order is tick order. A
    window whose counters advance by one from `stream_start` (the stream's first tick) is taken as it
    is. Otherwise each frame's tick is resolved along the track (``_resolve_ticks``), the frames are
    put in tick order, an exact repeat of a frame is dropped, a frame sharing its tick with a
    different in-track frame or lying before the stream's start is left out, and the live rule is
    applied to the result. When two different in-track frames share a tick the order cannot be told:
    the window is taken in log order, as the live capture would have taken it.
    """
    n = frames.shape[0]
    counter = _counters(frames)
    if n == 0 or (
        counter[0] == stream_start % COUNTER_MODULO and np.all(np.diff(counter) % COUNTER_MODULO == 1)
    ):
        return frames, WindowRepair()
    counters = counter.tolist()
    ticks, trusted = _resolve_ticks(counters, stream_start)
    order = np.lexsort((np.arange(n), ticks)).tolist()
    chosen: list[int] = []
    duplicates = left_out = unordered = 0
    k = 0
    while k < n:
        tick = int(ticks[order[k]])
        group = [order[k]]
        k += 1
        while k < n and int(ticks[order[k]]) == tick:
            group.append(order[k])
            k += 1
        if tick < stream_start:
            left_out += len(group)
            continue
        distinct: list[int] = []
        for row in group:
            if any(np.array_equal(frames[row], frames[d]) for d in distinct):
                duplicates += 1
            else:
                distinct.append(row)
        if len(distinct) > 1:
            in_track = [row for row in distinct if trusted[row]]
            if len(in_track) > 1:
                unordered += len(distinct)
            left_out += len(distinct) - 1
            distinct = in_track[:1] or distinct[:1]
        chosen.append(distinct[0])
    if unordered:
        kept = _live_kept(counters)
        return frames[kept], WindowRepair(unordered=unordered)
    kept = [chosen[i] for i in _live_kept([counters[row] for row in chosen])]
    left_out += len(chosen) - len(kept)
    return frames[kept], WindowRepair(_moved(kept), duplicates, left_out)


# ------------------------------------------------------------------------------------- the analysis
def _spec(settings: dict, line: int) -> ExcitationSpec:
    try:
        return ExcitationSpec(
            kind=str(settings["excitation.kind"]),
            amplitude=float(settings["excitation.amplitude"]),
            prbs_bits=int(settings["excitation.prbs_bits"]),
            prbs_divider=int(settings["excitation.prbs_divider"]),
        )
    except KeyError as missing:
        raise ReplayError(
            f"the measurement whose stream was enabled on line {line}: the log holds no value of {missing}"
        ) from None


def _standard_name(address: ObjectAddress) -> str:
    """A standard object's name in ``ObjectNames``: ``0x1000`` (a variable), ``0x1018.1`` (a sub)."""
    return f"0x{address.index:04X}" + (f".{address.subindex}" if address.subindex else "")


def _identity(reads: dict) -> dict:
    """The identity the session read (``DriveClient.identity``), from the reads of the log."""

    def read(address: ObjectAddress, default: object) -> object:
        return reads.get(_standard_name(address), default)

    return {
        "device_type": int(read(bus.DEVICE_TYPE, 0)),
        "device_name": str(read(bus.MANUFACTURER_DEVICE_NAME, "")),
        "software_version": str(read(bus.MANUFACTURER_SOFTWARE_VERSION, "")),
        "vendor_id": int(read(bus.IDENTITY_VENDOR_ID, 0)),
        "product_code": int(read(bus.IDENTITY_PRODUCT_CODE, 0)),
        "revision": int(read(bus.IDENTITY_REVISION, 0)),
        "serial": int(read(bus.IDENTITY_SERIAL, 0)),
    }


def _bits(settings: dict) -> int:
    return int(settings["excitation.prbs_bits"])


def _filters_off(settings: dict) -> bool:
    return all(settings.get(f"filter{slot}.type", "off") == "off" for slot in range(1, 5))


def _design_differs(settings: dict, design: PIDesign) -> str | None:
    """What of `design` the drive did not hold at a verification (REAL32 compare), or None."""
    expected: dict[str, object] = {"velocity_loop.Kp": design.Kp, "velocity_loop.Tn": design.Tn}
    for slot in range(1, 5):
        spec = design.filters[slot - 1] if slot <= len(design.filters) else FilterSpec()
        expected[f"filter{slot}.type"] = spec.type
        for name in FILTER_FIELDS:
            expected[f"filter{slot}.{name}"] = getattr(spec, name)
    for name, value in expected.items():
        held = settings.get(name)
        if isinstance(value, str):
            same = held == value
        else:
            same = held is not None and np.float32(value) == np.float32(held)
        if not same:
            shown = f"{value:.6g}" if isinstance(value, float) else value
            held_text = "nothing" if held is None else (f"{held:.6g}" if isinstance(held, float) else held)
            return f"{name} {shown} (the session wrote {held_text})"
    return None


@dataclass
class _Captured:
    measurement: Measurement
    capture: Capture | None  # None: the excitation ended early
    repair: WindowRepair
    skipped: str | None = None  # why the live session did not use it


def _captures(session: SessionLog, prbs: list[Measurement], max_lost_share: float) -> list[_Captured]:
    """Each PRBS window decoded as the live capture kept it, and which ones the live session used."""
    node = session.node_id
    out: list[_Captured] = []
    for m in prbs:
        if m.overflow:
            raise ReplayError(
                f"node {node}: the stream enabled on line {m.line} ran for more than {MAX_WINDOW_FRAMES} "
                "frames: "
                "no measurement of a session is that long"
            )
        frames, repair = order_window(m.frames, m.stream_start)
        capture = None
        if not m.ended_early:
            if not frames.shape[0]:
                raise ReplayError(f"node {node}: the measurement on line {m.line} holds no stream frame")
            capture = capture_from_frames(frames, m.stream_start, m.start_tick, _spec(m.settings, m.line))
        out.append(_Captured(m, capture, repair))
    for k, entry in enumerate(out):
        m, c = entry.measurement, entry.capture
        repeated = k + 1 < len(out) and out[k + 1].measurement.same_settings(m)
        if c is None:
            entry.skipped = f"the excitation ended early ({m.end_reason})"
            continue
        if repeated:
            entry.skipped = "measured again with the same settings (as the live session did after a loss)"
            continue
        if lost_too_much(c, max_lost_share):
            tries = 1
            while k - tries >= 0 and out[k - tries].measurement.same_settings(m):
                tries += 1
            share = f"{100 * c.lost / c.expected:.1f} %, more than {100 * max_lost_share:g} %"
            lost = f"{c.lost} of {c.expected} samples lost ({share})"
            if (
                tries > MEASUREMENT_RETRIES
                and k == len(out) - 1
                and session.outcome_command == bus.SESSION_CMD_ABORT
            ):
                raise ReplayError(
                    f"node {node}: the measurement on line {m.line}: {lost} in {tries} tries; the session "
                    "gave up and was rolled back"
                )
            raise ReplayError(
                f"node {node}: the measurement on line {m.line}: {lost}, and the log shows no repeat: "
                "the live session measures again after such a loss, so these frames are not what it received"
            )
    return out


def replay_session(
    session: SessionLog,
    peaking_db: float = 1.0,
    max_lost_share: float = 0.05,
    strategy: str = DEFAULT_STRATEGY,
) -> Report:
    """Re-run a session's analysis from its log with the session's `strategy` and target (they do not
    travel over the bus); returns a report like the live one, or raises ``ReplayError`` saying why the
    log does not show the session as it ran (``NotATuningSession`` when it holds no tuning at all)."""
    node = session.node_id
    where = f"node {node}: the session opened on line {session.line}"
    if session.missing:
        raise ReplayError(f"{where} is incomplete: the log lacks {'; '.join(session.missing)}")
    if session.sdo_problem_count:
        shown = "; ".join(f"line {line}: {text}" for line, text in session.sdo_problems[:3])
        raise ReplayError(
            f"{where}: {session.sdo_problem_count} SDO frames out of order or missing ({shown}): the "
            "session's settings are not certain"
        )
    if session.kp_measure is None:
        raise NotATuningSession(f"{where} never set a measuring gain: no tuning to replay")
    # the velocity loop's PRBS measurements; the position stage's are replayed after its verification
    prbs = [m for m in session.measurements if m.start_tick is not None and not m.position_injection]
    if not prbs:
        raise NotATuningSession(f"{where} holds no measurement")
    try:
        return _replay(session, prbs, peaking_db, max_lost_share, strategy)
    except ReplayError:
        raise
    except (ValueError, KeyError, TypeError, ArithmeticError, IndexError) as error:
        raise ReplayError(
            f"{where}: the analysis failed on the log's data: {type(error).__name__}: {error}"
        ) from None


def _replay(session: SessionLog, prbs: list[Measurement], peaking_db, max_lost_share, strategy) -> dict:
    node = session.node_id
    captured = _captures(session, prbs, max_lost_share)
    messages: list[str] = []
    for entry in captured:
        m = entry.measurement
        if entry.repair.text():
            messages.append(f"replay: measurement on line {m.line}: {entry.repair.text()}")
        if entry.skipped:
            messages.append(f"replay: measurement on line {m.line} skipped: {entry.skipped}")
    if session.sdo_duplicates:
        messages.append(f"replay: {session.sdo_duplicates} repeated SDO frames dropped (copies or retries)")
    used = [e for e in captured if e.skipped is None or e.capture is None]
    # the open-loop measurement: the last one with the measuring gain, integral and filters off
    open_loop = [
        k
        for k, e in enumerate(used)
        if e.capture is not None
        and e.skipped is None
        and float(e.measurement.settings.get("velocity_loop.Tn", 1.0)) == 0.0
        and _filters_off(e.measurement.settings)
        and float(e.measurement.settings.get("velocity_loop.Kp", float("nan"))) == session.kp_measure
    ]
    if not open_loop:
        raise NotATuningSession(f"node {node}: no open-loop measurement (integral and filters off)")
    m_open, c_open = used[open_loop[-1]].measurement, used[open_loop[-1]].capture
    verifications = used[open_loop[-1] + 1 :]
    motor = MotorData.from_parameters(session.reads)
    # the live session's regime check: its short measurements at standstill (the ranging's PRBS, the
    # first measurement's), the last two at different amplitudes compared
    ranging_bits = int(used[open_loop[0]].measurement.settings["excitation.prbs_bits"])
    standstill = [
        (used[k].capture.spec.amplitude, estimate(used[k].capture))
        for k in open_loop[:-1]
        if float(used[k].measurement.settings.get("excitation.velocity_offset", 0.0)) == 0.0
        and int(used[k].measurement.settings["excitation.prbs_bits"]) == ranging_bits
    ]
    pair = regime_pair(standstill)
    check = None
    if pair is not None:
        (a1, m1), (a2, m2) = standstill[pair[0]], standstill[pair[1]]
        check = regime_check(m1, a1, m2, a2, 2 * np.pi / motor.encoder_counts / TS_V)
        messages.append(check["text"])
    # the live session's choices after the ranging: the PRBS length (from the ranging's last, the first
    # short measurement at the largest amplitude) and, in motion, the amplitude (its motion check)
    short = [used[k] for k in open_loop[:-1] if _bits(used[k].measurement.settings) == ranging_bits]
    if short:
        largest = max(e.capture.spec.amplitude for e in short)
        ranging = next(e.capture for e in short if e.capture.spec.amplitude == largest)
        default_bits = ranging_bits + RANGING_BITS_LESS
        nonlinear = check is not None and bool(check.get("depends"))
        needed, why = ranging_resolution(
            estimate(ranging), session.kp_measure, motor, default_bits, nonlinear
        )
        if needed > default_bits:
            messages.append(f"resolution: {why}: measured with {_bits(m_open.settings)}-bit PRBS")
    velocity_offset = float(m_open.settings.get("excitation.velocity_offset", 0.0))
    motion = None
    if check is not None and check.get("depends") and velocity_offset:
        in_motion = [
            e for e in short if float(e.measurement.settings.get("excitation.velocity_offset", 0.0)) != 0.0
        ]
        if in_motion:
            motion = linear_amplitude(in_motion[-1].capture, session.kp_measure)
            messages.append(motion["text"])
    measurement = estimate(c_open)
    plan = plan_tuning(measurement, session.kp_measure, motor, peaking_db, session.backup, strategy)
    regime = regime_section(
        check,
        velocity_offset,
        velocity_sign_kept(c_open, velocity_offset) if velocity_offset else None,
        c_open.spec.amplitude,
        motion,
    )
    messages.append(regime["text"])
    report = build_report_skeleton(
        node_id=node,
        plant=None,
        identity=_identity(session.reads),
        peaking_db=peaking_db,
        motor=motor,
        backup=session.backup,
        measurement=measurement,
        capture=c_open,
        kp=session.kp_measure,
        velocity_offset=velocity_offset,
        plan=plan,
        coherence=coherence_summary(measurement, velocity_offset),
    )
    report["regime"] = regime
    set_report_result(report, plan.result)
    steps = [m for m in session.measurements if m.start_tick is None and m.target_velocity]
    # the live session's verification loop, fed the logged verifications
    loop = VerificationLoop(plan, peaking_db)
    last_verified = None
    for entry in verifications:
        m, c = entry.measurement, entry.capture
        if loop.done:
            last = loop.attempts[-1]
            if loop.accepted:
                raise ReplayError(
                    f"node {node}: the replay accepts verification {last.number} ({last.verdict.message}) "
                    "but the session measured again: the log's measurement is not the one the session judged"
                )
            raise ReplayError(
                f"node {node}: the session verified again on line {m.line}, but the {plan.strategy} "
                f"strategy gives up after {loop.max_attempts} failed verifications"
            )
        differs = _design_differs(m.settings, loop.design)
        if differs:
            raise ReplayError(
                f"node {node}: the design replayed from the log is not what the session wrote before "
                f"verification {len(loop.attempts) + 1} (line {m.line}): {differs}"
            )
        if c is None:
            attempt = loop.record(LimitHit(str(m.end_reason)))
        else:
            verified = estimate(c)
            attempt = loop.record(verified)
            last_verified = verified
            later_steps = [s for s in steps if s.position > m.position]
            step = None
            if later_steps:
                s = later_steps[0]
                step_frames, _ = order_window(s.frames, s.stream_start)
                # a step in motion starts from the velocity commanded before its stream (the offset)
                base = velocity_from_bus(int(s.settings.get(_standard_name(bus.TARGET_VELOCITY), 0)))
                step = step_from_frames(
                    step_frames, s.stream_start, s.target_velocity, round(STEP_SETTLE_S / TS_V), base
                )
            set_report_result(report, attempt.design, attempt.verdict, verified, step)
        if not attempt.accepted:
            messages.append(loop.message(attempt))
    accepted = loop.accepted
    position_windows = [
        m for m in session.measurements if m.position_injection or m.target_position is not None
    ]
    position_done = None
    if position_windows:
        if not accepted or last_verified is None:
            raise ReplayError(
                f"node {node}: the session measured the position loop, but the replay does not accept its "
                "velocity loop's verification"
            )
        report["position"], position_done = replay_position_stage(
            node, plan, motor, last_verified, position_windows, peaking_db
        )
        messages.append(report["position"]["text"] if position_done else report["position"]["problem"])
    checked = [
        "the session is complete",
        f"every measurement used lost at most {100 * max_lost_share:g} % of its samples",
    ]
    if position_windows and not position_done:
        accepted = False  # the position stage did not end: the live session rolled back
    if accepted and session.outcome_command != bus.SESSION_CMD_COMMIT:
        raise ReplayError(
            f"node {node}: the replay accepts the last verification, but the session was not committed"
        )
    if session.outcome_command == bus.SESSION_CMD_COMMIT:
        if position_windows and not position_done:
            raise ReplayError(
                f"node {node}: the session committed, but the replay's position stage did not end "
                f"({report['position']['problem']})"
            )
        if not accepted:
            raise ReplayError(
                f"node {node}: the session committed, but the replay does not accept its last verification"
                + (f" ({loop.attempts[-1].problem})" if loop.attempts else "")
            )
        outcome = "tuned"
    elif verifications or session.design_writes or not session.ended_as_dry_run:
        outcome = "rolled_back"
    else:
        outcome = "dry_run"
    if position_windows:
        checked.append("the position gains equal what the session wrote before each position measurement")
    if verifications:
        checked.append("the design equals what the session wrote before each verification (Kp, Tn, filters)")
        checked.append("the verdicts agree with what the session did next")
    else:
        checked.append(
            "nothing was verified in the session, so the design is not checked against the drive's values"
        )
    report["outcome"] = outcome
    report["messages"] = [*plan.notes, *messages, f"replay checked: {'; '.join(checked)}"]
    report["replay"] = {
        "measurements": [
            {
                "line": e.measurement.line,
                "start_tick": e.measurement.start_tick,
                "samples": int(e.capture.tick.size) if e.capture is not None else 0,
                "lost": int(e.capture.lost) if e.capture is not None else 0,
                "lost_share": float(e.capture.lost / e.capture.expected)
                if e.capture is not None and e.capture.expected
                else None,
                "skipped": e.skipped,
                "reordered": e.repair.reordered,
                "duplicates_dropped": e.repair.duplicates,
                "left_out": e.repair.left_out,
            }
            for e in captured
        ],
        "saved": session.saved,
        "host_id": session.host_id,
        "sdo_duplicates_dropped": session.sdo_duplicates,
        "session_line": session.line,
    }
    return report


def replay_sessions(
    sessions: Iterable[SessionLog],
    peaking_db: float = 1.0,
    strategy: str = DEFAULT_STRATEGY,
    max_lost_share: float = 0.05,
) -> Iterator[tuple[SessionLog, Report | None, ReplayError | None]]:
    """Each session with its report, or the reason it cannot be replayed."""
    for session in sessions:
        try:
            yield session, replay_session(session, peaking_db, max_lost_share, strategy), None
        except ReplayError as error:
            yield session, None, error


def replay_chunks(
    chunks: Iterable[Frames],
    replay: LogReplay,
    peaking_db: float = 1.0,
    strategy: str = DEFAULT_STRATEGY,
    log_info: Callable[[], dict] | None = None,
) -> Iterator[tuple[SessionLog, Report | None, ReplayError | None]]:
    """Each session in `chunks` (a log's frames, in log order) as soon as it ends, with its report or
    the reason it cannot be replayed. A report's ``replay`` section gets `log_info()` (what the log
    reader found so far: broken lines, drop counts) and the frames `replay` has counted so far."""

    def sessions() -> Iterator[SessionLog]:
        for chunk in chunks:
            yield from replay.feed(chunk)
        yield from replay.finish()

    for session, report, error in replay_sessions(sessions(), peaking_db, strategy):
        if report is not None:
            report["replay"].update(
                log_info() if log_info is not None else {},
                frames=replay.frames,
                foreign_frames=replay.foreign_frames,
            )
        yield session, report, error


def replay_frames(
    frames: Frames, node_id: int | None = None, peaking_db: float = 1.0, strategy: str = DEFAULT_STRATEGY
) -> list[Report]:
    """The reports of every session of `node_id` (or of every node) in `frames` (a whole log in
    memory); raises ``ReplayError`` when a session cannot be replayed as it ran, or none holds a
    tuning (a session without one is left out)."""
    replay = LogReplay(node_id)
    reports: list[Report] = []
    refused: list[str] = []
    for _, report, error in replay_chunks([frames], replay, peaking_db, strategy):
        if error is None:
            reports.append(report)
        elif not isinstance(error, NotATuningSession):
            refused.append(str(error))
    if refused:
        raise ReplayError("; ".join(refused))
    if not reports:
        raise ReplayError(replay.nothing_replayed())
    return reports


_SESSION_COMMAND_MULTIPLEXER = struct.pack("<HB", bus.SESSION_COMMAND.index, bus.SESSION_COMMAND.subindex)


def ends_a_session(arbitration_id: int, data: bytes, nodes: Container[int]) -> bool:
    """Is this frame a host's commit or abort of the commissioning session (the initiate of an SDO
    write of 0x2100 sub 1, commit or abort) to one of `nodes`? After its answer the session is over."""
    node = arbitration_id - bus.COB_SDO_RX
    return (
        1 <= node <= 127
        and node in nodes
        and len(data) == 8
        and data[0] & 0xE0 == REQUEST_DOWNLOAD
        and data[1:4] == _SESSION_COMMAND_MULTIPLEXER
        and data[4] in (bus.SESSION_CMD_COMMIT, bus.SESSION_CMD_ABORT)
    )


def replay_position_stage(
    node: int,
    plan,
    motor: MotorData,
    verified,
    windows: list[Measurement],
    peaking_db: float,
) -> tuple[dict, bool]:
    """The position stage from its logged windows, through the live session's functions (``position_*``):
    the loop of the position-loop measurements (each checked against the Kv the session wrote), the
    position step and the move. Returns report.json's ``position`` section and whether the stage ended
    (False: the live session stopped inside it; the section then says where, in ``problem``)."""
    J_total, source = identified_inertia(
        plan.mechanics, lambda: estimate_inertia(plan.freq_hz, plan.G, plan.coherence, motor).J_total
    )
    ff = feedforward(float(np.float32(J_total)))
    loop = PositionLoop(verified.freq_hz, verified.T, verified.coherence, peaking_db)
    measured = None
    step = move = None
    held: dict[str, float] = {}
    for k, m in enumerate(windows):
        repeated = (
            k + 1 < len(windows)
            and windows[k + 1].position_injection
            and windows[k + 1].same_settings(m)
            and windows[k + 1].settings.get("position_loop.Kv") == m.settings.get("position_loop.Kv")
        )
        if repeated:  # a lossy capture the live session measured again
            continue
        frames, _ = order_window(m.frames, m.stream_start)
        if not frames.shape[0]:
            raise ReplayError(f"node {node}: the position window on line {m.line} holds no stream frame")
        kv = float(m.settings.get("position_loop.Kv", float("nan")))
        if m.position_injection and m.settings.get("excitation.kind") == "prbs":
            if loop.done:
                raise ReplayError(
                    f"node {node}: the session measured the position loop again on line {m.line} after the "
                    "replay's position stage ended"
                )
            if np.float32(kv) != np.float32(loop.Kv):
                raise ReplayError(
                    f"node {node}: the position gain replayed ({loop.Kv:.6g} 1/s) is not what the session "
                    f"wrote before the position measurement on line {m.line} ({kv:.6g} 1/s)"
                )
            if m.ended_early:  # a fault or a limit: the live session stopped there and rolled back
                text = f"the position measurement on line {m.line} ended early ({m.end_reason})"
                return {"problem": f"replay: {text}: the session stopped in the position stage"}, False
            capture = capture_from_frames(frames, m.stream_start, m.start_tick, _spec(m.settings, m.line))
            measured = estimate_position(capture, kv)
            loop.record(measured, kv)
        elif m.position_injection:  # the position step
            decoded = decode_capture(frames, m.stream_start)
            step_tick = m.start_tick + round(float(m.settings["excitation.step_delay_s"]) / TS_V)
            step = position_step(
                decoded.tick,
                decoded.a,
                decoded.b,
                kv,
                float(m.settings["excitation.amplitude"]),
                step_tick,
                round(POSITION_STEP_SETTLE_S / TS_V),
            )
        elif move is None:  # the move there (the way back is not streamed)
            held = {name: float(m.settings[name]) for name in POSITION_SETTINGS}
            distance = bus.position_from_bus(m.target_position)
            sampler, duration = planned_move(
                distance,
                held["profile.velocity"],
                held["profile.acceleration"],
                held["profile.deceleration"],
                held["profile.jerk"],
            )
            try:
                analysis = analyse_streamed_move(
                    frames, m.stream_start, kv, sampler, duration, distance, held
                )
            except ValueError as error:  # as the live session: its stage stopped there and rolled back
                text = f"the move's stream on line {m.line} cannot be read: {error}"
                return {"problem": f"replay: {text}: the session stopped in the position stage"}, False
            move = move_record(analysis, held)
    if not loop.accepted or step is None or move is None or measured is None:
        where = (
            "the position loop was not accepted" if not loop.accepted else "the step or the move is missing"
        )
        return {"problem": f"replay: the position stage did not end ({where})"}, False
    if np.float32(held["position_loop.J_ff"]) != np.float32(ff.J_ff):
        raise ReplayError(
            f"node {node}: the feedforward inertia replayed ({ff.J_ff:.6g} kg m^2) is not what the session "
            f"wrote ({held['position_loop.J_ff']:.6g} kg m^2)"
        )
    return position_section(loop, measured, ff, source, step, move, held), True
