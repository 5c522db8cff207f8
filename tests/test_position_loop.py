"""Tests of the firmware's position loop, feedforward, position faults and set-point modes, against
independent computations: the analytic velocity closed loop of contract/model.py for the position loop's
frequency response (drive-model.md: L_pos = Kv T Ts_v / (1 - z^-1)), the profile generator for the
demand, and the documented interpolation law of the cyclic mode."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from drive_emulator.contract import bus
from drive_emulator.contract.excitation import ExcitationSpec, excited_bins
from drive_emulator.contract.filters import FilterSpec
from drive_emulator.contract.model import closed_loop_response, open_loop_response
from drive_emulator.contract.plant import Plant, load_plant
from drive_emulator.contract.profile import sample_profile
from drive_emulator.contract.timing import TS_V
from drive_emulator.firmware import CommandError, ExcitationRefused, Firmware
from drive_emulator.params import ParameterRangeError

PACKAGED = sorted((Path(__file__).resolve().parent.parent / "drive_emulator" / "plants").glob("*.toml"))


def _plant(stem: str) -> Plant:
    return load_plant(next(p for p in PACKAGED if p.stem == stem))


def _position_closed_loop(plant: Plant, kp: float, tn: float, kv: float, f_hz: np.ndarray) -> np.ndarray:
    """T_pos = L_pos / (1 + L_pos), L_pos = Kv T Ts_v / (1 - z^-1), T the model's velocity closed loop."""
    t_vel = closed_loop_response(open_loop_response(plant, kp, tn, [FilterSpec()] * 4, f_hz))
    z = np.exp(1j * 2 * np.pi * f_hz * TS_V)
    l_pos = kv * t_vel * TS_V / (1.0 - 1.0 / z)
    return l_pos / (1.0 + l_pos)


def _position_drive(plant: Plant, settings: dict | None = None, capacity: int = 1 << 16) -> Firmware:
    firmware = Firmware(plant, recorder_capacity=capacity)
    firmware.set_parameters(settings or {})
    firmware.enable()
    firmware.set_control_mode("position")
    return firmware


# ------------------------------------------------------------------ frequency response
@pytest.mark.parametrize(
    ("stem", "kp", "tn", "kv"), [("rigid-motor", 0.15, 0.01, 60.0), ("montech-belt", 0.1, 0.02, 15.0)]
)
def test_position_closed_loop_matches_the_velocity_loop_model(stem, kp, tn, kv):
    """A multisine at the position demand (position injection): theta_q / theta_ref on the excited bins
    equals Kv T Ts/(1 - z^-1) / (1 + ...) computed from the analytic velocity closed loop T."""
    plant = _plant(stem)
    freqs = (3.0, 6.0, 12.0, 25.0, 50.0, 100.0, 150.0, 250.0)
    spec = dict(kind="multisine", amplitude=0.02, ms_period_s=1.0)
    settings = {"velocity_loop.Kp": kp, "velocity_loop.Tn": tn, "position_loop.Kv": kv}
    settings.update({f"excitation.{name}": value for name, value in spec.items()})
    settings.update({f"excitation.ms_f{i + 1}_hz": f for i, f in enumerate(freqs)})
    settings["excitation.injection"] = "position"
    firmware = _position_drive(plant, settings, capacity=3 * 4000)
    firmware.start_excitation()
    firmware.run(4000)  # one period to settle
    firmware.run(2 * 4000)
    assert firmware.exciting
    rec = firmware.recorder.snapshot(2 * 4000)
    n = 4000
    bins = excited_bins(ExcitationSpec(**spec, ms_freqs=freqs))
    assert bins.size == len(freqs)
    ref = np.fft.rfft(rec.theta_ref.reshape(2, n), axis=1).mean(axis=0)[bins]
    out = np.fft.rfft(rec.theta.reshape(2, n), axis=1).mean(axis=0)[bins]
    measured = out / ref
    f = bins / (n * TS_V)
    model = _position_closed_loop(plant, kp, tn, kv, f)
    gain_db = 20 * np.log10(np.abs(measured) / np.abs(model))
    phase_deg = np.degrees(np.angle(measured / model))
    assert np.max(np.abs(gain_db)) < 0.2, f"gain off by {np.max(np.abs(gain_db)):.2f} dB"
    assert np.max(np.abs(phase_deg)) < 2.0, f"phase off by {np.max(np.abs(phase_deg)):.1f} deg"
    # the loop is doing something: the model's closed loop falls well below 0 dB within the band
    assert np.abs(model).min() < 0.5


