"""Bloch equations with forward sensitivities: the pure right-hand side (no integrator here).

Rotating frame, dM/dt = M × Ω − R2·(Mx, My, 0) − R1·(0, 0, Mz − M0) with
Ω = (B1·ω1(t)·cos φ, B1·ω1(t)·sin φ, Δω)  [rad/s]  (thesis eq. "Bloch-Equation"; Jacobian
J_M,f of the section "Direct Sensitivity Analysis of Bloch Equations").

Forward sensitivities S_p = ∂M/∂p obey Ṡ_p = J_M,f·S_p + ∂f/∂p (thesis eq. DSA_ODE):

* p = R1: ∂f/∂R1 = (0, 0, M0 − Mz)
* p = R2: ∂f/∂R2 = (−Mx, −My, 0)
* p = B1: ∂f/∂B1 = M × (ω1 cos φ, ω1 sin φ, 0)
* dM/dM0 = M/M0 needs no integration (the equations are linear in M0 from equilibrium).

The augmented state of one voxel is y = (M, S_R1, S_R2, S_B1) ∈ R^12, stored as an array of
shape (4, 3, K): group (M, S_R1, S_R2, S_B1) × component (x, y, z) × K columns.  The system is
affine, y' = L(t)·y + w·g, with g the M0 = 1 source terms; ``w`` is a per-column weight (1 for
ordinary magnetisation, 0 to integrate the homogeneous part of a propagator column).
"""
from __future__ import annotations

import numpy as np

#: Index of the magnetisation group and the sensitivity groups in the augmented state.
GROUP_M, GROUP_R1, GROUP_R2, GROUP_B1 = range(4)
N_GROUPS = 4
STATE_SIZE = 3 * N_GROUPS  #: augmented state per voxel (12)


def cross_field(m, r1, r2, wx, wy, wz, out):
    """out = J_M,f · m for vectors m of shape (..., 3, K) (relaxation and rotation, no source).

    ``wx``, ``wy`` may be None when no RF is on (free precession).
    """
    x, y, z = m[..., 0, :], m[..., 1, :], m[..., 2, :]
    ox, oy, oz = out[..., 0, :], out[..., 1, :], out[..., 2, :]
    np.multiply(wz, y, out=ox)
    ox -= r2 * x
    np.multiply(wz, x, out=oy)
    np.subtract(-r2 * y, oy, out=oy)
    np.multiply(r1, z, out=oz)
    np.negative(oz, out=oz)
    if wx is not None:
        ox -= wy * z
        oy += wx * z
        oz += wy * x
        oz -= wx * y
    return out


def augmented_rhs(y, out, r1, r2, b1, wz, ux, uy, w):
    """Fill ``out`` (4, 3, K) with the time derivative of the augmented state ``y``.

    Parameters
    ----------
    y : (4, 3, K) state (M, S_R1, S_R2, S_B1).
    r1, r2 : (K,) relaxation rates [1/s]; b1 : (K,) relative B1; wz : (K,) Δω [rad/s].
    ux, uy : nominal RF field ω1(t)·(cos φ, sin φ) at this time [rad/s] (scalars).
    w : scalar or (K,) weight of the M0 = 1 source terms (see module docstring).
    """
    rf_on = ux != 0.0 or uy != 0.0
    wx = b1 * ux if rf_on else None
    wy = b1 * uy if rf_on else None
    cross_field(y, r1, r2, wx, wy, wz, out)
    m = y[GROUP_M]
    if w is not None:
        out[GROUP_M, 2] += r1 * w
        out[GROUP_R1, 2] += w
    out[GROUP_R1, 2] -= m[2]
    out[GROUP_R2, 0] -= m[0]
    out[GROUP_R2, 1] -= m[1]
    if rf_on:
        out[GROUP_B1, 0] -= uy * m[2]
        out[GROUP_B1, 1] += ux * m[2]
        out[GROUP_B1, 2] += uy * m[0] - ux * m[1]
    return out


def linear_part(v, out, r1, r2, b1, wz, ux, uy):
    """out = L(t)·v: the Jacobian-vector product of :func:`augmented_rhs` (no source term)."""
    return augmented_rhs(v, out, r1, r2, b1, wz, ux, uy, None)


#: Components kept by the plane form: (y, z).  With Δω = 0 and the RF field along ±x the
#: Bloch-sensitivity system leaves the (y, z) plane of every group invariant, and a state that
#: starts in it (equilibrium does) never leaves it.
PLANE_COMPONENTS = (1, 2)


def plane_rhs(y, out, r1, r2, b1, ux, w):
    """:func:`augmented_rhs` restricted to the (y, z) plane: states (4, 2, K), Δω = 0, uy = 0.

    ``ux`` is the nominal RF field along x [rad/s] (negative for phase π).  The x components
    it drops obey ẋ = −R2·x with no coupling, so they stay zero when they start at zero.
    """
    my, mz = y[:, 0], y[:, 1]
    oy, oz = out[:, 0], out[:, 1]
    wx = b1 * ux
    np.multiply(wx, mz, out=oy)
    oy -= r2 * my
    np.multiply(wx, my, out=oz)
    np.negative(oz, out=oz)
    oz -= r1 * mz
    m = y[GROUP_M]
    if w is not None:
        out[GROUP_M, 1] += r1 * w
        out[GROUP_R1, 1] += w
    out[GROUP_R1, 1] -= m[1]
    out[GROUP_R2, 0] -= m[0]
    if ux != 0.0:
        out[GROUP_B1, 0] += ux * m[1]
        out[GROUP_B1, 1] -= ux * m[0]
    return out


def plane_linear_part(v, out, r1, r2, b1, ux):
    """out = L(t)·v in the plane form (the Jacobian-vector product of :func:`plane_rhs`)."""
    return plane_rhs(v, out, r1, r2, b1, ux, None)
