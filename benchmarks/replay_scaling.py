"""Replay of big session logs: time and peak memory for 0.1, 0.3 and 1 GB (issue 11, item 9).

The logs are made from a real session log (a montech-belt session over the virtual bus): blocks of
the session, its timestamps shifted, each followed by a long passive stream of node 1 outside any
session (as a stream left on by a dead host), until the size is reached. Each log is replayed by
``servo-tune replay`` in a fresh child process (``python -m benchmarks.replay_scaling --child LOG``),
which reports its wall time and its peak RSS (VmHWM of /proc/self/status); the logs are deleted
afterwards. Replay streams the log, so the time grows linearly with the size and the peak memory
stays that of one chunk and one session.

``python -m benchmarks.replay_scaling`` runs it alone (``--sizes-gb``, ``--runs``); ``make bench``
runs it too (``benchmarks.run``). Results go to ``benchmarks/results/replay_scaling.json``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
PLANT_FILE = ROOT / "plants" / "montech-belt.toml"
SIZES_GB = (0.1, 0.3, 1.0)
PASSIVE_S = 80.0  # seconds of passive 4 kHz stream after each session copy
STREAM_HZ = 4000.0
LINEAR_TOLERANCE = 1.5  # time per byte at the largest log / at the smallest, at most
MEMORY_TOLERANCE = 1.5  # peak RSS at the largest log / at the smallest, at most
GB = 1e9
MIB = 1024 * 1024


def base_session(folder: Path) -> Path:
    """A live tuning session on montech-belt over the virtual bus; its session.log."""
    import can
    import canopen

    from drive_emulator.emulator import DriveEmulator
    from tuner_host.client import DriveClient
    from tuner_host.session import TuneOptions, TuningSession

    channel = f"bench-replay-{uuid.uuid4().hex}"
    drive_bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    drive = DriveEmulator.from_plant_file(PLANT_FILE, 1, folder / "params.json")
    network = canopen.Network()
    try:
        drive.start(drive_bus, pacing="free")
        network.connect(interface="virtual", channel=channel, receive_own_messages=True)
        client = DriveClient(network, 1)
        try:
            options = TuneOptions(loops=("velocity",))  # the velocity loop's log, as the rows were measured
            report = TuningSession(network, client, options, report_dir=folder / "report").run()
        finally:
            client.close()
    finally:
        network.disconnect()
        drive.stop()
        drive_bus.shutdown()
    if report["outcome"] != "tuned":
        raise RuntimeError(f"the base session ended {report['outcome']!r}")
    return folder / "report" / "session.log"


def _passive_stream(channel: str, seconds: float) -> tuple[np.ndarray, list[str]]:
    """Node 1's stream frames (0x281) for `seconds`: their relative times and their text after the
    timestamp (counter continuing, a slow sine as e and v)."""
    from drive_emulator.contract.stream import pack_velocity_frames

    n = round(seconds * STREAM_HZ)
    tick = np.arange(n, dtype=np.int64)
    wave = 5.0 * np.sin(2 * np.pi * tick / STREAM_HZ)
    data = pack_velocity_frames(tick, 0.01 * wave, wave)
    hexes = np.char.upper(np.char.mod("%016x", data.view(">u8").reshape(n)))  # byte 0 first
    return tick / STREAM_HZ, [f" {channel} 281#{h} R\n" for h in hexes.tolist()]


def make_log(base: Path, size_bytes: float, path: Path) -> dict:
    """Write a log of about `size_bytes`: copies of `base` (timestamps shifted), each followed by
    `PASSIVE_S` of passive stream. Returns what it holds."""
    lines = base.read_text().splitlines(keepends=True)
    stamps = np.array([float(line[1 : line.index(")")]) for line in lines])
    rests = [line[line.index(")") :] for line in lines]
    channel = lines[0].split()[1]
    passive_t, passive = _passive_stream(channel, PASSIVE_S)
    span = stamps[-1] - stamps[0] + 1.0
    written = sessions = 0
    offset = 0.0
    with open(path, "w") as f:
        while written < size_bytes:
            text = "".join(f"({t:.6f}{r}" for t, r in zip(stamps + offset, rests, strict=True))
            f.write(text)
            written += len(text)
            sessions += 1
            start = stamps[-1] + offset + 0.5
            text = "".join(f"({t:.6f}){r}" for t, r in zip(passive_t + start, passive, strict=True))
            f.write(text)
            written += len(text)
            offset += span + PASSIVE_S + 1.0
    return {"bytes": path.stat().st_size, "sessions": sessions}


def replay_child(log: Path) -> dict:
    """`servo-tune replay LOG` in this process: status, wall time, sessions shown, peak RSS."""
    import io

    from tuner_host import cli

    cli.console.file = io.StringIO()  # the tables are not the point; only their count
    shown = [0]
    print_result = cli._print_result

    def counting(report: dict, as_json: bool) -> None:
        shown[0] += 1
        print_result(report, as_json)
        cli.console.file = io.StringIO()

    cli._print_result = counting
    start = time.perf_counter()
    code = cli.main(["replay", str(log)])
    wall = time.perf_counter() - start
    status = Path("/proc/self/status").read_text()
    hwm_kib = int(next(line.split()[1] for line in status.splitlines() if line.startswith("VmHWM:")))
    return {"code": code, "wall_s": wall, "sessions_replayed": shown[0], "peak_rss_mib": hwm_kib / 1024}


def replay_once(log: Path) -> dict:
    """Replay `log` in a fresh child process (its own peak RSS)."""
    result = subprocess.run(
        [sys.executable, "-m", "benchmarks.replay_scaling", "--child", str(log)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        check=False,
    )
    if result.returncode != 0:
        raise RuntimeError(f"replay child failed ({result.returncode}): {result.stderr[-2000:]}")
    return json.loads(result.stdout.strip().splitlines()[-1])


def measure(sizes_gb: tuple[float, ...] = SIZES_GB, runs: int = 3, log=print) -> dict:
    """Replay time and peak memory per log size (median of `runs`; logs of 1 GB and more once)."""
    rows = []
    with tempfile.TemporaryDirectory(prefix="replay-scaling-") as scratch:
        folder = Path(scratch)
        log("replay scaling: a live montech-belt session for the base log ...")
        base = base_session(folder)
        for size in sizes_gb:
            path = folder / f"replay-{size:g}GB.log"
            start = time.perf_counter()
            content = make_log(base, size * GB, path)
            made_s = time.perf_counter() - start
            n = 1 if size >= 1.0 else runs
            results = []
            try:
                for _ in range(n):
                    results.append(replay_once(path))
            finally:
                path.unlink()  # the disk
            if any(r["code"] != 0 or r["sessions_replayed"] != content["sessions"] for r in results):
                raise RuntimeError(f"the {size:g} GB log did not replay every session: {results}")
            row = {
                "size_gb": size,
                "bytes": content["bytes"],
                "sessions": content["sessions"],
                "runs": n,
                "wall_s_median": statistics.median(r["wall_s"] for r in results),
                "wall_s_all": [r["wall_s"] for r in results],
                "peak_rss_mib_median": statistics.median(r["peak_rss_mib"] for r in results),
                "peak_rss_mib_all": [r["peak_rss_mib"] for r in results],
                "generate_s": made_s,
            }
            row["s_per_gb"] = row["wall_s_median"] / (row["bytes"] / GB)
            rows.append(row)
            log(
                f"  {size:g} GB ({row['bytes'] / GB:.2f} GB, {row['sessions']} sessions): "
                f"{row['wall_s_median']:.1f} s ({row['s_per_gb']:.1f} s/GB), peak RSS "
                f"{row['peak_rss_mib_median']:.0f} MiB, {n} run(s)"
            )
    small, large = rows[0], rows[-1]
    verdict = {
        "time_ratio_per_byte": large["s_per_gb"] / small["s_per_gb"],
        "memory_ratio": large["peak_rss_mib_median"] / small["peak_rss_mib_median"],
    }
    verdict["linear_time"] = verdict["time_ratio_per_byte"] <= LINEAR_TOLERANCE
    verdict["bounded_memory"] = verdict["memory_ratio"] <= MEMORY_TOLERANCE
    return {"passive_stream_s_per_session": PASSIVE_S, "sizes": rows, **verdict}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes-gb", default=",".join(f"{s:g}" for s in SIZES_GB), help="log sizes, GB")
    parser.add_argument("--runs", type=int, default=3, help="replays per size below 1 GB (median)")
    parser.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "replay_scaling.json"))
    parser.add_argument("--child", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        print(json.dumps(replay_child(Path(args.child))))
        return 0
    results = measure(tuple(float(s) for s in args.sizes_gb.split(",")), args.runs)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(results, indent=2) + "\n")
    print(
        f"time per byte, largest / smallest: {results['time_ratio_per_byte']:.2f} (linear: at most "
        f"{LINEAR_TOLERANCE}); peak RSS ratio {results['memory_ratio']:.2f} "
        f"(bounded: at most {MEMORY_TOLERANCE})"
    )
    print(f"wrote {out}")
    return 0 if results["linear_time"] and results["bounded_memory"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
