"""Sequence types of raw data (issue #13): IR-bSSFP, bSSFP, IR-FLASH, FLASH in the ISMRMRD
header, the native file and protocol tables (with TI), their refusal when unknown, the receiver
phase of FLASH, the parameters estimated per family, the phantom writer, and maps without T2."""
import hashlib
import subprocess
import sys

import h5py
import numpy as np
import pytest
from helpers.messages import assert_readable

from blochmap.service import io
from blochmap.service.conditioning import decide_receiver_phase
from blochmap.service.config import ReconConfig
from blochmap.service.errors import InputError
from blochmap.service.frames import organise_frames, receiver_phases
from blochmap.service.io.foreign_maps import read_any_maps
from blochmap.service.phantom import PhantomSpec, SequenceSpec, engine_signals, exact_signals, make_phantom
from blochmap.service.quicklook import shown_slices
from blochmap.service.reconstruct import bloch_setup, fixed_parameters_note
from blochmap.solver.parameters import Param

TYPES = ("IR-bSSFP", "bSSFP", "IR-FLASH", "FLASH")


def small_raw(sequence_type, ti=0.0, receiver_phase="rf", repetitions=40):
    sequence = SequenceSpec.for_type(sequence_type, repetitions=repetitions, ti=ti)
    spec = PhantomSpec(image_size=16, n_coils=2, noise=0.0, trajectory="radial-single-shot",
                       sequence=sequence)
    raw, truth = make_phantom(spec)
    protocol = io.Protocol(**{**vars(raw.protocol), "receiver_phase": receiver_phase})
    return io.RawData(**{**vars(raw), "protocol": protocol}), truth


def digest(path):
    return hashlib.sha256(path.read_bytes()).hexdigest()


@pytest.mark.parametrize("sequence_type", TYPES)
@pytest.mark.parametrize("writer", [io.write_ismrmrd, io.write_native])
def test_every_sequence_type_and_ti_round_trip(tmp_path, sequence_type, writer):
    ti = 0.025 if sequence_type == "IR-FLASH" else 0.0
    raw, _ = small_raw(sequence_type, ti)
    path = tmp_path / "data.h5"
    writer(path, raw)
    back = io.read_raw(path)
    assert back.protocol.sequence_type == sequence_type
    assert back.protocol.ti == pytest.approx(ti, abs=1e-15)
    assert back.protocol == raw.protocol


def test_ti_is_read_from_the_ismrmrd_header_in_ms(tmp_path):
    raw, _ = small_raw("IR-FLASH", 0.1)
    path = tmp_path / "data.ismrmrd.h5"
    io.write_ismrmrd(path, raw)
    with h5py.File(path) as file:
        xml = file["dataset/xml"][0]
    xml = xml.decode() if isinstance(xml, bytes) else xml
    assert "<TI>100.0</TI>" in xml and "<sequence_type>IR-FLASH</sequence_type>" in xml
    assert io.read_raw(path).protocol.table()["ti_s"] == pytest.approx(0.1)


def test_protocol_table_sets_the_sequence_type_and_ti(tmp_path):
    raw, _ = small_raw("IR-bSSFP")
    path = tmp_path / "data.ismrmrd.h5"
    io.write_ismrmrd(path, raw)
    table = tmp_path / "protocol.toml"
    table.write_text('sequence_type = "IR-FLASH"\nti_s = 0.02\n')
    protocol = io.read_raw(path, io.read_protocol(table)).protocol
    assert (protocol.sequence_type, protocol.ti) == ("IR-FLASH", 0.02)
    assert "ti_s" not in raw.protocol.table()  # IR-bSSFP records no TI, as before


