"""Real time with a master: the emulator in its own process, a stock CANopen CSP master in another.

``python -m benchmarks.master [--duration 60]`` starts a python-can-remote hub on 127.0.0.1 (the
cross-process bus of machines without vcan) and ``drive-emulator run`` on it in real time (SCHED_FIFO
priority ``EMULATOR_RT_PRIORITY`` where this process may give it: ``--realtime-priority``), then runs the
master in this process with nothing of ours in between: canopen's ``BaseNode402`` on the committed
EDS configures the PDOs in PRE-OPERATIONAL (TPDO1 statusword + mode display + velocity actual, event
10 ms; TPDO4 position actual 0x6064 + following error 0x60F4 at every SYNC; RPDO1 controlword + mode;
RPDO2 target position 0x607A, applied at the next SYNC), sets 0x1006 = 1000 us, switches the stream on
(``--decimation``, default 2: the full 4 kHz stream, 54 % of the bus, and a TPDO at every 1 ms SYNC
would take 68 % of it, over the drive's 60 % rule), enables the drive in cyclic synchronous position
(mode 8) and starts the SYNC producer at 1 ms (``network.sync.start(0.001)``). In answer to each TPDO4
the master sends the next target of a motion profile (jerk-limited moves back and forth,
``contract.profile``) by RPDO2, and reads position actual and following error from that TPDO.

``--interface socketcan --channel vcan0`` runs the same on a real SocketCAN bus (no hub; the VM check of
``.ci/socketcan`` does); ``--pacing`` scales the drive's time there, and the SYNC period with it.

What is measured, over the run (the stream, SYNC and profile on):

- late chunks: the emulator's ``PacingStats`` (``drive-emulator run --stats-json``): chunks of 4 velocity
  ticks (1 ms) that finished after the due start of the next one, as a share of all chunks;
- SYNC answers (``emulator.SyncTimer`` and the drive's PDO statistics 0x2150): the firmware thread reads
  each SYNC and answers it at the next tick boundary; a SYNC is answered late by more than one velocity
  tick when its TPDOs reach the bus after the boundary one tick after that one (the limit); also the
  answers that took longer than 250 us from the read (stricter), the distribution of the answer times,
  the drive time at which each SYNC took effect, and the frames' delivery from the hub to the drive;
- frames lost: the drive's count (0x2120 sub 5) and the stream ticks missing at the master by the
  frames' tick counter; the TPDO4 answers received against the SYNCs the drive handled;
- the following error (peak, RMS) the drive reported by TPDO4 during the moves.

Prints one bench row and the JSON of the figures (``--json FILE`` writes it).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
NODE_ID = 1
INC_RAD = 2 * math.pi / 2**20  # one position increment (0x607A, 0x6064, 0x60F4)
SYNC_PERIOD_S = 0.001
LATE_CHUNKS_MAX = 0.001  # the limits: late chunks <= 0.1 % ...
SYNC_LATE_TICKS_MAX = 1  # ... and no SYNC answered later than one velocity tick
MOVE_RAD = 3.0  # each move of the profile, back and forth
MOVE_V, MOVE_A, MOVE_J = 20.0, 400.0, 20000.0  # rad/s, rad/s^2, rad/s^3
DWELL_S = 0.2  # at rest between two moves
STREAM_COB = 0x280 + NODE_ID
EMULATOR_RT_PRIORITY = 50  # SCHED_FIFO for the drive's threads, where permitted (``--realtime-priority``)
ENV = {**os.environ, "PYTHONUNBUFFERED": "1"}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_for(predicate: Callable[[], object], timeout: float, interval: float = 0.01) -> bool:
    end = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > end:
            return False
        time.sleep(interval)
    return True


def _stop(process: subprocess.Popen, grace_s: float = 15.0) -> int:
    if process.poll() is None:
        process.send_signal(signal.SIGINT)
        try:
            process.wait(grace_s)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait(10)
    return process.returncode


@contextlib.contextmanager
def emulator_process(
    workdir: Path,
    interface: str | None,
    channel: str | None,
    pacing: str = "realtime",
    program: tuple[str, ...] = ("-m", "drive_emulator"),
    start_timeout_s: float = 120.0,
    realtime_priority: int = 0,
    drive_cpus: tuple[int, ...] = (),
    host_cpus: tuple[int, ...] = (),
) -> Iterator[tuple[str, str, subprocess.Popen, dict[str, int]]]:
    """``drive-emulator run`` in a process of its own (and, without `interface`, a python-can-remote hub
    on 127.0.0.1 for it); yields (interface, channel, the drive's Popen, {"emulator": pid, "hub": pid}).
    Its ``--stats-json`` goes to ``workdir / "emulator.json"`` when it is stopped (SIGINT), its stderr to
    ``emulator.err``."""
    processes: list[subprocess.Popen] = []
    try:
        if interface is None:
            port = _free_port()
            hub = ["-m", "can_remote", "-i", "virtual", "-c", f"hub{port}"]
            hub += ["-H", "127.0.0.1", "-p", str(port)]  # loopback only
            processes.append(
                subprocess.Popen(
                    [sys.executable, *hub], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=ENV
                )
            )
            if host_cpus:  # the hub beside the master, away from the drive's core
                os.sched_setaffinity(processes[-1].pid, host_cpus)
            interface, channel = "remote", f"ws://127.0.0.1:{port}/"
            time.sleep(1.5)
        assert channel is not None
        command = [
            *program,
            *("run", "--interface", interface, "--channel", channel),
            *("--pacing", pacing, "--param-file", str(workdir / "params.json")),
            *("--stats-json", str(workdir / "emulator.json")),
            *(("--realtime-priority", str(realtime_priority)) if realtime_priority else ()),
            *(("--cpus", ",".join(map(str, drive_cpus))) if drive_cpus else ()),
        ]
        err_path = workdir / "emulator.err"
        with err_path.open("w") as err:  # a file: its status lines never fill a pipe
            drive = subprocess.Popen(
                [sys.executable, *command], stdout=subprocess.DEVNULL, stderr=err, env=ENV, cwd=ROOT
            )
        processes.append(drive)
        started = lambda: "Ctrl-C stops" in err_path.read_text() or drive.poll() is not None  # noqa: E731
        if not _wait_for(started, start_timeout_s, 0.1):
            raise RuntimeError(f"the emulator did not start: {err_path.read_text()[-2000:]}")
        if drive.poll() is not None:
            raise RuntimeError(f"the emulator exited: {err_path.read_text()[-2000:]}")
        pids = {"emulator": drive.pid} | ({"hub": processes[0].pid} if len(processes) == 2 else {})
        yield interface, channel, drive, pids
    finally:
        for process in reversed(processes):
            _stop(process)


def default_realtime_priority() -> int:
    """``EMULATOR_RT_PRIORITY`` where this process may use SCHED_FIFO (root, or RLIMIT_RTPRIO allows it),
    else 0 (the normal policy)."""
    import resource

    if not hasattr(os, "sched_setscheduler"):
        return 0
    soft = resource.getrlimit(resource.RLIMIT_RTPRIO)[0]
    allowed = os.geteuid() == 0 or soft == resource.RLIM_INFINITY or soft >= EMULATOR_RT_PRIORITY
    return EMULATOR_RT_PRIORITY if allowed else 0


def cpu_split() -> tuple[tuple[int, ...], tuple[int, ...]]:
    """(the drive's CPU, the hub's and the master's CPUs): the last CPU this process may use for the
    drive, the others for the rest; ((), ()) on a single CPU or without sched_setaffinity."""
    if not hasattr(os, "sched_getaffinity"):
        return (), ()
    cpus = sorted(os.sched_getaffinity(0))
    return ((cpus[-1],), tuple(cpus[:-1])) if len(cpus) >= 2 else ((), ())


def profile_targets(start_rad: float, n_cycles: int, period_s: float) -> np.ndarray:
    """Targets (increments) for `n_cycles` SYNC periods: jerk-limited moves of ``MOVE_RAD`` back and
    forth from `start_rad`, with ``DWELL_S`` at rest between them."""
    from drive_emulator.contract.profile import plan_move, sample_profile

    out = np.empty(n_cycles)
    k, position, sign = 0, start_rad, 1.0
    while k < n_cycles:
        plan = plan_move(position, 0.0, 0.0, position + sign * MOVE_RAD, MOVE_V, MOVE_A, MOVE_A, MOVE_J)
        n = int(math.ceil((plan.duration + DWELL_S) / period_s))
        times = np.arange(n) * period_s
        out[k : k + n] = sample_profile(plan, times)[0][: n_cycles - k]
        k += n
        position += sign * MOVE_RAD
        sign = -sign
    return np.round(out / INC_RAD).astype(np.int64)


def configure_pdos(node) -> None:
    """The master's PDO set, written in PRE-OPERATIONAL with the stock API (disable, map, enable, save)."""
    node.tpdo.read()
    node.rpdo.read()
    tpdo1 = node.tpdo[1]
    tpdo1.clear()
    for index in (0x6041, 0x6061, 0x606C):
        tpdo1.add_variable(index)
    tpdo1.trans_type = 255
    tpdo1.event_timer = 10
    tpdo1.enabled = True
    tpdo4 = node.tpdo[4]
    tpdo4.clear()
    tpdo4.add_variable(0x6064)
    tpdo4.add_variable(0x60F4)
    tpdo4.trans_type = 1
    tpdo4.enabled = True
    rpdo1 = node.rpdo[1]
    rpdo1.clear()
    rpdo1.add_variable(0x6040)
    rpdo1.add_variable(0x6060)
    rpdo1.trans_type = 255
    rpdo1.enabled = True
    rpdo2 = node.rpdo[2]
    rpdo2.clear()
    rpdo2.add_variable(0x607A)
    rpdo2.trans_type = 1
    rpdo2.enabled = True
    node.tpdo.save()
    node.rpdo.save()


class StreamCounter:
    """Stream frames of node 1 received by the master and the ticks missing by their 14-bit counter."""

    def __init__(self, decimation: int) -> None:
        self.decimation = decimation
        self.received = 0
        self.missing = 0
        self._last: int | None = None

    def __call__(self, can_id: int, data: bytes, timestamp: float) -> None:
        if len(data) != 8:
            return
        counter = (data[0] | data[1] << 8) & 0x3FFF
        if self._last is not None:
            advance = (counter - self._last) % 0x4000
            if advance != self.decimation:
                self.missing += max(advance // self.decimation - 1, 1)
        self._last = counter
        self.received += 1


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of process `pid` so far, s (Linux /proc)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def csp_master(
    interface: str,
    channel: str,
    duration_s: float,
    decimation: int = 2,
    scale: float = 1.0,
    log: Callable[[str], None] = lambda line: None,
    pids: dict[str, int] | None = None,
) -> dict:
    """Run the CSP master against node 1 on (`interface`, `channel`) for `duration_s` of SYNCs; return
    the master's figures (see the module). `scale`: the drive's pacing factor (SYNC period 1 ms / scale of
    wall time, the drive's 1 ms)."""
    import canopen

    from drive_emulator.contract.resources import EDS_FILE

    period_wall = SYNC_PERIOD_S / scale
    network = canopen.Network()
    network.connect(interface=interface, channel=channel)
    syncing = False
    try:
        node = canopen.BaseNode402(NODE_ID, str(EDS_FILE))
        network.add_node(node)
        node.sdo.RESPONSE_TIMEOUT = max(5.0, 0.2 / scale)
        if scale < 1.0:  # canopen's 402 timeouts are wall time: the drive's time runs slower
            for name in ("RESET_FAULT", "SWITCH_OP_MODE", "SWITCH_STATE_FINAL", "SWITCH_STATE_SINGLE"):
                setattr(node, f"TIMEOUT_{name}", getattr(node, f"TIMEOUT_{name}") / scale)
            node.TIMEOUT_CHECK_TPDO = max(node.TIMEOUT_CHECK_TPDO, 0.05 / scale)  # 5 TPDO1 event periods
        node.nmt.state = "PRE-OPERATIONAL"
        if not _wait_for(lambda: node.nmt.state == "PRE-OPERATIONAL", 10.0 / scale):
            raise RuntimeError("no heartbeat from node 1")
        configure_pdos(node)
        node.sdo[0x1006].raw = round(SYNC_PERIOD_S * 1e6)  # the drive's interpolation period, us
        node.sdo["stream"]["decimation"].raw = decimation
        node.nmt.state = "OPERATIONAL"
        time.sleep(0.1 / scale)
        node.setup_402_state_machine(read_pdos=True)
        node.rpdo[1]["Modes of operation"].raw = node.sdo[0x6061].raw
        node.rpdo[1].transmit()
        node.state = "OPERATION ENABLED"
        node.sdo[0x6065].raw = round(1.0 / INC_RAD)  # following-error window: wide, no fault expected
        node.sdo[0x2001]["Kv"].raw = 20.0  # position gain 1/s
        start = node.sdo[0x6064].raw
        node.rpdo[2]["Target position"].raw = start
        node.rpdo[2].transmit()
        node.op_mode = "CYCLIC SYNCHRONOUS POSITION"
        n_cycles = int(round(duration_s / SYNC_PERIOD_S))
        targets = profile_targets(start * INC_RAD, n_cycles, SYNC_PERIOD_S)
        stream = StreamCounter(decimation)
        network.subscribe(STREAM_COB, stream)
        arrivals = np.zeros(n_cycles + 1000)
        following = np.zeros(n_cycles + 1000)
        count = [0]
        done = threading.Event()

        def on_tpdo4(pdo) -> None:  # each SYNC: read the feedback, send the next target
            k = count[0]
            if k < arrivals.size:
                arrivals[k] = time.monotonic()
                following[k] = pdo["Following error actual value"].raw
            node.rpdo[2]["Target position"].raw = int(targets[min(k, n_cycles - 1)])
            node.rpdo[2].transmit()
            count[0] = k + 1
            if k + 1 >= n_cycles:
                done.set()

        node.tpdo[4].add_callback(on_tpdo4)
        node.sdo[0x2150][1].raw = 0  # reset the drive's SYNC / PDO statistics
        node.sdo["stream"]["enable"].raw = 1
        log(f"CSP at {SYNC_PERIOD_S * 1e3:g} ms SYNC, stream decimation {decimation}, {duration_s:g} s ...")
        watched = {**(pids or {}), "master": os.getpid()}
        cpu0 = {name: cpu_seconds(pid) for name, pid in watched.items()}
        t0 = time.monotonic()
        network.sync.start(period_wall)
        syncing = True
        finished = done.wait(duration_s / scale * 1.5 + 10.0)
        network.sync.stop()  # once: python-can-remote's hub drops a client that stops a task twice
        syncing = False
        wall_s = time.monotonic() - t0
        cpu_share = {name: (cpu_seconds(pid) - cpu0[name]) / wall_s for name, pid in watched.items()}
        time.sleep(0.05 / scale)
        teardown_error = None
        try:  # the figures come from the emulator's --stats-json; these SDOs only end the run cleanly
            node.sdo.RESPONSE_TIMEOUT = max(30.0, 0.5 / scale)  # behind a backlog on a loaded machine
            node.sdo["stream"]["enable"].raw = 0
            fault_bits = int(node.sdo[0x6041].raw) & 0x08
            node.state = "SWITCH ON DISABLED"
            node.nmt.state = "PRE-OPERATIONAL"
        except Exception as error:  # noqa: BLE001 - reported in the figures
            teardown_error, fault_bits = repr(error), 0
    finally:
        if syncing:
            with contextlib.suppress(Exception):
                network.sync.stop()
        network.disconnect()
    n = min(count[0], arrivals.size)
    gaps = np.diff(arrivals[:n]) if n > 1 else np.zeros(1)
    fe = following[:n] * INC_RAD
    return {
        "finished": finished,
        "sync_period_s": SYNC_PERIOD_S,
        "wall_s": wall_s,
        "cpu_share": cpu_share,
        "tpdo4_received": n,
        "tpdo4_gap_max_ms": float(gaps.max() * 1e3 * scale),
        "following_error_peak_rad": float(np.max(np.abs(fe))) if n else float("nan"),
        "following_error_rms_rad": float(np.sqrt(np.mean(fe**2))) if n else float("nan"),
        "stream_received": stream.received,
        "stream_missing_by_counter": stream.missing,
        "drive_fault": bool(fault_bits),
        "teardown_error": teardown_error,
    }


def run(
    duration_s: float = 60.0,
    decimation: int = 2,
    interface: str | None = None,
    channel: str | None = None,
    pacing: str = "realtime",
    log: Callable[[str], None] = print,
    workdir: Path | None = None,
    program: tuple[str, ...] = ("-m", "drive_emulator"),
    start_timeout_s: float = 120.0,
    realtime_priority: int | None = None,
) -> dict:
    """The whole measurement: the emulator (and the hub) as processes, the master here; the figures.
    `workdir` keeps the emulator's stderr and stats (default: a temporary folder)."""
    scale = 1.0 if pacing == "realtime" else float(pacing)
    if realtime_priority is None:  # scaled pacing (the VM check) leaves the drive idle most of the time
        realtime_priority = default_realtime_priority() if pacing == "realtime" else 0
    drive_cpus, host_cpus = cpu_split() if realtime_priority else ((), ())
    with contextlib.ExitStack() as stack:
        if workdir is None:
            workdir = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="master-bench-")))
        workdir.mkdir(parents=True, exist_ok=True)
        spawned = emulator_process(
            workdir,
            interface,
            channel,
            pacing,
            program,
            start_timeout_s,
            realtime_priority,
            drive_cpus,
            host_cpus,
        )

        with spawned as (iface, chan, drive, pids):
            if host_cpus:  # the master beside the hub (after the drive started: it inherits the mask)
                stack.callback(os.sched_setaffinity, 0, os.sched_getaffinity(0))
                os.sched_setaffinity(0, host_cpus)
            master = csp_master(iface, chan, duration_s, decimation, scale, log, pids)
            rc = _stop(drive)
        stats_path = workdir / "emulator.json"
        if not stats_path.exists():
            raise RuntimeError(
                f"the emulator wrote no --stats-json (exit code {rc}): "
                f"{(workdir / 'emulator.err').read_text()[-2000:]}"
            )
        emulator = json.loads(stats_path.read_text())
    pacing_stats, sync = emulator["pacing"], emulator["sync"]
    node = emulator["nodes"][str(NODE_ID)]
    stats = node["pdo"]  # 0x2150, as the drive counted at its exit
    result = {
        "duration_s": duration_s,
        "transport": "python-can-remote hub on 127.0.0.1" if interface is None else f"{interface}:{channel}",
        "pacing": pacing,
        "stream_decimation": decimation,
        "realtime_priority": realtime_priority,
        "drive_cpus": list(drive_cpus),
        "host_cpus": list(host_cpus),
        "emulator_exit_code": rc,
        "late_chunks": pacing_stats["overruns"],
        "chunks": pacing_stats["chunks"],
        "late_chunk_share": pacing_stats["late_share"],
        "lateness_p99_ms": pacing_stats["lateness_p99_s"] * 1e3,
        "lateness_max_ms": pacing_stats["lateness_max_s"] * 1e3,
        "syncs_answered": stats["syncs_received"],
        "syncs_late": stats["syncs_late"],
        "sync_latency_max_us": round(stats["sync_latency_max_s"] * 1e6),
        "sync_tick_lag_max": stats["sync_tick_lag_max"],
        "sync_drive_ticks_late_max": sync["drive_ticks_late_max"],
        "sync_answer": sync,
        "frames_lost": node["frames_lost"] + master["stream_missing_by_counter"],
        "master": master,
        "emulator_nodes": emulator["nodes"],
        "load_average": os.getloadavg(),
    }
    # the limit: no SYNC answered late by more than one velocity tick, i.e. its TPDOs handed to the
    # bus before the boundary one tick after the one it is sampled at (the SYNC timer, in the wall time of
    # the pacing: a tick lasts 250 us / scale); and, stricter, how many took longer than one tick of wall
    # time from their arrival (0x2150 sub 2 in real time)
    result["syncs_late_beyond_a_tick"] = sync["late_beyond_a_tick"]
    result["syncs_late_in_ticks"] = sync["late"] if scale != 1.0 else max(sync["late"], stats["syncs_late"])
    result["passes"] = bool(
        master["finished"]
        and not master["drive_fault"]
        and master["teardown_error"] is None
        and rc == 0
        and result["late_chunk_share"] <= LATE_CHUNKS_MAX
        and result["syncs_late_beyond_a_tick"] == 0
        and result["sync_drive_ticks_late_max"] <= SYNC_LATE_TICKS_MAX
        and result["frames_lost"] == 0
    )
    return result


