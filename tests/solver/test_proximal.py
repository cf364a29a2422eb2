"""Proximal operators of solver/proximal.py: joint l1-wavelet shrinkage and the box projection.

joint_wavelet_shrink(x, t) is documented as prox_{t·R}(x), R(x) = Σ_r sqrt(Σ_p |w_rp|²) over the
detail coefficients of an orthogonal wavelet with periodic extension, joint over the maps (and
their real and imaginary parts).  The checks: identity at t = 0, perfect reconstruction, the
coarse (approximation) part for large t (for Haar: block means), the prox's optimality and
non-expansiveness, one shrinkage factor per coefficient across the maps, and the symmetries of
a prox of a norm (positive scaling, a global phase).
"""
import numpy as np
import pytest
import pywt

from blochmap.solver.proximal import DEFAULT_WAVELET, joint_wavelet_shrink, project_box


def complex_maps(rng, *shape):
    return rng.standard_normal(shape) + 1j * rng.standard_normal(shape)


def channels(maps):
    """The real channels the shrinkage is joint over: real parts, then imaginary parts."""
    return np.concatenate([maps.real, maps.imag])


def detail_coefficients(maps, wavelet=DEFAULT_WAVELET, levels=None):
    """(2P, n_detail) detail coefficients of every real channel, from pywt directly."""
    rows = []
    for channel in channels(maps):
        coefficients = pywt.wavedec2(channel, wavelet, mode="periodization", level=levels)
        rows.append(np.concatenate([band.ravel() for level in coefficients[1:]
                                    for band in level]))
    return np.array(rows)


def joint_norm(maps, wavelet=DEFAULT_WAVELET, levels=None):
    """R(maps) = Σ_r sqrt(Σ_channels w_r²) over the detail coefficients."""
    return float(np.sum(np.sqrt(np.sum(detail_coefficients(maps, wavelet, levels) ** 2,
                                       axis=0))))


def test_zero_threshold_returns_an_equal_copy():
    rng = np.random.default_rng(1)
    maps = complex_maps(rng, 3, 16, 16)
    original = maps.copy()
    for threshold in (0.0, -1.0):
        out = joint_wavelet_shrink(maps, threshold)
        assert out is not maps and np.array_equal(out, maps)
    joint_wavelet_shrink(maps, 0.7)
    assert np.array_equal(maps, original)  # the input is never overwritten


@pytest.mark.parametrize("shape", [(16, 16), (16, 24), (32, 32), (17, 19)])
def test_a_vanishing_threshold_reconstructs_perfectly(shape):
    """The wavelet round trip alone (threshold > 0 takes the transform path) is the identity."""
    rng = np.random.default_rng(2)
    maps = complex_maps(rng, 2, *shape)
    out = joint_wavelet_shrink(maps, 1e-300)
    assert out.shape == maps.shape and np.iscomplexobj(out)
    np.testing.assert_allclose(out, maps, rtol=0, atol=1e-12)


def test_a_large_threshold_keeps_only_the_coarse_part_block_means_for_haar():
    """Haar, 2 levels: every detail coefficient vanishes and what remains is the mean of each
    4 × 4 block, for every map."""
    rng = np.random.default_rng(3)
    maps = complex_maps(rng, 2, 16, 12)
    out = joint_wavelet_shrink(maps, 1e6, wavelet="haar", levels=2)
    means = maps.reshape(2, 4, 4, 3, 4).mean(axis=(2, 4))
    expected = np.repeat(np.repeat(means, 4, axis=1), 4, axis=2)
    np.testing.assert_allclose(out, expected, rtol=0, atol=1e-12)


def test_the_coarse_part_is_never_shrunk():
    """Constant maps (approximation coefficients only) pass any threshold unchanged, and the
    mean of every map is kept."""
    rng = np.random.default_rng(4)
    constant = np.ones((2, 16, 16)) * np.array([2.0 - 1j, 0.5j])[:, None, None]
    np.testing.assert_allclose(joint_wavelet_shrink(constant, 50.0), constant, rtol=0,
                               atol=1e-12)
    maps = complex_maps(rng, 3, 16, 16)
    out = joint_wavelet_shrink(maps, 2.0)
    np.testing.assert_allclose(out.mean(axis=(1, 2)), maps.mean(axis=(1, 2)), rtol=0,
                               atol=1e-12)


