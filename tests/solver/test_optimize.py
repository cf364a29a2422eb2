"""IRGNM, CG and FISTA of solver/optimize.py on small problems with known solutions.

The algorithms never see MRI, so every check here is plain linear algebra: CG and the power
iteration against numpy, FISTA against the normal equations and its O(1/k²) rate, the two
inner solvers against the closed-form minimiser of the linearized objective, and IRGNM on a
toy exponential fit and on a linear problem whose last step has a closed form.
"""
import dataclasses

import numpy as np
import pytest
from helpers.messages import assert_readable

from blochmap.solver.operators import LinearOperator, NonlinearOperator
from blochmap.solver.optimize import (INNER_SOLVERS, Fista, IrgnmSettings, StepReport,
                                      conjugate_gradient, conjugate_gradient_counted, irgnm,
                                      largest_eigenvalue,
                                      solve_linearized, solve_linearized_cg)


class Matrix(LinearOperator):
    """A dense matrix acting on the flattened input (test helper)."""

    def __init__(self, matrix, ishape, oshape):
        super().__init__(ishape, oshape)
        self.matrix = matrix

    def _apply(self, x):
        return (self.matrix @ x.ravel()).reshape(self.oshape)

    def _adjoint(self, y):
        return (self.matrix.conj().T @ y.ravel()).reshape(self.ishape)


def complex_normal(rng, *shape):
    return rng.standard_normal(shape) + 1j * rng.standard_normal(shape)


def hermitian_positive(rng, n, eigenvalues=None):
    """Q diag(λ) Qᴴ with a random unitary Q (λ: given, or uniform in [0.5, 3])."""
    unitary, _ = np.linalg.qr(complex_normal(rng, n, n))
    values = rng.uniform(0.5, 3.0, n) if eigenvalues is None else np.asarray(eigenvalues)
    return (unitary * values) @ unitary.conj().T


def soft_threshold(z, threshold):
    """prox of threshold·‖z‖₁ for complex z (modulus shrinkage)."""
    magnitude = np.abs(z)
    return z * np.maximum(1 - threshold / np.maximum(magnitude, 1e-300), 0)


# --- IrgnmSettings ----------------------------------------------------------------------------

def test_default_settings_are_valid_and_frozen():
    settings = IrgnmSettings()
    assert settings.inner_solver in INNER_SOLVERS
    assert settings.alpha(0) == settings.alpha0
    assert settings.inner(0) == settings.first_inner
    with pytest.raises(dataclasses.FrozenInstanceError):
        settings.steps = 3


@pytest.mark.parametrize("values, words", [
    ({"inner_solver": "newton"}, ["inner solver", "newton"]),
    ({"steps": 0}, ["steps", ">= 1"]),
    ({"first_inner": 0}, ["inner iterations", ">= 1"]),
    ({"max_inner": 0}, ["inner iterations", ">= 1"]),
    ({"alpha0": 0.0}, ["alpha0 > 0"]),
    ({"alpha0": float("nan")}, ["alpha0 > 0"]),
    ({"reduction": 0.5}, ["reduction >= 1"]),
    ({"alpha_min": -1e-3}, ["alpha_min >= 0"]),
    ({"power_iterations": 0}, ["power_iterations", ">= 1"]),
])
def test_invalid_settings_raise_one_readable_line(values, words):
    with pytest.raises(ValueError) as error:
        IrgnmSettings(**values)
    assert_readable(error, *words)


def test_alpha_decreases_geometrically_down_to_its_floor():
    """α_k = max(α_0/R^k, α_min)."""
    settings = IrgnmSettings(alpha0=2.0, reduction=3.0, alpha_min=1e-3)
    alphas = np.array([settings.alpha(k) for k in range(12)])
    expected = np.maximum(2.0 / 3.0 ** np.arange(12), 1e-3)
    np.testing.assert_allclose(alphas, expected, rtol=1e-15)
    assert alphas[0] == 2.0 and alphas[-1] == 1e-3
    assert np.all(np.diff(alphas) <= 0)
    assert IrgnmSettings(alpha0=0.7, reduction=1.0).alpha(9) == 0.7  # R = 1: constant


def test_inner_iterations_double_up_to_the_cap():
    """min(max_inner, first_inner·2^k), a whole number."""
    settings = IrgnmSettings(first_inner=10, max_inner=300)
    counts = [settings.inner(k) for k in range(8)]
    assert counts == [10, 20, 40, 80, 160, 300, 300, 300]
    assert all(type(count) is int for count in counts)


