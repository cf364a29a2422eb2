"""Pixel-wise fits: IR-SE and SE recover T1/T2 within their uncertainties; the analytic IR-bSSFP
fit is exact for hard pulses (thesis table tab::fitting_results_sequence_verification) and biased
for sinc pulses; its error propagation matches the scatter; the fit command end to end."""
import math

import numpy as np
import pytest

from blochmap.service import fitting, io, phantom
from blochmap.service.cli import main
from blochmap.service.flip_angles import sine_flip_angles
from blochmap.solver import protocols
from blochmap.solver.parameters import Tissue
from blochmap.solver.pulses import PulseShape
from blochmap.solver.simulate import simulate

TI = np.arange(0.03, 2.6, 0.25)  # the thesis's IR-SE protocol: 30 ms … 2530 ms in 250 ms steps
TE = np.arange(0.015, 0.46, 0.04)  # the thesis's SE protocol: 15 ms … 455 ms in 40 ms steps
TUBES_T1 = np.array(phantom.THESIS_T1)
TUBES_T2 = np.array(phantom.THESIS_T2)


def _z_scores(estimate, std, truth):
    return (estimate - truth) / std


def _check_calibrated(z):
    """Residual-based σ with 8 degrees of freedom: z follows Student's t (std √(8/6) ≈ 1.15)."""
    assert abs(np.mean(z)) < 0.15
    assert 0.85 < np.std(z) < 1.4
    assert np.mean(np.abs(z) < 3) > 0.95


@pytest.mark.parametrize("magnitude", [False, True])
def test_ir_se_recovers_t1_within_uncertainty(magnitude):
    rng = np.random.default_rng(1)
    t1 = np.repeat(TUBES_T1, 200)
    clean = 1.0 - 1.95 * np.exp(-TI[None, :] / t1[:, None])
    data = clean + 0.01 * rng.standard_normal(clean.shape)
    result = fitting.fit_ir_se(np.abs(data) if magnitude else data, TI, magnitude=magnitude)
    _check_calibrated(_z_scores(result.value("T1"), result.std("T1"), t1))
    assert np.allclose(np.median(result.value("B") / result.value("A")), 1.95, rtol=0.01)


@pytest.mark.parametrize("offset", [False, True])
def test_se_recovers_t2_within_uncertainty(offset):
    rng = np.random.default_rng(2)
    t2 = np.repeat(TUBES_T2, 200)
    clean = 2.0 * np.exp(-TE[None, :] / t2[:, None]) + (0.05 if offset else 0.0)
    data = clean + 0.01 * rng.standard_normal(clean.shape)
    result = fitting.fit_se(data, TE, offset=offset)
    _check_calibrated(_z_scores(result.value("T2"), result.std("T2"), t2))
    if offset:
        assert abs(np.median(result.value("C")) - 0.05) < 0.005


def _ir_bssfp_signals(t1, t2, hard: bool, repetitions=600, tr=4.5e-3):
    """Demodulated, phase-corrected engine signals of the thesis's IR-bSSFP."""
    sequence = protocols.ir_bssfp(tr, tr / 2, math.radians(45), repetitions,
                                  PulseShape("sinc", 0.9e-3, 3.5, 0.46))
    if hard:
        sequence = sequence.with_hard_pulses()
    signal = simulate(sequence, Tissue.from_times(t1, t2)).signal
    signal = signal * np.exp(-1j * sequence.receiver_phases())
    steady = signal[:, -1:]
    return np.real(signal * np.conj(steady) / np.abs(steady)), sequence.readout_times()


