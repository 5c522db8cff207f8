"""``drive-emulator``: the emulated drive's command line (``python -m drive_emulator`` is the same)."""

from __future__ import annotations

import argparse
import os
import signal
import sys
import threading
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path

from . import emulator_missing
from .contract.excitation import EXCITATION_KINDS
from .contract.plant import Plant, PlantFileError, load_plant
from .contract.resources import packaged_plants, plant_file
from .pacing import parse_pacing
from .params import ParameterError, ParameterStore, parameter_table

DEFAULT_PLANT = "montech-belt"
"""The packaged plant a command runs when given none."""
PLANT_HELP = f"a packaged plant ({', '.join(packaged_plants())}) or a plant file (TOML)"


def _progress(label: str):
    def show(share: float) -> None:
        bar = "#" * int(share * 30)
        end = "\n" if share >= 1.0 else ""
        print(f"\r{label} [{bar:<30}] {share * 100:5.1f} %", end=end, file=sys.stderr, flush=True)

    return show


def _parse_settings(plant: Plant, items: Sequence[str]) -> dict[str, object]:
    """``NAME=VALUE`` pairs, each checked against the parameter table."""
    store = ParameterStore(parameter_table(plant))
    settings: dict[str, object] = {}
    for item in items:
        name, sep, text = item.partition("=")
        if not sep:
            raise ParameterError(item, f"--set expects NAME=VALUE (got {item!r})")
        settings[name.strip()] = store.spec(name.strip()).parse(text.strip())
    return settings


def cmd_simulate(args: argparse.Namespace) -> int:
    from .simulate import save_npz, simulate

    plant = load_plant(plant_file(args.plant))
    settings = _parse_settings(plant, args.set)
    if args.excitation:
        settings["excitation.kind"] = args.excitation
    if args.amplitude is not None:
        settings["excitation.amplitude"] = args.amplitude
    result = simulate(
        plant,
        args.duration,
        settings,
        velocity=args.velocity,
        pacing=parse_pacing(args.pacing),
        progress=None if args.quiet else _progress("simulate"),
    )
    save_npz(args.out, result, plant)
    stats, status = result.pacing, result.status
    print(
        f"{plant.name}: {stats.drive_s:.3f} s of drive time in {stats.wall_s:.2f} s wall "
        f"({stats.real_time_factor:.1f}x real time), state {status.state}"
        + (f", faults {', '.join(status.faults)}" if status.faults else "")
        + f", excitation end: {status.excitation_end}; wrote {args.out}"
    )
    return 3 if status.state in ("fault", "fault_reaction") else 0


def _parse_axes(args: argparse.Namespace) -> list[tuple[int, str]]:
    if not args.axis:
        return [(args.node_id, args.plant)]
    axes = []
    for item in args.axis:
        node, sep, plant = item.partition(":")
        if not sep or not node.isdigit():
            raise ValueError(f"--axis expects ID:PLANT, e.g. 2:rigid-motor (got {item!r})")
        axes.append((int(node), plant))
    return axes


@contextmanager
def _stop_requests() -> Iterator[threading.Event]:
    """An event set by Ctrl-C (SIGINT) or SIGTERM while the block runs, instead of an exception that may
    land anywhere (in the shutdown, too); the previous handlers are restored afterwards. Outside the
    main thread (no signals there) the event is never set by a signal."""
    stop = threading.Event()
    if threading.current_thread() is not threading.main_thread():
        yield stop
        return
    previous = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    for sig in previous:
        signal.signal(sig, lambda signum, frame: stop.set())
    try:
        yield stop
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def cmd_run(args: argparse.Namespace) -> int:
    with _stop_requests() as stop:
        return _run(args, stop)


