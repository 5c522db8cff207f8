"""CiA 301 PDOs and the SYNC consumer of the drive: objects, configuration rules and the runtime.

Objects (all generated here, added to the object dictionary by ``object_dictionary``)::

    0x1005       COB-ID SYNC              UNSIGNED32 rw  default 0x80 (bits 0-10; bit 30 "generate" = 0)
    0x1006       communication cycle      UNSIGNED32 rw  us, the SYNC period (0 = not given)
    0x1400-1403  RPDOn communication      1 COB-ID UNSIGNED32 (bit 31 = 1: invalid), 2 transmission type
    0x1600-1603  RPDOn mapping            0 number of entries (0..8), 1..8 index << 16 | sub << 8 | bits
    0x1800-1803  TPDOn communication      1 COB-ID (bit 31 invalid, bit 30 = 1: no RTR), 2 transmission
                                          type, 3 inhibit time UNSIGNED16 (100 us), 5 event timer (ms)
    0x1A00-1A03  TPDOn mapping            as the RPDO mapping
    0x2150       pdo_statistics           SYNC and RPDO counters (``PdoStatistics``), sub 1 = 0 resets them

Configuration (CiA 301: disable, map, enable): every PDO object changes only outside NMT OPERATIONAL
(else abort 0x08000022); the transmission type, inhibit time, event timer and mapping only while the PDO
is invalid (COB-ID bit 31 = 1), the mapping entries only while sub 0 = 0 (0x08000022); a valid PDO's
COB-ID cannot change (0x06090030); an entry must name an existing object that is PDO-mappable, writable
for an RPDO and readable for a TPDO, with its full length (0x06040041); sub 0 = n checks that entries
1..n are set and fit 64 bits (0x06040042). A TPDO on a stream COB-ID cannot be enabled while the stream
runs, nor one that would take the drive's frames over the bus-load share (0x06040043). A refused write
changes nothing.

Runtime (NMT OPERATIONAL only): an RPDO frame shorter than its mapping is ignored (counted); a longer one
gives its first bytes. Its objects are written through the node's object access (``LocalNode.set_data``,
the SDO path: the same checks), the controlword (0x6040) last, so that a set-point and the command that
takes it arrive together; the first refused value stops the frame (earlier entries stay written), its
reason goes into the node's last error (0x2130 sub 4). RPDO transmission types 0..240 take effect at the
next SYNC, 254/255 at once. TPDO types 1..240 go out at every n-th SYNC, 0 at a SYNC when their data
changed, 254/255 when their data changed (checked between chunks of the firmware thread) or the event
timer (drive time) expired, never within the inhibit time (wall time) of the last one.

A SYNC is handled on the receive thread under the node's and the firmware's lock, that is between two
velocity ticks: the RPDOs received for it are applied, then the SYNC handlers run (``add_sync_handler``,
the CiA 402 cyclic modes), then the SYNC TPDOs are sampled and sent.
"""

from __future__ import annotations

import contextlib
import functools
import logging
import struct
import threading
import time
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from typing import Protocol

import can
import canopen
from canopen.objectdictionary import ODRecord, ODVariable
from canopen.objectdictionary import datatypes as dt
from canopen.sdo import SdoAbortedError

from .contract import bus
from .contract.stream import frame_bits_worst_case
from .contract.timing import TS_V

logger = logging.getLogger(__name__)

N_PDO = 4
RPDO_COMMUNICATION, RPDO_MAPPING = 0x1400, 0x1600
TPDO_COMMUNICATION, TPDO_MAPPING = 0x1800, 0x1A00
SYNC_COB_ID = 0x1005
COMMUNICATION_CYCLE_PERIOD = 0x1006
PDO_STATISTICS = 0x2150
DEFAULT_SYNC_COB_ID = 0x080

COB_ID_INVALID = 1 << 31  # PDO does not exist / is not valid
COB_ID_NO_RTR = 1 << 30  # TPDO: no remote transmission request allowed; SYNC: bit 30 = "generate"
COB_ID_EXTENDED = 1 << 29
COB_ID_MASK = 0x7FF
MAX_MAPPED_OBJECTS = 8
MAX_PDO_BITS = 64
SYNC_CYCLIC_MAX = 240  # transmission types 0..240: synchronous
EVENT_TYPES = (254, 255)  # manufacturer- and profile-specific event-driven
CONTROLWORD_INDEX = 0x6040
DUMMY_BITS = {0x0002: 8, 0x0003: 16, 0x0004: 32, 0x0005: 8, 0x0006: 16, 0x0007: 32}
"""RPDO dummy entries (CiA 301): the data type index and its length; the bits are skipped."""
EVENT_CHECK_PERIOD_S = 0.001
"""How often the firmware thread checks the event-driven TPDOs in real time (one chunk of 4 ticks):
the fastest an event TPDO can go out, used by the bus-load rule."""
ASSUMED_SYNC_PERIOD_S = 0.001
"""The SYNC period the bus-load rule assumes for a SYNC TPDO while 0x1006 is 0 (not given)."""
# CiA 301 restricted COB-IDs (no PDO or SYNC may use them)
RESTRICTED_COB_IDS = (
    (0x000, 0x000),
    (0x001, 0x07F),
    (0x101, 0x180),
    (0x581, 0x5FF),
    (0x601, 0x67F),
    (0x6E0, 0x6FF),
    (0x701, 0x77F),
    (0x780, 0x7FF),
)

ABORT_CANNOT_MAP = 0x0604_0041
ABORT_MAPPING_TOO_LONG = 0x0604_0042
ABORT_INCOMPATIBLE = 0x0604_0043
ABORT_INVALID_VALUE = 0x0609_0030
ABORT_VALUE_TOO_HIGH = 0x0609_0031
ABORT_WRONG_STATE = 0x0800_0022


class PdoAbort(Exception):
    """A refused PDO or SYNC object write: the CiA 301 abort `code` and the reason (the message)."""

    def __init__(self, code: int, message: str) -> None:
        super().__init__(message)
        self.code = code


