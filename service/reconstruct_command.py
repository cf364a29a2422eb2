"""Reconstruct T1, T2, M0 and coil maps from raw multi-coil k-space with the Bloch model.

INPUT: ISMRMRD HDF5, blochmap native raw HDF5 (docs/formats.md) or a BART .cfl base name (with
--traj and --protocol, or with a description <base>.toml beside it).  --protocol FILE.toml
supplies what the file's header lacks (a scanner file has no RF pulse description) and
overrides what it has; receiver_phase "rf" (scanners,
BART: data do not alternate from TR to TR), "fixed" (data alternate with the RF phase) or
"auto" (default: detected and logged).  Noise scans prewhiten the coils; every idx.slice is its
own 2D problem.  --b1-map and --b0-map (off-resonance in Hz) fix B1 and Δf to measured maps.
MAPS (HDF5): /T1, /T2 [s] (float32, map[iy, ix]; several slices
(n_slices, ny, nx)), /M0 (complex), /coils, optional /B1; attributes: config and protocol
(JSON), receiver_phase, prewhitened, converged (false: the model did not explain the data),
residual and time per Gauss–Newton step.  Written to a temporary name and renamed when
complete.  Options override the TOML config (table [reconstruct], fields in
docs/reconstruction.md).  Under ``mpiexec -n N`` one slice's Bloch simulation and Fourier
normal are distributed over the ranks, several slices go to the ranks whole.

Examples:
  blochmap reconstruct tubes32.ismrmrd.h5 -o maps.h5 --png maps.png
  blochmap reconstruct scan.ismrmrd.h5 --protocol scan.protocol.toml -o maps.h5 --nifti nii/
  blochmap reconstruct scan.ismrmrd.h5 --protocol scan.protocol.toml --b0-map fieldmap_hz.nii.gz -o maps.h5
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from blochmap.service import io
from blochmap.service.config import (FRAME_BINNINGS, FRAME_REFINEMENTS, INITS, INNER_SOLVERS,
                                     PRECONDITIONERS, REGULARIZATIONS, ReconConfig,
                                     load_config)
from blochmap.service.errors import InputError



def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``blochmap reconstruct`` (shared with ``watch`` for the model options)."""
    parser.add_argument("input", help="raw data: ISMRMRD .h5, native .h5, or BART .cfl base")
    parser.add_argument("-o", "--output", required=True, help="maps file (HDF5)")
    parser.add_argument("--traj", help="BART trajectory .cfl base (with a BART kspace input)")
    parser.add_argument("--protocol", metavar="FILE.toml",
                        help="protocol values (tr_s, te_s, flip_angle_deg, rf_duration_s, bwtp, "
                             "rf_window, inversion, sequence_type (IR-bSSFP, bSSFP, IR-FLASH, "
                             "FLASH), ti_s, receiver_phase, seq_file, …) that the "
                             "input lacks or that override its header; required for BART input "
                             "(docs/formats.md, \"Protocol files\")")
    parser.add_argument("--seq-file", metavar="FILE",
                        help="the sequence as a TOML/JSON file of blochmap simulate --seq-file "
                             "(docs/physics.md), one readout per repetition of the data; "
                             "replaces the sequence of the header or --protocol (protocol key "
                             "seq_file)")
    parser.add_argument("--b1-map", help="measured relative B1 (flip-angle scale) to fix B1: "
                                         "an HDF5 file with /B1 (a maps file), a BART .cfl or "
                                         "a NIfTI .nii/.nii.gz image")
    parser.add_argument("--b0-map", help="measured off-resonance Δf [Hz] to simulate each voxel "
                                         "with (bSSFP's signal depends on it): an HDF5 file "
                                         "with /B0, a BART .cfl or a NIfTI .nii/.nii.gz image "
                                         "(docs/reconstruction.md, \"Off-resonance\")")
    parser.add_argument("--png", help="also write a PNG quick-look of T1/T2/M0 (a row per slice)")
    parser.add_argument("--nifti", metavar="DIR",
                        help="also write T1/T2/M0(/B1/B0).nii.gz into DIR (no T2 for IR-FLASH; "
                             "float32, x-y-slice, affine from the ISMRMRD geometry)")
    add_model_arguments(parser)


