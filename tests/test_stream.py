"""Tests of drive_emulator.contract.stream (the TPDO2/TPDO3 sample stream) and of dbc/servostar-emu.dbc."""

from __future__ import annotations

import itertools

import can
import cantools
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drive_emulator.contract.resources import DBC_FILE
from drive_emulator.contract.stream import (
    COUNTER_BITS,
    STREAM_SCALE_CURRENT,
    STREAM_SCALE_VELOCITY,
    decode_frames,
    frame_bits_worst_case,
    frames_from_messages,
    pack_current_frames,
    pack_velocity_frames,
    stream_bus_load,
)

DBC_PATH = DBC_FILE  # the packaged copy; tests/test_packaging.py checks dbc/ equals it
MOD = 1 << COUNTER_BITS
RAW_MAX = (1 << 23) - 1
RAW_MIN = -(1 << 23)


@pytest.fixture(scope="module")
def db() -> cantools.database.can.Database:
    return cantools.database.load_file(DBC_PATH, strict=True)


# ---------------------------------------------------------------------------------------------- packing


def test_frame_layout_by_hand() -> None:
    frames = pack_velocity_frames(np.array([5, MOD + 7]), np.array([-1e-4, 0.0]), np.array([2e-4, -2e-4]))
    assert frames.dtype == np.uint8 and frames.shape == (2, 8)
    # counter 5, e raw -1 = 0xFFFFFF at bits 16-39, v raw 2 at bits 40-63
    assert bytes(frames[0]) == bytes([0x05, 0x00, 0xFF, 0xFF, 0xFF, 0x02, 0x00, 0x00])
    # counter (2^14 + 7) mod 2^14 = 7, v raw -2 = 0xFFFFFE
    assert bytes(frames[1]) == bytes([0x07, 0x00, 0x00, 0x00, 0x00, 0xFE, 0xFF, 0xFF])
    sat = pack_velocity_frames(np.array([0]), np.array([1e9]), np.array([np.nan]))
    assert bytes(sat[0]) == bytes([0x00, 0xC0, 0xFF, 0xFF, 0x7F, 0x00, 0x00, 0x00])


@pytest.mark.parametrize(
    ("pack", "scale", "span"),
    [(pack_velocity_frames, STREAM_SCALE_VELOCITY, 800.0), (pack_current_frames, STREAM_SCALE_CURRENT, 80.0)],
)
def test_round_trip_random(pack, scale: float, span: float) -> None:
    rng = np.random.default_rng(1)
    n = 20000
    tick = 98765 + np.arange(n, dtype=np.int64)
    a = rng.uniform(-span, span, n)
    b = np.clip(rng.normal(0.0, span / 4, n), -span, span)
    a[:5] = [0.0, scale, -scale, 0.5 * scale, 1.5 * scale]  # ties go to even, like np.rint
    decoded = decode_frames(pack(tick, a, b), scale, first_tick=int(tick[0]))
    np.testing.assert_array_equal(decoded.tick, tick)
    np.testing.assert_array_equal(decoded.a, np.rint(a / scale) * scale)
    np.testing.assert_array_equal(decoded.b, np.rint(b / scale) * scale)
    assert not decoded.flag_a.any() and not decoded.flag_b.any()
    assert decoded.lost == 0
    assert decoded.tick.dtype == np.int64 and decoded.flag_a.dtype == bool
    assert np.max(np.abs(decoded.a - a)) <= 0.5 * scale * (1 + 1e-9)


