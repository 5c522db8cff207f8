"""Reading captured CAN sessions (candump, python-can loggers) into arrays for offline analysis.

``read_log(path)`` picks the reader by suffix:

* ``.log``, ``.txt`` or no suffix (also ``.gz`` of those): candump output, parsed by our own tolerant
  parser (``parse_candump_lines``). Both ``candump -L`` / ``-l`` lines ``(1700000000.123456) vcan0
  123#DEADBEEF`` and the default console format ``  vcan0  123   [4]  DE AD BE EF`` (with or without
  ``-t a|d|z|A`` timestamps, ``-x`` extra info, ``-a`` ASCII column, ``-8`` ``{dlc}`` view, ``-c`` colours)
  are recognised line by line, so a file mixing them is read as well.
* ``.asc``, ``.blf``, ``.csv``, ``.trc``, ``.mf4``, ``.db`` (and ``.gz`` of the text ones): python-can's
  ``LogReader``. Those readers cannot resynchronise: the first exception ends the read and is reported
  as a problem (as ``LogFormatError`` if not a single frame was read).

The candump parser never raises for a single line: every broken line becomes a ``LogProblem`` (1-based
line number, the line's text cut to 200 characters, the reason) and is skipped. Blank lines and comment
lines (``#`` or ``;`` first) are skipped silently, ``DROPCOUNT`` lines of ``candump -d`` become
``DropCount`` entries, ``-e`` error-frame explanations (tab-indented lines after an error frame) are
skipped. A last line without line terminator in a file whose other lines have one is taken as a
truncated write: it is reported and skipped even if it happens to parse (a cut ``123#DEAD`` is valid
syntax but not the frame that was logged). Lines with bytes that are not UTF-8 are problems.

Frames are returned in file order as numpy arrays (``CanLog``); backwards timestamps are kept in place
and counted. Notes on the arrays:

* ``data`` is ``(n, 8)`` uint8 when the log has no CAN FD frame and ``(n, 64)`` otherwise, zero padded
  beyond ``dlc``; ``data[:, :8]`` is valid in both cases.
* ``dlc`` is the number of data bytes (0..8, FD 0..64); for remote frames it is the requested length
  (as python-can's ``Message.dlc``) and the data row is zero. ``len8_dlc`` holds the raw DLC 9..15 of
  classic frames with 8 data bytes logged by ``candump -8`` (``123#1122334455667788_9``, ``{9}``), else 0.
* Error frames (id with CAN_ERR_FLAG 0x20000000) have ``is_error`` set, ``arbitration_id`` = the error
  class bits (id & 0x1FFFFFFF), ``is_extended`` True and their 8 error data bytes.
* ``fd_flags`` is the CAN FD flags nibble (bit 0 BRS, bit 1 ESI), 0 for classic frames.
* ``timestamp`` is float64 seconds; float64 resolves about 0.24 us at epoch 1.7e9, so the last digits
  of 9-decimal candump timestamps are rounded. NaN where the line has no timestamp. ``-t A`` dates are
  local time (as candump prints them). ``-t d`` / ``-t z`` values are kept as printed (delta resp.
  since-first-frame seconds; ``timestamp_kind`` is then ``"relative"``), and ``backwards_timestamps``
  counts decreases in the stored values (meaningless for ``-t d`` deltas).
* ``line`` is the 1-based source line; for python-can formats the 1-based frame number.
* ``channel`` is an object array of str ("" where the format has none).
"""

from __future__ import annotations

import gc
import gzip
import os
import re
import sys
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from itertools import islice
from pathlib import Path

import can
import numpy as np

__all__ = [
    "CanLog",
    "DropCount",
    "LogFormatError",
    "LogProblem",
    "LogStream",
    "iter_log",
    "parse_candump_lines",
    "read_log",
]

CAN_ERR_FLAG = 0x20000000
CAN_EFF_MASK = 0x1FFFFFFF
CAN_SFF_MASK = 0x7FF
CANFD_BRS = 0x01
CANFD_ESI = 0x02

_TEXT_MAX = 200  # characters of a broken line kept in its LogProblem
_BLOCK_CHARS = 1 << 22  # text is parsed in blocks of about this many characters
_BLOCK_LINES = 1 << 16  # parse_candump_lines joins this many lines to a block

_CANDUMP_SUFFIXES = {".log", ".txt", ""}
_PYTHON_CAN_FORMATS = {"asc", "blf", "csv", "trc", "mf4", "db"}
_CANDUMP_FORMATS = {"candump", "candump-L", "candump-default"}
_MAGIC = [
    (b"LOGG", "blf"),
    (b"MDF     ", "mf4"),
    (b"SQLite format 3\x00", "db"),
    (b"\x1f\x8b", "gzip"),
]


class LogFormatError(ValueError):
    """The input cannot be read as a whole (unknown suffix or format, wrong file type, corrupt binary)."""


@dataclass(frozen=True)
class LogProblem:
    """A broken line (or, for python-can formats, the error that ended the read), reported and skipped."""

    line: int
    text: str
    reason: str


@dataclass(frozen=True)
class DropCount:
    """A ``candump -d`` DROPCOUNT line: `count` frames the kernel dropped (the first number on the line)."""

    line: int
    count: int


def _empty(dtype, width: int | None = None) -> np.ndarray:
    return np.zeros((0, width) if width else 0, dtype=dtype)


