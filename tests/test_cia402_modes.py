"""The CiA 402 modes of operation (drive_emulator.cia402.ModeControl through the node's objects).

Each test runs one drive node on a virtual bus of its own (the ``axis`` fixture of conftest.py) with
the firmware stepped by the test thread (``Axis.run``: ticks, then the node's between-chunk service, as
the firmware thread does), and talks to it over SDO with a stock ``canopen.BaseNode402`` on the
committed EDS: deterministic drive time, real SDO transfers and aborts. The master-side tests over PDO
and SYNC in real time are in test_canopen_master.py.

The expected values come from independent sources: the unit constants written out from their
definitions (2 pi / 2^20 rad, 2 pi / 2^20 / 250 us rad/s), the plant file's motor data, the static
balance current = torque / kt, and the profile planner of ``contract.profile`` for move durations.
"""

from __future__ import annotations

import math

import pytest
from conftest import AXIS_NODE_ID, AXIS_PLANT, Axis

from drive_emulator.contract import bus
from drive_emulator.contract.plant import PlantFileError, load_plant, plant_from_dict

PLANT = AXIS_PLANT  # montech-belt: the axis fixture's plant
NODE_ID = AXIS_NODE_ID
INC_RAD = 2 * math.pi / 2**20  # one position increment (independent of contract.bus)
VEL_RAD_S = 2 * math.pi / 2**20 / 250e-6  # one bus velocity unit
ABORT_INVALID_VALUE = 0x0609_0030
ABORT_TOO_HIGH = 0x0609_0031
ABORT_TOO_LOW = 0x0609_0032
EMCY_REFERENCE_LIMIT = 0x8612
EMCY_FOLLOWING_ERROR = 0x8611
CW_ENABLE = 0x0F
SW_SET_POINT_ACK = 1 << 12
SW_TARGET_REACHED = 1 << 10
SW_FOLLOWING_ERROR = 1 << 13
SW_INTERNAL_LIMIT = 1 << 11


def _position_limits(axis: Axis, low_rad: float, high_rad: float) -> None:
    axis.write(0x607D, 1, round(low_rad / INC_RAD))
    axis.write(0x607D, 2, round(high_rad / INC_RAD))


# ---------------------------------------------------------------------------------------------- objects
def test_supported_modes_rated_values_and_the_factor_group(axis: Axis) -> None:
    motor = load_plant(PLANT).motor
    assert axis.read(0x6502) == (1 << 0) | (1 << 2) | (1 << 7) | (1 << 8)  # pp, pv, csp, csv
    assert axis.read(0x6075) == round(motor.i_max / 2 * 1000)  # montech has no i_rated: i_max / 2, mA
    assert axis.read(0x6076) == round(motor.kt * motor.i_max / 2 * 1000)  # mNm
    assert (axis.read(0x608F, 1), axis.read(0x608F, 2)) == (2**20, 1)
    assert (axis.read(0x6096, 1), axis.read(0x6096, 2)) == (4000, 1)  # inc/s per bus velocity unit
    od = axis.host.object_dictionary
    not_mappable = {0x6075, 0x6076, 0x608F, 0x6096, 0x6097, 0x6502}
    for index in (0x6040, 0x6041, 0x6060, 0x6061, 0x6062, 0x6064, 0x6065, 0x6067, 0x606C, 0x6078, 0x607A):
        assert od[index].pdo_mappable, hex(index)
    for index in (0x6081, 0x6083, 0x6084, 0x6085, 0x6086, 0x60B1, 0x60B2, 0x60F4, 0x60FF):
        assert od[index].pdo_mappable, hex(index)
    assert od[0x607D][1].pdo_mappable and od[0x60A4][1].pdo_mappable
    for index in not_mappable:
        obj = od[index]
        assert not (obj[1] if hasattr(obj, "subindices") else obj).pdo_mappable, hex(index)


