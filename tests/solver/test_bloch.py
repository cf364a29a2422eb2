"""The pure Bloch right-hand side and its partial derivatives (solver/bloch.py).

References: the Bloch equations written out with ``np.cross`` (dM/dt = M × Ω − R2·(Mx, My, 0)
− R1·(0, 0, Mz − M0), thesis eq. "Bloch-Equation"), the independent homogeneous system matrix
of ``tests/helpers/exact.py``, and central finite differences.  The right-hand side is
bilinear in (M, p) and affine in the state, so its central differences are exact up to
rounding: tolerances here are a few thousand ulps, not discretisation errors.
"""
import numpy as np
import pytest
from helpers import exact

from blochmap.solver import bloch

K = 5  #: columns (voxels) per check
HZ = 2 * np.pi  #: rad/s per Hz
RF_FIELDS = {"rf-on": (300 * HZ, -120 * HZ), "rf-off": (0.0, 0.0)}  #: nominal (ux, uy) [rad/s]


def random_columns(rng, n=K):
    """Voxel parameters: R1 [1/s], R2 [1/s], relative B1, Δω [rad/s], all (n,)."""
    r1 = rng.uniform(0.3, 5.0, n)
    r2 = rng.uniform(5.0, 60.0, n)
    b1 = rng.uniform(0.7, 1.3, n)
    wz = rng.uniform(-200.0, 200.0, n) * HZ
    return r1, r2, b1, wz


def bloch_reference(m, r1, r2, b1, wz, ux, uy, m0=1.0):
    """dM/dt from the Bloch equations for M of shape (3, K), written with np.cross."""
    omega = np.stack(np.broadcast_arrays(b1 * ux, b1 * uy, wz))
    relaxation = np.stack([r2 * m[0], r2 * m[1], r1 * (m[2] - m0)])
    return np.cross(m, omega, axis=0) - relaxation


def rhs(y, r1, r2, b1, wz, ux, uy, w=1.0):
    """augmented_rhs into a fresh array pre-filled with NaN (so unwritten entries show up)."""
    out = np.full_like(y, np.nan)
    returned = bloch.augmented_rhs(y, out, r1, r2, b1, wz, ux, uy, w)
    assert returned is out
    return out


def test_state_layout_constants():
    """Groups (M, S_R1, S_R2, S_B1) at positions 0..3, 12 states per voxel."""
    assert (bloch.GROUP_M, bloch.GROUP_R1, bloch.GROUP_R2, bloch.GROUP_B1) == (0, 1, 2, 3)
    assert bloch.N_GROUPS == 4 and bloch.STATE_SIZE == 12


@pytest.mark.parametrize("rf", list(RF_FIELDS), ids=list(RF_FIELDS))
def test_cross_field_is_relaxation_and_rotation(rf):
    """J_M,f·m = m × Ω − R2·(mx, my, 0) − R1·(0, 0, mz): the Bloch equations without source."""
    rng = np.random.default_rng(1)
    r1, r2, b1, wz = random_columns(rng)
    ux, uy = RF_FIELDS[rf]
    m = rng.standard_normal((3, K))
    wx, wy = (b1 * ux, b1 * uy) if rf == "rf-on" else (None, None)
    out = bloch.cross_field(m, r1, r2, wx, wy, wz, np.full_like(m, np.nan))
    expected = bloch_reference(m, r1, r2, b1, wz, ux, uy, m0=0.0)
    assert np.allclose(out, expected, rtol=1e-13, atol=1e-9)


def test_cross_field_acts_on_every_leading_group():
    """A (4, 3, K) stack is the same as four separate (3, K) products."""
    rng = np.random.default_rng(2)
    r1, r2, b1, wz = random_columns(rng)
    wx, wy = b1 * 50.0, b1 * -80.0
    stack = rng.standard_normal((4, 3, K))
    together = bloch.cross_field(stack, r1, r2, wx, wy, wz, np.empty_like(stack))
    for group in range(4):
        alone = bloch.cross_field(stack[group], r1, r2, wx, wy, wz, np.empty((3, K)))
        assert np.array_equal(together[group], alone)


@pytest.mark.parametrize("rf", list(RF_FIELDS), ids=list(RF_FIELDS))
def test_magnetisation_rhs_is_the_bloch_equation(rf):
    """Group M of the augmented RHS (source weight 1) equals the Bloch equations with M0 = 1."""
    rng = np.random.default_rng(3)
    r1, r2, b1, wz = random_columns(rng)
    ux, uy = RF_FIELDS[rf]
    y = rng.standard_normal((4, 3, K))
    out = rhs(y, r1, r2, b1, wz, ux, uy)
    expected = bloch_reference(y[bloch.GROUP_M], r1, r2, b1, wz, ux, uy)
    assert np.allclose(out[bloch.GROUP_M], expected, rtol=1e-13, atol=1e-9)