@dataclass
class CanLog:
    """Frames in file order, as arrays (vectorised consumers), plus what was wrong with the file.

    ``problems``, ``dropcounts``, ``backwards_timestamps``, ``timestamp_kind`` and
    ``unterminated_last_line`` describe the file; ``select`` keeps them unchanged.
    """

    path: str
    format: str
    timestamp: np.ndarray = field(default_factory=lambda: _empty(np.float64))
    arbitration_id: np.ndarray = field(default_factory=lambda: _empty(np.int64))
    is_extended: np.ndarray = field(default_factory=lambda: _empty(bool))
    is_remote: np.ndarray = field(default_factory=lambda: _empty(bool))
    is_error: np.ndarray = field(default_factory=lambda: _empty(bool))
    is_fd: np.ndarray = field(default_factory=lambda: _empty(bool))
    fd_flags: np.ndarray = field(default_factory=lambda: _empty(np.uint8))
    dlc: np.ndarray = field(default_factory=lambda: _empty(np.int64))
    len8_dlc: np.ndarray = field(default_factory=lambda: _empty(np.uint8))
    data: np.ndarray = field(default_factory=lambda: _empty(np.uint8, 8))
    line: np.ndarray = field(default_factory=lambda: _empty(np.int64))
    channel: np.ndarray = field(default_factory=lambda: _empty(object))
    problems: list[LogProblem] = field(default_factory=list)
    dropcounts: list[DropCount] = field(default_factory=list)
    backwards_timestamps: int = 0
    timestamp_kind: str = "none"  # "absolute" | "relative" | "none" | "mixed"
    unterminated_last_line: bool = False

    _ARRAYS = (
        "timestamp",
        "arbitration_id",
        "is_extended",
        "is_remote",
        "is_error",
        "is_fd",
        "fd_flags",
        "dlc",
        "len8_dlc",
        "data",
        "line",
        "channel",
    )

    def __len__(self) -> int:
        return int(self.arbitration_id.shape[0])

    @property
    def dropped(self) -> int:
        """Total of the DROPCOUNT counts."""
        return sum(d.count for d in self.dropcounts)

    def select(self, mask) -> CanLog:
        """The frames picked by a boolean mask or an index array, in that order; file diagnostics kept."""
        mask = np.asarray(mask)
        if mask.dtype == bool and mask.shape != (len(self),):
            raise ValueError(f"mask of shape {mask.shape} for {len(self)} frames")
        arrays = {name: getattr(self, name)[mask] for name in self._ARRAYS}
        return CanLog(
            path=self.path,
            format=self.format,
            problems=list(self.problems),
            dropcounts=list(self.dropcounts),
            backwards_timestamps=self.backwards_timestamps,
            timestamp_kind=self.timestamp_kind,
            unterminated_last_line=self.unterminated_last_line,
            **arrays,
        )

    def messages(self) -> Iterator[can.Message]:
        """The frames as python-can messages (timestamp 0.0 where there is none, channel None if "")."""
        cols = (
            self.timestamp.tolist(),
            self.arbitration_id.tolist(),
            self.is_extended.tolist(),
            self.is_remote.tolist(),
            self.is_error.tolist(),
            self.is_fd.tolist(),
            self.fd_flags.tolist(),
            self.dlc.tolist(),
            self.channel.tolist(),
        )
        data = self.data
        for k, (ts, aid, ext, rtr, err, fd, flags, dlc, ch) in enumerate(zip(*cols, strict=True)):
            yield can.Message(
                timestamp=0.0 if ts != ts else ts,
                arbitration_id=aid,
                is_extended_id=ext,
                is_remote_frame=rtr,
                is_error_frame=err,
                is_fd=fd,
                bitrate_switch=bool(flags & CANFD_BRS),
                error_state_indicator=bool(flags & CANFD_ESI),
                dlc=dlc,
                data=None if rtr else data[k, :dlc].tobytes(),
                channel=ch or None,
                check=False,
            )


# ----------------------------------------------------------------------------------------------------
# candump parser
# ----------------------------------------------------------------------------------------------------

# One findall over a block gives one tuple per line: the common frame in groups 1-5 (timestamp, channel,
# id, data and announced length; for the default format length before data), any other line whole in
# group 6 (handled by the per-line parser). _FAST_L is for "candump -L" lines, _FAST_DEFAULT for the
# console format (no or decimal timestamp, [0..8]). Repeated groups such as (?:[0-9A-F]{2}){0,8} make
# sre several times slower, so lengths and id ranges are checked vectorised afterwards.
_FAST_L = re.compile(
    r"(?:\(([0-9]+\.[0-9]+)\) ([^ \t\n#()\ufffd]+) ([0-9A-Fa-f]{3}|[0-9A-Fa-f]{8})#([0-9A-Fa-f]*)()"
    r"(?: [RT])?[ \t\r]*|(.*))(?:\n|\Z)"
)
_FAST_DEFAULT = re.compile(
    r"(?: *(?:\(([0-9]+\.[0-9]+)\) +)?([^ \t\n#()\ufffd]+) +([0-9A-Fa-f]{3}|[0-9A-Fa-f]{8}) +\[([0-8])\] *"
    r"([0-9A-Fa-f]{2}(?: [0-9A-Fa-f]{2})*)?[ \t\r]*|(.*))(?:\n|\Z)"
)
_LOOKS_L = re.compile(r"[ \t]*\([^)\n]*\)[ \t]+\S+[ \t]+[^ \t\n]*#")
_L_LINE = re.compile(r"\(([^)]*)\)\s+(\S+)\s+([^\s#]+)#(\S*)(?:\s+([RrTt]))?")
_DEFAULT_LINE = re.compile(
    r"(?:\(([^)]*)\)\s*)?(\S+)\s+(?:([RT]X)\s+([-B])\s+([-E])\s+)?([0-9A-Fa-f]+)\s+"
    r"(?:\[(\d+)\]|\{([0-9A-Fa-f])\})(.*)"
)
_DEFAULT_DATA = re.compile(r"((?:[0-9A-Fa-f]{2}(?: +|$))*)(.*)")
_RTR = re.compile(r"[Rr]([0-8])?(?:_([0-9A-Fa-f]))?")
_CC_DATA = re.compile(r"([0-9A-Fa-f.]*?)(?:_([0-9A-Fa-f]))?")
_TS_DECIMAL = re.compile(r"([0-9]+)(?:\.([0-9]+))?")
_TS_DATE = re.compile(r"(\d{4}-\d{2}-\d{2} \d{2}:\d{2}:\d{2})(?:\.([0-9]+))?")
_CONTROL = re.compile(r"[\x00-\x08\x0b-\x1f\x7f]")
_ANSI = re.compile(r"\x1b\[[0-9;]*[A-Za-z]")
_FRAME_COUNT = re.compile(r"(\d+)\s+CAN\s+frame", re.IGNORECASE)
_NUMBER = re.compile(r"\d+")

