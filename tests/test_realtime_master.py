"""Real time with a master: the pacer's accounting of late chunks, the SYNC answer timer, and the run of
``benchmarks.master``: the emulator in its own process (``drive-emulator run`` on a python-can-remote hub
on 127.0.0.1), a stock canopen CSP master at 1 ms SYNC in this one, stream on.

The run is a wall-clock test with three processes on the machine's cores: it is marked ``realtime`` and
runs alone with ``make test-realtime``, not in ``make test``: on this project's 2-core machine about one
SYNC a minute is still answered late by more than one tick (README, "Real time with a CANopen master").
"""

from __future__ import annotations

import math
import threading
import time

import numpy as np
import pytest

from drive_emulator.contract.timing import TS_V
from drive_emulator.emulator import SyncTimer
from drive_emulator.pacing import MAX_CATCH_UP_CHUNKS, Pacer

CHUNK_S = 4 * TS_V  # 1 ms


def _stalling_step(stall_at: dict[int, float]):
    """A step that sleeps `stall_at[call]` s at the given calls (a process held up) and counts its ticks."""
    calls: list[int] = []

    def step(n: int) -> None:
        calls.append(n)
        pause = stall_at.get(len(calls) - 1)
        if pause:
            time.sleep(pause)

    return step, calls


def test_an_on_time_pacer_counts_no_late_chunk() -> None:
    step, calls = _stalling_step({})
    stats = Pacer(1.0, chunk_ticks=4).run(step, total_ticks=400)
    assert stats.ticks == 400 and stats.chunks == 100 and sum(calls) == 400
    assert stats.late_share == stats.overruns / stats.chunks


def test_a_stall_makes_the_chunks_it_covers_late_and_the_pacer_catches_up() -> None:
    """A 20.5 ms stall in chunk 10: chunk 10 and the 20 chunks due during it are late, each counted
    (the definition of today's pacing stats: finished after the due start of the next chunk); the
    pacer then runs the ticks already due, at most MAX_CATCH_UP_CHUNKS chunks per step."""
    step, calls = _stalling_step({10: 0.0205})
    stats = Pacer(1.0, chunk_ticks=4).run(step, total_ticks=4 * 100)
    assert stats.ticks == 400 and stats.chunks == 100 and sum(calls) == 400
    assert calls[11] == 4 * MAX_CATCH_UP_CHUNKS  # behind: the next step is as long as allowed
    assert 20 <= stats.overruns <= 40  # 20 from the stall; a loaded machine adds some
    assert stats.lateness_max_s >= 0.0195
    d = stats.as_dict()
    assert d["overruns"] == stats.overruns and d["late_share"] == pytest.approx(stats.overruns / 100)


def test_an_event_runs_at_the_boundary_after_its_arrival_even_when_the_pacer_is_chunks_behind() -> None:
    """`at_boundary` (a SYNC's arrival) hands the event to the pacer's thread, which brings the clock to
    the tick boundary after the arrival in one step (up to SYNC_CATCH_UP_CHUNKS chunks), though its own
    steps take one chunk at a time, and calls the event there."""
    pacer = Pacer(1.0, chunk_ticks=4)
    ran = [0]
    hold = threading.Event()
    seen: list[tuple[int, int, str]] = []

    def step(n: int) -> None:
        ran[0] += n

    def serve() -> None:
        if ran[0] == 4:
            hold.wait(0.02)  # the pacer stalls after its first chunk (outside its lock), as a held-up process

    thread = threading.Thread(target=pacer.run, args=(step, 4 * 60), kwargs={"between_chunks": serve})
    thread.start()
    try:
        time.sleep(0.008)  # about 32 ticks due, 4 run
        arrival = time.perf_counter()
        due = pacer.ticks_due_at(arrival)
        queued = pacer.at_boundary(
            arrival, lambda late, next_boundary: seen.append((late, ran[0], threading.current_thread().name))
        )
        hold.set()
        thread.join(10)
    finally:
        hold.set()
    assert queued and due is not None and due >= 4 * 8
    assert seen == [(0, due, thread.name)]  # at its boundary, in the pacer's thread


def test_chunks_an_event_completes_keep_their_lateness() -> None:
    """A pacer held up 20 ms, then an event before its own step: the chunks the event runs are late by
    their own due times, as if the pacer had run them."""
    pacer = Pacer(1.0, chunk_ticks=4)
    ran = [0]

    def step(n: int) -> None:
        ran[0] += n

    def serve() -> None:
        if ran[0] == 4:
            time.sleep(0.02)  # held up after the first chunk
            pacer.at_boundary(time.perf_counter(), lambda tick, next_boundary: None)

    stats = pacer.run(step, 4 * 60, between_chunks=serve)
    assert stats.lateness_max_s >= 0.018, stats
    assert 18 <= stats.overruns <= 40, stats