@dataclass
class PdoConfig:
    """One PDO's communication and mapping parameters, as on the bus.

    Attributes
    ----------
    cob_id : int
        Sub 1, with bit 31 (invalid) and bit 30 (TPDO: no RTR).
    transmission_type : int
        Sub 2: 0..240 synchronous, 254/255 event-driven.
    inhibit_100us : int
        TPDO sub 3, units of 100 us.
    event_timer_ms : int
        TPDO sub 5, ms (0 = off).
    entries : list[int]
        Mapping subs 1..8 (index << 16 | subindex << 8 | bits).
    n_mapped : int
        Mapping sub 0: entries 1..n_mapped are in the PDO.
    """

    cob_id: int
    transmission_type: int = 255
    inhibit_100us: int = 0
    event_timer_ms: int = 0
    entries: list[int] = field(default_factory=lambda: [0] * MAX_MAPPED_OBJECTS)
    n_mapped: int = 0

    @property
    def valid(self) -> bool:
        return not self.cob_id & COB_ID_INVALID

    @property
    def can_id(self) -> int:
        return self.cob_id & COB_ID_MASK

    def mapped(self) -> list[tuple[int, int, int]]:
        """(index, subindex, bits) of entries 1..n_mapped."""
        return [(e >> 16, (e >> 8) & 0xFF, e & 0xFF) for e in self.entries[: self.n_mapped]]

    @property
    def n_bytes(self) -> int:
        return sum(bits for _, _, bits in self.mapped()) // 8

    def as_dict(self) -> dict:
        return {
            "cob_id": self.cob_id,
            "transmission_type": self.transmission_type,
            "inhibit_100us": self.inhibit_100us,
            "event_timer_ms": self.event_timer_ms,
            "entries": list(self.entries),
            "n_mapped": self.n_mapped,
        }

    @classmethod
    def from_dict(cls, data: Mapping) -> PdoConfig:
        entries = [int(e) for e in data["entries"]]
        if len(entries) != MAX_MAPPED_OBJECTS:
            raise ValueError(f"a PDO mapping has {MAX_MAPPED_OBJECTS} entries (got {len(entries)})")
        return cls(
            int(data["cob_id"]),
            int(data["transmission_type"]),
            int(data["inhibit_100us"]),
            int(data["event_timer_ms"]),
            entries,
            int(data["n_mapped"]),
        )


def _entry(index: int, subindex: int, bits: int) -> int:
    return index << 16 | subindex << 8 | bits


def default_configuration(node_id: int) -> dict:
    """The shipped PDO and SYNC configuration of node `node_id` (predefined connection set).

    RPDO1 = controlword + target velocity (event-driven), TPDO1 = statusword + velocity actual value
    (event-driven, inhibit 10 ms, event timer 10 ms); TPDO2/3 are invalid (their COB-IDs are the
    stream's), the rest invalid and empty."""
    rpdo = [PdoConfig(COB_ID_INVALID | (bus.COB_RPDO1 + 0x100 * n + node_id)) for n in range(N_PDO)]
    rpdo[0].cob_id &= ~COB_ID_INVALID
    rpdo[0].entries[:2] = [_entry(0x6040, 0, 16), _entry(0x60FF, 0, 32)]
    rpdo[0].n_mapped = 2
    tpdo = [
        PdoConfig(COB_ID_INVALID | COB_ID_NO_RTR | (bus.COB_TPDO1 + 0x100 * n + node_id))
        for n in range(N_PDO)
    ]
    tpdo[0].cob_id &= ~COB_ID_INVALID
    tpdo[0].inhibit_100us, tpdo[0].event_timer_ms = 100, 10
    tpdo[0].entries[:2] = [_entry(0x6041, 0, 16), _entry(0x606C, 0, 32)]
    tpdo[0].n_mapped = 2
    return {
        "sync_cob_id": DEFAULT_SYNC_COB_ID,
        "cycle_period_us": 0,
        "rpdo": [p.as_dict() for p in rpdo],
        "tpdo": [p.as_dict() for p in tpdo],
    }


# ------------------------------------------------------------------------------------------ OD objects
def _var(
    name: str,
    index: int,
    subindex: int,
    data_type: int,
    access: str,
    default: int,
    description: str = "",
    unit: str = "",
    node_id: int | None = None,
) -> ODVariable:
    var = ODVariable(name, index, subindex)
    var.data_type, var.access_type = data_type, access
    var.default = var.value = default
    var.description, var.unit = description, unit
    var.pdo_mappable = False
    if node_id is not None:  # a COB-ID of the predefined connection set: $NODEID + base in the EDS
        var.relative = True
        var.default_raw = f"$NODEID+0x{default - node_id:X}"
    return var


def _record(name: str, index: int, members: list[ODVariable]) -> ODRecord:
    record = ODRecord(name, index)
    highest = max(m.subindex for m in members)
    record.add_member(_var("Highest sub-index supported", index, 0, dt.UNSIGNED8, "const", highest))
    for member in members:
        record.add_member(member)
    return record