def _run(args: argparse.Namespace, stop: threading.Event) -> int:
    import can

    from .emulator import DriveEmulator, EmulatorRack

    scale = parse_pacing(args.pacing)
    if args.cpus:
        _set_cpus(args.cpus)
    if args.realtime_priority:
        if scale is None:  # a free-running loop never blocks: under SCHED_FIFO it would hold a core
            raise ValueError("--realtime-priority needs a paced run (--pacing realtime or a factor)")
        _set_realtime_priority(args.realtime_priority)
    axes = []
    for node_id, spec in _parse_axes(args):
        param_file = (args.param_file if len(args.axis) <= 1 else None) or _param_file(spec, node_id)
        axes.append(DriveEmulator.from_plant_file(plant_file(spec), node_id, param_file))
    try:
        bus = can.Bus(interface=args.interface, channel=args.channel, bitrate=args.bitrate)
    except (can.CanError, OSError, ValueError, ImportError) as error:
        print(
            f"drive-emulator: error: cannot open CAN interface {args.interface!r} "
            f"channel {args.channel!r}: {error}",
            file=sys.stderr,
        )
        return 2
    rack = EmulatorRack(axes)
    try:
        rack.start(bus, "free" if scale is None else scale, args.bitrate, own_process=True)
        ids = ", ".join(str(axis.node_id) for axis in axes)
        print(
            f"drive-emulator: node(s) {ids} on {args.interface}:{args.channel}; Ctrl-C stops", file=sys.stderr
        )
        started = time.monotonic()
        line = [""]

        def status_line() -> None:  # the firmware thread, where it chooses; the main thread prints
            elapsed = time.monotonic() - started
            overruns, chunks = rack.overruns
            parts = []
            for axis in axes:
                node = axis.node
                status = axis.firmware.status()
                parts.append(
                    f"#{axis.node_id} {node.cia.state.lower()} {status.velocity:8.2f} rad/s"
                    + (f" FAULT {','.join(status.faults)}" if status.faults else "")
                )
            bits = sum(axis.node.bits_sent for axis in axes)
            load = bits / max(elapsed, 1e-9) / args.bitrate * 100.0
            lost = sum(axis.node.frames_lost for axis in axes)
            line[0] = (
                "\r"
                + " | ".join(parts)
                + f" | bus {load:5.1f} % | overruns {overruns}"
                + (f" ({overruns / chunks * 100:.2f} % of the chunks)" if overruns else "")
                + (f" | frames lost {lost}" if lost else "")
                + "   "
            )

        rack.status_callback = status_line
        while rack.error is None and not stop.wait(0.5):
            print(line[0], end="", file=sys.stderr, flush=True)  # a slow terminal never holds the drive
        if rack.error is not None:
            print(f"\ndrive-emulator: error: the firmware thread stopped: {rack.error}", file=sys.stderr)
            return 1
        print("\ndrive-emulator: stopping (drives disabled)", file=sys.stderr)
        return 0
    finally:
        if args.stats_json:
            _write_stats(Path(args.stats_json), rack)
        rack.stop()
        bus.shutdown()


def _set_cpus(text: str) -> None:
    """``--cpus``: this process and the threads it starts later on the CPUs listed.

    Raises
    ------
    ValueError
        A list that is not CPU numbers of this machine (names them and the allowed range).
    """
    if not hasattr(os, "sched_setaffinity"):
        raise ValueError("--cpus needs Linux (os.sched_setaffinity)")
    available = sorted(os.sched_getaffinity(0))
    try:
        cpus = {int(part) for part in text.split(",")}
    except ValueError:
        raise ValueError(f"--cpus expects comma-separated CPU numbers (got {text!r})") from None
    if not cpus or not cpus <= set(available):
        raise ValueError(f"--cpus must be CPUs of {available} (got {text!r})")
    os.sched_setaffinity(0, cpus)


def _set_realtime_priority(priority: int) -> None:
    """SCHED_FIFO at `priority` for this thread and the threads it starts later (the firmware thread, which
    receives the frames too): neither the host's processes nor other work on the machine can delay a chunk
    or a SYNC answer by taking the CPU from it. The whole process, not the firmware thread alone: a thread
    of the normal policy holding the interpreter lock could be preempted with it and stall the drive for a
    switch interval (5 ms).

    Raises
    ------
    ValueError
        Priority outside the policy's range, or the policy not available here.
    OSError
        Not permitted (needs root or CAP_SYS_NICE), with what to do.
    """
    if not hasattr(os, "sched_setscheduler"):
        raise ValueError("--realtime-priority needs Linux (os.sched_setscheduler)")
    low, high = os.sched_get_priority_min(os.SCHED_FIFO), os.sched_get_priority_max(os.SCHED_FIFO)
    if not low <= priority <= high:
        raise ValueError(f"--realtime-priority must be in [{low}, {high}] (got {priority})")
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except PermissionError as error:
        raise OSError(
            f"--realtime-priority {priority}: not permitted ({error.strerror}); run as root, give the "
            "interpreter CAP_SYS_NICE or raise RLIMIT_RTPRIO, or leave the option out"
        ) from None


