"""IRGNM with CG or FISTA for the linearized problems (thesis sec. "Solving the Inverse Problem").

The algorithms never see MRI: a *problem* supplies

* ``operator()``: the forward map F as a NonlinearOperator at the problem's current state;
  its ``linearize(x) -> (F(x), J)`` is pure, J a LinearOperator having ``normal()``;
* ``refine(x, step) -> x``: the problem's own update when step ``step`` begins (e.g. a
  support refinement), before the linearization;
* ``rescale(x, J) -> (x, J)``: after it (e.g. balancing the Jacobian's columns: x and J in the
  new scaling, the same point);
* ``data``: the measured y; ``reference``: x_ref of the Tikhonov term α‖Q(z − x_ref)‖²;
* ``l2_mask``: broadcastable 0/1 weights Q of the components under Tikhonov regularization;
* ``prox(z, step, alpha) -> z``: prox of the non-smooth part (wavelets, bounds) at step size;
* ``penalty``: the gradient z ↦ P z of a fixed quadratic penalty ½ zᴴPz (not reduced with
  α), or None; ``penalty_norm``: ‖P‖ (0 without one);
* optionally ``preconditioner(J, alpha)``: z ↦ M⁻¹z for CG at this step, or None.

Each Gauss–Newton step k solves
  min_z ½‖J(z − x_k) − (y − F(x_k))‖² + α_k/2‖Q(z − x_ref)‖² + g_k(z)
by conjugate gradients on the normal equations (quadratic g: Tikhonov and the fixed
penalty) or by FISTA (Beck & Teboulle 2009; any g with a prox), step 1/L from a power iteration
on JᴴJ + α_k; α_k = max(α_0/R^k, α_min), inner iterations min(max_inner, first_inner·2^k).
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class IrgnmSettings:
    """Outer/inner loop settings (defaults from the thesis)."""

    steps: int = 12  #: Gauss–Newton steps
    alpha0: float = 1.0  #: initial regularization α_0
    reduction: float = 2.0  #: α_k = α_0 / reduction^k
    alpha_min: float = 1e-4  #: lower bound of α_k
    first_inner: int = 10  #: inner (CG or FISTA) iterations in step 0
    max_inner: int = 300  #: cap of inner iterations
    power_iterations: int = 20  #: for the Lipschitz constant
    inner_solver: str = "fista"  #: "fista" (thesis; constraints, wavelets) or "cg" (l2 only)
    #: CG stops when its residual is below this fraction of the right-hand side's
    cg_tolerance: float = 1e-10

    def __post_init__(self) -> None:
        if self.inner_solver not in ("fista", "cg"):
            raise ValueError(f"unknown inner solver {self.inner_solver!r} (fista, cg)")
        if self.steps < 1 or self.first_inner < 1 or self.max_inner < 1:
            raise ValueError("IRGNM steps and inner iterations must be >= 1")
        if not self.alpha0 > 0 or not self.reduction >= 1 or self.alpha_min < 0:
            raise ValueError("need alpha0 > 0, reduction >= 1, alpha_min >= 0")
        if self.power_iterations < 1:
            raise ValueError("power_iterations must be >= 1")
        if not 0 < self.cg_tolerance < 1:
            raise ValueError("cg_tolerance must lie in (0, 1)")

    def alpha(self, step: int) -> float:
        """α_k of Gauss–Newton step k."""
        return max(self.alpha0 / self.reduction ** step, self.alpha_min)

    def inner(self, step: int) -> int:
        """Inner (CG or FISTA) iterations of Gauss–Newton step k."""
        return int(min(self.max_inner, self.first_inner * 2 ** step))


def largest_eigenvalue(normal, shape, iterations: int, rng: np.random.Generator) -> float:
    """Power iteration for the largest eigenvalue of a Hermitian PSD operator."""
    x = rng.standard_normal(shape) + 1j * rng.standard_normal(shape)
    x /= np.linalg.norm(x)
    value = 0.0
    for _ in range(iterations):
        y = normal(x)
        value = float(np.linalg.norm(y))
        if value == 0:
            return 0.0
        x = y / value
    return value


class Fista:
    """FISTA step object for min_z ½‖A z − b‖²-type problems given by their gradient.

    ``gradient(z)`` returns ∇f(z); ``prox(z, step)`` the prox of g; ``step`` = 1/L.
    """

    def __init__(self, gradient, prox, z0: np.ndarray, step: float):
        self.gradient = gradient
        self.prox = prox
        self.step = step
        self.z = z0.copy()
        self._previous = z0.copy()
        self._extrapolated = z0.copy()
        self._t = 1.0
        self.iterations = 0

    def update(self) -> None:
        """One FISTA iteration with Nesterov's momentum."""
        y = self._extrapolated
        z = self.prox(y - self.step * self.gradient(y), self.step)
        t_next = (1 + np.sqrt(1 + 4 * self._t ** 2)) / 2
        self._extrapolated = z + ((self._t - 1) / t_next) * (z - self.z)
        self._previous, self.z, self._t = self.z, z, t_next
        self.iterations += 1