@settings(max_examples=200, deadline=None)
@given(
    st.integers(min_value=0, max_value=2**40),
    st.floats(allow_nan=True, allow_infinity=True, width=64),
    st.floats(allow_nan=True, allow_infinity=True, width=64),
)
def test_round_trip_any_value(tick: int, e: float, v: float) -> None:
    decoded = decode_frames(pack_velocity_frames(np.array([tick]), np.array([e]), np.array([v])), 1e-4)
    assert decoded.tick[0] == tick % MOD
    for x, got, flag in ((e, decoded.a[0], decoded.flag_a[0]), (v, decoded.b[0], decoded.flag_b[0])):
        if np.isnan(x):
            assert got == 0.0 and flag
            continue
        raw = np.rint(x / 1e-4)
        assert flag == (raw > RAW_MAX or raw < RAW_MIN)
        assert got == np.clip(raw, RAW_MIN, RAW_MAX) * 1e-4
        if got != 0.0:
            assert np.sign(got) == np.sign(x)


def test_saturation_clamps_never_wraps() -> None:
    e = np.array([838.8607, 838.86076, 900.0, 1e12, np.inf, -838.8608, -838.86086, -1e12, -np.inf, np.nan])
    sat = np.array([False, True, True, True, True, False, True, True, True, True])
    v = e[::-1].copy()
    decoded = decode_frames(pack_velocity_frames(np.arange(e.size), e, v), STREAM_SCALE_VELOCITY)
    np.testing.assert_array_equal(decoded.flag_a, sat)
    np.testing.assert_array_equal(decoded.flag_b, sat[::-1])
    expected = np.where(np.isnan(e), 0.0, np.where(e > 0, RAW_MAX, RAW_MIN) * STREAM_SCALE_VELOCITY)
    np.testing.assert_array_equal(decoded.a, expected)
    assert (np.sign(decoded.a[:-1]) == np.sign(e[:-1])).all()
    assert (np.sign(decoded.b[1:]) == np.sign(v[1:])).all()
    i_dec = decode_frames(
        pack_current_frames(
            np.arange(3), np.array([100.0, -100.0, 1.0]), np.array([-83.9, np.nan, 83.88607])
        ),
        STREAM_SCALE_CURRENT,
    )
    np.testing.assert_array_equal(i_dec.flag_a, [True, True, False])
    np.testing.assert_array_equal(i_dec.flag_b, [True, True, False])
    np.testing.assert_allclose(i_dec.a[:2], [RAW_MAX * 1e-5, RAW_MIN * 1e-5], rtol=0, atol=0)
    assert i_dec.b[0] == RAW_MIN * 1e-5 and i_dec.b[1] == 0.0 and i_dec.b[2] == RAW_MAX * 1e-5


def test_pack_rejects_bad_input() -> None:
    with pytest.raises(TypeError):
        pack_velocity_frames(np.array([0.0]), np.array([0.0]), np.array([0.0]))
    with pytest.raises(ValueError):
        pack_velocity_frames(np.arange(3), np.zeros(2), np.zeros(3))


# ---------------------------------------------------------------------------------------------- lost frames


def _drop(n: int, decimation: int, rng: np.random.Generator, ticks: np.ndarray) -> np.ndarray:
    """Keep-mask: random single drops, a run > 1000 frames and a run across a counter wrap."""
    keep = rng.random(n) > 0.1
    keep[0] = keep[-1] = True
    run = 1200 if decimation < 8 else 1100  # < 2^14 / decimation ticks in a row
    keep[3000 : 3000 + run] = False
    keep[3000 + run] = keep[2999] = True
    wrap = int(np.flatnonzero((ticks % MOD) < decimation)[2])  # the frame at the third counter wrap
    keep[wrap - 400 : wrap + 600] = False
    keep[wrap - 401] = keep[wrap + 600] = True
    return keep


