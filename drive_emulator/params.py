"""The drive's parameter table: every setting with its unit, type, range, default and access.

The table is data (``ParameterSpec`` rows); ``ParameterStore`` holds one drive's values and is the only
way to change them. A write is validated completely before anything changes: a refused write leaves
every value as it was, and a multi-field write (e.g. one filter slot) is applied whole or not at all.
The CAN object dictionary is generated from this table.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass

from .contract.bus import FAULT_REACTION_CHOICES, N_FILTER_SLOTS
from .contract.current_loop import design_current_loop
from .contract.excitation import EXCITATION_KINDS
from .contract.excitation import FIELD_RANGES as EXCITATION_RANGES
from .contract.filters import FIELD_RANGES as FILTER_RANGES
from .contract.filters import FILTER_FIELDS, FILTER_TYPES, FilterError, FilterSpec
from .contract.plant import Plant
from .contract.timing import CURRENT_LOOP_HZ, VELOCITY_LOOP_HZ

N_MULTISINE_LIST = 8
POSITION_RANGE_RAD = 12867.0
"""Bound of the position rows, rad: about 2048 revolutions, within INTEGER32 bus increments of 2^20/rev."""
DEFAULT_KV = 2.0
"""Default position gain, 1/s: the position loop peaks < 1 dB on every packaged plant with the default
velocity-loop gains (the softest, two-mass-1to48, has a 3 Hz velocity loop that peaks 7 dB)."""
INJECTION_POINTS = ("velocity", "current", "position")
CHIRP_MODES = ("linear", "log")

Value = float | int | str


class ParameterError(ValueError):
    """A parameter write or read that the drive refuses. ``name`` is the parameter concerned."""

    def __init__(self, name: str, message: str) -> None:
        super().__init__(message)
        self.name = name


class UnknownParameterError(ParameterError, KeyError):
    """No parameter of that name."""

    def __str__(self) -> str:  # KeyError would quote the message
        return self.args[0]


class ReadOnlyParameterError(ParameterError):
    """The parameter cannot be written."""


class ParameterTypeError(ParameterError):
    """The value has the wrong type for the parameter."""


class ParameterRangeError(ParameterError):
    """The value lies outside the parameter's range. ``too_high`` tells which side, None for a choice."""

    def __init__(self, name: str, message: str, too_high: bool | None) -> None:
        super().__init__(name, message)
        self.too_high = too_high


class DeviceStateError(ParameterError):
    """The write is not allowed in the drive's present state (e.g. excitation settings while exciting)."""


