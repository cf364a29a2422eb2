"""Affine block propagators of the augmented state (solver/propagators.py).

References: the independent matrix exponentials of ``tests/helpers/exact.py`` (relaxation,
rotations, rastered shaped pulses), direct CVODE integration of the augmented state through the
same block, closed-form group properties (free precession over τ1 then τ2 is free precession
over τ1 + τ2; rotations about one axis add) and central finite differences of the propagators
themselves for the sensitivity blocks P_p, q_p.
"""
import numpy as np
import pytest
from helpers import exact

from blochmap.solver import bloch, propagators
from blochmap.solver.cvode import BlockField, BlockIntegrator
from blochmap.solver.parameters import Tissue
from blochmap.solver.pulses import PulseShape
from blochmap.solver.sequence import RFPulse

HZ = 2 * np.pi  #: rad/s per Hz
ONE = propagators.ONE
SIZE = propagators.SIZE
TIGHT = BlockIntegrator(rtol=1e-11, atol=1e-13)
#: (T1 [s], T2 [s], Δω [rad/s], B1) of the voxels
VOXELS = [(1.0, 0.1, 0.0, 1.0), (0.3, 0.02, 60 * HZ, 0.85), (2.0, 0.4, -25 * HZ, 1.2)]
SINC = PulseShape("sinc", 2e-3, 4.0)
FD_STEP = 1e-5  #: relative finite-difference step
GROUP_FIELDS = {bloch.GROUP_R1: "r1", bloch.GROUP_R2: "r2", bloch.GROUP_B1: "b1"}


def tissue_of(voxels) -> Tissue:
    t1, t2, off_resonance, b1 = np.array(voxels, float).T
    return Tissue.from_times(t1, t2, 1.0, b1, off_resonance)


def spins_of(voxels):
    return [exact.Isochromat.from_times(t1, t2, dw, b1) for t1, t2, dw, b1 in voxels]


def affine_part(t: np.ndarray, v: int) -> np.ndarray:
    """The 4 × 4 homogeneous map [[P, q], [0, 1]] of M for voxel v (exact.py's layout)."""
    out = np.eye(4)
    out[:3, :3] = t[0:3, 0:3, v]
    out[:3, 3] = t[0:3, ONE, v]
    return out


def perturbed(tissue: Tissue, field: str, factor: float) -> Tissue:
    values = {name: getattr(tissue, name) for name in ("r1", "r2", "m0", "b1", "off_resonance")}
    values[field] = values[field] * factor
    return Tissue(**values)


def assert_sensitivity_blocks_match_finite_differences(build, tissue, tolerance):
    """Rows of group p (P_p, q_p) against central differences of P, q in parameter p."""
    t = build(tissue)
    for group, field in GROUP_FIELDS.items():
        plus = build(perturbed(tissue, field, 1 + FD_STEP))
        minus = build(perturbed(tissue, field, 1 - FD_STEP))
        scale = 2 * FD_STEP * getattr(tissue, field)
        columns = [0, 1, 2, ONE]
        finite = (plus[0:3][:, columns] - minus[0:3][:, columns]) / scale
        analytic = t[3 * group: 3 * group + 3][:, columns]
        peak = max(np.max(np.abs(analytic)), 1e-3)  # B1 rows of relaxation are exactly 0
        error = np.max(np.abs(finite - analytic)) / peak
        assert error < tolerance, f"{field}: {error:.1e}"


def assert_documented_structure(t: np.ndarray) -> None:
    """T = [[P, 0, 0, 0, q], [P_p, P, …], …, [0, …, 1]]: zero upper blocks, equal diagonal."""
    p = t[0:3, 0:3]
    assert np.array_equal(t[ONE], np.eye(SIZE)[ONE][:, None].repeat(t.shape[2], axis=1))
    for group in range(1, bloch.N_GROUPS):
        rows = slice(3 * group, 3 * group + 3)
        assert np.array_equal(t[rows, rows], p)
        for other in range(1, bloch.N_GROUPS):
            if other != group:
                assert not np.any(t[rows, 3 * other: 3 * other + 3])
        assert not np.any(t[0:3, rows])