#: Config fields with a command-line option: (field, argparse keywords, help); the option is
#: ``--field-name`` and the help ends with the field's default from ReconConfig.
MODEL_OPTIONS = (
    ("steps", {"type": int}, "Gauss-Newton steps; none given: 14, or 20 with --estimate-b1"),
    ("alpha0", {"type": float}, "initial regularization α_0"),
    ("reduction", {"type": float}, "α reduction per step"),
    ("max_inner", {"type": int}, "inner iteration cap"),
    ("cg_tolerance", {"type": float}, "CG stops at this relative residual (0 < t < 1)"),
    ("subspace_tolerance", {"type": float}, "temporal subspace of the inner solver's normal "
     "operator: worst relative residual of a voxel's frame curve, 0: exact"),
    ("preconditioner", {"choices": PRECONDITIONERS}, "preconditioner of the inner CG; pixel: "
     "per-pixel block Jacobi of the maps, auto: pixel with --estimate-b1, else none"),
    ("inner_solver", {"choices": INNER_SOLVERS},
     "solver of the linearized problems; auto: CG with l2, FISTA with wavelets"),
    ("regularization", {"choices": REGULARIZATIONS}, "map regularizer"),
    ("wavelet_weight", {"type": float}, "l1-wavelet weight relative to α"),
    ("smoothing", {"type": float}, "high-frequency penalty μ on the R1/R2 maps, 0: off"),
    ("edge_threshold", {"type": float}, "edge-preserving form of that penalty: δ relative to "
     "the median map value, 0: quadratic"),
    ("spokes_per_frame", {"type": int}, "TRs per frame for single-shot data (at most, with "
     "frame_binning auto)"),
    ("frame_binning", {"choices": FRAME_BINNINGS}, "single-shot frames: mean of spokes_per_frame "
     "TRs, parity (even and odd TRs apart), or auto (parity when the signal alternates, fewer "
     "TRs when it bends within a frame)"),
    ("frame_refinement", {"choices": FRAME_REFINEMENTS}, "auto: reconstruct a radial single "
     "shot again in frames of 4 TRs when its maps show tissue that relaxes within the frames "
     "(short T1*, or T2 close to T1), stopping the first run once two steps' maps show a short "
     "T1*; off: one run, and a warning"),
    ("trs_per_frame", {"type": int}, "TRs per frame for multi-inversion data"),
    ("virtual_coils", {"type": int}, "SVD coil compression target"),
    ("estimate_b1", {"action": "store_true", "default": None},
     "estimate B1 as a smooth map (needs variable flip angles)"),
    ("kss", {"type": float}, "constant slice-profile factor k_ss"),
    ("slice_spins", {"type": int}, "isochromats across the slice"),
    ("t1_init", {"type": float}, "initial T1 [s]"),
    ("t2_init", {"type": float}, "initial T2 [s]"),
    ("init", {"choices": INITS}, "initial maps"),
)
OVERRIDES = tuple(field for field, _, _ in MODEL_OPTIONS)


def add_model_arguments(parser: argparse.ArgumentParser,
                        config_help: str = "TOML file with a [reconstruct] table") -> None:
    """Model and solver options (each overrides the --config file, described by
    ``config_help``)."""
    parser.add_argument("--config", help=config_help)
    group = parser.add_argument_group("solver (override the config file; defaults in brackets)")
    defaults = ReconConfig()
    for field, keywords, text in MODEL_OPTIONS:
        default = getattr(defaults, field)
        group.add_argument("--" + field.replace("_", "-"), **keywords,
                           help=f"{text} [{'auto' if default is None else default}]")


def config_from_args(args):
    """The validated config: file, then command-line overrides."""
    return load_config(args.config, {name: getattr(args, name, None) for name in OVERRIDES},
                       command_line=True)


def config_path(config_file: str | None, value: str | None) -> str | None:
    """A path given in the config file, relative to that file's folder (absolute stays)."""
    if not value or config_file is None:
        return value
    return str(Path(config_file).parent / value)


def given_protocol(args):
    """The ``--protocol`` table with ``--seq-file`` (which wins over its ``seq_file``) on top;
    None when neither is given."""
    seq_file = getattr(args, "seq_file", None)
    protocol_file = None if _bart_input(args.input) and args.traj else args.protocol
    table = io.read_protocol(protocol_file)
    if seq_file is None:
        return table
    values = {} if table is None else dict(table.values)
    return io.ProtocolTable({**values, "seq_file": seq_file},
                            "--seq-file" if table is None else table.where)


def _bart_input(path: str) -> bool:
    return path.endswith(".cfl") or io.files.exists(path + ".cfl")


