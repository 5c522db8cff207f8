"""The emulated drive as a python-can interface, ``servostar_emu`` (entry point group ``can.interface``).

>>> bus = can.Bus(interface="servostar_emu", channel="montech-belt")  # node 1, real time
>>> bus = can.Bus(interface="servostar_emu", channel="1:montech-belt,2:plants/rigid-motor.toml")

Any python-can program opens a bus with a drive on it: ``python -m can.viewer -i servostar_emu -c
montech-belt``, ``cantools monitor -i servostar_emu -c montech-belt dbc/servostar-emu.dbc``, a canopen
``Network.connect(interface="servostar_emu", channel=...)``, the tuner (``servo-tune tune --interface
servostar_emu --channel montech-belt``). No vcan and no hub: the bus is a private python-can ``virtual``
channel with two handles, one for an ``EmulatorRack`` of the channel's axes (its firmware thread), one
that this bus is.
"""

from __future__ import annotations

import os
import re
import shutil
import tempfile
import uuid
from pathlib import Path
from typing import TYPE_CHECKING, Any

import can
from can.interfaces.virtual import VirtualBus

from . import emulator_missing
from .contract.resources import packaged_plants, plant_file

if TYPE_CHECKING:
    from .emulator import EmulatorRack

INTERFACE_NAME = "servostar_emu"
"""The name python-can knows this interface by (``pyproject.toml``: the ``can.interface`` entry point)."""
DEFAULT_BITRATE = 1_000_000
"""Bit rate the drive keeps its transmissions to when the caller gives none, bit/s."""
_AXIS = re.compile(r"(\d+):(.+)")  # "ID:PLANT", one axis of a channel


def parse_channel(channel: str | None, node_id: int = 1) -> list[tuple[int, str]]:
    """The axes a channel names, as (node id, plant spec) pairs.

    ``None`` or ``""``: the CLI's default packaged plant at `node_id`; ``PLANT`` (a plant file or a
    packaged plant's name): that plant at `node_id`; ``ID:PLANT,ID:PLANT,...``: one axis each.

    Raises
    ------
    ValueError
        An item of a several-axis channel without its ``ID:``, or `node_id` given with ``ID:`` items.
    """
    from .cli import DEFAULT_PLANT

    text = "" if channel is None else str(channel).strip()
    if not text:
        return [(node_id, DEFAULT_PLANT)]
    items = [item.strip() for item in text.split(",")]
    matches = [_AXIS.fullmatch(item) for item in items]
    if len(items) == 1 and matches[0] is None:
        return [(node_id, items[0])]
    if not all(matches):
        raise ValueError(
            f"channel {text!r}: a channel of several axes is ID:PLANT,ID:PLANT,... "
            "(e.g. 1:montech-belt,2:rigid-motor); a channel of one axis is PLANT"
        )
    if node_id != 1:
        raise ValueError(f"channel {text!r} names its node ids: node_id={node_id} is not used with it")
    return [(int(m.group(1)), m.group(2).strip()) for m in matches if m is not None]


