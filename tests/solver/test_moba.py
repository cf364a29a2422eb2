"""Operators of the Bloch model-based reconstruction: adjoint, derivative, normal, solvers."""
import numpy as np
import pytest
from scipy import ndimage

from helpers.moba_problem import COILS, N, rescaled, small_problem

from blochmap.solver.checks import adjoint_mismatch, derivative_mismatch
from blochmap.solver.bloch_model import FrameSensitivities
from blochmap.solver.moba import MobaProblem, PointwiseDerivative, RegularizationSettings, hermitian_part
from blochmap.solver.operators import LinearOperator
from blochmap.solver.optimize import Fista, IrgnmSettings, conjugate_gradient, irgnm, largest_eigenvalue
from blochmap.solver.parameters import Param
from blochmap.solver.proximal import joint_wavelet_shrink

_problem = small_problem


@pytest.mark.parametrize("estimate_b1", [False, True])
def test_derivative_adjoint_and_normal(estimate_b1):
    rng = np.random.default_rng(1)
    problem, x = _problem(rng, estimate_b1)
    _, derivative = problem.operator().linearize(x)
    assert adjoint_mismatch(derivative, rng) < 1e-10
    v = rng.standard_normal(x.shape) + 1j * rng.standard_normal(x.shape)
    normal = derivative.normal()(v)
    explicit = derivative.adjoint(derivative(v))
    assert np.linalg.norm(normal - explicit) / np.linalg.norm(explicit) < 1e-6


@pytest.mark.parametrize("estimate_b1", [False, True])
def test_derivative_matches_finite_differences(estimate_b1):
    """The real model (MobaOperator: Bloch simulation, M0, coils, Fourier) against central
    differences, one unknown row at a time, with the generic check of solver/checks.py."""
    rng = np.random.default_rng(2)
    problem, x = _problem(rng, estimate_b1)
    operator = problem.operator()
    n_maps = problem.layout.size
    for row in range(problem.shape[0]):
        direction = np.zeros(x.shape, complex)
        direction[row] = rng.standard_normal((N, N)) * 0.01
        if row >= n_maps or problem.layout.maps[row] == Param.M0:
            direction[row] = direction[row] * (1 + 1j)
        elif problem.layout.maps[row] == Param.B1:  # smooth B1: coefficients of a real map
            direction[row] = hermitian_part(direction[row] * (1 + 1j))
        assert derivative_mismatch(operator, x, direction, eps=1e-4) < 1e-4, row


def test_the_operator_is_pure():
    """forward/linearize keep nothing: a Jacobian taken before another linearization still
    gives its own values, and a later change of the problem's scaling does not reach an
    operator made before it."""
    rng = np.random.default_rng(5)
    problem, x = _problem(rng)
    operator = problem.operator()
    value, derivative = operator.linearize(x)
    v = rng.standard_normal(x.shape) + 1j * rng.standard_normal(x.shape)
    before = derivative(v)
    operator.linearize(1.1 * x)
    problem.scales = problem.scales * 2
    assert np.array_equal(derivative(v), before)
    assert np.array_equal(operator.forward(x), value)


def test_automatic_scaling_balances_columns():
    rng = np.random.default_rng(3)
    problem, x = _problem(rng)
    pointwise = problem.operator().linearize(x)[1].pointwise
    norms = pointwise.products.column_norms(np.abs(pointwise.m0) ** 2)
    scaled = norms * problem.scales[[problem.layout.row(p) for p in problem.layout.ode_parameters]]
    m0_norm = np.linalg.norm(pointwise.signal) * problem.scales[problem.layout.row(Param.M0)]
    np.testing.assert_allclose(scaled, m0_norm, rtol=1e-12)


def test_rescaling_keeps_physical_maps():
    rng = np.random.default_rng(4)
    problem, x = _problem(rng)
    before = problem.physical_maps(x)
    problem.scales = problem.scales * np.array([2.0, 0.5, 1.0])
    x_new = rescaled(problem, x * np.array([0.5, 2.0, 1.0] + [1.0] * COILS)[:, None, None])
    after = problem.physical_maps(x_new)
    for param in (Param.R1, Param.R2, Param.M0):
        np.testing.assert_allclose(after[param], before[param], rtol=1e-12)


