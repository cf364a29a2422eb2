"""Simulation: sequence × tissue → signal at every readout and its parameter sensitivities.

Two paths that agree to integration accuracy:

* ``"reuse"`` (default, path b): each distinct block's affine propagator is computed once per
  voxel (shaped pulses with CVODE, free precession in closed form), consecutive blocks between
  readouts are composed once per distinct pattern, then applied to the state by batched
  per-voxel matrix products for every TR.
* ``"direct"`` (path a): the augmented state is integrated with CVODE through every block.

Without off-resonance and with every pulse along ±x the reuse path keeps only the (y, z) plane
of every group (docs/physics.md, "The (y, z) plane form").  :func:`simulate` returns the whole
result; :func:`simulate_tiles` yields it tile by tile in one reused buffer (bounded memory).
With a ``binning`` matrix B (F, n_readouts) :func:`simulate` returns the frames Σ_n B[f, n]·S_n
instead of the readouts, summed while the readouts are recorded: the reconstruction's Bloch
model never holds all readouts of all voxels (4·V·n complex values: 663 MB for the thesis
protocol's 9239 voxels × 1122 TRs, against 33 MB of frames).

Signals are Mx + i·My; sensitivities are derivatives of the complex signal with respect to R1
[s], R2 [s], M0 and B1, stacked in :class:`blochmap.solver.parameters.Param` order.
"""
from __future__ import annotations

from collections import Counter
from dataclasses import dataclass

import numpy as np

from blochmap.solver import bloch, propagators
from blochmap.solver.cvode import BlockField, BlockIntegrator
from blochmap.solver.parameters import Param, Tissue
from blochmap.solver.sequence import FreePrecession, Inversion, Readout, RFPulse, Sequence, Spoiler
from blochmap.solver.slice_profile import SliceProfile

PATHS = ("reuse", "direct")
DEFAULT_TILE = 4096  #: voxels per CVODE system


@dataclass(frozen=True)
class SimulationResult:
    """Signals (V, n_readouts) complex and sensitivities (4, V, n_readouts) in Param order; (V, F)
    and (4, V, F) for the F frames of a ``binning`` (:func:`simulate`)."""

    signal: np.ndarray
    sensitivity: np.ndarray

    def sensitivities(self) -> dict:
        """Sensitivities by parameter name ("R1", "R2", "M0", "B1")."""
        return {param.name: self.sensitivity[param] for param in Param}


def simulate(sequence: Sequence, tissue: Tissue, path: str = "reuse",
             profile: SliceProfile | None = None, integrator: BlockIntegrator | None = None,
             tile_size: int = DEFAULT_TILE, progress=None,
             binning: np.ndarray | None = None) -> SimulationResult:
    """Simulate ``sequence`` for every voxel of ``tissue``.

    ``profile`` averages isochromats with scaled flip angles (slice profile, or the constant
    k_ss); the B1 sensitivity is with respect to the voxel's B1 (chain rule through the scales).
    ``progress(done, total)`` is called after every tile.  Where every M0 is 1 the signal is
    the same array as the M0 sensitivity (dS/dM0 = S/M0).  With ``binning`` (F, n_readouts)
    the result holds the F frames Σ_n B[f, n]·S_n (signal (V, F), sensitivities (4, V, F))
    instead of the readouts, summed as they are recorded.
    """
    integrator, profile, per_tile = _prepare(path, integrator, profile, tile_size)
    plan = _Plan.of(sequence) if path == "reuse" else None
    if binning is not None and np.shape(binning)[1:] != (sequence.n_readouts,):
        raise ValueError(f"binning of shape {np.shape(binning)} for "
                         f"{sequence.n_readouts} readouts")
    columns = sequence.n_readouts if binning is None else len(binning)
    # zeros, not empty: the pages are mapped lazily and the plane form never writes Mx
    sensitivity = np.zeros((len(Param), tissue.size, columns), complex)
    for start in range(0, tissue.size, per_tile):
        part = slice(start, min(start + per_tile, tissue.size))
        _simulate_profile(sequence, tissue.subset(part), path, profile, integrator,
                          sensitivity[:, part], plan, binning)
        if progress is not None:
            progress(part.stop, tissue.size)
    return SimulationResult(_scale_by_m0(tissue.m0, sensitivity), sensitivity)