# --- conjugate gradients and power iteration ---------------------------------------------------

def test_conjugate_gradient_solves_a_hermitian_positive_definite_system():
    rng = np.random.default_rng(1)
    matrix = hermitian_positive(rng, 8)
    b = complex_normal(rng, 8)
    original = b.copy()
    x = conjugate_gradient(lambda v: matrix @ v, b, 50, tolerance=1e-12)
    np.testing.assert_allclose(x, np.linalg.solve(matrix, b), rtol=0, atol=1e-10)
    assert np.linalg.norm(matrix @ x - b) <= 1e-10 * np.linalg.norm(b)
    assert np.array_equal(b, original)  # the right-hand side is not overwritten


def test_conjugate_gradient_stops_at_its_tolerance_and_starts_from_zero():
    """Stops once ‖r‖ ≤ tolerance·‖b‖ (fewer products for a looser tolerance); zero
    iterations give the start 0, and b = 0 needs no product at all."""
    rng = np.random.default_rng(2)
    matrix = hermitian_positive(rng, 30, np.geomspace(1.0, 100.0, 30))
    b = complex_normal(rng, 30)
    counts = {}
    for tolerance in (1e-2, 1e-12):
        calls = []
        x = conjugate_gradient(lambda v: calls.append(1) or matrix @ v, b, 200, tolerance)
        assert np.linalg.norm(matrix @ x - b) <= 1.01 * tolerance * np.linalg.norm(b)
        counts[tolerance] = len(calls)
    assert counts[1e-2] < counts[1e-12]
    assert np.array_equal(conjugate_gradient(lambda v: matrix @ v, b, 0), np.zeros(30))

    def refuse(v):
        raise AssertionError("no product is needed for b = 0")
    assert np.array_equal(conjugate_gradient(refuse, np.zeros(5, complex), 10), np.zeros(5))


