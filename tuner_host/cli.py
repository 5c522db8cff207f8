"""``servo-tune``: the commissioning tool's command line.

Sub-commands: ``tune`` (the whole auto-tuning session), ``measure`` (open and closed loop only),
``reset`` (show and clear the drive's latched faults), ``params get|set|dump|load|save|restore|state``,
``demo`` (the embedded default: emulator and tuner in one process on the virtual bus), ``export`` (a
report as CSV, MATLAB .mat, python-control FRD data or a CiA 306 DCF).
"""

from __future__ import annotations

import argparse
import contextlib
import inspect
import json
import math
import sys
import tempfile
import uuid
from collections.abc import Iterator, Sequence
from pathlib import Path

import can
import canopen
import numpy as np
from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

from .client import DriveClient, DriveError, check_node_id
from .export import FORMATS, export_report, read_dcf, write_dcf
from .report_json import write_text_atomic
from .session import (
    DEFAULT_LOOPS,
    DEFAULT_TRAVEL_LIMIT_RAD,
    LOOP_CHOICES,
    TuneOptions,
    TuningError,
    TuningSession,
    fault_text,
)
from .strategies import DEFAULT_STRATEGY, STRATEGIES

DEFAULT_PLANT = "montech-belt"  # the packaged plant `servo-tune demo` runs when given none
PHASES = ("connect", "measure", "fit", "PI design", "write", "verify")

console = Console(stderr=True, soft_wrap=True)  # messages stay whole lines when piped


@contextlib.contextmanager
def open_network(interface: str, channel: str, bitrate: float | None = None) -> Iterator[canopen.Network]:
    """A connected canopen network that also receives its own frames (for the session log)."""
    network = canopen.Network()
    kwargs: dict = {"interface": interface, "channel": channel, "receive_own_messages": True}
    if bitrate and interface not in ("virtual", "remote"):
        kwargs["bitrate"] = int(bitrate)
    try:
        network.connect(**kwargs)
    except (can.CanError, OSError, ValueError, ImportError) as error:
        raise DriveError(f"cannot open CAN interface {interface!r} channel {channel!r}: {error}") from None
    try:
        yield network
    finally:
        network.disconnect()


class _PhaseProgress:
    """One rich progress bar per phase."""

    def __init__(self, progress: Progress) -> None:
        self.progress = progress
        self.tasks: dict[str, int] = {}

    def __call__(self, phase: str, share: float) -> None:
        if phase not in self.tasks:
            self.tasks[phase] = self.progress.add_task(phase, total=1.0)
        self.progress.update(self.tasks[phase], completed=share)


def _options(args: argparse.Namespace, plant_name: str | None = None) -> TuneOptions:
    return TuneOptions(
        peaking_db=args.peaking_db,
        dry_run=getattr(args, "dry_run", False),
        save=getattr(args, "save", False),
        velocity_offset=args.velocity_offset,
        travel_limit_rad=getattr(args, "travel_limit", DEFAULT_TRAVEL_LIMIT_RAD),
        plant_name=plant_name,
        measure_only=getattr(args, "measure_only", False),
        strategy=getattr(args, "strategy", DEFAULT_STRATEGY),
        clear_faults=getattr(args, "clear_faults", False),
        watchdog_ms=round(args.watchdog_ms),
        loops=getattr(args, "loops", DEFAULT_LOOPS),
    )


def run_session(
    network: canopen.Network,
    node_id: int,
    options: TuneOptions,
    report_dir: Path | None,
    host_node_id: int | None = None,
) -> dict:
    """A tuning session against `node_id`; the host's id is `host_node_id` or chosen free on the bus."""
    client = DriveClient(network, node_id, host_node_id=host_node_id)
    try:
        with Progress(
            TextColumn("{task.description:<10}"), BarColumn(), TimeElapsedColumn(), console=console
        ) as progress:
            session = TuningSession(network, client, options, _PhaseProgress(progress), report_dir)
            return session.run()
    finally:
        client.close()