def test_magnetisation_rhs_matches_exact_system_matrix():
    """Same sign conventions as the independent homogeneous matrix A of helpers/exact.py."""
    rng = np.random.default_rng(4)
    r1, r2, b1, wz = random_columns(rng)
    ux, uy = 250 * HZ, 90 * HZ
    y = np.zeros((4, 3, K))
    y[bloch.GROUP_M] = rng.standard_normal((3, K))
    out = rhs(y, r1, r2, b1, wz, ux, uy)
    for k in range(K):
        spin = exact.Isochromat(r1[k], r2[k], wz[k], b1[k])
        a = exact.bloch_matrix(spin, b1[k] * ux, b1[k] * uy)[0]
        expected = a @ np.append(y[bloch.GROUP_M, :, k], 1.0)
        assert np.allclose(out[bloch.GROUP_M, :, k], expected[:3], rtol=1e-13, atol=1e-9)


def test_hand_computed_terms():
    """Pure relaxation, precession sign and RF rotation sign on unit vectors (one voxel)."""
    one = np.ones(1)

    def m_rhs(m, r1=0.0, r2=0.0, wz=0.0, ux=0.0, uy=0.0):
        y = np.zeros((4, 3, 1))
        y[bloch.GROUP_M, :, 0] = m
        return rhs(y, r1 * one, r2 * one, one, wz * one, ux, uy)[bloch.GROUP_M, :, 0]

    assert np.allclose(m_rhs([0.0, 0.0, 1.0], r1=2.0, r2=9.0), 0.0)  # equilibrium is stationary
    assert np.allclose(m_rhs([0.0, 0.0, 0.0], r1=2.0), [0.0, 0.0, 2.0])  # Mz recovers at rate R1
    assert np.allclose(m_rhs([0.0, 0.0, -1.0], r1=2.0), [0.0, 0.0, 4.0])  # R1·(M0 − Mz)
    assert np.allclose(m_rhs([0.6, -0.8, 0.0], r2=10.0), [-6.0, 8.0, 0.0])  # −R2·Mxy
    # dM/dt = M × Ω with Ω = (0, 0, Δω): x → −y (precession clockwise seen from +z)
    assert np.allclose(m_rhs([1.0, 0.0, 0.0], wz=3.0), [0.0, -3.0, 0.0])
    # RF about +x tips +z towards +y; RF about +y tips +z towards −x
    assert np.allclose(m_rhs([0.0, 0.0, 1.0], r1=1.0, ux=5.0), [0.0, 5.0, 0.0])
    assert np.allclose(m_rhs([0.0, 0.0, 1.0], r1=1.0, uy=5.0), [-5.0, 0.0, 0.0])


@pytest.mark.parametrize("rf", list(RF_FIELDS), ids=list(RF_FIELDS))
def test_source_terms_are_partial_derivatives(rf):
    """With all sensitivities zero, group p of the RHS is ∂f/∂p of the M equation.

    Checked against central differences in R1, R2 and B1 (f is linear in each: exact to
    rounding) and against the documented closed forms.
    """
    rng = np.random.default_rng(5)
    r1, r2, b1, wz = random_columns(rng)
    ux, uy = RF_FIELDS[rf]
    y = np.zeros((4, 3, K))
    y[bloch.GROUP_M] = rng.standard_normal((3, K))
    m = y[bloch.GROUP_M]
    out = rhs(y, r1, r2, b1, wz, ux, uy)
    values = {"r1": r1, "r2": r2, "b1": b1}
    groups = {"r1": bloch.GROUP_R1, "r2": bloch.GROUP_R2, "b1": bloch.GROUP_B1}
    for name, group in groups.items():
        h = 1e-6 * values[name]
        plus = dict(values, **{name: values[name] + h})
        minus = dict(values, **{name: values[name] - h})
        difference = (bloch_reference(m, plus["r1"], plus["r2"], plus["b1"], wz, ux, uy)
                      - bloch_reference(m, minus["r1"], minus["r2"], minus["b1"], wz, ux, uy))
        assert np.allclose(out[group], difference / (2 * h), rtol=1e-6, atol=1e-6), name
    zero = np.zeros(K)
    assert np.allclose(out[bloch.GROUP_R1], [zero, zero, 1.0 - m[2]], atol=1e-14)
    assert np.allclose(out[bloch.GROUP_R2], [-m[0], -m[1], zero], atol=1e-14)
    b1_source = np.cross(m, np.stack(np.broadcast_arrays(ux, uy, 0.0 * wz)), axis=0)
    assert np.allclose(out[bloch.GROUP_B1], b1_source, rtol=1e-13, atol=1e-9)


