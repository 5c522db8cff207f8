"""``make bench``: the tuning suite and the speed figures; prints tables, writes benchmarks/results/.

- the tuning suite: every strategy (robust, the default; paper; inertia) on every plant of ``plants/``
  through the full session over the virtual bus, several sessions each (medians), beside the reference
  of ``benchmarks.reference`` (the widest robust PI + lag2 with perfect knowledge, cached) and the
  ratio of the verified bandwidth to it;
- free-running real-time factor (drive s per wall s, one core, no CAN) on the default plant with all four
  filter slots active and PRBS excitation on; the median of several runs, and the ratio to a bare loop;
- real-time pacing held for a while (default 60 s): tick-chunk overruns and start-lateness percentiles;
- the 4 kHz CAN stream in real time, stream decoding (numpy and cantools), the host's FRF and fit time
  for a 60 s capture, and the peak memory of a 10-minute real-time run (``benchmarks.perf``);
- the candump -L parse rate of the replay and the generation time of a 16-bit PRBS;
- replay time and peak memory of 0.1, 0.3 and 1 GB session logs (``benchmarks.replay_scaling``).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import statistics
import threading
import time
from pathlib import Path

import numpy as np

from drive_emulator.contract.filters import FilterSpec
from drive_emulator.contract.plant import load_plant
from drive_emulator.contract.timing import TS_V
from drive_emulator.firmware import Firmware
from drive_emulator.pacing import Pacer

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

    from drive_emulator.contract.stream import decode_frames, frame_bits_worst_case, frames_from_messages
    from drive_emulator.emulator import DriveEmulator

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
        full = drive.node.frames_lost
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


# The suite of plants (issue 7), every session with no flags (the friction plant's regime is the
# session's own finding); the paper strategy once more forced to standstill on the friction plant, to
# show what the nonlinearity does to a measurement there.
SUITE = (
    ("rigid-motor", {}),
    ("two-mass-1to1-stiff", {}),
    ("two-mass-1to9", {}),
    ("two-mass-1to48", {}),
    ("montech-belt", {}),
    ("three-mass-chain", {}),
    ("two-mass-1to5-friction-backlash", {}),
    ("stiff-1khz-resonance", {}),
)
STANDSTILL = ("two-mass-1to5-friction-backlash", {"velocity_offset": 0.0})


JUDGEMENT_TOLERANCE_DB = 0.05


def exact_judgement(stem: str, result: dict) -> dict:
    """The written tuning on the exact discrete loop of the plant's linear part and of its 4 truly
    varied plants (``reference.rule_plants``), on the reference's grid: the issue's judgement."""
    from drive_emulator.contract.filters import FilterSpec
    from tuner_host.rule import PEAKING_SLACK_DB
    from tuner_host.search import assess_design

    from .reference import PEAKING_DB, grid, plant_matrix

    filters = tuple(FilterSpec().with_changes(**f) for f in result.get("filters", []))
    f = grid()
    G = plant_matrix(load_plant(ROOT / "plants" / f"{stem}.toml"), f)
    judged = assess_design(f, G, float(result["Kp"]), float(result["Tn"]), filters, PEAKING_DB)
    return {
        "nominal_peaking_db": float(judged.peaking_db[0]),
        "worst_variant_peaking_db": float(np.max(judged.peaking_db[1:])),
        "bandwidth_hz": judged.bandwidth_hz,
        # the design was made on measured data: a few hundredths of a dB over the limits is measurement
        "keeps_rule": bool(
            np.all(judged.stable)
            and judged.peaking_db[0] <= PEAKING_DB + JUDGEMENT_TOLERANCE_DB
            and np.max(judged.peaking_db[1:]) <= PEAKING_DB + PEAKING_SLACK_DB + JUDGEMENT_TOLERANCE_DB
        ),
    }


def disturbance(stem: str, report: dict) -> dict:
    """Dip and recovery of the written tuning after a rated load-torque step (``benchmarks.disturbance``)."""
    from .disturbance import load_step_response

    params = report.get("after_params")
    if not params:
        return {}
    return load_step_response(ROOT / "plants" / f"{stem}.toml", params)


def tuning_run(stem: str, strategy: str, options: dict) -> dict:
    """One full session (emulator free-running in this process, virtual bus); the report or the failure."""
    import tempfile
    import uuid

    import can
    import canopen

    from drive_emulator.emulator import DriveEmulator
    from tuner_host.client import DriveClient
    from tuner_host.session import TuneOptions, TuningError, TuningSession

    channel = f"bench-tune-{uuid.uuid4().hex}"
    drive_bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    with tempfile.TemporaryDirectory() as scratch:
        drive = DriveEmulator.from_plant_file(ROOT / "plants" / f"{stem}.toml", 1, Path(scratch) / "p.json")
        network = canopen.Network()
        start = time.monotonic()
        try:
            drive.start(drive_bus, pacing="free")
            network.connect(interface="virtual", channel=channel, receive_own_messages=True)
            client = DriveClient(network, 1)
            # the velocity loop unless `options` name the loops (the position rows do)
            tune_options = TuneOptions(**{"loops": ("velocity",), "strategy": strategy, **options})
            session = TuningSession(network, client, tune_options, report_dir=Path(scratch) / "r")
            try:
                report = session.run()
            except TuningError as error:
                if session.report is None:  # failed before anything was measured
                    raise
                report = {**session.report, "error": str(error)}
            finally:
                client.close()
            report.setdefault("timing", {"wall_s": time.monotonic() - start, "drive_time_s": float("nan")})
            report["drive_state_after"] = drive.firmware.status().state
        finally:
            network.disconnect()
            drive.stop()
            drive_bus.shutdown()
    return report


def position_suite(log=print) -> list[dict]:
    """Issue 14's position rows: one cascade session (``--loops velocity,position``, the robust default)
    per suite plant, then the drive's own move with the tuning and with the rule of thumb
    (``benchmarks.position_move``)."""
    from .position_move import position_row

    rows = []
    for i, (stem, options) in enumerate(SUITE, start=1):
        report = tuning_run(stem, "robust", {**options, "loops": ("velocity", "position")})
        row = position_row(stem, report, ROOT / "plants" / f"{stem}.toml")
        rows.append(row)
        ratio = row.get("rms_ratio")
        log(
            f"[{i}/{len(SUITE)}] position {stem}: {row['outcome']}"
            + (f", RMS ratio {ratio:.0f}" if ratio else "")
        )
    return rows


def _median(values: list) -> float:
    values = [v for v in values if v is not None and math.isfinite(v)]
    return statistics.median(values) if values else float("nan")


def tuning_matrix(runs: int, strategies: tuple[str, ...], log=print) -> list[dict]:
    """Every strategy on every plant of the suite, `runs` sessions each: one row per case (medians)."""
    from .reference import reference_bandwidth_hz

    rows = []
    cases = [(stem, strategy, options) for stem, options in SUITE for strategy in strategies]
    cases.append((*STANDSTILL[:1], "paper", STANDSTILL[1]))
    for i, (stem, strategy, options) in enumerate(cases, start=1):
        reports = [tuning_run(stem, strategy, options) for _ in range(runs)]
        verified = [r.get("verified") or {} for r in reports]
        steps = [v.get("step") or {} for v in verified]
        last = reports[-1]
        result = last.get("result") or {}
        robustness = (last.get("strategy") or {}).get("robustness") or {}
        reference = reference_bandwidth_hz(stem)
        verified_bw = _median([v.get("bandwidth_hz") for v in verified])
        exact = exact_judgement(stem, result) if result else {}
        load_step = disturbance(stem, last)
        row = {
            "plant": stem + (" (standstill)" if (stem, options) == STANDSTILL else ""),
            "strategy": strategy,
            "velocity_offset": options.get("velocity_offset", 0.0),
            "runs": runs,
            "filters": [f["type"] for f in result.get("filters", [])],
            "Kp": result.get("Kp"),
            "Tn": result.get("Tn"),
            "predicted_bandwidth_hz": _median(
                [(r.get("predicted") or {}).get("bandwidth_hz") for r in reports]
            ),
            "robust_worst_peaking_db": robustness.get("worst_peaking_db"),
            "verified_bandwidth_hz": verified_bw,
            "reference_bandwidth_hz": reference,
            "ratio_to_reference": verified_bw / reference,
            "search_s": _median(
                [((r.get("strategy") or {}).get("robust") or {}).get("search_s") for r in reports]
            ),
            "exact": exact,
            "load_step": load_step,
            "verified_peaking_db": _median([v.get("peaking_db") for v in verified]),
            "gain_margin_db": _median([v.get("gain_margin_db") for v in verified]),
            "phase_margin_deg": _median([v.get("phase_margin_deg") for v in verified]),
            "overshoot_pct": _median([s.get("overshoot_pct") for s in steps]),
            "settling_time_s": _median([s.get("settling_time_s") for s in steps]),
            "coherence_median": _median([(r.get("coherence") or {}).get("median") for r in reports]),
            "drive_time_s": _median([r["timing"]["drive_time_s"] for r in reports]),
            "wall_s": _median([r["timing"]["wall_s"] for r in reports]),
            "outcomes": [r.get("outcome", "failed") for r in reports],
            "errors": [r["error"] for r in reports if "error" in r],
            "drive_states_after": [r["drive_state_after"] for r in reports],
        }
        rows.append(row)
        log(
            f"[{i}/{len(cases)}] {row['plant']} / {strategy}: {', '.join(row['outcomes'])}, "
            f"verified {row['verified_bandwidth_hz']:.1f} Hz / {row['verified_peaking_db']:.2f} dB"
        )
    return rows


def _number(value: float | None, spec: str) -> str:
    return "-" if value is None or not math.isfinite(value) else format(value, spec)


def matrix_table(rows: list[dict]) -> list[str]:
    """The suite as a plain-text table (also pasted into the README)."""
    head = (
        "plant",
        "strategy",
        "filters",
        "pred Hz",
        "robust dB",
        "bw Hz",
        "ref Hz",
        "ratio",
        "exact dB",
        "var dB",
        "dip rad/s",
        "recover ms",
        "peak dB",
        "GM dB",
        "PM deg",
        "overshoot %",
        "settle ms",
        "search s",
        "drive s",
        "wall s",
        "outcome",
    )
    lines = []
    body = []
    for r in rows:
        outcomes = sorted(set(r["outcomes"]))
        body.append(
            (
                r["plant"],
                r["strategy"],
                "+".join(r["filters"]) or "-",
                f"{r['predicted_bandwidth_hz']:.1f}",
                "-" if r["robust_worst_peaking_db"] is None else f"{r['robust_worst_peaking_db']:.2f}",
                f"{r['verified_bandwidth_hz']:.1f}",
                f"{r['reference_bandwidth_hz']:.1f}",
                f"{r['ratio_to_reference']:.2f}",
                _number(r["exact"].get("nominal_peaking_db"), ".2f"),
                _number(r["exact"].get("worst_variant_peaking_db"), ".2f")
                + ("" if r["exact"].get("keeps_rule", True) else "!"),
                _number(r["load_step"].get("dip_rad_s"), ".1f"),
                "never"
                if r["load_step"] and r["load_step"].get("recovery_s") is None
                else _number(1e3 * r["load_step"]["recovery_s"] if r["load_step"] else None, ".0f"),
                f"{r['verified_peaking_db']:.2f}",
                f"{r['gain_margin_db']:.1f}",
                f"{r['phase_margin_deg']:.0f}",
                f"{r['overshoot_pct']:.1f}",
                f"{r['settling_time_s'] * 1e3:.0f}",
                "-" if math.isnan(r["search_s"]) else f"{r['search_s']:.2f}",
                f"{r['drive_time_s']:.1f}",
                f"{r['wall_s']:.1f}",
                "/".join(outcomes) + (f" ({len(r['outcomes'])} runs)" if len(r["outcomes"]) > 1 else ""),
            )
        )
    widths = [max(len(str(x)) for x in col) for col in zip(head, *body, strict=True)]
    fmt = lambda cells: "| " + " | ".join(f"{c:<{w}}" for c, w in zip(cells, widths, strict=True)) + " |"  # noqa: E731
    lines.append(fmt(head))
    lines.append("|" + "|".join("-" * (w + 2) for w in widths) + "|")
    lines += [fmt(cells) for cells in body]
    return lines


def stream_decoding(frames_n: int = 1_000_000, cantools_n: int = 50_000, repeats: int = 5) -> dict:
    """Vectorised stream decoding (numpy over the raw frames) against cantools' per-frame decode."""
    import cantools

    from drive_emulator.contract.stream import STREAM_SCALE_VELOCITY, decode_frames, pack_velocity_frames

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


