"""Simulation: sequence × tissue → signal at every readout and its parameter sensitivities.

Two paths that agree to integration accuracy:

* ``"reuse"`` (default, path b): each distinct block's affine propagator is computed once per
  voxel (shaped pulses with CVODE, free precession in closed form), consecutive blocks between
  readouts are composed once per distinct pattern, then applied to the state by batched
  per-voxel matrix products for every TR.
* ``"direct"`` (path a): the augmented state is integrated with CVODE through every block.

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
    """Signals (V, n_readouts) complex and sensitivities (4, V, n_readouts) in Param order."""

    signal: np.ndarray
    sensitivity: np.ndarray

    def sensitivities(self) -> dict:
        """Sensitivities by parameter name ("R1", "R2", "M0", "B1")."""
        return {param.name: self.sensitivity[param] for param in Param}


def simulate(sequence: Sequence, tissue: Tissue, path: str = "reuse",
             profile: SliceProfile | None = None, integrator: BlockIntegrator | None = None,
             tile_size: int = DEFAULT_TILE, progress=None) -> SimulationResult:
    """Simulate ``sequence`` for every voxel of ``tissue``.

    ``profile`` averages isochromats with scaled flip angles (slice profile, or the constant
    k_ss); the B1 sensitivity is with respect to the voxel's B1 (chain rule through the scales).
    ``progress(done, total)`` is called after every tile.
    """
    if path not in PATHS:
        raise ValueError(f"unknown simulation path {path!r}; choose one of {PATHS}")
    integrator = integrator or BlockIntegrator()
    profile = profile or SliceProfile.constant(1.0)
    signal = np.empty((tissue.size, sequence.n_readouts), complex)
    sensitivity = np.empty((len(Param), tissue.size, sequence.n_readouts), complex)
    per_tile = max(1, tile_size // profile.size)
    for start in range(0, tissue.size, per_tile):
        part = slice(start, min(start + per_tile, tissue.size))
        tile = tissue.subset(part)
        signal[part], sensitivity[:, part] = _simulate_profile(sequence, tile, path, profile,
                                                               integrator)
        if progress is not None:
            progress(part.stop, tissue.size)
    return SimulationResult(signal, sensitivity)


def _simulate_profile(sequence, tissue, path, profile, integrator):
    """Average the isochromats of ``profile``; scale by M0 (simulation runs with M0 = 1)."""
    scales = np.asarray(profile.scales)
    weights = np.asarray(profile.weights)
    n_spins, n_voxels = scales.size, tissue.size
    spins = Tissue(np.tile(tissue.r1, n_spins), np.tile(tissue.r2, n_spins), 1.0,
                   np.repeat(scales, n_voxels) * np.tile(tissue.b1, n_spins),
                   np.tile(tissue.off_resonance, n_spins))
    run = _reuse if path == "reuse" else _direct
    records = run(sequence, spins, integrator)  # (4 groups, spins*V, n) complex
    records = records.reshape(bloch.N_GROUPS, n_spins, n_voxels, -1)
    records[bloch.GROUP_B1] *= scales[:, None, None]
    mean = records[:, 0] if n_spins == 1 else np.einsum("s,gsvn->gvn", weights, records)
    m0 = tissue.m0[:, None]
    sensitivity = np.empty((len(Param), n_voxels, mean.shape[-1]), complex)
    sensitivity[Param.R1] = m0 * mean[bloch.GROUP_R1]
    sensitivity[Param.R2] = m0 * mean[bloch.GROUP_R2]
    sensitivity[Param.B1] = m0 * mean[bloch.GROUP_B1]
    sensitivity[Param.M0] = mean[bloch.GROUP_M]
    return m0 * mean[bloch.GROUP_M], sensitivity


def _record(state: np.ndarray) -> np.ndarray:
    """Mx + i·My of every group from a (12 or 13, V) state → (4, V) complex."""
    groups = state[: bloch.STATE_SIZE].reshape(bloch.N_GROUPS, 3, -1)
    return groups[:, 0] + 1j * groups[:, 1]


def _equilibrium(n_voxels: int) -> np.ndarray:
    state = np.zeros((propagators.SIZE, n_voxels))
    state[2] = 1.0
    state[propagators.ONE] = 1.0
    return state


class _PropagatorCache:
    """Distinct block propagators of one tile, computed once (path b)."""

    def __init__(self, tissue: Tissue, integrator: BlockIntegrator):
        self.tissue = tissue
        self.integrator = integrator
        self.blocks: dict = {}
        self.segments: dict = {}

    def block(self, block) -> np.ndarray:
        if block not in self.blocks:
            self.blocks[block] = self._compute(block)
        return self.blocks[block]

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
            return propagators.z_rotation_conjugate(self.block(at_zero), block.phase)
        return propagators.shaped_pulse(tissue, at_zero, self.integrator)

    def segment(self, blocks: tuple) -> np.ndarray:
        if blocks not in self.segments:
            total = propagators.identity(self.tissue.size)
            for block in blocks:
                total = propagators.compose(self.block(block), total)
            self.segments[blocks] = total
        return self.segments[blocks]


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


def _reuse(sequence: Sequence, tissue: Tissue, integrator: BlockIntegrator) -> np.ndarray:
    """Path b.  Segments and shaped pulses that occur once are applied to the state directly
    (one column instead of a four-column propagator); repeated ones use cached propagators."""
    cache = _PropagatorCache(tissue, integrator)
    segments = list(_segments(sequence))
    segment_uses = Counter(segments)
    pulse_uses = Counter((b.flip_angle, b.shape) for b in sequence.blocks if _is_shaped(b))
    state = _equilibrium(tissue.size)
    records = np.empty((bloch.N_GROUPS, tissue.size, sequence.n_readouts), complex)
    for index, blocks in enumerate(segments):
        if segment_uses[blocks] > 1:
            state = propagators.apply(cache.segment(blocks), state)
        else:
            for block in blocks:
                if _is_shaped(block) and pulse_uses[(block.flip_angle, block.shape)] == 1:
                    state[: bloch.STATE_SIZE] = _integrate_block(block, tissue, state, integrator)
                else:
                    state = propagators.apply(cache.block(block), state)
        records[:, :, index] = _record(state)
    return records


def _direct(sequence: Sequence, tissue: Tissue, integrator: BlockIntegrator) -> np.ndarray:
    n = tissue.size
    instantaneous = _PropagatorCache(tissue, integrator)
    state = _equilibrium(n)
    records = np.empty((bloch.N_GROUPS, n, sequence.n_readouts), complex)
    readout = 0
    for block in sequence.blocks:
        if isinstance(block, Readout):
            records[:, :, readout] = _record(state)
            readout += 1
        elif isinstance(block, (Inversion, Spoiler)) or (
                isinstance(block, RFPulse) and block.shape.instantaneous):
            state = propagators.apply(instantaneous.block(block), state)
        elif block.duration() > 0:
            state[: bloch.STATE_SIZE] = _integrate_block(block, tissue, state, integrator)
    return records


def _integrate_block(block, tissue: Tissue, state: np.ndarray, integrator) -> np.ndarray:
    shape = (bloch.N_GROUPS, 3, tissue.size)
    omega1 = None
    if isinstance(block, RFPulse):
        omega1 = lambda t: block.shape.amplitude_at(t, block.flip_angle)  # noqa: E731
    data = BlockField(tissue.r1, tissue.r2, tissue.b1, tissue.off_resonance, weight=1.0,
                      omega1=omega1, phase=getattr(block, "phase", 0.0), shape=shape)
    y = integrator.integrate(data, state[: bloch.STATE_SIZE].reshape(shape), block.duration())
    return y.reshape(bloch.STATE_SIZE, tissue.size)
