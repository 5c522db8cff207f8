"""The compiled fixed-step loop: velocity ticks at 4 kHz, each running four 16 kHz current-loop steps.

One function, ``run_ticks``, does the whole signal path of drive-model.md for a number of velocity ticks:
encoder -> velocity estimate -> [position loop: Kv e_p + kff_v w_ref, clamped] -> PI -> filter chain
-> [+ current feedforward kff_a J_ff / kt a_ref] -> clamp -> current PI -> voltage delay -> plant.
In velocity mode (``CFG_MODE = MODE_VELOCITY``) the bracketed parts are skipped and the loop computes
exactly what it did before the position loop existed.
It is compiled by numba (plain Python reaches about 1x real time, the benchmark asks for 50x). All state
lives in arrays owned by ``firmware.Firmware``; the slots of the small state and configuration vectors
are named by the constants below. The function returns early after a tick in which an event happened
(fault, end of excitation) so that the caller can react between ticks.

Fault reaction (CiA 402, 0x605E): a supervision fault (``bus.BRAKING_FAULTS``) latched while the power
stage is on, with a ramp deceleration configured (``CFG_FAULT_DECEL`` > 0), puts the drive in
``STATE_FAULT_REACTION``: the velocity loop follows a ramp from the velocity estimate of the fault's tick
to 0 (no jerk limit, the position loop off), the drive holds standstill for ``STANDSTILL_TICKS`` (or
``REACTION_TIMEOUT_TICKS`` after the ramp ended), then the power stage turns off (``STATE_FAULT``). Every
other fault, also one during the reaction, turns it off at once. The braking is supervised (as a drive's
safe stop 1 with ramp monitoring): |v| above the envelope (the ramp's |w_ramp| of
``RAMP_MONITOR_DELAY_TICKS`` earlier, plus a tolerance) for ``RAMP_DEVIATION_TICKS`` ticks more than
within it (an up/down count: an oscillation that crosses zero trips it too), or ``REACTION_MAX_TICKS``
since the fault, turns the power stage off at once (the motor coasts).
"""

from __future__ import annotations

import math

import numba
import numpy as np

from .contract.bus import (
    BRAKING_FAULTS,
    EXC_END_COMPLETE,
    EXC_END_DURATION,
    EXC_END_LIMIT,
    EXC_END_STOPPED,
    FAULT_BAD_STATE,
    FAULT_CURRENT_CLAMP,
    FAULT_FOLLOWING_ERROR,
    FAULT_OVERSPEED,
    FAULT_TRAVEL_WINDOW,
    STATE_ENABLED,
    STATE_FAULT,
    STATE_FAULT_REACTION,
)
from .contract.timing import STEPS_PER_TICK, TS_V

# excitation playback (CFG_EXC_END)
EXC_REPEAT = 0
EXC_STOP = 1
EXC_HOLD = 2

# configuration vector (float64), written by the firmware between calls
CFG_KP = 0  # velocity PI gain, A/(rad/s)
CFG_KI = 1  # Ts_v / Tn (0: integral off)
CFG_KP_I = 2  # current PI gain, V/A
CFG_KI_I = 3  # Ts_i / Ti_i
CFG_U_MAX = 4  # voltage clamp, V
CFG_I_MAX = 5  # current command clamp, A
CFG_COUNTS_PER_RAD = 6
CFG_V_CMD = 7  # velocity command (limited), rad/s
CFG_V_OFFSET = 8  # velocity offset while exciting, rad/s
CFG_V_LIMIT = 9  # rad/s
CFG_OVERSPEED = 10  # rad/s
CFG_CLAMP_TICKS = 11  # clamp ticks before the fault
CFG_NOISE = 12  # velocity noise, rad/s rms
CFG_EXC_AT_CURRENT = 13  # 0: at the velocity command, 1: at the current command
CFG_EXC_END = 14
CFG_EXC_MAX_TICKS = 15
CFG_FRICTION_ITERATIONS = 16
CFG_LOAD_TORQUE = 17  # diagnostic external torque on the last mass (the load), Nm; a fault clears it
CFG_MODE = 18  # MODE_VELOCITY, MODE_POSITION or MODE_VELOCITY_BUFFER
CFG_KV = 19  # position gain, 1/s
CFG_KFF_V = 20  # velocity feedforward, 0..1
CFG_KFF_A_GAIN = 21  # kff_a * J_ff / kt: current feedforward per demand acceleration, A/(rad/s^2)
CFG_CYCLIC_V_OFFSET = 22  # velocity offset of the cyclic modes (0x60B1), rad/s
CFG_CYCLIC_I_OFFSET = 23  # current offset of the cyclic modes (0x60B2 as current), A
CFG_FE_WINDOW = 24  # following-error window, rad (0 = off)
CFG_FE_TICKS = 25  # ticks over the window before the fault
CFG_POSITION_WINDOW = 26  # rad
CFG_TRAVEL_HALF = 27  # travel window half width, rad (0 = off)
CFG_TRAVEL_CENTER = 28  # rad
CFG_TRAVEL_ARMED = 29  # 1 while the travel window is armed
CFG_EXC_AT_POSITION = 30  # 1: the excitation is added to the position demand (position mode)
CFG_FAULT_DECEL = 31  # fault reaction ramp, rad/s^2 (0: a supervision fault coasts like every other)
N_CFG = 32

