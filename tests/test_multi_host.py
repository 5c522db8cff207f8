"""Several tuners on one bus: each has its own host id, a dead one's drive restores within its watchdog
time while another tuner goes on, and a second tuner on a drive in session is refused untouched."""

from __future__ import annotations

import contextlib
import json
import random
import signal
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Iterator
from contextlib import ExitStack, contextmanager
from pathlib import Path

import can
import canopen
import pytest
from conftest import PLANTS
from sessions import ENV, VELOCITY_ONLY, hub_and_drive

from drive_emulator.contract import bus
from drive_emulator.emulator import DriveEmulator
from tuner_host.client import DriveClient, wait_until
from tuner_host.session import TuneOptions, TuningError, TuningSession

WATCHDOG_S = TuneOptions().watchdog_ms / 1000
RESTORE_MARGIN_S = 2.5  # a loaded 2-core machine: the drive checks its watchdog between chunks


@contextmanager
def drives_on_one_bus(
    tmp_path: Path, plants: dict[int, str]
) -> Iterator[tuple[str, dict[int, DriveEmulator]]]:
    """Free-running emulated drives (node id -> plant name) on one virtual channel, one bus each."""
    channel = f"multi-{uuid.uuid4().hex}"
    with ExitStack() as stack:
        drives = {}
        for node, plant in plants.items():
            bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
            stack.callback(bus.shutdown)
            drive = DriveEmulator.from_plant_file(PLANTS / f"{plant}.toml", node, tmp_path / f"p{node}.json")
            drive.start(bus, pacing="free")
            stack.callback(drive.stop)
            drives[node] = drive
        yield channel, drives


@contextmanager
def host(channel: str) -> Iterator[canopen.Network]:
    """A tuner's own connection to the bus."""
    network = canopen.Network()
    network.connect(interface="virtual", channel=channel, receive_own_messages=True)
    try:
        yield network
    finally:
        network.disconnect()


class Tuner(threading.Thread):
    """A TuningSession (the velocity loop unless `options` name the loops) on its own network, in a
    thread; `report` or `error` when it ended."""

    def __init__(self, network: canopen.Network, node_id: int, **options) -> None:
        super().__init__(daemon=True)
        self.client = DriveClient(network, node_id)
        self.session = TuningSession(network, self.client, TuneOptions(**{"loops": VELOCITY_ONLY, **options}))
        self.report: dict | None = None
        self.error: BaseException | None = None

    def run(self) -> None:
        try:
            self.report = self.session.run()
        except BaseException as error:  # noqa: BLE001 - the test reads it
            self.error = error


def restored(drive: DriveEmulator, original: dict) -> bool:
    """Disabled with host_heartbeat_lost latched, not exciting, stream off, the original parameters."""
    status = drive.firmware.status()
    return (
        status.faults == ("host_heartbeat_lost",)
        and not status.exciting
        and not drive.node._stream_enabled
        and drive.firmware.params.as_dict(writable_only=True) == original
    )


def die(network: canopen.Network, client: DriveClient) -> None:
    """The tuner's process is gone: nothing more leaves its bus handle, its heartbeat thread ends."""

    def dead(*args, **kwargs):
        raise can.CanOperationError("the tuner is dead")

    network.send_message = dead
    client.stop_heartbeat()


