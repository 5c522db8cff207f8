"""``make bench``: the emulator's speed figures. Prints a table and writes bench/results.json.

- free-running real-time factor (drive s per wall s, one core, no CAN) on the default plant with all four
  filter slots active and PRBS excitation on; the median of several runs, and the ratio to a bare loop;
- real-time pacing held for a while (default 60 s): tick-chunk overruns and start-lateness percentiles.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time
from pathlib import Path

import numpy as np

from drive_emulator.filters import FilterSpec
from drive_emulator.firmware import Firmware
from drive_emulator.pacing import Pacer
from drive_emulator.plant import load_plant
from drive_emulator.timing import TS_V

ROOT = Path(__file__).resolve().parent.parent
FILTERS = (
    FilterSpec(type="lag2", fZ=146.0, fP=74.0, DZ=0.5, DP=0.5),
    FilterSpec(type="notch", fN=600.0, Dz=0.1, Dp=0.5),
    FilterSpec(type="lowpass2", fP=900.0, DP=0.7),
    FilterSpec(type="lag1", fZ=300.0, fP=200.0),
)


def _firmware(loaded: bool) -> Firmware:
    firmware = Firmware(load_plant(ROOT / "plants" / "montech-belt.toml"), recorder_capacity=1 << 16)
    if loaded:
        for slot, spec in enumerate(FILTERS, start=1):
            firmware.set_filter(slot, spec)
        firmware.set_parameters(
            {
                "excitation.kind": "prbs",
                "excitation.prbs_bits": 12,
                "excitation.amplitude": 5.0,
                "excitation.max_duration_s": 3600.0,
            }
        )
    firmware.enable()
    if loaded:
        firmware.start_excitation()
    firmware.run(400)  # compile / warm up
    return firmware


def real_time_factor(loaded: bool, drive_s: float, runs: int) -> list[float]:
    """Drive seconds per wall second of `runs` free-running runs of `drive_s` each."""
    factors = []
    for _ in range(runs):
        firmware = _firmware(loaded)
        ticks = round(drive_s / TS_V)
        start = time.perf_counter()
        for _ in range(ticks // 400):  # the chunk size the offline simulation uses
            firmware.run(400)
        factors.append(drive_s / (time.perf_counter() - start))
        assert firmware.status().state == "enabled" and firmware.exciting == loaded
    return factors


def realtime_pacing(duration_s: float) -> dict:
    firmware = _firmware(loaded=True)
    pacer = Pacer(1.0, chunk_ticks=4)
    stats = pacer.run(firmware.run, round(duration_s / TS_V))
    return {
        "drive_s": stats.drive_s,
        "wall_s": stats.wall_s,
        "chunks": stats.chunks,
        "chunk_ms": 4 * TS_V * 1e3,
        "overruns": stats.overruns,
        "lateness_p50_ms": stats.lateness_p50_s * 1e3,
        "lateness_p99_ms": stats.lateness_p99_s * 1e3,
        "lateness_max_ms": stats.lateness_max_s * 1e3,
    }


def can_stream(duration_s: float) -> dict:
    """The drive in real time on the virtual bus with the full 4 kHz stream: frames sent vs expected,
    loss seen by a receiver, overruns, the emulator's CPU share, the computed bus load at 1 Mbit/s."""
    import threading
    import uuid

    import can
    import canopen

    from drive_emulator.emulator import DriveEmulator
    from drive_emulator.stream import decode_frames, frame_bits_worst_case, frames_from_messages

    channel = f"bench-{uuid.uuid4().hex}"
    drive_bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    receiver_bus = can.Bus(interface="virtual", channel=channel)
    received: list[can.Message] = []
    stop = threading.Event()
    receiver_cpu = [0.0]

    def receive() -> None:
        start = time.thread_time()
        while not stop.is_set():
            message = receiver_bus.recv(0.05)
            if message is not None and message.arbitration_id == 0x281:
                received.append(message)
        receiver_cpu[0] = time.thread_time() - start

    drive = DriveEmulator.from_plant_file(ROOT / "plants" / "montech-belt.toml", 1)
    drive.param_file = None  # the benchmark stores nothing
    network = canopen.Network()
    network.connect(interface="virtual", channel=channel)
    try:
        drive.start(drive_bus, pacing="realtime")
        node = network.add_node(1, str(ROOT / "dbc" / "servostar-emu.eds"))
        thread = threading.Thread(target=receive, daemon=True)
        thread.start()
        node.nmt.state = "OPERATIONAL"
        node.sdo["stream"]["enable"].raw = 1
        wall0, cpu0 = time.perf_counter(), time.process_time()
        time.sleep(duration_s)
        node.sdo["stream"]["enable"].raw = 0
        wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
        time.sleep(0.2)
        stats = drive.pacing_stats
        sent = drive.node.frames_sent
        full = drive.node.send_buffer_full
    finally:
        stop.set()
        drive.stop()
        network.disconnect()
        receiver_bus.shutdown()
        drive_bus.shutdown()
    decoded = decode_frames(frames_from_messages(received, 1), 1e-4)
    # every tick between the first and the last frame received must have arrived
    expected = int(decoded.tick[-1] - decoded.tick[0] + 1) if decoded.tick.size else 0
    bits_per_s = len(received) / wall * frame_bits_worst_case(8)
    return {
        "duration_s": wall,
        "stream_frames_expected": expected,
        "stream_frames_received": len(received),
        "frames_sent_all_kinds": sent,
        "send_buffer_full": full,
        "lost_by_counter": decoded.lost,
        "overruns": stats.overruns if stats else None,
        "chunks": stats.chunks if stats else None,
        "emulator_cpu_share": (cpu - receiver_cpu[0]) / wall,
        "bus_load_1mbit_worst_case": bits_per_s / 1e6,
    }


