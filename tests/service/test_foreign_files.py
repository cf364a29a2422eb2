"""Bad files and bad output paths found by a campaign with files blochmap did not write
(December 2026): every one is one line naming the file and what is wrong, exit status 2 (also
under ``mpiexec -n 2``), before the long work, and the inputs are left as they were.

Files are written with the official ``ismrmrd`` package from the shared tubes24 data
(tests/service/test_scanner_data.py ``official_file``) and edited with h5py.
"""
import dataclasses
import shutil
import subprocess
from pathlib import Path

import h5py
import ismrmrd
import numpy as np
import pytest

from blochmap.service import atomic, io
from blochmap.service.errors import InputError
from blochmap.service.reconstruct import plausibility_warnings

from helpers.commands import BIN, blochmap, digest, refused
from helpers.scanner_files import SCANNER, SCANNER_PROTOCOL, TUBES, needs_shared, official_file, one_line

@pytest.fixture(scope="module")
def tubes():
    if not TUBES.exists():
        pytest.skip(f"shared data not found in {TUBES.parent}")
    return io.read_raw(TUBES)


def edited(path, edit) -> Path:
    with h5py.File(path, "a") as file:
        table = file["dataset/data"][()]
        edit(table)
        file["dataset/data"][...] = table
    return path


# --- output paths ----------------------------------------------------------------------------


@needs_shared
def test_an_output_that_is_an_input_is_refused_and_the_input_kept(tmp_path):
    raw = tmp_path / "scan.h5"
    raw.write_bytes(TUBES.read_bytes())
    before = digest(raw)
    refused(blochmap("reconstruct", raw, "-o", raw), "-o is the input", "replace the input")
    refused(blochmap("reconstruct", raw, "-o", tmp_path / "maps.h5", "--png", raw),
            "--png is the input")
    refused(blochmap("reconstruct", raw, "-o", tmp_path / "m.h5", "--png", tmp_path / "m.h5"),
            "--png and -o name the same file")
    assert digest(raw) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["scan.h5"]


def test_an_output_that_is_a_pipe_is_refused_and_left_as_it_is(tmp_path):
    """A named pipe (or a device such as /dev/null) as an output would be replaced by the
    finished file's rename: refused before the work, in every command that writes."""
    import os
    import stat

    pipe = tmp_path / "pipe"
    os.mkfifo(pipe)
    refused(blochmap("simulate", "-o", pipe), "-o names a pipe", "not a regular file")
    refused(blochmap("crb", "--t1", "1", "--t2", "0.1", "--csv", pipe), "--csv names a pipe")
    with pytest.raises(OSError, match="is a pipe"):
        with atomic.replacing(pipe):
            pass
    assert stat.S_ISFIFO(pipe.stat().st_mode)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["pipe"]


@needs_shared
def test_output_paths_are_checked_before_the_work(tmp_path):
    refused(blochmap("reconstruct", TUBES, "-o", tmp_path), "-o names a directory")
    refused(blochmap("reconstruct", TUBES, "-o", tmp_path / "m.h5", "--png",
                     tmp_path / "missing" / "m.png"), "--png", "does not exist")
    refused(blochmap("reconstruct", TUBES, "-o", tmp_path / "m.h5", "--traj", tmp_path / "t"),
            "--traj is for BART")
    assert list(tmp_path.iterdir()) == []


def test_check_outputs_compares_resolved_paths(tmp_path):
    source = tmp_path / "in.h5"
    source.write_bytes(b"x")
    io.files.check_outputs({"-o": tmp_path / "out.h5", "--png": None}, [source, None])
    with pytest.raises(InputError, match="is the input"):
        io.files.check_outputs({"-o": tmp_path / "sub" / ".." / "in.h5"}, [source])
    (tmp_path / "sub").mkdir()
    with pytest.raises(InputError, match="is the input"):
        io.files.check_outputs({"-o": tmp_path / "sub" / ".." / "in.h5"}, [source])


# --- files -------------------------------------------------------------------------------------


@needs_shared
@pytest.mark.parametrize("ranks", [1, 2])
def test_all_zero_kspace_is_one_line_exit_2(tubes, tmp_path, ranks):
    path = edited(official_file(tmp_path / "zero.h5", tubes),
                  lambda table: [row.__imul__(0) for row, flags in
                                 zip(table["data"], table["head"]["flags"]) if not flags & (1 << 18)])
    refused(blochmap("reconstruct", path, "-o", tmp_path / "m.h5", ranks=ranks),
            str(path), "zero everywhere")
    assert not (tmp_path / "m.h5").exists()


@needs_shared
def test_non_finite_values_name_the_row_of_the_file(tubes, tmp_path):
    """The two noise scans come first: imaging acquisition 10 is row 12 of /dataset/data."""
    path = official_file(tmp_path / "scan.h5", tubes, extras=True)
    with h5py.File(path) as file:
        flags = file["dataset/data"]["head"]["flags"][()]
    row = np.flatnonzero((flags & ((1 << 18) | (1 << 21) | (1 << 22))) == 0)[10]
    for column, words in (("traj", ["trajectory"]), ("data", ["data values"])):
        copy = tmp_path / f"{column}.h5"
        copy.write_bytes(path.read_bytes())

        def poison(table, column=column):
            table[column][row][3] = np.nan
        edited(copy, poison)
        with pytest.raises(InputError) as excinfo:
            io.read_raw(copy)
        one_line(excinfo, str(copy), f"acquisition {row} (row of /dataset/data)", "NaN", *words)


def _header_with_user_parameters(tubes, tmp_path, entries: str) -> Path:
    from blochmap.service.io.ismrmrd import header_xml

    xml = header_xml(tubes)  # its userParameters start with the pulse's doubles
    assert "<userParameters>\n  <userParameterDouble>" in xml
    xml = xml.replace("<userParameters>", f"<userParameters>{entries}", 1)
    return official_file(tmp_path / "scan.h5", tubes, extras=False, xml=xml)


def _double(name, value):
    return f"<userParameterDouble><name>{name}</name><value>{value}</value></userParameterDouble>"


@needs_shared
def test_per_tr_flip_angles_as_user_parameters_are_a_list(tubes, tmp_path):
    n = tubes.protocol.n_repetitions
    path = _header_with_user_parameters(tubes, tmp_path, "".join(
        _double("flip_angles_deg", 40.0 if k % 2 else 45.0) for k in range(n)))
    raw = io.read_raw(path)
    assert raw.protocol.flip_angles_deg == tuple(40.0 if k % 2 else 45.0 for k in range(n))
    (tmp_path / "scan.h5").unlink()
    path = _header_with_user_parameters(tubes, tmp_path, _double("flip_angles_deg", 45.0))
    with pytest.raises(InputError) as excinfo:
        io.read_raw(path)
    one_line(excinfo, str(path), f"1 per-TR flip angles for {n} TRs")
    (tmp_path / "scan.h5").unlink()
    path = _header_with_user_parameters(tubes, tmp_path, _double("seq_file", 1.0))
    with pytest.raises(InputError) as excinfo:
        io.read_raw(path)
    one_line(excinfo, str(path), "'seq_file'", "userParameterString")