@dataclass(frozen=True)
class ParameterSpec:
    """One row of the parameter table.

    Attributes
    ----------
    name : str
        Dotted name, group first (``velocity_loop.Kp``, ``filter2.fZ``).
    unit : str
        SI unit, ``"1"`` for dimensionless, ``""`` for a choice.
    kind : type
        ``float``, ``int`` or ``str`` (a choice among ``choices``).
    default : float | int | str
    minimum, maximum : float | None
        Inclusive range of numeric parameters.
    access : str
        ``"rw"`` or ``"ro"``.
    description : str
    choices : tuple of str
        Allowed values of a ``str`` parameter; their position is the integer code on the bus.
    off_value : float | None
        A value allowed outside the range that switches the function off (``velocity_loop.Tn = 0``).
    """

    name: str
    unit: str
    kind: type
    default: Value
    minimum: float | None = None
    maximum: float | None = None
    access: str = "rw"
    description: str = ""
    choices: tuple[str, ...] = ()
    off_value: float | None = None

    @property
    def group(self) -> str:
        return self.name.split(".", 1)[0]

    @property
    def writable(self) -> bool:
        return self.access == "rw"

    def range_text(self) -> str:
        """The allowed values in words, as used in error messages."""
        if self.kind is str:
            return "one of " + ", ".join(self.choices)
        text = f"[{self.minimum:g}, {self.maximum:g}] {self.unit}".rstrip()
        if self.off_value is not None:
            text = f"{self.off_value:g} (off) or {text}"
        return text

    def coerce(self, value: object) -> Value:
        """Check `value`'s type and range; return it as the parameter's type or raise ParameterError."""
        if self.kind is str:
            if not isinstance(value, str):
                raise ParameterTypeError(self.name, f"parameter '{self.name}' must be {self.range_text()}")
            if value not in self.choices:
                raise ParameterRangeError(
                    self.name, f"parameter '{self.name}' = {value!r} is not {self.range_text()}", None
                )
            return value
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ParameterTypeError(
                self.name,
                f"parameter '{self.name}' must be a number in {self.range_text()} "
                f"(got {type(value).__name__})",
            )
        if self.kind is int and not float(value).is_integer():
            raise ParameterTypeError(self.name, f"parameter '{self.name}' must be an integer (got {value!r})")
        number = int(value) if self.kind is int else float(value)
        if not math.isfinite(number):
            raise ParameterRangeError(
                self.name, f"parameter '{self.name}' must be finite (got {value!r})", None
            )
        if self.off_value is not None and number == self.off_value:
            return number
        assert self.minimum is not None and self.maximum is not None
        if number < self.minimum or number > self.maximum:
            raise ParameterRangeError(
                self.name,
                f"parameter '{self.name}' = {number:g} is out of range {self.range_text()}",
                number > self.maximum,
            )
        return number

    def parse(self, text: str) -> Value:
        """Parse a command-line value (``--set NAME=VALUE``) and check it."""
        if self.kind is str:
            return self.coerce(text)
        try:
            number: float | int = int(text) if self.kind is int else float(text)
        except ValueError:
            raise ParameterTypeError(
                self.name, f"parameter '{self.name}' needs a number in {self.range_text()} (got {text!r})"
            ) from None
        return self.coerce(number)


def _filter_rows(slot: int) -> list[ParameterSpec]:
    prefix = f"filter{slot}"
    default = FilterSpec()
    rows = [
        ParameterSpec(
            f"{prefix}.type",
            "",
            str,
            default.type,
            choices=FILTER_TYPES,
            description=f"current setpoint filter slot {slot}: type",
        )
    ]
    for field in FILTER_FIELDS:
        low, high, unit = FILTER_RANGES[field]
        rows.append(
            ParameterSpec(
                f"{prefix}.{field}",
                unit,
                float,
                getattr(default, field),
                low,
                high,
                description=f"current setpoint filter slot {slot}: {field}",
            )
        )
    return rows