@pytest.mark.parametrize("path", PACKAGED, ids=lambda p: p.stem)
def test_default_position_gain_is_safe_on_every_packaged_plant(path):
    """With the default velocity-loop gains, the default Kv keeps the position loop's peaking within 1 dB
    (model), and a default move ends in the position window without a fault (firmware)."""
    plant = load_plant(path)
    firmware = Firmware(plant, recorder_capacity=1 << 15)
    p = firmware.params
    f = np.geomspace(0.05, 1999.0, 4000)
    t_pos = _position_closed_loop(
        plant,
        float(p.get("velocity_loop.Kp")),
        float(p.get("velocity_loop.Tn")),
        float(p.get("position_loop.Kv")),
        f,
    )
    assert 20 * np.log10(np.abs(t_pos).max()) < 1.0
    firmware.enable()
    firmware.set_control_mode("position")
    duration = firmware.move_to(1.0)
    firmware.run_for(duration + 4.0)
    status = firmware.status()
    assert status.state == "enabled" and status.faults == ()
    assert status.profile_done and status.in_position_window
    assert abs(status.position - 1.0) <= float(p.get("position_loop.position_window"))


# ------------------------------------------------------------------ feedforward
def _move_following_error(kff_v: float, kff_a: float) -> np.ndarray:
    plant = _plant("rigid-motor")
    settings = {
        "velocity_loop.Kp": 0.15,
        "velocity_loop.Tn": 0.01,
        "position_loop.Kv": 60.0,
        "position_loop.kff_v": kff_v,
        "position_loop.kff_a": kff_a,
        "position_loop.J_ff": plant.motor.J,
        "profile.velocity": 100.0,
        "profile.acceleration": 5000.0,
        "profile.deceleration": 5000.0,
        "profile.jerk": 5e5,
    }
    firmware = _position_drive(plant, settings)
    duration = firmware.move_to(5.0)
    firmware.run_for(duration + 0.1)
    rec = firmware.recorder.snapshot(round((duration + 0.1) / TS_V))
    assert firmware.status().faults == ()
    return rec.theta_ref - rec.theta


def test_feedforward_cuts_the_following_error_more_than_tenfold():
    """Rigid plant, J_ff exact, a jerk-limited move (measured: peak 1.5 rad without feedforward, 38 mrad with
    velocity feedforward, 7 mrad with both)."""
    with_ff = _move_following_error(1.0, 1.0)
    velocity_only = _move_following_error(1.0, 0.0)
    without = _move_following_error(0.0, 0.0)
    assert np.abs(without).max() > 10 * np.abs(with_ff).max()
    assert np.sqrt(np.mean(without**2)) > 10 * np.sqrt(np.mean(with_ff**2))
    # the acceleration feedforward does its part: the velocity loop need not build the current itself
    assert np.sqrt(np.mean(velocity_only**2)) > 3 * np.sqrt(np.mean(with_ff**2))


def test_the_demand_is_the_profile_sampled_at_the_ticks():
    firmware = _position_drive(_plant("rigid-motor"), {"profile.jerk": 1e4})
    start_tick = firmware.status().tick
    start = firmware.status().position_demand
    duration = firmware.move_to(0.5, relative=True)
    ticks = round(duration / TS_V) + 20
    firmware.run(ticks)
    rec = firmware.recorder.snapshot(ticks)
    from drive_emulator.contract.profile import plan_move

    p = firmware.params
    profile = plan_move(
        start,
        0.0,
        0.0,
        start + 0.5,
        *(float(p.get(f"profile.{n}")) for n in ("velocity", "acceleration", "deceleration", "jerk")),
    )
    expected_p, expected_v, _ = sample_profile(profile, (rec.tick - start_tick) * TS_V)
    np.testing.assert_allclose(rec.theta_ref, expected_p, rtol=0, atol=1e-12)
    np.testing.assert_allclose(rec.w_ref, expected_v, rtol=0, atol=1e-9)
    assert rec.theta_ref[-1] == start + 0.5


