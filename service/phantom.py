"""A numerical tube phantom with analytic multi-coil k-space (no inverse crime).

The phantom imitates the thesis's T1-T2 phantom (chapter "Creation of T1-T2 Phantom", table
tab::t1t2phantom_relaxation_times_20181217): nine tubes on a 3×3 grid, numbered row by row from
the top left, with the gold-standard T1/T2 values of the thesis (tubes 2…10 there, labels 1…9
here; the same values as ../shared/data/tubes24-singleshot.truth.h5).

k-space is computed from the continuous object, not from the pixel grid. In pixel units
x̃ = ix − N/2 and k in cycles per FOV (docs/operators.md), a disc of radius r [px] centred at c [px]
has the Fourier transform

    D(k) = ∫_disc exp(−2πi k·x̃/N) dx̃ = r·J1(2π r ρ)/ρ · exp(−2πi k·c/N),  ρ = |k|/N,

(π r² at ρ = 0), and a coil given as a Fourier series c_j(x̃) = Σ_n a_jn exp(+2πi f_jn·x̃/N)
multiplies it into Σ_n a_jn D(k − f_jn) exactly. The sample of acquisition (TR r, spoke) is

    y_j(k) = e^{−iφ_r} · Σ_tubes M0_t · s_t[r] · Σ_n a_jn D_t(k − f_jn)  +  noise,

with s_t[r] = Mx + i·My of tube t at TR r (M0 = 1) and φ_r the RF phase of TR r: the receiver
follows the RF phase as a scanner's does (receiver_phase "rf", recorded in the protocol). The noise is complex
Gaussian with E|n|² = (noise · RMS(y))², RMS over all noiseless samples. See docs/phantom.md.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
from scipy.special import j1, jv

from blochmap.service import io
from blochmap.service.errors import InputError
from blochmap.solver import protocols
from blochmap.solver.fourier import kspace_coordinates
from blochmap.solver.parameters import Tissue
from blochmap.solver.pulses import PulseShape
from blochmap.solver.simulate import simulate
from blochmap.solver.trajectory import aligned_angles, radial_trajectory, spoke_positions, tiny_golden_angles

THESIS_T1 = (0.819, 1.131, 1.428, 0.820, 1.130, 1.421, 0.849, 1.154, 1.463)
"""Gold-standard T1 [s] of the thesis's tubes 2…10 (labels 1…9), row by row."""
THESIS_T2 = (0.054, 0.063, 0.069, 0.108, 0.131, 0.160, 0.160, 0.196, 0.226)
"""Gold-standard T2 [s] of the same tubes."""

TRAJECTORIES = ("radial-multi-inversion", "radial-single-shot", "cartesian")
"""Acquisition schemes: one aligned spoke per inversion experiment (every TR sees all spokes),
one tiny-golden-angle spoke per TR after a single inversion, or one Cartesian phase-encode line
per inversion experiment (every TR sees all lines)."""
INTERIOR_MARGIN = 1.5
"""Pixels of `interior` lie at least this far inside their tube's edge [px]."""

SignalFunction = Callable[..., np.ndarray]
"""signal_fn(t1 [s], t2 [s], b1 [1][, off_resonance [rad/s]]), each (n,) → Mx + i·My
(n, n_TR), M0 = 1: one point per object, or several per object where B1 varies across its disc
(:func:`make_phantom`); the off-resonance is passed only when the phantom has one."""
B1Function = Callable[[np.ndarray, np.ndarray], np.ndarray]
"""b1(x [m], y [m]) → relative B1 [1], elementwise, positions as in docs/operators.md."""


@dataclass(frozen=True, kw_only=True)
class SequenceSpec:
    """The protocol of the phantom: by default IR-bSSFP of the thesis (ideal inversion, α/2 –
    TR/2 preparation, Hamming-windowed sincs); also bSSFP, IR-FLASH (inversion time :attr:`ti`)
    and FLASH (:attr:`sequence_type`; timing: solver/protocols.py).  :meth:`for_type` gives
    each type's default timing."""

    tr: float = 4.5e-3
    """Repetition time [s]."""
    te: float = 2.25e-3
    """Echo time from the start of the TR [s]."""
    flip_angle: float = math.radians(45.0)
    """Nominal flip angle [rad]."""
    rf_duration: float = 0.9e-3
    """Duration of each sinc pulse [s]."""
    bwtp: float = 3.5
    """Bandwidth-time product of the sinc [1]."""
    rf_window: float = io.HAMMING_WINDOW
    """Window parameter of the sinc [1] (0.46 Hamming)."""
    repetitions: int = 300
    """Number of TRs after each inversion [1]."""
    flip_angles: tuple[float, ...] | None = None
    """Per-TR flip angles [rad] of a variable flip-angle train (one per TR, each in (0, π), the
    first equal to :attr:`flip_angle`, whose half is the α/2 preparation); None: every TR uses
    :attr:`flip_angle`. See :func:`blochmap.service.flip_angles.sine_flip_angles`."""
    sequence_type: str = "IR-bSSFP"
    """One of ``io.SEQUENCE_TYPES``: IR-bSSFP, bSSFP, IR-FLASH, FLASH."""
    ti: float = 0.0
    """Inversion time of IR-FLASH [s]: from the inversion to the start of the first TR."""

    @classmethod
    def for_type(cls, sequence_type: str, **values) -> "SequenceSpec":
        """The spec of `sequence_type` with its default timing (:data:`SEQUENCE_DEFAULTS`: the
        thesis's IR-bSSFP, BART's radial IR-FLASH), overridden by `values`."""
        family = "FLASH" if sequence_type.endswith("FLASH") else "bSSFP"
        return cls(sequence_type=sequence_type, **{**SEQUENCE_DEFAULTS[family], **values})

    def __post_init__(self):
        if self.flip_angles is not None:
            angles = np.atleast_1d(np.asarray(self.flip_angles, dtype=float))
            object.__setattr__(self, "flip_angles", tuple(float(angle) for angle in angles))
        self.protocol("radial")  # io.Protocol's validation, raising InputError

    def protocol(self, trajectory_kind: str) -> io.Protocol:
        """The protocol stored with the raw data (`trajectory_kind` "radial" or "cartesian"),
        with the per-TR flip angles [deg] of a variable train."""
        angles = None if self.flip_angles is None else tuple(math.degrees(a) for a in self.flip_angles)
        return io.Protocol(tr=self.tr, te=self.te, flip_angle_deg=math.degrees(self.flip_angle),
                           flip_angles_deg=angles, rf_duration=self.rf_duration, bwtp=self.bwtp,
                           rf_window=self.rf_window, n_repetitions=self.repetitions,
                           trajectory_kind=trajectory_kind, receiver_phase="rf",
                           sequence_type=self.sequence_type, ti=self.ti)

    def sequence(self):
        """The solver's sequence (protocols.named_sequence) for this protocol, with the per-TR
        flip angles of a variable train."""
        pulse = PulseShape("sinc", self.rf_duration, self.bwtp, self.rf_window)
        angles = self.flip_angle if self.flip_angles is None else np.asarray(self.flip_angles)
        return protocols.named_sequence(self.sequence_type, self.tr, self.te, angles,
                                        self.repetitions, pulse, self.ti)


