"""The Look-Locker baseline of IR-FLASH (issue #13): the three-parameter fit
S(t) = A − B·exp(−t/T1*) with the Deichmann & Haase correction T1 = T1*·(B/A − 1), exact on
synthetic curves, close on the hard-pulse recursion, and `blochmap fit --model look-locker`."""
import dataclasses

import numpy as np
import pytest

from blochmap.service import fitting, io, phantom
from blochmap.service.cli import main
from blochmap.solver import protocols
from blochmap.solver.parameters import Tissue
from blochmap.solver.pulses import PulseShape
from blochmap.solver.simulate import simulate

TR, FLIP = 3e-3, np.radians(6.0)
T1 = np.array([0.3, 0.819, 1.131, 1.463, 2.0])


@pytest.mark.parametrize("per_frame", [1, 20])
def test_synthetic_curves_give_t1_and_m0_exactly(per_frame):
    """Curves A − B·exp(−t/T1*) made from known T1, M0 (A = M0·sin α·T1*/T1, B = A + M0·sin α),
    averaged over frames of `per_frame` TRs, without noise: T1 and M0 come back exactly."""
    times = TR * np.arange(1000)
    t1_star = np.array([0.12, 0.3, 0.35, 0.45, 0.5])
    m0 = np.array([1.0, 0.7, 2.0, 1.3, 0.5])
    a = m0 * np.sin(FLIP) * t1_star / T1
    b = a + m0 * np.sin(FLIP)
    average = fitting.frame_average(np.arange(times.size) // per_frame)
    curves = (a[:, None] - b[:, None] * np.exp(-times[None] / t1_star[:, None])) @ average.T
    result = fitting.fit_ir_bssfp(curves, times, average)
    converted = fitting.look_locker_relaxation(result, FLIP)
    np.testing.assert_allclose(converted["T1"], T1, rtol=1e-6)
    np.testing.assert_allclose(converted["M0"], m0, rtol=1e-6)
    np.testing.assert_allclose(converted["A"], a, rtol=1e-6)
    np.testing.assert_allclose(converted["B"], b, rtol=1e-6)
    assert np.all(converted["T1_std"] < 1e-6 * T1)


def test_hard_pulse_ir_flash_is_within_the_correction_bias():
    """The simulated hard-pulse IR-FLASH (the discrete recursion) at the TR starts: T1* and the
    amplitudes are exact, the continuous correction is low by (1 − E1·cos α)/(1 − E1)·T1*/T1 − 1
    (−0.1 … −0.6 % here)."""
    sequence = protocols.ir_flash(TR, 1.5e-3, FLIP, 1000, PulseShape("hard", 0.0))
    signal = simulate(sequence, Tissue.from_times(T1, np.full(T1.size, 0.1))).signal
    times = sequence.readout_times() - 1.5e-3
    converted = fitting.look_locker_relaxation(fitting.fit_ir_bssfp(signal.imag, times), FLIP)
    e1 = np.exp(-TR / T1)
    t1_star = -TR / np.log(e1 * np.cos(FLIP))
    expected = t1_star * (1 - e1 * np.cos(FLIP)) / (1 - e1)
    np.testing.assert_allclose(converted["T1"], expected, rtol=1e-6)
    assert np.all(np.abs(converted["T1"] / T1 - 1) < 0.01)


@pytest.mark.parametrize("ti", [0.02, 0.1, 0.3])
def test_synthetic_curves_after_an_inversion_time_give_t1_and_m0_exactly(ti):
    """The train starts TI after the inversion, from Mz = M0·(1 − 2·exp(−TI/T1)) (T1 recovery
    without pulses), then relaxes with T1* towards A = M0·sin α·T1*/T1; t from the train's start.
    T1 = 0.3 s at TI = 0.3 s starts past the zero crossing."""
    times = TR * np.arange(1000)
    t1_star = np.array([0.12, 0.3, 0.35, 0.45, 0.5])
    m0 = np.array([1.0, 0.7, 2.0, 1.3, 0.5])
    a = m0 * np.sin(FLIP) * t1_star / T1
    start = m0 * np.sin(FLIP) * (1 - 2 * np.exp(-ti / T1))
    curves = a[:, None] + (start - a)[:, None] * np.exp(-times[None] / t1_star[:, None])
    result = fitting.fit_ir_bssfp(curves, times)
    converted = fitting.look_locker_relaxation(result, FLIP, inversion_time=ti)
    np.testing.assert_allclose(converted["T1"], T1, rtol=1e-6)
    np.testing.assert_allclose(converted["M0"], m0, rtol=1e-6)
    assert np.all(converted["T1_std"] < 1e-6 * T1)
    assert np.all(np.isfinite(converted["M0_std"]))


def test_short_t1_past_its_zero_crossing_at_the_train_start_takes_the_root_t1_star_gives():
    """T1 = 20–50 ms at TI = 0.1 s: the train starts far past the zero crossing, where the
    conversion has two roots (the upper one had come back as 0.113, 0.082, 0.070 s with a small
    σ); T1* and the flip angle (1/T1* = 1/T1 − ln(cos α)/TR) pick the right one."""
    t1 = np.array([0.02, 0.04, 0.05, 0.819, 1.463])
    ti, m0 = 0.1, np.ones(t1.size)
    t1_star = 1 / (1 / t1 - np.log(np.cos(FLIP)) / TR)
    times = TR * np.arange(1000)
    a = m0 * np.sin(FLIP) * t1_star / t1
    start = m0 * np.sin(FLIP) * (1 - 2 * np.exp(-ti / t1))
    curves = a[:, None] + (start - a)[:, None] * np.exp(-times[None] / t1_star[:, None])
    result = fitting.fit_ir_bssfp(curves, times)
    converted = fitting.look_locker_relaxation(result, FLIP, inversion_time=ti,
                                               repetition_time=TR)
    np.testing.assert_allclose(converted["T1"], t1, rtol=1e-6)
    np.testing.assert_allclose(converted["M0"], m0, rtol=1e-6)
    upper = fitting.look_locker_relaxation(result, FLIP, inversion_time=ti)["T1"]
    assert np.all(upper[:3] > 0.0596) and np.allclose(upper[3:], t1[3:], rtol=1e-6)


def test_the_inversion_time_correction_has_the_gradients_of_its_implicit_function():
    """σ(T1) and σ(M0) from the implicit function's gradients against finite differences of the
    conversion (fit values perturbed one at a time)."""
    times = TR * np.arange(600)
    t1_star, m0, ti = np.array([0.3]), np.array([1.0]), 0.1
    a = m0 * np.sin(FLIP) * t1_star / T1[1:2]
    start = m0 * np.sin(FLIP) * (1 - 2 * np.exp(-ti / T1[1:2]))
    curve = a[:, None] + (start - a)[:, None] * np.exp(-times[None] / t1_star[:, None])
    rng = np.random.default_rng(0)
    result = fitting.fit_ir_bssfp(curve + 1e-3 * rng.standard_normal(curve.shape), times)
    exact = fitting.look_locker_relaxation(result, FLIP, inversion_time=ti)
    jacobian = {name: [] for name in ("T1", "M0")}
    for k in range(3):
        shifted = []
        for sign in (1, -1):
            values = result.values.copy()
            step = 1e-6 * abs(values[0, k])
            values[0, k] += sign * step
            moved = dataclasses.replace(result, values=values)
            shifted.append(fitting.look_locker_relaxation(moved, FLIP, inversion_time=ti))
        for name in jacobian:
            jacobian[name].append((shifted[0][name] - shifted[1][name]) / (2 * step))
    for name, columns in jacobian.items():
        g = np.stack(columns, axis=-1)
        sigma = np.sqrt(np.einsum("pk,pkl,pl->p", g, result.covariance, g))
        np.testing.assert_allclose(exact[f"{name}_std"], sigma, rtol=1e-4)


@pytest.mark.parametrize("ti", [0.0, 0.1])
def test_hard_pulse_ir_flash_after_an_inversion_time(ti):
    """The simulated hard-pulse IR-FLASH (checked against the discrete recursion, TI included,
    in tests/solver/test_flash.py) at the TR starts, fitted from the train's start: T1 within 1 %
    (the continuous correction's bias), where ignoring TI gave +19 … +23 % on a phantom."""
    sequence = protocols.ir_flash(TR, 1.5e-3, FLIP, 1000, PulseShape("hard", 0.0),
                                  inversion_time=ti)
    signal = simulate(sequence, Tissue.from_times(T1, np.full(T1.size, 0.1))).signal
    times = sequence.readout_times() - 1.5e-3 - ti
    converted = fitting.look_locker_relaxation(fitting.fit_ir_bssfp(signal.imag, times), FLIP,
                                               inversion_time=ti)
    assert np.all(np.abs(converted["T1"] / T1 - 1) < 0.01)
    assert np.all(np.abs(converted["M0"] / np.exp(-1.5e-3 / 0.1) - 1) < 0.01)  # T2 decay at TE


def flash_raw(ti: float = 0.0):
    sequence = phantom.SequenceSpec.for_type("IR-FLASH", repetitions=400, ti=ti)
    spec = phantom.PhantomSpec(image_size=24, noise=0.002, spokes=60, sequence=sequence)
    hard = sequence.sequence().with_hard_pulses()
    return phantom.make_phantom(
        spec, signal_fn=lambda t1, t2, b1: simulate(hard, Tissue.from_times(t1, t2, 1.0, b1)).signal)


@pytest.mark.parametrize("ti", [0.0, 0.1])
def test_fit_command_look_locker_on_a_hard_pulse_phantom(tmp_path, ti):
    """Multi-inversion IR-FLASH data (60 spokes per TR: streak-free frames) → gridding, coil
    combination, the fit: T1 within 1 % on the tube interiors, T2 NaN; also with the train
    starting TI = 0.1 s after the inversion (the file's TI)."""
    raw, truth = flash_raw(ti)
    io.write_native(tmp_path / "raw.h5", raw)
    assert main(["fit", "--model", "look-locker", str(tmp_path / "raw.h5"),
                 "-o", str(tmp_path / "maps.h5")]) == 0
    maps = io.read_maps(tmp_path / "maps.h5")
    inside = truth["interior"] > 0
    assert np.allclose(maps["T1"][inside], truth["T1"][inside], rtol=0.01)
    assert np.isnan(maps["T2"]).all()
    assert maps["attrs"]["model"] == "look-locker" and maps["attrs"]["units"]["A"] == "a.u."


def test_each_raw_model_refuses_the_other_sequence(tmp_path, capsys):
    raw, _ = flash_raw()
    io.write_native(tmp_path / "flash.h5", raw)
    assert main(["fit", "--model", "ir-bssfp-analytic", str(tmp_path / "flash.h5"),
                 "-o", str(tmp_path / "maps.h5")]) == 2
    errors = capsys.readouterr().err.strip().splitlines()
    assert len(errors) == 1 and errors[0].startswith("blochmap: error:")
    assert "--model ir-bssfp-analytic needs IR-bSSFP data, these are IR-FLASH" in errors[0]
    assert not (tmp_path / "maps.h5").exists()