# control modes (CFG_MODE)
MODE_VELOCITY = 0  # r = the velocity command CFG_V_CMD (as before the position loop existed)
MODE_POSITION = 1  # r = Kv e_p + kff_v w_ref (+ offset); demand from the trajectory buffer
MODE_VELOCITY_BUFFER = 2  # r = w_ref (+ offset) from the trajectory buffer (cyclic velocity)

# float state vector
S_COUNTS_PREV = 0  # previous quantised motor position, counts
S_V_SUM = 1  # velocity PI error sum, rad/s
S_I_SUM = 2  # current PI error sum, A
S_U_PREV = 3  # voltage computed at the previous current step, applied now, V
S_I_REF = 4  # current reference in force (computed one tick earlier), A
S_THETA_REF = 5  # position demand of the last tick (without the excitation), rad
S_W_REF = 6  # demand velocity, rad/s
S_A_REF = 7  # demand acceleration, rad/s^2
S_REACTION_W = 8  # fault reaction: the ramp's velocity command, rad/s
S_REACTION_DECEL = 9  # fault reaction: its deceleration, taken when the reaction started, rad/s^2
S_REACTION_V0 = 10  # fault reaction: |the ramp's start velocity|, rad/s
N_S = 11

# integer state vector
SI_TICK = 0  # velocity ticks since start
SI_STATE = 1
SI_FAULTS = 2
SI_EXC_ON = 3
SI_EXC_K = 4  # excitation sample index
SI_EXC_END = 5
SI_CLAMP_RUN = 6  # consecutive clamped ticks
SI_EVENTS = 7  # set when the call returned because of an event
SI_REC_POS = 8  # recorder write position (total samples written)
SI_TRAJ_K = 9  # next sample of the trajectory buffer
SI_TRAJ_N = 10  # valid samples in the trajectory buffer
SI_FE_RUN = 11  # consecutive ticks with |following error| over the window
SI_PW_RUN = 12  # consecutive ticks with |following error| within the position window
SI_REACTION_RUN = 13  # fault reaction: ticks since the ramp reached 0
SI_STANDSTILL_RUN = 14  # fault reaction: consecutive ticks at standstill since the ramp reached 0
SI_REACTION_TICKS = 15  # fault reaction: ticks since it started
SI_DEVIATION_RUN = 16  # fault reaction: ticks with |v| outside the ramp's envelope less those within, >= 0
N_SI = 17

# fault reaction end: standstill held this long, or at the latest this long after the ramp reached 0
STANDSTILL_RAD_S = 0.5  # |velocity estimate| below this is standstill (~5 rpm)
STANDSTILL_TICKS = 40  # 10 ms: a velocity crossing zero in an oscillation is not standstill
REACTION_TIMEOUT_TICKS = 4000  # 1 s: a motor the loop cannot stop (driven by its load) is let go
# brake supervision: a motor that does not follow the ramp (unstable loop, load driving it) is let go
RAMP_TOLERANCE_FRACTION = 0.1  # of |the ramp's start velocity| ...
RAMP_TOLERANCE_MIN_RAD_S = 2.0  # ... but at least this (a small overshoot at the ramp's end is no fault)
RAMP_MONITOR_DELAY_TICKS = 80  # 20 ms: the envelope trails the ramp; a P(I) loop lags by tau = J / (Kp kt)
RAMP_DEVIATION_TICKS = 20  # 5 ms net outside the envelope: longer than one overshoot at the ramp's end
REACTION_MAX_TICKS = 8000  # 2 s from the fault's tick: the whole reaction, whatever the ramp