SEQUENCE_DEFAULTS = {
    "bSSFP": {"tr": 4.5e-3, "te": 2.25e-3, "flip_angle": math.radians(45.0), "rf_duration": 0.9e-3,
              "bwtp": 3.5},
    "FLASH": {"tr": 3e-3, "te": 1.5e-3, "flip_angle": math.radians(6.0), "rf_duration": 0.6e-3,
              "bwtp": 2.0},
}
"""Default timing of the two families [s, rad]: the thesis's IR-bSSFP and the radial IR-FLASH
of BART's ``moba`` examples (TR 3 ms, TE 1.5 ms, 6°, 0.6 ms sinc of bwtp 2)."""


@dataclass(frozen=True)
class LinearB1:
    """Relative B1 = 1 + gradient·x (x [m], gradient [1/m]): a transmit-field tilt across x."""

    gradient: float

    @property
    def __name__(self) -> str:  # recorded in the truth file's config (PhantomSpec.summary)
        return f"1 + {self.gradient:g}/m * x"

    def __call__(self, x, y):
        x, _ = np.broadcast_arrays(np.asarray(x, dtype=float), np.asarray(y, dtype=float))
        return 1.0 + self.gradient * x


@dataclass(frozen=True, eq=False)
class CoilSeries:
    """Coil sensitivities as low-order Fourier series c_j(x̃) = Σ_n a_jn exp(+2πi f_jn·x̃/N)."""

    frequencies: np.ndarray
    """(n_coils, n_terms, 2): (fx, fy) of each term [cycles per FOV]."""
    coefficients: np.ndarray
    """(n_coils, n_terms) complex: a_jn [a.u.]."""

    def __post_init__(self):
        frequencies = np.array(self.frequencies, dtype=float)
        coefficients = np.array(self.coefficients, dtype=complex)
        if frequencies.ndim != 3 or frequencies.shape[2] != 2 or coefficients.shape != frequencies.shape[:2]:
            raise InputError(f"coil series need frequencies (coils, terms, 2) and coefficients (coils, terms), "
                             f"got {frequencies.shape} and {coefficients.shape}")
        for array in (frequencies, coefficients):
            array.flags.writeable = False
        object.__setattr__(self, "frequencies", frequencies)
        object.__setattr__(self, "coefficients", coefficients)

    @property
    def n_coils(self) -> int:
        return self.coefficients.shape[0]

    @classmethod
    def surface(cls, n_coils: int, frequency: float = 0.5, gain: float = 0.5,
                twist: float = 0.25) -> "CoilSeries":
        """Coils around the object: coil j looks from φ_j = 2πj/n_coils, u = (cos φ_j, sin φ_j),
        v = u rotated by 90°, and

            c_j(x̃) = exp(iψ_j) [1 + gain·sin(2π f u·x̃/N) + i·twist·sin(2π f v·x̃/N)],

        ψ_j = 0.7·φ_j: magnitude 1 ± gain across the FOV towards the coil, a phase ramp across it.
        `frequency` f [cycles per FOV]."""
        if n_coils < 1:
            raise InputError(f"the phantom needs at least one coil, got {n_coils}")
        phi = 2 * np.pi * np.arange(n_coils) / n_coils
        u = np.stack([np.cos(phi), np.sin(phi)], axis=-1)
        v = np.stack([-np.sin(phi), np.cos(phi)], axis=-1)
        zero = np.zeros_like(u)
        frequencies = frequency * np.stack([zero, u, -u, v, -v], axis=1)
        terms = np.array([1.0, gain / 2j, -gain / 2j, twist / 2, -twist / 2])
        return cls(frequencies, np.exp(0.7j * phi)[:, None] * terms)

    def images(self, image_size: int) -> np.ndarray:
        """c_j at the pixel centres, complex (n_coils, N, N) indexed [j, iy, ix]."""
        x, y = pixel_coordinates(image_size)
        phase = self.frequencies[:, :, 0, None, None] * x + self.frequencies[:, :, 1, None, None] * y
        return np.einsum("jn,jnyx->jyx", self.coefficients, np.exp(2j * np.pi * phase / image_size))


@dataclass(frozen=True, kw_only=True)
class Background:
    """A centred disc of medium around the tubes (the tubes replace it where they are)."""

    radius: float
    """Radius [m]."""
    t1: float
    """T1 [s]."""
    t2: float
    """T2 [s]."""
    m0: float = 1.0
    """Equilibrium magnetisation [a.u.]."""

    def __post_init__(self):
        _positive_tuple((self.t1, self.t2), "background T1/T2")
        if not (self.radius > 0 and math.isfinite(self.m0)):
            raise InputError(f"the background needs a positive radius and a finite M0, got {self!r}")


