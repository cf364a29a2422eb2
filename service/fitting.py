"""Pixel-wise relaxometry fits with uncertainties: gold-standard references and the classic baseline.

Three signal models, each fitted to every pixel at once (vectorized Levenberg-Marquardt, no loop
over pixels), started from a variable-projection grid search over the one nonlinear time
constant (for each candidate the linear amplitudes follow by least squares):

* IR spin echo (thesis ch. "Quantitative MRI", gold-standard T1, eq. signal_T1_relaxation with a
  free inversion efficiency): S(TI) = A − B·exp(−TI/T1), signed, or |A − B·exp(−TI/T1)| for
  magnitude images (polarity restoration: the grid search tries every sign flip before the zero
  crossing).
* Multi-TE spin echo (gold-standard T2, eq. signal_T2_relaxation): S(TE) = M0·exp(−TE/T2),
  optionally + C (a noise-floor offset for magnitude images).
* IR-bSSFP three-parameter model (thesis sec. "Verification of the Sequence Simulation", eq.
  ibSSFP_signal_model; Schmitt et al., MRM 2004): S(t) = S_ss − (S_ss + S0)·exp(−t/T1*), t the
  time since the inversion, averaged over the TRs binned into each frame, and the conversion to
  T1, T2, M0 with Gaussian error propagation (:func:`ir_bssfp_relaxation`). Raw IR-bSSFP data
  become the fitted series with :func:`blochmap.service.frames.frame_images` (gridded frames) and :func:`combine_coils`
  (one real signal per pixel).
* IR-FLASH Look–Locker model (Deichmann & Haase, J Magn Reson 1992): the same three-parameter
  curve S(t) = A − B·exp(−t/T1*) (A = S_ss, B = S_ss + S0 of the IR-bSSFP fit, t from the
  train's start), with the T1* correction T1 = T1*·(B/A − 1) and M0 = (B − A)/sin α, and its
  generalisation to a train that starts TI after the inversion (:func:`look_locker_relaxation`).

Uncertainties are the covariance σ²·(JᵀJ)⁻¹ at the solution with σ² = RSS/(n − k), the usual
least-squares estimate. Times in seconds, angles in radians.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from blochmap.service.errors import InputError
from blochmap.solver.bloch_model import binning_matrix

IR_SE_PARAMETERS = ("A", "B", "T1")
"""Parameters of the IR-SE model [a.u., a.u., s]; B/A = 2 for an ideal inversion."""
SE_PARAMETERS = ("M0", "T2")
"""Parameters of the SE model [a.u., s]."""
SE_OFFSET_PARAMETERS = ("M0", "T2", "C")
"""Parameters of the SE model with offset [a.u., s, a.u.]."""
IR_BSSFP_PARAMETERS = ("S_ss", "S0", "T1_star")
"""Parameters of the IR-bSSFP model [a.u., a.u., s]."""

GRID_POINTS = 96
"""Candidate time constants of the grid search (log-spaced)."""
MAX_ITERATIONS = 60
"""Levenberg-Marquardt iterations at most."""
RELATIVE_TOLERANCE = 1e-12
"""Stop when no pixel lowers its cost by more than this fraction."""
_DAMPING_START, _DAMPING_DOWN, _DAMPING_UP, _DAMPING_GIVE_UP = 1e-3, 3.0, 5.0, 1e12


@dataclass(frozen=True)
class FitResult:
    """Pixel-wise fit: ``values`` (P, k) and ``covariance`` (P, k, k) in the order of ``names``."""

    names: tuple[str, ...]
    values: np.ndarray
    covariance: np.ndarray
    residual_rms: np.ndarray
    """Root mean square residual per pixel [signal units], (P,)."""

    def value(self, name: str) -> np.ndarray:
        """Fitted parameter `name` per pixel (P,)."""
        return self.values[:, self.names.index(name)]

    def std(self, name: str) -> np.ndarray:
        """Standard uncertainty of `name` per pixel (P,)."""
        position = self.names.index(name)
        return np.sqrt(np.maximum(self.covariance[:, position, position], 0.0))


# A model maps parameters (P, k) to (values (P, n), Jacobian (P, n, k)).
Model = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]
# A basis maps one time constant to the (n, m) columns multiplying the linear amplitudes.
Basis = Callable[[float], np.ndarray]


# --- the generic machinery -------------------------------------------------------------------


def time_constant_grid(times: np.ndarray, points: int = GRID_POINTS) -> np.ndarray:
    """Log-spaced candidate time constants [s] from 1/1000 of the time span to 10× the latest time."""
    times = np.asarray(times, dtype=float)
    latest = float(np.max(np.abs(times)))
    return np.geomspace(max(latest / 1000.0, 1e-5), 10.0 * latest, points)


def grid_search(basis: Basis, taus: np.ndarray, data: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Variable projection on a grid: for every candidate τ the amplitudes minimise
    ‖data − basis(τ)·c‖² in closed form; returns (best τ (P,), amplitudes (P, m), cost (P,))."""
    best_cost = np.full(data.shape[0], np.inf)
    best_tau = np.zeros(data.shape[0])
    best_amplitudes = np.zeros((data.shape[0], basis(float(taus[0])).shape[1]))
    for tau in taus:
        columns = basis(float(tau))
        amplitudes = data @ np.linalg.pinv(columns).T
        cost = np.sum((data - amplitudes @ columns.T) ** 2, axis=1)
        better = cost < best_cost
        best_cost[better], best_tau[better] = cost[better], tau
        best_amplitudes[better] = amplitudes[better]
    return best_tau, best_amplitudes, best_cost


