"""The CiA 402 fault reaction (0x605E, ``limits.fault_reaction``): a supervision fault brakes on a ramp to
standstill before the power stage goes off; every other fault coasts at once.

The expected values are closed forms written out here, not read from the code: the braking distance of
a ramp from v to 0 at a is v^2 / (2 a); the motor trails the ramp by about the velocity loop's time
constant tau = J / (Kp kt) (a P loop on an inertia), so it stops within v^2 / (2 a) + v (tau + 2 Ts_v)
(two ticks: the fault's tick and the current reference's one-tick delay) and not short of
v^2 / (2 a) - v Ts_v (it cannot brake harder than the ramp it follows, one tick of ramp aside). The ramp
itself is max(|v_fault| - a Ts_v k, 0) at the k-th reaction tick. The drive-level tests step the firmware;
the CAN tests talk to a stepped drive node over SDO with a stock canopen BaseNode402 (the ``axis`` fixture
of conftest.py), so drive time is deterministic.
"""

from __future__ import annotations

import json
import time

import numpy as np
import pytest
from conftest import Axis, plant_named

from drive_emulator.contract import bus
from drive_emulator.contract.plant import Plant
from drive_emulator.contract.timing import TS_V
from drive_emulator.firmware import CommandError, DriveStatus, Firmware
from drive_emulator.recorder import RecordedSignals

RIGID = plant_named("rigid-motor")  # J 1.5e-4 kg m^2, kt 0.9 Nm/A, i_max 15 A: up to 90000 rad/s^2
STIFF = {"velocity_loop.Kp": 0.15, "velocity_loop.Tn": 0.01}  # tau = J / (Kp kt) = 1.1 ms on RIGID
A_QS = 500.0  # quick-stop deceleration of the tests, rad/s^2 (not the default 1000)
V0 = 20.0  # rad/s
STANDSTILL_RAD_S = 0.5  # statusword "speed 0" (cia402), what the reaction waits for
SW_MASK = 0x4F
SW_FAULT_REACTION_ACTIVE = 0x0F
SW_FAULT = 0x08
SW_SWITCH_ON_DISABLED = 0x40
EMCY_HEARTBEAT = 0x8130
ABORT_INVALID_VALUE = 0x0609_0030  # CiA 301 SDO abort: invalid value for parameter


def loop_lag_s(plant: Plant, kp: float) -> float:
    """tau = J_total / (Kp kt): how long a P velocity loop trails a ramp, s."""
    return plant.total_inertia / (kp * plant.motor.kt)


def braking_bounds(v: float, a: float, tau: float) -> tuple[float, float]:
    """(shortest, longest) stopping distance, rad, from |v| on a ramp of a, the loop trailing by tau."""
    ideal = v * v / (2.0 * a)
    return ideal - abs(v) * TS_V, ideal + abs(v) * (tau + 2.0 * TS_V)


def excursion(theta: np.ndarray, start_rad: float, velocity: float) -> float:
    """How far the motor got beyond `start_rad` in the direction of `velocity`, rad (the farthest
    point: a loop that overshoots comes back a little before it stands still)."""
    return float(np.max(np.sign(velocity) * (theta - start_rad)))


class Events:
    def __init__(self) -> None:
        self.calls: list[tuple[str, DriveStatus]] = []

    def __call__(self, event: str, status: DriveStatus) -> None:
        self.calls.append((event, status))

    def names(self) -> list[str]:
        return [event for event, _ in self.calls]

    def of(self, name: str) -> list[DriveStatus]:
        return [status for event, status in self.calls if event == name]


def run_until(fw: Firmware, predicate, seconds: float, chunk: int = 4) -> None:
    for _ in range(round(seconds / TS_V / chunk)):
        if predicate():
            return
        fw.run(chunk)
    assert predicate(), f"not within {seconds} s of drive time: {fw.status()}"


def drive(settings: dict | None = None, plant: Plant = RIGID) -> tuple[Firmware, Events]:
    fw = Firmware(plant, recorder_capacity=1 << 16)
    fw.set_parameters(STIFF | {"profile.quick_stop_deceleration": A_QS} | (settings or {}))
    events = Events()
    fw.add_listener(events)
    return fw, events


