"""Tests of drive_emulator.firmware: the drive's configuration, command and status around the compiled loop.

Plants are built small with ``plant_from_dict`` (the motor data of plants/rigid-motor.toml unless a test
needs otherwise) and run for short drive times; the numba kernel is compiled once and cached.
State layout of ``plant_state()`` (dynamics.py): ``[i, theta_0 .. theta_{n-1}, omega_0 .. omega_{n-1}]``.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

from drive_emulator.contract import bus
from drive_emulator.contract.excitation import ExcitationSpec, excitation_sequence
from drive_emulator.contract.filters import FILTER_FIELDS, FilterSpec, discrete_coefficients, filter_signal
from drive_emulator.contract.plant import Plant, plant_from_dict
from drive_emulator.contract.timing import TS_I, TS_V
from drive_emulator.firmware import CommandError, DriveStatus, ExcitationRefused, Firmware
from drive_emulator.params import (
    DeviceStateError,
    ParameterError,
    ParameterRangeError,
    ParameterTypeError,
    ReadOnlyParameterError,
    UnknownParameterError,
)
from drive_emulator.recorder import Recorder

# Motor data of plants/rigid-motor.toml (the Montech belt drive's motor).
KT = 0.9  # Nm/A
R = 2.0  # ohm
L = 6.0e-3  # H
J_M = 1.5e-4  # kg m^2
I_MAX = 15.0  # A
COUNTS = 1048576  # encoder counts per revolution
RAD_PER_COUNT = 2.0 * math.pi / COUNTS
CURRENT_LOOP_HZ = 1200.0
# A rotor so heavy that it does not turn during a current-loop test (locked rotor): 1 A gives
# 9e-4 rad/s^2, so the back-EMF kt*omega stays below 1e-5 V over the test and cannot disturb the loop.
J_LOCKED = 1.0e3


def make_plant(
    J: float = J_M,
    coulomb: float = 0.0,
    b: float = 0.0,
    loads: tuple[dict[str, float], ...] = (),
    dc_bus_v: float = 560.0,
    velocity_noise: float = 0.0,
) -> Plant:
    return plant_from_dict(
        {
            "name": "test",
            "motor": {"J": J, "kt": KT, "R": R, "L": L, "i_max": I_MAX, "b": b, "coulomb": coulomb},
            "drive": {
                "current_loop_hz": CURRENT_LOOP_HZ,
                "encoder_counts": COUNTS,
                "dc_bus_v": dc_bus_v,
                "velocity_noise": velocity_noise,
            },
            "load": list(loads),
        }
    )


def mid_count(n: int = 1000) -> float:
    """A motor position half-way between two encoder counts (rad): tiny motions do not change the reading."""
    return (n + 0.5) * RAD_PER_COUNT


def place(fw: Firmware, **values: float) -> None:
    """set_plant_state with named entries of a 1- or 2-mass plant (theta0, theta1, omega0, omega1, i)."""
    x = fw.plant_state()
    n = (x.size - 1) // 2
    index = {"i": 0, "theta0": 1, "theta1": 2, "omega0": 1 + n, "omega1": 2 + n}
    for name, value in values.items():
        x[index[name]] = value
    fw.set_plant_state(x)


def run_states(fw: Firmware, n: int) -> np.ndarray:
    """Run n ticks one at a time; return the plant state after each, shape (n, nx)."""
    out = np.empty((n, fw.plant_state().size))
    for j in range(n):
        fw.run(1)
        out[j] = fw.plant_state()
    return out


def start_current_step(fw: Firmware, amplitude: float) -> int:
    """Kp = 0, integral off, a step of `amplitude` A injected at the current command from now on.

    Returns the tick at which the step is first applied to the current command.
    """
    fw.set_parameters(
        {
            "velocity_loop.Kp": 0.0,
            "velocity_loop.Tn": 0.0,
            "excitation.kind": "step",
            "excitation.injection": "current",
            "excitation.amplitude": amplitude,
            "excitation.step_delay_s": 0.0,
        }
    )
    fw.enable()
    tick = fw.status().tick
    fw.start_excitation()
    return tick


class Events:
    """A listener that records (event, status) pairs."""

    def __init__(self) -> None:
        self.calls: list[tuple[str, DriveStatus]] = []

    def __call__(self, event: str, status: DriveStatus) -> None:
        self.calls.append((event, status))

    def of(self, event: str) -> list[DriveStatus]:
        return [status for name, status in self.calls if name == event]


# ====================================================================================== 1. Coulomb friction


def test_coulomb_sticks_below_breakaway() -> None:
    friction = 0.9  # Nm
    current = 0.5  # A: kt i = 0.45 Nm, half the breakaway torque
    fw = Firmware(make_plant(coulomb=friction), recorder_capacity=8192)
    theta0 = mid_count()
    place(fw, theta0=theta0)
    start = start_current_step(fw, current)
    states = run_states(fw, 4000)  # 1 s
    # the current loop delivers the torque (the rotor is held by friction, so no back-EMF): within 0.1 %
    assert states[-1, 0] == pytest.approx(current, rel=1e-3)
    assert np.all(np.isfinite(states))
    # the velocity is exactly zero at every tick: the implicit friction torque cancels kt i in each step
    assert np.all(states[:, 2] == 0.0)
    # the encoder never sees a count change, so the velocity estimate is identically zero (no chatter)
    rec = fw.recorder.snapshot()
    assert np.all(rec.v == 0.0)
    assert np.all(rec.theta == rec.theta[0])
    # the rotor does not move at all (see also the test below, which starts on an encoder edge)
    assert np.all(states[:, 1] == theta0)
    st = fw.status()
    assert st.state == "enabled" and st.faults == ()
    assert st.tick == start + 4000


@pytest.mark.parametrize("kind", ["step", "prbs"])
def test_coulomb_stuck_rotor_does_not_move_at_all(kind: str) -> None:
    # Power-on rest position theta = 0, torque at most half the breakaway level: a stuck rotor must not
    # move, and its velocity estimate must stay exactly zero (no one-count chatter across theta = 0)
    fw = Firmware(make_plant(coulomb=0.9), recorder_capacity=8192)
    if kind == "step":
        start_current_step(fw, 0.5)
    else:  # a PRBS of +-0.5 A, chips of 1 ms, as when measuring a friction plant at standstill
        fw.set_parameters({"excitation.prbs_divider": 4})
        start_current_step(fw, 0.0)
        fw.stop_excitation()
        fw.set_parameters({"excitation.kind": "prbs", "excitation.amplitude": 0.5})
        fw.start_excitation()
    states = run_states(fw, 2000)
    moved = np.abs(states[:, 1]).max()
    rec = fw.recorder.snapshot()
    assert moved == 0.0, f"stuck rotor moved by up to {moved:.3g} rad"
    assert np.all(rec.v == 0.0), (
        f"{np.count_nonzero(rec.v)} ticks of velocity chatter {np.unique(rec.v)} rad/s"
    )


def test_coulomb_breakaway_accelerates_with_net_torque() -> None:
    # A heavy rotor keeps the acceleration (and so the back-EMF ramp the current PI has to follow) small:
    # the actual current stays within 0.2 % of the command, so kt i can be taken as the command.
    J = 1.5e-2
    friction = 0.225
    current = 0.5  # kt i = 0.45 Nm = 2 x friction
    fw = Firmware(make_plant(J=J, coulomb=friction), recorder_capacity=8192)
    start_current_step(fw, current)
    states = run_states(fw, 4000)
    t = np.arange(1, 4001) * TS_V
    omega = states[:, 2]
    assert np.all(np.diff(omega) > 0.0)  # sliding forward all the time, never stuck again
    window = t > 0.05  # after the current has settled (its time constant is ~0.1 ms)
    alpha = np.polyfit(t[window], omega[window], 1)[0]
    expected = (KT * current - friction) / J
    # 2 %: the fit is exact for constant acceleration; the current deficit is < 0.2 %, doubled in kt i - F
    assert alpha == pytest.approx(expected, rel=0.02)
    assert states[window, 0] == pytest.approx(current, rel=0.01)


def test_coulomb_coasting_mass_stops_and_stays() -> None:
    # decelerates at F/J = 333 rad/s^2 and stops after 0.30015 s, in the middle of a tick
    J, friction, omega0 = J_M, 0.05, 100.05
    fw = Firmware(make_plant(J=J, coulomb=friction), recorder_capacity=16384)
    place(fw, theta0=0.1, omega0=omega0)
    assert fw.status().state == "disabled"
    n = 10000  # 2.5 s: 0.3 s sliding, 2.2 s at rest
    states = run_states(fw, n)
    omega, theta = states[:, 2], states[:, 1]
    assert np.all(states[:, 0] == 0.0)  # disabled power stage: no current
    assert np.all(omega >= 0.0)  # friction never reverses the motion
    stop = int(np.argmax(omega == 0.0))
    assert omega[stop] == 0.0
    # it stops at t = omega0 J / F, to within one tick (the last step sticks part-way)
    assert abs((stop + 1) * TS_V - omega0 * J / friction) <= TS_V
    sliding = np.concatenate([[omega0], omega[:stop]])
    decel = -np.diff(sliding) / TS_V
    # the ZOH integration is exact for a constant torque -F: each tick loses F/J Ts_v to rounding
    np.testing.assert_allclose(decel, friction / J, rtol=1e-6)
    # at rest: exactly zero velocity, position frozen, for the remaining 2.2 s
    assert np.all(omega[stop:] == 0.0)
    assert np.all(theta[stop:] == theta[stop])
    assert (n - stop) * TS_V > 2.0
    rec = fw.recorder.snapshot()
    assert np.all(rec.v[stop + 2 :] == 0.0)  # the backward difference sees no count change any more


# ====================================================================================== 2. backlash


@pytest.mark.parametrize("sign", [1.0, -1.0], ids=["current-step", "negative-P-command"])
def test_backlash_load_moves_only_after_the_gap_closes(sign: float) -> None:
    gap = 0.01  # rad total, so contact at |twist| = 5 mrad
    fw = Firmware(make_plant(loads=({"J": 4.4e-4, "c": 95.0, "d": 0.01, "backlash": gap},)), 8192)
    if sign > 0:
        start_current_step(fw, 0.2)
    else:
        # the step amplitude is >= 0, so drive the other way with a P-only velocity command: -0.2 A at first
        fw.set_parameters({"velocity_loop.Kp": 0.04, "velocity_loop.Tn": 0.0})
        fw.command_velocity(-5.0)
        fw.enable()
    states = np.vstack([fw.plant_state(), run_states(fw, 400)])
    theta1, omega1 = states[:, 2], states[:, 4]
    twist = states[:, 1] - states[:, 2]
    moved = np.flatnonzero(theta1 != 0.0)
    assert moved.size > 0, "the load never moved"
    first = int(moved[0])
    # inside the gap the load is not coupled: position and velocity exactly unchanged
    assert np.all(theta1[:first] == 0.0) and np.all(omega1[:first] == 0.0)
    assert np.all(np.abs(twist[:first]) <= gap / 2 + abs(twist[first] - twist[first - 1]))
    # the contact mode is chosen at the start of each current step: the load starts in the step after the
    # twist passed gap/2, so at the tick before it the twist was below gap/2 (give or take one step of the
    # motor's advance) and at the tick it moves the twist is past gap/2
    one_tick = abs(twist[first] - twist[first - 1])
    assert abs(twist[first - 1]) <= gap / 2 + one_tick / 4 * 1.01
    assert abs(twist[first]) > gap / 2
    assert np.sign(twist[first]) == sign
    # the motor has swept through most of the gap before, i.e. it was not moving the load all along
    assert abs(twist[first - 1]) > 0.8 * gap / 2
    # contact closes softly: the spring acts on the penetration |twist| - gap/2 only (at most one tick of
    # the motor's advance), the damper on the relative speed, so the load gains at most that impulse
    J_L, c, d = 4.4e-4, 95.0, 0.01
    push = c * one_tick + d * abs(states[first, 3] - omega1[first])
    assert abs(omega1[first]) <= push * TS_V / J_L
    # once in contact the load is pushed the way the motor turns
    assert np.sign(omega1[-1]) == sign and abs(omega1[-1]) > 0.0


# ====================================================================================== 3. parameters


def scripted_run(fw: Firmware) -> dict[str, np.ndarray]:
    """A closed-loop velocity step, the same for every call."""
    fw.command_velocity(20.0)
    fw.enable()
    fw.run(200)
    return fw.recorder.snapshot().as_dict()


@pytest.mark.parametrize(
    ("name", "value", "range_text", "too_high"),
    [
        ("velocity_loop.Kp", 150.0, "[0, 100]", True),
        ("velocity_loop.Kp", -0.01, "[0, 100]", False),
        ("limits.current", 20.0, f"[{0.01 * I_MAX:g}, {I_MAX:g}]", True),  # at most the motor's i_max
        ("velocity_loop.Tn", 5e-5, "[0.0001, 10]", False),  # below the range and not the off value 0
        ("excitation.kind", "sweep", "one of", None),
        ("velocity_loop.Kp", math.nan, "finite", None),
    ],
)
def test_out_of_range_write_is_refused_and_changes_nothing(
    name: str, value: object, range_text: str, too_high: bool | None
) -> None:
    fw = Firmware(make_plant(), 4096)
    ref = Firmware(make_plant(), 4096)
    before = fw.params.as_dict()
    with pytest.raises(ParameterRangeError) as info:
        fw.set_parameter(name, value)
    assert info.value.name == name
    assert name in str(info.value) and range_text in str(info.value)
    assert info.value.too_high is too_high
    assert fw.params.as_dict() == before
    # the loop behaves exactly as one that never saw the write
    got, want = scripted_run(fw), scripted_run(ref)
    for channel in want:
        np.testing.assert_array_equal(got[channel], want[channel], err_msg=channel)


def test_unknown_read_only_and_wrong_type_writes() -> None:
    fw = Firmware(make_plant(), 1024)
    before = fw.params.as_dict()
    with pytest.raises(UnknownParameterError) as info:
        fw.set_parameter("velocity_loop.Kq", 0.1)
    assert info.value.name == "velocity_loop.Kq" and "velocity_loop.Kq" in str(info.value)
    with pytest.raises(UnknownParameterError):
        fw.get("no.such")
    # the current PI is designed from the motor (Kp_i = 2 pi f L), not configurable
    with pytest.raises(ReadOnlyParameterError) as ro:
        fw.set_parameter("current_loop.Kp", 10.0)
    assert ro.value.name == "current_loop.Kp"
    assert fw.get("current_loop.Kp") == pytest.approx(2 * math.pi * CURRENT_LOOP_HZ * L, rel=1e-12)
    for name, value in [
        ("velocity_loop.Kp", "0.1"),
        ("velocity_loop.Kp", True),  # a bool is not a number here
        ("excitation.prbs_bits", 7.5),  # an integer parameter
        ("excitation.kind", 3),
        ("filter1.type", None),
    ]:
        with pytest.raises(ParameterTypeError) as wrong:
            fw.set_parameter(name, value)
        assert wrong.value.name == name
    # a batch with one bad entry changes nothing, not even the good entries before it
    with pytest.raises(ParameterError):
        fw.set_parameters({"velocity_loop.Kp": 0.2, "limits.velocity": 100.0, "motor.J": 1.0})
    assert fw.params.as_dict() == before


def test_tn_zero_switches_the_integral_off() -> None:
    fw = Firmware(make_plant(), 4096)
    fw.set_parameter("velocity_loop.Tn", 0.0)
    assert fw.get("velocity_loop.Tn") == 0.0
    with pytest.raises(ParameterRangeError):
        fw.set_parameter("velocity_loop.Tn", 5e-5)
    assert fw.get("velocity_loop.Tn") == 0.0
    kp = 0.02
    fw.set_parameter("velocity_loop.Kp", kp)
    rec = scripted_run(fw)
    # P only: i_cmd = Kp e at every tick (no accumulated error)
    np.testing.assert_allclose(rec["i_cmd"], kp * rec["e"], rtol=0, atol=1e-12)
    # with an integral time, the contract's PI form: Kp (e + Ts_v/Tn sum e)
    fw2 = Firmware(make_plant(), 4096)
    tn = 0.01
    fw2.set_parameters({"velocity_loop.Kp": kp, "velocity_loop.Tn": tn})
    rec2 = scripted_run(fw2)
    np.testing.assert_allclose(
        rec2["i_cmd"], kp * (rec2["e"] + TS_V / tn * np.cumsum(rec2["e"])), rtol=1e-9, atol=1e-12
    )


def filter_fields(fw: Firmware, slot: int) -> dict[str, Any]:
    return {key: fw.get(f"filter{slot}.{key}") for key in ("type", *FILTER_FIELDS)}


def test_filter_slot_writes_are_all_or_nothing() -> None:
    fw = Firmware(make_plant(), 1024)
    before = filter_fields(fw, 2)
    with pytest.raises(ParameterRangeError) as info:
        fw.set_parameters({"filter2.type": "lag1", "filter2.fZ": 150.0, "filter2.fP": 5000.0})
    assert info.value.name == "filter2.fP"
    assert filter_fields(fw, 2) == before
    with pytest.raises(ParameterTypeError):
        fw.set_parameters({"filter2.type": "notch", "filter2.fN": 300.0, "filter2.Dz": "deep"})
    assert filter_fields(fw, 2) == before

    spec = FilterSpec(type="lag2", fZ=146.0, fP=74.0, DZ=0.5, DP=0.5, fN=400.0, Dz=0.1, Dp=0.6)
    fw.set_filter(2, spec)
    assert fw.params.filter_spec(2) == spec
    installed = {"type": "lag2", "fZ": 146.0, "fP": 74.0, "DZ": 0.5, "DP": 0.5, "fN": 400.0, "Dz": 0.1}
    assert filter_fields(fw, 2) == {**installed, "Dp": 0.6}
    # an invalid spec is refused whole and the installed one stays
    with pytest.raises(ParameterRangeError):
        fw.set_filter(2, FilterSpec(type="notch", fN=300.0, Dz=0.0, Dp=9.0))
    assert fw.params.filter_spec(2) == spec
    for slot in (0, 5):
        with pytest.raises(ParameterError):
            fw.set_filter(slot, FilterSpec(type="lowpass1", fP=100.0))
    assert [fw.params.filter_spec(s).type for s in (1, 3, 4)] == ["off", "off", "off"]


def test_installed_filter_shapes_the_current_command() -> None:
    kp = 0.02
    plain = Firmware(make_plant(), 4096)
    plain.set_parameters({"velocity_loop.Kp": kp, "velocity_loop.Tn": 0.0})
    filtered = Firmware(make_plant(), 4096)
    filtered.set_parameters({"velocity_loop.Kp": kp, "velocity_loop.Tn": 0.0})
    spec = FilterSpec(type="lowpass1", fP=100.0)
    filtered.set_filter(1, spec)
    a, b = scripted_run(plain), scripted_run(filtered)
    # without a filter the current command is the PI output; with one it is that output low-pass filtered
    # by the Tustin biquad the contract prescribes (filters.filter_signal is the reference section)
    np.testing.assert_allclose(a["i_cmd"], kp * a["e"], rtol=0, atol=1e-12)
    expected = filter_signal(discrete_coefficients(spec, TS_V), kp * b["e"])
    np.testing.assert_allclose(b["i_cmd"], expected, rtol=1e-9, atol=1e-12)
    # the filter visibly slows the command: the first step sample is cut to b0 (< 10 % at 100 Hz / 4 kHz)
    assert b["i_cmd"][0] < 0.1 * a["i_cmd"][0]
    assert np.max(np.abs(a["i_cmd"] - b["i_cmd"])) > 0.1 * abs(a["i_cmd"][0])
    # removing the filter again restores the plain behaviour
    filtered.set_filter(1, FilterSpec())
    filtered.disable()
    filtered.run(1)
    np.testing.assert_array_equal(filtered._coef[0], discrete_coefficients(FilterSpec(), TS_V))


# ====================================================================================== 4. faults


def assert_power_off_latched(fw: Firmware, fault: str, ticks: int) -> None:
    """The drive stays faulted with the power stage off for `ticks` further ticks."""
    start = fw.recorder.written
    fw.run(ticks)
    rec = fw.recorder.snapshot(fw.recorder.written - start)
    st = fw.status()
    assert st.state == "fault" and fault in st.faults
    assert np.all(rec.i_cmd == 0.0) and np.all(rec.i == 0.0)
    assert fw.plant_state()[0] == 0.0


def test_overspeed_latches_and_clears() -> None:
    # viscous friction tau = J/b = 0.1 s lets the coasting speed decay below the threshold
    fw = Firmware(make_plant(b=1.5e-3), 8192)
    events = Events()
    fw.add_listener(events)
    fw.set_parameter("limits.overspeed", 50.0)
    fw.enable()
    place(fw, theta0=mid_count(), omega0=80.0, i=1.0)
    fw.run(1)  # the first backward difference after placing the plant has no history: v = 0
    assert fw.status().state == "enabled"
    fw.run(1)
    st = fw.status()
    assert st.state == "fault" and st.faults == ("overspeed",) and st.tick == 2
    assert fw.plant_state()[0] == 0.0 and st.current == 0.0
    assert [e for e, _ in events.calls] == ["fault"] and events.calls[0][1].state == "fault"
    assert_power_off_latched(fw, "overspeed", 2000)  # 0.5 s: speed falls to 80 e^-5 = 0.5 rad/s
    assert abs(fw.status().velocity) < 5.0  # well below the threshold now, yet the fault stays latched
    with pytest.raises(CommandError, match="overspeed"):
        fw.enable()
    assert fw.status().state == "fault"
    fw.clear_faults()
    assert fw.status().state == "disabled" and fw.status().faults == ()
    fw.enable()
    fw.run(100)
    assert fw.status().state == "enabled"
    assert len(events.calls) == 1


def test_overspeed_from_a_velocity_command() -> None:
    fw = Firmware(make_plant(), 8192)
    events = Events()
    fw.add_listener(events)
    fw.set_parameter("limits.overspeed", 20.0)
    fw.command_velocity(100.0)
    fw.enable()
    fw.run(400)
    rec = fw.recorder.snapshot()
    trip = int(np.argmax(np.abs(rec.v) > 20.0))
    assert abs(rec.v[trip]) > 20.0
    [st] = events.of("fault")
    assert st.faults == ("overspeed",) and st.tick == trip + 1  # the very tick the estimate passed it
    assert np.all(rec.i_cmd[trip + 1 :] == 0.0) and np.all(rec.i[trip + 1 :] == 0.0)


def test_current_clamp_time_fault() -> None:
    clamp_time = 0.01  # 40 ticks
    fw = Firmware(make_plant(), 8192)
    events = Events()
    fw.add_listener(events)
    fw.set_parameters({"limits.current": 1.0, "limits.clamp_time_s": clamp_time})
    fw.command_velocity(300.0)  # Kp e = 15 A >> 1 A, and at 1 A the motor reaches only 60 rad/s in 10 ms
    fw.enable()
    t_enable = fw.status().time_s
    fw.run(200)
    [st] = events.of("fault")
    assert st.faults == ("current_clamp_time",)
    assert abs(st.time_s - t_enable - clamp_time) <= 3 * TS_V
    rec = fw.recorder.snapshot()
    faulted = st.tick - 1
    assert np.all(rec.i_cmd[:faulted] == 1.0)  # clamped all the while
    assert np.all(rec.i_cmd[faulted + 1 :] == 0.0)
    assert fw.status().state == "fault" and fw.plant_state()[0] == 0.0


def test_bad_plant_state_faults_and_restarts_finite() -> None:
    fw = Firmware(make_plant(), 8192)
    events = Events()
    fw.add_listener(events)
    fw.enable()
    fw.run(10)
    place(fw, theta0=0.2, omega0=math.nan)
    fw.run(1)
    st = fw.status()
    assert st.state == "fault" and st.faults == ("bad_plant_state",)
    assert [e for e, _ in events.calls] == ["fault"]
    assert np.all(np.isfinite(fw.plant_state()))
    fw.run(50)
    rec = fw.recorder.snapshot(50)
    for channel, values in rec.as_dict().items():
        assert np.all(np.isfinite(values)), channel
    assert np.all(rec.v == 0.0)  # restarted at rest
    fw.clear_faults()
    fw.command_velocity(10.0)
    fw.enable()
    fw.run(400)
    assert fw.status().state == "enabled"
    assert fw.status().velocity == pytest.approx(10.0, abs=1.0)  # the loop works again


def test_set_plant_state_with_nan_position_is_taken_whole_and_faults_on_the_next_tick() -> None:
    # set_plant_state takes a non-finite state as it is (a plant that blew up is what the fault is
    # for); the loop latches bad_plant_state on its next tick and restarts the plant at rest.
    fw = Firmware(make_plant(), 1024)
    x = fw.plant_state()
    x[1], x[0] = math.nan, 0.25
    fw.set_plant_state(x)
    np.testing.assert_array_equal(fw.plant_state(), x)  # every entry, the NaN too
    assert fw.status().faults == ()
    fw.run(1)
    assert fw.status().state == "fault" and fw.status().faults == ("bad_plant_state",)
    np.testing.assert_array_equal(fw.plant_state(), np.zeros_like(x))


def test_raise_fault_host_heartbeat() -> None:
    fw = Firmware(make_plant(), 4096)
    fw.set_parameter("limits.fault_reaction", "coast")  # power off at once; braking: test_fault_reaction
    events = Events()
    fw.add_listener(events)
    fw.command_velocity(20.0)
    fw.enable()
    fw.run(40)
    assert fw.plant_state()[0] != 0.0
    fw.raise_fault(bus.FAULT_HOST_HEARTBEAT)
    st = fw.status()
    assert st.state == "fault" and st.faults == ("host_heartbeat_lost",)
    assert fw.plant_state()[0] == 0.0
    [(event, at)] = events.calls
    assert event == "fault" and at.faults == ("host_heartbeat_lost",)
    assert_power_off_latched(fw, "host_heartbeat_lost", 100)
    with pytest.raises(CommandError):
        fw.enable()
    with pytest.raises(ValueError):
        fw.raise_fault(3)
    fw.clear_faults()
    assert fw.status().state == "disabled"
    fw.enable()
    assert fw.status().state == "enabled"


def test_kernel_fault_during_excitation_stops_it_and_tells_both() -> None:
    fw = Firmware(make_plant(), 4096)
    events = Events()
    fw.add_listener(events)
    fw.set_parameter("limits.overspeed", 30.0)
    start_current_step(fw, 2.0)  # 12000 rad/s^2: past 30 rad/s in ~3 ms
    fw.run(100)
    st = fw.status()
    assert st.faults == ("overspeed",) and not st.exciting and st.excitation_end == "stopped"
    assert sorted(e for e, _ in events.calls) == ["excitation_end", "fault"]


# ====================================================================================== 5. excitation


def test_excitation_refusals() -> None:
    fw = Firmware(make_plant(), 1024)
    fw.set_parameters({"excitation.kind": "step", "excitation.amplitude": 1.0})
    with pytest.raises(ExcitationRefused, match="not enabled"):
        fw.start_excitation()
    fw.enable()
    fw.set_parameter("excitation.kind", "off")
    with pytest.raises(ExcitationRefused, match="off"):
        fw.start_excitation()
    # velocity injection: |command| + |offset| + peak must stay within limits.velocity (100 rad/s)
    fw.set_parameters({"limits.velocity": 100.0, "excitation.kind": "step", "excitation.amplitude": 70.0})
    for offset in (40.0, -40.0):
        fw.set_parameter("excitation.velocity_offset", offset)
        with pytest.raises(ExcitationRefused, match="limits.velocity"):
            fw.start_excitation()
    fw.set_parameter("excitation.velocity_offset", 25.0)
    fw.command_velocity(10.0)
    with pytest.raises(ExcitationRefused, match="limits.velocity"):
        fw.start_excitation()
    fw.command_velocity(-5.0)
    fw.start_excitation()  # 5 + 25 + 70 = 100: allowed (limits are inclusive)
    assert fw.exciting
    fw.stop_excitation()
    # current injection: the peak must stay within limits.current
    fw.command_velocity(0.0)
    fw.set_parameters(
        {"limits.current": 2.0, "excitation.injection": "current", "excitation.velocity_offset": 0.0}
    )
    fw.set_parameter("excitation.amplitude", 2.5)
    with pytest.raises(ExcitationRefused, match="limits.current"):
        fw.start_excitation()
    # a PRBS peaks at A (1 + 1/(2^n - 1)) after removing its mean: amplitude = limit is already too much
    fw.set_parameters({"excitation.kind": "prbs", "excitation.amplitude": 2.0, "excitation.prbs_bits": 7})
    with pytest.raises(ExcitationRefused, match="limits.current"):
        fw.start_excitation()
    fw.set_parameter("excitation.amplitude", 1.9)
    fw.start_excitation()
    assert fw.exciting
    fw.disable()
    with pytest.raises(ExcitationRefused):
        fw.start_excitation()
    assert issubclass(ExcitationRefused, CommandError)


def test_excitation_settings_locked_while_exciting() -> None:
    fw = Firmware(make_plant(), 1024)
    fw.set_parameters({"excitation.kind": "prbs", "excitation.amplitude": 1.0, "velocity_loop.Kp": 0.01})
    fw.enable()
    fw.start_excitation()
    for name, value in [("excitation.amplitude", 2.0), ("excitation.kind", "chirp")]:
        with pytest.raises(DeviceStateError):
            fw.set_parameter(name, value)
    with pytest.raises(DeviceStateError):
        fw.set_parameters({"velocity_loop.Kp": 0.03, "excitation.prbs_divider": 2})
    assert fw.get("excitation.amplitude") == 1.0 and fw.get("velocity_loop.Kp") == 0.01
    fw.set_parameter("velocity_loop.Kp", 0.02)  # other settings stay writable
    fw.set_filter(1, FilterSpec(type="lowpass1", fP=500.0))
    assert fw.get("velocity_loop.Kp") == 0.02 and fw.exciting
    fw.run(10)
    fw.stop_excitation()
    fw.set_parameter("excitation.amplitude", 2.0)
    assert fw.get("excitation.amplitude") == 2.0


def test_device_state_error_names_the_excitation_setting() -> None:
    fw = Firmware(make_plant(), 1024)
    fw.set_parameters({"excitation.kind": "prbs", "excitation.amplitude": 1.0, "velocity_loop.Kp": 0.01})
    fw.enable()
    fw.start_excitation()
    with pytest.raises(DeviceStateError) as info:
        fw.set_parameters({"velocity_loop.Kp": 0.03, "excitation.prbs_divider": 2})
    assert info.value.name == "excitation.prbs_divider"


def play(fw: Firmware, ticks: int, after: int = 50) -> tuple[int, int, Any]:
    """Start the excitation, run `ticks`, stop, run `after`; return (start tick, stop tick, recording)."""
    fw.run(20)
    start = fw.status().tick
    fw.start_excitation()
    fw.run(ticks)
    stop = fw.status().tick
    fw.stop_excitation()
    fw.run(after)
    rec = fw.recorder.snapshot()
    assert np.array_equal(rec.tick, np.arange(rec.tick.size))  # the recording index is the tick
    return start, stop, rec


def test_prbs_is_played_exactly_with_the_offset() -> None:
    fw = Firmware(make_plant(), 8192)
    offset, command = 5.0, 3.0
    fw.set_parameters(
        {
            "velocity_loop.Kp": 0.01,
            "velocity_loop.Tn": 0.0,
            "excitation.kind": "prbs",
            "excitation.amplitude": 2.0,
            "excitation.prbs_bits": 7,
            "excitation.prbs_divider": 3,
            "excitation.velocity_offset": offset,
        }
    )
    fw.command_velocity(command)
    fw.enable()
    start, stop, rec = play(fw, 1000)  # 1000 ticks > one period of 127 * 3 = 381
    seq = excitation_sequence(ExcitationSpec(kind="prbs", amplitude=2.0, prbs_bits=7, prbs_divider=3))
    assert seq.period_ticks == 381
    during = slice(start, stop)
    np.testing.assert_array_equal(rec.excitation[during], seq.value_at(np.arange(stop - start)))
    np.testing.assert_array_equal(rec.excitation[:start], 0.0)
    np.testing.assert_array_equal(rec.excitation[stop:], 0.0)
    # r = command + offset + excitation while exciting, the bare command otherwise
    np.testing.assert_allclose(rec.r[during] - rec.excitation[during], command + offset, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(rec.r[:start], command)
    np.testing.assert_array_equal(rec.r[stop:], command)


@pytest.mark.parametrize(
    ("changes", "spec"),
    [
        (
            {"excitation.ms_f_lo_hz": 20.0, "excitation.ms_f_hi_hz": 400.0},
            ExcitationSpec(
                kind="multisine", amplitude=0.3, ms_period_s=0.05, ms_f_lo_hz=20.0, ms_f_hi_hz=400.0
            ),
        ),
        (
            {"excitation.ms_f1_hz": 40.0, "excitation.ms_f2_hz": 120.0, "excitation.ms_f5_hz": 360.0},
            ExcitationSpec(kind="multisine", amplitude=0.3, ms_period_s=0.05, ms_freqs=(40.0, 120.0, 360.0)),
        ),
    ],
    ids=["band", "list"],
)
def test_multisine_is_played_exactly(changes: dict[str, float], spec: ExcitationSpec) -> None:
    fw = Firmware(make_plant(), 8192)
    fw.set_parameters(
        {
            "velocity_loop.Kp": 0.0,
            "velocity_loop.Tn": 0.0,
            "excitation.kind": "multisine",
            "excitation.injection": "current",
            "excitation.amplitude": 0.3,
            "excitation.ms_period_s": 0.05,
            **changes,
        }
    )
    fw.enable()
    start, stop, rec = play(fw, 500)  # 2.5 periods of 200 ticks
    seq = excitation_sequence(spec)
    during = slice(start, stop)
    np.testing.assert_array_equal(rec.excitation[during], seq.value_at(np.arange(stop - start)))
    # Kp = 0: the current command is the injected excitation itself; r carries no excitation
    np.testing.assert_array_equal(rec.i_cmd[during], rec.excitation[during])
    np.testing.assert_array_equal(rec.r, 0.0)
    np.testing.assert_array_equal(rec.i_cmd[stop:], 0.0)


def test_chirp_ends_by_itself() -> None:
    fw = Firmware(make_plant(), 8192)
    events = Events()
    fw.add_listener(events)
    fw.set_parameters(
        {
            "velocity_loop.Kp": 0.01,
            "excitation.kind": "chirp",
            "excitation.amplitude": 1.0,
            "excitation.chirp_f0_hz": 50.0,
            "excitation.chirp_f1_hz": 200.0,
            "excitation.chirp_duration_s": 0.05,  # 200 ticks
        }
    )
    fw.enable()
    fw.run(5)
    start = fw.status().tick
    seq = fw.start_excitation()
    fw.run(300)
    st = fw.status()
    assert not st.exciting and st.excitation_end == "complete" and st.state == "enabled"
    [at] = events.of("excitation_end")
    assert at.tick == start + 200 + 1  # the tick after the last sample noticed the end
    rec = fw.recorder.snapshot()
    spec = ExcitationSpec(
        kind="chirp", amplitude=1.0, chirp_f0_hz=50.0, chirp_f1_hz=200.0, chirp_duration_s=0.05
    )
    np.testing.assert_array_equal(seq.samples, excitation_sequence(spec).samples)
    np.testing.assert_array_equal(rec.excitation[start : start + 200], seq.samples)
    np.testing.assert_array_equal(rec.excitation[start + 200 :], 0.0)


def test_max_duration_ends_a_prbs() -> None:
    fw = Firmware(make_plant(), 8192)
    events = Events()
    fw.add_listener(events)
    fw.set_parameters(
        {
            "velocity_loop.Kp": 0.01,
            "excitation.kind": "prbs",
            "excitation.amplitude": 1.0,
            "excitation.max_duration_s": 0.02,  # 80 ticks
        }
    )
    fw.enable()
    start = fw.status().tick
    fw.start_excitation()
    fw.run(200)
    st = fw.status()
    assert not st.exciting and st.excitation_end == "max_duration"
    [at] = events.of("excitation_end")
    assert at.excitation_end == "max_duration"
    rec = fw.recorder.snapshot()
    played = np.flatnonzero(rec.excitation != 0.0)
    # exactly 0.02 s of excitation (a PRBS chip is never 0 after removing the mean)
    assert played[0] == start and played[-1] == start + 79 and played.size == 80


def test_velocity_limit_ends_the_excitation() -> None:
    fw = Firmware(make_plant(), 8192)
    events = Events()
    fw.add_listener(events)
    fw.set_parameter("limits.velocity", 10.0)
    start_current_step(fw, 1.0)  # 6000 rad/s^2: past 10 rad/s after ~2 ms
    fw.run(100)
    st = fw.status()
    assert not st.exciting and st.excitation_end == "limit"
    assert st.state == "enabled"  # the limit ends the excitation, it is no fault
    rec = fw.recorder.snapshot()
    over = int(np.argmax(np.abs(rec.v) > 10.0))
    assert np.abs(rec.v[over]) > 10.0
    [at] = events.of("excitation_end")
    assert at.tick == over + 1  # ended in the very tick the estimate passed the limit
    np.testing.assert_array_equal(rec.excitation[over + 1 :], 0.0)


def test_disable_stops_the_excitation() -> None:
    fw = Firmware(make_plant(), 8192)
    fw.set_parameters({"velocity_loop.Kp": 0.01, "excitation.kind": "prbs", "excitation.amplitude": 1.0})
    fw.enable()
    fw.start_excitation()
    fw.run(30)
    assert fw.plant_state()[0] != 0.0
    fw.disable()
    st = fw.status()
    assert st.state == "disabled" and not st.exciting and st.excitation_end == "stopped"
    assert fw.plant_state()[0] == 0.0  # the power stage conducts no current once off
    fw.run(20)
    rec = fw.recorder.snapshot(20)
    np.testing.assert_array_equal(rec.excitation, 0.0)
    np.testing.assert_array_equal(rec.i_cmd, 0.0)
    np.testing.assert_array_equal(rec.i, 0.0)


# ====================================================================================== 6. recorder


def test_recorder_ring_bound_order_and_streaming() -> None:
    small = Firmware(make_plant(), recorder_capacity=64)
    big = Firmware(make_plant(), recorder_capacity=4096)
    for fw in (small, big):
        fw.command_velocity(15.0)
        fw.enable()
        fw.run(200)
    snap = small.recorder.snapshot()
    assert len(snap) == 64  # the capacity, not the 200 ticks written
    np.testing.assert_array_equal(snap.tick, np.arange(136, 200))
    # the ring holds exactly the latest samples, in time order
    full = big.recorder.snapshot()
    for name, values in snap.as_dict().items():
        np.testing.assert_array_equal(values, full.as_dict()[name][136:200], err_msg=name)
    np.testing.assert_array_equal(small.recorder.snapshot(last=10).tick, np.arange(190, 200))

    signals, cursor, lost = small.recorder.read_since(0)
    assert (len(signals), cursor, lost) == (64, 200, 136)
    small.run(30)
    signals, cursor, lost = small.recorder.read_since(cursor)
    assert (cursor, lost) == (230, 0)
    np.testing.assert_array_equal(signals.tick, np.arange(200, 230))
    np.testing.assert_array_equal(signals.v, small.recorder.snapshot(last=30).v)
    signals, cursor2, lost = small.recorder.read_since(cursor)
    assert len(signals) == 0 and cursor2 == cursor and lost == 0
    small.run(100)  # more than the ring holds: the reader fell behind by 100 - 64
    signals, cursor, lost = small.recorder.read_since(cursor)
    assert (cursor, lost) == (330, 36)
    np.testing.assert_array_equal(signals.tick, np.arange(266, 330))
    with pytest.raises(ValueError):
        Recorder(0)


# ====================================================================================== 7. velocity noise


def standing_noise(seed: int, n: int = 8000) -> np.ndarray:
    fw = Firmware(make_plant(velocity_noise=0.5), recorder_capacity=n, seed=seed)
    fw.run(n)
    assert np.all(fw.plant_state() == 0.0)  # the noise is on the estimate only, the plant stands still
    return fw.recorder.snapshot().v


def test_velocity_noise_statistics_and_seed() -> None:
    n = 8000
    v = standing_noise(1, n)
    # n = 8000 samples: the std estimate has a relative spread of 1/sqrt(2n) = 0.8 %, 5 % is 6 sigma;
    # the mean's spread is 0.5/sqrt(n) = 0.0056 rad/s, 0.03 rad/s is 5 sigma
    assert np.std(v) == pytest.approx(0.5, rel=0.05)
    assert abs(np.mean(v)) < 0.03
    # white: the lag-1 autocorrelation has a spread of 1/sqrt(n) = 0.011
    rho = np.corrcoef(v[:-1], v[1:])[0, 1]
    assert abs(rho) < 0.05
    # Gaussian: 68.3 % within one sigma (spread 0.5 %)
    assert np.mean(np.abs(v) < 0.5) == pytest.approx(0.6827, abs=0.025)
    np.testing.assert_array_equal(standing_noise(1, n), v)  # reproducible
    other = standing_noise(2, n)
    assert not np.array_equal(other, v)
    assert abs(np.corrcoef(other, v)[0, 1]) < 0.05  # an independent sequence, not a shifted copy


# ====================================================================================== 8. current loop


def rise_time_63(rec_i: np.ndarray, target: float, start: int) -> float:
    """Time (s) from the tick the step was commanded until i first reaches 63.2 % (linear interpolation)."""
    level = (1.0 - math.exp(-1.0)) * target
    k = int(np.argmax(rec_i >= level))
    assert rec_i[k] >= level
    frac = (level - rec_i[k - 1]) / (rec_i[k] - rec_i[k - 1])
    return (k - 1 + frac - start) * TS_V


def current_step_record(dc_bus_v: float, amplitude: float, ticks: int = 100) -> tuple[int, np.ndarray]:
    fw = Firmware(make_plant(J=J_LOCKED, dc_bus_v=dc_bus_v), 4096)
    fw.run(10)
    start = start_current_step(fw, amplitude)
    fw.run(ticks)
    assert abs(fw.plant_state()[2]) < 1e-3  # the rotor is effectively locked
    return start, fw.recorder.snapshot().i


def test_current_loop_step_response() -> None:
    start, i = current_step_record(560.0, 1.0)
    assert np.all(i[: start + 2] == 0.0)  # one Ts_v computation delay, then one Ts_i voltage delay
    # the PI cancels L/R, so the loop is close to a first-order lag at current_loop_hz (tau = 133 us),
    # started one Ts_v after the command (the reference is held from the next tick) plus the one-sample
    # voltage delay Ts_i; the discrete loop's extra lag and overshoot shift this by less than a tick
    expected = TS_V + TS_I + 1.0 / (2.0 * math.pi * CURRENT_LOOP_HZ)
    assert abs(rise_time_63(i, 1.0, start) - expected) <= 2 * TS_V
    assert i[start + 40] == pytest.approx(1.0, rel=0.01)  # settled after 10 ms (~75 time constants)
    assert i[-1] == pytest.approx(1.0, rel=0.01)

    # the contract's discrete loop, step by step: u[n] = Kp_i (e[n] + Ts_i/Ti_i sum e), applied from n+1
    # to the exact ZOH model of R and L (locked rotor, no back-EMF)
    a = math.exp(-R * TS_I / L)
    b = (1.0 - a) / R
    kp_i, ki_i = 2.0 * math.pi * CURRENT_LOOP_HZ * L, TS_I * R / L
    cur, e_sum, u_prev = 0.0, 0.0, 0.0
    model = []
    for step in range(4 * (i.size - start - 1)):
        if step % 4 == 0:
            model.append(cur)
        e = (1.0 if step >= 4 else 0.0) - cur  # the reference takes over at the tick after the command
        e_sum += e
        u = kp_i * (e + ki_i * e_sum)
        cur = a * cur + b * u_prev
        u_prev = u
    # 1e-5 A: what the locked rotor's residual back-EMF and rounding can account for
    np.testing.assert_allclose(i[start : start + len(model)], model, rtol=0, atol=1e-5)


def test_voltage_clamp_limits_current_slope() -> None:
    amplitude = 5.0
    dc_bus_v = 60.0
    u_max = dc_bus_v / math.sqrt(3.0)  # 34.6 V, far below Kp_i * 5 A = 226 V
    start, slow = current_step_record(dc_bus_v, amplitude)
    _, fast = current_step_record(560.0, amplitude)
    # L di/dt = u - R i <= u_max: no tick may gain more than u_max Ts_v / L
    assert np.max(np.diff(slow)) <= u_max * TS_V / L * (1 + 1e-9)
    # while the voltage is clamped the current charges the winding like an RL circuit at u_max,
    # i(t) = u_max/R (1 - exp(-R t/L)), from the first current step that applies it (one Ts_v + one Ts_i)
    for k in (start + 2, start + 3):
        t = (k - start - 1) * TS_V - TS_I
        assert slow[k] == pytest.approx(u_max / R * (1.0 - math.exp(-R * t / L)), rel=1e-6)
        assert slow[k] < 0.8 * amplitude
    assert rise_time_63(slow, amplitude, start) > rise_time_63(fast, amplitude, start) + TS_V
    assert slow[start + 80] == pytest.approx(amplitude, rel=0.01)  # settles to the reference in 20 ms
    assert fast[start + 80] == pytest.approx(amplitude, rel=0.01)
