"""Values given in the wrong unit: relaxation times in milliseconds where seconds are meant (the
one rule every command applies to its inputs: T1, T2 options, maps, references) and flip angles
in radians where degrees are meant."""
from __future__ import annotations

from blochmap.service.errors import InputError

SECONDS_LIMITS = {"T1": 100.0, "T2": 10.0}
"""Largest T1 and T2 [s] taken as seconds: no tissue or phantom tube comes near them (free
water: T1 ≈ 3–4 s, T2 ≈ 2–3 s), while a map in milliseconds exceeds them in every tube. A
foreign T1 map whose median positive value exceeds its limit is refused as milliseconds, as
are tubes (analyze: median over their pixels), references and command-line values that do."""

PLAUSIBLE_FLIP_ANGLE = 1.0
"""Smallest nominal flip angle [deg] taken without a warning (radians given as degrees)."""

MAX_OFF_RESONANCE_HZ = 1e4
"""Largest |Δf| [Hz] taken: 80 ppm at 3 T, far beyond a shimmed object (fat lies at 440 Hz).
Beyond it CVODE follows the precession for minutes and then fails (1e8 Hz)."""


def refuse_off_resonance(what: str, largest_hz: float) -> None:
    """InputError when the largest |Δf| [Hz] of ``what`` exceeds :data:`MAX_OFF_RESONANCE_HZ`."""
    if abs(largest_hz) > MAX_OFF_RESONANCE_HZ:
        raise InputError(f"{what} reaches |Δf| = {abs(largest_hz):.3g} Hz, beyond "
                         f"{MAX_OFF_RESONANCE_HZ:g} Hz: no object in a scanner lies that far "
                         "off resonance (a map in other units, or of another quantity?)")


def refuse_milliseconds(option: str, largest: float, name: str) -> None:
    """InputError when ``largest``, the largest value of ``option`` (a ``name`` = "T1" or "T2"
    in seconds), lies above :data:`SECONDS_LIMITS`: it looks like milliseconds."""
    if largest > SECONDS_LIMITS[name]:
        raise InputError(f"{option} {largest:g} looks like milliseconds (a {name} above "
                         f"{SECONDS_LIMITS[name]:g} s is not physical); give seconds")
