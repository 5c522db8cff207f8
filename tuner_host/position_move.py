"""The verification move of the position stage (drive-model.md, "Position loop and feedforward"): its
settings, the drive's own profile of it, and its analysis from the velocity stream (following error
peak and RMS, settling, overshoot), as pure functions.

A move is analysed from the velocity stream alone: the stream carries e = r - v and v, so r = e + v,
and in position mode r = Kv e_p + kff_v w_ref with w_ref the profile generator's velocity (the tuner
plans the same profile with the drive's own generator, ``drive_emulator.contract.profile``). Hence
``e_p = (e + v - kff_v w_ref) / Kv``, exact up to the stream's resolution (1e-4 rad/s / Kv). The tick
at which the drive started the profile is found where the position demand recovered as e_p + theta_q
(theta_q the running sum of v Ts_v) matches the planned profile (``analyse_move``); a record whose
demand does not match it within ``MAX_MATCH_RMS_RAD`` is refused: its following error would be wrong.

Units: positions rad, velocities rad/s, accelerations rad/s^2, jerks rad/s^3, Kv 1/s, inertia kg m^2,
times s.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from drive_emulator.contract.timing import TS_V

__all__ = [
    "DEFAULT_POSITION_WINDOW_RAD",
    "MAX_MATCH_RMS_RAD",
    "MOVE_CURVE_POINTS",
    "MOVE_SETTLE_S",
    "MoveAnalysis",
    "MoveSettings",
    "ProfileSampler",
    "analyse_move",
    "analyse_streamed_move",
    "move_record",
    "move_settings",
    "planned_move",
]

MOVE_CRUISE_S = 0.05  # the move's cruise at its velocity, s
MOVE_RAMP_S = 0.05  # the move's velocity ramp (at least), s
MOVE_JERK_S = 0.02  # the move's acceleration ramp, s: jerk = acceleration / this
MOVE_VELOCITY_SHARE = 0.2  # of limits.velocity
MOVE_CURRENT_SHARE = 0.25  # of the current limit, for the acceleration current J_total a / kt
MOVE_SETTLE_S = 0.3  # the record after the profile's end, s
DEFAULT_POSITION_WINDOW_RAD = 1e-3
"""The position window the move's settling is read against where the drive's is 0 (off), rad."""
MOVE_CURVE_POINTS = 1200  # the move's curves in report.json, at most
MAX_MATCH_RMS_RAD = 1e-5
"""Largest RMS mismatch between the demand recovered from a move's stream and the planned profile, rad
(``MoveAnalysis.match_rms_rad``); above it the record is not the planned move (refused). A right
record reads about the stream's resolution over Kv: 2e-7 to 9e-7 rad in the sessions on the suite
plants (Kv 47 to 680 1/s; 9e-7 at Kv 47, so by 1/Kv the limit would be reached near Kv 4 1/s). On the
tests' offline move (montech-belt, Kv 80 1/s) a 1e-4 relative error of the stream or of the distance
reads 6e-5 to 8e-5 rad, e and v one tick apart 2.4e-4 rad. The limit is 6 % of the smallest following
error RMS of the suite's moves (1.7e-4 rad, rigid-motor)."""


ProfileSampler = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray, np.ndarray]]
"""Position (relative to the start), velocity and acceleration of the planned profile at times t >= 0,
s; held at the end state after the profile's end."""


@dataclass(frozen=True)
class MoveSettings:
    """The verification move: a jerk-limited profile there and back.

    Attributes
    ----------
    distance_rad, velocity_rad_s, acceleration_rad_s2, jerk_rad_s3 : float
        Distance (signed), profile velocity, acceleration (= deceleration) and jerk.
    """

    distance_rad: float
    velocity_rad_s: float
    acceleration_rad_s2: float
    jerk_rad_s3: float

    def params(self) -> dict[str, float]:
        """The drive's profile rows (SI)."""
        return {
            "profile.velocity": self.velocity_rad_s,
            "profile.acceleration": self.acceleration_rad_s2,
            "profile.deceleration": self.acceleration_rad_s2,
            "profile.jerk": self.jerk_rad_s3,
        }


