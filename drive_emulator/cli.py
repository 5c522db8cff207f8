"""``drive-emulator``: the emulated drive's command line (``python -m drive_emulator`` is the same)."""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from . import model
from .excitation import EXCITATION_KINDS, excited_bins
from .firmware import CommandError, Firmware
from .pacing import parse_pacing
from .params import ParameterError, ParameterStore, parameter_table
from .plant import Plant, PlantFileError, load_plant, two_mass_parameters
from .response import periodic_frf, step_metrics
from .simulate import simulate
from .timing import TS_V

DEFAULT_PLANT = Path(__file__).resolve().parent.parent / "plants" / "montech-belt.toml"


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
    plant = load_plant(args.plant)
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
    from .simulate import save_npz

    save_npz(args.out, result, plant)
    stats, status = result.pacing, result.status
    print(
        f"{plant.name}: {stats.drive_s:.3f} s of drive time in {stats.wall_s:.2f} s wall "
        f"({stats.real_time_factor:.1f}x real time), state {status.state}"
        + (f", faults {', '.join(status.faults)}" if status.faults else "")
        + f", excitation end: {status.excitation_end}; wrote {args.out}"
    )
    return 0 if status.state != "fault" else 3


def demo_summary(plant: Plant) -> dict:
    """The offline demo: resonances, a step with the default tuning, and a PRBS open-loop measurement
    compared with the analytic loop model."""
    summary: dict = {"plant": plant.name, "masses": plant.n_masses}
    if plant.n_masses == 2:
        load = plant.loads[0]
        tm = two_mass_parameters(plant.motor.J, load.J, load.c, load.d)
        summary["two_mass"] = {
            "f_AR_hz": tm.f_AR_hz,
            "f_R_hz": tm.f_R_hz,
            "low_freq_gain_db": 20 * np.log10(tm.low_freq_gain),
            "D_Z": tm.D_Z,
            "D_P": tm.D_P,
        }
    # step with the drive's default tuning
    step_size = 10.0
    step = simulate(plant, 0.5, velocity=step_size)
    metrics = step_metrics(step.signals.time_s, step.signals.v, step_size)
    defaults = Firmware(plant).params
    summary["step"] = {
        "Kp": defaults.get("velocity_loop.Kp"),
        "Tn": defaults.get("velocity_loop.Tn"),
        "size_rad_s": step_size,
        **metrics.as_dict(),
    }
    # open-loop measurement: P only, PRBS at the velocity command
    kp, bits, periods = 0.05, 11, 6
    settings = {
        "velocity_loop.Kp": kp,
        "velocity_loop.Tn": 0.0,
        "excitation.kind": "prbs",
        "excitation.prbs_bits": bits,
        "excitation.amplitude": 20.0,
    }
    period = (1 << bits) - 1
    run = simulate(plant, (periods + 1) * period * TS_V, settings, progress=_progress("PRBS measurement"))
    sig = run.signals
    bins = excited_bins(run_spec(plant, settings), TS_V)
    f_hz = bins / (period * TS_V)
    keep = f_hz < 1000.0
    measured = periodic_frf(sig.v, sig.e, period, bins[keep])
    analytic = model.open_loop_response(plant, kp, 0.0, [], f_hz[keep])
    err_db = 20 * np.log10(np.abs(measured / analytic))
    err_deg = np.degrees(np.angle(measured / analytic))
    fine = np.geomspace(1.0, 1999.0, 4000)
    summary["measurement"] = {
        "Kp": kp,
        "prbs_bits": bits,
        "periods": periods,
        "frequency_resolution_hz": float(f_hz[0]),
        "bins_below_1khz": int(keep.sum()),
        "max_error_db": float(np.abs(err_db).max()),
        "max_error_deg": float(np.abs(err_deg).max()),
        "real_time_factor": run.pacing.real_time_factor,
        "analytic_metrics": model.loop_metrics(
            fine, model.open_loop_response(plant, kp, 0.0, [], fine)
        ).as_dict(),
    }
    rows = []
    for target in (10, 30, 74, 105, 146, 300, 600, 900):
        i = int(np.argmin(np.abs(f_hz[keep] - target)))
        rows.append(
            {
                "f_hz": float(f_hz[keep][i]),
                "measured_db": float(20 * np.log10(abs(measured[i]))),
                "model_db": float(20 * np.log10(abs(analytic[i]))),
                "measured_deg": float(np.degrees(np.angle(measured[i]))),
                "model_deg": float(np.degrees(np.angle(analytic[i]))),
            }
        )
    summary["measurement"]["table"] = rows
    return summary


def run_spec(plant: Plant, settings: dict[str, object]):
    """The ExcitationSpec that `settings` describe on a fresh drive."""
    firmware = Firmware(plant, recorder_capacity=1)
    firmware.set_parameters(settings)
    return firmware.excitation_spec()