class EmulatorBus(can.BusABC):
    """A python-can bus with emulated drives on it, ``can.Bus(interface="servostar_emu", channel=...)``.

    Parameters
    ----------
    channel : str | None
        The plants and node ids (``parse_channel``): a plant file or a packaged plant's name
        (``montech-belt``, ``rigid-motor``, ...) for one axis at `node_id`, or
        ``ID:PLANT,ID:PLANT,...`` for several; None: ``montech-belt`` at `node_id`.
    node_id : int
        Node id 1..127 of a single-axis channel.
    pacing : str | float
        ``"realtime"`` (default, as a drive on a real bus), ``"free"`` (as fast as the CPU allows) or a
        factor of real time in (0, 100].
    bitrate : float | None
        Bit rate, bit/s, the drive's transmissions keep to (default 1 Mbit/s).
    param_dir : str | os.PathLike | None
        Folder of the axes' parameter files (0x1010 store, ``<plant>.node<id>.params.json``, loaded at
        boot when present). Default: a folder in the temporary directory, made by the first store and
        removed by ``shutdown``, so that a viewer or a test run leaves no file behind and nothing is
        written into an installed package; the stored parameters then last as long as the bus.
    receive_own_messages : bool
        Also receive the frames this handle sends (python-can's meaning).
    rx_queue_size : int
        Bound of this handle's receive queue, frames (0: unbounded; python-can ``virtual``'s meaning).
    can_filters
        python-can's receive filters (applied by this handle).

    Other python-can keywords (``single_handle``, ``fd``, ``timing`` ... that ``can.cli`` passes) are
    accepted and not used.

    Raises
    ------
    can.CanInterfaceNotImplementedError
        numba (the ``emulator`` extra) is not installed; the message says how to install it.
    can.CanInitializationError
        A bad channel (an unknown plant: the message names it and the packaged plants; a malformed plant
        file; repeated node ids), node id, pacing or bit rate. Nothing is left open.
    """

    def __init__(
        self,
        channel: str | None = None,
        node_id: int = 1,
        pacing: str | float = "realtime",
        bitrate: float | None = None,
        param_dir: str | os.PathLike | None = None,
        receive_own_messages: bool = False,
        rx_queue_size: int = 0,
        can_filters: can.typechecking.CanFilters | None = None,
        **kwargs: Any,
    ) -> None:
        missing = emulator_missing()
        if missing is not None:
            raise can.CanInterfaceNotImplementedError(f"{INTERFACE_NAME}: {missing}")
        from .emulator import DriveEmulator, EmulatorRack
        from .pacing import parse_pacing

        self.channel = channel
        self.rack: EmulatorRack | None = None
        """The axes on this bus (``EmulatorRack``; ``rack.axes[i].firmware`` is a drive's firmware)."""
        self._drive_bus: can.BusABC | None = None
        self._user_bus: can.BusABC | None = None
        self._temporary_dir: Path | None = None
        try:
            # everything that can be refused is checked before a channel or a thread is opened
            bitrate_bps = DEFAULT_BITRATE if bitrate is None else float(bitrate)
            if not bitrate_bps > 0.0:
                raise ValueError(f"bitrate must be > 0 bit/s (got {bitrate!r})")
            parse_pacing(pacing)
            axes_spec = parse_channel(channel, int(node_id))
            # one id for the private channel and the temporary parameter folder (made by the first store)
            private = f"{INTERFACE_NAME}-{uuid.uuid4().hex}"
            if param_dir is None:
                self._temporary_dir = folder = Path(tempfile.gettempdir()) / private
            else:
                folder = Path(param_dir)
            axes = [
                DriveEmulator.from_plant_file(
                    plant_file(spec), axis_id, folder / f"{Path(spec).stem}.node{axis_id}.params.json"
                )
                for axis_id, spec in axes_spec
            ]
            self.rack = EmulatorRack(axes)
            # a channel of its own per bus: two buses in one process never see each other; the class, not
            # can.Bus: no configuration file or CAN_* variable reaches these handles
            self._drive_bus = VirtualBus(channel=private, receive_own_messages=False)
            self._user_bus = VirtualBus(
                channel=private,
                receive_own_messages=receive_own_messages,
                rx_queue_size=rx_queue_size,
            )
            self.rack.start(self._drive_bus, pacing, bitrate_bps)
        except ValueError as error:  # PlantFileError too: what the caller gave is refused
            self._release()
            raise can.CanInitializationError(f"{INTERFACE_NAME}: {error}") from None
        except BaseException:
            self._release()
            raise
        ids = ", ".join(f"{axis_id} {Path(spec).stem}" for axis_id, spec in axes_spec)
        self.channel_info = f"{INTERFACE_NAME}: node {ids}, pacing {pacing}"
        super().__init__(channel, can_filters=can_filters, **kwargs)  # last: marks the bus open

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        assert self._user_bus is not None
        self._user_bus.send(msg, timeout)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        assert self._user_bus is not None
        message = self._user_bus.recv(timeout)
        if message is not None:
            message.channel = self.channel  # the user's channel, not the private one
        return message, False  # not filtered here: BusABC applies can_filters

    def shutdown(self) -> None:
        """Stop the drives (disabled, a last heartbeat sent), close both handles, remove the temporary
        parameter folder. Safe to call more than once."""
        if self._is_shutdown:
            return
        super().shutdown()  # first: periodic tasks send through this handle
        self._release()

    def _release(self) -> None:
        """Undo whatever ``__init__`` got to, in reverse order (each part once)."""
        try:
            if self.rack is not None:
                self.rack.stop()
        finally:
            # kept: a send or recv after shutdown gets the closed handle's CanOperationError
            for handle in (self._drive_bus, self._user_bus):
                if handle is not None:
                    handle.shutdown()
            if self._temporary_dir is not None:
                shutil.rmtree(self._temporary_dir, ignore_errors=True)
                self._temporary_dir = None

    @staticmethod
    def _detect_available_configs() -> list[can.typechecking.AutoDetectedConfig]:
        """One channel per packaged plant (``can.detect_available_configs("servostar_emu")``)."""
        return [{"interface": INTERFACE_NAME, "channel": name} for name in packaged_plants()]