def travel_window_fault_at_speed(fw: Firmware, events: Events, half_rad: float = 5.0) -> DriveStatus:
    """Velocity mode at V0 into the travel window's edge: the status of the tick the fault latched."""
    fw.set_parameter("limits.travel_window", half_rad)
    fw.set_travel_window(0.0)
    fw.command_velocity(V0)
    fw.enable()
    run_until(fw, lambda: bool(events.of("fault")), seconds=1.0)
    [at_fault] = events.of("fault")
    assert at_fault.faults == ("travel_window",)
    assert at_fault.velocity == pytest.approx(V0, abs=0.5)  # at speed
    return at_fault


def assert_braked_and_disabled(fw: Firmware, events: Events, at_fault: DriveStatus, a: float, tau: float):
    """The reaction ran from the fault's tick: the ramp, the stopping distance, standstill, power off."""
    assert at_fault.state == "fault_reaction"
    start = fw.recorder.written - (fw.status().tick - at_fault.tick)  # the first reaction tick's sample
    run_until(fw, lambda: bool(events.of("fault_reaction_end")), seconds=2.0)
    [at_end] = events.of("fault_reaction_end")
    assert at_end.state == "fault" and at_end.faults == at_fault.faults
    rec = fw.recorder.snapshot(fw.recorder.written - start)
    # the velocity command of the reaction: the ramp from the fault's velocity estimate down to 0
    k = np.arange(1, rec.r.size + 1)
    ramp = np.sign(at_fault.velocity) * np.maximum(abs(at_fault.velocity) - a * TS_V * k, 0.0)
    reacting = rec.tick < at_end.tick - 1
    np.testing.assert_allclose(rec.r[reacting], ramp[reacting], atol=1e-9)
    shortest, longest = braking_bounds(at_fault.velocity, a, tau)
    distance = excursion(rec.theta, at_fault.position, at_fault.velocity)
    assert shortest <= distance <= longest, (shortest, distance, longest)
    assert abs(at_end.velocity) < STANDSTILL_RAD_S  # disabled only at standstill
    # then the power stage is off for good
    fw.run(400)
    after = fw.recorder.snapshot(400)
    assert np.all(after.i_cmd == 0.0) and fw.plant_state()[0] == 0.0
    assert fw.status().state == "fault" and fw.status().faults == at_fault.faults
    assert abs(fw.status().position - at_end.position) < STANDSTILL_RAD_S * 0.1 + 0.01  # no run-away
    return at_end


# ------------------------------------------------------------------------------------ braking faults
def test_travel_window_fault_brakes_on_the_quick_stop_ramp_then_disables() -> None:
    fw, events = drive()
    assert fw.get("limits.fault_reaction") == "quick_stop_ramp"  # the default (0x605E = 2)
    at_fault = travel_window_fault_at_speed(fw, events)
    # during the reaction: enabling and clearing are refused and change nothing
    fw.run(8)
    assert fw.status().state == "fault_reaction"
    with pytest.raises(CommandError, match="fault latched"):
        fw.enable()
    with pytest.raises(CommandError, match="fault reaction"):
        fw.clear_faults()
    fw.disable()  # does not cut the reaction short
    assert fw.status().state == "fault_reaction" and fw.status().faults == ("travel_window",)
    assert_braked_and_disabled(fw, events, at_fault, A_QS, loop_lag_s(RIGID, STIFF["velocity_loop.Kp"]))
    assert events.names() == ["fault", "fault_reaction_end"]
    fw.clear_faults()  # in fault: allowed
    assert fw.status().state == "disabled" and fw.status().faults == ()


def test_slow_down_ramp_brakes_with_the_profile_deceleration() -> None:
    """0x605E = 1: the slow-down ramp is the profile deceleration (0x6084)."""
    fw, events = drive({"limits.fault_reaction": "slow_down_ramp", "profile.deceleration": 200.0})
    at_fault = travel_window_fault_at_speed(fw, events)
    assert_braked_and_disabled(fw, events, at_fault, 200.0, loop_lag_s(RIGID, STIFF["velocity_loop.Kp"]))


