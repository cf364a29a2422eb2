"""Affine block propagators of the augmented Bloch-sensitivity state (block reuse, path b).

For every voxel a block maps the homogeneous state ŷ = (M, S_R1, S_R2, S_B1, 1) ∈ R^13 linearly:
ŷ_out = T·ŷ_in.  T is block lower-triangular,

    T = [[P,    0, 0, 0, q   ],
         [P_R1, P, 0, 0, q_R1],
         [P_R2, 0, P, 0, q_R2],
         [P_B1, 0, 0, P, q_B1],
         [0,    0, 0, 0, 1   ]],

with P, q the affine map of M and P_p = ∂P/∂p, q_p = ∂q/∂p.  Arrays have shape (13, 13, V)
(voxels last, so the per-voxel products vectorize).  Free precession, instantaneous rotations,
ideal inversion and spoiling have closed forms; shaped pulses are integrated once per voxel with
CVODE (four columns: unit M inputs and the source column) and then reused for every TR.
An RF phase φ only conjugates the propagator with a z-rotation, T_φ = R_z(φ)·T_0·R_z(−φ), because
relaxation and off-resonance commute with rotations about z.
"""
from __future__ import annotations

import numpy as np

from blochmap.solver import bloch
from blochmap.solver.cvode import BlockField, BlockIntegrator
from blochmap.solver.parameters import Tissue

SIZE = bloch.STATE_SIZE + 1  #: homogeneous state size (13)
ONE = bloch.STATE_SIZE  #: index of the homogeneous constant 1


def identity(n_voxels: int) -> np.ndarray:
    """The identity propagator for ``n_voxels`` voxels, shape (13, 13, V)."""
    return np.repeat(np.eye(SIZE)[:, :, None], n_voxels, axis=2)


def _expand_magnetisation_map(matrices: np.ndarray) -> np.ndarray:
    """Propagator of a parameter-independent linear map of M (shape (3, 3) or (3, 3, V))."""
    n_voxels = matrices.shape[2] if matrices.ndim == 3 else 1
    out = np.zeros((SIZE, SIZE, n_voxels))
    block = matrices if matrices.ndim == 3 else matrices[:, :, None]
    for group in range(bloch.N_GROUPS):
        rows = slice(3 * group, 3 * group + 3)
        out[rows, rows] = block
    out[ONE, ONE] = 1.0
    return out


def from_structure(p, q, p_sens, q_sens) -> np.ndarray:
    """Assemble T from P (3,3,V), q (3,V) and their derivatives (lists over R1, R2, B1)."""
    out = _expand_magnetisation_map(p)
    out[0:3, ONE] = q
    for group, (dp, dq) in enumerate(zip(p_sens, q_sens), start=1):
        rows = slice(3 * group, 3 * group + 3)
        out[rows, 0:3] = dp
        out[rows, ONE] = dq
    return out


def free_precession(tissue: Tissue, duration: float) -> np.ndarray:
    """Exact relaxation + off-resonance propagator over ``duration`` [s] (thesis eq. relaxation).

    Mx,y decay with E2 = exp(−R2 τ) while rotating by θ = Δω τ; Mz relaxes with E1 = exp(−R1 τ)
    towards M0 = 1.
    """
    tau = float(duration)
    e1 = np.exp(-tissue.r1 * tau)
    e2 = np.exp(-tissue.r2 * tau)
    theta = tissue.off_resonance * tau
    cos, sin = np.cos(theta), np.sin(theta)
    zero = np.zeros_like(e1)
    p = np.array([[e2 * cos, e2 * sin, zero], [-e2 * sin, e2 * cos, zero], [zero, zero, e1]])
    q = np.array([zero, zero, 1.0 - e1])
    transverse = p.copy()
    transverse[2, 2] = 0.0
    longitudinal = np.zeros_like(p)
    longitudinal[2, 2] = -tau * e1
    p_sens = [longitudinal, -tau * transverse, np.zeros_like(p)]
    q_sens = [np.array([zero, zero, tau * e1]), np.zeros_like(q), np.zeros_like(q)]
    return from_structure(p, q, p_sens, q_sens)


def _cross_matrix(axis) -> np.ndarray:
    """[n]_× with [n]_× v = n × v."""
    x, y, z = axis
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def rotation(tissue: Tissue, flip_angle: float, phase: float) -> np.ndarray:
    """Instantaneous RF rotation of nominal angle ``flip_angle`` [rad] scaled by B1.

    With dM/dt = M × Ω the rotation is R = exp(−α·B1·[n]_×), n = (cos φ, sin φ, 0); its B1
    derivative is −α·[n]_×·R.
    """
    generator = -_cross_matrix((np.cos(phase), np.sin(phase), 0.0))
    angle = flip_angle * tissue.b1
    g2 = generator @ generator
    eye = np.eye(3)[:, :, None]
    r = eye + np.sin(angle) * generator[:, :, None] + (1 - np.cos(angle)) * g2[:, :, None]
    dr = flip_angle * np.einsum("ij,jkv->ikv", generator, r)
    zero_p = np.zeros_like(r)
    zero_q = np.zeros((3, tissue.size))
    return from_structure(r, zero_q, [zero_p, zero_p, dr], [zero_q, zero_q, zero_q])