@dataclass(frozen=True, kw_only=True)
class PhantomSpec:
    """Everything that defines a phantom data set; validated on construction (InputError)."""

    image_size: int = 32
    """N: the image is N × N pixels [1]."""
    fov: float = 0.2
    """Field of view, both axes [m]."""
    t1: tuple[float, ...] = THESIS_T1
    """T1 of each tube [s], row by row from the top left (label 1, 2, …)."""
    t2: tuple[float, ...] = THESIS_T2
    """T2 of each tube [s]."""
    m0: float | tuple[float, ...] = 1.0
    """Equilibrium magnetisation of each tube (or one value for all) [a.u.]."""
    tube_radius: float = 0.0174
    """Tube radius [m] (2.8 px at N = 32, FOV 0.2 m; label and interior rasterise exactly as in
    the shared tubes24 truth at N = 24)."""
    tube_spacing: float = 0.045
    """Distance between neighbouring tube centres on the grid [m]."""
    background: Background | None = None
    """Medium around the tubes; None: nothing outside the tubes."""
    n_coils: int = 4
    """Number of receive coils [1]."""
    coils: CoilSeries | None = None
    """Coil model; None: CoilSeries.surface(n_coils)."""
    noise: float = 0.01
    """Noise standard deviation relative to the RMS of the noiseless data [1]."""
    trajectory: str = "radial-multi-inversion"
    """One of :data:`TRAJECTORIES`."""
    sequence: SequenceSpec = field(default_factory=SequenceSpec)
    """The IR-bSSFP protocol."""
    spokes: int | None = None
    """Inversion experiments = spokes (or Cartesian lines) per TR; None: N. Single-shot: 1."""
    samples: int | None = None
    """Samples per readout; None: 2N (2× oversampled) radial, N Cartesian."""
    tiny_golden_index: int = 7
    """N of the tiny golden angle π/(τ + N − 1) for single-shot [1]."""
    b1: B1Function | None = None
    """Relative B1 as a smooth function of position; None: 1 everywhere."""
    off_resonance: float | tuple[float, ...] = 0.0
    """Off-resonance Δf of each tube (or one value for all) [Hz]; the background is on
    resonance.  The truth's ``B0`` map holds it per pixel (``reconstruct --b0-map``)."""
    seed: int = 0
    """Seed of the noise generator when make_phantom gets no generator."""

    def __post_init__(self):
        t1, t2 = _positive_tuple(self.t1, "T1"), _positive_tuple(self.t2, "T2")
        if len(t1) != len(t2) or not t1:
            raise InputError(f"give one T2 per T1: got {len(t1)} T1 and {len(t2)} T2 values")
        m0 = np.broadcast_to(np.asarray(self.m0, dtype=float), (len(t1),)) if np.ndim(self.m0) == 0 \
            else np.asarray(self.m0, dtype=float)
        if m0.shape != (len(t1),) or not np.all(np.isfinite(m0)):
            raise InputError(f"give one finite M0 per tube ({len(t1)}) or a single value, got {self.m0!r}")
        object.__setattr__(self, "t1", t1)
        object.__setattr__(self, "t2", t2)
        object.__setattr__(self, "m0", tuple(float(value) for value in m0))
        offsets = np.asarray(self.off_resonance, dtype=float)
        offsets = np.broadcast_to(offsets, (len(t1),)) if offsets.ndim == 0 else offsets
        if offsets.shape != (len(t1),) or not np.all(np.isfinite(offsets)):
            raise InputError(f"give one finite off-resonance [Hz] per tube ({len(t1)}) or a "
                             f"single value, got {self.off_resonance!r}")
        object.__setattr__(self, "off_resonance", tuple(float(value) for value in offsets))
        coils = self.coils if self.coils is not None else CoilSeries.surface(self.n_coils)
        if coils.n_coils != self.n_coils:
            raise InputError(f"the coil model has {coils.n_coils} coils, but n_coils is {self.n_coils}")
        object.__setattr__(self, "coils", coils)
        _check_acquisition(self)
        _check_geometry(self)

    @property
    def n_tubes(self) -> int:
        return len(self.t1)

    @property
    def n_spokes(self) -> int:
        """Spokes (radial) or phase-encode lines (Cartesian) per TR."""
        if self.trajectory == "radial-single-shot":
            return 1
        return self.image_size if self.spokes is None else self.spokes

    @property
    def n_samples(self) -> int:
        if self.samples is not None:
            return self.samples
        return self.image_size if self.trajectory == "cartesian" else 2 * self.image_size

    def tube_centres(self) -> np.ndarray:
        """(n_tubes, 2) tube centres (x, y) [m]: a centred grid of ⌈√n⌉ columns, row by row."""
        columns = math.ceil(math.sqrt(self.n_tubes))
        rows = math.ceil(self.n_tubes / columns)
        row, column = np.divmod(np.arange(self.n_tubes), columns)
        return np.stack([(column - (columns - 1) / 2), (row - (rows - 1) / 2)], axis=-1) * self.tube_spacing

    def summary(self) -> dict:
        """The spec as JSON-ready values (SI units), for file attributes."""
        return {
            "image_size": self.image_size, "fov_m": self.fov, "t1_s": list(self.t1),
            "t2_s": list(self.t2), "m0": list(self.m0), "tube_radius_m": self.tube_radius,
            "tube_spacing_m": self.tube_spacing, "tube_centres_m": self.tube_centres().tolist(),
            "background": None if self.background is None else vars(self.background),
            "n_coils": self.n_coils, "coil_frequencies_cycles_per_fov": self.coils.frequencies.tolist(),
            "coil_coefficients_real": self.coils.coefficients.real.tolist(),
            "coil_coefficients_imag": self.coils.coefficients.imag.tolist(),
            "noise_relative_to_rms": self.noise, "trajectory": self.trajectory,
            "spokes": self.n_spokes, "samples": self.n_samples,
            "tiny_golden_index": self.tiny_golden_index, "seed": self.seed,
            "b1": None if self.b1 is None else getattr(self.b1, "__name__", "function"),
            "off_resonance_hz": list(self.off_resonance),
            **{f"sequence_{name}": value for name, value in vars(self.sequence).items()},
        }


def _positive_tuple(values, name: str) -> tuple[float, ...]:
    array = np.atleast_1d(np.asarray(values, dtype=float))
    if array.ndim != 1 or not np.all(np.isfinite(array)) or np.any(array <= 0):
        raise InputError(f"{name} values must be positive, finite seconds, got {values!r}")
    return tuple(float(value) for value in array)


