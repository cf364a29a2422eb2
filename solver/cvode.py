"""CVODE integration of the affine Bloch-sensitivity system (the only module importing sksundae).

One CVODE system holds a whole tile of voxels (and propagator columns), never one solve per
voxel.  The system is non-stiff and oscillatory during RF, so Adams–Moulton is used with a
matrix-free GMRES linear solver fed by the analytic Jacobian-vector product (the Jacobian of a
linear ODE is its system matrix: see :func:`blochmap.solver.bloch.linear_part`).  Integration never
crosses a block boundary (``tstop``), because the RF envelope is discontinuous there.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from sksundae.cvode import CVODE, CVODEJacTimes

from blochmap.solver import bloch

DEFAULT_RTOL = 1e-8  #: relative tolerance of CVODE (3e-8 from an exact propagation, see tests)
DEFAULT_ATOL = 1e-10  #: absolute tolerance (magnetisation normalised to M0 = 1)
MAX_STEPS = 200_000  #: internal steps allowed per block


class IntegrationError(RuntimeError):
    """CVODE did not reach the end of a block."""


@dataclass
class BlockField:
    """What the right-hand side needs for the block being integrated (the CVODE userdata).

    ``omega1(t)`` is the nominal RF amplitude [rad/s] at local block time t [s] (None: free
    precession), ``phase`` its phase [rad]; r1, r2, b1, wz are (K,) arrays; ``weight`` the
    source weight per column (scalar or (K,)).  ``plane`` selects the (y, z) plane form of the
    state, shape (4, 2, K) (valid when Δω = 0 and the phase is 0 or π; see
    :func:`blochmap.solver.bloch.plane_rhs`).
    """

    r1: np.ndarray
    r2: np.ndarray
    b1: np.ndarray
    wz: np.ndarray
    weight: object = 1.0
    omega1: object = None
    phase: float = 0.0
    shape: tuple = field(default=(4, 3, 1))
    plane: bool = False

    def rf(self, t):
        """Nominal RF field components (ux, uy) [rad/s] at local time t."""
        if self.omega1 is None:
            return 0.0, 0.0
        amplitude = self.omega1(t)
        return amplitude * math.cos(self.phase), amplitude * math.sin(self.phase)


def _rhs(t, y, yp, data: BlockField):
    ux, uy = data.rf(t)
    if data.plane:
        bloch.plane_rhs(y.reshape(data.shape), yp.reshape(data.shape), data.r1, data.r2,
                        data.b1, ux, data.weight)
        return
    bloch.augmented_rhs(y.reshape(data.shape), yp.reshape(data.shape), data.r1, data.r2,
                        data.b1, data.wz, ux, uy, data.weight)


def _jtimes(t, y, yp, v, jv, data: BlockField):
    ux, uy = data.rf(t)
    if data.plane:
        bloch.plane_linear_part(v.reshape(data.shape), jv.reshape(data.shape), data.r1,
                                data.r2, data.b1, ux)
        return
    bloch.linear_part(v.reshape(data.shape), jv.reshape(data.shape), data.r1, data.r2,
                      data.b1, data.wz, ux, uy)


class BlockIntegrator:
    """Integrates the augmented state of K columns over one block at a time.

    One instance is reused for all blocks of a simulation; each call re-initialises CVODE at
    the block start so that no step straddles a discontinuity of the RF envelope.
    """

    def __init__(self, rtol: float = DEFAULT_RTOL, atol: float = DEFAULT_ATOL,
                 max_step: float = 0.0):
        self.rtol = rtol
        self.atol = atol
        self.max_step = max_step
        self.rhs_evaluations = 0  #: right-hand-side evaluations so far (for benchmarks)

    def integrate(self, data: BlockField, y0: np.ndarray, duration: float) -> np.ndarray:
        """State after ``duration`` [s] starting from ``y0`` (shape data.shape), as a new array."""
        y0 = np.ascontiguousarray(y0, dtype=float).reshape(-1)
        if duration == 0:
            return y0.reshape(data.shape).copy()
        solver = CVODE(_rhs, userdata=data, method="Adams", linsolver="gmres",
                       jactimes=CVODEJacTimes(None, _jtimes), rtol=self.rtol, atol=self.atol,
                       max_num_steps=MAX_STEPS, max_step=self.max_step)
        solver.init_step(0.0, y0)
        result = solver.step(duration, tstop=duration)
        if not result.success:
            raise IntegrationError(f"CVODE failed in a block of {duration:g} s: {result.message}")
        self.rhs_evaluations += int(getattr(result, "nfev", 0) or 0)
        return np.array(result.y, dtype=float).reshape(data.shape)
