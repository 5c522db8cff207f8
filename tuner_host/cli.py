"""``servo-tune``: the commissioning tool's command line.

Sub-commands: ``tune`` (the whole auto-tuning session), ``measure`` (open and closed loop only),
``params get|set|dump|load|save|restore``, ``demo`` (the embedded default: emulator and tuner in one
process on the virtual bus).
"""

from __future__ import annotations

import argparse
import contextlib
import json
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

from .client import HOST_NODE_ID, DriveClient, DriveError
from .procedure import STRATEGIES
from .session import TuneOptions, TuningError, TuningSession

ROOT = Path(__file__).resolve().parent.parent
DEFAULT_PLANT = ROOT / "plants" / "montech-belt.toml"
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
        plant_name=plant_name,
        measure_only=getattr(args, "measure_only", False),
        strategy=getattr(args, "strategy", "paper"),
    )


def run_session(
    network: canopen.Network, node_id: int, options: TuneOptions, report_dir: Path | None
) -> dict:
    client = DriveClient(network, node_id, host_node_id=HOST_NODE_ID)
    try:
        with Progress(
            TextColumn("{task.description:<10}"), BarColumn(), TimeElapsedColumn(), console=console
        ) as progress:
            session = TuningSession(network, client, options, _PhaseProgress(progress), report_dir)
            return session.run()
    finally:
        client.close()


def _print_result(report: dict, as_json: bool) -> None:
    from .report import console_table, to_json_safe

    if as_json:
        print(json.dumps(to_json_safe(report), indent=2))
        return
    console.print(console_table(report))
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
        report = run_session(network, args.node_id, _options(args), report_dir)
    _print_result(report, args.json)
    return 0


def cmd_params(args: argparse.Namespace) -> int:
    with open_network(args.interface, args.channel, args.bitrate) as network:
        client = DriveClient(network, args.node_id)
        try:
            client.wait_for_node(2.0)
            if args.action == "get":
                for name in args.names or client.writable_names():
                    print(f"{name} = {client.get(name)}")
            elif args.action == "set":
                for item in args.names:
                    name, sep, text = item.partition("=")
                    if not sep:
                        raise DriveError(f"params set expects NAME=VALUE (got {item!r})")
                    client.set(name, _parse_value(text))
            elif args.action == "dump":
                content = {
                    "schema": "servo-tune.params/1",
                    "node_id": args.node_id,
                    "parameters": client.read_all(),
                }
                Path(args.file).write_text(json.dumps(content, indent=2) + "\n")
                print(f"wrote {len(content['parameters'])} parameters to {args.file}")
            elif args.action == "load":
                content = json.loads(Path(args.file).read_text())
                client.set_many(content["parameters"])
                print(f"loaded {len(content['parameters'])} parameters from {args.file}")
            elif args.action == "save":
                client.save()
                print("parameters stored in the drive (0x1010)")
            elif args.action == "restore":
                client.restore_defaults()
                print("factory defaults restored (0x1011)")
        finally:
            client.close()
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
    from drive_emulator.emulator import DriveEmulator
    from drive_emulator.plant import load_plant

    plant_path = Path(args.plant)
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
                report = run_session(network, 1, _options(args, plant.name), report_dir)
        finally:
            drive.stop()
            drive_bus.shutdown()
    _print_result(report, args.json)
    if report_dir is not None:
        console.print(f"report: {report_dir / 'report.html'}")
    return 0


def analyse_frames(
    frames, node_id: int | None, peaking_db: float, extra: dict, strategy: str = "paper"
) -> list[dict]:
    """Replay every session of `node_id` (or of every node) found in `frames`."""
    from .replay import ObjectNames, ReplayError, find_nodes, replay_session, split_sessions

    nodes = [node_id] if node_id else find_nodes(frames)
    if not nodes:
        raise ReplayError("no node answered an SDO request in the log: it holds no measurement")
    names = ObjectNames()
    own = {0x000, 0x77F}
    for node in nodes:
        own |= {
            0x080 + node,
            0x180 + node,
            0x280 + node,
            0x380 + node,
            0x480 + node,
            0x200 + node,
            0x580 + node,
            0x600 + node,
            0x700 + node,
        }
    foreign = int((~frames.valid).sum() + (~np.isin(frames.arbitration_id[frames.valid], list(own))).sum())
    reports = []
    for node in nodes:
        for session in split_sessions(frames, node, names):
            try:
                report = replay_session(session, peaking_db, strategy=strategy)
            except ReplayError as error:
                console.print(f"node {node}: {error}")
                continue
            report["replay"].update(extra, foreign_frames=foreign)
            reports.append(report)
    if not reports:
        raise ReplayError("the log holds no complete measurement of a tuning session")
    return reports