_HEX_LUT = np.zeros(256, dtype=np.int64)
for _c in b"0123456789":
    _HEX_LUT[_c] = _c - 48
for _c in b"abcdef":
    _HEX_LUT[_c] = _c - 87
    _HEX_LUT[_c - 32] = _c - 87
_FD_LENGTHS = frozenset(range(9)) | {12, 16, 20, 24, 32, 48, 64}


class _Bad(Exception):
    """A reason why a line is not a frame."""


def _hex_fixed(strings: list[str], width: int) -> np.ndarray:
    """int64 values of hex strings that all have `width` digits (validated by the caller's regex)."""
    if not strings:
        return _empty(np.int64)
    digits = np.frombuffer("".join(strings).encode("ascii"), dtype=np.uint8).reshape(-1, width)
    return _HEX_LUT[digits] @ (16 ** np.arange(width - 1, -1, -1, dtype=np.int64))


def _decimal_seconds(strings: list[str]) -> tuple[np.ndarray, np.ndarray]:
    """float64 seconds of "digits.digits" strings and whether each is absolute (>= 10 integer digits).

    Vectorised per group of strings with the same layout; float() on 17-digit decimals takes the slow
    correctly-rounded path, so this is ~5x faster and within 1 ulp.
    """
    n = len(strings)
    out = np.empty(n, dtype=np.float64)
    absolute = np.empty(n, dtype=bool)
    if n == 0:
        return out, absolute
    lengths = np.fromiter(map(len, strings), dtype=np.int64, count=n)
    dots = np.fromiter(map(str.find, strings, ["."] * n), dtype=np.int64, count=n)
    absolute[:] = dots >= 10
    key = (lengths << 20) | dots
    for k in np.unique(key).tolist():
        rows = np.flatnonzero(key == k)
        length, dot = k >> 20, k & 0xFFFFF
        decimals = length - dot - 1
        if dot > 12 or decimals > 9:
            out[rows] = [float(strings[r]) for r in rows.tolist()]
            continue
        joined = "".join([strings[r] for r in rows.tolist()]).encode("ascii")
        digits = np.frombuffer(joined, dtype=np.uint8).reshape(-1, length).astype(np.int64) - 48
        whole = digits[:, :dot] @ (10 ** np.arange(dot - 1, -1, -1, dtype=np.int64))
        frac = digits[:, dot + 1 :] @ (10 ** np.arange(decimals - 1, -1, -1, dtype=np.int64))
        out[rows] = whole + frac / 10.0**decimals
    return out, absolute


