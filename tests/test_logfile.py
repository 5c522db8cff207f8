"""Tests of the capture reader (tuner_host.logfile): candump -L / default format, python-can formats."""

from __future__ import annotations

import gzip
import random
import time
from dataclasses import dataclass

import can
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tuner_host.logfile import LogFormatError, parse_candump_lines, read_log

T0 = 1700000000.0


@dataclass(frozen=True)
class F:
    """An expected frame."""

    ts: float
    can_id: int
    ext: bool = False
    data: bytes = b""
    rtr: bool = False
    err: bool = False
    fd: bool = False
    fd_flags: int = 0
    dlc: int | None = None  # None: len(data)
    len8: int = 0
    channel: str = "vcan0"

    @property
    def length(self) -> int:
        return len(self.data) if self.dlc is None else self.dlc


def random_frames(n: int, seed: int = 1, channel: str = "vcan0") -> list[F]:
    rng = random.Random(seed)
    frames, t = [], T0
    for _ in range(n):
        t += rng.random() * 2e-3
        ext = rng.random() < 0.3
        can_id = rng.randrange(1 << 29) if ext else rng.randrange(0x800)
        frames.append(F(t, can_id, ext, rng.randbytes(rng.randrange(9)), channel=channel))
    return frames


def ident(f: F) -> str:
    """The id as candump prints it (error frames with CAN_ERR_FLAG)."""
    if f.err:
        return f"{f.can_id | 0x20000000:08X}"
    return f"{f.can_id:08X}" if f.ext else f"{f.can_id:03X}"


def l_line(f: F, decimals: int = 6) -> str:
    """A candump -L line (as can-utils lib.c writes it)."""
    if f.rtr:
        body = "R" + (str(f.length) if f.length else "") + (f"_{f.len8:X}" if f.len8 else "")
    elif f.fd:
        body = f"#{f.fd_flags:X}{f.data.hex().upper()}"
    else:
        body = f.data.hex().upper() + (f"_{f.len8:X}" if f.len8 else "")
    return f"({f.ts:.{decimals}f}) {f.channel} {ident(f)}#{body}"


def default_line(f: F, stamp: str = "") -> str:
    """A line of candump's default console output, `stamp` being the "(...)" of -t a/d/z/A."""
    length = f"[{f.length:02d}]" if f.fd else (f"{{{f.len8:X}}}" if f.len8 else f"[{f.length}]")
    tail = "remote request" if f.rtr else " ".join(f"{b:02X}" for b in f.data)
    prefix = f" {stamp} " if stamp else " "
    return f"{prefix} {f.channel}  {ident(f)}   {length}  {tail}"


def assert_frames(log, expected: list[F], ts_tol: float | None = 1e-6) -> None:
    assert len(log) == len(expected)
    assert log.arbitration_id.tolist() == [f.can_id for f in expected]
    assert log.is_extended.tolist() == [f.ext or f.err for f in expected]
    assert log.is_remote.tolist() == [f.rtr for f in expected]
    assert log.is_error.tolist() == [f.err for f in expected]
    assert log.is_fd.tolist() == [f.fd for f in expected]
    assert log.fd_flags.tolist() == [f.fd_flags for f in expected]
    assert log.dlc.tolist() == [f.length for f in expected]
    assert log.len8_dlc.tolist() == [f.len8 for f in expected]
    assert log.channel.tolist() == [f.channel for f in expected]
    for k, f in enumerate(expected):
        row = log.data[k]
        assert row[: len(f.data)].tobytes() == f.data, k
        assert not row[len(f.data) :].any(), k
    if ts_tol is not None:
        np.testing.assert_allclose(log.timestamp, [f.ts for f in expected], rtol=0, atol=ts_tol)


