"""The embeddable drive: firmware + CANopen node on any python-can bus, in a thread of its own.

>>> bus = can.Bus(interface="virtual", channel="demo")
>>> drive = DriveEmulator.from_plant_file("plants/montech-belt.toml", node_id=1)
>>> with drive.start(bus, pacing="free"):
...     ...  # talk to node 1 over another handle of the "demo" bus

Several axes share one bus and one firmware thread through ``EmulatorRack`` (one receiver per bus: two
would split the received frames between them). The firmware thread runs the fixed steps in
chunks under the chosen pacing and, between chunks, receives and handles the frames (no notifier thread:
one thread runs the drive, as its firmware would), serves the CAN nodes and answers each SYNC at the tick
boundary after its arrival (``Pacer.at_boundary``).
"""

from __future__ import annotations

import dataclasses
import gc
import logging
import math
import os
import threading
import time
from collections.abc import Callable
from pathlib import Path

import can
import numpy as np

from .contract.plant import load_plant
from .contract.timing import TS_V
from .firmware import Firmware
from .node import DriveNetwork, DriveNode
from .pacing import Pacer, PacingStats, parse_pacing
from .pdo import delivery_delay

logger = logging.getLogger(__name__)

FREE_RUNNING_CHUNK_TICKS = 40  # 10 ms of drive time between CAN services when free-running
PACED_CHUNK_TICKS = 4  # 1 ms in real time
ARRIVAL_STAMPING_BUSES = frozenset({"SocketcanBus", "VirtualBus"})
"""python-can buses whose receive timestamp is the frame's arrival at this process (in this machine's
``time.time``): a SYNC's arrival is taken from it, so the time it waited unread counts in its answer."""
NO_SYNC_S = 0.005  # no SYNC answered for this long: housekeeping between chunks
STATUS_PERIOD_S = 0.5
RECEIVE_STALE_S = 0.01  # no read found the queue empty for this long: read before the CAN service
RECEIVE_BATCH = 64  # frames handled at most before the firmware thread looks at its schedule again
SYNC_SAMPLES = 1 << 20  # SYNC answer times kept (at 1 ms SYNC: 17 minutes)


class SyncTimer:
    """How long the drives of a rack take to answer each SYNC: from its arrival (the receive thread took
    it) to its TPDOs handed to the bus, in wall time, and in drive time how many velocity ticks after the
    tick boundary that followed its arrival it took effect (RPDOs applied, TPDOs sampled); and how long the
    frame took from the bus to the drive (the interface's receive timestamp to the receive thread: the
    hub's or the kernel's part). Fed by the nodes' PDO services (``PdoService.sync_observer``). `tick_s` is
    one velocity tick of wall time (``TS_V``, 250 us, in real time; ``TS_V / scale`` under scaled pacing).
    """

    def __init__(self, capacity: int = SYNC_SAMPLES, tick_s: float = TS_V) -> None:
        self.tick_s = tick_s
        self._answer_s = np.zeros(capacity)
        self._ticks_late = np.zeros(capacity, dtype=np.int64)
        self._delivery_s = np.zeros(capacity)
        self.count = 0
        self.beyond_a_tick = 0
        """SYNCs whose TPDOs went to the bus after the boundary one tick after the one the SYNC was due
        at: answered late by more than one velocity tick."""

    def arrays(self) -> tuple[np.ndarray, ...]:
        """The sample buffers (answer times, ticks late, delivery delays)."""
        return self._answer_s, self._ticks_late, self._delivery_s

    def record(
        self, answer_s: float, ticks_late: int, delivery_s: float | None = None, beyond_a_tick: bool = False
    ) -> None:
        """One SYNC answered `answer_s` after its arrival, `ticks_late` ticks after its boundary, its TPDOs
        handed to the bus later than one tick after that boundary (`beyond_a_tick`) or not; it took
        `delivery_s` from the bus to the drive (None: the interface's timestamps are of another clock)."""
        k = self.count % self._answer_s.size
        self._answer_s[k] = answer_s
        self._ticks_late[k] = ticks_late
        self._delivery_s[k] = math.nan if delivery_s is None else delivery_s
        self.beyond_a_tick += beyond_a_tick
        self.count += 1

    def summary(self) -> dict[str, float | int | list[int]]:
        """``tick_s``, ``syncs``, ``late`` (answered more than one tick of wall time after arrival),
        ``late_beyond_a_tick`` (answered after the boundary one tick after the one it was due at), ``p50_us``,
        ``p99_us``, ``p999_us``, ``max_us``, ``ticks_histogram`` (SYNCs answered within 1, 2, 3, 4 and
        more than 4 ticks of wall time), and in drive time ``drive_ticks_late_max`` and
        ``drive_ticks_late_histogram`` (0, 1, 2, 3, 4 or more): the ticks after the boundary that followed
        its arrival at which the SYNC took effect (0: at that boundary, as a drive samples a SYNC at its
        next velocity tick)."""
        held = self._answer_s[: min(self.count, self._answer_s.size)]
        if held.size == 0:
            return {
                "tick_s": self.tick_s,
                "syncs": 0,
                "late": 0,
                "late_beyond_a_tick": 0,
                "p50_us": 0.0,
                "p99_us": 0.0,
                "p999_us": 0.0,
                "max_us": 0.0,
                "ticks_histogram": [0] * 5,
                "drive_ticks_late_max": 0,
                "drive_ticks_late_histogram": [0] * 5,
                "delivery_p50_us": math.nan,
                "delivery_p99_us": math.nan,
                "delivery_max_us": math.nan,
            }
        in_ticks = np.minimum(np.floor(held / self.tick_s), 4).astype(int)
        ticks_late = self._ticks_late[: held.size]
        return {
            "tick_s": self.tick_s,
            "syncs": self.count,
            "late": int(np.count_nonzero(held > self.tick_s)),
            "late_beyond_a_tick": self.beyond_a_tick,
            "p50_us": float(np.percentile(held, 50) * 1e6),
            "p99_us": float(np.percentile(held, 99) * 1e6),
            "p999_us": float(np.percentile(held, 99.9) * 1e6),
            "max_us": float(held.max() * 1e6),
            "ticks_histogram": np.bincount(in_ticks, minlength=5).tolist(),
            "drive_ticks_late_max": int(ticks_late.max()),
            "drive_ticks_late_histogram": np.bincount(np.clip(ticks_late, 0, 4), minlength=5).tolist(),
            **_delivery_figures(self._delivery_s[: held.size]),
        }


