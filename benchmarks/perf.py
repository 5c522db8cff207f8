"""Performance figures beyond ``benchmarks.run``'s speed table, called from there.

- ``frf_and_fit_time``: host analysis time of a 60 s PRBS capture (FRF estimate, then lead fit, filter
  choice and PI design), on samples from the offline firmware;
- ``long_realtime_run``: peak memory, RSS growth and CPU share of the emulator running in real time with
  the full 4 kHz stream on the virtual bus for a long time (default 10 min), in a subprocess of its own.

``python -m benchmarks.perf --long SECONDS`` is the child of ``long_realtime_run`` (JSON on stdout).
"""

from __future__ import annotations

import argparse
import collections
import json
import math
import os
import resource
import statistics
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from drive_emulator.contract.plant import load_plant
from drive_emulator.contract.stream import (
    COUNTER_MODULO,
    STREAM_SCALE_VELOCITY,
    decode_frames,
    frames_from_messages,
    pack_velocity_frames,
)
from drive_emulator.contract.timing import TS_V
from drive_emulator.firmware import Firmware

# Not ``from benchmarks.run import ROOT``: run.py imports this module, and the cycle would break
# ``python -m benchmarks.run``.
ROOT = Path(__file__).resolve().parent.parent
PLANT_FILE = ROOT / "plants" / "montech-belt.toml"
EDS_FILE = ROOT / "dbc" / "servostar-emu.eds"

CAPTURE_S = 60.0
PRBS_BITS = 12  # 4095-tick (1.02 s) periods: 58 whole ones fill the 60 s, 0.98 Hz resolution
PRBS_AMPLITUDE = 10.0  # rad/s at the velocity command: ~400 velocity quanta, far from any limit
NODE_ID = 1

RSS_EVERY_S = 10.0
PROGRESS_EVERY_S = 60.0
MIB = 1024 * 1024


# ---------------------------------------------------------------------------------- FRF and fit time


def _offline_capture() -> tuple:
    """A 60 s open-loop PRBS measurement on montech, run offline, as the host would receive it.

    Returns
    -------
    capture : tuner_host.procedure.Capture
    kp : float
        The measuring gain, A/(rad/s).
    motor : tuner_host.fit.MotorData
    backup : dict
        The drive's writable parameters before the measurement (what a session backs up).
    simulate_s : float
        Wall time of the offline run, s.
    """
    from tuner_host.fit import MotorData
    from tuner_host.procedure import capture_from_frames
    from tuner_host.session import TuneOptions

    plant = load_plant(PLANT_FILE)
    motor = MotorData.from_plant(plant)
    ticks = round(CAPTURE_S / TS_V)
    firmware = Firmware(plant, recorder_capacity=ticks)
    backup = firmware.params.as_dict(writable_only=True)  # before the measuring settings, as a session
    # The session's measuring gain: the motor-only loop crosses 0 dB at a low frequency.
    kp = 2 * math.pi * TuneOptions().measure_crossover_hz * motor.J / motor.kt
    settings: dict[str, object] = {
        "velocity_loop.Kp": kp,
        "velocity_loop.Tn": 0.0,  # integral off: G = L / Kp
        "excitation.kind": "prbs",
        "excitation.injection": "velocity",
        "excitation.prbs_bits": PRBS_BITS,
        "excitation.prbs_divider": 1,
        "excitation.amplitude": PRBS_AMPLITUDE,
        # the default (60 s) would stop the excitation on the capture's last tick
        "excitation.max_duration_s": CAPTURE_S + 10.0,
    }
    settings.update({f"filter{slot}.type": "off" for slot in range(1, 5)})  # G is measured without filters
    firmware.set_parameters(settings)
    kp = float(firmware.get("velocity_loop.Kp"))  # the value the drive holds, as the session reads back
    firmware.enable()
    start_tick = firmware.status().tick  # what the node reports as the excitation's start tick
    firmware.start_excitation()
    start = time.perf_counter()
    firmware.run(ticks)
    simulate_s = time.perf_counter() - start
    status = firmware.status()
    assert status.state == "enabled" and status.exciting, f"the measurement ended early: {status}"
    signals = firmware.recorder.snapshot()
    assert len(signals) == ticks and int(signals.tick[0]) == start_tick
    # Through the stream's encoding and the host's own windowing: the host analyses 1e-4 rad/s values.
    frames = pack_velocity_frames(signals.tick, signals.e, signals.v)
    capture = capture_from_frames(frames, int(signals.tick[0]), start_tick, firmware.excitation_spec())
    # the regenerated excitation must be the injected one, or the FRF would be timed on misaligned data
    np.testing.assert_array_equal(capture.excitation, signals.excitation[: capture.tick.size])
    return capture, kp, motor, backup, simulate_s