# ---------------------------------------------------------------------------------------------------
# candump -L
# ---------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("decimals", [6, 9])
def test_clean_l_log(tmp_path, decimals):
    frames = random_frames(3000, seed=decimals)
    path = tmp_path / "session.log"
    path.write_text("".join(l_line(f, decimals) + "\n" for f in frames))
    log = read_log(path)
    assert log.format == "candump-L"
    assert log.problems == [] and log.dropcounts == [] and log.backwards_timestamps == 0
    assert log.timestamp_kind == "absolute" and not log.unterminated_last_line
    assert log.data.shape == (3000, 8) and log.data.dtype == np.uint8
    assert log.line.tolist() == list(range(1, 3001))
    assert_frames(log, frames, ts_tol=1e-6 if decimals == 6 else 5e-7)
    assert log.is_extended.any() and not log.is_extended.all()
    assert set(log.dlc.tolist()) == set(range(9))


def test_nine_decimals_keep_sub_microsecond_order(tmp_path):
    lines = [f"(1700000000.{k:09d}) vcan0 123#{k:04X}\n" for k in range(0, 9000, 300)]
    log = parse_candump_lines(lines)
    steps = np.diff(log.timestamp)
    assert len(log) == 30 and (steps > 0).all()
    np.testing.assert_allclose(steps, 300e-9, atol=3e-7)


def build_odd_log() -> tuple[bytes, list[F], dict[int, str], int, int, list[int]]:
    """A -L log with every oddity: (bytes, expected frames, {line: reason part}, drops, backwards, lines)."""
    rng = random.Random(7)
    out: list[bytes] = []
    frames: list[F] = []
    frame_lines: list[int] = []
    problems: dict[int, str] = {}
    t = T0

    def add(text: str | bytes, frame: F | None = None, problem: str | None = None, end: bytes = b"\n"):
        out.append((text.encode() if isinstance(text, str) else text) + end)
        if frame is not None:
            frames.append(frame)
            frame_lines.append(len(out))
        if problem is not None:
            problems[len(out)] = problem

    add("# candump -L vcan0 > session.log, commissioning of node 5")
    add("; vendor tool comment")
    add("")
    for k in range(400):
        t += 1e-3
        kind = k % 20
        if kind == 0:
            f = F(t, 0x7FF, data=bytes(range(1, 9)), len8=rng.choice(range(9, 16)))
        elif kind == 1:
            f = F(
                t, 0x123, fd=True, fd_flags=k % 4, data=rng.randbytes(rng.choice([0, 5, 8, 12, 24, 48, 64]))
            )
        elif kind == 2:
            f = F(t, 0x605, rtr=True, dlc=rng.randrange(9))
        elif kind == 3:
            f = F(t, 0x1ABCDE, ext=True, rtr=True, dlc=8, len8=0xC)
        elif kind == 4:
            f = F(t, 0x00000080, err=True, data=bytes([0, 0, 0x08, 0, 0, 0, 0, 0]))
        elif kind == 5:
            f = F(t, rng.randrange(1 << 29), ext=True, data=rng.randbytes(8))
        elif kind == 6:  # foreign traffic: other bus, other nodes
            f = F(t, 0x181 + rng.randrange(20), data=rng.randbytes(rng.randrange(9)), channel="can1")
        elif kind == 7:  # timestamp going backwards
            f = F(t - 0.5, 0x701, data=b"\x05")
        else:
            f = F(t, 0x280 + 5, data=rng.randbytes(rng.randrange(9)))
        line = l_line(f)
        if kind == 8:
            add(line + "   \t", f)  # trailing whitespace
        elif kind == 9:
            add(line + "\r", f)  # CRLF
        elif kind == 10 and k % 40 == 10:
            add(line.lower(), f)  # lowercase hex
        else:
            add(line, f)
        if k == 50:
            add("DROPCOUNT: dropped 5 CAN frame(s) on 'vcan0' socket (total drops 5)")
        if k == 60:
            add("DROPCOUNT: received 3 CAN frame(s) dropped")
        if k == 70:
            add(b"(1700000000.5\xff\xfe\x00\x81) vcan0 123#00", problem="undecodable")
        if k == 80:
            add("")
            add("# a comment between frames")
        if k == 90:
            add(f"({t:.6f}) vcan0 123#DEADBEE", problem="odd number")
            add(f"({t:.6f}) vcan0 800#00", problem="7FF")
            add(f"({t:.6f}) vcan0 123#XYZ", problem="bad data")
            add(f"({t:.6f}) vcan0 123#112233445566778899", problem="at most 8")
            add(f"({t:.6f}) vcan0 1234#00", problem="3 or 8 hex digits")
            add("(garbage) vcan0 123#00", problem="bad timestamp")
            add(f"({t:.6f}) vcan0 123##1" + "00" * 10, problem="valid FD length")
            add(f"({t:.6f}) vcan0 123#1122_9", problem="raw DLC")
            add("this is not a candump line", problem="not a candump frame")
            add("DROPCOUNT: something without a number", problem="without a count")
    add(f"({t + 1e-3:.6f}) vcan0 123#DEADBE", problem="truncated last line", end=b"")
    backwards = sum(1 for a, b in zip(frames, frames[1:], strict=False) if b.ts < a.ts)
    return b"".join(out), frames, problems, 8, backwards, frame_lines


