"""Unloaded vertical track profile (longitudinal level) from a published spectrum.

Spectra (one-sided, spatial angular frequency Ω in rad/m, S in m²/(rad/m)):

- German high-speed track spectra, "low disturbance" (``german-low``) and "high
  disturbance" (``german-high``):  S(Ω) = A_v Ω_c² / ((Ω² + Ω_r²)(Ω² + Ω_c²)), with
  Ω_c = 0.8246 rad/m, Ω_r = 0.0206 rad/m, A_v = 4.032e-7 m rad (low) or 1.080e-6 m rad
  (high). As given in W. Zhai, *Vehicle–Track Coupled Dynamics: Theory and
  Applications*, Springer (2020), ch. 3 (excitation models: track irregularity
  power spectral densities).
- US FRA class 6 (``fra-6``): S(Ω) = k A_v Ω_c² / (Ω² (Ω² + Ω_c²)), k = 0.25,
  A_v = 0.0339 cm² rad/m, Ω_c = 0.8245 rad/m (same reference, after the US Federal
  Railroad Administration track classes).

The profile is synthesised by random-phase harmonic superposition (FFT) over the band
[λ_min, λ_max] of wavelengths and the spectrum is scaled so that the expected RMS in that
band is ``rms`` (about 1 mm for the 1–50 m band of a well-maintained line; the shape of
the spectrum, not its level, is taken from the reference). Positive values are
downward (a dip), as every vertical quantity of the project.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.interpolate import CubicSpline

SPECTRA = ("german-low", "german-high", "fra-6")


def spectrum(name: str, omega):
    """One-sided spectral density S(Ω) of a named spectrum, m²/(rad/m)."""
    om = np.asarray(omega, dtype=float)
    if name in ("german-low", "german-high"):
        A = 4.032e-7 if name == "german-low" else 1.080e-6
        oc, orr = 0.8246, 0.0206
        return A * oc**2 / ((om**2 + orr**2) * (om**2 + oc**2))
    if name == "fra-6":
        A, oc, k = 0.0339e-4, 0.8245, 0.25
        return k * A * oc**2 / (om**2 * (om**2 + oc**2))
    raise ValueError(f"unknown spectrum {name!r} (one of {', '.join(SPECTRA)})")


@dataclass(frozen=True, eq=False)
class Profile:
    """A smooth profile r(x) (m, positive down): cubic spline through a fine grid."""

    x: np.ndarray
    r: np.ndarray

    def __post_init__(self) -> None:
        object.__setattr__(self, "_spline", CubicSpline(self.x, self.r))

    def __call__(self, x, nu: int = 0):
        """Profile (nu = 0, m), slope (1) or curvature (2, 1/m) at ``x``."""
        x = np.asarray(x, dtype=float)
        if len(self.x) < 2:
            return np.zeros_like(x)
        return self._spline(x, nu)

    @classmethod
    def flat(cls) -> Profile:
        return cls(np.array([0.0, 1.0]), np.zeros(2))

    def __getstate__(self):
        return {"x": self.x, "r": self.r}

    def __setstate__(self, state):
        object.__setattr__(self, "x", state["x"])
        object.__setattr__(self, "r", state["r"])
        self.__post_init__()


def synthesize(
    x_min: float,
    x_max: float,
    rng: np.random.Generator,
    *,
    name: str = "german-low",
    rms: float = 1e-3,
    wavelength_min: float = 1.0,
    wavelength_max: float = 50.0,
    dx: float = 0.05,
) -> Profile:
    """A random profile over [x_min, x_max] (m) from the spectrum ``name``.

    Parameters
    ----------
    x_min, x_max : float
        Range of the profile, m.
    rng : numpy.random.Generator
    name : str
        One of :data:`SPECTRA`.
    rms : float
        Expected RMS over the wavelength band, m (0 gives a flat track).
    wavelength_min, wavelength_max : float
        Band of wavelengths kept, m.
    dx : float
        Grid step, m (well below ``wavelength_min``).

    Returns
    -------
    Profile
    """
    if rms == 0:
        return Profile.flat()
    if not (0 < wavelength_min < wavelength_max):
        raise ValueError("need 0 < wavelength_min < wavelength_max")
    length = max(x_max - x_min, 2 * wavelength_max)
    n = int(np.ceil(length / dx))
    n += n % 2
    om = 2 * np.pi * np.fft.rfftfreq(n, dx)
    dom = om[1] - om[0]
    band = (om >= 2 * np.pi / wavelength_max) & (om <= 2 * np.pi / wavelength_min)
    S = np.where(band, spectrum(name, np.where(om > 0, om, 1.0)), 0.0)
    # Scale the level so that the expected band RMS (∫S dΩ over the band) is ``rms``.
    S *= rms**2 / np.sum(S * dom)
    amp = np.sqrt(2 * S * dom)
    phase = rng.uniform(0, 2 * np.pi, len(om))
    coef = amp * np.exp(1j * phase) * n / 2
    r = np.fft.irfft(coef, n)
    x = x_min + dx * np.arange(n)
    return Profile(x, r)
