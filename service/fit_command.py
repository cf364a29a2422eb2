"""Pixel-wise reference and baseline maps: IR-SE T1, multi-TE SE T2, analytic IR-bSSFP, Look-Locker.

--model ir-se   INPUT: image series .npz (array "images" (n, ny, nx), real or complex, and
                "ti" [s]) or .npy (n, ny, nx) with --times. Fits S = A - B exp(-TI/T1) (signed:
                complex images are phase-corrected with the image at the longest TI) or its
                magnitude. T2 is NaN (not measured).
--model se      INPUT as above with "te" [s]: S = M0 exp(-TE/T2) (+ C with --offset), on
                magnitudes. T1 is NaN.
--model ir-bssfp-analytic
                INPUT: raw IR-bSSFP data (as for reconstruct). Frames are gridded (density-
                compensated adjoint NUFFT, --spokes-per-frame TRs per frame for single-shot
                data), coil-combined per pixel as a rank-one frames x coils matrix (sign: the
                first frame after the inversion is negative), and fitted pixel-wise with
                S = S_ss - (S_ss + S0) exp(-t/T1*) averaged over each frame's TRs, then
                T1 = T1* S0/S_ss cos(a/2), T2 = T1* sin^2(a/2) / (1 - S_ss/S0 cos(a/2)),
                M0 = S0/sin(a/2) with Gaussian error propagation. Exact for hard pulses; biased
                for real (sinc) pulses and slice profiles (docs/analysis.md).
--model look-locker
                INPUT: raw IR-FLASH data. Frames gridded and coil-combined as for
                ir-bssfp-analytic, fitted with S = A - B exp(-t/T1*) (t: start of each TR from
                the first's, averaged over each frame's TRs), then T1 = T1* (B/A - 1)
                (Deichmann & Haase 1992), M0 = (B - A)/sin(a); with the file's TI before the
                train, T1 (2 exp(-TI/T1) - 1) = T1* (B/A - 1). T2 is NaN (not measured).

OUTPUT: a maps file (docs/formats.md) with /T1, /T2 [s], /M0, /coils and the uncertainties
/T1_std, /T2_std, /M0_std (and the model's other parameters), written atomically; analyse it
with ``blochmap analyze``.

Examples:
  blochmap fit --model ir-se ir-se.npz -o t1-reference.h5
  blochmap fit --model se se.npy --times 0.015,0.055,0.095,0.135 --offset -o t2-reference.h5
  blochmap fit --model ir-bssfp-analytic tubes24-singleshot.ismrmrd.h5 -o baseline.h5
  blochmap fit --model look-locker flash32.ismrmrd.h5 -o look-locker.h5
"""
from __future__ import annotations

import argparse
import re
import sys
import time
from pathlib import Path

import numpy as np

from blochmap.service import fitting, io
from blochmap.service.errors import InputError

MODELS = ("ir-se", "se", "ir-bssfp-analytic", "look-locker")
RAW_MODELS = {"ir-bssfp-analytic": "IR-bSSFP", "look-locker": "IR-FLASH"}
"""Models fitted to gridded frames of raw data, and the sequence_type each needs."""
SIGNALS = ("auto", "magnitude", "signed")
DEFAULT_MASK_FRACTION = 0.1
"""Pixels are fitted where the signal reaches this fraction of its 99th percentile over the
image [1] (the series' peak |signal|; for IR-bSSFP its RMS over the frames); elsewhere the
maps are 0."""
FIT_UNITS = {"T1_std": "s", "T2_std": "s", "M0_std": "a.u.", "T1_star": "s", "T1_star_std": "s",
             "S_ss": "a.u.", "S0": "a.u.", "A": "a.u.", "B": "a.u.", "C": "a.u.",
             "residual_rms": "a.u."}
