"""The reconstruction pipeline: raw data file → validated inputs → IRGNM (CG or FISTA inner
solver) → maps file.

Steps: read and validate (no heavy work before this passes), the receiver phase convention and
noise prewhitening (service/conditioning.py), organise acquisitions into frames, SVD coil
compression, Fourier operator and normalisation, support mask and data scaling from a
quick gridding, the Bloch setup from the protocol, the Bloch model-based problem, IRGNM, and
the maps (T1, T2 [s], M0, coils, B1) written atomically.
"""
from __future__ import annotations

import gc
import sys
import time
from dataclasses import dataclass, replace
from typing import Protocol

import numpy as np
from scipy import ndimage

from blochmap.service.conditioning import (coil_warnings, coils_as_read, decide_receiver_phase,
                                           prewhiten, with_receiver_phase)
from blochmap.service.config import B1_STEPS, DEFAULT_STEPS, ReconConfig
from blochmap.service.errors import InputError
from blochmap.service.frames import (Frames, band_limited_m0, bound_warning,
                                     cartesian_binning_warning, compress_coils,
                                     fourier_normalisation, fourier_operator, frame_demand,
                                     frame_length_warning, gridded_evidence, gridded_magnitude,
                                     left_out_warning, m0_checkerboard_warning, organise_frames,
                                     receiver_phases, sequence_of, shorter_frames, support_mask,
                                     unused_trs_note)
from blochmap.service.initial import pixelwise_initial
from blochmap.service.io.raw import BSSFP_TYPES
from blochmap.service.units import PLAUSIBLE_FLIP_ANGLE, refuse_off_resonance
from blochmap.solver.bloch_model import BlochSetup, BlochSignalModel, binning_matrix, simulate_frames
from blochmap.solver.coils import SobolevWeighting, apply_coil_matrix, root_sum_of_squares
from blochmap.solver.fourier import WeightedNUFFT, convolution_grid
from blochmap.solver.moba import BOUNDS, DEFAULT_INITIAL, MapLayout, MobaProblem, RegularizationSettings
from blochmap.solver.optimize import IrgnmSettings, irgnm
from blochmap.solver.parameters import Param
from blochmap.solver.protocols import ENCODED_RATES, LONGEST_BSSFP_TR, encoded_rates
from blochmap.solver.sequence import RFPulse
from blochmap.solver.slice_profile import SliceProfile
from blochmap.solver.subspace import box_shape, support_box


def bloch_setup(raw, frames: Frames, config: ReconConfig) -> BlochSetup:
    """The sequence of the protocol, frame binning and the slice-profile model; the ODE
    parameters are the rates the sequence encodes (:func:`estimated_rates`)[, B1]."""
    sequence = sequence_of(raw)
    n_frames = int(frames.frame_of_tr.max()) + 1
    if config.slice_spins > 1:
        pulses = [block.shape for block in sequence.blocks if isinstance(block, RFPulse)]
        if not pulses:
            raise InputError(f"{raw.source}: slice_spins needs a sequence with RF pulses")
        profile = SliceProfile.from_pulse(pulses[0], config.slice_spins, 1.0)
        profile = SliceProfile(tuple(np.asarray(profile.scales) * config.kss), profile.weights)
    else:
        profile = SliceProfile.constant(config.kss)
    parameters = estimated_rates(raw.protocol) + ((Param.B1,) if config.estimate_b1 else ())
    binning = binning_matrix(frames.frame_of_tr, n_frames, sequence.receiver_phases())
    return BlochSetup(sequence, binning, profile,
                      parameters, rtol=config.rtol, atol=config.rtol * 1e-2)


B1_RANGE = BOUNDS[Param.B1]  #: relative B1 the reconstruction accepts in a given map


def nearest_measured(values: np.ndarray, measured: np.ndarray) -> np.ndarray:
    """`values` with every voxel outside `measured` taken from its nearest measured voxel (a
    masked B1 or B0 map where the dilated support reaches beyond the mask)."""
    nearest = ndimage.distance_transform_edt(~measured, return_distances=False,
                                             return_indices=True)
    return values[tuple(nearest)]


def measured_b1(b1_map: np.ndarray, support: np.ndarray, source: str) -> tuple:
    """(B1 map to simulate with, note or None): a measured relative B1 map checked on the
    support.  Its voxels without a value (0, e.g. outside a masked map, where the dilated
    support reaches beyond the object) take the nearest measured value; measured values outside
    :data:`B1_RANGE` (noise at the object's edge) are clipped to it; the note says how many of
    either.  No measured voxel in the support, or a median there outside :data:`B1_RANGE` (a
    map in percent or in degrees), is an InputError."""
    measured = b1_map > 0
    inside = b1_map[support & measured]
    if inside.size == 0:
        raise InputError(f"{source}: the B1 map has no value above 0 inside the support "
                         f"({int(support.sum())} voxels)")
    low, high = B1_RANGE
    median = float(np.median(inside))
    if not low <= median <= high:
        raise InputError(f"{source}: the B1 map's median inside the support is {median:.3g}; "
                         f"relative B1 (1 = the nominal flip angle) must lie in [{low:g}, "
                         f"{high:g}] (is the map in percent or in degrees?)")
    notes = []
    missing = support & ~measured
    if missing.any():
        b1_map = nearest_measured(b1_map, measured)
        notes.append(f"no value (0) in {int(missing.sum())} of the {int(support.sum())} "
                     f"support voxels: the nearest measured B1 is used there")
    beyond = support & measured & ((b1_map < low) | (b1_map > high))
    if beyond.any():
        b1_map = np.clip(b1_map, low, high)
        notes.append(f"{int(beyond.sum())} support voxels outside {low:g}–{high:g}: clipped "
                     f"to it")
    return b1_map, ("the B1 map has " + "; ".join(notes)) if notes else None


B0_MISSING = 0.4
"""Share of the first support without a B0 value above which that line is a warning (a map
of another position, or masked far inside the object)."""