@needs_shared
def test_a_user_parameter_given_twice_is_refused(tubes, tmp_path):
    """Two bwtp entries (the header's 3.5 and another 2): the last had won without a word."""
    from blochmap.service.io.ismrmrd import header_xml

    assert "<name>bwtp</name>" in header_xml(tubes)
    path = _header_with_user_parameters(tubes, tmp_path, _double("bwtp", 2.0))
    with pytest.raises(InputError) as excinfo:
        io.read_raw(path)
    one_line(excinfo, str(path), "'bwtp'", "given twice")


@needs_shared
def test_a_user_parameter_that_replaces_a_different_header_value_is_noted(tubes, tmp_path):
    """userParameterDouble tr_s of 6 ms beside sequenceParameters TR 4.5 ms: the user parameter
    wins, as documented, and now says so."""
    path = _header_with_user_parameters(tubes, tmp_path, _double("tr_s", 0.006))
    notes = io.read_raw(path).notes
    assert "the header's user parameter tr_s 0.006 replaces its sequenceParameters' 0.0045" \
        in notes


@needs_shared
def test_several_header_values_are_refused_unless_the_protocol_gives_the_value(tubes, tmp_path):
    """sequenceParameters with TR 4.5 and 9 ms was refused even when --protocol gave tr_s (the
    docs: the table overrides what the header has); 4.5 and 4.5000001 ms were refused as '2
    different TR values (4.5, 4.5)'; a protocol's flip_angle_deg replaced a header train of
    flip angles without the note promised for every replaced value."""
    from blochmap.service.io.ismrmrd import header_xml

    def written(name, old, new):
        xml = header_xml(tubes)
        assert xml.count(old) == 1
        return official_file(tmp_path / name, tubes, extras=False, xml=xml.replace(old, new))

    two = written("two.h5", "<TR>4.5</TR>", "<TR>4.5</TR><TR>9.0</TR>")
    with pytest.raises(InputError) as excinfo:
        io.read_raw(two)
    one_line(excinfo, "2 TR values (4.5, 9 ms)", "give tr_s in a --protocol table")
    raw = io.read_raw(two, io.ProtocolTable({"tr_s": 0.0045}, "p.toml"))
    assert raw.protocol.tr == 0.0045
    assert "p.toml's tr_s 0.0045 replaces the header's 2 TR values (4.5, 9 ms)" in raw.notes
    close = written("close.h5", "<TR>4.5</TR>", "<TR>4.5</TR><TR>4.5000001</TR>")
    assert io.read_raw(close).protocol.tr == 0.0045
    train = written("train.h5", "<flipAngle_deg>45.0</flipAngle_deg>",
                    "<flipAngle_deg>45.0</flipAngle_deg><flipAngle_deg>22.5</flipAngle_deg>")
    with pytest.raises(InputError):  # 2 flip angles for 400 TRs
        io.read_raw(train)
    raw = io.read_raw(train, io.ProtocolTable({"flip_angle_deg": 45.0}, "p.toml"))
    assert raw.protocol.flip_angles_deg is None
    assert "p.toml's flip_angle_deg 45.0 replaces the header's train of 2 flip angles (45, 22.5 deg)" \
        in raw.notes


@needs_shared
def test_radial_readouts_of_the_official_writer_under_a_cartesian_header_are_refused(tubes,
                                                                                    tmp_path):
    """The official ismrmrd writer's radial tubes24 with <trajectory>cartesian</trajectory>:
    read as Cartesian lines, all on line 0, exit 0 before; the true header still reads."""
    from blochmap.service.io.ismrmrd import header_xml

    xml = header_xml(tubes)
    assert "<trajectory>radial</trajectory>" in xml
    path = official_file(tmp_path / "scan.h5", tubes, extras=False, xml=xml.replace(
        "<trajectory>radial</trajectory>", "<trajectory>cartesian</trajectory>"))
    with pytest.raises(InputError) as excinfo:
        io.read_raw(path)
    one_line(excinfo, str(path), "'cartesian'", "no line along k_x")
    path.unlink()
    assert io.read_raw(official_file(path, tubes, extras=False, xml=xml)).protocol == \
        tubes.protocol


@needs_shared
def test_names_that_differ_in_case_are_read_in_their_spelling(tubes, tmp_path):
    """A header's receiver_phase 'FIXED' and a table's 'Fixed' / 'ir-bssfp' were refused."""
    from blochmap.service.io.ismrmrd import header_xml

    xml = header_xml(tubes)
    spelled = f"<value>{tubes.protocol.receiver_phase}</value>"
    assert spelled in xml
    xml = xml.replace(spelled, spelled.upper().replace("VALUE", "value"))
    raw = io.read_raw(official_file(tmp_path / "scan.h5", tubes, extras=False, xml=xml))
    assert raw.protocol.receiver_phase == tubes.protocol.receiver_phase
    table = io.ProtocolTable({"receiver_phase": " Fixed", "sequence_type": "ir-bssfp"})
    assert table.values == {"receiver_phase": "fixed", "sequence_type": "IR-bSSFP"}


@needs_shared
def test_a_dead_or_duplicated_coil_names_the_file_and_the_coil(tmp_path):
    """A coil that records only zeros, in the noise scans and the data alike (a dead channel),
    is left out with a note (it had refused the whole file); one without noise in the noise
    scans only is named and refused; two coils with the same noise make the covariance
    singular, said with the file's name at the prewhitening."""
    from blochmap.service.conditioning import prewhiten

    with h5py.File(SCANNER) as file:
        table = file["dataset/data"][()]
        xml = file["dataset/xml"][0]

    def write(name, edit):
        copy = table.copy()
        for k in range(len(copy)):
            copy["data"][k] = np.asarray(copy["data"][k]).copy()
        edit(copy)
        path = tmp_path / name
        with h5py.File(path, "w") as file:
            group = file.create_group("dataset")
            group.create_dataset("xml", (1,), dtype=h5py.string_dtype("ascii"))[0] = xml
            group.create_dataset("data", data=copy)
        return path

    noise_rows = (table["head"]["flags"] & (1 << 18)) != 0

    def silence(copy, coil=1, rows=range(len(table))):
        for k in rows:
            values = copy["data"][k].view(np.complex64).reshape(copy["head"]["active_channels"][k], -1)
            values[coil] = 0
    protocol = io.read_protocol(SCANNER_PROTOCOL)
    dead = io.read_raw(write("dead.h5", silence), protocol)
    whole = io.read_raw(SCANNER, protocol)
    assert dead.n_coils == whole.n_coils - 1
    assert np.array_equal(dead.kspace, whole.kspace[:, [0, 2]])
    assert any(note.startswith("coil 1 (counted from 0) records only zeros, in the noise scans "
                               "and the data: left out, 2 coils used") for note in dead.notes)
    with pytest.raises(InputError) as excinfo:
        io.read_raw(write("deaf.h5", lambda copy: silence(copy, rows=np.flatnonzero(noise_rows))),
                    protocol)
    one_line(excinfo, "deaf.h5", "coil 1", "no noise")

    def duplicate(copy):
        for k in range(len(copy)):
            values = copy["data"][k].view(np.complex64).reshape(copy["head"]["active_channels"][k], -1)
            values[2] = values[0]
    raw = io.read_raw(write("twin.h5", duplicate), protocol)
    with pytest.raises(InputError) as excinfo:
        prewhiten(raw)
    one_line(excinfo, "twin.h5", "singular", "duplicated")