"""Units of the datasets a fit adds to the maps file."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("input", help="image series (.npz/.npy) or raw data (ir-bssfp-analytic, "
                                      "look-locker)")
    parser.add_argument("--model", required=True, choices=MODELS, help="signal model")
    parser.add_argument("-o", "--output", required=True, help="maps file (HDF5)")
    parser.add_argument("--times", help="TI or TE list [s], comma-separated, or a text/CSV file "
                                        "of values (commas, semicolons or white space; '#' "
                                        "comments) (default: 'ti'/'te' of the .npz)")
    parser.add_argument("--signal", choices=SIGNALS, default="auto",
                        help="ir-se: magnitude or signed model (default: signed for complex or "
                             "negative data)")
    parser.add_argument("--offset", action="store_true", help="se: add a constant offset C")
    parser.add_argument("--mask-fraction", type=float, default=DEFAULT_MASK_FRACTION,
                        help="fit pixels whose signal (series peak; IR-bSSFP: RMS over frames) "
                             "reaches this fraction of its 99th percentile (default %(default)s)")
    parser.add_argument("--png", help="also write a PNG quick-look")
    group = parser.add_argument_group("ir-bssfp-analytic and look-locker")
    group.add_argument("--spokes-per-frame", type=int, default=20,
                       help="TRs per frame for single-shot data (default %(default)s)")
    group.add_argument("--b1-map", help="HDF5 with /B1: flip angle B1*alpha in the conversion")
    group.add_argument("--traj", help="BART trajectory .cfl base (with a BART kspace input)")
    group.add_argument("--protocol", metavar="FILE.toml",
                       help="protocol values the raw data lack or get wrong (as reconstruct's --protocol): needed for BART input and for scanner files without blochmap's RF values")


# --- image series ----------------------------------------------------------------------------


def read_series(path: str, model: str, times_option: str | None) -> tuple[np.ndarray, np.ndarray]:
    """(images (n, ny, nx), times (n,) [s]) of an image-series file."""
    name = "ti" if model == "ir-se" else "te"
    loaded = io.read_numpy(path, "a .npy or .npz numpy file")
    if isinstance(loaded, np.ndarray):
        images, stored = loaded, None
    else:
        with loaded:
            if "images" not in loaded.files:
                raise InputError(f"{path}: the .npz file has no array 'images' (has {', '.join(loaded.files)})")
            images = io.npz_member(loaded, "images", path)
            stored = io.npz_member(loaded, name, path) if name in loaded.files else None
    times = parse_times(times_option) if times_option else stored
    if times is None:
        raise InputError(f"{path}: give the {name.upper()} values [s] with --times or as array '{name}'")
    times = np.asarray(times)
    if times.dtype.kind not in "iuf":
        raise InputError(f"{path}: the {name.upper()} values must be numbers [s], got data type "
                         f"{times.dtype}")
    return _checked_series(path, images, times.astype(float), name)


def parse_times(option: str) -> np.ndarray:
    """Times [s] from 'a,b,c' or a text file with one or more values per line (separated by
    commas, semicolons or white space, as numpy.savetxt writes a row; lines starting with '#'
    and anything after a '#' are comments)."""
    is_file = Path(option).is_file()
    text = Path(option).read_text(errors="replace") if is_file else option
    values = []
    for number, line in enumerate(text.splitlines(), 1):
        for field in re.split(r"[,;\s]+", line.split("#")[0]):
            if not field.strip():
                continue
            try:
                values.append(float(field))
            except ValueError:
                where = f"--times {option}, line {number}" if is_file else "--times"
                shown = line.split("#")[0].strip()
                quoted = repr(field) if field == shown else f"{field!r} in {shown!r}"
                raise InputError(f"{where}: {quoted} is not a number (times in seconds)") \
                    from None
    return np.array(values)


MAX_IMAGE_VALUE = 1e100
"""Largest image magnitude fitted (values of 1e300 made the SVD of the fit fail)."""


def _checked_series(path: str, images, times: np.ndarray, name: str):
    images = np.asarray(images)
    if images.ndim != 3 or images.dtype.kind not in "iufc":
        raise InputError(f"{path}: images must be a numeric (n, ny, nx) array, got {images.dtype} {images.shape}")
    if times.ndim != 1 or times.size != images.shape[0]:
        raise InputError(f"{path}: {images.shape[0]} images but {times.size} {name.upper()} values")
    if not np.all(np.isfinite(times)) or times.min() < 0 or not np.isfinite(images).all():
        raise InputError(f"{path}: {name.upper()} values must be seconds >= 0 and images finite")
    if np.abs(images).max() > MAX_IMAGE_VALUE:
        raise InputError(f"{path}: image values up to {np.abs(images).max():.3g} overflow the "
                         f"fit's squares; scale the images below {MAX_IMAGE_VALUE:g}")
    if times.max() > 100:
        raise InputError(f"{path}: {name.upper()} values above 100 s look like milliseconds; give seconds")
    if np.unique(times).size < 4:
        raise InputError(f"{path}: a three-parameter fit needs at least 4 distinct {name.upper()} values")
    return images, times


def signal_mask(magnitude: np.ndarray, fraction: float) -> np.ndarray:
    """Pixels whose peak magnitude over the series (axis 0) reaches `fraction` of its p99."""
    peak = np.max(magnitude, axis=0)
    return peak >= fraction * np.percentile(peak, 99)


def signed_series(images: np.ndarray, times: np.ndarray) -> np.ndarray:
    """Real signal with the phase of the image at the longest time removed (per pixel)."""
    if not np.iscomplexobj(images):
        return images.astype(float)
    reference = images[int(np.argmax(times))]
    phase = np.exp(-1j * np.angle(reference))
    return np.real(images * phase[None])


def fit_series(args) -> tuple[dict, dict]:
    """(maps, extra config) for the ir-se and se models."""
    if args.offset and args.model != "se":
        raise InputError(f"--offset is for --model se, not {args.model}")
    images, times = read_series(args.input, args.model, args.times)
    if not np.any(images):
        raise InputError(f"{args.input}: the images are zero everywhere: nothing to fit")
    mask = signal_mask(np.abs(images), args.mask_fraction)
    if args.model == "ir-se":
        signed = args.signal == "signed" or (args.signal == "auto" and (
            np.iscomplexobj(images) or images.min() < 0))
        series = signed_series(images, times) if signed else np.abs(images)
        result = fitting.fit_ir_se(series[:, mask].T, times, magnitude=not signed)
        fitted = {"T1": result.value("T1"), "T1_std": result.std("T1"), "M0": result.value("A"),
                  "M0_std": result.std("A"), "B": result.value("B")}
        missing, options = "T2", {"signal": "signed" if signed else "magnitude", "ti_s": times}
    else:
        result = fitting.fit_se(np.abs(images)[:, mask].T, times, offset=args.offset)
        fitted = {"T2": result.value("T2"), "T2_std": result.std("T2"), "M0": result.value("M0"),
                  "M0_std": result.std("M0")}
        if args.offset:
            fitted["C"] = result.value("C")
        missing, options = "T1", {"offset": args.offset, "te_s": times}
    fitted["residual_rms"] = result.residual_rms
    maps = _images(fitted, mask)
    maps[missing] = np.full(mask.shape, np.nan, np.float32)
    return maps, options


def _images(values: dict, mask: np.ndarray) -> dict:
    """Scatter per-pixel values (P,) into (ny, nx) images, 0 outside `mask`."""
    images = {}
    for name, value in values.items():
        image = np.zeros(mask.shape, np.result_type(value, np.float32))
        image[mask] = value
        images[name] = image
    images["coils"] = np.ones((1, *mask.shape), np.complex64)
    return images


LONGEST_RELAXATION = 10.0
"""T1 or T2 [s] above this (or not positive) is a failed fit, not a tissue (the longest T1 of
fluids at 7 T is ≈ 4–5 s): stored as NaN."""


def failed_as_nan(relaxation: dict) -> dict:
    """The converted maps (T1, T2, M0 and their _std) with the pixels whose T1 or T2 is not a
    positive time up to :data:`LONGEST_RELAXATION` set to NaN (a background pixel's fit gave T1
    from −2751 s to +1562 s before); the fit's own parameters are not touched here."""
    times = [relaxation[name] for name in ("T1", "T2") if name in relaxation]
    with np.errstate(invalid="ignore"):
        failed = np.any([~((t > 0) & (t <= LONGEST_RELAXATION)) for t in times], axis=0)
    return {name: np.where(failed, np.nan, value) if np.shape(value) == np.shape(failed) else value
            for name, value in relaxation.items()}


