"""The diagnostic load torque (object 0x2140): it acts at the load, is bounded and cleared, and the
disturbance benchmark built on it (benchmarks/disturbance.py) agrees with an independent simulation."""

from __future__ import annotations

import dataclasses
import math
import time

import numpy as np
import pytest
import scipy.signal
from canopen import SdoAbortedError
from canopen.sdo.constants import ABORT_VALUE_TOO_HIGH
from conftest import PLANTS
from sessions import bench

from benchmarks.disturbance import RECOVERY_BAND, load_step_response, rated_torque_nm
from drive_emulator.contract import bus
from drive_emulator.contract.current_loop import design_current_loop
from drive_emulator.contract.dynamics import continuous_matrices, zoh_discretize
from drive_emulator.contract.filters import FilterSpec, discrete_coefficients
from drive_emulator.contract.plant import Plant, load_plant
from drive_emulator.contract.timing import STEPS_PER_TICK, TS_I, TS_V
from drive_emulator.firmware import CommandError, Firmware
from drive_emulator.params import ParameterRangeError
from tuner_host.client import DriveError

MONTECH = PLANTS / "montech-belt.toml"
# A PI + lag2 tuning of montech-belt (the paper strategy's, 33 Hz crossover): an input to the
# disturbance measurement, any stable design would do.
TUNING = {
    "velocity_loop.Kp": 0.1576,
    "velocity_loop.Tn": 0.03129,
    "filter1.type": "lag2",
    "filter1.fZ": 142.44,
    "filter1.fP": 74.25,
    "filter1.DZ": 0.5,
    "filter1.DP": 0.5,
}


# ------------------------------------------------------------------------------------- the torque acts
def test_load_torque_accelerates_a_rigid_plant_at_torque_over_inertia() -> None:
    """Power stage off (no control, no current): the motor of a rigid plant accelerates at T / J."""
    plant = load_plant(PLANTS / "rigid-motor.toml")
    firmware = Firmware(plant)
    torque = 1.2
    firmware.set_load_torque(torque)
    n_ticks = 40
    firmware.run(n_ticks)
    t = n_ticks * TS_V
    x = firmware.plant_state()
    assert x[0] == 0.0
    assert x[2] == pytest.approx(torque / plant.motor.J * t, rel=1e-9)  # omega
    assert x[1] == pytest.approx(torque / plant.motor.J * t**2 / 2.0, rel=1e-9)  # theta


def test_load_torque_acts_on_the_last_mass() -> None:
    """On the two-mass belt, power stage off: the torque enters at the load (which moves first) and
    the total momentum grows at exactly T (no friction to ground)."""
    plant = load_plant(MONTECH)
    j_motor, j_load = plant.inertias()
    firmware = Firmware(plant)
    torque = -2.0
    firmware.set_load_torque(torque)
    firmware.run(1)
    _, _, _, w_motor, w_load = firmware.plant_state()
    assert w_load == pytest.approx(torque * TS_V / j_load, rel=0.02)  # the belt barely acts in 250 us
    assert abs(w_motor) < 0.02 * abs(w_load)
    firmware.run(399)
    _, _, _, w_motor, w_load = firmware.plant_state()
    assert j_motor * w_motor + j_load * w_load == pytest.approx(torque * 400 * TS_V, rel=1e-9)


# ------------------------------------------------------------------------- bounded and cleared (firmware)
def test_load_torque_beyond_the_peak_torque_is_refused_and_the_old_value_kept() -> None:
    plant = load_plant(MONTECH)
    firmware = Firmware(plant)
    peak = plant.motor.kt * plant.motor.i_max
    firmware.set_load_torque(-peak)  # the bound itself is allowed
    firmware.set_load_torque(1.5)
    for value in (peak * 1.001, -peak * 1.001, math.nan, math.inf):
        with pytest.raises(
            ParameterRangeError, match=r"load_torque\.torque .* out of range \[-13\.5, 13\.5\] Nm"
        ):
            firmware.set_load_torque(value)
        assert firmware.load_torque_nm == 1.5