# ------------------------------------------------------------------ faults and refusals
def test_following_error_fault_latches_until_cleared():
    settings = {
        "position_loop.kff_v": 0.0,
        "position_loop.following_error_window": 0.05,
        "position_loop.following_error_time_s": 0.01,
        "limits.fault_reaction": "coast",  # power off at once; braking: test_fault_reaction.py
    }
    firmware = _position_drive(_plant("rigid-motor"), settings)
    at_fault = []
    firmware.add_listener(lambda event, status: at_fault.append(status))
    firmware.move_to(2.0)
    firmware.run_for(0.5)
    status = firmware.status()
    assert status.state == "fault" and status.faults == ("following_error",)
    assert status.fault_bits == bus.FAULT_FOLLOWING_ERROR
    rec = firmware.recorder.snapshot()
    over = np.abs(rec.theta_ref - rec.theta) > 0.05
    first_over = int(np.argmax(over))
    # the error stayed over the window from first_over on; the fault latches in the tick that makes the
    # run longer than the time-out (40 ticks): the 41st tick over, not one tick sooner or later
    time_out = 40
    assert np.all(over[first_over : first_over + time_out + 1])
    fault_tick = int(rec.tick[first_over]) + time_out
    assert at_fault[0].tick == fault_tick + 1  # ticks run, so the fault tick's index + 1
    assert rec.i_cmd[first_over + time_out] != 0.0 and rec.i_cmd[first_over + time_out + 1] == 0.0
    firmware.run_for(0.2)
    assert firmware.status().faults == ("following_error",)
    with pytest.raises(CommandError):
        firmware.enable()
    firmware.clear_faults()
    assert firmware.status().state == "disabled" and firmware.status().faults == ()
    firmware.enable()
    firmware.run_for(0.05)
    status = firmware.status()
    assert status.state == "enabled" and abs(status.following_error) < 0.01  # bumpless after the fault


def test_no_following_error_fault_with_a_wide_window():
    settings = {"position_loop.kff_v": 0.0, "position_loop.following_error_window": 10.0}
    firmware = _position_drive(_plant("rigid-motor"), settings)
    firmware.move_to(2.0)
    firmware.run_for(0.5)
    assert firmware.status().state == "enabled"


def test_travel_window_fault():
    firmware = Firmware(_plant("rigid-motor"))
    firmware.set_parameter("limits.travel_window", 0.5)
    firmware.enable()
    firmware.set_travel_window(0.0)
    at_fault = []
    firmware.add_listener(lambda event, status: at_fault.append(status))
    firmware.command_velocity(10.0)
    firmware.run_for(0.04)
    assert firmware.status().state == "enabled"
    firmware.run_for(0.1)
    assert firmware.status().faults == ("travel_window",)
    assert 0.5 < at_fault[0].position < 0.5 + 10.0 * TS_V * 1.01  # the first tick outside
    firmware.clear_faults()
    firmware.set_travel_window(None)
    firmware.enable()
    firmware.run_for(0.01)
    assert firmware.status().state == "enabled"


def test_target_outside_the_limits_is_refused_and_nothing_changes():
    firmware = _position_drive(
        _plant("rigid-motor"), {"limits.position_max": 1.0, "limits.position_min": -1.0}
    )
    firmware.move_to(0.5)
    firmware.run(40)
    before = firmware.status()
    with pytest.raises(ParameterRangeError) as error:
        firmware.move_to(1.5)
    assert error.value.name == "target_position" and error.value.too_high is True
    with pytest.raises(ParameterRangeError):
        firmware.move_to(-1.2, relative=True)  # -0.7 + ... relative to the demand: below -1
    with pytest.raises(ParameterRangeError):
        firmware.cyclic_position(-1.01, 1e-3)
    assert firmware.status() == before
    firmware.set_parameter("limits.travel_window", 0.6)
    firmware.set_travel_window(0.0)
    with pytest.raises(ParameterRangeError, match="travel window"):
        firmware.move_to(0.7)
    firmware.run(4000)
    assert abs(firmware.status().position - 0.5) < 0.01  # the first move went on, untouched