# recorder channels
REC_R = 0  # velocity command incl. excitation and offset, rad/s
REC_E = 1  # velocity error, rad/s
REC_V = 2  # velocity estimate, rad/s
REC_I_CMD = 3  # current command after filters and clamp, A
REC_I = 4  # actual current, A
REC_THETA = 5  # motor position as the encoder reads it, rad
REC_EXC = 6  # excitation value, rad/s, A or rad
REC_THETA_REF = 7  # position demand incl. a position excitation, rad (the encoder position in velocity mode)
REC_W_REF = 8  # demand velocity, rad/s (0 in velocity mode)
N_REC = 9
RECORDER_CHANNELS = ("r", "e", "v", "i_cmd", "i", "theta", "excitation", "theta_ref", "w_ref")

# trajectory buffer rows
TRAJ_THETA = 0
TRAJ_W = 1
TRAJ_A = 2


@numba.njit(cache=True)
def _gaussian(rng: np.ndarray) -> float:
    """Standard normal sample from a xorshift64* generator whose state is rng[0] (Box-Muller)."""
    u = np.empty(2)
    for j in range(2):
        s = rng[0]
        s ^= s >> np.uint64(12)
        s ^= s << np.uint64(25)
        s ^= s >> np.uint64(27)
        rng[0] = s
        u[j] = ((s * np.uint64(2685821657736338717)) >> np.uint64(11)) * (1.0 / 9007199254740992.0)
    return math.sqrt(-2.0 * math.log(1.0 - u[0])) * math.cos(2.0 * math.pi * u[1])


@numba.njit(cache=True)
def _chain_output(x: float, coef: np.ndarray, fstate: np.ndarray) -> float:
    """Output of the filter chain for input x without advancing its state (transposed direct form II)."""
    y = x
    for j in range(coef.shape[0]):
        y = coef[j, 0] * y + fstate[j, 0]
    return y


@numba.njit(cache=True)
def _chain_advance(x: float, coef: np.ndarray, fstate: np.ndarray) -> float:
    y = x
    for j in range(coef.shape[0]):
        xin = y
        y = coef[j, 0] * xin + fstate[j, 0]
        fstate[j, 0] = coef[j, 1] * xin - coef[j, 3] * y + fstate[j, 1]
        fstate[j, 1] = coef[j, 2] * xin - coef[j, 4] * y
    return y


@numba.njit(cache=True)
def power_off(si: np.ndarray, s: np.ndarray, x: np.ndarray, fstate: np.ndarray) -> None:
    """State fault with the power stage off: the controllers forget, no current flows."""
    si[SI_STATE] = STATE_FAULT
    s[S_V_SUM] = 0.0
    s[S_I_SUM] = 0.0
    s[S_U_PREV] = 0.0
    s[S_I_REF] = 0.0
    fstate[:, :] = 0.0
    x[0] = 0.0


@numba.njit(cache=True)
def latch_fault(
    code: int, v: float, si: np.ndarray, s: np.ndarray, x: np.ndarray, fstate: np.ndarray, cfg: np.ndarray
) -> None:
    """Latch fault `code` (`v`: the velocity estimate, rad/s): the excitation stops and the diagnostic
    load torque is cleared (it must not keep pushing a machine that has lost its control). A supervision
    fault with the power stage on and a reaction ramp configured starts the fault reaction from `v` (one
    during the reaction lets it go on); any other turns the power stage off at once."""
    state = si[SI_STATE]
    si[SI_FAULTS] |= code
    if si[SI_EXC_ON] != 0:
        si[SI_EXC_ON] = 0
        si[SI_EXC_END] = EXC_END_STOPPED
    si[SI_EVENTS] = 1
    cfg[CFG_LOAD_TORQUE] = 0.0
    brakes = (code & BRAKING_FAULTS) != 0 and cfg[CFG_FAULT_DECEL] > 0.0
    if brakes and state == STATE_FAULT_REACTION:
        return
    if brakes and state == STATE_ENABLED:
        si[SI_STATE] = STATE_FAULT_REACTION
        s[S_REACTION_W] = min(max(v, -cfg[CFG_V_LIMIT]), cfg[CFG_V_LIMIT])
        s[S_REACTION_DECEL] = cfg[CFG_FAULT_DECEL]
        s[S_REACTION_V0] = abs(s[S_REACTION_W])
        si[SI_REACTION_RUN] = 0
        si[SI_STANDSTILL_RUN] = 0
        si[SI_REACTION_TICKS] = 0
        si[SI_DEVIATION_RUN] = 0
        return
    power_off(si, s, x, fstate)