def bench_row(r: dict) -> tuple[str, str, str]:
    """(figure, value, note) for ``benchmarks.run``'s table and the README."""
    s = r["sync_answer"]
    return (
        f"CSP master at 1 ms SYNC in its own process, stream on (decimation {r['stream_decimation']}), "
        f"{r['duration_s']:g} s: late chunks / SYNCs answered late by more than one tick",
        f"{r['late_chunk_share'] * 100:.3f} % / {r['syncs_late_beyond_a_tick']} of {r['syncs_answered']}",
        f"{r['late_chunks']} of {r['chunks']} chunks; {r['syncs_late_in_ticks']} SYNCs answered later than "
        f"{s['tick_s'] * 1e6:.0f} us after their arrival; SYNC answer p50 {s['p50_us']:.0f} us, p99 "
        f"{s['p99_us']:.0f} us, p99.9 {s['p999_us']:.0f} us, max {r['sync_latency_max_us']} us; in drive "
        f"time at most {r['sync_drive_ticks_late_max']} tick(s) after the next boundary; frames lost "
        f"{r['frames_lost']}; delivery from the bus p50 {s['delivery_p50_us']:.0f} us, p99 "
        f"{s['delivery_p99_us']:.0f} us; following error peak "
        f"{r['master']['following_error_peak_rad'] * 1e3:.2f} mrad; CPU "
        + ", ".join(f"{k} {v * 100:.0f} %" for k, v in r["master"]["cpu_share"].items())
        + f"; load average {r['load_average'][0]:.1f}",
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=60.0, help="SYNC time, s (default 60)")
    parser.add_argument("--decimation", type=int, default=2, help="stream decimation (default 2)")
    parser.add_argument("--interface", help="python-can interface of an existing bus (default: a hub)")
    parser.add_argument("--channel", help="its channel (vcan0 ...)")
    parser.add_argument("--pacing", default="realtime", help="the emulator's pacing (realtime or a factor)")
    parser.add_argument("--json", metavar="FILE", help="write the figures here too")
    parser.add_argument("--workdir", type=Path, help="keep the emulator's stderr and stats here")
    parser.add_argument(
        "--start-timeout", type=float, default=120.0, help="wait this long for the emulator to start, s"
    )
    parser.add_argument(
        "--realtime-priority",
        type=int,
        help=f"the emulator's SCHED_FIFO priority, 0: the normal policy (default in real time "
        f"{EMULATOR_RT_PRIORITY} where permitted, else 0)",
    )
    args = parser.parse_args(argv)
    result = run(
        args.duration,
        args.decimation,
        args.interface,
        args.channel,
        args.pacing,
        workdir=args.workdir,
        start_timeout_s=args.start_timeout,
        realtime_priority=args.realtime_priority,
    )
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2, default=float) + "\n")
    name, value, note = bench_row(result)
    print(f"{name}: {value} ({note})")
    print(json.dumps(result, indent=2, default=float))
    print("PASS" if result["passes"] else "FAIL")
    return 0 if result["passes"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