def test_following_error_fault_at_speed_brakes_then_disables() -> None:
    """A pp move cruising at V0 without velocity feedforward trails by V0 / Kv = 0.2 rad; narrowing the
    following-error window to 0.1 rad then trips the fault at cruise speed."""
    fw, events = drive(
        {
            "position_loop.Kv": 100.0,
            "position_loop.kff_v": 0.0,
            "profile.velocity": V0,
            "profile.acceleration": 2000.0,
        }
    )
    fw.enable()
    fw.set_control_mode("position")
    fw.move_to(200.0)
    fw.run_for(0.1)  # at cruise
    assert fw.status().velocity == pytest.approx(V0, abs=0.5) and not events.calls
    fw.set_parameters({"position_loop.following_error_window": 0.1})
    run_until(fw, lambda: bool(events.of("fault")), seconds=0.2)
    [at_fault] = events.of("fault")
    assert at_fault.faults == ("following_error",) and at_fault.velocity == pytest.approx(V0, abs=0.5)
    assert_braked_and_disabled(fw, events, at_fault, A_QS, loop_lag_s(RIGID, STIFF["velocity_loop.Kp"]))


def test_host_heartbeat_loss_from_outside_the_loop_brakes_from_the_last_velocity() -> None:
    fw, events = drive()
    fw.command_velocity(V0)
    fw.enable()
    fw.run_for(0.1)
    fw.raise_fault(bus.FAULT_HOST_HEARTBEAT)  # the node's watchdog, between two ticks
    [at_fault] = events.of("fault")
    assert at_fault.faults == ("host_heartbeat_lost",) and at_fault.velocity == pytest.approx(V0, abs=0.5)
    assert_braked_and_disabled(fw, events, at_fault, A_QS, loop_lag_s(RIGID, STIFF["velocity_loop.Kp"]))


# ------------------------------------------------------------------------------------ brake supervision
# The rules of README "Fault reaction", restated here: the envelope is the ramp of RAMP_MONITOR_DELAY_S
# earlier (the ramp's start velocity before that) plus max(10 % of it, 2 rad/s); a tick with |v| above
# it counts up, one within it counts down (not below 0); at RAMP_DEVIATION_S net the power stage goes
# off. The whole reaction lasts at most REACTION_MAX_S from the fault's tick.
RAMP_MONITOR_DELAY_S = 0.02
RAMP_DEVIATION_S = 0.005
REACTION_MAX_S = 2.0
MONTECH = plant_named("montech-belt")


def reaction_ticks(fw: Firmware, at_fault: DriveStatus, at_end: DriveStatus) -> tuple[RecordedSignals, int]:
    """The recorded samples of the reaction's ticks 1 .. n (the fault latched in tick 0; the power stage
    went off in tick n = at_end.tick - at_fault.tick)."""
    n = at_end.tick - at_fault.tick
    rec = fw.recorder.snapshot(fw.status().tick - (at_fault.tick - 1))  # from the fault's tick on
    assert rec.tick[0] == at_fault.tick - 1 and rec.tick[n] == at_end.tick - 1
    return rec, n