def test_odd_l_log(tmp_path):
    content, frames, problems, drops, backwards, frame_lines = build_odd_log()
    path = tmp_path / "odd.log"
    path.write_bytes(content)
    log = read_log(path)
    assert log.format == "candump-L"
    assert_frames(log, frames)
    assert log.line.tolist() == frame_lines
    assert {p.line: p.reason for p in log.problems}.keys() == problems.keys()
    for p in log.problems:
        assert problems[p.line] in p.reason, p
        assert p.text
    assert [d.count for d in log.dropcounts] == [5, 3] and log.dropped == drops
    assert log.backwards_timestamps == backwards > 0
    assert log.unterminated_last_line
    assert log.data.shape[1] == 64  # FD frames present
    # the truncated-line problem carries the line's text
    last = max(log.problems, key=lambda p: p.line)
    assert last.text.endswith("123#DEADBE") and last.line == content.count(b"\n") + 1


def test_odd_log_as_lines_same_as_file(tmp_path):
    content, frames, problems, _, _, _ = build_odd_log()
    text = content.decode("utf-8", errors="replace")
    log = parse_candump_lines(text.splitlines(keepends=True))
    assert_frames(log, frames)
    assert [p.line for p in log.problems] == sorted(problems)
    # items without terminators cannot show a truncated write: the cut last line is a 3-byte frame
    log = parse_candump_lines(text.split("\n"))
    assert_frames(log.select(np.arange(len(frames))), frames)
    assert len(log) == len(frames) + 1 and log.data[-1, :4].tolist() == [0xDE, 0xAD, 0xBE, 0]
    assert [p.line for p in log.problems] == sorted(problems)[:-1]


def test_unterminated_single_line_and_splitlines_are_not_truncation():
    log = parse_candump_lines(["(1700000000.000001) vcan0 123#11"])
    assert len(log) == 1 and not log.problems and not log.unterminated_last_line
    lines = [l_line(f) for f in random_frames(5)]
    log = parse_candump_lines(lines)
    assert len(log) == 5 and not log.problems
    log = parse_candump_lines([x + "\n" for x in lines[:-1]] + [lines[-1]])
    assert len(log) == 4 and log.problems[0].line == 5 and "no line terminator" in log.problems[0].reason


def test_error_frame_and_error_explanation_lines():
    lines = [
        "  vcan0  20000004   [8]  00 04 00 00 00 00 00 00   ERRORFRAME",
        "\tcontroller-problem{rx-error-warning}",
        "\terror-counter-tx-rx{{0}{97}}",
        "  vcan0  123   [1]  01",
        "\tnot after an error frame",
    ]
    log = parse_candump_lines(lines)
    assert log.is_error.tolist() == [True, False]
    assert log.arbitration_id.tolist() == [4, 0x123]
    assert [p.line for p in log.problems] == [5]


