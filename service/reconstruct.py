"""The reconstruction pipeline: raw data file → validated inputs → IRGNM-FISTA → maps file.

Steps: read and validate (no heavy work before this passes), the receiver phase convention and
noise prewhitening (service/conditioning.py), organise acquisitions into frames, SVD coil
compression, Fourier operator and normalisation, support mask and data scaling from a
quick gridding, the Bloch setup from the protocol, the Bloch model-based problem, IRGNM, and
the maps (T1, T2 [s], M0, coils, B1) written atomically.
"""
from __future__ import annotations

import sys
import time
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from blochmap.service.conditioning import decide_receiver_phase, prewhiten, with_receiver_phase
from blochmap.service.config import ReconConfig
from blochmap.service.errors import InputError
from blochmap.solver import protocols
from blochmap.solver.bloch_model import BlochSetup, BlochSignalModel, binning_matrix, simulate_frames
from blochmap.solver.coils import SobolevWeighting, root_sum_of_squares, svd_coil_compression
from blochmap.solver.fourier import NUFFT, CartesianFFT, ToeplitzNormal
from blochmap.solver.operators import LinearOperator
from blochmap.solver.moba import DEFAULT_INITIAL, MapLayout, MobaProblem, RegularizationSettings
from blochmap.solver.optimize import IrgnmSettings, irgnm, largest_eigenvalue
from blochmap.solver.parameters import Param
from blochmap.solver.pulses import PulseShape
from blochmap.solver.slice_profile import SliceProfile
from blochmap.solver.trajectory import grid_frames


@dataclass(frozen=True)
class Frames:
    """Acquisitions organised per frame.

    data: (F, C, S) complex; trajectory: (F, S, 2) [cycles/FOV] or None (Cartesian);
    mask: (F, 1, ny, nx) Cartesian sampling mask or None; frame_of_tr: (n_TR,) frame per TR
    (−1 unused); spokes: spokes per frame; samples: samples per spoke.
    """

    data: np.ndarray
    trajectory: np.ndarray | None
    mask: np.ndarray | None
    frame_of_tr: np.ndarray
    spokes: int
    samples: int


def sequence_of(raw):
    """The IR-bSSFP sequence described by the protocol of ``raw``."""
    p = raw.protocol
    pulse = PulseShape("sinc", p.rf_duration, p.bwtp, p.rf_window)
    angles = np.radians(p.flip_angles()) if p.variable_flip_angles else np.radians(p.flip_angle_deg)
    return protocols.ir_bssfp(p.tr, p.te, angles, p.n_repetitions, pulse)


def receiver_phases(raw) -> np.ndarray:
    """RF phase of every TR (0, π, 0, … for IR-bSSFP), used to demodulate the data."""
    return sequence_of(raw).receiver_phases()