def test_a_motor_that_does_not_follow_the_ramp_is_let_go_within_the_deviation_time() -> None:
    """montech-belt at V0 with a stable loop (Kp 0.1); then Kp 0.6 (the belt's resonance goes unstable)
    and a travel-window fault: the motor oscillates away from the ramp and the power stage goes off
    when |v| has been outside the envelope 5 ms net, not after the 1 s standstill time-out."""
    fw, events = drive({"velocity_loop.Kp": 0.1, "velocity_loop.Tn": 0.02}, plant=MONTECH)
    fw.command_velocity(V0)
    fw.enable()
    fw.run_for(0.3)
    fw.set_parameters({"velocity_loop.Kp": 0.6, "velocity_loop.Tn": 0.01})
    fw.set_parameter("limits.travel_window", 0.01)
    fw.set_travel_window(fw.status().position - 1.0)  # left at once
    run_until(fw, lambda: bool(events.of("fault_reaction_end")), seconds=1.0)
    [at_fault] = events.of("fault")
    [at_end] = events.of("fault_reaction_end")
    assert at_fault.faults == ("travel_window",) and at_fault.velocity == pytest.approx(V0, abs=0.5)
    rec, n = reaction_ticks(fw, at_fault, at_end)
    v0 = abs(at_fault.velocity)
    ramp = np.abs(rec.w_ref[: n + 1])  # the recorded ramp; [0] is the fault's tick
    np.testing.assert_allclose(ramp[1:], np.maximum(v0 - A_QS * TS_V * np.arange(1, n + 1), 0.0), atol=1e-9)
    delay = round(RAMP_MONITOR_DELAY_S / TS_V)
    envelope = np.array([ramp[j - delay] if j > delay else v0 for j in range(n + 1)]) + max(0.1 * v0, 2.0)
    outside = np.abs(rec.v[: n + 1]) > envelope
    count, trip = 0, None
    for j in range(1, n + 1):
        count = count + 1 if outside[j] else max(count - 1, 0)
        if count >= round(RAMP_DEVIATION_S / TS_V):
            trip = j
            break
    assert trip == n, (trip, n)  # off in the tick the deviation time was reached, not later, not sooner
    first_out = int(np.argmax(outside[1:])) + 1
    assert (n - first_out) * TS_V >= RAMP_DEVIATION_S  # not on the first excursion
    assert n * TS_V < 0.05  # far sooner than the 1 s time-out (unsupervised: still at 42 rad/s after 1 s)
    assert np.max(np.abs(rec.v[: n + 1])) > 2.0 * V0  # it really did not follow the ramp
    assert at_end.state == "fault" and at_end.faults == ("travel_window",)
    fw.run(400)
    assert np.all(fw.recorder.snapshot(400).i_cmd == 0.0) and fw.plant_state()[0] == 0.0


def test_a_ramp_too_slow_to_end_in_time_is_cut_at_the_reaction_time_cap() -> None:
    """0.1 rad/s^2 from 20 rad/s would brake for 200 s: the power stage goes off REACTION_MAX_S after the
    fault's tick (the motor followed the ramp all along: no deviation) and the motor coasts on."""
    fw, events = drive({"profile.quick_stop_deceleration": 0.1})
    at_fault = travel_window_fault_at_speed(fw, events)
    run_until(fw, lambda: bool(events.of("fault_reaction_end")), seconds=REACTION_MAX_S + 0.1, chunk=400)
    [at_end] = events.of("fault_reaction_end")
    rec, n = reaction_ticks(fw, at_fault, at_end)
    assert n == round(REACTION_MAX_S / TS_V)
    assert at_end.state == "fault"
    assert at_end.velocity == pytest.approx(at_fault.velocity - 0.1 * REACTION_MAX_S, abs=0.1)
    assert np.all(np.abs(rec.v[1 : n + 1] - rec.w_ref[1 : n + 1]) < 0.5)  # it followed the ramp
    w = fw.plant_state()[2]
    fw.run(400)
    assert np.all(fw.recorder.snapshot(400).i_cmd == 0.0) and fw.plant_state()[2] == w  # coasts


def test_a_drive_whose_ticks_stop_switches_a_running_reaction_off() -> None:
    """``power_off`` (the rack's thread ends, the node leaves the bus): no tick would end the reaction,
    so it ends at once in the fault state with the power stage off; ``disable`` leaves it running."""
    fw, events = drive({"profile.quick_stop_deceleration": 0.1})
    travel_window_fault_at_speed(fw, events)
    fw.run(40)
    fw.disable()
    assert fw.status().state == "fault_reaction"
    fw.power_off()
    assert fw.status().state == "fault" and "travel_window" in fw.status().faults
    w = fw.plant_state()[2]
    fw.run(400)
    assert np.all(fw.recorder.snapshot(400).i_cmd == 0.0) and fw.plant_state()[2] == w  # coasts


