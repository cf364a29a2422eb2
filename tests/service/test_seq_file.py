"""Sequence files as the reconstruction's model (issue #13 part 1): ``reconstruct --seq-file``,
the protocol key ``seq_file`` (relative to the protocol file) and the watch service's sidecar
and config [protocol] tables; the readouts must match the repetitions; the estimated parameters
follow the sequence (solver/protocols.py ``encoded_rates``)."""
import hashlib
import json
import subprocess
import sys

import h5py
import numpy as np
import pytest
from helpers.messages import assert_readable

from blochmap.service import io
from blochmap.service.cli import build_parser
from blochmap.service.config import ReconConfig
from blochmap.service.errors import InputError
from blochmap.service.frames import organise_frames, sequence_of
from blochmap.service.phantom import PhantomSpec, SequenceSpec, make_phantom
from blochmap.service.reconstruct import bloch_setup, reconstruct
from blochmap.service.watch import WatchSettings, job_options
from blochmap.service.watch_command import settings_and_options
from blochmap.solver import protocols
from blochmap.solver.parameters import Param
from blochmap.solver.sequence import RFPulse

REPETITIONS = 40
CONFIG = ReconConfig(spokes_per_frame=10, steps=3)


def block_document(sequence) -> dict:
    """The explicit-block sequence file of `sequence` (docs/physics.md)."""
    blocks = []
    for block in sequence.blocks:
        kind = type(block).__name__
        if isinstance(block, RFPulse):
            shape = block.shape
            blocks.append({"type": "pulse", "flip_angle_deg": float(np.degrees(block.flip_angle)),
                           "phase_deg": float(np.degrees(block.phase)), "shape": shape.kind,
                           "duration": shape.duration, "bwtp": shape.bwtp, "window": shape.window})
        elif kind == "FreePrecession":
            blocks.append({"type": "free", "time": block.time})
        else:
            blocks.append({"type": {"Inversion": "inversion", "Readout": "readout",
                                    "Spoiler": "spoiler"}[kind]})
    return {"sequence": {"name": "my-ir-bssfp", "blocks": blocks}}


@pytest.fixture(scope="module")
def phantom(tmp_path_factory):
    """A small IR-bSSFP phantom (native file) and the explicit-block file of its sequence."""
    folder = tmp_path_factory.mktemp("seq")
    spec = PhantomSpec(image_size=16, n_coils=2, noise=0.0, trajectory="radial-single-shot",
                       sequence=SequenceSpec.for_type("IR-bSSFP", repetitions=REPETITIONS))
    raw, _ = make_phantom(spec)
    path = folder / "ir.raw.h5"
    io.write_native(path, raw)
    seq = folder / "ir-bssfp.json"
    seq.write_text(json.dumps(block_document(sequence_of(raw))))
    return folder, path, seq


def digest(path):
    return hashlib.sha256(path.read_bytes()).hexdigest()


def run_cli(*arguments):
    return subprocess.run([sys.executable, "-m", "blochmap.service.cli", *map(str, arguments)],
                          capture_output=True, text=True)


def test_the_spoiling_rule_gives_the_rates_of_every_named_type():
    pulse = protocols.PulseShape("sinc", 6e-4, 2.0)
    for kind, built in (("IR-bSSFP", protocols.ir_bssfp), ("bSSFP", protocols.bssfp),
                        ("IR-FLASH", protocols.ir_flash), ("FLASH", protocols.flash)):
        sequence = built(3e-3, 1.5e-3, np.radians(6), 20, pulse)
        assert protocols.encoded_rates(sequence) == protocols.ENCODED_RATES[kind], kind
    assert protocols.encoded_rates(protocols.multi_echo_spin_echo(0.01, 8)) == (Param.R1, Param.R2)