def _print_result(report: dict, as_json: bool) -> None:
    from .report import console_table, position_console_table
    from .report_json import dumps

    if as_json:
        print(dumps(report, indent=2))  # the same strict JSON as report.json
        return
    console.print(console_table(report))
    position = position_console_table(report)
    if position is not None:
        console.print(position)
    for message in report.get("messages", []):
        console.print(f"  {message}")
    timing = report["timing"]
    console.print(
        f"outcome: [bold]{report['outcome']}[/bold]; drive time {timing['drive_time_s']:.1f} s, "
        f"wall {timing['wall_s']:.1f} s"
    )


def cmd_tune(args: argparse.Namespace) -> int:
    report_dir = Path(args.report) if args.report else None
    with open_network(args.interface, args.channel, args.bitrate) as network:
        report = run_session(network, args.node_id, _options(args), report_dir, args.host_id)
    _print_result(report, args.json)
    return 0


def cmd_reset(args: argparse.Namespace) -> int:
    """Show the drive's latched faults, clear them (CiA 402 fault reset) and say whether they cleared;
    the drive is left disabled. A drive in another host's session is not touched."""
    with open_network(args.interface, args.channel, args.bitrate) as network:
        client = DriveClient(network, args.node_id)
        try:
            client.wait_for_node(2.0)
            try:
                client.check_no_session()
            except DriveError as error:
                raise DriveError(f"{error}; nothing was changed") from None
            print(_state_text(client))
            after = client.clear_faults()
            if after.state == "fault" or after.faults:
                print(
                    f"node {args.node_id}: the faults did not clear: {fault_text(after, client.error_code())}"
                )
                return 1
            print(f"node {args.node_id}: no fault latched; state {after.state}")
        finally:
            client.close()
    return 0


def _state_text(client: DriveClient) -> str:
    """``node N: state S; faults: ...; commissioning session: ...`` as the drive reports it."""
    status = client.status()
    owner = client.session_owner() if client.session_open() else 0
    session = f"open (host 0x{owner:02X})" if owner else "open" if owner is None else "closed"
    return (
        f"node {client.node_id}: state {status.state}; faults: {fault_text(status, client.error_code())}; "
        f"commissioning session: {session}"
    )


def cmd_params(args: argparse.Namespace) -> int:
    with open_network(args.interface, args.channel, args.bitrate) as network:
        client = DriveClient(network, args.node_id)
        try:
            client.wait_for_node(2.0)
            if args.action == "state":
                print(_state_text(client))
            elif args.action == "get":
                for name in args.names or client.writable_names():
                    print(f"{name} = {client.get(name)}")
            elif args.action == "set":
                for item in args.names:
                    name, sep, text = item.partition("=")
                    if not sep:
                        raise DriveError(f"params set expects NAME=VALUE (got {item!r})")
                    client.set(name, _parse_value(text))
            elif args.action == "dump":
                parameters = client.read_all()
                if _is_dcf(args.file):
                    write_dcf(parameters, args.file, args.node_id, args.bitrate)
                else:
                    content = {
                        "schema": "servo-tune.params/1",
                        "node_id": args.node_id,
                        "parameters": parameters,
                    }
                    write_text_atomic(Path(args.file), json.dumps(content, indent=2) + "\n")
                print(f"wrote {len(parameters)} parameters to {args.file}")
            elif args.action == "load":
                if _is_dcf(args.file):
                    parameters = read_dcf(args.file).parameters
                else:
                    parameters = json.loads(Path(args.file).read_text())["parameters"]
                client.set_many(parameters)
                print(f"loaded {len(parameters)} parameters from {args.file}")
            elif args.action == "save":
                client.save()
                print("parameters stored in the drive (0x1010)")
            elif args.action == "restore":
                client.restore_defaults()
                print("factory defaults restored (0x1011)")
        finally:
            client.close()
    return 0