@pytest.mark.parametrize("decimation", [1, 2, 4, 8])
def test_lost_frames_recovered(decimation: int) -> None:
    rng = np.random.default_rng(decimation)
    n = 60000
    start = 7 * MOD - 123 * decimation + 3
    ticks = start + decimation * np.arange(n, dtype=np.int64)
    e = rng.normal(0.0, 10.0, n)
    v = rng.normal(0.0, 100.0, n)
    keep = _drop(n, decimation, rng, ticks)
    frames = pack_velocity_frames(ticks, e, v)[keep]
    decoded = decode_frames(frames, STREAM_SCALE_VELOCITY, decimation, first_tick=int(ticks[keep][0]))
    np.testing.assert_array_equal(decoded.tick, ticks[keep])
    assert decoded.lost == int(np.count_nonzero(~keep))
    np.testing.assert_array_equal(decoded.b, np.rint(v[keep] / 1e-4) * 1e-4)
    # without the anchor the ticks are right modulo a multiple of 2^14
    free = decode_frames(frames, STREAM_SCALE_VELOCITY, decimation)
    offset = ticks[keep] - free.tick
    assert offset[0] % MOD == 0 and (offset == offset[0]).all()
    assert free.lost == decoded.lost


def test_longest_recoverable_gap() -> None:
    ticks = np.array([10, 11, 11 + MOD - 1, 11 + MOD], dtype=np.int64)
    frames = pack_velocity_frames(ticks, np.zeros(4), np.zeros(4))
    decoded = decode_frames(frames, STREAM_SCALE_VELOCITY, first_tick=10)
    np.testing.assert_array_equal(decoded.tick, ticks)
    assert decoded.lost == MOD - 2
    # a gap of exactly 2^14 ticks is indistinguishable from a repeated frame
    with pytest.raises(ValueError, match="advance"):
        decode_frames(pack_velocity_frames(np.array([3, 3 + MOD]), np.zeros(2), np.zeros(2)), 1e-4)


def test_decode_checks() -> None:
    frames = pack_velocity_frames(np.array([100, 102, 104]), np.zeros(3), np.zeros(3))
    with pytest.raises(ValueError, match="first_tick"):
        decode_frames(frames, 1e-4, 2, first_tick=101)
    assert decode_frames(frames, 1e-4, 2, first_tick=100 + 5 * MOD).tick[-1] == 104 + 5 * MOD
    with pytest.raises(ValueError, match="multiple of the decimation 4"):
        decode_frames(frames, 1e-4, 4)
    for bad in (0, 3, 16, -1):
        with pytest.raises(ValueError, match="1, 2, 4, 8"):
            decode_frames(frames, 1e-4, bad)
    with pytest.raises(ValueError):
        decode_frames(frames.astype(np.int16), 1e-4)
    empty = decode_frames(np.zeros((0, 8), dtype=np.uint8), 1e-4)
    assert len(empty) == 0 and empty.lost == 0


def test_frames_from_messages() -> None:
    ticks = np.arange(20, dtype=np.int64)
    vel = pack_velocity_frames(ticks, np.linspace(-1, 1, 20), np.linspace(5, -5, 20))
    cur = pack_current_frames(ticks, np.linspace(-2, 2, 20), np.linspace(3, -3, 20))
    messages = []
    for k in range(20):
        messages.append(can.Message(arbitration_id=0x283, data=bytes(vel[k]), is_extended_id=False))
        messages.append(can.Message(arbitration_id=0x383, data=bytes(cur[k]), is_extended_id=False))
        messages.append(can.Message(arbitration_id=0x281, data=bytes(8), is_extended_id=False))
        messages.append(can.Message(arbitration_id=0x283, data=bytes(8), is_extended_id=True))
    np.testing.assert_array_equal(frames_from_messages(messages, 3), vel)
    got = frames_from_messages(iter(messages), 3, cob_base=0x380)
    np.testing.assert_array_equal(got, cur)
    assert got.dtype == np.uint8 and got.shape == (20, 8)
    assert frames_from_messages([], 3).shape == (0, 8)
    with pytest.raises(ValueError):
        frames_from_messages([can.Message(arbitration_id=0x283, data=b"\x00", is_extended_id=False)], 3)


# ---------------------------------------------------------------------------------------------- cantools