# ------------------------------------------------------------------------------------ coasting faults
def coasts_at_once(fw: Firmware, events: Events, fault: str) -> None:
    """The fault switched the power stage off in its own tick: the motor (no friction) keeps its speed."""
    [at_fault] = events.of("fault")
    assert at_fault.state == "fault" and fault in at_fault.faults
    w = fw.plant_state()[2]
    fw.run_for(0.5)
    assert np.all(fw.recorder.snapshot(2000).i_cmd == 0.0)
    assert fw.plant_state()[2] == w  # nothing brakes it
    assert abs(fw.status().position - at_fault.position) == pytest.approx(abs(w) * 0.5, rel=0.01)
    assert "fault_reaction_end" not in events.names()


def test_coast_option_switches_off_at_once_as_before() -> None:
    fw, events = drive({"limits.fault_reaction": "coast"})
    travel_window_fault_at_speed(fw, events)
    coasts_at_once(fw, events, "travel_window")


def test_current_clamp_fault_coasts_even_with_the_quick_stop_reaction() -> None:
    """A current-loop / power-stage fault cannot brake: 1 A against a 300 rad/s command clamps for
    longer than limits.clamp_time_s while the motor runs up (to ~60 rad/s in 10 ms)."""
    fw, events = drive({"limits.current": 1.0, "limits.clamp_time_s": 0.01})
    fw.command_velocity(300.0)
    fw.enable()
    run_until(fw, lambda: bool(events.of("fault")), seconds=0.1)
    assert fw.plant_state()[2] > 10.0  # at speed
    coasts_at_once(fw, events, "current_clamp_time")


def test_overspeed_during_the_reaction_switches_off_at_once() -> None:
    """A second fault that cannot brake ends the reaction: the power stage goes off in its tick."""
    fw, events = drive({"profile.quick_stop_deceleration": 50.0})  # 0.4 s to brake from 20 rad/s
    travel_window_fault_at_speed(fw, events)
    fw.run_for(0.05)
    assert fw.status().state == "fault_reaction" and fw.status().velocity > 15.0
    fw.set_parameter("limits.overspeed", 10.0)
    fw.run(2)
    assert events.names() == ["fault", "fault"]
    second = events.of("fault")[1]
    assert second.state == "fault" and set(second.faults) == {"travel_window", "overspeed"}
    w = fw.plant_state()[2]
    fw.run_for(0.1)
    assert np.all(fw.recorder.snapshot(400).i_cmd == 0.0) and fw.plant_state()[2] == w > 10.0


# ------------------------------------------------------------------------------------ over CAN
def test_0x605e_default_values_and_refusals(axis: Axis, tmp_path) -> None:
    assert axis.read(0x605E) == 2
    axis.write(0x605E, 0, 0)
    assert axis.firmware.get("limits.fault_reaction") == "coast"
    axis.write(0x605E, 0, 1)
    assert axis.firmware.get("limits.fault_reaction") == "slow_down_ramp"
    for bad in (3, -1, 32767, -32768):
        assert axis.abort(0x605E, 0, bad) == ABORT_INVALID_VALUE, bad
        assert axis.read(0x605E) == 1 and axis.firmware.get("limits.fault_reaction") == "slow_down_ramp"
    axis.write(0x605E, 0, 0)
    axis.write(0x1010, 1, bus.STORE_SIGNATURE)  # stored with the other parameters
    stored = json.loads(axis.node.param_file.read_text())["parameters"]
    assert stored["limits.fault_reaction"] == "coast"
    axis.write(0x1011, 1, bus.RESTORE_SIGNATURE)  # and restored to the default
    assert axis.read(0x605E) == 2