class _CandumpParser:
    """Accumulates blocks of candump text; `finish` turns them into a CanLog."""

    def __init__(self, path: str) -> None:
        self.path = path
        self.next_line = 1
        self.fast: list[dict[str, object]] = []  # per block: arrays of the fast-path frames
        # per-line parser results, one tuple per frame:
        # (line, ts, ts_kind, channel, id, ext, rtr, err, fd, fd_flags, len8, dlc, data bytes)
        self.slow: list[tuple] = []
        self.problems: list[LogProblem] = []
        self.dropcounts: list[DropCount] = []
        self.n_default = 0  # frames in the default format
        self.n_none_fast = 0  # fast-path frames without timestamp (not yet taken)
        self.n_abs = self.n_rel = self.n_none = 0  # frames taken, by timestamp kind
        self.n_frames = 0  # frames taken
        self.last_default = False
        self.err_continuation = -10  # line of the last error frame or its -e explanation line
        self.date_cache: dict[str, float] = {}
        self.saw_newline = False
        self.unterminated = False

    # --- blocks --------------------------------------------------------------------------------------

    def feed(self, block: str, final: bool) -> None:
        """Parse complete lines (a block ends with a newline unless it is the final one)."""
        if not block:
            return
        default = self._sniff_default(block)
        rows = (_FAST_DEFAULT if default else _FAST_L).findall(block)
        rows.pop()  # findall's empty match at the end
        n = len(rows)
        first = self.next_line
        self.next_line += n
        truncated = -1
        if final and not block.endswith("\n") and (self.saw_newline or n > 1):
            truncated = n - 1
            self.unterminated = True
        self.saw_newline = True

        ts_s, ch_s, id_s, data_s, len_s, other = zip(*rows, strict=True)
        if default:  # the announced length comes before the data there
            data_s, len_s = len_s, data_s
        ok = np.fromiter(map(len, ch_s), dtype=np.int64, count=n) > 0  # else: fallback group matched
        id_len = np.fromiter(map(len, id_s), dtype=np.int64, count=n)
        data_len = np.fromiter(map(len, data_s), dtype=np.int64, count=n)
        if default:
            dlc = (data_len + 1) // 3  # "DE AD BE": 3 n - 1 characters
            ok &= (np.array(len_s, dtype="U1").view(np.uint32).astype(np.int64) - 48) == dlc
        else:
            dlc = data_len >> 1
            ok &= ((data_len & 1) == 0) & (data_len <= 16)
        if truncated >= 0:
            ok[truncated] = False
        ids = np.zeros(n, dtype=np.int64)
        for width, limit in ((3, CAN_SFF_MASK), (8, CAN_EFF_MASK)):
            rows_w = np.flatnonzero(ok & (id_len == width))
            if rows_w.size:
                ids[rows_w] = _hex_fixed([id_s[r] for r in rows_w.tolist()], width)
                ok[rows_w[ids[rows_w] > limit]] = False  # SFF out of range, error frames: per-line parser

        slow_rows = np.flatnonzero(~ok).tolist()
        if slow_rows:
            lines = None
            for r in slow_rows:
                text = other[r]
                if ch_s[r]:  # a fast-path match that failed the checks: get the line itself
                    if lines is None:
                        lines = block.split("\n")
                    text = lines[r]
                self._line(first + r, text, truncated=r == truncated)

        good = np.flatnonzero(ok)
        m = good.size
        if m == 0:
            return
        if m == n:

            def pick(col):
                return col
        else:
            good_list = good.tolist()

            def pick(col):
                return [col[r] for r in good_list]

        ts_good = pick(ts_s)
        ts = np.full(m, np.nan)
        absolute = np.zeros(m, dtype=bool)
        has_ts = np.fromiter(map(len, ts_good), dtype=np.int64, count=m) > 0 if default else None
        if has_ts is None or has_ts.all():
            ts, absolute = _decimal_seconds(ts_good)
        elif has_ts.any():
            idx = np.flatnonzero(has_ts)
            ts[idx], absolute[idx] = _decimal_seconds([ts_good[r] for r in idx.tolist()])
        if has_ts is not None:
            self.n_none_fast += int(m - has_ts.sum())
            self.n_default += m
        hexdata = "".join(pick(data_s))
        if default:
            hexdata = hexdata.replace(" ", "")
        dlc_good = dlc[good]
        data = np.zeros((m, 8), dtype=np.uint8)
        data[np.arange(8) < dlc_good[:, None]] = np.frombuffer(bytes.fromhex(hexdata), dtype=np.uint8)
        self.fast.append(
            {
                "line": good + first,
                "timestamp": ts,
                "absolute": absolute,
                "has_ts": has_ts,
                "channel": list(map(sys.intern, pick(ch_s))),
                "arbitration_id": ids[good],
                "is_extended": id_len[good] == 8,
                "dlc": dlc_good,
                "data": data,
            }
        )

    @staticmethod
    def _sniff_default(block: str) -> bool:
        """Whether the block's first frame-like lines are mostly in the default (console) format."""
        votes_l = votes_default = 0
        for line in block[:8192].split("\n")[:-1]:
            st = line.strip()
            if not st or st[0] in "#;" or st.startswith("DROPCOUNT"):
                continue
            if _LOOKS_L.match(line):
                votes_l += 1
            else:
                votes_default += 1
            if votes_l + votes_default >= 32:
                break
        return votes_default > votes_l

    # --- one line ------------------------------------------------------------------------------------

    def _problem(self, line: int, text: str, reason: str) -> None:
        text = text.rstrip("\r\n")
        if len(text) > _TEXT_MAX:
            text = text[:_TEXT_MAX] + "..."
        self.problems.append(LogProblem(line, text, reason))

    def _line(self, ln: int, raw: str, truncated: bool = False) -> None:
        s = raw.rstrip()
        if not s:
            return
        try:
            frame = self._parse(ln, s)
        except _Bad as exc:
            reason = str(exc)
            if truncated:
                reason = f"truncated last line (no line terminator): {reason}"
            self._problem(ln, raw, reason)
            return
        if frame is None:  # comment, DROPCOUNT, error explanation
            return
        if truncated:
            self._problem(ln, raw, "truncated last line (no line terminator): frame skipped")
            self.n_default -= self.last_default
            return
        self.slow.append(frame)
        if frame[7]:
            self.err_continuation = ln

    def _parse(self, ln: int, s: str) -> tuple | None:
        self.last_default = False
        if "\ufffd" in s:
            raise _Bad("undecodable bytes (not UTF-8 text)")
        if "\x1b" in s:
            s = _ANSI.sub("", s).rstrip()
        if s[0] == "\t" and ln == self.err_continuation + 1:
            self.err_continuation = ln  # candump -e explanation of the error frame above
            return None
        st = s.lstrip()
        if not st:
            return None
        if st[0] in "#;":
            return None
        if st.startswith("DROPCOUNT"):
            m = _FRAME_COUNT.search(st) or _NUMBER.search(st)
            if m is None:
                raise _Bad("DROPCOUNT line without a count")
            self.dropcounts.append(DropCount(ln, int(m.group(1) if m.re is _FRAME_COUNT else m.group(0))))
            return None
        if _CONTROL.search(st):
            raise _Bad("control characters in line (binary data?)")
        if st[0] == "(" and "#" in st:
            return self._parse_l(ln, st)
        frame = self._parse_default(ln, st)
        self.n_default += 1
        self.last_default = True
        return frame

    def _timestamp(self, text: str) -> tuple[float, str]:
        m = _TS_DECIMAL.fullmatch(text)
        if m:
            return float(text), "absolute" if len(m.group(1)) >= 10 else "relative"
        m = _TS_DATE.fullmatch(text)
        if m:
            base = self.date_cache.get(m.group(1))
            if base is None:
                try:
                    base = time.mktime(time.strptime(m.group(1), "%Y-%m-%d %H:%M:%S"))
                except ValueError:
                    raise _Bad(f"bad date in timestamp ({text})") from None
                self.date_cache[m.group(1)] = base
            frac = m.group(2)
            return base + (int(frac) / 10.0 ** len(frac) if frac else 0.0), "absolute"
        raise _Bad(f"bad timestamp ({text})")

    @staticmethod
    def _can_id(text: str) -> tuple[int, bool, bool]:
        """(arbitration id, extended, error frame) of a 3- or 8-digit candump id."""
        if len(text) not in (3, 8) or text.strip("0123456789abcdefABCDEF"):
            raise _Bad(f"CAN id must be 3 or 8 hex digits, got {text!r}")
        value = int(text, 16)
        if len(text) == 3:
            if value > CAN_SFF_MASK:
                raise _Bad(f"standard id {text} > 7FF")
            return value, False, False
        if value & CAN_ERR_FLAG:
            if value & ~(CAN_ERR_FLAG | CAN_EFF_MASK):
                raise _Bad(f"error frame id {text} has bits above CAN_ERR_FLAG")
            return value & CAN_EFF_MASK, True, True
        if value > CAN_EFF_MASK:
            raise _Bad(f"extended id {text} > 1FFFFFFF")
        return value, True, False

    @staticmethod
    def _hexdata(text: str, limit: int) -> bytes:
        if "." in text:
            text = text.replace(".", "")
        if len(text) & 1:
            raise _Bad(f"odd number of hex digits in data ({len(text)})")
        if len(text) > 2 * limit:
            raise _Bad(f"{len(text) // 2} data bytes, at most {limit}")
        try:
            return bytes.fromhex(text)
        except ValueError:
            raise _Bad("data is not hex") from None

    def _parse_l(self, ln: int, s: str) -> tuple:
        m = _L_LINE.fullmatch(s)
        if m is None:
            raise _Bad("not a candump -L frame: expected '(timestamp) channel id#data'")
        ts, kind = self._timestamp(m.group(1))
        channel = sys.intern(m.group(2))
        can_id, ext, err = self._can_id(m.group(3))
        rest = m.group(4)
        rtr = fd = False
        flags = len8 = 0
        if rest.startswith("#"):  # CAN FD: ##<flags nibble><data>
            if rest.startswith("##"):
                raise _Bad("CAN XL frames are not supported")
            if len(rest) < 2 or rest[1] not in "0123456789abcdefABCDEF":
                raise _Bad("CAN FD frame without flags nibble after '##'")
            fd, flags = True, int(rest[1], 16)
            data = self._hexdata(rest[2:], 64)
            dlc = len(data)
            if dlc not in _FD_LENGTHS:
                raise _Bad(f"CAN FD frame with {dlc} data bytes (not a valid FD length)")
        elif rest[:1] in ("R", "r"):
            r = _RTR.fullmatch(rest)
            if r is None:
                raise _Bad(f"bad remote frame {rest!r}: expected R, R<len 0..8> or R8_<dlc 9..F>")
            rtr, data = True, b""
            dlc = int(r.group(1)) if r.group(1) else 0
            if r.group(2):
                len8 = int(r.group(2), 16)
                if len8 < 9 or (r.group(1) and dlc != 8):
                    raise _Bad(f"raw DLC _{r.group(2)} needs length 8 and a DLC of 9..F")
                dlc = 8
        else:
            d = _CC_DATA.fullmatch(rest)
            if d is None:
                raise _Bad(f"bad data {rest!r}")
            data = self._hexdata(d.group(1), 8)
            dlc = len(data)
            if d.group(2):
                len8 = int(d.group(2), 16)
                if dlc != 8 or len8 < 9:
                    raise _Bad(f"raw DLC _{d.group(2)} needs 8 data bytes and a DLC of 9..F")
        if err and (rtr or fd):
            raise _Bad("error frame marked remote or FD")
        return (ln, ts, kind, channel, can_id, ext, rtr, err, fd, flags, len8, dlc, data)

    def _parse_default(self, ln: int, s: str) -> tuple:
        m = _DEFAULT_LINE.fullmatch(s)
        if m is None:
            raise _Bad("not a candump frame line")
        ts_text, channel, direction, brs, esi, id_text, length, raw_dlc, rest = m.groups()
        if ts_text is None:
            ts, kind = float("nan"), "none"
        else:
            ts, kind = self._timestamp(ts_text.strip())
        can_id, ext, err = self._can_id(id_text)
        rest = rest.strip()
        fd = False
        len8 = flags = 0
        if raw_dlc is not None:  # candump -8: {dlc}
            dlc = int(raw_dlc, 16)
            if dlc > 8:
                len8, dlc = dlc, 8
        elif len(length) == 2:  # CAN FD lengths are printed with two digits
            fd, dlc = True, int(length)
            if dlc not in _FD_LENGTHS:
                raise _Bad(f"CAN FD length [{length}] is not a valid FD length")
            flags = (CANFD_BRS if brs == "B" else 0) | (CANFD_ESI if esi == "E" else 0)
        else:
            dlc = int(length)
            if dlc > 8:
                raise _Bad(f"classic CAN length [{length}] > 8")
        if rest.startswith("remote request"):
            if fd or err:
                raise _Bad("remote request on an FD or error frame")
            return (ln, ts, kind, sys.intern(channel), can_id, ext, True, False, False, 0, len8, dlc, b"")
        d = _DEFAULT_DATA.match(rest)
        tail = d.group(2)
        if tail and not (tail.startswith("'") or tail.startswith("ERRORFRAME")):
            raise _Bad(f"unexpected text after the data: {tail[:40]!r}")
        data = bytes.fromhex(d.group(1))
        if len(data) != dlc:
            raise _Bad(f"length [{dlc}] but {len(data)} data bytes")
        return (ln, ts, kind, sys.intern(channel), can_id, ext, False, err, fd, flags, len8, dlc, data)

    # --- result --------------------------------------------------------------------------------------

    def _take_arrays(self) -> dict[str, np.ndarray] | None:
        """The frames parsed since the last call, merged in file order (None: none); the buffers are
        emptied and the timestamp kinds counted."""
        parts: list[dict[str, np.ndarray]] = []
        for f in self.fast:
            absolute = f["absolute"]
            self.n_abs += int(absolute.sum())
            n_rel = int(absolute.size - absolute.sum())
            if f["has_ts"] is not None:
                n_rel -= int(absolute.size - f["has_ts"].sum())
            self.n_rel += n_rel
            m = len(f["line"])
            parts.append(
                {
                    "line": f["line"],
                    "timestamp": f["timestamp"],
                    "channel": np.array(f["channel"], dtype=object),
                    "arbitration_id": f["arbitration_id"],
                    "is_extended": f["is_extended"],
                    "is_remote": np.zeros(m, dtype=bool),
                    "is_error": np.zeros(m, dtype=bool),
                    "is_fd": np.zeros(m, dtype=bool),
                    "fd_flags": np.zeros(m, dtype=np.uint8),
                    "len8_dlc": np.zeros(m, dtype=np.uint8),
                    "dlc": f["dlc"],
                    "data": f["data"],
                }
            )
        self.n_none += self.n_none_fast
        self.n_none_fast = 0
        if self.slow:
            cols = list(zip(*self.slow, strict=True))
            kinds = cols[2]
            self.n_abs += kinds.count("absolute")
            self.n_rel += kinds.count("relative")
            self.n_none += kinds.count("none")
            is_fd = np.array(cols[8], dtype=bool)
            width = 64 if is_fd.any() else 8
            data = np.frombuffer(b"".join([d.ljust(width, b"\0") for d in cols[12]]), dtype=np.uint8)
            channels = np.empty(len(self.slow), dtype=object)
            channels[:] = cols[3]
            parts.append(
                {
                    "line": np.array(cols[0], dtype=np.int64),
                    "timestamp": np.array(cols[1], dtype=np.float64),
                    "channel": channels,
                    "arbitration_id": np.array(cols[4], dtype=np.int64),
                    "is_extended": np.array(cols[5], dtype=bool),
                    "is_remote": np.array(cols[6], dtype=bool),
                    "is_error": np.array(cols[7], dtype=bool),
                    "is_fd": is_fd,
                    "fd_flags": np.array(cols[9], dtype=np.uint8),
                    "len8_dlc": np.array(cols[10], dtype=np.uint8),
                    "dlc": np.array(cols[11], dtype=np.int64),
                    "data": data.reshape(-1, width),
                }
            )
        self.fast, self.slow = [], []
        if not parts:
            return None
        self.n_frames += sum(len(p["line"]) for p in parts)
        width = max(p["data"].shape[1] for p in parts)
        for p in parts:
            if p["data"].shape[1] < width:
                p["data"] = np.pad(p["data"], ((0, 0), (0, width - p["data"].shape[1])))
        merged = {name: np.concatenate([p[name] for p in parts]) for name in parts[0]}
        if len(parts) > 1:
            order = np.argsort(merged["line"], kind="stable")
            merged = {name: a[order] for name, a in merged.items()}
        return merged

    def take(self) -> CanLog:
        """The frames parsed since the last ``take`` (a chunk of the file, in file order); the file's
        diagnostics stay with the parser."""
        arrays = self._take_arrays()
        return CanLog(path=self.path, format="candump", **(arrays or {}))

    def finish(self) -> CanLog:
        arrays = self._take_arrays()
        n_l = self.n_frames - self.n_default
        fmt = "candump-L" if n_l >= self.n_frames - n_l else "candump-default"
        if self.n_frames == 0:
            fmt = "candump"
        log = CanLog(
            path=self.path,
            format=fmt,
            problems=self.problems,
            dropcounts=self.dropcounts,
            timestamp_kind=self.timestamp_kind(),
            unterminated_last_line=self.unterminated,
            **(arrays or {}),
        )
        log.backwards_timestamps = _count_backwards(log.timestamp)
        return log

    def timestamp_kind(self) -> str:
        """ "absolute", "relative", "none" or "mixed" over the frames taken so far."""
        kinds = [
            k for k, c in (("absolute", self.n_abs), ("relative", self.n_rel), ("none", self.n_none)) if c
        ]
        return kinds[0] if len(kinds) == 1 else ("none" if not kinds else "mixed")