def test_profile_objects_carry_the_table_rows_in_bus_units(axis: Axis) -> None:
    fw = axis.firmware
    axis.write(0x6081, 0, 4000)  # 4000 increments per 250 us
    assert fw.get("profile.velocity") == pytest.approx(4000 * VEL_RAD_S, rel=1e-6)
    axis.write(0x6083, 0, 100_000)
    assert fw.get("profile.acceleration") == pytest.approx(100_000 * VEL_RAD_S, rel=1e-6)
    axis.write(0x6084, 0, 50_000)
    assert fw.get("profile.deceleration") == pytest.approx(50_000 * VEL_RAD_S, rel=1e-6)
    axis.write(0x6085, 0, 200_000)
    assert fw.get("profile.quick_stop_deceleration") == pytest.approx(200_000 * VEL_RAD_S, rel=1e-6)
    axis.write(0x6065, 0, 2**20 // 4)  # a quarter revolution
    assert fw.get("position_loop.following_error_window") == pytest.approx(math.pi / 2, rel=1e-6)
    axis.write(0x6066, 0, 25)
    assert fw.get("position_loop.following_error_time_s") == pytest.approx(0.025)
    axis.write(0x6067, 0, 1000)
    assert fw.get("position_loop.position_window") == pytest.approx(1000 * INC_RAD, rel=1e-6)
    _position_limits(axis, -3.0, 4.0)
    assert fw.get("limits.position_min") == pytest.approx(-3.0, abs=INC_RAD)
    assert fw.get("limits.position_max") == pytest.approx(4.0, abs=INC_RAD)
    assert axis.read(0x607D, 2) == round(4.0 / INC_RAD)


def test_motion_profile_type_selects_the_jerk(axis: Axis) -> None:
    fw = axis.firmware
    axis.write(0x6086, 0, 0)
    axis.write(0x60A4, 1, 5_000_000)
    assert fw.get("profile.jerk") == 0.0  # type 0: trapezoid, the jerk is kept for type 3
    assert axis.read(0x60A4, 1) == 5_000_000
    axis.write(0x6086, 0, 3)
    assert fw.get("profile.jerk") == pytest.approx(5_000_000 * VEL_RAD_S, rel=1e-6)
    assert axis.read(0x6086) == 3
    axis.write(0x6086, 0, 0)
    assert fw.get("profile.jerk") == 0.0 and axis.read(0x6086) == 0 and axis.read(0x60A4, 1) == 5_000_000
    assert axis.abort(0x6086, 0, 1) == ABORT_INVALID_VALUE
    assert axis.read(0x6086) == 0 and fw.get("profile.jerk") == 0.0


def test_current_actual_is_per_mille_of_the_rated_current(axis: Axis) -> None:
    """A load torque held at standstill by the velocity PI's integral: current = torque / kt."""
    motor = load_plant(PLANT).motor
    axis.enable(bus.MODE_PROFILE_VELOCITY)
    torque = 1.35  # Nm -> 1.5 A: 200 per mille of the rated 7.5 A (100 of the peak 15 A)
    axis.write(0x2140, 1, torque)
    axis.run(1.5)
    expected = -1000 * torque / motor.kt / (motor.i_max / 2)  # the motor pushes against the load torque
    assert axis.read(0x6078) == pytest.approx(expected, abs=3)


def test_i_rated_in_the_plant_file() -> None:
    base = {
        "name": "x",
        "motor": {"J": 1e-4, "kt": 0.5, "R": 1.0, "L": 1e-3, "i_max": 10.0},
        "drive": {"current_loop_hz": 1000.0, "encoder_counts": 4096, "dc_bus_v": 300.0},
    }
    assert plant_from_dict(base).motor.i_rated == 5.0
    rated = plant_from_dict({**base, "motor": {**base["motor"], "i_rated": 4.0}}).motor
    assert rated.i_rated == 4.0 and rated.rated_torque == pytest.approx(2.0)
    for bad in (0.0, -1.0, 10.5):
        with pytest.raises(PlantFileError, match=r"motor\.i_rated"):
            plant_from_dict({**base, "motor": {**base["motor"], "i_rated": bad}})


# ---------------------------------------------------------------------------------------------- modes
@pytest.mark.parametrize("mode", [1, 3, 8, 9, 3])
def test_mode_switch_is_shown_by_0x6061(axis: Axis, mode: int) -> None:
    axis.write(0x6060, 0, mode)
    assert axis.read(0x6061) == mode and axis.read(0x6060) == mode
    expected = "position" if mode in (1, 8) else "velocity"
    assert axis.firmware.status().control_mode == expected


@pytest.mark.parametrize("mode", [0, 2, 4, 6, 7, 10, -1, 127])
def test_unsupported_mode_is_refused_and_nothing_changes(axis: Axis, mode: int) -> None:
    axis.write(0x6060, 0, 8)
    assert axis.abort(0x6060, 0, mode) == ABORT_INVALID_VALUE
    assert axis.read(0x6060) == 8 and axis.read(0x6061) == 8
    assert axis.firmware.status().control_mode == "position"
    assert f"mode {mode} is not supported" in axis.read(0x2130, 4)


# ---------------------------------------------------------------------------------------------- pp
def _profile_limits(axis: Axis, velocity: float, acceleration: float, jerk: float = 0.0) -> None:
    axis.write(0x6081, 0, round(velocity / VEL_RAD_S))
    axis.write(0x6083, 0, round(acceleration / VEL_RAD_S))
    axis.write(0x6084, 0, round(acceleration / VEL_RAD_S))
    axis.write(0x60A4, 1, round(jerk / VEL_RAD_S))
    axis.write(0x6086, 0, 3 if jerk > 0 else 0)


def test_profile_position_move_with_the_set_point_handshake(axis: Axis) -> None:
    from drive_emulator.contract.profile import plan_move

    axis.write(0x6067, 0, 2000)  # position window 2000 increments (0.012 rad)
    axis.write(0x6068, 0, 5)
    _profile_limits(axis, velocity=50.0, acceleration=500.0)
    axis.enable(bus.MODE_PROFILE_POSITION)
    start = axis.firmware.status().position
    target = 10.0  # rad, absolute
    axis.write(0x607A, 0, round(target / INC_RAD))
    assert not axis.statusword() & SW_SET_POINT_ACK
    axis.write(0x6040, 0, CW_ENABLE | 0x10)  # new set-point (bit 4)
    assert axis.statusword() & SW_SET_POINT_ACK, "set-point not acknowledged"
    assert not axis.statusword() & SW_TARGET_REACHED
    axis.write(0x6040, 0, CW_ENABLE)  # bit 4 back to 0: the drive clears the acknowledge
    assert not axis.statusword() & SW_SET_POINT_ACK
    plan = plan_move(start, 0.0, 0.0, target, 50.0, 500.0, 500.0, 0.0)
    t = axis.run_until(lambda: bool(axis.statusword() & SW_TARGET_REACHED), seconds=plan.duration + 1.0)
    assert plan.duration <= t + 0.01, (t, plan.duration)  # not before the profile could have ended
    assert t <= plan.duration + 0.3, (t, plan.duration)
    assert abs(axis.read(0x6064) * INC_RAD - target) <= 2000 * INC_RAD
    assert axis.read(0x6062) == round(target / INC_RAD)
    assert not axis.statusword() & SW_FOLLOWING_ERROR


def test_relative_move_and_a_buffered_set_point(axis: Axis) -> None:
    _profile_limits(axis, velocity=50.0, acceleration=500.0)
    axis.write(0x6067, 0, 2000)
    axis.enable(bus.MODE_PROFILE_POSITION)
    axis.write(0x607A, 0, round(5.0 / INC_RAD))
    axis.write(0x6040, 0, CW_ENABLE | 0x10)
    axis.write(0x6040, 0, CW_ENABLE)
    axis.run(0.05)
    # a second set-point without "change set immediately", relative: buffered until the first ends
    axis.write(0x607A, 0, round(-2.0 / INC_RAD))
    axis.write(0x6040, 0, CW_ENABLE | 0x40 | 0x10)
    axis.write(0x6040, 0, CW_ENABLE | 0x40)
    assert axis.statusword() & SW_SET_POINT_ACK, "the buffered set-point keeps the acknowledge"
    axis.run_until(lambda: bool(axis.statusword() & SW_TARGET_REACHED), seconds=3.0)
    assert not axis.statusword() & SW_SET_POINT_ACK
    assert axis.read(0x6064) * INC_RAD == pytest.approx(3.0, abs=2000 * INC_RAD)


def test_target_outside_the_software_limits_by_sdo_is_refused(axis: Axis) -> None:
    _position_limits(axis, -2.0, 3.0)
    axis.enable(bus.MODE_PROFILE_POSITION)
    axis.write(0x607A, 0, round(1.0 / INC_RAD))
    n_emcy = len(axis.host.emcy.log)
    assert axis.abort(0x607A, 0, round(3.5 / INC_RAD)) == ABORT_TOO_HIGH
    assert axis.abort(0x607A, 0, round(-2.5 / INC_RAD)) == ABORT_TOO_LOW
    assert axis.read(0x607A) == round(1.0 / INC_RAD)
    assert "software limits" in axis.read(0x2130, 4)
    axis.write(0x6060, 0, bus.MODE_CYCLIC_SYNC_POSITION)
    assert axis.abort(0x607A, 0, round(3.5 / INC_RAD)) == ABORT_TOO_HIGH
    axis.run(0.05)
    assert len(axis.host.emcy.log) == n_emcy, "an SDO refusal is an abort, no EMCY"


def test_target_outside_the_software_limits_by_rpdo_sends_emcy_0x8612(axis: Axis) -> None:
    """The path an RPDO takes (the node's writer outside an SDO download): EMCY 0x8612, nothing else."""
    _position_limits(axis, -2.0, 3.0)
    axis.enable(bus.MODE_CYCLIC_SYNC_POSITION)
    axis.write(0x607A, 0, round(0.5 / INC_RAD))
    before = axis.firmware.status()
    with axis.node._lock, pytest.raises(Exception, match="software limits"):
        axis.node._writers[(0x607A, 0)](round(3.5 / INC_RAD))
    emcy = _wait_emcy(axis, EMCY_REFERENCE_LIMIT)
    assert emcy.register & 1
    assert axis.read(0x607A) == round(0.5 / INC_RAD)
    assert axis.statusword() & 0x6F == 0x27  # still OPERATION ENABLED, no fault
    assert axis.firmware.status().state == "enabled" and before.fault_bits == 0


def _wait_emcy(axis: Axis, code: int, timeout: float = 2.0):
    import time

    end = time.monotonic() + timeout
    while time.monotonic() < end:
        found = [e for e in axis.host.emcy.log if e.code == code]
        if found:
            return found[0]
        time.sleep(0.01)
    raise AssertionError(f"no EMCY 0x{code:04X} (log: {axis.host.emcy.log})")


def test_halt_stops_a_move_and_target_reached_says_standstill(axis: Axis) -> None:
    _profile_limits(axis, velocity=50.0, acceleration=500.0)
    axis.enable(bus.MODE_PROFILE_POSITION)
    axis.write(0x607A, 0, round(50.0 / INC_RAD))
    axis.write(0x6040, 0, CW_ENABLE | 0x10)
    axis.write(0x6040, 0, CW_ENABLE)
    axis.run(0.3)  # cruising at 50 rad/s
    assert axis.firmware.status().velocity == pytest.approx(50.0, rel=0.05)
    axis.write(0x6040, 0, CW_ENABLE | 0x100)  # halt
    # braking from 50 rad/s at 500 rad/s^2 takes 0.1 s and 2.5 rad
    p_halt = axis.firmware.status().position
    axis.run_until(lambda: bool(axis.statusword() & SW_TARGET_REACHED), seconds=0.5)
    axis.run(0.2)
    assert abs(axis.firmware.status().velocity) < 0.5
    assert axis.firmware.status().position - p_halt == pytest.approx(2.5, abs=0.3)


def test_quick_stop_in_profile_position_decelerates(axis: Axis) -> None:
    _profile_limits(axis, velocity=50.0, acceleration=500.0)
    axis.write(0x6085, 0, round(1000.0 / VEL_RAD_S))
    axis.enable(bus.MODE_PROFILE_POSITION)
    axis.write(0x607A, 0, round(50.0 / INC_RAD))
    axis.write(0x6040, 0, CW_ENABLE | 0x10)
    axis.run(0.3)
    p0 = axis.firmware.status().position
    axis.write(0x6040, 0, 0x0B)  # quick stop
    assert axis.statusword() & 0x6F == 0x07
    axis.run(0.4)
    assert abs(axis.firmware.status().velocity) < 0.5
    # 50 rad/s at 1000 rad/s^2: 1.25 rad (not an instant stop, not the 2.5 rad of the profile deceleration)
    assert axis.firmware.status().position - p0 == pytest.approx(1.25, abs=0.25)


# ---------------------------------------------------------------------------------------------- csp / csv
def test_csp_takes_the_target_at_the_sync(axis: Axis) -> None:
    axis.enable(bus.MODE_CYCLIC_SYNC_POSITION)
    assert axis.statusword() & SW_SET_POINT_ACK, "csp: drive follows the command value (bit 12)"
    start = axis.firmware.status().position
    axis.write(0x607A, 0, round((start + 0.001) / INC_RAD))
    axis.run(0.01)
    assert axis.firmware.status().position_demand == pytest.approx(start, abs=2 * INC_RAD), "before SYNC"
    for k in range(1, 201):  # a ramp at 1 rad/s, a SYNC every 1 ms
        axis.write(0x607A, 0, round((start + 0.001 * k) / INC_RAD))
        axis.node._on_sync()
        axis.run(0.001)
    demand = axis.firmware.status().position_demand
    assert demand == pytest.approx(start + 0.2, abs=0.0011)
    assert abs(axis.read(0x60F4)) * INC_RAD < 0.01


def test_csp_following_error_faults_with_emcy_0x8611(axis: Axis) -> None:
    axis.write(0x6065, 0, 1000)  # 0.006 rad
    axis.write(0x6066, 0, 2)
    axis.enable(bus.MODE_CYCLIC_SYNC_POSITION)
    start = axis.firmware.status().position
    axis.node._on_sync()
    axis.run(0.001)
    axis.write(0x607A, 0, round((start + 1.0) / INC_RAD))  # 1 rad in one 1 ms cycle: 1000 rad/s
    for _ in range(20):
        axis.node._on_sync()
        axis.run(0.001)
    emcy = _wait_emcy(axis, EMCY_FOLLOWING_ERROR)
    assert emcy.register & 1
    assert axis.statusword() & 0x4F == 0x0F  # FAULT REACTION ACTIVE: braking on the 0x6085 ramp
    axis.run_until(lambda: axis.statusword() & 0x4F == 0x08, seconds=1.0)  # then FAULT
    assert axis.read(0x603F) == EMCY_FOLLOWING_ERROR
    assert "following_error" in axis.firmware.status().faults


def test_csv_takes_the_velocity_at_the_sync(axis: Axis) -> None:
    axis.enable(bus.MODE_CYCLIC_SYNC_VELOCITY)
    axis.write(0x60FF, 0, round(20.0 / VEL_RAD_S))
    axis.run(0.2)
    assert abs(axis.firmware.status().velocity) < 0.5, "csv: no target before a SYNC"
    for _ in range(300):
        axis.node._on_sync()
        axis.run(0.001)
    assert axis.firmware.status().velocity == pytest.approx(20.0, rel=0.03)


def test_a_commissioning_session_arms_the_travel_window_where_it_opened(axis: Axis) -> None:
    """limits.travel_window is armed around the position of the session's opening: a target outside
    it is refused, a motion out of it latches travel_window with EMCY 0xFF01; closing disarms it."""
    axis.firmware.set_parameter("limits.travel_window", 0.5)
    axis.enable(bus.MODE_PROFILE_POSITION)
    axis.write(0x1016, 1, (0x7F << 16) | 60000)  # the watchdog a session needs (host 0x7F, 60 s)
    assert axis.firmware.travel_window_center is None
    axis.write(0x2100, 1, bus.SESSION_CMD_OPEN)
    center = axis.firmware.status().position
    assert axis.firmware.travel_window_center == center
    before = axis.read(0x607A)
    assert axis.abort(0x607A, 0, round((center + 1.0) / INC_RAD)) == ABORT_TOO_HIGH  # outside the window
    assert axis.read(0x607A) == before
    assert axis.firmware.status().state == "enabled"
    axis.write(0x6060, 0, bus.MODE_PROFILE_VELOCITY)
    axis.write(0x60FF, 0, round(20.0 / VEL_RAD_S))
    axis.run_until(lambda: axis.firmware.status().state == "fault", seconds=0.4)
    assert "travel_window" in axis.firmware.status().faults
    # the fault reaction brakes from 20 rad/s on the 1000 rad/s^2 quick-stop ramp: v^2 / (2 a) = 0.2 rad,
    # plus the P loop's lag v tau, tau = J_total / (Kp kt) with the default Kp 0.05 (not the 45 rad of
    # coasting for 2 s)
    plant = load_plant(PLANT)
    tau = plant.total_inertia / (0.05 * plant.motor.kt)
    braking = 20.0**2 / (2 * 1000.0) + 20.0 * tau
    assert abs(axis.firmware.status().position - center) <= 0.5 + 20.0 * 0.005 + braking
    assert _wait_emcy(axis, 0xFF01).register & 1
    axis.write(0x2100, 1, bus.SESSION_CMD_ABORT)
    assert axis.firmware.travel_window_center is None


def _session_in_pv_then_a_long_pp_move(axis: Axis) -> tuple[int, int]:
    """Open a session in pv (watchdog 0x7F, 60 s: no trip while the test runs), then, as a host would,
    switch to pp, select a jerk-limited profile and start a long move; returns 0x6086 and 0x60A4 sub 1
    as at the opening."""
    axis.firmware.set_parameter("limits.travel_window", 100.0)
    _profile_limits(axis, velocity=30.0, acceleration=300.0)
    axis.enable(bus.MODE_PROFILE_VELOCITY)
    axis.write(0x1016, 1, (0x7F << 16) | 60000)
    profile_at_open = (axis.read(0x6086), axis.read(0x60A4, 1))
    axis.write(0x2100, 1, bus.SESSION_CMD_OPEN)
    axis.write(0x6060, 0, bus.MODE_PROFILE_POSITION)
    axis.write(0x6086, 0, 3)
    axis.write(0x60A4, 1, round(20000.0 / VEL_RAD_S))
    axis.write(0x607A, 0, round(60.0 / INC_RAD))
    axis.write(0x6040, 0, CW_ENABLE | 0x10)
    axis.write(0x6040, 0, CW_ENABLE)
    axis.run(0.5)  # cruising at 30 rad/s, 2 s from the target
    assert axis.firmware.status().velocity == pytest.approx(30.0, rel=0.05)
    assert (axis.read(0x6086), axis.read(0x60A4, 1)) != profile_at_open
    return profile_at_open


def test_session_abort_restores_the_mode_and_stops_the_move(axis: Axis) -> None:
    """Abort (0x2100 = 3) puts back pv of the opening, which stops the host's pp move (velocity command
    0), and 0x6086 / 0x60A4 as they were; then the travel window is disarmed."""
    profile_at_open = _session_in_pv_then_a_long_pp_move(axis)
    axis.write(0x2100, 1, bus.SESSION_CMD_ABORT)
    assert axis.read(0x6061) == bus.MODE_PROFILE_VELOCITY
    assert axis.firmware.control_mode == "velocity"
    assert (axis.read(0x6086), axis.read(0x60A4, 1)) == profile_at_open
    assert axis.firmware.get("profile.jerk") == 0.0
    assert axis.firmware.travel_window_center is None
    axis.run(0.3)  # 30 rad/s to 0 takes ~0.1 s with this motor at its current limit
    stopped_at = axis.firmware.status().position
    assert abs(axis.firmware.status().velocity) < 0.5
    axis.run(0.5)
    assert axis.firmware.status().position == pytest.approx(stopped_at, abs=0.05), "the move went on"
    assert axis.firmware.status().state == "enabled"


def test_session_abort_does_not_run_the_velocity_target_the_session_left(axis: Axis) -> None:
    """Opened in pv, the host sets 0x60FF and goes to pp (holding), then aborts: back in pv, the drive
    stays at rest (the session's 0x60FF is not commanded), and the same for an abort straight in pv."""
    axis.enable(bus.MODE_PROFILE_VELOCITY)
    axis.write(0x1016, 1, (0x7F << 16) | 60000)
    for leave_pv in (True, False):
        axis.write(0x2100, 1, bus.SESSION_CMD_OPEN)
        axis.write(0x60FF, 0, round(5.0 / VEL_RAD_S))
        if leave_pv:
            axis.write(0x6060, 0, bus.MODE_PROFILE_POSITION)
        axis.run(0.2)
        axis.write(0x2100, 1, bus.SESSION_CMD_ABORT)
        axis.run(0.5)
        assert axis.read(0x6061) == bus.MODE_PROFILE_VELOCITY
        assert abs(axis.firmware.status().velocity) < 0.5, (leave_pv, axis.firmware.status().velocity)
        assert axis.read(0x60FF) == 0


def test_session_abort_in_a_position_mode_halts_the_move(axis: Axis) -> None:
    """A session opened in pp: the abort leaves pp and halts the profile the host started."""
    axis.firmware.set_parameter("limits.travel_window", 100.0)
    _profile_limits(axis, velocity=30.0, acceleration=300.0)
    axis.enable(bus.MODE_PROFILE_POSITION)
    axis.write(0x1016, 1, (0x7F << 16) | 60000)
    axis.write(0x2100, 1, bus.SESSION_CMD_OPEN)
    axis.write(0x607A, 0, round(60.0 / INC_RAD))
    axis.write(0x6040, 0, CW_ENABLE | 0x10)
    axis.write(0x6040, 0, CW_ENABLE)
    axis.run(0.5)
    axis.write(0x2100, 1, bus.SESSION_CMD_ABORT)
    p_abort = axis.firmware.status().position
    axis.run(1.0)
    assert axis.read(0x6061) == bus.MODE_PROFILE_POSITION
    assert abs(axis.firmware.status().velocity) < 0.5
    # braking from 30 rad/s at 300 rad/s^2: 1.5 rad (not the 45 rad left to the target)
    assert axis.firmware.status().position - p_abort == pytest.approx(1.5, abs=0.3)


def test_host_heartbeat_loss_in_a_session_restores_the_mode_and_profile_type(axis: Axis) -> None:
    import time

    profile_at_open = _session_in_pv_then_a_long_pp_move(axis)
    axis.node._check_host_heartbeat(time.monotonic() + 61.0)  # 61 s without a heartbeat (60 s allowed)
    assert "host_heartbeat_lost" in axis.firmware.status().faults
    assert axis.read(0x6061) == bus.MODE_PROFILE_VELOCITY
    assert axis.firmware.control_mode == "velocity"
    assert (axis.read(0x6086), axis.read(0x60A4, 1)) == profile_at_open
    assert axis.firmware.travel_window_center is None
    assert axis.read(0x2100, 2) == bus.SESSION_CLOSED


def test_reset_communication_in_a_session_restores_the_mode_and_profile_type(axis: Axis) -> None:
    profile_at_open = _session_in_pv_then_a_long_pp_move(axis)
    axis.node._on_nmt(0, bytes([0x82, NODE_ID]), 0.0)  # NMT reset communication
    assert axis.read(0x6061) == bus.MODE_PROFILE_VELOCITY
    assert (axis.read(0x6086), axis.read(0x60A4, 1)) == profile_at_open
    assert axis.firmware.travel_window_center is None


def test_entering_csp_after_a_relative_move_holds_the_position(axis: Axis) -> None:
    """0x607A holds a relative pp distance (1 rad) after the move; entering csp takes the present
    position demand as its target, so SYNCs before the master's first target hold still."""
    _profile_limits(axis, velocity=30.0, acceleration=300.0)
    axis.enable(bus.MODE_PROFILE_POSITION)
    axis.write(0x607A, 0, round(20.0 / INC_RAD))
    axis.write(0x6040, 0, CW_ENABLE | 0x30)
    axis.write(0x6040, 0, CW_ENABLE | 0x20)
    axis.run(1.5)
    axis.write(0x607A, 0, round(1.0 / INC_RAD))
    axis.write(0x6040, 0, CW_ENABLE | 0x70)  # relative
    axis.write(0x6040, 0, CW_ENABLE | 0x60)
    axis.run(1.0)
    held = axis.firmware.status().position_demand
    assert held == pytest.approx(21.0, abs=0.01)
    axis.write(0x6060, 0, bus.MODE_CYCLIC_SYNC_POSITION)
    assert axis.read(0x607A) * INC_RAD == pytest.approx(held, abs=INC_RAD)
    for _ in range(20):
        axis.node._on_sync()
        axis.run(0.001, chunk_ticks=4)
    status = axis.firmware.status()
    assert status.faults == ()
    assert status.position_demand == pytest.approx(held, abs=2 * INC_RAD)
    assert abs(status.velocity) < 0.5


def test_enabling_in_csp_or_csv_takes_the_present_demand_as_target(axis: Axis) -> None:
    """A 0x607A / 0x60FF written while disabled is not taken by the first SYNC after enabling."""
    axis.write(0x6060, 0, bus.MODE_CYCLIC_SYNC_POSITION)
    start = axis.firmware.status().position
    axis.write(0x607A, 0, round((start + 2.0) / INC_RAD))
    axis.enable(bus.MODE_CYCLIC_SYNC_POSITION)
    for _ in range(20):
        axis.node._on_sync()
        axis.run(0.001, chunk_ticks=4)
    assert axis.firmware.status().position_demand == pytest.approx(start, abs=0.01)
    axis.write(0x6040, 0, 0x06)  # shutdown: power off
    axis.write(0x6060, 0, bus.MODE_CYCLIC_SYNC_VELOCITY)
    axis.write(0x60FF, 0, round(20.0 / VEL_RAD_S))
    axis.enable(bus.MODE_CYCLIC_SYNC_VELOCITY)
    assert axis.read(0x60FF) == 0
    for _ in range(100):
        axis.node._on_sync()
        axis.run(0.001)
    assert abs(axis.firmware.status().velocity) < 0.5