def pdo_objects(node_id: int) -> dict[int, ODVariable | ODRecord]:
    """The SYNC, PDO and PDO-statistics objects of node `node_id`, with the shipped defaults."""
    config = default_configuration(node_id)
    u8, u16, u32 = dt.UNSIGNED8, dt.UNSIGNED16, dt.UNSIGNED32
    objects: dict[int, ODVariable | ODRecord] = {
        SYNC_COB_ID: _var(
            "COB-ID SYNC message",
            SYNC_COB_ID,
            0,
            u32,
            "rw",
            config["sync_cob_id"],
            "bits 0-10 COB-ID of the SYNC the drive consumes; bit 30 (generate) and bit 29 must be 0",
        ),
        COMMUNICATION_CYCLE_PERIOD: _var(
            "Communication cycle period",
            COMMUNICATION_CYCLE_PERIOD,
            0,
            u32,
            "rw",
            config["cycle_period_us"],
            "SYNC period, us (0 = not given): the interpolation period of the cyclic modes",
            "us",
        ),
    }
    for direction, comm_base, map_base in (
        ("R", RPDO_COMMUNICATION, RPDO_MAPPING),
        ("T", TPDO_COMMUNICATION, TPDO_MAPPING),
    ):
        configs = config["rpdo" if direction == "R" else "tpdo"]
        for n in range(N_PDO):
            pdo = PdoConfig.from_dict(configs[n])
            comm, mapping = comm_base + n, map_base + n
            members = [
                _var(
                    f"COB-ID used by {direction}PDO",
                    comm,
                    1,
                    u32,
                    "rw",
                    pdo.cob_id,
                    "bits 0-10 COB-ID, bit 31 = 1: PDO invalid"
                    + (", bit 30 = 1: no RTR (required)" if direction == "T" else ""),
                    node_id=node_id,
                ),
                _var(
                    "Transmission type",
                    comm,
                    2,
                    u8,
                    "rw",
                    pdo.transmission_type,
                    "0..240 synchronous (every n-th SYNC; 0 acyclic), 254/255 event-driven",
                ),
            ]
            if direction == "T":
                members += [
                    _var("Inhibit time", comm, 3, u16, "rw", pdo.inhibit_100us, "minimum interval", "100us"),
                    _var("Event timer", comm, 5, u16, "rw", pdo.event_timer_ms, "0 = off", "ms"),
                ]
            objects[comm] = _record(f"{direction}PDO{n + 1} communication parameter", comm, members)
            entries = [
                _var(
                    "Number of mapped application objects in PDO", mapping, 0, u8, "rw", pdo.n_mapped, "0..8"
                )
            ]
            entries[0].min, entries[0].max = 0, MAX_MAPPED_OBJECTS
            entries += [
                _var(
                    f"Application object {k}",
                    mapping,
                    k,
                    u32,
                    "rw",
                    pdo.entries[k - 1],
                    "index << 16 | subindex << 8 | length in bits",
                )
                for k in range(1, MAX_MAPPED_OBJECTS + 1)
            ]
            record = ODRecord(f"{direction}PDO{n + 1} mapping parameter", mapping)
            for entry in entries:
                record.add_member(entry)
            objects[mapping] = record
    stats = [
        _var(
            "syncs_received",
            PDO_STATISTICS,
            1,
            u32,
            "rw",
            0,
            "SYNCs handled in OPERATIONAL; write 0: reset all",
        ),
        _var(
            "syncs_late", PDO_STATISTICS, 2, u32, "ro", 0, "SYNCs answered more than one velocity tick after"
        ),
        _var("sync_latency_max_us", PDO_STATISTICS, 3, u32, "ro", 0, "longest SYNC to answer sent", "us"),
        _var("sync_tick_lag_max", PDO_STATISTICS, 4, u32, "ro", 0, "most ticks between arrival and answer"),
        _var("rpdo_length_errors", PDO_STATISTICS, 5, u32, "ro", 0, "RPDOs shorter than mapped: ignored"),
        _var("rpdo_refused", PDO_STATISTICS, 6, u32, "ro", 0, "RPDOs with a refused value"),
        _var("pdo_frames_sent", PDO_STATISTICS, 7, u32, "ro", 0, "TPDO frames sent"),
    ]
    objects[PDO_STATISTICS] = _record("pdo_statistics", PDO_STATISTICS, stats)
    return objects


# --------------------------------------------------------------------------------------------- runtime
SYNC_HANDOVER_WAIT_S = 0.002
"""How long a thread other than the drive's clock (a notifier thread) waits for the clock's thread to
answer a SYNC it handed over, s (the rack's own receiver does not wait: it answers right after the read)."""
DELIVERY_MAX_S = 1.0
"""A frame's receive timestamp older than this (or in the future) is taken for another clock's."""


def delivery_delay(timestamp: float) -> float | None:
    """How long a frame took from its receive `timestamp` (``time.time`` s, as python-can's interfaces
    give it: the kernel's for SocketCAN, the hub's for python-can-remote) to now, s; None when the
    timestamp is not of this clock (0, in the future, older than ``DELIVERY_MAX_S``)."""
    age = time.time() - timestamp
    return age if 0.0 <= age <= DELIVERY_MAX_S else None


@dataclass
class PdoStatistics:
    """SYNC and PDO counters since boot (or the last reset by 0x2150 sub 1 = 0).

    Attributes
    ----------
    syncs_received : int
        SYNCs handled (NMT OPERATIONAL).
    syncs_late : int
        SYNCs whose answer (RPDOs applied, handlers run, SYNC TPDOs handed to the bus) took longer
        than one velocity tick (250 us of wall time) from the moment the receive thread took the SYNC.
    sync_latency_max_s : float
        The longest of these times, s.
    sync_tick_lag_max : int
        Most velocity ticks a SYNC took effect (RPDOs applied, TPDOs sampled) after the tick boundary that
        followed its arrival (0: at that boundary, as a drive samples a SYNC at its next velocity tick).
    rpdo_length_errors, rpdo_refused, tpdo_frames : int
    """

    syncs_received: int = 0
    syncs_late: int = 0
    sync_latency_max_s: float = 0.0
    sync_tick_lag_max: int = 0
    rpdo_length_errors: int = 0
    rpdo_refused: int = 0
    tpdo_frames: int = 0


class PdoHost(Protocol):
    """What the PDO service uses of its node (``DriveNode``)."""

    node_id: int
    local: canopen.LocalNode
    network: object  # DriveNetwork: ``transmit(messages, counters)``, ``subscribe``, ``unsubscribe``
    firmware: object  # Firmware: ``lock``, ``status()``
    counters: object
    _lock: threading.RLock
    _last_error: str
    _pdo_writing: bool  # True while an RPDO's objects are written (a refusal cannot be an abort)

    def _stream_cob_ids(self) -> frozenset[int]: ...

    def _stream_bus_load(self) -> float: ...


@dataclass
class _Runtime:
    last_data: bytes | None = None
    sync_count: int = 0
    next_event_tick: int = 0
    inhibit_until: float = 0.0
    pending: bytes | None = None


@dataclass(frozen=True)
class _MappingPlan:
    """A mapping as the run time uses it, worked out once per mapping (``PdoService._plan``): the frame
    length, the RPDO's fields in write order (controlword last, dummies left out) as (index, subindex,
    first byte, end byte), and the TPDO's sampler (its data now; None for an RPDO)."""

    n_bytes: int
    fields: tuple[tuple[int, int, int, int], ...]
    sample: Callable[[], bytes] | None


