"""Variable flip-angle schedules given on the command line (``--fa-sine``), in degrees.

Kept apart from the phantom so that ``blochmap simulate`` starts without loading it.
"""
from __future__ import annotations

import math

import numpy as np

from blochmap.service.errors import InputError

DEFAULT_HOLD = 50


def fa_sine_angles(option: str, fa: float, repetitions: int) -> tuple[float, ...]:
    """Per-TR flip angles [deg] of ``--fa-sine AMPLITUDE,PERIOD[,HOLD]``; InputError unless all lie
    in (0, 180), PERIOD [TRs] is positive and HOLD (TRs per angle, default 50) a whole number >= 1."""
    parts = option.split(",")
    try:
        if len(parts) not in (2, 3):
            raise ValueError
        amplitude, period = float(parts[0]), float(parts[1])
        hold = int(parts[2]) if len(parts) == 3 else DEFAULT_HOLD
    except ValueError:
        raise InputError(f"--fa-sine takes AMPLITUDE,PERIOD[,HOLD] (degrees, TRs, TRs), e.g. 25,300,50, "
                         f"got {option!r}") from None
    if not period > 0:
        raise InputError(f"--fa-sine: the period must be a positive number of TRs, got {period:g}")
    if hold < 1:
        raise InputError(f"--fa-sine: HOLD must be a whole number of TRs >= 1, got {hold}")
    angles = sine_flip_angles(fa, amplitude, period, repetitions, hold)
    if not all(0 < angle < 180 for angle in angles):
        raise InputError(f"--fa-sine {option} with --fa {fa:g} gives flip angles from {min(angles):g} to "
                         f"{max(angles):g} degrees; every one must lie between 0 and 180 (exclusive)")
    return angles


def sine_flip_angles(flip_angle: float, amplitude: float, period: float, repetitions: int,
                     hold: int = 1) -> tuple[float, ...]:
    """α_n = flip_angle + amplitude·sin(2π m / period), m = hold·⌊n/hold⌋, for n = 0 … repetitions − 1,
    in the unit of `flip_angle` and `amplitude`; `period` [TRs] must be positive. α_0 = flip_angle
    exactly; the sine term is rounded to 1e-12 so that mathematically equal angles are equal.
    `hold` [TRs] keeps each angle for that many TRs: every distinct flip angle is one more pulse
    the Bloch engine integrates per evaluation (block reuse), so a smooth sine (hold 1, one
    angle per TR) costs ~90× a constant train and plateaus of 50 TRs ~4× (docs/reconstruction.md)."""
    if not (math.isfinite(amplitude) and math.isfinite(period) and period > 0):
        raise InputError(f"a sine flip-angle schedule needs a finite amplitude and a positive period "
                         f"in TRs, got amplitude {amplitude:g}, period {period:g}")
    if not (isinstance(hold, (int, np.integer)) and hold >= 1):
        raise InputError(f"a sine flip-angle schedule holds each angle for a whole number >= 1 of TRs, "
                         f"got {hold!r}")
    starts = np.arange(0, repetitions, hold)  # one angle per plateau, computed once so that
    plateau = [flip_angle + round(amplitude * math.sin(2 * math.pi * m / period), 12) for m in starts]
    return tuple(np.repeat(plateau, hold)[:repetitions].tolist())  # equal angles stay equal