def test_frame_messages_show_plain_numbers(tubes):
    import dataclasses

    from blochmap.service.config import ReconConfig
    from blochmap.service.frames import organise_frames

    keep = np.ones(tubes.n_acquisitions, bool)
    keep[10:15] = False  # five TRs missing inside the train
    raw = dataclasses.replace(tubes, kspace=tubes.kspace[keep], trajectory=tubes.trajectory[keep],
                              repetition=tubes.repetition[keep], inversion=tubes.inversion[keep],
                              spoke=tubes.spoke[keep], slice=tubes.slice[keep])
    with pytest.raises(InputError) as excinfo:
        organise_frames(raw, ReconConfig(spokes_per_frame=10))
    assert "np." not in str(excinfo.value) and "[5, 10]" in str(excinfo.value)


@needs_shared
def test_values_that_look_like_unit_mistakes_are_warned_of(tmp_path):
    table = tmp_path / "p.toml"
    table.write_text(SCANNER_PROTOCOL.read_text() + "tr_s = 4.5\nte_s = 2.25\n"
                     "flip_angle_deg = 0.785\n")
    raw = io.read_raw(SCANNER, io.read_protocol(table))
    warnings = plausibility_warnings(raw.protocol)
    assert len(warnings) == 2 and "milliseconds" in warnings[0] and "radians" in warnings[1]
    assert plausibility_warnings(io.read_raw(SCANNER, io.read_protocol(SCANNER_PROTOCOL)).protocol) == []


@needs_shared
def test_a_protocol_value_that_replaces_a_different_header_value_is_noted():
    """A protocol tr_s of 6 ms over the header's 4.5 ms gave T1 and T2 +33 % without a word."""
    table = io.read_protocol({**io.read_protocol(SCANNER_PROTOCOL).values, "tr_s": 0.006,
                              "te_s": 0.00225})
    notes = io.read_raw(SCANNER, table).notes
    assert "protocol's tr_s 0.006 replaces the header's 0.0045" in notes
    assert not [note for note in notes if "te_s" in note]  # the same value: nothing to say


def test_a_ti_that_a_sequence_without_inversion_ignores_is_warned_of():
    """A TI given with sequence_type FLASH was dropped without a word (a user who meant
    IR-FLASH got FLASH's maps)."""
    from blochmap.service.io.raw import Protocol

    flash = Protocol(tr=3e-3, te=1.5e-3, flip_angle_deg=8.0, rf_duration=6e-4, bwtp=2.0,
                     rf_window=0.46, n_repetitions=100, trajectory_kind="radial",
                     sequence_type="FLASH", ti=0.1)
    warnings = plausibility_warnings(flash)
    assert len(warnings) == 1 and "TI 0.1 s is not used" in warnings[0]
    assert "'IR-FLASH'" in warnings[0]
    assert not [w for w in plausibility_warnings(dataclasses.replace(flash, ti=0.0))
                if "TI" in w]


@needs_shared
@pytest.mark.parametrize("scale, reach", [(1 / 12, "1"), (np.pi / 12, "3.14159")])
def test_a_trajectory_in_other_units_is_refused(tubes, tmp_path, scale, reach):
    """Normalised to [-1, 1] or in radians per sample (±π): a spoke spans far less than the
    ±N/2 cycles per FOV of the image."""
    path = edited(official_file(tmp_path / "scan.h5", tubes, extras=False),
                  lambda table: [row.__imul__(scale) for row in table["traj"]])
    with pytest.raises(InputError) as excinfo:
        io.read_raw(path)
    one_line(excinfo, str(path), f"reaches only |k| = {reach}", "cycles per FOV")


@needs_shared
def test_radial_readouts_without_a_trajectory_are_refused_saying_what_is_needed(tubes, tmp_path):
    """A converter that stores radial readouts without their k-space positions (as
    siemens_to_ismrmrd does): one line asking for them, not a guessed angle rule."""
    from blochmap.service.io.ismrmrd import header_xml

    path = tmp_path / "scan.h5"
    dataset = ismrmrd.Dataset(str(path), "/dataset", create_if_needed=True)
    dataset.write_xml_header(header_xml(tubes))
    for row in range(tubes.n_acquisitions):
        acquisition = ismrmrd.Acquisition.from_array(
            np.ascontiguousarray(tubes.kspace[row], np.complex64))
        acquisition.idx.repetition = int(tubes.repetition[row])
        dataset.append_acquisition(acquisition)
    dataset.close()
    with pytest.raises(InputError) as excinfo:
        io.read_raw(path)
    one_line(excinfo, str(path), "carry no trajectory", "bart traj")


@needs_shared
def test_a_header_without_the_ismrmrd_namespace_is_read(tubes, tmp_path):
    from blochmap.service.io.ismrmrd import ISMRMRD_NAMESPACE, header_xml

    xml = header_xml(tubes).replace(f' xmlns="{ISMRMRD_NAMESPACE}"', "")
    assert "xmlns" not in xml.split("?>", 1)[1][:200]
    path = official_file(tmp_path / "scan.h5", tubes, extras=False, xml=xml)
    assert io.read_raw(path).protocol == tubes.protocol


@needs_shared
def test_bart_data_with_a_description_beside_it_need_no_options(tubes, tmp_path):
    """`blochmap reconstruct k` reads k.cfl/k.hdr with k.toml beside it (docs/formats.md), as
    read_raw does; without the description it asks for --traj and --protocol or one."""
    from helpers.scanner_files import bart_arrays

    kspace, trajectory = bart_arrays(tubes)
    io.write_cfl(tmp_path / "k", kspace)
    io.write_cfl(tmp_path / "t", trajectory)
    refused(blochmap("reconstruct", tmp_path / "k", "-o", tmp_path / "m.h5"),
            "--traj and --protocol", "k.toml")
    (tmp_path / "k.toml").write_text(
        'trajectory = "t"\ntr_s = 4.5e-3\nte_s = 2.25e-3\nflip_angle_deg = 45.0\n'
        "rf_duration_s = 0.9e-3\nbwtp = 3.5\nimage_size = 24\nfov_m = 0.2\n")
    done = blochmap("reconstruct", tmp_path / "k", "-o", tmp_path / "m.h5", "--steps", "1")
    assert done.returncode == 0, done.stderr
    assert io.read_maps(tmp_path / "m.h5")["T1"].shape == (24, 24)