def measured_b0(b0_map: np.ndarray, support: np.ndarray, protocol, name: str,
                source: str = "") -> tuple:
    """(Δf map [Hz] to simulate with, log lines) of a measured off-resonance map: its voxels
    without a value (NaN, a masked field map) take the nearest measured value.  The lines give
    its range on the (first, dilated) support and the voxels without a value (a warning beyond
    :data:`B0_MISSING` of it), and, for bSSFP, warn about voxels near a band (within 5 % of the
    band spacing 1/TR of an odd multiple of 1/(2·TR)), where the signal, and with it T1 and T2,
    hangs on Δf to a fraction of a hertz, and about a tenth of the support beyond 1/(4·TR)
    (a map in rad/s?).  A map without a value in the support is an InputError."""
    measured = ~np.isnan(b0_map)
    if not (support & measured).any():
        raise InputError(f"{source or name}: the B0 map {name} has no value (all NaN) inside the "
                         f"support ({int(support.sum())} voxels)")
    filled = nearest_measured(b0_map, measured)
    inside = filled[support]
    refuse_off_resonance(f"{source or name}: the B0 map {name} (on the support)",
                         float(np.abs(inside).max()))
    lines = [f"off-resonance fixed to the measured B0 map {name} ({inside.min():+.3g} … "
             f"{inside.max():+.3g} Hz on the support, median {np.median(inside):+.3g} Hz)"]
    missing = int(np.count_nonzero(support & ~measured))
    if missing:
        lines.append(f"{'warning: ' if missing > B0_MISSING * support.sum() else ''}the B0 map "
                     f"has no value (NaN) in {missing} of the first support's "
                     f"{int(support.sum())} voxels (the dilated mask): the nearest measured Δf "
                     "is used there")
    if protocol.sequence_type in BSSFP_TYPES:
        band = 1.0 / (2.0 * protocol.tr)
        between = np.abs((np.abs(inside) / band - 1.0) % 2.0 - 1.0)  # 1 at a band, 0 centred
        near = int(np.count_nonzero(between > 0.9))
        if near:
            lines.append(f"warning: {near} of the {inside.size} support voxels lie within "
                         f"{0.1 * band:.3g} Hz of a bSSFP band (Δf = ±{band:.4g} Hz, odd "
                         "multiples of 1/(2·TR)): their T1 and T2 hang on the B0 map's accuracy")
        high = float(np.percentile(np.abs(inside), 90))
        if high > band / 2:
            lines.append(f"warning: a tenth of the support has |Δf| ≥ {high:.4g} Hz, beyond "
                         f"1/(4·TR) = {band / 2:.4g} Hz, where bSSFP's T1 and T2 hang on Δf; "
                         "the map must be in Hz (is it in rad/s?)")
    return filled, lines


def estimated_rates(protocol) -> tuple:
    """The relaxation rates the sequence of ``protocol`` encodes, estimated as maps: R1, R2 for
    the bSSFP family, R1 alone for FLASH (solver/protocols.py ``ENCODED_RATES``); for a
    sequence file, what the rule of ``protocols.encoded_rates`` finds in its blocks."""
    if protocol.sequence is not None:
        return encoded_rates(protocol.sequence)
    return ENCODED_RATES[protocol.sequence_type]


def fixed_parameters_note(protocol, config: ReconConfig) -> str | None:
    """The log line naming the parameters held fixed because the sequence does not encode them
    (None when every relaxation rate of a named sequence type is estimated; a sequence file
    always gets its line)."""
    rates = estimated_rates(protocol)
    estimated = ["T1"] + (["T2"] if Param.R2 in rates else []) + ["M0"] + \
        (["B1"] if config.estimate_b1 else [])
    if protocol.sequence is not None:
        why = (f"T2 fixed at {config.t2_init:g} s (spoiled: every readout follows one RF pulse "
               "after a spoiler at the same delay, so T2 only scales the signal)"
               if Param.R2 not in rates else
               "T2 estimated (not a spoiled train with one readout delay)")
        return f"sequence file {protocol.seq_file}: {why}; estimating {', '.join(estimated)}"
    if Param.R2 in rates:
        return None
    return (f"{protocol.sequence_type}: T2 fixed at {config.t2_init:g} s (spoiled gradient echo "
            f"does not encode T2); estimating {', '.join(estimated)}")



def plausibility_warnings(protocol) -> list:
    """Log lines for protocol values that are valid but look like a unit mistake (TR in
    milliseconds under tr_s, a flip angle in radians), a missing value (an IR-FLASH TI of 0,
    the default) or one the model does not use (a TI with IR-bSSFP, bSSFP or FLASH): the
    reconstruction goes on with them."""
    if protocol.sequence is not None:  # a sequence file: its own times and angles
        return []
    warnings = []
    if "bSSFP" in protocol.sequence_type and protocol.tr > LONGEST_BSSFP_TR:  # IR-bSSFP, bSSFP
        warnings.append(f"warning: TR {protocol.tr:g} s is long for {protocol.sequence_type} "
                        f"(TRs of a few ms); tr_s and te_s are in seconds, not milliseconds")
    if protocol.sequence_type == "IR-bSSFP" and protocol.ti > 0:
        warnings.append(f"warning: TI {protocol.ti:g} s is not modelled for IR-bSSFP: its timing "
                        "is the thesis's and BART's (the α/2 preparation right after an ideal "
                        "inversion at t = 0, the first TR at TR/2); if the scan waited TI before "
                        "the preparation, T1 comes out biased: describe that timing in a "
                        "sequence file (seq_file, docs/physics.md)")
    if protocol.sequence_type == "FLASH" and protocol.ti > 0:
        warnings.append(f"warning: TI {protocol.ti:g} s is not used: FLASH has no inversion; for "
                        "an inversion-prepared scan set sequence_type 'IR-FLASH' (--protocol)")
    if protocol.sequence_type == "bSSFP" and protocol.ti > 0:
        warnings.append(f"warning: TI {protocol.ti:g} s is not used: bSSFP has no inversion; "
                        "'IR-bSSFP' models an inversion right before the α/2 preparation, and a "
                        "scan that waited TI after it needs a sequence file (seq_file, "
                        "docs/physics.md)")
    if protocol.sequence_type == "IR-FLASH" and protocol.ti == 0:
        warnings.append("note: IR-FLASH with TI 0 s (the first TR starts at the inversion); "
                        "if the scan had an inversion time, give ti_s (header TI or --protocol)")
    angles = protocol.flip_angles_deg or (protocol.flip_angle_deg,)
    if max(angles) < PLAUSIBLE_FLIP_ANGLE:
        warnings.append(f"warning: flip angle {max(angles):g}° is tiny; flip angles are in "
                        "degrees, not radians")
    return warnings