def ideal_inversion(n_voxels: int) -> np.ndarray:
    """Perfect inversion (π about x), independent of B1 (adiabatic-like): (x, y, z) → (x, −y, −z)."""
    return _expand_magnetisation_map(np.diag([1.0, -1.0, -1.0]))[:, :, [0] * n_voxels]


def spoiler(n_voxels: int) -> np.ndarray:
    """Ideal spoiling: transverse magnetisation (and its sensitivities) set to zero."""
    return _expand_magnetisation_map(np.diag([0.0, 0.0, 1.0]))[:, :, [0] * n_voxels]


def z_rotation_conjugate(propagator: np.ndarray, phase: float) -> np.ndarray:
    """R_z(φ)·T·R_z(−φ) applied to every group: the propagator of the same pulse at phase φ."""
    if phase == 0.0:
        return propagator
    c, s = np.cos(phase), np.sin(phase)
    rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    big = _expand_magnetisation_map(rz)[:, :, 0]
    return np.einsum("ij,jkv,lk->ilv", big, propagator, big)


def shaped_pulse(tissue: Tissue, pulse, integrator: BlockIntegrator) -> np.ndarray:
    """Propagator of an RF pulse with relaxation during RF, phase 0, from one CVODE solve.

    The tile's V voxels × 4 columns (unit Mx, My, Mz inputs and the source column) form one
    CVODE system of 48·V states.  When the tile has no off-resonance the x column decouples
    (Mx decays with exp(−R2·t) and nothing else feeds it), so only the My, Mz and source
    columns are integrated in the (y, z) plane form: 24·V states.  ``pulse`` is a
    :class:`blochmap.solver.sequence.RFPulse`.
    """
    if not np.any(tissue.off_resonance):
        return _plane_shaped_pulse(tissue, pulse, integrator)
    n = tissue.size
    columns = 4
    y0 = np.zeros((bloch.N_GROUPS, 3, columns, n))
    for k in range(3):
        y0[bloch.GROUP_M, k, k] = 1.0
    y = _integrate_columns(tissue, pulse, integrator, y0, columns)
    p_blocks = [y[group, :, 0:3] for group in range(bloch.N_GROUPS)]
    q_blocks = [y[group, :, 3] for group in range(bloch.N_GROUPS)]
    return from_structure(p_blocks[0], q_blocks[0], p_blocks[1:], q_blocks[1:])


def _integrate_columns(tissue: Tissue, pulse, integrator, y0, columns) -> np.ndarray:
    """Integrate propagator columns y0 (groups, components, columns, V); the last is the source."""
    n = tissue.size
    weight = np.zeros((columns, n))
    weight[-1] = 1.0
    data = BlockField(r1=np.tile(tissue.r1, columns), r2=np.tile(tissue.r2, columns),
                      b1=np.tile(tissue.b1, columns), wz=np.tile(tissue.off_resonance, columns),
                      weight=weight.reshape(-1), phase=0.0,
                      omega1=lambda t: pulse.shape.amplitude_at(t, pulse.flip_angle),
                      shape=(bloch.N_GROUPS, y0.shape[1], columns * n), plane=y0.shape[1] == 2)
    y = integrator.integrate(data, y0.reshape(data.shape), pulse.shape.duration)
    return y.reshape(y0.shape)


def _plane_shaped_pulse(tissue: Tissue, pulse, integrator: BlockIntegrator) -> np.ndarray:
    """:func:`shaped_pulse` for Δω = 0: the (y, z) columns by CVODE, the x column exactly."""
    n = tissue.size
    y0 = np.zeros((bloch.N_GROUPS, 2, 3, n))
    y0[bloch.GROUP_M, 0, 0] = 1.0
    y0[bloch.GROUP_M, 1, 1] = 1.0
    y = _integrate_columns(tissue, pulse, integrator, y0, 3)
    duration = pulse.shape.duration
    e2 = np.exp(-tissue.r2 * duration)
    p = np.zeros((bloch.N_GROUPS, 3, 3, n))
    q = np.zeros((bloch.N_GROUPS, 3, n))
    p[:, 1:, 1:] = y[:, :, 0:2]
    q[:, 1:] = y[:, :, 2]
    p[bloch.GROUP_M, 0, 0] = e2
    p[bloch.GROUP_R2, 0, 0] = -duration * e2
    return from_structure(p[0], q[0], list(p[1:]), list(q[1:]))


#: Rows/columns of the homogeneous state kept in the (y, z) plane form (9 of 13).
PLANE = np.array([3 * group + component for group in range(bloch.N_GROUPS)
                  for component in bloch.PLANE_COMPONENTS] + [ONE])


def restrict_to_plane(propagator: np.ndarray) -> np.ndarray:
    """The (9, 9, V) plane form of a propagator that leaves the (y, z) plane invariant."""
    return np.ascontiguousarray(propagator[PLANE][:, PLANE])


def along_x(phase: float) -> bool:
    """True when an RF phase [rad] puts the field along ±x (phases 0 and π)."""
    return abs(np.sin(phase)) < 1e-12


def compose(later: np.ndarray, earlier: np.ndarray) -> np.ndarray:
    """The propagator of ``earlier`` followed by ``later`` (per voxel matrix product)."""
    return np.einsum("ijv,jkv->ikv", later, earlier, optimize=True)


def apply(propagator: np.ndarray, state: np.ndarray) -> np.ndarray:
    """Homogeneous state (13, V), or (9, V) in the plane form, after the block."""
    return np.einsum("ijv,jv->iv", propagator, state)