def _show_reports(reports: list[dict], report_dir: Path | None, as_json: bool) -> None:
    from .report import write_report

    for k, report in enumerate(reports):
        for entry in report["replay"]["measurements"]:
            if entry["lost"]:
                console.print(
                    f"node {report['node_id']}: measurement at tick {entry['start_tick']}: "
                    f"{entry['lost']} samples lost ({100 * entry['lost_share']:.2f} %)"
                )
        if report_dir is not None:
            folder = report_dir if len(reports) == 1 else report_dir / f"node{report['node_id']}-{k + 1}"
            write_report(report, folder)
            console.print(f"report: {folder / 'report.html'}")
        report.setdefault("timing", {"wall_s": 0.0, "drive_time_s": 0.0})
        _print_result(report, as_json)


def cmd_replay(args: argparse.Namespace) -> int:
    from .logfile import read_log
    from .replay import Frames

    log = read_log(args.log)
    for problem in log.problems[:10]:
        console.print(f"{args.log}:{problem.line}: skipped: {problem.reason}")
    if len(log.problems) > 10:
        console.print(f"{args.log}: {len(log.problems)} broken lines skipped in all")
    if log.dropcounts:
        dropped = sum(d.count for d in log.dropcounts)
        console.print(f"{args.log}: the capture reports {dropped} dropped frames (DROPCOUNT)")
    if args.play:
        if not args.interface or not args.channel:
            raise ValueError("replay --play needs --interface and --channel")
        return play(log, args.interface, args.channel, args.speed)
    extra = {
        "log": str(args.log),
        "frames": len(log),
        "broken_lines": len(log.problems),
        "dropcount": sum(d.count for d in log.dropcounts),
    }
    reports = analyse_frames(Frames.from_log(log), args.node_id, args.peaking_db, extra, args.strategy)
    _show_reports(reports, Path(args.report) if args.report else None, args.json)
    return 0


def play(log, interface: str, channel: str, speed: float) -> int:
    """Send the logged frames onto a bus with their original timing, scaled by `speed`."""
    import time

    if not speed > 0:
        raise ValueError(f"--speed must be > 0 (got {speed:g})")
    bus = can.Bus(interface=interface, channel=channel)
    sent = 0
    try:
        start_wall, start_log = time.perf_counter(), None
        for message in log.messages():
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


def cmd_listen(args: argparse.Namespace) -> int:
    """Passive: record the bus (sending nothing) until a session ends or Ctrl-C, then analyse."""
    import time

    from .replay import Frames

    try:
        bus = can.Bus(interface=args.interface, channel=args.channel, receive_own_messages=False)
    except (can.CanError, OSError, ValueError, ImportError) as error:
        raise DriveError(
            f"cannot open CAN interface {args.interface!r} channel {args.channel!r}: {error}"
        ) from None
    recorded: list[can.Message] = []
    ended = [0.0]
    nodes = {args.node_id} if args.node_id else set(range(1, 128))

    def on_message(message: can.Message) -> None:
        recorded.append(message)
        data = message.data
        # a commissioning-session commit or abort: 0x2100 sub 1 = 2 or 3, written to a node we watch
        if (
            0x600 < message.arbitration_id <= 0x67F
            and message.arbitration_id - 0x600 in nodes
            and len(data) == 8
            and data[0] & 0xE0 == 0x20
            and data[1:4] == b"\x00\x21\x01"
            and data[4] in (2, 3)
        ):
            ended[0] = time.monotonic()

    notifier = can.Notifier(bus, [on_message])
    console.print(f"listening on {args.interface}:{args.channel} (nothing is sent); Ctrl-C to stop")
    try:
        deadline = time.monotonic() + args.duration if args.duration else None
        while not (ended[0] and time.monotonic() - ended[0] > 0.5):
            if deadline is not None and time.monotonic() > deadline:
                break
            time.sleep(0.05)
    except KeyboardInterrupt:
        pass
    finally:
        notifier.stop()
        bus.shutdown()
    console.print(f"recorded {len(recorded)} frames")
    reports = analyse_frames(
        Frames.from_messages(recorded),
        args.node_id,
        args.peaking_db,
        {"frames": len(recorded)},
        args.strategy,
    )
    _show_reports(reports, Path(args.report) if args.report else None, args.json)
    return 0