def test_position_injection_refused_in_velocity_mode_and_outside_the_travel_window():
    settings = {
        "excitation.kind": "multisine",
        "excitation.amplitude": 0.1,
        "excitation.injection": "position",
    }
    firmware = Firmware(_plant("rigid-motor"))
    firmware.set_parameters(settings)
    firmware.enable()
    with pytest.raises(ExcitationRefused, match="position mode"):
        firmware.start_excitation()
    firmware.set_control_mode("position")
    firmware.set_parameter("limits.travel_window", 0.05)
    firmware.set_travel_window(0.0)
    with pytest.raises(ExcitationRefused, match="travel window"):
        firmware.start_excitation()
    firmware.set_parameter("limits.travel_window", 0.5)
    firmware.start_excitation()
    with pytest.raises(CommandError):
        firmware.set_control_mode("velocity")
    firmware.run(400)
    rec = firmware.recorder.snapshot(400)
    np.testing.assert_allclose(rec.theta_ref, rec.excitation, atol=1e-12)  # demand 0 + the injection


# ------------------------------------------------------------------ bumpless switch
def test_switch_into_position_mode_is_bumpless():
    plant = _plant("rigid-motor")
    firmware = Firmware(plant, recorder_capacity=1 << 14)
    firmware.enable()
    firmware.set_load_torque(0.3)  # the integral holds a current against it
    firmware.run_for(1.0)
    before = firmware.status()
    assert abs(before.current_command + 0.3 / plant.motor.kt) < 0.02
    firmware.set_control_mode("position")
    status = firmware.status()
    assert status.position_demand == before.position and status.following_error == 0.0
    firmware.run(200)
    rec = firmware.recorder.snapshot(200)
    assert np.max(np.abs(rec.i_cmd - before.current_command)) < 0.01
    assert np.max(np.abs(rec.theta - before.position)) < 1e-3
    assert firmware.status().control_mode == "position"


# ------------------------------------------------------------------ cyclic position
def test_cyclic_position_follows_a_ramp_with_linear_interpolation():
    """1 ms SYNC: each target is reached one period after it was sent, linearly in between; velocity
    feedforward the segment slope."""
    plant = _plant("rigid-motor")
    firmware = _position_drive(
        plant, {"velocity_loop.Kp": 0.15, "velocity_loop.Tn": 0.01, "position_loop.Kv": 60.0}
    )
    period = 1e-3
    speed = 5.0  # rad/s
    start = firmware.status().position_demand
    ticks = round(period / TS_V)
    first_tick = firmware.status().tick
    targets = start + speed * period * np.arange(1, 301)
    for target in targets:
        firmware.cyclic_position(float(target), period)
        firmware.run(ticks)
    rec = firmware.recorder.snapshot(ticks * targets.size)
    d = rec.tick - first_tick
    n, phase = d // ticks, (d % ticks) / ticks
    previous = np.where(n == 0, start, targets[n - 1])
    expected = previous + (targets[n] - previous) * phase
    np.testing.assert_allclose(rec.theta_ref, expected, rtol=0, atol=1e-12)
    np.testing.assert_allclose(rec.w_ref, speed, rtol=1e-9)
    late = d > 0.2 / TS_V
    assert np.max(np.abs(rec.theta_ref[late] - rec.theta[late])) < 2e-3  # the motor follows
    # no SYNC: the segment ends at the last target and the demand holds it at rest
    firmware.run(20)
    status = firmware.status()
    assert status.position_demand == targets[-1] and status.velocity_demand == 0.0 and status.profile_done