def tuning_session(runs: int) -> dict:
    """The demo session on the default plant (emulator free-running in this process, virtual bus)."""
    import tempfile
    import uuid

    import can
    import canopen

    from drive_emulator.emulator import DriveEmulator
    from tuner_host.client import DriveClient
    from tuner_host.session import TuneOptions, TuningSession

    rows = []
    for _ in range(runs):
        channel = f"bench-tune-{uuid.uuid4().hex}"
        drive_bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
        with tempfile.TemporaryDirectory() as scratch:
            drive = DriveEmulator.from_plant_file(
                ROOT / "plants" / "montech-belt.toml", 1, Path(scratch) / "p.json"
            )
            network = canopen.Network()
            try:
                drive.start(drive_bus, pacing="free")
                network.connect(interface="virtual", channel=channel, receive_own_messages=True)
                client = DriveClient(network, 1)
                report = TuningSession(network, client, TuneOptions()).run()
                client.close()
            finally:
                network.disconnect()
                drive.stop()
                drive_bus.shutdown()
        rows.append(report)
    wall = [r["timing"]["wall_s"] for r in rows]
    drive_time = [r["timing"]["drive_time_s"] for r in rows]
    last = rows[-1]
    return {
        "runs": runs,
        "wall_s_median": statistics.median(wall),
        "drive_time_s_median": statistics.median(drive_time),
        "lost_samples": [r["measurement"]["lost_samples"] for r in rows],
        "outcome": [r["outcome"] for r in rows],
        "verified": last["verified"],
        "predicted": last["predicted"],
        "result": last["result"],
    }


