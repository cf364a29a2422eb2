"""Files as scanners and converters write them, for the tests: the shared data's paths and
:func:`official_file` (the official ``ismrmrd`` package's writer, not blochmap's)."""
import os
from pathlib import Path

import ismrmrd
import numpy as np
import pytest

from blochmap.service import io

SHARED = Path(os.environ.get("BLOCHMAP_SHARED_DATA",
                             Path(__file__).resolve().parents[3] / "shared" / "data"))
TUBES = SHARED / "tubes24-singleshot.ismrmrd.h5"
SCANNER = SHARED / "scanner24-singleslice.ismrmrd.h5"
SCANNER_PROTOCOL = SHARED / "scanner24-singleslice.protocol.toml"
SCANNER_TRUTH = SHARED / "scanner24-singleslice.truth.h5"
needs_shared = pytest.mark.skipif(not SCANNER.exists() or not TUBES.exists(),
                                  reason=f"shared data not found in {SHARED}")


def quiet(message):
    """Discard progress messages."""


def one_line(excinfo, *words):
    message = str(excinfo.value)
    assert "\n" not in message, message
    for word in words:
        assert word in message, message


def tube_errors(maps, truth):
    """Per-tube median relative errors (T1, T2) on the truth's interior pixels."""
    errors = []
    for tube in np.unique(truth.interior[truth.interior > 0]):
        inside = truth.interior == tube
        errors.append((np.median(maps["T1"][inside]) / np.median(truth.t1[inside]) - 1,
                       np.median(maps["T2"][inside]) / np.median(truth.t2[inside]) - 1))
    return np.abs(np.array(errors))


# --- files from the official writer ------------------------------------------------------------


def official_file(path: Path, raw: io.RawData, *, pad=(0, 0), reverse_every=0, averages=1,
                  extras=True, slices=1, xml=None, forward_trajectory=False) -> Path:
    """`raw` written by the official ismrmrd package, as a converter would: noise scans first,
    a calibration and a navigator readout between the imaging readouts (junk data that must be
    skipped), readouts padded by `pad` = (discard_pre, discard_post) samples, every
    `reverse_every`-th readout stored reversed, each readout repeated `averages` times
    (idx.average), and `slices` copies (idx.slice, the k-th scaled by k + 1).
    `forward_trajectory`: a reversed readout's trajectory is stored in forward order beside its
    reversed data (a converter that applies ACQ_IS_REVERSE to the data only)."""
    from blochmap.service.io.ismrmrd import header_xml  # io imports it lazily

    rng = np.random.default_rng(1)
    dataset = ismrmrd.Dataset(str(path), "/dataset", create_if_needed=True)
    dataset.write_xml_header(xml or header_xml(raw))
    if extras:
        for _ in range(2):
            noise = (rng.standard_normal((raw.n_coils, 128)) + 1j * rng.standard_normal((raw.n_coils, 128)))
            acquisition = ismrmrd.Acquisition.from_array(noise.astype(np.complex64))
            acquisition.set_flag(ismrmrd.ACQ_IS_NOISE_MEASUREMENT)
            dataset.append_acquisition(acquisition)
    pre, post = pad
    for copy in range(slices):
        for row in range(raw.n_acquisitions):
            data, trajectory = raw.kspace[row] * (copy + 1), raw.trajectory[row]
            reverse = reverse_every and row % reverse_every == 0
            if reverse:  # stored in the order acquired: last sample first
                data = data[:, ::-1]
                trajectory = trajectory if forward_trajectory else trajectory[::-1]
            data = np.pad(data, ((0, 0), (pre, post)), constant_values=1e3)
            trajectory = np.pad(trajectory, ((pre, post), (0, 0)), constant_values=99.0)
            for average in range(averages):
                noisy = data + (0.001 * average * (-1) ** average if averages > 1 else 0)
                acquisition = ismrmrd.Acquisition.from_array(
                    np.ascontiguousarray(noisy, np.complex64), np.ascontiguousarray(trajectory, np.float32))
                acquisition.discard_pre, acquisition.discard_post = pre, post
                acquisition.center_sample = pre + raw.n_samples // 2
                acquisition.idx.repetition = int(raw.repetition[row])
                acquisition.idx.set = int(raw.inversion[row])
                acquisition.idx.kspace_encode_step_1 = int(raw.spoke[row])
                acquisition.idx.average = average
                acquisition.idx.slice = copy
                acquisition.position[:] = (0.0, 0.0, 5.0 * copy)
                acquisition.read_dir[:], acquisition.phase_dir[:], acquisition.slice_dir[:] = \
                    (1, 0, 0), (0, 1, 0), (0, 0, 1)
                if reverse:
                    acquisition.set_flag(ismrmrd.ACQ_IS_REVERSE)
                dataset.append_acquisition(acquisition)
            if extras and row in (3, 7):
                junk = ismrmrd.Acquisition.from_array(
                    np.full((raw.n_coils, 10), 1e6, np.complex64), np.zeros((10, 2), np.float32))
                junk.set_flag(ismrmrd.ACQ_IS_PARALLEL_CALIBRATION if row == 3 else ismrmrd.ACQ_IS_NAVIGATION_DATA)
                dataset.append_acquisition(junk)
    dataset.close()
    return path


def bart_arrays(raw: io.RawData) -> tuple[np.ndarray, np.ndarray]:
    """BART radial arrays (1, samples, spokes, coils, …, time) of a single-inversion RawData."""
    n_time = raw.n_acquisitions
    kspace = np.zeros((1, raw.n_samples, 1, raw.n_coils) + (1,) * 6 + (n_time,), np.complex64)
    kspace[0, :, 0, :, 0, 0, 0, 0, 0, 0, :] = raw.kspace.transpose(2, 1, 0)
    trajectory = np.zeros((3, raw.n_samples, 1) + (1,) * 7 + (n_time,), np.complex64)
    trajectory[:2, :, 0, 0, 0, 0, 0, 0, 0, 0, :] = raw.trajectory.transpose(2, 1, 0)
    return kspace, trajectory