def test_a_dead_tuners_drive_restores_while_another_tuner_runs(tmp_path):
    """Tuner B tunes node 2; tuner A (its id chosen after hearing B) tunes node 1 and dies 0.3 s into
    its measurement: node 1 is disabled, not exciting, its stream off, its original parameters back and
    host_heartbeat_lost latched within its watchdog time (plus a margin) while B still runs; B ends
    tuned."""
    with drives_on_one_bus(tmp_path, {1: "montech-belt", 2: "rigid-motor"}) as (channel, drives):
        original = drives[1].firmware.params.as_dict(writable_only=True)
        with host(channel) as network_b, host(channel) as network_a:
            tuner_b = Tuner(network_b, 2, periods=12)  # long measurements: B outlives A's restore
            tuner_b.start()
            assert wait_until(lambda: drives[2].firmware.exciting, 60, poll_s=0.005), "tuner B never measured"
            tuner_a = Tuner(network_a, 1)
            tuner_a.start()
            assert wait_until(lambda: drives[1].firmware.exciting, 60, poll_s=0.005), "tuner A never measured"
            time.sleep(0.3)
            die(network_a, tuner_a.client)
            died = time.monotonic()
            assert wait_until(
                lambda: restored(drives[1], original), WATCHDOG_S + RESTORE_MARGIN_S, poll_s=0.005
            ), (
                drives[1].firmware.status(),
                {
                    k: v
                    for k, v in drives[1].firmware.params.as_dict(writable_only=True).items()
                    if original[k] != v
                },
            )
            took = time.monotonic() - died
            assert tuner_b.is_alive(), "tuner B ended before node 1 restored"
            tuner_b.join(180)
            tuner_a.join(30)
        print(f"node 1 restored {took:.2f} s after its tuner died (watchdog {WATCHDOG_S:g} s)")
        assert tuner_b.error is None, tuner_b.error
        assert tuner_b.report["outcome"] == "tuned"
        a_id, b_id = tuner_a.client.host_node_id, tuner_b.client.host_node_id
        assert a_id != b_id and {a_id, b_id} <= set(range(0x40, 0x80))
        assert tuner_b.report["host_node_id"] == b_id
        # the dead tuner's rollback could send nothing: it does not claim what it could not check
        assert isinstance(tuner_a.error, TuningError)
        assert "drive disabled, excitation off" not in str(tuner_a.error)
        assert "did not answer" in str(tuner_a.error)