def test_cyclic_acceleration_feedforward_is_the_slope_change():
    """A parabola sent per SYNC: with the acceleration feedforward on a rigid plant the current follows
    J a / kt (the slope change over the period)."""
    plant = _plant("rigid-motor")
    settings = {"position_loop.kff_a": 1.0, "position_loop.J_ff": plant.motor.J, "velocity_loop.Kp": 0.0}
    firmware = _position_drive(plant, {**settings, "position_loop.Kv": 0.0, "position_loop.kff_v": 0.0})
    period, accel = 1e-3, 200.0
    times = period * np.arange(1, 101)
    for t in times:
        firmware.cyclic_position(float(0.5 * accel * t * t), period)
        firmware.run(4)
    rec = firmware.recorder.snapshot(4 * 98)
    np.testing.assert_allclose(rec.i_cmd, plant.motor.J * accel / plant.motor.kt, rtol=1e-9)


def test_cyclic_velocity_interpolates_the_command():
    firmware = Firmware(_plant("rigid-motor"), recorder_capacity=1 << 12)
    firmware.enable()
    firmware.cyclic_velocity(4.0, 1e-3)
    firmware.run(4)
    firmware.run(4)
    rec = firmware.recorder.snapshot(8)
    np.testing.assert_allclose(rec.w_ref, [0.0, 1.0, 2.0, 3.0, 4.0, 4.0, 4.0, 4.0])
    np.testing.assert_allclose(rec.r, rec.w_ref)
    firmware.command_velocity(1.0)
    firmware.run(1)
    assert firmware.recorder.snapshot(1).r[0] == 1.0


def test_halt_stops_the_move_with_the_deceleration():
    firmware = _position_drive(_plant("rigid-motor"), {"profile.deceleration": 400.0})
    firmware.move_to(100.0)
    firmware.run_for(0.2)  # at 20 rad/s cruise
    demand = firmware.status()
    assert demand.velocity_demand == pytest.approx(20.0)
    duration = firmware.halt()
    assert duration == pytest.approx(20.0 / 400.0)
    firmware.run_for(duration + 0.01)
    status = firmware.status()
    assert status.profile_done and status.velocity_demand == 0.0
    # the stop starts at the next tick's demand
    expected = demand.position_demand + 20.0 * TS_V + 20.0**2 / 800.0
    assert status.position_demand == pytest.approx(expected, abs=1e-9)


def test_bad_commands_are_refused():
    firmware = Firmware(_plant("rigid-motor"))
    with pytest.raises(ParameterRangeError):
        firmware.set_control_mode("torque")
    firmware.enable()
    with pytest.raises(CommandError, match="position mode"):
        firmware.move_to(1.0)
    with pytest.raises(ParameterRangeError, match="target velocity"):
        firmware.cyclic_velocity(1e5, 1e-3)
    firmware.set_control_mode("position")
    with pytest.raises(ParameterRangeError, match="period"):
        firmware.cyclic_position(0.0, 0.0)
    with pytest.raises(CommandError, match="velocity mode"):
        firmware.cyclic_velocity(1.0, 1e-3)
    assert math.isfinite(firmware.status().position_demand)


def test_offsets_act_in_the_cyclic_modes_only():
    firmware = Firmware(_plant("rigid-motor"), recorder_capacity=1 << 12)
    firmware.set_parameter("velocity_loop.Kp", 0.0)  # the current command is the offset alone
    firmware.enable()
    firmware.set_offsets(velocity_rad_s=2.0, current_a=0.5)
    firmware.command_velocity(1.0)
    firmware.run(4)
    rec = firmware.recorder.snapshot(1)
    assert (rec.r[0], rec.i_cmd[0]) == (1.0, 0.0)  # profile velocity: no offsets
    firmware.cyclic_velocity(1.0, 1e-3)
    firmware.run(4)
    rec = firmware.recorder.snapshot(1)
    assert rec.r[0] == pytest.approx(3.0) and rec.i_cmd[0] == pytest.approx(0.5)
    firmware.command_velocity(1.0)
    firmware.run(1)
    rec = firmware.recorder.snapshot(1)
    assert (rec.r[0], rec.i_cmd[0]) == (1.0, 0.0)
    with pytest.raises(ParameterRangeError, match="current_offset"):
        firmware.set_offsets(current_a=1e3)