def test_host_heartbeat_loss_mid_move_brakes_with_fault_reaction_active(axis: Axis) -> None:
    """pv at V0 on montech-belt in a commissioning session, then the host's heartbeat stops: EMCY
    0x8130, statusword FAULT REACTION ACTIVE while the drive brakes (a fault reset is ignored), FAULT
    after standstill with the power stage off; then the reset works."""
    plant = axis.firmware.plant
    kp = 0.1
    axis.write(0x6085, 0, bus.acceleration_to_bus(A_QS))
    axis.firmware.set_parameters({"velocity_loop.Kp": kp, "velocity_loop.Tn": 0.02})
    a_qs = float(axis.firmware.get("profile.quick_stop_deceleration"))
    axis.write(0x1016, 1, (0x7F << 16) | 100)  # the watchdog on host 0x7F, 100 ms
    axis.write(0x2100, 1, bus.SESSION_CMD_OPEN)  # watched from now on
    axis.enable(bus.MODE_PROFILE_VELOCITY)
    axis.write(0x60FF, 0, bus.velocity_to_bus(V0))
    axis.run(0.5)
    v_loss = axis.firmware.status().velocity
    assert v_loss == pytest.approx(V0, abs=0.5)
    p_loss = axis.firmware.status().position
    written = axis.firmware.recorder.written
    axis.node._check_host_heartbeat(time.monotonic() + 1.0)  # 1 s without a heartbeat (100 ms allowed)
    axis.run(0.002)
    assert axis.statusword() & SW_MASK == SW_FAULT_REACTION_ACTIVE
    assert axis.read(0x2130, 1) == bus.STATE_FAULT_REACTION
    assert axis.read(0x2130, 2) == bus.FAULT_HOST_HEARTBEAT
    assert axis.read(0x603F) == EMCY_HEARTBEAT
    # a fault reset while it brakes is ignored (only from FAULT), and so is enabling
    for cw in (0x00, 0x80, 0x0F):
        axis.write(0x6040, 0, cw)
        assert axis.statusword() & SW_MASK == SW_FAULT_REACTION_ACTIVE
    assert axis.firmware.status().faults == ("host_heartbeat_lost",)
    axis.run_until(lambda: axis.statusword() & SW_MASK == SW_FAULT, seconds=1.0)
    status = axis.firmware.status()
    assert status.state == "fault" and status.current == 0.0 and abs(status.velocity) < STANDSTILL_RAD_S
    shortest, longest = braking_bounds(v_loss, a_qs, loop_lag_s(plant, kp))
    theta = axis.firmware.recorder.snapshot(axis.firmware.recorder.written - written).theta
    assert shortest <= excursion(theta, p_loss, v_loss) <= longest, (shortest, longest)
    assert any(e.code == EMCY_HEARTBEAT for e in axis.host.emcy.log)
    for cw in (0x00, 0x80):
        axis.write(0x6040, 0, cw)
    assert axis.statusword() & SW_MASK == SW_SWITCH_ON_DISABLED
    assert axis.firmware.status().faults == ()


