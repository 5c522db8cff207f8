"""The tuner's position stage (issue 14): the position loop designed from the measured velocity closed
loop, the feedforward, the position-loop measurement and the move analysis, each checked against an
independent computation (scipy.signal on a rational loop, a brute-force time-domain simulation)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import signal

from drive_emulator.contract.excitation import ExcitationSpec, excitation_sequence, excited_bins
from drive_emulator.contract.timing import TS_V
from tuner_host.position_design import (
    design_kv,
    feedforward,
    position_closed_loop,
    position_open_loop,
    position_peaking_db,
    rule_of_thumb_kv,
)
from tuner_host.position_measure import position_loop_measurement
from tuner_host.position_move import MAX_MATCH_RMS_RAD, analyse_move

FS = 1 / TS_V
# A rational stand-in for a velocity closed loop: a second-order lag with two ticks of delay,
# T(z) = z^-2 b / (1 + a1 z^-1 + a2 z^-2), unit DC gain, about 150 Hz wide with a little peaking.
_W, _ZETA = 2 * math.pi * 180.0, 0.5
_POLES = np.exp(np.roots([1.0, 2 * _ZETA * _W, _W**2]) * TS_V)
DEN_V = np.real(np.poly(_POLES))  # [1, a1, a2]
NUM_V = np.array([0.0, 0.0, DEN_V.sum()])  # z^-2, DC gain 1


def velocity_T(f_hz: np.ndarray) -> np.ndarray:
    return signal.freqz(NUM_V, DEN_V, worN=f_hz, fs=FS)[1]


def position_T_scipy(kv: float, f_hz: np.ndarray) -> np.ndarray:
    """T_pos from polynomials: L_pos = Kv Ts NUM_V / (DEN_V (1 - z^-1))."""
    num_l = kv * TS_V * NUM_V
    den_l = np.convolve(DEN_V, [1.0, -1.0])
    den = den_l + np.concatenate((num_l, np.zeros(den_l.size - num_l.size)))
    return signal.freqz(num_l, den, worN=f_hz, fs=FS)[1]


def simulate_cascade(
    theta_ref: np.ndarray, w_ref: np.ndarray, kv: float, kff_v: float, theta0: float = 0.0
) -> dict:
    """The cascade tick by tick: r[k] = Kv (theta_ref[k] - theta[k]) + kff_v w_ref[k], the velocity
    loop as the difference equation of T(z), theta[k] = theta[k-1] + Ts v[k] (v the backward
    difference of theta, as the drive's estimate)."""
    n = theta_ref.size
    theta = np.full(n, theta0)
    v = np.zeros(n)
    r = np.zeros(n)
    for k in range(n):
        if k >= 1:
            # v[k] = -a1 v[k-1] - a2 v[k-2] + b r[k-2]
            v[k] = -DEN_V[1] * v[k - 1] - (DEN_V[2] * v[k - 2] if k >= 2 else 0.0)
            v[k] += NUM_V[2] * r[k - 2] if k >= 2 else 0.0
            theta[k] = theta[k - 1] + TS_V * v[k]
        r[k] = kv * (theta_ref[k] - theta[k]) + kff_v * w_ref[k]
    return {"theta": theta, "v": v, "r": r, "e": r - v, "e_p": theta_ref - theta}


# --------------------------------------------------------------------------------------- the loop
def test_position_open_and_closed_loop_match_scipy_on_a_rational_loop() -> None:
    f = np.linspace(0.5, 1999.0, 800)
    kv = 180.0
    ours = position_closed_loop(position_open_loop(f, velocity_T(f), kv))
    np.testing.assert_allclose(ours, position_T_scipy(kv, f), rtol=1e-9, atol=1e-12)


def test_position_closed_loop_matches_a_brute_force_simulation() -> None:
    """|T_pos| and its phase at three frequencies from the steady state of a simulated sine."""
    kv = 250.0
    for f0 in (5.0, 30.0, 80.0):
        n_period = FS / f0
        n = int(round(40 * n_period))
        k = np.arange(n)
        ref = np.sin(2 * np.pi * f0 * k * TS_V)
        theta = simulate_cascade(ref, np.zeros(n), kv, 0.0)["theta"]
        tail = slice(n - int(round(20 * n_period)), n)
        basis = np.exp(-2j * np.pi * f0 * k[tail] * TS_V)
        measured = np.sum(theta[tail] * basis) / np.sum(ref[tail] * basis)
        predicted = position_closed_loop(position_open_loop(np.array([f0]), velocity_T(np.array([f0])), kv))
        assert abs(measured - predicted[0]) < 2e-3 * abs(predicted[0])


def test_design_kv_is_the_largest_gain_that_keeps_the_peaking() -> None:
    """Bisection on the bins against a brute-force scan of Kv on a dense grid with scipy's T_pos."""
    bins = np.arange(1, 1024) * FS / 2047  # an 11-bit PRBS's bins
    design = design_kv(bins, velocity_T(bins), 1.0)
    dense = np.linspace(0.2, 1999.0, 20000)
    kvs = np.linspace(0.8 * design.Kv, 1.2 * design.Kv, 401)
    peaks = np.array([20 * np.log10(np.max(np.abs(position_T_scipy(kv, dense)))) for kv in kvs])
    largest = kvs[np.flatnonzero(peaks <= 1.0)[-1]]
    assert design.Kv == pytest.approx(largest, rel=2e-3)
    assert design.peaking_db == pytest.approx(1.0, abs=1e-6)
    assert position_peaking_db(bins, velocity_T(bins), 1.01 * design.Kv) > 1.0
    # the position loop sits well inside the velocity loop
    assert 0 < design.bandwidth_hz < 180.0 and design.phase_margin_deg > 40.0


def test_design_kv_reads_only_the_masked_bins_and_refuses_bad_input() -> None:
    bins = np.arange(1, 1024) * FS / 2047
    T = velocity_T(bins)
    spoilt = T.copy()
    spoilt[bins > 600] *= 5.0  # unreliable high bins: a mask keeps them out
    mask = bins <= 600
    assert design_kv(bins, spoilt, 1.0, mask=mask).Kv == pytest.approx(design_kv(bins, T, 1.0).Kv, rel=1e-6)
    with pytest.raises(ValueError, match="peaking_db"):
        design_kv(bins, T, 0.0)
    with pytest.raises(ValueError, match="above 0 Hz"):
        position_open_loop(np.array([0.0, 1.0]), np.ones(2), 10.0)


def test_rule_of_thumb_and_feedforward() -> None:
    assert rule_of_thumb_kv(100.0) == pytest.approx(2 * math.pi * 25.0)
    ff = feedforward(3.2e-4)
    assert ff.params() == {
        "position_loop.kff_v": 1.0,
        "position_loop.kff_a": 1.0,
        "position_loop.J_ff": 3.2e-4,
    }
    with pytest.raises(ValueError, match="total inertia"):
        feedforward(float("nan"))


# ------------------------------------------------------------------------------- the measurements
def quantised(x: np.ndarray) -> np.ndarray:
    return np.rint(x / 1e-4) * 1e-4  # the stream's resolution


def test_position_loop_measurement_recovers_T_pos_from_the_stream() -> None:
    """A PRBS at the position demand through the simulated cascade; the estimator sees only the
    stream's e and v (quantised as the stream does) and the regenerated excitation."""
    spec = ExcitationSpec(kind="prbs", amplitude=1e-3, prbs_bits=9, prbs_divider=1)
    period = (1 << 9) - 1
    n = 5 * period
    start = 37
    x = np.zeros(n + start)
    x[start:] = excitation_sequence(spec).value_at(np.arange(n))
    kv = 220.0
    sim = simulate_cascade(x, np.zeros(x.size), kv, 0.0)
    tick = np.arange(x.size) + 1000
    bins = excited_bins(spec)
    m = position_loop_measurement(
        tick, quantised(sim["e"]), quantised(sim["v"]), x, kv, period, bins, 1000 + start
    )
    f = bins * FS / period
    np.testing.assert_allclose(m.freq_hz, f)
    expected = position_T_scipy(kv, f)
    assert np.max(np.abs(m.T - expected)) < 1e-3
    L_expected = position_open_loop(f, velocity_T(f), kv)
    low = f < 300
    np.testing.assert_allclose(m.L[low], L_expected[low], rtol=2e-3, atol=5e-4)  # the stream rounding


def cycloid(distance: float, duration: float):
    """A smooth test profile with exact derivatives, held at its end."""

    def sample(t: np.ndarray):
        s = np.clip(t / duration, 0.0, 1.0)
        inside = (t >= 0) & (t <= duration)
        p = distance * (s - np.sin(2 * np.pi * s) / (2 * np.pi))
        w = np.where(inside, distance / duration * (1 - np.cos(2 * np.pi * s)), 0.0)
        a = np.where(inside, distance / duration**2 * 2 * np.pi * np.sin(2 * np.pi * s), 0.0)
        return p, w, a

    return sample


@pytest.mark.parametrize("kff_v", [0.0, 1.0])
def test_analyse_move_recovers_the_following_error_exactly(kff_v: float) -> None:
    distance, duration, kv = 2.0, 0.2, 150.0
    profile = cycloid(distance, duration)
    n, k0, hold = 3000, 413, 0.7  # the profile starts at sample k0, from a demand of `hold` rad
    t = (np.arange(n) - k0) * TS_V
    p, w, _ = profile(t)
    theta_ref = hold + np.where(t >= 0, p, 0.0)
    w_ref = np.where(t >= 0, w, 0.0)
    sim = simulate_cascade(theta_ref, w_ref, kv, kff_v, theta0=hold - 3e-5)  # a small standing error
    tick = np.arange(n) + 50_000
    analysis = analyse_move(
        tick,
        quantised(sim["e"]),
        quantised(sim["v"]),
        kv,
        kff_v,
        profile,
        duration,
        distance,
        position_window_rad=1e-3,
        earliest_start_tick=50_000 + 100,
    )
    assert analysis.start_tick == 50_000 + k0
    true_error = sim["e_p"][k0:]
    # exact up to the stream's resolution over Kv (and the running sum of v's rounding)
    assert np.max(np.abs(analysis.following_error_rad - true_error)) < 2e-6
    during = slice(k0, k0 + math.ceil(duration / TS_V) + 1)
    assert analysis.following_error_peak_rad == pytest.approx(np.max(np.abs(sim["e_p"][during])), rel=1e-3)
    assert analysis.following_error_rms_rad == pytest.approx(
        np.sqrt(np.mean(sim["e_p"][during] ** 2)), rel=1e-3
    )
    # settling: the first sample after the profile from which |e_p| stays within 1 mrad
    end = k0 + math.ceil(duration / TS_V)
    outside = np.flatnonzero(np.abs(sim["e_p"][end:]) > 1e-3)
    expected_settle = (outside[-1] + 1) * TS_V if outside.size else 0.0
    assert analysis.settling_time_s == pytest.approx(expected_settle, abs=1.5 * TS_V)
    past = sim["theta"][end:] - hold - distance
    assert analysis.overshoot_rad == pytest.approx(max(0.0, past.max()), abs=1e-5)
    assert analysis.match_rms_rad < 1e-5


def test_feedforward_shrinks_the_following_error_of_the_simulated_cascade() -> None:
    """The must-hold's mechanism on the rational loop: the designed Kv with kff_v = 1 against the rule
    of thumb without feedforward (the loop here has no inertia to feed forward)."""
    bins = np.arange(1, 1024) * FS / 2047
    design = design_kv(bins, velocity_T(bins), 1.0)
    profile = cycloid(1.0, 0.15)
    n, k0 = 2400, 200
    t = (np.arange(n) - k0) * TS_V
    p, w, _ = profile(t)
    ref, w_ref = np.where(t >= 0, p, 0.0), np.where(t >= 0, w, 0.0)
    rms = {}
    for name, kv, kff in (("tuned", design.Kv, 1.0), ("rule", rule_of_thumb_kv(150.0), 0.0)):
        sim = simulate_cascade(ref, w_ref, kv, kff)
        a = analyse_move(np.arange(n), sim["e"], sim["v"], kv, kff, profile, 0.15, 1.0, 1e-3)
        rms[name] = a.following_error_rms_rad
    assert rms["rule"] > 3 * rms["tuned"]


def test_analyse_move_refuses_lost_samples_and_short_records() -> None:
    profile = cycloid(1.0, 0.1)
    tick = np.array([0, 1, 3, 4])
    with pytest.raises(ValueError, match="every tick"):
        analyse_move(tick, np.zeros(4), np.zeros(4), 100.0, 1.0, profile, 0.1, 1.0, 1e-3)
    with pytest.raises(ValueError, match="does not hold"):
        analyse_move(np.arange(100), np.zeros(100), np.zeros(100), 100.0, 1.0, profile, 0.1, 1.0, 1e-3)


# ------------------------------------------------------------------------- against the firmware itself
@pytest.fixture(scope="module")
def firmware_move() -> dict:
    """A jerk-limited move of 2 rad of the emulated drive offline (no CAN; montech-belt, Kv 80 1/s, full
    velocity feedforward), started 37 ticks into the record: the stream's e and v (rounded as the stream
    rounds them), the recorder, the planned profile and its duration."""
    from conftest import plant_named

    from drive_emulator.firmware import Firmware
    from tuner_host.position_move import planned_move

    firmware = Firmware(plant_named("montech-belt"))
    profile = {"profile.velocity": 30.0, "profile.acceleration": 1000.0, "profile.deceleration": 800.0}
    firmware.set_parameters(
        {"velocity_loop.Kp": 0.2, "velocity_loop.Tn": 0.01, "position_loop.Kv": 80.0, "profile.jerk": 4e4}
        | profile
    )
    firmware.enable()
    firmware.run(400)
    firmware.set_control_mode("position")
    firmware.run(100)
    before = firmware.recorder.written
    firmware.run(37)
    duration = firmware.move_to(2.0, relative=True)
    firmware.run(round((duration + 0.3) / TS_V))
    rec = firmware.recorder.snapshot(firmware.recorder.written - before)
    sampler, planned = planned_move(2.0, 30.0, 1000.0, 800.0, 4e4)
    return {
        "rec": rec,
        "duration": duration,
        "tick": rec.tick,
        "e": quantised(rec.e),
        "v": quantised(rec.v),
        "kv": 80.0,
        "kff_v": 1.0,
        "profile": sampler,
        "planned": planned,
        "distance": 2.0,
    }


def _analyse(move: dict, **changes):
    """``analyse_move`` of `move` (``firmware_move``) with `changes` to its entries."""
    m = {**move, **changes}
    return analyse_move(
        m["tick"], m["e"], m["v"], m["kv"], m["kff_v"], m["profile"], m["planned"], m["distance"], 0.01, 0.01
    )


def test_analyse_move_recovers_the_firmware_following_error(firmware_move) -> None:
    """The following error recovered from the stream's e and v equals the firmware's theta_ref - theta."""
    rec = firmware_move["rec"]
    assert firmware_move["planned"] == pytest.approx(firmware_move["duration"])
    analysis = _analyse(firmware_move)
    assert analysis.start_tick == rec.tick[0] + 37
    k0 = 37
    np.testing.assert_allclose(analysis.demand_rad, rec.theta_ref[k0:] - rec.theta_ref[0], atol=1e-9)
    assert np.max(np.abs(analysis.following_error_rad - (rec.theta_ref - rec.theta)[k0:])) < 2e-6


@pytest.mark.parametrize(
    "corruption",
    [
        "e one tick behind v",
        "one v sample off by 1 rad/s",
        "e and v scaled by 1.001",
        "planned distance 0.1 % long",
        "kff_v read as 0.99",
    ],
)
def test_analyse_move_refuses_a_demand_that_does_not_match_the_planned_profile(
    firmware_move, corruption: str
) -> None:
    """A misaligned or corrupted record, or a move other than the planned one, gives a following error
    off by far more than the stream's resolution: its recovered demand misses the planned profile by
    more than MAX_MATCH_RMS_RAD, and the analysis refuses it, naming the figure and the limit. The
    record itself reads far inside the limit."""
    from tuner_host.position_move import planned_move

    assert _analyse(firmware_move).match_rms_rad < MAX_MATCH_RMS_RAD / 10
    e, v = firmware_move["e"], firmware_move["v"]
    spoilt_v = v.copy()
    spoilt_v[800] += 1.0
    changes = {
        "e one tick behind v": {"e": np.concatenate(([e[0]], e[:-1]))},
        "one v sample off by 1 rad/s": {"v": spoilt_v},
        "e and v scaled by 1.001": {"e": 1.001 * e, "v": 1.001 * v},
        "planned distance 0.1 % long": {"profile": planned_move(2.002, 30.0, 1000.0, 800.0, 4e4)[0]},
        "kff_v read as 0.99": {"kff_v": 0.99},
    }[corruption]
    with pytest.raises(ValueError, match=r"match_rms_rad \S+ rad, above the limit 1e-05 rad"):
        _analyse(firmware_move, **changes)


# ---------------------------------------------------------------------------------- the live session
@pytest.fixture(scope="module")
def cascade(tmp_path_factory):
    """One live cascade session (``--loops velocity,position``) on montech-belt over the virtual bus."""
    from conftest import PLANTS, LiveSession
    from sessions import tune

    tmp = tmp_path_factory.mktemp("cascade")
    report, firmware = tune(PLANTS / "montech-belt.toml", tmp, loops=("velocity", "position"))
    return LiveSession(report, firmware, tmp / "report")


def test_cascade_session_tunes_the_position_loop(cascade) -> None:
    from conftest import plant_named

    report, firmware = cascade.report, cascade.firmware
    assert report["outcome"] == "tuned"
    position = report["position"]
    # the measured position peaking keeps the target within 0.5 dB, with the certainty of the bins
    assert position["measured"]["certain_peaking_db"] <= report["target"]["peaking_db"] + 0.5
    # the measurement agrees with the prediction from the velocity loop (the design's premise)
    assert abs(position["measured"]["peaking_db"] - position["predicted"]["peaking_db"]) < 0.3
    # the drive holds the gains the report names, the feedforward inertia is the plant's total
    assert np.float32(firmware.params.get("position_loop.Kv")) == np.float32(position["Kv"])
    assert firmware.params.get("position_loop.kff_v") == 1.0
    assert firmware.params.get("position_loop.kff_a") == 1.0
    total = plant_named("montech-belt").total_inertia
    assert firmware.params.get("position_loop.J_ff") == pytest.approx(total, rel=0.03)
    move = position["move"]
    # the demand recovered from the stream is the planned profile, well inside the analysis's limit
    assert move["match_rms_rad"] < MAX_MATCH_RMS_RAD / 5
    assert 0 < move["following_error_rms_rad"] < move["following_error_peak_rad"] < 0.01
    assert firmware.control_mode == "velocity"  # the session leaves profile position mode
    assert firmware.params.get("excitation.injection") == "velocity"
    # the report: both position plots, the HTML section, report.json's keys, the console table
    import json

    from tuner_host.report import position_console_table

    for plot in ("position_loop_bode.png", "position_move.png"):
        assert (cascade.folder / plot).stat().st_size > 10_000
    assert "Position loop and feedforward" in (cascade.folder / "report.html").read_text()
    written = json.loads((cascade.folder / "report.json").read_text())["position"]
    assert set(written) >= {"Kv", "kff_v", "kff_a", "J_ff", "predicted", "measured", "curves", "step", "move"}
    assert written["Kv"] == position["Kv"]
    assert position_console_table(report).row_count >= 10


def test_loops_option() -> None:
    import argparse

    from tuner_host.cli import build_parser, loops_argument
    from tuner_host.session import DEFAULT_LOOPS, TuneOptions

    assert loops_argument("velocity,position") == ("velocity", "position")
    assert loops_argument(" velocity ") == ("velocity",)
    for bad in ("position", "position,velocity", "velocity,current"):
        with pytest.raises(argparse.ArgumentTypeError, match="--loops must be velocity or velocity,position"):
            loops_argument(bad)
    with pytest.raises(ValueError, match="loops must be one of"):
        TuneOptions(loops=("position",))
    assert build_parser().parse_args(["tune", "--loops", "velocity"]).loops == ("velocity",)
    # one default, the cascade, for the library and the CLI (tune and demo)
    assert TuneOptions().loops == DEFAULT_LOOPS == ("velocity", "position")
    assert build_parser().parse_args(["tune"]).loops == DEFAULT_LOOPS
    assert build_parser().parse_args(["demo"]).loops == DEFAULT_LOOPS


def test_replay_gives_the_same_position_result(cascade) -> None:
    from tuner_host.logfile import read_log
    from tuner_host.replay import Frames, replay_frames
    from tuner_host.report_json import to_json_safe

    (replayed,) = replay_frames(Frames.from_log(read_log(cascade.log)), 1, 1.0)
    assert replayed["outcome"] == "tuned"
    assert to_json_safe(replayed["position"]) == to_json_safe(cascade.report["position"])


def _longer_plan(planned_move):
    """`planned_move` planning a move 0.1 % longer than the drive runs: the record is then of a move other
    than the planned one (on the offline move of ``firmware_move`` that reads 8e-4 rad RMS)."""

    def plan(distance_rad: float, *settings: float):
        return planned_move(1.001 * distance_rad, *settings)

    return plan


def test_the_replay_refuses_a_move_that_does_not_match_its_plan(cascade, monkeypatch) -> None:
    """The replay reads the session's move as the session does: with a plan the recorded demand does not
    match, its position stage does not end, and a committed session it cannot confirm is an error that
    names the figure and the limit."""
    from tuner_host import replay
    from tuner_host.logfile import read_log
    from tuner_host.replay import Frames, ReplayError, replay_frames

    monkeypatch.setattr(replay, "planned_move", _longer_plan(replay.planned_move))
    with pytest.raises(
        ReplayError, match=r"position stage did not end .*match_rms_rad \S+ rad, above the limit"
    ):
        replay_frames(Frames.from_log(read_log(cascade.log)), 1, 1.0)


def test_a_session_whose_move_does_not_match_its_plan_rolls_back(tmp_path, monkeypatch) -> None:
    """The live session does not report a verified move it cannot read: the analysis refuses the record
    (the figure and the limit in the message), the session rolls back and the drive keeps its
    original parameters."""
    from conftest import PLANTS
    from sessions import bench

    from tuner_host import session as session_module
    from tuner_host.session import TuneOptions, TuningError, TuningSession

    monkeypatch.setattr(session_module, "planned_move", _longer_plan(session_module.planned_move))
    with bench(PLANTS / "rigid-motor.toml", tmp_path) as (drive, network, client):
        original = drive.firmware.params.as_dict(writable_only=True)
        session = TuningSession(network, client, TuneOptions(loops=("velocity", "position")))
        with pytest.raises(
            TuningError, match=r"the move's stream cannot be read: .*match_rms_rad \S+ rad, above"
        ):
            session.run()
        now = drive.firmware.params.as_dict(writable_only=True)
    assert session.report["outcome"] == "rolled_back"
    assert "position" not in session.report  # no move reported
    changed = {k: (original[k], now[k]) for k in original if now[k] != original[k]}
    assert not changed, changed


def test_a_failure_in_the_position_stage_restores_the_original_parameters(tmp_path) -> None:
    """A following-error fault while the position loop is measured: the session rolls back, and Kv and
    the feedforward (written by then) are restored with the velocity loop's parameters."""
    import threading
    import time

    from conftest import PLANTS
    from sessions import bench

    from drive_emulator.contract import bus
    from tuner_host.session import TuneOptions, TuningError, TuningSession

    with bench(PLANTS / "rigid-motor.toml", tmp_path) as (drive, network, client):
        firmware = drive.firmware
        original = firmware.params.as_dict(writable_only=True)
        options = TuneOptions(loops=("velocity", "position"))
        session = TuningSession(network, client, options, report_dir=tmp_path / "report")
        seen = {}

        def strike() -> None:
            deadline = time.monotonic() + 60
            while time.monotonic() < deadline:
                if firmware.control_mode == "position" and firmware.exciting:
                    seen["Kv"] = firmware.params.get("position_loop.Kv")
                    seen["J_ff"] = firmware.params.get("position_loop.J_ff")
                    firmware.raise_fault(bus.FAULT_FOLLOWING_ERROR)
                    return
                time.sleep(0.0005)

        thread = threading.Thread(target=strike, daemon=True)
        thread.start()
        with pytest.raises(TuningError, match="following_error"):
            session.run()
        thread.join(5)
        time.sleep(0.2)
        # the position stage had written its gains when the fault struck
        assert seen["Kv"] != original["position_loop.Kv"] and seen["J_ff"] != original["position_loop.J_ff"]
        now = firmware.params.as_dict(writable_only=True)
        changed = {k: (original[k], now[k]) for k in original if now[k] != original[k]}
        assert not changed, changed
        assert firmware.status().state == "fault" and not firmware.exciting  # latched until cleared
        assert firmware.control_mode == "velocity"
    # the replay of its log says where the session stopped, as a rolled-back session
    from tuner_host.logfile import read_log
    from tuner_host.replay import Frames, LogReplay, replay_chunks

    log = read_log(tmp_path / "report" / "session.log")
    ((_, replayed, error),) = list(replay_chunks([Frames.from_log(log)], LogReplay(1), 1.0))
    assert error is None and replayed["outcome"] == "rolled_back"
    assert "ended early" in replayed["position"]["problem"]


# --------------------------------------------------------------------------------------- must hold
def _suite() -> list[str]:
    from benchmarks.run import SUITE

    return [stem for stem, options in SUITE if not options]


@pytest.mark.parametrize("stem", _suite())
def test_the_tuned_cascade_follows_3x_better_than_the_rule_of_thumb(stem, tmp_path) -> None:
    """Issue 14's must-hold on every suite plant: after a cascade session, the drive's own move (the
    session's verification move, run on the emulated firmware from its recorder) has an RMS following
    error at least 3x smaller than with Kv = 2 pi f_bw / 4 and no feedforward; the measured position
    peaking keeps the target within 0.5 dB."""
    from conftest import PLANTS
    from sessions import tune

    from benchmarks.position_move import move_response, rule_of_thumb

    plant_file = PLANTS / f"{stem}.toml"
    in_motion = stem == "two-mass-1to5-friction-backlash"  # its position loop is measured in motion
    report, firmware = tune(plant_file, tmp_path, report=in_motion, loops=("velocity", "position"))
    assert report["outcome"] == "tuned", report.get("messages")
    position = report["position"]
    assert position["measured"]["certain_peaking_db"] <= report["target"]["peaking_db"] + 0.5
    assert position["measured"]["peaking_db"] <= report["target"]["peaking_db"] + 0.5  # the plain reading too
    # the prediction from the measured velocity loop is what the position loop then measures
    assert abs(position["measured"]["peaking_db"] - position["predicted"]["peaking_db"]) <= 0.5
    # the recorded demand is the planned move, at least 5x inside the limit the analysis refuses above
    assert position["move"]["match_rms_rad"] < MAX_MATCH_RMS_RAD / 5, position["move"]["match_rms_rad"]
    params = firmware.params.as_dict(writable_only=True)
    distance = position["move"]["distance_rad"]
    tuned = move_response(plant_file, params, distance)
    rule = move_response(plant_file, rule_of_thumb(params, report["verified"]["bandwidth_hz"]), distance)
    assert rule["kff_v"] == rule["kff_a"] == 0.0 and tuned["kff_v"] == tuned["kff_a"] == 1.0
    assert rule["following_error_rms_rad"] >= 3 * tuned["following_error_rms_rad"]
    # the tuner's reading of its own move over CAN agrees with the drive's recorder of that same move (the
    # offline move above starts from rest; the session's from the state its earlier steps left). The
    # in-motion session writes its report while the free-running drive goes on and overwrites its recorder:
    # there the offline move stands in (friction and backlash start the two moves from different states)
    move = position["move"]
    if in_motion:
        ratio = move["following_error_rms_rad"] / tuned["following_error_rms_rad"]
        assert abs(ratio - 1.0) < 0.5, ratio
    else:
        rec = firmware.recorder.snapshot()
        n_move = math.ceil(move["duration_s"] / TS_V)
        during = (rec.tick >= move["start_tick"]) & (rec.tick < move["start_tick"] + n_move)
        assert np.count_nonzero(during) == n_move  # the whole move is in the recorder
        drive_rms = float(np.sqrt(np.mean((rec.theta_ref[during] - rec.theta[during]) ** 2)))
        ratio = move["following_error_rms_rad"] / drive_rms
        assert abs(ratio - 1.0) < 0.02, ratio
    if in_motion:  # the replay of the measurement in motion gives the same position result
        from tuner_host.logfile import read_log
        from tuner_host.replay import Frames, replay_frames
        from tuner_host.report_json import to_json_safe

        assert report["regime"]["velocity_offset"] != 0
        (replayed,) = replay_frames(Frames.from_log(read_log(tmp_path / "report" / "session.log")), 1, 1.0)
        assert to_json_safe(replayed["position"]) == to_json_safe(position)


def test_position_loop_backs_off_after_a_failed_measurement() -> None:
    """The session's and the replay's loop: a measured peaking above target + 0.5 dB lowers Kv (by at
    least 1 dB); three failures end it unaccepted; a measurement that keeps the target is accepted."""
    from tuner_host.frf import LoopMeasurement
    from tuner_host.position_measure import POSITION_ATTEMPTS, PositionLoop

    bins = np.arange(1, 1024) * FS / 2047
    T = velocity_T(bins)
    loop = PositionLoop(bins, T, np.ones(bins.size), 1.0)

    def measured(kv: float) -> LoopMeasurement:
        L = position_open_loop(bins, T, kv)
        return LoopMeasurement(bins, L, position_closed_loop(L), np.ones(bins.size), 4, 0)

    first = loop.Kv
    attempt = loop.record(measured(2.0 * first), first)  # the real loop peaks more than predicted
    assert not attempt.accepted and "above the target" in attempt.problem
    assert loop.Kv <= 10 ** (-1 / 20) * first * (1 + 1e-6)
    attempt = loop.record(measured(loop.Kv), loop.Kv)
    assert attempt.accepted and loop.done and loop.accepted
    failing = PositionLoop(bins, T, np.ones(bins.size), 1.0)
    for _ in range(POSITION_ATTEMPTS):
        failing.record(measured(3.0 * failing.Kv), failing.Kv)
    assert failing.done and not failing.accepted and "keeps failing" in failing.failure()


def test_the_move_stays_inside_the_travel_window(tmp_path) -> None:
    """With a travel window of 5 rad (limits.travel_window) the verification move is shortened and heads
    towards the window's centre (the velocity step left the motor away from it)."""
    from conftest import PLANTS
    from sessions import bench

    from tuner_host.session import TuneOptions, TuningSession

    with bench(PLANTS / "rigid-motor.toml", tmp_path) as (drive, network, client):
        drive.firmware.set_parameters({"limits.travel_window": 5.0})
        opened_at = drive.firmware.status().position
        report = TuningSession(network, client, TuneOptions(loops=("velocity", "position"))).run()
        away = drive.firmware.status().position - opened_at  # the move returns to where it started
        assert report["outcome"] == "tuned" and drive.firmware.status().faults == ()
    distance = report["position"]["move"]["distance_rad"]
    assert abs(distance) < 5.0 and distance * away < 0  # towards the centre
    assert abs(away + distance) < 5.0


def test_an_sdo_answer_logged_before_its_own_request_is_paired() -> None:
    """A host logging its own frames as they come back (python-can's virtual bus under load) can log
    the drive's answer first: the replay pairs it with the request that follows at once; an answer
    followed by anything else stays a problem."""
    import struct

    from tuner_host.replay import SdoDecoder

    request = bytes([0x23, *struct.pack("<HB", 0x2020, 1), 1, 0, 0, 0])  # expedited write of 4 bytes
    answer = bytes([0x60, *struct.pack("<HB", 0x2020, 1), 0, 0, 0, 0])
    other = bytes([0x40, *struct.pack("<HB", 0x6041, 0), 0, 0, 0, 0])  # a read of another object
    decoder = SdoDecoder(1)
    assert decoder.feed(0, 1, False, answer) == (None, None)
    started, done = decoder.feed(1, 2, True, request)
    assert started is not None and done is not None and done.ok and (done.index, done.subindex) == (0x2020, 1)
    assert not decoder.problems
    decoder = SdoDecoder(1)
    decoder.feed(0, 1, False, answer)
    decoder.feed(1, 2, True, other)
    assert decoder.problems == [(1, "SDO answer 0x60 without a request")]