def _check_acquisition(spec: PhantomSpec) -> None:
    n = spec.image_size
    whole = isinstance(n, (int, np.integer)) and not isinstance(n, bool)
    if not whole or not io.MIN_IMAGE_SIZE <= n <= io.MAX_IMAGE_SIZE:
        raise InputError(f"image size must be a whole number from {io.MIN_IMAGE_SIZE} to "
                         f"{io.MAX_IMAGE_SIZE}, got {n!r}")
    problems = [
        (not spec.fov > 0, f"the field of view must be positive metres, got {spec.fov!r}"),
        (spec.fov > io.MAX_FOV_M, f"the field of view {spec.fov:g} m exceeds {io.MAX_FOV_M:g} m; "
                                  f"is it in millimetres ({spec.fov / 1000:g} m)?"),
        (spec.trajectory not in TRAJECTORIES,
         f"unknown trajectory {spec.trajectory!r} (known: {', '.join(TRAJECTORIES)})"),
        (not 0 <= spec.noise < math.inf, f"noise must be a finite number >= 0, got {spec.noise!r}"),
        (spec.trajectory == "radial-single-shot" and spec.spokes not in (None, 1),
         f"single-shot acquires one spoke per TR, so spokes must be 1 or unset, got {spec.spokes}"),
        (spec.spokes is not None and spec.spokes < 1, f"spokes must be at least 1, got {spec.spokes}"),
        (spec.samples is not None and spec.samples < 2, f"samples must be at least 2, got {spec.samples}"),
        (spec.trajectory == "cartesian" and spec.n_spokes > n,
         f"a Cartesian phantom has at most {n} phase-encode lines, got {spec.n_spokes}"),
        (spec.tiny_golden_index < 1, f"the tiny golden angle index must be >= 1, got {spec.tiny_golden_index}"),
    ]
    for failed, message in problems:
        if failed:
            raise InputError(message)


def _check_geometry(spec: PhantomSpec) -> None:
    reach = np.abs(spec.tube_centres()).max() + spec.tube_radius
    if spec.tube_radius <= 0 or spec.tube_spacing < 2 * spec.tube_radius:
        raise InputError(f"tubes of radius {spec.tube_radius:g} m overlap at spacing {spec.tube_spacing:g} m")
    if reach >= spec.fov / 2:
        raise InputError(f"{spec.n_tubes} tubes reach {reach:g} m from the centre, outside the "
                         f"field of view ±{spec.fov / 2:g} m")
    farthest = np.hypot(*spec.tube_centres().T).max() + spec.tube_radius
    if spec.background is not None and spec.background.radius < farthest:
        raise InputError(f"the background disc (radius {spec.background.radius:g} m) must contain all tubes")
    if spec.background is not None and spec.background.radius >= spec.fov / 2:
        raise InputError(f"the background disc (radius {spec.background.radius:g} m) exceeds the field of view")


# --- analytic Fourier transforms ---------------------------------------------------------


def pixel_coordinates(image_size: int) -> tuple[np.ndarray, np.ndarray]:
    """(x̃, ỹ) [px] of the pixel centres, each (N, N) indexed [iy, ix]: x̃ = ix − N/2."""
    offsets = np.arange(image_size) - image_size / 2
    y, x = np.meshgrid(offsets, offsets, indexing="ij")
    return x, y


def disc_kspace(k: np.ndarray, centre: np.ndarray, radius: float, image_size: int) -> np.ndarray:
    """D(k) of a uniform disc (radius [px], centre (x̃, ỹ) [px]) at k (..., 2) [cycles per FOV].

    r·J1(2π r ρ)/ρ · exp(−2πi k·c/N), ρ = |k|/N, and π r² at ρ = 0 (module docstring).
    """
    k = np.asarray(k, dtype=float)
    rho = np.hypot(k[..., 0], k[..., 1]) / image_size
    safe = np.where(rho > 0, rho, 1.0)
    amplitude = np.where(rho > 0, radius * j1(2 * np.pi * radius * safe) / safe, np.pi * radius**2)
    return amplitude * np.exp(-2j * np.pi * (k @ np.asarray(centre, dtype=float)) / image_size)


def disc_coil_kspace(k: np.ndarray, centre: np.ndarray, radius: float, coils: CoilSeries,
                     image_size: int) -> np.ndarray:
    """Fourier transform of disc × c_j: Σ_n a_jn D(k − f_jn), complex (n_coils, *k.shape[:-1])."""
    k = np.asarray(k, dtype=float)
    n_coils, n_terms = coils.coefficients.shape
    shifted = k[None, None] - coils.frequencies.reshape((n_coils, n_terms) + (1,) * (k.ndim - 1) + (2,))
    return np.einsum("jn,jn...->j...", coils.coefficients, disc_kspace(shifted, centre, radius, image_size))


def _bessel_quotient(n: int, rho: np.ndarray) -> np.ndarray:
    """F_n(ρ) = (−1)^n J_{n+1}(ρ)/ρ^{n+1} = ((1/ρ) d/dρ)^n [J1(ρ)/ρ], its limit at ρ = 0."""
    nu = n + 1
    small = rho < 1e-6
    safe = np.where(small, 1.0, rho)
    limit = 1.0 / (2.0**nu * math.factorial(nu))
    series = limit * (1.0 - rho**2 / (4.0 * (nu + 1)))
    return (-1.0) ** n * np.where(small, series, jv(nu, safe) / safe**nu)


def _derivative_terms(a: int, b: int) -> dict:
    """∂_x^a ∂_y^b of f(|s|) as {(p, q, n): c}: Σ c·s_x^p·s_y^q·(Dⁿf)(|s|), D = (1/ρ) d/dρ
    (∂_x g(|s|) = s_x·(Dg)(|s|))."""
    terms = {(0, 0, 0): 1.0}
    for axis, count in ((0, a), (1, b)):
        for _ in range(count):
            new = {}
            for (p, q, n), c in terms.items():
                power = (p, q)[axis]
                if power:
                    key = (p - 1, q, n) if axis == 0 else (p, q - 1, n)
                    new[key] = new.get(key, 0.0) + c * power
                key = (p + 1, q, n + 1) if axis == 0 else (p, q + 1, n + 1)
                new[key] = new.get(key, 0.0) + c
            terms = new
    return terms