def _excitation_rows() -> list[ParameterSpec]:
    def ranged(field: str, kind: type, default: Value, description: str) -> ParameterSpec:
        low, high, unit = EXCITATION_RANGES[field]
        return ParameterSpec(f"excitation.{field}", unit, kind, default, low, high, description=description)

    rows = [
        ParameterSpec("excitation.kind", "", str, "off", choices=EXCITATION_KINDS, description="signal"),
        ParameterSpec(
            "excitation.injection",
            "",
            str,
            "velocity",
            choices=INJECTION_POINTS,
            description="added to the velocity command, to the current command or to the position demand "
            "(position mode only)",
        ),
        ParameterSpec(
            "excitation.amplitude",
            "rad/s, A or rad",
            float,
            0.0,
            0.0,
            EXCITATION_RANGES["amplitude"][1],
            description="peak value (rad/s at the velocity command, A at the current command, rad at the "
            "position demand)",
        ),
        ranged("prbs_bits", int, 10, "PRBS shift-register length"),
        ranged("prbs_divider", int, 1, "PRBS clock divider: velocity ticks per chip"),
        ranged("chirp_f0_hz", float, 10.0, "chirp start frequency"),
        ranged("chirp_f1_hz", float, 1000.0, "chirp end frequency"),
        ranged("chirp_duration_s", float, 2.0, "chirp sweep duration"),
        ParameterSpec(
            "excitation.chirp_mode", "", str, "linear", choices=CHIRP_MODES, description="sweep law"
        ),
        ranged("ms_f_lo_hz", float, 10.0, "multisine band, lowest frequency"),
        ranged("ms_f_hi_hz", float, 1000.0, "multisine band, highest frequency"),
        ranged("ms_period_s", float, 1.0, "multisine period (frequency resolution 1/period)"),
    ]
    low, high, _ = EXCITATION_RANGES["ms_f_lo_hz"]
    rows += [
        ParameterSpec(
            f"excitation.ms_f{i}_hz",
            "Hz",
            float,
            0.0,
            low,
            high,
            off_value=0.0,
            description=f"multisine list frequency {i} (0 = unused; any non-zero entry selects list mode)",
        )
        for i in range(1, N_MULTISINE_LIST + 1)
    ]
    rows += [
        ranged("step_delay_s", float, 0.0, "step: delay before the step"),
        ParameterSpec(
            "excitation.velocity_offset",
            "rad/s",
            float,
            0.0,
            -2000.0,
            2000.0,
            description="constant velocity added while exciting (friction plants away from standstill)",
        ),
        ParameterSpec(
            "excitation.max_duration_s",
            "s",
            float,
            60.0,
            0.01,
            3600.0,
            description="the excitation stops by itself after this time",
        ),
    ]
    return rows


def _position_loop_rows(plant: Plant) -> list[ParameterSpec]:
    motor = plant.motor
    return [
        ParameterSpec(
            "position_loop.Kv",
            "1/s",
            float,
            DEFAULT_KV,
            0.0,
            2000.0,
            description="position gain: velocity command per position error",
        ),
        ParameterSpec(
            "position_loop.kff_v",
            "1",
            float,
            1.0,
            0.0,
            1.0,
            description="velocity feedforward (1 = the demand velocity in full)",
        ),
        ParameterSpec(
            "position_loop.kff_a",
            "1",
            float,
            0.0,
            0.0,
            1.0,
            description="acceleration (current) feedforward kff_a J_ff / kt a_ref",
        ),
        ParameterSpec(
            "position_loop.J_ff",
            "kg m^2",
            float,
            motor.J,
            0.0,
            100.0,
            description="total inertia of the acceleration feedforward (default the motor's)",
        ),
        ParameterSpec(
            "position_loop.following_error_window",
            "rad",
            float,
            2.0 * math.pi,
            0.0,
            POSITION_RANGE_RAD,
            description="fault when |position demand - actual| exceeds this longer than the time (0 = off)",
        ),
        ParameterSpec(
            "position_loop.following_error_time_s",
            "s",
            float,
            0.1,
            0.0,
            65.535,
            description="following-error time-out",
        ),
        ParameterSpec(
            "position_loop.position_window",
            "rad",
            float,
            0.01,
            0.0,
            POSITION_RANGE_RAD,
            description="in position: |following error| at most this, after the profile ended",
        ),
        ParameterSpec(
            "position_loop.position_window_time_s",
            "s",
            float,
            0.01,
            0.0,
            65.535,
            description="for at least this time",
        ),
    ]


def _profile_rows() -> list[ParameterSpec]:
    def row(name: str, unit: str, default: float, low: float, high: float, text: str) -> ParameterSpec:
        return ParameterSpec(f"profile.{name}", unit, float, default, low, high, description=text)

    return [
        row("velocity", "rad/s", 20.0, 0.01, 2000.0, "profile velocity (at most limits.velocity is used)"),
        row("acceleration", "rad/s^2", 200.0, 0.1, 1.0e7, "profile acceleration"),
        row("deceleration", "rad/s^2", 200.0, 0.1, 1.0e7, "profile deceleration (also halt)"),
        ParameterSpec(
            "profile.jerk",
            "rad/s^3",
            float,
            0.0,
            1.0,
            1.0e8,
            off_value=0.0,
            description="jerk limit (0 = trapezoid: the acceleration jumps)",
        ),
        row("quick_stop_deceleration", "rad/s^2", 1000.0, 0.1, 1.0e7, "quick-stop deceleration"),
    ]