def test_quick_stop_uses_its_deceleration():
    firmware = _position_drive(_plant("rigid-motor"), {"profile.quick_stop_deceleration": 2000.0})
    firmware.move_to(100.0)
    firmware.run_for(0.2)
    assert firmware.quick_stop() == pytest.approx(20.0 / 2000.0)


def test_profile_done_and_in_position_window_at_the_exact_tick():
    """profile_done turns true at the first status whose last tick ran the demand at the target (tick >
    end tick), in_position_window when the error has been within the window for the window time after
    that (an independent count over the recorded error)."""
    window, window_ticks = 1e-3, 200
    settings = {"position_loop.position_window": window, "position_loop.position_window_time_s": 0.05}
    settings.update({"velocity_loop.Kp": 0.15, "velocity_loop.Tn": 0.01, "position_loop.Kv": 60.0})
    firmware = _position_drive(_plant("rigid-motor"), settings)
    start_tick = firmware.status().tick
    duration = firmware.move_to(0.5)
    end_tick = start_tick + math.ceil(duration / TS_V)  # the first tick whose sample is the target
    n = end_tick - start_tick + window_ticks + 400
    seen = []
    for _ in range(n):
        firmware.run(1)
        status = firmware.status()
        seen.append((status.tick, status.profile_done, status.in_position_window, status.position_demand))
    ticks, done, in_window, demand = (np.array(column) for column in zip(*seen, strict=True))
    first_done = int(ticks[np.argmax(done)])
    assert first_done == end_tick + 1 and np.all(done[ticks >= first_done])
    assert demand[ticks == first_done][0] == 0.5 and demand[ticks == first_done - 1][0] != 0.5
    rec = firmware.recorder.snapshot(n)
    inside = np.abs(rec.theta_ref - rec.theta) <= window
    # the first status tick T > end_tick + window_ticks - 1 after window_ticks recorded samples inside
    expected = next(
        int(rec.tick[i]) + 1
        for i in range(rec.tick.size)
        if rec.tick[i] + 1 >= end_tick + window_ticks and np.all(inside[i - window_ticks + 1 : i + 1])
    )
    first_in = int(ticks[np.argmax(in_window)])
    assert in_window.any() and first_in == expected
    assert first_in >= end_tick + window_ticks


def test_offline_simulation_of_a_move():
    from drive_emulator.simulate import simulate

    result = simulate(_plant("rigid-motor"), 1.0, position_target=0.5)
    assert result.status.control_mode == "position" and result.status.in_position_window
    assert result.signals.theta_ref[-1] == 0.5 and abs(result.signals.theta[-1] - 0.5) < 0.01


# ------------------------------------------------------------------ review of issue 14
@pytest.mark.parametrize("stop", ["halt", "move_to"])
def test_stop_or_move_right_after_a_cyclic_step_plans_from_zero_acceleration(stop):
    """Within a linear CSP segment the demand's acceleration is 0 (the acceleration feedforward it carries
    is the slope change): a jerk-limited halt or move planned from there is short and stays near. (Taking
    the held slope change, 1e4 rad/s^2, at face value made a 26 s halt ending 66143 rad away.)"""
    jerk, decel = 1e4, 1000.0
    settings = {"profile.jerk": jerk, "profile.deceleration": decel, "limits.position_max": 1.0}
    firmware = _position_drive(_plant("rigid-motor"), settings)
    firmware.cyclic_position(0.01, 1e-3)  # a step: 10 rad/s, slope change 1e4 rad/s^2
    firmware.run(2)
    p, v = firmware.status().position_demand + 10.0 * TS_V, 10.0  # the next tick's demand state
    from drive_emulator.contract.profile import plan_move, plan_stop

    if stop == "halt":
        duration = firmware.halt()
        expected = plan_stop(p, v, 0.0, decel, jerk)
    else:
        duration = firmware.move_to(0.02)
        prm = firmware.params
        limits = [float(prm.get(f"profile.{n}")) for n in ("velocity", "acceleration", "deceleration")]
        expected = plan_move(p, v, 0.0, 0.02, *limits, jerk)
    assert duration == pytest.approx(expected.duration, rel=1e-12) and duration < 0.2
    firmware.run(round(duration / TS_V) + 400)
    rec = firmware.recorder.snapshot(round(duration / TS_V) + 400)
    sampled, _, _ = sample_profile(expected, (rec.tick - rec.tick[0]) * TS_V)
    np.testing.assert_allclose(rec.theta_ref, sampled, rtol=0, atol=1e-12)
    assert rec.theta_ref.max() < 0.4
    assert firmware.status().position_demand == pytest.approx(expected.target, abs=1e-12)
    assert firmware.status().state == "enabled"