@pytest.mark.parametrize("spokes_per_frame", [1, 20])
def test_analytic_ir_bssfp_exact_for_hard_pulses(spokes_per_frame):
    signal, times = _ir_bssfp_signals(TUBES_T1, TUBES_T2, hard=True)
    average = fitting.frame_average(np.arange(times.size) // spokes_per_frame)
    result = fitting.fit_ir_bssfp(signal @ average.T, times, average)
    maps = fitting.ir_bssfp_relaxation(result, math.radians(45))
    assert np.allclose(maps["T1"], TUBES_T1, rtol=2e-3)
    assert np.allclose(maps["T2"], TUBES_T2, rtol=2e-3)
    assert np.allclose(maps["M0"], 1.0, rtol=2e-3)


def test_analytic_ir_bssfp_biased_for_sinc_pulses():
    """Relaxation during the 0.9 ms sincs breaks the α/2-cone model: T2 comes out ~4 % high."""
    signal, times = _ir_bssfp_signals(TUBES_T1, TUBES_T2, hard=False)
    maps = fitting.ir_bssfp_relaxation(fitting.fit_ir_bssfp(signal, times), math.radians(45))
    t2_error = maps["T2"] / TUBES_T2 - 1
    assert np.all(t2_error > 0.02)
    assert np.all(np.abs(maps["T1"] / TUBES_T1 - 1) < 0.01)


def test_error_propagation_matches_scatter_and_thesis_formulas():
    rng = np.random.default_rng(3)
    signal, times = _ir_bssfp_signals(np.array([1.13]), np.array([0.131]), hard=True, repetitions=400)
    data = np.repeat(signal, 1500, axis=0) + 0.002 * rng.standard_normal((1500, times.size))
    result = fitting.fit_ir_bssfp(data, times)
    alpha = math.radians(45)
    maps = fitting.ir_bssfp_relaxation(result, alpha)
    for name in ("T1", "T2", "M0"):
        assert np.isclose(np.mean(maps[f"{name}_std"]), np.std(maps[name]), rtol=0.15), name
    # Without correlations the propagation is the thesis's formula term by term.
    uncorrelated = fitting.ir_bssfp_relaxation(result, alpha, correlated=False)
    s_ss, s0, t1s = (result.value(name) for name in fitting.IR_BSSFP_PARAMETERS)
    v_ss, v_0, v_t = (result.std(name) ** 2 for name in fitting.IR_BSSFP_PARAMETERS)
    c, s2 = math.cos(alpha / 2), math.sin(alpha / 2) ** 2
    d = 1 - s_ss / s0 * c
    thesis_t1 = np.sqrt(v_t * (s0 / s_ss * c) ** 2 + v_0 * (t1s / s_ss * c) ** 2
                        + v_ss * (s0 * t1s / s_ss**2 * c) ** 2)
    thesis_t2 = np.sqrt(v_t * (s2 / d) ** 2 + v_0 * (t1s * s2 * s_ss / s0**2 * c / d**2) ** 2
                        + v_ss * (t1s * s2 * c / s0 / d**2) ** 2)
    assert np.allclose(uncorrelated["T1_std"], thesis_t1)
    assert np.allclose(uncorrelated["T2_std"], thesis_t2)


def test_fit_command_ir_se_and_se_write_maps(tmp_path):
    rng = np.random.default_rng(4)
    t1 = np.where(np.arange(16)[:, None] < 8, 0.8, 1.4) * np.ones((16, 16))
    t2 = np.where(np.arange(16)[None, :] < 8, 0.06, 0.2) * np.ones((16, 16))
    phase = np.exp(1j * 0.7)
    ir = (1 - 2 * np.exp(-TI[:, None, None] / t1)) * phase
    ir = ir + 0.005 * (rng.standard_normal(ir.shape) + 1j * rng.standard_normal(ir.shape))
    np.savez(tmp_path / "ir.npz", images=ir, ti=TI)
    se = 3 * np.exp(-TE[:, None, None] / t2) + 0.005 * rng.standard_normal((TE.size, 16, 16))
    np.save(tmp_path / "se.npy", se)
    assert main(["fit", "--model", "ir-se", str(tmp_path / "ir.npz"), "-o", str(tmp_path / "t1.h5")]) == 0
    times = ",".join(f"{value:.3f}" for value in TE)
    assert main(["fit", "--model", "se", str(tmp_path / "se.npy"), "--times", times,
                 "-o", str(tmp_path / "t2.h5")]) == 0
    t1_maps, t2_maps = io.read_maps(tmp_path / "t1.h5"), io.read_maps(tmp_path / "t2.h5")
    assert np.mean(np.abs(t1_maps["T1"] - t1) < 3 * t1_maps["T1_std"]) > 0.95
    assert np.mean(np.abs(t2_maps["T2"] - t2) < 3 * t2_maps["T2_std"]) > 0.95
    assert np.allclose(t1_maps["T1"], t1, rtol=0.04) and np.allclose(t2_maps["T2"], t2, rtol=0.04)
    assert np.isnan(t1_maps["T2"]).all() and np.isnan(t2_maps["T1"]).all()
    assert t1_maps["attrs"]["units"]["T1_std"] == "s" and t1_maps["attrs"]["config"]["signal"] == "signed"


def test_fit_command_bad_input_is_one_line(tmp_path, capsys):
    np.save(tmp_path / "series.npy", np.ones((5, 8, 8)))
    assert main(["fit", "--model", "se", str(tmp_path / "series.npy"), "-o", str(tmp_path / "x.h5")]) == 2
    assert main(["fit", "--model", "se", str(tmp_path / "missing.npz"), "-o", str(tmp_path / "x.h5")]) == 2
    errors = capsys.readouterr().err.strip().splitlines()
    assert len(errors) == 2 and all(line.startswith("blochmap: error:") for line in errors)
    assert "--times" in errors[0] and "no such file" in errors[1]


def test_fit_command_times_files_and_option_checks(tmp_path, capsys):
    """A times file with comments was refused ('expected numbers … got times.txt'); --offset
    with ir-se and all-zero images passed ('0 pixels fitted', exit 0)."""
    from blochmap.service.fit_command import parse_times

    (tmp_path / "te.txt").write_text("# TE [s]\n0.01\n0.02  # second echo\n\n0.04,0.08\n")
    np.testing.assert_array_equal(parse_times(str(tmp_path / "te.txt")), [0.01, 0.02, 0.04, 0.08])
    (tmp_path / "row.txt").write_text("0.01 0.02\t0.04; 0.08\n")  # numpy.savetxt's row, tabs
    np.testing.assert_array_equal(parse_times(str(tmp_path / "row.txt")), [0.01, 0.02, 0.04, 0.08])
    (tmp_path / "bad.txt").write_text("0.01\n20 ms\n")
    np.save(tmp_path / "zero.npy", np.zeros((5, 8, 8)))
    np.save(tmp_path / "series.npy", np.ones((5, 8, 8)))
    for arguments in (["--model", "se", "series.npy", "--times", "bad.txt"],
                      ["--model", "ir-se", "series.npy", "--times", "0.1,0.2,0.4,0.8,1.6", "--offset"],
                      ["--model", "se", "zero.npy", "--times", "0.01,0.02,0.04,0.08,0.16"]):
        assert main(["fit", *[str(tmp_path / a) if a.endswith((".npy", ".txt")) else a
                              for a in arguments], "-o", str(tmp_path / "x.h5")]) == 2
    errors = capsys.readouterr().err.strip().splitlines()
    assert len(errors) == 3 and all(line.startswith("blochmap: error:") for line in errors)
    assert "bad.txt, line 2: 'ms' in '20 ms' is not a number" in errors[0]
    assert "--offset is for --model se" in errors[1] and "zero everywhere" in errors[2]


def test_failed_analytic_fits_are_nan():
    """The background pixels of tubes24 that passed the mask got T1 from −2751 s to +1562 s."""
    from blochmap.service.fit_command import failed_as_nan

    maps = failed_as_nan({"T1": np.array([1.0, -3.0, 1e3, 2.0]), "T2": np.array([0.1, 0.1, 0.1, -1.0]),
                          "M0": np.array([1.0, 2.0, 3.0, 4.0])})
    np.testing.assert_array_equal(np.isnan(maps["T1"]), [False, True, True, True])
    np.testing.assert_array_equal(np.isnan(maps["M0"]), [False, True, True, True])


def test_fit_command_ir_bssfp_on_hard_pulse_phantom(tmp_path):
    """Raw multi-inversion data with hard-pulse signals (60 spokes per TR: streak-free frames)
    → gridding → analytic fit: tube interiors within 1 % of the truth."""
    spec = phantom.PhantomSpec(image_size=24, noise=0.002, spokes=60,
                               sequence=phantom.SequenceSpec(repetitions=200))
    hard = spec.sequence.sequence().with_hard_pulses()
    raw, truth = phantom.make_phantom(
        spec, signal_fn=lambda t1, t2, b1: simulate(hard, Tissue.from_times(t1, t2, 1.0, b1)).signal)
    io.write_native(tmp_path / "raw.h5", raw)
    assert main(["fit", "--model", "ir-bssfp-analytic", str(tmp_path / "raw.h5"),
                 "-o", str(tmp_path / "maps.h5")]) == 0
    maps = io.read_maps(tmp_path / "maps.h5")
    inside = truth["interior"] > 0
    assert np.allclose(maps["T1"][inside], truth["T1"][inside], rtol=0.01)
    assert np.allclose(maps["T2"][inside], truth["T2"][inside], rtol=0.02)


def variable_flip_angle_phantom() -> io.RawData:
    """Small single-shot raw data with a sine flip-angle train (signals stand in, no Bloch run)."""
    angles = sine_flip_angles(math.radians(45), math.radians(15), 8, 40)
    spec = phantom.PhantomSpec(image_size=16, n_coils=2, noise=0.0, trajectory="radial-single-shot",
                               sequence=phantom.SequenceSpec(repetitions=40, flip_angles=angles))
    raw, _ = phantom.make_phantom(spec, signal_fn=lambda t1, t2, b1: np.ones((t1.size, 40), complex))
    return raw


def test_fit_command_rejects_variable_flip_angles(tmp_path, capsys):
    io.write_native(tmp_path / "vfa.h5", variable_flip_angle_phantom())
    assert main(["fit", "--model", "ir-bssfp-analytic", str(tmp_path / "vfa.h5"),
                 "-o", str(tmp_path / "maps.h5")]) == 2
    errors = capsys.readouterr().err.strip().splitlines()
    assert len(errors) == 1 and str(tmp_path / "vfa.h5") in errors[0]
    assert "the analytic IR-bSSFP model needs a constant flip angle; " in errors[0]
    assert "from 30 to 60 degrees" in errors[0]
    assert not (tmp_path / "maps.h5").exists()


def test_pixelwise_initial_falls_back_to_the_defaults_for_variable_flip_angles():
    from blochmap.service.config import ReconConfig
    from blochmap.service.initial import pixelwise_initial

    config = ReconConfig(init="pixelwise", t1_init=1.2, t2_init=0.08)
    support = np.zeros((16, 16), bool)
    support[4:12, 4:12] = True
    t1, t2 = pixelwise_initial(variable_flip_angle_phantom(), config, support)
    assert t1.shape == t2.shape == (16, 16)
    assert np.all(t1 == 1.2) and np.all(t2 == 0.08)