def _count_backwards(ts: np.ndarray) -> int:
    """Timestamps smaller than the last earlier timestamp (NaN ignored)."""
    valid = ts[~np.isnan(ts)]
    if valid.size < 2:
        return 0
    return int(np.count_nonzero(np.diff(valid) < 0))


def _parse_text_blocks(blocks: Iterable[str], path: str) -> CanLog:
    # findall makes a tuple per line; with many live objects the cyclic collector would then spend ~40 %
    # of the parse walking the heap. Nothing here creates cycles, so it is paused (refcounting goes on).
    gc_was_enabled = gc.isenabled()
    gc.disable()
    try:
        parser = _CandumpParser(path)
        pending = ""
        for chunk in blocks:
            text = pending + chunk
            cut = text.rfind("\n") + 1
            pending = text[cut:]
            if cut:
                parser.feed(text[:cut], final=False)
        parser.feed(pending, final=True)
        return parser.finish()
    finally:
        if gc_was_enabled:
            gc.enable()


def parse_candump_lines(lines: Iterable[str], path: str = "<lines>") -> CanLog:
    """Parse candump output (-L/-l and default format, mixed freely), one item per line.

    Items may end with "\\n" / "\\r\\n" (file iteration) or not (``str.splitlines()``); a last item
    without terminator after items with one is treated as a truncated write.
    """
    it = iter(lines)

    def blocks() -> Iterator[str]:
        terminated_seen = False  # an item so far ended with "\n" (in this batch or an earlier one)
        batch = list(islice(it, _BLOCK_LINES))
        while batch:
            following = list(islice(it, _BLOCK_LINES))
            text = "".join(batch)
            if text.count("\n") != len(batch) or not text.endswith("\n"):
                text = "\n".join([x.rstrip("\r\n") for x in batch])
                terminated_seen = terminated_seen or any(x.endswith("\n") for x in batch)
                # only the input's last item may stay unterminated, and only after terminated ones
                if following or batch[-1].endswith("\n") or not terminated_seen:
                    text += "\n"
            else:
                terminated_seen = True
            yield text
            batch = following

    return _parse_text_blocks(blocks(), path)