def _is_dcf(file: str) -> bool:
    """params dump / load: a file ending in .dcf is a CiA 306 DCF, any other JSON."""
    return Path(file).suffix.lower() == ".dcf"


def cmd_export(args: argparse.Namespace) -> int:
    """A report's measured FRFs (csv, mat, frd) or tuned parameters (dcf) as a file (``export``)."""
    path = export_report(args.report, args.format, args.out)
    print(f"wrote {path} ({args.format})")
    return 0


def _parse_value(text: str) -> float | int | str:
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    return text


def cmd_demo(args: argparse.Namespace) -> int:
    """Emulator and tuner in one process on python-can's virtual bus."""
    from drive_emulator import emulator_missing

    missing = emulator_missing()
    if missing is not None:
        console.print(f"servo-tune: error: demo: {missing}", markup=False)
        return 2
    from drive_emulator.contract.plant import load_plant
    from drive_emulator.contract.resources import plant_file
    from drive_emulator.emulator import DriveEmulator

    plant_path = plant_file(args.plant)
    plant = load_plant(plant_path)
    channel = f"servo-tune-demo-{uuid.uuid4().hex[:8]}"
    report_dir = Path(args.report) if args.report else None
    drive_bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    with tempfile.TemporaryDirectory() as scratch:
        drive = DriveEmulator.from_plant_file(plant_path, node_id=1, param_file=Path(scratch) / "params.json")
        try:
            drive.start(drive_bus, pacing="realtime" if args.realtime else "free")
            console.print(
                f"demo: emulated drive on plant [bold]{plant.name}[/bold] as node 1 on virtual bus {channel} "
                f"({'real time' if args.realtime else 'free-running'})"
            )
            with open_network("virtual", channel) as network:
                report = run_session(network, 1, _options(args, plant.name), report_dir, args.host_id)
        finally:
            drive.stop()
            drive_bus.shutdown()
    _print_result(report, args.json)
    if report_dir is not None:
        console.print(f"report: {report_dir / 'report.html'}")
    return 0


def _replayed(chunks, replay, peaking_db: float, strategy: str, log_info, refused: list[str]):
    """The reports of the sessions in `chunks` (``replay.replay_chunks``), each as soon as its session
    ends; why a session cannot be replayed is printed and added to `refused` (a session that holds no
    tuning is only noted)."""
    from .replay import NotATuningSession, replay_chunks

    for _, report, error in replay_chunks(chunks, replay, peaking_db, strategy, log_info):
        if isinstance(error, NotATuningSession):
            console.print(f"{error} (skipped)")
        elif error is not None:
            console.print(f"replay refused: {error}")
            refused.append(str(error))
        else:
            yield report


def _show_reports(reports, report_dir: Path | None, as_json: bool) -> list[str]:
    """Show and write each report as it comes; returns their outcomes. One report goes to `report_dir`
    itself, several to ``report_dir/node<id>-<k>`` (one report is held back until the next shows which)."""
    from .report import write_report

    outcomes: list[str] = []
    held: dict | None = None

    def show(report: dict, folder: Path | None) -> None:
        for entry in report["replay"]["measurements"]:
            if entry["lost"]:
                console.print(
                    f"node {report['node_id']}: measurement on line {entry['line']}: "
                    f"{entry['lost']} samples lost ({100 * entry['lost_share']:.2f} %)"
                )
        if folder is not None:
            write_report(report, folder)
            console.print(f"report: {folder / 'report.html'}")
        report.setdefault("timing", {"wall_s": 0.0, "drive_time_s": 0.0})
        _print_result(report, as_json)
        outcomes.append(report["outcome"])

    def folder_of(report: dict) -> Path | None:
        return None if report_dir is None else report_dir / f"node{report['node_id']}-{len(outcomes) + 1}"

    for report in reports:
        if held is not None:
            show(held, folder_of(held))
        held = report
        if outcomes:  # several: each in its own folder
            show(held, folder_of(held))
            held = None
    if held is not None:
        show(held, report_dir if not outcomes else folder_of(held))
    return outcomes