def test_prox_projects_bounds_and_realness():
    rng = np.random.default_rng(5)
    problem, x = _problem(rng)
    z = x.copy()
    z[0] = -5 + 3j
    out = problem.prox(z, 1.0, 0.1)
    r1 = out[0] * problem.scales[0]
    assert np.all(r1.imag == 0) and np.allclose(r1.real, 1 / 20.0)


def test_joint_wavelet_shrink_is_a_prox():
    rng = np.random.default_rng(6)
    maps = rng.standard_normal((3, 16, 16)) + 1j * rng.standard_normal((3, 16, 16))
    assert np.allclose(joint_wavelet_shrink(maps, 0.0), maps)
    smooth = np.ones((2, 16, 16), complex)
    assert np.allclose(joint_wavelet_shrink(smooth, 10.0), smooth)  # approximation untouched
    shrunk = joint_wavelet_shrink(maps, 0.5)
    assert np.linalg.norm(shrunk) < np.linalg.norm(maps)
    # firm non-expansiveness of a prox: |P(a) − P(b)| ≤ |a − b|
    other = maps + 0.1 * rng.standard_normal(maps.shape)
    assert (np.linalg.norm(joint_wavelet_shrink(other, 0.5) - shrunk)
            <= np.linalg.norm(other - maps) + 1e-12)


class _Matrix(LinearOperator):
    def __init__(self, matrix):
        super().__init__(matrix.shape[1], matrix.shape[0])
        self.matrix = matrix

    def _apply(self, x):
        return self.matrix @ x

    def _adjoint(self, y):
        return self.matrix.conj().T @ y


def test_fista_and_cg_solve_a_least_squares_problem():
    rng = np.random.default_rng(7)
    matrix = rng.standard_normal((30, 10))
    b = rng.standard_normal(30)
    exact = np.linalg.lstsq(matrix, b, rcond=None)[0]
    operator = _Matrix(matrix)
    normal = operator.normal()
    lipschitz = largest_eigenvalue(normal, (10,), 100, rng) * 1.01
    assert lipschitz == pytest.approx(np.linalg.norm(matrix, 2) ** 2, rel=0.02)
    fista = Fista(lambda z: normal(z) - operator.adjoint(b), lambda z, step: z,
                  np.zeros(10), 1 / lipschitz)
    for _ in range(2000):
        fista.update()
    assert np.allclose(fista.z.real, exact, atol=1e-6)
    solution = conjugate_gradient(normal, operator.adjoint(b).astype(complex), 50)
    assert np.allclose(solution.real, exact, atol=1e-8)


def test_smooth_b1_is_real_and_smooth():
    rng = np.random.default_rng(8)
    problem, x = _problem(rng, estimate_b1=True)
    z = problem.prox(x + 0.3 * (rng.standard_normal(x.shape) + 1j * rng.standard_normal(x.shape)),
                     1.0, 0.0)
    b1 = problem.physical_maps(z)[Param.B1]
    assert np.abs(b1.imag).max() < 1e-12
    # Sobolev weighting: high spatial frequencies of B1 are strongly damped
    spectrum = np.abs(np.fft.fftshift(np.fft.fft2(b1.real - b1.real.mean())))
    centre = N // 2
    assert spectrum[centre, 0] < 0.05 * spectrum[centre - 1:centre + 2, centre - 1:centre + 2].max()


