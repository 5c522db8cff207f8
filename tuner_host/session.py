"""The Bode-plot auto-tuning session over CAN (Krah, PCIM 2004; drive-model.md, "The paper's procedure").

``TuningSession.run()`` does, against one node:

1. connect: find the node, check its identity; refuse a drive in another host's session or with latched
   faults (unless told to clear them) without touching it; take a free host node id, arm the drive's
   watchdog on it, start the host heartbeat, open a commissioning session (the drive snapshots its
   parameters), back up every tunable parameter;
2. measure the open loop: filters off, integral off, a measuring Kp from the motor data, PRBS at the
   velocity command auto-ranged from small upward until the coherence is good while current and
   velocity stay within limits; L = V/E by the excitation-instrument estimator; G = L / (C F). The
   regime: two standstill measurements at different amplitudes (the ranging's last two, or one more
   short one) are compared (``procedure.regime_check``); where friction or backlash makes the response
   depend on the amplitude, the open loop is measured, and the design verified and stepped, in motion
   at a velocity offset (within ``travel_limit_rad``); a given ``velocity_offset`` is used as it is;
3. model: the chain of masses fitted to G (``mechanics``) and the robustness rule's 4 plant variants;
4. design: the chosen strategy (``strategies``; default ``robust``: the widest PI and filters that keep
   the rule, by a global search; ``paper``: the paper's lag filter and peaking oval) -- never an
   unstable or limit-violating prediction;
5. write filters and gains in an order whose every intermediate state is predicted stable;
6. verify: measure the new open and closed loop and a small velocity step; back off or roll back when
   the measured peaking exceeds the target by more than 0.5 dB or the loop looks unstable (the loop of
   ``verification``, which the replay runs on the logged measurements);
7. with ``loops = ("velocity", "position")``: the position stage (``position_design``,
   ``position_measure``, ``position_move``): Kv from the verified velocity closed loop by the same
   peaking rule, full velocity and acceleration feedforward with the identified total inertia, the
   position loop measured with a PRBS at the position demand (in motion, on a profile move's cruise,
   where the velocity loop was measured in motion) and backed off until its peaking keeps the target
   + 0.5 dB, then a position step and a jerk-limited profile position move (0x607A with the set-point
   handshake) read from the stream;
8. commit (and ``save``), or on any failure, timeout, fault or Ctrl-C: restore the backup (Kv and the
   feedforward with the rest) and leave the drive disabled, not exciting, in profile velocity mode
   (read back before the message says so).

A write error of the report folder (a full disk) never stops the host's threads: the session log stops
and the session rolls back (or, after the commit, says that the new tuning is in the drive).
"""

from __future__ import annotations

import contextlib
import dataclasses
import errno
import json
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import can
import canopen
import numpy as np

from drive_emulator.contract import bus
from drive_emulator.contract.bus import (
    N_FILTER_SLOTS,
    VELOCITY_UNIT_RAD_S,
    velocity_from_bus,
    velocity_to_bus,
)
from drive_emulator.contract.excitation import ExcitationSpec
from drive_emulator.contract.filters import FILTER_FIELDS, FilterSpec
from drive_emulator.contract.timing import TS_V

from .capture import StreamCapture, decode_capture
from .client import DriveClient, DriveError, DriveState, wait_until
from .fit import MotorData
from .frf import LoopMeasurement
from .inertia import estimate_inertia
from .pi_design import PIDesign, predict
from .position_design import feedforward, identified_inertia
from .position_measure import (
    IN_MOTION_MARGIN_S,
    IN_MOTION_PERIODS,
    POSITION_ATTEMPTS,
    POSITION_SETTINGS,
    POSITION_STEP_SETTLE_S,
    PositionLoop,
    estimate_position,
    position_section,
    position_step,
    quantise_position_amplitude,
)
from .position_move import (
    MOVE_SETTLE_S,
    analyse_streamed_move,
    move_record,
    move_settings,
    planned_move,
)
from .procedure import (
    MEASUREMENT_RETRIES,
    RANGING_BITS_LESS,
    RANGING_COHERENCE,
    STEP_SETTLE_S,
    Capture,
    TuningPlan,
    capture_from_frames,
    coherence_summary,
    estimate,
    linear_amplitude,
    looks_stable,
    lost_too_much,
    plan_tuning,
    ranging_resolution,
    regime_check,
    regime_pair,
    regime_section,
    resolution_bits,
    settle_periods,
    step_from_frames,
    velocity_sign_kept,
)
from .report_json import (
    MotionCheck,
    RegimeCheck,
    Report,
    build_measure_report,
    build_report_skeleton,
    set_report_result,
    write_text_atomic,
)
from .stability import integrators
from .strategies import DEFAULT_STRATEGY
from .verification import (
    LimitHit,
    VerificationLoop,
    judge_verification,
    quantise_amplitude,
    verification_amplitude,
)

START_AMPLITUDE_QUANTA = 20  # first ranging amplitude, in quanta of the velocity estimate
STREAM_STALL_S = 10.0  # no stream frame for this long during a measurement: the link is dead
MIN_AMPLITUDE_QUANTA = 400  # the measurement amplitude floor, in quanta of the velocity estimate
STANDSTILL_RAD_S = 50 * VELOCITY_UNIT_RAD_S  # after the step the motor is at rest below this (1.2 rad/s)
DEFAULT_TRAVEL_LIMIT_RAD = 500.0  # 80 motor revolutions: what measuring in motion may take by default


LOOP_CHOICES = (("velocity",), ("velocity", "position"))
"""What ``--loops`` may name: the velocity loop alone, or the cascade with the position loop."""
DEFAULT_LOOPS = ("velocity", "position")
"""The loops a session tunes unless told otherwise: the cascade (``TuneOptions.loops`` and ``--loops``
of ``servo-tune tune`` and ``demo``)."""


class TuningError(RuntimeError):
    """The session failed; the message says what happened and what was restored."""


