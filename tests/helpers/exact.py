"""Exact reference propagation of the Bloch equations, written independently of ``solver``.

Only numpy/scipy.  The magnetisation of one isochromat in homogeneous form, x = (Mx, My, Mz, 1),
obeys dx/dt = A·x with (rotating frame, dM/dt = M × Ω − R2·(Mx, My, 0) − R1·(0, 0, Mz − M0),
Ω = (ωx, ωy, Δω))

    A = [[−R2,  Δω, −ωy,  0    ],
         [−Δω, −R2,  ωx,  0    ],
         [ ωy, −ωx, −R1,  R1·M0],
         [ 0,   0,   0,   0    ]],

so an interval with constant Ω is propagated exactly by expm(A·τ) (thesis eq.
"Bloch-Equation").  Shaped RF pulses are rastered into many piecewise-constant steps (midpoint
samples of the envelope, second order in the step); the pulse is normalised by the envelope's
integral from adaptive quadrature, so that ∫ω1 dt = α at B1 = 1.

Times [s], angles [rad], rates [1/s], Δω [rad/s].  Magnetisation with M0 = 1 unless given.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.integrate import quad
from scipy.linalg import expm

#: Ideal inversion (π about x, B1-independent): (x, y, z) → (x, −y, −z).
INVERSION = np.diag([1.0, -1.0, -1.0, 1.0])
#: Ideal spoiling: transverse magnetisation destroyed.
SPOILER = np.diag([0.0, 0.0, 1.0, 1.0])
EQUILIBRIUM = np.array([0.0, 0.0, 1.0, 1.0])


@dataclass(frozen=True)
class Isochromat:
    """One isochromat: rates R1, R2 [1/s], off-resonance Δω [rad/s], relative B1, M0."""

    r1: float
    r2: float
    off_resonance: float = 0.0
    b1: float = 1.0
    m0: float = 1.0

    @classmethod
    def from_times(cls, t1, t2, off_resonance=0.0, b1=1.0, m0=1.0) -> "Isochromat":
        """From relaxation times T1, T2 [s]."""
        return cls(1.0 / t1, 1.0 / t2, off_resonance, b1, m0)


def bloch_matrix(spin: Isochromat, wx=0.0, wy=0.0) -> np.ndarray:
    """A for constant RF field (ωx, ωy) [rad/s] (scalars or arrays of shape (S,)) → (S, 4, 4)."""
    wx, wy = np.broadcast_arrays(np.atleast_1d(np.asarray(wx, float)),
                                 np.atleast_1d(np.asarray(wy, float)))
    a = np.zeros(wx.shape + (4, 4))
    a[:, 0, 0] = a[:, 1, 1] = -spin.r2
    a[:, 0, 1], a[:, 1, 0] = spin.off_resonance, -spin.off_resonance
    a[:, 0, 2], a[:, 2, 0] = -wy, wy
    a[:, 1, 2], a[:, 2, 1] = wx, -wx
    a[:, 2, 2] = -spin.r1
    a[:, 2, 3] = spin.r1 * spin.m0
    return a


def free_precession(spin: Isochromat, time: float) -> np.ndarray:
    """Relaxation and off-resonance over ``time`` [s]: expm(A·τ), 4 × 4."""
    return expm(bloch_matrix(spin)[0] * time)


def hard_pulse(flip_angle: float, phase: float, b1: float = 1.0) -> np.ndarray:
    """Instantaneous rotation by b1·α about (cos φ, sin φ, 0) (the A of pure RF, exponentiated)."""
    still = Isochromat(0.0, 0.0)
    angle = b1 * flip_angle
    return expm(bloch_matrix(still, angle * np.cos(phase), angle * np.sin(phase))[0])


def sinc_envelope(duration: float, bwtp: float, window: float):
    """Hamming-windowed sinc on [0, duration]: [(1−a) + a·cos(π·tc/(N·t0))]·sinc(tc/t0)."""
    t0 = duration / bwtp
    lobes = bwtp / 2

    def envelope(t):
        tc = np.asarray(t, float) - duration / 2
        return ((1 - window) + window * np.cos(np.pi * tc / (lobes * t0))) * np.sinc(tc / t0)

    return envelope


def rect_envelope(t):
    """Constant envelope (rectangular pulse)."""
    return np.ones_like(np.asarray(t, float))


def shaped_pulse(spin: Isochromat, envelope, duration: float, flip_angle: float, phase: float,
                 steps: int = 2000) -> np.ndarray:
    """RF pulse of ``envelope`` with relaxation and off-resonance during RF, ``steps`` expm's."""
    area, _ = quad(envelope, 0.0, duration, limit=500, epsabs=0.0, epsrel=1e-13)
    dt = duration / steps
    middles = (np.arange(steps) + 0.5) * dt
    omega1 = spin.b1 * flip_angle * envelope(middles) / area
    factors = expm(bloch_matrix(spin, omega1 * np.cos(phase), omega1 * np.sin(phase)) * dt)
    total = np.eye(4)
    for factor in factors:
        total = factor @ total
    return total


def ir_bssfp(spin: Isochromat, tr: float, te: float, flip_angle: float, repetitions: int,
             envelope=None, duration: float = 0.0, steps: int = 2000) -> np.ndarray:
    """Mx + i·My at every readout of IR-bSSFP (timing of the project's convention).

    Ideal inversion at t = 0; α/2 pulse (phase π) on [0, Trf]; first TR at TR/2; each TR starts
    with its pulse on [0, Trf] with phases 0, π, 0, …; readout at TE from the TR start.
    ``envelope=None``: instantaneous pulses at the interval starts (``duration`` then ignored).
    """
    def pulse(angle, phase):
        if envelope is None:
            return hard_pulse(angle, phase, spin.b1)
        return shaped_pulse(spin, envelope, duration, angle, phase, steps)

    rf = 0.0 if envelope is None else duration
    prep = free_precession(spin, tr / 2 - rf) @ pulse(flip_angle / 2, np.pi) @ INVERSION
    to_echo = free_precession(spin, te - rf)
    after_echo = free_precession(spin, tr - te)
    pulses = (pulse(flip_angle, 0.0), pulse(flip_angle, np.pi))
    state = prep @ EQUILIBRIUM
    signal = np.empty(repetitions, complex)
    for n in range(repetitions):
        state = to_echo @ pulses[n % 2] @ state
        signal[n] = state[0] + 1j * state[1]
        state = after_echo @ state
    return signal


def flip_angle_reached(m) -> float:
    """Effective flip angle [rad] of a magnetisation m = (Mx, My, Mz) rotated from +z."""
    return float(np.arctan2(np.hypot(m[0], m[1]), m[2]))