def test_decoder_agrees_with_cantools(db) -> None:
    rng = np.random.default_rng(7)
    frames = rng.integers(0, 256, size=(3000, 8), dtype=np.uint8)
    frames[:4] = [
        [0xFF] * 8,
        [0x00] * 8,
        [0, 0, 0, 0, 0x80, 0, 0, 0x80],
        [0xFF, 0x3F, 0xFF, 0xFF, 0x7F] + [0xFF] * 3,
    ]
    counters = frames[:, 0].astype(np.int64) | (frames[:, 1].astype(np.int64) & 0x3F) << 8
    # random counters are not a valid stream: decode each frame as its own one-frame stream
    decoded = [decode_frames(frames[k : k + 1], STREAM_SCALE_VELOCITY) for k in range(frames.shape[0])]
    # and the whole batch with counters rewritten to a valid sequence (only the counter bits change)
    batch = frames.copy()
    batch[:, 0] = np.arange(3000) & 0xFF
    batch[:, 1] = (batch[:, 1] & 0xC0) | ((np.arange(3000) >> 8) & 0x3F)
    whole = decode_frames(batch, STREAM_SCALE_VELOCITY)
    for k in range(frames.shape[0]):
        raw = db.decode_message(0x281, bytes(frames[k]), scaling=False)
        scaled = db.decode_message(0x281, bytes(frames[k]))
        one = decoded[k]
        assert one.tick[0] == raw["StreamCounter"] == counters[k]
        assert bool(one.flag_a[0]) == bool(raw["VelocityErrorSaturated"]) == bool(whole.flag_a[k])
        assert bool(one.flag_b[0]) == bool(raw["VelocitySaturated"]) == bool(whole.flag_b[k])
        assert round(one.a[0] / STREAM_SCALE_VELOCITY) == raw["VelocityError"]
        assert round(one.b[0] / STREAM_SCALE_VELOCITY) == raw["Velocity"]
        assert one.a[0] == whole.a[k] and one.b[0] == whole.b[k]
        assert one.a[0] == pytest.approx(scaled["VelocityError"], rel=1e-12, abs=1e-15)
        assert one.b[0] == pytest.approx(scaled["Velocity"], rel=1e-12, abs=1e-15)
    assert {bool(x) for x in whole.flag_a} == {True, False}


def test_packer_agrees_with_cantools(db) -> None:
    rng = np.random.default_rng(8)
    n = 500
    tick = rng.integers(0, 10**9, n)
    i_cmd = rng.uniform(-90, 90, n)
    i = rng.uniform(-90, 90, n)
    frames = pack_current_frames(tick, i_cmd, i)
    for k in range(n):
        raw = db.decode_message(0x381, bytes(frames[k]), scaling=False)
        assert raw["StreamCounter"] == tick[k] % MOD
        expected = int(np.clip(np.rint(i_cmd[k] / 1e-5), RAW_MIN, RAW_MAX))
        assert raw["CurrentCommand"] == expected
        assert raw["CurrentCommandSaturated"] == int(abs(i_cmd[k]) > 83.886075)
        assert raw["Current"] == int(np.clip(np.rint(i[k] / 1e-5), RAW_MIN, RAW_MAX))
        # cantools encodes the same bytes from the decoded raw values
        assert db.encode_message(0x381, raw, scaling=False) == bytes(frames[k])


# ---------------------------------------------------------------------------------------------- bus load


def _stuff_count(bits) -> int:
    """Stuff bits a CAN transmitter inserts into `bits` (after 5 equal bits, counting stuff bits)."""
    count, last, run = 0, None, 0
    for bit in bits:
        run = run + 1 if bit == last else 1
        last = bit
        if run == 5:
            count += 1
            last, run = 1 - bit, 1
    return count


def _max_stuff_dp(length: int) -> int:
    """Exact maximum of _stuff_count over all 2^length bit patterns (dynamic programme over (last, run))."""
    best = {(None, 0): 0}
    for _ in range(length):
        nxt: dict[tuple, int] = {}
        for (last, run), count in best.items():
            for bit in (0, 1):
                r = run + 1 if bit == last else 1
                key, c = ((1 - bit, 1), count + 1) if r == 5 else ((bit, r), count)
                if nxt.get(key, -1) < c:
                    nxt[key] = c
        best = nxt
    return max(best.values())


