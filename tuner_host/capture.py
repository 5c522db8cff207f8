"""Capture of the drive's sample stream on the host: a python-can listener on the notifier thread.

Frames are only stored on arrival (bytes and arrival order); the tick of the newest frame is tracked
incrementally from the 14-bit counter so that the session can wait for a tick. Decoding to arrays is
vectorised (``drive_emulator.stream.decode_frames``) when the capture is taken.
"""

from __future__ import annotations

import threading
import time

import can
import numpy as np

from drive_emulator.stream import (
    COB_VELOCITY_STREAM,
    COUNTER_MODULO,
    STREAM_SCALE_VELOCITY,
    DecodedStream,
    decode_frames,
)


class StreamCapture(can.Listener):
    """Collects node `node_id`'s velocity-stream frames (TPDO2) between ``start()`` and ``stop()``.

    The drive sends no stream frame after it answered the SDO write that disabled the stream, so a
    capture started after that answer holds frames of the new stream only; its first frame is the
    sample of the stream's start tick (0x2120 sub 6), given to ``anchor``.
    """

    def __init__(self, node_id: int) -> None:
        self.cob_id = COB_VELOCITY_STREAM + node_id
        self._lock = threading.Lock()
        self._arrived = threading.Condition(self._lock)
        self._frames: list[bytes] = []
        self._recording = False
        self._first_counter: int | None = None
        self._last_counter = 0
        self._advance = 0  # ticks from the first frame to the newest one
        self._first_tick: int | None = None

    def on_message_received(self, msg: can.Message) -> None:
        if msg.arbitration_id != self.cob_id or msg.is_extended_id or len(msg.data) != 8:
            return
        counter = (msg.data[0] | (msg.data[1] << 8)) & (COUNTER_MODULO - 1)
        with self._lock:
            if not self._recording:
                return
            if self._first_counter is None:
                self._first_counter = counter
            else:
                self._advance += (counter - self._last_counter) % COUNTER_MODULO
            self._last_counter = counter
            self._frames.append(bytes(msg.data))
            self._arrived.notify_all()

    def start(self) -> None:
        with self._lock:
            self._frames = []
            self._recording = True
            self._first_counter = None
            self._advance = 0
            self._first_tick = None

    def anchor(self, tick: int) -> None:
        """The absolute tick of the stream's first sample (the drive's 0x2120 sub 6)."""
        with self._lock:
            self._first_tick = tick
            self._arrived.notify_all()

    def _latest(self) -> int:
        if self._first_counter is None or self._first_tick is None:
            return -1
        return _nearest_agreeing(self._first_tick, self._first_counter) + self._advance

    @property
    def latest_tick(self) -> int:
        with self._lock:
            return self._latest()

    def stop(self) -> np.ndarray:
        """Stop recording; the frames recorded, (n, 8) uint8, in arrival order."""
        with self._lock:
            self._recording = False
            frames, self._frames = self._frames, []
        if not frames:
            return np.zeros((0, 8), dtype=np.uint8)
        return np.frombuffer(b"".join(frames), dtype=np.uint8).reshape(-1, 8)

    def wait_for_tick(self, tick: int, stall_s: float) -> bool:
        """Block until a frame of tick >= `tick` arrived; False when the stream stalled: no frame for
        `stall_s` (a drive in real time, scaled or free-running keeps streaming; only a dead link stops)."""
        with self._lock:
            last_count, last_change = len(self._frames), time.monotonic()
            while self._latest() < tick:
                if len(self._frames) != last_count:
                    last_count, last_change = len(self._frames), time.monotonic()
                remaining = last_change + stall_s - time.monotonic()
                if remaining <= 0:
                    return False
                self._arrived.wait(min(remaining, 0.5))
            return True


def _nearest_agreeing(tick: int, counter: int) -> int:
    """The tick nearest `tick` whose counter (tick mod 2^14) is `counter` (robust to a lost first frame)."""
    delta = (counter - tick) % COUNTER_MODULO
    if delta > COUNTER_MODULO // 2:
        delta -= COUNTER_MODULO
    return tick + delta


def decode_capture(frames: np.ndarray, near_tick: int, decimation: int = 1) -> DecodedStream:
    """Decode captured frames to absolute ticks: the first frame's tick is the one nearest `near_tick`
    that agrees with its counter."""
    if frames.shape[0] == 0:
        raise ValueError("no stream frames were captured")
    counter = (int(frames[0, 0]) | (int(frames[0, 1]) << 8)) & (COUNTER_MODULO - 1)
    first_tick = _nearest_agreeing(near_tick, counter)
    return decode_frames(frames, STREAM_SCALE_VELOCITY, decimation=decimation, first_tick=first_tick)