def b1_warnings(protocol, config: ReconConfig, has_b1_map: bool = False) -> list:
    """The log line for estimate_b1 on a constant flip angle (not a sequence file, whose
    angles it does not inspect): B1 only scales that angle, which T2 (and M0) mimic, so the
    run goes on but its B1 and T2 are not measurements (docs/reconstruction.md: B1 18 % off,
    T2 37 %, on the 32² phantom with a slice profile).  Without a B1 map and without
    estimate_b1, a sequence that encodes T2 gets a note that B1 = 1 is assumed."""
    if not config.estimate_b1 and not has_b1_map and Param.R2 in estimated_rates(protocol):
        return ["note: B1 taken as 1 (no --b1-map); bSSFP's T2 follows the real flip angle "
                "(B1 0.85: T2 +28 … +38 % in a test)"]
    if not config.estimate_b1 or protocol.sequence is not None or protocol.variable_flip_angles:
        return []
    return [f"warning: estimating B1 with a constant flip angle ({protocol.flip_angle_deg:g}°): "
            "B1 cannot be told apart from T2 there, so the B1 and T2 maps are not measurements; "
            "a variable flip-angle train encodes B1 (docs/reconstruction.md)"]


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
        of the first's (the model does not explain the data), when the run stopped while the
        regularization still held the maps back (:meth:`stopped_early`), and whenever a
        residual is not finite (NaN maps)."""
        if not all(np.isfinite(report.residual) for report in self.reports):
            return False
        if self.stopped_early():
            return False
        return self.reports[-1].residual <= CONVERGED_FRACTION * self.reports[0].residual

    def stopped_early(self) -> bool:
        """Whether the run ended while α was still above :data:`SETTLED_ALPHA` × its first value
        (and still falling: not at ``alpha_min``) and the residual still changed by more than
        :data:`SETTLED_CHANGE` between the last two steps (each step's residual is the one it
        starts from).  Then the maps lie between the initial guess and the data's: too few
        ``steps`` (one step, α = α0, always).  The default 14 steps end at α0·3⁻¹³."""
        if not self.reports:
            return False
        first, last = self.reports[0].alpha, self.reports[-1].alpha
        at_floor = len(self.reports) > 1 and last >= self.reports[-2].alpha
        if at_floor or last <= SETTLED_ALPHA * first:
            return False
        if len(self.reports) < 2:
            return True
        before, now = self.reports[-2].residual, self.reports[-1].residual
        return abs(before - now) > SETTLED_CHANGE * before


CONVERGED_FRACTION = 0.5
"""A reconstruction whose final residual stays above this fraction of the first has failed."""
SETTLED_ALPHA = 1e-5
"""α / α0 below which the regularization no longer holds the maps back (the default 14 steps
end at 3⁻¹³ = 6e-7; the shared tubes24 file's residual levels off from step 12, α 3⁻¹¹ = 6e-6,
while at 2–11 steps its maps are still on the way: at 3 steps the worst tube T1 −28.7 %, T2
+85.8 %)."""
SETTLED_CHANGE = 0.01
"""Relative change of the residual between the last two steps below which a run that ended
at a larger α still counts as settled (e.g. a faster ``reduction`` or a larger ``alpha_min``)."""
NOT_CONVERGED_HINT = ("the model does not explain the data; likely causes: the receiver phase "
                      "(--protocol receiver_phase = 'rf' or 'fixed'), the protocol (TR, TE, flip "
                      "angle, RF pulse), the sequence type (sequence_type: an inversion-"
                      "prepared scan read as bSSFP, or the other way round), or trajectory units "
                      "(cycles per FOV)")


def stderr_log(message: str) -> None:
    """The default ``log`` of a reconstruction: one line on standard error (in one write from
    the command line, service/cli.py ``whole_lines``)."""
    print(message, file=sys.stderr)


def reconstruct(raw, config: ReconConfig, log=None, bloch_factory=BlochSignalModel,
                b1_map: np.ndarray | None = None, normal_factory=None,
                b0_map: np.ndarray | None = None) -> Reconstruction:
    """Run the whole reconstruction on validated raw data (no I/O); ``b1_map`` (relative B1)
    and ``b0_map`` (off-resonance Δf [Hz]) are measured maps the model is fixed to.

    ``bloch_factory(setup)`` builds the Bloch model (serial or distributed);
    ``normal_factory(fourier)``, if given, builds the FᴴF used in the inner iterations
    (e.g. split over MPI ranks by frames); default: the Fourier operator's own normal.
    """
    start = time.perf_counter()
    said, tell = set(), log or stderr_log

    def first(line: str) -> None:  # what the first run said: a second run does not say it again
        said.add(line)
        tell(line)

    run = (bloch_factory, b1_map, normal_factory, b0_map)
    outcome = _reconstruct_once(raw, config, first, *run)
    if isinstance(outcome, Reconstruction):
        return outcome
    # the first run's problem and frames are gone (they lived in its call): the second run
    # reuses their memory instead of adding to it
    gc.collect()
    again = _reconstruct_once(raw, replace(config, spokes_per_frame=outcome,
                                           frame_refinement="off"),
                              lambda line: line in said or tell(line), *run)
    return replace(again, seconds=time.perf_counter() - start)


def check_input(raw, config: ReconConfig) -> None:
    """InputError for what :func:`reconstruct` would refuse in `raw` before its first
    Gauss-Newton step (the receiver phase, prewhitening, frames, Bloch set-up), without its
    log lines: multi-slice data check every slice so that a bad one is refused before the
    others are reconstructed, not after."""
    raw, frames, _, _ = _framed(raw, config, lambda line: None)
    bloch_setup(raw, frames, config)


def _framed(raw, config: ReconConfig, log) -> tuple:
    """`raw` demodulated by its receiver-phase decision and prewhitened, its frames (before
    coil compression), the receiver phase convention and whether the data were prewhitened,
    with what was decided logged."""
    decision = decide_receiver_phase(raw, receiver_phases(raw), check=True)
    log(f"{raw.source}: {decision.describe()}")
    contradiction = decision.contradiction()
    if contradiction:
        log(f"{raw.source}: {contradiction}")
    raw = with_receiver_phase(raw, decision)
    for line in coil_warnings(raw):  # zero coils; noisy ones without a noise scan
        log(f"{raw.source}: {line}")
    raw, whitening = prewhiten(raw)
    if whitening:
        log(f"{raw.source}: {whitening}")
    frames = organise_frames(raw, config)
    for line in (frames.binning, unused_trs_note(frames)):
        if line:
            log(f"{raw.source}: {line}")
    return raw, frames, decision.convention, whitening is not None


def _reconstruct_once(raw, config: ReconConfig, log, bloch_factory, b1_map, normal_factory,
                      b0_map) -> Reconstruction | int:
    """One reconstruction (:func:`reconstruct`): its result, or the spokes per frame of the
    second run that ``frame_refinement = "auto"`` asks for (logged why)."""
    start = time.perf_counter()
    covariance = raw.noise_covariance
    raw, frames, convention, prewhitened = _framed(raw, config, log)
    rng = np.random.default_rng(config.seed)
    image_shape = tuple(raw.image_shape)
    frames = compress_coils(frames, config, log)
    magnitude = gridded_magnitude(frames, image_shape)
    halves = (magnitude, gridded_magnitude(frames, image_shape, "first"))
    support = support_mask(*halves, threshold=config.mask_threshold)
    if not support.any():
        raise InputError(f"{raw.source}: no voxel of the gridded images lies above mask_threshold "
                         f"{config.mask_threshold:g} × their 99th percentile: nothing to "
                         f"reconstruct")
    left_out = left_out_warning(support, config.mask_threshold, *halves)
    if left_out:
        log(f"{raw.source}: {left_out}")
    data_scale = 1.0 / np.percentile(magnitude[support], 99)
    if b1_map is not None:
        b1_map, note = measured_b1(b1_map, support, raw.source)
        inside = b1_map[support]
        log(f"{raw.source}: B1 fixed to the measured map {config.b1_file or '(given)'} "
            f"({inside.min():.3g} … {inside.max():.3g} on the support)")
        if note:
            log(f"{raw.source}: {note}")
    if b0_map is not None:
        b0_map, lines = measured_b0(b0_map, support, raw.protocol, config.b0_file or "(given)",
                                    raw.source)
        for line in lines:
            log(f"{raw.source}: {line}")
    setup = bloch_setup(raw, frames, config)
    note = fixed_parameters_note(raw.protocol, config)
    if note:
        log(f"{raw.source}: {note}")
    warnings = (*plausibility_warnings(raw.protocol),
                *b1_warnings(raw.protocol, config, b1_map is not None),
                cartesian_binning_warning(raw, frames))
    for warning in filter(None, warnings):  # '' when there is nothing to say
        log(f"{raw.source}: {warning}")
    log(f"{raw.source}: {frames.data.shape[0]} frames × {frames.spokes} spokes, "
        f"{frames.data.shape[1]} coils, {int(support.sum())} voxels in the support")
    evidence = gridded_evidence(*halves)  # the refinement's second look
    problem = _problem(setup, frames, image_shape, support, config, data_scale, rng,
                       bloch_factory, b1_map, raw, normal_factory, b0_map, evidence)
    settings = IrgnmSettings(config.gauss_newton_steps, config.alpha0, config.reduction, config.alpha_min,
                             config.first_inner, config.max_inner, config.power_iterations,
                             config.solver, config.cg_tolerance)
    progress = Progress(log, settings, start, problem)
    as_read = coils_as_read(covariance, frames.compression)  # M0 × the RSS of the coils read
    watch = FrameWatch(problem, raw, frames, config, image_shape, as_read)
    try:
        x, reports = irgnm(problem, problem.initial_guess(), settings, rng,
                           callback=lambda step: progress.finished(step, watch.stopped,
                                                                   watch.caveat()),
                           on_linearized=progress.linearized, stop=watch)
    finally:
        progress.flush()
    refined_out = int(np.count_nonzero(support & ~problem.support))  # 0 if it did not run
    support = problem.support
    maps = _output_maps(problem, x, support, data_scale, as_read)
    if b0_map is not None:  # the Δf [Hz] the model used (its no-value voxels filled)
        maps["B0"] = b0_map
    close_problem(problem)
    spokes, why = watch.second if watch.stopped else shorter_frames_for(
        maps, support, raw, frames, config, image_shape, log)
    if spokes is not None:  # the maps show tissue that relaxes within the frames: again
        seen = (f", seen after Gauss-Newton steps {reports[-2].step + 1} and "
                f"{reports[-1].step + 1} of {settings.steps}" if watch.stopped else "")
        log(f"{raw.source}: {why} {'of' if why.endswith('frames') else 'in frames of'} "
            f"{frames.spokes} TRs ({1e3 * frames.spokes * raw.protocol.tr:.0f} ms): "
            f"reconstructing again in frames "
            f"of {spokes} TRs (frame_refinement auto{seen})")
        return spokes
    warnings = (frame_length_warning(maps, support, raw, frames), bound_warning(maps, support),
                m0_checkerboard_warning(maps["M0"], frames, config, refined_out))
    for warning in filter(None, warnings):  # '' when there is nothing to say
        log(f"{raw.source}: {warning}")
    maps["M0"] = band_limited_m0(maps["M0"], frames, support)  # after the warning that needs all
    result = Reconstruction(maps, reports, support, time.perf_counter() - start,
                            convention, prewhitened)
    if result.stopped_early():
        change = (f", the residual still moving ({reports[-2].residual:.4g} → "
                  f"{reports[-1].residual:.4g})" if len(reports) > 1 else "")
        log(f"{raw.source}: warning: not converged: stopped after {len(reports)} Gauss-Newton "
            f"step{'s' if len(reports) > 1 else ''} at α {reports[-1].alpha:.3g}{change}, where "
            f"the regularization still holds the maps near the initial guess; give more --steps "
            f"(the default is {DEFAULT_STEPS}, {B1_STEPS} with B1 estimated)")
    elif not result.converged:
        log(f"{raw.source}: warning: the residual fell only from {reports[0].residual:.4g} to "
            f"{reports[-1].residual:.4g}: {NOT_CONVERGED_HINT}")
    return result


FRAME_STACK_BYTES = 2 ** 28
"""``frame_refinement`` reconstructs again in shorter frames only while a stack of coil images
of all frames (complex128, frames × coils × ny × nx) stays within this (256 MiB): the forward
model and Jᴴ hold a few such stacks at once.  At 192² with 6 coils, 280 frames of 4 TRs (a
stack of 0.92 GiB) took one process from 1.8 to 4.9 GB resident; 64² with 8 coils allows 512
frames (independent NIST-like 64² data, 8 coils: 0.42 GB in 40 frames, 0.94 GB for both runs)."""


def shorter_frames_for(maps: dict, support: np.ndarray, raw, frames: Frames,
                       config: ReconConfig, image_shape, log) -> tuple[int | None, str]:
    """(spokes per frame of a second reconstruction, why) where ``frame_refinement = "auto"``
    and the maps' interior voxels show tissue that relaxes within the frames
    (:func:`frame_demand`, :func:`second_run_frames`), else (None, ''); a note when memory
    forbids it (:data:`FRAME_STACK_BYTES`)."""
    if config.frame_refinement != "auto":
        return None, ""
    demand = frame_demand(maps, support, raw, frames, interior=True)
    spokes, note = second_run_frames(demand, frames, image_shape)
    if note:
        log(f"{raw.source}: {note}")
    if spokes is None:
        return None, ""
    return spokes, " and ".join(filter(None, demand.reasons()))


def second_run_frames(demand, frames: Frames, image_shape) -> tuple[int | None, str]:
    """(spokes per frame, '') of the second run that ``demand`` asks for (:func:`shorter_frames`),
    (None, note) when its frames' stack of coil images would exceed :data:`FRAME_STACK_BYTES`,
    (None, '') when it asks for none."""
    spokes = shorter_frames(demand, frames)
    if spokes is None:
        return None, ""
    count = frames.data.shape[0] * frames.spokes // spokes  # the TRs in frames now
    stack = count * frames.data.shape[1] * image_shape[0] * image_shape[1] * 16  # bytes
    if stack > FRAME_STACK_BYTES:
        return None, (f"note: no second run in frames of {spokes} TRs (frame_refinement auto): "
                      f"its {count} frames would hold {stack / 2 ** 30:.1f} GiB in each stack "
                      f"of coil images (more than {FRAME_STACK_BYTES / 2 ** 30:g} GiB); "
                      f"--spokes-per-frame {spokes} runs them")
    return spokes, ""


FRAME_CHECK_ALPHA = 2e-4
"""The first run of ``frame_refinement = "auto"`` looks at its maps after each Gauss–Newton
step of α at or below this (the defaults, α 1 reduced 3× per step: from step 9 of 14 on).  On
data with and without such tissue (blochmap's 32² short tubes, independent NIST-like 64² and
32² sets, a long-T1 64² set, the shared files, the demo, the thesis's 192² phantom; December
24), no interior voxel had T1* within the frames before step 9, the five files whose final
maps show it showed it after every step from 9 on, and T2 above 0.75 × T1 came and went after
steps 7–9 on three sets without such tissue (5–37 voxels): only T1* is judged during the run,
T2 against T1 after it (docs/reconstruction.md, "Frames that shorten")."""


class FrameWatch:
    """irgnm's ``stop`` for ``frame_refinement = "auto"``: True once the maps of two consecutive
    Gauss–Newton steps of α ≤ :data:`FRAME_CHECK_ALPHA`, not the last step, show interior tissue
    whose T1* lies within the frames (:func:`frame_demand`) and the second run it asks for fits
    in memory (:func:`second_run_frames`).  The rest of the first run would be thrown away: it
    ends there, and the maps of its last step decide as after a whole run (the same demand)."""

    def __init__(self, problem, raw, frames: Frames, config: ReconConfig, image_shape,
                 as_read=None):
        self.problem, self.raw, self.frames = problem, raw, frames
        self.config, self.image_shape, self.as_read = config, image_shape, as_read
        self.seen = 0  # consecutive steps whose maps showed it
        self.stopped = False
        self.second: tuple[int | None, str] = (None, "")  # (spokes per frame, why) once stopped

    def __call__(self, report, x: np.ndarray) -> bool:
        if self.config.frame_refinement != "auto" or report.alpha > FRAME_CHECK_ALPHA \
                or report.step + 1 >= self.config.gauss_newton_steps:
            self.seen = 0  # the last step's maps are judged after the run
            return False
        support = self.problem.support
        maps = _output_maps(self.problem, x, support, 1.0, self.as_read)  # M0's ratios count
        demand = frame_demand(maps, support, self.raw, self.frames, interior=True)
        spokes = None
        if demand is not None and demand.fast is not None:
            spokes = second_run_frames(demand, self.frames, self.image_shape)[0]
        self.seen = self.seen + 1 if spokes is not None else 0
        self.stopped = self.seen >= 2
        if self.stopped:
            self.second = (spokes, " and ".join(filter(None, demand.reasons())))
        return self.stopped

    def caveat(self) -> str:
        """'' or why the ETA of the step just judged may be low: its maps showed it once."""
        if self.seen != 1:
            return ""
        return (" (may be low: these maps show tissue whose T1* lies within the frames; if the "
                "next step's do too, the run starts again in frames of 4 TRs)")


def close_problem(problem) -> None:
    """Release the problem's Bloch model and Fourier parts (their MPI blocks on the workers)."""
    problem.bloch.close()
    for part in (problem.fourier, problem.fourier_normal):
        getattr(part, "close", lambda: None)()