def test_spoiled_trains_with_two_echo_times_or_two_pulses_encode_t2():
    two_echoes = {"blocks": [{"type": "pulse", "flip_angle_deg": 10, "duration": 5e-4},
                             {"type": "free", "time": 1e-3}, {"type": "readout"},
                             {"type": "free", "time": 2e-3}, {"type": "readout"},
                             {"type": "spoiler"}] * 3}
    spin_echo = {"blocks": [{"type": "pulse", "flip_angle_deg": 90, "duration": 5e-4},
                            {"type": "free", "time": 5e-3},
                            {"type": "pulse", "flip_angle_deg": 180, "duration": 5e-4},
                            {"type": "free", "time": 5e-3}, {"type": "readout"},
                            {"type": "spoiler"}] * 3}
    one_delay = {"blocks": two_echoes["blocks"][:3] + [{"type": "spoiler"}] * 1}
    assert protocols.encoded_rates(protocols.from_dict(two_echoes)) == (Param.R1, Param.R2)
    assert protocols.encoded_rates(protocols.from_dict(spin_echo)) == (Param.R1, Param.R2)
    assert protocols.encoded_rates(protocols.from_dict(one_delay)) == (Param.R1,)


def test_a_sequence_file_of_the_builtin_ir_bssfp_gives_the_same_maps(phantom):
    _, path, seq = phantom
    builtin = io.read_raw(path)
    from_file = io.read_raw(path, {"seq_file": str(seq)})
    assert from_file.protocol.sequence_type == "file" and from_file.protocol.seq_file == str(seq)
    assert from_file.protocol.sequence.n_readouts == REPETITIONS
    assert np.allclose(from_file.protocol.sequence.receiver_phases(),
                       sequence_of(builtin).receiver_phases(), atol=1e-12)
    messages = []
    expected = reconstruct(builtin, CONFIG, log=lambda message: None)
    result = reconstruct(from_file, CONFIG, log=messages.append)
    assert set(result.maps) == set(expected.maps) == {"T1", "T2", "M0", "coils"}
    for name in ("T1", "T2", "M0"):
        scale = np.abs(expected.maps[name]).max()
        assert np.abs(result.maps[name] - expected.maps[name]).max() <= 1e-6 * scale, name
    assert any(f"sequence file {seq}: T2 estimated (not a spoiled train with one readout "
               "delay); estimating T1, T2, M0" in message for message in messages), messages


def test_a_sequence_file_named_in_an_ismrmrd_header_is_read_next_to_the_file(phantom, tmp_path):
    """userParameterString seq_file was taken into the protocol record but not read: the
    built-in IR-bSSFP ran, exit 0, and the maps file named a sequence file it had not used."""
    _, native, seq = phantom
    path = tmp_path / "ir.ismrmrd.h5"
    io.write_ismrmrd(path, io.read_raw(native))
    (tmp_path / "sequences").mkdir()
    (tmp_path / "sequences" / seq.name).write_bytes(seq.read_bytes())
    with h5py.File(path, "a") as file:
        xml = file["dataset/xml"][0]
        xml = (xml.decode() if isinstance(xml, bytes) else xml).replace(
            "</userParameters>", "<userParameterString><name>seq_file</name><value>sequences/"
            f"{seq.name}</value></userParameterString></userParameters>")
        del file["dataset/xml"]
        file["dataset/xml"] = xml
    raw = io.read_raw(path)
    assert raw.protocol.sequence_type == "file"
    assert raw.protocol.seq_file == str(tmp_path / "sequences" / seq.name)
    assert raw.protocol.sequence.n_readouts == REPETITIONS
    (tmp_path / "sequences" / seq.name).unlink()
    with pytest.raises(InputError) as error:
        io.read_raw(path)
    assert_readable(error, str(tmp_path / "sequences" / seq.name), "no such sequence file")


def test_a_spoiled_sequence_file_estimates_t1_and_m0(tmp_path):
    spec = PhantomSpec(image_size=16, n_coils=2, noise=0.0, trajectory="radial-single-shot",
                       sequence=SequenceSpec.for_type("IR-FLASH", repetitions=REPETITIONS))
    raw, _ = make_phantom(spec)
    seq = tmp_path / "flash.json"
    seq.write_text(json.dumps(block_document(sequence_of(raw))))
    path = tmp_path / "flash.raw.h5"
    io.write_native(path, raw)
    from_file = io.read_raw(path, {"seq_file": str(seq)})
    setup = bloch_setup(from_file, organise_frames(from_file, CONFIG), CONFIG)
    assert setup.parameters == (Param.R1,)


