"""The embeddable drive: firmware + CANopen node on any python-can bus, in a thread of its own.

>>> bus = can.Bus(interface="virtual", channel="demo")
>>> drive = DriveEmulator.from_plant_file("plants/montech-belt.toml", node_id=1)
>>> with drive.start(bus, pacing="free"):
...     ...  # talk to node 1 over another handle of the "demo" bus

Several axes share one bus and one firmware thread through ``EmulatorRack`` (one python-can notifier
per bus: two would split the received frames between them). The firmware thread runs the fixed steps in
chunks under the chosen pacing and serves the CAN nodes between chunks; python-can's notifier thread only
handles received frames, which reach the firmware through its lock, between two velocity ticks.
"""

from __future__ import annotations

import os
import threading
from pathlib import Path

import can

from .contract.plant import load_plant
from .firmware import Firmware
from .node import DriveNetwork, DriveNode
from .pacing import Pacer, PacingStats, parse_pacing

FREE_RUNNING_CHUNK_TICKS = 40  # 10 ms of drive time between CAN services when free-running
PACED_CHUNK_TICKS = 4  # 1 ms in real time


class DriveEmulator:
    """One emulated axis: a `firmware` that becomes CANopen node `node_id` once started."""

    def __init__(
        self, firmware: Firmware, node_id: int = 1, param_file: str | os.PathLike | None = None
    ) -> None:
        if not 1 <= node_id <= 127:
            raise ValueError(f"node id {node_id} is out of range [1, 127]")
        self.firmware = firmware
        self.node_id = node_id
        self.param_file = Path(param_file) if param_file is not None else None
        self.node: DriveNode | None = None
        self._rack: EmulatorRack | None = None

    @classmethod
    def from_plant_file(
        cls,
        path: str | os.PathLike,
        node_id: int = 1,
        param_file: str | os.PathLike | None = None,
        seed: int = 1,
    ) -> DriveEmulator:
        """A drive on the plant of `path`; `param_file` (0x1010 store) defaults to
        ``<plant>.node<id>.params.json`` beside the plant file."""
        plant = load_plant(path)
        if param_file is None:
            param_file = Path(path).with_name(f"{Path(path).stem}.node{node_id}.params.json")
        return cls(Firmware(plant, seed=seed), node_id, param_file)

    def start(self, bus: can.BusABC, pacing: str | float = "realtime", bitrate: float = 1e6) -> DriveEmulator:
        """Boot the node on `bus` and run the firmware in its own thread; returns at once."""
        self._rack = EmulatorRack([self])
        self._rack.start(bus, pacing, bitrate)
        return self

    def stop(self) -> None:
        """Stop the firmware thread, disable the drive, send the last heartbeat, leave the bus."""
        if self._rack is not None:
            self._rack.stop()
            self._rack = None

    def __enter__(self) -> DriveEmulator:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def pacing_stats(self) -> PacingStats | None:
        return self._rack.pacing_stats if self._rack is not None else None


class EmulatorRack:
    """Several axes (distinct node ids) on one bus, stepped together by one firmware thread."""

    def __init__(self, axes: list[DriveEmulator]) -> None:
        ids = [axis.node_id for axis in axes]
        if len(set(ids)) != len(ids):
            raise ValueError(f"node ids must be distinct (got {ids})")
        self.axes = axes
        self.network: DriveNetwork | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._pacer: Pacer | None = None
        self.error: BaseException | None = None

    def start(self, bus: can.BusABC, pacing: str | float = "realtime", bitrate: float = 1e6) -> EmulatorRack:
        scale = parse_pacing(pacing)
        for axis in self.axes:
            axis.firmware.prepare()
        network = DriveNetwork(bus, bitrate)
        network.connect()  # the bus is given: this only starts the notifier
        self.network = network
        for axis in self.axes:
            axis.node = DriveNode(axis.firmware, axis.node_id, network, axis.param_file)
        for axis in self.axes:
            axis.node.boot()
        chunk = FREE_RUNNING_CHUNK_TICKS if scale is None else PACED_CHUNK_TICKS
        self._pacer = Pacer(scale, chunk_ticks=chunk)
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="drive-firmware", daemon=True)
        self._thread.start()
        return self

    def _run(self) -> None:
        assert self._pacer is not None

        def step(n: int) -> None:
            for axis in self.axes:
                axis.firmware.run(n)

        def serve() -> None:
            for axis in self.axes:
                axis.node.service()

        try:
            self._pacer.run(step, stop=self._stop, between_chunks=serve)
        except BaseException as error:  # noqa: BLE001 - reported by stop(); the drive disables itself
            self.error = error
            for axis in self.axes:
                axis.firmware.disable()

    @property
    def pacing_stats(self) -> PacingStats | None:
        return self._pacer.stats() if self._pacer is not None else None

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=10)
            self._thread = None
        for axis in self.axes:
            if axis.node is not None:
                axis.node.shutdown()
                axis.node = None
        if self.network is not None and self.network.notifier is not None:
            # the bus belongs to the caller: not shut down here. Wait for the receive thread to end, so
            # that it is not inside recv() when the caller shuts the bus down
            self.network.notifier.stop(10 * DriveNetwork.NOTIFIER_CYCLE)
        self.network = None