def _delivery_figures(delivery_s: np.ndarray) -> dict[str, float]:
    """p50, p99 and max of the delivery delays that were measured, us (NaN: none was)."""
    measured = delivery_s[np.isfinite(delivery_s)]
    if measured.size == 0:
        return {"delivery_p50_us": math.nan, "delivery_p99_us": math.nan, "delivery_max_us": math.nan}
    p50, p99 = np.percentile(measured, [50, 99]) * 1e6
    return {
        "delivery_p50_us": float(p50),
        "delivery_p99_us": float(p99),
        "delivery_max_us": float(measured.max() * 1e6),
    }


class DriveEmulator:
    """One emulated axis: a `firmware` that becomes CANopen node `node_id` once started."""

    def __init__(
        self, firmware: Firmware, node_id: int = 1, param_file: str | os.PathLike | None = None
    ) -> None:
        if not 1 <= node_id <= 127:
            raise ValueError(f"node id {node_id} is out of range [1, 127]")
        self.firmware = firmware
        self.node_id = node_id
        self.param_file = Path(param_file) if param_file is not None else None
        self.node: DriveNode | None = None
        self._rack: EmulatorRack | None = None

    @classmethod
    def from_plant_file(
        cls,
        path: str | os.PathLike,
        node_id: int = 1,
        param_file: str | os.PathLike | None = None,
        seed: int = 1,
    ) -> DriveEmulator:
        """A drive on the plant of `path`; `param_file` (0x1010 store) defaults to
        ``<plant>.node<id>.params.json`` beside the plant file."""
        plant = load_plant(path)
        if param_file is None:
            param_file = Path(path).with_name(f"{Path(path).stem}.node{node_id}.params.json")
        return cls(Firmware(plant, seed=seed), node_id, param_file)

    def start(self, bus: can.BusABC, pacing: str | float = "realtime", bitrate: float = 1e6) -> DriveEmulator:
        """Boot the node on `bus` and run the firmware in its own thread; returns at once."""
        self._rack = EmulatorRack([self])
        self._rack.start(bus, pacing, bitrate)
        return self

    def stop(self) -> None:
        """Stop the firmware thread, disable the drive, send the last heartbeat, leave the bus."""
        if self._rack is not None:
            self._rack.stop()
            self._rack = None

    def __enter__(self) -> DriveEmulator:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def pacing_stats(self) -> PacingStats | None:
        return self._rack.pacing_stats if self._rack is not None else None