def test_readouts_that_do_not_match_the_repetitions_are_refused_in_one_line(phantom, tmp_path):
    _, path, _ = phantom
    seq = tmp_path / "short.toml"
    seq.write_text('[sequence]\ntype = "ir-bssfp"\ntr = 0.0045\nte = 0.00225\n'
                   'flip_angle_deg = 45\nrepetitions = 30\nrf_duration = 0.0009\nbwtp = 3.5\n')
    before = digest(path), digest(seq)
    output = tmp_path / "maps.h5"
    process = run_cli("reconstruct", path, "--seq-file", seq, "-o", output)
    assert process.returncode == 2, process.stderr
    lines = process.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in process.stderr
    assert lines[0].startswith("blochmap: error: ")
    assert f"{seq} has 30 readouts but the data have {REPETITIONS} repetitions" in lines[0]
    assert (digest(path), digest(seq)) == before and not output.exists()


@pytest.mark.parametrize("table, words", [
    ({"seq_file": "missing.toml"}, ["missing.toml", "no such sequence file"]),
    ({"seq_file": "SEQ", "tr_s": 0.003}, ["seq_file defines the sequence", "remove tr_s"]),
    ({"seq_file": 3}, ["seq_file", "must be the name of a sequence file"]),
])
def test_bad_sequence_file_protocols_are_one_line(phantom, table, words):
    _, path, seq = phantom
    table = {key: str(seq) if value == "SEQ" else value for key, value in table.items()}
    with pytest.raises(InputError) as error:
        io.read_raw(path, table)
    assert_readable(error, *words)


def test_the_protocol_file_route_reaches_the_reconstruction(phantom, tmp_path):
    folder, path, seq = phantom
    (tmp_path / "sequences").mkdir()
    (tmp_path / "sequences" / "ir.json").write_text(seq.read_text())
    protocol = tmp_path / "scan.protocol.toml"
    protocol.write_text('[protocol]\nseq_file = "sequences/ir.json"\nreceiver_phase = "rf"\n')
    config = tmp_path / "recon.toml"
    config.write_text("[reconstruct]\nsteps = 1\nspokes_per_frame = 10\n")
    output = tmp_path / "maps.h5"
    process = run_cli("reconstruct", path, "--protocol", protocol, "--config", config, "-o", output)
    assert process.returncode == 0, process.stderr
    assert f"sequence file {tmp_path / 'sequences' / 'ir.json'}: T2 estimated" in process.stderr
    recorded = json.loads(io.read_maps(output)["attrs"]["protocol"])
    assert recorded["seq_file"] == str(tmp_path / "sequences" / "ir.json")
    assert "tr_s" not in recorded


def test_a_watch_sidecar_names_a_sequence_file_inside_inbox(phantom, tmp_path):
    _, path, seq = phantom
    inbox = tmp_path / "inbox"
    (inbox / "sequences").mkdir(parents=True)
    (inbox / "sequences" / "ir.json").write_text(seq.read_text())
    sidecar = inbox / "scan.toml"
    sidecar.write_text('[protocol]\nseq_file = "sequences/ir.json"\n')
    base = {"tr_s": 0.004, "receiver_phase": "rf"}  # the inbox's table: its tr_s gives way
    options = job_options({}, WatchSettings(), sidecar, base, inbox)
    merged = tmp_path / "job.protocol.toml"
    merged.write_text(options.protocol_toml)
    raw = io.read_raw(path, merged)  # what the job's `blochmap reconstruct --protocol` reads
    assert raw.protocol.seq_file == str((inbox / "sequences" / "ir.json").absolute())
    assert raw.protocol.sequence == io.read_sequence_file(seq)
    assert raw.protocol.receiver_phase == "rf"
    outside = inbox / "outside.toml"
    outside.write_text(f'[protocol]\nseq_file = "{seq}"\n')
    with pytest.raises(InputError) as error:
        job_options({}, WatchSettings(), outside, None, inbox)
    assert_readable(error, "seq_file", "outside INBOX", "a sequence file")


def test_a_watch_config_names_a_sequence_file_relative_to_its_folder(phantom, tmp_path):
    _, _, seq = phantom
    (tmp_path / "etc" / "sequences").mkdir(parents=True)
    (tmp_path / "etc" / "sequences" / "ir.json").write_text(seq.read_text())
    config = tmp_path / "etc" / "watch.toml"
    config.write_text('[protocol]\nseq_file = "sequences/ir.json"\n')
    args = build_parser().parse_args(["watch", "in", "--out", "out", "--config", str(config)])
    protocol = settings_and_options(args)[2]
    assert protocol == {"seq_file": str((tmp_path / "etc" / "sequences" / "ir.json").absolute())}