def _crc15(bits) -> int:
    crc = 0
    for bit in bits:
        top = ((crc >> 14) & 1) ^ bit
        crc = (crc << 1) & 0x7FFF
        if top:
            crc ^= 0x4599
    return crc


def _base_frame_stuffed_region(can_id: int, data: bytes) -> list[int]:
    bits = [0] + [(can_id >> (10 - k)) & 1 for k in range(11)] + [0, 0, 0]  # SOF, id, RTR, IDE, r0
    bits += [(len(data) >> (3 - k)) & 1 for k in range(4)]
    bits += [(byte >> (7 - k)) & 1 for byte in data for k in range(8)]
    return bits + [(_crc15(bits) >> (14 - k)) & 1 for k in range(15)]


def test_stuff_formula_against_exhaustive_search() -> None:
    for length in range(1, 15):
        worst = max(_stuff_count(p) for p in itertools.product((0, 1), repeat=length))
        assert worst == (length - 1) // 4 == _max_stuff_dp(length)
    for n in range(9):
        stuffed = 34 + 8 * n
        assert frame_bits_worst_case(n) == 44 + 8 * n + _max_stuff_dp(stuffed) + 3
        assert frame_bits_worst_case(n, extended=True) == 64 + 8 * n + _max_stuff_dp(stuffed + 20) + 3


def test_stuff_formula_against_real_frames() -> None:
    # the bound is over all patterns of the stuffed region; real frames (fixed SOF/RTR/IDE/r0, real CRC)
    # stay at or below it. n = 0: every base id.
    counts = [_stuff_count(_base_frame_stuffed_region(can_id, b"")) for can_id in range(2048)]
    assert 6 <= max(counts) <= frame_bits_worst_case(0) - 44 - 3 == 8
    assert len(_base_frame_stuffed_region(0, b"")) == 34
    assert _stuff_count([0] * 34) == 6  # one equal run stuffs every 5 bits, alternating runs every 4
    assert _stuff_count([0] * 5 + ([1] * 4 + [0] * 4) * 3 + [1] * 4 + [0]) == 8
    # n = 1: every data byte for a sample of ids, never above the bound
    rng = np.random.default_rng(3)
    ids = [0, 0x7FF, 0x555, 0x2AA, *rng.integers(0, 2048, 60).tolist()]
    worst = max(_stuff_count(_base_frame_stuffed_region(i, bytes([d]))) for i in ids for d in range(256))
    assert 6 <= worst <= frame_bits_worst_case(1) - 52 - 3 == 10


def test_bus_load() -> None:
    assert frame_bits_worst_case(8) == 135
    assert frame_bits_worst_case(0) == 55
    assert frame_bits_worst_case(8, extended=True) == 160
    assert stream_bus_load() == pytest.approx(4000 * 135 / 1e6)
    assert stream_bus_load(1e6) <= 0.60
    assert stream_bus_load(1e6, 1, include_current=True) > 0.60
    assert stream_bus_load(1e6, 2, include_current=True) <= 0.60
    assert stream_bus_load(500e3, 2) == pytest.approx(2 * stream_bus_load(1e6, 2))
    loads = [stream_bus_load(decimation=d, include_current=True) for d in (1, 2, 4, 8)]
    assert loads == sorted(loads, reverse=True) and loads[-1] == pytest.approx(loads[0] / 8)
    for bad in (3, 0, 16):
        with pytest.raises(ValueError, match="1, 2, 4, 8"):
            stream_bus_load(decimation=bad)
    with pytest.raises(ValueError):
        frame_bits_worst_case(9)


# ---------------------------------------------------------------------------------------------- DBC