def test_disable_and_faults_clear_the_load_torque() -> None:
    firmware = Firmware(load_plant(PLANTS / "rigid-motor.toml"))
    firmware.enable()
    firmware.set_load_torque(0.5)
    firmware.disable()
    assert firmware.load_torque_nm == 0.0
    firmware.set_load_torque(0.5)
    firmware.raise_fault(bus.FAULT_HOST_HEARTBEAT)  # from outside the loop
    assert firmware.load_torque_nm == 0.0
    with pytest.raises(CommandError, match="fault latched"):
        firmware.set_load_torque(0.5)  # nothing pushes a faulted machine
    firmware.clear_faults()
    # a fault the loop latches: the torque spins the free motor up to the overspeed fault
    firmware.set_load_torque(4.5)
    firmware.run_for(0.1)
    status = firmware.status()
    assert status.faults == ("overspeed",)
    assert firmware.load_torque_nm == 0.0
    w_after_fault = firmware.plant_state()[2]
    firmware.run_for(0.01)
    assert firmware.plant_state()[2] == w_after_fault  # coasting: nothing pushes it any more


# ------------------------------------------------------------------------------------------------- CAN
def test_load_torque_over_can(tmp_path) -> None:
    """SDO writes set it; out of range is refused with abort 0x06090031 and the old value kept; the
    drive's disable clears it. In real time, with the loop holding standstill: a torque on the free
    machine would spin it up to the overspeed fault (which clears it) within a fraction of a second."""
    with bench(MONTECH, tmp_path, pacing="realtime") as (drive, _, client):
        firmware = drive.firmware
        assert client.load_torque_limit() == pytest.approx(13.5, rel=1e-7)
        assert client.node.sdo[0x2140][3].raw == 1  # the load: mass 1
        client.enable()
        client.set_load_torque(2.5)
        assert firmware.load_torque_nm == 2.5 and client.load_torque() == 2.5
        with pytest.raises(
            DriveError, match=r"load_torque\.torque = 14 Nm is out of range \[-13\.5, 13\.5\]"
        ):
            client.set_load_torque(14.0)
        with pytest.raises(SdoAbortedError) as abort:
            client.node.sdo[0x2140][1].raw = 14.0
        assert abort.value.code == ABORT_VALUE_TOO_HIGH
        assert client.load_torque() == 2.5
        client.set_load_torque(1.0)
        assert client.load_torque() == 1.0
        client.disable()
        assert client.load_torque() == 0.0


def test_the_limit_as_read_over_can_is_accepted(tmp_path) -> None:
    """A peak torque that REAL32 does not hold (0.96 Nm/A * 15 A = 14.399999999999999 Nm in float64,
    14.4 off the bus): writing back the limit read from sub 2 is accepted, as the bound itself."""
    plant = load_plant(MONTECH)
    plant = dataclasses.replace(plant, motor=dataclasses.replace(plant.motor, kt=0.96))
    peak = plant.motor.kt * plant.motor.i_max
    assert float(np.float32(peak)) != peak
    with bench(plant, tmp_path, pacing="realtime") as (drive, _, client):
        client.enable()
        client.set_load_torque(-client.load_torque_limit())
        assert drive.firmware.load_torque_nm == -peak
        client.set_load_torque(0.0)


def test_host_watchdog_clears_the_load_torque(tmp_path) -> None:
    """A lost host clears the torque (and faults the enabled drive, which disables it)."""
    with bench(MONTECH, tmp_path, pacing="realtime") as (drive, _, client):
        client.start_heartbeat(0.02)
        client.arm_watchdog(100)
        client.enable()
        client.set_load_torque(0.05)
        time.sleep(0.3)  # heartbeats keep the watchdog quiet
        assert drive.firmware.load_torque_nm == 0.05
        client.stop_heartbeat()
        end = time.monotonic() + 2.0
        while drive.firmware.load_torque_nm != 0.0 and time.monotonic() < end:
            time.sleep(0.01)
        assert drive.firmware.load_torque_nm == 0.0
        while drive.firmware.status().state == "fault_reaction" and time.monotonic() < end:
            time.sleep(0.01)  # the fault reaction brakes to standstill first
        assert drive.firmware.status().state == "fault"


def test_a_load_torque_over_can_needs_an_enabled_drive(tmp_path) -> None:
    """Over the bus a non-zero torque goes only into a controlled machine: a disabled drive refuses it
    (wrong device state, the reason named) and keeps 0; 0 is always accepted."""
    with bench(MONTECH, tmp_path) as (drive, _, client):
        with pytest.raises(DriveError, match="not enabled"):
            client.set_load_torque(0.5)
        assert drive.firmware.load_torque_nm == 0.0
        client.set_load_torque(0.0)
        client.enable()
        client.set_load_torque(0.5)
        assert drive.firmware.load_torque_nm == 0.5
        client.disable()
        assert drive.firmware.load_torque_nm == 0.0


