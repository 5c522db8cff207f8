"""The mechanics behind the measured plant: a chain of one, two or three masses fitted to G.

The model is the drive's own linear loop (``drive_emulator.contract.model.plant_response``: the
computation delay, the held current setpoint, the 16 kHz current PI with back-EMF, the encoder and
the backward difference) of a contract ``Plant`` built from the motor data and fitted loads, so
what is fitted is only the mechanics: the motor inertia J_M and per coupling the next mass J, the
stiffness c and the damping d.

- J_M is fitted too, starting from the drive's datum: above the resonances the motor moves alone
  and G shows its inertia, so the data says what J_M is (a rotor with a brake or a coupling hub
  weighs more than the data sheet's). A rigid fit's J_M is the total inertia. Where the highest
  resonance lies above the band, G never shows the motor alone and J_M trades against that unseen
  resonance (a valley of near-equal fits): there J_M is held at the datum.
- Weighted least squares (``scipy.optimize.least_squares``, Levenberg-Marquardt, each parameter within a
  factor e^5 of its start) on the logarithms of the parameters,
  over the bins with coherence >= ``MIN_COHERENCE``. With the period-to-period
  scatter of G (``G_variance``) the complex residual is weighted by 1 / sigma (each of its real and
  imaginary part by sqrt(2) / sigma, so each has unit variance); without it by the coherence, on the
  relative error, and the noise level is taken from the residual.
- Start values: the anti-resonance / resonance pairs are the prominent minima and maxima of
  |G| f (the rigid body's integrator divided out), the damping from the peak's half-power width or,
  for an anti-resonance whose resonance is above the band, from the dip's +3 dB width; J_M, the
  pairs and the total inertia give the chain by the continued-fraction (Cauer) expansion of the
  undamped impedance, which for two masses is eqs. 1-2 of the drive model:
  J_L = J_M ((f_R / f_AR)^2 - 1), c = J_L (2 pi f_AR)^2, d = 2 D_Z sqrt(J_L c).
- The number of masses is chosen by the data: each further mass (3 parameters) must lower the
  Bayesian information criterion (chi^2 + k ln m) and put its new pair inside the trusted band; a
  relative residual below ``EXACT_RESIDUAL`` counts as exact (no further mass can improve it).
- 95 % intervals from the Jacobian: covariance (J^T W J)^-1 of the log-parameters, W = 1 / variance,
  scaled by the reduced chi^2 where that exceeds 1 (the model, or the variance estimated from a few
  periods, explains less than the scatter says); the resonance and anti-resonance frequencies and
  dampings by the delta method through their eigenvalues.

Units: SI (kg m^2, Nm/rad, Nm s/rad), frequencies in Hz, G in (rad/s)/A.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares
from scipy.signal import find_peaks

from drive_emulator.contract.model import plant_response
from drive_emulator.contract.plant import DriveHardware, Load, Motor, Plant, mechanical_state_space

from .fit import MotorData
from .frf import MIN_COHERENCE
from .inertia import estimate_inertia

__all__ = ["MechanicsFit", "fit_mechanics"]

"""Bins below this coherence are not trusted (the robustness check's threshold)."""
MAX_MASSES = 3
Z95 = 1.959963984540054
"""The two-sided 95 % quantile of the normal distribution."""
EXACT_RESIDUAL = 1e-4
"""A relative RMS residual below this is a perfect fit (the floor of the information criterion)."""
VARIANCE_FLOOR = 1e-4
"""No bin is trusted to better than this share of |G| (sigma floor): an exactly repeating period
(quantisation, rounding) has no scatter but still its error."""
_PROMINENCE_DB = 3.0  # an extremum of |G| f this prominent is a resonance or anti-resonance
_MAX_FIT_BINS = 400  # the search fits run on at most this many bins; the final one on all
_NEAR_PAIR = 0.15  # bins within this relative distance of an extremum are always kept in the search
_LOG_RANGE = 5.0


@dataclass(frozen=True)
class Interval:
    """A fitted quantity and its 95 % interval (lo, hi)."""

    value: float
    lo: float
    hi: float

    def as_dict(self) -> dict:
        return {"value": self.value, "lo": self.lo, "hi": self.hi}

    def contains(self, x: float) -> bool:
        return self.lo <= x <= self.hi


@dataclass(frozen=True)
class MechanicsFit:
    """A chain fitted to the measured G.

    Attributes
    ----------
    motor : MotorData
        The drive's motor data (its J is the datum the fit started from).
    log_params : numpy.ndarray
        ln of [J_M, (J, c, d) per coupling], the fitted values.
    covariance : numpy.ndarray
        Covariance of `log_params`.
    residual : float
        RMS of the relative error |G_model / G - 1| over the bins used.
    chi2_reduced : float
        Weighted sum of squares per degree of freedom (about 1 when the model and the weights hold).
    bins : int
        Bins used.
    weighting : str
        ``"period scatter"`` or ``"coherence"``.
    """

    motor: MotorData
    log_params: np.ndarray
    covariance: np.ndarray
    residual: float
    chi2_reduced: float
    bins: int
    weighting: str

    @property
    def masses(self) -> int:
        return 1 + (self.log_params.size - 1) // 3

    def plant(self) -> Plant:
        """The fitted contract Plant: the motor data with the fitted J_M and loads, no friction."""
        return _plant(self.motor, self.log_params)

    def _interval(self, log_value: float, gradient: np.ndarray) -> Interval:
        sigma = math.sqrt(max(float(gradient @ self.covariance @ gradient), 0.0))
        return Interval(
            math.exp(log_value), math.exp(log_value - Z95 * sigma), math.exp(log_value + Z95 * sigma)
        )

    def parameter(self, index: int) -> Interval:
        """Log-parameter `index` (0 J_M, then J, c, d per coupling) with its interval."""
        gradient = np.zeros(self.log_params.size)
        gradient[index] = 1.0
        return self._interval(float(self.log_params[index]), gradient)

    @property
    def J_M(self) -> Interval:
        return self.parameter(0)

    def couplings(self) -> list[dict[str, Interval]]:
        """Per coupling k (mass k to mass k + 1): the next mass's J_L, the stiffness c and damping d."""
        return [
            {name: self.parameter(1 + 3 * k + i) for i, name in enumerate(("J_L", "c", "d"))}
            for k in range(self.masses - 1)
        ]

    def pairs(self) -> list[dict[str, Interval]]:
        """Anti-resonance / resonance pairs, ascending: frequencies (Hz) and dampings with intervals."""
        values = _pair_logs(self.log_params)
        if values.size == 0:
            return []
        step = 1e-6
        jac = np.empty((values.size, self.log_params.size))
        for i in range(self.log_params.size):
            shifted = self.log_params.copy()
            shifted[i] += step
            jac[:, i] = (_pair_logs(shifted) - values) / step
        out = []
        names = ("anti_resonance_hz", "D_Z", "resonance_hz", "D_P")
        for k in range(values.size // 4):
            out.append(
                {name: self._interval(values[4 * k + i], jac[4 * k + i]) for i, name in enumerate(names)}
            )
        return out

    def as_dict(self) -> dict:
        """For report.json: masses, J_M, the couplings and the pairs, each value with (lo, hi)."""
        return {
            "masses": self.masses,
            "J_M": self.J_M.as_dict(),
            "J_M_datum": self.motor.J,
            "couplings": [{k: v.as_dict() for k, v in c.items()} for c in self.couplings()],
            "pairs": [{k: v.as_dict() for k, v in p.items()} for p in self.pairs()],
            "residual": self.residual,
            "chi2_reduced": self.chi2_reduced,
            "bins": self.bins,
            "weighting": self.weighting,
        }

    def text(self) -> str:
        """One console line."""
        j_m = self.J_M
        parts = [f"mechanics: {self.masses} mass{'es' if self.masses > 1 else ''}, J_M {_iv(j_m, 'kg m^2')}"]
        for k, coupling in enumerate(self.couplings(), start=1):
            parts.append(
                f"J{k} {_iv(coupling['J_L'], 'kg m^2')}, c{k} {_iv(coupling['c'], 'Nm/rad')}, "
                f"d{k} {_iv(coupling['d'], 'Nm s/rad')}"
            )
        for pair in self.pairs():
            parts.append(
                f"f_AR {pair['anti_resonance_hz'].value:.1f} Hz (D {pair['D_Z'].value:.3f}) / "
                f"f_R {pair['resonance_hz'].value:.1f} Hz (D {pair['D_P'].value:.3f})"
            )
        return "; ".join(parts) + f"; residual {100 * self.residual:.2g} % ({self.weighting})"


def _iv(iv: Interval, unit: str) -> str:
    return f"{iv.value:.3g} [{iv.lo:.3g}, {iv.hi:.3g}] {unit}"


def _plant(motor: MotorData, log_params: np.ndarray) -> Plant:
    p = np.exp(log_params)
    return Plant(
        name="fitted mechanics",
        motor=Motor(J=float(p[0]), kt=motor.kt, R=motor.R, L=motor.L, i_max=motor.i_max),
        drive=DriveHardware(
            current_loop_hz=motor.current_loop_hz,
            encoder_counts=motor.encoder_counts,
            dc_bus_v=motor.dc_bus_v,
        ),
        loads=tuple(Load(J=float(p[i]), c=float(p[i + 1]), d=float(p[i + 2])) for i in range(1, p.size, 3)),
    )


def _modes(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Oscillating modes of a continuous system matrix: natural frequencies (Hz) and dampings,
    ascending (one per conjugate pair; the rigid body's eigenvalues at 0 left out)."""
    lam = np.linalg.eigvals(a)
    lam = lam[(lam.imag > 0) & (np.abs(lam) > 1e-6 * np.max(np.abs(lam)))]  # rounding splits the 0s
    w = np.abs(lam)
    order = np.argsort(w)
    return w[order] / (2 * math.pi), -lam.real[order] / w[order]


def _pair_logs(log_params: np.ndarray) -> np.ndarray:
    """ln of [f_AR, D_Z, f_R, D_P] per pair: the zeros of the motor's velocity per torque are the
    modes with the motor held (its rows and columns struck out), the poles the free chain's."""
    plant = _plant(MotorData(1.0, 1.0, 1.0, 1.0, 1.0, 4, 1.0, 1.0), log_params)
    n = plant.n_masses
    if n == 1:
        return np.zeros(0)
    a, _, _ = mechanical_state_space(plant)
    held = np.delete(np.delete(a, [0, n], axis=0), [0, n], axis=1)
    f_z, d_z = _modes(held)
    f_p, d_p = _modes(a)
    if f_z.size != n - 1 or f_p.size != n - 1:  # an overdamped mode: no pair to report
        return np.full(4 * (n - 1), np.nan)
    return np.log(np.column_stack([f_z, d_z, f_p, d_p]).ravel())


def _extrema(f: np.ndarray, G: np.ndarray, noise: np.ndarray) -> list[tuple[float, float | None, float]]:
    """Anti-resonance / resonance pairs seen in |G| f: (f_AR, f_R or None above the band, D_Z guess),
    ascending, the most prominent first where there are more than the model can hold. A pair
    counts if its peak rises above its valley by twice ``_PROMINENCE_DB`` plus twice the noise at
    both (`noise`: sigma / |G| per bin), so the scatter of noisy bins is not taken for a mode."""
    y = 20 * np.log10(np.abs(G) * f)
    noise_db = 2 * 20 * np.log10(1 + noise)
    maxima, max_props = find_peaks(y, prominence=_PROMINENCE_DB)
    minima, min_props = find_peaks(-y, prominence=_PROMINENCE_DB)
    pairs = []
    previous = -1
    for i, peak in enumerate(maxima):
        between = minima[(minima > previous) & (minima < peak)]
        previous = peak
        if between.size == 0:
            continue
        valley = between[np.argmin(y[between])]
        if y[peak] - y[valley] < 2 * _PROMINENCE_DB + noise_db[peak] + noise_db[valley]:
            continue  # peak and valley within the noise of each other: not a mode
        # half-power width of the resonance: D_P ~ (f_hi - f_lo) / (2 f_R)
        half = y[peak] - 3.0
        lo, hi = peak, peak
        while lo > 0 and y[lo] > half:
            lo -= 1
        while hi < y.size - 1 and y[hi] > half:
            hi += 1
        damping_p = float(np.clip((f[hi] - f[lo]) / (2 * f[peak]), 0.003, 0.5))
        damping_z = damping_p * f[valley] / f[peak]  # D_Z = D_P f_AR / f_R for two masses
        pairs.append((float(f[valley]), float(f[peak]), damping_z, float(max_props["prominences"][i])))
    last = np.flatnonzero(minima > previous)
    if last.size:  # an anti-resonance whose resonance lies above the band
        k = last[np.argmax(min_props["prominences"][last])]
        dip = minima[k]
        pairs.append((float(f[dip]), None, _dip_damping(f, y, dip), float(min_props["prominences"][k])))
    strongest = sorted(pairs, key=lambda p: -p[3])[: MAX_MASSES - 1]
    return [p[:3] for p in sorted(strongest, key=lambda p: p[0])]


def _dip_damping(f: np.ndarray, y: np.ndarray, dip: int) -> float:
    """D_Z of an anti-resonance from its dip in `y` (|G| f, dB): the zero pair's |1 - x^2 + 2j D x|
    rises from 2 D at the dip to 2 sqrt(2) D (+3 dB) about D f_AR either side, so D ~ the +3 dB width
    / (2 f_AR). A resonance above the band leaves only the dip to tell the damping."""
    rise = y[dip] + 3.0
    lo, hi = dip, dip
    while lo > 0 and y[lo] < rise:
        lo -= 1
    while hi < y.size - 1 and y[hi] < rise:
        hi += 1
    return float(np.clip((f[hi] - f[lo]) / (2 * f[dip]), 0.003, 0.5))


def _cauer(J_M: float, w_z: np.ndarray, w_p: np.ndarray) -> list[tuple[float, float]] | None:
    """(J, c) per coupling of the undamped chain whose impedance T / omega is
    J_M s prod(s^2 + w_p^2) / prod(s^2 + w_z^2): its continued fraction at s = infinity,
    Z = J_M s + 1 / (s / c_1 + 1 / (J_1 s + 1 / (s / c_2 + ...))). None if not a chain."""
    num = J_M * np.polymul([1.0, 0.0], np.poly(np.concatenate([1j * w_p, -1j * w_p])).real)
    den = np.poly(np.concatenate([1j * w_z, -1j * w_z])).real
    elements = []
    while den.size > 1 or abs(den[0]) > 0:
        q, r = np.polydiv(num, den)
        elements.append(q[0])
        r = np.trim_zeros(np.where(np.abs(r) > 1e-12 * np.max(np.abs(num)), r, 0.0), "f")
        if r.size == 0:
            break
        num, den = den, r
    # elements alternate J_M, 1/c_1, J_1, 1/c_2, J_2, ...
    if len(elements) != 2 * w_z.size + 1 or any(not (e > 0) for e in elements):
        return None
    return [(elements[2 * k + 2], 1.0 / elements[2 * k + 1]) for k in range(w_z.size)]


def _start(J_M: float, J_total: float, pairs: list[tuple[float, float | None, float]]) -> np.ndarray | None:
    """Log start values of a chain with one coupling per pair."""
    w_z = np.array([2 * math.pi * p[0] for p in pairs])
    w_p = np.array([2 * math.pi * p[1] if p[1] is not None else math.nan for p in pairs])
    if np.isnan(w_p).any():  # the resonance above the band: J_total = J_M prod (w_p / w_z)^2 gives it
        known = np.prod((w_p[~np.isnan(w_p)] / w_z[~np.isnan(w_p)]) ** 2)
        w_p[np.isnan(w_p)] = w_z[np.isnan(w_p)] * math.sqrt(max(J_total / (J_M * known), 1.5))
    chain = _cauer(J_M, w_z, w_p)
    if chain is None:
        return None
    x = [math.log(J_M)]
    for (J, c), (_, _, d_z) in zip(chain, pairs, strict=True):
        x += [math.log(J), math.log(c), math.log(2 * d_z * math.sqrt(J * c))]
    return np.array(x)


def _search_bins(f: np.ndarray, pairs: list[tuple[float, float | None, float]]) -> np.ndarray:
    """At most about _MAX_FIT_BINS bins, evenly spread, plus every bin near a pair's frequencies."""
    step = max(1, math.ceil(f.size / _MAX_FIT_BINS))
    keep = np.zeros(f.size, bool)
    keep[::step] = True
    for pair in pairs:
        for fk in pair[:2]:
            if fk is not None:
                keep |= np.abs(f - fk) <= _NEAR_PAIR * fk
    return np.flatnonzero(keep)


def fit_mechanics(
    f_hz: np.ndarray,
    G: np.ndarray,
    motor: MotorData,
    coherence: np.ndarray | None = None,
    G_variance: np.ndarray | None = None,
) -> MechanicsFit:
    """Fit a chain of one, two or three masses to the measured plant G (see the module notes).

    Parameters
    ----------
    f_hz : numpy.ndarray
        Bin frequencies, Hz, ascending.
    G : numpy.ndarray
        Measured plant, (rad/s)/A.
    motor : MotorData
        The drive's motor data.
    coherence : numpy.ndarray, optional
        Per-bin coherence; bins below ``MIN_COHERENCE`` are not used; the weights without `G_variance`.
    G_variance : numpy.ndarray, optional
        E|G - G_true|^2 per bin from the period-to-period scatter (``LoopMeasurement.L_variance``
        / Kp^2): the weights, and the absolute scale of the intervals.

    Returns
    -------
    MechanicsFit

    Raises
    ------
    ValueError
        If fewer than 8 trusted bins remain.
    """
    f_hz = np.asarray(f_hz, dtype=float)
    G = np.asarray(G, dtype=complex)
    coh = np.ones(f_hz.shape) if coherence is None else np.asarray(coherence, dtype=float)
    use = (coh >= MIN_COHERENCE) & np.isfinite(G) & (np.abs(G) > 0) & (f_hz > 0)
    if G_variance is not None:
        use &= np.isfinite(G_variance)
    if np.count_nonzero(use) < 8:
        raise ValueError(f"only {np.count_nonzero(use)} trusted bins; need at least 8 to fit the mechanics")
    f, g = f_hz[use], G[use]
    if G_variance is not None:
        sigma = np.sqrt(
            np.maximum(np.asarray(G_variance, dtype=float)[use], (VARIANCE_FLOOR * np.abs(g)) ** 2)
        )
        weight = math.sqrt(2.0) / sigma  # each of the real and imaginary part has variance sigma^2 / 2
        weighting = "period scatter"
    else:
        weight = np.sqrt(coh[use]) / np.abs(g)  # relative error; the noise level comes from the residual
        weighting = "coherence"

    def residual(x: np.ndarray, rows: np.ndarray) -> np.ndarray:
        d = (plant_response(_plant(motor, x), f[rows]) - g[rows]) * weight[rows]
        return np.concatenate([d.real, d.imag])

    J_total = estimate_inertia(f_hz, G, coherence, motor).J_total
    if G_variance is not None:
        noise = np.sqrt(2.0) / (weight * np.abs(g))
    else:  # the coherence's noise-to-signal ratio
        noise = np.sqrt((1 - coh[use]) / np.maximum(coh[use], MIN_COHERENCE))
    pairs = _extrema(f, g, noise)
    everything = np.arange(f.size)
    m = 2 * f.size
    best: tuple[float, np.ndarray, int] | None = None
    for n_pairs in range(len(pairs) + 1):
        if n_pairs == 0:
            x0 = np.array([math.log(J_total)])
        else:
            x0 = _start(motor.J, J_total, pairs[:n_pairs])  # the lowest modes first: they decide the loop
            if x0 is None:
                continue
        # with the highest resonance above the band G never shows the motor alone, so the data cannot
        # tell J_M from that resonance (a valley of near-equal fits): J_M is held at the drive's datum
        held = 1 if n_pairs and pairs[n_pairs - 1][1] is None else 0
        rows = _search_bins(f, pairs[:n_pairs]) if n_pairs else everything
        # within a factor e^_LOG_RANGE of the start: a spurious pair must not run off to a plant
        # the drive model cannot discretise
        # (clipped: flat beyond, so Levenberg-Marquardt stays inside)
        bounds = (x0[held:] - _LOG_RANGE, x0[held:] + _LOG_RANGE)

        def clipped(z: np.ndarray, rows: np.ndarray, bounds=bounds, x0=x0, held=held) -> np.ndarray:
            return residual(np.concatenate([x0[:held], np.clip(z, *bounds)]), rows)

        z = least_squares(clipped, x0[held:], args=(rows,), method="lm", max_nfev=30 * (x0.size + 1)).x
        # a few steps on all bins (a model that fits converges in these; a wrong one is not worth more)
        z = least_squares(clipped, z, args=(everything,), method="lm", max_nfev=3 * (x0.size + 1)).x
        x = np.concatenate([x0[:held], np.clip(z, *bounds)])
        criterion = _information(residual(x, everything), f, g, motor, x, weighting)
        if n_pairs and not _pairs_inside(x, f):
            continue
        if best is None or criterion < best[0]:
            best = (criterion, x, held)
    assert best is not None  # the rigid fit always exists
    _, x, held = best

    def free(z: np.ndarray) -> np.ndarray:
        return residual(np.concatenate([x[:held], z]), everything)

    sol = least_squares(free, x[held:], method="lm", max_nfev=1)  # its Jacobian at x
    r, jac = free(x[held:]), sol.jac
    dof = max(m - jac.shape[1], 1)
    chi2_reduced = float(r @ r) / dof
    scale = max(chi2_reduced, 1.0) if weighting == "period scatter" else chi2_reduced
    covariance = np.zeros((x.size, x.size))  # a held J_M has no interval: it is the datum
    covariance[held:, held:] = np.linalg.pinv(jac.T @ jac) * scale
    relative = np.abs(plant_response(_plant(motor, x), f) / g - 1)
    return MechanicsFit(
        motor=motor,
        log_params=x,
        covariance=covariance,
        residual=float(np.sqrt(np.mean(relative**2))),
        chi2_reduced=chi2_reduced,
        bins=int(f.size),
        weighting=weighting,
    )


def _information(
    r: np.ndarray, f: np.ndarray, g: np.ndarray, motor: MotorData, x: np.ndarray, weighting: str
) -> float:
    """Bayesian information criterion of a fit: chi^2 + k ln m with the period scatter, else
    m ln(RSS / m) with the relative residual floored at EXACT_RESIDUAL."""
    m = r.size
    if weighting == "period scatter":
        relative = np.abs(plant_response(_plant(motor, x), f) / g - 1)
        if np.sqrt(np.mean(relative**2)) < EXACT_RESIDUAL:
            return x.size * math.log(m)
        return float(r @ r) + x.size * math.log(m)
    return m * math.log(max(float(r @ r) / m, EXACT_RESIDUAL**2)) + x.size * math.log(m)


def _pairs_inside(x: np.ndarray, f: np.ndarray) -> bool:
    """Every fitted anti-resonance inside the band (a mode wholly above it is not identified)."""
    logs = _pair_logs(x)
    if np.isnan(logs).any():
        return False
    f_z = np.exp(logs[0::4])
    return bool(np.all((f_z >= f[0]) & (f_z <= f[-1])))