def frf_and_fit_time(repeats: int = 5) -> dict:
    """Host analysis time of a 60 s PRBS capture (240,000 samples at 4 kHz) on the montech plant.

    The capture comes from the offline firmware (no CAN): P-only loop, integral and filters off,
    12-bit PRBS at the velocity command, packed into stream frames and cut into whole periods by
    ``procedure.capture_from_frames``. Timed, each `repeats` times:

    (a) ``procedure.estimate``: the FRF (L, T, coherence) at the excited bins;
    (b) ``procedure.plan_tuning``: lead fit, lag-filter choice, high-frequency filter, PI design.

    Parameters
    ----------
    repeats : int
        Timed runs of each step; the medians are reported.

    Returns
    -------
    dict
        ``samples``, ``periods`` (whole periods in the capture), ``periods_used`` (averaged; the first
        is dropped as transient), ``bins``, ``prbs_bits``, ``capture_s`` (its duration),
        ``simulate_s`` (offline run, wall), ``frf_s_median``, ``frf_s_all``, ``fit_s_median``,
        ``fit_s_all``, ``total_s_median``, ``samples_per_s_frf``, ``coherence_median``,
        ``filter_order``, ``hf_filter``, ``lead_fZ_hz``, ``lead_fP_hz``, ``Kp``, ``Tn_s``.

    Raises
    ------
    AssertionError
        If the analysis result is not sane (so that garbage is never timed).
    """
    from tuner_host.procedure import estimate, plan_tuning

    if repeats < 1:
        raise ValueError(f"repeats must be >= 1 (got {repeats})")
    capture, kp, motor, backup, simulate_s = _offline_capture()
    frf_s, fit_s = [], []
    measurement = plan = None
    for _ in range(repeats):
        start = time.perf_counter()
        measurement = estimate(capture)
        frf_s.append(time.perf_counter() - start)
        start = time.perf_counter()
        plan = plan_tuning(measurement, kp, motor, 1.0, backup, "paper")  # the paper's analysis is timed
        fit_s.append(time.perf_counter() - start)
    assert measurement is not None and plan is not None
    f = measurement.freq_hz
    band = (f >= 10.0) & (f <= 1000.0)  # where the session judges the coherence, too
    coherence = float(np.median(measurement.coherence[band]))
    assert capture.lost == 0 and measurement.samples_filled == 0
    assert measurement.periods_used == capture.periods - 1
    assert coherence > 0.9, f"median coherence 10 Hz..1 kHz {coherence:.3f}"
    paper = plan.analysis
    assert paper is not None
    choice = paper.choice
    assert choice.order in ("lag1", "lag2"), f"filter choice {choice.order}: {choice.reason}"
    assert paper.lead is not None and 50.0 < paper.lead.fZ < 100.0, paper.lead  # f_AR = 74 Hz
    result = plan.result
    assert math.isfinite(result.Kp) and result.Kp > 0 and result.Tn >= 0, result
    frf, fit = statistics.median(frf_s), statistics.median(fit_s)
    return {
        "samples": int(capture.tick.size),
        "periods": capture.periods,
        "periods_used": measurement.periods_used,
        "bins": int(f.size),
        "prbs_bits": PRBS_BITS,
        "capture_s": capture.expected * TS_V,
        "simulate_s": simulate_s,
        "frf_s_median": frf,
        "frf_s_all": frf_s,
        "fit_s_median": fit,
        "fit_s_all": fit_s,
        "total_s_median": frf + fit,
        "samples_per_s_frf": capture.tick.size / frf,
        "coherence_median": coherence,
        "filter_order": paper.choice.order,
        "hf_filter": paper.hf_filter.type if paper.hf_filter is not None else None,
        "lead_fZ_hz": paper.lead.fZ,
        "lead_fP_hz": paper.lead.fP,
        "Kp": result.Kp,
        "Tn_s": result.Tn,
    }


# ---------------------------------------------------------------------------------- long real-time run


def _rss_bytes() -> int:
    """Resident set size of this process now (VmRSS), bytes."""
    with open("/proc/self/status") as status:
        for line in status:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
    raise RuntimeError("no VmRSS in /proc/self/status")