class PdoService:
    """The drive's PDOs and SYNC consumer: object access (``read``/``write``), RPDO and SYNC reception,
    the TPDOs. Called under the node's lock (the SDO writers, ``event_messages``) or taking it (frames).

    Parameters
    ----------
    host : PdoHost
        The node.
    bitrate : float
        Bit rate of the bus, bit/s.
    max_bus_share : float
        The bus share the drive's own frames (stream and TPDOs) may take.
    """

    def __init__(self, host: PdoHost, bitrate: float, max_bus_share: float) -> None:
        self._host = host
        self.bitrate = float(bitrate)
        self.max_bus_share = float(max_bus_share)
        self.statistics = PdoStatistics()
        self.sync_observer: Callable[[float, int, float | None, bool], None] | None = None
        """Called after each SYNC answer with (wall time from its arrival, s; velocity ticks it took effect
        after the boundary that followed its arrival; its delivery delay from the bus, s, or None; whether
        its TPDOs went to the bus later than one tick after that boundary): the rack's ``SyncTimer``."""
        self._sync_handlers: list[Callable[[], None]] = []
        self._subscribed_rpdo: set[int] = set()
        self._subscribed_sync: int | None = None
        self._plans: dict[tuple[bool, tuple[int, ...]], _MappingPlan] = {}
        self._apply(default_configuration(host.node_id))

    # ------------------------------------------------------------------ configuration
    def _apply(self, config: Mapping) -> None:
        self.sync_cob_id = int(config["sync_cob_id"])
        self.cycle_period_us = int(config["cycle_period_us"])
        self.rpdo = [PdoConfig.from_dict(c) for c in config["rpdo"]]
        self.tpdo = [PdoConfig.from_dict(c) for c in config["tpdo"]]
        self._rx_state = [_Runtime() for _ in self.rpdo]
        self._tx_state = [_Runtime() for _ in self.tpdo]
        self._plans.clear()

    def configuration(self) -> dict:
        """The present configuration (what 0x1010 stores), JSON-ready."""
        return {
            "sync_cob_id": self.sync_cob_id,
            "cycle_period_us": self.cycle_period_us,
            "rpdo": [p.as_dict() for p in self.rpdo],
            "tpdo": [p.as_dict() for p in self.tpdo],
        }

    def check_configuration(self, config: Mapping) -> None:
        """Raise ValueError (naming the PDO and the reason) unless `config` is a configuration the
        objects could have been written to."""
        try:
            sync = int(config["sync_cob_id"])
            period = int(config["cycle_period_us"])
            groups = {"rpdo": config["rpdo"], "tpdo": config["tpdo"]}
            for name, items in groups.items():
                if len(items) != N_PDO:
                    raise ValueError(f"{N_PDO} {name.upper()}s expected (got {len(items)})")
            self._check_sync_cob_id(sync)
            if not 0 <= period <= 0xFFFFFFFF:
                raise ValueError(f"cycle period {period} us does not fit UNSIGNED32")
            for name, items in groups.items():
                for n, item in enumerate(items, start=1):
                    pdo = PdoConfig.from_dict(item)
                    label = f"{name[0].upper()}PDO{n}"
                    if not (0 <= pdo.inhibit_100us <= 0xFFFF and 0 <= pdo.event_timer_ms <= 0xFFFF):
                        raise ValueError(f"{label}: inhibit time and event timer must fit UNSIGNED16")
                    if not all(0 <= entry <= 0xFFFFFFFF for entry in pdo.entries):
                        raise ValueError(f"{label}: a mapping entry does not fit UNSIGNED32")
                    self._check_cob_id(name == "tpdo", label, pdo.cob_id)
                    self._check_transmission_type(label, pdo.transmission_type)
                    self._check_mapping(name == "tpdo", label, pdo.entries, pdo.n_mapped)
        except PdoAbort as error:
            raise ValueError(str(error)) from None
        except (KeyError, TypeError, ValueError) as error:
            raise ValueError(f"bad PDO configuration: {error}") from None

    def load(self, config: Mapping) -> list[str]:
        """Make `config` (checked: ValueError) the present configuration, as at a reset: TPDOs that the
        running stream excludes (its COB-IDs, the bus load) are made invalid; returns what was dropped."""
        self.check_configuration(config)
        self._apply(config)
        dropped = []
        for n, pdo in enumerate(self.tpdo, start=1):
            if pdo.valid:
                try:
                    self._check_tpdo_admitted(n - 1, pdo)
                except PdoAbort as error:
                    pdo.cob_id |= COB_ID_INVALID
                    dropped.append(str(error))
        self.subscribe()
        return dropped

    def reset(self, stored: Mapping | None) -> list[str]:
        """Reset communication: the stored configuration, or the defaults when there is none."""
        return self.load(stored if stored is not None else default_configuration(self._host.node_id))

    # ------------------------------------------------------------------ object access
    def objects(self) -> Iterator[tuple[int, int]]:
        """The (index, subindex) of every object the service reads and writes."""
        yield SYNC_COB_ID, 0
        yield COMMUNICATION_CYCLE_PERIOD, 0
        for n in range(N_PDO):
            yield RPDO_COMMUNICATION + n, 1
            yield RPDO_COMMUNICATION + n, 2
            for sub in (1, 2, 3, 5):
                yield TPDO_COMMUNICATION + n, sub
            for sub in range(MAX_MAPPED_OBJECTS + 1):
                yield RPDO_MAPPING + n, sub
                yield TPDO_MAPPING + n, sub
        for sub in range(1, 8):
            yield PDO_STATISTICS, sub

    def _locate(self, index: int) -> tuple[bool, int, bool]:
        """(is TPDO, number 0..3, is mapping) of a PDO object index."""
        for base, tx, mapping in (
            (RPDO_COMMUNICATION, False, False),
            (RPDO_MAPPING, False, True),
            (TPDO_COMMUNICATION, True, False),
            (TPDO_MAPPING, True, True),
        ):
            if base <= index < base + N_PDO:
                return tx, index - base, mapping
        raise KeyError(index)

    def read(self, index: int, subindex: int) -> int:
        if index == SYNC_COB_ID:
            return self.sync_cob_id
        if index == COMMUNICATION_CYCLE_PERIOD:
            return self.cycle_period_us
        if index == PDO_STATISTICS:
            s = self.statistics
            values = (
                s.syncs_received,
                s.syncs_late,
                round(s.sync_latency_max_s * 1e6),
                s.sync_tick_lag_max,
                s.rpdo_length_errors,
                s.rpdo_refused,
                s.tpdo_frames,
            )
            return values[subindex - 1] & 0xFFFFFFFF
        tx, n, mapping = self._locate(index)
        pdo = (self.tpdo if tx else self.rpdo)[n]
        if mapping:
            return pdo.n_mapped if subindex == 0 else pdo.entries[subindex - 1]
        return {1: pdo.cob_id, 2: pdo.transmission_type, 3: pdo.inhibit_100us, 5: pdo.event_timer_ms}[
            subindex
        ]

    def write(self, index: int, subindex: int, value: int) -> None:
        """Write one object; raises PdoAbort (nothing changed) when CiA 301 or the drive refuses it."""
        if index == PDO_STATISTICS:
            if value != 0:
                raise PdoAbort(ABORT_INVALID_VALUE, "0x2150 sub 1: write 0 to reset the PDO statistics")
            self.statistics = PdoStatistics()
            return
        if self._host.local.nmt.state == "OPERATIONAL":
            raise PdoAbort(
                ABORT_WRONG_STATE,
                f"0x{index:04X} sub {subindex}: PDO and SYNC objects change only outside OPERATIONAL "
                "(NMT PRE-OPERATIONAL first)",
            )
        if index == SYNC_COB_ID:
            self._check_sync_cob_id(value)
            self.sync_cob_id = value
            self.subscribe()
            return
        if index == COMMUNICATION_CYCLE_PERIOD:
            self._check_load(self.tpdo, value)
            self.cycle_period_us = value
            return
        tx, n, mapping = self._locate(index)
        pdos = self.tpdo if tx else self.rpdo
        pdo = pdos[n]
        label = f"{'T' if tx else 'R'}PDO{n + 1}"
        if mapping:
            self._write_mapping(tx, label, pdo, subindex, value)
        elif subindex == 1:
            self._write_cob_id(tx, n, label, pdo, value)
        else:
            if pdo.valid:
                raise PdoAbort(
                    ABORT_WRONG_STATE,
                    f"{label}: sub {subindex} changes only while the PDO is invalid (COB-ID bit 31 = 1)",
                )
            if subindex == 2:
                self._check_transmission_type(label, value)
                pdo.transmission_type = value
            elif subindex == 3:
                pdo.inhibit_100us = value
            else:
                pdo.event_timer_ms = value
        (self._tx_state if tx else self._rx_state)[n] = _Runtime()
        self._plans.clear()  # the cache holds only the mappings in use

    def _write_cob_id(self, tx: bool, n: int, label: str, pdo: PdoConfig, value: int) -> None:
        self._check_cob_id(tx, label, value)
        new_valid = not value & COB_ID_INVALID
        if pdo.valid and new_valid and (value & COB_ID_MASK) != pdo.can_id:
            raise PdoAbort(
                ABORT_INVALID_VALUE,
                f"{label}: the COB-ID of a valid PDO cannot change (set bit 31 first, then the new COB-ID)",
            )
        candidate = PdoConfig(
            value, pdo.transmission_type, pdo.inhibit_100us, pdo.event_timer_ms, pdo.entries, pdo.n_mapped
        )
        if tx and new_valid:
            self._check_tpdo_admitted(n, candidate)
        pdo.cob_id = value
        if not tx:
            self.subscribe()

    def _write_mapping(self, tx: bool, label: str, pdo: PdoConfig, subindex: int, value: int) -> None:
        if pdo.valid:
            raise PdoAbort(
                ABORT_WRONG_STATE,
                f"{label}: the mapping changes only while the PDO is invalid (COB-ID bit 31 = 1)",
            )
        if subindex == 0:
            if value > MAX_MAPPED_OBJECTS:
                raise PdoAbort(
                    ABORT_VALUE_TOO_HIGH, f"{label}: {value} mapped objects (at most {MAX_MAPPED_OBJECTS})"
                )
            self._check_mapping(tx, label, pdo.entries, value)
            pdo.n_mapped = value
            return
        if pdo.n_mapped != 0:
            raise PdoAbort(
                ABORT_WRONG_STATE,
                f"{label}: mapping entries change only while sub 0 = 0 (write 0 to sub 0 first)",
            )
        if value != 0:
            self._check_entry(tx, label, value)
        pdo.entries[subindex - 1] = value

    # ------------------------------------------------------------------ checks (raise PdoAbort)
    @staticmethod
    def _restricted(can_id: int) -> bool:
        return any(low <= can_id <= high for low, high in RESTRICTED_COB_IDS)

    def _check_sync_cob_id(self, value: int) -> None:
        if value & (COB_ID_NO_RTR | COB_ID_EXTENDED) or value & ~(COB_ID_INVALID | COB_ID_MASK):
            raise PdoAbort(
                ABORT_INVALID_VALUE,
                f"0x1005 = 0x{value:08X}: the drive only consumes 11-bit SYNC (bits 29 and 30 must be 0)",
            )
        if self._restricted(value & COB_ID_MASK) and value & COB_ID_MASK != DEFAULT_SYNC_COB_ID:
            raise PdoAbort(
                ABORT_INVALID_VALUE, f"0x1005: COB-ID 0x{value & COB_ID_MASK:03X} is restricted (CiA 301)"
            )

    def _check_cob_id(self, tx: bool, label: str, value: int) -> None:
        if not 0 <= value <= 0xFFFFFFFF or value & COB_ID_EXTENDED:
            raise PdoAbort(
                ABORT_INVALID_VALUE, f"{label}: 29-bit COB-IDs are not supported (bit 29 must be 0)"
            )
        if value & ~(COB_ID_INVALID | COB_ID_NO_RTR | COB_ID_MASK):
            raise PdoAbort(ABORT_INVALID_VALUE, f"{label}: COB-ID 0x{value:08X} has bits set in 11..28")
        if tx and not value & COB_ID_NO_RTR:
            raise PdoAbort(ABORT_INVALID_VALUE, f"{label}: RTR is not supported (COB-ID bit 30 must be 1)")
        if not value & COB_ID_INVALID and self._restricted(value & COB_ID_MASK):
            raise PdoAbort(
                ABORT_INVALID_VALUE, f"{label}: COB-ID 0x{value & COB_ID_MASK:03X} is restricted (CiA 301)"
            )

    @staticmethod
    def _check_transmission_type(label: str, value: int) -> None:
        if not (0 <= value <= SYNC_CYCLIC_MAX or value in EVENT_TYPES):
            raise PdoAbort(
                ABORT_INVALID_VALUE,
                f"{label}: transmission type {value} is not supported (0..240 synchronous, 254, 255 event)",
            )

    def _check_entry(self, tx: bool, label: str, value: int) -> int:
        """The length in bits of mapping entry `value`, or PdoAbort 0x06040041 naming why not."""
        index, subindex, bits = value >> 16, (value >> 8) & 0xFF, value & 0xFF
        where = f"{label}: 0x{index:04X} sub {subindex}"
        if index in DUMMY_BITS and subindex == 0:
            if tx:
                raise PdoAbort(ABORT_CANNOT_MAP, f"{where}: dummy entries are for RPDOs only")
            if bits != DUMMY_BITS[index]:
                raise PdoAbort(
                    ABORT_CANNOT_MAP, f"{where}: a dummy of this type has {DUMMY_BITS[index]} bits"
                )
            return bits
        od = self._host.local.object_dictionary
        try:
            obj = od[index]
            var = obj if isinstance(obj, ODVariable) else obj[subindex]
        except KeyError:
            raise PdoAbort(ABORT_CANNOT_MAP, f"{where}: no such object") from None
        if isinstance(obj, ODVariable) and subindex != 0:
            raise PdoAbort(ABORT_CANNOT_MAP, f"{where}: no such object")
        if not var.pdo_mappable:
            raise PdoAbort(ABORT_CANNOT_MAP, f"{where} ({var.name}) cannot be mapped to a PDO")
        if tx and not var.readable:
            raise PdoAbort(ABORT_CANNOT_MAP, f"{where} ({var.name}) is not readable: a TPDO cannot carry it")
        if not tx and not var.writable:
            raise PdoAbort(ABORT_CANNOT_MAP, f"{where} ({var.name}) is not writable: an RPDO cannot carry it")
        if bits != len(var):
            raise PdoAbort(ABORT_CANNOT_MAP, f"{where} ({var.name}) has {len(var)} bits, not {bits}")
        return bits

    def _check_mapping(self, tx: bool, label: str, entries: list[int], n_mapped: int) -> None:
        if not 0 <= n_mapped <= MAX_MAPPED_OBJECTS:
            raise PdoAbort(
                ABORT_VALUE_TOO_HIGH, f"{label}: {n_mapped} mapped objects (at most {MAX_MAPPED_OBJECTS})"
            )
        total = 0
        for k, value in enumerate(entries[:n_mapped], start=1):
            if value == 0:
                raise PdoAbort(ABORT_CANNOT_MAP, f"{label}: mapping entry {k} is empty")
            total += self._check_entry(tx, label, value)
        if total > MAX_PDO_BITS:
            raise PdoAbort(
                ABORT_MAPPING_TOO_LONG,
                f"{label}: the mapping has {total} bits (a PDO carries at most {MAX_PDO_BITS})",
            )

    def _check_tpdo_admitted(self, n: int, candidate: PdoConfig) -> None:
        """TPDO n (0-based) may become valid as `candidate`: not on a running stream's COB-ID, and the
        drive's frames stay within the bus share."""
        if candidate.can_id in self._host._stream_cob_ids():
            raise PdoAbort(
                ABORT_INCOMPATIBLE,
                f"TPDO{n + 1}: COB-ID 0x{candidate.can_id:03X} is the stream's while the stream is on "
                "(0x2120 sub 1 = 0 first, or another COB-ID)",
            )
        tpdos = list(self.tpdo)
        tpdos[n] = candidate
        self._check_load(tpdos, self.cycle_period_us)

    def _check_load(self, tpdos: list[PdoConfig], cycle_period_us: int) -> None:
        tpdo_load = self.tpdo_bus_load(tpdos, cycle_period_us)
        stream = self._host._stream_bus_load()
        if stream + tpdo_load > self.max_bus_share:
            raise PdoAbort(
                ABORT_INCOMPATIBLE,
                f"the stream ({stream * 100:.1f} %) and the TPDOs ({tpdo_load * 100:.1f} %) would load the "
                f"{self.bitrate / 1e3:g} kbit/s bus over {self.max_bus_share * 100:.0f} %",
            )

    # ------------------------------------------------------------------ bus load
    def tpdo_bus_load(
        self, tpdos: list[PdoConfig] | None = None, cycle_period_us: int | None = None
    ) -> float:
        """Share of the bus (0..1) the valid TPDOs take at their fastest, worst-case stuffing.

        SYNC TPDOs: every n-th SYNC of period 0x1006 (``ASSUMED_SYNC_PERIOD_S`` while 0x1006 = 0; type 0
        at every SYNC); event-driven: once per inhibit time, at most once per ``EVENT_CHECK_PERIOD_S``.
        """
        tpdos = self.tpdo if tpdos is None else tpdos
        period_us = self.cycle_period_us if cycle_period_us is None else cycle_period_us
        sync_s = period_us * 1e-6 if period_us > 0 else ASSUMED_SYNC_PERIOD_S
        bits_per_s = 0.0
        for pdo in tpdos:
            if not pdo.valid:
                continue
            if pdo.transmission_type in EVENT_TYPES:
                interval = max(pdo.inhibit_100us * 1e-4, EVENT_CHECK_PERIOD_S)
            else:
                interval = sync_s * max(pdo.transmission_type, 1)
            bits_per_s += frame_bits_worst_case(pdo.n_bytes) / interval
        return bits_per_s / self.bitrate

    def valid_tpdo_can_ids(self) -> set[int]:
        return {pdo.can_id for pdo in self.tpdo if pdo.valid}

    # ------------------------------------------------------------------ subscriptions
    def subscribe(self) -> None:
        """Listen on the valid RPDOs' and the SYNC COB-IDs (and nowhere else)."""
        network = self._host.network
        wanted = {pdo.can_id for pdo in self.rpdo if pdo.valid}
        for can_id in self._subscribed_rpdo - wanted:
            network.unsubscribe(can_id, self.on_rpdo)
        for can_id in wanted - self._subscribed_rpdo:
            network.subscribe(can_id, self.on_rpdo)
        self._subscribed_rpdo = wanted
        sync = self.sync_cob_id & COB_ID_MASK
        if self._subscribed_sync != sync:
            if self._subscribed_sync is not None:
                network.unsubscribe(self._subscribed_sync, self.on_sync)
            network.subscribe(sync, self.on_sync)
            self._subscribed_sync = sync

    def unsubscribe(self) -> None:
        network = self._host.network
        for can_id in self._subscribed_rpdo:
            network.unsubscribe(can_id, self.on_rpdo)
        self._subscribed_rpdo = set()
        if self._subscribed_sync is not None:
            network.unsubscribe(self._subscribed_sync, self.on_sync)
            self._subscribed_sync = None

    def add_sync_handler(self, handler: Callable[[], None]) -> None:
        """Call `handler()` at every SYNC in OPERATIONAL, under the node's and the firmware's lock, after
        the SYNC TPDOs were sampled and sent and the RPDOs of that SYNC applied (its effects are in the
        next SYNC's TPDOs)."""
        self._sync_handlers.append(handler)

    # ------------------------------------------------------------------ run-time plans
    def _plan(self, tx: bool, pdo: PdoConfig) -> _MappingPlan:
        """The run-time plan of `pdo`'s present mapping (cached by its entries: a mapping changes only
        through the objects, and a changed one is a new key)."""
        key = (tx, tuple(pdo.entries[: pdo.n_mapped]))
        plan = self._plans.get(key)
        if plan is None:
            plan = self._plans[key] = self._make_plan(tx, pdo)
        return plan

    def _make_plan(self, tx: bool, pdo: PdoConfig) -> _MappingPlan:
        fields = []
        offset = 0
        for index, subindex, bits in pdo.mapped():
            size = bits // 8
            if index not in DUMMY_BITS:
                fields.append((index, subindex, offset, offset + size))
            offset += size
        fields.sort(key=lambda f: f[0] == CONTROLWORD_INDEX)  # stable: the rest keep their order
        return _MappingPlan(offset, tuple(fields), self._tpdo_sampler(pdo) if tx else None)

    def _tpdo_sampler(self, pdo: PdoConfig) -> Callable[[], bytes]:
        """The TPDO's data as ``local.get_data`` of each entry would give it, joined. When every entry
        is an integer the node's own reader gives (no min/max to warn about), one precomputed struct
        packs them all; a value it cannot pack (None: the stored value, or out of range) takes the
        general way, which answers or raises as get_data does."""
        mapped = [(index, subindex) for index, subindex, _ in pdo.mapped()]
        samplers = [self._sampler(index, subindex) for index, subindex in mapped]

        def joined() -> bytes:
            return b"".join([sample() for sample in samplers])

        readers, formats = [], []
        for index, subindex in mapped:
            reader = self._own_reader(index, subindex)
            var = self._host.local._find_object(index, subindex) if reader is not None else None
            kind = ODVariable.STRUCT_TYPES.get(var.data_type) if var is not None else None
            if var is None or var.data_type not in dt.INTEGER_TYPES or not isinstance(kind, struct.Struct):
                return joined
            if var.min is not None or var.max is not None:
                return joined
            readers.append(reader)
            formats.append(kind.format.lstrip("<"))
        pack = struct.Struct("<" + "".join(formats)).pack

        def packed() -> bytes:
            try:
                return pack(*[int(reader()) for reader in readers])
            except (TypeError, struct.error):
                return joined()

        return packed

    def _own_reader(self, index: int, subindex: int) -> Callable[[], object] | None:
        """The node's reader of the object when ``local.get_data`` would just ask it: the node's
        ``_on_read`` the only read callback and the object not a parameter-table row; else None."""
        host, local = self._host, self._host.local
        reader = getattr(host, "_readers", {}).get((index, subindex))
        own = getattr(host, "_on_read", None)
        if reader is None or own is None or (index, subindex) in getattr(host, "_params_at", {}):
            return None
        return reader if local._read_callbacks == [own] else None

    def _sampler(self, index: int, subindex: int) -> Callable[[], bytes]:
        """What ``local.get_data(index, subindex)`` returns, without its look-ups when the node's own
        reader answers (``_own_reader``)."""
        local = self._host.local
        get_data = functools.partial(local.get_data, index, subindex)
        reader = self._own_reader(index, subindex)
        if reader is None:
            return get_data
        encode = local._find_object(index, subindex).encode_raw

        def sample() -> bytes:
            value = reader()
            return get_data() if value is None else encode(value)  # None: get_data's stored value

        return sample

    # ------------------------------------------------------------------ RPDO
    def on_rpdo(self, can_id: int, data: bytes, timestamp: float) -> None:
        host = self._host
        if host.local.nmt.state != "OPERATIONAL":
            return
        with host._lock:
            for n, pdo in enumerate(self.rpdo):
                if not pdo.valid or pdo.can_id != can_id:
                    continue
                need = self._plan(False, pdo).n_bytes
                if len(data) < need:  # CiA 301: not processed
                    self.statistics.rpdo_length_errors += 1
                    continue
                payload = bytes(data[:need])
                if pdo.transmission_type <= SYNC_CYCLIC_MAX:
                    self._rx_state[n].pending = payload  # the last one before the SYNC counts
                else:
                    with host.firmware.lock:
                        self._write_rpdo(n, payload)

    def _write_rpdo(self, n: int, payload: bytes) -> None:
        """Write RPDO n's objects from `payload`, the controlword last, all or nothing: the old values
        are read first and, on a refusal, the fields already written get them back (in reverse order,
        through the same writers), so a refused frame changes nothing (its EMCY says why)."""
        host = self._host
        fields = self._plan(False, self.rpdo[n]).fields
        old_values: list[bytes | None] = []
        for index, subindex, _, _ in fields:
            try:
                old_values.append(bytes(host.local.get_data(index, subindex, check_readable=False)))
            except (SdoAbortedError, ValueError, KeyError, struct.error):
                old_values.append(None)  # cannot be read back: not restored
        written: list[tuple[int, int, bytes | None]] = []
        for (index, subindex, start, end), old in zip(fields, old_values, strict=True):
            data = payload[start:end]
            before = host._last_error
            host._pdo_writing = True  # a refused target sends its EMCY (node._guard_reference)
            try:
                host.local.set_data(index, subindex, data, check_writable=True)
            except (SdoAbortedError, ValueError, struct.error) as error:
                reason = host._last_error if host._last_error != before else str(error)
                self._undo_rpdo_writes(written)
                host._last_error = f"RPDO{n + 1}: 0x{index:04X} sub {subindex} refused: {reason}"
                self.statistics.rpdo_refused += 1
                return
            finally:
                host._pdo_writing = False
            written.append((index, subindex, old))

    def _undo_rpdo_writes(self, written: list[tuple[int, int, bytes | None]]) -> None:
        """Write the old values of a refused RPDO's fields back, last written first."""
        host = self._host
        for index, subindex, old in reversed(written):
            if old is None:
                continue
            host._pdo_writing = True
            try:
                host.local.set_data(index, subindex, old, check_writable=True)
            except (SdoAbortedError, ValueError, struct.error) as error:  # accepted before: not expected
                logger.warning("RPDO undo: 0x%04X sub %d not restored: %s", index, subindex, error)
            finally:
                host._pdo_writing = False

    # ------------------------------------------------------------------ TPDO
    @contextlib.contextmanager
    def _one_status(self) -> Iterator[None]:
        """Hold the firmware lock and let every read of a sampling share one ``firmware.status()``: with
        the lock held it is the status each read would get, and it costs 10-20 us a call (a TPDO reads
        it once per mapped object). Taken at the first read (none: not at all, the position objects use
        ``firmware.position_feedback``). Reads only: nothing may change the drive inside."""
        firmware = self._host.firmware
        with firmware.lock:
            status = firmware.status
            taken: list = []

            def shared_status() -> object:
                if not taken:
                    taken.append(status())
                return taken[0]

            try:
                firmware.status = shared_status  # the instance attribute shadows the method
            except AttributeError:  # not a plain method: no sharing
                yield
                return
            try:
                yield
            finally:
                del firmware.status

    def _sample(self, pdo: PdoConfig) -> bytes | None:
        try:
            return self._plan(True, pdo).sample()
        except Exception:  # noqa: BLE001 - an object that cannot be read now: no frame this time
            logger.debug("TPDO 0x%03X not sampled", pdo.can_id, exc_info=True)
            return None

    def _message(self, pdo: PdoConfig, data: bytes) -> can.Message:
        self.statistics.tpdo_frames += 1
        return can.Message(arbitration_id=pdo.can_id, data=data, is_extended_id=False)

    def event_messages(self, tick: int, now: float) -> list[can.Message]:
        """The event-driven TPDOs due after the chunk that ended at `tick` (drive time) at `now`
        (monotonic s): changed data or the event timer, not within the inhibit time. OPERATIONAL only
        (the caller checks), under the node's lock."""
        due = [
            (pdo, state)
            for pdo, state in zip(self.tpdo, self._tx_state, strict=True)
            if pdo.valid and pdo.transmission_type in EVENT_TYPES and now >= state.inhibit_until
        ]
        if not due:
            return []
        messages = []
        with self._one_status():
            for pdo, state in due:
                event_ticks = round(pdo.event_timer_ms * 1e-3 / TS_V)
                timer_due = event_ticks > 0 and tick >= state.next_event_tick
                data = self._sample(pdo)
                if data is None or not (timer_due or data != state.last_data):
                    continue
                messages.append(self._message(pdo, data))
                state.last_data = data
                state.inhibit_until = now + pdo.inhibit_100us * 1e-4
                state.next_event_tick = tick + event_ticks
        return messages

    def _sync_messages(self) -> list[can.Message]:
        messages = []
        for pdo, state in zip(self.tpdo, self._tx_state, strict=True):
            if not pdo.valid or pdo.transmission_type > SYNC_CYCLIC_MAX:
                continue
            if pdo.transmission_type == 0:
                data = self._sample(pdo)
                if data is not None and data != state.last_data:
                    messages.append(self._message(pdo, data))
                    state.last_data = data
                continue
            state.sync_count += 1
            if state.sync_count >= pdo.transmission_type:
                state.sync_count = 0
                data = self._sample(pdo)
                if data is not None:
                    messages.append(self._message(pdo, data))
        return messages

    # ------------------------------------------------------------------ SYNC
    def on_sync(self, can_id: int, data: bytes, timestamp: float) -> None:
        """A SYNC (0 bytes, or 1: the counter, which the drive does not use), from the receive thread: handed
        to the drive's clock (``host.at_tick_boundary``, the rack's pacer), which answers it at the tick
        boundary that followed its arrival (the moment this thread took it); without one (free-running, a
        bare node) answered here."""
        host = self._host
        read_at = getattr(host.network, "read_at", None)
        arrival = time.perf_counter() if read_at is None else read_at
        if len(data) > 1 or host.local.nmt.state != "OPERATIONAL":
            return
        delivery = delivery_delay(timestamp)
        at_boundary = getattr(host, "at_tick_boundary", None)
        answer = lambda late, deadline: self._answer_sync(arrival, late, delivery, deadline)  # noqa: E731
        if at_boundary is None or not at_boundary(arrival, answer, SYNC_HANDOVER_WAIT_S):
            self._answer_sync(arrival, 0, delivery)

    def _answer_sync(
        self,
        arrival: float,
        ticks_late: int,
        delivery_s: float | None = None,
        deadline: float | None = None,
    ) -> None:
        """Sample and send the SYNC TPDOs, then apply the RPDOs received for this SYNC and run the SYNC
        handlers (CiA 301: synchronous TPDOs carry the values at the SYNC, synchronous RPDOs are actuated
        at it; the answer goes out first, the new set-points act from this tick on either way);
        `ticks_late`: the drive's clock now in ticks after the tick boundary that followed the SYNC's
        arrival (0 answered on arrival, without a clock); `delivery_s`: how long the frame took from the bus
        to the drive (``delivery_delay``); `deadline`: the wall time (``time.perf_counter`` s) of the
        boundary one tick after that one: an answer handed to the bus later is late by more than one
        velocity tick (None: not judged)."""
        host = self._host
        if host.local.nmt.state != "OPERATIONAL":  # stopped or pre-operational since it arrived
            return
        answered: float | None = None
        try:
            # one hold of the firmware lock: no tick runs between the sampling and the actuation
            with host._lock, host.firmware.lock:
                with self._one_status():
                    messages = self._sync_messages()
                if messages:
                    host.network.transmit(messages, host.counters)
                answered = time.perf_counter()
                for n, state in enumerate(self._rx_state):
                    if state.pending is not None and self.rpdo[n].valid:
                        payload, state.pending = state.pending, None
                        self._write_rpdo(n, payload)
                for handler in list(self._sync_handlers):
                    try:
                        handler()
                    except Exception as error:  # noqa: BLE001 - a handler's bug must not stop the bus
                        host._last_error = f"SYNC handler: {error}"
                        logger.warning("SYNC handler %r failed: %s", handler, error)
        finally:  # counted also when the answer failed (a TPDO object that raised, say)
            self._count_sync(arrival, answered, ticks_late, delivery_s, deadline)

    def _count_sync(
        self,
        arrival: float,
        answered: float | None,
        ticks_late: int,
        delivery_s: float | None,
        deadline: float | None,
    ) -> None:
        answered = time.perf_counter() if answered is None else answered
        latency = answered - arrival
        s = self.statistics
        s.syncs_received += 1
        s.syncs_late += latency > TS_V
        s.sync_latency_max_s = max(s.sync_latency_max_s, latency)
        s.sync_tick_lag_max = max(s.sync_tick_lag_max, ticks_late)
        if self.sync_observer is not None:
            beyond_a_tick = deadline is not None and answered > deadline
            self.sync_observer(latency, ticks_late, delivery_s, beyond_a_tick)

    @property
    def sync_period_s(self) -> float | None:
        """0x1006 in s, None while it is 0 (not given)."""
        return self.cycle_period_us * 1e-6 if self.cycle_period_us > 0 else None
