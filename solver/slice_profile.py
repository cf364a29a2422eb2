"""Slice profile: isochromats across the slice, each with its own flip-angle scale.

The flip angle of an isochromat at slice position z is scaled by the pulse's small-tip
excitation profile |F(f)|/F(0) at the frequency offset f = z/d·BW, where d is the nominal
slice thickness [m] and BW the pulse bandwidth (bwtp/duration) [Hz], so the profile's nominal
width equals d.  Isochromats are spaced uniformly over [−d, d] (the nominal slice and its
transition bands) and averaged with equal weights, which is what the receiver integrates.
The thesis's constant factor k_ss is the special case of one isochromat with scale k_ss.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from blochmap.solver.pulses import PulseShape


@dataclass(frozen=True)
class SliceProfile:
    """Isochromat flip-angle scales and weights.

    Attributes
    ----------
    scales : relative flip-angle factor of each isochromat [1].
    weights : averaging weights [1], summing to 1.
    """

    scales: tuple
    weights: tuple

    def __post_init__(self) -> None:
        scales = np.asarray(self.scales, dtype=float)
        weights = np.asarray(self.weights, dtype=float)
        if scales.ndim != 1 or scales.size == 0 or scales.shape != weights.shape:
            raise ValueError("slice profile needs one weight per isochromat")
        if np.any(scales < 0) or np.any(weights < 0) or not np.isclose(weights.sum(), 1.0):
            raise ValueError("slice-profile scales and weights must be >= 0, weights sum to 1")
        object.__setattr__(self, "scales", tuple(scales))
        object.__setattr__(self, "weights", tuple(weights))

    @classmethod
    def constant(cls, factor: float = 1.0) -> "SliceProfile":
        """The thesis's constant slice-profile factor k_ss (one isochromat)."""
        if not factor > 0:
            raise ValueError(f"slice-profile factor k_ss must be positive, got {factor}")
        return cls((float(factor),), (1.0,))

    @classmethod
    def from_pulse(cls, pulse: PulseShape, n_spins: int, thickness: float) -> "SliceProfile":
        """``n_spins`` isochromats over [−thickness, thickness] [m] for this pulse envelope."""
        if n_spins < 1:
            raise ValueError(f"the number of isochromats must be >= 1, got {n_spins}")
        if not thickness > 0:
            raise ValueError(f"slice thickness must be positive, got {thickness} m")
        if pulse.instantaneous or n_spins == 1:
            return cls.constant(1.0)
        positions = (np.arange(n_spins) + 0.5) / n_spins * 2 * thickness - thickness
        frequencies = positions / thickness * pulse.bandwidth
        scales = pulse.frequency_profile(frequencies)
        return cls(tuple(scales), tuple(np.full(n_spins, 1.0 / n_spins)))

    @property
    def size(self) -> int:
        """Number of isochromats."""
        return len(self.scales)