def test_preconditioned_cg_reaches_the_same_solution_in_fewer_iterations():
    """PCG with M = the block diagonal of an ill-conditioned Hermitian matrix (2 × 2 blocks of
    eigenvalues 1e-3 … 1e3, weakly coupled): the same solution, far fewer products."""
    rng = np.random.default_rng(4)
    n = 40
    blocks = [hermitian_positive(rng, 2, np.array([1.0, 1e-3]) * 10.0 ** rng.uniform(0, 3))
              for _ in range(n // 2)]
    diagonal = np.zeros((n, n), complex)
    for i, block in enumerate(blocks):
        diagonal[2 * i: 2 * i + 2, 2 * i: 2 * i + 2] = block
    coupling = hermitian_positive(rng, n, np.geomspace(1e-4, 1e-2, n))
    matrix = diagonal + coupling
    inverse = np.linalg.inv(diagonal)
    b = complex_normal(rng, n)
    plain, plain_done = conjugate_gradient_counted(lambda v: matrix @ v, b, 2000, 1e-10)
    pcg, pcg_done = conjugate_gradient_counted(lambda v: matrix @ v, b, 2000, 1e-10,
                                               lambda r: inverse @ r)
    exact = np.linalg.solve(matrix, b)
    for x in (plain, pcg):
        np.testing.assert_allclose(x, exact, rtol=0, atol=1e-6 * np.abs(exact).max())
    assert pcg_done < plain_done / 3, (pcg_done, plain_done)


def test_power_iteration_finds_the_largest_eigenvalue():
    """Against numpy.linalg.eigvalsh; an operator on (2, 3) arrays; never above λ_max (the
    value is ‖A x‖ of a unit x, hence the safety factor of the FISTA step); 0 for A = 0."""
    rng = np.random.default_rng(3)
    matrix = hermitian_positive(rng, 6, [4.0, 1.6, 1.0, 0.7, 0.3, 0.0])
    largest = np.linalg.eigvalsh(matrix).max()

    def normal(x):
        return (matrix @ x.ravel()).reshape(2, 3)
    value = largest_eigenvalue(normal, (2, 3), 80, np.random.default_rng(4))
    assert value == pytest.approx(largest, rel=1e-10)
    for iterations in (1, 2, 5):
        assert largest_eigenvalue(normal, (2, 3), iterations, rng) <= largest * (1 + 1e-12)
    assert largest_eigenvalue(lambda x: 0 * x, (4,), 10, rng) == 0.0


# --- FISTA -----------------------------------------------------------------------------------

def test_fista_converges_to_the_least_squares_solution_without_touching_z0():
    rng = np.random.default_rng(5)
    matrix = complex_normal(rng, 12, 5)
    b = complex_normal(rng, 12)
    exact = np.linalg.lstsq(matrix, b, rcond=None)[0]
    z0 = complex_normal(rng, 5)
    start = z0.copy()
    step = 1 / np.linalg.norm(matrix, 2) ** 2
    fista = Fista(lambda z: matrix.conj().T @ (matrix @ z - b), lambda z, s: z, z0, step)
    for _ in range(500):
        fista.update()
    assert fista.iterations == 500
    np.testing.assert_allclose(fista.z, exact, rtol=0, atol=1e-9)
    assert np.array_equal(z0, start)


def test_fista_first_step_is_a_proximal_gradient_step_and_the_rate_is_one_over_k_squared():
    """Lasso ½‖Az − b‖² + λ‖z‖₁: z_1 = prox(z_0 − ∇f(z_0)/L); then
    F(z_k) − F* ≤ 2L‖z_0 − z*‖²/(k + 1)² (Beck & Teboulle 2009, thm. 4.4)."""
    rng = np.random.default_rng(6)
    matrix = complex_normal(rng, 15, 8)
    b = complex_normal(rng, 15)
    weight = 1.5
    lipschitz = np.linalg.norm(matrix, 2) ** 2

    def gradient(z):
        return matrix.conj().T @ (matrix @ z - b)

    def prox(z, step):
        return soft_threshold(z, step * weight)

    def objective(z):
        return 0.5 * np.linalg.norm(matrix @ z - b) ** 2 + weight * np.abs(z).sum()

    z0 = np.zeros(8, complex)
    reference = Fista(gradient, prox, z0, 1 / lipschitz)
    for _ in range(5000):
        reference.update()
    optimum = reference.z
    fista = Fista(gradient, prox, z0, 1 / lipschitz)
    fista.update()
    np.testing.assert_allclose(fista.z, prox(z0 - gradient(z0) / lipschitz, 1 / lipschitz),
                               rtol=0, atol=1e-15)
    for k in range(2, 201):
        fista.update()
        bound = 2 * lipschitz * np.linalg.norm(z0 - optimum) ** 2 / (k + 1) ** 2
        assert objective(fista.z) - objective(optimum) <= bound + 1e-12, k


# --- the linearized problem of one Gauss–Newton step -----------------------------------------

def _linearized_problem(rng):
    """J: (2, 3) → (9,), a fixed penalty P (HPD), Q = rows (1, 0), x, x_ref, r."""
    shape = (2, 3)
    jacobian = Matrix(complex_normal(rng, 9, 6), shape, (9,))
    penalty_matrix = 0.3 * hermitian_positive(rng, 6)
    mask = np.array([[1.0], [0.0]])
    return dict(J=jacobian, rhs_residual=complex_normal(rng, 9), x=complex_normal(rng, *shape),
                reference=complex_normal(rng, *shape), l2_mask=mask, alpha=0.4,
                penalty=lambda v: (penalty_matrix @ v.ravel()).reshape(shape),
                penalty_norm=float(np.linalg.eigvalsh(penalty_matrix).max())), penalty_matrix


def _closed_form(problem, penalty_matrix):
    """argmin_z ½‖J(z − x) − r‖² + α/2‖Q(z − x_ref)‖² + ½ zᴴPz from the normal equations
    (JᴴJ + αQ + P) z = JᴴJ x + Jᴴr + αQ x_ref."""
    matrix = problem["J"].matrix
    q = np.broadcast_to(problem["l2_mask"], problem["x"].shape).ravel()
    x, reference = problem["x"].ravel(), problem["reference"].ravel()
    lhs = matrix.conj().T @ matrix + problem["alpha"] * np.diag(q) + penalty_matrix
    rhs = (matrix.conj().T @ (matrix @ x + problem["rhs_residual"])
           + problem["alpha"] * q * reference)
    return np.linalg.solve(lhs, rhs).reshape(problem["x"].shape)


def _identity_prox(z, step, alpha):
    return z


@pytest.mark.parametrize("solver, iterations", [(solve_linearized, 3000),
                                                (solve_linearized_cg, 50)],
                         ids=["fista", "cg"])
def test_inner_solvers_minimise_the_stated_quadratic(solver, iterations):
    rng = np.random.default_rng(7)
    problem, penalty_matrix = _linearized_problem(rng)
    x = problem["x"].copy()
    z, done = solver(iterations=iterations, prox=_identity_prox, power_iterations=30, rng=rng,
                     **problem)
    np.testing.assert_allclose(z, _closed_form(problem, penalty_matrix), rtol=0, atol=1e-8)
    assert np.array_equal(problem["x"], x)
    # FISTA does every iteration; CG stops once converged (6 unknowns: within ~6 + a few)
    assert done == iterations if solver is solve_linearized else 0 < done < iterations


@pytest.mark.parametrize("solver, iterations", [(solve_linearized, 3000),
                                                (solve_linearized_cg, 50)],
                         ids=["fista", "cg"])
def test_without_penalty_the_minimiser_is_regularised_least_squares(solver, iterations):
    rng = np.random.default_rng(8)
    problem, _ = _linearized_problem(rng)
    del problem["penalty"], problem["penalty_norm"]
    z, _ = solver(iterations=iterations, prox=_identity_prox, power_iterations=30, rng=rng,
                  **problem)
    np.testing.assert_allclose(z, _closed_form(problem, np.zeros((6, 6))), rtol=0, atol=1e-8)


def test_fista_inner_solver_reaches_the_fixed_point_of_its_prox():
    """With an l1 prox the FISTA solution z satisfies z = prox(z − s∇f(z), s) for its step s."""
    rng = np.random.default_rng(9)
    problem, penalty_matrix = _linearized_problem(rng)
    weight = 8.0
    steps = []

    def prox(z, step, alpha):
        steps.append((step, alpha))
        return soft_threshold(z, step * weight)
    z, _ = solve_linearized(iterations=3000, prox=prox, power_iterations=30, rng=rng, **problem)
    assert all(alpha == problem["alpha"] for _, alpha in steps)
    step = steps[0][0]
    assert step <= 1 / (np.linalg.norm(problem["J"].matrix, 2) ** 2 + problem["alpha"])
    matrix = problem["J"].matrix
    gradient = ((matrix.conj().T @ (matrix @ (z - problem["x"]).ravel()
                                    - problem["rhs_residual"])).reshape(z.shape)
                + problem["alpha"] * problem["l2_mask"] * (z - problem["reference"])
                + problem["penalty"](z))
    np.testing.assert_allclose(prox(z - step * gradient, step, problem["alpha"]), z, rtol=0,
                               atol=1e-9)
    assert np.any(z == 0) and not np.all(z == 0)  # the l1 term is active, not everywhere


def test_cg_inner_solver_applies_the_prox_once_at_step_zero():
    """CG minimises the quadratic, then the prox at step 0 (bounds: here a real projection)."""
    rng = np.random.default_rng(10)
    problem, penalty_matrix = _linearized_problem(rng)
    calls = []

    def prox(z, step, alpha):
        calls.append((step, alpha))
        return z.real.astype(complex)
    z, _ = solve_linearized_cg(iterations=50, prox=prox, power_iterations=0, rng=None,
                               **problem)
    assert calls == [(0.0, problem["alpha"])]
    np.testing.assert_allclose(z, _closed_form(problem, penalty_matrix).real, rtol=0, atol=1e-8)


# --- IRGNM -----------------------------------------------------------------------------------

class Exponential(NonlinearOperator):
    """F(a)[t, v] = exp(a_v·s·t) for unknowns a (V,) in a scale s; DF(a) = s·t·exp(a s t)."""

    def __init__(self, times, n_unknowns, scale, log):
        super().__init__((n_unknowns,), (times.size, n_unknowns))
        self.times, self.scale, self.log = times, scale, log

    def forward(self, x):
        return np.exp(np.outer(self.times, x * self.scale))

    def derivative(self, x0):
        columns = self.scale * self.times[:, None] * self.forward(x0)
        n_times, n_unknowns = self.oshape
        matrix = np.zeros((n_times * n_unknowns, n_unknowns), complex)
        for v in range(n_unknowns):
            matrix[v::n_unknowns, v] = columns[:, v]
        return Matrix(matrix, self.ishape, self.oshape)

    def linearize(self, x0):
        self.log.append(("linearize", x0.copy()))
        return super().linearize(x0)


class ExponentialFit:
    """y(t) = exp(a·t) fitted for a, in the problem interface of solver/optimize.py.

    ``rescale`` (when ``rebalance``) doubles the scale of the unknowns every step: x and J move
    into the new scaling at the same point, and operator() follows the problem's state.
    """

    def __init__(self, times, truth, rebalance=False):
        self.times = times
        self.data = np.exp(np.outer(times, truth))
        self.reference = np.zeros(truth.size, complex)
        self.l2_mask = np.ones(truth.size)
        self.scale = 1.0
        self.rebalance = rebalance
        self.log = []
        self.penalty, self.penalty_norm = None, 0.0  # no fixed penalty

    def operator(self):
        return Exponential(self.times, self.reference.size, self.scale, self.log)

    def refine(self, x, step):
        self.log.append(("refine", step))
        return x

    def rescale(self, x, jacobian):
        self.log.append(("rescale",))
        if not self.rebalance:
            return x, jacobian
        factor = 2.0
        self.scale *= factor
        return x / factor, jacobian * factor

    def prox(self, z, step, alpha):
        return z

    def physical(self, x):
        return x * self.scale


TRUTH = np.array([-1.5, -0.4, 0.3])


@pytest.mark.parametrize("inner_solver", ["cg", "fista"])
def test_irgnm_fits_an_exponential_and_reports_every_step(inner_solver):
    rng = np.random.default_rng(11)
    problem = ExponentialFit(np.linspace(0.0, 2.0, 10), TRUTH)
    settings = IrgnmSettings(steps=16, alpha0=1.0, reduction=3.0, alpha_min=1e-10,
                             first_inner=10, max_inner=300, inner_solver=inner_solver)
    x0 = np.zeros(3, complex)
    seen = []
    x, reports = irgnm(problem, x0, settings, rng, callback=seen.append)
    np.testing.assert_allclose(x, TRUTH, rtol=0, atol=1e-6)
    assert np.array_equal(x0, np.zeros(3))
    assert seen == reports and len(reports) == settings.steps
    assert all(isinstance(report, StepReport) for report in reports)
    assert [r.step for r in reports] == list(range(settings.steps))
    assert [r.alpha for r in reports] == [settings.alpha(k) for k in range(settings.steps)]
    done = [r.inner_iterations for r in reports]  # CG may stop early, FISTA never
    planned = [settings.inner(k) for k in range(settings.steps)]
    assert all(0 <= d <= p for d, p in zip(done, planned))
    assert done == planned if inner_solver == "fista" else done != planned
    # the reported residual is ‖y − F(x_k)‖ before step k: from x0, then falling to ~0
    assert reports[0].residual == pytest.approx(np.linalg.norm(problem.data - 1.0))
    assert reports[-1].residual < 1e-5 < reports[0].residual
    assert all(set(r.timings) == {"linearize", "inner", "iterations"} for r in reports)
    assert all(0 < r.timings["iterations"] <= r.timings["inner"] for r in reports)


def test_irgnm_refines_linearizes_then_rescales_at_every_step():
    """refine(k), linearize, rescale in every step, then refine(steps) once more: an update
    scheduled for the step after the last (a support refinement at refine_step = steps) still
    reaches the x handed out."""
    problem = ExponentialFit(np.linspace(0.0, 2.0, 10), TRUTH)
    irgnm(problem, np.zeros(3, complex), IrgnmSettings(steps=3, inner_solver="cg"),
          np.random.default_rng(12))
    kinds = [entry[0] if entry[0] != "refine" else entry for entry in problem.log]
    assert kinds == [("refine", 0), "linearize", "rescale", ("refine", 1), "linearize",
                     "rescale", ("refine", 2), "linearize", "rescale", ("refine", 3)]


def test_irgnm_continues_from_the_rescaled_point_and_jacobian():
    """A problem that changes the scale of its unknowns in every rescale still converges: the
    step is solved in the new scaling, the result lives in the last scaling."""
    problem = ExponentialFit(np.linspace(0.0, 2.0, 10), TRUTH, rebalance=True)
    settings = IrgnmSettings(steps=16, alpha0=1.0, reduction=3.0, alpha_min=1e-10,
                             inner_solver="cg")
    x, _ = irgnm(problem, np.zeros(3, complex), settings, np.random.default_rng(13))
    assert problem.scale == 2.0 ** 16
    np.testing.assert_allclose(problem.physical(x), TRUTH, rtol=0, atol=1e-6)


class LinearModel(NonlinearOperator):
    def __init__(self, matrix):
        super().__init__((matrix.shape[1],), (matrix.shape[0],))
        self.matrix = matrix

    def forward(self, x):
        return self.matrix @ x

    def derivative(self, x0):
        return Matrix(self.matrix, self.ishape, self.oshape)


class PenalisedLinearProblem:
    """F(x) = A x with a fixed penalty ½ xᴴPx and Tikhonov mask Q (one entry unregularised)."""

    def __init__(self, rng):
        self.matrix = complex_normal(rng, 10, 4)
        self.data = complex_normal(rng, 10)
        self.reference = complex_normal(rng, 4)
        self.l2_mask = np.array([1.0, 1.0, 0.0, 1.0])
        self.penalty_matrix = 0.2 * hermitian_positive(rng, 4)
        self.penalty_norm = float(np.linalg.eigvalsh(self.penalty_matrix).max())

    def operator(self):
        return LinearModel(self.matrix)

    def refine(self, x, step):
        return x

    def rescale(self, x, jacobian):
        return x, jacobian

    def prox(self, z, step, alpha):
        return z

    def penalty(self, v):
        return self.penalty_matrix @ v

    def minimiser(self, alpha):
        """argmin ½‖Ax − y‖² + α/2‖Q(x − x_ref)‖² + ½ xᴴPx."""
        lhs = (self.matrix.conj().T @ self.matrix + alpha * np.diag(self.l2_mask)
               + self.penalty_matrix)
        rhs = self.matrix.conj().T @ self.data + alpha * self.l2_mask * self.reference
        return np.linalg.solve(lhs, rhs)


@pytest.mark.parametrize("inner_solver", ["cg", "fista"])
def test_irgnm_on_a_linear_problem_ends_at_the_last_steps_regularised_minimiser(inner_solver):
    """F linear: every Gauss–Newton step solves the same quadratic with its own α_k (the fixed
    penalty included, not reduced with α), so the result is its minimiser for the last α_k."""
    rng = np.random.default_rng(14)
    problem = PenalisedLinearProblem(rng)
    settings = IrgnmSettings(steps=4, alpha0=1.0, reduction=2.0, alpha_min=0.05,
                             first_inner=400, max_inner=3000, power_iterations=50,
                             inner_solver=inner_solver)
    x, _ = irgnm(problem, np.zeros(4, complex), settings, rng)
    expected = problem.minimiser(settings.alpha(settings.steps - 1))
    np.testing.assert_allclose(x, expected, rtol=0, atol=1e-8)
    unpenalised = PenalisedLinearProblem(np.random.default_rng(14))
    unpenalised.penalty_matrix = np.zeros((4, 4))
    assert np.linalg.norm(expected - unpenalised.minimiser(settings.alpha(3))) > 1e-3


def test_cg_tolerance_reaches_the_inner_solver_through_the_settings():
    """IrgnmSettings.cg_tolerance is CG's relative stopping residual: a loose one stops earlier
    (fewer iterations reported), the default solves to the iteration cap or convergence."""
    loose, tight = (irgnm(ExponentialFit(np.linspace(0.0, 2.0, 10), TRUTH), np.zeros(3, complex),
                          IrgnmSettings(steps=4, inner_solver="cg", cg_tolerance=tolerance),
                          np.random.default_rng(13))[1] for tolerance in (0.5, 1e-10))
    assert sum(r.inner_iterations for r in loose) < sum(r.inner_iterations for r in tight)
    with pytest.raises(ValueError):
        IrgnmSettings(cg_tolerance=0.0)


def test_irgnm_stop_ends_the_steps_with_that_steps_x():
    """``stop(report, x)`` True after a step: the iterations end there, its x is handed out
    (no refine of the step to come) and the reports end with that step."""
    problem = ExponentialFit(np.linspace(0.0, 2.0, 10), TRUTH)
    settings = IrgnmSettings(steps=6, inner_solver="cg")
    seen = []

    def stop(report, x):
        seen.append(x.copy())
        return report.step == 2

    x, reports = irgnm(problem, np.zeros(3, complex), settings, np.random.default_rng(12),
                       stop=stop)
    assert [r.step for r in reports] == [0, 1, 2] and len(seen) == 3
    np.testing.assert_array_equal(x, seen[-1])
    assert ("refine", 3) not in problem.log