def _centred_moments(s: np.ndarray, radius: float, powers) -> np.ndarray:
    """r²·i^{a+b}·∂_x^a ∂_y^b H(s) for each (a, b), s = 2π r k/N (..., 2): the transforms of
    u^a·v^b × a disc centred at 0 (real-valued up to the factor i^{a+b})."""
    rho = np.hypot(s[..., 0], s[..., 1])
    quotients, out = {}, []
    for a, b in powers:
        total = np.zeros(s.shape[:-1])
        for (p, q, n), c in _derivative_terms(a, b).items():
            if n not in quotients:
                quotients[n] = _bessel_quotient(n, rho)
            total = total + c * s[..., 0] ** p * s[..., 1] ** q * quotients[n]
        out.append((1j) ** (a + b) * 2 * np.pi * radius**2 * total)
    return np.stack(out)


class DiscMoments:
    """Transforms of u^a·v^b × disc × c_j at fixed k (..., 2) [cycles per FOV] for many discs,
    u = (x̃ − c_x)/r, v = (ỹ − c_y)/r: with s = 2π r k/N, r²·e^{−2πi k·c/N}·i^{a+b}·∂_x^a ∂_y^b
    H(s), H(s) = 2π J1(|s|)/|s| the unit disc's transform, the derivatives exact through the
    Bessel recurrence ((0, 0) is :func:`disc_kspace`); coil terms shift k as in
    :func:`disc_coil_kspace`.  The centred part depends only on the radius and is computed
    once per radius (the Bessel functions are the cost)."""

    def __init__(self, k: np.ndarray, coils: CoilSeries, image_size: int):
        k = np.asarray(k, dtype=float)
        n_coils, n_terms = coils.coefficients.shape
        self.coils, self.image_size = coils, image_size
        #: k − f_jn per coil term, (n_coils, n_terms, *k.shape[:-1], 2)
        self.shifted = k[None, None] - coils.frequencies.reshape(
            (n_coils, n_terms) + (1,) * (k.ndim - 1) + (2,))
        self._centred = {}

    def _own(self, centre, radius: float, powers) -> dict:
        missing = [power for power in powers if (radius, power) not in self._centred]
        if missing:
            values = _centred_moments(2 * np.pi * radius * self.shifted / self.image_size,
                                      radius, missing)
            self._centred.update({(radius, power): value for power, value in zip(missing, values)})
        phase = np.exp(-2j * np.pi * (self.shifted @ np.asarray(centre, dtype=float)) / self.image_size)
        weighted = self.coils.coefficients.reshape(phase.shape[:2] + (1,) * (phase.ndim - 2)) * phase
        return {power: np.sum(weighted * self._centred[radius, power], axis=1) for power in powers}

    def spectra(self, centre, radius: float, powers, frame: tuple | None = None) -> np.ndarray:
        """(len(powers), n_coils, *k.shape[:-1]); u, v = (x̃ − C)/R with (C, R) = `frame`
        (centre [px], radius [px]), the disc's own centre and radius by default.  A foreign
        frame expands binomially, u_F = (c − C)/R + (r/R)·u."""
        powers = [tuple(power) for power in powers]
        radius = float(radius)
        if frame is None:
            own = self._own(centre, radius, powers)
            return np.stack([own[power] for power in powers])
        needed = sorted({(i, j) for a, b in powers for i in range(a + 1) for j in range(b + 1)})
        own = self._own(centre, radius, needed)
        offset = (np.asarray(centre, dtype=float) - np.asarray(frame[0], dtype=float)) / frame[1]
        ratio = radius / frame[1]
        out = []
        for a, b in powers:
            total = 0
            for i in range(a + 1):
                for j in range(b + 1):
                    factor = (math.comb(a, i) * math.comb(b, j) * offset[0] ** (a - i)
                              * offset[1] ** (b - j) * ratio ** (i + j))
                    total = total + factor * own[i, j]
            out.append(total)
        return np.stack(out)


# --- acquisition scheme ------------------------------------------------------------------


@dataclass(frozen=True)
class _Schedule:
    """Distinct readouts (k positions) and, per acquisition, its indices and readout."""

    kspace: np.ndarray  # (n_readouts, n_samples, 2) [cycles per FOV]
    readout: np.ndarray  # (n_acquisitions,) index into kspace
    repetition: np.ndarray
    inversion: np.ndarray
    spoke: np.ndarray


def _schedule(spec: PhantomSpec) -> _Schedule:
    """Order: inversion experiment, then TR (single-shot: TR)."""
    n, repetitions, spokes = spec.image_size, spec.sequence.repetitions, spec.n_spokes
    if spec.trajectory == "radial-single-shot":
        angles = tiny_golden_angles(repetitions, spec.tiny_golden_index)
        zeros = np.zeros(repetitions, np.int64)
        return _Schedule(radial_trajectory(angles, spec.n_samples, n), np.arange(repetitions),
                         np.arange(repetitions), zeros, zeros)
    inversion = np.repeat(np.arange(spokes), repetitions)
    repetition = np.tile(np.arange(repetitions), spokes)
    if spec.trajectory == "radial-multi-inversion":
        return _Schedule(radial_trajectory(aligned_angles(spokes), spec.n_samples, n), inversion,
                         repetition, inversion, inversion)
    lines = np.arange(spokes) + n // 2 - spokes // 2  # centred lines, line ⌊N/2⌋ at k_y = 0
    samples = spec.n_samples  # sample ⌊L/2⌋ at k_x = 0, as a scanner's center_sample
    kx = np.broadcast_to(kspace_coordinates(samples) * (n / samples), (spokes, samples))
    ky = np.broadcast_to(kspace_coordinates(n)[lines][:, None], (spokes, samples))
    return _Schedule(np.stack([kx, ky], axis=-1), inversion, repetition, inversion, lines[inversion])