class _StreamCounter:
    """Decodes the velocity stream batch by batch and keeps counts only, so its memory stays flat.

    Ticks are carried across batches from the 14-bit counter (as ``decode_frames`` does within one),
    so ``expected`` counts every tick from the first frame to the last, lost or not.
    """

    def __init__(self, node_id: int) -> None:
        self.node_id = node_id
        self.received = 0
        self.first_tick: int | None = None
        self.last_tick: int | None = None

    def add(self, messages: list) -> None:
        data = frames_from_messages(messages, self.node_id)
        if data.shape[0] == 0:
            return
        first = None
        if self.last_tick is not None:
            counter = (int(data[0, 0]) | int(data[0, 1]) << 8) & (COUNTER_MODULO - 1)
            first = self.last_tick + ((counter - self.last_tick) % COUNTER_MODULO or COUNTER_MODULO)
        decoded = decode_frames(data, STREAM_SCALE_VELOCITY, first_tick=first)
        if self.first_tick is None:
            self.first_tick = int(decoded.tick[0])
        self.last_tick = int(decoded.tick[-1])
        self.received += len(decoded)

    @property
    def expected(self) -> int:
        return 0 if self.first_tick is None else self.last_tick - self.first_tick + 1


def _long_run_child(duration_s: float, progress_every_s: float = PROGRESS_EVERY_S) -> dict:
    """The body of ``long_realtime_run``, in the child process (see there for the keys)."""
    import uuid

    import can
    import canopen

    from drive_emulator.emulator import DriveEmulator

    channel = f"perf-{uuid.uuid4().hex}"
    drive_bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    receiver_bus = can.Bus(interface="virtual", channel=channel)
    counter = _StreamCounter(NODE_ID)
    stop = threading.Event()
    receiver_cpu = [0.0]  # the receiver thread's thread_time, updated as it goes
    receiver_error: list[BaseException] = []
    cob_id = 0x280 + NODE_ID

    def receive() -> None:
        start = time.thread_time()
        batch: list[can.Message] = []
        try:
            while not stop.is_set():
                message = receiver_bus.recv(0.05)
                if message is not None and message.arbitration_id == cob_id:
                    batch.append(message)
                # decode in batches (numpy pays off), then drop them: memory does not grow with the run
                if len(batch) >= 400 or (message is None and batch):
                    counter.add(batch)
                    batch = []
                receiver_cpu[0] = time.thread_time() - start
            counter.add(batch)
        except BaseException as error:  # noqa: BLE001 - reported by the main thread
            receiver_error.append(error)
        receiver_cpu[0] = time.thread_time() - start

    def say(text: str) -> None:
        print(f"[perf long {time.perf_counter() - wall0:6.0f} s] {text}", file=sys.stderr, flush=True)

    drive = DriveEmulator.from_plant_file(PLANT_FILE, NODE_ID)
    drive.param_file = None  # the benchmark stores nothing
    network = canopen.Network()
    network.connect(interface="virtual", channel=channel)
    wall0 = time.perf_counter()
    samples: list[tuple[float, float]] = []  # (s since the stream started, RSS MiB)
    try:
        drive.start(drive_bus, pacing="realtime")
        node = network.add_node(NODE_ID, str(EDS_FILE))
        thread = threading.Thread(target=receive, name="perf-receiver", daemon=True)
        thread.start()
        node.nmt.state = "OPERATIONAL"
        node.sdo["stream"]["enable"].raw = 1
        wall0, cpu0, receiver0 = time.perf_counter(), time.process_time(), receiver_cpu[0]
        # the first sample after a warm-up (compiled loop, buffers and queues filled) is the baseline
        next_sample = min(RSS_EVERY_S, duration_s / 4)
        next_progress = progress_every_s
        while True:
            elapsed = time.perf_counter() - wall0
            if elapsed >= duration_s:
                break
            time.sleep(max(0.0, min(next_sample, next_progress, duration_s) - elapsed))
            elapsed = time.perf_counter() - wall0
            if elapsed >= next_sample:
                samples.append((elapsed, _rss_bytes() / MIB))
                next_sample += RSS_EVERY_S
            if elapsed >= next_progress:
                stats = drive.pacing_stats
                share = (time.process_time() - cpu0 - (receiver_cpu[0] - receiver0)) / elapsed
                say(
                    f"of {duration_s:g} s: RSS {_rss_bytes() / MIB:.1f} MiB, frames {counter.received}"
                    f"/{counter.expected}, overruns {stats.overruns if stats else '?'}, "
                    f"emulator CPU {share * 100:.0f} %"
                )
                next_progress += progress_every_s
            if receiver_error or not thread.is_alive():
                raise RuntimeError("the receiver thread stopped") from (receiver_error or [None])[0]
        node.sdo["stream"]["enable"].raw = 0
        wall = time.perf_counter() - wall0
        cpu = time.process_time() - cpu0
        receiver = receiver_cpu[0] - receiver0
        samples.append((wall, _rss_bytes() / MIB))
        time.sleep(0.2)  # the frames still queued reach the receiver
        stats = drive.pacing_stats
        sent = drive.node.frames_sent
        full = drive.node.frames_lost
    finally:
        stop.set()
        drive.stop()
        network.disconnect()
        receiver_bus.shutdown()
        drive_bus.shutdown()
    thread.join(5.0)
    if receiver_error:
        raise RuntimeError("the receiver failed") from receiver_error[0]
    rss_start, rss_end = samples[0][1], samples[-1][1]
    return {
        "duration_s": wall,
        "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,  # KiB on Linux
        "rss_start_mib": rss_start,
        "rss_start_at_s": samples[0][0],
        "rss_end_mib": rss_end,
        "rss_growth_mib": rss_end - rss_start,
        "rss_samples": samples,
        "emulator_cpu_share": (cpu - receiver) / wall,
        "receiver_cpu_share": receiver / wall,
        "stream_frames_received": counter.received,
        "stream_frames_expected": counter.expected,
        "lost_by_counter": counter.expected - counter.received,
        "frames_sent_all_kinds": sent,
        "send_buffer_full": full,
        "overruns": stats.overruns if stats else None,
        "chunks": stats.chunks if stats else None,
        "ticks": stats.ticks if stats else None,
        "lateness_p99_ms": stats.lateness_p99_s * 1e3 if stats else None,
    }