@dataclass(frozen=True)
class StepReport:
    """What happened in one Gauss–Newton step."""

    step: int
    alpha: float
    residual: float  #: ‖y − F(x_k)‖ before the step
    inner_iterations: int  #: inner iterations done (CG may stop early at its tolerance)
    seconds: float
    timings: dict


def _no_penalty(z):
    return 0.0


def solve_linearized(J, rhs_residual, x, reference, l2_mask, alpha, iterations, prox,
                     power_iterations, rng, penalty=None, penalty_norm=0.0,
                     tolerance=None, preconditioner=None, timings: dict | None = None) -> tuple:
    """FISTA on the regularized linearized problem of one Gauss–Newton step; returns
    (z, iterations done = ``iterations``).

    ``penalty(z)`` is the gradient of a fixed quadratic penalty (part of the objective, not
    reduced with α) and ``penalty_norm`` its operator norm; ``tolerance`` and
    ``preconditioner`` are unused (FISTA does every iteration).  ``timings`` (a dict or None)
    gets ``"iterations"``: the seconds of the FISTA iterations alone, without the power
    iterations and the right-hand side."""
    normal = J.normal()
    b = J.adjoint(rhs_residual)
    penalty = penalty or _no_penalty
    lipschitz = (largest_eigenvalue(normal, x.shape, power_iterations, rng) * 1.05 + alpha
                 + penalty_norm)

    def gradient(z):
        return normal(z - x) - b + alpha * l2_mask * (z - reference) + penalty(z)

    fista = Fista(gradient, lambda z, step: prox(z, step, alpha), x, 1.0 / lipschitz)
    start = time.perf_counter()
    for _ in range(iterations):
        fista.update()
    if timings is not None:
        timings["iterations"] = time.perf_counter() - start
    return fista.z, iterations


def conjugate_gradient(apply, b: np.ndarray, iterations: int, tolerance: float = 1e-10):
    """CG for a Hermitian positive definite ``apply``; starts from 0, returns the solution."""
    return conjugate_gradient_counted(apply, b, iterations, tolerance)[0]


def conjugate_gradient_counted(apply, b: np.ndarray, iterations: int,
                               tolerance: float = 1e-10, preconditioner=None,
                               dots=None) -> tuple:
    """:func:`conjugate_gradient` that also returns how many iterations it did (at most
    ``iterations``; fewer when ‖r‖ ≤ tolerance·‖b‖ earlier).  ``preconditioner(r)`` = M⁻¹r
    for a Hermitian positive definite M makes it preconditioned CG (the same solution).

    ``dots(pairs)`` → [Re⟨a, b⟩ for (a, b) in pairs] is the inner product (default
    ``np.vdot``); an MPI rank holding a share of the unknowns passes one that sums the ranks'
    shares (workers/solve.py), so every rank runs this same loop on its own share."""
    precondition = preconditioner or (lambda v: v)
    dots = dots or _local_dots
    x = np.zeros_like(b)
    r = b.copy()
    z = precondition(r)
    p = z.copy()
    rz, rr = dots([(r, z), (r, r)])
    stop = tolerance ** 2 * rr
    done = 0
    for done in range(iterations + 1):
        if rr <= stop or done == iterations:
            break
        ap = apply(p)
        step = rz / dots([(p, ap)])[0]
        x += step * p
        r -= step * ap
        z = precondition(r) if preconditioner else r
        rz_next, rr = dots([(r, z), (r, r)])
        p = z + (rz_next / rz) * p
        rz = rz_next
    return x, done