# --- signals, data, truth ----------------------------------------------------------------


def engine_signals(sequence: SequenceSpec) -> SignalFunction:
    """signal_fn from blochmap's own Bloch engine (solver.simulate) for `sequence`."""
    compiled = sequence.sequence()

    def signals(t1, t2, b1, off_resonance=0.0):
        return simulate(compiled, Tissue.from_times(t1, t2, 1.0, b1, off_resonance)).signal

    return signals


def exact_signals(sequence: SequenceSpec, steps: int = 1000) -> SignalFunction:
    """signal_fn by exact matrix exponentials, independent of the engine (CVODE, propagator
    reuse): in homogeneous form x = (Mx, My, Mz, 1), dx/dt = A·x, every free precession is
    expm(A·τ), every sinc pulse the product of `steps` piecewise-constant expm's (midpoint
    samples of the envelope, normalised by its quadrature integral), inversion and spoiling the
    ideal diagonal maps (docs/physics.md).  Only the block timing comes from the solver's
    sequence builder.  Cost: one distinct pulse per flip angle and phase, then 4×4 products."""
    compiled = sequence.sequence()

    def signals(t1, t2, b1, off_resonance=0.0):
        values = np.broadcast_arrays(*map(np.atleast_1d, (t1, t2, b1, off_resonance)))
        return np.stack([_exact_tube(compiled, 1 / a, 1 / b, c, steps, w)
                         for a, b, c, w in zip(*values)])

    return signals


def _bloch_generator(r1: float, r2: float, wx=0.0, wy=0.0, wz=0.0) -> np.ndarray:
    """A of dx/dt = A·x, (..., 4, 4) for RF field components wx, wy and the off-resonance wz
    [rad/s] (dM/dt = M × Ω, docs/physics.md)."""
    wx, wy = np.broadcast_arrays(np.atleast_1d(np.asarray(wx, float)), np.atleast_1d(np.asarray(wy, float)))
    a = np.zeros(wx.shape + (4, 4))
    a[..., 0, 0] = a[..., 1, 1] = -r2
    a[..., 0, 1], a[..., 1, 0] = wz, -wz
    a[..., 0, 2], a[..., 2, 0] = -wy, wy
    a[..., 1, 2], a[..., 2, 1] = wx, -wx
    a[..., 2, 2], a[..., 2, 3] = -r1, r1
    return a


def _exact_pulse(block, r1, r2, b1, steps, wz=0.0) -> np.ndarray:
    from scipy.integrate import quad
    from scipy.linalg import expm

    shape, phase = block.shape, block.phase
    if shape.duration == 0:
        a = _bloch_generator(0.0, 0.0, b1 * block.flip_angle * np.cos(phase), b1 * block.flip_angle * np.sin(phase))
        return expm(a[0])
    t0, lobes = shape.duration / shape.bwtp, shape.bwtp / 2

    def envelope(t):
        if shape.kind == "hard":
            return np.ones_like(np.asarray(t, float))
        tc = np.asarray(t, float) - shape.duration / 2
        return ((1 - shape.window) + shape.window * np.cos(np.pi * tc / (lobes * t0))) * np.sinc(tc / t0)

    area = quad(envelope, 0.0, shape.duration, limit=500, epsabs=0.0, epsrel=1e-13)[0]
    dt = shape.duration / steps
    omega = b1 * block.flip_angle * envelope((np.arange(steps) + 0.5) * dt) / area
    total = np.eye(4)
    for factor in expm(_bloch_generator(r1, r2, omega * np.cos(phase), omega * np.sin(phase), wz) * dt):
        total = factor @ total
    return total


def _exact_tube(compiled, r1: float, r2: float, b1: float, steps: int, wz: float = 0.0) -> np.ndarray:
    """Mx + i·My at every readout of one tube (M0 = 1, off-resonance wz [rad/s]) by exact
    propagation (exact_signals)."""
    from scipy.linalg import expm

    from blochmap.solver.sequence import Inversion, Readout, RFPulse, Spoiler

    fixed = {Inversion: np.diag([1.0, -1.0, -1.0, 1.0]), Spoiler: np.diag([0.0, 0.0, 1.0, 1.0])}
    cache, out, state = {}, [], np.array([0.0, 0.0, 1.0, 1.0])
    for block in compiled.blocks:
        if isinstance(block, Readout):
            out.append(state[0] + 1j * state[1])
            continue
        if type(block) in fixed:
            state = fixed[type(block)] @ state
            continue
        if block not in cache:
            cache[block] = (_exact_pulse(block, r1, r2, b1, steps, wz) if isinstance(block, RFPulse)
                            else expm(_bloch_generator(r1, r2, wz=wz)[0] * block.time))
        state = cache[block] @ state
    return np.array(out)


SIGNAL_PATHS = {"engine": engine_signals, "exact": exact_signals}
"""How ``blochmap phantom --signals`` computes the tube signals: blochmap's Bloch engine or
exact matrix exponentials (an independent path, no inverse crime with the reconstruction)."""


def _objects(spec: PhantomSpec) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(centres (n, 2) [px], radii (n,) [px], M0 (n,)) of the tubes, then the background disc."""
    scale = spec.image_size / spec.fov
    centres = spec.tube_centres() * scale
    radii = np.full(spec.n_tubes, spec.tube_radius * scale)
    m0 = np.asarray(spec.m0)
    if spec.background is not None:
        centres = np.vstack([centres, [[0.0, 0.0]]])
        radii = np.append(radii, spec.background.radius * scale)
        m0 = np.append(m0, spec.background.m0)
    return centres, radii, m0


def _relaxation(spec: PhantomSpec) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """T1, T2 [s] and the off-resonance Δω [rad/s] of the tubes, then the background (Δω 0)."""
    t1, t2 = np.asarray(spec.t1), np.asarray(spec.t2)
    omega = 2 * np.pi * np.asarray(spec.off_resonance)
    if spec.background is not None:
        t1, t2 = np.append(t1, spec.background.t1), np.append(t2, spec.background.t2)
        omega = np.append(omega, 0.0)
    return t1, t2, omega


def _b1_values(spec: PhantomSpec, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Relative B1 at positions (x, y) [m]."""
    if spec.b1 is None:
        return np.ones(np.shape(x))
    return np.broadcast_to(np.asarray(spec.b1(x, y), dtype=float), np.shape(x))