@pytest.mark.parametrize("table, words", [
    ('sequence_type = "TrueFISP"\n', ["sequence_type", "IR-FLASH", "FLASH"]),
    ("ti_s = -0.1\n", ["ti_s", ">= 0"]),
])
def test_bad_sequence_values_are_one_line_and_leave_the_input_alone(tmp_path, table, words):
    raw, _ = small_raw("IR-bSSFP")
    path = tmp_path / "data.ismrmrd.h5"
    io.write_ismrmrd(path, raw)
    protocol = tmp_path / "protocol.toml"
    protocol.write_text(table)
    before = digest(path)
    with pytest.raises(InputError) as error:
        io.read_raw(path, io.read_protocol(protocol))
    assert_readable(error, *words)
    done = subprocess.run([sys.executable, "-m", "blochmap.service.cli", "reconstruct", str(path),
                           "--protocol", str(protocol), "-o", str(tmp_path / "maps.h5")],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and "Traceback" not in done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("blochmap: error:"), done.stderr
    assert digest(path) == before and not (tmp_path / "maps.h5").exists()


def test_an_unknown_sequence_type_in_the_header_is_refused(tmp_path):
    raw, _ = small_raw("FLASH")
    path = tmp_path / "data.ismrmrd.h5"
    io.write_ismrmrd(path, raw)
    with h5py.File(path, "r+") as file:
        xml = file["dataset/xml"][0]
        xml = (xml.decode() if isinstance(xml, bytes) else xml).replace(">FLASH<", ">GRE<")
        del file["dataset/xml"]
        file.create_dataset("dataset/xml", data=[xml], dtype=h5py.string_dtype("ascii"))
    with pytest.raises(InputError) as error:
        io.read_raw(path)
    assert_readable(error, "unknown sequence_type 'GRE'", "IR-FLASH", path=path)


def test_flash_pulse_must_fit_before_te_but_not_into_tr_half():
    SequenceSpec.for_type("IR-FLASH", rf_duration=1.4e-3)  # > TR/2 is fine without preparation
    with pytest.raises(InputError) as error:
        SequenceSpec.for_type("FLASH", rf_duration=1.6e-3)
    assert_readable(error, "TE", "inside the RF pulse")


@pytest.mark.parametrize("sequence_type", ["IR-FLASH", "FLASH"])
def test_receiver_phase_auto_for_flash_is_rf_without_guessing(sequence_type):
    raw, _ = small_raw(sequence_type, receiver_phase="auto")
    decision = decide_receiver_phase(raw, receiver_phases(raw))
    assert (decision.convention, decision.how) == ("rf", "constant")
    assert "coincide" in decision.describe()


def test_receiver_phase_auto_for_bssfp_still_looks_at_the_data():
    raw, _ = small_raw("bSSFP", receiver_phase="auto")
    decision = decide_receiver_phase(raw, receiver_phases(raw))
    assert (decision.convention, decision.how) == ("rf", "detected")
    assert decision.correlation_rf > 0.5 > decision.correlation_fixed


@pytest.mark.parametrize("sequence_type, b1, expected", [
    ("IR-bSSFP", False, (Param.R1, Param.R2)), ("bSSFP", False, (Param.R1, Param.R2)),
    ("IR-FLASH", False, (Param.R1,)), ("FLASH", False, (Param.R1,)),
    ("IR-bSSFP", True, (Param.R1, Param.R2, Param.B1)), ("IR-FLASH", True, (Param.R1, Param.B1)),
])
def test_estimated_parameters_follow_the_sequence(sequence_type, b1, expected):
    raw, _ = small_raw(sequence_type)
    config = ReconConfig(spokes_per_frame=10, estimate_b1=b1, t2_init=0.08)
    setup = bloch_setup(raw, organise_frames(raw, config), config)
    assert setup.parameters == expected
    assert setup.sequence.name == sequence_type.lower()
    note = fixed_parameters_note(raw.protocol, config)
    if Param.R2 in expected:
        assert note is None
    else:
        assert note == (f"{sequence_type}: T2 fixed at 0.08 s (spoiled gradient echo does not "
                        f"encode T2); estimating T1, M0{', B1' if b1 else ''}")


def test_phantom_command_writes_the_protocol_and_truth(tmp_path):
    base = tmp_path / "flash"
    done = subprocess.run([sys.executable, "-m", "blochmap.service.cli", "phantom", "-o", str(base),
                           "--sequence", "ir-flash", "--ti", "0.01", "--size", "16", "--coils", "2",
                           "--trajectory", "radial-single-shot", "--repetitions", "40",
                           "--signals", "exact", "--format", "both"],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    for name in ("flash.ismrmrd.h5", "flash.raw.h5"):
        protocol = io.read_raw(tmp_path / name).protocol
        assert (protocol.sequence_type, protocol.ti, protocol.tr, protocol.te) == ("IR-FLASH", 0.01, 3e-3, 1.5e-3)
        assert (protocol.flip_angle_deg, protocol.rf_duration, protocol.bwtp) == (pytest.approx(6.0), 6e-4, 2.0)
    truth = io.read_truth(tmp_path / "flash.truth.h5")
    assert truth.label.max() == 9 and truth.interior.shape == (16, 16) and truth.signals.shape == (9, 40)


def test_exact_signals_agree_with_the_engine_for_every_type():
    for sequence_type in TYPES:
        sequence = SequenceSpec.for_type(sequence_type, repetitions=60, ti=0.01 * (sequence_type == "IR-FLASH"))
        arguments = (np.array([0.8, 1.4]), np.array([0.05, 0.2]), np.array([1.0, 0.9]))
        exact, engine = exact_signals(sequence)(*arguments), engine_signals(sequence)(*arguments)
        assert np.abs(exact - engine).max() < 1e-6 * np.abs(engine).max(), sequence_type


def test_maps_without_t2_are_read_by_every_reader(tmp_path):
    rng = np.random.default_rng(0)
    maps = {"T1": rng.random((6, 5)) + 0.5, "M0": rng.random((6, 5)) + 0j,
            "coils": np.ones((1, 6, 5), complex)}
    path = tmp_path / "maps.h5"
    io.write_maps(path, maps, {"config": {}, "residual": [1.0], "time_per_step": [1.0]})
    back = io.read_maps(path)
    assert "T2" not in back and np.allclose(back["T1"], maps["T1"])
    assert "T2" not in io.read_maps_attributes(path)["units"]
    analysed = read_any_maps(path)
    assert np.isnan(analysed["T2"]).all() and analysed["T2"].shape == (6, 5)
    assert np.isnan(shown_slices(back)[0]["T2"]).all()