def test_high_frequency_penalty_is_the_gradient_of_a_psd_quadratic():
    """μ HᴴH acts on the R1/R2 rows only, is Hermitian and positive semidefinite, is the
    gradient of μ/2 Σ‖H x̃_p‖² (finite differences), leaves constants free and damps the
    checkerboard (the k-space corner, weight 16) most."""
    from blochmap.solver.moba import high_frequency_weights

    rng = np.random.default_rng(7)
    problem, x = _problem(rng)
    assert problem.penalty is None  # switched off by default in the solver API
    problem = MobaProblem(problem.bloch, problem.fourier, problem.data, problem.support,
                          problem.coil_weighting, problem.layout,
                          {p: problem.initial[p] for p in problem.layout.maps},
                          RegularizationSettings(smoothing=0.3), fourier_scale=0.1)
    u, v = (rng.standard_normal(x.shape) + 1j * rng.standard_normal(x.shape) for _ in range(2))
    pu, pv = problem.penalty(u), problem.penalty(v)
    assert not np.any(pu[problem.layout.row(Param.M0)]) and not np.any(pu[3:])
    assert abs(np.vdot(v, pu) - np.vdot(pv, u)) < 1e-12 * abs(np.vdot(v, pu))
    assert np.vdot(u, pu).real > 0

    def energy(z):
        rows = z[:2]
        return 0.5 * 0.3 * np.sum(high_frequency_weights((N, N))
                                  * np.abs(np.fft.fft2(rows, norm="ortho")) ** 2)

    eps = 1e-6
    numeric = (energy(x + eps * v) - energy(x - eps * v)) / (2 * eps)
    assert abs(numeric - np.vdot(v, problem.penalty(x)).real) < 1e-6 * abs(numeric)
    constant = np.zeros(x.shape, complex)
    constant[:2] = 1.0
    assert np.linalg.norm(problem.penalty(constant)) < 1e-12
    checkerboard = np.zeros(x.shape, complex)
    checkerboard[0] = (-1.0) ** np.add.outer(np.arange(N), np.arange(N))
    assert np.allclose(problem.penalty(checkerboard)[0], 0.3 * 16 * checkerboard[0])
    assert problem.penalty_norm == pytest.approx(0.3 * 16)


def _penalised_problem(problem, **settings):
    return MobaProblem(problem.bloch, problem.fourier, problem.data, problem.support,
                       problem.coil_weighting, problem.layout,
                       {p: problem.initial[p] for p in problem.layout.maps},
                       RegularizationSettings(**settings), fourier_scale=0.1)


def test_edge_preserving_penalty_frees_edges_not_outliers():
    """edge_threshold δ > 0: at each Gauss–Newton step the pixel weights of the penalty become
    1/√(1 + |H g|²/δ²), g the 3×3 median of the map.  A disc's rim (a true edge) loses most
    of its weight, a flat region and an isolated outlier pixel (no edge in the median) keep
    weight ≈ 1; the weighted penalty Hᴴ W H stays Hermitian and positive semidefinite, its
    norm bounded by μ·16, and δ = 0 is the plain quadratic penalty."""
    rng = np.random.default_rng(3)
    problem, x = _problem(rng)
    problem = _penalised_problem(problem, smoothing=0.3, edge_threshold=0.01)
    yy, xx = np.mgrid[:N, :N]
    disc = (yy - 6) ** 2 + (xx - 6) ** 2 <= 6.3
    x = problem.initial_guess()
    x[0] = np.where(disc, 2.0, 1.0) * x[0]  # an R1 disc in a flat R1 map
    x[0, 1, 1] *= 1.5  # an isolated outlier, far from the disc
    problem.support = np.ones((N, N), bool)
    problem._reweight_penalty(x)
    weights = problem._penalty_pixels[0]
    rim = disc & ~ndimage.binary_erosion(disc)
    assert weights[rim].max() < 0.5
    assert weights[1, 1] > 0.9 and weights[0, 0] > 0.95
    assert np.allclose(problem._penalty_pixels[1], 1.0)  # R2 is flat
    u, v = (rng.standard_normal(x.shape) + 1j * rng.standard_normal(x.shape) for _ in range(2))
    pu, pv = problem.penalty(u), problem.penalty(v)
    assert abs(np.vdot(v, pu) - np.vdot(pv, u)) < 1e-12 * abs(np.vdot(v, pu))
    assert np.vdot(u, pu).real > 0
    assert problem.penalty_norm <= 0.3 * 16 + 1e-12
    plain = _penalised_problem(problem, smoothing=0.3)
    plain._reweight_penalty(x)
    assert np.array_equal(plain._penalty_pixels, np.ones_like(plain._penalty_pixels))