def stream_decoding(frames_n: int = 1_000_000, cantools_n: int = 50_000, repeats: int = 5) -> dict:
    """Vectorised stream decoding (numpy over the raw frames) against cantools' per-frame decode."""
    import cantools

    from drive_emulator.stream import STREAM_SCALE_VELOCITY, decode_frames, pack_velocity_frames

    rng = np.random.default_rng(0)
    tick = np.arange(frames_n, dtype=np.int64)
    frames = pack_velocity_frames(tick, rng.normal(0, 10, frames_n), rng.normal(0, 100, frames_n))
    numpy_rates = []
    for _ in range(repeats):
        start = time.perf_counter()
        decode_frames(frames, STREAM_SCALE_VELOCITY)
        numpy_rates.append(frames_n / (time.perf_counter() - start))
    db = cantools.database.load_file(str(ROOT / "dbc" / "servostar-emu.dbc"))
    message = db.get_message_by_frame_id(0x281)
    payloads = [bytes(row) for row in frames[:cantools_n]]
    cantools_rates = []
    for _ in range(repeats):
        start = time.perf_counter()
        for payload in payloads:
            message.decode(payload)
        cantools_rates.append(cantools_n / (time.perf_counter() - start))
    return {
        "numpy_frames_per_s_median": statistics.median(numpy_rates),
        "cantools_frames_per_s_median": statistics.median(cantools_rates),
        "ratio": statistics.median(numpy_rates) / statistics.median(cantools_rates),
        "frames_numpy": frames_n,
        "frames_cantools": cantools_n,
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=5, help="free-running runs per case")
    parser.add_argument("--drive-s", type=float, default=10.0, help="drive time per free-running run, s")
    parser.add_argument("--realtime-s", type=float, default=60.0, help="real-time pacing duration, s")
    parser.add_argument("--can-s", type=float, default=60.0, help="real-time run with the CAN stream, s")
    parser.add_argument("--sessions", type=int, default=3, help="tuning sessions on the default plant")
    parser.add_argument("--out", default=str(ROOT / "bench" / "results.json"))
    args = parser.parse_args()

    loaded, bare = [], []
    for _ in range(args.runs):  # interleaved, so that clock changes of the machine hit both alike
        loaded += real_time_factor(True, args.drive_s, 1)
        bare += real_time_factor(False, args.drive_s, 1)
    print(f"real-time pacing for {args.realtime_s:g} s ...", flush=True)
    paced = realtime_pacing(args.realtime_s)
    print(f"real time with the full CAN stream for {args.can_s:g} s ...", flush=True)
    stream = can_stream(args.can_s)
    print("stream decoding ...", flush=True)
    decoding = stream_decoding()
    print(f"{args.sessions} tuning sessions on the default plant ...", flush=True)
    session = tuning_session(args.sessions)
    results = {
        "machine": {
            "python": platform.python_version(),
            "processor": platform.processor() or platform.machine(),
        },
        "free_running": {
            "plant": "montech-belt",
            "drive_s_per_run": args.drive_s,
            "runs": args.runs,
            "rtf_4_filters_prbs_median": statistics.median(loaded),
            "rtf_4_filters_prbs_all": loaded,
            "rtf_bare_median": statistics.median(bare),
            "ratio_loaded_to_bare": statistics.median(loaded) / statistics.median(bare),
        },
        "realtime": paced,
        "can_stream": stream,
        "tuning_session": session,
        "stream_decoding": decoding,
    }
    fr = results["free_running"]
    rows = [
        (
            "free-running RTF, 4 filters + PRBS (median)",
            f"{fr['rtf_4_filters_prbs_median']:.0f}x",
            f"min {min(loaded):.0f}x, max {max(loaded):.0f}x over {args.runs} runs of {args.drive_s:g} s",
        ),
        (
            "free-running RTF, bare loop (median)",
            f"{fr['rtf_bare_median']:.0f}x",
            f"loaded/bare = {fr['ratio_loaded_to_bare']:.2f}",
        ),
        (
            "real-time: chunk overruns",
            f"{paced['overruns']}",
            f"of {paced['chunks']} chunks of {paced['chunk_ms']:g} ms",
        ),
        (
            "real-time: start lateness p50 / p99",
            f"{paced['lateness_p50_ms']:.3f} / {paced['lateness_p99_ms']:.3f} ms",
            f"max {paced['lateness_max_ms']:.2f} ms over {paced['drive_s']:g} s",
        ),
    ]
    rows += [
        (
            "CAN stream: frames received / expected",
            f"{stream['stream_frames_received']} / {stream['stream_frames_expected']}",
            f"lost by counter {stream['lost_by_counter']}, send buffer full {stream['send_buffer_full']}",
        ),
        (
            "CAN stream: overruns, emulator CPU share",
            f"{stream['overruns']}, {stream['emulator_cpu_share'] * 100:.0f} %",
            f"of {stream['chunks']} chunks; CPU = process minus the receiver thread",
        ),
        (
            "CAN stream: bus load at 1 Mbit/s",
            f"{stream['bus_load_1mbit_worst_case'] * 100:.1f} %",
            "worst-case bit stuffing, stream frames only",
        ),
    ]
    verified = session["verified"]
    rows += [
        (
            "stream decode: numpy / cantools (median)",
            "{:.1f} M / {:.0f} k frames/s".format(
                decoding["numpy_frames_per_s_median"] / 1e6, decoding["cantools_frames_per_s_median"] / 1e3
            ),
            f"ratio {decoding['ratio']:.0f}x; target >= 1 M/s and >= 10x",
        ),
        (
            "tuning session (demo): wall / drive time (median)",
            f"{session['wall_s_median']:.1f} / {session['drive_time_s_median']:.1f} s",
            f"{session['runs']} runs, outcomes {', '.join(session['outcome'])}; target 20 s / 15 s",
        ),
        (
            "tuning session: lost samples",
            ", ".join(str(n) for n in session["lost_samples"]),
            "in the open-loop measurement of each run",
        ),
        (
            "tuning session: verified bandwidth / peaking",
            f"{verified['bandwidth_hz']:.1f} Hz / {verified['peaking_db']:.2f} dB",
            "predicted {bandwidth_hz:.1f} Hz / {peaking_db:.2f} dB".format(**session["predicted"]),
        ),
        (
            "tuning session: verified margins",
            f"GM {verified['gain_margin_db']:.1f} dB, PM {verified['phase_margin_deg']:.0f} deg",
            f"Kp {session['result']['Kp']:.4f} A/(rad/s), Tn {session['result']['Tn'] * 1e3:.1f} ms, "
            + ", ".join(f["type"] for f in session["result"]["filters"]),
        ),
    ]
    width = max(len(r[0]) for r in rows)
    print(f"\n{'figure':<{width}}  {'value':>16}  note")
    for name, value, note in rows:
        print(f"{name:<{width}}  {value:>16}  {note}")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(results, indent=2, default=float) + "\n")
    print(f"\nwrote {out}")
    return 0 if np.isfinite(fr["rtf_4_filters_prbs_median"]) else 1


if __name__ == "__main__":
    raise SystemExit(main())