def _exit_status(outcomes: list[str], refused: list[str], replay) -> int:
    """0 when every session replayed as it ran; a rolled-back session 3 (as the live session's
    ``tuning failed``); a refused one, or none, ``ReplayError`` (2)."""
    from .replay import ReplayError

    if refused:
        raise ReplayError(f"{len(refused)} session(s) cannot be replayed as they ran (see above)")
    if not outcomes:
        raise ReplayError(replay.nothing_replayed())
    return 3 if "rolled_back" in outcomes else 0


def cmd_replay(args: argparse.Namespace) -> int:
    from .logfile import iter_log
    from .replay import Frames, LogReplay

    log = iter_log(args.log)
    if args.play:
        if not args.interface or not args.channel:
            raise ValueError("replay --play needs --interface and --channel")
        code = play(log, args.interface, args.channel, args.speed)
        _show_log_problems(args.log, log, final=True)
        return code
    replay = LogReplay(args.node_id)

    def chunks():
        for chunk in log:
            _show_log_problems(args.log, log, final=False)
            yield Frames.from_log(chunk)
        _show_log_problems(args.log, log, final=True)

    refused: list[str] = []

    def log_info() -> dict:
        return {"log": str(args.log), "broken_lines": log.n_problems, "dropcount": log.dropped}

    reports = _replayed(chunks(), replay, args.peaking_db, args.strategy, log_info, refused)
    outcomes = _show_reports(reports, Path(args.report) if args.report else None, args.json)
    return _exit_status(outcomes, refused, replay)


def _show_log_problems(path, log, final: bool) -> None:
    """The first 10 broken lines as they are found; at the end the totals."""
    new = log.new_problems()
    for k, problem in enumerate(new, start=len(log.problems) - len(new)):
        if k < 10:
            console.print(f"{path}:{problem.line}: skipped: {problem.reason}")
    if final:
        if log.n_problems > 10:
            console.print(f"{path}: {log.n_problems} broken lines skipped in all")
        if log.dropcounts:
            console.print(f"{path}: the capture reports {log.dropped} dropped frames (DROPCOUNT)")


def play(log, interface: str, channel: str, speed: float) -> int:
    """Send the logged frames (a ``CanLog``, or a ``LogStream`` of chunks) onto a bus with their
    original timing, scaled by `speed`."""
    import time

    from .logfile import CanLog

    if not speed > 0:
        raise ValueError(f"--speed must be > 0 (got {speed:g})")
    chunks = [log] if isinstance(log, CanLog) else log
    bus = can.Bus(interface=interface, channel=channel)
    sent = 0
    try:
        start_wall, start_log = time.perf_counter(), None
        for chunk in chunks:
            for message in chunk.messages():
                if np.isfinite(message.timestamp):
                    start_log = message.timestamp if start_log is None else start_log
                    due = start_wall + (message.timestamp - start_log) / speed
                    delay = due - time.perf_counter()
                    if delay > 0:
                        time.sleep(delay)
                bus.send(message)
                sent += 1
    finally:
        bus.shutdown()
    console.print(f"played {sent} frames onto {interface}:{channel} at {speed:g}x")
    return 0


LISTEN_BATCH_S = 0.05  # listen hands what it received to the analysis this often


