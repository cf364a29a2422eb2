"""Raw acquisitions → frames: binning of TRs, receiver-phase demodulation, spoke averaging,
SVD coil compression, the Fourier operator of the frames, its normalisation, and the quick
gridding that gives the first support and the data scale; and the warnings that judge a
reconstruction by its frames and maps (signal left outside the support, tissue that the
frames average away, an M0 checkerboard beyond the sampled k-space, T1 or T2 at a bound).

Used by the reconstruction (service/reconstruct.py), the pixel-wise initialisation
(service/initial.py) and the pixel-wise fits (service/fitting.py); it imports none of them.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass, replace

import numpy as np
from scipy import ndimage

from blochmap.service.conditioning import decide_receiver_phase
from blochmap.service.config import ReconConfig
from blochmap.service.errors import InputError
from blochmap.solver import protocols
from blochmap.solver.coils import root_sum_of_squares, svd_coil_compression
from blochmap.solver.fourier import NUFFT, CartesianFFT, WeightedNUFFT, edge_weights
from blochmap.solver.moba import BOUNDS
from blochmap.solver.optimize import largest_eigenvalue
from blochmap.solver.parameters import Param, Tissue
from blochmap.solver.pulses import PulseShape
from blochmap.solver.sequence import SequenceError
from blochmap.solver.simulate import simulate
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
    binning: str = ""
    """How single-shot TRs were binned when it is not spokes_per_frame TRs per frame (log)."""
    compression: np.ndarray | None = None
    """(n_virtual, n_coils) the coil compression, virtual = compression @ coils, or None."""


def unused_trs_note(frames: Frames) -> str:
    """'' or a note naming the TRs at the end that fill no whole frame and are left out (a scan
    stopped after 395 TRs in frames of 20 lost its last 15 without a word)."""
    unused = np.flatnonzero(frames.frame_of_tr < 0)
    if not unused.size:
        return ""
    return (f"note: the last {unused.size} of {frames.frame_of_tr.size} TRs (from TR "
            f"{int(unused[0])}, counted from 0) fill no whole frame and are left out; a frame "
            f"size that divides the TR count uses them all")


def sequence_of(raw):
    """The sequence of the protocol of ``raw``: its sequence file's, else the IR-bSSFP, bSSFP,
    IR-FLASH or FLASH that its sequence_type and timing describe (built once per protocol:
    the receiver phases, the frame binning and the Bloch set-up of one reconstruction share
    it)."""
    p = raw.protocol
    if p.sequence is not None:
        return p.sequence
    try:
        return _named_sequence(p.sequence_type, p.tr, p.te, p.flip_angle_deg,
                               tuple(p.flip_angles_deg) if p.variable_flip_angles else None,
                               p.n_repetitions, p.rf_duration, p.bwtp, p.rf_window, p.ti)
    except SequenceError as error:
        raise InputError(f"{raw.source}: {error}") from None


@functools.lru_cache(maxsize=4)
def _named_sequence(sequence_type, tr, te, flip_angle_deg, flip_angles_deg, n_repetitions,
                    rf_duration, bwtp, rf_window, ti):
    pulse = PulseShape("sinc", rf_duration, bwtp, rf_window)
    angles = np.radians(np.asarray(flip_angles_deg if flip_angles_deg is not None
                                   else flip_angle_deg, dtype=float))
    return protocols.named_sequence(sequence_type, tr, te, angles, n_repetitions, pulse, ti)


def receiver_phases(raw) -> np.ndarray:
    """RF phase of every TR (0, π, 0, … for bSSFP; 0 for FLASH), used to demodulate the data."""
    return sequence_of(raw).receiver_phases()


def _missing_trs(raw) -> str:
    """'; no readout of TR …' for the TRs (idx.repetition) some inversion lacks, or ''."""
    missing = np.setdiff1d(np.arange(raw.protocol.n_repetitions), raw.repetition)
    for inversion in np.unique(raw.inversion):
        missing = np.union1d(missing, np.setdiff1d(
            np.arange(raw.protocol.n_repetitions), raw.repetition[raw.inversion == inversion]))
    if missing.size == 0:
        return ""
    runs = np.split(missing, np.flatnonzero(np.diff(missing) > 1) + 1)
    text = ", ".join(f"{run[0]}" if run.size == 1 else f"{run[0]}–{run[-1]}" for run in runs[:4])
    more = " …" if len(runs) > 4 else ""
    if missing.tolist() == [0]:
        return ("; no readout of TR 0: idx.repetition starts at 1 (ISMRMRD counters count from 0), "
                "or the first TR was left out (e.g. flagged as a dummy scan)")
    return f"; no readout of TR {text}{more} (idx.repetition, counted from 0)"


def single_shot_trs_per_frame(raw, frames: Frames) -> int:
    """The most TRs in one frame of a single shot (one readout per TR); 0 for other data."""
    if np.bincount(raw.repetition).max() > 1:
        return 0
    used = frames.frame_of_tr[frames.frame_of_tr >= 0]
    return int(np.bincount(used).max()) if used.size else 1


def cartesian_binning_warning(raw, frames: Frames) -> str:
    """'' or a warning for a Cartesian single shot binned into frames of several TRs.  The
    binning averages the TRs of a frame as one signal, which radial spokes tolerate (each
    passes k = 0, so a frame's contrast is its TRs' mean), but a frame's Cartesian lines each
    carry their own TR's contrast into different parts of k-space: on a 24² IR-bSSFP single
    shot (a new line every TR) frames of 20 TRs gave T2 up to +36 %, of 4 TRs 2.5 %, of one
    TR 0.3 % (docs/reconstruction.md)."""
    most = single_shot_trs_per_frame(raw, frames)
    if raw.protocol.trajectory_kind != "cartesian" or most <= 1:
        return ""
    return (f"warning: a Cartesian single shot in frames of up to {most} TRs: each frame's lines "
            f"carry their own TR's contrast, which the frame's one signal cannot model (T2 up "
            f"to +36 % in a 24² test); --spokes-per-frame 1 models every TR (exact, slower)")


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
        n_sets = len(np.unique(raw.inversion))
        hint = (f"; every readout is in TR {int(repetition[0])} of {n_sets} inversion "
                f"experiments (ISMRMRD idx.set, or BART dimension 2 read as inversions): if that "
                f"counter counts the TRs, write it to idx.repetition (BART: spoke_dimension = "
                f"\"trs\")") if n_tr == 1 and n_sets > 1 else ""
        raise InputError(f"{raw.source}: {n_tr} TR{'' if n_tr == 1 else 's'} cannot fill one "
                         f"frame of {tr_per_frame} TRs "
                         f"(idx.repetition counts the TRs){hint}")
    binning = ""
    if multi:
        frame_of_tr = np.arange(n_tr) // tr_per_frame
        frame_of_tr[frame_of_tr >= n_frames] = -1
    else:
        frame_of_tr, binning = _single_shot_binning(raw, config)
        n_frames = int(frame_of_tr.max()) + 1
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
    group_of = group_of.ravel()  # numpy 2.0.0 returned it 2-D for axis=1
    counts = np.bincount(group_of)
    if np.any(counts != counts[0]):
        raise InputError(f"{raw.source}: spokes repeat unevenly within frames "
                         f"({sorted(set(counts.tolist()))} acquisitions per spoke and frame)")
    # equal counts: the acquisitions sorted by group (stably: in file order within one) sum
    # along one axis, in the order np.add.at adds them (the same bits); this function took
    # 0.19–0.24 s with np.add.at on 32² multi-inversion data (9600 readouts), 0.02 s so
    order = np.flatnonzero(used)[np.argsort(group_of, kind="stable")]
    averaged = kspace[order].reshape(groups.shape[1], counts[0], raw.n_coils,
                                     raw.n_samples).sum(axis=1, dtype=complex)
    measured = None  # (groups, samples): how many of a group's readouts measured a sample
    if raw.sampled is None:
        averaged /= counts[0]
    else:  # an asymmetric echo: a sample's mean over the readouts that measured it
        measured = raw.sampled[order].reshape(groups.shape[1], counts[0], raw.n_samples).sum(axis=1)
        averaged /= np.maximum(measured, 1)[:, None, :]
    first = np.zeros(groups.shape[1], int)
    first[group_of[::-1]] = np.flatnonzero(used)[::-1]
    per_frame = np.bincount(groups[0], minlength=n_frames)
    if np.any(per_frame != per_frame[0]) or per_frame[0] == 0:
        raise InputError(f"{raw.source}: frames have unequal numbers of spokes "
                         f"{sorted(set(per_frame.tolist()))}{_missing_trs(raw)}")
    spokes = int(per_frame[0])
    data = np.moveaxis(averaged.reshape(n_frames, spokes, raw.n_coils, raw.n_samples), 2, 1)
    if raw.trajectory is None:
        sampled = None if measured is None else (measured > 0).reshape(n_frames, spokes, -1)
        return replace(_cartesian_frames(raw, first, data, frame_of_tr, n_frames, spokes, sampled),
                       binning=binning)
    trajectory = raw.trajectory[first].reshape(n_frames, spokes * raw.n_samples, 2)
    return Frames(data.reshape(n_frames, raw.n_coils, -1), trajectory.astype(float), None,
                  frame_of_tr, spokes, raw.n_samples, binning)


PARITY_THRESHOLD = 0.05
"""frame_binning "auto" splits single-shot frames into even and odd TRs when the frame means of
the even and odd TRs' signals differ by more than this (relative RMS over the frames, worst of
BINNING_TISSUES)."""
BINNING_TOLERANCE = 0.01
"""When frame_binning "auto" splits the frames, it bins the most TRs (≤ spokes_per_frame) whose
signal, per parity, departs from a straight line in time by at most this within the frames
(relative RMS over all frames, worst of BINNING_TISSUES; single frames may depart more), so
that a frame's mean stands for each of its spokes (a train of flip-angle plateaus also jumps
within frames that straddle a plateau's end).  For comparison, the thesis's constant IR-bSSFP
departs by 0.9 % (600 TRs, T1 0.3 s) in frames of 20."""
BINNING_TISSUES = ((0.3, 0.03), (0.8, 0.06), (1.4, 0.2), (2.5, 1.0))
"""(T1, T2) [s] at which the binning is judged (B1 = 1, ideal slice profile)."""


def single_shot_frames(n_tr: int, spokes: int, split: bool) -> np.ndarray:
    """Frame of every TR (−1: left over): `spokes` consecutive TRs per frame, or, `split`, the
    even and odd TRs of each such group as two frames (2g and 2g + 1) of spokes/2 each."""
    frame_of_tr = np.arange(n_tr) // spokes
    frame_of_tr[frame_of_tr >= n_tr // spokes] = -1
    if split:
        frame_of_tr = np.where(frame_of_tr >= 0, 2 * frame_of_tr + np.arange(n_tr) % 2, -1)
    return frame_of_tr


def binning_signals(sequence) -> np.ndarray:
    """Demodulated signals e^{−iφ_n}·S_n (tissues, n_TR) of BINNING_TISSUES."""
    t1, t2 = (np.array(values) for values in zip(*BINNING_TISSUES))
    signal = simulate(sequence, Tissue.from_times(t1, t2, 1.0, 1.0)).signal
    return signal * np.exp(-1j * sequence.receiver_phases())[None, :]


def _members(frame_of_tr: np.ndarray) -> np.ndarray:
    """(n_frames, TRs per frame) TR indices of each frame (equal counts, in time order)."""
    used = np.flatnonzero(frame_of_tr >= 0)
    order = used[np.argsort(frame_of_tr[used], kind="stable")]
    return order.reshape(int(frame_of_tr.max()) + 1, -1)


def parity_alternation(signal: np.ndarray, spokes: int) -> float:
    """Relative RMS difference of the even and odd TRs' frame means of `signal` (tissues,
    n_TR) in frames of `spokes` TRs, sqrt(Σ_f |e_f − o_f|² / Σ_f |(e_f + o_f)/2|²), worst
    tissue (0 for frames of one TR).

    bSSFP whose flip angle jumps (e.g. a train of plateaus) splits into two states that
    alternate from TR to TR for about T2; a frame's mean then misrepresents every spoke by half
    the difference (frames of 20 TRs: 0.53 for 50-TR plateaus of 45° + 25°·sin(2πn/300),
    0.019 for the same sine changing every TR, 0.018 and 0.013 for the thesis's constant 45°
    with 600 and 1122 TRs after its α/2 preparation)."""
    if spokes < 2:
        return 0.0
    members = _members(single_shot_frames(signal.shape[1], spokes - spokes % 2, True))
    even, odd = signal[:, members[0::2]].mean(axis=2), signal[:, members[1::2]].mean(axis=2)
    difference = np.linalg.norm(even - odd, axis=1)
    level = np.linalg.norm((even + odd) / 2, axis=1)
    return float(np.max(difference / np.maximum(level, 1e-30)))


def binning_bend(signal: np.ndarray, frame_of_tr: np.ndarray) -> float:
    """Relative RMS departure of `signal` (tissues, n_TR) from a straight line in time within
    each frame, worst tissue: ‖S − (a_f + b_f·n)‖ / ‖S‖ over the binned TRs."""
    members = _members(frame_of_tr)
    if members.shape[1] < 3:
        return 0.0
    values = signal[:, members]  # (tissues, frames, TRs)
    time = members - members.mean(axis=1, keepdims=True)
    slope = (np.sum(values * time, axis=2, keepdims=True)
             / np.sum(time**2, axis=1, keepdims=True)[None])
    residual = values - values.mean(axis=2, keepdims=True) - slope * time[None]
    return float(np.max(np.linalg.norm(residual, axis=(1, 2))
                        / np.maximum(np.linalg.norm(values, axis=(1, 2)), 1e-30)))


def _variable_train(protocol) -> bool:
    """Whether the excitation angle changes from TR to TR: per-TR flip angles, or a sequence
    file's pulses."""
    if protocol.sequence is None:
        return protocol.variable_flip_angles
    return bool(np.ptp(protocol.sequence.excitation_angles()) > 0)