EXPECTED_MESSAGES = {
    "NMT": (0x000, 2, "Host"),
    "EMCY": (0x081, 8, "Drive"),
    "TPDO1": (0x181, 6, "Drive"),
    "TPDO2": (0x281, 8, "Drive"),
    "TPDO3": (0x381, 8, "Drive"),
    "TPDO4": (0x481, 5, "Drive"),
    "RPDO1": (0x201, 6, "Host"),
    "SDO_Response": (0x581, 8, "Drive"),
    "SDO_Request": (0x601, 8, "Host"),
    "Heartbeat": (0x701, 1, "Drive"),
}


def test_dbc_messages(db) -> None:
    assert sorted(node.name for node in db.nodes) == ["Drive", "Host"]
    assert {m.name: (m.frame_id, m.length, m.senders[0]) for m in db.messages} == EXPECTED_MESSAGES
    for message in db.messages:
        assert not message.is_extended_frame and len(message.senders) == 1
        assert sum(s.length for s in message.signals) <= 8 * message.length
    velocity = db.get_message_by_frame_id(0x181).get_signal_by_name("VelocityActual")
    assert velocity.unit == "inc/250us" and velocity.is_signed and velocity.length == 32
    comment = db.buses[0].comment
    assert "node id 1" in comment and "shifts every node-specific COB-ID" in comment


@pytest.mark.parametrize(
    ("frame_id", "scale", "unit", "names"),
    [
        (
            0x281,
            STREAM_SCALE_VELOCITY,
            "rad/s",
            ("VelocityErrorSaturated", "VelocitySaturated", "VelocityError", "Velocity"),
        ),
        (
            0x381,
            STREAM_SCALE_CURRENT,
            "A",
            ("CurrentCommandSaturated", "CurrentSaturated", "CurrentCommand", "Current"),
        ),
    ],
)
def test_dbc_stream_layout(db, frame_id: int, scale: float, unit: str, names) -> None:
    message = db.get_message_by_frame_id(frame_id)
    layout = {s.name: (s.start, s.length, s.byte_order, s.is_signed) for s in message.signals}
    assert layout == {
        "StreamCounter": (0, 14, "little_endian", False),
        names[0]: (14, 1, "little_endian", False),
        names[1]: (15, 1, "little_endian", False),
        names[2]: (16, 24, "little_endian", True),
        names[3]: (40, 24, "little_endian", True),
    }
    for name in names[2:]:
        signal = message.get_signal_by_name(name)
        assert signal.scale == scale and signal.offset == 0 and signal.unit == unit


def test_dbc_nmt_and_sdo_round_trip(db) -> None:
    nmt = db.get_message_by_name("NMT")
    for value, name in [(1, "start"), (2, "stop"), (128, "pre-operational"), (129, "reset node")]:
        data = nmt.encode({"NmtCommand": name, "NmtNodeId": 1})
        assert data == bytes([value, 1])
        assert db.decode_message(0x000, data) == {"NmtCommand": name, "NmtNodeId": 1}
    assert str(db.decode_message(0x000, bytes([130, 0]))["NmtCommand"]) == "reset communication"
    heartbeat = db.get_message_by_frame_id(0x701).get_signal_by_name("NmtState")
    assert {int(k): str(v) for k, v in heartbeat.choices.items()} == {
        0: "boot-up",
        4: "stopped",
        5: "operational",
        127: "pre-operational",
    }
    request = {"SdoCommand": 0x40, "SdoIndex": 0x6041, "SdoSubindex": 0, "SdoData": 0}
    data = db.encode_message(0x601, request)
    assert data == bytes([0x40, 0x41, 0x60, 0x00, 0, 0, 0, 0])
    assert db.decode_message(0x601, data) == request
    response = {"SdoCommand": 0x4B, "SdoIndex": 0x6041, "SdoSubindex": 0, "SdoData": 0x1237}
    data = db.encode_message(0x581, response)
    assert data == bytes([0x4B, 0x41, 0x60, 0x00, 0x37, 0x12, 0, 0])
    assert db.decode_message(0x581, data) == response