def cmd_listen(args: argparse.Namespace) -> int:
    """Passive: analyse the bus (sending nothing) until a session ends or Ctrl-C. Frames are analysed
    as they arrive and not kept (memory: the open session's measurements)."""
    import threading
    import time

    from .replay import Frames, LogReplay, ends_a_session

    try:
        bus = can.Bus(interface=args.interface, channel=args.channel, receive_own_messages=False)
    except (can.CanError, OSError, ValueError, ImportError) as error:
        raise DriveError(
            f"cannot open CAN interface {args.interface!r} channel {args.channel!r}: {error}"
        ) from None
    lock = threading.Lock()
    received: list[can.Message] = []
    ended = [0.0]
    nodes = {args.node_id} if args.node_id else set(range(1, 128))

    def on_message(message: can.Message) -> None:
        with lock:
            received.append(message)
        if not message.is_extended_id and ends_a_session(message.arbitration_id, bytes(message.data), nodes):
            ended[0] = time.monotonic()

    def taken() -> list[can.Message]:
        nonlocal received
        with lock:
            batch, received = received, []
        return batch

    def chunks():
        notifier = can.Notifier(bus, [on_message])
        console.print(f"listening on {args.interface}:{args.channel} (nothing is sent); Ctrl-C to stop")
        deadline = time.monotonic() + args.duration if args.duration else None
        try:
            while not (ended[0] and time.monotonic() - ended[0] > 0.5):
                if deadline is not None and time.monotonic() > deadline:
                    break
                time.sleep(LISTEN_BATCH_S)
                batch = taken()
                if batch:
                    yield Frames.from_messages(batch)
        except KeyboardInterrupt:
            pass
        finally:
            notifier.stop()
            bus.shutdown()
        batch = taken()
        if batch:
            yield Frames.from_messages(batch)
        console.print(f"received {replay.frames} frames")

    replay = LogReplay(args.node_id)
    refused: list[str] = []
    reports = _replayed(chunks(), replay, args.peaking_db, args.strategy, None, refused)
    outcomes = _show_reports(reports, Path(args.report) if args.report else None, args.json)
    return _exit_status(outcomes, refused, replay)


def node_id_argument(text: str) -> int:
    """A CANopen node id for argparse: an integer 1..127 (decimal or 0x hex)."""
    try:
        value = int(text, 0)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer 1..127 (got {text!r})") from None
    try:
        return check_node_id(value)
    except ValueError as error:
        raise argparse.ArgumentTypeError(str(error)) from None


def bounded(low: float, high: float, unit: str = "", low_open: bool = False):
    """An argparse type: a finite number in [low, high] (or (low, high] with `low_open`)."""
    interval = f"{'(' if low_open else '['}{low:g}, {high:g}]" + (f" {unit}" if unit else "")

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            value = math.nan
        inside = (low < value if low_open else low <= value) and value <= high  # False for nan
        if not inside:
            raise argparse.ArgumentTypeError(f"must be a number in {interval} (got {text!r})")
        return value

    return parse


PEAKING_DB = bounded(0.0, 10.0, "dB", low_open=True)


def _bus_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--interface", default="socketcan", help="python-can interface (default socketcan)")
    parser.add_argument("--channel", default="vcan0", help="python-can channel (default vcan0)")
    parser.add_argument(
        "--bitrate", type=bounded(1e4, 1e6, "bit/s"), default=1e6, help="bit rate, bit/s (10 k..1 M)"
    )
    parser.add_argument("--node-id", type=node_id_argument, default=1, help="the drive's node id (1..127)")


def _host_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--host-id",
        type=node_id_argument,
        help="this tuner's node id (1..127, not the drive's): its heartbeat is what the drive's watchdog "
        "watches (default: a free id in 0x40..0x7F, chosen by listening to the bus)",
    )