@dataclass
class TuneOptions:
    """Settings of a session.

    Attributes
    ----------
    peaking_db : float
        Target max |T|, dB (the peaking oval).
    dry_run : bool
        Measure and compute, but write nothing (the session is aborted at the end).
    save : bool
        Store the result in the drive (0x1010) after a successful verification.
    velocity_offset : float or None
        Constant velocity while measuring, designing and verifying, rad/s: given, it is used as it
        is; None (default): the session compares two standstill measurements at different amplitudes
        (``procedure.regime_check``) and measures in motion when friction or backlash shows.
    travel_limit_rad : float
        The motor travel, rad, that measuring in motion may take (the velocity offset times the
        duration of every measurement at it); a session that would need more stops with an error.
    current_share : float
        Largest share of the current limit the excitation may use.
    prbs_bits : int
        PRBS register length of the first measurement (frequency resolution 4000 / (2^n - 1) Hz).
    periods : int
        Periods averaged in the final measurement (one more is run and dropped as transient).
    max_lost_share : float
        A measurement losing more samples than this share is an error.
    watchdog_ms : int
        The drive disables when the host's heartbeat is silent this long.
    measure_crossover_hz : float
        The measuring Kp makes the motor-only loop cross 0 dB here (low: stable with margin).
    strategy : str
        A name in ``strategies.STRATEGIES`` (default ``strategies.DEFAULT_STRATEGY``).
    clear_faults : bool
        Clear the drive's latched faults (CiA 402 fault reset) before tuning; without it a faulted
        drive is refused.
    loops : tuple of str
        The loops to tune, in cascade order: ``("velocity",)`` or ``("velocity", "position")`` (then
        the position stage follows the velocity loop's verification); default ``DEFAULT_LOOPS``, the
        cascade.
    """

    peaking_db: float = 1.0
    dry_run: bool = False
    save: bool = False
    velocity_offset: float | None = None
    travel_limit_rad: float = DEFAULT_TRAVEL_LIMIT_RAD
    current_share: float = 0.3
    prbs_bits: int = 11
    periods: int = 4
    max_lost_share: float = 0.05
    watchdog_ms: int = 1000
    measure_crossover_hz: float = 20.0
    step_size_rad_s: float = 5.0
    plant_name: str | None = None
    measure_only: bool = False
    strategy: str = DEFAULT_STRATEGY
    clear_faults: bool = False
    loops: tuple[str, ...] = DEFAULT_LOOPS

    def __post_init__(self) -> None:
        if tuple(self.loops) not in LOOP_CHOICES:
            allowed = ", ".join(",".join(c) for c in LOOP_CHOICES)
            raise ValueError(f"loops must be one of {allowed} (got {','.join(self.loops)})")
        self.loops = tuple(self.loops)


Progress = Callable[[str, float], None]
"""Called with a phase name and its share done (0..1)."""


@dataclass
class SessionState:
    """What the session learnt, for the report."""

    backup: dict = field(default_factory=dict)
    messages: list[str] = field(default_factory=list)
    captures: dict[str, Capture] = field(default_factory=dict)
    regime_check: RegimeCheck | None = None
    motion: MotionCheck | None = None  # the amplitude chosen in motion
    velocity_min: float | None = None  # in motion: the smallest velocity in the offset's direction


def _slots(filters: tuple[FilterSpec, ...]) -> list[FilterSpec]:
    """`filters` in the drive's slots, in order, the free slots off."""
    return [*filters, *[FilterSpec()] * (N_FILTER_SLOTS - len(filters))]


def _filter_params(slot: int, spec: FilterSpec) -> dict[str, object]:
    """The slot's writes, fields first and the type last: the filter switches over in one write."""
    values: dict[str, object] = {f"filter{slot}.{name}": float(getattr(spec, name)) for name in FILTER_FIELDS}
    values[f"filter{slot}.type"] = spec.type
    return values


class SessionLog(can.Listener):
    """The session's CAN traffic as a candump -L log (python-can's writer for .log files).

    It runs on the network's receive thread, where an exception would stop every listener (the SDO
    answers, the capture): a write error (a full disk, a read-only folder) stops the log instead and
    is kept in ``error`` for the session to act on.
    """

    def __init__(self, path: Path) -> None:
        self.path = path
        self._writer = can.Logger(str(path))
        self._lock = threading.Lock()  # the receive thread writes, the session's thread stops
        self._open = True
        self.error: OSError | None = None

    def on_message_received(self, msg: can.Message) -> None:
        with self._lock:
            if not self._open:
                return
            try:
                self._writer.on_message_received(msg)
            except OSError as error:
                self.error = error
                self._close()

    def stop(self) -> None:
        """Flush and close (a full disk may only show here); once."""
        with self._lock:
            self._close()

    def _close(self) -> None:
        if not self._open:
            return
        self._open = False
        try:
            self._writer.stop()
        except OSError as error:
            self.error = self.error or error

    def check(self) -> None:
        """Raise the write error, if any, as a TuningError naming the file."""
        if self.error is not None:
            raise TuningError(write_error_text(self.error, self.path))


def write_error_text(error: OSError, path: Path | str | None = None) -> str:
    """``cannot write FILE: No space left on device``: the file and the system's reason."""
    name = error.filename or path
    reason = error.strerror or errno.errorcode.get(error.errno or 0) or str(error)
    return f"cannot write {name}: {reason}"