def long_realtime_run(duration_s: float = 600.0, progress: Callable[[str], None] | None = None) -> dict:
    """Peak memory, RSS growth and CPU share of the emulator in real time with the full 4 kHz stream.

    The montech drive runs paced in real time on a python-can virtual bus, streaming every tick; a
    receiver thread decodes the frames in batches and keeps counts only (its memory does not grow).
    It all runs in a fresh ``python -m benchmarks.perf --long`` subprocess, so that the peak RSS
    (``ru_maxrss``) is this run's alone. The child prints a progress line to stderr about once a minute.

    Parameters
    ----------
    duration_s : float
        Stream time, s.
    progress : callable, optional
        Called with each progress line of the child; None: the lines go to this process's stderr.

    Returns
    -------
    dict
        ``duration_s`` (wall, stream on), ``peak_rss_mib``, ``rss_start_mib`` (after a warm-up of
        ``rss_start_at_s``), ``rss_end_mib``, ``rss_growth_mib``, ``rss_samples`` ([s, MiB] about every
        10 s), ``emulator_cpu_share`` (process CPU minus the receiver thread's, per wall second; the
        host's canopen notifier is included), ``receiver_cpu_share``, ``stream_frames_received``,
        ``stream_frames_expected`` (ticks from the first frame to the last, by the counter),
        ``lost_by_counter``, ``frames_sent_all_kinds``, ``send_buffer_full``, ``overruns``, ``chunks``,
        ``ticks``, ``lateness_p99_ms``.

    Raises
    ------
    RuntimeError
        If the child fails.
    """
    command = [sys.executable, "-m", "benchmarks.perf", "--long", repr(float(duration_s))]
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(ROOT), env.get("PYTHONPATH")]))
    tail: collections.deque[str] = collections.deque(maxlen=20)  # for the error message
    with subprocess.Popen(
        command,
        cwd=ROOT,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE if progress is not None else None,
        text=True,
    ) as child:
        if progress is not None:
            assert child.stderr is not None
            for line in child.stderr:  # the child writes stdout only at its end: no deadlock
                tail.append(line.rstrip("\n"))
                progress(line.rstrip("\n"))
        out, _ = child.communicate(timeout=duration_s + 120.0)
    if child.returncode != 0:
        detail = "\n".join(tail) if tail else "(its stderr is above)"
        raise RuntimeError(f"the long run failed with exit code {child.returncode}:\n{detail}")
    return json.loads(out.strip().splitlines()[-1])


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--long", type=float, metavar="SECONDS", help="the long real-time run (child)")
    parser.add_argument("--frf", type=int, metavar="REPEATS", help="time the FRF and the fit")
    args = parser.parse_args()
    if args.long is None and args.frf is None:
        parser.error("give --long SECONDS or --frf REPEATS")
    result = _long_run_child(args.long) if args.long is not None else frf_and_fit_time(args.frf)
    print(json.dumps(result, default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