@pytest.mark.parametrize("which", ["halt", "quick_stop"])
def test_a_stop_never_plans_a_demand_beyond_the_software_limits(which):
    """Moving towards position_max with a deceleration that cannot stop before it: the stop brakes just
    hard enough to end exactly at the limit (documented choice), the demand never beyond it."""
    settings = {
        "limits.position_max": 1.0,
        "profile.deceleration": 50.0,
        "profile.quick_stop_deceleration": 50.0,
        "position_loop.following_error_window": 0.0,
    }
    firmware = _position_drive(_plant("rigid-motor"), settings)
    period = 1e-3
    position = 0.0
    while position < 0.8:  # CSP at 10 rad/s towards the limit
        position += 10.0 * period
        firmware.cyclic_position(position, period)
        firmware.run(4)
    p_next = firmware.status().position_demand + 10.0 * TS_V
    duration = getattr(firmware, which)()
    # 10 rad/s would need 1 rad at 50 rad/s^2; the room is 1 - p_next: v^2 / (2 room)
    assert duration == pytest.approx(10.0 / (100.0 / (2 * (1.0 - p_next))), rel=1e-9)
    firmware.run(round(duration / TS_V) + 100)
    rec = firmware.recorder.snapshot(round(duration / TS_V) + 100)
    assert rec.theta_ref.max() <= 1.0
    assert firmware.status().position_demand == pytest.approx(1.0, abs=1e-12)
    # a demand already at the limit and moving towards it stops at once
    firmware.set_parameter("limits.position_max", firmware.status().position_demand)
    firmware.cyclic_position(firmware.status().position_demand, period)
    assert getattr(firmware, which)() == 0.0


def test_a_late_sync_gives_no_acceleration_feedforward_spike():
    """A ramp sent per SYNC (5 rad/s, 1 ms = 4 ticks) with one SYNC two ticks late and the next two early:
    the segment after the late SYNC keeps the previous slope as its "slope before" (feedforward 0 on it),
    not 0 (a spike of slope / period = 5000 rad/s^2); only the early SYNC's real slope change remains."""
    plant = _plant("rigid-motor")
    settings = {"position_loop.kff_a": 1.0, "position_loop.J_ff": plant.motor.J, "velocity_loop.Kp": 0.0}
    firmware = _position_drive(plant, {**settings, "position_loop.Kv": 0.0, "position_loop.kff_v": 0.0})
    speed, period = 5.0, 1e-3
    ticks_per_sync = [4] * 40
    ticks_per_sync[20], ticks_per_sync[21] = 6, 2
    for index, ticks in enumerate(ticks_per_sync):
        firmware.cyclic_position(speed * period * (index + 1), period)
        firmware.run(ticks)
    rec = firmware.recorder.snapshot(sum(ticks_per_sync))
    a_ff = rec.i_cmd * plant.motor.kt / plant.motor.J
    after_late = sum(ticks_per_sync[:21])  # the two ticks of the segment sent after the late SYNC
    np.testing.assert_allclose(a_ff[after_late : after_late + 2], 0.0, atol=1e-6)
    # the early SYNC cuts its segment at half: 7.5 rad/s for one period, then 5 again (after the first
    # segment, from rest: 5 / period)
    assert np.abs(a_ff[4:]).max() == pytest.approx(2.5 / period, rel=1e-9)


