"""Sequences as lists of event blocks (frozen, validated dataclasses).

All times in seconds, angles in radians (degrees are converted at the user interface only).
A block starts where the previous one ended; a :class:`Readout` records Mx + i·My at that
instant.  Builders for the sequences of the thesis are in :mod:`blochmap.solver.protocols`.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from blochmap.solver.pulses import PulseShape


class SequenceError(ValueError):
    """An impossible sequence (negative times, TE > TR, pulse longer than its interval, ...)."""


def _check_time(name: str, value: float) -> None:
    if not np.isfinite(value) or value < 0:
        raise SequenceError(f"{name} must be a finite time >= 0 s, got {value!r}")


@dataclass(frozen=True)
class Inversion:
    """Inversion at the start of a preparation.

    ``ideal``: instantaneous perfect inversion, independent of B1 (models the adiabatic
    inversion of the thesis).  Otherwise use an :class:`RFPulse` of 180° with a duration.
    """

    def duration(self) -> float:
        """Block duration [s]."""
        return 0.0


@dataclass(frozen=True)
class RFPulse:
    """An RF pulse: nominal flip angle [rad] at B1 = 1, phase [rad], envelope (with duration)."""

    flip_angle: float
    phase: float = 0.0
    shape: PulseShape = field(default_factory=PulseShape)

    def __post_init__(self) -> None:
        if not np.isfinite(self.flip_angle) or self.flip_angle <= 0:
            raise SequenceError(f"flip angle must be positive, got {np.degrees(self.flip_angle)}°")
        if not np.isfinite(self.phase):
            raise SequenceError("RF phase must be finite")

    def duration(self) -> float:
        """Block duration [s]."""
        return self.shape.duration


@dataclass(frozen=True)
class FreePrecession:
    """Relaxation and off-resonance precession for ``time`` seconds."""

    time: float

    def __post_init__(self) -> None:
        _check_time("free precession time", self.time)

    def duration(self) -> float:
        """Block duration [s]."""
        return self.time


@dataclass(frozen=True)
class Readout:
    """Records the signal Mx + i·My (and its sensitivities) at this instant."""

    def duration(self) -> float:
        """Block duration [s]."""
        return 0.0


@dataclass(frozen=True)
class Spoiler:
    """Ideal spoiling: transverse magnetisation destroyed instantaneously."""

    def duration(self) -> float:
        """Block duration [s]."""
        return 0.0


BLOCK_TYPES = (Inversion, RFPulse, FreePrecession, Readout, Spoiler)


SINGLE_TRAINS = ("ir-bssfp", "bssfp", "ir-flash", "flash")
"""Names of the builders (solver/protocols.py) whose metadata describe one train of
``repetitions`` TRs, one readout each."""


@dataclass(frozen=True)
class Sequence:
    """An ordered tuple of blocks starting from equilibrium, plus descriptive metadata.

    ``metadata`` holds SI-unit descriptors (e.g. ``tr_s``) written with simulation output.
    """

    blocks: tuple
    name: str = "custom"
    metadata: tuple = ()

    def __post_init__(self) -> None:
        blocks = tuple(self.blocks)
        object.__setattr__(self, "blocks", blocks)
        for position, block in enumerate(blocks):
            if not isinstance(block, BLOCK_TYPES):
                raise SequenceError(f"block {position} is not a sequence block: {block!r}")
        if not any(isinstance(block, Readout) for block in blocks):
            raise SequenceError("the sequence has no readout")

    @property
    def n_readouts(self) -> int:
        """Number of readouts (signal samples per voxel)."""
        return sum(isinstance(block, Readout) for block in self.blocks)

    @property
    def duration(self) -> float:
        """Total duration [s]."""
        return float(sum(block.duration() for block in self.blocks))

    def readout_times(self) -> np.ndarray:
        """Times [s] of the readouts from the sequence start."""
        t, times = 0.0, []
        for block in self.blocks:
            if isinstance(block, Readout):
                times.append(t)
            t += block.duration()
        return np.array(times)

    def receiver_phases(self) -> np.ndarray:
        """RF phase [rad] of the last pulse before each readout (0 before any pulse).

        A receiver that follows the RF phase (as scanners do for phase-cycled bSSFP) sees
        exp(−iφ_n)·(Mx + i·My); demodulating with it removes the alternation of bSSFP signals.
        """
        return self._last_pulse_before_readouts("phase", 0.0)

    def excitation_angles(self) -> np.ndarray:
        """Nominal flip angle [rad] of the last pulse before each readout (0 before any pulse):
        constant for a constant train (after its preparation), varying for a variable one."""
        return self._last_pulse_before_readouts("flip_angle", 0.0)

    def _last_pulse_before_readouts(self, attribute: str, default: float) -> np.ndarray:
        value, values = default, []
        for block in self.blocks:
            if isinstance(block, RFPulse):
                value = getattr(block, attribute)
            elif isinstance(block, Readout):
                values.append(value)
        return np.array(values)

    def first_readouts(self, count: int) -> "Sequence":
        """The sequence up to its ``count``-th readout (blocks after it play no part in those
        readouts): a scan, or one slice of it, that stopped early.  The metadata of a single
        train (IR-bSSFP, bSSFP, IR-FLASH, FLASH) count ``count`` repetitions (a per-TR
        flip-angle train: its first ``count``); other sequences' keep their values."""
        if not 1 <= count <= self.n_readouts:
            raise SequenceError(f"the sequence has {self.n_readouts} readouts, not {count}")
        ends = np.flatnonzero([isinstance(block, Readout) for block in self.blocks])
        meta = dict(self.metadata)
        if self.name in SINGLE_TRAINS and "repetitions" in meta:
            meta["repetitions"] = count
        if self.name in SINGLE_TRAINS and isinstance(meta.get("flip_angle_deg"), tuple):
            meta["flip_angle_deg"] = meta["flip_angle_deg"][:count]
        return Sequence(self.blocks[:ends[count - 1] + 1], self.name, tuple(sorted(meta.items())))

    def with_hard_pulses(self) -> "Sequence":
        """Same timing with every pulse instantaneous at the start of its interval.

        The pulse's duration is given to the following free precession so every readout keeps
        its time (used by ``--hard-pulses`` and the analytic checks).
        """
        out, carry = [], 0.0
        for block in self.blocks:
            if isinstance(block, RFPulse) and block.shape.duration > 0:
                carry += block.shape.duration
                block = RFPulse(block.flip_angle, block.phase, PulseShape("hard", 0.0))
            elif isinstance(block, FreePrecession):
                block = FreePrecession(block.time + carry)
                carry = 0.0
            elif carry and not isinstance(block, RFPulse):
                out.append(FreePrecession(carry))
                carry = 0.0
            out.append(block)
        if carry:
            out.append(FreePrecession(carry))
        return Sequence(tuple(out), self.name, self.metadata)

    def meta(self) -> dict:
        """Metadata as a dict."""
        return dict(self.metadata)
