"""Pacing: how drive time relates to wall time.

- ``free``: as fast as the CPU allows;
- ``realtime``: one second of drive time per wall second;
- a factor such as ``0.1``: scaled real time (slow machines, emulated kernels).

The firmware always keeps its fixed steps; pacing only decides when the next chunk of ticks runs. In
paced modes each chunk j of ``chunk_ticks`` ticks is due to start at ``t0 + j * chunk / (rate * scale)``
and must be done by the start of the next: a chunk that finishes later is an *overrun*, and its start
*lateness* (how long after its due time it began) is recorded. A late pacer does not skip ticks; it
catches up, running the chunks already due (up to ``MAX_CATCH_UP_CHUNKS`` per step): each of them
still counts as a chunk, late by its own due time, and as an overrun if that step finished after the
due start of its next chunk.
"""

from __future__ import annotations

import collections
import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from .contract.timing import TS_V

logger = logging.getLogger(__name__)

BoundaryAction = Callable[[int, float], None]
"""What `Pacer.at_boundary` runs: ``action(ticks_late, next_boundary_wall_s)``."""

LATENESS_SAMPLES = 1 << 20  # chunks whose lateness is kept (at 1 ms chunks: 17 minutes)
MAX_CATCH_UP_CHUNKS = 1
"""Most chunks a late pacer runs as one step. One: the CAN service (SDO answers, stream frames, heartbeat)
runs between every two chunks. Under QEMU's emulated CPU, 25-chunk steps sent their stream frames in bursts
of 100 under the node's lock and the host's SDO requests timed out (the VM check failed)."""
SYNC_CATCH_UP_CHUNKS = 25
"""Most chunks the pacer runs at once to bring its clock to the tick boundary of an event another thread
handed it (``at_boundary``: a SYNC), so that the event takes effect there even when the pacer is behind."""


def parse_pacing(text: str | float) -> float | None:
    """``"free"`` -> None, ``"realtime"`` -> 1.0, a positive number -> that scale factor.

    Raises
    ------
    ValueError
        Naming the allowed values.
    """
    if isinstance(text, int | float):
        scale = float(text)
    elif text == "free":
        return None
    elif text == "realtime":
        return 1.0
    else:
        try:
            scale = float(text)
        except ValueError:
            raise ValueError(
                f"pacing must be 'free', 'realtime' or a factor in (0, 100] (got {text!r})"
            ) from None
    if not 0.0 < scale <= 100.0:
        raise ValueError(f"pacing factor must be in (0, 100] (got {scale:g})")
    return scale


@dataclass(frozen=True)
class PacingStats:
    """What a paced run achieved.

    Attributes
    ----------
    ticks : int
        Velocity ticks run.
    wall_s : float
    chunks : int
    overruns : int
        Chunks that finished after the due start of the next one (free-running: 0).
    lateness_p50_s, lateness_p99_s, lateness_max_s : float
        Start lateness of the chunks, s (0 when free-running).
    """

    ticks: int
    wall_s: float
    chunks: int
    overruns: int
    lateness_p50_s: float
    lateness_p99_s: float
    lateness_max_s: float

    @property
    def drive_s(self) -> float:
        return self.ticks * TS_V

    @property
    def late_share(self) -> float:
        """Share of the chunks that overran (finished after the due start of the next one)."""
        return self.overruns / self.chunks if self.chunks else 0.0

    def as_dict(self) -> dict[str, float | int]:
        """The figures as plain JSON values (times in s), with ``drive_s``, ``late_share`` and
        ``real_time_factor``."""
        return {
            "ticks": self.ticks,
            "wall_s": self.wall_s,
            "chunks": self.chunks,
            "overruns": self.overruns,
            "late_share": self.late_share,
            "lateness_p50_s": self.lateness_p50_s,
            "lateness_p99_s": self.lateness_p99_s,
            "lateness_max_s": self.lateness_max_s,
            "drive_s": self.drive_s,
            "real_time_factor": self.real_time_factor if self.wall_s > 0 else 0.0,
        }

    @property
    def real_time_factor(self) -> float:
        """Drive seconds per wall second."""
        return self.drive_s / self.wall_s if self.wall_s > 0 else float("inf")