# --- closed forms -----------------------------------------------------------------------

def test_identity_propagator():
    t = propagators.identity(4)
    assert t.shape == (SIZE, SIZE, 4) and SIZE == 13 and ONE == 12
    assert all(np.array_equal(t[:, :, v], np.eye(SIZE)) for v in range(4))


def test_free_precession_matches_matrix_exponential():
    """[[P, q], [0, 1]] = expm(A·τ) of the Bloch matrix with relaxation and off-resonance."""
    tau = 0.037
    t = propagators.free_precession(tissue_of(VOXELS), tau)
    assert_documented_structure(t)
    for v, spin in enumerate(spins_of(VOXELS)):
        assert np.allclose(affine_part(t, v), exact.free_precession(spin, tau), rtol=0,
                           atol=1e-13)


def test_free_precession_sensitivities_match_finite_differences():
    """Closed-form P_p, q_p (p = R1, R2, B1) against central differences (h = 1e-5: error
    ~h² ≈ 1e-10 relative, well below 1e-7)."""
    assert_sensitivity_blocks_match_finite_differences(
        lambda tissue: propagators.free_precession(tissue, 0.037), tissue_of(VOXELS), 1e-7)


def test_free_precession_over_consecutive_intervals_adds_up():
    """τ1 then τ2 equals τ1 + τ2, sensitivity blocks included (exact semigroup property)."""
    tissue = tissue_of(VOXELS)
    split = propagators.compose(propagators.free_precession(tissue, 0.02),
                                propagators.free_precession(tissue, 0.013))
    assert np.allclose(split, propagators.free_precession(tissue, 0.033), rtol=0, atol=1e-14)


def test_zero_free_precession_is_the_identity():
    t = propagators.free_precession(tissue_of(VOXELS), 0.0)
    assert np.allclose(t, propagators.identity(len(VOXELS)), rtol=0, atol=0)


@pytest.mark.parametrize("phase", [0.0, np.radians(30.0), np.pi, np.radians(250.0)],
                         ids=["0deg", "30deg", "180deg", "250deg"])
def test_rotation_matches_exact_hard_pulse(phase):
    """Rotation by B1·α about (cos φ, sin φ, 0); no relaxation (q = 0), B1-scaled angle."""
    flip = np.radians(70.0)
    tissue = tissue_of(VOXELS)
    t = propagators.rotation(tissue, flip, phase)
    assert_documented_structure(t)
    for v, b1 in enumerate(tissue.b1):
        assert np.allclose(affine_part(t, v), exact.hard_pulse(flip, phase, b1), rtol=0,
                           atol=1e-13)
        m = t[0:3, 0:3, v] @ [0.0, 0.0, 1.0]
        assert exact.flip_angle_reached(m) == pytest.approx(flip * b1, abs=1e-13)
        r = t[0:3, 0:3, v]
        assert np.allclose(r.T @ r, np.eye(3), atol=1e-14) and np.linalg.det(r) == pytest.approx(1)


def test_rotation_sensitivities():
    """Only the B1 block is non-zero, −α·[n]_×·R, which equals central differences in B1."""
    t = propagators.rotation(tissue_of(VOXELS), np.radians(130.0), np.radians(40.0))
    assert not np.any(t[3:9, 0:3]) and not np.any(t[:, ONE][:12])
    assert_sensitivity_blocks_match_finite_differences(
        lambda tissue: propagators.rotation(tissue, np.radians(130.0), np.radians(40.0)),
        tissue_of(VOXELS), 1e-8)