def move_settings(
    J_total: float, kt: float, i_limit: float, v_limit: float, travel_rad: float
) -> MoveSettings:
    """A move that uses the machine as a point-to-point axis would: ``MOVE_VELOCITY_SHARE`` of the
    velocity limit, an acceleration whose current is ``MOVE_CURRENT_SHARE`` of the current limit (at
    most the velocity over ``MOVE_RAMP_S``), the acceleration ramped in ``MOVE_JERK_S``, a cruise of
    ``MOVE_CRUISE_S``; shorter (lower velocity) where `travel_rad` (the travel a move may take) is less.
    """
    velocity = MOVE_VELOCITY_SHARE * v_limit
    acceleration = min(MOVE_CURRENT_SHARE * i_limit * kt / J_total, velocity / MOVE_RAMP_S)
    jerk = acceleration / MOVE_JERK_S

    def distance(v: float) -> float:  # ramps of v / a + a / j each, and the cruise
        return v * (v / acceleration + acceleration / jerk + MOVE_CRUISE_S)

    if distance(velocity) > travel_rad:
        lo, hi = 0.0, velocity
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if distance(mid) <= travel_rad else (lo, mid)
        velocity = lo
    if not velocity > 0:
        raise ValueError(f"no move fits in a travel of {travel_rad:g} rad")
    return MoveSettings(distance(velocity), velocity, acceleration, jerk)


def planned_move(
    distance_rad: float, velocity: float, acceleration: float, deceleration: float, jerk: float
) -> tuple[ProfileSampler, float]:
    """The drive's own profile (``drive_emulator.contract.profile``) of a move by `distance_rad` from
    rest with the settings the drive holds: its sampler (relative to the start) and duration, s."""
    from drive_emulator.contract.profile import plan_move, sample_profile

    profile = plan_move(0.0, 0.0, 0.0, distance_rad, velocity, acceleration, deceleration, jerk)
    return (lambda t: sample_profile(profile, t)), float(profile.duration)


@dataclass(frozen=True)
class MoveAnalysis:
    """A move read from the stream.

    Attributes
    ----------
    start_tick : int
        The tick at which the drive's profile started (found, see ``analyse_move``).
    duration_s : float
        The profile's duration, s.
    distance_rad : float
        The commanded distance, rad.
    following_error_peak_rad, following_error_rms_rad : float
        Peak and RMS of e_p = theta_ref - theta_q from the profile's start to its end, rad.
    settling_time_s : float
        From the profile's end until |e_p| stays within the position window (for the window time), s;
        NaN if it never settles in the record.
    overshoot_rad : float
        Largest travel of theta_q past the target after the profile's end, rad (0 if none).
    overshoot_pct : float
        The same as a share of the distance, %.
    match_rms_rad : float
        RMS mismatch between the recovered demand and the planned profile at the found start tick, rad
        (about the stream's resolution / Kv when the analysis is right; at most ``MAX_MATCH_RMS_RAD``).
    t_s, demand_rad, position_rad, following_error_rad : numpy.ndarray
        The curves from the profile's start, s and rad (position relative to the start demand).
    """

    start_tick: int
    duration_s: float
    distance_rad: float
    following_error_peak_rad: float
    following_error_rms_rad: float
    settling_time_s: float
    overshoot_rad: float
    overshoot_pct: float
    match_rms_rad: float
    t_s: np.ndarray
    demand_rad: np.ndarray
    position_rad: np.ndarray
    following_error_rad: np.ndarray

    def figures(self) -> dict[str, float]:
        """The scalar figures (report.json)."""
        names = (
            "start_tick",
            "duration_s",
            "distance_rad",
            "following_error_peak_rad",
            "following_error_rms_rad",
            "settling_time_s",
            "overshoot_rad",
            "overshoot_pct",
            "match_rms_rad",
        )
        return {name: float(getattr(self, name)) for name in names}


def _settling(t_s: np.ndarray, err: np.ndarray, start: int, window_rad: float, hold_s: float) -> float:
    """Time from sample `start` after which |err| stays within `window_rad`, at least `hold_s` long."""
    outside = np.flatnonzero(np.abs(err[start:]) > window_rad)
    last_out = int(outside[-1]) + start if outside.size else start - 1
    first_in = last_out + 1
    if first_in >= err.size or t_s[-1] - t_s[first_in] < hold_s:
        return math.nan
    return float(t_s[first_in] - t_s[start])