def parameter_table(plant: Plant) -> tuple[ParameterSpec, ...]:
    """The parameter table of a drive running `plant`'s motor.

    Read-only rows report what a commissioning tool may know of a drive (motor data sheet, timing,
    current-loop design); nothing of the load appears here.
    """
    motor = plant.motor
    current = design_current_loop(plant)

    def ro(name: str, unit: str, value: float, description: str, kind: type = float) -> ParameterSpec:
        return ParameterSpec(name, unit, kind, value, value, value, access="ro", description=description)

    rows = [
        ParameterSpec(
            "velocity_loop.Kp",
            "A/(rad/s)",
            float,
            0.05,
            0.0,
            100.0,
            description="velocity PI proportional gain",
        ),
        ParameterSpec(
            "velocity_loop.Tn",
            "s",
            float,
            0.04,
            1e-4,
            10.0,
            off_value=0.0,
            description="velocity PI integral time (0 = integral off)",
        ),
    ]
    rows += _position_loop_rows(plant)
    rows += _profile_rows()
    for slot in range(1, N_FILTER_SLOTS + 1):
        rows += _filter_rows(slot)
    rows += _excitation_rows()
    rows += [
        ParameterSpec(
            "limits.velocity", "rad/s", float, 300.0, 1.0, 2000.0, description="velocity command limit"
        ),
        ParameterSpec(
            "limits.overspeed", "rad/s", float, 400.0, 1.0, 3000.0, description="overspeed fault threshold"
        ),
        ParameterSpec(
            "limits.current",
            "A",
            float,
            motor.i_max,
            0.01 * motor.i_max,
            motor.i_max,
            description="current command clamp (at most the motor's peak current)",
        ),
        ParameterSpec(
            "limits.clamp_time_s",
            "s",
            float,
            0.5,
            0.001,
            10.0,
            description="fault when the current command stays clamped longer than this",
        ),
        ParameterSpec(
            "limits.position_min",
            "rad",
            float,
            -POSITION_RANGE_RAD,
            -POSITION_RANGE_RAD,
            POSITION_RANGE_RAD,
            description="software position limit, lowest target (0x607D sub 1)",
        ),
        ParameterSpec(
            "limits.position_max",
            "rad",
            float,
            POSITION_RANGE_RAD,
            -POSITION_RANGE_RAD,
            POSITION_RANGE_RAD,
            description="software position limit, highest target (0x607D sub 2)",
        ),
        ParameterSpec(
            "limits.travel_window",
            "rad",
            float,
            0.0,
            0.0,
            POSITION_RANGE_RAD,
            description="half width of the travel window around the position where a commissioning session "
            "opened (0 = off): leaving it faults",
        ),
        ParameterSpec(
            "limits.fault_reaction",
            "",
            str,
            FAULT_REACTION_CHOICES[2],
            choices=FAULT_REACTION_CHOICES,
            description="fault reaction option code (0x605E) of the supervision faults (travel window, "
            "following error, host heartbeat lost): coast at once, or brake on profile.deceleration "
            "(slow_down_ramp) or profile.quick_stop_deceleration (quick_stop_ramp) to standstill, then "
            "disable; the other faults always coast",
        ),
        ro("motor.J", "kg m^2", motor.J, "rotor inertia"),
        ro("motor.kt", "Nm/A", motor.kt, "torque constant"),
        ro("motor.R", "ohm", motor.R, "winding resistance"),
        ro("motor.L", "H", motor.L, "winding inductance"),
        ro("motor.i_max", "A", motor.i_max, "peak current"),
        ro("encoder.counts", "1/rev", plant.drive.encoder_counts, "encoder counts per revolution", int),
        ro("drive.dc_bus_v", "V", plant.drive.dc_bus_v, "DC bus voltage"),
        ro("current_loop.Kp", "V/A", current.kp_v_per_a, "current PI gain 2 pi f L"),
        ro("current_loop.Ti", "s", current.ti_s, "current PI integral time L/R"),
        ro("current_loop.bandwidth_hz", "Hz", current.bandwidth_hz, "current PI design bandwidth"),
        ro("current_loop.voltage_limit_v", "V", current.voltage_limit_v, "voltage clamp dc_bus_v/sqrt(3)"),
        ro("current_loop.rate_hz", "Hz", CURRENT_LOOP_HZ, "current-loop sampling rate"),
        ro("velocity_loop.rate_hz", "Hz", VELOCITY_LOOP_HZ, "velocity-loop sampling rate"),
    ]
    return tuple(rows)


