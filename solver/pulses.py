"""RF pulse envelopes.

A pulse of nominal flip angle α [rad] and duration T [s] has the angular amplitude
ω1(t) = α·B1·shape(t)/∫shape, so that ∫ω1 dt = α at B1 = 1 (thesis sec. "Radio-Frequency
Pulse-Shapes").  Shapes:

* ``hard``: constant amplitude over the duration (rectangular); with duration 0 the pulse is an
  instantaneous rotation.
* ``sinc``: Hamming-windowed sinc, B1(t) ∝ [(1−a) + a·cos(π·tc/(N·t0))]·sinc(tc/t0) with tc the
  time from the pulse centre, t0 = T/bwtp, N = bwtp/2 and numpy's normalized sinc.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np

SHAPES = ("hard", "sinc")
DEFAULT_BWTP = 3.5
DEFAULT_WINDOW = 0.46
_QUADRATURE_POINTS = 4001


MAX_BWTP = 100.0
"""Largest time-bandwidth product of a sinc pulse (scanners use 2–10)."""


@dataclass(frozen=True)
class PulseShape:
    """Normalised RF envelope on [0, duration].

    Attributes
    ----------
    kind : "hard" or "sinc".
    duration : pulse duration [s], >= 0 (0 only for "hard": instantaneous).
    bwtp : time-bandwidth product of the sinc [1].
    window : Hamming window parameter a [1] (0.46 = Hamming).
    """

    kind: str = "sinc"
    duration: float = 1e-3
    bwtp: float = DEFAULT_BWTP
    window: float = DEFAULT_WINDOW

    def __post_init__(self) -> None:
        if self.kind not in SHAPES:
            raise ValueError(f"unknown pulse shape {self.kind!r}; choose one of {SHAPES}")
        if not np.isfinite(self.duration) or self.duration < 0:
            raise ValueError(f"pulse duration must be >= 0 s, got {self.duration}")
        if self.kind == "sinc":
            if self.duration == 0:
                raise ValueError("a sinc pulse needs a positive duration")
            if not self.bwtp > 0:
                raise ValueError(f"bwtp must be positive, got {self.bwtp}")
            if self.bwtp > MAX_BWTP:  # 1e6 zero crossings: CVODE failed after a while
                raise ValueError(f"bwtp must be at most {MAX_BWTP:g}, got {self.bwtp:g}")
            if not 0 <= self.window < 1:
                raise ValueError(f"window parameter must be in [0, 1), got {self.window}")

    @property
    def instantaneous(self) -> bool:
        """True for a zero-duration (hard, instantaneous) pulse."""
        return self.duration == 0

    def envelope(self, t):
        """Unnormalised envelope at time t [s] from the pulse start (0 outside the pulse)."""
        t = np.asarray(t, dtype=float)
        inside = (t >= 0) & (t <= self.duration)
        if self.kind == "hard":
            return np.where(inside, 1.0, 0.0)
        t0 = self.duration / self.bwtp
        lobes = self.bwtp / 2
        tc = t - self.duration / 2
        value = ((1 - self.window) + self.window * np.cos(np.pi * tc / (lobes * t0))) \
            * np.sinc(tc / t0)
        return np.where(inside, value, 0.0)

    @cached_property
    def area(self) -> float:
        """∫ envelope dt over the pulse [s] (Simpson quadrature, exact for "hard")."""
        if self.kind == "hard":
            return self.duration
        t = np.linspace(0.0, self.duration, _QUADRATURE_POINTS)
        from scipy.integrate import simpson

        return float(simpson(self.envelope(t), x=t))

    def amplitude(self, t, flip_angle: float):
        """ω1(t) [rad/s] reaching ``flip_angle`` [rad] at B1 = 1 (t scalar or array)."""
        return flip_angle * self.envelope(t) / self.area

    def amplitude_at(self, t: float, flip_angle: float) -> float:
        """Scalar fast path of :meth:`amplitude`, called by the integrator at every step."""
        if t < 0.0 or t > self.duration:
            return 0.0
        if self.kind == "hard":
            return flip_angle / self.area
        t0 = self.duration / self.bwtp
        tc = t - self.duration / 2
        x = tc / t0
        sinc = 1.0 if x == 0.0 else math.sin(math.pi * x) / (math.pi * x)
        window = (1 - self.window) + self.window * math.cos(2 * math.pi * tc / self.duration)
        return flip_angle * window * sinc / self.area

    def frequency_profile(self, frequency):
        """Small-tip excitation profile |∫ shape(t) e^{−2πi f t} dt| / area at offsets f [Hz].

        Used for the slice profile: 1 at the slice centre, falling off towards the edges.
        """
        if self.instantaneous:
            return np.ones_like(np.asarray(frequency, dtype=float))
        t = np.linspace(0.0, self.duration, _QUADRATURE_POINTS)
        envelope = self.envelope(t)
        phase = np.exp(-2j * np.pi * np.outer(np.atleast_1d(frequency), t - self.duration / 2))
        from scipy.integrate import simpson

        return np.abs(simpson(envelope * phase, x=t, axis=-1)) / self.area

    @property
    def bandwidth(self) -> float:
        """Nominal excitation bandwidth [Hz] = bwtp / duration (sinc), 1/duration (hard)."""
        if self.instantaneous:
            return np.inf
        return (self.bwtp if self.kind == "sinc" else 1.0) / self.duration