def _single_shot_binning(raw, config: ReconConfig) -> tuple[np.ndarray, str]:
    """(frame of every TR, log text) for single-shot data (config.frame_binning): "auto" splits
    a variable flip-angle train by parity when its signal alternates (PARITY_THRESHOLD) and
    then bins at most spokes_per_frame TRs that bend by at most BINNING_TOLERANCE (at least 4
    TRs, 2 per parity).  Constant trains keep spokes_per_frame TRs per frame: their alternation
    (1.3–1.8 % for the thesis's 45°, but 5–7 % for 100-TR or 70–90° trains, mostly near the
    inversion's zero crossing) is what their measured accuracy was made with."""
    n_tr, spokes = raw.protocol.n_repetitions, config.spokes_per_frame
    if config.frame_binning == "mean":
        return single_shot_frames(n_tr, spokes, False), ""
    if config.frame_binning == "parity":  # spokes_per_frame is even (ReconConfig)
        return single_shot_frames(n_tr, spokes, True), "frames split into even and odd TRs"
    if not _variable_train(raw.protocol):  # a constant train, as measured
        return single_shot_frames(n_tr, spokes, False), ""
    sequence = sequence_of(raw)
    signal = binning_signals(sequence)
    alternation = parity_alternation(signal, spokes)
    if alternation <= PARITY_THRESHOLD:
        return single_shot_frames(n_tr, spokes, False), ""
    bend = 0.0
    for size in range(spokes - spokes % 2, 1, -2):
        frame_of_tr = single_shot_frames(n_tr, size, True)
        if frame_of_tr.max() < 0:
            continue
        bend = binning_bend(signal, frame_of_tr)
        if bend <= BINNING_TOLERANCE:
            break
    parts = [f"the signal alternates by {100 * alternation:.1f} % between even and odd TRs: "
             f"frames split into even and odd TRs"]
    if size != spokes:
        parts.append(f"{size} instead of {spokes} TRs per frame (" + (
            f"the signal departs from a line by {100 * bend:.1f} % RMS within them)"
            if size > 4 else f"{size // 2} per parity, as few as the check allows)"))
    return frame_of_tr, "; ".join(parts)


