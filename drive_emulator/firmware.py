"""The drive's firmware: configuration, command and status around the compiled fixed-step loop.

Like a real servo it keeps three things apart:

- configuration: the parameter table (``params``), changed only through validated writes;
- command: enable / disable, fault reset, velocity command, excitation start / stop, and the
  diagnostic load torque (``set_load_torque``);
- status: ``status()``, a consistent snapshot (state, latched faults, time, signals).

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
        ``disabled``, ``enabled`` or ``fault``.
    faults : tuple of str
        Latched faults (empty unless state is ``fault``).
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

    @property
    def time_s(self) -> float:
        return self.tick * TS_V


EventListener = Callable[[str, DriveStatus], None]
"""Called with ``"fault"`` or ``"excitation_end"`` and the status right after the tick that caused it."""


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
        cfg[k.CFG_V_CMD] = float(np.clip(self._velocity_command, -cfg[k.CFG_V_LIMIT], cfg[k.CFG_V_LIMIT]))
        for slot in range(N_FILTER_SLOTS):
            new = discrete_coefficients(p.filter_spec(slot + 1), TS_V)
            if not np.array_equal(new, self._coef[slot]):
                if p.filter_spec(slot + 1).type == "off":
                    self._fstate[slot] = 0.0  # an inactive slot holds no memory
                self._coef[slot] = new
        self._applied_revision = p.revision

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
        """Switch the power stage on. Refused while a fault is latched."""
        with self._lock:
            state = int(self._si[k.SI_STATE])
            if state == bus.STATE_FAULT:
                raise CommandError(
                    f"cannot enable: fault latched ({', '.join(self._fault_names())}); clear it first"
                )
            if state == bus.STATE_DISABLED:
                self._reset_controllers()
                self._si[k.SI_STATE] = bus.STATE_ENABLED

    def disable(self) -> None:
        """Switch the power stage off (the motor coasts), stop any excitation, clear the load torque."""
        with self._lock:
            self._stop_excitation(bus.EXC_END_STOPPED)
            self._cfg[k.CFG_LOAD_TORQUE] = 0.0
            if self._si[k.SI_STATE] == bus.STATE_ENABLED:
                self._si[k.SI_STATE] = bus.STATE_DISABLED
                self._reset_controllers()

    def clear_faults(self) -> None:
        """Reset latched faults; the drive comes back disabled (a fault still present trips again)."""
        with self._lock:
            if self._si[k.SI_STATE] == bus.STATE_FAULT:
                self._si[k.SI_STATE] = bus.STATE_DISABLED
            self._si[k.SI_FAULTS] = 0
            self._si[k.SI_CLAMP_RUN] = 0

    def raise_fault(self, fault_bit: int) -> None:
        """Latch a fault from outside the loop (the CAN node's host-heartbeat watchdog)."""
        with self._lock:
            if fault_bit not in bus.FAULT_NAMES:
                raise ValueError(f"unknown fault bit {fault_bit} (known: {sorted(bus.FAULT_NAMES)})")
            was_exciting = self.exciting
            self._stop_excitation(bus.EXC_END_STOPPED)
            self._si[k.SI_STATE] = bus.STATE_FAULT
            self._si[k.SI_FAULTS] |= fault_bit
            self._cfg[k.CFG_LOAD_TORQUE] = 0.0
            self._reset_controllers()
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
            if torque != 0.0 and self._si[k.SI_STATE] == bus.STATE_FAULT:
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
            at_current = self.params.get("excitation.injection") == "current"
            v_peak = abs(self._velocity_command) + offset + (0.0 if at_current else sequence.peak)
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

    def stop_excitation(self) -> None:
        with self._lock:
            self._stop_excitation(bus.EXC_END_STOPPED)

    def _stop_excitation(self, reason: int) -> None:
        if self._si[k.SI_EXC_ON]:
            self._si[k.SI_EXC_ON] = 0
            self._si[k.SI_EXC_END] = reason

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

    def run(self, n_ticks: int) -> None:
        """Advance the firmware by `n_ticks` velocity ticks (n_ticks * Ts_v of drive time)."""
        remaining = int(n_ticks)
        while remaining > 0:
            with self._lock:
                before = (int(self._si[k.SI_STATE]), int(self._si[k.SI_EXC_ON]))
                done = self._run_kernel(remaining)
                event = self._si[k.SI_EVENTS] != 0
            remaining -= done
            if event:
                if before[0] != bus.STATE_FAULT and self._si[k.SI_STATE] == bus.STATE_FAULT:
                    self._notify("fault")
                if before[1] and not self._si[k.SI_EXC_ON]:
                    self._notify("excitation_end")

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
                velocity=float(self.recorder.samples[k.REC_V, last]) if written else 0.0,
                current=float(self._x[0]),
                current_command=float(self.recorder.samples[k.REC_I_CMD, last]) if written else 0.0,
                position=float(self.recorder.samples[k.REC_THETA, last]) if written else 0.0,
                exciting=bool(self._si[k.SI_EXC_ON]),
                excitation_end=bus.EXCITATION_END_NAMES[int(self._si[k.SI_EXC_END])],
                clamp_ticks=int(self._si[k.SI_CLAMP_RUN]),
            )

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