def _write_stats(path: Path, rack) -> None:
    """``--stats-json``: the rack's report (pacing, SYNC answer times, per-node counters), atomically."""
    import json

    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(rack.report(), indent=2) + "\n")
    tmp.replace(path)


def _param_file(spec: str, node_id: int) -> Path | None:
    """Where axis `node_id` stores its parameters (0x1010) by default: None (beside the plant) for a plant
    file, the current directory for a packaged plant named without a path (the installed package is
    no place to write to)."""
    return None if Path(spec).is_file() else Path(f"{Path(spec).stem}.node{node_id}.params.json")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="drive-emulator", description="A virtual ServoStar-style servo drive."
    )
    sub = parser.add_subparsers(dest="command", required=True)

    sim = sub.add_parser("simulate", help="run the firmware offline and write the recorded signals (npz)")
    sim.add_argument("--plant", default=DEFAULT_PLANT, help=f"{PLANT_HELP}; default {DEFAULT_PLANT}")
    sim.add_argument("--duration", type=float, required=True, help="drive time, s")
    sim.add_argument(
        "--excitation", choices=[k for k in EXCITATION_KINDS if k != "off"], help="start this excitation"
    )
    sim.add_argument("--amplitude", type=float, help="excitation peak (rad/s, or A at the current command)")
    sim.add_argument("--velocity", type=float, default=0.0, help="velocity command, rad/s")
    sim.add_argument(
        "--set", action="append", default=[], metavar="NAME=VALUE", help="write a parameter (repeatable)"
    )
    sim.add_argument("--pacing", default="free", help="free | realtime | a scale factor such as 0.1")
    sim.add_argument("--out", required=True, help="output file (.npz)")
    sim.add_argument("--quiet", action="store_true", help="no progress bar")
    sim.set_defaults(func=cmd_simulate)

    run = sub.add_parser("run", help="run the drive(s) as CANopen node(s) on a CAN bus")
    run.add_argument(
        "--interface", default="socketcan", help="python-can interface (socketcan, virtual, pcan, ...)"
    )
    run.add_argument("--channel", default="vcan0", help="python-can channel")
    run.add_argument("--node-id", type=int, default=1, help="node id 1..127 (single axis)")
    run.add_argument(
        "--plant", default=DEFAULT_PLANT, help=f"{PLANT_HELP}, single axis; default {DEFAULT_PLANT}"
    )
    run.add_argument("--axis", action="append", default=[], metavar="ID:PLANT", help="an axis (repeatable)")
    run.add_argument("--bitrate", type=float, default=1e6, help="bit rate, bit/s (default 1000000)")
    run.add_argument("--pacing", default="realtime", help="realtime | free | a scale factor such as 0.25")
    run.add_argument(
        "--param-file",
        help="where 0x1010 stores the parameters (default: beside a plant file, or "
        "<plant>.node<id>.params.json in the current directory for a packaged plant)",
    )
    run.add_argument(
        "--realtime-priority",
        type=int,
        default=0,
        metavar="1..99",
        help="run the drive's threads under the SCHED_FIFO real-time policy at this priority (Linux, root or "
        "CAP_SYS_NICE); 0 (default): the normal policy",
    )
    run.add_argument(
        "--cpus",
        metavar="LIST",
        help="run the drive on these CPUs only (comma-separated numbers, Linux sched_setaffinity): with "
        "--realtime-priority, a core of its own keeps the host's processes and their network interrupts "
        "away from it",
    )
    run.add_argument(
        "--stats-json",
        metavar="FILE",
        help="at exit, write what the run achieved as JSON: pacing (chunks, late chunks, start lateness), "
        "SYNC answer times, frames sent and lost per node",
    )
    run.set_defaults(func=cmd_run)

    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    missing = emulator_missing()
    if missing is not None:
        print(f"drive-emulator: error: {missing}", file=sys.stderr)
        return 2
    from .firmware import CommandError

    try:
        return args.func(args)
    except (PlantFileError, ParameterError, CommandError, ValueError, OSError) as error:
        print(f"drive-emulator: error: {error}", file=sys.stderr)
        return 2