def _problem(setup, frames, image_shape, support, config, data_scale, rng, bloch_factory,
             b1_map, raw=None, normal_factory=None, b0_map=None, evidence=None):
    rates = tuple(p for p in setup.parameters if p != Param.B1)
    layout = MapLayout((*rates, Param.M0) + ((Param.B1,) if config.estimate_b1 else ()))
    initial_signal, _ = simulate_frames(setup, [1 / config.t1_init], [1 / config.t2_init], [1.0])
    initial = dict(DEFAULT_INITIAL)
    initial[Param.R1] = 1 / config.t1_init
    initial[Param.R2] = 1 / config.t2_init
    if config.init == "pixelwise" and Param.R2 in layout.maps and raw.protocol.sequence is None:
        t1, t2 = pixelwise_initial(raw, config, support)
        initial[Param.R1], initial[Param.R2] = 1 / t1, 1 / t2
    initial[Param.M0] = 1.0 / np.mean(np.abs(initial_signal))
    n_coils = frames.data.shape[1]
    # under MPI (a normal factory) the ranks share the cores: one finufft thread each
    fourier = fourier_operator(frames, image_shape, config.kspace_taper,
                               threads=None if normal_factory is None else 1)
    data = frames.data * data_scale
    if isinstance(fourier, WeightedNUFFT):
        data = fourier.weight_data(data)
    fourier_normal = None if normal_factory is None else normal_factory(fourier)
    if hasattr(fourier_normal, "split_fourier"):  # the per-step NUFFTs by frames, like FᴴF
        fourier = fourier_normal.split_fourier(fourier)
    return MobaProblem(
        bloch_factory(setup), fourier, data,
        support, SobolevWeighting((n_coils, *image_shape)), layout, initial,
        RegularizationSettings(config.regularization, config.wavelet_weight,
                               smoothing=config.smoothing,
                               edge_threshold=config.edge_threshold),
        fixed_b1=b1_map, off_resonance=None if b0_map is None else 2 * np.pi * b0_map,
        manual_scales={Param[k]: v for k, v in config.scales.items()},
        fourier_scale=fourier_normalisation(frames, image_shape, rng),
        support_refinement=(config.refine_step, config.refine_threshold)
        if config.refine_step else None, support_evidence=evidence,
        fourier_normal=fourier_normal,
        subspace_tolerance=config.subspace_tolerance,
        fixed_r2=None if Param.R2 in layout.maps else 1 / config.t2_init,
        preconditioning=config.inner_preconditioner)


