"""Tests of service.phantom: analytic k-space, the Fourier convention, file layout, noise, truth."""

import os
from pathlib import Path

import numpy as np
import pytest

from blochmap.service import io
from blochmap.service.cli import main
from blochmap.service.errors import InputError
from blochmap.service.flip_angles import sine_flip_angles
from blochmap.service.phantom import (THESIS_T1, THESIS_T2, TRAJECTORIES, Background, CoilSeries, PhantomSpec,
                             SequenceSpec, disc_coil_kspace, disc_kspace, engine_signals, make_phantom,
                             pixel_coordinates)
from blochmap.service.phantom import exact_signals as phantom_exact_signals
from blochmap.solver import protocols
from blochmap.solver.fourier import NUFFT, CartesianFFT
from blochmap.solver.parameters import Tissue
from blochmap.solver.pulses import PulseShape
from blochmap.solver.simulate import simulate
from blochmap.solver.trajectory import aligned_angles, radial_trajectory, tiny_golden_angles
from helpers import exact

SHARED_DATA = Path(os.environ.get("BLOCHMAP_SHARED_DATA",
                                  Path(__file__).resolve().parents[3] / "shared" / "data"))
SHARED_TRUTH = SHARED_DATA / "tubes24-singleshot.truth.h5"


def small_spec(**changes) -> PhantomSpec:
    values = dict(image_size=16, n_coils=2, sequence=SequenceSpec(repetitions=12), noise=0.0)
    return PhantomSpec(**{**values, **changes})


def constant_signals(t1, t2, b1):
    """A stand-in for the Bloch simulation: signal t+1 at every TR for object t (12 TRs)."""
    return np.repeat(np.arange(1.0, t1.size + 1)[:, None], 12, axis=1).astype(complex)


def supersampled_dft(k, centre, radius, coils, image_size, factor=8):
    """Σ over a `factor`× finer grid of disc × coil · exp(−2πi k·x̃/N), sub-pixels weighing 1/factor²."""
    offsets = (np.arange(image_size * factor) + 0.5) / factor - 0.5 - image_size / 2
    y, x = np.meshgrid(offsets, offsets, indexing="ij")
    inside = np.hypot(x - centre[0], y - centre[1]) < radius
    xs, ys = x[inside], y[inside]
    coil = np.einsum("jn,jnp->jp", coils.coefficients, np.exp(2j * np.pi * (
        coils.frequencies[..., 0, None] * xs + coils.frequencies[..., 1, None] * ys) / image_size))
    kernel = np.exp(-2j * np.pi * (k[:, 0, None] * xs + k[:, 1, None] * ys) / image_size)
    return coil @ kernel.T / factor**2


def test_disc_area_at_the_k_space_centre_is_exact():
    assert disc_kspace(np.zeros(2), np.array([1.3, -2.1]), 3.3, 16) == pytest.approx(np.pi * 3.3**2, rel=1e-14)


def test_analytic_disc_times_coil_matches_a_supersampled_dft():
    n, centre, radius = 16, np.array([1.3, -2.1]), 3.3
    coils = CoilSeries.surface(3)
    k = radial_trajectory(np.array([0.3, 1.4, 2.6]), 2 * n, n).reshape(-1, 2)
    analytic = disc_coil_kspace(k, centre, radius, coils, n)
    brute = supersampled_dft(k, centre, radius, coils, n)
    error = np.linalg.norm(analytic - brute) / np.linalg.norm(analytic)
    centre_error = np.abs(analytic[:, n] - brute[:, n]) / np.abs(analytic[:, n])
    assert error < 0.01, error  # 8× supersampling: the edge sub-pixels cost 0.3 %
    assert centre_error.max() < 0.005, centre_error


def test_coil_images_are_the_fourier_series_at_pixel_centres():
    coils = CoilSeries.surface(4)
    x, y = pixel_coordinates(16)
    images = coils.images(16)
    position = np.array([x[3, 5], y[3, 5]])
    direct = sum(coefficient * np.exp(2j * np.pi * (frequency @ position) / 16)
                 for coefficient, frequency in zip(coils.coefficients[1], coils.frequencies[1]))
    assert images.shape == (4, 16, 16)
    assert images[1, 3, 5] == pytest.approx(direct)
    assert 0.4 < np.abs(images).min() and np.abs(images).max() < 1.6