@needs_shared
def test_bart_binned_single_shot_reads_as_the_single_shot_it_is(tubes, tmp_path):
    """BART users bin a single shot for moba as spokes of consecutive TRs in dimension 2 and
    frames in dimension 10; this layout was read as five inversion experiments of 80 TRs
    (T1 −72…−81 % without a word).  Read now as the 400 TRs of the file it came from."""
    from helpers.scanner_files import bart_arrays

    kspace, trajectory = bart_arrays(tubes)
    per_frame = 5

    def binned(array):  # TR a = t·5 + j → spoke j (dim 2) of frame t (dim 10)
        lead = array[:, :, 0, ..., :]  # (rows, samples, coils or 1 …, TRs)
        frames = lead.reshape(*lead.shape[:-1], -1, per_frame)
        return np.moveaxis(frames, -1, 2)

    io.write_cfl(tmp_path / "k", binned(kspace))
    io.write_cfl(tmp_path / "t", binned(trajectory))
    assert io.read_cfl(tmp_path / "k").shape[2] == per_frame
    (tmp_path / "k.toml").write_text(
        'trajectory = "t"\ntr_s = 4.5e-3\nte_s = 2.25e-3\nflip_angle_deg = 45.0\n'
        "rf_duration_s = 0.9e-3\nbwtp = 3.5\nimage_size = 24\nfov_m = 0.2\n")
    raw = io.read_raw(tmp_path / "k")
    np.testing.assert_array_equal(raw.kspace, tubes.kspace)
    np.testing.assert_allclose(raw.trajectory, tubes.trajectory, atol=1e-6)
    np.testing.assert_array_equal(raw.repetition, tubes.repetition)
    assert not raw.inversion.any()
    note, = raw.notes
    assert "BART dimension 2 (5 spokes) read as consecutive TRs of one inversion, 400 TRs" in note


@pytest.mark.parametrize("nx", [16, 15])
def test_a_twice_oversampled_cartesian_readout_gives_the_samples_of_the_fov(nx):
    """A scanner's 2× oversampled readout: L = 2·nx samples at k_x = (s − nx)/(2·FOV) of an
    image inside the FOV, summed directly as s(k) = Σ m(x) exp(−2πi k x) with pixel centres
    x = (i − nx/2)·FOV/nx (the brief's convention, no FFT), become the samples at
    k_x = (s − ⌊nx/2⌋)/FOV, exactly for odd nx too (pixel centres half a pixel off the
    oversampled image's grid: taken on that grid, 1.6e-2 of the largest sample at nx = 25);
    a RawData of such Cartesian readouts holds nx samples."""
    from blochmap.service.io.raw import without_readout_oversampling

    rng = np.random.default_rng(3)
    image = rng.standard_normal((2, nx)) + 1j * rng.standard_normal((2, nx))
    x = (np.arange(nx) - nx / 2) / nx  # [FOV]

    def samples(k):
        return image @ np.exp(-2j * np.pi * np.outer(x, k))
    oversampled = samples((np.arange(2 * nx) - nx) / 2)
    expected = samples(np.arange(nx) - nx // 2)
    got = without_readout_oversampling(oversampled[None], nx)[0]
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-5 * np.abs(expected).max())

    protocol = io.Protocol(tr=5e-3, te=2.5e-3, flip_angle_deg=10.0, rf_duration=1e-3, bwtp=4.0,
                           rf_window=0.46, n_repetitions=2, trajectory_kind="cartesian",
                           sequence_type="FLASH")
    raw = io.RawData(kspace=np.repeat(oversampled[:, None, :], 1, axis=1), trajectory=None,
                     repetition=np.arange(2), inversion=np.zeros(2, int), spoke=np.array([0, 1]),
                     image_shape=(4, nx), fov=(0.2, 0.2), protocol=protocol)
    assert raw.kspace.shape == (2, 1, nx)
    np.testing.assert_allclose(raw.kspace[:, 0], expected, atol=1e-5 * np.abs(expected).max())


def test_an_asymmetric_cartesian_echo_keeps_the_samples_it_measured():
    """An asymmetric echo (the first samples of each readout not acquired): the samples it has,
    2× oversampled, of an object inside the FOV and of one reaching beyond it (the crop
    removes what lies outside), come out of the oversampling crop within 0.6 % of the
    readout's largest sample of a full echo's; the sample at the gap's edge, 11–73 % off, is
    left out (sampled_after_crop); without oversampling the samples are taken as they are."""
    from blochmap.service.io.raw import sampled_after_crop, without_readout_oversampling
    from blochmap.solver.fourier import kspace_coordinates

    nx, length = 64, 128
    k = kspace_coordinates(length) * (nx / length)  # [cycles per FOV]

    def boxes(k, parts):  # a sum of boxes along x (FOV 1): amplitude, width, centre
        return sum(a * w * np.sinc(w * k) * np.exp(-2j * np.pi * k * c) for a, w, c in parts)
    for parts in ([(1, 0.5, 0.0), (0.5, 0.1, 0.2), (0.3, 0.05, -0.3)],
                  [(1, 0.5, 0.0), (0.5, 0.1, 0.2), (0.8, 0.2, 0.7)]):
        full = without_readout_oversampling(boxes(k, parts)[None], nx)[0]
        for missing in (32, 48):
            sampled = (np.arange(length) >= missing)[None]
            kept = sampled_after_crop(sampled, nx)[0]
            outputs = kspace_coordinates(nx)
            assert outputs[kept].min() == k[missing] + 1 and outputs[kept].max() == outputs.max()
            asymmetric = without_readout_oversampling(np.where(sampled, boxes(k, parts), 0), nx)[0]
            error = np.abs(asymmetric - full)[kept].max() / np.abs(full).max()
            assert error < 6e-3, error
    sampled = (np.arange(nx) >= 10)[None]
    protocol = io.Protocol(tr=5e-3, te=2.5e-3, flip_angle_deg=10.0, rf_duration=1e-3, bwtp=4.0,
                           rf_window=0.46, n_repetitions=1, trajectory_kind="cartesian",
                           sequence_type="FLASH")
    data = np.arange(1, nx + 1, dtype=np.complex64)[None, None]
    raw = io.RawData(kspace=data, trajectory=None, repetition=np.zeros(1, int),
                     inversion=np.zeros(1, int), spoke=np.zeros(1, int), image_shape=(4, nx),
                     fov=(0.2, 0.2), protocol=protocol, sampled=sampled)
    assert np.array_equal(raw.sampled, sampled)  # no oversampling: the samples as they are
    np.testing.assert_array_equal(raw.kspace[0, 0], np.where(sampled[0], data[0, 0], 0))
    with pytest.raises(InputError, match="not one run through"):
        io.RawData(kspace=data, trajectory=None, repetition=np.zeros(1, int),
                   inversion=np.zeros(1, int), spoke=np.zeros(1, int), image_shape=(4, nx),
                   fov=(0.2, 0.2), protocol=protocol, sampled=(np.arange(nx) < 10)[None])