GROWING_RANK = 1.2
"""A step whose temporal subspace holds this many times the curves of the finished steps'
inner iterations on average marks the ETA "may be low": it costs the steps to come at the next
step's subspace (:func:`rank_scale`), and a growing subspace may grow further
(docs/reconstruction.md, "The next step's subspace in the cost per iteration")."""


RANK_COST_EXPONENT = 1.3
"""An inner iteration in a K-curve subspace costs about K^1.3 (the subspace convolution, its
dominant part, measured December 22: K 6 → 7 → 13 → 24 took ×1.22, ×2.78, ×6.3 on a 150-pixel
box with 6 coils, ×1.19, ×3.2, ×5.3 on a 26-pixel box with 4)."""


def rank_scale(history: list, next_rank: int | None) -> float:
    """Cost of an inner iteration in the next step's subspace (``next_rank`` curves) over the
    pooled cost of the finished steps of ``history`` ((rank, iterations) per step), by
    :data:`RANK_COST_EXPONENT`; 1 without a subspace on either side."""
    ranked = [(r, n) for r, n in history if r]
    iterations = sum(n for _, n in ranked)
    if not next_rank or not iterations or len(ranked) != len(history):
        return 1.0
    pooled = sum(n * r ** RANK_COST_EXPONENT for r, n in ranked) / iterations
    return next_rank ** RANK_COST_EXPONENT / pooled


