"""Pacing: how drive time relates to wall time.

- ``free``: as fast as the CPU allows;
- ``realtime``: one second of drive time per wall second;
- a factor such as ``0.1``: scaled real time (slow machines, emulated kernels).

The firmware always keeps its fixed steps; pacing only decides when the next chunk of ticks runs. In
paced modes each chunk j of ``chunk_ticks`` ticks is due to start at ``t0 + j * chunk / (rate * scale)``
and must be done by the start of the next: a chunk that finishes later is an *overrun*, and its start
*lateness* (how long after its due time it began) is recorded. A late pacer does not skip ticks; it
catches up.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from .contract.timing import TS_V

LATENESS_SAMPLES = 1 << 20  # chunks whose lateness is kept (at 1 ms chunks: 17 minutes)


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
    def real_time_factor(self) -> float:
        """Drive seconds per wall second."""
        return self.drive_s / self.wall_s if self.wall_s > 0 else float("inf")


class Pacer:
    """Runs a step function in chunks under a pacing mode.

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

    def run(
        self,
        step: Callable[[int], None],
        total_ticks: int | None = None,
        stop: threading.Event | None = None,
        between_chunks: Callable[[], None] | None = None,
    ) -> PacingStats:
        """Call ``step(n)`` chunk after chunk until `total_ticks` ran or `stop` is set.

        `between_chunks` runs after every chunk (e.g. to handle received CAN frames between ticks).
        """
        period = None if self.scale is None else self.chunk_ticks * TS_V / self.scale
        start = time.perf_counter()
        chunk = 0
        while (total_ticks is None or self._ticks < total_ticks) and not (stop is not None and stop.is_set()):
            n = self.chunk_ticks if total_ticks is None else min(self.chunk_ticks, total_ticks - self._ticks)
            if period is not None:
                due = start + chunk * period
                now = time.perf_counter()
                if now < due:
                    time.sleep(due - now)
                    now = time.perf_counter()
                self._lateness[self._chunks % LATENESS_SAMPLES] = now - due
            step(n)
            if between_chunks is not None:
                between_chunks()
            if period is None:
                # free-running: give the interpreter to the host's threads between chunks, as a real
                # drive takes no CPU from its host (else this loop holds it for whole switch intervals)
                time.sleep(0)
            if period is not None and time.perf_counter() > start + (chunk + 1) * period:
                self._overruns += 1
            self._ticks += n
            self._chunks += 1
            chunk += 1
        self._wall += time.perf_counter() - start
        return self.stats()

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