def test_rotations_about_one_axis_add():
    tissue = tissue_of(VOXELS)
    phase = np.radians(15.0)
    two = propagators.compose(propagators.rotation(tissue, 0.4, phase),
                              propagators.rotation(tissue, 0.7, phase))
    one = propagators.rotation(tissue, 1.1, phase)
    assert np.allclose(two[0:3], one[0:3], rtol=0, atol=1e-14)
    # the B1 derivative of the composition follows the product rule (∂(R_a R_b) = ∂R_a R_b + ...)
    assert np.allclose(two[9:12], one[9:12], rtol=0, atol=1e-13)


def test_ideal_inversion_and_spoiler_act_on_every_group():
    """Inversion: (x, y, z) → (x, −y, −z); spoiler: (x, y, z) → (0, 0, z), for M and each S_p;
    both independent of the tissue and with no source term."""
    rng = np.random.default_rng(1)
    state = np.vstack([rng.standard_normal((bloch.STATE_SIZE, 3)), np.ones((1, 3))])
    for t, diagonal in ((propagators.ideal_inversion(3), [1.0, -1.0, -1.0]),
                        (propagators.spoiler(3), [0.0, 0.0, 1.0])):
        assert t.shape == (SIZE, SIZE, 3)
        out = propagators.apply(t, state)
        expected = state[:12].reshape(4, 3, 3) * np.array(diagonal)[None, :, None]
        assert np.array_equal(out[:12].reshape(4, 3, 3), expected)
        assert np.array_equal(out[ONE], np.ones(3))


# --- phase conjugation -----------------------------------------------------------------

def test_z_rotation_conjugate_of_a_rotation_is_the_rotation_at_that_phase():
    """Closed forms on both sides: R_z(φ)·T_0·R_z(−φ) = T_φ including the B1 block."""
    tissue = tissue_of(VOXELS)
    phase = np.radians(123.0)
    at_zero = propagators.rotation(tissue, 0.9, 0.0)
    assert np.allclose(propagators.z_rotation_conjugate(at_zero, phase),
                       propagators.rotation(tissue, 0.9, phase), rtol=0, atol=1e-14)
    assert propagators.z_rotation_conjugate(at_zero, 0.0) is at_zero


def test_z_rotation_conjugate_commutes_with_free_precession():
    """Relaxation and off-resonance commute with rotations about z (module docstring)."""
    t = propagators.free_precession(tissue_of(VOXELS), 0.01)
    assert np.allclose(propagators.z_rotation_conjugate(t, 0.7), t, rtol=0, atol=1e-15)


# --- shaped pulses (CVODE) ---------------------------------------------------------------

@pytest.fixture(scope="module")
def sinc_propagator():
    """Propagator of a 2 ms, 90° sinc pulse for VOXELS (tight tolerances)."""
    pulse = RFPulse(np.radians(90.0), 0.0, SINC)
    return propagators.shaped_pulse(tissue_of(VOXELS), pulse, TIGHT)


def test_shaped_pulse_matches_rastered_exact_pulse(sinc_propagator):
    """P and q against 2000 midpoint expm steps with relaxation during RF (both converged far
    below the 1e-6 used: the raster's error is ~1e-7 at 2000 steps, CVODE's ~1e-10)."""
    assert_documented_structure(sinc_propagator)
    envelope = exact.sinc_envelope(SINC.duration, SINC.bwtp, SINC.window)
    for v, spin in enumerate(spins_of(VOXELS)):
        reference = exact.shaped_pulse(spin, envelope, SINC.duration, np.radians(90.0), 0.0)
        assert np.allclose(affine_part(sinc_propagator, v), reference, rtol=0, atol=1e-6)


def assert_reproduces_direct_integration(propagator, voxels, flip, seed):
    """T·ŷ equals integrating the whole augmented state (M and arbitrary S_p, x components
    included) through the pulse with source weight 1: the propagator reproduces any state."""
    rng = np.random.default_rng(seed)
    tissue = tissue_of(voxels)
    n = tissue.size
    start = rng.standard_normal((bloch.STATE_SIZE, n))
    data = BlockField(tissue.r1, tissue.r2, tissue.b1, tissue.off_resonance, weight=1.0,
                      omega1=lambda t: SINC.amplitude_at(t, flip), phase=0.0,
                      shape=(bloch.N_GROUPS, 3, n))
    direct = TIGHT.integrate(data, start.reshape(data.shape), SINC.duration)
    through = propagators.apply(propagator, np.vstack([start, np.ones((1, n))]))
    assert np.max(np.abs(through[:12] - direct.reshape(12, n))) < 1e-9
    assert np.allclose(through[ONE], 1.0)