@pytest.mark.parametrize("refine_step, steps, refined", [(1, 2, True), (2, 2, True),
                                                          (3, 2, False)])
def test_support_refinement_at_its_step_even_after_the_last(refine_step, steps, refined):
    """The support is refined at Gauss–Newton step refine_step, also when that is the step
    after the last (refine_step = steps: the maps handed out use the refined support, as
    before the operator redesign), once, and never later."""
    rng = np.random.default_rng(8)
    problem, x = _problem(rng)
    problem.support_refinement = (refine_step, 0.3)
    calls = []
    original = problem.refine_support
    problem.refine_support = lambda x, threshold: calls.append(threshold) or original(x, threshold)
    irgnm(problem, x, IrgnmSettings(steps=steps, first_inner=2, inner_solver="cg"), rng)
    assert calls == ([0.3] if refined else [])


def test_the_support_forecast_is_what_the_refinement_then_keeps():
    """support_forecast(x, step): the refinement's step and the support it would keep at x
    while it is still to come after ``step`` began (what the ETA costs the later steps on),
    the same mask refine_support then keeps at that x; None from the refinement's step on,
    and without a refinement; irgnm hands on_linearized the x of each step."""
    rng = np.random.default_rng(8)
    problem, x = _problem(rng)
    assert problem.support_forecast(x, 0) is None
    problem.support_refinement = (2, 0.3)
    x = x.copy()
    x[problem.layout.row(Param.M0)] *= np.linspace(0.05, 1, x.shape[-1])  # a weak edge to drop
    step, forecast = problem.support_forecast(x, 1)
    before = problem.support.copy()
    assert step == 2 and forecast.sum() < before.sum() and not (forecast & ~before).any()
    problem.refine(x, 1)
    assert np.array_equal(problem.support, before)
    problem.refine(x, 2)
    assert np.array_equal(problem.support, forecast)
    assert problem.support_forecast(x, 2) is None and problem.support_forecast(x, 3) is None

    seen = []
    problem, x = _problem(rng)
    irgnm(problem, x, IrgnmSettings(steps=2, first_inner=2, inner_solver="cg"), rng,
          on_linearized=lambda step, J, x: seen.append((step, x.shape)))
    assert seen == [(0, x.shape), (1, x.shape)]