def test_a_second_fault_during_the_reaction_announces_only_itself(axis: Axis) -> None:
    """Travel window (EMCY 0xFF01) at V0, then overspeed while it brakes (0.4 s at 50 rad/s^2): one EMCY
    0x8400 for the new fault, the register with both classes (generic 1, profile 1 << 5, manufacturer
    1 << 7), 0x603F the newest code, and no second 0xFF01 for the fault already announced."""
    axis.write(0x6085, 0, bus.acceleration_to_bus(50.0))
    axis.firmware.set_parameters({"limits.travel_window": 1.0})
    axis.firmware.set_travel_window(0.0)
    axis.enable(bus.MODE_PROFILE_VELOCITY)
    axis.write(0x60FF, 0, bus.velocity_to_bus(V0))
    axis.run_until(lambda: axis.statusword() & SW_MASK == SW_FAULT_REACTION_ACTIVE, seconds=1.0)
    axis.firmware.set_parameter("limits.overspeed", 5.0)  # the motor still runs at ~19 rad/s
    axis.run(0.005)
    assert axis.statusword() & SW_MASK == SW_FAULT and axis.firmware.status().current == 0.0
    deadline = time.monotonic() + 2.0
    while len(axis.host.emcy.log) < 2 and time.monotonic() < deadline:
        time.sleep(0.01)
    time.sleep(0.1)  # a duplicate would follow the 0x8400 in the same call
    assert [(e.code, e.register) for e in axis.host.emcy.log] == [(0xFF01, 0x81), (0x8400, 0xA1)]
    assert axis.read(0x603F) == 0x8400 and axis.read(0x1001) == 0xA1
    axis.firmware.set_parameter("limits.overspeed", 1000.0)
    # after each fault reset the same fault (outside the window: at once) is announced again
    for announced in ([0xFF01, 0x8400, 0xFF01], [0xFF01, 0x8400, 0xFF01, 0xFF01]):
        axis.run_until(lambda: axis.statusword() & SW_MASK == SW_FAULT, seconds=1.0)
        for cw in (0x00, 0x80):
            axis.write(0x6040, 0, cw)
        assert axis.read(0x1001) == 0 and axis.firmware.status().faults == ()
        axis.enable(bus.MODE_PROFILE_VELOCITY)
        axis.run_until(lambda: axis.statusword() & SW_MASK == SW_FAULT_REACTION_ACTIVE, seconds=1.0)
        deadline = time.monotonic() + 2.0
        while len([e for e in axis.host.emcy.log if e.code]) < len(announced) and time.monotonic() < deadline:
            time.sleep(0.01)
        assert [e.code for e in axis.host.emcy.log if e.code] == announced  # (0: the resets' EMCY)


def test_a_fault_reset_right_after_the_reaction_is_not_lost(axis: Axis, monkeypatch) -> None:
    """The ``fault_reaction_end`` event reaches the node in the firmware thread after the firmware has
    switched off; a master that read the end (0x2130 sub 1 = fault) and resets at once must not meet a
    statusword still FAULT REACTION ACTIVE that ignores the reset. Here the event never arrives; the
    first round resets without reading the statusword, the second reads it first."""
    notify = axis.firmware._notify
    monkeypatch.setattr(
        axis.firmware, "_notify", lambda event: None if event == "fault_reaction_end" else notify(event)
    )
    for read_statusword_first in (False, True):
        axis.enable(bus.MODE_PROFILE_VELOCITY)
        axis.write(0x60FF, 0, bus.velocity_to_bus(V0))
        axis.run(0.3)
        axis.firmware.raise_fault(bus.FAULT_HOST_HEARTBEAT)
        assert axis.statusword() & SW_MASK == SW_FAULT_REACTION_ACTIVE
        axis.run_until(lambda: axis.read(0x2130, 1) == bus.STATE_FAULT, seconds=1.0)
        if read_statusword_first:
            assert axis.statusword() & SW_MASK == SW_FAULT  # the firmware's state, not the late event
        for cw in (0x00, 0x80):
            axis.write(0x6040, 0, cw)
        assert axis.statusword() & SW_MASK == SW_SWITCH_ON_DISABLED and axis.firmware.status().faults == ()


# ------------------------------------------------------------------------------------ the tuner's client
def test_the_tuners_fault_reset_waits_for_the_reaction_to_end(tmp_path) -> None:
    """``DriveClient.clear_faults`` right after a fault at speed: a reset during the reaction would be
    ignored, so the client waits until the drive reports ``fault``, then resets it (real-time pacing;
    0.4 s of braking from 20 rad/s at 50 rad/s^2)."""
    from sessions import bench

    with bench(RIGID, tmp_path, pacing="realtime") as (emulator, _, client):
        client.set("profile.quick_stop_deceleration", 50.0)
        client.enable()
        client.set_velocity(V0)
        time.sleep(0.3)
        emulator.firmware.raise_fault(bus.FAULT_HOST_HEARTBEAT)
        assert client.status().state == "fault_reaction"
        started = time.monotonic()
        after = client.clear_faults()
        waited = time.monotonic() - started
        assert after.state == "disabled" and after.faults == (), after
        assert waited > 0.2, f"cleared after {waited:.3f} s: before the reaction (0.4 s) could end"