def test_shaped_pulse_propagator_equals_direct_integration(sinc_propagator):
    """Four integrated columns (VOXELS have off-resonance)."""
    assert_reproduces_direct_integration(sinc_propagator, VOXELS, np.radians(90.0), 2)


def test_shaped_pulse_sensitivities_match_finite_differences():
    """P_p, q_p from the CVODE sensitivities vs central differences of shaped_pulse (h = 1e-5:
    truncation ~1e-10, integration noise ~rtol/h ≈ 1e-6 relative: tolerance 1e-5)."""
    pulse = RFPulse(np.radians(90.0), 0.0, SINC)
    assert_sensitivity_blocks_match_finite_differences(
        lambda tissue: propagators.shaped_pulse(tissue, pulse, TIGHT), tissue_of(VOXELS), 1e-5)


def test_hard_rectangular_pulse_without_relaxation_is_the_rotation():
    """A 1 ms constant-amplitude pulse, on resonance, T1 = T2 = 1e6 s, equals the
    instantaneous rotation by B1·α (relaxation during 1 ms changes M by ~1e-9)."""
    tissue = Tissue.from_times(1e6, 1e6, 1.0, np.array([0.7, 1.0, 1.3]), 0.0)
    flip = np.radians(100.0)
    t = propagators.shaped_pulse(tissue, RFPulse(flip, 0.0, PulseShape("hard", 1e-3)), TIGHT)
    rotation = propagators.rotation(tissue, flip, 0.0)
    assert np.max(np.abs(t[0:3, 0:3] - rotation[0:3, 0:3])) < 1e-8
    assert np.max(np.abs(t[9:12, 0:3] - rotation[9:12, 0:3])) < 1e-8  # the B1 block too
    for v, b1 in enumerate(tissue.b1):
        m = t[0:3, 0:3, v] @ [0.0, 0.0, 1.0]
        assert exact.flip_angle_reached(m) == pytest.approx(flip * b1, abs=1e-8)


def test_shaped_pulse_at_a_phase_via_conjugation_matches_exact(sinc_propagator):
    """z_rotation_conjugate of the phase-0 pulse is the rastered exact pulse at phase φ."""
    phase = np.radians(200.0)
    envelope = exact.sinc_envelope(SINC.duration, SINC.bwtp, SINC.window)
    t = propagators.z_rotation_conjugate(sinc_propagator, phase)
    for v, spin in enumerate(spins_of(VOXELS)):
        reference = exact.shaped_pulse(spin, envelope, SINC.duration, np.radians(90.0), phase)
        assert np.allclose(affine_part(t, v), reference, rtol=0, atol=1e-6)


# --- composition --------------------------------------------------------------------------

def test_compose_is_applying_earlier_then_later(sinc_propagator):
    """apply(compose(B, A), ŷ) = apply(B, apply(A, ŷ)), and composition is associative."""
    rng = np.random.default_rng(3)
    n = len(VOXELS)
    tissue = tissue_of(VOXELS)
    a = propagators.rotation(tissue, 0.5, 0.3)
    b = propagators.free_precession(tissue, 0.004)
    state = np.vstack([rng.standard_normal((bloch.STATE_SIZE, n)), np.ones((1, n))])
    assert np.allclose(propagators.apply(propagators.compose(b, a), state),
                       propagators.apply(b, propagators.apply(a, state)), rtol=1e-13, atol=1e-14)
    left = propagators.compose(sinc_propagator, propagators.compose(b, a))
    right = propagators.compose(propagators.compose(sinc_propagator, b), a)
    assert np.allclose(left, right, rtol=1e-13, atol=1e-14)
    assert np.array_equal(propagators.compose(a, propagators.identity(n)), a)