class EmulatorRack:
    """Several axes (distinct node ids) on one bus, stepped together by one firmware thread."""

    def __init__(self, axes: list[DriveEmulator]) -> None:
        ids = [axis.node_id for axis in axes]
        if len(set(ids)) != len(ids):
            raise ValueError(f"node ids must be distinct (got {ids})")
        self.axes = axes
        self.network: DriveNetwork | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._pacer: Pacer | None = None
        self.error: BaseException | None = None
        self.bus_error: BaseException | None = None
        """The last error the bus raised on receiving (the drive ran on)."""
        self.sync_timer = SyncTimer()
        """Answer times of the SYNCs (``SyncTimer``)."""
        self._own_process = False
        self._last_sync_answer = 0.0
        self._answer_of_this_sync: list | None = None
        self.status_callback: Callable[[], None] | None = None
        """Called by the firmware thread every ``STATUS_PERIOD_S`` where it does its housekeeping (the CLI's
        status line: no other thread takes the interpreter from the drive twice a second)."""
        self._status_due = 0.0

    def start(
        self,
        bus: can.BusABC,
        pacing: str | float = "realtime",
        bitrate: float = 1e6,
        own_process: bool = False,
    ) -> EmulatorRack:
        """Put the axes on `bus` and start the firmware thread.

        `own_process`: the process runs only the drive (``drive-emulator run``). Before the thread starts,
        its garbage is collected once and what exists is frozen (it lives as long as the drive; a full pass
        of the collector held the firmware thread for 100 ms among the dictionaries' and the compiler's
        objects), and the memory the drive writes as it runs (recorder rings, timing statistics) is
        touched, so that no first write of a page stalls a tick. While it runs the collector's automatic
        passes are off: the firmware thread collects right after a SYNC answer (the next SYNC is a period
        away), or between chunks when no SYNC comes (``_housekeeping``), so that no pass (0.1 to 1.8 ms
        for the young generations) falls inside a SYNC answer."""
        scale = parse_pacing(pacing)
        for axis in self.axes:
            axis.firmware.prepare()
        # no notifier: the firmware thread is the drive's receiver (``_receive``)
        network = DriveNetwork(bus, bitrate)
        self.network = network
        self._stamps_arrival = type(bus).__name__ in ARRIVAL_STAMPING_BUSES
        self.sync_timer.tick_s = TS_V / (scale or 1.0)
        chunk = FREE_RUNNING_CHUNK_TICKS if scale is None else PACED_CHUNK_TICKS
        self._pacer = Pacer(scale, chunk_ticks=chunk)
        for axis in self.axes:
            axis.node = DriveNode(axis.firmware, axis.node_id, network, axis.param_file)
            # SYNCs are answered at their tick boundary, and timed
            axis.node.at_tick_boundary = self._pacer.at_boundary
            axis.node.pdo.sync_observer = self._sync_answered
        for axis in self.axes:
            axis.node.boot()
        self._own_process = own_process
        if own_process:
            for array in self._written_as_it_runs():
                array.fill(0)
            gc.collect()
            gc.freeze()
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="drive-firmware", daemon=True)
        self._thread.start()
        if own_process:
            gc.disable()  # the firmware thread collects where a pass cannot fall inside a SYNC answer
        return self

    def _sync_answered(self, answer_s: float, ticks_late: int, delivery_s: float | None, late: bool) -> None:
        """A node answered a SYNC: the SYNC timer gets one sample per SYNC, the worst of the nodes' answers,
        and the housekeeping runs after the last node's."""
        worst = self._answer_of_this_sync
        if worst is None:
            self._answer_of_this_sync = worst = [answer_s, ticks_late, delivery_s, late]
        else:
            worst[0], worst[1] = max(worst[0], answer_s), max(worst[1], ticks_late)
            worst[3] = worst[3] or late
        if self._pacer is not None and self._pacer.events_pending:
            return  # the other nodes' answers to this SYNC are queued
        self._answer_of_this_sync = None
        self.sync_timer.record(*worst)
        self._last_sync_answer = time.monotonic()
        self._housekeeping()

    def _housekeeping(self) -> None:
        """What the firmware thread does right after a SYNC answer (the next SYNC is a period away), or
        between chunks when no SYNC comes: the status callback when due, and in its own process
        (``start(own_process)``) the collector's automatic rule (a young pass per ``gc.get_threshold()[0]``
        net allocations, an older one per ten younger)."""
        now = time.monotonic()
        if self.status_callback is not None and now >= self._status_due:
            self._status_due = now + STATUS_PERIOD_S
            try:
                self.status_callback()
            except Exception:  # a status line's bug must not stop the drive
                logger.exception("status callback failed")
        if not self._own_process:
            return
        young, older, oldest = gc.get_count()
        threshold = gc.get_threshold()
        if young >= threshold[0]:
            gc.collect(2 if oldest >= threshold[2] else 1 if older >= threshold[1] else 0)

    def _written_as_it_runs(self) -> list[np.ndarray]:
        assert self._pacer is not None
        rings = [
            a for axis in self.axes for a in (axis.firmware.recorder.samples, axis.firmware.recorder.ticks)
        ]
        return rings + [self._pacer._lateness, *self.sync_timer.arrays()]

    def _run(self) -> None:
        assert self._pacer is not None

        def step(n: int) -> None:
            for axis in self.axes:
                axis.firmware.run(n)

        def serve() -> None:
            drained = self.network.drained_at if self.network is not None else None
            if drained is None or time.monotonic() - drained > RECEIVE_STALE_S:
                # held up (a slow store, a bus that takes no frame): what waited unread is read before the
                # host watchdogs look, so a host whose heartbeats wait in the queue is not taken for lost
                self._receive(0.0)
            for axis in self.axes:
                axis.node.service()
            if time.monotonic() - self._last_sync_answer > NO_SYNC_S:
                self._housekeeping()

        try:
            self._pacer.run(step, stop=self._stop, between_chunks=serve, idle=self._receive)
        except BaseException as error:  # noqa: BLE001 - reported by stop(); the drive switches itself off
            self.error = error
            for axis in self.axes:
                axis.firmware.power_off()  # no tick runs any more: a fault reaction cannot end by itself

    def _receive(self, timeout_s: float) -> None:
        """Wait up to `timeout_s` for frames and hand them to the nodes, until none is waiting, a SYNC asks
        to be answered, ``RECEIVE_BATCH`` were handled or, waiting (`timeout_s` > 0), the next chunk is due
        (the firmware thread, between chunks; the frames left wait for the next call). With `timeout_s` 0
        (free-running, or a pacer behind its schedule) it reads what is waiting, up to the batch.

        One thread receives, runs the ticks and answers: a SYNC is answered as soon as it is read, with no
        other thread to wake or to wait for (a thread hand-over alone costs 30-60 us here)."""
        assert self.network is not None and self._pacer is not None
        bus = self.network.bus
        listeners = self.network.listeners
        deadline = time.perf_counter() + timeout_s
        try:
            message = bus.recv(timeout_s)
        except Exception as error:  # noqa: BLE001 - a bus that fails: the drive goes on, as with no frames
            self._bus_failed(error, timeout_s)
            return
        handled = 0
        network = self.network
        while message is not None:
            read = time.perf_counter()
            # a frame's arrival: its receive timestamp where the interface stamps it on arrival at this
            # process (the kernel's for SocketCAN; the sender's for the in-process virtual bus), else (the
            # hub's stamp is upstream) this read; every node takes a SYNC at that one moment
            delay = delivery_delay(message.timestamp) if self._stamps_arrival else None
            network.read_at = read - delay if delay is not None else read
            for listener in listeners:  # canopen's: a handler's exception is logged, not raised
                listener.on_message_received(message)
            network.read_at = None
            handled += 1
            if handled >= RECEIVE_BATCH or self._pacer.events_pending:
                return
            if timeout_s > 0.0 and time.perf_counter() >= deadline:  # the next chunk is due
                return
            try:
                message = bus.recv(0.0)
            except Exception as error:  # noqa: BLE001
                self._bus_failed(error, 0.0)
                return
        network.drained_at = time.monotonic()  # nothing was waiting: every received frame is handled

    def _bus_failed(self, error: BaseException, timeout_s: float) -> None:
        if self.bus_error is None:
            logger.warning("the bus fails to receive (%s): the drive runs on without frames", error)
        self.bus_error = error
        time.sleep(timeout_s)

    @property
    def pacing_stats(self) -> PacingStats | None:
        return self._pacer.stats() if self._pacer is not None else None

    @property
    def overruns(self) -> tuple[int, int]:
        """(late chunks, chunks) so far, without the lateness percentiles of ``pacing_stats``."""
        return (self._pacer.overruns, self._pacer.chunks) if self._pacer is not None else (0, 0)

    def report(self) -> dict:
        """What the rack achieved, as plain JSON values: ``pacing`` (``PacingStats.as_dict``), ``sync``
        (``SyncTimer.summary``) and per node id ``nodes``: frames sent and lost, transmit-queue waits
        and, with the PDO engine, its statistics (0x2150)."""
        stats = self.pacing_stats
        nodes = {}
        for axis in self.axes:
            node = axis.node
            if node is None:
                continue
            entry: dict[str, object] = {
                "frames_sent": node.frames_sent,
                "frames_lost": node.frames_lost,
                "send_waits": node.counters.waits,
                "send_wait_s": node.counters.wait_s,
                "recorder_overflow": node.recorder_overflow,
            }
            pdo = getattr(node, "pdo", None)
            if pdo is not None and dataclasses.is_dataclass(getattr(pdo, "statistics", None)):
                entry["pdo"] = dataclasses.asdict(pdo.statistics)
            nodes[str(axis.node_id)] = entry
        return {
            "pacing": stats.as_dict() if stats is not None else None,
            "sync": self.sync_timer.summary(),
            "nodes": nodes,
        }

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=10)
            self._thread = None
        if self._own_process:
            gc.unfreeze()
            gc.enable()
        for axis in self.axes:
            if axis.node is not None:
                axis.node.shutdown()
                axis.node = None
        self.network = None  # the bus belongs to the caller: not shut down here