def _tune_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--loops",
        type=loops_argument,
        default=DEFAULT_LOOPS,
        help="the loops to tune, in cascade order: velocity, or velocity,position (the position gain "
        f"and feedforward after the velocity loop; default {','.join(DEFAULT_LOOPS)})",
    )
    parser.add_argument(
        "--peaking-db", type=PEAKING_DB, default=1.0, help="target max |T|, dB, in (0, 10] (default 1.0)"
    )
    parser.add_argument(
        "--velocity-offset",
        type=bounded(-2000.0, 2000.0, "rad/s"),
        default=None,
        help="velocity while measuring, designing and verifying, rad/s (-2000..2000; default: the session "
        "checks for friction and backlash and measures in motion where they change the response)",
    )
    parser.add_argument(
        "--travel-limit",
        type=bounded(0.0, 1e6, "rad"),
        default=DEFAULT_TRAVEL_LIMIT_RAD,
        help="motor travel, rad, that measuring in motion may take (default "
        f"{DEFAULT_TRAVEL_LIMIT_RAD:g}); the session stops with an error where it needs more",
    )
    _host_argument(parser)
    parser.add_argument(
        "--watchdog-ms",
        type=bounded(100.0, 60000.0, "ms"),
        default=1000.0,
        help="the drive disables and restores when this tuner's heartbeat is silent this long, ms "
        "(100..60000, default 1000; longer on a slow or emulated host)",
    )
    parser.add_argument(
        "--report", help="report folder (report.json, report.html, plots, samples, session.log)"
    )
    parser.add_argument("--json", action="store_true", help="print report.json to stdout")
    _strategy_argument(parser, "the tuning strategy")


def strategy_help(text: str) -> str:
    """`text`, the default and each registered strategy with the first line of its class docstring."""
    described = "; ".join(
        f"{name} = {inspect.getdoc(type(strategy)).splitlines()[0].rstrip('.')}"
        for name, strategy in STRATEGIES.items()
    )
    return f"{text} (default {DEFAULT_STRATEGY}): {described}".replace("%", "%%")  # argparse formats help


def _strategy_argument(parser: argparse.ArgumentParser, text: str) -> None:
    parser.add_argument(
        "--strategy", choices=tuple(STRATEGIES), default=DEFAULT_STRATEGY, help=strategy_help(text)
    )