def fit_raw(args) -> tuple[dict, dict]:
    """(maps, extra config) for the analytic IR-bSSFP and the Look-Locker (IR-FLASH) baselines:
    gridded frames, coil combination, the three-parameter fit, its conversion."""
    from blochmap.service.frames import frame_images, sequence_of
    from blochmap.service.reconstruct_command import read_input

    if args.spokes_per_frame < 1:
        raise InputError(f"--spokes-per-frame must be at least 1, got {args.spokes_per_frame}")
    raw = read_input(args)
    for note in raw.notes:
        print(f"{raw.source}: note: {note}", file=sys.stderr)
    needed = RAW_MODELS[args.model]
    if raw.protocol.sequence_type != needed:
        raise InputError(f"{raw.source}: --model {args.model} needs {needed} data, these are "
                         f"{raw.protocol.sequence_type}")
    flip_angle = fitting.constant_flip_angle(raw)
    images, frame_of_tr = frame_images(raw, args.spokes_per_frame)
    signal, coils, rms = fitting.combine_coils(images)
    mask = signal_mask(rms[None], args.mask_fraction)
    b1 = 1.0
    if args.b1_map:  # a NIfTI map placed on the data's grid as reconstruct places it
        notes = []
        b1 = io.read_b1_map(args.b1_map, raw.image_shape, 1, raw, notes)[mask]
        for note in notes:
            print(f"blochmap: note: {note}", file=sys.stderr)
    average = fitting.frame_average(frame_of_tr)
    times = sequence_of(raw).readout_times()
    if args.model == "look-locker":
        # the recursion samples Mz at the pulses: the TR starts, counted from the train's start
        times = times - raw.protocol.te - raw.protocol.ti
    result = fitting.fit_ir_bssfp(signal[:, mask].T, times, average)
    if args.model == "look-locker":
        relaxation = fitting.look_locker_relaxation(result, flip_angle * b1,
                                                    inversion_time=raw.protocol.ti,
                                                    repetition_time=raw.protocol.tr)
    else:
        relaxation = fitting.ir_bssfp_relaxation(result, flip_angle * b1)
    relaxation = failed_as_nan(relaxation)
    fitted = {**relaxation, "T1_star": result.value("T1_star"), "T1_star_std": result.std("T1_star"),
              "S_ss": result.value("S_ss"), "S0": result.value("S0"),
              "residual_rms": result.residual_rms}
    maps = _images(fitted, mask)
    maps["coils"] = coils.astype(np.complex64)
    if args.model == "look-locker":  # FLASH does not encode T2
        maps["T2"] = np.full(mask.shape, np.nan, np.float32)
    options = {"source": raw.source, "spokes_per_frame": args.spokes_per_frame,
               "frames": int(signal.shape[0]), "flip_angle_deg": raw.protocol.flip_angle_deg,
               "b1_map": args.b1_map}
    return maps, options