def test_an_asymmetric_echo_is_cut_on_one_side_only():
    """A readout placed by center_sample must fill the encoded readout up to one of its ends:
    20 samples with k = 0 at 8 under an encoded 48 (a converter's decimated readout under the
    oversampled header) had been read at half the k-space spacing (T1 +228 %, converged), and
    is refused; 23 of 24 samples with k = 0 at 11, the middle of the kept ones, are an
    asymmetric echo all the same (had been refused); an echo that stops half a cycle before
    k = 0, 2× oversampled, is refused in one line (the crop cannot give its k = 0)."""
    from blochmap.service.io.ismrmrd import _asymmetric_echo

    def placed(n_kept, centre, full):
        kspace = np.ones((2, 1, n_kept), np.complex64)
        return _asymmetric_echo(kspace, np.full(2, centre), np.ones(2, bool), full)
    assert placed(20, 8, 48) == {}
    assert np.array_equal(placed(23, 11, 24)["sampled"][0], np.arange(24) >= 1)
    assert np.array_equal(placed(20, 12, 24)["sampled"][1], np.arange(24) < 20)  # cut late
    protocol = io.Protocol(tr=5e-3, te=2.5e-3, flip_angle_deg=10.0, rf_duration=1e-3, bwtp=4.0,
                           rf_window=0.46, n_repetitions=1, trajectory_kind="cartesian",
                           sequence_type="FLASH")
    for sampled, words in ((np.arange(48) >= 23, "stops within 1 cycle per FOV of k = 0"),
                           ((np.arange(48) >= 10) & (np.arange(48) < 40), "to one end")):
        with pytest.raises(InputError, match=words):
            io.RawData(kspace=np.ones((1, 1, 48), np.complex64), trajectory=None,
                       repetition=np.zeros(1, int), inversion=np.zeros(1, int),
                       spoke=np.zeros(1, int), image_shape=(4, 24), fov=(0.2, 0.2),
                       protocol=protocol, sampled=sampled[None])


def asymmetric_cartesian_file(path: Path, missing: int, monkeypatch, reverse_every: int = 0,
                              n: int = 24, repetitions: int = 300) -> tuple[Path, dict]:
    """A Cartesian multi-inversion tube phantom (blochmap phantom's analytic k-space) with 2×
    oversampled readouts, written by the official ismrmrd package as a scanner's asymmetric
    echo: the first `missing` samples of every readout not stored, center_sample at k = 0
    (every `reverse_every`-th readout stored reversed, ACQ_IS_REVERSE); its truth."""
    from blochmap.service.io import raw as raw_module
    from blochmap.service.io.ismrmrd import header_xml
    from blochmap.service.phantom import PhantomSpec, SequenceSpec, make_phantom

    spec = PhantomSpec(image_size=n, trajectory="cartesian", samples=2 * n, noise=0.005,
                       sequence=SequenceSpec(repetitions=repetitions))
    with monkeypatch.context() as patch:  # RawData keeps the 2n samples as generated
        patch.setattr(raw_module, "without_readout_oversampling", lambda kspace, nx: kspace)
        raw, truth = make_phantom(spec)
    assert raw.n_samples == 2 * n
    dataset = ismrmrd.Dataset(str(path), "/dataset", create_if_needed=True)
    dataset.write_xml_header(header_xml(raw))  # encodedSpace: 2n samples over twice the FOV
    for row in range(raw.n_acquisitions):
        data, centre = raw.kspace[row][:, missing:], n - missing
        reverse = reverse_every and row % reverse_every == 0
        if reverse:
            data, centre = data[:, ::-1], data.shape[1] - 1 - centre
        acquisition = ismrmrd.Acquisition.from_array(np.ascontiguousarray(data, np.complex64))
        acquisition.center_sample = centre
        acquisition.idx.repetition = int(raw.repetition[row])
        acquisition.idx.set = int(raw.inversion[row])
        acquisition.idx.kspace_encode_step_1 = int(raw.spoke[row])
        if reverse:
            acquisition.set_flag(ismrmrd.ACQ_IS_REVERSE)
        dataset.append_acquisition(acquisition)
    dataset.close()
    return path, truth


def test_a_scanners_asymmetric_cartesian_echo_is_reconstructed(tmp_path, monkeypatch):
    """Cartesian readouts of an asymmetric echo (6 of 48 samples, 2× oversampled, not acquired;
    every 3rd readout stored reversed) were refused ('blochmap needs full echoes').  They are
    placed by center_sample in the encoded readout, the samples not measured are left out of
    the frames' mask, and the maps match the tubes (24², 150 TRs × 24 lines, 4 coils: worst
    tube T1 0.75 %, T2 2.0 %).  Without center_sample the readouts are refused, naming it."""
    from blochmap.service.config import ReconConfig
    from blochmap.service.frames import organise_frames
    from blochmap.service.reconstruct import reconstruct

    path, truth = asymmetric_cartesian_file(tmp_path / "asym.h5", 6, monkeypatch,
                                            reverse_every=3, repetitions=150)
    raw = io.read_raw(path)
    assert raw.n_samples == 24 and raw.sampled is not None
    assert any("asymmetric echo: 42 of the 48 samples" in note for note in raw.notes)
    # measured from k_x = (6 − 24) / 2 = −9 on; the guard leaves out −9: sample 12 − 8 = 4 on
    assert np.all(np.argmax(raw.sampled, axis=1) == 4) and raw.sampled[:, 4:].all()
    frames = organise_frames(raw, ReconConfig())
    assert not frames.mask[..., :4].any() and frames.mask[..., 4:].all()
    maps = reconstruct(raw, ReconConfig()).maps
    inside = [truth["interior"] == tube for tube in np.unique(truth["interior"][truth["interior"] > 0])]
    errors = {name: max(abs(np.median(maps[name][i]) / np.median(truth[name][i]) - 1) for i in inside)
              for name in ("T1", "T2")}
    assert errors["T1"] < 0.02 and errors["T2"] < 0.04, errors
    path = edited(Path(shutil.copy(path, tmp_path / "nocs.h5")),  # a converter's loose end
                  lambda table: table["head"]["center_sample"].__imul__(0))
    with pytest.raises(InputError) as excinfo:
        io.read_raw(path)
    one_line(excinfo, str(path), "42 samples, fewer than the 48 of the encoded readout",
             "center_sample")


def test_an_ir_flash_without_inversion_time_is_noted():
    base = dict(tr=5e-3, te=2.5e-3, flip_angle_deg=8.0, rf_duration=1e-3, bwtp=4.0,
                rf_window=0.46, n_repetitions=10, trajectory_kind="radial",
                sequence_type="IR-FLASH")
    notes = plausibility_warnings(io.Protocol(**base))
    assert len(notes) == 1 and "TI 0 s" in notes[0] and "ti_s" in notes[0]
    assert plausibility_warnings(io.Protocol(**base, ti=0.1)) == []


def test_an_ir_bssfp_inversion_time_is_said_not_to_be_modelled():
    """A header TI of an IR-bSSFP (IR-TrueFISP) scan was read and dropped without a word: the
    model keeps the thesis's timing (preparation right after the inversion)."""
    base = dict(tr=4.5e-3, te=2.25e-3, flip_angle_deg=45.0, rf_duration=0.9e-3, bwtp=3.5,
                rf_window=0.46, n_repetitions=10, trajectory_kind="radial",
                sequence_type="IR-bSSFP")
    warning, = plausibility_warnings(io.Protocol(**base, ti=0.05))
    assert warning.startswith("warning: TI 0.05 s is not modelled for IR-bSSFP")
    assert "sequence file" in warning
    assert plausibility_warnings(io.Protocol(**base)) == []


@needs_shared
def test_a_repeated_repetition_index_is_refused(tubes):
    """One single-shot readout labelled with the TR before it: taken for multi-inversion data
    before, five different spokes of each frame were averaged as one (T1 26 % off, 'converged')."""
    import dataclasses

    repetition = tubes.repetition.copy()
    repetition[repetition == 8] = 7
    with pytest.raises(InputError) as excinfo:
        dataclasses.replace(tubes, repetition=repetition)
    one_line(excinfo, "TR 7 (idx.repetition) has 2 readouts", "idx.average")


