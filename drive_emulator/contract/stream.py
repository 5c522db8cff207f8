"""Streaming the 4 kHz velocity-loop samples over classical CAN (1 Mbit/s), packed and decoded with numpy.

Frame layout
------------
One frame per streamed sample, DLC 8, little-endian (Intel) bit numbering: bit k is bit k of the
64-bit little-endian integer formed by the 8 data bytes (byte 0 holds bits 0-7).

TPDO2, COB-ID 0x280 + node_id -- velocity stream::

    bits  0-13  sample counter = tick index mod 2**14 (at decimation d it advances by d per frame)
    bit  14     velocity error saturated (or NaN)
    bit  15     velocity estimate saturated (or NaN)
    bits 16-39  velocity error e,    signed 24 bit, resolution 1e-4 rad/s, range -838.8608 .. +838.8607 rad/s
    bits 40-63  velocity estimate v, signed 24 bit, resolution 1e-4 rad/s, range -838.8608 .. +838.8607 rad/s

TPDO3, COB-ID 0x380 + node_id -- current stream (optional), same counter and flag layout::

    bits  0-13  sample counter, as above
    bit  14     current command saturated (or NaN)
    bit  15     actual current saturated (or NaN)
    bits 16-39  i_cmd (filtered command), signed 24 bit, resolution 1e-5 A, range -83.88608 .. +83.88607 A
    bits 40-63  i (actual current),       signed 24 bit, resolution 1e-5 A, range -83.88608 .. +83.88607 A

Encoding: ``q = round(value / scale)`` to nearest (ties to even, ``np.rint``), saturated to
``[-2**23, 2**23 - 1]`` with the flag set -- a value never wraps, so its sign is preserved; NaN encodes
as 0 with the flag set. Decoding unwraps the 14-bit counter: the difference of consecutive counters
modulo 2**14 is the tick advance, so runs of up to 2**14 - 1 lost ticks (4.1 s at 4 kHz) are
recovered exactly. ``dbc/servostar-emu.dbc`` describes the same frames for node 1.

Bus load
--------
Worst-case bit stuffing of a classical base frame with n data bytes: the stuffed region (SOF to the
end of the CRC) is 34 + 8n bits and holds at most floor((34 + 8n - 1) / 4) stuff bits; with the
10 unstuffed bits (CRC delimiter, ACK, EOF) the frame is 44 + 8n + floor((34 + 8n - 1) / 4) bits, plus
3 bits of interframe space. An 8-byte frame takes 135 bit times, so at 1 Mbit/s:

* velocity stream at 4 kHz (1 frame per tick): 4000 * 135 = 540 kbit/s, 54 % of the bus (<= 60 %);
* velocity + current streams at 4 kHz: 108 % (impossible); at decimation 2: 54 %, so the current
  frames need decimation >= 2.

Decimation 1, 2, 4 or 8 (every d-th tick is streamed).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import can
import numpy as np

from .bus import COB_VELOCITY_STREAM, STREAM_DECIMATIONS
from .timing import VELOCITY_LOOP_HZ

STREAM_SCALE_VELOCITY = 1e-4
"""Resolution of e and v in the velocity stream frame, rad/s."""
STREAM_SCALE_CURRENT = 1e-5
"""Resolution of i_cmd and i in the current stream frame, A."""
COUNTER_BITS = 14
COUNTER_MODULO = 1 << COUNTER_BITS
VALUE_BITS = 24
VALUE_MIN = -(1 << (VALUE_BITS - 1))
VALUE_MAX = (1 << (VALUE_BITS - 1)) - 1
FLAG_A_BIT = 14
FLAG_B_BIT = 15
VALUE_A_SHIFT = 16
VALUE_B_SHIFT = 40


_VALUE_MASK = np.uint64((1 << VALUE_BITS) - 1)
_COUNTER_MASK = np.uint64(COUNTER_MODULO - 1)


def check_decimation(decimation: int) -> int:
    """Return `decimation` if it is one of 1, 2, 4, 8, else raise ValueError."""
    if isinstance(decimation, bool) or decimation not in STREAM_DECIMATIONS:
        allowed = ", ".join(str(d) for d in STREAM_DECIMATIONS)
        raise ValueError(f"stream decimation must be one of {allowed} (got {decimation!r})")
    return int(decimation)


def _quantise(x: np.ndarray, scale: float) -> tuple[np.ndarray, np.ndarray]:
    """Raw signed 24-bit values (int64) and the saturated-or-NaN flags."""
    x = np.asarray(x, dtype=np.float64)
    nan = np.isnan(x)
    with np.errstate(invalid="ignore", over="ignore"):
        q = np.rint(x / scale)
    low = q < VALUE_MIN
    high = q > VALUE_MAX
    q = np.where(nan, 0.0, np.clip(q, VALUE_MIN, VALUE_MAX))
    return q.astype(np.int64), nan | low | high


def _pack(tick: np.ndarray, a: np.ndarray, b: np.ndarray, scale: float) -> np.ndarray:
    tick = np.asarray(tick)
    if not np.issubdtype(tick.dtype, np.integer):
        raise TypeError(f"tick must be an integer array (got {tick.dtype})")
    tick = tick.astype(np.int64, copy=False)
    if not (tick.ndim == 1 and np.shape(a) == tick.shape and np.shape(b) == tick.shape):
        raise ValueError(
            f"tick, a and b must be 1-d of equal length (got {tick.shape}, {np.shape(a)}, {np.shape(b)})"
        )
    qa, fa = _quantise(a, scale)
    qb, fb = _quantise(b, scale)
    word = (tick & (COUNTER_MODULO - 1)).astype(np.uint64)
    word |= fa.astype(np.uint64) << np.uint64(FLAG_A_BIT)
    word |= fb.astype(np.uint64) << np.uint64(FLAG_B_BIT)
    word |= (qa.astype(np.uint64) & _VALUE_MASK) << np.uint64(VALUE_A_SHIFT)
    word |= (qb.astype(np.uint64) & _VALUE_MASK) << np.uint64(VALUE_B_SHIFT)
    return word.astype("<u8", copy=False).view(np.uint8).reshape(tick.size, 8)


def pack_velocity_frames(tick: np.ndarray, e: np.ndarray, v: np.ndarray) -> np.ndarray:
    """TPDO2 payloads, shape (n, 8) uint8, of the samples at ticks `tick` (velocity error e, estimate v)."""
    return _pack(tick, e, v, STREAM_SCALE_VELOCITY)


def pack_current_frames(tick: np.ndarray, i_cmd: np.ndarray, i: np.ndarray) -> np.ndarray:
    """TPDO3 payloads, shape (n, 8) uint8 (filtered current command i_cmd, actual current i)."""
    return _pack(tick, i_cmd, i, STREAM_SCALE_CURRENT)


@dataclass(frozen=True)
class DecodedStream:
    """Decoded stream frames, in arrival order.

    Attributes
    ----------
    tick : ndarray of int64
        Absolute tick of each frame, recovered by unwrapping the 14-bit counter.
    a, b : ndarray of float64
        First and second value (e and v, or i_cmd and i), raw * scale.
    flag_a, flag_b : ndarray of bool
        Saturated-or-NaN flags of a and b.
    lost : int
        Samples missing between the first and the last decoded frame at the stream's decimation.
    """

    tick: np.ndarray
    a: np.ndarray
    b: np.ndarray
    flag_a: np.ndarray
    flag_b: np.ndarray
    lost: int

    def __len__(self) -> int:
        return int(self.tick.size)


def _sign_extend_24(x: np.ndarray) -> np.ndarray:
    return (x ^ 0x800000) - 0x800000


def decode_frames(
    data: np.ndarray, scale: float, decimation: int = 1, first_tick: int | None = None
) -> DecodedStream:
    """Decode stream payloads `data` (n, 8) uint8 in arrival order.

    The tick advance between consecutive frames is their counter difference modulo 2**14; it must be
    a non-zero multiple of `decimation` (a zero difference -- a repeated frame or exactly 2**14 lost
    ticks -- is ambiguous and raises ValueError). `first_tick`, if given, is the absolute tick of the
    first frame and must agree with its counter modulo 2**14; without it the first frame's tick is its
    counter value.
    """
    decimation = check_decimation(decimation)
    data = np.asarray(data)
    if data.dtype != np.uint8 or data.ndim != 2 or data.shape[1] != 8:
        raise ValueError(f"data must be an (n, 8) uint8 array (got {data.dtype} {data.shape})")
    n = data.shape[0]
    word = np.ascontiguousarray(data).view("<i8").reshape(n)
    counter = word & (COUNTER_MODULO - 1)
    flag_a = ((word >> FLAG_A_BIT) & 1).astype(bool)
    flag_b = ((word >> FLAG_B_BIT) & 1).astype(bool)
    a = _sign_extend_24((word >> VALUE_A_SHIFT) & 0xFFFFFF) * scale
    # the top field fills bits 40-63: an arithmetic shift of the int64 sign-extends it
    b = (word >> VALUE_B_SHIFT) * scale
    if n == 0:
        empty = np.zeros(0, dtype=np.int64)
        return DecodedStream(empty, a, b, flag_a, flag_b, 0)
    if first_tick is None:
        start = int(counter[0])
    else:
        start = int(first_tick)
        if start % COUNTER_MODULO != counter[0]:
            raise ValueError(
                f"first_tick {start} (counter {start % COUNTER_MODULO}) disagrees with the first frame's "
                f"counter {int(counter[0])}"
            )
    advance = np.diff(counter) % COUNTER_MODULO
    bad = (advance == 0) | (advance % decimation != 0)
    if bad.any():
        k = int(np.flatnonzero(bad)[0])
        raise ValueError(
            f"counter advance {int(advance[k])} between frames {k} and {k + 1} is not a non-zero multiple "
            f"of the decimation {decimation}"
        )
    tick = np.empty(n, dtype=np.int64)
    tick[0] = start
    np.cumsum(advance, out=tick[1:])
    tick[1:] += start
    lost = int((tick[-1] - tick[0]) // decimation + 1 - n)
    return DecodedStream(tick, a, b, flag_a, flag_b, lost)


def frames_from_messages(
    messages: Iterable[can.Message], node_id: int, cob_base: int = COB_VELOCITY_STREAM
) -> np.ndarray:
    """Payloads (n, 8) uint8 of the classical base data frames with arbitration id cob_base + node_id."""
    if not 1 <= node_id <= 127:
        raise ValueError(f"CANopen node id must be in 1..127 (got {node_id})")
    cob_id = cob_base + node_id
    payload = bytearray()
    for msg in messages:
        if msg.arbitration_id != cob_id or msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame:
            continue
        if len(msg.data) != 8:
            raise ValueError(f"stream frame 0x{cob_id:03X} with {len(msg.data)} data bytes (expected 8)")
        payload += msg.data
    return np.frombuffer(bytes(payload), dtype=np.uint8).reshape(-1, 8).copy()


def frame_bits_worst_case(n_bytes: int, extended: bool = False) -> int:
    """Bit times of a classical data frame with `n_bytes` data bytes, worst-case stuffing, incl. 3-bit IFS."""
    if not 0 <= n_bytes <= 8:
        raise ValueError(f"classical CAN carries 0..8 data bytes (got {n_bytes})")
    if extended:
        return 64 + 8 * n_bytes + (54 + 8 * n_bytes - 1) // 4 + 3
    return 44 + 8 * n_bytes + (34 + 8 * n_bytes - 1) // 4 + 3


def stream_bus_load(bitrate: float = 1e6, decimation: int = 1, include_current: bool = False) -> float:
    """Share (0..1, may exceed 1 if infeasible) of the bus taken by the stream at worst-case stuffing."""
    decimation = check_decimation(decimation)
    if bitrate <= 0:
        raise ValueError(f"bitrate must be > 0 (got {bitrate})")
    frames_per_sample = 2 if include_current else 1
    bits_per_s = VELOCITY_LOOP_HZ / decimation * frames_per_sample * frame_bits_worst_case(8)
    return bits_per_s / bitrate