def test_nufft_of_the_rasterised_truth_reproduces_the_analytic_data():
    """Documents the convention: same sign, orientation and centring; the remaining difference is
    the partial volume of the pixel edges (≈ 3 % in scale, ≈ 8 % residual at N = 24). The
    receiver follows the RF phase (receiver_phase "rf"): the data are the magnetisation times
    e^{−iφ_r}, which does not alternate from TR to TR."""
    spec = PhantomSpec(image_size=24, n_coils=3, trajectory="radial-single-shot",
                       sequence=SequenceSpec(repetitions=24), noise=0.0)
    raw, truth = make_phantom(spec)
    assert raw.protocol.receiver_phase == "rf"
    demodulated = truth["signals"] * np.exp(-1j * spec.sequence.sequence().receiver_phases())
    tubes = truth["label"][None] == np.arange(1, 10)[:, None, None]
    frames = np.einsum("tr,tyx->ryx", demodulated, tubes)[:, None] * truth["coils"][None]
    predicted = NUFFT(raw.trajectory, frames.shape)(frames)
    scale = np.vdot(predicted, raw.kspace) / np.vdot(predicted, predicted)
    residual = np.linalg.norm(raw.kspace - scale * predicted) / np.linalg.norm(raw.kspace)
    mirrored = NUFFT(raw.trajectory, frames.shape)(frames[..., ::-1, :])
    mirrored_residual = np.linalg.norm(raw.kspace - mirrored) / np.linalg.norm(raw.kspace)
    assert abs(scale - 1) < 0.06 and residual < 0.12, (scale, residual)
    assert mirrored_residual > 0.3  # an up-down flip (wrong orientation) is clearly worse


@pytest.mark.parametrize("trajectory", TRAJECTORIES)
def test_ismrmrd_file_reads_back_with_the_acquisition_layout(tmp_path, trajectory):
    spec = small_spec(trajectory=trajectory, noise=0.01)
    raw, _ = make_phantom(spec)
    io.write_ismrmrd(tmp_path / "phantom.ismrmrd.h5", raw)
    back = io.read_raw(tmp_path / "phantom.ismrmrd.h5")
    n, repetitions = 16, 12
    np.testing.assert_array_equal(back.kspace, raw.kspace)
    assert back.image_shape == (n, n) and back.fov == (0.2, 0.2) and back.protocol.n_repetitions == repetitions
    if trajectory == "radial-single-shot":
        assert back.kspace.shape == (repetitions, 2, 2 * n)
        np.testing.assert_array_equal(back.repetition, np.arange(repetitions))
        assert not back.inversion.any() and not back.spoke.any()
        expected = radial_trajectory(tiny_golden_angles(repetitions, 7), 2 * n, n)
        np.testing.assert_allclose(back.trajectory, expected, atol=1e-5)
        return
    np.testing.assert_array_equal(back.inversion, np.repeat(np.arange(n), repetitions))
    np.testing.assert_array_equal(back.repetition, np.tile(np.arange(repetitions), n))
    np.testing.assert_array_equal(back.spoke, back.inversion)
    assert sorted(back.spoke[back.repetition == 5]) == list(range(n))  # every TR sees every spoke/line
    if trajectory == "cartesian":
        assert back.protocol.trajectory_kind == "cartesian" and back.trajectory is None
        assert back.kspace.shape == (n * repetitions, 2, n)
        return
    assert back.kspace.shape == (n * repetitions, 2, 2 * n)
    expected = radial_trajectory(aligned_angles(n), 2 * n, n)[back.inversion]
    np.testing.assert_allclose(back.trajectory, expected, atol=1e-5)