def print_demo(summary: dict) -> None:
    print(f"\nplant {summary['plant']} ({summary['masses']} masses)")
    if "two_mass" in summary:
        tm = summary["two_mass"]
        print(
            f"  paper eqs. 1-9: f_AR {tm['f_AR_hz']:.1f} Hz, f_R {tm['f_R_hz']:.1f} Hz, "
            f"low-frequency gain {tm['low_freq_gain_db']:.1f} dB, D_Z {tm['D_Z']:.3f}, D_P {tm['D_P']:.3f}"
        )
    st = summary["step"]
    print(
        f"  step {st['size_rad_s']:g} rad/s with the default tuning "
        f"(Kp {st['Kp']:g} A/(rad/s), Tn {st['Tn']:g} s): "
        f"overshoot {st['overshoot_pct']:.1f} %, rise {st['rise_time_s'] * 1e3:.1f} ms, "
        f"settling (2 %) {st['settling_time_s'] * 1e3:.1f} ms"
    )
    m = summary["measurement"]
    print(
        f"  open loop L = V/E, PRBS {m['prbs_bits']} bits x {m['periods']} periods, Kp {m['Kp']:g}, "
        f"resolution {m['frequency_resolution_hz']:.2f} Hz, {m['real_time_factor']:.0f}x real time"
    )
    print(f"  {'f / Hz':>8} {'|L| meas':>9} {'|L| model':>9} {'arg meas':>9} {'arg model':>9}")
    for row in m["table"]:
        print(
            f"  {row['f_hz']:8.1f} {row['measured_db']:8.2f}dB {row['model_db']:8.2f}dB "
            f"{row['measured_deg']:8.1f}\u00b0 {row['model_deg']:8.1f}\u00b0"
        )
    print(
        f"  measured vs analytic below 1 kHz ({m['bins_below_1khz']} bins): "
        f"max {m['max_error_db']:.3f} dB, {m['max_error_deg']:.2f} deg"
    )
    am = m["analytic_metrics"]
    print(
        f"  analytic loop at Kp {m['Kp']:g}: crossover {am['crossover_hz']:.1f} Hz, phase margin "
        f"{am['phase_margin_deg']:.1f} deg, gain margin {am['gain_margin_db']:.1f} dB, "
        f"bandwidth {am['bandwidth_hz']:.1f} Hz"
    )


def cmd_demo(args: argparse.Namespace) -> int:
    summary = demo_summary(load_plant(args.plant))
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        print_demo(summary)
    return 0


def _parse_axes(args: argparse.Namespace) -> list[tuple[int, str]]:
    if not args.axis:
        return [(args.node_id, args.plant)]
    axes = []
    for item in args.axis:
        node, sep, plant = item.partition(":")
        if not sep or not node.isdigit():
            raise ValueError(f"--axis expects ID:PLANT, e.g. 2:plants/rigid-motor.toml (got {item!r})")
        axes.append((int(node), plant))
    return axes


def cmd_run(args: argparse.Namespace) -> int:
    import can

    from .emulator import DriveEmulator, EmulatorRack

    scale = parse_pacing(args.pacing)
    axes = [
        DriveEmulator.from_plant_file(plant, node_id, args.param_file if len(args.axis) <= 1 else None)
        for node_id, plant in _parse_axes(args)
    ]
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
        rack.start(bus, "free" if scale is None else scale, args.bitrate)
        ids = ", ".join(str(axis.node_id) for axis in axes)
        print(
            f"drive-emulator: node(s) {ids} on {args.interface}:{args.channel}; Ctrl-C stops", file=sys.stderr
        )
        started = time.monotonic()
        while rack.error is None:
            time.sleep(0.5)
            elapsed = time.monotonic() - started
            stats = rack.pacing_stats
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
            print(
                "\r"
                + " | ".join(parts)
                + f" | bus {load:5.1f} % | overruns {stats.overruns if stats else 0}   ",
                end="",
                file=sys.stderr,
                flush=True,
            )
        raise RuntimeError(f"firmware thread stopped: {rack.error}")
    except KeyboardInterrupt:
        print("\ndrive-emulator: stopping (drives disabled)", file=sys.stderr)
        return 0
    finally:
        rack.stop()
        bus.shutdown()


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="drive-emulator", description="A virtual ServoStar-style servo drive."
    )
    sub = parser.add_subparsers(dest="command", required=True)

    sim = sub.add_parser("simulate", help="run the firmware offline and write the recorded signals (npz)")
    sim.add_argument("--plant", required=True, help="plant file (TOML)")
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
    run.add_argument("--plant", default=str(DEFAULT_PLANT), help="plant file (single axis)")
    run.add_argument("--axis", action="append", default=[], metavar="ID:PLANT", help="an axis (repeatable)")
    run.add_argument("--bitrate", type=float, default=1e6, help="bit rate, bit/s (default 1000000)")
    run.add_argument("--pacing", default="realtime", help="realtime | free | a scale factor such as 0.25")
    run.add_argument("--param-file", help="where 0x1010 stores the parameters (default: beside the plant)")
    run.set_defaults(func=cmd_run)

    demo = sub.add_parser("demo", help="offline demonstration on a plant: step, PRBS measurement vs model")
    demo.add_argument("--plant", default=str(DEFAULT_PLANT), help="plant file (default: montech-belt)")
    demo.add_argument("--json", action="store_true", help="print the summary as JSON")
    demo.set_defaults(func=cmd_demo)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (PlantFileError, ParameterError, CommandError, ValueError, OSError) as error:
        print(f"drive-emulator: error: {error}", file=sys.stderr)
        return 2