def _bus_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--interface", default="socketcan", help="python-can interface (default socketcan)")
    parser.add_argument("--channel", default="vcan0", help="python-can channel (default vcan0)")
    parser.add_argument("--bitrate", type=float, default=1e6, help="bit rate, bit/s")
    parser.add_argument("--node-id", type=int, default=1, help="the drive's node id")


def _tune_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--peaking-db", type=float, default=1.0, help="target max |T|, dB (default 1.0)")
    parser.add_argument("--velocity-offset", type=float, default=0.0, help="velocity while measuring, rad/s")
    parser.add_argument(
        "--report", help="report folder (report.json, report.html, plots, samples, session.log)"
    )
    parser.add_argument("--json", action="store_true", help="print report.json to stdout")
    _strategy_argument(parser, "the tuning strategy (default paper)")


def _strategy_argument(parser: argparse.ArgumentParser, text: str) -> None:
    parser.add_argument(
        "--strategy",
        choices=STRATEGIES,
        default="paper",
        help=f"{text}: paper = Krah 2004's procedure; optimal = filters and PI jointly, robust to "
        "+-20 %% load inertia and stiffness; inertia = total inertia and a rigid-body rule, no filters",
    )


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="servo-tune", description="Bode-plot auto-tuning over CAN.")
    sub = parser.add_subparsers(dest="command", required=True)
    tune = sub.add_parser("tune", help="tune a drive's velocity loop")
    _bus_arguments(tune)
    _tune_arguments(tune)
    tune.add_argument("--save", action="store_true", help="store the result in the drive (0x1010)")
    tune.add_argument("--dry-run", action="store_true", help="measure and compute, write nothing")
    tune.set_defaults(func=cmd_tune)

    measure = sub.add_parser(
        "measure",
        help="measure the open and closed loop with the drive's present parameters (nothing written)",
    )
    _bus_arguments(measure)
    _tune_arguments(measure)
    measure.set_defaults(func=cmd_tune, measure_only=True, save=False)

    params = sub.add_parser("params", help="read, write, dump, load, save or restore parameters")
    params.add_argument("action", choices=["get", "set", "dump", "load", "save", "restore"])
    params.add_argument("names", nargs="*", help="get: NAME ...; set: NAME=VALUE ...")
    params.add_argument("--file", help="dump / load: the parameter file (JSON)")
    _bus_arguments(params)
    params.set_defaults(func=cmd_params)

    replay = sub.add_parser("replay", help="re-analyse a captured log offline, or play it onto a bus")
    replay.add_argument("log", help="candump (-L, -l, default with or without -t), asc, blf, trc, csv, mf4")
    replay.add_argument("--node-id", type=int, help="the drive's node id (default: every node in the log)")
    replay.add_argument("--peaking-db", type=float, default=1.0, help="the target of the recorded session")
    replay.add_argument("--report", help="report folder")
    _strategy_argument(replay, "the strategy of the recorded session")
    replay.add_argument("--json", action="store_true", help="print report.json to stdout")
    replay.add_argument("--play", action="store_true", help="send the frames onto --interface/--channel")
    replay.add_argument("--interface", help="python-can interface (with --play)")
    replay.add_argument("--channel", help="python-can channel (with --play)")
    replay.add_argument("--speed", type=float, default=1.0, help="playback speed factor (with --play)")
    replay.set_defaults(func=cmd_replay)

    listen = sub.add_parser("listen", help="analyse the measurements seen on a bus, sending nothing")
    listen.add_argument("--interface", default="socketcan")
    listen.add_argument("--channel", default="vcan0")
    listen.add_argument("--node-id", type=int, help="the drive's node id (default: every node seen)")
    listen.add_argument("--peaking-db", type=float, default=1.0)
    _strategy_argument(listen, "the strategy of the sessions heard")
    listen.add_argument("--duration", type=float, help="stop after this many seconds (default: session end)")
    listen.add_argument("--report", help="report folder")
    listen.add_argument("--json", action="store_true")
    listen.set_defaults(func=cmd_listen)

    demo = sub.add_parser("demo", help="emulator and tuner in one process on the virtual bus")
    demo.add_argument("--plant", default=str(DEFAULT_PLANT), help="plant file (default montech-belt)")
    demo.add_argument("--realtime", action="store_true", help="run the emulator in real time")
    _tune_arguments(demo)
    demo.set_defaults(func=cmd_demo, dry_run=False, save=False)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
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
