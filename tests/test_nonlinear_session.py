"""Friction and backlash by default (issue 13, item 5): the session compares two standstill measurements
at different amplitudes, and where the response depends on the amplitude it measures, designs and
verifies in motion; a linear plant stays at standstill; a given velocity offset is used as it is."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
from conftest import KP_MEAS, PLANTS, plant_named, prbs_measurement
from sessions import tune

from drive_emulator.contract.filters import FilterSpec
from drive_emulator.contract.model import closed_loop_response, open_loop_response, plant_response
from drive_emulator.contract.plant import Plant
from drive_emulator.contract.timing import TS_V
from tuner_host.logfile import read_log
from tuner_host.procedure import (
    REGIME_Z_LIMIT,
    linear_amplitude,
    quantisation_variance,
    regime_check,
    regime_pair,
    settle_periods,
)
from tuner_host.replay import Frames, replay_frames

TARGET_DB = 1.0
FRICTION = PLANTS / "two-mass-1to5-friction-backlash.toml"


def linear_part(plant: Plant) -> Plant:
    """The plant with Coulomb friction and backlash set to 0: what the loop sees in motion."""
    loads = tuple(dataclasses.replace(load, coulomb=0.0, backlash=0.0) for load in plant.loads)
    return dataclasses.replace(plant, motor=dataclasses.replace(plant.motor, coulomb=0.0), loads=loads)


def peaking_db(plant: Plant, result: dict) -> float:
    """max |T| in dB of the design in `result` (report.json) on `plant`, exactly, on a dense grid."""
    filters = [FilterSpec(**f) for f in result["filters"]]
    f_hz = np.geomspace(0.1, 0.5 / TS_V, 20000)
    L = open_loop_response(plant, result["Kp"], result["Tn"], filters, f_hz)
    return float(20 * np.log10(np.max(np.abs(closed_loop_response(L)))))


@pytest.fixture(scope="module")
def friction_default(tmp_path_factory):
    """The default session, no options, on the friction and backlash plant (report folder and log)."""
    tmp = tmp_path_factory.mktemp("friction-default")
    report, firmware = tune(FRICTION, tmp)
    return report, firmware, tmp / "report"


def test_default_session_on_friction_measures_in_motion_and_holds_on_the_linear_part(friction_default):
    report, firmware, _ = friction_default
    assert report["outcome"] == "tuned"
    regime = report["regime"]
    check = regime["check"]
    assert check["depends"] is True and regime["depends_on_regime"] is True
    assert max(check["z_magnitude_p90"], check["z_phase_p90"]) > REGIME_Z_LIMIT
    offset = regime["velocity_offset"]
    assert regime["regime"] == "moving" and offset > 0
    # measured, verified and stepped at the offset, with the friction's sign kept while measuring
    assert report["measurement"]["excitation"]["velocity_offset"] == offset
    assert regime["velocity_min"] > 0
    assert float(firmware.get("excitation.velocity_offset")) == offset  # the verification's
    step_r = report["curves"]["step"]["r"]
    assert step_r[0] == pytest.approx(offset + 5.0, abs=0.05)
    assert regime["text"] in report["messages"] and check["text"] in report["messages"]
    assert 0 < report["timing"]["travel_rad"] <= 500.0
    assert report["timing"]["drive_time_s"] <= 10.0
    # measured at the amplitude that keeps the coupling preloaded in motion
    motion = regime["motion"]
    assert motion is not None and motion["text"] in report["messages"]
    assert motion["chosen_amplitude"] < motion["amplitude"]
    assert (
        report["measurement"]["excitation"]["amplitude"] == regime["amplitude"] == motion["chosen_amplitude"]
    )
    # so the chain fitted to it is the plant's linear part: c = 74.0 Nm/rad, f_AR = 50 Hz
    assert report["mechanics"]["couplings"][0]["c"]["value"] == pytest.approx(74.022, rel=0.02)
    # the acceptance figure: the tuning on the plant's linear part keeps the target within 0.5 dB
    peak = peaking_db(linear_part(plant_named("two-mass-1to5-friction-backlash")), report["result"])
    print(f"peaking on the linear part {peak:.2f} dB")
    assert peak <= TARGET_DB + 0.5


def test_replay_of_the_default_friction_session_gives_the_identical_report(friction_default):
    report, _, folder = friction_default
    replayed = replay_frames(Frames.from_log(read_log(folder / "session.log")), 1, TARGET_DB)
    assert len(replayed) == 1
    same = json.loads(json.dumps(replayed[0]))
    live = json.loads(json.dumps(report))
    for key in ("regime", "result", "measurement", "plant_frf", "coherence", "predicted", "verified"):
        assert same[key] == live[key], key
    assert same["curves"]["step"] == live["curves"]["step"]
    assert same["outcome"] == live["outcome"] == "tuned"


def test_a_linear_plant_is_detected_as_linear_and_measured_at_standstill(montech_session):
    report = montech_session.report
    regime = report["regime"]
    assert regime["check"]["depends"] is False and regime["check"]["bins"] >= 20
    assert regime["regime"] == "standstill" and regime["velocity_offset"] == 0.0
    assert report["measurement"]["excitation"]["velocity_offset"] == 0.0
    assert report["timing"]["travel_rad"] == 0.0


def test_a_given_velocity_offset_overrides_the_regime_check(tmp_path):
    """Given 20 rad/s on the friction plant: no regime check (the ranging runs at the offset too), the
    offset given is the one measured, verified and stepped at (the check would have chosen the
    excitation's amplitude, 32 rad/s)."""
    report, firmware = tune(FRICTION, tmp_path, report=False, velocity_offset=20.0)
    assert report["outcome"] == "tuned"
    regime = report["regime"]
    assert regime["check"] is None and regime["depends_on_regime"] is None
    assert regime["regime"] == "moving" and regime["velocity_offset"] == 20.0
    assert "no amplitude comparison" in regime["text"]
    assert report["measurement"]["excitation"]["velocity_offset"] == 20.0
    assert float(firmware.get("excitation.velocity_offset")) == 20.0
    assert report["curves"]["step"]["r"][0] == pytest.approx(25.0, abs=0.05)


def test_travel_limit_stops_a_session_that_would_move_too_far(tmp_path):
    from tuner_host.session import TuningError

    with pytest.raises(TuningError, match="travel limit is 10 rad: raise --travel-limit"):
        tune(FRICTION, tmp_path, report=False, travel_limit_rad=10.0)


@pytest.mark.parametrize("stem", ["montech-belt", "rigid-motor"])
def test_quantisation_variance_explains_the_standstill_error(stem):
    """At standstill the encoder's quantisation error repeats every period, so the scatter misses it:
    against the exact linear L (contract.model) the measured L's error, normalised by scatter plus
    ``quantisation_variance``, is about |N(0, 1)| (90th percentile 1.645); without the quantisation
    term it is several times that."""
    plant = plant_named(stem)
    quantum = 2 * math.pi / plant.drive.encoder_counts / TS_V
    amplitude = 400 * quantum
    m = prbs_measurement(plant, bits=10, periods=3, amplitude=amplitude).estimate()
    band = (m.freq_hz >= 10) & (m.freq_hz <= 1000)
    exact = KP_MEAS * plant_response(plant, m.freq_hz[band])
    error = np.abs(np.log(m.L[band] / exact))  # magnitude and phase together: |ln ratio|
    scatter = m.L_variance[band] / np.abs(m.L[band]) ** 2
    with_q = np.percentile(error / np.sqrt(scatter + quantisation_variance(m, amplitude, quantum)[band]), 90)
    without_q = np.percentile(error / np.sqrt(scatter), 90)
    # |ln ratio| / sigma of a complex normal is Rayleigh: its 90th percentile is sqrt(ln 10) = 1.52
    assert 0.8 < with_q < 2.5, with_q
    assert without_q > 2 * with_q, (with_q, without_q)


def test_regime_check_separates_friction_from_a_linear_plant():
    """The offline firmware at two amplitudes (x4) on the friction plant and on its linear part."""
    plant = plant_named("two-mass-1to5-friction-backlash")
    quantum = 2 * math.pi / plant.drive.encoder_counts / TS_V
    kp = float(np.float32(2 * math.pi * 20 * plant.motor.J / plant.motor.kt))
    results = {}
    for name, p in (("friction", plant), ("linear", linear_part(plant))):
        a1, a2 = 8.0, 32.0
        m1 = prbs_measurement(p, kp=kp, bits=9, periods=3, amplitude=a1).estimate()
        m2 = prbs_measurement(p, kp=kp, bits=9, periods=3, amplitude=a2).estimate()
        results[name] = regime_check(m1, a1, m2, a2, quantum)
    assert results["friction"]["depends"] is True
    assert results["linear"]["depends"] is False
    assert results["linear"]["z_magnitude_p90"] < REGIME_Z_LIMIT / 1.5
    assert results["friction"]["difference_db_p90"] > 1.0


def test_regime_pair_is_the_last_measurement_and_the_latest_at_another_amplitude():
    m = object()  # the pairing reads only the amplitudes
    assert regime_pair([(8.0, m), (32.0, m)]) == (0, 1)
    assert regime_pair([(2.0, m), (8.0, m), (32.0, m), (32.0, m)]) == (1, 3)  # a repeat at one amplitude
    assert regime_pair([(32.0, m)]) is None and regime_pair([]) is None


def _linear_error_db(plant: Plant, m, kp: float, band: tuple[float, float]) -> float:
    """90th percentile over the bins in `band` (Hz) of |20 log10 |L / L_exact||, L_exact the linear
    part's exact P-only loop (contract.model)."""
    f = m.freq_hz
    k = (f >= band[0]) & (f <= band[1])
    exact = kp * plant_response(linear_part(plant), f[k])
    return float(np.percentile(np.abs(20 * np.log10(np.abs(m.L[k] / exact))), 90))


def test_linear_amplitude_in_motion_keeps_the_coupling_preloaded():
    """In motion at 32 rad/s the friction plant's response still depends on the amplitude (the
    excitation's torque opens the backlash against the load friction's preload): against its linear
    part the loop misses by dB near the modes. ``linear_amplitude`` reads the friction current and the
    excitation's current from one short settled measurement, and at the amplitude it chooses the loop
    in motion is the linear part's within a few tenths of a dB."""
    plant = plant_named("two-mass-1to5-friction-backlash")
    kp = float(np.float32(2 * math.pi * 20 * plant.motor.J / plant.motor.kt))
    offset, amplitude = 32.0, 32.0
    short = prbs_measurement(
        plant, kp=kp, bits=9, periods=1 + settle_periods(511), amplitude=amplitude, velocity_offset=offset
    )
    motion = linear_amplitude(short.capture(), kp)
    # the load's 0.1 Nm and the motor's 0.02 Nm of Coulomb friction, as current
    assert motion["friction_current"] == pytest.approx(0.12 / plant.motor.kt, rel=0.05)
    chosen = motion["chosen_amplitude"]
    assert chosen < amplitude and motion["current_peak"] * chosen / amplitude <= motion["friction_current"]
    band = (20.0, 300.0)
    errors = {}
    for a in (amplitude, chosen):
        m = prbs_measurement(plant, kp=kp, bits=11, periods=3, amplitude=a, velocity_offset=offset).estimate()
        errors[a] = _linear_error_db(plant, m, kp, band)
    print(errors)
    assert errors[amplitude] > 1.0
    assert errors[chosen] < 0.3


def test_linear_amplitude_keeps_an_amplitude_below_the_friction():
    """A capture whose excitation current stays below the friction current is not halved."""
    plant = plant_named("two-mass-1to5-friction-backlash")
    kp = float(np.float32(2 * math.pi * 20 * plant.motor.J / plant.motor.kt))
    short = prbs_measurement(
        plant, kp=kp, bits=9, periods=1 + settle_periods(511), amplitude=2.0, velocity_offset=32.0
    )
    motion = linear_amplitude(short.capture(), kp)
    assert motion["current_peak"] <= motion["friction_current"]
    assert motion["chosen_amplitude"] == 2.0 and "stays below the friction preload" in motion["text"]