def eta_caveat(history: list, next_rank: int | None = None) -> str:
    """'' or why the ETA after the last of ``history`` ((subspace rank or None for the exact
    normal, inner iterations) per finished step) may be off, given ``next_rank``, the subspace
    rank of the step to come (None: the exact normal): a lower bound when the inner solver left
    the subspace for the exact normal in this step or leaves it in the next; "may be low" when
    this or the next step's subspace holds :data:`GROWING_RANK` times the iteration-weighted
    mean rank of all finished steps (it may grow further)."""
    rank, _ = history[-1]
    ranked = [(r, n) for r, n in history if r]
    if rank is None:
        if len(history) > 1 and history[-2][0]:
            return (" (a lower bound: the inner solver left the temporal subspace for the exact "
                    "normal in this step, which costs more per iteration)")
        return ""
    if next_rank is None:
        return (" (a lower bound: the inner solver leaves the temporal subspace for the exact "
                "normal in the next step, which costs more per iteration)")
    iterations = sum(n for _, n in ranked)
    mean = sum(r * n for r, n in ranked) / iterations if iterations else rank
    grown, which = max((rank, "this"), (next_rank, "the next"))
    if grown >= GROWING_RANK * mean:
        return (f" (may be low: the subspace has {grown} curves in {which} step against "
                f"{mean:.0f} on average so far, and may grow further)")
    return ""


LINEARIZE_FIXED = 0.4
"""Share of a Gauss–Newton step's linearization that does not shrink with the support's voxels
(the NUFFT of the model, the rescaling, the set-up of each CVODE tile): a support refined
to 54 % of its voxels made the linearization 0.74× as long (32² multi-inversion, December 23, late;
0.4 + 0.6·0.54 = 0.72), 95 % made it 0.97× (BART's tubes at 32²)."""


ITERATION_FIXED = 0.3
"""Share of an inner iteration in a temporal subspace that does not shrink with the points of the
convolution grid of the support's box (the coils' weighting W, Wᴴ and the penalty on the whole
image, Python's own time per call): boxes of 0.66× the grid points made the iterations 0.78×
as long (32² multi-inversion) and 0.74× (BART's tubes at 32²); 0.3 + 0.7·0.66 = 0.76."""


@dataclass(frozen=True)
class SupportSize:
    """What a Gauss–Newton step's cost scales with: the support's voxels and the points of the
    temporal-subspace convolution grid of its bounding box (solver/subspace.py
    ``support_box``, solver/fourier.py ``convolution_grid``)."""
    voxels: int
    grid_points: int

    @classmethod
    def of(cls, support: np.ndarray) -> "SupportSize":
        grid = convolution_grid(box_shape(support_box(support)))
        return cls(int(np.count_nonzero(support)), grid[0] * grid[1])

    def scales(self, reference: "SupportSize") -> tuple[float, float]:
        """(linearization, inner iteration) cost of a step on this support over one on
        ``reference`` (:data:`LINEARIZE_FIXED`, :data:`ITERATION_FIXED`)."""
        if self == reference or not reference.voxels:
            return 1.0, 1.0
        return (LINEARIZE_FIXED + (1 - LINEARIZE_FIXED) * self.voxels / reference.voxels,
                ITERATION_FIXED
                + (1 - ITERATION_FIXED) * self.grid_points / reference.grid_points)


