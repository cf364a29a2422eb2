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


def refuse_milliseconds(option: str, largest: float, name: str) -> None:
    """InputError when ``largest``, the largest value of ``option`` (a ``name`` = "T1" or "T2"
    in seconds), lies above :data:`SECONDS_LIMITS`: it looks like milliseconds."""
    if largest > SECONDS_LIMITS[name]:
        raise InputError(f"{option} {largest:g} looks like milliseconds (a {name} above "
                         f"{SECONDS_LIMITS[name]:g} s is not physical); give seconds")