def test_events_outside_a_paced_run_are_not_queued() -> None:
    assert not Pacer(1.0).at_boundary(
        time.perf_counter(), lambda tick, next_boundary: None
    )  # no run in progress
    pacer = Pacer(None, chunk_ticks=4)
    refused = []
    pacer.run(lambda n: refused.append(pacer.at_boundary(time.perf_counter(), lambda tick: None)), 40)
    assert refused and not any(refused)  # free-running: the caller answers itself


def test_catch_up_steps_are_bounded() -> None:
    step, calls = _stalling_step({1: 0.060})
    stats = Pacer(1.0, chunk_ticks=4).run(step, total_ticks=4 * 120)
    assert max(calls) == 4 * MAX_CATCH_UP_CHUNKS
    assert stats.ticks == 480 and stats.chunks == 120
    assert stats.overruns >= 60


def test_no_tick_runs_before_its_slot_and_events_run_at_the_next_boundary() -> None:
    """Tick k's wall slot begins at start + k dt: a chunk runs when its last tick's slot has begun, never
    earlier, and an event handed over by another thread (as at a SYNC's arrival) runs with the drive's
    clock at the tick boundary that followed its arrival (one tick later at most, when the pacer's own
    chunk came due between the arrival and the hand-over)."""
    pacer = Pacer(1.0, chunk_ticks=4)
    steps: list[tuple[float, int]] = []  # (wall time after the step, ticks run by then)
    ran = [0]

    def step(n: int) -> None:
        ran[0] += n
        steps.append((time.perf_counter(), ran[0]))

    events: list[int] = []  # ticks after the boundary that followed the arrival, when the event ran
    thread = threading.Thread(target=pacer.run, args=(step, 4 * 300))
    thread.start()
    try:
        time.sleep(0.005)
        for k in range(60):
            time.sleep(0.0013 + 0.0001 * (k % 7))
            pacer.at_boundary(time.perf_counter(), lambda late, next_boundary: events.append(late))
    finally:
        thread.join(10)
    start = pacer._start
    for wall, ticks in steps:
        assert ticks <= math.floor((wall - start) / TS_V) + 1  # no tick before its slot
    assert len(events) == 60
    late = events
    assert all(0 <= d <= 1 for d in late), late
    assert late.count(0) >= 50, late
    assert sum(n for n in np.diff([0] + [t for _, t in steps]) if 0 < n < 4) > 0, "no event ran a part-chunk"
    assert pacer.stats().ticks == 4 * 300 and pacer.stats().chunks == 300


def test_free_running_has_no_lateness() -> None:
    step, _ = _stalling_step({})
    stats = Pacer(None, chunk_ticks=40).run(step, total_ticks=4000)
    assert stats.overruns == 0 and stats.lateness_max_s == 0 and stats.chunks == 100


def test_sync_timer_counts_answers_later_than_one_tick() -> None:
    timer = SyncTimer(capacity=16)
    for answer_s, ticks_late, delivery_s in ((50e-6, 0, 1e-4), (249e-6, 0, None), (251e-6, 1, 3e-4)):
        timer.record(answer_s, ticks_late, delivery_s)
    timer.record(0.6e-3, 2, beyond_a_tick=True)
    timer.record(2e-3, 7, 2e-4, beyond_a_tick=True)
    summary = timer.summary()
    assert summary["syncs"] == 5 and summary["late"] == 3 and summary["late_beyond_a_tick"] == 2
    assert summary["max_us"] == pytest.approx(2000.0)
    assert summary["ticks_histogram"] == [2, 1, 1, 0, 1]  # within 1, 2, 3, 4, more than 4 ticks
    assert summary["drive_ticks_late_max"] == 7
    assert summary["drive_ticks_late_histogram"] == [2, 1, 1, 0, 1]
    assert summary["delivery_p50_us"] == pytest.approx(200.0)  # of the three measured
    assert summary["delivery_max_us"] == pytest.approx(300.0)


@pytest.mark.realtime  # a wall-clock test of three processes, alone: make test-realtime
def test_csp_master_in_its_own_process_keeps_real_time(tmp_path) -> None:
    """10 s of CSP at 1 ms SYNC with the stream on: at most 0.1 % late chunks, no SYNC answered later than
    one velocity tick, no frame lost, every SYNC answered by its TPDO."""
    from benchmarks.master import LATE_CHUNKS_MAX, SYNC_LATE_TICKS_MAX, bench_row, run

    result = run(10.0, decimation=2, log=lambda line: None, workdir=tmp_path)
    row = " ".join(bench_row(result))
    master = result["master"]
    assert master["finished"] and not master["drive_fault"], row
    assert result["emulator_exit_code"] == 0, (tmp_path / "emulator.err").read_text()[-2000:]
    assert result["frames_lost"] == 0, row
    assert result["late_chunk_share"] <= LATE_CHUNKS_MAX, row
    assert result["syncs_late_beyond_a_tick"] == 0, row
    assert result["sync_drive_ticks_late_max"] <= SYNC_LATE_TICKS_MAX, row
    assert master["tpdo4_received"] >= 0.99 * result["syncs_answered"], row
