"""Tissue parameters and the one parameter layout used everywhere.

The reconstruction estimates per-voxel maps of R1 = 1/T1 [1/s], R2 = 1/T2 [1/s], M0 (complex,
arbitrary units) and optionally B1 (relative flip-angle scale, 1 = nominal).  Their positions in
parameter arrays are defined here once (:class:`Param`); nothing else uses bare indices.
"""
from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

import numpy as np


class Param(IntEnum):
    """Positions of the tissue parameters in parameter and sensitivity arrays."""

    R1 = 0  #: longitudinal relaxation rate [1/s]
    R2 = 1  #: transverse relaxation rate [1/s]
    M0 = 2  #: equilibrium magnetisation (proton density × receive scaling) [a.u.]
    B1 = 3  #: relative transmit field (flip-angle scale) [1]


#: Parameters whose sensitivities are integrated as part of the ODE state (dM/dM0 = M/M0).
ODE_SENSITIVITIES: tuple[Param, ...] = (Param.R1, Param.R2, Param.B1)


@dataclass(frozen=True)
class Tissue:
    """Per-voxel tissue and field parameters, all 1-D arrays of equal length (voxels).

    Attributes
    ----------
    r1 : longitudinal relaxation rate R1 = 1/T1 [1/s], > 0.
    r2 : transverse relaxation rate R2 = 1/T2 [1/s], > 0.
    m0 : equilibrium magnetisation [a.u.]; real here, the reconstruction carries its phase.
    b1 : relative flip-angle scale [1], > 0 (1 = nominal flip angle reached).
    off_resonance : off-resonance angular frequency Δω [rad/s] in the rotating frame.
    """

    r1: np.ndarray
    r2: np.ndarray
    m0: np.ndarray
    b1: np.ndarray
    off_resonance: np.ndarray

    def __post_init__(self) -> None:
        arrays = {}
        for name in ("r1", "r2", "m0", "b1", "off_resonance"):
            value = np.atleast_1d(np.asarray(getattr(self, name), dtype=float))
            if value.ndim != 1:
                raise ValueError(f"tissue parameter {name} must be one value per voxel (1-D)")
            if not np.all(np.isfinite(value)):
                raise ValueError(f"tissue parameter {name} contains NaN or infinite values")
            arrays[name] = value
        sizes = {value.size for value in arrays.values()}
        if len(sizes - {1}) > 1:
            raise ValueError("tissue parameters must all have the same number of voxels")
        size = max(sizes)
        for name, value in arrays.items():
            object.__setattr__(self, name, np.broadcast_to(value, (size,)).copy())
        for name in ("r1", "r2", "b1"):
            if np.any(getattr(self, name) <= 0):
                raise ValueError(f"tissue parameter {name} must be positive")

    @property
    def size(self) -> int:
        """Number of voxels."""
        return self.r1.size

    @classmethod
    def from_times(cls, t1, t2, m0=1.0, b1=1.0, off_resonance=0.0) -> "Tissue":
        """Build from relaxation times T1, T2 [s] instead of rates."""
        t1 = np.asarray(t1, dtype=float)
        t2 = np.asarray(t2, dtype=float)
        if np.any(t1 <= 0) or np.any(t2 <= 0):
            raise ValueError("T1 and T2 must be positive (seconds)")
        return cls(r1=1.0 / t1, r2=1.0 / t2, m0=m0, b1=b1, off_resonance=off_resonance)

    def subset(self, index) -> "Tissue":
        """The tissue of the voxels selected by ``index`` (mask or indices)."""
        return Tissue(self.r1[index], self.r2[index], self.m0[index], self.b1[index],
                      self.off_resonance[index])

    def with_b1(self, b1) -> "Tissue":
        """A copy with another relative B1 (e.g. scaled by a slice-profile factor)."""
        return Tissue(self.r1, self.r2, self.m0, b1, self.off_resonance)