# --- the command -----------------------------------------------------------------------------


def run(args) -> int:
    if not 0 <= args.mask_fraction < 1:
        raise InputError(f"--mask-fraction must lie in [0, 1), got {args.mask_fraction}")
    inputs = [args.input, args.b1_map, args.protocol, *io.cfl_paths(args.input)]
    if args.traj:
        inputs += io.cfl_paths(args.traj)
    else:  # a BART description's own files are inputs too
        inputs += io.described_files(args.input)
    if args.times and Path(args.times).exists():
        inputs.append(args.times)
    io.files.check_outputs({"-o": args.output, "--png": args.png}, inputs)
    start = time.perf_counter()
    maps, options = fit_raw(args) if args.model in RAW_MODELS else fit_series(args)
    seconds = time.perf_counter() - start
    residual = maps["residual_rms"][maps["residual_rms"] > 0]
    attrs = {"config": {"model": args.model, "input": args.input, **options},
             "residual": [float(np.mean(residual)) if residual.size else 0.0],
             "time_per_step": [seconds], "model": args.model, "source": args.input,
             "units": {name: FIT_UNITS[name] for name in maps if name in FIT_UNITS}}
    io.write_maps(args.output, maps, attrs)
    fitted = int(np.count_nonzero(maps["M0"]))
    failed = int(np.count_nonzero(np.isnan(maps["T1"]) & (maps["M0"] != 0))) \
        if args.model in RAW_MODELS else 0
    failures = f", {failed} of them failed (NaN)" if failed else ""
    print(f"wrote {args.output} ({args.model}, {fitted} pixels fitted{failures}, {seconds:.1f} s)",
          file=sys.stderr)
    if args.png:
        from blochmap.service.quicklook import write_quicklook

        write_quicklook(args.png, maps, title=f"blochmap fit --model {args.model}")
        print(f"wrote {args.png}", file=sys.stderr)
    return 0
