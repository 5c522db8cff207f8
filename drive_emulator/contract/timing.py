"""The firmware's fixed time base (drive-model.md, "Timing")."""

CURRENT_LOOP_HZ: float = 16000.0
"""Current-loop sampling rate, Hz."""
VELOCITY_LOOP_HZ: float = 4000.0
"""Velocity-loop sampling rate, Hz."""
TS_I: float = 1.0 / CURRENT_LOOP_HZ
"""Current-loop step Ts_i, s."""
TS_V: float = 1.0 / VELOCITY_LOOP_HZ
"""Velocity-loop tick Ts_v, s."""
STEPS_PER_TICK: int = 4
"""Current-loop steps per velocity tick (Ts_v = 4 Ts_i)."""