def levenberg_marquardt(model: Model, initial: np.ndarray, data: np.ndarray, positive: int,
                        iterations: int = MAX_ITERATIONS) -> np.ndarray:
    """Minimise ‖model(p) − data‖² for every pixel at once (Marquardt-scaled damping per pixel);
    parameter `positive` (a time constant) must stay > 0. Returns parameters (P, k)."""
    params = np.array(initial, dtype=float)
    values, jacobian = model(params)
    cost = np.sum((values - data) ** 2, axis=1)
    damping = np.full(params.shape[0], _DAMPING_START)
    converged = np.zeros(params.shape[0], bool)
    for _ in range(iterations):
        normal = np.einsum("pnk,pnl->pkl", jacobian, jacobian)
        gradient = np.einsum("pnk,pn->pk", jacobian, values - data)
        diagonal = np.einsum("pkk->pk", normal)
        floor = 1e-12 * np.max(diagonal, axis=1, keepdims=True) + 1e-300
        damped = normal + np.einsum("pk,kl->pkl", damping[:, None] * diagonal + floor,
                                    np.eye(params.shape[1]))
        trial = params - np.linalg.solve(damped, gradient[..., None])[..., 0]
        valid = np.all(np.isfinite(trial), axis=1) & (trial[:, positive] > 0)
        trial[~valid] = params[~valid]
        trial_values, trial_jacobian = model(trial)
        trial_cost = np.sum((trial_values - data) ** 2, axis=1)
        better = valid & (trial_cost < cost)
        small_gain = cost - trial_cost <= RELATIVE_TOLERANCE * cost
        params[better], values[better] = trial[better], trial_values[better]
        jacobian[better], cost[better] = trial_jacobian[better], trial_cost[better]
        damping = np.where(better, damping / _DAMPING_DOWN, damping * _DAMPING_UP)
        converged |= (better & small_gain) | (damping > _DAMPING_GIVE_UP) | (cost == 0)
        if converged.all():
            break
    return params


def _result(model: Model, names: tuple[str, ...], params: np.ndarray, data: np.ndarray) -> FitResult:
    """Covariance σ²(JᵀJ)⁻¹ with σ² = RSS/(n − k) at the solution."""
    values, jacobian = model(params)
    residual = np.sum((values - data) ** 2, axis=1)
    n, k = data.shape[1], params.shape[1]
    variance = residual / max(n - k, 1)
    normal = np.einsum("pnk,pnl->pkl", jacobian, jacobian)
    covariance = np.linalg.pinv(normal) * variance[:, None, None]
    return FitResult(names, params, covariance, np.sqrt(residual / n))


def _as_series(data, times) -> tuple[np.ndarray, np.ndarray]:
    data = np.atleast_2d(np.asarray(data, dtype=float))
    times = np.asarray(times, dtype=float)
    if data.shape[-1] != times.shape[-1]:
        raise ValueError(f"{data.shape[-1]} samples per pixel but {times.shape[-1]} times")
    return data, times