def log_parsing_and_prbs(lines_n: int = 200_000, repeats: int = 5) -> dict:
    """The candump -L parse rate of the replay (``tuner_host.logfile``, random frames of 0 to 8 bytes,
    30 % with 29-bit ids) and the time to generate the longest PRBS (16 bits, divider 2), cache cleared;
    medians of `repeats` (the first parse pays for fresh memory from the OS)."""
    from drive_emulator.contract import excitation
    from tuner_host.logfile import parse_candump_lines

    rng = np.random.default_rng(2)
    lines = []
    for k in range(lines_n):
        can_id = int(rng.integers(1 << 29)) if rng.random() < 0.3 else int(rng.integers(0x800))
        ident = f"{can_id:08X}" if can_id > 0x7FF else f"{can_id:03X}"
        data = rng.integers(0, 256, int(rng.integers(9)), dtype=np.uint8).tobytes().hex().upper()
        lines.append(f"({1700000000 + k * 1e-3:.6f}) vcan0 {ident}#{data}\n")
    parse_s = []
    for _ in range(repeats):
        start = time.perf_counter()
        log = parse_candump_lines(lines)
        parse_s.append(time.perf_counter() - start)
    if len(log) != lines_n or log.problems:
        raise RuntimeError(f"{lines_n} lines parsed to {len(log)} frames, {len(log.problems)} problems")
    spec = excitation.ExcitationSpec(kind="prbs", amplitude=1.0, prbs_bits=16, prbs_divider=2)
    prbs_s = []
    for _ in range(repeats):
        excitation._prbs_bits_cached.cache_clear()
        start = time.perf_counter()
        excitation.excitation_sequence(spec)
        prbs_s.append(time.perf_counter() - start)
    return {
        "candump_lines": lines_n,
        "candump_lines_per_s_median": lines_n / statistics.median(parse_s),
        "prbs16_generation_s_median": statistics.median(prbs_s),
    }