def loops_argument(text: str) -> tuple[str, ...]:
    """``--loops velocity,position`` -> ("velocity", "position"); one of ``session.LOOP_CHOICES``."""
    loops = tuple(part.strip() for part in text.split(",") if part.strip())
    if loops not in LOOP_CHOICES:
        allowed = " or ".join(",".join(choice) for choice in LOOP_CHOICES)
        raise argparse.ArgumentTypeError(f"--loops must be {allowed} (got {text!r})")
    return loops


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="servo-tune", description="Bode-plot auto-tuning over CAN.")
    sub = parser.add_subparsers(dest="command", required=True)
    tune = sub.add_parser("tune", help="tune a drive's velocity loop")
    _bus_arguments(tune)
    _tune_arguments(tune)
    tune.add_argument("--save", action="store_true", help="store the result in the drive (0x1010)")
    tune.add_argument("--dry-run", action="store_true", help="measure and compute, write nothing")
    tune.add_argument(
        "--clear-faults",
        action="store_true",
        help="clear the drive's latched faults (CiA 402 fault reset) before tuning",
    )
    tune.set_defaults(func=cmd_tune)

    measure = sub.add_parser(
        "measure",
        help="measure the open and closed loop with the drive's present parameters (nothing written)",
    )
    _bus_arguments(measure)
    _tune_arguments(measure)
    measure.add_argument(
        "--clear-faults",
        action="store_true",
        help="clear the drive's latched faults (CiA 402 fault reset) before measuring",
    )
    measure.set_defaults(func=cmd_tune, measure_only=True, save=False)

    reset = sub.add_parser(
        "reset", help="show the drive's latched faults and clear them (CiA 402 fault reset; left disabled)"
    )
    _bus_arguments(reset)
    reset.set_defaults(func=cmd_reset)

    params = sub.add_parser(
        "params", help="read, write, dump, load, save or restore parameters, or show the drive's state"
    )
    params.add_argument("action", choices=["get", "set", "dump", "load", "save", "restore", "state"])
    params.add_argument("names", nargs="*", help="get: NAME ...; set: NAME=VALUE ...")
    params.add_argument(
        "--file", help="dump / load: the parameter file (a CiA 306 DCF if it ends in .dcf, else JSON)"
    )
    _bus_arguments(params)
    params.set_defaults(func=cmd_params)

    replay = sub.add_parser("replay", help="re-analyse a captured log offline, or play it onto a bus")
    replay.add_argument("log", help="candump (-L, -l, default with or without -t), asc, blf, trc, csv, mf4")
    replay.add_argument(
        "--node-id", type=node_id_argument, help="the drive's node id (default: every node in the log)"
    )
    replay.add_argument(
        "--peaking-db",
        type=PEAKING_DB,
        default=1.0,
        help="the target of the recorded session, dB, in (0, 10]",
    )
    replay.add_argument("--report", help="report folder")
    _strategy_argument(replay, "the strategy of the recorded session")
    replay.add_argument("--json", action="store_true", help="print report.json to stdout")
    replay.add_argument("--play", action="store_true", help="send the frames onto --interface/--channel")
    replay.add_argument("--interface", help="python-can interface (with --play)")
    replay.add_argument("--channel", help="python-can channel (with --play)")
    replay.add_argument(
        "--speed",
        type=bounded(0.0, 1000.0, low_open=True),
        default=1.0,
        help="playback speed factor, in (0, 1000] (with --play)",
    )
    replay.set_defaults(func=cmd_replay)

    listen = sub.add_parser("listen", help="analyse the measurements seen on a bus, sending nothing")
    listen.add_argument("--interface", default="socketcan")
    listen.add_argument("--channel", default="vcan0")
    listen.add_argument(
        "--node-id", type=node_id_argument, help="the drive's node id (default: every node seen)"
    )
    listen.add_argument("--peaking-db", type=PEAKING_DB, default=1.0, help="dB, in (0, 10]")
    _strategy_argument(listen, "the strategy of the sessions heard")
    listen.add_argument(
        "--duration",
        type=bounded(0.0, 1e6, "s", low_open=True),
        help="stop after this many seconds (default: session end)",
    )
    listen.add_argument("--report", help="report folder")
    listen.add_argument("--json", action="store_true")
    listen.set_defaults(func=cmd_listen)

    export = sub.add_parser(
        "export", help="a report's measured FRFs (csv, mat, frd) or tuned parameters (dcf) as a file"
    )
    export.add_argument("report", help="a report folder or its report.json")
    export.add_argument(
        "--format",
        required=True,
        choices=FORMATS,
        help="csv: FRFs, magnitude dB, phase deg, coherence; mat: MATLAB structs (f_hz, H, coherence); "
        "frd: npz of omega rad/s and response for control.frd; dcf: CiA 306 DCF of the tuned parameters",
    )
    export.add_argument("--out", required=True, help="the file to write (dcf: must end in .dcf)")
    export.set_defaults(func=cmd_export)

    demo = sub.add_parser("demo", help="emulator and tuner in one process on the virtual bus")
    demo.add_argument(
        "--plant",
        default=DEFAULT_PLANT,
        help=f"a packaged plant (e.g. rigid-motor) or a plant file (TOML); default {DEFAULT_PLANT}",
    )
    demo.add_argument("--realtime", action="store_true", help="run the emulator in real time")
    _tune_arguments(demo)
    demo.set_defaults(func=cmd_demo, dry_run=False, save=False)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "host_id", None) is not None and args.host_id == getattr(args, "node_id", 1):
        parser.error(f"--host-id must differ from the drive's node id ({args.host_id})")
    if getattr(args, "action", None) in ("dump", "load") and not args.file:
        console.print(f"servo-tune: error: params {args.action} needs --file")
        return 2
    try:
        return args.func(args)
    except TuningError as error:
        console.print(f"servo-tune: tuning failed: {error}")
        return 3
    except (DriveError, canopen.SdoCommunicationError, canopen.SdoAbortedError, OSError, ValueError) as error:
        console.print(f"servo-tune: error: {error}")
        return 2
    except KeyboardInterrupt:
        console.print("servo-tune: interrupted")
        return 130


if __name__ == "__main__":
    sys.exit(main())