# --- IR spin echo (T1) ------------------------------------------------------------------------


def _ir_se_model(ti: np.ndarray, magnitude: bool) -> Model:
    def model(params):
        a, b, t1 = params.T
        decay = np.exp(-ti[None, :] / t1[:, None])
        signal = a[:, None] - b[:, None] * decay
        jacobian = np.stack([np.ones_like(decay), -decay,
                             -b[:, None] * decay * ti[None, :] / t1[:, None] ** 2], axis=-1)
        if magnitude:
            sign = np.where(signal < 0, -1.0, 1.0)
            return np.abs(signal), jacobian * sign[..., None]
        return signal, jacobian
    return model


def fit_ir_se(data, ti, magnitude: bool = False) -> FitResult:
    """T1 from inversion-recovery spin echoes: data (P, n_TI), inversion times ti [s].

    ``magnitude``: the data are |S| and the model is |A − B·exp(−TI/T1)|; the grid search
    restores the polarity of the points before the zero crossing (every split is tried).
    """
    data, ti = _as_series(data, ti)
    order = np.argsort(ti)
    data, ti = data[:, order], ti[order]
    basis = lambda tau: np.stack([np.ones_like(ti), -np.exp(-ti / tau)], axis=1)  # noqa: E731
    taus = time_constant_grid(ti)
    flips = range(ti.size + 1) if magnitude else (0,)
    best = (np.zeros(data.shape[0]), np.zeros((data.shape[0], 2)), np.full(data.shape[0], np.inf))
    for flipped in flips:
        restored = data.copy()
        restored[:, :flipped] *= -1
        tau, amplitudes, cost = grid_search(basis, taus, restored)
        better = cost < best[2]
        for kept, new in zip(best, (tau, amplitudes, cost)):
            kept[better] = new[better]
    tau, amplitudes, _ = best
    if magnitude:
        amplitudes = amplitudes * np.where(amplitudes[:, :1] < 0, -1.0, 1.0)
    initial = np.column_stack([amplitudes, tau])
    model = _ir_se_model(ti, magnitude)
    params = levenberg_marquardt(model, initial, data, positive=2)
    if magnitude:
        params[:, :2] *= np.where(params[:, :1] < 0, -1.0, 1.0)
    return _result(model, IR_SE_PARAMETERS, params, data)


# --- multi-TE spin echo (T2) ------------------------------------------------------------------


def _se_model(te: np.ndarray, offset: bool) -> Model:
    def model(params):
        m0, t2 = params[:, 0], params[:, 1]
        decay = np.exp(-te[None, :] / t2[:, None])
        signal = m0[:, None] * decay
        columns = [decay, m0[:, None] * decay * te[None, :] / t2[:, None] ** 2]
        if offset:
            signal = signal + params[:, 2:3]
            columns.append(np.ones_like(decay))
        return signal, np.stack(columns, axis=-1)
    return model


def fit_se(data, te, offset: bool = False) -> FitResult:
    """T2 from spin echoes at several echo times: data (P, n_TE) (magnitude), te [s];
    ``offset`` adds a constant C (noise floor) to the mono-exponential decay."""
    data, te = _as_series(data, te)

    def basis(tau):
        columns = [np.exp(-te / tau)] + ([np.ones_like(te)] if offset else [])
        return np.stack(columns, axis=1)

    tau, amplitudes, _ = grid_search(basis, time_constant_grid(te), data)
    initial = np.column_stack([amplitudes[:, :1], tau, amplitudes[:, 1:]])
    model = _se_model(te, offset)
    params = levenberg_marquardt(model, initial, data, positive=1)
    return _result(model, SE_OFFSET_PARAMETERS if offset else SE_PARAMETERS, params, data)


# --- IR-bSSFP three-parameter model -----------------------------------------------------------