def _cartesian_frames(raw, order, data, frame_of_tr, n_frames, spokes, sampled=None) -> Frames:
    """Frames on the (ny, nx) grid; `sampled` (n_frames, spokes, nx) the samples of each
    averaged line that were measured (an asymmetric echo; `data` holds 0 at the others;
    None: all)."""
    ny, nx = raw.image_shape
    if raw.n_samples != nx:
        raise InputError(f"{raw.source}: Cartesian readouts have {raw.n_samples} samples, "
                         f"expected {nx} (no oversampling)")
    lines = raw.spoke[order].reshape(n_frames, spokes)
    # a line acquired several times in a frame (by several inversions, or again later in a
    # single shot) holds their mean, the frame-averaged signal the model fits, per sample
    # (over the readouts that measured it); assigning kept only the last (lines rotating over
    # 24 inversions, 5 per line and frame: T1 up to +5.2 %, T2 -5.6 %, reported converged)
    frames = np.broadcast_to(np.arange(n_frames)[:, None], lines.shape)
    counts = np.zeros((n_frames, ny, nx))
    np.add.at(counts, (frames, lines), 1.0 if sampled is None else sampled.astype(float))
    grid = np.zeros((n_frames, ny, raw.n_coils, nx), complex)
    np.add.at(grid, (frames, lines), np.moveaxis(data, 1, 2))
    grid /= np.maximum(counts, 1)[:, :, None, :]
    mask = (counts > 0).astype(float)[:, None]
    return Frames(np.ascontiguousarray(np.moveaxis(grid, 1, 2)), None, mask, frame_of_tr,
                  spokes, raw.n_samples)