def _local_dots(pairs) -> list:
    return [np.vdot(a, b).real for a, b in pairs]


def solve_linearized_cg(J, rhs_residual, x, reference, l2_mask, alpha, iterations, prox,
                        power_iterations, rng, penalty=None, penalty_norm=0.0,
                        tolerance: float = 1e-10, preconditioner=None,
                        timings: dict | None = None) -> tuple:
    """CG on (JᴴJ + αQ + P)·dx = Jᴴr + αQ(x_ref − x) − P x, then the prox at step 0 (bounds);
    returns (z, CG iterations done).

    For purely quadratic (Tikhonov) regularization; much faster than FISTA on the
    ill-conditioned Bloch parameter couplings.  P is the fixed penalty (``penalty(v)`` = P v).
    CG stops early when its residual falls below ``tolerance`` × the right-hand side's;
    ``preconditioner`` (z ↦ M⁻¹z or None) makes it preconditioned CG.  ``timings`` (a dict
    or None) gets ``"iterations"``: the seconds of the CG iterations alone, without the normal
    operator's set-up and the right-hand side (what the ETA needs per iteration).
    ``power_iterations``/``rng``/``penalty_norm`` are unused.
    """
    normal = J.normal()
    shared_penalty = penalty
    penalty = penalty or _no_penalty
    b = J.adjoint(rhs_residual) + alpha * l2_mask * (reference - x) - penalty(x)
    start = time.perf_counter()
    if hasattr(normal, "solve"):  # the ranks run CG together on their shares (workers/solve.py)
        dx, done = normal.solve(b, alpha, l2_mask, shared_penalty, iterations, tolerance,
                                preconditioner)
    else:
        dx, done = conjugate_gradient_counted(
            lambda v: normal(v) + alpha * l2_mask * v + penalty(v), b, iterations, tolerance,
            preconditioner)
    if timings is not None:
        timings["iterations"] = time.perf_counter() - start
    return prox(x + dx, 0.0, alpha), done


def irgnm(problem, x0: np.ndarray, settings: IrgnmSettings, rng: np.random.Generator,
          callback=None, on_linearized=None, stop=None):
    """Iteratively regularized Gauss–Newton; returns (x, [StepReport]).

    ``callback(report)`` after each step; ``on_linearized(step, J, x)`` after each step's
    linearization (x in the scaling of J), before its inner solve (the progress log learns
    the step's temporal subspace there, and forecasts the support, service/reconstruct.py);
    ``stop(report, x)`` after each step, before its callback: True ends the iterations there
    and hands out that step's x (in the scaling of its J, without the update of the step to
    come)."""
    x = x0.copy()
    reports = []
    for step in range(settings.steps):
        start = time.perf_counter()
        x = problem.refine(x, step)
        value, J = problem.operator().linearize(x)
        x, J = problem.rescale(x, J)
        residual = problem.data - value
        linearized = time.perf_counter()
        alpha = settings.alpha(step)
        inner = INNER_SOLVERS[settings.inner_solver]
        preconditioner, timings = None, {}
        if settings.inner_solver == "cg" and hasattr(problem, "preconditioner"):
            preconditioner = problem.preconditioner(J, alpha)
        if on_linearized is not None:
            on_linearized(step, J, x)
        x, done = inner(J, residual, x, problem.reference, problem.l2_mask, alpha,
                        settings.inner(step), problem.prox, settings.power_iterations, rng,
                        problem.penalty, problem.penalty_norm, settings.cg_tolerance,
                        preconditioner, timings)
        end = time.perf_counter()
        report = StepReport(step, alpha, float(np.linalg.norm(residual)),
                            done, end - start,
                            {"linearize": linearized - start, "inner": end - linearized,
                             **timings})
        reports.append(report)
        ending = stop is not None and stop(report, x)
        if callback is not None:
            callback(report)
        if ending:
            return x, reports
    # the problem's own update of a step that does not come (e.g. a support refinement
    # scheduled for the step after the last), before x is handed out
    return problem.refine(x, settings.steps), reports


INNER_SOLVERS = {"fista": solve_linearized, "cg": solve_linearized_cg}