class ParameterStore:
    """One drive's parameter values, changed only through validated, all-or-nothing writes."""

    def __init__(self, table: Iterable[ParameterSpec]) -> None:
        self._specs: dict[str, ParameterSpec] = {spec.name: spec for spec in table}
        self._values: dict[str, Value] = {name: spec.default for name, spec in self._specs.items()}
        self.revision = 0
        """Incremented by every successful write, so the firmware knows when to re-derive its settings."""

    def spec(self, name: str) -> ParameterSpec:
        try:
            return self._specs[name]
        except KeyError:
            raise UnknownParameterError(name, f"unknown parameter '{name}'") from None

    @property
    def specs(self) -> tuple[ParameterSpec, ...]:
        return tuple(self._specs.values())

    def get(self, name: str) -> Value:
        return self._values[self.spec(name).name]

    def as_dict(self, writable_only: bool = False) -> dict[str, Value]:
        return {n: v for n, v in self._values.items() if not writable_only or self._specs[n].writable}

    def set(self, name: str, value: object) -> None:
        """Write one parameter (see ``set_many``)."""
        self.set_many({name: value})

    def set_many(self, changes: Mapping[str, object]) -> None:
        """Write several parameters at once: all are checked, then all are applied, or none.

        Raises
        ------
        ParameterError
            Naming the first parameter that is unknown, read-only, of the wrong type or out of range,
            or the filter slot whose fields do not form a valid filter together.
        """
        new_values: dict[str, Value] = {}
        for name, value in changes.items():
            spec = self.spec(name)
            if not spec.writable:
                raise ReadOnlyParameterError(name, f"parameter '{name}' is read-only")
            new_values[name] = spec.coerce(value)
        merged = {**self._values, **new_values}
        for slot in {int(n[6]) for n in new_values if n.startswith("filter")}:
            try:
                _filter_spec_from(merged, slot)
            except FilterError as error:
                raise ParameterRangeError(f"filter{slot}", f"filter slot {slot}: {error}", None) from None
        low, high = merged.get("limits.position_min"), merged.get("limits.position_max")
        if low is not None and high is not None and float(low) > float(high):
            # the software limits must keep an interval: min <= max (written together or one at a time)
            name = "limits.position_min" if "limits.position_min" in new_values else "limits.position_max"
            raise ParameterRangeError(
                name,
                f"software limits: limits.position_min ({float(low):g} rad) must not exceed "
                f"limits.position_max ({float(high):g} rad)",
                name == "limits.position_min",
            )
        self._values = merged
        self.revision += 1

    def filter_spec(self, slot: int) -> FilterSpec:
        """The filter in slot 1..4."""
        return _filter_spec_from(self._values, slot)


def _filter_spec_from(values: Mapping[str, Value], slot: int) -> FilterSpec:
    prefix = f"filter{slot}."
    return FilterSpec().with_changes(
        type=values[prefix + "type"], **{field: values[prefix + field] for field in FILTER_FIELDS}
    )