def combine_coils(images: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(real signal (F, ny, nx), coil maps (C, ny, nx), RMS signal over the frames (ny, nx)).

    Per pixel the frames × coils matrix is taken as rank one, x_fc = s_f·c_c: the coil weights
    are the dominant eigenvector of Σ_f x_f x_fᴴ (no steady state needed, unlike a late-frame
    reference, which is near zero where T1 is long), the phase of s comes from Σ s_f² and the
    sign from the inversion: the first frame is negative.
    """
    n_frames, n_coils, ny, nx = images.shape
    pixels = np.moveaxis(images.reshape(n_frames, n_coils, -1), 2, 0)  # (P, F, C)
    gram = np.einsum("pfc,pfd->pcd", np.conj(pixels), pixels)
    coils = np.linalg.eigh(gram)[1][:, :, -1]  # (P, C), unit norm
    signal = np.einsum("pfc,pc->pf", pixels, coils)
    phase = np.exp(-0.5j * np.angle(np.sum(signal**2, axis=1)))
    real = np.real(signal * phase[:, None])
    sign = np.where(real[:, 0] > 0, -1.0, 1.0)
    real *= sign[:, None]
    coils = np.conj(coils) * (np.conj(phase) * sign)[:, None]
    rms = np.sqrt(np.mean(real**2, axis=1))
    return real.T.reshape(n_frames, ny, nx), coils.T.reshape(n_coils, ny, nx), rms.reshape(ny, nx)


def constant_flip_angle(raw) -> float:
    """The flip angle [rad] of raw IR-bSSFP data with the same flip angle in every TR, as the
    three-parameter model and its T1/T2 conversion assume; InputError for a variable train."""
    protocol = raw.protocol
    if protocol.variable_flip_angles:
        angles = protocol.flip_angles()
        raise InputError(f"{raw.source}: the analytic IR-bSSFP model needs a constant flip angle; "
                         f"these data have per-TR flip angles from {angles.min():g} to "
                         f"{angles.max():g} degrees (blochmap reconstruct models such a train)")
    return float(np.radians(protocol.flip_angle_deg))


def frame_average(frame_of_tr: np.ndarray) -> np.ndarray:
    """(n_frames, n_TR) matrix averaging the TRs of each frame (−1 marks unused TRs)."""
    frame_of_tr = np.asarray(frame_of_tr)
    return np.real(binning_matrix(frame_of_tr, int(frame_of_tr.max()) + 1))


def _ir_bssfp_model(times: np.ndarray, average: np.ndarray | None) -> Model:
    """The frame-averaged model; ``average`` None: one TR per frame."""
    def frames(values):
        return values if average is None else values @ average.T

    def model(params):
        s_ss, s0, t1_star = params.T
        decay = np.exp(-times[None, :] / t1_star[:, None])
        mean_decay = frames(decay)
        mean_slope = frames(decay * times[None, :]) / t1_star[:, None] ** 2
        total = (s_ss + s0)[:, None]
        signal = s_ss[:, None] - total * mean_decay
        jacobian = np.stack([1 - mean_decay, -mean_decay, -total * mean_slope], axis=-1)
        return signal, jacobian
    return model


def fit_ir_bssfp(data, times, average: np.ndarray | None = None) -> FitResult:
    """(S_ss, S0, T1*) of S(t) = S_ss − (S_ss + S0)·exp(−t/T1*) (thesis eq. ibSSFP_signal_model).

    data (P, n_frames): real, demodulated, phase-corrected signal (negative right after the
    inversion, S_ss > 0 in the steady state); times [s] of the readouts since the inversion,
    (n_TR,); ``average`` (n_frames, n_TR) bins TRs into frames (:func:`frame_average`;
    default one TR per frame).
    """
    times = np.asarray(times, dtype=float)
    data = np.atleast_2d(np.asarray(data, dtype=float))
    if average is not None:
        average = np.asarray(average, dtype=float)
        used = np.any(average != 0, axis=0)
        times, average = times[used], average[:, used]
        if average.shape[0] == average.shape[1] and np.array_equal(average, np.eye(times.size)):
            average = None
    frames = times.size if average is None else average.shape[0]
    if data.shape[1] != frames or (average is not None and average.shape[1] != times.size):
        raise ValueError(f"data {data.shape}, frame average and {times.size} times do not fit together")

    def basis(tau):
        decay = np.exp(-times / tau)
        mean_decay = decay if average is None else average @ decay
        return np.stack([1 - mean_decay, -mean_decay], axis=1)

    tau, amplitudes, _ = grid_search(basis, time_constant_grid(times), data)
    model = _ir_bssfp_model(times, average)
    params = levenberg_marquardt(model, np.column_stack([amplitudes, tau]), data, positive=2)
    return _result(model, IR_BSSFP_PARAMETERS, params, data)


#: x = TI/T1 where g(T1) = T1·(2·exp(−TI/T1) − 1) stops increasing: 2·e^(−x)·(1 + x) = 1
_LOOK_LOCKER_TURN = 1.6783469900166608


def look_locker_relaxation(fit: FitResult, flip_angle, correlated: bool = True,
                           inversion_time: float = 0.0,
                           repetition_time: float | None = None) -> dict[str, np.ndarray]:
    """T1 [s], M0 and their uncertainties from the three-parameter fit of IR-FLASH frames,
    S(t) = A − B·exp(−t/T1*) with t counted from the first TR's start (Look–Locker; Deichmann &
    Haase 1992), A = S_ss and B = S_ss + S0 of :func:`fit_ir_bssfp` (the same curve).

    The train starts TI = ``inversion_time`` after an ideal inversion, with Mz recovered to
    M0·(1 − 2·exp(−TI/T1)) by plain T1 relaxation; during it the curve relaxes with T1* towards
    A = M0·sin α·T1*/T1.  So −S0/A = (T1/T1*)·(1 − 2·exp(−TI/T1)), i.e.

        T1·(2·exp(−TI/T1) − 1) = T1*·S0/S_ss,   M0 = S_ss·T1/(T1*·sin α),

    which for TI = 0 is the classic T1 = T1*·(B/A − 1), M0 = (B − A)/sin α.  For TI > 0 the left
    side g(T1) falls from 0 to its least value −0.373·TI as T1 grows to TI/1.678, then rises
    without bound (the branch continuous with TI = 0); both are solved by bisection.  A right
    side in (−0.373·TI, 0) — the train starts after the zero crossing — has a root on each
    branch: with ``repetition_time`` TR the one nearer the T1 that T1* and the flip angle give
    (1/T1* = 1/T1 − ln(cos α)/TR, the hard-pulse recursion) is taken, without it the upper one
    (T1 > 0.596·TI); below −0.373·TI there is no T1 (NaN).  For hard pulses and TI = 0, with t
    the start of each TR, the discrete recursion Mz_{n+1} = Mz_n·cos α·E1 + M0(1 − E1) is
    exactly such a curve with exp(−TR/T1*) = cos α·E1; the correction itself is the continuous
    (small TR/T1) limit (−0.3 % at TR 3 ms, 6°, T1 1 s).  Gradients (the implicit function's:
    dT1 = dq/g′(T1)) and σ as in :func:`ir_bssfp_relaxation`; also returns A, B [signal
    units]."""
    s_ss, s0, t1_star = (fit.value(name) for name in IR_BSSFP_PARAMETERS)
    sin = np.sin(np.asarray(flip_angle, dtype=float))
    zero = np.zeros_like(s0)
    ti = float(inversion_time)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        q = t1_star * s0 / s_ss
        dq = [-t1_star * s0 / s_ss**2, t1_star / s_ss, s0 / s_ss]
        if ti > 0:
            t1 = _look_locker_t1(q, ti, upper=True)
            if repetition_time is not None:  # two roots where q < 0: the one T1* agrees with
                lower = _look_locker_t1(q, ti, upper=False)
                cos = np.cos(np.asarray(flip_angle, dtype=float))
                from_t1_star = 1 / (1 / t1_star + np.log(cos) / repetition_time)
                closer = np.abs(np.log(lower / from_t1_star)) < np.abs(np.log(t1 / from_t1_star))
                t1 = np.where((q < 0) & np.isfinite(lower) & closer, lower, t1)
            x = ti / t1
            slope = 2 * np.exp(-x) * (1 + x) - 1  # g′(T1): > 0 on the upper branch, < 0 below
        else:
            t1, slope = q, np.ones_like(q)
        dt1 = [g / slope for g in dq]
        m0 = s_ss * t1 / (t1_star * sin)
        dm0 = [t1 / (t1_star * sin) + s_ss / (t1_star * sin) * dt1[0],
               s_ss / (t1_star * sin) * dt1[1],
               -s_ss * t1 / (t1_star**2 * sin) + s_ss / (t1_star * sin) * dt1[2]]
        quantities = {"T1": (t1, dt1), "M0": (m0 + zero, [g + zero for g in dm0])}
    out = _propagated(quantities, fit, correlated)
    out["A"], out["B"] = s_ss, s_ss + s0
    return out


def _look_locker_t1(q: np.ndarray, ti: float, upper: bool = True,
                    iterations: int = 100) -> np.ndarray:
    """T1 with T1·(2·exp(−TI/T1) − 1) = q (bisection, all pixels at once) on the branch
    TI/T1 < 1.678 (``upper``, where the left side rises) or TI/T1 > 1.678 (where it falls from 0,
    so only q in [−0.373·TI, 0) has a root); NaN where q has none there or is not finite."""
    turn = ti / _LOOK_LOCKER_TURN
    least = turn * (2 * np.exp(-_LOOK_LOCKER_TURN) - 1)
    finite = np.isfinite(q)
    q = np.where(finite, q, 0.0)
    if upper:  # g(T1) ≥ T1 − 2·TI, so g(q + 2·TI) ≥ q
        low, high = np.full(q.shape, turn), np.maximum(q + 2 * ti, turn)
    else:
        low, high = np.zeros(q.shape), np.full(q.shape, turn)
    for _ in range(iterations):
        middle = 0.5 * (low + high)
        value = middle * (2 * np.exp(-ti / np.maximum(middle, 1e-300)) - 1)
        above = value >= q if upper else value <= q  # the root lies below middle
        high, low = np.where(above, middle, high), np.where(above, low, middle)
    reachable = finite & (q >= least) & (upper | (q < 0))
    return np.where(reachable, 0.5 * (low + high), np.nan)


def ir_bssfp_relaxation(fit: FitResult, flip_angle, correlated: bool = True) -> dict[str, np.ndarray]:
    """T1, T2 [s], M0 and their uncertainties from an IR-bSSFP fit (Schmitt et al. 2004; thesis
    sec. "Verification of the Sequence Simulation"):

        T1 = T1*·(S0/S_ss)·cos(α/2),  T2 = T1*·sin²(α/2) / [1 − (S_ss/S0)·cos(α/2)],
        M0 = S0 / sin(α/2).

    (The thesis prints the T2 bracket as a factor; its σ_T2 formula and 1/T1* = cos²(α/2)/T1 +
    sin²(α/2)/T2 need it as the divisor used here.) σ² = g·Σ·gᵀ with the gradient g of each
    quantity; ``correlated=False`` keeps only the variances, which gives the thesis's σ formulas
    exactly. ``flip_angle`` [rad], a scalar or one per pixel (B1-corrected).
    """
    s_ss, s0, t1_star = (fit.value(name) for name in IR_BSSFP_PARAMETERS)
    half = np.asarray(flip_angle, dtype=float) / 2
    cos, sin2 = np.cos(half), np.sin(half) ** 2
    with np.errstate(divide="ignore", invalid="ignore"):
        denominator = 1 - s_ss / s0 * cos
        quantities = {
            "T1": (t1_star * s0 / s_ss * cos,
                   [-t1_star * s0 / s_ss**2 * cos, t1_star / s_ss * cos, s0 / s_ss * cos]),
            "T2": (t1_star * sin2 / denominator,
                   [t1_star * sin2 * cos / (s0 * denominator**2),
                    -t1_star * sin2 * s_ss * cos / (s0**2 * denominator**2), sin2 / denominator]),
            "M0": (s0 / np.sqrt(sin2), [np.zeros_like(s0), 1 / np.sqrt(sin2), np.zeros_like(s0)]),
        }
    return _propagated(quantities, fit, correlated)


def _propagated(quantities: dict, fit: FitResult, correlated: bool) -> dict[str, np.ndarray]:
    """{name: value, name_std: σ} for quantities {name: (value, gradient w.r.t. the fit's
    parameters)}: σ² = g·Σ·gᵀ (only the variances of Σ unless `correlated`)."""
    covariance = fit.covariance if correlated else fit.covariance * np.eye(fit.covariance.shape[-1])
    out = {}
    for name, (value, gradient) in quantities.items():
        gradient = np.stack(np.broadcast_arrays(*gradient), axis=-1)
        out[name] = value
        out[f"{name}_std"] = np.sqrt(np.maximum(np.einsum("pk,pkl,pl->p", gradient, covariance, gradient), 0))
    return out
