"""The voxel-wise Bloch signal model and its sensitivities (the part MPI distributes).

For voxels v with rates R1, R2 and relative B1 the model gives the frame signals
s_f(v) = Σ_n B[f, n]·S_n(v) with S_n the signal (M0 = 1) at TR n and B a frame-binning matrix
(each frame the mean of the TRs whose spokes it combines; thesis sec. "Undersampled Data").
``linearize`` simulates and returns the signals with ∂s/∂(R1, R2[, B1]), whose ``jvp`` and
``vjp`` are cheap pointwise products (thesis sec. "Derivative Operator and Its Adjoint").
:class:`BlochModel` is what a model must provide; the distributed one (workers/distributed.py)
spreads the voxels over MPI ranks.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from blochmap.solver.cvode import BlockIntegrator
from blochmap.solver.parameters import Param, Tissue
from blochmap.solver.sequence import Sequence
from blochmap.solver.simulate import simulate
from blochmap.solver.slice_profile import SliceProfile


def binning_matrix(frame_of_tr: np.ndarray, n_frames: int,
                   receiver_phases: np.ndarray | None = None) -> np.ndarray:
    """(n_frames, n_TR) averaging matrix from the frame index of every TR (−1: unused).

    With ``receiver_phases`` φ_n [rad] the signals are demodulated, B[f, n] = e^{−iφ_n}/count,
    so that a frame averages the non-alternating e^{−iφ_n}·S_n; the data must then be
    demodulated with the same phases.
    """
    frame_of_tr = np.asarray(frame_of_tr)
    matrix = np.zeros((n_frames, frame_of_tr.size), complex)
    used = frame_of_tr >= 0
    matrix[frame_of_tr[used], np.flatnonzero(used)] = 1.0
    counts = np.abs(matrix).sum(axis=1, keepdims=True)
    if np.any(counts == 0):
        raise ValueError("every frame needs at least one TR")
    if receiver_phases is not None:
        matrix = matrix * np.exp(-1j * np.asarray(receiver_phases))[None, :]
    return matrix / counts


@dataclass(frozen=True)
class BlochSetup:
    """What every Bloch evaluation needs besides the voxel parameters.

    Attributes
    ----------
    sequence : the simulated sequence (n_TR readouts).
    binning : (n_frames, n_TR) frame-averaging matrix.
    profile : slice profile (isochromat flip scales), None = ideal.
    parameters : the ODE parameters being estimated, e.g. (Param.R1, Param.R2[, Param.B1]).
    rtol, atol : CVODE tolerances.
    """

    sequence: Sequence
    binning: np.ndarray
    profile: SliceProfile | None = None
    parameters: tuple = (Param.R1, Param.R2)
    rtol: float = 1e-6
    atol: float = 1e-8

    def __post_init__(self) -> None:
        if self.binning.shape[1] != self.sequence.n_readouts:
            raise ValueError(f"binning covers {self.binning.shape[1]} TRs but the sequence "
                             f"has {self.sequence.n_readouts} readouts")

    @property
    def n_frames(self) -> int:
        """Number of frames (images) the model produces per voxel."""
        return self.binning.shape[0]


def simulate_frames(setup: BlochSetup, r1, r2, b1, off_resonance=None):
    """Frame signals (F, V) and sensitivities (n_params, F, V) for voxels with these values;
    ``off_resonance`` [rad/s] per voxel (a measured B0 map, fixed), None: on resonance."""
    tissue = Tissue(r1=r1, r2=r2, m0=1.0, b1=b1,
                    off_resonance=0.0 if off_resonance is None else off_resonance)
    result = simulate(setup.sequence, tissue, profile=setup.profile,
                      integrator=BlockIntegrator(setup.rtol, setup.atol), binning=setup.binning)
    signal = np.ascontiguousarray(result.signal.T)
    sensitivity = np.stack([result.sensitivity[p].T for p in setup.parameters])
    return signal, sensitivity


class FrameSensitivities:
    """∂s_f/∂p (P, F, V) of voxels at one point and the pointwise products J and Jᴴ need."""

    def __init__(self, sensitivity: np.ndarray):
        self.sensitivity = sensitivity

    def jvp(self, direction: np.ndarray) -> np.ndarray:
        """Σ_p ∂s/∂p · d_p for d of shape (n_params, V) → (F, V)."""
        return np.einsum("pfv,pv->fv", self.sensitivity, direction)

    def vjp(self, residual: np.ndarray) -> np.ndarray:
        """Σ_f conj(∂s_f/∂p) · r_f for r of shape (F, V) → (n_params, V), as conj(Σ_f ∂s_f/∂p ·
        conj(r_f)): the same bits without a conjugated copy of all P sensitivities."""
        return np.einsum("pfv,fv->pv", self.sensitivity, np.conj(residual)).conj()

    def column_norms(self, weights: np.ndarray) -> np.ndarray:
        """sqrt(Σ_v w_v Σ_f |∂s_f(v)/∂p|²) per parameter (automatic scaling); w: (V,) >= 0."""
        return np.sqrt(np.einsum("pfv,v->p", np.abs(self.sensitivity) ** 2, weights))

    def frame_sensitivities(self) -> np.ndarray:
        """∂s_f/∂p (P, F, V)."""
        return self.sensitivity


class SensitivityProducts(Protocol):
    """The sensitivities of one linearization, as J, Jᴴ and the scaling use them."""

    def jvp(self, direction: np.ndarray) -> np.ndarray:
        """(n_params, V) → (F, V)."""

    def vjp(self, residual: np.ndarray) -> np.ndarray:
        """(F, V) → (n_params, V)."""

    def column_norms(self, weights: np.ndarray) -> np.ndarray:
        """Weighted sensitivity column norms (n_params,)."""

    def frame_sensitivities(self) -> np.ndarray:
        """All ∂s_f/∂p (n_params, F, V)."""


class BlochModel(Protocol):
    """What the model-based reconstruction needs of a Bloch model (serial or distributed)."""

    setup: BlochSetup

    @property
    def n_frames(self) -> int: ...

    def linearize(self, r1, r2, b1, off_resonance=None) -> tuple[np.ndarray, SensitivityProducts]:
        """Simulate the voxels: (frame signals (F, V), their sensitivities); ``off_resonance``
        [rad/s] per voxel, fixed (None: on resonance)."""

    def close(self) -> None:
        """Release what the model holds."""


class BlochSignalModel:
    """Single-process Bloch model over all voxels of the support."""

    def __init__(self, setup: BlochSetup):
        self.setup = setup

    @property
    def n_frames(self) -> int:
        """Frames per voxel."""
        return self.setup.n_frames

    def linearize(self, r1, r2, b1, off_resonance=None) -> tuple[np.ndarray, FrameSensitivities]:
        """Simulate: (frame signals (F, V), their sensitivities); nothing is kept here."""
        signal, sensitivity = simulate_frames(self.setup, r1, r2, b1, off_resonance)
        return signal, FrameSensitivities(sensitivity)

    def close(self) -> None:
        """Release resources (nothing to release in one process)."""