def compress_coils(frames: Frames, config: ReconConfig, log) -> Frames:
    """SVD coil compression to ``virtual_coils`` when there are more physical coils."""
    n_coils = frames.data.shape[1]
    if n_coils <= config.virtual_coils:
        return frames
    compression = svd_coil_compression(frames.data, config.virtual_coils, coil_axis=1)
    log(f"coil compression {n_coils} → {config.virtual_coils} virtual coils, "
        f"{100 * compression.energy_retained:.2f}% energy kept")
    return replace(frames, data=compression.data, compression=compression.matrix)


NUFFT_TOLERANCE = 1e-7
"""finufft's relative precision in the reconstruction: 6e-8 measured with finufft's default
fine grid, 8e-8 with the 1.25 grid used since (solver/fourier.py ``UPSAMPLING``; 64² against
the exact DFT), four orders below 1 % noise, and half the time of 1e-9 (thesis protocol,
192²)."""


def fourier_operator(frames: Frames, image_shape, taper: float = 1.0,
                     threads: int | None = None):
    """NUFFT (radial) or masked FFT (Cartesian) from (F, C, ny, nx) images to the data;
    ``threads`` for finufft (None: all cores; 1 when MPI ranks share them).

    ``taper`` < 1 weights the radial data term with a Hann roll-off from taper·k_max to k_max
    (k-space edge filter): the outermost k-space, where a pixel model cannot follow sub-pixel
    edges, counts less.
    """
    n_frames, n_coils = frames.data.shape[:2]
    shape = (n_frames, n_coils, *image_shape)
    if frames.trajectory is None:
        return CartesianFFT(shape, frames.mask)
    nufft = NUFFT(frames.trajectory, shape, NUFFT_TOLERANCE, threads)
    if taper >= 1.0:
        return nufft
    return WeightedNUFFT(nufft, edge_weights(frames.trajectory, image_shape, taper))


def fourier_normalisation(frames: Frames, image_shape, rng) -> float:
    """c_F = 1/sqrt(λ_max(FᴴF)) of the first frame (one coil)."""
    one = (1, 1, *image_shape)
    if frames.trajectory is None:
        operator = CartesianFFT(one, frames.mask[:1])
    else:
        operator = NUFFT(frames.trajectory[:1], one)
    normal = operator.normal()
    return 1.0 / np.sqrt(largest_eigenvalue(normal, one, 30, rng))


def gridded_magnitude(frames: Frames, image_shape, half: str = "second") -> np.ndarray:
    """Coil-combined magnitude (ny, nx) of the second (or ``half="first"``) half of the frames
    gridded together.

    All spokes of those frames form one well-sampled k-space, good enough for a mask and data
    scaling (the second half's); a tissue whose signal crosses zero inside a half cancels
    itself there, hence :func:`support_mask` takes either half.
    """
    if half not in ("first", "second"):
        raise ValueError(f"half must be 'first' or 'second', got {half!r}")
    ny, nx = image_shape
    middle = frames.data.shape[0] // 2
    late = slice(middle, None) if half == "second" else slice(0, max(middle, 1))
    if frames.trajectory is None:
        images = CartesianFFT(frames.data[late].shape, frames.mask[late]).adjoint(
            frames.data[late]) / (ny * nx)
        return np.mean(root_sum_of_squares(images, coil_axis=1), axis=0)
    n_coils = frames.data.shape[1]
    data = np.moveaxis(frames.data[late], 1, 0).reshape(1, n_coils, -1, frames.samples)
    trajectory = frames.trajectory[late].reshape(1, -1, frames.samples, 2)
    return grid_frames(data, trajectory, image_shape, combine_coils=True)[0]


LEFT_OUT_FRACTION = 0.5
"""Signal above this fraction of mask_threshold (× the 99th percentile) in a region of its own
outside the support is reported (:func:`left_out_warning`)."""
LEFT_OUT_VOXELS = 5
"""Fewest connected voxels of such a region (smaller ones are noise or ringing)."""
LEFT_OUT_PER_VOXELS = 500
"""...and at least one per this many image voxels: background noise of 2 % of the 99th
percentile formed 9 regions of 5–6 voxels on a 192² image (3 %: regions up to ~40 voxels)."""


RIM_PIXELS = 2
"""Voxels of another half's image this close to the second half's mask are its tubes' rims,
left to that mask (:func:`support_mask`)."""


def support_mask(magnitude: np.ndarray, *others: np.ndarray, threshold: float) -> np.ndarray:
    """Voxels worth simulating: the gridded ``magnitude`` (the second half of the frames) above
    threshold × its 99th percentile, plus the voxels of an ``others`` image (the first half)
    above threshold × the larger of the two 99th percentiles farther than :data:`RIM_PIXELS`
    from that mask, in connected pieces of at least :data:`LEFT_OUT_VOXELS`, dilated.  The
    second half alone lost whole tubes whose signal crosses zero within it (T1 2 s / T2 1.6 s,
    T1 3 s / T2 0.15 s in 400 TRs of 4.5 ms: T1 = T2 = 0 in the maps, without a word); taking
    every voxel of either half instead widened the rims of the tubes that both show
    (scanner24: 269 voxels against 255, worst interior tube T2 2.5 % against 2.1 %)."""
    mask = above(threshold, magnitude)
    near = ndimage.binary_dilation(mask, iterations=RIM_PIXELS)
    for other in others:
        # against the brighter half's level: a half of noise alone must not take in the image
        labels, count = ndimage.label(above(threshold, magnitude, other) & ~near)
        if count == 0:
            continue
        sizes = np.bincount(labels.ravel(), minlength=count + 1)
        large = np.flatnonzero(sizes >= LEFT_OUT_VOXELS)
        mask |= np.isin(labels, large[large > 0])
    return ndimage.binary_dilation(mask, iterations=1)