def organise_frames(raw, config: ReconConfig) -> Frames:
    """Group acquisitions into frames; data of receiver phase "fixed" are demodulated with the
    RF phase of their TR ("rf" data arrive demodulated; "auto" is decided from the data,
    service/conditioning.py).

    Single shot (one spoke per TR): ``spokes_per_frame`` consecutive TRs form a frame and the
    model averages their signals.  Multi-inversion (every TR sees all spokes): ``trs_per_frame``
    consecutive TRs form a frame; the repeated acquisitions of each spoke in a frame are
    averaged, which is exact for the frame-averaged signal model (the model is linear in the
    signal) and divides the work per iteration by ``trs_per_frame``.
    """
    repetition = raw.repetition
    n_tr = raw.protocol.n_repetitions
    per_tr = np.bincount(repetition, minlength=n_tr)
    multi = per_tr.max() > 1
    tr_per_frame = config.trs_per_frame if multi else config.spokes_per_frame
    n_frames = n_tr // tr_per_frame
    if n_frames < 1:
        raise InputError(f"{raw.source}: {n_tr} TRs cannot fill one frame of {tr_per_frame} TRs")
    frame_of_tr = np.arange(n_tr) // tr_per_frame
    frame_of_tr[frame_of_tr >= n_frames] = -1
    frame = frame_of_tr[repetition]
    phases = receiver_phases(raw)
    kspace = raw.kspace
    if decide_receiver_phase(raw, phases).convention == "fixed":
        kspace = raw.kspace * np.exp(-1j * phases)[repetition, None, None]
    used = frame >= 0
    # one group per (frame, spoke); single shot: every acquisition is its own spoke
    spoke_key = (raw.inversion * (raw.spoke.max() + 1) + raw.spoke) if multi else repetition
    groups, group_of = np.unique(np.stack([frame[used], spoke_key[used]]), axis=1,
                                 return_inverse=True)
    counts = np.bincount(group_of)
    if np.any(counts != counts[0]):
        raise InputError(f"{raw.source}: spokes repeat unevenly within frames "
                         f"({sorted(set(counts))} acquisitions per spoke and frame)")
    averaged = np.zeros((groups.shape[1], raw.n_coils, raw.n_samples), complex)
    np.add.at(averaged, group_of, kspace[used])
    averaged /= counts[0]
    first = np.zeros(groups.shape[1], int)
    first[group_of[::-1]] = np.flatnonzero(used)[::-1]
    per_frame = np.bincount(groups[0], minlength=n_frames)
    if np.any(per_frame != per_frame[0]) or per_frame[0] == 0:
        raise InputError(f"{raw.source}: frames have unequal numbers of spokes "
                         f"{sorted(set(per_frame))}")
    spokes = int(per_frame[0])
    data = np.moveaxis(averaged.reshape(n_frames, spokes, raw.n_coils, raw.n_samples), 2, 1)
    if raw.trajectory is None:
        return _cartesian_frames(raw, first, data, frame_of_tr, n_frames, spokes)
    trajectory = raw.trajectory[first].reshape(n_frames, spokes * raw.n_samples, 2)
    return Frames(data.reshape(n_frames, raw.n_coils, -1), trajectory.astype(float), None,
                  frame_of_tr, spokes, raw.n_samples)


def _cartesian_frames(raw, order, data, frame_of_tr, n_frames, spokes) -> Frames:
    ny, nx = raw.image_shape
    if raw.n_samples != nx:
        raise InputError(f"{raw.source}: Cartesian readouts have {raw.n_samples} samples, "
                         f"expected {nx} (no oversampling)")
    lines = raw.spoke[order].reshape(n_frames, spokes)
    grid = np.zeros((n_frames, raw.n_coils, ny, nx), complex)
    mask = np.zeros((n_frames, 1, ny, nx))
    frames = np.arange(n_frames)[:, None]
    grid[frames, :, lines] = np.moveaxis(data, 1, 2)
    mask[frames, 0, lines] = 1.0
    return Frames(grid, None, mask, frame_of_tr, spokes, raw.n_samples)


def compress_coils(frames: Frames, config: ReconConfig, log) -> Frames:
    """SVD coil compression to ``virtual_coils`` when there are more physical coils."""
    n_coils = frames.data.shape[1]
    if n_coils <= config.virtual_coils:
        return frames
    compression = svd_coil_compression(frames.data, config.virtual_coils, coil_axis=1)
    log(f"coil compression {n_coils} → {config.virtual_coils} virtual coils, "
        f"{100 * compression.energy_retained:.2f}% energy kept")
    return Frames(compression.data, frames.trajectory, frames.mask, frames.frame_of_tr,
                  frames.spokes, frames.samples)


def fourier_operator(frames: Frames, image_shape, taper: float = 1.0):
    """NUFFT (radial) or masked FFT (Cartesian) from (F, C, ny, nx) images to the data.

    ``taper`` < 1 weights the radial data term with a Hann roll-off from taper·k_max to k_max
    (k-space edge filter): the outermost k-space, where a pixel model cannot follow sub-pixel
    edges, counts less.
    """
    n_frames, n_coils = frames.data.shape[:2]
    shape = (n_frames, n_coils, *image_shape)
    if frames.trajectory is None:
        return CartesianFFT(shape, frames.mask)
    nufft = NUFFT(frames.trajectory, shape)
    if taper >= 1.0:
        return nufft
    return WeightedNUFFT(nufft, edge_weights(frames.trajectory, image_shape, taper))