@needs_shared
def test_reversed_readouts_may_give_their_centre_in_the_order_stored(tubes, tmp_path):
    """center_sample of an ACQ_IS_REVERSE readout counted in the order stored (n − 1 − n/2):
    'head.center_sample varies' before; now every readout's centre is checked on its own."""
    def stored_order_centres(table):
        reverse = (table["head"]["flags"] & np.uint64(1 << 21)) != 0  # ACQ_IS_REVERSE
        table["head"]["center_sample"][reverse] = tubes.n_samples - 1 - tubes.n_samples // 2

    path = edited(official_file(tmp_path / "rev.h5", tubes, reverse_every=2), stored_order_centres)
    raw = io.read_raw(path)
    np.testing.assert_array_equal(raw.kspace, tubes.kspace)
    np.testing.assert_array_equal(raw.trajectory, tubes.trajectory)

    def one_wrong(table):
        table["head"]["center_sample"][7] = 5  # rows 0–1 noise scans, 6 a calibration

    with pytest.raises(InputError) as excinfo:
        io.read_raw(edited(path, one_wrong))
    one_line(excinfo, "acquisition 7 (row", "center_sample 5 disagrees with the trajectory")


@needs_shared
@pytest.mark.parametrize("every", [2, 3, 7])
def test_reversed_data_beside_a_forward_trajectory_are_paired_as_stored(tubes, tmp_path, every):
    """A converter that applies ACQ_IS_REVERSE to the data only stores the trajectory in
    forward order beside reversed data; read the ISMRMRD way, each sample sat at the mirrored k
    (maps: T1 45 %, T2 67 % off, residual 11.7 against 1.40). The flagged readouts' image
    decides the pairing: both kinds of file read back as the phantom, the data-only one with
    a note; misfits 0.003-0.07 for the right pairing, 0.13-0.27 for the wrong one."""
    notes = {}
    for forward in (False, True):
        path = official_file(tmp_path / f"rev{forward}.h5", tubes, reverse_every=every,
                             forward_trajectory=forward, extras=False)
        raw = io.read_raw(path)
        np.testing.assert_array_equal(raw.kspace, tubes.kspace)
        np.testing.assert_array_equal(raw.trajectory, tubes.trajectory)
        notes[forward] = [note for note in raw.notes if "ACQ_IS_REVERSE" in note]
    assert notes[False] == [] and len(notes[True]) == 1
    assert "forward order" in notes[True][0] and "misfit" in notes[True][0]


def test_reversed_pairing_keeps_the_ismrmrd_reading_when_the_image_cannot_tell():
    """All readouts flagged (no other readouts to compare with), or none: nothing changes."""
    from blochmap.service.io.ismrmrd import _reversed_pairing
    rng = np.random.default_rng(0)
    trajectory = rng.standard_normal((6, 8, 2))
    arrays = {"kspace": rng.standard_normal((6, 2, 8)) + 0j, "trajectory": trajectory,
              "slice": np.zeros(6, int)}
    for flagged in (np.ones(6, bool), np.zeros(6, bool)):
        assert _reversed_pairing(arrays, flagged) == () and arrays["trajectory"] is trajectory


@needs_shared
def test_missing_trs_are_named(tubes):
    import dataclasses

    from blochmap.service.config import ReconConfig
    from blochmap.service.frames import organise_frames

    kept = (tubes.repetition < 150) | (tubes.repetition >= 160)
    fewer = dataclasses.replace(tubes, **{name: getattr(tubes, name)[kept] for name in (
        "kspace", "trajectory", "repetition", "inversion", "spoke", "slice")})
    with pytest.raises(InputError) as excinfo:
        organise_frames(fewer, ReconConfig())
    one_line(excinfo, "no readout of TR 150–159 (idx.repetition, counted from 0)")
    one_based = dataclasses.replace(tubes, repetition=tubes.repetition + 1, protocol=dataclasses.replace(
        tubes.protocol, n_repetitions=401))
    with pytest.raises(InputError) as excinfo:
        organise_frames(one_based, ReconConfig())
    one_line(excinfo, "no readout of TR 0: idx.repetition starts at 1")


@needs_shared
def test_a_position_without_directions_is_kept_with_a_note(tubes, tmp_path):
    """Zero read/phase/slice directions dropped a non-zero position (NIfTI maps at 0)."""
    def positioned(table):
        for name in ("read_dir", "phase_dir", "slice_dir"):
            table["head"][name] = 0.0
        table["head"]["position"] = (10.0, 20.0, 30.0)

    raw = io.read_raw(edited(official_file(tmp_path / "p.h5", tubes, extras=False), positioned))
    (geometry,) = raw.geometry
    np.testing.assert_allclose(geometry.position, (0.01, 0.02, 0.03))
    assert geometry.read_dir == (1.0, 0.0, 0.0) and geometry.slice_dir == (0.0, 0.0, 1.0)
    assert any("a position but no read/phase/slice directions" in note for note in raw.notes)


@needs_shared
def test_names_in_another_case_are_read_beside_a_sequence_file_too(tubes, tmp_path):
    from blochmap.service.io.ismrmrd import header_xml

    xml = header_xml(tubes)
    spelled = f"<value>{tubes.protocol.receiver_phase}</value>"
    xml = xml.replace(spelled, spelled.upper().replace("VALUE", "value"))
    path = official_file(tmp_path / "scan.h5", tubes, extras=False, xml=xml)
    sequence = tmp_path / "seq.toml"
    sequence.write_text('[sequence]\ntype = "ir-bssfp"\ntr = 0.0045\nte = 0.00225\n'
                        f'flip_angle_deg = 45\nrepetitions = {tubes.protocol.n_repetitions}\n'
                        'rf_duration = 0.0009\nbwtp = 3.5\n')
    raw = io.read_raw(path, {"seq_file": str(sequence)})
    assert raw.protocol.receiver_phase == tubes.protocol.receiver_phase


def test_positions_without_directions_are_kept_only_for_an_axial_stack():
    from blochmap.service.io.ismrmrd import _axial_stack

    def stack(*positions):
        return tuple(io.SliceGeometry(position=p, read_dir=(0, 0, 0), phase_dir=(0, 0, 0),
                                      slice_dir=(0, 0, 0), thickness=5e-3) for p in positions)
    assert _axial_stack(stack((0.01, 0.02, 0.03)))
    assert _axial_stack(stack((0.01, 0.02, 0.03), (0.01, 0.02, 0.035), (0.01, 0.02, 0.04)))
    assert not _axial_stack(stack((0.01, 0.02, 0.03), (0.01, 0.02, 0.03)))  # one place
    assert not _axial_stack(stack((0.01, 0.02, 0.03), (0.02, 0.02, 0.03)))  # along x


def _imaging_rows(table):
    return (table["head"]["flags"] & np.uint64(1 << 18)) == 0  # not ACQ_IS_NOISE_MEASUREMENT