class TuningSession:
    """One tuning session against node `client.node_id`.

    Parameters
    ----------
    network : canopen.Network
        Connected host network (it should receive its own frames, so that the session log holds both
        directions).
    client : DriveClient
    options : TuneOptions
    progress : Progress, optional
    report_dir : Path, optional
        Where the report, plots, samples and the CAN log go.
    """

    def __init__(
        self,
        network: canopen.Network,
        client: DriveClient,
        options: TuneOptions | None = None,
        progress: Progress | None = None,
        report_dir: Path | None = None,
    ) -> None:
        self.network = network
        self.client = client
        self.options = options or TuneOptions()
        self.progress = progress or (lambda phase, share: None)
        self.report_dir = Path(report_dir) if report_dir is not None else None
        self.state = SessionState()
        self.capture = StreamCapture(client.node_id)
        self._session_open = False
        self._watchdog_armed = False
        self._log: SessionLog | None = None
        self._wall_start = 0.0
        self._tick_start = 0
        self._drive_ticks_used = 0
        self._report: Report | None = None
        self._committed = False
        self._saved = False
        self._motor: MotorData | None = None  # the drive's motor data, read once at connect
        self._kp_measure = math.inf  # the measuring gain, A/(rad/s), once set
        self._periods = self.options.periods  # of the open loop and verification (fewer at more bits)
        self._written: PIDesign | None = None  # the design last written whole (None: the measuring loop)
        # the velocity offset the measurements run at (the option, or the regime check's choice)
        self._offset = self.options.velocity_offset or 0.0
        self._travel_rad = 0.0  # motor travel of the measurements in motion so far
        self._verify_amplitude = 0.0  # the last verification's amplitude, rad/s
        self._position_mode = False  # the drive was put in profile position mode by this session
        self._position_displacement = 0.0  # rad the position measurements in motion left the motor away
        self._open_position = 0.0  # the motor position when the session opened, rad
        self._travel_window_before: float | None = None  # limits.travel_window before the session, rad

    @property
    def report(self) -> dict | None:
        """The session's report so far (also after a rollback: what was measured and why)."""
        return self._report

    # ------------------------------------------------------------------ top level
    def run(self) -> dict:
        """Run the whole session; return the report dictionary (also written to `report_dir`)."""
        self._wall_start = time.monotonic()
        self.network.notifier.add_listener(self.capture)
        try:
            if self.report_dir is not None:
                self.report_dir.mkdir(parents=True, exist_ok=True)
                self._log = SessionLog(self.report_dir / "session.log")
                self.network.notifier.add_listener(self._log)
            report = self._run()
            self._stop_log()
            self._check_log()  # the log's last lines may fail only when it is flushed
        except BaseException as error:
            restored = self._rollback()
            self._stop_log()  # after the rollback: the log shows it
            text = write_error_text(error) if isinstance(error, OSError) else str(error)
            if self._report is not None:  # a report of what was measured and why it was rolled back
                if not self._committed:
                    self._report["outcome"] = "rolled_back"
                self.state.messages.append(
                    f"{'stopped' if self._committed else 'rolled back'}: {text}; {restored}"
                )
                with contextlib.suppress(Exception):
                    self._complete(self._report)
            if isinstance(
                error,
                TuningError
                | DriveError
                | OSError
                | can.CanError
                | canopen.SdoCommunicationError
                | canopen.SdoAbortedError,
            ):
                raise TuningError(f"{text}; {restored}") from error
            if isinstance(error, KeyboardInterrupt):
                raise TuningError(f"interrupted; {restored}") from error
            raise
        finally:
            self.network.notifier.remove_listener(self.capture)
            self._stop_log()
        return report

    def _stop_log(self) -> None:
        if self._log is not None:
            with contextlib.suppress(ValueError):  # already removed
                self.network.notifier.remove_listener(self._log)
            self._log.stop()

    def _check_log(self) -> None:
        if self._log is not None:
            self._log.check()

    def _run(self) -> dict:
        c, o = self.client, self.options
        # 1. connect
        self.progress("connect", 0.0)
        c.wait_for_node()
        # until the session is this tuner's, one-frame (expedited) SDO only: the drive has one SDO
        # channel, and a segmented transfer of a second client breaks one of the session's owner
        c.check_device_type()
        c.check_no_session()  # nothing is written before these checks
        self._clear_or_refuse_faults()
        given = c.host_node_id is not None
        host_id = c.ensure_host_id()
        self.state.messages.append(
            f"host node id 0x{host_id:02X} ({'given' if given else 'chosen: no heartbeat of it on the bus'})"
        )
        c.arm_watchdog(o.watchdog_ms)  # then the heartbeat: the drive's watchdog starts with its first beat
        self._watchdog_armed = True
        c.start_heartbeat(0.05)
        c.set_operational()
        c.open_session()
        self._session_open = True
        owner = c.session_owner()
        if owner is not None and owner != host_id:
            raise TuningError(
                f"node {c.node_id}'s session opened for host 0x{owner:02X}, not this tuner's "
                f"0x{host_id:02X}: another tuner re-pointed the watchdog meanwhile"
            )
        identity = c.identity()
        self.state.backup = c.read_all()
        if "position" in o.loops:  # the travel window's centre: the drive arms it where the session opened
            self._open_position = c.position_actual()
            # the drive itself holds the session's moves within the travel limit (a tighter window stays);
            # the user's value goes back before the commit, the rollback restores it with the rest
            self._travel_window_before = float(self.state.backup["limits.travel_window"])
            if not 0.0 < self._travel_window_before <= o.travel_limit_rad:
                c.set("limits.travel_window", o.travel_limit_rad)
        self._tick_start = c.status().tick
        motor = self._motor = c.motor_data()
        self._write_json("params_before.json", self.state.backup)
        self.progress("connect", 1.0)

        if o.measure_only:
            return self._measure_present(identity, motor)

        # 2. measure the open loop
        kp_meas = float(np.float32(2 * math.pi * o.measure_crossover_hz * motor.J / motor.kt))
        c.disable()
        c.set_many({"velocity_loop.Tn": 0.0, "velocity_loop.Kp": kp_meas})
        kp_meas = float(c.get("velocity_loop.Kp"))  # the drive's REAL32 value: G = L / Kp exactly
        self._kp_measure = kp_meas
        for slot in range(1, N_FILTER_SLOTS + 1):
            c.set(f"filter{slot}.type", "off")
        c.enable()
        measurement, amplitude, bits = self._measure_open_loop(kp_meas, motor)

        # 3. filter, 4. PI
        self.progress("fit", 0.0)

        def plan_now() -> TuningPlan:  # the chosen strategy only, on the measurement as it stands
            return plan_tuning(
                measurement,
                kp_meas,
                motor,
                o.peaking_db,
                self.state.backup,
                o.strategy,
                lambda share: self.progress(o.strategy, share),
            )

        plan = plan_now()
        # the paper's flow: a finer grid for a low resonance; the other strategies fit a model of G
        needed = resolution_bits(plan, bits) if o.strategy == "paper" else bits
        if needed > bits:
            # the lowest resonance needs a finer frequency grid (about a tenth of its frequency)
            self.state.messages.append(
                f"lowest resonance near {plan.lowest_resonance_hz:.1f} Hz: measuring again with "
                f"{needed}-bit PRBS ({1 / (TS_V * ((1 << needed) - 1)):.2f} Hz resolution)"
            )
            bits = needed
            capture = self._capture("open_loop", amplitude, bits, periods=self._periods)
            measurement = estimate(capture)
            plan = plan_now()
        self.state.messages.append(coherence_summary(measurement, self._offset)["text"])
        self.state.messages.extend(plan.notes)
        self.progress("fit", 1.0)
        self.progress("PI design", 1.0)
        result = plan.result
        report = self._report_skeleton(identity, motor, measurement, kp_meas, amplitude, bits, plan)
        report["regime"] = regime_section(
            self.state.regime_check, self._offset, self.state.velocity_min, amplitude, self.state.motion
        )
        self.state.messages.append(report["regime"]["text"])
        self._report = report
        if o.dry_run:
            self._set_result(report, result)
            report["outcome"] = "dry_run"
            self.state.messages.append("dry run: nothing written; the session is aborted")
            self._finish(commit=False)
            return self._complete(report)

        # 5. write, 6. verify: the loop (``verification``) judges and backs off, the replay's too
        loop = VerificationLoop(plan, o.peaking_db)
        while not loop.done:
            self._write_result(plan, loop.design)
            try:
                measured, step = self._verify(loop.design, amplitude, bits)
            except _ExcitationEnded as ended:
                attempt = loop.record(LimitHit(ended.reason))
            else:
                attempt = loop.record(measured)
                self._set_result(report, attempt.design, attempt.verdict, measured, step)
            if not attempt.accepted:
                self.state.messages.append(loop.message(attempt))
        if not loop.accepted:
            raise TuningError(loop.failure())
        if "position" in o.loops:
            # 7. the position loop and feedforward, on the verified velocity loop (``position_*``)
            self._position_stage(plan, measured, bits, report)
        report["outcome"] = "tuned"
        self._check_log()  # a session without its log is not committed
        self._finish(commit=True)
        self.state.messages.append("the new tuning is committed in the drive")
        if o.save:
            c.save()
            self._saved = True
            self.state.messages.append("parameters stored in the drive (0x1010)")
        report["after_params"] = c.read_all()
        self._write_json("params_after.json", report["after_params"])
        return self._complete(report)

    # ------------------------------------------------------------------ connect
    def _clear_or_refuse_faults(self) -> None:
        """A drive with latched faults is refused unless `clear_faults`: then the CiA 402 fault reset."""
        c = self.client
        status = c.status(with_text=False)
        if status.state != "fault" and not status.faults:
            return
        found = fault_text(c.status(), c.error_code())
        if not self.options.clear_faults:
            raise TuningError(
                f"node {c.node_id} has latched faults ({found}); clear them with `servo-tune reset` "
                "or tune with --clear-faults"
            )
        after = c.clear_faults()
        if after.state == "fault" or after.faults:
            raise TuningError(
                f"node {c.node_id}'s faults did not clear ({fault_text(after, c.error_code())}; "
                f"before: {found})"
            )
        self.state.messages.append(f"faults cleared by the CiA 402 fault reset: {found}")

    # ------------------------------------------------------------------ measurement
    def _measure_present(self, identity: dict, motor) -> Report:
        """``servo-tune measure``: the open and closed loop with the drive's present parameters."""
        c, o = self.client, self.options
        backup = self.state.backup
        c.enable()
        kp = float(backup["velocity_loop.Kp"])
        quantum = 2 * math.pi / motor.encoder_counts / TS_V
        i_limit = float(c.get("limits.current"))
        amplitude = quantise_amplitude(
            min(2 * MIN_AMPLITUDE_QUANTA * quantum, o.current_share * i_limit / (2 * max(kp, 1e-6)))
        )
        self.progress("measure", 0.0)
        capture = self._capture("present", amplitude, o.prbs_bits, periods=o.periods)
        measurement = estimate(capture)
        verdict = judge_verification(
            measurement, o.peaking_db, integrators(float(backup["velocity_loop.Tn"]))
        )
        self.progress("measure", 0.7)
        step = self._step()
        self.progress("measure", 1.0)
        report = build_measure_report(
            node_id=c.node_id,
            plant=o.plant_name,
            identity=identity,
            peaking_db=o.peaking_db,
            motor=motor,
            backup=backup,
            measurement=measurement,
            capture=capture,
            kp=kp,
            velocity_offset=self._offset,
            metrics=verdict.metrics,
            step=step,
        )
        self._finish(commit=False)
        return self._complete(report)

    def _excitation_spec(self, amplitude: float, bits: int) -> ExcitationSpec:
        return ExcitationSpec(kind="prbs", amplitude=amplitude, prbs_bits=bits, prbs_divider=1)

    def _capture(
        self,
        name: str,
        amplitude: float,
        bits: int,
        periods: int,
        velocity_offset: float | None = None,
        injection: str = "velocity",
    ) -> Capture:
        """Run at least `periods` + 1 PRBS periods at the velocity command and capture the stream
        (at the session's velocity offset unless `velocity_offset` is given). A capture that lost too
        many samples is measured again with the same settings (``procedure.MEASUREMENT_RETRIES``)."""
        o = self.options
        tries = 1 + MEASUREMENT_RETRIES
        for attempt in range(1, tries + 1):
            capture = self._capture_once(amplitude, bits, periods, velocity_offset, injection)
            if not lost_too_much(capture, o.max_lost_share):
                self.state.captures[name] = capture
                return capture
            share = f"{100 * capture.lost / capture.expected:.1f} %"
            if attempt < tries:
                self.state.messages.append(
                    f"measurement {name} lost {capture.lost} of {capture.expected} samples ({share}); "
                    f"measuring again (try {attempt + 1} of {tries})"
                )
        raise TuningError(
            f"lost samples: {capture.lost} of {capture.expected} ({share}, more than "
            f"{100 * o.max_lost_share:.0f} %) in measurement {name} after {tries} tries"
        )

    def _capture_once(
        self, amplitude: float, bits: int, periods: int, velocity_offset: float | None, injection: str
    ) -> Capture:
        """One excitation and its stream capture."""
        c = self.client
        offset = self._offset if velocity_offset is None else velocity_offset
        spec = self._excitation_spec(amplitude, bits)
        n = (1 << bits) - 1
        self._claim_travel(offset, (periods + 1) * n)
        c.set_many(
            {
                "excitation.kind": "prbs",
                "excitation.injection": injection,
                "excitation.prbs_bits": bits,
                "excitation.prbs_divider": 1,
                "excitation.amplitude": amplitude,
                "excitation.velocity_offset": offset,
                "excitation.max_duration_s": (periods + 3) * n * TS_V + 5.0,
            }
        )
        if c.get("excitation.amplitude") != amplitude:
            raise TuningError(f"the drive holds a different excitation amplitude than written ({amplitude})")
        self.capture.start()
        c.configure_stream(True)
        stream_start = c.stream_start_tick()
        self.capture.anchor(stream_start)
        start_tick = c.start_excitation()
        end_tick = start_tick + (periods + 1) * n
        done = self.capture.wait_for_tick(end_tick, STREAM_STALL_S)
        running = c.excitation_running()
        reason = c.excitation_end_reason() if not running else "none"
        c.stop_excitation()
        c.configure_stream(False)
        frames = self.capture.stop()
        status = c.status()
        if status.state in ("fault", "fault_reaction"):
            raise TuningError(f"the drive faulted during the measurement: {', '.join(status.faults)}")
        if not done:
            raise TuningError(f"timeout: the stream stopped for {STREAM_STALL_S:g} s before tick {end_tick}")
        if reason != "none":
            raise _ExcitationEnded(reason)
        if self.capture.foreign:
            self.state.messages.append(
                f"frames left out on the stream id 0x{self.capture.cob_id:03X}: {self.capture.foreign} "
                "(they did not continue the tick counter: another sender)"
            )
        self._check_log()
        capture = capture_from_frames(frames, stream_start, start_tick, spec)
        self._drive_ticks_used += end_tick - stream_start
        return capture

    def _measure_open_loop(self, kp: float, motor):
        """Auto-range the amplitude from small upward, find the regime (unless the velocity offset is
        given), then the final measurement (in motion when the response depends on the regime)."""
        c, o = self.client, self.options
        v_limit = float(c.get("limits.velocity"))
        i_limit = float(c.get("limits.current"))
        # With a periodic excitation the encoder's quantisation error is periodic too, so the coherence
        # cannot see it: the amplitude also has to reach a floor of many velocity quanta.
        quantum = 2 * math.pi / motor.encoder_counts / TS_V
        floor = quantise_amplitude(MIN_AMPLITUDE_QUANTA * quantum)
        amplitude = quantise_amplitude(max(0.5, START_AMPLITUDE_QUANTA * quantum))
        bits = o.prbs_bits
        ranging_bits = max(8, bits - RANGING_BITS_LESS)
        standstill: list[tuple[float, LoopMeasurement]] = []  # the short measurements at standstill
        for trial in range(8):
            self.progress("measure", trial / 10)
            try:
                capture = self._capture("ranging", amplitude, ranging_bits, periods=2)
            except _ExcitationEnded as ended:
                amplitude = quantise_amplitude(amplitude / 2)
                self.state.messages.append(
                    f"excitation ended ({ended.reason}); amplitude lowered to {amplitude}"
                )
                break
            measurement = estimate(capture)
            if not self._offset:
                standstill.append((amplitude, measurement))
            band = (measurement.freq_hz >= 10) & (measurement.freq_hz <= 1000)
            coherence = float(np.median(measurement.coherence[band]))
            current_peak = kp * float(np.max(np.abs(capture.e)))  # P only, no filters: i_cmd = Kp e
            velocity_peak = float(np.max(np.abs(capture.v - self._offset)))
            self.state.messages.append(
                f"ranging: amplitude {amplitude:g} rad/s, median coherence {coherence:.3f}, "
                f"current peak {current_peak:.2f} A, velocity peak {velocity_peak:.1f} rad/s"
            )
            good = coherence >= RANGING_COHERENCE and amplitude >= floor
            grow = 4.0 if coherence >= RANGING_COHERENCE else 2.0
            headroom = min(
                o.current_share * i_limit / max(current_peak, 1e-9),
                0.5 * v_limit / max(velocity_peak + abs(self._offset), 1e-9),
            )
            if good or headroom < 1.25:
                break
            amplitude = quantise_amplitude(amplitude * min(grow, headroom / 1.2))
        amplitude = self._find_regime(standstill, amplitude, ranging_bits, quantum, bits, v_limit)
        nonlinear = self.state.regime_check is not None and bool(self.state.regime_check.get("depends"))
        needed, why = ranging_resolution(estimate(self.state.captures["ranging"]), kp, motor, bits, nonlinear)
        if needed > bits:
            # the same measuring time: fewer periods of the longer PRBS
            self._periods = max(2, math.ceil(o.periods / 2 ** (needed - bits)))
            self.state.messages.append(
                f"resolution: {why}: measuring with {needed}-bit PRBS "
                f"({1 / (TS_V * ((1 << needed) - 1)):.2f} Hz bins), {self._periods} periods"
            )
            bits = needed
        self.progress("measure", 0.8)
        capture = self._capture("open_loop", amplitude, bits, periods=self._periods)
        if self._offset:
            self.state.velocity_min = velocity_sign_kept(capture, self._offset)
            if self.state.velocity_min <= 0 and o.velocity_offset is None:
                # friction changed sign during the measurement: once more at twice the offset
                self.state.messages.append(
                    f"at {self._offset:g} rad/s the velocity fell to {self.state.velocity_min:.1f} rad/s "
                    "(friction changed sign): measuring again at twice the offset"
                )
                self._set_offset(2 * self._offset, amplitude, bits, v_limit, ranging_bits=None)
                capture = self._capture("open_loop", amplitude, bits, periods=self._periods)
                self.state.velocity_min = velocity_sign_kept(capture, self._offset)
                if self.state.velocity_min <= 0:
                    raise TuningError(
                        f"in motion at {self._offset:g} rad/s the velocity still fell to "
                        f"{self.state.velocity_min:.1f} rad/s: friction changes sign while measuring; "
                        "give a larger --velocity-offset"
                    )
        measurement = estimate(capture)
        self.progress("measure", 1.0)
        return measurement, amplitude, bits

    def _find_regime(
        self,
        standstill: list[tuple[float, LoopMeasurement]],
        amplitude: float,
        ranging_bits: int,
        quantum: float,
        bits: int,
        v_limit: float,
    ) -> float:
        """Compare two standstill measurements at different amplitudes (the ranging's last two, or one
        more short one at half the amplitude); where the response depends on the amplitude, measure
        from here on in motion at a velocity offset of the excitation's amplitude, at the amplitude
        where the loop in motion is linear (``_linear_amplitude``). A given velocity offset is used as
        it is (the comparison is reported if the ranging holds one). Returns the amplitude to measure
        the open loop at."""
        o = self.options
        pair = regime_pair(standstill)
        if pair is None and o.velocity_offset is None and standstill:
            half = quantise_amplitude(amplitude / 2)
            try:
                capture = self._capture("regime_check", half, ranging_bits, periods=2)
            except _ExcitationEnded as ended:
                self.state.messages.append(f"regime check: the excitation ended ({ended.reason})")
            else:
                standstill.append((half, estimate(capture)))
                pair = regime_pair(standstill)
        if pair is None:
            return amplitude
        (a1, m1), (a2, m2) = standstill[pair[0]], standstill[pair[1]]
        check = self.state.regime_check = regime_check(m1, a1, m2, a2, quantum)
        self.state.messages.append(check["text"])
        if o.velocity_offset is None and check["depends"]:
            self._set_offset(amplitude, amplitude, bits, v_limit, ranging_bits)
            return self._linear_amplitude(amplitude, ranging_bits)
        return amplitude

    def _linear_amplitude(self, amplitude: float, ranging_bits: int) -> float:
        """In motion, a short P-only measurement at `amplitude` (settled first) and the amplitude at
        which the coupling stays preloaded (``procedure.linear_amplitude``)."""
        n = (1 << ranging_bits) - 1
        settle = settle_periods(n)
        try:
            capture = self._capture("motion_check", amplitude, ranging_bits, periods=settle)
        except _ExcitationEnded as ended:
            self.state.messages.append(f"in motion: the excitation ended ({ended.reason})")
            return amplitude
        motion = self.state.motion = linear_amplitude(capture, self._kp_measure)
        self.state.messages.append(motion["text"])
        return quantise_amplitude(motion["chosen_amplitude"])

    def _set_offset(
        self, offset: float, amplitude: float, bits: int, v_limit: float, ranging_bits: int | None
    ) -> None:
        """Measure, design and verify at `offset` rad/s from here on: refused beyond the velocity limit,
        or when the amplitude search at it (with `ranging_bits`; None: none), the open-loop measurement,
        a verification and the step need more travel than ``travel_limit_rad`` allows."""
        o = self.options
        offset = float(np.float32(offset))
        if abs(offset) + amplitude > v_limit:
            raise TuningError(
                f"measuring in motion needs {abs(offset) + amplitude:g} rad/s (offset {offset:g} and "
                f"excitation {amplitude:g} rad/s), above limits.velocity {v_limit:g} rad/s"
            )
        ticks = 2 * (o.periods + 1) * ((1 << bits) - 1) + 2 * round(STEP_SETTLE_S / TS_V)
        if ranging_bits is not None:
            n = (1 << ranging_bits) - 1
            ticks += (settle_periods(n) + 1) * n
        needed = self._travel_rad + abs(offset) * ticks * TS_V
        if needed > o.travel_limit_rad:
            raise TuningError(
                f"friction or backlash changes the response, and measuring in motion at {offset:g} rad/s "
                f"needs {needed:.0f} rad of motor travel (measurement, verification and step); "
                f"the travel limit is {o.travel_limit_rad:g} rad: raise --travel-limit, or give "
                "--velocity-offset 0 to tune at standstill"
            )
        self._offset = offset

    def _claim_travel(self, offset: float, ticks: int) -> None:
        """Count a measurement's travel at `offset` over `ticks` (before it runs; beyond the travel
        limit it does not run)."""
        travel = abs(offset) * ticks * TS_V
        if self._travel_rad + travel > self.options.travel_limit_rad:
            raise TuningError(
                f"the next measurement at {offset:g} rad/s would take the motor travel to "
                f"{self._travel_rad + travel:.0f} rad, beyond the travel limit of "
                f"{self.options.travel_limit_rad:g} rad"
            )
        self._travel_rad += travel

    # ------------------------------------------------------------------ writing and verification
    def _write_result(self, plan: TuningPlan, result: PIDesign) -> None:
        """Filters first (at the small measuring Kp, integral off), then Kp, then Tn; each intermediate
        state is predicted on the measured G and must be stable, else the write is refused. A design
        written over an earlier one (a back-off) first takes the gain down to the measuring Kp and the
        integral off, as the open loop was measured."""
        before = self._written
        steps: list[tuple[str, dict, float, float, tuple]] = []
        old_slots = _slots(() if before is None else before.filters)
        if before is not None:
            # the integral off first: a lower gain under the same integral can lose its phase margin
            steps.append(("Tn", {"velocity_loop.Tn": 0.0}, before.Kp, 0.0, before.filters))
            steps.append(
                ("Kp", {"velocity_loop.Kp": self._kp_measure}, self._kp_measure, 0.0, before.filters)
            )
        new_slots = _slots(result.filters)
        for slot in range(1, N_FILTER_SLOTS + 1):
            state = tuple(f for f in (*new_slots[:slot], *old_slots[slot:]) if f.type != "off")
            steps.append(
                (f"filter{slot}", _filter_params(slot, new_slots[slot - 1]), self._kp_measure, 0.0, state)
            )
        steps.append(("Kp", {"velocity_loop.Kp": result.Kp}, result.Kp, 0.0, result.filters))
        steps.append(("Tn", {"velocity_loop.Tn": result.Tn}, result.Kp, result.Tn, result.filters))
        for name, _, kp, tn, filters in steps:
            L, metrics = predict(plan.freq_hz, plan.G, kp, tn, filters)
            if not looks_stable(plan.freq_hz, L, metrics, integrators(tn)):
                raise TuningError(f"writing {name} would pass through a loop predicted unstable: {metrics}")
        for i, (_, values, *_) in enumerate(steps):
            self.progress("write", i / len(steps))
            self.client.set_many(values)
        self._written = result
        self.progress("write", 1.0)

    def _verify(self, design: PIDesign, amplitude: float, bits: int) -> tuple[LoopMeasurement, dict]:
        """Measure the loop of the written `design` (at ``verification_amplitude`` from the open-loop
        measurement's `amplitude`) and a small velocity step."""
        self.progress("verify", 0.0)
        i_limit = float(self.client.get("limits.current"))
        motion = self.state.motion
        # where the open loop needed a smaller amplitude to keep the coupling preloaded, so does this
        preload = (
            motion["friction_current"]
            if motion is not None and motion["chosen_amplitude"] < motion["amplitude"]
            else None
        )
        amplitude_v = verification_amplitude(
            design, amplitude, self.options.current_share, i_limit, self._motor, preload
        )
        self._verify_amplitude = amplitude_v
        capture = self._capture("verify", amplitude_v, bits, periods=self._periods)
        measurement = estimate(capture)
        self.progress("verify", 0.7)
        step = self._step()
        self.progress("verify", 1.0)
        return measurement, step

    def _step(self) -> dict:
        """A velocity step of ``step_size_rad_s``, from the session's velocity offset (reached and
        settled first, in the stream's window) to the offset plus the step."""
        c, o = self.client, self.options
        settle_ticks = round(STEP_SETTLE_S / TS_V)
        c.set("excitation.kind", "off")
        bus_offset = velocity_from_bus(velocity_to_bus(self._offset))  # what the drive will be told
        self._claim_travel(bus_offset, 2 * settle_ticks)  # before anything moves
        base = c.set_velocity(self._offset) if self._offset else 0.0  # the bus's velocity, as replayed
        self.capture.start()
        c.configure_stream(True)
        stream_start = c.stream_start_tick()
        self.capture.anchor(stream_start)
        if base:
            self.capture.wait_for_tick(stream_start + settle_ticks, STREAM_STALL_S)
        stepped = self.capture.latest_tick if base else stream_start
        target = c.set_velocity(base + math.copysign(o.step_size_rad_s, base or 1.0))  # away from 0
        self.capture.wait_for_tick(stepped + settle_ticks, STREAM_STALL_S)
        c.set_velocity(0.0)
        c.configure_stream(False)
        step = step_from_frames(self.capture.stop(), stream_start, target, settle_ticks, base)
        self._drive_ticks_used += step["ticks"]
        wait_until(lambda: abs(c.velocity_actual()) < STANDSTILL_RAD_S, 2.0)
        return step

    # ------------------------------------------------------------------ the position stage
    def _position_stage(self, plan: TuningPlan, verified: LoopMeasurement, bits: int, report: Report) -> None:
        """Kv from the verified velocity closed loop (``position_measure.PositionLoop``), the feedforward
        from the identified total inertia, the position loop measured (PRBS at the position demand) until its
        peaking keeps the target, then a position step and a jerk-limited move there and back, all in
        the commissioning session (a failure rolls Kv and the feedforward back with the rest)."""
        c, o, motor = self.client, self.options, self._motor
        self.progress("position", 0.0)
        J_total, source = identified_inertia(
            plan.mechanics,
            lambda: estimate_inertia(plan.freq_hz, plan.G, plan.coherence, motor).J_total,
        )
        ff = feedforward(float(np.float32(J_total)))
        loop = PositionLoop(verified.freq_hz, verified.T, verified.coherence, o.peaking_db)
        self.state.messages.append(
            f"position loop: Kv {loop.Kv:.4g} 1/s from the verified velocity loop (predicted peaking "
            f"{loop.design.peaking_db:.2f} dB, bandwidth {loop.design.bandwidth_hz:.1f} Hz); feedforward "
            f"kff_v 1, kff_a 1, J_ff {ff.J_ff:.4g} kg m^2 ({source})"
        )
        c.set_velocity(0.0)
        # at rest before the position loop holds the motor: a demand taken while it still rolls (after the
        # velocity step) would be pulled back hard under the new Kv, into the current clamp
        self._wait_standstill()
        c.set_many({"position_loop.Kv": loop.Kv, **ff.params()})
        c.set_mode(bus.MODE_PROFILE_POSITION)  # holds the present position (bumpless)
        self._position_mode = True
        self._wait_standstill()
        attempts: list[dict] = []
        measured = None
        while not loop.done:
            c.set("position_loop.Kv", loop.Kv)
            kv = float(c.get("position_loop.Kv"))
            amplitude = quantise_position_amplitude(self._verify_amplitude / kv)
            if self._offset:  # friction or backlash: in motion, as the velocity loop was measured
                direction = 1.0 if len(attempts) % 2 == 0 else -1.0
                capture = self._position_capture_in_motion(amplitude, bits, J_total, direction)
            else:
                capture = self._capture(
                    "position_loop",
                    amplitude,
                    bits,
                    periods=self._periods,
                    velocity_offset=0.0,
                    injection="position",
                )
            measured = estimate_position(capture, kv)
            attempt = loop.record(measured, kv)
            attempts.append(attempt.as_dict())
            self.progress("position", 0.3 * len(attempts) / POSITION_ATTEMPTS)
            if not attempt.accepted:
                self.state.messages.append(loop.message(attempt))
        if not loop.accepted:
            raise TuningError(loop.failure())
        accepted = loop.attempts[-1]
        self.state.messages.append(
            f"position loop verified: Kv {accepted.Kv:.4g} 1/s, measured peaking "
            f"{accepted.certain_peaking_db:.2f} dB"
        )
        if self._position_displacement:  # back where the stage started
            self._claim_distance(abs(self._position_displacement))
            c.move_relative(-self._position_displacement)
            if not wait_until(
                c.target_reached, STREAM_STALL_S + abs(self._position_displacement) / abs(self._offset)
            ):
                raise TuningError(
                    "the move back after the position measurement in motion did not reach its target"
                )
            self._position_displacement = 0.0
        step = self._position_step(accepted.Kv)
        self.progress("position", 0.6)
        move = self._position_move(accepted.Kv, J_total, motor)
        self.progress("position", 0.95)
        c.set("excitation.injection", "velocity")
        c.set_mode(bus.MODE_PROFILE_VELOCITY)
        self._position_mode = False
        report["position"] = position_section(
            loop, measured, ff, source, step, move, self._position_settings()
        )
        self.state.messages.append(report["position"]["text"])
        self.progress("position", 1.0)

    def _position_capture_in_motion(
        self, amplitude: float, bits: int, J_total: float, direction: float
    ) -> Capture:
        """The position-loop measurement while the demand cruises at the session's velocity offset (in
        `direction`, +-1: successive measurements alternate, so the travel does not pile up): a profile
        move long enough for the whole measurement at its cruise, the PRBS started at once (its first
        period, dropped as transient, covers the ramp), the cruise checked in the capture. Returns the
        capture; the move ends on its own."""
        c, motor = self.client, self._motor
        n = (1 << bits) - 1
        cruise = abs(self._offset)
        settings = move_settings(
            J_total, motor.kt, float(c.get("limits.current")), float(c.get("limits.velocity")), math.inf
        )
        ramp_s = cruise / settings.acceleration_rad_s2 + settings.acceleration_rad_s2 / settings.jerk_rad_s3
        measure_s = (IN_MOTION_PERIODS + 1) * n * TS_V
        distance = direction * math.copysign(
            cruise * (measure_s + 2 * ramp_s + IN_MOTION_MARGIN_S), self._offset
        )
        self._claim_distance(abs(distance))
        c.set_many({**settings.params(), "profile.velocity": cruise})
        c.set_jerk_limited(True)
        moved = c.move_relative(distance)
        capture = self._capture(
            "position_loop",
            amplitude,
            bits,
            periods=IN_MOTION_PERIODS,
            velocity_offset=0.0,
            injection="position",
        )
        if not wait_until(c.target_reached, STREAM_STALL_S + abs(distance) / cruise):
            raise TuningError("the move of the position measurement in motion did not reach its target")
        slowest = float(np.min(np.abs(capture.v[capture.period_ticks :])))
        if slowest < 0.5 * cruise:
            raise TuningError(
                f"the position measurement in motion left its cruise at {cruise:g} rad/s (the velocity "
                f"fell to {slowest:.1f} rad/s): the drive's set-point came too late for the move"
            )
        self._position_displacement += moved
        return capture

    def _position_settings(self) -> dict:
        c = self.client
        return {name: float(c.get(name)) for name in POSITION_SETTINGS}

    def _position_step(self, kv: float) -> dict:
        """A step of the position demand (``excitation.kind = step`` at the position injection: no
        profile, no feedforward) of ``step_size_rad_s / Kv``, read from the stream."""
        c, o = self.client, self.options
        step_rad = quantise_position_amplitude(o.step_size_rad_s / kv)
        settle_ticks = round(POSITION_STEP_SETTLE_S / TS_V)
        delay_ticks = 200
        c.set_many(
            {
                "excitation.kind": "step",
                "excitation.injection": "position",
                "excitation.amplitude": step_rad,
                "excitation.velocity_offset": 0.0,
                "excitation.step_delay_s": delay_ticks * TS_V,
                "excitation.max_duration_s": 5.0 + 2 * POSITION_STEP_SETTLE_S,
            }
        )
        self.capture.start()
        c.configure_stream(True)
        stream_start = c.stream_start_tick()
        self.capture.anchor(stream_start)
        start_tick = c.start_excitation()
        done = self.capture.wait_for_tick(start_tick + delay_ticks + settle_ticks, STREAM_STALL_S)
        c.stop_excitation()  # the demand steps back
        c.configure_stream(False)
        frames = self.capture.stop()
        if not done:
            raise TuningError(
                f"timeout: the stream stopped for {STREAM_STALL_S:g} s during the position step"
            )
        decoded = decode_capture(frames, stream_start)
        step = position_step(
            decoded.tick, decoded.a, decoded.b, kv, step_rad, start_tick + delay_ticks, settle_ticks
        )
        self._drive_ticks_used += int(decoded.tick[-1] - decoded.tick[0]) + 1
        self._wait_standstill()
        return step

    def _position_move(self, kv: float, J_total: float, motor) -> dict:
        """A jerk-limited move (profile position, 0x607A with the set-point handshake) there and back,
        inside the travel limit; the way there is read from the stream
        (``position_move.analyse_streamed_move``)."""
        c, o = self.client, self.options
        remaining = o.travel_limit_rad - self._travel_rad
        window = float(c.get("limits.travel_window"))
        direction = 1.0
        room = remaining / 2
        if window > 0:  # towards the travel window's centre (where the session opened), inside it
            away = c.position_actual() - self._open_position
            direction = -1.0 if away > 0 else 1.0
            room = min(room, 0.8 * (window - abs(away)) + abs(away))
        settings = move_settings(
            J_total, motor.kt, float(c.get("limits.current")), float(c.get("limits.velocity")), room
        )
        settings = dataclasses.replace(settings, distance_rad=direction * settings.distance_rad)
        c.set_many(settings.params())
        c.set_jerk_limited(True)
        held = self._position_settings()
        sampler, duration = planned_move(
            bus.position_from_bus(bus.position_to_bus(settings.distance_rad)),
            held["profile.velocity"],
            held["profile.acceleration"],
            held["profile.deceleration"],
            held["profile.jerk"],
        )
        self._claim_distance(2 * abs(settings.distance_rad))
        lead_ticks = 200
        record_ticks = round((duration + MOVE_SETTLE_S) / TS_V)
        self.capture.start()
        c.configure_stream(True)
        stream_start = c.stream_start_tick()
        self.capture.anchor(stream_start)
        self.capture.wait_for_tick(stream_start + lead_ticks, STREAM_STALL_S)
        distance = c.move_relative(settings.distance_rad)
        commanded = c.status(with_text=False).tick  # the profile started at or before this tick
        done = self.capture.wait_for_tick(commanded + record_ticks, STREAM_STALL_S)
        c.configure_stream(False)
        frames = self.capture.stop()
        if not done:
            raise TuningError(f"timeout: the stream stopped for {STREAM_STALL_S:g} s during the move")
        self._drive_ticks_used += int(frames.shape[0])
        if not wait_until(c.target_reached, 5.0):
            raise TuningError("the move did not reach its target (statusword bit 10) within 5 s")
        c.move_relative(-distance)  # back where the stage started
        if not wait_until(c.target_reached, 5.0 + duration):
            raise TuningError("the move back did not reach its target (statusword bit 10)")
        try:
            analysis = analyse_streamed_move(frames, stream_start, kv, sampler, duration, distance, held)
        except ValueError as error:
            raise TuningError(f"the move's stream cannot be read: {error}") from None
        return move_record(analysis, held)

    def _claim_distance(self, distance_rad: float) -> None:
        """Count a move's travel (before it runs; beyond the travel limit it does not run)."""
        if self._travel_rad + distance_rad > self.options.travel_limit_rad:
            raise TuningError(
                "the position moves would take the motor travel to "
                f"{self._travel_rad + distance_rad:.0f} rad, "
                f"beyond the travel limit of {self.options.travel_limit_rad:g} rad"
            )
        self._travel_rad += distance_rad

    def _wait_standstill(self) -> None:
        wait_until(lambda: abs(self.client.velocity_actual()) < STANDSTILL_RAD_S, 2.0)

    # ------------------------------------------------------------------ ending
    def _finish(self, commit: bool) -> None:
        c = self.client
        c.stop_excitation()
        c.configure_stream(False)
        c.set_velocity(0.0)
        if self._position_mode:
            c.set_mode(bus.MODE_PROFILE_VELOCITY)
            self._position_mode = False
        c.disable()
        if commit:
            if self._travel_window_before is not None:
                c.set("limits.travel_window", self._travel_window_before)
            c.commit_session()
            self._committed = True
        else:
            c.abort_session()
        self._session_open = False
        c.disarm_watchdog()
        self._watchdog_armed = False
        c.stop_heartbeat()

    def _rollback(self) -> str:
        """Restore the backup, leave the drive disabled and not exciting; say what was done.

        Only a tuner that holds the session acts on the drive (one refused, or whose open failed,
        leaves it to the session's owner). After the commit the verified result stands: a failure
        while writing the report only stops."""
        c = self.client
        done = []
        if self._committed:
            if not self._another_session_open():  # a drive another host has opened since is not ours
                with contextlib.suppress(Exception):
                    c.disable()
            c.stop_heartbeat()
            stored = " and stored (0x1010)" if self._saved else " (not stored: it is lost at power-off)"
            return f"the new tuning IS in the drive: committed{stored}; {self._confirm_disabled(False)}"
        if not self._session_open:
            if self._watchdog_armed:
                with contextlib.suppress(Exception):  # refused while another host's session is open
                    c.disarm_watchdog()
            c.stop_heartbeat()
            return "nothing was changed"
        # the target velocity back to 0 too: the drive keeps 0x60FF, and the next enable would run at it
        stop_moving = (c.stop_excitation, lambda: c.configure_stream(False), lambda: c.set_velocity(0.0))
        if self._position_mode:  # out of profile position first: the velocity command 0 brakes a move
            stop_moving = (*stop_moving, lambda: c.set_mode(bus.MODE_PROFILE_VELOCITY))
        for action in (*stop_moving, c.disable):
            with contextlib.suppress(Exception):  # keep going: the next steps matter more
                action()
        if self._session_open:
            with contextlib.suppress(Exception):
                c.abort_session()
                done.append("the drive restored its session snapshot")
                self._session_open = False
        if self.state.backup and not self._session_open and self._another_session_open():
            done.append("another host opened a session since the abort: its parameters are left alone")
        elif self.state.backup:
            try:
                now = c.read_all()
                differing = {
                    name: value
                    for name, value in self.state.backup.items()
                    if not _same_value(now.get(name), value)
                }
                if differing:
                    c.set_many(differing)
                    done.append(f"{len(differing)} parameters written back")
                done.append("the original parameters are in place")
            except Exception as error:  # noqa: BLE001
                watchdog = "; the drive's watchdog restores them" if self._session_open else ""
                done.append(f"could not confirm the original parameters ({error}){watchdog}")
        done.append(self._confirm_disabled(self._session_open))
        with contextlib.suppress(Exception):
            c.disarm_watchdog()
        c.stop_heartbeat()
        return "; ".join(done)

    def _another_session_open(self) -> bool:
        """After this tuner closed its session: has another host opened one (the drive is then theirs)?"""
        try:
            return self.client.session_open()
        except (canopen.SdoCommunicationError, canopen.SdoAbortedError, can.CanError):
            return False

    def _confirm_disabled(self, in_session: bool) -> str:
        """What the drive says of its state, read back (not assumed); `in_session`: the session could not
        be closed, so the drive's watchdog restores its snapshot once the heartbeat stops."""
        c = self.client
        try:
            status = c.wait_fault_reaction_end()  # "disabled" only once a fault's braking has ended
            exciting = c.excitation_running()
        except (canopen.SdoCommunicationError, canopen.SdoAbortedError, can.CanError):
            if not in_session:
                return "the drive did not answer: its state is not confirmed"
            return (
                "the drive did not answer: its state is not confirmed; its watchdog restores the parameters "
                f"and disables it within {self.options.watchdog_ms / 1000:g} s"
            )
        if status.state in ("disabled", "fault") and not exciting:
            return "drive disabled, excitation off (read back)"
        return f"the drive reports state {status.state}" + (", excitation running" if exciting else "")

    # ------------------------------------------------------------------ report
    def _report_skeleton(self, identity, motor, measurement, kp, amplitude, bits, plan: TuningPlan) -> Report:
        captured = self.state.captures["open_loop"]
        return build_report_skeleton(
            node_id=self.client.node_id,
            plant=self.options.plant_name,
            identity=identity,
            peaking_db=self.options.peaking_db,
            motor=motor,
            backup=self.state.backup,
            measurement=measurement,
            capture=captured,
            kp=kp,
            velocity_offset=self._offset,
            plan=plan,
            coherence=coherence_summary(measurement, self._offset),
        )

    def _set_result(
        self, report: Report, result: PIDesign, verdict=None, measurement=None, step=None
    ) -> None:
        set_report_result(report, result, verdict, measurement, step)

    def _complete(self, report: Report) -> Report:
        report.setdefault("after_params", self.state.backup if report.get("outcome") == "dry_run" else None)
        report["messages"] = self.state.messages
        report["host_node_id"] = self.client.host_node_id
        # drive_time_s: the drive time the measurements took (excited and streamed), what the session
        # costs on a machine in real time; a free-running emulator also runs between them
        report["timing"] = {
            "wall_s": time.monotonic() - self._wall_start,
            "drive_time_s": self._drive_ticks_used * TS_V,
            "drive_time_elapsed_s": (self.client.status().tick - self._tick_start) * TS_V,
            "travel_rad": self._travel_rad,  # the motor travel of the measurements in motion
        }
        if self.report_dir is not None:
            from .report import write_report

            self.report_dir.mkdir(parents=True, exist_ok=True)
            np.savez_compressed(
                self.report_dir / "samples.npz",
                **{
                    f"{name}_{key}": getattr(cap, key)
                    for name, cap in self.state.captures.items()
                    for key in ("tick", "e", "v", "excitation")
                },
            )
            write_report(report, self.report_dir)
        return report

    def _write_json(self, name: str, content: dict) -> None:
        if self.report_dir is not None:
            self.report_dir.mkdir(parents=True, exist_ok=True)
            write_text_atomic(self.report_dir / name, json.dumps(content, indent=2) + "\n")


class _ExcitationEnded(RuntimeError):
    def __init__(self, reason: str) -> None:
        super().__init__(f"the excitation ended early ({reason})")
        self.reason = reason


def fault_text(status: DriveState, error_code: int) -> str:
    """The faults as a tuner shows them: names (0x2130 sub 2), CiA 402 error code (0x603F), last error."""
    names = ", ".join(status.faults) or "none latched"
    return f"{names}; error code 0x{error_code:04X}; last error: {status.last_error}"


def _same_value(a: object, b: object) -> bool:
    if isinstance(a, float) or isinstance(b, float):
        try:
            return math.isclose(float(a), float(b), rel_tol=1e-6, abs_tol=1e-12)
        except (TypeError, ValueError):
            return False
    return a == b