def test_relative_move_is_from_the_present_demand():
    firmware = _position_drive(_plant("rigid-motor"))
    firmware.run_for(firmware.move_to(1.0) + 0.01)
    assert firmware.status().position_demand == 1.0
    duration = firmware.move_to(0.25, relative=True)
    firmware.run_for(duration + 0.01)
    assert firmware.status().position_demand == pytest.approx(1.25, abs=1e-12)  # absolute: 0.25
    firmware.set_parameter("limits.position_max", 1.5)
    with pytest.raises(ParameterRangeError, match="target position"):
        firmware.move_to(0.5, relative=True)  # 1.75 > 1.5; 0.5 absolute would be allowed
    assert firmware.status().profile_done and firmware.status().position_demand == pytest.approx(1.25)


def test_a_profile_longer_than_the_trajectory_buffer_is_sampled_exactly():
    from drive_emulator.contract.profile import plan_move
    from drive_emulator.firmware import TRAJECTORY_CHUNK_TICKS

    limits = {"profile.jerk": 1e3, "profile.velocity": 20.0, "profile.acceleration": 50.0}
    firmware = _position_drive(_plant("rigid-motor"), {**limits, "profile.deceleration": 30.0})
    start_tick, start = firmware.status().tick, firmware.status().position_demand
    duration = firmware.move_to(30.0)
    total = math.ceil(duration / TS_V) + 50
    assert total > 2 * TRAJECTORY_CHUNK_TICKS
    rng = np.random.default_rng(0)
    done = 0
    while done < total:  # run() calls of random lengths, status reads in between
        n = int(rng.integers(1, 700))
        firmware.run(n)
        done += n
        if rng.random() < 0.3:
            firmware.status()
    rec = firmware.recorder.snapshot(done)
    expected = plan_move(start, 0.0, 0.0, 30.0, 20.0, 50.0, 30.0, 1e3)
    p, v, _ = sample_profile(expected, (rec.tick - start_tick) * TS_V)
    np.testing.assert_array_equal(rec.theta_ref, p)
    np.testing.assert_array_equal(rec.w_ref, v)
    assert firmware.status().faults == ()


def test_acceleration_feedforward_joins_after_the_filter_chain():
    """With a low-pass of 20 Hz in the chain and the PI off, the current is the feedforward J a / kt at
    once: the feedforward does not pass through the filters (it would be smoothed over ~8 ms)."""
    plant = _plant("rigid-motor")
    settings = {"position_loop.kff_a": 1.0, "position_loop.J_ff": plant.motor.J, "velocity_loop.Kp": 0.0}
    firmware = Firmware(plant, recorder_capacity=1 << 12)
    firmware.set_parameters({**settings, "position_loop.Kv": 0.0, "position_loop.kff_v": 0.0})
    firmware.set_filter(1, FilterSpec(type="lowpass1", fP=20.0))
    firmware.enable()
    firmware.set_control_mode("position")
    accel, period = 200.0, 1e-3
    for t in period * np.arange(1, 21):
        firmware.cyclic_position(float(0.5 * accel * t * t), period)
        firmware.run(4)
    rec = firmware.recorder.snapshot(4 * 20)
    # the first segment's slope change is (0.1 - 0) / 1 ms over 1 ms = 100; then 200 from the second on
    np.testing.assert_allclose(rec.i_cmd[:4], plant.motor.J * 100.0 / plant.motor.kt, rtol=1e-9)
    np.testing.assert_allclose(rec.i_cmd[4:], plant.motor.J * accel / plant.motor.kt, rtol=1e-9)


def test_software_limits_must_keep_min_below_max():
    firmware = Firmware(_plant("rigid-motor"))
    firmware.set_parameters({"limits.position_min": -1.0, "limits.position_max": 1.0})
    revision = firmware.params.revision
    for changes in (
        {"limits.position_min": 2.0},
        {"limits.position_max": -2.0},
        {"limits.position_min": 0.5, "limits.position_max": 0.4},
    ):
        with pytest.raises(ParameterRangeError, match="position_min") as refused:
            firmware.set_parameters(changes)
        assert refused.value.name in changes
        assert firmware.get("limits.position_min") == -1.0 and firmware.get("limits.position_max") == 1.0
        assert firmware.params.revision == revision  # nothing changed
    firmware.set_parameters({"limits.position_min": 3.0, "limits.position_max": 4.0})  # together: fine
    firmware.set_parameter("limits.position_min", 4.0)  # min == max is allowed