@pytest.mark.parametrize("wavelet, levels", [(DEFAULT_WAVELET, None), ("haar", 3)])
def test_the_result_minimises_the_prox_objective(wavelet, levels):
    """z = prox_{tR}(x) minimises ½‖z − x‖² + t·R(z): no perturbation does better, and the
    value lies below that of x itself and of the shrunk-to-coarse maps."""
    rng = np.random.default_rng(5)
    maps = complex_maps(rng, 2, 16, 16)
    threshold = 0.8

    def objective(z):
        return 0.5 * np.linalg.norm(z - maps) ** 2 + threshold * joint_norm(z, wavelet, levels)
    out = joint_wavelet_shrink(maps, threshold, wavelet, levels)
    best = objective(out)
    assert best < objective(maps)
    assert best < objective(joint_wavelet_shrink(maps, 1e6, wavelet, levels))
    for scale in (1e-2, 1e-4):
        for _ in range(20):
            assert best <= objective(out + scale * complex_maps(rng, *maps.shape)) + 1e-12


def test_the_shrinkage_is_joint_one_factor_per_coefficient_across_maps_and_parts():
    """In the wavelet domain the output is max(1 − t/‖w_r‖, 0)·w_r with ‖w_r‖ over all maps and
    real/imaginary parts: a weak map beside a strong one survives, alone it would vanish."""
    rng = np.random.default_rng(6)
    strong = complex_maps(rng, 16, 16)
    weak = 0.05 * complex_maps(rng, 16, 16)
    maps = np.stack([strong, weak])
    threshold = 0.3
    before = detail_coefficients(maps)
    after = detail_coefficients(joint_wavelet_shrink(maps, threshold))
    magnitude = np.sqrt(np.sum(before ** 2, axis=0))
    factor = np.maximum(1 - threshold / magnitude, 0)
    np.testing.assert_allclose(after, factor * before, rtol=0, atol=1e-12)
    coarse = joint_wavelet_shrink(weak[None], 1e6)[0]
    alone = joint_wavelet_shrink(weak[None], threshold)[0]
    beside = joint_wavelet_shrink(maps, threshold)[1]
    assert np.linalg.norm(alone - coarse) < 1e-12 < np.linalg.norm(beside - coarse)


@pytest.mark.parametrize("shape", [(16, 16), (16, 24)])
def test_the_prox_is_non_expansive(shape):
    """‖prox(a) − prox(b)‖ ≤ ‖a − b‖ for random pairs and thresholds (even image sizes)."""
    rng = np.random.default_rng(7)
    for _ in range(30):
        a = complex_maps(rng, 3, *shape)
        b = a + rng.uniform(0.01, 2.0) * complex_maps(rng, 3, *shape)
        threshold = rng.uniform(0.05, 3.0)
        distance = np.linalg.norm(joint_wavelet_shrink(a, threshold)
                                  - joint_wavelet_shrink(b, threshold))
        assert distance <= np.linalg.norm(a - b) * (1 + 1e-12)


def test_scaling_and_a_global_phase_commute_with_the_prox():
    """R is a norm, invariant under a common phase of all maps: prox_{tR}(c·x) = c·prox_{(t/c)R}(x)
    for c > 0, and prox_{tR}(e^{iθ}x) = e^{iθ}·prox_{tR}(x)."""
    rng = np.random.default_rng(8)
    maps = complex_maps(rng, 2, 16, 16)
    np.testing.assert_allclose(joint_wavelet_shrink(3.0 * maps, 1.2),
                               3.0 * joint_wavelet_shrink(maps, 0.4), rtol=0, atol=1e-12)
    phase = np.exp(0.7j)
    np.testing.assert_allclose(joint_wavelet_shrink(phase * maps, 0.5),
                               phase * joint_wavelet_shrink(maps, 0.5), rtol=0, atol=1e-12)


@pytest.mark.xfail(reason="for odd image sizes pywt's periodization is not orthogonal (it pads "
                          "to an even length), so the shrinkage is not the exact prox the "
                          "module docstring promises: a large threshold is not idempotent and "
                          "does not keep the map's mean", strict=True)
def test_odd_image_sizes_keep_the_prox_exact():
    rng = np.random.default_rng(9)
    maps = complex_maps(rng, 2, 17, 19)
    coarse = joint_wavelet_shrink(maps, 1e6)
    np.testing.assert_allclose(joint_wavelet_shrink(coarse, 1e6), coarse, rtol=0, atol=1e-10)
    np.testing.assert_allclose(coarse.mean(axis=(1, 2)), maps.mean(axis=(1, 2)), rtol=0,
                               atol=1e-10)


def test_project_box_clips_the_real_part_and_drops_the_imaginary_part():
    values = np.array([-2.0 + 1j, 0.5 - 3j, 7.0 + 0j])
    out = project_box(values, 0.0, 1.0, real=True)
    assert out.dtype == values.dtype
    assert np.array_equal(out, np.array([0.0, 0.5, 1.0], complex))
    assert np.array_equal(values, np.array([-2.0 + 1j, 0.5 - 3j, 7.0 + 0j]))
    assert np.array_equal(project_box(values, 0.0, 1.0, real=False), values)