class ProgressProblem(Protocol):
    """What :class:`Progress` reads of the problem (solver/moba.py ``MobaProblem``)."""

    #: the last linearization (its ``subspace_rank``: curves of the inner solver's temporal
    #: subspace, or None for the exact normal), None before the first
    derivative: object | None
    #: the support (ny, nx) bool of the step being solved
    support: np.ndarray

    def support_forecast(self, x: np.ndarray, step: int,
                         voxels: int | None = None) -> tuple | None:
        """(refinement step, support it would keep at x — with ``voxels``, the level set of the
        same image that keeps at most that many) while a support refinement is still to come
        after ``step`` began, else None."""


SHRINK_FROM_STEP = 1
"""The first step whose forecast a shrinking one is extrapolated from (:class:`Progress`): the
forecast at step 0 is that of the initial guess, whose coils do not yet hold the image."""

SHRINK_FLOOR = 0.5
"""The extrapolated count keeps at least this share of the latest forecast (:class:`Progress`):
the support kept at the refinement was 0.72, 0.90 and 0.95 of the forecast after step 2 (32² and
64² multi-inversion, BART's tubes; December 24), and two steps of a steep early drop must not
cost the rest of the run on a sliver."""


class Progress:
    """The log line of every Gauss–Newton step (irgnm's ``callback`` :meth:`finished` and
    ``on_linearized`` :meth:`linearized`): residual, α, inner iterations, elapsed, ETA.

    The ETA's cost per inner iteration is that of the next step's subspace
    (:func:`rank_scale`: K^1.3 against the finished steps').  It pools only the finished steps
    on the support of the last one; the steps to come are costed on theirs
    (:class:`SupportSize`): after the support refinement on the refined one, and before it, from
    the refinement's step on, on the support the refinement would keep at the latest x (the
    problem's ``support_forecast``).  That support shrinks over the steps before the
    refinement as the images sharpen (32² multi-inversion: 862, 721, 614 of 953 voxels after
    steps 1–3, 517 kept at step 5), so once two forecasts after finished steps have shrunk,
    the count is extrapolated geometrically to the refinement's step (721 · (721/862)² ≈ 504)
    and the steps are costed on the level set of the latest image that keeps that many
    (docs/reconstruction.md, "A shrinking forecast, extrapolated").  Without a temporal
    subspace only the linearization is scaled (the exact normal's FFTs cover the whole image).

    With CG in a temporal subspace a step's line waits for the next step's linearization,
    whose normal operator tells the next step's subspace, whose cost the ETA then uses; when
    the subspace is still growing, or the solver leaves it, the line says why the ETA may be low
    (:func:`eta_caveat`).  Elapsed and ETA stay those at the
    end of the step; :meth:`flush` writes a line still waiting (a run that stopped)."""

    def __init__(self, log, settings: IrgnmSettings, start: float, problem: ProgressProblem):
        self.log, self.settings, self.start, self.problem = log, settings, start, problem
        self.done, self.history, self.sizes = [], [], []
        self._waiting = None  # the line up to the ETA of the last finished step
        self._forecast = None  # (step, SupportSize) of the support refinement to come
        #: (voxels forecast after steps k − 1 and k, k) when extrapolated from them, else None
        self._shrinking = None
        self._previous = None  # (step, voxels the refinement would keep at its x)
        self._note = ""  # the caveat of the last finished step's line, first of all

    def finished(self, step, last: bool = False, note: str = "") -> None:
        """``last``: the run ends with this step before its planned steps (frame_refinement's
        :class:`FrameWatch`): its line has no ETA, the run having no time left of its own;
        ``note``: why the ETA may be low, before any other caveat (:meth:`FrameWatch.caveat`)."""
        self._note = note
        self.done.append(step)
        self.sizes.append(SupportSize.of(self.problem.support))
        elapsed = time.perf_counter() - self.start
        settings = self.settings
        inner = f"{step.inner_iterations} FISTA iterations"
        if settings.inner_solver == "cg":
            inner = f"{step.inner_iterations} CG iterations (at most {settings.inner(step.step)})"
        derivative = self.problem.derivative
        rank = derivative.subspace_rank if derivative is not None else None
        if rank:
            inner += f" in a {rank}-curve subspace"
        self.history.append((rank, step.inner_iterations))
        head = (f"Gauss-Newton step {step.step + 1}/{settings.steps}: residual "
                f"{step.residual:.4g}, α {step.alpha:.3g}, {inner}, elapsed {elapsed:.1f} s")
        if last:
            self.log(head)
        elif step.step + 1 >= settings.steps:
            self._write(head, self._eta(rank), "")
        elif settings.inner_solver == "cg" and rank:
            self._waiting = head  # until the next step's subspace is known
        else:
            self._write(head, self._eta(rank), eta_caveat(self.history, rank))

    def linearized(self, step: int, derivative, x: np.ndarray) -> None:
        coming = self.problem.support_forecast(x, step)
        self._forecast, self._shrinking = None, None
        if coming is not None:
            refine_step, support = coming
            voxels = int(np.count_nonzero(support))
            previous, self._previous = self._previous, (step, voxels)
            if previous is not None and previous[0] == step - 1 >= SHRINK_FROM_STEP \
                    and voxels < previous[1]:
                target = round(max(voxels * (voxels / previous[1]) ** (refine_step - step),
                                   SHRINK_FLOOR * voxels))
                fewer = self.problem.support_forecast(x, step, max(target, 1))[1]
                if np.count_nonzero(fewer) < voxels:
                    support, self._shrinking = fewer, (previous[1], voxels, step)
            self._forecast = (refine_step, SupportSize.of(support))
        if self._waiting is not None:
            derivative.normal()  # the inner CG's next call returns this one (cached)
            self._release(derivative.subspace_rank)

    def flush(self) -> None:
        if self._waiting is not None:
            self._release(self.history[-1][0])  # no next step: as if it kept the subspace

    def _release(self, next_rank) -> None:
        head, self._waiting = self._waiting, None
        self._write(head, self._eta(next_rank), eta_caveat(self.history, next_rank))

    def _eta(self, next_rank) -> float:
        """Seconds of the steps to come: the finished steps on the last one's support pooled
        (:func:`remaining_seconds`), at the next step's subspace (:func:`rank_scale`) and on
        each step's support (:class:`SupportSize`)."""
        last = self.sizes[-1]
        pooled = [k for k, size in enumerate(self.sizes) if size == last]
        done = [self.done[k] for k in pooled]
        scale = rank_scale([self.history[k] for k in pooled], next_rank)
        current, forecast = SupportSize.of(self.problem.support), self._forecast
        factors = {}
        for k in range(self.done[-1].step + 1, self.settings.steps):
            size = forecast[1] if forecast is not None and k >= forecast[0] else current
            linearize, iteration = size.scales(last)
            factors[k] = (linearize, iteration if next_rank else 1.0)  # exact normal: unscaled
        return remaining_seconds(done, self.settings, scale, factors)

    def _write(self, head: str, eta: float, caveat: str) -> None:
        eta_text = f"{eta:.0f}" if eta >= 10 else f"{eta:.1f}"
        caveat = self._note or caveat or self._refinement_caveat()  # one caveat per line
        self.log(f"{head}, ETA {'> ' if 'lower bound' in caveat else ''}{eta_text} s{caveat}")

    def _refinement_caveat(self) -> str:
        """'' or why the ETA may be high or off: the support refinement still to come would
        drop voxels at the latest x, and the support it keeps shrinks further over the steps
        before it (32² multi-inversion: 862, 721, 614 voxels forecast after steps 1–3 of 953,
        517 kept at step 5; docs/reconstruction.md) — "may be high" on the plain forecast,
        "may be off" on an extrapolated one (:meth:`linearized`)."""
        if self._forecast is None:
            return ""
        step, size = self._forecast
        voxels = int(np.count_nonzero(self.problem.support))
        if step >= self.settings.steps or size.voxels >= voxels:  # no step to come on it
            return ""
        if self._shrinking is not None:
            first, last, after = self._shrinking
            return (f" (may be off: the support refinement at step {step + 1} is costed on "
                    f"{size.voxels} of {voxels} voxels, extrapolated from {first} and {last} "
                    f"after steps {after - 1}–{after})")
        return (f" (may be high: the support refinement at step {step + 1} would keep "
                f"{size.voxels} of {voxels} voxels now, and may keep fewer)")