def _tr_in_line_counter(table):
    rows, idx = _imaging_rows(table), table["head"]["idx"]
    idx["kspace_encode_step_1"][rows] = idx["repetition"][rows]
    idx["repetition"][rows] = 0
    table["head"]["idx"] = idx


@needs_shared
def test_a_single_shot_counted_in_the_line_counter_is_read_with_a_note(tmp_path):
    """A converter that numbers the readouts of a single shot in kspace_encode_step_1 and leaves
    idx.repetition 0 (a radial line counter): refused before ('1 TRs cannot fill one frame');
    one TR is no relaxometry, so the line counter is the TR."""
    import shutil

    protocol = io.read_protocol(SCANNER_PROTOCOL)
    path = edited(Path(shutil.copy(SCANNER, tmp_path / "line.h5")), _tr_in_line_counter)
    raw, original = io.read_raw(path, protocol), io.read_raw(SCANNER, protocol)
    np.testing.assert_array_equal(raw.repetition, original.repetition)
    np.testing.assert_array_equal(raw.spoke, original.spoke)
    np.testing.assert_array_equal(raw.kspace, original.kspace)
    assert original.notes == ()
    (note,) = raw.notes
    assert "idx.repetition is 0 in every readout" in note and "0…399" in note
    done = blochmap("reconstruct", path, "--protocol", SCANNER_PROTOCOL, "--steps", "1",
                    "-o", tmp_path / "m.h5")
    assert done.returncode == 0, done.stderr
    assert f"{path}: note: idx.repetition is 0" in done.stderr
    import json
    attrs = io.read_maps(tmp_path / "m.h5")["attrs"]
    assert json.loads(attrs["notes"]) == [note]
    assert attrs["command"].startswith("blochmap reconstruct ") and "--steps 1" in attrs["command"]