def test_rtr_len8_and_fd_l_lines():
    log = parse_candump_lines(
        [
            "(1.000000) vcan0 123#R",
            "(1.000001) vcan0 123#R4",
            "(1.000002) vcan0 123#R8_9",
            "(1.000003) vcan0 123#R_A",
            "(1.000004) vcan0 123#1122334455667788_F",
            "(1.000005) vcan0 12345678##3" + "AB" * 64,
            "(1.000006) vcan0 123#11.22.33",
            "(1.000007) vcan0 123#R9",
            "(1.000008) vcan0 123#1122334455667788_8",
        ]
    )
    assert log.is_remote.tolist() == [True] * 4 + [False] * 3
    assert log.dlc.tolist() == [0, 4, 8, 8, 8, 64, 3]
    assert log.len8_dlc.tolist() == [0, 0, 9, 10, 15, 0, 0]
    assert log.is_fd.tolist() == [False] * 5 + [True, False]
    assert log.fd_flags.tolist() == [0] * 5 + [3, 0]
    assert (log.data[5] == 0xAB).all() and log.data[6, :3].tolist() == [0x11, 0x22, 0x33]
    assert [p.line for p in log.problems] == [8, 9]
    assert log.timestamp_kind == "relative"


# ---------------------------------------------------------------------------------------------------
# candump default format
# ---------------------------------------------------------------------------------------------------


def _stamp(kind: str, f: F, prev: float) -> str:
    if kind == "a":
        return f"({f.ts:017.6f})"
    if kind == "z":
        return f"({f.ts - T0:010.6f})"
    if kind == "d":
        return f"({f.ts - prev:010.6f})"
    if kind == "A":
        whole = int(f.ts)
        return (
            f"({time.strftime('%Y-%m-%d %H:%M:%S', time.localtime(whole))}.{round((f.ts - whole) * 1e6):06d})"
        )
    return ""


@pytest.mark.parametrize("kind", ["", "a", "d", "z", "A"])
def test_default_format_variants(tmp_path, kind):
    frames = random_frames(2000, seed=3)
    odd = [
        F(T0 + 10, 0x123, fd=True, data=bytes(range(12))),
        F(T0 + 11, 0x605, rtr=True, dlc=4),
        F(T0 + 12, 0x7FF, data=bytes(range(8)), len8=9),
        F(T0 + 13, 0x80, err=True, data=bytes(8)),
    ]
    frames = frames + odd
    prev, lines = frames[0].ts, []
    for f in frames:
        lines.append(default_line(f, _stamp(kind, f, prev)) + "\n")
        prev = f.ts
    path = tmp_path / "console.txt"
    path.write_text("".join(lines))
    log = read_log(path)
    assert log.format == "candump-default"
    assert log.problems == []
    assert_frames(log, frames, ts_tol=None)
    if kind in ("a", "A"):
        np.testing.assert_allclose(log.timestamp, [f.ts for f in frames], rtol=0, atol=1.5e-6)
        assert log.timestamp_kind == "absolute"
    elif kind == "z":
        np.testing.assert_allclose(log.timestamp, [f.ts - T0 for f in frames], rtol=0, atol=1.5e-6)
        assert log.timestamp_kind == "relative"
    elif kind == "d":
        np.testing.assert_allclose(np.cumsum(log.timestamp), [f.ts - frames[0].ts for f in frames], atol=1e-4)
    else:
        assert np.isnan(log.timestamp).all() and log.timestamp_kind == "none"
        assert log.backwards_timestamps == 0


def test_default_format_extras():
    lines = [
        "  vcan0  RX - -  123  [08]  01 02 03 04 05 06 07 08",
        "  vcan0  TX B E  123  [16]  " + " ".join(["AA"] * 16),
        "  vcan0  123   [4]  31 32 33 34   '1234'",
        "\x1b[1;31m  vcan0  \x1b[0m124   [1]  01",
        "  vcan0  123   [4]  31 32 33",
        "  vcan0  123   [9]  00",
        "  vcan0  123  [10]  " + " ".join(["00"] * 10),
        "  vcan0  123   [2]  01 02 junk",
    ]
    log = parse_candump_lines(lines)
    assert log.arbitration_id.tolist() == [0x123, 0x123, 0x123, 0x124]
    assert log.is_fd.tolist() == [True, True, False, False]
    assert log.fd_flags.tolist() == [0, 3, 0, 0]
    assert log.dlc.tolist() == [8, 16, 4, 1]
    assert [p.line for p in log.problems] == [5, 6, 7, 8]
    assert "length [4] but 3" in log.problems[0].reason


# ---------------------------------------------------------------------------------------------------
# python-can formats and python-can's own candump reader
# ---------------------------------------------------------------------------------------------------