# ------------------------------------------------------------------------- the disturbance benchmark
def _linear_load_step(
    plant: Plant, kp: float, tn_s: float, filters: list[FilterSpec], torque: float, n_ticks: int
):
    """Brute-force simulation of drive-model.md's loop on the linear plant, without quantisation: the
    velocity estimate at each tick, from the tick the load torque step starts (at rest, setpoint 0)."""
    a, b_u, b_t = continuous_matrices(plant)
    ad, bd = zoh_discretize(a, np.column_stack([b_u, b_t[:, -1]]), TS_I)
    current = design_current_loop(plant)
    n = plant.n_masses
    x = np.zeros(1 + 2 * n)
    i_sum = u_prev = i_ref = theta_prev = v_sum = 0.0
    chain = [(*np.split(discrete_coefficients(spec, TS_V), [3]),) for spec in filters]
    states = [np.zeros(2) for _ in filters]
    v_out = np.empty(n_ticks)
    for k in range(n_ticks):
        v = (x[1] - theta_prev) / TS_V
        theta_prev = x[1]
        v_out[k] = v
        e = -v
        v_sum += e
        y = kp * (e + (TS_V / tn_s * v_sum if tn_s > 0 else 0.0))
        for (b, a_tail), zi in zip(chain, states, strict=True):
            out, zi[:] = scipy.signal.lfilter(b, np.r_[1.0, a_tail], [y], zi=zi)
            y = out[0]
        for _ in range(STEPS_PER_TICK):
            e_i = i_ref - x[0]
            i_sum += e_i
            u = current.kp_v_per_a * (e_i + current.integral_gain * i_sum)
            x = ad @ x + bd @ np.array([u_prev, torque])
            u_prev = u
        i_ref = y
    return v_out


def _dip_and_recovery(deviation: np.ndarray) -> tuple[float, float]:
    magnitude = np.abs(deviation)
    dip = float(magnitude.max())
    outside = np.flatnonzero(magnitude > RECOVERY_BAND * dip)
    return dip, (outside[-1] + 1) * TS_V


def test_load_step_dip_and_recovery_agree_with_a_linear_simulation() -> None:
    """On montech-belt (linear), the emulator's dip and recovery equal a brute-force simulation of the
    linear loop. The difference left is the encoder quantisation (2^20 counts: 0.024 rad/s per count
    and tick in the estimate): the dip may differ by a count or two, and the recovery by the time the
    tail takes to move a count at the band edge (its slope there is about 26 rad/s^2: 1 ms per count).
    Bounds: 4 counts on the dip (0.1 rad/s of 33), 1 ms on the recovery (measured: 0.006 rad/s, 0.5 ms)."""
    plant = load_plant(MONTECH)
    result = load_step_response(MONTECH, TUNING)
    torque = -rated_torque_nm(plant)
    assert result["torque_nm"] == torque == -plant.motor.kt * plant.motor.i_max / 3
    filters = [FilterSpec(type="lag2", fZ=142.44, fP=74.25, DZ=0.5, DP=0.5)]
    v = _linear_load_step(
        plant, TUNING["velocity_loop.Kp"], TUNING["velocity_loop.Tn"], filters, torque, 2400
    )
    dip, recovery = _dip_and_recovery(v)
    assert result["dip_rad_s"] == pytest.approx(dip, abs=0.1)
    assert result["recovery_s"] == pytest.approx(recovery, abs=1e-3)
    assert abs(result["steady_deviation_rad_s"]) < 0.03  # the integral returns it to the setpoint


def test_weak_integral_recovers_slowly_and_p_only_never() -> None:
    """The same Kp on montech-belt: Tn x 10 recovers far more slowly; without the integral the velocity
    stays off by T / (Kp kt), the torque balance kt Kp e = T of the P loop."""
    plant = load_plant(MONTECH)
    nominal = load_step_response(MONTECH, TUNING)
    weak = load_step_response(MONTECH, TUNING | {"velocity_loop.Tn": 10 * TUNING["velocity_loop.Tn"]})
    p_only = load_step_response(MONTECH, TUNING | {"velocity_loop.Tn": 0.0})
    assert nominal["recovery_s"] is not None and weak["recovery_s"] is not None
    assert weak["recovery_s"] > 5.0 * nominal["recovery_s"]
    assert p_only["recovery_s"] is None
    expected = p_only["torque_nm"] / (TUNING["velocity_loop.Kp"] * plant.motor.kt)
    assert p_only["steady_deviation_rad_s"] == pytest.approx(expected, rel=0.005)