# ----------------------------------------------------------------------------------------------------
# files
# ----------------------------------------------------------------------------------------------------


def _suffix_format(path: Path) -> tuple[str, bool]:
    """(format, gzip) from the file name."""
    suffixes = [s.lower() for s in path.suffixes]
    gz = bool(suffixes) and suffixes[-1] == ".gz"
    if gz:
        suffixes = suffixes[:-1]
    suffix = suffixes[-1] if suffixes else ""
    # a name like "session.2024" has a "suffix" that is no format: treat digits-only suffixes as none
    if suffix[1:].isdigit():
        suffix = ""
    if suffix in _CANDUMP_SUFFIXES:
        return "candump", gz
    if suffix[1:] in _PYTHON_CAN_FORMATS:
        return suffix[1:], gz
    raise LogFormatError(
        f"{path}: unknown log suffix {suffix!r} (candump: .log/.txt/none; python-can: "
        f"{', '.join('.' + f for f in sorted(_PYTHON_CAN_FORMATS))}; or pass fmt=)"
    )


def _check_candump_magic(path: Path, gz: bool) -> None:
    """Refuse a binary file named like candump text."""
    if gz:
        return
    with open(path, "rb") as fb:
        head = fb.read(16)
    for magic, kind in _MAGIC:
        if head.startswith(magic):
            raise LogFormatError(
                f"{path}: line 1: this is a {kind} file, not candump text (pass fmt={kind!r} or rename)"
                if kind != "gzip"
                else f"{path}: line 1: gzip-compressed; name it {path.name}.gz"
            )