def _messages(frames: list[F]) -> list[can.Message]:
    return [
        can.Message(timestamp=f.ts, arbitration_id=f.can_id, is_extended_id=f.ext, data=f.data, channel=0)
        for f in frames
    ]


@pytest.mark.parametrize("suffix", [".asc", ".blf", ".csv", ".trc"])
def test_python_can_formats_round_trip(tmp_path, suffix):
    frames = random_frames(500, seed=11)
    path = tmp_path / f"session{suffix}"
    with can.Logger(str(path)) as logger:
        for msg in _messages(frames):
            logger.on_message_received(msg)
    log = read_log(path)
    assert log.format == suffix[1:]
    assert log.problems == []
    assert log.arbitration_id.tolist() == [f.can_id for f in frames]
    assert log.is_extended.tolist() == [f.ext for f in frames]
    assert log.dlc.tolist() == [len(f.data) for f in frames]
    for k, f in enumerate(frames):
        assert log.data[k, : len(f.data)].tobytes() == f.data
    assert log.line.tolist() == list(range(1, 501))
    steps = np.diff(log.timestamp)
    np.testing.assert_allclose(steps, np.diff([f.ts for f in frames]), atol=2e-5)
    np.testing.assert_allclose(log.timestamp, [f.ts for f in frames], rtol=0, atol=1e-3)  # asc: ms start
    assert log.timestamp_kind == "absolute"


def test_gzipped_asc(tmp_path):
    frames = random_frames(50, seed=12)
    plain = tmp_path / "s.asc"
    with can.Logger(str(plain)) as logger:
        for msg in _messages(frames):
            logger.on_message_received(msg)
    packed = tmp_path / "s.asc.gz"
    packed.write_bytes(gzip.compress(plain.read_bytes()))
    a, b = read_log(plain), read_log(packed)
    assert b.format == "asc" and len(b) == 50
    assert (a.arbitration_id == b.arbitration_id).all() and (a.data == b.data).all()
    assert (a.timestamp == b.timestamp).all()


def test_python_can_reader_agrees_with_read_log(tmp_path):
    frames = random_frames(2000, seed=5)
    frames += [
        F(T0 + 5, 0x605, rtr=True, dlc=3),
        F(T0 + 6, 0x123, fd=True, fd_flags=1, data=bytes(range(32))),
        F(T0 + 7, 0x1FFFFFFF, ext=True, data=b"\x01"),
    ]
    path = tmp_path / "clean.log"
    path.write_text("".join(l_line(f) + "\n" for f in frames))
    log = read_log(path)
    theirs = list(can.CanutilsLogReader(str(path)))
    ours = list(log.messages())
    assert len(theirs) == len(ours) == len(frames)
    for a, b in zip(ours, theirs, strict=True):
        assert a.timestamp == pytest.approx(b.timestamp, abs=1e-6)
        assert (a.arbitration_id, a.is_extended_id, a.is_remote_frame, a.is_fd, a.dlc) == (
            b.arbitration_id,
            b.is_extended_id,
            b.is_remote_frame,
            b.is_fd,
            b.dlc,
        )
        assert bytes(a.data) == bytes(b.data) and a.bitrate_switch == b.bitrate_switch
        assert a.channel == b.channel


def test_messages_round_trip_through_python_can_writer(tmp_path):
    content, frames, _, _, _, _ = build_odd_log()
    src = tmp_path / "odd.log"
    src.write_bytes(content)
    log = read_log(src)
    ok = ~log.is_error & (log.len8_dlc == 0) & (np.diff(log.timestamp, prepend=0) >= 0)
    picked = log.select(ok)
    out = tmp_path / "copy.log"
    with can.Logger(str(out)) as logger:
        for msg in picked.messages():
            logger.on_message_received(msg)
    again = read_log(out)
    assert len(again) == len(picked) > 300
    for name in ("arbitration_id", "is_extended", "is_remote", "is_fd", "fd_flags", "channel"):
        assert getattr(again, name).tolist() == getattr(picked, name).tolist(), name
    # python-can's writer drops the length of remote frames ("123#R")
    data_frames = ~picked.is_remote
    assert (again.dlc[data_frames] == picked.dlc[data_frames]).all() and (again.dlc[~data_frames] == 0).all()
    assert (again.data == picked.data).all()


