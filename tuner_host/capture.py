"""Capture of the drive's sample stream on the host: a python-can listener on the notifier thread.

Frames are only stored on arrival (bytes and arrival order); the tick of the newest frame is tracked
incrementally from the 14-bit counter so that the session can wait for a tick. A frame whose counter
does not continue the progression (a stray frame of another sender on the stream id) is left out and
counted (``CounterProgression``). Decoding to arrays is vectorised (``contract.stream.decode_frames``)
when the capture is taken.
"""

from __future__ import annotations

import threading
import time
from typing import TypeVar

import can
import numpy as np

from drive_emulator.contract.bus import COB_VELOCITY_STREAM
from drive_emulator.contract.stream import (
    COUNTER_MODULO,
    STREAM_SCALE_VELOCITY,
    DecodedStream,
    decode_frames,
)

T = TypeVar("T")


class CounterProgression:
    """Which frames continue a stream's 14-bit tick counter, frame by frame.

    A frame that advances the counter by more than `step` (the decimation) is held until the next
    frame tells: when the next one lies between the last accepted frame and the held one, the held
    frame did not belong to the progression (a stray frame on the stream id) and is left out;
    otherwise it was a real gap (lost samples) and is accepted. A frame that repeats the last
    accepted counter is left out too. So one stray frame costs nothing, and a real gap is never
    mistaken for one.

    Attributes
    ----------
    advance : int
        Ticks from the first accepted frame to the last accepted one.
    foreign : int
        Frames left out.
    """

    def __init__(self, step: int = 1) -> None:
        self.step = step
        self.advance = 0
        self.foreign = 0
        self._last: int | None = None
        self._held: int | None = None
        self._held_item: object = None

    @property
    def holding(self) -> bool:
        """A frame is held until the next one tells whether it belongs."""
        return self._held is not None

    def offer(self, counter: int) -> tuple[bool, bool]:
        """Feed the next frame's counter; returns (the held frame is accepted now, this frame is
        accepted now). A frame neither accepted nor left out is held."""
        if self._last is None:
            self._last = counter
            return False, True
        held_accepted = False
        if self._held is not None:
            to_held = (self._held - self._last) % COUNTER_MODULO
            if 0 < (counter - self._last) % COUNTER_MODULO < to_held:
                self.foreign += 1  # this frame continues from before the held one: that one was stray
            else:
                self.advance += to_held
                self._last = self._held
                held_accepted = True
            self._held = None
        step = (counter - self._last) % COUNTER_MODULO
        if step == 0:
            self.foreign += 1
            return held_accepted, False
        if step <= self.step:
            self.advance += step
            self._last = counter
            return held_accepted, True
        self._held = counter
        return held_accepted, False

    def keep(self, counter: int, item: T) -> list[T]:
        """``offer`` with the frames themselves: the items (`item` is this frame's) kept now, in order;
        a held frame's item is kept here until the next frame tells."""
        held_item, self._held_item = self._held_item, None
        held_accepted, accepted = self.offer(counter)
        kept = [held_item] if held_accepted else []
        if accepted:
            kept.append(item)
        elif self.holding:
            self._held_item = item
        return kept


class StreamCapture(can.Listener):
    """Collects node `node_id`'s velocity-stream frames (TPDO2) between ``start()`` and ``stop()``.

    The drive sends no stream frame after it answered the SDO write that disabled the stream, so a
    capture started after that answer holds frames of the new stream only; its first frame is the
    sample of the stream's start tick (0x2120 sub 6), given to ``anchor``. Frames that do not continue
    the counter's progression are left out; ``foreign`` counts them.
    """

    def __init__(self, node_id: int) -> None:
        self.cob_id = COB_VELOCITY_STREAM + node_id
        self._lock = threading.Lock()
        self._arrived = threading.Condition(self._lock)
        self._frames: list[bytes] = []
        self._recording = False
        self._first_counter: int | None = None
        self._progression = CounterProgression()
        self._first_tick: int | None = None
        self.foreign = 0
        """Frames of the last capture left out (they did not continue the counter's progression)."""

    def on_message_received(self, msg: can.Message) -> None:
        if msg.arbitration_id != self.cob_id or msg.is_extended_id or len(msg.data) != 8:
            return
        counter = (msg.data[0] | (msg.data[1] << 8)) & (COUNTER_MODULO - 1)
        with self._lock:
            if not self._recording:
                return
            if self._first_counter is None:
                self._first_counter = counter
            self._frames.extend(self._progression.keep(counter, bytes(msg.data)))
            self._arrived.notify_all()

    def start(self) -> None:
        with self._lock:
            self._frames = []
            self._recording = True
            self._first_counter = None
            self._progression = CounterProgression()
            self._first_tick = None
            self.foreign = 0

    def anchor(self, tick: int) -> None:
        """The absolute tick of the stream's first sample (the drive's 0x2120 sub 6)."""
        with self._lock:
            self._first_tick = tick
            self._arrived.notify_all()

    def _latest(self) -> int:
        if self._first_counter is None or self._first_tick is None:
            return -1
        return _nearest_agreeing(self._first_tick, self._first_counter) + self._progression.advance

    @property
    def latest_tick(self) -> int:
        with self._lock:
            return self._latest()

    def stop(self) -> np.ndarray:
        """Stop recording; the frames recorded, (n, 8) uint8, in arrival order (a last frame that
        jumped cannot be confirmed and is left out)."""
        with self._lock:
            self._recording = False
            frames, self._frames = self._frames, []
            self.foreign = self._progression.foreign + int(self._progression.holding)
        if not frames:
            return np.zeros((0, 8), dtype=np.uint8)
        return np.frombuffer(b"".join(frames), dtype=np.uint8).reshape(-1, 8)

    def _progress(self) -> int:
        """Frames of the stream kept or held so far: frames left out (another sender on the stream id)
        do not keep a stalled stream alive."""
        return len(self._frames) + self._progression.holding

    def wait_for_tick(self, tick: int, stall_s: float) -> bool:
        """Block until a frame of tick >= `tick` arrived; False when the stream stalled: no frame for
        `stall_s` (a drive in real time, scaled or free-running keeps streaming; only a dead link stops)."""
        with self._lock:
            last_count, last_change = self._progress(), time.monotonic()
            while self._latest() < tick:
                if self._progress() != last_count:
                    last_count, last_change = self._progress(), time.monotonic()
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