@pytest.mark.parametrize("n", [16, 15])
def test_cartesian_lines_are_the_disc_transform_on_the_grid(n):
    """Line j and sample i at k = (i − ⌊n/2⌋, j − ⌊n/2⌋): whole cycles per FOV, the centre line
    and centre sample ⌊n/2⌋ at k = 0 as a scanner's (odd n too)."""
    spec = small_spec(image_size=n, trajectory="cartesian", n_coils=1, t1=(1.0,), t2=(0.1,))
    raw, _ = make_phantom(spec, signal_fn=lambda t1, t2, b1: np.ones((1, 12), complex))
    line = 3
    first = np.flatnonzero((raw.spoke == line) & (raw.repetition == 0))[0]
    k = np.stack([np.arange(n) - n // 2, np.full(n, line - n // 2)], axis=-1).astype(float)
    expected = disc_coil_kspace(k, [0.0, 0.0], 0.0174 * n / 0.2, spec.coils, n)
    np.testing.assert_allclose(raw.kspace[first], expected, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("n", [16, 15])
def test_cartesian_image_sits_on_the_pixel_grid_for_odd_sizes_too(n):
    """The zero-filled Cartesian image of the phantom has the phase of the coil at every disc
    pixel: no half-pixel shift, which shows as a phase ramp of −π/n per pixel (0.21 rad/px at
    n = 15, what an odd size gave while the operator put line j at k = j − n/2)."""
    spec = small_spec(image_size=n, trajectory="cartesian", n_coils=1, t1=(1.0,), t2=(0.1,),
                      tube_radius=0.06, tube_spacing=0.12)
    raw, _ = make_phantom(spec, signal_fn=lambda t1, t2, b1: np.ones((1, 12), complex))
    rows = np.flatnonzero(raw.repetition == 0)
    grid = np.zeros((n, n), complex)
    grid[raw.spoke[rows]] = raw.kspace[rows, 0]
    image = CartesianFFT((n, n)).H(grid) / n**2
    x, y = pixel_coordinates(n)
    inside = np.hypot(x, y) < 0.6 * 0.06 * n / 0.2
    phase = np.angle(image * np.conj(spec.coils.images(n)[0]))[inside]
    assert inside.sum() >= 9 and np.abs(phase).max() < 0.05, np.abs(phase).max()


def test_noise_has_the_requested_level_relative_to_the_data_rms():
    clean, _ = make_phantom(small_spec(noise=0.0), signal_fn=constant_signals)
    noisy, _ = make_phantom(small_spec(noise=0.05), np.random.default_rng(3), signal_fn=constant_signals)
    difference = noisy.kspace.astype(complex) - clean.kspace
    level = np.sqrt(np.mean(np.abs(difference) ** 2) / np.mean(np.abs(clean.kspace) ** 2))
    assert level == pytest.approx(0.05, rel=0.03)
    assert np.std(difference.real) == pytest.approx(np.std(difference.imag), rel=0.05)


def test_truth_holds_the_nine_thesis_tubes():
    raw, truth = make_phantom(small_spec(image_size=32), signal_fn=constant_signals)
    label, interior = truth["label"], truth["interior"]
    for tube in range(1, 10):
        assert np.all(truth["T1"][label == tube] == np.float32(THESIS_T1[tube - 1]))
        assert np.all(truth["T2"][label == tube] == np.float32(THESIS_T2[tube - 1]))
        assert 0 < (interior == tube).sum() < (label == tube).sum()
    assert np.all((truth["T1"] > 0) == (label > 0)) and np.all(truth["M0"][label > 0] == 1)
    assert np.all(label[interior > 0] == interior[interior > 0])
    assert label[8, 8] == 1 and label[16, 16] == 5 and label[24, 24] == 9  # row by row from the top left
    assert {name: truth[name].dtype.name for name in ("T1", "label", "coils", "signals")} == \
        {"T1": "float32", "label": "int16", "coils": "complex64", "signals": "complex128"}
    np.testing.assert_allclose(truth["coils"], small_spec().coils.images(32), rtol=1e-6)
    np.testing.assert_array_equal(truth["signals"], constant_signals(np.ones(9), None, None))
    assert np.all(truth["B1"] == 1)


@pytest.mark.skipif(not SHARED_TRUTH.exists(), reason="shared truth file not found")
def test_rasterisation_matches_the_shared_truth_at_n24():
    shared = io.read_truth(SHARED_TRUTH)
    _, truth = make_phantom(PhantomSpec(image_size=24, n_coils=3, sequence=SequenceSpec(repetitions=12)),
                            signal_fn=constant_signals)
    pairs = {"label": shared.label, "interior": shared.interior, "T1": shared.t1, "T2": shared.t2}
    for name, theirs in pairs.items():
        np.testing.assert_array_equal(truth[name], theirs, err_msg=name)


def test_default_signals_agree_with_an_independent_exact_propagator():
    sequence = SequenceSpec(repetitions=40)
    envelope = exact.sinc_envelope(sequence.rf_duration, sequence.bwtp, sequence.rf_window)

    def exact_signals(t1, t2, b1):
        return np.stack([exact.ir_bssfp(exact.Isochromat.from_times(a, b, b1=c), sequence.tr, sequence.te,
                                        sequence.flip_angle, sequence.repetitions, envelope, sequence.rf_duration,
                                        steps=400)
                         for a, b, c in zip(t1, t2, b1)])

    spec = small_spec(sequence=sequence, t1=THESIS_T1[::4], t2=THESIS_T2[::4], b1=lambda x, y: 1 + x)
    _, truth = make_phantom(spec, signal_fn=exact_signals)
    b1 = 1 + spec.tube_centres()[:, 0]
    engine = engine_signals(sequence)(np.array(spec.t1), np.array(spec.t2), b1)
    assert np.abs(truth["signals"] - engine).max() < 1e-5


def test_off_resonant_tubes_engine_exact_path_and_helper_agree_and_the_truth_has_b0():
    """Per-tube Δf: the engine, the phantom's exact path (its expm with Δω) and the test
    helper's expm agree, and the truth's B0 holds each tube's Δf [Hz] (0 outside)."""
    sequence = SequenceSpec(repetitions=40)
    offsets = (-30.0, 0.0, 45.0)
    spec = small_spec(sequence=sequence, t1=THESIS_T1[::4], t2=THESIS_T2[::4],
                      off_resonance=offsets)
    _, truth = make_phantom(spec, signal_fn=phantom_exact_signals(sequence, steps=400))
    envelope = exact.sinc_envelope(sequence.rf_duration, sequence.bwtp, sequence.rf_window)
    helper = np.stack([exact.ir_bssfp(exact.Isochromat.from_times(a, b, 2 * np.pi * f),
                                      sequence.tr, sequence.te, sequence.flip_angle,
                                      sequence.repetitions, envelope, sequence.rf_duration,
                                      steps=400)
                       for a, b, f in zip(spec.t1, spec.t2, offsets)])
    engine = engine_signals(sequence)(np.array(spec.t1), np.array(spec.t2), np.ones(3),
                                      2 * np.pi * np.array(offsets))
    assert np.abs(truth["signals"] - helper).max() < 1e-5
    assert np.abs(engine - helper).max() < 1e-5
    assert np.abs(helper[2] - engine_signals(sequence)(spec.t1[2:], spec.t2[2:], [1.0])[0]).max() > 1e-2
    for tube, offset in enumerate(offsets, start=1):
        assert np.all(truth["B0"][truth["label"] == tube] == offset)
    assert np.all(truth["B0"][truth["label"] == 0] == 0)


@pytest.mark.parametrize("option, expected", [("12.5", (12.5,) * 9), ("-20:20", tuple(range(-20, 21, 5))),
                                              ("1,2,3,4,5,6,7,8,9", tuple(range(1, 10)))])
def test_command_off_resonance_per_tube(tmp_path, option, expected):
    base = tmp_path / "tubes"
    assert main(["phantom", "-o", str(base), "--size", "16", "--coils", "2", "--repetitions", "10",
                 "--trajectory", "radial-single-shot", f"--off-resonance-hz={option}"]) == 0
    b0 = io.read_b0_map(f"{base}.truth.h5", (16, 16))
    label = io.read_truth(f"{base}.truth.h5").label
    assert [float(np.unique(b0[label == tube])[0]) for tube in range(1, 10)] == pytest.approx(expected)


def polar_quadrature(centre, radius, rings=120, angles=240):
    """Midpoint points (x̃, ỹ) [px] and area weights of a disc in polar coordinates."""
    r = (np.arange(rings) + 0.5) / rings * radius
    phi = (np.arange(angles) + 0.5) / angles * 2 * np.pi
    r, phi = np.meshgrid(r, phi)
    weights = r * (radius / rings) * (2 * np.pi / angles)
    return (centre[0] + r * np.cos(phi)).ravel(), (centre[1] + r * np.sin(phi)).ravel(), weights.ravel()


def b1_dependent_signals(t1, t2, b1):
    """A smooth, strongly B1-dependent stand-in for the Bloch simulation (12 TRs)."""
    n = np.arange(12)
    return (np.sin(b1[:, None] * (0.5 + 0.3 * n)) * np.exp(-n / (10 * t1[:, None]))
            * np.exp(1j * b1[:, None] * n)).astype(complex)


def test_disc_moments_equal_quadrature():
    """u^a v^b × disc × coil transforms (exact Bessel recurrence) against polar quadrature, in the
    disc's own frame and in a foreign one (the background's cut-outs)."""
    from blochmap.service.phantom import DiscMoments

    coils, centre, radius = CoilSeries.surface(2), np.array([3.3, -2.1]), 2.8
    x, y, w = polar_quadrature(centre, radius, 200, 300)
    k = np.array([[0.0, 0.0], [1.3, -0.7], [5.2, 3.1], [-12.0, 7.5]])
    coil = np.einsum("jn,jnp->jp", coils.coefficients, np.exp(2j * np.pi * (
        coils.frequencies[..., 0, None] * x + coils.frequencies[..., 1, None] * y) / 16))
    kernel = np.exp(-2j * np.pi * (k[:, 0, None] * x + k[:, 1, None] * y) / 16)
    powers = [(0, 0), (1, 0), (0, 1), (2, 1), (4, 4)]
    for frame in (None, (np.array([0.5, 1.0]), 9.0)):
        c, r = (centre, radius) if frame is None else frame
        moments = DiscMoments(k, coils, 16).spectra(centre, radius, powers, frame)
        for (a, b), analytic in zip(powers, moments):
            quadrature = (coil * ((x - c[0]) / r) ** a * ((y - c[1]) / r) ** b * w) @ kernel.T
            assert np.abs(analytic - quadrature).max() <= 1e-4 * np.abs(quadrature).max(), (a, b)
    np.testing.assert_allclose(DiscMoments(k, coils, 16).spectra(centre, radius, [(0, 0)])[0],
                               disc_coil_kspace(k, centre, radius, coils, 16), rtol=1e-13, atol=1e-13)


@pytest.mark.parametrize("background", [None, Background(radius=0.085, t1=1.2, t2=0.2)])
def test_b1_varies_within_each_disc_as_the_function_says(background):
    """A transmit field does not stop at a tube wall: with B1 = 1 + 2/m·x (+ a y term) the data
    equal Σ over every disc of M0·s(B1(x, y))·c(x)·exp(−2πi k·x) by polar quadrature, with s
    evaluated at each quadrature point (not one B1 per tube), and the truth B1 is the function
    at every pixel centre."""
    spec = small_spec(image_size=16, b1=lambda x, y: 1 + 2 * x - 1.5 * y ** 2, background=background,
                      t1=(0.8, 1.4), t2=(0.05, 0.2), tube_spacing=0.06)
    raw, truth = make_phantom(spec, signal_fn=b1_dependent_signals)
    pixel, coils = spec.fov / 16, spec.coils
    centres = list(spec.tube_centres() / pixel) + ([np.zeros(2)] if background else [])
    radii = [spec.tube_radius / pixel] * 2 + ([background.radius / pixel] if background else [])
    t1s = [0.8, 1.4] + ([1.2] if background else [])
    k = raw.trajectory[:3].reshape(-1, 2).astype(float)
    expected = 0
    for index, (centre, radius, t1) in enumerate(zip(centres, radii, t1s)):
        x, y, w = polar_quadrature(centre, radius)
        if index == 2:  # the background without the tubes
            w = w * np.all([np.hypot(x - c[0], y - c[1]) >= radii[0] for c in centres[:2]], axis=0)
        b1 = 1 + 2 * x * pixel - 1.5 * (y * pixel) ** 2
        s = b1_dependent_signals(np.full(b1.size, t1), None, b1)[:, :3]  # (points, TR 0…2)
        coil = np.einsum("jn,jnp->jp", coils.coefficients, np.exp(2j * np.pi * (
            coils.frequencies[..., 0, None] * x + coils.frequencies[..., 1, None] * y) / 16))
        kernel = np.exp(-2j * np.pi * (k[:, 0, None] * x + k[:, 1, None] * y) / 16).reshape(3, -1, x.size)
        expected = expected + np.einsum("jp,pr,rsp->rjs", coil * w, s, kernel)
    receiver = np.exp(-1j * spec.sequence.sequence().receiver_phases())[:3, None, None]
    data = raw.kspace[:3]  # radial-multi-inversion: TRs 0…2 of the first spoke
    assert np.all(raw.repetition[:3] == [0, 1, 2])
    # polar quadrature of the discs' edges limits the agreement (background: a ragged cut-out)
    tolerance = 1e-4 if background is None else 1e-3  # measured 1e-5, 2e-4; one B1 per disc 2.5e-2, 0.12
    assert np.abs(data - receiver * expected).max() <= tolerance * np.abs(expected).max()
    x, y = pixel_coordinates(16)
    np.testing.assert_allclose(truth["B1"], 1 + 2 * x * pixel - 1.5 * (y * pixel) ** 2, rtol=1e-6)
    centre_b1 = 1 + 2 * spec.tube_centres()[:, 0] - 1.5 * spec.tube_centres()[:, 1] ** 2
    np.testing.assert_allclose(truth["signals"][:2], b1_dependent_signals(np.array([0.8, 1.4]), None, centre_b1))


def test_a_uniform_b1_keeps_one_signal_per_tube():
    seen = {}

    def record(t1, t2, b1):
        seen["b1"] = b1
        return constant_signals(t1, t2, b1)

    make_phantom(small_spec(b1=lambda x, y: np.full(np.shape(x), 0.9)), signal_fn=record)
    np.testing.assert_array_equal(seen["b1"], np.full(9, 0.9))


def test_background_disc_surrounds_the_tubes_without_overlap():
    spec = small_spec(n_coils=1, t1=(1.0,) * 9, t2=(0.1,) * 9,
                      background=Background(radius=0.085, t1=1.0, t2=0.1))
    raw, truth = make_phantom(spec, signal_fn=lambda t1, t2, b1: np.ones((t1.size, 12), complex))
    radius = 0.085 * 16 / 0.2
    expected = disc_coil_kspace(raw.trajectory, [0.0, 0.0], radius, spec.coils, 16)[0]
    receiver = np.exp(-1j * spec.sequence.sequence().receiver_phases())[raw.repetition, None]
    np.testing.assert_allclose(raw.kspace[:, 0], receiver * expected, rtol=1e-4, atol=1e-4)
    assert truth["signals"].shape == (10, 12) and truth["label"].max() == 9
    outside_tubes = (truth["label"] == 0) & (truth["T1"] > 0)
    assert outside_tubes.any() and np.all(truth["interior"][outside_tubes] == 0)


@pytest.mark.parametrize("changes, words", [
    (dict(t1=(1.0, 2.0)), "one T2 per T1"),
    (dict(tube_spacing=0.02), "overlap"),
    (dict(tube_spacing=0.09), "outside the field of view"),
    (dict(trajectory="spiral"), "unknown trajectory"),
    (dict(trajectory="radial-single-shot", spokes=3), "one spoke per TR"),
    (dict(n_coils=3, coils=CoilSeries.surface(2)), "coil model has 2 coils"),
])
def test_bad_specs_raise_one_line_input_errors(changes, words):
    with pytest.raises(InputError, match=words) as error:
        small_spec(**changes)
    assert "\n" not in str(error.value)


def test_sequence_spec_is_validated_like_a_raw_protocol():
    with pytest.raises(InputError, match="longer than TR"):
        SequenceSpec(te=0.01)


def test_command_writes_raw_and_truth(tmp_path, capsys):
    base = tmp_path / "tubes"
    assert main(["phantom", "-o", str(base), "--size", "16", "--coils", "2", "--repetitions", "10",
                 "--format", "both", "--trajectory", "radial-single-shot"]) == 0
    for suffix in (".ismrmrd.h5", ".raw.h5"):
        raw = io.read_raw(f"{base}{suffix}")
        assert raw.kspace.shape == (10, 2, 32) and raw.protocol.flip_angle_deg == pytest.approx(45)
    truth = io.read_truth(f"{base}.truth.h5")
    assert truth.signals.shape == (9, 10) and truth.coils.shape == (2, 16, 16)
    assert sorted(np.unique(truth.t1[truth.label > 0])) == pytest.approx(sorted(THESIS_T1), rel=1e-6)
    assert "wrote" in capsys.readouterr().err
    assert main(["phantom", "-o", str(base), "--te", "0.01"]) == 2
    assert "longer than TR" in capsys.readouterr().err


def test_variable_flip_angles_reach_the_file_and_the_signals(tmp_path):
    """A sine flip-angle train: the ISMRMRD file carries the per-TR angles [deg], and the truth
    signals are the engine's for protocols.ir_bssfp with that array (not the constant angle)."""
    angles = sine_flip_angles(np.radians(45), np.radians(20), 5, 12)
    sequence = SequenceSpec(repetitions=12, flip_angles=angles)
    spec = small_spec(sequence=sequence, t1=(0.8, 1.4), t2=(0.05, 0.2), b1=lambda x, y: 1 + x)
    raw, truth = make_phantom(spec)
    io.write_ismrmrd(tmp_path / "vfa.ismrmrd.h5", raw)
    protocol = io.read_raw(tmp_path / "vfa.ismrmrd.h5").protocol
    assert protocol.variable_flip_angles and protocol.flip_angle_deg == 45
    np.testing.assert_allclose(protocol.flip_angles(), np.degrees(angles), rtol=1e-15)
    assert protocol == raw.protocol
    pulse = PulseShape("sinc", sequence.rf_duration, sequence.bwtp, sequence.rf_window)
    train = protocols.ir_bssfp(sequence.tr, sequence.te, np.asarray(angles), 12, pulse)
    b1 = 1 + spec.tube_centres()[1, 0]
    expected = simulate(train, Tissue.from_times([1.4], [0.2], 1.0, [b1])).signal[0]
    np.testing.assert_allclose(truth["signals"][1], expected, rtol=0, atol=1e-6)  # CVODE tolerance
    constant = simulate(SequenceSpec(repetitions=12).sequence(), Tissue.from_times([1.4], [0.2], 1.0, [b1]))
    assert np.abs(truth["signals"][1] - constant.signal[0]).max() > 0.01


def test_sine_schedule_and_its_validation():
    angles = sine_flip_angles(45.0, 10.0, 4, 5)
    np.testing.assert_allclose(angles, [45, 55, 45, 35, 45], atol=1e-12)
    assert angles[0] == 45.0
    with pytest.raises(InputError, match="positive period"):
        sine_flip_angles(45.0, 10.0, 0, 5)
    with pytest.raises(InputError, match="first per-TR flip angle"):
        SequenceSpec(repetitions=3, flip_angles=np.radians([40, 45, 50]))
    with pytest.raises(InputError, match="3 per-TR flip angles for 4 TRs"):
        SequenceSpec(repetitions=4, flip_angles=np.radians([45, 45, 50]))


def test_command_b1_gradient_and_fa_sine_hold(tmp_path, capsys):
    base = tmp_path / "b1"
    assert main(["phantom", "-o", str(base), "--size", "16", "--coils", "2", "--repetitions", "100",
                 "--trajectory", "radial-single-shot", "--fa-sine", "20,200", "--b1-gradient", "2"]) == 0
    truth = io.read_maps(f"{base}.truth.h5")
    x = (np.arange(16) - 8) * 0.2 / 16  # pixel centres [m]
    background = truth["label"] == 0
    np.testing.assert_allclose(truth["B1"][background], np.broadcast_to(1 + 2 * x, (16, 16))[background],
                               rtol=1e-6)
    assert "1 + 2/m * x" in str(truth["attrs"]["config"])
    assert len(set(io.read_raw(f"{base}.ismrmrd.h5").protocol.flip_angles())) == 2  # hold 50
    capsys.readouterr()
    assert main(["phantom", "-o", str(base), "--b1-gradient", "30"]) == 2
    assert "must stay within [0.1, 3]" in capsys.readouterr().err
    assert main(["phantom", "-o", str(base), "--fa-sine", "20,100,0"]) == 2
    assert "HOLD" in capsys.readouterr().err


def test_command_fa_sine(tmp_path, capsys):
    base = tmp_path / "vfa"
    assert main(["phantom", "-o", str(base), "--size", "16", "--coils", "2", "--repetitions", "10",
                 "--format", "both", "--trajectory", "radial-single-shot", "--fa", "40",
                 "--fa-sine", "15,4,1", "--b1-gradient", "2"]) == 0
    expected = 40 + 15 * np.sin(2 * np.pi * np.arange(10) / 4)
    for suffix in (".ismrmrd.h5", ".raw.h5"):
        np.testing.assert_allclose(io.read_raw(f"{base}{suffix}").protocol.flip_angles(), expected, rtol=1e-12)
    config = io.read_maps_attributes(f"{base}.truth.h5")["config"]
    np.testing.assert_allclose(np.degrees(config["sequence_flip_angles"]), expected, rtol=1e-12)
    capsys.readouterr()
    for option, words in (("50,4,1", "from -5 to 95 degrees"), ("15,0", "positive number of TRs"),
                          ("15", "AMPLITUDE,PERIOD"), ("-145,4,1", "between 0 and 180")):
        assert main(["phantom", "-o", str(base), "--repetitions", "10", f"--fa-sine={option}"]) == 2
        errors = capsys.readouterr().err.strip().splitlines()
        assert len(errors) == 1 and errors[0].startswith("blochmap: error: --fa-sine") and words in errors[0]


@pytest.mark.parametrize("options, words", [
    (["--slices", "0"], "--slices must lie in 1 … 256"), (["--slices", "70000"], "--slices must lie in 1 … 256"),
    (["--seed", "-1"], "--seed must be a whole number >= 0"),
    (["--t1", "800,1200", "--t2", "0.05,0.1"], "--t1 1200 looks like milliseconds"),
    (["--t1", "0.8,1.2", "--t2", "50,100"], "--t2 100 looks like milliseconds"),
    (["--off-resonance-hz", "1,2"], "give one finite off-resonance [Hz] per tube (9)"),
    (["--off-resonance-hz", "ten"], "--off-resonance-hz 'ten': give Hz as one number")])
def test_command_refuses_bad_counts_seeds_and_milliseconds(tmp_path, capsys, options, words):
    base = tmp_path / "tubes"
    assert main(["phantom", "-o", str(base), "--size", "16", "--repetitions", "10", *options]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("blochmap: error:") and words in lines[0]
    assert not list(tmp_path.iterdir())


@pytest.mark.parametrize("command, words", [
    (["simulate", "--t1", "500:2000:4", "-o", "{out}"], "--t1 2000 looks like milliseconds"),
    (["simulate", "--t2", "100", "-o", "{out}"], "--t2 100 looks like milliseconds"),
    (["crb", "--t1", "819,1131", "--t2", "0.054,0.131"], "--t1 1131 looks like milliseconds"),
    (["crb", "--t1", "0.8", "--t2", "54"], "--t2 54 looks like milliseconds")])
def test_every_command_refuses_relaxation_times_in_milliseconds(tmp_path, capsys, command, words):
    """simulate and crb had run T1s of hundreds of seconds that phantom, analyze and fit refuse."""
    arguments = [part.format(out=tmp_path / "s.h5") for part in command]
    assert main(arguments) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("blochmap: error:") and words in lines[0]
    assert not list(tmp_path.iterdir())


def test_unit_mistakes_in_sequence_options_are_warned_of(tmp_path, capsys):
    """A TR in milliseconds or a flip angle in radians: phantom and simulate say so, then run."""
    assert main(["phantom", "-o", str(tmp_path / "p"), "--size", "16", "--repetitions", "10",
                 "--tr", "4.5", "--te", "2.25"]) == 0
    assert "phantom: warning: TR 4.5 s is long" in capsys.readouterr().err
    assert main(["phantom", "-o", str(tmp_path / "q"), "--size", "16", "--repetitions", "10",
                 "--fa", "0.785"]) == 0
    assert "flip angle 0.785° is tiny" in capsys.readouterr().err
    assert main(["simulate", "--fa", "0.785", "--repetitions", "10", "-o",
                 str(tmp_path / "s.h5")]) == 0
    assert "--fa 0.785° is tiny; flip angles are in degrees" in capsys.readouterr().err