def _text_blocks(f) -> Iterator[str]:
    while chunk := f.read(_BLOCK_CHARS):
        yield chunk


def _read_candump(path: Path, gz: bool) -> CanLog:
    _check_candump_magic(path, gz)
    opener = gzip.open if gz else open
    with opener(path, "rt", encoding="utf-8", errors="replace", newline="") as f:
        try:
            return _parse_text_blocks(_text_blocks(f), str(path))
        except (OSError, EOFError) as exc:  # e.g. a corrupt .gz
            raise LogFormatError(f"{path}: {exc}") from exc


def _read_python_can(path: Path, fmt: str, gz: bool) -> CanLog:
    reader = _open_python_can(path, fmt, gz)
    problems: list[LogProblem] = []
    rows: list[can.Message] = []
    try:
        rows = list(_messages_or_problem(reader, path, fmt, problems))
    finally:
        reader.stop()
    log = _log_of_messages(rows, path, fmt, 1)
    log.problems = problems
    return log


def _open_python_can(path: Path, fmt: str, gz: bool):
    from can.io.generic import BinaryIOMessageReader
    from can.io.player import MESSAGE_READERS

    reader_type = MESSAGE_READERS["." + fmt]
    kwargs = {"relative_timestamp": False} if fmt == "asc" else {}  # epoch times from the header date
    try:
        if gz:
            binary = issubclass(reader_type, BinaryIOMessageReader)
            return reader_type(gzip.open(path, "rb" if binary else "rt"), **kwargs)  # noqa: SIM115
        return reader_type(str(path), **kwargs)
    except Exception as exc:  # noqa: BLE001 - any failure to open is a format problem of this file
        raise LogFormatError(f"{path}: cannot read as {fmt}: {type(exc).__name__}: {exc}") from exc


def _messages_or_problem(reader, path: Path, fmt: str, problems: list[LogProblem]) -> Iterator[can.Message]:
    """The reader's messages; the exception that ends a read becomes a problem (LogFormatError when
    not a single frame was read)."""
    n = 0
    try:
        for msg in reader:
            n += 1
            yield msg
    except Exception as exc:  # noqa: BLE001 - python-can readers raise anything on corrupt input
        if not n:
            raise LogFormatError(f"{path}: cannot read as {fmt}: {type(exc).__name__}: {exc}") from exc
        problems.append(LogProblem(n + 1, "", f"reading stopped: {type(exc).__name__}: {exc}"))


def _log_of_messages(rows: list[can.Message], path: Path, fmt: str, first_number: int) -> CanLog:
    """python-can messages as a CanLog; `first_number` is the frame number of the first."""
    ts, ids, ext, rtr, err, fd, flags, dlc, chans, datas = ([] for _ in range(10))
    for msg in rows:
        ts.append(msg.timestamp if msg.timestamp is not None else float("nan"))
        ids.append(msg.arbitration_id)
        ext.append(msg.is_extended_id)
        rtr.append(msg.is_remote_frame)
        err.append(msg.is_error_frame)
        fd.append(msg.is_fd)
        flags.append(CANFD_BRS * msg.bitrate_switch | CANFD_ESI * msg.error_state_indicator)
        dlc.append(msg.dlc)
        chans.append("" if msg.channel is None else sys.intern(str(msg.channel)))
        datas.append(b"" if msg.is_remote_frame else bytes(msg.data[: msg.dlc]))
    n = len(ids)
    is_fd = np.array(fd, dtype=bool)
    width = 64 if is_fd.any() else 8
    channel = np.empty(n, dtype=object)
    channel[:] = chans
    timestamp = np.array(ts, dtype=np.float64)
    return CanLog(
        path=str(path),
        format=fmt,
        timestamp=timestamp,
        arbitration_id=np.array(ids, dtype=np.int64),
        is_extended=np.array(ext, dtype=bool),
        is_remote=np.array(rtr, dtype=bool),
        is_error=np.array(err, dtype=bool),
        is_fd=is_fd,
        fd_flags=np.array(flags, dtype=np.uint8),
        dlc=np.array(dlc, dtype=np.int64),
        len8_dlc=np.zeros(n, dtype=np.uint8),
        data=np.frombuffer(b"".join([d.ljust(width, b"\0") for d in datas]), np.uint8).reshape(n, width),
        line=np.arange(first_number, first_number + n, dtype=np.int64),
        channel=channel,
        backwards_timestamps=_count_backwards(timestamp),
        timestamp_kind=_kind_of_seconds(timestamp),
    )