class Pacer:
    """Runs a step function in chunks under a pacing mode.

    In paced modes tick k of the run has the wall-clock slot ``[t0 + k dt, t0 + (k + 1) dt)``, ``dt =
    TS_V / scale``, and is computed once its slot has begun, never earlier: chunk j (ticks ``j c`` to
    ``j c + c - 1``, c = `chunk_ticks`) is due when the slot of its last tick begins, and must be done
    (with `between_chunks`) by the due time of the next chunk, else it is *late* (an overrun). Events
    handed over with `at_boundary` (a SYNC, read by the pacer's own `idle` in the rack) run in the pacer's
    thread: it runs the ticks up to the tick boundary that followed the event's arrival and calls the
    event's action there, as a drive samples a SYNC at its next velocity tick. One thread runs the ticks,
    the SYNC answers and the stream: none waits for another's locks or interpreter lock in its work.

    Parameters
    ----------
    scale : float | None
        None: free-running; otherwise drive seconds per wall second.
    chunk_ticks : int
        Velocity ticks per chunk (4 = 1 ms: the granularity of the wall-clock schedule).
    """

    def __init__(self, scale: float | None, chunk_ticks: int = 4) -> None:
        if chunk_ticks < 1:
            raise ValueError(f"chunk_ticks must be >= 1 (got {chunk_ticks})")
        self.scale = scale
        self.chunk_ticks = chunk_ticks
        self._lateness = np.zeros(LATENESS_SAMPLES)
        self._chunks = 0
        self._overruns = 0
        self._ticks = 0
        self._wall = 0.0
        # the schedule of the run in progress (None outside `run`), shared with `at_boundary`
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._events: collections.deque[tuple[float, BoundaryAction, threading.Event | None]] = (
            collections.deque()
        )
        self._step: Callable[[int], None] | None = None
        self._start = 0.0
        self._tick_s = 0.0
        self._limit: int | None = None
        self._counted = 0  # chunks whose overrun is decided
        self._thread_ident: int | None = None  # the thread in `run`

    def run(
        self,
        step: Callable[[int], None],
        total_ticks: int | None = None,
        stop: threading.Event | None = None,
        between_chunks: Callable[[], None] | None = None,
        idle: Callable[[float], None] | None = None,
    ) -> PacingStats:
        """Call ``step(n)`` chunk after chunk until `total_ticks` ran or `stop` is set.

        `idle(timeout_s)`, if given, is how the pacer waits for its next chunk: it may return early (a
        frame arrived; an event it queued with `at_boundary` runs at once), and free-running it is called
        with 0 after every chunk (the drive's receiver: ``EmulatorRack``).

        `between_chunks` runs after every chunk (e.g. to handle received CAN frames between ticks).
        """
        c = self.chunk_ticks
        start = time.perf_counter()
        self._thread_ident = threading.get_ident()
        if self.scale is not None:
            with self._lock:
                # the ticks of an earlier run count as done by now: the schedule goes on from here
                self._tick_s = TS_V / self.scale
                self._step, self._start = step, start - self._ticks * self._tick_s
                self._limit, self._counted = total_ticks, self._ticks // c
        running = lambda: not (stop is not None and stop.is_set())  # noqa: E731
        try:
            while (total_ticks is None or self._ticks < total_ticks) and running():
                if self.scale is None:
                    n = c if total_ticks is None else min(c, total_ticks - self._ticks)
                    step(n)
                    self._ticks += n
                    self._chunks += 1
                    if between_chunks is not None:
                        between_chunks()
                    if idle is not None:
                        idle(0.0)
                    # free-running: give the interpreter to the host's threads between chunks, as a real
                    # drive takes no CPU from its host (else this loop holds it for whole switch intervals)
                    time.sleep(0)
                    continue
                chunk = self._ticks // c  # the next chunk not yet complete (an event may run parts of it)
                due = self._start + ((chunk + 1) * c - 1) * self._tick_s
                idled = False
                while True:  # until the chunk is due, serve the events handed over meanwhile
                    self._wake.clear()
                    self._run_events()
                    now = time.perf_counter()
                    # `idle` runs at least once per chunk: a pacer behind its schedule still reads
                    if now >= due and (idled or idle is None):
                        break
                    if idle is not None:
                        idle(max(due - now, 0.0))
                        idled = True
                    else:
                        self._wake.wait(due - now)
                with self._lock:
                    # behind the schedule (the process was held up), the ticks already due run at most
                    # MAX_CATCH_UP_CHUNKS chunks per step, with `between_chunks` after each step; each
                    # chunk still counts, late by its own due time
                    self._advance(self._due_ticks(now), now)
                if between_chunks is not None:
                    between_chunks()
                with self._lock:
                    self._count(time.perf_counter())
        finally:
            with self._lock:
                self._step = None
                for _, _, done in self._events:  # not run: the run is over
                    if done is not None:
                        done.set()
                self._events.clear()
                if self.scale is not None:
                    self._chunks = -(-self._ticks // c)  # a last, partial chunk of `total_ticks` counts
        self._wall += time.perf_counter() - start
        return self.stats()

    def at_boundary(self, arrival: float, action: BoundaryAction, wait_s: float = 0.0) -> bool:
        """Call ``action(ticks_late, next_boundary)`` in the pacer's thread with the drive's clock at the
        tick boundary that followed `arrival` (``time.perf_counter`` s), or where it stood if the pacer had
        run beyond it (`ticks_late` ticks after that boundary; negative when the pacer was more than
        ``SYNC_CATCH_UP_CHUNKS`` behind and the event runs before it); `next_boundary` is the wall time (s)
        of the boundary one tick after that boundary. From the pacer's own thread (its `idle`) the action
        runs when `idle` returns; from another thread the pacer is woken if it waits without `idle` (with
        one, the action runs when `idle` returns, by the next chunk's due time at the latest), and the
        caller waits up to `wait_s` for the action to have run. False outside a paced run: nothing is
        queued and the caller acts itself."""
        own = threading.get_ident() == self._thread_ident  # the pacer's receiver: runs after its return
        done = threading.Event() if wait_s > 0 and not own else None
        with self._lock:
            if self._step is None or self.scale is None:
                return False
            self._events.append((arrival, action, done))
        if own:
            return True
        self._wake.set()
        if done is not None:
            done.wait(wait_s)
        return True

    def _run_events(self) -> None:
        """The events handed over so far, in order, each at its boundary (the pacer's thread)."""
        while self._events:
            with self._lock:
                arrival, action, done = self._events.popleft()
                due = self.ticks_due_at(arrival)
                assert due is not None
                now = time.perf_counter()
                self._advance(min(due, self._due_ticks(now, SYNC_CATCH_UP_CHUNKS)), now)
                try:
                    action(self._ticks - due, self._start + (due + 1) * self._tick_s)
                except Exception:  # an event's failure must not stop the drive's clock
                    logger.exception("event at tick %d failed", due)
                finally:
                    if done is not None:
                        done.set()
                self._count(time.perf_counter())

    @property
    def overruns(self) -> int:
        """Late chunks so far (a plain read)."""
        return self._overruns

    @property
    def chunks(self) -> int:
        """Chunks completed so far (a plain read)."""
        return self._chunks

    @property
    def events_pending(self) -> bool:
        """An event waits for the pacer's thread (its `idle` should return)."""
        return bool(self._events)

    @property
    def ticks(self) -> int:
        """Ticks run so far (a plain read: another thread may be adding to it)."""
        return self._ticks

    def ticks_due_at(self, wall: float) -> int | None:
        """How many ticks the schedule of the run in progress has begun by `wall` (``time.perf_counter``
        s): the drive's clock at the next tick boundary after `wall`. None outside a paced run."""
        if self._step is None:
            return None
        return math.floor((wall - self._start) / self._tick_s) + 1

    def _due_ticks(self, now: float, max_chunks: int = MAX_CATCH_UP_CHUNKS) -> int:
        """How many ticks must have run at wall time `now`: those whose slot has begun (at most
        `max_chunks` chunks more than have run, and not beyond the run's total)."""
        due = math.floor((now - self._start) / self._tick_s) + 1
        due = min(due, self._ticks + max_chunks * self.chunk_ticks)
        return due if self._limit is None else min(due, self._limit)

    def _advance(self, target: int, now: float) -> None:
        """Run the ticks up to `target` at wall time `now` (under the lock), and record the start lateness
        of each chunk they belong to (a chunk run in parts keeps its last part's)."""
        n = target - self._ticks
        if n <= 0 or self._step is None:
            return
        first = self._ticks // self.chunk_ticks
        self._step(n)
        self._ticks += n
        c = self.chunk_ticks
        for j in range(first, -(-self._ticks // c)):
            lateness = now - (self._start + ((j + 1) * c - 1) * self._tick_s)
            self._lateness[j % LATENESS_SAMPLES] = max(lateness, 0.0)

    def _count(self, finish: float) -> None:
        """Decide the overruns of the chunks completed since the last call: chunk j is late if `finish`
        is after the due time of chunk j + 1 (under the lock)."""
        c = self.chunk_ticks
        complete = self._ticks // c
        if complete <= self._counted:
            return
        # chunk j + 1 is due at start + ((j + 2) c - 1) dt: j is late if that is before `finish`
        late_below = (finish - self._start) / (c * self._tick_s) - 2 + 1 / c
        self._overruns += min(max(math.ceil(late_below) - self._counted, 0), complete - self._counted)
        self._chunks = complete
        self._counted = complete

    def stats(self) -> PacingStats:
        held = (
            self._lateness[: min(self._chunks, LATENESS_SAMPLES)] if self.scale is not None else np.zeros(1)
        )
        if held.size == 0:
            held = np.zeros(1)
        return PacingStats(
            ticks=self._ticks,
            wall_s=self._wall,
            chunks=self._chunks,
            overruns=self._overruns,
            lateness_p50_s=float(np.percentile(held, 50)),
            lateness_p99_s=float(np.percentile(held, 99)),
            lateness_max_s=float(held.max()),
        )
