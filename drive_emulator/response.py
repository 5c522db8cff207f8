"""Measures taken from recorded signals: step-response figures."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class StepMetrics:
    """Figures of a step response from 0 to `target`.

    Attributes
    ----------
    overshoot_pct : float
        (max y - target) / target, percent (0 if it never exceeds the target).
    rise_time_s : float
        10 % to 90 % of the target, s.
    settling_time_s : float
        Time after the step from which y stays within +-`band` of the target, s.
    final_error : float
        Mean of y - target over the last 10 % of the record.
    """

    overshoot_pct: float
    rise_time_s: float
    settling_time_s: float
    final_error: float

    def as_dict(self) -> dict[str, float]:
        return {name: float(getattr(self, name)) for name in self.__dataclass_fields__}


def step_metrics(t_s: np.ndarray, y: np.ndarray, target: float, band: float = 0.02) -> StepMetrics:
    """Step-response figures of `y` (sampled at `t_s`, the step at t_s[0]) towards `target`."""
    t_s = np.asarray(t_s, dtype=float) - t_s[0]
    y = np.asarray(y, dtype=float) / target
    overshoot = max(0.0, float(y.max()) - 1.0) * 100.0
    above_10 = np.flatnonzero(y >= 0.1)
    above_90 = np.flatnonzero(y >= 0.9)
    rise = float(t_s[above_90[0]] - t_s[above_10[0]]) if above_90.size and above_10.size else float("nan")
    outside = np.flatnonzero(np.abs(y - 1.0) > band)
    if outside.size == 0:
        settling = 0.0
    elif outside[-1] == y.size - 1:
        settling = float("nan")  # never settled within the record
    else:
        settling = float(t_s[outside[-1] + 1])
    tail = max(1, y.size // 10)
    return StepMetrics(overshoot, rise, settling, float(np.mean(y[-tail:] - 1.0) * target))