@needs_shared
def test_a_repetition_counter_that_does_not_restart_at_the_inversions_is_noted(tubes, tmp_path):
    """Inversion sets whose TR counters follow one another are read as docs/formats.md says
    (set 1 sampling later in the recovery), but the log says so: a converter counting TRs over
    the whole scan writes the same counters and gave maps 1000 % off with only 'not converged'."""
    import dataclasses

    windowed = dataclasses.replace(tubes, inversion=tubes.repetition // 100)
    raw = io.read_raw(official_file(tmp_path / "sets.h5", windowed, extras=False))
    np.testing.assert_array_equal(raw.repetition, tubes.repetition)
    (note,) = raw.notes
    assert "does not restart at the inversions (idx.set 1 starts at repetition 100" in note
    assert "count idx.repetition from 0 after every inversion" in note
    restarting = dataclasses.replace(tubes, inversion=tubes.repetition // 100,
                                     repetition=tubes.repetition % 100,
                                     protocol=dataclasses.replace(tubes.protocol, n_repetitions=100))
    assert io.read_raw(official_file(tmp_path / "restart.h5", restarting, extras=False)).notes == ()


@needs_shared
def test_sigterm_ends_a_reconstruction_with_one_line_and_no_output(tmp_path):
    """SIGTERM (what a batch system or the watch service sends) unwinds like Ctrl-C: exit
    143, one line, no maps and no temporary file; the input unchanged."""
    import signal

    before = digest(SCANNER)
    process = subprocess.Popen([str(BIN / "blochmap"), "reconstruct", str(SCANNER), "--protocol",
                                str(SCANNER_PROTOCOL), "-o", str(tmp_path / "m.h5")],
                               stderr=subprocess.PIPE, text=True)
    lines = []
    for line in process.stderr:  # until the iterations run
        lines.append(line)
        if "Gauss-Newton step 2/" in line:
            break
    process.send_signal(signal.SIGTERM)
    rest = process.communicate(timeout=60)[1]
    assert process.returncode == 143, (process.returncode, "".join(lines) + rest)
    assert rest.strip().splitlines()[-1] == "blochmap: terminated" and "Traceback" not in rest
    assert list(tmp_path.iterdir()) == [] and digest(SCANNER) == before


def test_sigterm_is_left_to_the_launcher_under_several_ranks():
    import signal

    from blochmap.service.cli import catch_terminate

    previous = signal.getsignal(signal.SIGTERM)
    try:
        assert not catch_terminate({"MPI_LOCALNRANKS": "2"})
        assert signal.getsignal(signal.SIGTERM) == previous
        assert catch_terminate({})
    finally:
        signal.signal(signal.SIGTERM, previous)


def test_a_sigterm_a_library_swallowed_still_ends_with_143(monkeypatch, capsys):
    """h5py's weakref callbacks swallow an exception raised in them ("Exception ignored"):
    the command then finishes its outputs, and still exits 143."""
    import argparse

    from blochmap.service import cli

    def run(args):
        cli._TERMINATING.append(15)  # as _terminate does before its exception is swallowed
        return 0
    monkeypatch.setattr(cli, "_TERMINATING", [])
    monkeypatch.setattr(cli, "catch_terminate", lambda: True)
    monkeypatch.setattr(argparse.ArgumentParser, "parse_known_args",
                        lambda self, argv=None: (argparse.Namespace(run=run), []))
    assert cli.main(["status"]) == 143
    assert capsys.readouterr().err.strip() == "blochmap: terminated"


@needs_shared
def test_a_tr_counted_in_idx_set_is_named(tubes):
    """A converter that counts the TR in idx.set (idx.repetition 0 throughout) gives 400
    inversion experiments of one TR; the refusal said only '1 TRs cannot fill one frame'."""
    import dataclasses

    from blochmap.service.config import ReconConfig
    from blochmap.service.frames import organise_frames

    n = tubes.n_acquisitions
    counted = dataclasses.replace(tubes, repetition=np.zeros(n, int), inversion=np.arange(n),
                                  protocol=dataclasses.replace(tubes.protocol, n_repetitions=1))
    with pytest.raises(InputError) as error:
        organise_frames(counted, ReconConfig())
    one_line(error, "1 TR cannot fill one frame of 5 TRs", f"in TR 0 of {n} inversion "
             f"experiments (ISMRMRD idx.set", "write it to idx.repetition")


def test_cartesian_phase_oversampling_and_a_shifted_centre_are_named(tmp_path):
    """A Cartesian header with more encoded lines than image rows (phase oversampling) was
    refused as 'phase-encode line 23 lies outside the 16 image rows', and an encodingLimits
    centre other than ny/2 (partial Fourier) was not read: both are named now."""
    import re

    import h5py

    from blochmap.service.phantom import PhantomSpec, SequenceSpec, make_phantom

    raw, _ = make_phantom(PhantomSpec(image_size=16, n_coils=1, trajectory="cartesian",
                                      sequence=SequenceSpec(repetitions=20)),
                          np.random.default_rng(0))
    plain = tmp_path / "plain.h5"
    io.write_ismrmrd(plain, raw)
    with h5py.File(plain, "r") as file:
        xml = file["dataset/xml"][0].decode()

    def with_header(name, text):
        path = tmp_path / name
        path.write_bytes(plain.read_bytes())
        with h5py.File(path, "r+") as file:
            del file["dataset/xml"]
            file.create_dataset("dataset/xml", data=[text.encode()], dtype=h5py.string_dtype())
        return path

    assert io.read_raw(with_header("same.h5", xml)).n_acquisitions == raw.n_acquisitions
    encoded = re.search(r"<encodedSpace>.*?</encodedSpace>", xml, re.S).group(0)
    oversampled = xml.replace(encoded, encoded.replace("<y>16</y>", "<y>24</y>", 1))
    with pytest.raises(InputError) as excinfo:
        io.read_raw(with_header("over.h5", oversampled))
    one_line(excinfo, "encodedSpace has 24 phase-encode lines for reconSpace's 16 rows",
             "phase oversampling")
    limits = re.search(r"<kspace_encoding_step_1>.*?</kspace_encoding_step_1>", xml, re.S).group(0)
    assert "<center>8</center>" in limits
    shifted = xml.replace(limits, limits.replace("<center>8</center>", "<center>5</center>"))
    with pytest.raises(InputError) as excinfo:
        io.read_raw(with_header("shifted.h5", shifted))
    one_line(excinfo, "kspace_encoding_step_1 centre is 5", "line 8 of 16 at k_y = 0")
    # an interpolated reconSpace: 16 samples over an encoded 400 mm (k spacing 1/400 mm) for 16
    # pixels over 200 mm was reconstructed (independent data: T1 -100 %, reported converged)
    fov = re.search(r"<fieldOfView_mm>.*?</fieldOfView_mm>", encoded, re.S).group(0)
    assert "<x>200.0</x>" in fov and "<y>200.0</y>" in fov, fov
    wide = xml.replace(encoded, encoded.replace(fov, fov.replace("<x>200.0</x>", "<x>400.0</x>")))
    with pytest.raises(InputError) as excinfo:
        io.read_raw(with_header("wide.h5", wide))
    one_line(excinfo, "16 samples a field of view of 400 mm along x", "16 pixels over 200 mm need 200 mm",
             "interpolated")
    # an encoded FOV along y that is not reconSpace's: read as reconSpace says, with a note
    tall = xml.replace(encoded, encoded.replace(fov, fov.replace("<y>200.0</y>", "<y>250.0</y>")))
    notes = [note for note in io.read_raw(with_header("tall.h5", tall)).notes if "encodedSpace" in note]
    assert len(notes) == 1 and "250 mm" in notes[0] and "1/200 mm⁻¹ apart" in notes[0]
    assert not [note for note in io.read_raw(plain).notes if "encodedSpace" in note]


# --- a campaign with converter-style ISMRMRD files (December 24, evening) --------------------


@needs_shared
def test_header_times_written_in_seconds_are_refused_with_the_unit_named(tmp_path):
    """TR and TE written in seconds under the header's millisecond fields were refused as "TE
    (2.25e-06 s) falls inside the RF pulse" (or the TR/2 rule) with no word about units."""
    table = tmp_path / "p.toml"
    table.write_text(SCANNER_PROTOCOL.read_text() + "tr_s = 4.5e-6\nte_s = 2.25e-6\n")
    with pytest.raises(InputError) as excinfo:
        io.read_raw(SCANNER, io.read_protocol(table))
    one_line(excinfo, "below 100 µs", "ISMRMRD header gives TR, TE and TI in milliseconds")


@needs_shared
def test_a_header_without_a_required_element_names_the_element(tubes, tmp_path):
    """A header without <encodingLimits> was refused with a Python constructor's words."""
    from blochmap.service.io.ismrmrd import header_xml

    xml = header_xml(tubes)
    start, end = xml.index("<encodingLimits>"), xml.index("</encodingLimits>")
    path = official_file(tmp_path / "scan.h5", tubes, extras=False,
                         xml=xml[:start] + xml[end + len("</encodingLimits>"):])
    with pytest.raises(InputError) as excinfo:
        io.read_raw(path)
    one_line(excinfo, "does not follow the ISMRMRD schema",
             "<encoding> lacks the required element <encodingLimits>")
    assert "__init__" not in str(excinfo.value)


@needs_shared
def test_a_broken_noise_scan_and_a_huge_sample_name_their_row(tubes, tmp_path):
    """Both named an index of the parsed arrays ("noise covariance … (0, 1)", "(33, 0, 3)"),
    not the acquisition's row of /dataset/data as the other refusals do."""
    path = official_file(tmp_path / "scan.h5", tubes, extras=True)  # rows 0, 1: noise scans
    for name, row, value, words in (("noise", 1, np.nan, "a noise scan, has NaN"),
                                    ("huge", 12, 1e31, "has a sample of magnitude 1e+31, above 1e+30")):
        copy = tmp_path / f"{name}.h5"
        copy.write_bytes(path.read_bytes())

        def poison(table, row=row, value=value):
            table["data"][row][3] = value
        with pytest.raises(InputError) as excinfo:
            io.read_raw(edited(copy, poison))
        one_line(excinfo, f"acquisition {row} (row of /dataset/data)", words)
    # a huge value among the discarded samples (discard_pre) is never read: the file is fine
    padded = official_file(tmp_path / "padded.h5", tubes, extras=True, pad=(2, 1))

    def in_the_discarded(table):
        table["data"][12][0] = 1e35  # sample 0 of coil 0, real part: discarded
    raw = io.read_raw(edited(padded, in_the_discarded))
    assert np.abs(raw.kspace).max() < 1e30


@needs_shared
def test_trs_that_fill_no_whole_frame_are_noted(tubes):
    """A scan stopped after 395 TRs lost its last 15 to the frames of 20 without a word."""
    from blochmap.service.config import ReconConfig
    from blochmap.service.frames import organise_frames, unused_trs_note

    kept = tubes.repetition < 395
    stopped = dataclasses.replace(
        tubes, protocol=dataclasses.replace(tubes.protocol, n_repetitions=395),
        **{name: getattr(tubes, name)[kept] for name in (
            "kspace", "trajectory", "repetition", "inversion", "spoke", "slice")})
    note = unused_trs_note(organise_frames(stopped, ReconConfig()))
    assert note.startswith("note: the last 15 of 395 TRs (from TR 380, counted from 0)")
    assert unused_trs_note(organise_frames(tubes, ReconConfig())) == ""


def test_the_m0_checkerboard_share_does_not_depend_on_the_scale():
    """Data ×1e20 (within the 1e30 limit) overflowed the squares of the single-precision M0
    spectrum: numpy's overflow warning and 'nan % of the M0 map's energy'."""
    import warnings as python_warnings

    from blochmap.service.frames import m0_checkerboard_warning
    from blochmap.service.config import ReconConfig
    from types import SimpleNamespace

    rng = np.random.default_rng(0)
    checkerboard = (-1.0) ** np.add.outer(np.arange(24), np.arange(24))
    m0 = (checkerboard + 0.1 * rng.standard_normal((24, 24))).astype(np.complex64)
    frames = SimpleNamespace(trajectory=np.zeros((1, 4, 2)) + [[[12.0, 0.0]]], mask=None)
    with python_warnings.catch_warnings():
        python_warnings.simplefilter("error")
        small = m0_checkerboard_warning(m0, frames, ReconConfig())
        huge = m0_checkerboard_warning(m0 * np.float32(1e20), frames, ReconConfig())
    assert small == huge and small.startswith("warning: ") and "nan" not in huge