B1_NODES = 5
"""Chebyshev nodes per axis across a disc at which its signal is simulated when B1 varies within
it; the signal is then a polynomial of degree B1_NODES − 1 in x and y across the disc."""


@dataclass(frozen=True)
class _ObjectSignals:
    """Signals of every object (tubes, then the background) as polynomials across its disc:
    s(x̃, ỹ, TR) = Σ_m coefficients[·, m, TR]·u^a_m·v^b_m, u, v = (x̃ − c)/r."""

    powers: list  # [(a, b), ...]; [(0, 0)] when every object is uniform
    coefficients: np.ndarray  # (n_objects, n_powers, n_TR) complex
    centre: np.ndarray  # (n_objects, n_TR): the signal at each disc's centre


def _object_signals(spec: PhantomSpec, signal_fn: SignalFunction) -> _ObjectSignals:
    """Simulate the objects: one signal per object when B1 is uniform across it, else the signals
    at B1_NODES² Chebyshev nodes of its bounding square (each distinct B1 once), interpolated."""
    centres, radii, _ = _objects(spec)
    t1, t2, omega = _relaxation(spec)
    pixel = spec.fov / spec.image_size
    nodes = np.cos((2 * np.arange(B1_NODES) + 1) * np.pi / (2 * B1_NODES))
    nodes[B1_NODES // 2] = 0.0  # the centre (odd B1_NODES)
    x = (centres[:, 0, None, None] + radii[:, None, None] * nodes[None, :, None]) * pixel
    y = (centres[:, 1, None, None] + radii[:, None, None] * nodes[None, None, :]) * pixel
    b1 = _b1_values(spec, *np.broadcast_arrays(x, y))  # (objects, node u, node v)
    if spec.b1 is None or np.all(np.ptp(b1.reshape(len(radii), -1), axis=1) == 0):
        signals = _checked(_signals_of(signal_fn, t1, t2, b1[:, 0, 0], omega), spec, t1.size)
        return _ObjectSignals([(0, 0)], signals[:, None], signals)
    objects = np.broadcast_to(np.arange(len(radii))[:, None, None], b1.shape)
    pairs, inverse = np.unique(np.stack([objects.ravel(), b1.ravel()]), axis=1, return_inverse=True)
    index = pairs[0].astype(int)
    unique = _checked(_signals_of(signal_fn, t1[index], t2[index], pairs[1], omega[index]), spec,
                      index.size)
    at_nodes = unique[inverse.reshape(b1.shape)]  # (objects, P, P, TR)
    solve = np.linalg.inv(nodes[:, None] ** np.arange(B1_NODES)[None, :])  # monomials from values
    coefficients = np.einsum("ai,bj,oijt->oabt", solve, solve, at_nodes)
    size = np.abs(coefficients).max(axis=(0, 3))
    keep = np.argwhere(size > 1e-10 * size.max())  # e.g. B1 varying along x only: no v terms
    return _ObjectSignals([tuple(int(v) for v in pair) for pair in keep],
                          coefficients[:, keep[:, 0], keep[:, 1]],
                          at_nodes[:, B1_NODES // 2, B1_NODES // 2])


def _signals_of(signal_fn: SignalFunction, t1, t2, b1, omega) -> np.ndarray:
    """``signal_fn`` at these points, given the off-resonance only where there is one (a
    signal function of (t1, t2, b1) serves every phantom on resonance)."""
    return signal_fn(t1, t2, b1, omega) if np.any(omega) else signal_fn(t1, t2, b1)


def _checked(signals, spec: PhantomSpec, count: int) -> np.ndarray:
    signals = np.asarray(signals, dtype=complex)
    expected = (count, spec.sequence.repetitions)
    if signals.shape != expected:
        raise ValueError(f"signal_fn returned shape {signals.shape}, expected {expected}")
    return signals


def _object_kspace(spec: PhantomSpec, readouts: np.ndarray, powers) -> np.ndarray:
    """Disc × coil × u^a v^b spectra (n_objects, n_powers, n_coils, n_readouts, n_samples); the
    background disc with the tubes cut out (in its own u, v), so that objects add up without
    overlap."""
    centres, radii, _ = _objects(spec)
    moments = DiscMoments(readouts, spec.coils, spec.image_size)
    spectra = np.stack([moments.spectra(centre, radius, powers)
                        for centre, radius in zip(centres, radii)])
    if spec.background is not None:
        frame = (centres[-1], radii[-1])
        for centre, radius in zip(centres[:-1], radii[:-1]):
            spectra[-1] -= moments.spectra(centre, radius, powers, frame)
    return spectra


def make_phantom(spec: PhantomSpec, rng: np.random.Generator | None = None,
                 signal_fn: SignalFunction | None = None) -> tuple[io.RawData, dict]:
    """Raw data and truth of the phantom `spec` (module docstring for the model).

    `rng` draws the noise (default: numpy's generator seeded with spec.seed); `signal_fn`
    gives the signals (default: engine_signals(spec.sequence)). B1 follows the B1 function
    within every tube (and the background): where it varies across a disc, the disc's signal
    is simulated at B1_NODES² points and enters k-space as a polynomial in x and y, whose
    moments over the disc have exact transforms (:class:`DiscMoments`).
    Returns (RawData, truth) with truth as :func:`truth_maps`.
    """
    rng = np.random.default_rng(spec.seed) if rng is None else rng
    signal_fn = engine_signals(spec.sequence) if signal_fn is None else signal_fn
    _, _, m0 = _objects(spec)
    objects = _object_signals(spec, signal_fn)
    schedule = _schedule(spec)
    weights = m0[:, None, None] * objects.coefficients  # (objects, powers, TR)
    kspace = np.empty((schedule.readout.size, spec.n_coils, spec.n_samples), complex)
    n_readouts = schedule.kspace.shape[0]
    per_readout = weights.shape[0] * weights.shape[1] * spec.n_coils * spec.n_samples * 16
    # spectra of ≤ 64 MB at a time (the centred moments per radius and the Bessel terms of the
    # chunk come on top: ≈ 200 MB peak at 32² with a B1 gradient and a background)
    chunk = max(1, int(64e6 // per_readout))
    order = np.argsort(schedule.readout, kind="stable")
    bounds = np.searchsorted(schedule.readout[order], np.arange(n_readouts + 1))
    for start in range(0, n_readouts, chunk):
        spectra = _object_kspace(spec, schedule.kspace[start:start + chunk], objects.powers)
        for readout in range(start, min(start + chunk, n_readouts)):
            chosen = order[bounds[readout]:bounds[readout + 1]]
            kspace[chosen] = np.einsum("opa,opcs->acs", weights[:, :, schedule.repetition[chosen]],
                                       spectra[:, :, :, readout - start])
    # the receiver follows the RF phase, as on a scanner (receiver_phase "rf")
    kspace *= np.exp(-1j * spec.sequence.sequence().receiver_phases())[schedule.repetition, None, None]
    kspace += noise(kspace, spec.noise, rng)
    radial = spec.trajectory != "cartesian"
    raw = io.RawData(
        kspace=kspace.astype(np.complex64),
        trajectory=schedule.kspace[schedule.readout].astype(np.float32) if radial else None,
        repetition=schedule.repetition, inversion=schedule.inversion, spoke=schedule.spoke,
        image_shape=(spec.image_size, spec.image_size), fov=(spec.fov, spec.fov),
        protocol=spec.sequence.protocol("radial" if radial else "cartesian"), source="phantom")
    return raw, truth_maps(spec, objects.centre)


SLICE_THICKNESS = 5e-3
"""Slice thickness and spacing [m] of a multi-slice phantom (also recorded in its geometry)."""


def make_slices(spec: PhantomSpec, n_slices: int,
                signal_fn: SignalFunction | None = None) -> tuple[io.RawData, dict]:
    """A multi-slice phantom: `n_slices` copies of the object (ISMRMRD ``idx.slice`` 0 … n−1),
    each with its own noise (seed spec.seed + slice), slice centres :data:`SLICE_THICKNESS`
    apart along z (axial slices, read along x, phase along y). The truth is the one slice's."""
    if not isinstance(n_slices, int) or n_slices < 1:
        raise InputError(f"the number of slices must be a whole number >= 1, got {n_slices!r}")
    parts = [make_phantom(spec, np.random.default_rng(spec.seed + index), signal_fn)
             for index in range(n_slices)]
    raws = [raw for raw, _ in parts]
    geometry = tuple(io.SliceGeometry(position=(0.0, 0.0, (index - (n_slices - 1) / 2) * SLICE_THICKNESS),
                                      read_dir=(1.0, 0.0, 0.0), phase_dir=(0.0, 1.0, 0.0),
                                      slice_dir=(0.0, 0.0, 1.0), thickness=SLICE_THICKNESS)
                     for index in range(n_slices))
    arrays = {name: np.concatenate([getattr(raw, name) for raw in raws])
              for name in ("kspace", "repetition", "inversion", "spoke")}
    first = raws[0]
    arrays["trajectory"] = None if first.trajectory is None else np.concatenate([raw.trajectory for raw in raws])
    arrays["slice"] = np.repeat(np.arange(n_slices), first.n_acquisitions)
    raw = io.RawData(**arrays, image_shape=first.image_shape, fov=first.fov, protocol=first.protocol,
                     source="phantom", geometry=geometry)
    return raw, parts[0][1]


def noise(data: np.ndarray, level: float, rng: np.random.Generator) -> np.ndarray:
    """Complex Gaussian noise with E|n|² = (level · RMS(data))² (real and imaginary parts
    independent, each with standard deviation level · RMS / √2)."""
    sigma = level * np.sqrt(np.mean(np.abs(data) ** 2)) / np.sqrt(2)
    return sigma * (rng.standard_normal(data.shape) + 1j * rng.standard_normal(data.shape))


def truth_maps(spec: PhantomSpec, signals: np.ndarray) -> dict:
    """Rasterised truth (a pixel belongs to a disc if its centre lies inside it).

    T1, T2 [s] float32 (0 where there is nothing), M0 float32, label int16 (0 outside the
    tubes, 1…n_tubes), interior int16 (label of pixels ≥ INTERIOR_MARGIN px inside their tube,
    else 0), coils complex64 (n_coils, N, N) at the pixel centres, signals complex128
    (n_objects, n_TR) Mx + i·My with M0 = 1 at each disc's centre (tubes, then the background),
    B1 float32: the B1 function at the pixel centres (1 without one), B0 float32: the
    off-resonance Δf [Hz] (0 outside the tubes).
    """
    n = spec.image_size
    x, y = pixel_coordinates(n)
    centres, radii, m0 = _objects(spec)
    pixel = spec.fov / n
    maps = {"T1": np.zeros((n, n)), "T2": np.zeros((n, n)), "M0": np.zeros((n, n)),
            "B0": np.zeros((n, n)), "B1": _b1_values(spec, x * pixel, y * pixel).copy()}
    t1, t2, omega = _relaxation(spec)
    label, interior = np.zeros((n, n), np.int16), np.zeros((n, n), np.int16)
    background_first = list(range(spec.n_tubes, len(radii))) + list(range(spec.n_tubes))
    for index in background_first:  # the tubes replace the background
        distance = np.hypot(x - centres[index, 0], y - centres[index, 1])
        inside = distance < radii[index]
        for name, value in (("T1", t1), ("T2", t2), ("M0", m0), ("B0", omega / (2 * np.pi))):
            maps[name][inside] = value[index]
        if index < spec.n_tubes:
            label[inside] = index + 1
            interior[distance <= radii[index] - INTERIOR_MARGIN] = index + 1
    truth = {name: array.astype(np.float32) for name, array in maps.items()}
    truth.update(label=label, interior=interior, coils=spec.coils.images(n).astype(np.complex64),
                 signals=np.asarray(signals, dtype=np.complex128))
    return truth
