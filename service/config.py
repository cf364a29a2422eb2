"""Reconstruction configuration: TOML file and CLI options → one frozen, validated config.

Units: seconds for times, relative for B1; the TOML table is ``[reconstruct]`` with the field
names below (e.g. ``steps = 12``, ``regularization = "wavelet"``, ``t1_init = 1.0``).
"""
from __future__ import annotations

import dataclasses
import math
import re
from dataclasses import dataclass, field

from blochmap.service.errors import InputError
from blochmap.service.io.raw import read_toml

REGULARIZATIONS = ("l2", "wavelet")
INITS = ("default", "pixelwise")
INNER_SOLVERS = ("auto", "cg", "fista")
PRECONDITIONERS = ("auto", "none", "pixel")  #: of the inner CG (solver/preconditioner.py)
FRAME_BINNINGS = ("auto", "mean", "parity")  #: how single-shot TRs form frames
FRAME_REFINEMENTS = ("auto", "off")  #: whether single-shot frames may shorten during the run
DEFAULT_STEPS, B1_STEPS = 14, 20  #: Gauss–Newton steps without and with B1 estimated
#: Largest values accepted: beyond them a run overflows (α0 1e308, R 1e200: NaN maps or an
#: OverflowError mid-run), fails CVODE (rtol above 1e-2 lets its sensitivities go astray), or
#: never reports (a million steps).
UPPER_BOUNDS = {"steps": 1000, "first_inner": 100_000, "max_inner": 100_000,
                "power_iterations": 10_000, "alpha0": 1e6, "reduction": 1e3, "rtol": 1e-2}
MIN_RTOL = 1e-14  #: smallest CVODE relative tolerance accepted
SCALE_RANGE = (1e-6, 1e6)  #: range of a manual scale (``scales``)
#: initial T1/T2 [s] accepted: the reconstruction's bounds (solver/moba.py ``BOUNDS``: T1 5 ms …
#: 20 s, T2 1 ms … 20 s); outside them the first Bloch simulation starts off the physics
INITIAL_RANGE_S = (0.001, 20.0)
MAX_SLICE_SPINS = 1001  #: isochromats across the slice (each multiplies the Bloch work)