def read_input(args):
    """Raw data from any supported format, completed or overridden by ``--protocol`` and
    ``--seq-file`` (BART .cfl input needs --traj and --protocol)."""
    path = args.input
    if _bart_input(path):
        description = Path(path.removesuffix(".cfl") + ".toml")
        if not args.traj and io.files.exists(description):  # read_raw takes the description beside it
            return io.read_raw(path, given_protocol(args))
        if not (args.traj and args.protocol):
            raise InputError(f"{path}: BART input needs --traj and --protocol, or a description "
                             f"{description.name} beside it (docs/formats.md)")
        return io.read_bart_raw(path.removesuffix(".cfl"), args.traj.removesuffix(".cfl"),
                                args.protocol, given_protocol(args))
    if getattr(args, "traj", None):
        raise InputError(f"{path}: --traj is for BART .cfl input; this file carries its own "
                         "trajectory")
    return io.read_raw(path, given_protocol(args))


def input_paths(args, config=None) -> list:
    """Every file the command reads (a BART base as its .cfl and .hdr, the maps a `config`
    names): no output may be one."""
    paths = [args.input, args.protocol, args.config, getattr(args, "b1_map", None),
             getattr(args, "b0_map", None), getattr(args, "seq_file", None)]
    if config is not None:
        paths += [config_path(args.config, config.b1_file), config_path(args.config, config.b0_file)]
    for base in (args.input, getattr(args, "traj", None)):
        if base is not None:
            paths += io.cfl_paths(base)
    if not getattr(args, "traj", None):  # a BART description's own files are inputs too
        paths += io.described_files(args.input)
    return paths


def check_outputs(args, config=None) -> None:
    """Fail early when the maps file or the PNG cannot be written where asked, or would
    replace an input (the maps `config` names included) or each other."""
    io.files.check_outputs({"-o": args.output, "--png": args.png}, input_paths(args, config))
    nifti = getattr(args, "nifti", None)
    for option, path in (("-o", args.output), ("--png", args.png)):
        if nifti and path and io.files.resolved(nifti) == io.files.resolved(path):
            raise InputError(f"{path}: --nifti and {option} name the same path (--nifti is a "
                             "directory of NIfTI maps)")


def run(args) -> int:
    """Validate everything, then reconstruct and write the maps.

    Under ``mpiexec -n N`` rank 0 does all of this with the Bloch model and the frames of FᴴF
    spread over the ranks;
    ranks > 0 serve as workers.  A failing or silent rank ends the job with one message.
    """
    import dataclasses

    from blochmap.service.pipeline import reconstruct_one_slice, run_reconstruction
    from blochmap.workers import WorkerFailure, bloch_world

    from blochmap.solver.sequence import SequenceError

    with bloch_world(slice_job=reconstruct_one_slice,
                     usage_errors=(InputError, SequenceError)) as world:
        if world.is_worker:
            return world.serve()
        config = config_from_args(args)
        check_outputs(args, config)
        raw = read_input(args)
        if args.nifti:  # the directory and the slice geometry, before the long work
            from blochmap.service.io import nifti

            nifti.check_output(args.nifti, raw)
        if args.b1_map and config.estimate_b1:
            raise InputError("--b1-map and --estimate-b1 exclude each other: a measured B1 map "
                             "fixes B1, --estimate-b1 estimates it")
        notes = []  # how NIfTI maps were placed on the data's grid
        measured = {}
        for field, option, reader in (("b1_file", args.b1_map, io.read_b1_map),
                                      ("b0_file", args.b0_map, io.read_b0_map)):
            path = option or config_path(args.config, getattr(config, field))  # option wins
            measured[field] = reader(path, raw.image_shape, len(raw.slice_indices), raw,
                                     notes) if path else None
            if path:  # the maps file's config (and the log) name the map used
                config = dataclasses.replace(config, **{field: str(io.files.resolved(path))})
        factory = world.bloch_factory if world.size > 1 else None  # None: as without MPI
        try:
            run_reconstruction(raw, config, args.output, b1_map=measured["b1_file"],
                               b0_map=measured["b0_file"], map_notes=notes, png=args.png,
                               bloch_factory=factory, normal_factory=world.normal_factory,
                               slice_runner=world.slice_runner, nifti=args.nifti,
                               protocol_file=args.protocol,
                               command=getattr(args, "command_line", None))
        except WorkerFailure as failure:
            print(f"blochmap: error: {failure}", file=sys.stderr)
            return 1
    return 0