@numba.njit(cache=True, nogil=True)  # nogil: the CAN threads keep running meanwhile
def run_ticks(
    n_ticks: int,
    x: np.ndarray,
    ad: np.ndarray,
    bu: np.ndarray,
    bt: np.ndarray,
    gap_coupling: np.ndarray,
    gap_half: np.ndarray,
    gap_stiffness: np.ndarray,
    friction_mass: np.ndarray,
    friction_torque: np.ndarray,
    coef: np.ndarray,
    fstate: np.ndarray,
    excitation: np.ndarray,
    cfg: np.ndarray,
    s: np.ndarray,
    si: np.ndarray,
    rng: np.ndarray,
    rec: np.ndarray,
    rec_tick: np.ndarray,
    traj: np.ndarray,
) -> int:
    """Run up to `n_ticks` velocity ticks; return how many ran (fewer when an event ended the call).

    Parameters
    ----------
    x : plant state [i, theta_0.., omega_0..] (A, rad, rad/s), advanced in place
    ad, bu, bt : per-mode discrete plant matrices at Ts_i (``dynamics.DiscreteModes``); bt maps the
        external torques on the masses (backlash offsets, friction, the diagnostic load torque)
    gap_coupling, gap_half, gap_stiffness : couplings with backlash, half their gap (rad), stiffness (Nm/rad)
    friction_mass, friction_torque : masses with Coulomb friction and its level (Nm)
    coef, fstate : filter chain, (slots, 5) coefficients [b0 b1 b2 a1 a2] and (slots, 2) states
    excitation : the excitation sequence (``excitation.ExcitationSequence.samples``)
    cfg, s, si, rng : configuration, float state, integer state, noise generator state
    rec, rec_tick : recorder ring (capacity, N_REC): one row per tick, and the tick of each sample
    traj : trajectory buffer (3, capacity): the demand [theta_ref, w_ref, a_ref] of the next ticks,
        samples SI_TRAJ_K .. SI_TRAJ_N - 1 (position mode: when it runs out the demand holds its position
        with zero velocity and acceleration; buffered velocity mode: it holds its last sample)
    """
    n_mass = (x.shape[0] - 1) // 2
    w0 = 1 + n_mass  # index of omega_0
    capacity = rec.shape[0]
    n_gap = gap_coupling.shape[0]
    n_fric = friction_mass.shape[0]
    tau = np.zeros(n_mass)
    tau_f = np.zeros(n_fric)
    x_next = np.empty_like(x)
    rad_per_count = 1.0 / cfg[CFG_COUNTS_PER_RAD]
    i_max = cfg[CFG_I_MAX]
    n_exc = excitation.shape[0]
    si[SI_EVENTS] = 0
    done = 0
    while done < n_ticks:
        enabled = si[SI_STATE] == STATE_ENABLED
        reacting = si[SI_STATE] == STATE_FAULT_REACTION
        # --- velocity tick: encoder, backward difference, error
        counts = np.floor(x[1] * cfg[CFG_COUNTS_PER_RAD])
        v = (counts - s[S_COUNTS_PREV]) * rad_per_count / TS_V
        s[S_COUNTS_PREV] = counts
        if cfg[CFG_NOISE] > 0.0:
            v += cfg[CFG_NOISE] * _gaussian(rng)
        exc = 0.0
        offset = 0.0
        if si[SI_EXC_ON] != 0:
            k = si[SI_EXC_K]
            end = cfg[CFG_EXC_END]
            if k >= cfg[CFG_EXC_MAX_TICKS]:
                si[SI_EXC_ON] = 0
                si[SI_EXC_END] = EXC_END_DURATION
                si[SI_EVENTS] = 1
            elif end == EXC_REPEAT:
                exc = excitation[k % n_exc]
            elif k < n_exc:
                exc = excitation[k]
            elif end == EXC_HOLD:
                exc = excitation[n_exc - 1]
            else:
                si[SI_EXC_ON] = 0
                si[SI_EXC_END] = EXC_END_COMPLETE
                si[SI_EVENTS] = 1
            if si[SI_EXC_ON] != 0:
                si[SI_EXC_K] = k + 1
                offset = cfg[CFG_V_OFFSET]
            else:
                exc = 0.0
        at_current = cfg[CFG_EXC_AT_CURRENT] != 0.0
        mode = cfg[CFG_MODE]
        theta_q = counts * rad_per_count
        i_ff = 0.0
        if reacting:
            # --- fault reaction: the velocity command ramps to 0; the position demand follows the motor
            w_before = s[S_REACTION_W]
            step = s[S_REACTION_DECEL] * TS_V
            w_ramp = 0.0 if abs(w_before) <= step else w_before - math.copysign(step, w_before)
            s[S_REACTION_W] = w_ramp
            r = w_ramp
            i_ff = cfg[CFG_KFF_A_GAIN] * (w_ramp - w_before) / TS_V
            theta_ref = theta_q
            s[S_THETA_REF] = theta_q
            s[S_W_REF] = 0.0
            s[S_A_REF] = 0.0
        elif mode == MODE_VELOCITY:
            r = cfg[CFG_V_CMD] + offset + (0.0 if at_current else exc)
            theta_ref = theta_q
        else:
            # --- the demand of this tick from the trajectory buffer
            kb = si[SI_TRAJ_K]
            if not enabled and mode == MODE_POSITION:
                # the demand follows the motor while the power stage is off: enabling is bumpless
                s[S_THETA_REF] = theta_q
                s[S_W_REF] = 0.0
                s[S_A_REF] = 0.0
            elif kb < si[SI_TRAJ_N]:
                s[S_THETA_REF] = traj[TRAJ_THETA, kb]
                s[S_W_REF] = traj[TRAJ_W, kb]
                s[S_A_REF] = traj[TRAJ_A, kb]
                si[SI_TRAJ_K] = kb + 1
            elif mode == MODE_POSITION:
                s[S_W_REF] = 0.0
                s[S_A_REF] = 0.0
            v_limit = cfg[CFG_V_LIMIT]
            at_position = cfg[CFG_EXC_AT_POSITION] != 0.0
            if mode == MODE_POSITION:
                # --- position loop (drive-model.md): e_p = theta_ref - theta_q, r = Kv e_p + kff_v w_ref
                theta_ref = s[S_THETA_REF] + (exc if at_position else 0.0)
                e_p = theta_ref - theta_q
                r = cfg[CFG_KV] * e_p + cfg[CFG_KFF_V] * s[S_W_REF] + cfg[CFG_CYCLIC_V_OFFSET]
                if enabled:
                    window = cfg[CFG_FE_WINDOW]
                    if window > 0.0 and abs(e_p) > window:
                        si[SI_FE_RUN] += 1
                    else:
                        si[SI_FE_RUN] = 0
                    si[SI_PW_RUN] = si[SI_PW_RUN] + 1 if abs(e_p) <= cfg[CFG_POSITION_WINDOW] else 0
            else:
                theta_ref = theta_q
                r = s[S_W_REF] + cfg[CFG_CYCLIC_V_OFFSET]
            r = min(max(r, -v_limit), v_limit)
            r += offset + (0.0 if at_current or at_position else exc)
            i_ff = cfg[CFG_KFF_A_GAIN] * s[S_A_REF] + cfg[CFG_CYCLIC_I_OFFSET]
        e = r - v
        i_cmd = 0.0
        clamped = False
        if enabled or reacting:
            # --- PI with anti-windup: the error is not summed while it drives the output into the clamp;
            # the current feedforward joins after the filter chain (it shapes the feedback loop only)
            v_sum = s[S_V_SUM] + e if cfg[CFG_KI] > 0.0 else 0.0
            y = _chain_output(cfg[CFG_KP] * (e + cfg[CFG_KI] * v_sum), coef, fstate)
            if mode != MODE_VELOCITY or reacting:
                y += i_ff
            if cfg[CFG_KI] > 0.0 and abs(y) > i_max and (y > 0.0) == (e > 0.0):
                v_sum = s[S_V_SUM]
            s[S_V_SUM] = v_sum
            y = _chain_advance(cfg[CFG_KP] * (e + cfg[CFG_KI] * v_sum), coef, fstate)
            if mode != MODE_VELOCITY or reacting:
                y += i_ff
            clamped = abs(y) > i_max
            i_cmd = min(max(y, -i_max), i_max)
            if at_current:
                total = i_cmd + exc
                clamped = clamped or abs(total) > i_max
                i_cmd = min(max(total, -i_max), i_max)
            si[SI_CLAMP_RUN] = si[SI_CLAMP_RUN] + 1 if clamped else 0
        # --- recorder
        pos = si[SI_REC_POS] % capacity
        rec[pos, REC_R] = r
        rec[pos, REC_E] = e
        rec[pos, REC_V] = v
        rec[pos, REC_I_CMD] = i_cmd
        rec[pos, REC_I] = x[0]
        rec[pos, REC_THETA] = theta_q
        rec[pos, REC_EXC] = exc
        rec[pos, REC_THETA_REF] = theta_ref
        if reacting:
            rec[pos, REC_W_REF] = s[S_REACTION_W]
        else:
            rec[pos, REC_W_REF] = s[S_W_REF] if mode != MODE_VELOCITY else 0.0
        rec_tick[pos] = si[SI_TICK]
        si[SI_REC_POS] += 1
        # --- protection
        if si[SI_STATE] != STATE_FAULT and abs(v) > cfg[CFG_OVERSPEED]:
            latch_fault(FAULT_OVERSPEED, v, si, s, x, fstate, cfg)
        elif enabled:
            if si[SI_CLAMP_RUN] > cfg[CFG_CLAMP_TICKS]:
                latch_fault(FAULT_CURRENT_CLAMP, v, si, s, x, fstate, cfg)
            elif mode == MODE_POSITION and si[SI_FE_RUN] > cfg[CFG_FE_TICKS]:
                latch_fault(FAULT_FOLLOWING_ERROR, v, si, s, x, fstate, cfg)
            elif (
                cfg[CFG_TRAVEL_ARMED] != 0.0
                and cfg[CFG_TRAVEL_HALF] > 0.0
                and abs(theta_q - cfg[CFG_TRAVEL_CENTER]) > cfg[CFG_TRAVEL_HALF]
            ):
                latch_fault(FAULT_TRAVEL_WINDOW, v, si, s, x, fstate, cfg)
            elif si[SI_EXC_ON] != 0 and (abs(v) > cfg[CFG_V_LIMIT] or clamped):
                si[SI_EXC_ON] = 0
                si[SI_EXC_END] = EXC_END_LIMIT
                si[SI_EVENTS] = 1
        elif reacting:
            # braking with the current at its limit is what the reaction is for: no clamp-time fault.
            # It ends at standstill, or coasting when the motor leaves the ramp's envelope or time is up.
            si[SI_REACTION_TICKS] += 1
            v0 = s[S_REACTION_V0]
            late = max(si[SI_REACTION_TICKS] - RAMP_MONITOR_DELAY_TICKS, 0)
            envelope = max(v0 - s[S_REACTION_DECEL] * TS_V * late, 0.0)
            envelope += max(RAMP_TOLERANCE_FRACTION * v0, RAMP_TOLERANCE_MIN_RAD_S)
            outside = abs(v) > envelope
            si[SI_DEVIATION_RUN] = si[SI_DEVIATION_RUN] + 1 if outside else max(si[SI_DEVIATION_RUN] - 1, 0)
            ends = si[SI_DEVIATION_RUN] >= RAMP_DEVIATION_TICKS or si[SI_REACTION_TICKS] >= REACTION_MAX_TICKS
            if s[S_REACTION_W] == 0.0:
                si[SI_REACTION_RUN] += 1
                si[SI_STANDSTILL_RUN] = si[SI_STANDSTILL_RUN] + 1 if abs(v) < STANDSTILL_RAD_S else 0
                ends = ends or si[SI_STANDSTILL_RUN] >= STANDSTILL_TICKS
                ends = ends or si[SI_REACTION_RUN] >= REACTION_TIMEOUT_TICKS
            if ends:
                power_off(si, s, x, fstate)
                si[SI_EVENTS] = 1
        powered = si[SI_STATE] == STATE_ENABLED or si[SI_STATE] == STATE_FAULT_REACTION
        if not powered:
            i_cmd = 0.0
        # --- four current-loop steps with the reference computed one tick earlier
        for _ in range(STEPS_PER_TICK):
            u = 0.0
            if powered:
                e_i = s[S_I_REF] - x[0]
                i_sum = s[S_I_SUM] + e_i
                u = cfg[CFG_KP_I] * (e_i + cfg[CFG_KI_I] * i_sum)
                u_max = cfg[CFG_U_MAX]
                if abs(u) > u_max:
                    u = u_max if u > 0.0 else -u_max
                    if (e_i > 0.0) == (u > 0.0):
                        i_sum = s[S_I_SUM]  # anti-windup at the voltage clamp
                s[S_I_SUM] = i_sum
            # plant mode: power stage, and which backlash couplings are in contact
            mode = 1 if powered else 0
            tau[:] = 0.0
            for j in range(n_gap):
                c = gap_coupling[j]
                twist = x[1 + c] - x[2 + c]
                if abs(twist) > gap_half[j]:
                    mode += 2 << j
                    offset_torque = gap_stiffness[j] * gap_half[j] * (1.0 if twist > 0.0 else -1.0)
                    tau[c] += offset_torque
                    tau[c + 1] -= offset_torque
            load_torque = cfg[CFG_LOAD_TORQUE]
            if load_torque != 0.0:  # skipped at 0: the loop stays bit-identical without the diagnostic
                tau[n_mass - 1] += load_torque
            a_m = ad[mode]
            bu_m = bu[mode]
            bt_m = bt[mode]
            for row in range(x.shape[0]):
                acc = bu_m[row] * s[S_U_PREV]
                for col in range(x.shape[0]):
                    acc += a_m[row, col] * x[col]
                for m in range(n_mass):
                    acc += bt_m[row, m] * tau[m]
                x_next[row] = acc
            if n_fric > 0:
                # Coulomb friction, implicit: the torque in [-F, F] that brings the end-of-step velocity
                # to zero if it can (sticking), else -F sign(velocity) (sliding). Projected Gauss-Seidel
                # over the friction masses (exact in one pass for a single one).
                tau_f[:] = 0.0
                for _it in range(int(cfg[CFG_FRICTION_ITERATIONS])):
                    for j in range(n_fric):
                        mj = friction_mass[j]
                        w = x_next[w0 + mj]
                        for k in range(n_fric):
                            w += bt_m[w0 + mj, friction_mass[k]] * tau_f[k]
                        new = tau_f[j] - w / bt_m[w0 + mj, mj]
                        limit = friction_torque[j]
                        tau_f[j] = min(max(new, -limit), limit)
                for row in range(x.shape[0]):
                    for k in range(n_fric):
                        x_next[row] += bt_m[row, friction_mass[k]] * tau_f[k]
                for j in range(n_fric):
                    # a mass that was at rest and stays stuck does not move at all: static friction
                    # takes up the torque as it varies within the step, not only its step average
                    mj = friction_mass[j]
                    if x[w0 + mj] == 0.0 and abs(tau_f[j]) < friction_torque[j]:
                        x_next[1 + mj] = x[1 + mj]
                        x_next[w0 + mj] = 0.0
            x[:] = x_next
            s[S_U_PREV] = u
        s[S_I_REF] = i_cmd
        finite = True
        for row in range(x.shape[0]):
            finite = finite and math.isfinite(x[row])
        if not finite:
            # the state cannot be continued: latch the fault and restart the plant at rest
            if si[SI_STATE] != STATE_FAULT:
                latch_fault(FAULT_BAD_STATE, v, si, s, x, fstate, cfg)
            x[:] = 0.0
            s[S_COUNTS_PREV] = 0.0
        si[SI_TICK] += 1
        done += 1
        if si[SI_EVENTS] != 0:
            break
    return done