def edge_weights(trajectory: np.ndarray, image_shape, taper: float) -> np.ndarray:
    """w(k) = 1 inside taper·k_max, Hann roll-off to 0 at k_max = N/2 (cycles/FOV)."""
    k_max = min(image_shape) / 2
    radius = np.linalg.norm(trajectory, axis=-1) / k_max
    ramp = np.clip((radius - taper) / (1 - taper), 0, 1)
    return np.cos(np.pi / 2 * ramp) ** 2


def fourier_normalisation(frames: Frames, image_shape, rng) -> float:
    """c_F = 1/sqrt(λ_max(FᴴF)) of the first frame (one coil)."""
    one = (1, 1, *image_shape)
    if frames.trajectory is None:
        operator = CartesianFFT(one, frames.mask[:1])
    else:
        operator = NUFFT(frames.trajectory[:1], one)
    normal = operator.normal()
    return 1.0 / np.sqrt(largest_eigenvalue(normal, one, 30, rng))


def gridded_magnitude(frames: Frames, image_shape) -> np.ndarray:
    """Coil-combined magnitude (ny, nx) of the second half of the frames gridded together.

    All spokes of those frames form one well-sampled k-space (the demodulated signal does not
    change sign after the inversion's zero crossing), good enough for a mask and data scaling.
    """
    ny, nx = image_shape
    late = slice(frames.data.shape[0] // 2, None)
    if frames.trajectory is None:
        images = CartesianFFT(frames.data[late].shape, frames.mask[late]).adjoint(
            frames.data[late]) / (ny * nx)
        return np.mean(root_sum_of_squares(images, coil_axis=1), axis=0)
    n_coils = frames.data.shape[1]
    data = np.moveaxis(frames.data[late], 1, 0).reshape(1, n_coils, -1, frames.samples)
    trajectory = frames.trajectory[late].reshape(1, -1, frames.samples, 2)
    return grid_frames(data, trajectory, image_shape, combine_coils=True)[0]


def support_mask(magnitude: np.ndarray, threshold: float) -> np.ndarray:
    """Voxels worth simulating: gridded magnitude above threshold × 99th percentile, dilated."""
    level = np.percentile(magnitude, 99)
    mask = magnitude > threshold * level
    return ndimage.binary_dilation(mask, iterations=1)


def bloch_setup(raw, frames: Frames, config: ReconConfig) -> BlochSetup:
    """The IR-bSSFP sequence of the protocol, frame binning and the slice-profile model."""
    sequence = sequence_of(raw)
    pulse = next(b.shape for b in sequence.blocks if hasattr(b, "shape"))
    n_frames = int(frames.frame_of_tr.max()) + 1
    if config.slice_spins > 1:
        profile = SliceProfile.from_pulse(pulse, config.slice_spins, 1.0)
        profile = SliceProfile(tuple(np.asarray(profile.scales) * config.kss), profile.weights)
    else:
        profile = SliceProfile.constant(config.kss)
    parameters = (Param.R1, Param.R2, Param.B1) if config.estimate_b1 else (Param.R1, Param.R2)
    binning = binning_matrix(frames.frame_of_tr, n_frames, sequence.receiver_phases())
    return BlochSetup(sequence, binning, profile,
                      parameters, rtol=config.rtol, atol=config.rtol * 1e-2)


class WeightedNUFFT(LinearOperator):
    """√w·F: a NUFFT with per-sample data weights, normal FᴴwF by the Toeplitz embedding."""

    def __init__(self, nufft: NUFFT, weights: np.ndarray):
        super().__init__(nufft.ishape, nufft.oshape)
        self.nufft = nufft
        self.root = np.sqrt(weights)[:, None, :]
        self._normal = ToeplitzNormal(nufft, weights)

    def _apply(self, x):
        return self.root * self.nufft(x)

    def _adjoint(self, y):
        return self.nufft.adjoint(self.root * y)

    def normal(self) -> LinearOperator:
        return self._normal

    def weight_data(self, data: np.ndarray) -> np.ndarray:
        """√w·y."""
        return self.root * data


@dataclass(frozen=True)
class Reconstruction:
    """Result maps and diagnostics of one slice."""

    maps: dict
    reports: list
    support: np.ndarray
    seconds: float
    receiver_phase: str
    """The receiver phase convention used ("rf" or "fixed")."""
    prewhitened: bool
    """True when the data were prewhitened with a noise-scan covariance."""

    @property
    def converged(self) -> bool:
        """False when the last Gauss-Newton step's residual is above :data:`CONVERGED_FRACTION`
        of the first's: the model does not explain the data (one step cannot tell: True)."""
        if len(self.reports) < 2:
            return True
        return self.reports[-1].residual <= CONVERGED_FRACTION * self.reports[0].residual


CONVERGED_FRACTION = 0.5
"""A reconstruction whose final residual stays above this fraction of the first has failed."""
NOT_CONVERGED_HINT = ("the model does not explain the data; likely causes: the receiver phase "
                      "(--protocol receiver_phase = 'rf' or 'fixed'), the protocol (TR, TE, flip "
                      "angle, RF pulse), or trajectory units (cycles per FOV)")


def reconstruct(raw, config: ReconConfig, log=None, bloch_factory=BlochSignalModel,
                b1_map: np.ndarray | None = None, normal_factory=None) -> Reconstruction:
    """Run the whole reconstruction on validated raw data (no I/O).

    ``bloch_factory(setup)`` builds the Bloch model (serial or distributed);
    ``normal_factory(fourier)``, if given, builds the FᴴF used in the inner iterations
    (e.g. split over MPI ranks by frames); default: the Fourier operator's own normal.
    """
    log = log or (lambda message: print(message, file=sys.stderr))
    start = time.perf_counter()
    decision = decide_receiver_phase(raw, receiver_phases(raw))
    log(f"{raw.source}: {decision.describe()}")
    raw = with_receiver_phase(raw, decision)
    raw, whitening = prewhiten(raw)
    if whitening:
        log(f"{raw.source}: {whitening}")
    rng = np.random.default_rng(config.seed)
    image_shape = tuple(raw.image_shape)
    frames = organise_frames(raw, config)
    frames = compress_coils(frames, config, log)
    magnitude = gridded_magnitude(frames, image_shape)
    support = support_mask(magnitude, config.mask_threshold)
    data_scale = 1.0 / np.percentile(magnitude[support], 99)
    setup = bloch_setup(raw, frames, config)
    log(f"{raw.source}: {frames.data.shape[0]} frames × {frames.spokes} spokes, "
        f"{frames.data.shape[1]} coils, {int(support.sum())} voxels in the support")
    problem = _problem(setup, frames, image_shape, support, config, data_scale, rng,
                       bloch_factory, b1_map, raw, normal_factory)
    settings = IrgnmSettings(config.steps, config.alpha0, config.reduction, config.alpha_min,
                             config.first_inner, config.max_inner, config.power_iterations,
                             config.solver)
    x, reports = irgnm(problem, problem.initial_guess(), settings, rng,
                       callback=_progress(log, settings, start))
    support = problem.support
    maps = _output_maps(problem, x, support, data_scale)
    problem.bloch.close()
    result = Reconstruction(maps, reports, support, time.perf_counter() - start,
                            decision.convention, whitening is not None)
    if not result.converged:
        log(f"{raw.source}: warning: the residual fell only from {reports[0].residual:.4g} to "
            f"{reports[-1].residual:.4g}: {NOT_CONVERGED_HINT}")
    return result


#: Range [s] the pixel-wise initial T1 and T2 are clipped to; failed fits fall back to defaults.
INITIAL_T1_RANGE = (0.05, 5.0)
INITIAL_T2_RANGE = (0.005, 2.0)


def pixelwise_initial(raw, config: ReconConfig, support: np.ndarray) -> tuple:
    """Quick T1, T2 maps [s] from gridded frames and the analytic IR-bSSFP three-parameter fit
    (Schmitt et al. 2004; service/fitting.py), clipped to plausible ranges.

    The analytic model needs a constant flip angle: for variable flip-angle data (per-TR angles
    that differ) it returns the default initial maps, ``config.t1_init`` and ``config.t2_init``
    everywhere, as ``init = "default"`` would."""
    from blochmap.service import fitting
    from blochmap.service.fitting import combine_coils, frame_images

    if raw.protocol.variable_flip_angles:
        return np.full(support.shape, config.t1_init), np.full(support.shape, config.t2_init)
    images, frame_of_tr = frame_images(raw, config.spokes_per_frame)
    signal, _, _ = combine_coils(images)
    times = sequence_of(raw).readout_times()
    result = fitting.fit_ir_bssfp(signal[:, support].T, times, fitting.frame_average(frame_of_tr))
    relaxation = fitting.ir_bssfp_relaxation(result, fitting.constant_flip_angle(raw))
    maps = []
    for name, default, (low, high) in (("T1", config.t1_init, INITIAL_T1_RANGE),
                                       ("T2", config.t2_init, INITIAL_T2_RANGE)):
        values = np.asarray(relaxation[name], float)
        image = np.full(support.shape, default)
        image[support] = np.where(np.isfinite(values), np.clip(values, low, high), default)
        maps.append(image)
    return tuple(maps)


def _problem(setup, frames, image_shape, support, config, data_scale, rng, bloch_factory,
             b1_map, raw=None, normal_factory=None):
    layout = MapLayout((Param.R1, Param.R2, Param.M0, Param.B1) if config.estimate_b1
                       else (Param.R1, Param.R2, Param.M0))
    initial_signal, _ = simulate_frames(setup, [1 / config.t1_init], [1 / config.t2_init], [1.0])
    initial = dict(DEFAULT_INITIAL)
    initial[Param.R1] = 1 / config.t1_init
    initial[Param.R2] = 1 / config.t2_init
    if config.init == "pixelwise":
        t1, t2 = pixelwise_initial(raw, config, support)
        initial[Param.R1], initial[Param.R2] = 1 / t1, 1 / t2
    initial[Param.M0] = 1.0 / np.mean(np.abs(initial_signal))
    n_coils = frames.data.shape[1]
    fourier = fourier_operator(frames, image_shape, config.kspace_taper)
    data = frames.data * data_scale
    if isinstance(fourier, WeightedNUFFT):
        data = fourier.weight_data(data)
    return MobaProblem(
        bloch_factory(setup), fourier, data,
        support, SobolevWeighting((n_coils, *image_shape)), layout, initial,
        RegularizationSettings(config.regularization, config.wavelet_weight,
                               smoothing=config.smoothing,
                               edge_threshold=config.edge_threshold),
        fixed_b1=b1_map, manual_scales={Param[k]: v for k, v in config.scales.items()},
        fourier_scale=fourier_normalisation(frames, image_shape, rng),
        support_refinement=(config.refine_step, config.refine_threshold)
        if config.refine_step else None,
        fourier_normal=None if normal_factory is None else normal_factory(fourier))


def _progress(log, settings: IrgnmSettings, start: float):
    work = [settings.inner(k) for k in range(settings.steps)]
    solver = {"cg": "CG (at most)", "fista": "FISTA"}[settings.inner_solver]

    def report(step):
        elapsed = time.perf_counter() - start
        done = sum(work[: step.step + 1])
        eta = elapsed / done * (sum(work) - done)
        log(f"Gauss-Newton step {step.step + 1}/{settings.steps}: residual {step.residual:.4g}, "
            f"α {step.alpha:.3g}, {step.inner_iterations} {solver} iterations, "
            f"elapsed {elapsed:.1f} s, ETA {eta:.0f} s")
    return report


def _output_maps(problem: MobaProblem, x, support, data_scale) -> dict:
    maps = problem.physical_maps(x)
    coils = problem.coils(x)
    rss = root_sum_of_squares(coils, coil_axis=0)
    safe = np.where(rss > 0, rss, 1.0)
    t1 = np.where(support, 1 / np.real(maps[Param.R1]), 0.0)
    t2 = np.where(support, 1 / np.real(maps[Param.R2]), 0.0)
    m0 = np.where(support, maps[Param.M0] * rss / data_scale, 0.0)
    out = {"T1": t1.astype(np.float32), "T2": t2.astype(np.float32),
           "M0": m0.astype(np.complex64), "coils": (coils / safe).astype(np.complex64)}
    if Param.B1 in problem.layout.maps:
        out["B1"] = np.where(support, np.real(maps[Param.B1]), 0.0).astype(np.float32)
    return out