def remaining_seconds(done: list, settings: IrgnmSettings, scale: float = 1.0,
                      factors: dict | None = None) -> float:
    """Estimated seconds of the Gauss–Newton steps still to come, from the finished ones
    (``done``, their StepReports).  A step costs its linearization (the Bloch simulation, about
    the same every step: the mean so far) and its inner solve, c + b·n for n inner iterations:
    b the inner solver's timed iterations (``timings["iterations"]``, CG and FISTA) over their
    count, pooled over the finished steps, c the mean of the rest (normal operator set-up,
    right-hand side); n for the steps to come the planned min(max_inner, first_inner·2^k) (CG
    may stop earlier).  The first step's linearization and set-up count only while it is the
    only step: they carry one-off set-ups (14–40 % above the second step's at 24²–192²,
    December 23).  A least-squares fit of c and b to the steps' totals, the rule before,
    put b 20–40 % low over steps 1–2 (the set-up's jitter over a 10-iteration difference);
    elapsed time shared over the planned counts said 77 s at step 2 of a run with 23 s to go
    (docs/reconstruction.md).  ``scale`` multiplies b for the steps to come: the next step's
    subspace against the finished ones' (:func:`rank_scale`); ``factors`` maps a step to come
    to the (linearization, iteration) factors of its support (:class:`SupportSize`), c going
    with b."""
    factors = factors or {}
    linearizations = np.array([report.timings.get("linearize", 0.0) for report in done])
    counts = np.array([report.inner_iterations for report in done], float)
    inner = np.array([report.seconds for report in done]) - linearizations
    looping = np.array([report.timings.get("iterations", total)  # untimed: all of it
                        for report, total in zip(done, inner)])
    per_iteration = scale * looping.sum() / max(counts.sum(), 1.0)
    settled = np.array([report.step > 0 for report in done])
    if not settled.any():
        settled[:] = True
    linearize = float(np.mean(linearizations[settled]))
    fixed = max(float(np.mean((inner - looping)[settled])), 0.0)
    total = 0.0
    for k in range(done[-1].step + 1, settings.steps):
        on_linearize, on_inner = factors.get(k, (1.0, 1.0))
        total += on_linearize * linearize + on_inner * (fixed + per_iteration * settings.inner(k))
    return float(total)


def _output_maps(problem: MobaProblem, x, support, data_scale, as_read=None) -> dict:
    """The maps to write; M0 × the RSS of the coils as read (``as_read`` @ the model's coils,
    :func:`coils_as_read`; None: the model's), the coils at RSS 1."""
    maps = problem.physical_maps(x)
    coils = problem.coils(x)
    rss = root_sum_of_squares(coils, coil_axis=0)
    safe = np.where(rss > 0, rss, 1.0)
    read = rss if as_read is None else root_sum_of_squares(
        apply_coil_matrix(as_read, coils, coil_axis=0), coil_axis=0)
    t1 = np.where(support, 1 / np.real(maps[Param.R1]), 0.0)
    m0 = np.where(support, maps[Param.M0] * read / data_scale, 0.0)
    out = {"T1": t1.astype(np.float32)}
    if Param.R2 in problem.layout.maps:  # a fixed T2 (FLASH) is not written as if measured
        out["T2"] = np.where(support, 1 / np.real(maps[Param.R2]), 0.0).astype(np.float32)
    out.update(M0=m0.astype(np.complex64), coils=(coils / safe).astype(np.complex64))
    if Param.B1 in problem.layout.maps:
        out["B1"] = np.where(support, np.real(maps[Param.B1]), 0.0).astype(np.float32)
    return out