def test_select_by_channel():
    content, frames, _, _, _, _ = build_odd_log()
    log = parse_candump_lines(content.decode(errors="replace").splitlines(keepends=True))
    foreign = log.select(log.channel == "can1")
    assert len(foreign) == sum(f.channel == "can1" for f in frames) > 0
    assert ((foreign.arbitration_id >= 0x181) & (foreign.arbitration_id < 0x181 + 20)).all()
    assert foreign.problems == log.problems
    assert len(log.select(np.array([0, 2]))) == 2
    with pytest.raises(ValueError):
        log.select(np.ones(3, dtype=bool))


# ---------------------------------------------------------------------------------------------------
# files that are not what they claim
# ---------------------------------------------------------------------------------------------------


def test_binary_file_as_log_gives_problems(tmp_path):
    rng = random.Random(3)
    path = tmp_path / "binary.log"
    path.write_bytes(b"\x7fELF" + rng.randbytes(64 * 1024))
    log = read_log(path)
    assert len(log.problems) > 50
    assert len(log) < 5
    assert all(p.line >= 1 and len(p.text) <= 203 for p in log.problems)


def test_unknown_suffix_raises_naming_the_file(tmp_path):
    path = tmp_path / "session.pcapng"
    path.write_bytes(b"\n")
    with pytest.raises(LogFormatError, match="session.pcapng"):
        read_log(path)
    with pytest.raises(LogFormatError, match="unknown format"):
        read_log(path, fmt="pcap")


def test_blf_fed_as_log_and_corrupt_blf(tmp_path):
    blf = tmp_path / "s.blf"
    with can.Logger(str(blf)) as logger:
        for msg in _messages(random_frames(10)):
            logger.on_message_received(msg)
    renamed = tmp_path / "s.log"
    renamed.write_bytes(blf.read_bytes())
    with pytest.raises(LogFormatError, match=r"s\.log.*blf"):
        read_log(renamed)
    assert len(read_log(renamed, fmt="blf")) == 10
    broken = tmp_path / "broken.blf"
    broken.write_bytes(b"not a blf file at all" * 10)
    with pytest.raises(LogFormatError, match="broken.blf"):
        read_log(broken)


def test_gzipped_candump_and_empty_file(tmp_path):
    frames = random_frames(100)
    path = tmp_path / "session.log.gz"
    with gzip.open(path, "wt") as f:
        f.write("".join(l_line(f_) + "\n" for f_ in frames))
    assert_frames(read_log(path), frames)
    empty = tmp_path / "empty.log"
    empty.write_bytes(b"")
    log = read_log(empty)
    assert len(log) == 0 and log.format == "candump" and log.data.shape == (0, 8)
    assert list(log.messages()) == []


@settings(max_examples=200, deadline=None)
@given(
    st.lists(st.text(alphabet=st.sampled_from("()#.R_ 0123456789ABCDEFvcan\t\r;[]{}-\ufffd"), max_size=40))
)
def test_never_raises_on_garbage(lines):
    log = parse_candump_lines(lines)
    assert len(log) + len(log.problems) + len(log.dropcounts) <= len(lines)
    assert log.line.tolist() == sorted(set(log.line.tolist()))
    assert {p.line for p in log.problems}.isdisjoint(log.line.tolist())