def _kind_of_seconds(ts: np.ndarray) -> str:
    valid = ts[~np.isnan(ts)]
    if valid.size == 0:
        return "none"
    absolute = valid > 1e8  # after 1973: epoch seconds
    return "absolute" if absolute.all() else ("relative" if not absolute.any() else "mixed")


def _resolve_format(p: Path, fmt: str | None) -> tuple[str, bool]:
    """(format, gzip) of `p`: from the suffix unless `fmt` is given."""
    if fmt is None:
        return _suffix_format(p)
    gz = p.suffix.lower() == ".gz"
    if fmt in _CANDUMP_FORMATS:
        return "candump", gz
    if fmt.lstrip(".").lower() in _PYTHON_CAN_FORMATS:
        return fmt.lstrip(".").lower(), gz
    raise LogFormatError(f"{p}: unknown format {fmt!r}")


def read_log(path: str | os.PathLike, fmt: str | None = None) -> CanLog:
    """Read a capture; the format comes from the suffix unless `fmt` is given.

    `fmt`: "candump" (also "candump-L", "candump-default": the candump parser detects per line) or a
    python-can format ("asc", "blf", "csv", "trc", "mf4", "db"). Raises ``LogFormatError`` for an
    unknown suffix or format or a file that cannot be read as a whole, ``OSError`` if it cannot be opened.
    """
    p = Path(os.fspath(path))
    fmt, gz = _resolve_format(p, fmt)
    if fmt == "candump":
        return _read_candump(p, gz)
    return _read_python_can(p, fmt, gz)


STREAM_CHUNK_FRAMES = 1 << 16  # python-can formats: frames per chunk of a LogStream
MAX_PROBLEMS_KEPT = 1000  # a LogStream keeps the first broken lines (all are counted)


class LogStream:
    """A capture read chunk by chunk, for logs of any size: memory is one block of the file.

    Iterating gives ``CanLog`` chunks in file order (frames only; ``line`` numbers are the file's).
    While it runs, ``problems`` holds the first `MAX_PROBLEMS_KEPT` broken lines (``n_problems``
    counts all), ``dropcounts`` the DROPCOUNT lines and ``frames`` the frames read; ``new_problems()``
    gives the problems found since its last call. The format is checked when the stream is made
    (``LogFormatError`` as ``read_log``); iterate once.
    """

    def __init__(self, path: str | os.PathLike, fmt: str | None = None) -> None:
        self.path = Path(os.fspath(path))
        self.format, self._gz = _resolve_format(self.path, fmt)
        if self.format == "candump":
            _check_candump_magic(self.path, self._gz)
        elif not self.path.exists():
            raise FileNotFoundError(f"{self.path}: no such file")
        self.problems: list[LogProblem] = []
        self.n_problems = 0
        self.dropcounts: list[DropCount] = []
        self.frames = 0
        self._reported = 0

    @property
    def dropped(self) -> int:
        """Total of the DROPCOUNT counts."""
        return sum(d.count for d in self.dropcounts)

    def new_problems(self) -> list[LogProblem]:
        """Problems kept since the last call."""
        new = self.problems[self._reported :]
        self._reported = len(self.problems)
        return new

    def _add_problems(self, problems: list[LogProblem]) -> None:
        self.n_problems += len(problems)
        room = MAX_PROBLEMS_KEPT - len(self.problems)
        if room > 0:
            self.problems.extend(problems[:room])

    def __iter__(self) -> Iterator[CanLog]:
        chunks = self._candump() if self.format == "candump" else self._python_can()
        for chunk in chunks:
            self.frames += len(chunk)
            if len(chunk):
                yield chunk

    def _candump(self) -> Iterator[CanLog]:
        parser = _CandumpParser(str(self.path))
        opener = gzip.open if self._gz else open
        gc_was_enabled = gc.isenabled()
        try:
            with opener(self.path, "rt", encoding="utf-8", errors="replace", newline="") as f:
                pending = ""
                blocks = _text_blocks(f)
                while True:
                    try:
                        chunk = next(blocks, None)
                    except (OSError, EOFError) as exc:  # e.g. a corrupt .gz
                        raise LogFormatError(f"{self.path}: {exc}") from exc
                    gc.disable()  # as _parse_text_blocks: the parse makes no cycles
                    if chunk is None:
                        parser.feed(pending, final=True)
                    else:
                        text = pending + chunk
                        cut = text.rfind("\n") + 1
                        pending = text[cut:]
                        if cut:
                            parser.feed(text[:cut], final=False)
                    taken = parser.take()
                    self._add_problems(parser.problems)
                    parser.problems = []
                    self.dropcounts += parser.dropcounts
                    parser.dropcounts = []
                    if gc_was_enabled:
                        gc.enable()
                    yield taken
                    if chunk is None:
                        return
        finally:
            if gc_was_enabled:
                gc.enable()

    def _python_can(self) -> Iterator[CanLog]:
        reader = _open_python_can(self.path, self.format, self._gz)
        problems: list[LogProblem] = []
        try:
            messages = _messages_or_problem(reader, self.path, self.format, problems)
            number = 1
            while batch := list(islice(messages, STREAM_CHUNK_FRAMES)):
                yield _log_of_messages(batch, self.path, self.format, number)
                number += len(batch)
        finally:
            reader.stop()
            self._add_problems(problems)


def iter_log(path: str | os.PathLike, fmt: str | None = None) -> LogStream:
    """A capture read chunk by chunk (``LogStream``): the same frames as ``read_log`` in bounded memory."""
    return LogStream(path, fmt)