def test_a_killed_tuner_process_restores_its_drive_while_another_tuner_runs(tmp_path):
    """The same with processes on a python-can-remote hub (127.0.0.1): `drive-emulator run` with nodes
    1 and 2, `servo-tune tune --node-id 2` (B), then `servo-tune tune` on node 1 (A), SIGKILLed 0.3 s
    into its measurement; this test observes node 1 over SDO."""
    with hub_and_drive(tmp_path, {1: PLANTS / "montech-belt.toml", 2: PLANTS / "rigid-motor.toml"}) as url:
        network = canopen.Network()
        network.connect(interface="remote", channel=url)
        observer = DriveClient(network, 1)
        heard: set[int] = set()
        streaming = threading.Event()

        def on_frame(msg: can.Message) -> None:
            if 0x740 <= msg.arbitration_id <= 0x77F and len(msg.data) == 1:
                heard.add(msg.arbitration_id - 0x700)
            elif msg.arbitration_id == 0x281:
                streaming.set()

        network.notifier.add_listener(on_frame)
        tune = [sys.executable, "-m", "tuner_host", "tune", "--interface", "remote", "--channel", url]
        procs = []
        try:
            observer.wait_for_node(5.0)
            original = observer.read_all()
            tuner_b = subprocess.Popen(
                [*tune, "--node-id", "2", "--json"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=ENV
            )
            procs.append(tuner_b)
            assert wait_until(lambda: bool(heard), 60, 0.05), "tuner B's heartbeat never came"
            (b_id,) = heard
            tuner_a = subprocess.Popen(tune, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=ENV)
            procs.append(tuner_a)
            assert streaming.wait(90), "tuner A never measured"
            time.sleep(0.3)
            tuner_a.send_signal(signal.SIGKILL)
            died = time.monotonic()
            tuner_a.wait(10)

            def node1_restored() -> bool:
                with contextlib.suppress(canopen.SdoCommunicationError):
                    status = observer.status()
                    return (
                        status.faults == ("host_heartbeat_lost",)
                        and not observer.excitation_running()
                        and not observer.node.sdo["stream"]["enable"].raw
                    )
                return False

            # SDO polls over the hub are slow on a loaded machine: a wider margin than in-process
            assert wait_until(node1_restored, WATCHDOG_S + 2 * RESTORE_MARGIN_S, 0.05), observer.status()
            took = time.monotonic() - died
            assert tuner_b.poll() is None, "tuner B ended before node 1 restored"
            assert observer.read_all() == original
            assert not observer.session_open()
            out, err = tuner_b.communicate(timeout=300)
        finally:
            for proc in procs:
                if proc.poll() is None:
                    proc.kill()
                    proc.wait(10)
            network.notifier.remove_listener(on_frame)
            observer.close()
            network.disconnect()
    print(f"node 1 restored {took:.2f} s after its tuner was killed")
    assert tuner_b.returncode == 0, err.decode()
    report = json.loads(out)
    assert report["outcome"] == "tuned" and report["host_node_id"] == b_id


def _record_sent(network: canopen.Network) -> list[tuple[int, bytes]]:
    """Every frame `network` sends from now on, as (id, data)."""
    sent: list[tuple[int, bytes]] = []
    send = network.send_message

    def recording(can_id, data, remote=False):
        sent.append((can_id, bytes(data)))
        return send(can_id, data, remote)

    network.send_message = recording
    return sent


@pytest.mark.parametrize("first_ends", ["tuned", "rolled_back"])
def test_a_second_tuner_on_a_drive_in_session_is_refused_untouched(tmp_path, first_ends):
    """Tuner 1 measures node 1; tuner 2 on node 1 fails at once naming tuner 1's host id and sends
    nothing but SDO reads; tuner 1 then ends tuned with its result in the drive, or (a fault) rolls
    back to exactly the original values."""

    with drives_on_one_bus(tmp_path, {1: "montech-belt"}) as (channel, drives):
        firmware = drives[1].firmware
        original = firmware.params.as_dict(writable_only=True)
        with host(channel) as network_1, host(channel) as network_2:
            tuner_1 = Tuner(network_1, 1)
            tuner_1.start()
            assert wait_until(lambda: firmware.exciting, 60, poll_s=0.005), "tuner 1 never measured"
            sent = _record_sent(network_2)
            client_2 = DriveClient(network_2, 1)
            with pytest.raises(TuningError) as refused:
                TuningSession(network_2, client_2, TuneOptions()).run()
            client_2.close()
            assert tuner_1.is_alive() and firmware.exciting  # undisturbed
            if first_ends == "rolled_back":
                firmware.raise_fault(bus.FAULT_OVERSPEED)
            tuner_1.join(180)
    host_1 = tuner_1.client.host_node_id
    assert f"node 1 is in a commissioning session of host 0x{host_1:02X}; nothing was changed" in str(
        refused.value
    )
    # SDO upload requests (initiate 0x40, segments 0x60 / 0x70) to node 1 only: no write, no NMT
    # command, no heartbeat
    assert sent and {(can_id, data[0] >> 5) for can_id, data in sent} <= {(0x601, 2), (0x601, 3)}
    if first_ends == "tuned":
        assert tuner_1.error is None, tuner_1.error
        assert tuner_1.report["outcome"] == "tuned"
        assert firmware.get("velocity_loop.Kp") == pytest.approx(tuner_1.report["result"]["Kp"], rel=1e-6)
    else:
        assert isinstance(tuner_1.error, TuningError) and "fault" in str(tuner_1.error)
        assert firmware.params.as_dict(writable_only=True) == original
        assert not firmware.status().exciting


def test_a_tuner_refused_at_the_watchdog_leaves_the_other_session_alone(tmp_path):
    """Two tuners that both found node 1 free (the check passed before the other opened): the drive
    refuses the second one's watchdog write (its session is open), and that tuner's rollback neither
    disables the drive nor aborts the session; the first tuner ends tuned."""
    with drives_on_one_bus(tmp_path, {1: "montech-belt"}) as (channel, drives):
        firmware = drives[1].firmware
        with host(channel) as network_1, host(channel) as network_2:
            tuner_1 = Tuner(network_1, 1)
            tuner_1.start()
            assert wait_until(lambda: firmware.exciting, 60, poll_s=0.005), "tuner 1 never measured"
            client_2 = DriveClient(network_2, 1)
            client_2.check_no_session = lambda: None  # as if it had checked before tuner 1 opened
            with pytest.raises(TuningError) as refused:
                TuningSession(network_2, client_2, TuneOptions()).run()
            client_2.close()
            assert firmware.status().state == "enabled" and drives[1].node._session_snapshot is not None
            tuner_1.join(180)
    assert "watchdog" in str(refused.value) and "nothing was changed" in str(refused.value)
    assert tuner_1.error is None, tuner_1.error
    assert tuner_1.report["outcome"] == "tuned"


@contextmanager
def heartbeats(channel: str, node_ids: set[int], period_s: float = 0.02) -> Iterator[None]:
    """Other nodes' heartbeats on the bus (1 byte on 0x700 + id) from a thread."""
    bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    stop = threading.Event()

    def beat() -> None:
        while not stop.is_set():
            for node in sorted(node_ids):
                bus.send(can.Message(arbitration_id=0x700 + node, data=[5], is_extended_id=False))
            stop.wait(period_s)

    thread = threading.Thread(target=beat, daemon=True)
    thread.start()
    try:
        yield
    finally:
        stop.set()
        thread.join(2)
        bus.shutdown()


def test_the_host_id_is_chosen_free_and_never_the_target():
    """The automatic host id avoids every id heard (another tuner, other drives) and the target node;
    with every candidate taken it says so and points to --host-id."""
    from tuner_host.client import HOST_ID_RANGE, DriveError, choose_host_id

    channel = f"ids-{uuid.uuid4().hex}"
    rng = random.Random(1)
    with host(channel) as network:
        taken = set(HOST_ID_RANGE) - {0x55, 0x7F}
        with heartbeats(channel, taken):
            assert {choose_host_id(network, 127, 0.1, rng) for _ in range(5)} == {0x55}
            assert {choose_host_id(network, 0x55, 0.1, rng) for _ in range(5)} == {0x7F}
        with (
            heartbeats(channel, taken | {0x55}),
            pytest.raises(DriveError, match="no free host node id in 0x40..0x7F.*--host-id"),
        ):
            choose_host_id(network, 127, 0.1, rng)
        # nothing heard: spread over the range (two tuners started together rarely collide)
        assert len({choose_host_id(network, 127, 0.01, rng) for _ in range(20)}) > 10


def test_a_host_id_equal_to_the_node_or_out_of_range_is_refused():
    from tuner_host.client import check_node_id

    network = canopen.Network()
    with pytest.raises(ValueError, match="must differ from the drive's node id"):
        DriveClient(network, 5, host_node_id=5)
    for bad in (0, 128, -1):
        with pytest.raises(ValueError, match=r"1\.\.127"):
            check_node_id(bad)
        with pytest.raises(ValueError, match=r"1\.\.127"):
            DriveClient(network, bad)


def test_the_sdo_client_takes_only_the_answer_to_its_own_request():
    """Another client's answer and abort on the shared SDO channel (0x581) arrive before the answer to
    this client's read of 0x1000: they are skipped, the read returns its own value; an abort that
    names the object read is this client's and raises."""
    channel = f"sdo-{uuid.uuid4().hex}"
    server = can.Bus(interface="virtual", channel=channel)
    abort_ours = threading.Event()

    def answer(msg: can.Message) -> None:
        if msg.arbitration_id != 0x601 or msg.data[0] != 0x40:
            return
        index = bytes(msg.data[1:4])

        def send(data: bytes) -> None:
            server.send(can.Message(arbitration_id=0x581, data=data, is_extended_id=False))

        send(b"\x80\x16\x10\x01\x22\x00\x00\x08")  # another client's refused 0x1016 write
        send(b"\x4f\x00\x21\x02\x01\x00\x00\x00")  # another client's read of 0x2100 sub 2
        if abort_ours.is_set():
            send(b"\x80" + index + b"\x00\x00\x02\x06")  # object does not exist
        else:
            send(b"\x43" + index + (0x00020192).to_bytes(4, "little"))

    notifier = can.Notifier(server, [answer])
    try:
        with host(channel) as network:
            client = DriveClient(network, 1)
            assert int.from_bytes(client.node.sdo.upload(0x1000, 0), "little") == 0x00020192
            abort_ours.set()
            with pytest.raises(canopen.SdoAbortedError) as aborted:
                client.node.sdo.upload(0x1000, 0)
            assert aborted.value.code == 0x06020000
            client.close()
    finally:
        notifier.stop()
        server.shutdown()
