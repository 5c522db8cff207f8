"""The drive's firmware: configuration, command and status around the compiled fixed-step loop.

Like a real servo it keeps three things apart:

- configuration: the parameter table (``params``), changed only through validated writes;
- command: enable / disable, fault reset, control mode (velocity or position), velocity command, moves
  (``move_to``, ``halt``, ``quick_stop``), cyclic set-points (``cyclic_position``, ``cyclic_velocity``),
  excitation start / stop, and the diagnostic load torque (``set_load_torque``);
- status: ``status()``, a consistent snapshot (state, latched faults, time, signals).

The position loop (drive-model.md, "Position loop and feedforward") runs in the compiled loop; its demand
(position, velocity, acceleration per tick) comes from a trajectory buffer that ``run`` fills before each
call of the loop from the demand source in force: a profile of ``contract.profile`` (``move_to``, halt,
quick stop) or one interpolation segment per SYNC (``cyclic_position``). Without a source the demand holds
its position at rest. Cyclic position: the demand runs linearly from the present demand (the previous
target when the SYNCs come on time) to the new target over the SYNC period and then holds; its velocity
feedforward is the segment's slope, its acceleration feedforward the change of slope from the previous
segment divided by the period, held over the segment (for targets sampled from a smooth trajectory: its
velocity and acceleration, one period late, like the demand itself).

Fault reaction (CiA 402 0x605E, ``limits.fault_reaction``): a supervision fault (travel window,
following error, host heartbeat lost: ``bus.BRAKING_FAULTS``) while the power stage is on latches at once
(the ``fault`` event, the node's EMCY) and, unless the option is ``coast``, the compiled loop brakes the
motor with the velocity loop on the slow-down (``profile.deceleration``) or quick-stop ramp
(``profile.quick_stop_deceleration``) to standstill, state ``fault_reaction``; then it switches the power
stage off (state ``fault``, the ``fault_reaction_end`` event), early (the motor coasts) when the motor
leaves the ramp's envelope or 2 s after the fault (``kernel``). The other faults, also one during the
reaction, switch it off at once. The reaction runs in the loop's ticks, in drive time, whatever the host
does; enabling and clearing the faults are refused while it runs, and ``disable`` does not cut it short.

``run(n)`` advances the fixed steps; every public method holds one lock, so a CAN node or a pacing
thread may call in from other threads and always lands between two velocity ticks.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable, Mapping
from dataclasses import dataclass

import numpy as np

from . import kernel as k
from .contract import bus
from .contract.bus import N_FILTER_SLOTS
from .contract.current_loop import design_current_loop
from .contract.dynamics import discretize_plant
from .contract.excitation import ExcitationError, ExcitationSequence, ExcitationSpec, excitation_sequence
from .contract.filters import FILTER_FIELDS, FilterSpec, discrete_coefficients
from .contract.plant import Plant
from .contract.profile import Profile, plan_move, plan_stop, sample_profile
from .contract.timing import TS_V
from .params import (
    N_MULTISINE_LIST,
    DeviceStateError,
    ParameterError,
    ParameterRangeError,
    ParameterStore,
    Value,
    parameter_table,
)
from .recorder import Recorder

FRICTION_ITERATIONS = 8  # projected Gauss-Seidel sweeps when several masses have Coulomb friction
TRAJECTORY_CHUNK_TICKS = 4096  # demand samples the trajectory buffer holds: the loop runs at most this many
CONTROL_MODES = ("velocity", "position")
MAX_SYNC_PERIOD_S = 1.0  # longest interpolation period of the cyclic modes


class _ProfileSource:
    """A planned profile starting at tick `start_tick`."""

    def __init__(self, profile: Profile, start_tick: int) -> None:
        self.profile = profile
        self.start_tick = start_tick
        self.end_tick = start_tick + math.ceil(profile.duration / TS_V)

    def sample(self, ticks: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return sample_profile(self.profile, (ticks - self.start_tick) * TS_V)

    def state(self, tick: int) -> tuple[float, float, float]:
        p, v, a = self.sample(np.array([tick]))
        return float(p[0]), float(v[0]), float(a[0])


class _RampSource:
    """Linear from `start` to `end` over `period_ticks` from `start_tick`, then holding `end`: a cyclic
    position segment (value = position, slope = velocity feedforward) or a velocity ramp (value = velocity
    command, slope = acceleration feedforward)."""

    def __init__(
        self,
        start: float,
        end: float,
        period_ticks: float,
        start_tick: int,
        is_position: bool,
        slope_before: float,
    ) -> None:
        self.start, self.end, self.is_position = start, end, is_position
        self.period_ticks = period_ticks
        self.start_tick = start_tick
        self.end_tick = start_tick + math.ceil(period_ticks)
        self.slope = (end - start) / (period_ticks * TS_V)  # per s
        self.slope_change = (self.slope - slope_before) / (period_ticks * TS_V)

    def sample(self, ticks: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        d = (ticks - self.start_tick).astype(float)
        running = d < self.period_ticks
        value = np.where(running, self.start + (self.end - self.start) * (d / self.period_ticks), self.end)
        if self.is_position:
            velocity = np.where(running, self.slope, 0.0)
            acceleration = np.where(running, self.slope_change, 0.0)
            return value, velocity, acceleration
        return np.zeros_like(value), value, np.where(running, self.slope, 0.0)

    def state(self, tick: int) -> tuple[float, float, float]:
        """The exact kinematic state at `tick` for planning a move or stop from it. A position segment
        is linear: its acceleration is 0 (the acceleration feedforward it carries is the change of slope,
        not the derivative of the sampled demand), and at its end (the next SYNC's moment) the velocity is
        the slope the demand arrives with; after that the demand holds at rest. A velocity ramp gives
        (0, command, slope)."""
        p, v, a = self.sample(np.array([tick]))
        if not self.is_position:
            return float(p[0]), float(v[0]), float(a[0])
        arriving = tick - self.start_tick <= self.period_ticks
        return float(p[0]), self.slope if arriving else 0.0, 0.0


class CommandError(RuntimeError):
    """A command the drive refuses in its present state (e.g. enable while a fault is latched)."""


class ExcitationRefused(CommandError):
    """The excitation would exceed the current or velocity limits, or is not valid."""


@dataclass(frozen=True)
class DriveStatus:
    """A consistent snapshot of the drive between two velocity ticks.

    Attributes
    ----------
    state : str
        ``disabled``, ``enabled``, ``fault`` or ``fault_reaction`` (a fault is latched and the drive
        brakes to standstill before it switches the power stage off and goes to ``fault``).
    faults : tuple of str
        Latched faults (empty unless state is ``fault`` or ``fault_reaction``).
    fault_bits : int
    tick : int
        Velocity ticks since start; ``time_s = tick * Ts_v``.
    velocity : float
        Last velocity estimate, rad/s.
    current : float
        Actual current, A.
    current_command : float
        Last current command after the filters and the clamp, A.
    position : float
        Motor position as the encoder reads it, rad.
    exciting : bool
    excitation_end : str
        Why the last excitation ended (``none`` while none has ended).
    clamp_ticks : int
        Consecutive ticks with the current command clamped.
    control_mode : str
        ``velocity`` or ``position``.
    position_demand : float
        Position demand of the last tick (incl. a position excitation), rad; the encoder position in
        velocity mode.
    velocity_demand : float
        Position mode: the demand velocity, rad/s; velocity mode: the velocity command in force.
    following_error : float
        Position demand - actual position, rad (0 in velocity mode).
    profile_done : bool
        No move or cyclic segment is running (the last one reached its end).
    in_position_window : bool
        Position mode, the profile done, and |following error| within ``position_loop.position_window``
        for ``position_loop.position_window_time_s`` since then.
    """

    state: str
    faults: tuple[str, ...]
    fault_bits: int
    tick: int
    velocity: float
    current: float
    current_command: float
    position: float
    exciting: bool
    excitation_end: str
    clamp_ticks: int
    control_mode: str = "velocity"
    position_demand: float = 0.0
    velocity_demand: float = 0.0
    following_error: float = 0.0
    profile_done: bool = True
    in_position_window: bool = False

    @property
    def time_s(self) -> float:
        return self.tick * TS_V


EventListener = Callable[[str, DriveStatus], None]
"""Called with ``"fault"`` (a fault bit latched), ``"fault_reaction_end"`` (the reaction's ramp ended: the
power stage is off, state ``fault``) or ``"excitation_end"`` and the status right after the tick that
caused it."""


class Firmware:
    """One emulated drive: the firmware running on `plant`.

    Parameters
    ----------
    plant : Plant
    recorder_capacity : int
        Ticks the recorder ring holds.
    seed : int
        Seed of the velocity-noise generator (the noise sequence is reproducible).
    """

    def __init__(self, plant: Plant, recorder_capacity: int = 1 << 18, seed: int = 1) -> None:
        self.plant = plant
        self.params = ParameterStore(parameter_table(plant))
        self.recorder = Recorder(recorder_capacity)
        self._lock = threading.RLock()
        self._listeners: list[EventListener] = []
        modes = discretize_plant(plant)
        self._ad, self._bu, self._bt = modes.ad, modes.bu, modes.bt
        self._gap_coupling = modes.backlash_couplings
        self._gap_half = plant.backlash()[self._gap_coupling] / 2.0
        self._gap_stiffness = plant.stiffness()[self._gap_coupling]
        self._friction_mass = np.flatnonzero(plant.coulomb() > 0.0).astype(np.int64)
        self._friction_torque = plant.coulomb()[self._friction_mass].astype(float)
        self._x = np.zeros(1 + 2 * plant.n_masses)
        self._cfg = np.zeros(k.N_CFG)
        self._s = np.zeros(k.N_S)
        self._si = np.zeros(k.N_SI, dtype=np.int64)
        self._rng = np.array(
            [np.uint64(0x9E3779B97F4A7C15 ^ (seed & 0xFFFFFFFFFFFFFFFF) or 1)], dtype=np.uint64
        )
        self._coef = np.zeros((N_FILTER_SLOTS, 5))
        self._fstate = np.zeros((N_FILTER_SLOTS, 2))
        self._excitation = ExcitationSequence(np.zeros(1), "stop", 0.0, None)
        self._excitation_samples = np.zeros(1)  # a writable copy: the compiled loop takes one array type
        self._velocity_command = 0.0
        self._applied_revision = -1
        self._traj = np.zeros((3, TRAJECTORY_CHUNK_TICKS))
        self._control_mode = "velocity"
        self._source: _ProfileSource | _RampSource | None = None
        self._traj_source: _ProfileSource | _RampSource | None = None  # what the buffer holds samples of
        self._source_end_tick = 0  # when the last demand source ended (or was dropped)
        self._cyclic = False  # the offsets act while the set-points are cyclic
        # the last cyclic position segment, kept after its source ended: its slope is the "previous
        # slope" of the acceleration feedforward when the next SYNC comes late
        self._cyclic_segment: _RampSource | None = None
        self._offsets = (0.0, 0.0)  # velocity rad/s, current A
        current = design_current_loop(plant)
        self._cfg[k.CFG_KP_I] = current.kp_v_per_a
        self._cfg[k.CFG_KI_I] = current.integral_gain
        self._cfg[k.CFG_U_MAX] = current.voltage_limit_v
        self._cfg[k.CFG_COUNTS_PER_RAD] = plant.drive.encoder_counts / (2.0 * math.pi)
        self._cfg[k.CFG_NOISE] = plant.drive.velocity_noise
        self._cfg[k.CFG_FRICTION_ITERATIONS] = 1 if self._friction_mass.size <= 1 else FRICTION_ITERATIONS
        self._apply_parameters()

    @property
    def lock(self) -> threading.RLock:
        """Held while the loop runs: whoever holds it sees the drive between two velocity ticks."""
        return self._lock

    # ------------------------------------------------------------------ configuration
    def get(self, name: str) -> Value:
        """The value of parameter `name`."""
        return self.params.get(name)

    def set_parameters(self, changes: Mapping[str, object]) -> None:
        """Write parameters, all or none (see ``ParameterStore.set_many``).

        Raises
        ------
        ParameterError
            Unknown, read-only, wrong type or out of range; ``DeviceStateError`` for excitation settings
            while the excitation runs (the host regenerates the running sequence from them).
        """
        with self._lock:
            locked = [name for name in changes if name.startswith("excitation.")]
            if self.exciting and locked:
                raise DeviceStateError(
                    locked[0], f"'{locked[0]}': excitation settings cannot change while the excitation runs"
                )
            self.params.set_many(changes)
            self._apply_parameters()

    def set_parameter(self, name: str, value: object) -> None:
        self.set_parameters({name: value})

    def set_filter(self, slot: int, spec: FilterSpec) -> None:
        """Install `spec` in slot 1..4 as one write: all its fields or none."""
        if not 1 <= slot <= N_FILTER_SLOTS:
            raise ParameterError(f"filter{slot}", f"filter slot {slot} is out of range [1, {N_FILTER_SLOTS}]")
        changes: dict[str, object] = {f"filter{slot}.type": spec.type}
        changes.update({f"filter{slot}.{field}": getattr(spec, field) for field in FILTER_FIELDS})
        self.set_parameters(changes)

    def _apply_parameters(self) -> None:
        """Derive the compiled loop's settings from the parameter values."""
        p = self.params
        if p.revision == self._applied_revision:
            return
        cfg = self._cfg
        cfg[k.CFG_KP] = p.get("velocity_loop.Kp")
        tn = float(p.get("velocity_loop.Tn"))
        cfg[k.CFG_KI] = TS_V / tn if tn > 0.0 else 0.0
        cfg[k.CFG_I_MAX] = p.get("limits.current")
        cfg[k.CFG_V_LIMIT] = p.get("limits.velocity")
        cfg[k.CFG_OVERSPEED] = p.get("limits.overspeed")
        cfg[k.CFG_CLAMP_TICKS] = round(float(p.get("limits.clamp_time_s")) / TS_V)
        cfg[k.CFG_V_OFFSET] = p.get("excitation.velocity_offset")
        cfg[k.CFG_EXC_MAX_TICKS] = round(float(p.get("excitation.max_duration_s")) / TS_V)
        cfg[k.CFG_EXC_AT_CURRENT] = 1.0 if p.get("excitation.injection") == "current" else 0.0
        cfg[k.CFG_EXC_AT_POSITION] = 1.0 if p.get("excitation.injection") == "position" else 0.0
        cfg[k.CFG_KV] = p.get("position_loop.Kv")
        cfg[k.CFG_KFF_V] = p.get("position_loop.kff_v")
        cfg[k.CFG_KFF_A_GAIN] = (
            float(p.get("position_loop.kff_a")) * float(p.get("position_loop.J_ff")) / self.plant.motor.kt
        )
        cfg[k.CFG_FE_WINDOW] = p.get("position_loop.following_error_window")
        cfg[k.CFG_FE_TICKS] = round(float(p.get("position_loop.following_error_time_s")) / TS_V)
        cfg[k.CFG_POSITION_WINDOW] = p.get("position_loop.position_window")
        cfg[k.CFG_TRAVEL_HALF] = p.get("limits.travel_window")
        cfg[k.CFG_FAULT_DECEL] = self._fault_reaction_deceleration()
        cfg[k.CFG_V_CMD] = float(np.clip(self._velocity_command, -cfg[k.CFG_V_LIMIT], cfg[k.CFG_V_LIMIT]))
        for slot in range(N_FILTER_SLOTS):
            new = discrete_coefficients(p.filter_spec(slot + 1), TS_V)
            if not np.array_equal(new, self._coef[slot]):
                if p.filter_spec(slot + 1).type == "off":
                    self._fstate[slot] = 0.0  # an inactive slot holds no memory
                self._coef[slot] = new
        self._applied_revision = p.revision

    def _fault_reaction_deceleration(self) -> float:
        """The fault reaction's ramp, rad/s^2 (0: coast) for ``limits.fault_reaction``."""
        option = self.params.get("limits.fault_reaction")
        if option == "slow_down_ramp":
            return float(self.params.get("profile.deceleration"))
        if option == "quick_stop_ramp":
            return float(self.params.get("profile.quick_stop_deceleration"))
        return 0.0

    def excitation_spec(self) -> ExcitationSpec:
        """The excitation the present parameters describe (validated when the excitation starts)."""
        p = self.params
        freqs = tuple(
            float(p.get(f"excitation.ms_f{i}_hz"))
            for i in range(1, N_MULTISINE_LIST + 1)
            if float(p.get(f"excitation.ms_f{i}_hz")) > 0.0
        )
        return ExcitationSpec(
            kind=str(p.get("excitation.kind")),
            amplitude=float(p.get("excitation.amplitude")),
            prbs_bits=int(p.get("excitation.prbs_bits")),
            prbs_divider=int(p.get("excitation.prbs_divider")),
            chirp_f0_hz=float(p.get("excitation.chirp_f0_hz")),
            chirp_f1_hz=float(p.get("excitation.chirp_f1_hz")),
            chirp_duration_s=float(p.get("excitation.chirp_duration_s")),
            chirp_log=p.get("excitation.chirp_mode") == "log",
            ms_f_lo_hz=float(p.get("excitation.ms_f_lo_hz")),
            ms_f_hi_hz=float(p.get("excitation.ms_f_hi_hz")),
            ms_period_s=float(p.get("excitation.ms_period_s")),
            ms_freqs=freqs,
            step_delay_s=float(p.get("excitation.step_delay_s")),
        )

    # ------------------------------------------------------------------ command
    def enable(self) -> None:
        """Switch the power stage on. Refused while a fault is latched (also during its reaction)."""
        with self._lock:
            state = int(self._si[k.SI_STATE])
            if state in (bus.STATE_FAULT, bus.STATE_FAULT_REACTION):
                raise CommandError(
                    f"cannot enable: fault latched ({', '.join(self._fault_names())}); clear it first"
                )
            if state == bus.STATE_DISABLED:
                self._reset_controllers()
                self._drop_demand()
                self._si[k.SI_STATE] = bus.STATE_ENABLED

    def disable(self) -> None:
        """Switch the power stage off (the motor coasts), stop any excitation, clear the load torque. A
        running fault reaction goes on to standstill (like the controlword, this does not cut it short)."""
        with self._lock:
            self._stop_excitation(bus.EXC_END_STOPPED)
            self._cfg[k.CFG_LOAD_TORQUE] = 0.0
            if self._si[k.SI_STATE] == bus.STATE_ENABLED:
                self._si[k.SI_STATE] = bus.STATE_DISABLED
                self._reset_controllers()
                self._drop_demand()

    def power_off(self) -> None:
        """As ``disable``, and a running fault reaction ends at once in the fault state with the power stage
        off: for a drive whose ticks stop (its thread ends, the node leaves the bus), where nothing would
        end the reaction."""
        with self._lock:
            self.disable()
            if self._si[k.SI_STATE] == bus.STATE_FAULT_REACTION:
                k.power_off(self._si, self._s, self._x, self._fstate)
                self._reset_controllers()
                self._drop_demand()

    def clear_faults(self) -> None:
        """Reset latched faults; the drive comes back disabled (a fault still present trips again).

        Raises
        ------
        CommandError
            While the fault reaction brakes the motor (state ``fault_reaction``): nothing changes.
        """
        with self._lock:
            if self._si[k.SI_STATE] == bus.STATE_FAULT_REACTION:
                raise CommandError(
                    f"cannot clear the faults ({', '.join(self._fault_names())}): the fault reaction is "
                    "braking the motor; clear them once the state is fault"
                )
            if self._si[k.SI_STATE] == bus.STATE_FAULT:
                self._si[k.SI_STATE] = bus.STATE_DISABLED
            self._si[k.SI_FAULTS] = 0
            self._si[k.SI_CLAMP_RUN] = 0
            self._si[k.SI_FE_RUN] = 0

    def raise_fault(self, fault_bit: int) -> None:
        """Latch a fault from outside the loop (the CAN node's host-heartbeat watchdog), as the loop
        latches its own: a supervision fault of an enabled drive starts the fault reaction from the last
        velocity estimate, any other switches the power stage off at once."""
        with self._lock:
            if fault_bit not in bus.FAULT_NAMES:
                raise ValueError(f"unknown fault bit {fault_bit} (known: {sorted(bus.FAULT_NAMES)})")
            was_exciting = self.exciting
            self._stop_excitation(bus.EXC_END_STOPPED)
            last = (int(self._si[k.SI_REC_POS]) - 1) % self.recorder.capacity
            velocity = float(self.recorder.samples[last, k.REC_V]) if self._si[k.SI_REC_POS] > 0 else 0.0
            k.latch_fault(fault_bit, velocity, self._si, self._s, self._x, self._fstate, self._cfg)
            if self._si[k.SI_STATE] == bus.STATE_FAULT:
                self._reset_controllers()
            self._drop_demand()
        self._notify("fault")
        if was_exciting:
            self._notify("excitation_end")

    def command_velocity(self, velocity: float) -> None:
        """Set the velocity command, rad/s, within +-limits.velocity."""
        with self._lock:
            limit = float(self.params.get("limits.velocity"))
            if not (math.isfinite(velocity) and abs(velocity) <= limit):
                raise CommandError(
                    f"velocity command {velocity:g} rad/s is out of range [-{limit:g}, {limit:g}] rad/s"
                )
            self._velocity_command = float(velocity)
            self._cfg[k.CFG_V_CMD] = velocity
            if self._control_mode == "velocity":
                # back to the constant command from a cyclic set-point or a velocity ramp
                self._set_source(None)
                self._set_cyclic(False)
                self._cfg[k.CFG_MODE] = k.MODE_VELOCITY

    # ------------------------------------------------------------------ position loop and set-points
    @property
    def control_mode(self) -> str:
        return self._control_mode

    def set_control_mode(self, mode: str) -> None:
        """Switch between ``velocity`` (the velocity command closes the velocity loop) and ``position``
        (the position loop closed around it).

        Entering position mode sets the position demand to the present encoder position at rest (zero
        velocity and acceleration): bumpless, the controllers keep their state. Entering velocity mode
        sets the velocity command to 0 (the motor stops unless a new command comes). Switching to the
        mode in force changes nothing.

        Raises
        ------
        ParameterRangeError
            `mode` is not one of ``velocity``, ``position``.
        CommandError
            Leaving position mode while an excitation injected at the position demand runs.
        """
        with self._lock:
            if mode not in CONTROL_MODES:
                raise ParameterRangeError(
                    "control_mode", f"control mode {mode!r} is not one of {', '.join(CONTROL_MODES)}", None
                )
            if mode == self._control_mode:
                return
            if self.exciting and self.params.get("excitation.injection") == "position":
                raise CommandError(
                    f"cannot switch to {mode} mode: an excitation at the position demand is running"
                )
            self._set_source(None)
            self._set_cyclic(False)
            self._si[k.SI_FE_RUN] = 0
            self._si[k.SI_PW_RUN] = 0
            if mode == "position":
                self._s[k.S_THETA_REF] = self._encoder_position()
                self._s[k.S_W_REF] = self._s[k.S_A_REF] = 0.0
                self._velocity_command = 0.0
                self._cfg[k.CFG_V_CMD] = 0.0
                self._cfg[k.CFG_MODE] = k.MODE_POSITION
            else:
                self._velocity_command = 0.0
                self._cfg[k.CFG_V_CMD] = 0.0
                self._cfg[k.CFG_MODE] = k.MODE_VELOCITY
            self._control_mode = mode

    def _encoder_position(self) -> float:
        """The motor position the encoder read at the last tick, rad."""
        return float(self._s[k.S_COUNTS_PREV] / self._cfg[k.CFG_COUNTS_PER_RAD])

    def _set_source(self, source: _ProfileSource | _RampSource | None) -> None:
        if source is None:
            tick = int(self._si[k.SI_TICK])
            self._source_end_tick = tick if self._source is None else min(tick, self._source.end_tick)
        self._source = source
        self._traj_source = None
        self._si[k.SI_TRAJ_K] = self._si[k.SI_TRAJ_N] = 0  # samples of the old source are void

    def _set_cyclic(self, cyclic: bool) -> None:
        self._cyclic = cyclic
        if not cyclic:
            self._cyclic_segment = None
        velocity, current = self._offsets if cyclic else (0.0, 0.0)
        self._cfg[k.CFG_CYCLIC_V_OFFSET] = velocity
        self._cfg[k.CFG_CYCLIC_I_OFFSET] = current

    def _demand_state(self) -> tuple[float, float, float]:
        """The demand (position, velocity, acceleration) the next tick would use (without excitation)."""
        if self._source is not None:
            return self._source.state(int(self._si[k.SI_TICK]))
        if self._control_mode == "position":
            return float(self._s[k.S_THETA_REF]), 0.0, 0.0
        return 0.0, float(self._velocity_demand()), 0.0

    def _velocity_demand(self) -> float:
        if self._cfg[k.CFG_MODE] == k.MODE_VELOCITY:
            return float(self._cfg[k.CFG_V_CMD])
        return float(self._s[k.S_W_REF])

    def _require_position_mode(self, what: str) -> None:
        if self._control_mode != "position":
            raise CommandError(f"{what} needs position mode (set_control_mode('position'))")
        if self._si[k.SI_STATE] != bus.STATE_ENABLED:
            raise CommandError(f"{what} refused: the drive is not enabled")

    def check_target(self, target_rad: float) -> None:
        """Refuse a position target outside the software limits or the armed travel window.

        Raises
        ------
        ParameterRangeError
            Named ``target_position``; ``too_high`` tells the side.
        """
        with self._lock:
            self._check_target(target_rad)

    def _check_target(self, target_rad: float) -> None:
        p = self.params
        low, high = float(p.get("limits.position_min")), float(p.get("limits.position_max"))
        if not math.isfinite(target_rad):
            raise ParameterRangeError(
                "target_position", f"target position {target_rad!r} is not finite", None
            )
        if not low <= target_rad <= high:
            raise ParameterRangeError(
                "target_position",
                f"target position {target_rad:g} rad is outside the software limits [{low:g}, {high:g}] rad",
                target_rad > high,
            )
        half = float(p.get("limits.travel_window"))
        if self._cfg[k.CFG_TRAVEL_ARMED] != 0.0 and half > 0.0:
            center = float(self._cfg[k.CFG_TRAVEL_CENTER])
            if abs(target_rad - center) > half:
                raise ParameterRangeError(
                    "target_position",
                    f"target position {target_rad:g} rad is outside the travel window "
                    f"[{center - half:g}, {center + half:g}] rad",
                    target_rad > center,
                )

    def move_to(self, target_rad: float, relative: bool = False) -> float:
        """Profile position: move to `target_rad` (relative: from the present position demand).

        Plans a trapezoid (``profile.jerk = 0``) or jerk-limited profile with the ``profile.*`` limits (the
        velocity at most ``limits.velocity``) from the present demand state, replacing a running move at
        once. Returns the profile's duration, s.

        Raises
        ------
        CommandError
            Not in position mode or not enabled.
        ParameterRangeError
            ``target_position`` outside the software limits or the travel window; nothing changes.
        """
        with self._lock:
            self._require_position_mode("move_to")
            p, v, a = self._demand_state()
            target = float(target_rad) + (p if relative else 0.0)
            self._check_target(target)
            prm = self.params
            profile = plan_move(
                p,
                v,
                a,
                target,
                min(float(prm.get("profile.velocity")), float(prm.get("limits.velocity"))),
                float(prm.get("profile.acceleration")),
                float(prm.get("profile.deceleration")),
                float(prm.get("profile.jerk")),
            )
            self._set_cyclic(False)
            self._set_source(_ProfileSource(profile, int(self._si[k.SI_TICK])))
            return profile.duration

    def halt(self) -> float:
        """Decelerate to standstill with ``profile.deceleration`` (and the jerk limit); returns the time, s.

        Position mode: the demand stops and holds where it came to rest. Velocity mode: the velocity
        command ramps to 0 (a new velocity command ends the ramp)."""
        with self._lock:
            return self._stop(
                float(self.params.get("profile.deceleration")), float(self.params.get("profile.jerk"))
            )

    def quick_stop(self) -> float:
        """As ``halt`` with ``profile.quick_stop_deceleration`` and no jerk limit."""
        with self._lock:
            return self._stop(float(self.params.get("profile.quick_stop_deceleration")), 0.0)

    def _stop(self, deceleration: float, jerk: float) -> float:
        tick = int(self._si[k.SI_TICK])
        p, v, a = self._demand_state()
        self._set_cyclic(False)
        if self._control_mode == "position":
            profile = self._plan_stop_within_limits(p, v, a, deceleration, jerk)
            self._set_source(_ProfileSource(profile, tick))
            return profile.duration
        duration = abs(v) / deceleration
        if duration > 0.0:
            self._set_source(_RampSource(v, 0.0, duration / TS_V, tick, False, 0.0))
            self._cfg[k.CFG_MODE] = k.MODE_VELOCITY_BUFFER
        self._velocity_command = 0.0
        self._cfg[k.CFG_V_CMD] = 0.0
        return duration

    def _plan_stop_within_limits(
        self, p: float, v: float, a: float, deceleration: float, jerk: float
    ) -> Profile:
        """The stop of a halt or quick stop, never planned beyond the software limits.

        As a drive's software limits clip its position demand, a stop whose end would lie beyond
        ``limits.position_min`` / ``limits.position_max`` brakes harder instead: with the deceleration that
        ends exactly at that limit, without a jerk limit (v^2 / (2 d) = the distance left). A demand already
        at or beyond the limit it moves towards stops at once (its velocity drops to 0)."""
        profile = plan_stop(p, v, a, deceleration, jerk)
        low, high = (
            float(self.params.get("limits.position_min")),
            float(self.params.get("limits.position_max")),
        )
        if low <= profile.target <= high:
            return profile
        limit = high if profile.target > high else low
        room = limit - p
        if room * v > 0.0:
            return plan_stop(p, v, 0.0, max(v * v / (2.0 * abs(room)), deceleration), 0.0)
        return plan_stop(p, 0.0, 0.0, deceleration, 0.0)

    @staticmethod
    def _period_ticks(period_s: float) -> float:
        if not (math.isfinite(period_s) and TS_V <= period_s <= MAX_SYNC_PERIOD_S):
            raise ParameterRangeError(
                "sync_period",
                f"interpolation period {period_s!r} s is out of range [{TS_V:g}, {MAX_SYNC_PERIOD_S:g}] s",
                None if not math.isfinite(period_s) else period_s > MAX_SYNC_PERIOD_S,
            )
        ticks = period_s / TS_V
        whole = round(ticks)
        return float(whole) if abs(ticks - whole) < 1e-6 else ticks  # 1 ms is 4 ticks, not 4 + 1e-15

    def cyclic_position(self, target_rad: float, period_s: float) -> None:
        """Cyclic synchronous position: the target of this SYNC, reached one `period_s` later.

        The demand runs linearly from the present demand (the previous target when SYNCs come on time) to
        `target_rad` over `period_s`, then holds it; velocity feedforward the segment's slope, acceleration
        feedforward the slope change from the previous segment over the period. The cyclic offsets
        (``set_offsets``) act from now on.

        Raises
        ------
        CommandError
            Not in position mode or not enabled.
        ParameterRangeError
            ``target_position`` outside the software limits or the travel window, or ``sync_period`` out
            of range; nothing changes.
        """
        with self._lock:
            self._require_position_mode("cyclic_position")
            period_ticks = self._period_ticks(period_s)
            self._check_target(float(target_rad))
            p, v, _ = self._demand_state()
            tick = int(self._si[k.SI_TICK])
            previous = self._cyclic_segment
            # the previous segment's slope, also when it ended before this SYNC came (late by up to one
            # period); after a longer gap (or a first segment) the demand's own velocity
            late = previous is not None and tick - previous.end_tick <= previous.period_ticks
            slope_before = previous.slope if late and self._cyclic else v
            source = _RampSource(p, float(target_rad), period_ticks, tick, True, slope_before)
            self._set_cyclic(True)
            self._set_source(source)
            self._cyclic_segment = source

    def cyclic_velocity(self, target_rad_s: float, period_s: float) -> None:
        """Cyclic synchronous velocity: the velocity command runs linearly from the present one to
        `target_rad_s` over `period_s`, then holds (acceleration feedforward: the ramp's slope). The cyclic
        offsets act from now on; ``command_velocity`` returns to a constant command.

        Raises
        ------
        CommandError
            Not in velocity mode.
        ParameterRangeError
            ``target_velocity`` beyond ``limits.velocity`` or ``sync_period`` out of range.
        """
        with self._lock:
            if self._control_mode != "velocity":
                raise CommandError("cyclic_velocity needs velocity mode (set_control_mode('velocity'))")
            period_ticks = self._period_ticks(period_s)
            limit = float(self.params.get("limits.velocity"))
            target = float(target_rad_s)
            if not (math.isfinite(target) and abs(target) <= limit):
                raise ParameterRangeError(
                    "target_velocity",
                    f"target velocity {target:g} rad/s is out of range [-{limit:g}, {limit:g}] rad/s",
                    None if not math.isfinite(target) else target > 0,
                )
            _, v, _ = self._demand_state()
            self._set_cyclic(True)
            self._set_source(_RampSource(v, target, period_ticks, int(self._si[k.SI_TICK]), False, 0.0))
            self._velocity_command = target
            self._cfg[k.CFG_V_CMD] = target
            self._cfg[k.CFG_MODE] = k.MODE_VELOCITY_BUFFER

    def set_offsets(self, velocity_rad_s: float = 0.0, current_a: float = 0.0) -> None:
        """The cyclic modes' velocity offset (0x60B1), rad/s, and torque offset as current (0x60B2), A:
        added to the velocity command and after the filters while the set-points are cyclic.

        Raises
        ------
        ParameterRangeError
            ``velocity_offset`` beyond ``limits.velocity`` or ``current_offset`` beyond ``limits.current``.
        """
        with self._lock:
            for name, value, limit in (
                ("velocity_offset", velocity_rad_s, float(self.params.get("limits.velocity"))),
                ("current_offset", current_a, float(self.params.get("limits.current"))),
            ):
                if not (math.isfinite(value) and abs(value) <= limit):
                    raise ParameterRangeError(
                        name,
                        f"{name} {value!r} is out of range [-{limit:g}, {limit:g}]",
                        None if not math.isfinite(value) else value > 0,
                    )
            self._offsets = (float(velocity_rad_s), float(current_a))
            self._set_cyclic(self._cyclic)

    def set_travel_window(self, center_rad: float | None) -> None:
        """Arm the travel-window check around `center_rad` with the ``limits.travel_window`` half width
        (None disarms): the motor leaving it while enabled latches the fault ``travel_window``."""
        with self._lock:
            if center_rad is None:
                self._cfg[k.CFG_TRAVEL_ARMED] = 0.0
                return
            if not math.isfinite(center_rad):
                raise ValueError(f"travel window center {center_rad!r} is not finite")
            self._cfg[k.CFG_TRAVEL_CENTER] = float(center_rad)
            self._cfg[k.CFG_TRAVEL_ARMED] = 1.0

    @property
    def travel_window_center(self) -> float | None:
        """The armed travel window's center, rad (None: disarmed)."""
        with self._lock:
            return float(self._cfg[k.CFG_TRAVEL_CENTER]) if self._cfg[k.CFG_TRAVEL_ARMED] else None

    @property
    def peak_torque_nm(self) -> float:
        """The motor's peak torque kt * i_max, Nm: the bound of the diagnostic load torque."""
        return self.plant.motor.kt * self.plant.motor.i_max

    @property
    def load_torque_nm(self) -> float:
        """The diagnostic load torque in force, Nm (0 after a disable, a fault or a host watchdog trip)."""
        with self._lock:
            return float(self._cfg[k.CFG_LOAD_TORQUE])

    def set_load_torque(self, torque_nm: float) -> None:
        """Apply an external torque at the load (the last mass of the chain; the motor of a rigid plant).

        A diagnostic for disturbance rejection: it acts in the plant integration at every current step,
        beside the backlash and friction torques, whatever the drive's state, positive in the direction of
        positive velocity (a braking load is negative). Disabling the drive, a fault or the host watchdog
        clears it, so that it does not keep pushing a machine nobody controls.

        Raises
        ------
        ParameterRangeError
            If the torque is not finite or its magnitude exceeds the motor's peak torque kt * i_max.
        CommandError
            A non-zero torque while a fault is latched.
        """
        with self._lock:
            peak = self.peak_torque_nm
            torque = float(torque_nm)
            if not math.isfinite(torque) or abs(torque) > peak:
                raise ParameterRangeError(
                    "load_torque.torque",
                    f"load_torque.torque = {torque:g} Nm is out of range [-{peak:g}, {peak:g}] Nm "
                    "(the motor's peak torque kt * i_max)",
                    None if not math.isfinite(torque) else torque > 0.0,
                )
            if torque != 0.0 and self._si[k.SI_STATE] in (bus.STATE_FAULT, bus.STATE_FAULT_REACTION):
                raise CommandError(
                    f"cannot apply a load torque: fault latched ({', '.join(self._fault_names())}); "
                    "clear it first"
                )
            self._cfg[k.CFG_LOAD_TORQUE] = torque

    def start_excitation(self) -> ExcitationSequence:
        """Start the excitation the parameters describe; return its sequence.

        Raises
        ------
        ExcitationRefused
            Drive not enabled, settings invalid, or the peak would exceed the velocity limit (velocity
            injection: |command| + |offset| + peak) or the current limit (current injection: peak).
        """
        with self._lock:
            if self._si[k.SI_STATE] != bus.STATE_ENABLED:
                raise ExcitationRefused("excitation refused: the drive is not enabled")
            spec = self.excitation_spec()
            if spec.kind == "off":
                raise ExcitationRefused("excitation refused: excitation.kind is 'off'")
            try:
                sequence = excitation_sequence(spec, TS_V)
            except ExcitationError as error:
                raise ExcitationRefused(f"excitation refused: {error}") from None
            v_limit = float(self.params.get("limits.velocity"))
            i_limit = float(self.params.get("limits.current"))
            offset = abs(float(self.params.get("excitation.velocity_offset")))
            injection = self.params.get("excitation.injection")
            at_current = injection == "current"
            if injection == "position":
                self._check_position_excitation(sequence.peak)
            command = abs(
                self._velocity_demand() if self._control_mode == "velocity" else self._demand_state()[1]
            )
            v_peak = command + offset + (0.0 if injection != "velocity" else sequence.peak)
            if v_peak > v_limit:
                raise ExcitationRefused(
                    f"excitation refused: velocity command + offset + excitation peak = {v_peak:g} rad/s "
                    f"exceeds limits.velocity = {v_limit:g} rad/s"
                )
            if at_current and sequence.peak > i_limit:
                raise ExcitationRefused(
                    f"excitation refused: excitation peak {sequence.peak:g} A "
                    f"exceeds limits.current = {i_limit:g} A"
                )
            self._excitation = sequence
            self._excitation_samples = np.array(sequence.samples if sequence.samples.size else np.zeros(1))
            self._cfg[k.CFG_EXC_END] = {"repeat": k.EXC_REPEAT, "stop": k.EXC_STOP, "hold": k.EXC_HOLD}[
                sequence.end
            ]
            self._si[k.SI_EXC_K] = 0
            self._si[k.SI_EXC_END] = bus.EXC_END_NONE
            self._si[k.SI_EXC_ON] = 1
            return sequence

    def _check_position_excitation(self, peak_rad: float) -> None:
        if self._control_mode != "position":
            raise ExcitationRefused(
                "excitation refused: injection 'position' needs position mode (set_control_mode('position'))"
            )
        half = float(self.params.get("limits.travel_window"))
        if self._cfg[k.CFG_TRAVEL_ARMED] != 0.0 and half > 0.0:
            center = float(self._cfg[k.CFG_TRAVEL_CENTER])
            p = self._demand_state()[0]
            reach = max(abs(p + peak_rad - center), abs(p - peak_rad - center))
            if reach > half:
                raise ExcitationRefused(
                    f"excitation refused: position demand {p:g} rad +- peak {peak_rad:g} rad leaves the "
                    f"travel window [{center - half:g}, {center + half:g}] rad"
                )

    def stop_excitation(self) -> None:
        with self._lock:
            self._stop_excitation(bus.EXC_END_STOPPED)

    def _stop_excitation(self, reason: int) -> None:
        if self._si[k.SI_EXC_ON]:
            self._si[k.SI_EXC_ON] = 0
            self._si[k.SI_EXC_END] = reason

    def _drop_demand(self) -> None:
        """Power stage off or on: no move continues; the position demand is the motor's position at rest
        (the loop keeps it there while the stage is off), a buffered velocity command ramps no more."""
        self._set_source(None)
        self._cyclic_segment = None
        self._s[k.S_THETA_REF] = self._encoder_position()
        self._s[k.S_W_REF] = self._s[k.S_A_REF] = 0.0
        self._si[k.SI_FE_RUN] = self._si[k.SI_PW_RUN] = 0
        if self._cfg[k.CFG_MODE] == k.MODE_VELOCITY_BUFFER:
            self._set_cyclic(False)
            self._velocity_command = 0.0
            self._cfg[k.CFG_V_CMD] = 0.0
            self._cfg[k.CFG_MODE] = k.MODE_VELOCITY

    def _reset_controllers(self) -> None:
        self._s[k.S_V_SUM] = self._s[k.S_I_SUM] = self._s[k.S_U_PREV] = self._s[k.S_I_REF] = 0.0
        self._fstate[:] = 0.0
        self._x[0] = 0.0  # the power stage conducts no current while off
        self._si[k.SI_CLAMP_RUN] = 0

    # ------------------------------------------------------------------ running
    def add_listener(self, listener: EventListener) -> None:
        """Call `listener` after each tick that latched a fault or ended the excitation."""
        self._listeners.append(listener)

    def prepare(self) -> None:
        """Compile (or load from numba's cache) the fixed-step loop now, not in the first tick: done
        before the drive goes on the bus, so that no CAN request waits for the compiler."""
        with self._lock:
            self._run_kernel(0)
            # the host watchdog latches its fault through the compiled latch_fault: on scratch copies
            scratch = (self._si.copy(), self._s.copy(), self._x.copy(), self._fstate.copy(), self._cfg.copy())
            k.latch_fault(bus.FAULT_HOST_HEARTBEAT, 0.0, *scratch)

    def run(self, n_ticks: int) -> None:
        """Advance the firmware by `n_ticks` velocity ticks (n_ticks * Ts_v of drive time)."""
        remaining = int(n_ticks)
        while remaining > 0:
            with self._lock:
                before = (int(self._si[k.SI_STATE]), int(self._si[k.SI_EXC_ON]), int(self._si[k.SI_FAULTS]))
                chunk = self._fill_trajectory(remaining)
                done = self._run_kernel(chunk)
                event = self._si[k.SI_EVENTS] != 0
                if event and self._si[k.SI_STATE] != bus.STATE_ENABLED:
                    self._drop_demand()
            remaining -= done
            if event:
                if int(self._si[k.SI_FAULTS]) & ~before[2]:
                    self._notify("fault")
                elif before[0] == bus.STATE_FAULT_REACTION and self._si[k.SI_STATE] == bus.STATE_FAULT:
                    self._notify("fault_reaction_end")
                if before[1] and not self._si[k.SI_EXC_ON]:
                    self._notify("excitation_end")

    def _fill_trajectory(self, n_ticks: int) -> int:
        """Make the trajectory buffer hold the demand of the next ticks (up to a buffer's worth ahead, so
        that short calls share one fill); return how many ticks the loop may run on it (all of `n_ticks`
        when no source is in force)."""
        source = self._source
        if source is None:
            return n_ticks
        unread = int(self._si[k.SI_TRAJ_N] - self._si[k.SI_TRAJ_K])
        if self._traj_source is source and unread > 0:
            return min(n_ticks, unread)
        tick = int(self._si[k.SI_TICK])
        if tick >= source.end_tick:
            # the source is over: its last sample stays in the loop's demand state
            p, v, a = source.sample(np.array([tick]))
            self._s[k.S_THETA_REF], self._s[k.S_W_REF], self._s[k.S_A_REF] = p[0], v[0], a[0]
            if self._cfg[k.CFG_MODE] == k.MODE_VELOCITY_BUFFER and not self._cyclic:
                # a velocity ramp (halt) ended: the constant command (0) takes over
                self._cfg[k.CFG_MODE] = k.MODE_VELOCITY
            self._set_source(None)
            return n_ticks
        n = min(TRAJECTORY_CHUNK_TICKS, source.end_tick - tick + 1)
        ticks = np.arange(tick, tick + n)
        p, v, a = source.sample(ticks)
        self._traj[k.TRAJ_THETA, :n] = p
        self._traj[k.TRAJ_W, :n] = v
        self._traj[k.TRAJ_A, :n] = a
        self._si[k.SI_TRAJ_K] = 0
        self._si[k.SI_TRAJ_N] = n
        self._traj_source = source
        return min(n_ticks, n)

    def _run_kernel(self, n_ticks: int) -> int:
        done = k.run_ticks(
            n_ticks,
            self._x,
            self._ad,
            self._bu,
            self._bt,
            self._gap_coupling,
            self._gap_half,
            self._gap_stiffness,
            self._friction_mass,
            self._friction_torque,
            self._coef,
            self._fstate,
            self._excitation_samples,
            self._cfg,
            self._s,
            self._si,
            self._rng,
            self.recorder.samples,
            self.recorder.ticks,
            self._traj,
        )
        self.recorder.written = int(self._si[k.SI_REC_POS])
        return done

    def run_for(self, seconds: float) -> None:
        """Advance by `seconds` of drive time (rounded to whole ticks)."""
        self.run(round(seconds / TS_V))

    def _notify(self, event: str) -> None:
        status = self.status()
        for listener in list(self._listeners):
            listener(event, status)

    # ------------------------------------------------------------------ status
    @property
    def exciting(self) -> bool:
        return bool(self._si[k.SI_EXC_ON])

    @property
    def tick(self) -> int:
        """``status().tick`` without building the snapshot: velocity ticks since start (the SYNC path
        reads it several times a millisecond)."""
        with self._lock:
            return int(self._si[k.SI_TICK])

    def position_feedback(self) -> tuple[float, float, float]:
        """``status()``'s (position, position_demand, following_error), rad, without building the
        snapshot: what the position objects a TPDO carries at every SYNC need."""
        with self._lock:
            if not self._si[k.SI_REC_POS] > 0:
                return 0.0, 0.0, 0.0
            row = self.recorder.samples[(int(self._si[k.SI_REC_POS]) - 1) % self.recorder.capacity]
            theta = float(row[k.REC_THETA])
            if self._control_mode != "position":
                return theta, theta, 0.0
            demand = float(row[k.REC_THETA_REF])
            return theta, demand, demand - theta

    @property
    def excitation(self) -> ExcitationSequence:
        """The sequence of the running (or last) excitation."""
        return self._excitation

    def _fault_names(self) -> tuple[str, ...]:
        bits = int(self._si[k.SI_FAULTS])
        return tuple(name for bit, name in bus.FAULT_NAMES.items() if bits & bit)

    def status(self) -> DriveStatus:
        with self._lock:
            last = (int(self._si[k.SI_REC_POS]) - 1) % self.recorder.capacity
            written = self._si[k.SI_REC_POS] > 0
            return DriveStatus(
                state=bus.DRIVE_STATE_NAMES[int(self._si[k.SI_STATE])],
                faults=self._fault_names(),
                fault_bits=int(self._si[k.SI_FAULTS]),
                tick=int(self._si[k.SI_TICK]),
                velocity=float(self.recorder.samples[last, k.REC_V]) if written else 0.0,
                current=float(self._x[0]),
                current_command=float(self.recorder.samples[last, k.REC_I_CMD]) if written else 0.0,
                position=float(self.recorder.samples[last, k.REC_THETA]) if written else 0.0,
                exciting=bool(self._si[k.SI_EXC_ON]),
                excitation_end=bus.EXCITATION_END_NAMES[int(self._si[k.SI_EXC_END])],
                clamp_ticks=int(self._si[k.SI_CLAMP_RUN]),
                **self._position_status(last, bool(written)),
            )

    def _position_status(self, last: int, written: bool) -> dict[str, object]:
        tick = int(self._si[k.SI_TICK])
        source = self._source
        # the sample of tick end_tick is the first at the target; status().tick counts the ticks run, so
        # that sample is in the loop once tick > end_tick
        done = source is None or tick > source.end_tick
        end_tick = self._source_end_tick if source is None else source.end_tick
        rec = self.recorder.samples
        theta = float(rec[last, k.REC_THETA]) if written else 0.0
        position = self._control_mode == "position"
        demand = float(rec[last, k.REC_THETA_REF]) if written and position else theta
        error = demand - theta if position else 0.0
        needed = max(1, round(float(self.params.get("position_loop.position_window_time_s")) / TS_V))
        settled = min(int(self._si[k.SI_PW_RUN]), tick - end_tick) >= needed
        return {
            "control_mode": self._control_mode,
            "position_demand": demand,
            "velocity_demand": float(self._s[k.S_W_REF]) if position else self._velocity_demand(),
            "following_error": error,
            "profile_done": done,
            "in_position_window": bool(
                position and done and settled and self._si[k.SI_STATE] == bus.STATE_ENABLED
            ),
        }

    def plant_state(self) -> np.ndarray:
        """A copy of the plant state [i, theta_0.., omega_0..] (A, rad, rad/s): for tests and the demo."""
        with self._lock:
            return self._x.copy()

    def set_plant_state(self, x: np.ndarray) -> None:
        """Place the plant in state `x` (tests: start away from rest)."""
        with self._lock:
            x = np.asarray(x, dtype=float)
            if x.shape != self._x.shape:
                raise ValueError(f"plant state must have shape {self._x.shape} (got {x.shape})")
            # a non-finite state is accepted: the loop latches bad_plant_state on its next tick
            self._s[k.S_COUNTS_PREV] = np.floor(x[1] * self._cfg[k.CFG_COUNTS_PER_RAD])
            self._x[:] = x