def common_level(threshold: float, *magnitudes: np.ndarray) -> float:
    """``threshold`` × the largest of the ``magnitudes``' 99th percentiles (one level for all:
    a dimmer image's streaks do not count as signal)."""
    return threshold * max(np.percentile(magnitude, 99) for magnitude in magnitudes)


def gridded_evidence(*magnitudes: np.ndarray) -> np.ndarray:
    """The larger of the gridded ``magnitudes`` (the two halves), each over its own 99th
    percentile (not :func:`common_level`: the first half of IR-bSSFP data is 0.2–0.6 times as
    bright as the second, and weak tubes showed 0.16–0.38 so); zeros where an image has no
    signal.  The support refinement keeps weak voxels where it exceeds
    :data:`~blochmap.solver.moba.EVIDENCE_LEVEL`."""
    scaled = [m / level if (level := np.percentile(m, 99)) > 0 else np.zeros_like(m)
              for m in magnitudes]
    return np.fmax.reduce(scaled)


def above(threshold: float, *magnitudes: np.ndarray) -> np.ndarray:
    """Voxels above :func:`common_level` in any of the ``magnitudes``."""
    level = common_level(threshold, *magnitudes)
    mask = np.zeros(magnitudes[0].shape, bool)
    for magnitude in magnitudes:
        mask |= magnitude > level
    return mask