@pytest.mark.parametrize("rf", list(RF_FIELDS), ids=list(RF_FIELDS))
def test_sensitivity_groups_obey_the_dsa_ode(rf):
    """Ṡ_p = J_M,f·S_p + ∂f/∂p for arbitrary S_p (thesis eq. DSA_ODE).

    The right-hand side of group p is the derivative d/dε f(M + ε·S_p, p + ε) at ε = 0; f is
    bilinear in (M, p), so the central difference in ε is exact up to rounding.
    """
    rng = np.random.default_rng(6)
    r1, r2, b1, wz = random_columns(rng)
    ux, uy = RF_FIELDS[rf]
    y = rng.standard_normal((4, 3, K))
    out = rhs(y, r1, r2, b1, wz, ux, uy)
    m = y[bloch.GROUP_M]
    h = 1e-5
    shifts = {bloch.GROUP_R1: (1, 0, 0), bloch.GROUP_R2: (0, 1, 0), bloch.GROUP_B1: (0, 0, 1)}
    for group, (d1, d2, db) in shifts.items():
        s = y[group]
        plus = bloch_reference(m + h * s, r1 + h * d1, r2 + h * d2, b1 + h * db, wz, ux, uy)
        minus = bloch_reference(m - h * s, r1 - h * d1, r2 - h * d2, b1 - h * db, wz, ux, uy)
        assert np.allclose(out[group], (plus - minus) / (2 * h), rtol=1e-7, atol=1e-6), group


@pytest.mark.parametrize("rf", list(RF_FIELDS), ids=list(RF_FIELDS))
def test_linear_part_is_the_jacobian_of_the_augmented_rhs(rf):
    """linear_part(v) = (f(y + h·v) − f(y − h·v))/(2h) for the affine augmented system."""
    rng = np.random.default_rng(7)
    r1, r2, b1, wz = random_columns(rng)
    ux, uy = RF_FIELDS[rf]
    y = rng.standard_normal((4, 3, K))
    v = rng.standard_normal((4, 3, K))
    h = 1e-4
    difference = (rhs(y + h * v, r1, r2, b1, wz, ux, uy)
                  - rhs(y - h * v, r1, r2, b1, wz, ux, uy)) / (2 * h)
    jv = bloch.linear_part(v, np.full_like(v, np.nan), r1, r2, b1, wz, ux, uy)
    assert np.allclose(jv, difference, rtol=1e-8, atol=1e-7)


@pytest.mark.parametrize("weight", [1.0, 0.0, "per-column"])
def test_rhs_is_linear_part_plus_weighted_source(weight):
    """f(y) = L·y + w·g with g the M0 = 1 source: R1 in Mz and 1 in S_R1,z (per-column w)."""
    rng = np.random.default_rng(8)
    r1, r2, b1, wz = random_columns(rng)
    w = rng.uniform(0.0, 2.0, K) if weight == "per-column" else weight
    y = rng.standard_normal((4, 3, K))
    source = rhs(y, r1, r2, b1, wz, 100.0, 40.0, w) - bloch.linear_part(
        y, np.empty_like(y), r1, r2, b1, wz, 100.0, 40.0)
    expected = np.zeros((4, 3, K))
    expected[bloch.GROUP_M, 2] = r1 * w
    expected[bloch.GROUP_R1, 2] = w
    assert np.allclose(source, expected, rtol=1e-12, atol=1e-12)


def test_inputs_are_not_modified():
    """Only ``out`` is written (STYLE habit 4)."""
    rng = np.random.default_rng(9)
    parameters = random_columns(rng)
    y = rng.standard_normal((4, 3, K))
    copies = [array.copy() for array in (y, *parameters)]
    rhs(y, *parameters, 70.0, 20.0)
    bloch.linear_part(y, np.empty_like(y), *parameters, 70.0, 20.0)
    for original, copy in zip((y, *parameters), copies):
        assert np.array_equal(original, copy)


@pytest.mark.parametrize("ux", [300 * HZ, -120 * HZ, 0.0])
@pytest.mark.parametrize("w", [1.0, None])
def test_plane_rhs_is_the_augmented_rhs_on_the_plane(ux, w):
    """With Δω = 0 and the RF along ±x, the (y, z) components of augmented_rhs for a state with
    every Mx = 0 are plane_rhs, and the x components stay zero (the plane is invariant)."""
    rng = np.random.default_rng(11)
    r1, r2, b1, _ = random_columns(rng)
    plane = rng.standard_normal((bloch.N_GROUPS, 2, K))
    y = np.zeros((bloch.N_GROUPS, 3, K))
    y[:, 1:] = plane
    full = np.full_like(y, np.nan)
    bloch.augmented_rhs(y, full, r1, r2, b1, np.zeros(K), ux, 0.0, w)
    out = np.full_like(plane, np.nan)
    assert bloch.plane_rhs(plane, out, r1, r2, b1, ux, w) is out
    np.testing.assert_allclose(out, full[:, 1:], rtol=1e-13, atol=1e-12)
    assert np.all(full[:, 0] == 0.0)
    linear = np.full_like(plane, np.nan)
    bloch.plane_linear_part(plane, linear, r1, r2, b1, ux)
    bloch.augmented_rhs(y, full, r1, r2, b1, np.zeros(K), ux, 0.0, None)
    np.testing.assert_allclose(linear, full[:, 1:], rtol=1e-13, atol=1e-12)