def main() -> int:
    from tuner_host.strategies import STRATEGIES

    from .evaluator_bench import designs_per_second
    from .perf import frf_and_fit_time, long_realtime_run
    from .replay_scaling import measure as replay_scaling

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=5, help="free-running runs per case")
    parser.add_argument("--drive-s", type=float, default=10.0, help="drive time per free-running run, s")
    parser.add_argument("--realtime-s", type=float, default=60.0, help="real-time pacing duration, s")
    parser.add_argument("--can-s", type=float, default=60.0, help="real-time run with the CAN stream, s")
    parser.add_argument(
        "--master-s", type=float, default=60.0, help="CSP master at 1 ms SYNC, processes over the hub, s"
    )
    parser.add_argument("--sessions", type=int, default=3, help="tuning sessions per plant and strategy")
    parser.add_argument("--long-s", type=float, default=600.0, help="real-time run for the peak memory, s")
    parser.add_argument("--strategies", default=",".join(STRATEGIES), help="comma-separated strategies")
    parser.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "results.json"))
    parser.add_argument(
        "--replay-gb", default="0.1,0.3,1", help="log sizes of the replay benchmark, GB ('' skips it)"
    )
    args = parser.parse_args()
    strategies = tuple(s for s in args.strategies.split(",") if s)

    loaded, bare = [], []
    print(f"free-running real-time factor, {args.runs} x 2 runs of {args.drive_s:g} s ...", flush=True)
    for _ in range(args.runs):  # interleaved, so that clock changes of the machine hit both alike
        loaded += real_time_factor(True, args.drive_s, 1)
        bare += real_time_factor(False, args.drive_s, 1)
    print(f"real-time pacing for {args.realtime_s:g} s ...", flush=True)
    paced = realtime_pacing(args.realtime_s)
    print(f"real time with the full CAN stream for {args.can_s:g} s ...", flush=True)
    stream = can_stream(args.can_s)
    from .master import bench_row as master_row
    from .master import run as master_run

    print(f"CSP master at 1 ms SYNC, emulator in its own process, for {args.master_s:g} s ...", flush=True)
    master = master_run(args.master_s, log=lambda line: print(line, flush=True))
    print("stream decoding ...", flush=True)
    decoding = stream_decoding()
    print("candump -L parsing and PRBS generation ...", flush=True)
    parsing = log_parsing_and_prbs()
    print("FRF and fit of a 60 s capture ...", flush=True)
    analysis = frf_and_fit_time()
    print("loop evaluator: designs per second ...", flush=True)
    evaluator = designs_per_second()
    # The long real-time run (a subprocess, about 0.5 core) runs alongside the tuning sessions.
    print(
        f"real-time run of {args.long_s:g} s for the peak memory, in a subprocess alongside ...", flush=True
    )
    long_run: dict = {}
    thread = threading.Thread(target=lambda: long_run.update(long_realtime_run(args.long_s)), daemon=True)
    thread.start()
    cases = len(SUITE) * len(strategies) + 1
    print(f"tuning suite: {cases} cases x {args.sessions} sessions ...", flush=True)
    matrix = tuning_matrix(args.sessions, strategies, log=lambda line: print(line, flush=True))
    print(f"position stage: {len(SUITE)} cascade sessions ...", flush=True)
    position = position_suite(log=lambda line: print(line, flush=True))
    thread.join()
    if not long_run:
        raise RuntimeError("the long real-time run gave no result")

    results = {
        "machine": {
            "python": platform.python_version(),
            "processor": platform.processor() or platform.machine(),
            "cpus": os.cpu_count(),
            "date": time.strftime("%Y-%m-%d"),
        },
        "tuning_suite": matrix,
        "position_suite": position,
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
        "csp_master": master,
        "stream_decoding": decoding,
        "log_parsing_and_prbs": parsing,
        "frf_and_fit_60s": analysis,
        "evaluator": evaluator,
        "long_realtime": long_run,
        "replay_scaling": replay_scaling(tuple(float(s) for s in args.replay_gb.split(",") if s))
        if args.replay_gb
        else None,
    }
    print()
    for line in matrix_table(matrix):
        print(line)
    from .position_move import position_table

    print()
    for line in position_table(position):
        print(line)
    fr = results["free_running"]
    rows = [
        (
            "free-running RTF, 4 filters + PRBS (median)",
            f"{fr['rtf_4_filters_prbs_median']:.0f}x",
            f"min {min(loaded):.0f}x, max {max(loaded):.0f}x over {args.runs} runs of {args.drive_s:g} s; "
            f"bare loop {fr['rtf_bare_median']:.0f}x",
        ),
        (
            "real-time: chunk overruns",
            f"{paced['overruns']}",
            f"of {paced['chunks']} chunks of {paced['chunk_ms']:g} ms; start lateness p50 "
            f"{paced['lateness_p50_ms']:.3f} ms, p99 {paced['lateness_p99_ms']:.3f} ms",
        ),
        (
            "CAN stream 4 kHz: frames received / expected",
            f"{stream['stream_frames_received']} / {stream['stream_frames_expected']}",
            f"lost by counter {stream['lost_by_counter']}; {stream['bus_load_1mbit_worst_case'] * 100:.1f} % "
            "of 1 Mbit/s (worst-case stuffing)",
        ),
        master_row(master),
        (
            "emulator CPU share in real time (stream on)",
            f"{stream['emulator_cpu_share'] * 100:.0f} %",
            f"{args.can_s:g} s run; {long_run['emulator_cpu_share'] * 100:.0f} % over the "
            f"{long_run['duration_s']:.0f} s run",
        ),
        (
            "stream decode: numpy / cantools (median)",
            "{:.1f} M / {:.0f} k frames/s".format(
                decoding["numpy_frames_per_s_median"] / 1e6, decoding["cantools_frames_per_s_median"] / 1e3
            ),
            f"ratio {decoding['ratio']:.0f}x",
        ),
        (
            "candump -L parse / 16-bit PRBS generation (median)",
            f"{parsing['candump_lines_per_s_median'] / 1e3:.0f} k lines/s / "
            f"{parsing['prbs16_generation_s_median'] * 1e3:.1f} ms",
            f"{parsing['candump_lines']} random lines; PRBS with its cache cleared",
        ),
        (
            "FRF / fit + PI design, 60 s capture (median)",
            f"{analysis['frf_s_median'] * 1e3:.0f} / {analysis['fit_s_median'] * 1e3:.0f} ms",
            f"{analysis['samples']} samples, {analysis['bins']} bins (paper strategy's analysis)",
        ),
        (
            "loop evaluator: designs per second (5 plants, median)",
            f"{evaluator['n1000']['designs_per_s']} / {evaluator['n2000']['designs_per_s']}",
            f"1000 / 2000 bins, per CPU second of one core; {evaluator['designs']} PI + lag2 + notch designs",
        ),
        (
            "robust default: search time per session (median over the suite)",
            f"{_median([r['search_s'] for r in matrix if r['strategy'] == 'robust']):.2f} s",
            "CPU time of the search in the session (report strategy.robust.search_s)",
        ),
        (
            f"peak memory, {long_run['duration_s'] / 60:.0f}-minute real-time run",
            f"{long_run['peak_rss_mib']:.0f} MiB",
            f"RSS {long_run['rss_start_mib']:.0f} -> {long_run['rss_end_mib']:.0f} MiB "
            f"(growth {long_run['rss_growth_mib']:+.1f}); {long_run['stream_frames_received']} / "
            f"{long_run['stream_frames_expected']} frames",
        ),
    ]
    width = max(len(r[0]) for r in rows)
    print(f"\n{'figure':<{width}}  {'value':>20}  note")
    for name, value, note in rows:
        print(f"{name:<{width}}  {value:>20}  {note}")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(results, indent=2, default=float) + "\n")
    (out.parent / "suite.md").write_text("\n".join(matrix_table(matrix)) + "\n")
    (out.parent / "position.md").write_text("\n".join(position_table(position)) + "\n")
    print(f"\nwrote {out} and {out.parent / 'suite.md'}")
    return 0 if np.isfinite(fr["rtf_4_filters_prbs_median"]) else 1


if __name__ == "__main__":
    raise SystemExit(main())