@dataclass(frozen=True)
class ReconConfig:
    """Everything a reconstruction can be told (defaults work for the tube phantom)."""

    #: Gauss–Newton steps; None: 14, or 20 when B1 is estimated (its weak direction needs more
    #: outer steps, docs/reconstruction.md "Preconditioner")
    steps: int | None = None
    alpha0: float = 1.0  #: initial regularization α_0
    reduction: float = 3.0  #: α reduction factor R per Gauss–Newton step
    alpha_min: float = 1e-7  #: smallest α
    #: "auto": conjugate gradients with l2 regularization, FISTA with wavelets; "cg" (l2 only)
    #: or "fista" (the thesis's solver) explicitly (docs/reconstruction.md, measured accuracy)
    inner_solver: str = "auto"
    first_inner: int = 10  #: inner (CG or FISTA) iterations in the first Gauss–Newton step
    max_inner: int = 300  #: cap of inner iterations, min(max_inner, first_inner·2^k)
    power_iterations: int = 20  #: power iterations for the FISTA step size (unused by CG)
    #: CG stops when its residual falls below this fraction of the right-hand side's
    cg_tolerance: float = 1e-10
    #: ε of the temporal subspace of the inner solver's JᴴJ (docs/reconstruction.md); 0: exact
    subspace_tolerance: float = 1e-3
    #: preconditioner of the inner CG: "none", "pixel" (per-pixel block Jacobi of the maps) or
    #: "auto" (pixel when B1 is estimated, none otherwise)
    preconditioner: str = "auto"
    regularization: str = "l2"  #: "l2" (Tikhonov) or "wavelet" (joint l1-wavelet)
    wavelet_weight: float = 1.0  #: l1-wavelet weight relative to α_k
    smoothing: float = 0.1  #: μ of the high-frequency R1/R2 penalty (docs/reconstruction.md)
    #: δ of its edge-preserving form, relative to the median map value (0: quadratic)
    edge_threshold: float = 0.0007
    spokes_per_frame: int = 20  #: TRs binned per frame for single-shot data (at most, with auto)
    #: single-shot frames: "mean" of spokes_per_frame TRs, "parity" (their even and odd TRs as
    #: two frames), or "auto": parity when the signal alternates from TR to TR, and fewer TRs
    #: when it bends within a frame (service/frames.py, docs/reconstruction.md)
    frame_binning: str = "auto"
    #: "auto": a radial single shot whose maps show tissue that relaxes within the frames is
    #: reconstructed again in frames of 4 TRs (service/reconstruct.py); "off": one run
    frame_refinement: str = "auto"
    trs_per_frame: int = 5  #: TRs averaged per frame for multi-inversion data
    virtual_coils: int = 8  #: SVD coil compression target when there are more coils
    b1_file: str | None = None  #: given relative B1 map (fixed)
    b0_file: str | None = None  #: given off-resonance (B0) map [Hz] (fixed)
    estimate_b1: bool = False  #: estimate B1 as a map (smooth)
    kss: float = 1.0  #: constant slice-profile flip-angle factor k_ss
    slice_spins: int = 1  #: isochromats across the slice (1 = ideal profile)
    t1_init: float = 1.0  #: initial T1 [s]
    t2_init: float = 0.1  #: initial T2 [s]
    init: str = "default"  #: "default" constant maps or "pixelwise" quick estimate
    scales: dict = field(default_factory=dict)  #: manual scales {"R1": s, ...}; else automatic
    mask_threshold: float = 0.08  #: support = gridded image above this fraction of its 99th pct
    refine_step: int = 4  #: Gauss–Newton step at which the support is refined from |M0| (0: never)
    #: refined support: coil-combined |M0| above this × 99th pct (a third of it where the
    #: gridded image shows signal, solver/moba.py WEAK_FRACTION)
    refine_threshold: float = 0.3
    rtol: float = 1e-6  #: CVODE relative tolerance in the reconstruction
    kspace_taper: float = 1.0  #: radial data weight rolls off from this fraction of k_max (1: off)
    seed: int = 0  #: random generator seed (power iterations)

    def __post_init__(self) -> None:
        positive_int = ("steps", "first_inner", "max_inner", "power_iterations",
                        "spokes_per_frame", "trs_per_frame", "virtual_coils", "slice_spins")
        for name in positive_int:
            value = getattr(self, name)
            if name == "steps" and value is None:
                continue
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise InputError(f"config: {name} must be a whole number >= 1, got {value!r}")
        for name, most in UPPER_BOUNDS.items():
            value = getattr(self, name)
            if value is not None and _number(value) and value > most:
                raise InputError(f"config: {name} must be at most {most:g}, got {value!r}")
        for name in ("alpha0", "kss", "t1_init", "t2_init", "rtol"):
            if not _number(getattr(self, name)) or getattr(self, name) <= 0:
                raise InputError(f"config: {name} must be a positive number, got "
                                 f"{getattr(self, name)!r}")
        if self.rtol < MIN_RTOL:
            raise InputError(f"config: rtol must be at least {MIN_RTOL:g} (CVODE's relative "
                             f"tolerance; double precision resolves no finer), got {self.rtol!r}")
        for name in ("refine_step", "seed"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 0:
                raise InputError(f"config: {name} must be a whole number >= 0, got {value!r}")
        if not isinstance(self.estimate_b1, bool):
            raise InputError(f"config: estimate_b1 must be true or false, got "
                             f"{self.estimate_b1!r}")
        for name in ("b1_file", "b0_file"):
            if getattr(self, name) is not None and not isinstance(getattr(self, name), str):
                raise InputError(f"config: {name} must be a file name, got "
                                 f"{getattr(self, name)!r}")
            if isinstance(getattr(self, name), str) and not getattr(self, name).strip():
                raise InputError(f"config: {name} is empty; give a file name or leave it out "
                                 "(it was taken as no map)")
        if not isinstance(self.scales, dict):
            raise InputError(f"config: scales must be a table such as {{R1 = 1.0}}, got "
                             f"{self.scales!r}")
        for name in ("alpha_min", "wavelet_weight", "smoothing", "edge_threshold",
                     "mask_threshold",
                     "refine_threshold"):
            if not _number(getattr(self, name)) or getattr(self, name) < 0:
                raise InputError(f"config: {name} must be >= 0, got {getattr(self, name)!r}")
        for name in ("mask_threshold", "refine_threshold"):
            if getattr(self, name) >= 1:
                raise InputError(f"config: {name} is a fraction of the image's 99th percentile "
                                 f"and must lie in [0, 1), got {getattr(self, name)!r}")
        for name in ("t1_init", "t2_init"):
            low, high = INITIAL_RANGE_S
            if not low <= getattr(self, name) <= high:
                raise InputError(f"config: {name} is in seconds and must lie in "
                                 f"[{low:g}, {high:g}], got {getattr(self, name)!r}")
        if self.slice_spins > MAX_SLICE_SPINS:
            raise InputError(f"config: slice_spins must be at most {MAX_SLICE_SPINS} "
                             f"(isochromats across the slice), got {self.slice_spins!r}")
        if not _number(self.cg_tolerance) or not 0 < self.cg_tolerance < 1:
            raise InputError(f"config: cg_tolerance must lie in (0, 1), got "
                             f"{self.cg_tolerance!r}")
        if not _number(self.subspace_tolerance) or not 0 <= self.subspace_tolerance < 1:
            raise InputError(f"config: subspace_tolerance must lie in [0, 1), got "
                             f"{self.subspace_tolerance!r}")
        if not _number(self.kspace_taper) or not 0 <= self.kspace_taper <= 1:
            raise InputError(f"config: kspace_taper must be in [0, 1], got {self.kspace_taper!r}")
        if not _number(self.reduction) or self.reduction < 1:
            raise InputError(f"config: reduction must be >= 1, got {self.reduction!r}")
        if self.regularization not in REGULARIZATIONS:
            raise InputError(f"config: regularization must be one of {REGULARIZATIONS}, "
                             f"got {self.regularization!r}")
        if self.inner_solver not in INNER_SOLVERS:
            raise InputError(f"config: inner_solver must be one of {INNER_SOLVERS}, "
                             f"got {self.inner_solver!r}")
        if self.inner_solver == "cg" and self.regularization != "l2":
            raise InputError("config: inner_solver 'cg' needs regularization 'l2'")
        if self.preconditioner not in PRECONDITIONERS:
            raise InputError(f"config: preconditioner must be one of {PRECONDITIONERS}, "
                             f"got {self.preconditioner!r}")
        if self.frame_refinement not in FRAME_REFINEMENTS:
            raise InputError(f"config: frame_refinement must be one of {FRAME_REFINEMENTS}, "
                             f"got {self.frame_refinement!r}")
        if self.frame_binning not in FRAME_BINNINGS:
            raise InputError(f"config: frame_binning must be one of {FRAME_BINNINGS}, "
                             f"got {self.frame_binning!r}")
        if self.frame_binning == "parity" and self.spokes_per_frame % 2:
            raise InputError(f"config: frame_binning parity needs an even spokes_per_frame, "
                             f"got {self.spokes_per_frame}")
        if self.init not in INITS:
            raise InputError(f"config: init must be one of {INITS}, got {self.init!r}")
        if self.estimate_b1 and self.b1_file:
            raise InputError("config: estimate_b1 and b1_file exclude each other")
        for name, value in self.scales.items():
            if name not in ("R1", "R2", "M0", "B1") or not _number(value) or value <= 0:
                raise InputError(f"config: scales.{name} must be a positive number for one of "
                                 "R1, R2, M0, B1")
            if not SCALE_RANGE[0] <= value <= SCALE_RANGE[1]:
                raise InputError(f"config: scales.{name} must lie in [{SCALE_RANGE[0]:g}, "
                                 f"{SCALE_RANGE[1]:g}] (a factor of the unknowns), got {value!r}")

    @property
    def gauss_newton_steps(self) -> int:
        """The Gauss–Newton steps actually run (None resolved)."""
        if self.steps is not None:
            return self.steps
        return B1_STEPS if self.estimate_b1 else DEFAULT_STEPS

    @property
    def inner_preconditioner(self) -> str:
        """The CG preconditioner actually used ("auto" resolved)."""
        if self.preconditioner != "auto":
            return self.preconditioner
        return "pixel" if self.estimate_b1 else "none"

    @property
    def solver(self) -> str:
        """The inner solver actually used ("auto" resolved)."""
        if self.inner_solver != "auto":
            return self.inner_solver
        return "cg" if self.regularization == "l2" else "fista"

    def to_dict(self) -> dict:
        """Plain dict (for the maps file's attributes)."""
        return dataclasses.asdict(self)


def _number(value) -> bool:
    """A finite int or float (not a bool, NaN or ±inf)."""
    return (isinstance(value, (int, float)) and not isinstance(value, bool)
            and math.isfinite(value))


FIELDS = {f.name for f in dataclasses.fields(ReconConfig)}


def load_config(path: str | None, overrides: dict | None = None,
                command_line: bool = False) -> ReconConfig:
    """Config from a TOML file (table ``[reconstruct]`` or top level) plus overrides;
    ``command_line``: the overrides are reconstruct's options as typed, so a bad one is named
    as its option (``--steps must be …``), a bad value of the file by the file (the watch
    service merges its config, command line and sidecars into the overrides and names them
    itself)."""
    values = {}
    if path:
        document = read_toml(path, "config file")
        values = document.get("reconstruct", document)
        if not isinstance(values, dict):
            raise InputError(f"{path}: [reconstruct] must be a table of options "
                             f"(e.g. [reconstruct] steps = 12), got {values!r}")
        if "reconstruct" in document and len(document) > 1:
            others = sorted(set(document) - {"reconstruct"})
            named = ", ".join(f"[{name}]" if isinstance(document[name], dict) else name
                              for name in others)
            raise InputError(f"{path}: a config file is read for its [reconstruct] table only, "
                             f"so {named} would be ignored (options go inside [reconstruct] or, "
                             f"without that table, at the top; a [protocol] table goes in "
                             f"--protocol FILE, a [watch] table in blochmap watch --config)")
        values = dict(values)
        unknown = sorted(set(values) - FIELDS)
        if unknown:
            tables = [name for name in unknown if isinstance(values[name], dict)]
            hint = (f" ([{tables[0]}] is a table: options go in [reconstruct] or at the top)"
                    if tables else "")
            raise InputError(f"{path}: unknown option(s) {', '.join(unknown)}{hint}")
    given = {k: v for k, v in (overrides or {}).items() if v is not None}
    in_file = set(values)
    values.update(given)
    try:
        return ReconConfig(**values)
    except InputError as error:
        if not command_line and given:  # the caller names the sources of its overrides
            raise
        raise InputError(_named_source(str(error), given, path, in_file)) from None


def _option(field: str) -> str:
    return f"--{field.replace('_', '-')}"


def _named_source(message: str, given: dict, path: str | None, in_file=()) -> str:
    """A config value's message ("config: steps must be …") naming where the value came from:
    the command line's option (``--steps must be …``; ``given``: the options typed) or the
    config file (``c.toml: steps …``; ``in_file``: the names it sets); else as it was.  A
    message about two settings ("inner_solver 'cg' needs regularization 'l2'") names where
    each came from."""
    if not message.startswith("config: "):
        return message
    text = message[len("config: "):]
    settings = text.split(", got ", 1)[0]  # the value given may hold any word
    named = [word for word in dict.fromkeys(re.findall(r"[a-z][a-z0-9_]*", settings))
             if word in FIELDS]
    if len(named) > 1 and any(name in given for name in named):
        def source(name: str) -> str:
            if name in given:
                return f"{name} from {_option(name)}"
            return f"{name} in {path}" if name in in_file else f"{name} by default"
        lead = f"{path}: " if path and any(n in in_file and n not in given for n in named) else ""
        return f"{lead}{text} ({', '.join(map(source, named))})"
    field = text.split(" ", 1)[0]
    if field in given:
        return f"{_option(field)}{text[len(field):]}"
    return f"{path}: {text}" if path else message