def left_out_warning(support: np.ndarray, threshold: float, second: np.ndarray,
                     *others: np.ndarray) -> str:
    """'' or a warning for regions of signal that the support leaves out: connected voxels above
    :data:`LEFT_OUT_FRACTION` × ``threshold`` × the larger 99th percentile in one of the gridded
    images (``second``, the second half of the frames, and ``others``, the first), none of them
    in the support, with at least :data:`LEFT_OUT_VOXELS` (and one per
    :data:`LEFT_OUT_PER_VOXELS` image voxels) of them above it in the second half's image (a
    tube of a tenth of the others' M0 came out as T1 = T2 = 0 without a word).

    The second half, because the first half's image, gridded from spokes whose contrast changes
    fast after the inversion, has streaks at 6–10 % of the 99th percentile 3–13 pixels from the
    object: with either half enough, 10 of 13 BART-made datasets warned about regions that held
    no tissue (1 of 13 with the second half).  Its blind spot: weak tissue whose signal crosses
    zero within the second half (T1 of several seconds against the train), whose second-half
    image cancels."""
    fraction = LEFT_OUT_FRACTION * threshold
    level = common_level(fraction, second, *others)
    labels, count = ndimage.label(np.logical_or.reduce([image > level
                                                        for image in (second, *others)]))
    if count == 0:
        return ""
    sizes = np.bincount(labels.ravel(), minlength=count + 1)
    kept = np.unique(labels[support & (labels > 0)])
    smallest = max(LEFT_OUT_VOXELS, support.size // LEFT_OUT_PER_VOXELS)  # noise grows with N²
    late = np.bincount(labels[second > level], minlength=count + 1)  # voxels above in it
    left = [region for region in range(1, count + 1)
            if late[region] >= smallest and region not in kept]
    if not left:
        return ""
    voxels = int(sizes[left].sum())
    return (f"warning: {len(left)} region(s) of weaker signal ({voxels} voxels, above "
            f"{fraction:g} but below mask_threshold {threshold:g} × the "
            f"99th percentile) lie outside the support, where the maps are 0; a lower "
            f"mask_threshold (e.g. {threshold / 4:g}) with refine_threshold 0.1 in a --config "
            f"file includes them (docs/reconstruction.md, \"Support\")")


UNSAMPLED_M0_EXCESS = 1.5
"""M0 holds a checkerboard (:func:`m0_checkerboard_warning`) when its share of energy beyond the
sampled k-space disc exceeds this many times a white-noise map's, 1 − πr² (21.5 % for r = 0.5,
so 32 %): 0.6–4.2 % on 22 maps of BART-made data at 32–64² and on the shared files, 61–94 %
where the support refinement had cut into tissue; sharp-edged tubes of 5–81 voxels alone
1.5–15 %."""
CORNER_RADIUS = np.sqrt(0.5)
"""|k| of the FFT grid's corners [cycles per pixel]: a disc this wide samples everything."""


def sampled_radius(frames: Frames, image_shape: tuple[int, int]) -> float:
    """Radius [cycles per pixel] of the k-space disc the frames' trajectory reaches (its farthest
    sample, each axis in units of its image size: 0.5 for spokes across ±N/2); 0 for Cartesian
    frames, which sample the corners too.  A coverage narrower along one axis (a non-square
    image) counts as the disc of its farthest sample, which can only under-report."""
    if frames.trajectory is None:
        return 0.0
    ny, nx = image_shape
    kx, ky = frames.trajectory[..., 0] / nx, frames.trajectory[..., 1] / ny
    return float(np.sqrt(np.max(kx ** 2 + ky ** 2)))


def _beyond_sampled(shape: tuple[int, int], radius: float) -> np.ndarray:
    """FFT-ordered mask of the spatial frequencies [cycles per pixel] beyond ``radius``."""
    ky = np.fft.fftfreq(shape[0])[:, None]
    kx = np.fft.fftfreq(shape[1])[None, :]
    return kx ** 2 + ky ** 2 > radius ** 2


def band_limited_m0(m0: np.ndarray, frames: Frames, support: np.ndarray) -> np.ndarray:
    """The M0 map (ny, nx) without its spatial frequencies beyond the disc the trajectory samples
    (:func:`sampled_radius`), 0 outside the support again; unchanged for Cartesian frames and
    trajectories that reach the FFT grid's corners.  No data hold those frequencies, and M0, which
    carries no high-frequency penalty, fills them with a pixel checkerboard: on a 64² tube phantom
    (radial multi-inversion, exact signals, 1 % noise) the interior pixels of a tube scattered
    by 6.9 % (median over tubes; T1 0.13 %, T2 0.46 %) and 4.1 % without them, where the
    band-limited image of the same discs itself scatters by 4.2 % (Gibbs ringing: the data end at
    the disc).  T1, T2 and every decision taken on the maps are unaffected."""
    radius = sampled_radius(frames, m0.shape)
    if not 0 < radius < CORNER_RADIUS:
        return m0
    spectrum = np.fft.fft2(np.nan_to_num(np.asarray(m0, complex)))
    spectrum[_beyond_sampled(m0.shape, radius)] = 0
    return np.where(support, np.fft.ifft2(spectrum), 0).astype(m0.dtype)


def m0_checkerboard_warning(m0: np.ndarray, frames: Frames, config: ReconConfig,
                            refined_out: int | None = None) -> str:
    """'' or a warning when the M0 map (ny, nx) holds more of its energy at spatial frequencies
    beyond the disc the trajectory samples than :data:`UNSAMPLED_M0_EXCESS` × a white-noise
    map's share: a pixel checkerboard that no data hold.  T1 and T2 carry the high-frequency
    penalty there, M0 does not; where the support refinement cut into tissue, whose signal the
    model then cannot explain, M0 took that misfit (BART's `phantom -G` at 48²: 78 % of M0's
    energy, median M0 error 43 % against 5 % with refine_threshold 0.1, T1 and T2 within 1 %
    either way).  A penalty on those frequencies of M0 removed the checkerboard but moved the
    misfit into T2 (the cut region's 1.0 → 6.1 %, scanner24's 2.1 → 3.0 %), so the run warns
    instead.  ``refined_out``: the voxels the support refinement removed (0 when it did not
    run; None: not known); fewer than :data:`LEFT_OUT_VOXELS` cannot be that tissue, and the
    warning names noise instead (4 coils at 40 % noise without noise scans: 38–43 % of M0's
    energy, the refinement having kept all 574 voxels)."""
    radius = sampled_radius(frames, m0.shape)
    if not 0 < radius < CORNER_RADIUS:
        return ""
    m0 = np.nan_to_num(np.asarray(m0, complex))
    peak = np.abs(m0).max()  # the share does not depend on the scale, its squares might overflow
    spectrum = np.abs(np.fft.fft2(m0 / peak if peak > 0 else m0)) ** 2
    beyond = _beyond_sampled(m0.shape, radius)
    total = spectrum.sum()
    fraction = spectrum[beyond].sum() / total if total > 0 else 0.0
    if fraction <= UNSAMPLED_M0_EXCESS * np.mean(beyond):
        return ""
    penalised = " (T1 and T2 are penalised there, M0 is not)" if config.smoothing else ""
    start = (f"warning: {100 * fraction:.0f} % of the M0 map's energy lies at spatial frequencies "
             f"beyond those the trajectory samples: M0 held a pixel checkerboard{penalised}, "
             f"removed from the written map, ")
    if refined_out is not None and refined_out < LEFT_OUT_VOXELS:
        return (start + f"not from the support refinement (it left out {refined_out} "
                f"voxel{'' if refined_out == 1 else 's'}): most likely noise in the data (a low "
                f"signal-to-noise ratio), which M0 takes up where no penalty holds it")
    advice = ("; refine_threshold 0.1 in a --config file keeps such tissue"
              if config.refine_step and config.refine_threshold > 0.1 else "")
    return (start + f"most likely from tissue left out of the support (by its refinement) while "
            f"its signal stays in the data{advice} (docs/reconstruction.md, \"Support\")")


AT_BOUND_SHARE = 0.02
"""Share of the bright voxels (above 0.3 × the 99th percentile of |M0|) at a bound of T1 or T2,
beyond at least :data:`LEFT_OUT_VOXELS` of them, that :func:`bound_warning` reports: BART's
logo at 20° had T2 at 20 s in 33 of 181 bright voxels (T2 not encoded, `blochmap crb`: 119 %);
on 30 other maps of BART-made and shared data at most 6 bright voxels, 1.7 %, sat at a bound."""


def bright_voxels(maps: dict, support: np.ndarray) -> np.ndarray:
    """The support's voxels of |M0| above 0.3 × its 99th percentile there (tissue, not rims)."""
    m0 = np.abs(maps["M0"])
    return support & (m0 > 0.3 * np.percentile(m0[support], 99)) if support.any() else support


def bound_warning(maps: dict, support: np.ndarray) -> str:
    """'' or a warning for tissue whose T1 or T2 came out at the reconstruction's bounds
    (solver/moba.py ``BOUNDS``: T1 5 ms … 20 s, T2 1 ms … 20 s) in at least
    :data:`LEFT_OUT_VOXELS` and :data:`AT_BOUND_SHARE` of the voxels of signal: the data do not
    determine it there.  Not the eroded voxels only: the logo's strokes, 2–3 pixels wide, keep
    none at the bound then."""
    bright = bright_voxels(maps, support)
    count = np.count_nonzero(bright)
    found = []
    for name, param in (("T1", Param.R1), ("T2", Param.R2)):
        if name not in maps or not count:
            continue
        longest, shortest = (1 / rate for rate in BOUNDS[param])
        values = np.asarray(maps[name])[bright]
        for at, limit in ((values >= longest * 0.999, longest), (values <= shortest * 1.001,
                                                                 shortest)):
            n = np.count_nonzero(at)
            if n >= max(LEFT_OUT_VOXELS, AT_BOUND_SHARE * count):
                found.append(f"{n} voxels have {name} at its bound of {limit:g} s")
    if not found:
        return ""
    them = "it" if len(found) == 1 else "them"
    return (f"warning: {'; '.join(found)} (of {count} voxels of signal): the data do not "
            f"determine {them} there: a protocol that does not encode {them} (see `blochmap crb` "
            f"for this protocol), or too little signal (at edges: partial volume)")


LONG_T2_RATIO = 0.75
"""T2/T1 above which frames of many TRs bias T2 (:func:`frame_length_warning`; T2/T1 = 0.58 and
0.67 came out within 2.4 % in frames of 20 TRs, 0.8 and 0.9 at −43 and +12.6 %)."""
LONG_T2_TRS = 4
"""Single-shot frames of at most this many TRs model such tissues (within 5.4 % in a test)."""
FAST_RELAXATION_FRAMES = {"IR-bSSFP": 1.5, "bSSFP": 2.5, "IR-FLASH": 2.5, "FLASH": 1.0}
"""Apparent relaxation T1* shorter than this many frames biases the frames' averages
(:func:`frame_length_warning`), per sequence type.  IR-bSSFP: BART's NIST phantom at T1* 0.6
frames T2 +33 %, the thesis's tubes at ≥ 3 frames within 2.5 %.  The others (BART-made data,
frames of 20 TRs): IR-FLASH T1 0.2 s at 2.0 frames (T1* 121 ms) −5.4 % and T1 0.4 s after
TI 0.1 s at 2.9 frames −2.7 %; bSSFP T1 0.4 s / T2 0.05 s at 2.2 frames −2.9 % / −6.1 %;
all ≤ 0.7 % with frames of 4 TRs; so 2.5 frames for them (the thesis's shortest tube,
T1* 0.27 s, is 3.0 frames of 90 ms).  FLASH without an inversion starts nearer its steady
state (the same tubes: T1 0.12 s at 1.4 frames within 0.7 %): 1 frame, a bound below what was
measured (no FLASH case below 1.4 frames was tried)."""


def apparent_t1(protocol, t1: np.ndarray, t2: np.ndarray | None,
                b1: np.ndarray | float = 1.0) -> np.ndarray:
    """T1* [s] of the recovery a train follows: bSSFP 1/T1* = cos²(α/2)/T1 + sin²(α/2)/T2,
    FLASH (``t2`` None: a spoiled train, whose T2 is not estimated) 1/T1* = 1/T1 − ln|cos α|/TR,
    for the train's largest flip angle times ``b1`` (T1* falls with α for T2 < T1 below 90°: a
    variable train is judged where it relaxes fastest)."""
    alpha = np.radians(max(protocol.flip_angles_deg or (protocol.flip_angle_deg,))) * b1
    with np.errstate(invalid="ignore", divide="ignore"):
        if t2 is None:
            return 1 / (1 / t1 - np.log(np.abs(np.cos(alpha))) / protocol.tr)
        return 1 / (np.cos(alpha / 2) ** 2 / t1 + np.sin(alpha / 2) ** 2 / t2)


def frame_length_warning(maps: dict, support: np.ndarray, raw, frames: Frames) -> str:
    """'' or a warning for tissue whose signal a single shot's frames of more than
    :data:`LONG_T2_TRS` TRs average away:

    * T2 close to T1 (above :data:`LONG_T2_RATIO` × T1): its bSSFP transient oscillates from TR
      to TR for long (24² test, frames of 20 TRs: T2 −43 % at T2/T1 = 0.8, +12.6 % at 0.9;
      frames of 4 TRs +5.4 / +0.8 %; the thesis's tubes, T2/T1 ≤ 0.16, are unaffected), and the
      misfit reaches the tissue around it through the undersampling (BART-layout data, FA 30°:
      a tube of T1 0.3 s / T2 0.1 s beside one of T1 = T2 = 0.3 s T2 +56 %, +10 % in frames of
      4 TRs; the latter itself only +6.6 %);
    * tissue whose apparent relaxation T1* (:func:`apparent_t1`) is shorter than
      :data:`FAST_RELAXATION_FRAMES` frames of its sequence type: the recovery bends within a
      frame, which one signal per frame cannot follow (BART's NIST phantom, IR-bSSFP, 96²,
      frames of 20 TRs = 90 ms: T1 0.18 s / T2 0.011 s, T1* 55 ms, T2 +33 %, +9.5 % with frames
      of 4 TRs; the thesis's tubes have T1* ≥ 0.27 s).  A sequence file's type is "file": not
      judged."""
    demand = frame_demand(maps, support, raw, frames)
    if demand is None:
        return ""
    per_frame, warnings = demand.per_frame, []
    close, fast = demand.reasons()
    if close:
        warnings.append(f"{close}, where frames of {per_frame} TRs bias T2 "
                        f"(−43 % at T2/T1 = 0.8 in a test), and through the undersampling "
                        f"the tissue around them too (T2 +56 % in a tube beside one of T1 = "
                        f"T2 = 0.3 s, +10 % in frames of 4 TRs, independent data)")
    if fast:
        warnings.append(f"{fast} of {per_frame} TRs ({1e3 * demand.frame:.0f} ms), where the "
                        f"frame averages bias T1{'' if demand.spoiled else ' and T2'} "
                        f"(IR-bSSFP: T2 +33 % at "
                        f"T1* 55 ms in 90-ms frames; IR-FLASH: T1 −5.4 % at T1* 121 ms in "
                        f"60-ms frames; in tests)")
    if not warnings:
        return ""
    return (f"warning: {'; '.join(warnings)}; frames of {LONG_T2_TRS} TRs "
            f"(--spokes-per-frame {LONG_T2_TRS}, slower) reduce the bias")


@dataclass(frozen=True)
class FrameDemand:
    """What a single shot's tissue asks of its frames (:func:`frame_demand`)."""

    per_frame: int  #: the most TRs in one frame now
    frame: float  #: their duration [s]
    close: np.ndarray | None  #: voxels of T2 above LONG_T2_RATIO × T1 (None: fewer than 5)
    fast: np.ndarray | None  #: voxels of T1* below ``limit`` frames (None: fewer than 5)
    shortest: float  #: the fast voxels' 10th percentile of T1* [s] (nan without them)
    limit: float  #: FAST_RELAXATION_FRAMES of the sequence type (nan: not judged)
    spoiled: bool  #: no T2 map (FLASH family)

    def reasons(self) -> tuple[str, str]:
        """('N voxels have T2 above 0.75 × T1 (around pixel …)' or '', 'N voxels relax with T1*
        down to about … ms' or ''): what the warning and the second run's log line say."""
        close = fast = ""
        if self.close is not None:
            rows, columns = np.nonzero(self.close)
            close = (f"{np.count_nonzero(self.close)} voxels have T2 above {LONG_T2_RATIO:g} × T1 "
                     f"(around pixel x = {int(np.median(columns))}, y = {int(np.median(rows))})")
        if self.fast is not None:
            fast = (f"{np.count_nonzero(self.fast)} voxels relax with T1* down to about "
                    f"{1e3 * self.shortest:.0f} ms, within {self.limit:g} frames")
        return close, fast


def frame_demand(maps: dict, support: np.ndarray, raw, frames: Frames,
                 interior: bool = False) -> FrameDemand | None:
    """The voxels of signal whose relaxation single-shot frames of more than
    :data:`LONG_T2_TRS` TRs average away (:func:`frame_length_warning`), or None for data
    without such frames.  ``interior``: only voxels of signal whose 4 neighbours have signal
    too (rim voxels, partial volume, may read T2 above T1: 5–57 of them on a 32² phantom
    without such tissue in maps still converging).  T2 against T1 is judged by the median
    T2/T1 of a voxel and its 4 neighbours (0 where a neighbour is not judged: no signal, not
    interior, T2 at its bound): noise lifted single voxels of CSF-like tubes (T2/T1 0.46–0.50)
    to 0.96–1.09, 5–6 of them at 48² and 2.5 % noise (three seeds), and the second run they
    asked for made those tubes' T2 −3 … −6 % instead of ±1 %."""
    per_frame = single_shot_trs_per_frame(raw, frames)
    if per_frame <= LONG_T2_TRS:
        return None
    t1 = np.asarray(maps["T1"])
    t2 = np.asarray(maps["T2"]) if "T2" in maps else None
    bright = bright_voxels(maps, support)
    if interior:
        bright = ndimage.binary_erosion(bright)
    found = bright & (t1 > 0) & (True if t2 is None else t2 > 0)
    close = fast = None
    if t2 is not None:
        longest = 1 / BOUNDS[Param.R2][0]  # T2 at its bound is undetermined, not long
        known = found & (t2 < 0.999 * longest)  # the judged voxels; the others count as 0
        with np.errstate(invalid="ignore", divide="ignore"):
            ratio = np.where(known, t2 / np.where(known, t1, 1.0), 0.0)
        local = ndimage.median_filter(ratio, footprint=ndimage.generate_binary_structure(2, 1),
                                      mode="constant")  # a voxel and its 4 neighbours
        close = known & (local > LONG_T2_RATIO)
        close = close if np.count_nonzero(close) >= LEFT_OUT_VOXELS else None
    protocol = raw.protocol
    frame = per_frame * protocol.tr
    limit = FAST_RELAXATION_FRAMES.get(protocol.sequence_type, float("nan"))
    shortest = float("nan")
    if not np.isnan(limit):
        b1 = np.asarray(maps["B1"]) if "B1" in maps else 1.0  # the flip angle the tissue saw
        t1_star = apparent_t1(protocol, t1, t2, b1)
        fast = found & (t1_star < limit * frame)
        if np.count_nonzero(fast) >= LEFT_OUT_VOXELS:
            shortest = float(np.percentile(t1_star[fast], 10))  # not one stray voxel's
        else:
            fast = None
    return FrameDemand(per_frame, frame, close, fast, shortest, limit, t2 is None)


def shorter_frames(demand: FrameDemand | None, frames: Frames) -> int | None:
    """:data:`LONG_T2_TRS` (4), the TRs per frame of a second reconstruction that the tissue of
    ``demand`` needs, or None: it needs none, Cartesian frames, frames not of consecutive TRs
    (``binning``: even and odd TRs apart, or fewer TRs for a variable train).  Not longer
    frames that would hold the shortest T1*: on a 32² phantom of T1 0.12–1.8 s, frames of 5
    TRs (in the last five Gauss–Newton steps) left T2 +8.6 % and +7.8 % in the two shortest
    tubes, frames of 4 TRs −3.0 % and −0.3 %."""
    if demand is None or frames.trajectory is None or frames.binning or (
            demand.close is None and demand.fast is None):
        return None
    return LONG_T2_TRS


def frame_images(raw, spokes_per_frame: int) -> tuple[np.ndarray, np.ndarray]:
    """(coil images (F, C, ny, nx) of the demodulated frames, frame of every TR (n_TR,))."""
    frames = organise_frames(raw, ReconConfig(spokes_per_frame=spokes_per_frame,
                                              frame_binning="mean"))
    ny, nx = raw.image_shape
    if frames.trajectory is None:
        images = CartesianFFT(frames.data.shape, frames.mask).adjoint(frames.data) / (ny * nx)
    else:
        n_frames, n_coils = frames.data.shape[:2]
        data = frames.data.reshape(n_frames, n_coils, frames.spokes, frames.samples)
        trajectory = frames.trajectory.reshape(n_frames, frames.spokes, frames.samples, 2)
        if np.all(trajectory == trajectory[:1]):  # multi-inversion: one NUFFT plan for all frames
            shared = data.reshape(1, n_frames * n_coils, frames.spokes, frames.samples)
            images = grid_frames(shared, trajectory[:1], (ny, nx)).reshape(n_frames, n_coils, ny, nx)
        else:
            images = grid_frames(data, trajectory, (ny, nx))
    return images, frames.frame_of_tr