def test_composed_block_sensitivities_match_finite_differences():
    """A TR segment (rotation, free precession, spoiler, rotation): the composed sensitivity
    blocks are the derivatives of the composed map (chain rule through the 13 × 13 algebra)."""
    def segment(tissue):
        blocks = [propagators.rotation(tissue, 0.8, 0.2), propagators.free_precession(tissue, 3e-3),
                  propagators.spoiler(tissue.size), propagators.rotation(tissue, 1.1, 2.0),
                  propagators.free_precession(tissue, 5e-3)]
        total = propagators.identity(tissue.size)
        for block in blocks:
            total = propagators.compose(block, total)
        return total

    t = segment(tissue_of(VOXELS))
    assert_documented_structure(t)
    assert_sensitivity_blocks_match_finite_differences(segment, tissue_of(VOXELS), 1e-7)


# --- the (y, z) plane form (no off-resonance) ----------------------------------------------

ON_RESONANCE = [(t1, t2, 0.0, b1) for t1, t2, _, b1 in VOXELS]


def test_plane_shaped_pulse_matches_rastered_exact_pulse():
    """Without off-resonance only the My, Mz and source columns are integrated (in the plane
    form); the Mx column is exp(−R2·T) exactly.  Against the independent expm raster."""
    flip = np.radians(90.0)
    propagator = propagators.shaped_pulse(tissue_of(ON_RESONANCE), RFPulse(flip, 0.0, SINC), TIGHT)
    assert_documented_structure(propagator)
    envelope = exact.sinc_envelope(SINC.duration, SINC.bwtp, SINC.window)
    for v, spin in enumerate(spins_of(ON_RESONANCE)):
        reference = exact.shaped_pulse(spin, envelope, SINC.duration, flip, 0.0)
        assert np.allclose(affine_part(propagator, v), reference, rtol=0, atol=1e-6)


def test_plane_shaped_pulse_reproduces_full_integration_of_any_state():
    """The plane-form propagator (three columns in the (y, z) plane, the x column exact) against
    CVODE through the full 12-component state."""
    flip = np.radians(70.0)
    propagator = propagators.shaped_pulse(tissue_of(ON_RESONANCE), RFPulse(flip, 0.0, SINC), TIGHT)
    assert_reproduces_direct_integration(propagator, ON_RESONANCE, flip, 5)


@pytest.mark.parametrize("phase", [0.0, np.pi])
def test_restricted_propagators_keep_the_plane_and_act_as_the_full_ones(phase):
    """A pulse along ±x without off-resonance maps Mx = 0 states to Mx = 0 states, so the
    9 × 9 plane form applied to the plane coordinates is the 13 × 13 map restricted."""
    rng = np.random.default_rng(6)
    tissue = tissue_of(ON_RESONANCE)
    full = propagators.z_rotation_conjugate(
        propagators.shaped_pulse(tissue, RFPulse(np.radians(50.0), 0.0, SINC), TIGHT), phase)
    full = propagators.compose(propagators.free_precession(tissue, 3e-3), full)
    state = np.zeros((SIZE, tissue.size))
    state[propagators.PLANE] = rng.standard_normal((len(propagators.PLANE), tissue.size))
    state[ONE] = 1.0
    after = propagators.apply(full, state)
    x_rows = [3 * group for group in range(bloch.N_GROUPS)]
    assert np.max(np.abs(after[x_rows])) < 1e-15
    plane = propagators.restrict_to_plane(full)
    assert plane.shape == (9, 9, tissue.size)
    np.testing.assert_allclose(propagators.apply(plane, state[propagators.PLANE]),
                               after[propagators.PLANE], rtol=0, atol=1e-14)
    assert propagators.along_x(phase) and not propagators.along_x(np.pi / 2)