def simulate_tiles(sequence: Sequence, tissue: Tissue, path: str = "reuse",
                   profile: SliceProfile | None = None,
                   integrator: BlockIntegrator | None = None, tile_size: int = DEFAULT_TILE):
    """:func:`simulate` one tile at a time, in bounded memory: yields ``(part, result)`` with
    ``part`` the voxel slice and ``result`` a :class:`SimulationResult` of its voxels.  The
    result's arrays are one buffer reused for every tile: use them before taking the next."""
    integrator, profile, per_tile = _prepare(path, integrator, profile, tile_size)
    plan = _Plan.of(sequence) if path == "reuse" else None
    buffer = np.zeros((len(Param), min(per_tile, tissue.size), sequence.n_readouts), complex)
    for start in range(0, tissue.size, per_tile):
        part = slice(start, min(start + per_tile, tissue.size))
        tile = tissue.subset(part)
        sensitivity = buffer[:, : tile.size]
        if start:
            sensitivity[...] = 0.0
        _simulate_profile(sequence, tile, path, profile, integrator, sensitivity, plan)
        yield part, SimulationResult(_scale_by_m0(tile.m0, sensitivity), sensitivity)


def _prepare(path, integrator, profile, tile_size):
    if path not in PATHS:
        raise ValueError(f"unknown simulation path {path!r}; choose one of {PATHS}")
    profile = profile or SliceProfile.constant(1.0)
    return integrator or BlockIntegrator(), profile, max(1, tile_size // profile.size)


def _scale_by_m0(m0: np.ndarray, sensitivity: np.ndarray) -> np.ndarray:
    """Scale the M0 = 1 sensitivities (4, V, n) in place by M0; return the signal."""
    signal = sensitivity[Param.M0]
    if np.any(m0 != 1.0):
        signal = m0[:, None] * signal
        sensitivity[[Param.R1, Param.R2, Param.B1]] *= m0[:, None]
    return signal


#: Where each group of the augmented state goes among the sensitivities (Param order).
_PARAM_OF_GROUP = {bloch.GROUP_M: Param.M0, bloch.GROUP_R1: Param.R1,
                   bloch.GROUP_R2: Param.R2, bloch.GROUP_B1: Param.B1}


def _simulate_profile(sequence, tissue, path, profile, integrator, out, plan=None,
                      binning=None):
    """Fill ``out`` (4 Param, V, n) with the M0 = 1 sensitivities (∂S/∂M0 = S), averaging the
    isochromats of ``profile``; with ``binning`` (F, n) ``out`` is (4, V, F), the frames."""
    scales = np.asarray(profile.scales)
    weights = np.asarray(profile.weights)
    n_spins, n_voxels = scales.size, tissue.size
    spins = Tissue(np.tile(tissue.r1, n_spins), np.tile(tissue.r2, n_spins), 1.0,
                   np.repeat(scales, n_voxels) * np.tile(tissue.b1, n_spins),
                   np.tile(tissue.off_resonance, n_spins))
    run = _reuse if path == "reuse" else _direct
    if n_spins == 1:
        run(sequence, spins, integrator, [out[_PARAM_OF_GROUP[g]] for g in range(bloch.N_GROUPS)],
            plan, binning)
        if scales[0] != 1.0:
            out[Param.B1] *= scales[0]
        return
    records = np.zeros((bloch.N_GROUPS, n_spins * n_voxels, out.shape[-1]), complex)
    run(sequence, spins, integrator, list(records), plan, binning)
    records = records.reshape(bloch.N_GROUPS, n_spins, n_voxels, -1)
    records[bloch.GROUP_B1] *= scales[:, None, None]
    for group, param in _PARAM_OF_GROUP.items():
        out[param] = np.einsum("s,svn->vn", weights, records[group])


class _Recorder:
    """Mx + i·My of every group at each readout, into ``targets`` (one zeroed (V, n) complex
    array per group).  Readouts are gathered in a small contiguous buffer and written a block
    of readouts at a time (writing one readout column of (V, n) arrays is strided).  With
    ``binning`` B (F, n) the targets are (V, F) and a block of readouts adds its part of the
    frames, Σ_n S_n·B[f, n] over the frames it touches."""

    BLOCK = 64  #: readouts per write

    def __init__(self, targets, plane: bool = False, binning=None):
        self.targets = targets
        self.binning = None if binning is None else np.asarray(binning)
        self.plane = plane  #: plane-form states (9, V): Mx = 0, the real parts stay zero
        self.rows = [2 * group for group in range(len(targets))] if plane else \
            [3 * group + c for group in range(len(targets)) for c in (0, 1)]
        self.buffer = np.empty((self.BLOCK, len(self.rows), targets[0].shape[0]))
        self.first = 0  #: readout index of buffer[0]
        self.count = 0

    def record(self, state: np.ndarray) -> None:
        """Add the readout of a (13, V) state, or (9, V) in the plane form."""
        self.buffer[self.count] = state[self.rows]
        self.count += 1
        if self.count == self.BLOCK:
            self.flush()

    def flush(self) -> None:
        block = slice(self.first, self.first + self.count)
        values = self.buffer[: self.count]
        if self.binning is not None:
            self._add_frames(block, values)
        else:
            for group, target in enumerate(self.targets):
                if self.plane:
                    target[:, block].imag = values[:, group].T
                else:
                    target[:, block].real = values[:, 2 * group].T
                    target[:, block].imag = values[:, 2 * group + 1].T
        self.first += self.count
        self.count = 0

    def _add_frames(self, block: slice, values: np.ndarray) -> None:
        """targets[:, f] += Σ_{n in block} S_n·B[f, n] for the frames f the block touches."""
        weights = self.binning[:, block]
        frames = np.flatnonzero(np.any(weights != 0, axis=1))
        weights = weights[frames].T  # (readouts, frames touched)
        for group, target in enumerate(self.targets):
            if self.plane:  # S = i·My
                part = 1j * (values[:, group].T @ weights)
            else:
                part = values[:, 2 * group].T @ weights + 1j * (values[:, 2 * group + 1].T
                                                                @ weights)
            target[:, frames] += part


def _equilibrium(n_voxels: int) -> np.ndarray:
    state = np.zeros((propagators.SIZE, n_voxels))
    state[2] = 1.0
    state[propagators.ONE] = 1.0
    return state


def _stays_in_plane(plan: "_Plan", tissue: Tissue) -> bool:
    """True when every block keeps the (y, z) plane invariant: no off-resonance and every RF
    pulse along ±x (ideal inversion about x and spoiling keep it too)."""
    return plan.pulses_along_x and not np.any(tissue.off_resonance)


class _PropagatorCache:
    """Distinct block propagators of one tile, computed once (path b)."""

    def __init__(self, tissue: Tissue, integrator: BlockIntegrator, plane: bool = False):
        self.tissue = tissue
        self.integrator = integrator
        self.plane = plane  #: hand out plane-form (9, 9, V) block and segment propagators
        self.blocks: dict = {}
        self.full_blocks: dict = {}
        self.segments: dict = {}

    def block(self, block) -> np.ndarray:
        if block not in self.blocks:
            full = self.full_block(block)
            self.blocks[block] = propagators.restrict_to_plane(full) if self.plane else full
        return self.blocks[block]

    def full_block(self, block) -> np.ndarray:
        """The (13, 13, V) propagator of ``block``."""
        if block not in self.full_blocks:
            self.full_blocks[block] = self._compute(block)
        return self.full_blocks[block]

    def _compute(self, block) -> np.ndarray:
        tissue = self.tissue
        if isinstance(block, FreePrecession):
            return propagators.free_precession(tissue, block.time)
        if isinstance(block, Inversion):
            return propagators.ideal_inversion(tissue.size)
        if isinstance(block, Spoiler):
            return propagators.spoiler(tissue.size)
        if block.shape.instantaneous:
            return propagators.rotation(tissue, block.flip_angle, block.phase)
        at_zero = RFPulse(block.flip_angle, 0.0, block.shape)
        if block.phase != 0.0:
            return propagators.z_rotation_conjugate(self.full_block(at_zero), block.phase)
        return propagators.shaped_pulse(tissue, at_zero, self.integrator)

    def segment(self, key, blocks: tuple) -> np.ndarray:
        """The composed propagator of ``blocks``, cached under ``key``."""
        if key not in self.segments:
            total = propagators.identity(self.tissue.size)
            if self.plane:
                total = propagators.restrict_to_plane(total)
            for block in blocks:
                total = propagators.compose(self.block(block), total)
            self.segments[key] = np.ascontiguousarray(total)
        return self.segments[key]


def _segments(sequence: Sequence):
    """Block tuples between consecutive readouts (blocks after the last readout dropped)."""
    current = []
    for block in sequence.blocks:
        if isinstance(block, Readout):
            yield tuple(current)
            current = []
        else:
            current.append(block)


def _is_shaped(block) -> bool:
    return isinstance(block, RFPulse) and not block.shape.instantaneous


@dataclass(frozen=True)
class _Plan:
    """What block reuse needs to know about a sequence, worked out once for all tiles."""

    segments: tuple  #: the distinct block tuples between readouts
    order: tuple  #: index into ``segments`` of the blocks before each readout
    repeated: tuple  #: per distinct segment: does it occur more than once?
    single_pulses: frozenset  #: (flip angle, shape) of shaped pulses that occur once
    pulses_along_x: bool  #: every RF pulse at phase 0 or π (the plane form may apply)

    @classmethod
    def of(cls, sequence: Sequence) -> "_Plan":
        index: dict = {}
        order = tuple(index.setdefault(blocks, len(index)) for blocks in _segments(sequence))
        uses = Counter(order)
        pulses = Counter((b.flip_angle, b.shape) for b in sequence.blocks if _is_shaped(b))
        return cls(tuple(index), order, tuple(uses[k] > 1 for k in range(len(index))),
                   frozenset(key for key, count in pulses.items() if count == 1),
                   all(propagators.along_x(b.phase) for b in sequence.blocks
                       if isinstance(b, RFPulse)))


def _reuse(sequence: Sequence, tissue: Tissue, integrator: BlockIntegrator, targets,
           plan: _Plan | None = None, binning=None) -> None:
    """Path b.  Segments and shaped pulses that occur once are applied to the state directly
    (one column instead of a four-column propagator); repeated ones use cached propagators.
    When the sequence keeps the (y, z) plane invariant the state and the propagators are kept
    in the 9-row plane form.  Writes Mx + i·My of each group into ``targets`` (4 zeroed (V, n)
    complex arrays, group order; (V, F) frames with ``binning``, :class:`_Recorder`)."""
    plan = plan or _Plan.of(sequence)
    plane = _stays_in_plane(plan, tissue)
    cache = _PropagatorCache(tissue, integrator, plane)
    state = _equilibrium(tissue.size)
    if plane:
        state = state[propagators.PLANE]
    recorder = _Recorder(targets, plane, binning)
    for segment in plan.order:
        if plan.repeated[segment]:
            state = propagators.apply(cache.segment(segment, plan.segments[segment]), state)
        else:
            for block in plan.segments[segment]:
                if _is_shaped(block) and (block.flip_angle, block.shape) in plan.single_pulses:
                    state = _integrate_block(block, tissue, state, integrator, plane)
                else:
                    state = propagators.apply(cache.block(block), state)
        recorder.record(state)
    recorder.flush()


def _direct(sequence: Sequence, tissue: Tissue, integrator: BlockIntegrator, targets,
            plan=None, binning=None) -> None:
    """Path a: CVODE through every block; records into ``targets`` as :func:`_reuse`."""
    n = tissue.size
    instantaneous = _PropagatorCache(tissue, integrator)
    state = _equilibrium(n)
    recorder = _Recorder(targets, binning=binning)
    for block in sequence.blocks:
        if isinstance(block, Readout):
            recorder.record(state)
        elif isinstance(block, (Inversion, Spoiler)) or (
                isinstance(block, RFPulse) and block.shape.instantaneous):
            state = propagators.apply(instantaneous.block(block), state)
        elif block.duration() > 0:
            state = _integrate_block(block, tissue, state, integrator)
    recorder.flush()


def _integrate_block(block, tissue: Tissue, state: np.ndarray, integrator,
                     plane: bool = False) -> np.ndarray:
    """The homogeneous state (13, V), or (9, V) in the plane form, after one block by CVODE."""
    components = len(bloch.PLANE_COMPONENTS) if plane else 3
    shape = (bloch.N_GROUPS, components, tissue.size)
    omega1 = None
    if isinstance(block, RFPulse):
        omega1 = lambda t: block.shape.amplitude_at(t, block.flip_angle)  # noqa: E731
    data = BlockField(tissue.r1, tissue.r2, tissue.b1, tissue.off_resonance, weight=1.0,
                      omega1=omega1, phase=getattr(block, "phase", 0.0), shape=shape,
                      plane=plane)
    size = bloch.N_GROUPS * components
    out = state.copy()
    out[:size] = integrator.integrate(data, state[:size].reshape(shape),
                                      block.duration()).reshape(size, tissue.size)
    return out