def analyse_move(
    tick: np.ndarray,
    e: np.ndarray,
    v: np.ndarray,
    kv: float,
    kff_v: float,
    profile: ProfileSampler,
    duration_s: float,
    distance_rad: float,
    position_window_rad: float,
    position_window_time_s: float = 0.0,
    earliest_start_tick: int | None = None,
) -> MoveAnalysis:
    """Following error, settling and overshoot of a profile move from its velocity stream.

    The stream runs from before the move (the drive holding position) to after it. With r = e + v and
    theta_q the running sum of v Ts_v (relative to the first sample), for a trial start tick k0 the
    demand recovered from the stream, ``(r - kff_v w(t)) / Kv + theta_q``, must equal a constant plus
    the planned profile p(t), t = (k - k0) Ts_v; the start tick is the integer k0 that matches best
    (each tick off shifts the demand by about w Ts_v, far above the stream's resolution).

    Parameters
    ----------
    tick : numpy.ndarray
        Absolute ticks of the samples; consecutive (a lost frame breaks the running sum: refused).
    e, v : numpy.ndarray
        Velocity error and velocity estimate, rad/s.
    kv, kff_v : float
        The position gain (1/s) and velocity feedforward share the drive held.
    profile : ProfileSampler
        The planned profile (the drive's generator with the drive's settings).
    duration_s, distance_rad : float
        The profile's duration (s) and distance (rad, signed).
    position_window_rad, position_window_time_s : float
        The position window (half width, rad) and how long e_p must stay in it, s.
    earliest_start_tick : int, optional
        The profile cannot have started before this tick (e.g. read before the command was sent).

    Returns
    -------
    MoveAnalysis

    Raises
    ------
    ValueError
        Lost samples, a record that does not hold the whole profile, or a recovered demand that does not
        match the planned profile (``match_rms_rad`` above ``MAX_MATCH_RMS_RAD``: a misaligned or
        corrupted record, or a move other than the planned one, whose following error would be wrong).
    """
    tick = np.asarray(tick, dtype=np.int64)
    if tick.size < 2 or np.any(np.diff(tick) != 1):
        raise ValueError("a move's record must hold every tick (lost or repeated stream samples)")
    if not kv > 0:
        raise ValueError(f"Kv must be > 0 1/s (got {kv})")
    n = tick.size
    r = np.asarray(e, dtype=float) + np.asarray(v, dtype=float)
    theta = np.concatenate(([0.0], np.cumsum(np.asarray(v, dtype=float)[1:]) * TS_V))
    n_profile = math.ceil(duration_s / TS_V)
    # the planned profile on whole ticks from t = 0, over the record (held at its end after it)
    p, w, _ = profile(np.arange(n) * TS_V)
    p = np.asarray(p, dtype=float)
    w = np.asarray(w, dtype=float)
    lo = 0 if earliest_start_tick is None else max(0, int(earliest_start_tick - tick[0]))
    hi = n - n_profile  # the whole profile inside the record
    if hi < lo:
        raise ValueError(
            f"the record of {n} ticks does not hold the {duration_s:g} s profile after tick {tick[0] + lo}"
        )
    # the motor has not moved before the demand does: candidates up to the first clear motion
    moved = np.flatnonzero(np.abs(theta) > 0.02 * abs(distance_rad))
    if moved.size:
        hi = min(hi, int(moved[0]))
        if hi < lo:
            raise ValueError(
                f"the motor moved at tick {tick[0] + hi}, before the earliest start of the profile "
                f"(tick {tick[0] + lo}): not the planned move"
            )

    def match(k0: int) -> tuple[float, float]:
        """(mean square mismatch, constant offset) of the demand for a profile started at `k0`."""
        pk = np.concatenate((np.zeros(k0), p[: n - k0]))
        wk = np.concatenate((np.zeros(k0), w[: n - k0]))
        resid = (r - kff_v * wk) / kv + theta - pk
        offset = float(np.mean(resid))
        return float(np.mean((resid - offset) ** 2)), offset

    # coarse, then every tick around the best: the mismatch grows with the square of the ticks off
    stride = max(1, (hi - lo) // 200)
    coarse = min(range(lo, hi + 1, stride), key=lambda k: match(k)[0])
    fine = range(max(lo, coarse - stride), min(hi, coarse + stride) + 1)
    k0 = min(fine, key=lambda k: match(k)[0])
    cost, offset = match(k0)
    match_rms = math.sqrt(cost)
    if not match_rms <= MAX_MATCH_RMS_RAD:
        raise ValueError(
            f"the demand recovered from the stream does not match the planned profile: match_rms_rad "
            f"{match_rms:.3g} rad, above the limit {MAX_MATCH_RMS_RAD:g} rad (a misaligned or corrupted "
            "record, or a move other than the planned one)"
        )
    pk = np.concatenate((np.zeros(k0), p[: n - k0]))
    wk = np.concatenate((np.zeros(k0), w[: n - k0]))
    e_p = (r - kff_v * wk) / kv
    position = theta - offset  # relative to the demand at the start
    t = (np.arange(n) - k0) * TS_V
    during = slice(k0, k0 + n_profile + 1)
    end = min(k0 + n_profile, n - 1)
    past = (position[end:] - distance_rad) * math.copysign(1.0, distance_rad or 1.0)
    overshoot = max(0.0, float(past.max()))
    return MoveAnalysis(
        start_tick=int(tick[k0]),
        duration_s=float(duration_s),
        distance_rad=float(distance_rad),
        following_error_peak_rad=float(np.max(np.abs(e_p[during]))),
        following_error_rms_rad=float(np.sqrt(np.mean(e_p[during] ** 2))),
        settling_time_s=_settling(t, e_p, end, position_window_rad, position_window_time_s),
        overshoot_rad=overshoot,
        overshoot_pct=100.0 * overshoot / abs(distance_rad) if distance_rad else 0.0,
        match_rms_rad=match_rms,
        t_s=t[k0:],
        demand_rad=pk[k0:],
        position_rad=position[k0:],
        following_error_rad=e_p[k0:],
    )


def analyse_streamed_move(
    frames: np.ndarray,
    stream_start: int,
    kv: float,
    sampler: ProfileSampler,
    duration_s: float,
    distance_rad: float,
    held: dict[str, float],
) -> MoveAnalysis:
    """``analyse_move`` of a move's captured stream frames (from tick `stream_start`), with the
    feedforward and the position window the drive held (``POSITION_SETTINGS`` read back): one reading for
    the live session and its replay.

    Raises
    ------
    ValueError
        As ``analyse_move``.
    """
    from .capture import decode_capture

    decoded = decode_capture(frames, stream_start)
    return analyse_move(
        decoded.tick,
        decoded.a,
        decoded.b,
        kv,
        held["position_loop.kff_v"],
        sampler,
        duration_s,
        distance_rad,
        held["position_loop.position_window"] or DEFAULT_POSITION_WINDOW_RAD,
        held["position_loop.position_window_time_s"],
    )


def move_record(analysis: MoveAnalysis, held: dict[str, float]) -> dict:
    """report.json's ``position.move``: the figures, the move's settings as the drive held them, and
    the curves (thinned to at most ``MOVE_CURVE_POINTS``)."""
    stride = max(1, math.ceil(analysis.t_s.size / MOVE_CURVE_POINTS))
    return {
        **analysis.figures(),
        "profile": {
            "velocity_rad_s": held["profile.velocity"],
            "acceleration_rad_s2": held["profile.acceleration"],
            "deceleration_rad_s2": held["profile.deceleration"],
            "jerk_rad_s3": held["profile.jerk"],
        },
        "position_window_rad": held["position_loop.position_window"] or DEFAULT_POSITION_WINDOW_RAD,
        "curve": {
            "t_s": analysis.t_s[::stride].tolist(),
            "demand_rad": analysis.demand_rad[::stride].tolist(),
            "position_rad": analysis.position_rad[::stride].tolist(),
            "following_error_rad": analysis.following_error_rad[::stride].tolist(),
        },
    }