@settings(max_examples=50, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_random_frames_round_trip(seed):
    frames = random_frames(50, seed=seed)
    log = parse_candump_lines([l_line(f) + "\n" for f in frames])
    assert_frames(log, frames)


@pytest.mark.parametrize("block_lines", [1, 7, 10])
def test_lines_parsed_block_by_block_as_in_one_block(monkeypatch, block_lines: int) -> None:
    """parse_candump_lines joins `_BLOCK_LINES` items to a block (65,536 in use): cut into blocks of 1,
    7 or 10, 50 lines with a broken one and an unterminated last one give the frames, problems and line
    numbers of one block, whether the items end with "\\n" (file iteration), none does
    (str.splitlines()) or some do. With 1 and 7 the cut last line is alone in its block."""
    import tuner_host.logfile as logfile

    frames = random_frames(49, seed=5)
    terminated = [l_line(f) + "\n" for f in frames]
    terminated.insert(20, f"({T0:.6f}) vcan0 123#XYZ\n")  # line 21
    terminated[-1] = terminated[-1].rstrip("\n")  # a write cut short: its frame is skipped
    bare = [x.rstrip("\n") for x in terminated]  # no terminators at all: nothing shows a cut write
    mixed = [x if k % 3 == 0 else x.rstrip("\n") for k, x in enumerate(terminated)]
    frame_lines = [*range(1, 21), *range(22, 51)]
    cut = [(21, "bad"), (50, "truncated")]
    cases = {"terminated": (terminated, 48, cut), "mixed": (mixed, 48, cut), "bare": (bare, 49, cut[:1])}
    one_block = {name: parse_candump_lines(lines) for name, (lines, _, _) in cases.items()}
    monkeypatch.setattr(logfile, "_BLOCK_LINES", block_lines)
    for name, (lines, n_frames, problems) in cases.items():
        log, whole = parse_candump_lines(lines), one_block[name]
        assert_frames(log, frames[:n_frames])
        assert log.line.tolist() == frame_lines[:n_frames], name
        assert [(p.line, p.reason.split(" ")[0]) for p in log.problems] == problems, name
        assert log.unterminated_last_line is (n_frames < 49), name
        assert [(p.line, p.reason, p.text) for p in log.problems] == [
            (p.line, p.reason, p.text) for p in whole.problems
        ], name
        for field in ("line", "timestamp", "arbitration_id", "data"):
            np.testing.assert_array_equal(getattr(log, field), getattr(whole, field), err_msg=name)


def _concatenated(chunks: list) -> dict[str, np.ndarray]:
    names = ("timestamp", "arbitration_id", "is_extended", "is_remote", "is_error", "is_fd", "dlc", "line")
    joined = {name: np.concatenate([getattr(c, name) for c in chunks]) for name in names}
    width = max(c.data.shape[1] for c in chunks)
    joined["data"] = np.concatenate([np.pad(c.data, ((0, 0), (0, width - c.data.shape[1]))) for c in chunks])
    return joined


def test_log_stream_gives_read_logs_frames_in_chunks(tmp_path, monkeypatch):
    """iter_log reads block by block (bounded memory): its chunks together are read_log's frames, and
    it reports the same broken lines and DROPCOUNTs."""
    import tuner_host.logfile as logfile
    from tuner_host.logfile import iter_log

    content, frames, problems, drops, _, _ = build_odd_log()
    path = tmp_path / "odd.log"
    path.write_bytes(content)
    whole = read_log(path)
    monkeypatch.setattr(logfile, "_BLOCK_CHARS", 512)
    stream = iter_log(path)
    chunks = list(stream)
    assert len(chunks) > 20 and stream.frames == len(whole) == len(frames)
    joined = _concatenated(chunks)
    for name, array in joined.items():
        expected = getattr(whole, name)[:, : array.shape[1]] if name == "data" else getattr(whole, name)
        np.testing.assert_array_equal(array, expected, err_msg=name)
    assert [(p.line, p.reason) for p in stream.problems] == [(p.line, p.reason) for p in whole.problems]
    assert stream.n_problems == len(problems) and stream.dropped == drops


def test_log_stream_of_a_python_can_format_in_chunks(tmp_path, monkeypatch):
    import tuner_host.logfile as logfile
    from tuner_host.logfile import iter_log

    frames = random_frames(500, seed=13)
    path = tmp_path / "session.asc"
    with can.Logger(str(path)) as logger:
        for msg in _messages(frames):
            logger.on_message_received(msg)
    monkeypatch.setattr(logfile, "STREAM_CHUNK_FRAMES", 64)
    chunks = list(iter_log(path))
    assert len(chunks) == 8
    whole = read_log(path)
    for name, array in _concatenated(chunks).items():
        np.testing.assert_array_equal(array, getattr(whole, name), err_msg=name)