def test_the_refinement_keeps_weak_voxels_that_the_gridded_image_shows():
    """Below the refinement's threshold t, down to t/3, a voxel stays where the gridded image
    (``support_evidence``) shows signal above EVIDENCE_LEVEL: a weak tube (M0 0.15 beside 1) had been
    dropped whole, while blurred voxels the gridded image does not show still go."""
    from blochmap.solver.coils import root_sum_of_squares
    from blochmap.solver.moba import EVIDENCE_LEVEL, WEAK_FRACTION

    rng = np.random.default_rng(8)
    problem, x = _problem(rng)
    x = x.copy()
    m0 = problem.layout.row(Param.M0)
    ny, nx = x.shape[1:]
    x[m0] = 1.0
    x[m0, :, nx // 2:] = 0.2  # the right half at 0.2 of the left: below t = 0.3, above t/3
    shown = np.zeros((ny, nx))
    shown[: ny // 2] = 2 * EVIDENCE_LEVEL  # the gridded image shows the top rows only
    magnitude = np.abs(x[m0]) * root_sum_of_squares(problem.coils(x), 0)
    weak = magnitude < 0.3 * np.percentile(magnitude[problem.support], 99)
    assert weak[:, nx // 2 + 1:].all() and not weak[:, : nx // 2].any()  # the set-up holds
    problem.support_refinement = (1, 0.3)
    without = problem.refined_support(x, 0.3)
    problem.support_evidence = shown
    with_evidence = problem.refined_support(x, 0.3)
    assert not (without & weak)[:, nx // 2 + 1:].any()  # dropped by t alone (but the rim)
    kept = with_evidence & weak & problem.support
    assert kept[: ny // 2 - 1, nx // 2 + 1:][problem.support[: ny // 2 - 1, nx // 2 + 1:]].all()
    assert not kept[ny // 2 + 1:, nx // 2 + 1:].any()  # not shown: dropped as before
    x[m0, :, nx // 2:] = 0.05  # below t/3 (WEAK_FRACTION): dropped even where shown
    assert 0.05 < WEAK_FRACTION * 0.3 * 0.9
    faint = problem.refined_support(x, 0.3)
    assert not faint[: ny // 2 - 1, nx // 2 + 1:].any()


def test_the_support_forecast_with_a_voxel_count_is_a_level_set_of_the_same_image():
    """support_forecast(x, step, voxels): the same rule with its threshold raised until at most
    ``voxels`` are kept: nested in the plain forecast, within the count and close to it, the
    brightest voxels kept; a count above the plain forecast's changes nothing."""
    rng = np.random.default_rng(8)
    problem, x = _problem(rng)
    problem.support_refinement = (3, 0.3)
    x = x.copy()
    x[problem.layout.row(Param.M0)] *= np.linspace(0.05, 1, x.shape[-1])  # dimmer to the left
    _, plain = problem.support_forecast(x, 1)
    assert problem.support_forecast(x, 1, int(plain.sum()) + 10)[1].tolist() == plain.tolist()
    target = int(plain.sum()) // 3
    step, fewer = problem.support_forecast(x, 1, target)
    assert step == 3 and not (fewer & ~plain).any()
    assert 0.7 * target <= fewer.sum() <= target
    columns = np.flatnonzero(fewer.any(axis=0))
    assert columns.min() > np.flatnonzero(plain.any(axis=0)).min()  # the dim side went first


@pytest.mark.parametrize("dtypes", [
    (complex, complex, complex, complex), (np.complex64,) * 4,
    (np.complex64, np.complex64, complex, complex), (complex, np.complex64, complex, np.complex64)],
    ids=["double", "single", "single maps, double directions", "double maps, single coils"])
def test_pointwise_derivative_matches_its_formulas_bit_for_bit(dtypes):
    """D and Dᴴ (flat support indices, cached conjugates, one product buffer) give the plain
    formulas' values and dtypes exactly, mixed precision included (a block without frames:
    tests/workers/test_empty_frame_block.py)."""
    maps, coils_dtype, directions, residual = dtypes
    rng = np.random.default_rng(3)

    def values(*shape, dtype=complex):
        return (rng.standard_normal(shape) + 1j * rng.standard_normal(shape)).astype(dtype)
    frames, n_coils, ny, nx, n_params = 5, 3, 6, 7, 2
    support = rng.random((ny, nx)) > 0.4
    v = int(support.sum())
    signal, m0 = values(frames, v, dtype=maps), values(v, dtype=maps)
    coils, sensitivity = values(n_coils, ny, nx, dtype=coils_dtype), values(n_params, frames, v,
                                                                             dtype=maps)
    pointwise = PointwiseDerivative(signal, m0, support, coils, FrameSensitivities(sensitivity))
    direction, dm0 = values(n_params, v, dtype=maps), values(v, dtype=maps)
    dcoils, g = values(n_coils, ny, nx, dtype=directions), values(frames, n_coils, ny, nx,
                                                                  dtype=residual)
    image = pointwise.image
    dimage = np.zeros_like(image)
    dimage[:, support] = signal * dm0 + m0 * np.einsum("pfv,pv->fv", sensitivity, direction)
    expected = dimage[:, None] * coils[None] + image[:, None] * dcoils[None]
    got = pointwise.images(direction, dm0, dcoils)
    assert got.dtype == expected.dtype
    np.testing.assert_array_equal(got, expected)
    coil_sum = np.sum(np.conj(coils)[None] * g, axis=1)[:, support]
    expected = (np.einsum("pfv,fv->pv", np.conj(sensitivity), np.conj(m0) * coil_sum),
                np.sum(np.conj(signal) * coil_sum, axis=0),
                np.sum(np.conj(image)[:, None] * g, axis=0))
    for got_part, want in zip(pointwise.adjoint(g), expected):
        assert got_part.dtype == want.dtype
        np.testing.assert_array_equal(got_part, want)

