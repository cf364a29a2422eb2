"""What raw data need before the model sees them: the receiver phase and noise prewhitening.

**Receiver phase** (docs/physics.md, "Receiver phase"). A bSSFP train has RF phases
φ_n = 0, π, 0, …; the magnetisation alternates with them. A scanner's receiver (and BART's
simulation, and converted ISMRMRD files) follows the RF phase, so its data are already
demodulated, s_n ∝ e^{−iφ_n}·(Mx + iMy)_n (convention ``"rf"``); data written like the
magnetisation of ``blochmap simulate`` alternate (``"fixed"``) and are demodulated here. The
model always compares against the demodulated signal. ``"auto"`` decides from the data: the
k-space centre of consecutive TRs of one inversion is nearly the same complex number for the
convention that is right, and alternates in sign for the other, so the normalised lag-one
correlation

    C(x) = Re Σ_n ⟨x_n, x_{n+1}⟩ / Σ_n ‖x_n‖²       (x_n: centre samples of TR n, all coils)

is compared for x = s (``"rf"``) and x = e^{−iφ}·s (``"fixed"``); the larger wins.  Only pairs
of TRs whose centre samples lie at the same k-space point (radial: within
:data:`MAX_PAIR_DISTANCE`; Cartesian: on the same line) count: radial spokes all pass
through k = 0, but Cartesian lines do not, and the centre samples of two different lines are
unrelated numbers (a single shot with a new line every TR was decided 'fixed' on them,
T1 −100 % in some tubes).  When no pair
is left the data cannot tell, and the scanner convention ``"rf"`` is taken and said so.  With
one RF phase in every TR (FLASH: phase 0) the two conventions are the same data: ``"rf"``,
without looking at them.

**Prewhitening.** With the coil noise covariance Ψ = L Lᴴ of the noise scans (Cholesky), the
data become L⁻¹ s: uncorrelated noise of equal variance in every (virtual) coil, so the SVD
coil compression and the least-squares data term weight every coil by its real quality.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from blochmap.service.errors import InputError
from blochmap.service.io.raw import naming

AMBIGUOUS_MARGIN = 0.05
"""|C_rf − C_fixed| below this leaves the decision to the scanner convention ``"rf"``."""
CONTRADICTION_MARGIN = 0.5
"""A protocol's receiver_phase is warned about when the other convention's C exceeds its own by
more than this (a forced 'fixed' on BART-made data of the 'rf' kind: +0.91 against −0.91, the
maps garbage)."""
MAX_PAIR_DISTANCE = 1.0
"""[cycles/FOV] Largest distance between the centre samples of two radial TRs for the pair to
count in C (each within half a sample of k = 0).  Cartesian pairs count only on the same line:
two adjacent lines are 1 apart, and a receiver that alternates from TR to TR looks, on lines
acquired in order, like the object shifted by FOV/2 (a shifted phantom was decided the wrong
way round)."""


@dataclass(frozen=True)
class ReceiverDecision:
    """The receiver phase convention used, and why."""

    convention: str
    """``"rf"`` or ``"fixed"``."""
    how: str
    """``"given"`` (protocol), ``"detected"`` (from the data), ``"constant"`` (one RF phase in
    every TR, e.g. FLASH: both conventions are the same) or ``"undetectable"`` (no two
    consecutive TRs sample the same k-space point: the scanner convention is taken)."""
    correlation_rf: float = float("nan")
    """C(s) [1] of the centre samples as they are."""
    correlation_fixed: float = float("nan")
    """C(e^{−iφ}·s) [1] after demodulation with the RF phase."""

    def contradiction(self) -> str | None:
        """A warning when the protocol gave a convention that the data clearly contradict
        (:data:`CONTRADICTION_MARGIN`), else None."""
        if self.how != "given" or np.isnan(self.correlation_rf):
            return None
        own, other = ((self.correlation_rf, self.correlation_fixed) if self.convention == "rf"
                      else (self.correlation_fixed, self.correlation_rf))
        if other - own <= CONTRADICTION_MARGIN:
            return None
        opposite = "fixed" if self.convention == "rf" else "rf"
        return (f"warning: the protocol's receiver_phase '{self.convention}' contradicts the "
                f"data, which look like '{opposite}' (lag-one correlation of the k-space centre "
                f"{self.correlation_rf:+.2f} as read, {self.correlation_fixed:+.2f} demodulated); "
                f"with the wrong convention the maps are wrong. Leave receiver_phase out (or "
                f"\"auto\") to let the data decide")

    def describe(self) -> str:
        if self.how == "constant":
            return (f"receiver phase '{self.convention}' (the RF phase is the same in every TR, "
                    "so 'rf' and 'fixed' coincide)")
        if self.how == "given":
            return f"receiver phase '{self.convention}' (from the protocol)"
        if self.how == "undetectable":
            return (f"receiver phase '{self.convention}' (the scanner convention, not detected: "
                    f"no two consecutive TRs sample the same k-space point; set "
                    f"receiver_phase = \"fixed\" in a protocol file if the data alternate in "
                    f"sign from TR to TR)")
        return (f"receiver phase '{self.convention}' detected from the data (lag-one correlation "
                f"of the k-space centre {self.correlation_rf:+.2f} as read, "
                f"{self.correlation_fixed:+.2f} demodulated)")


def centre_samples(raw) -> tuple[np.ndarray, np.ndarray]:
    """(The sample nearest k = 0 of every acquisition (n_acquisitions, n_coils) complex, its
    k-space position (n_acquisitions, 2) [cycles/FOV]: a Cartesian line's centre is (0, line −
    ⌊ny/2⌋))."""
    rows = np.arange(raw.n_acquisitions)
    if raw.trajectory is None:
        index = np.full(raw.n_acquisitions, raw.n_samples // 2)
        lines = raw.phase_encode_lines - raw.image_shape[0] // 2
        positions = np.stack([np.zeros(raw.n_acquisitions), lines], axis=-1)
    else:
        index = np.argmin(np.linalg.norm(raw.trajectory, axis=-1), axis=1)
        positions = raw.trajectory[rows, index].astype(float)
    return raw.kspace[rows, :, index], positions


def lag_one_correlation(samples: np.ndarray, repetition: np.ndarray, group: np.ndarray,
                        positions: np.ndarray, max_distance: float = MAX_PAIR_DISTANCE) -> float:
    """C = Re Σ⟨x_r, x_{r+1}⟩ / Σ‖x_r‖² over consecutive TRs r of each group (inversion) whose
    centre ``positions`` (n_acquisitions, 2) [cycles/FOV] lie within ``max_distance``; the
    energy sums the TRs of those pairs.  NaN when no pair is left."""
    group = np.unique(group, return_inverse=True)[1].ravel()  # labels, not a count: 0xFFFF
    n_groups, n_tr = int(group.max()) + 1, int(repetition.max()) + 1
    per_tr = np.zeros((n_groups, n_tr, samples.shape[1]), complex)
    np.add.at(per_tr, (group, repetition), samples)
    pairs = np.zeros((n_groups, n_tr), bool)
    pairs[group, repetition] = True
    pairs = pairs[:, 1:] & pairs[:, :-1]
    where = np.full((n_groups, n_tr, 2), np.nan)
    where[group, repetition] = positions
    pairs &= np.linalg.norm(where[:, 1:] - where[:, :-1], axis=-1) <= max_distance
    if not pairs.any():
        return float("nan")
    paired = np.zeros((n_groups, n_tr), bool)
    paired[:, 1:] |= pairs
    paired[:, :-1] |= pairs
    lagged = np.sum(np.real(per_tr[:, 1:] * per_tr[:, :-1].conj())[pairs])
    energy = np.sum(np.abs(per_tr[paired]) ** 2)
    return float(lagged / energy) if energy > 0 else 0.0


def decide_receiver_phase(raw, phases: np.ndarray, check: bool = False) -> ReceiverDecision:
    """The convention of `raw` given the RF phase φ_n [rad] of every TR (module docstring); a
    convention the protocol gives is taken as it is, with the data's correlations kept to check
    it against (:meth:`ReceiverDecision.contradiction`) when ``check``."""
    given = raw.protocol.receiver_phase
    constant = np.all(np.exp(1j * np.asarray(phases)) == np.exp(1j * phases[0]))
    if given != "auto" and (constant or not check):  # one RF phase: nothing to contradict
        return ReceiverDecision(given, "given")
    if constant:
        return ReceiverDecision("rf", "constant")
    samples, positions = centre_samples(raw)
    group = raw.inversion * (int(raw.slice.max()) + 1) + raw.slice
    distance = 0.0 if raw.trajectory is None else MAX_PAIR_DISTANCE  # Cartesian: one line
    as_read = lag_one_correlation(samples, raw.repetition, group, positions, distance)
    if np.isnan(as_read):
        return ReceiverDecision("rf" if given == "auto" else given,
                                "undetectable" if given == "auto" else "given")
    demodulated = lag_one_correlation(samples * np.exp(-1j * phases)[raw.repetition, None],
                                      raw.repetition, group, positions, distance)
    if given != "auto":  # the data's view is kept to check the protocol against
        return ReceiverDecision(given, "given", as_read, demodulated)
    if abs(as_read - demodulated) < AMBIGUOUS_MARGIN:
        return ReceiverDecision("rf", "detected", as_read, demodulated)
    return ReceiverDecision("rf" if as_read > demodulated else "fixed", "detected", as_read, demodulated)


def with_receiver_phase(raw, decision: ReceiverDecision):
    """`raw` with the decided convention in its protocol (no array is copied)."""
    protocol = dataclasses.replace(raw.protocol, receiver_phase=decision.convention)
    return dataclasses.replace(raw, protocol=protocol)


NOISY_COIL_RATIO = 3.0
"""A coil whose k-space edge, relative to its own k-space centre, exceeds this many times the
median coil's is reported as noisy (:func:`coil_warnings`): 5.4× for one coil of 4 with 100×
the others' noise; 0.86–1.12 on the shared files, 32² phantoms and 10 % noise."""


def coil_warnings(raw) -> list:
    """Log lines for a coil that records only zeros and, without a noise scan, for a coil whose
    noise stands out: its median |sample| at the k-space edge (|k| ≥ 0.9 of the 99th
    percentile of |k|; Cartesian k from the sample and the line) over that at the centre
    (|k| ≤ 1), a noise-to-signal ratio that a coil's sensitivity scales away, above
    :data:`NOISY_COIL_RATIO` × the median coil's.  The coils are then weighted alike, which
    biased T2 by +20 % with one coil of 4 at 100× the noise (independent 24² data); the
    run goes on.  With a noise scan only the zeros are looked for (prewhitening weights the
    coils by their measured noise)."""
    silent = [coil for coil in range(raw.n_coils) if not raw.kspace[:, coil, :].any()]
    lines = [f"note: coil {coil} records only zeros (it adds nothing)" for coil in silent]
    if raw.noise_covariance is not None:
        return lines
    if raw.trajectory is not None:
        radius = np.linalg.norm(raw.trajectory, axis=-1)
    else:  # (k_x, k_y) of every sample of the Cartesian lines
        k_x = np.abs(np.arange(raw.n_samples) - raw.n_samples // 2).astype(float)
        k_y = np.abs(raw.phase_encode_lines - raw.image_shape[0] // 2).astype(float)
        radius = np.hypot(k_x[None, :], k_y[:, None])
    # the edge from a high percentile, so that a stray corner sample does not make it one;
    # only of the samples measured (an asymmetric echo's missing ones are zeros, not noise)
    measured = radius if raw.sampled is None else radius[raw.sampled]
    edge, centre = radius >= 0.9 * np.percentile(measured, 99), radius <= 1.0
    if raw.sampled is not None:
        edge &= raw.sampled
    ratios = []
    for coil in range(raw.n_coils):
        if coil in silent:
            continue
        values = np.abs(raw.kspace[:, coil, :])
        middle = float(np.median(values[centre]))
        ratios.append((coil, float(np.median(values[edge])) / middle if middle > 0 else np.inf))
    if len(ratios) >= 2:
        typical = float(np.median([ratio for _, ratio in ratios]))
        for coil, ratio in ratios:
            if typical > 0 and ratio > NOISY_COIL_RATIO * typical:
                lines.append(f"warning: coil {coil} looks noisy: its k-space edge against its "
                             f"centre is {ratio / typical:.3g}× the median coil's, and without "
                             f"a noise scan the coils are weighted alike, which biases the maps "
                             f"(T2 +20 % in a test with one coil of 4 at 100× the noise): give "
                             f"the noise scan (ISMRMRD noise acquisitions) with the data")
    return lines


def whitening_matrix(covariance: np.ndarray) -> np.ndarray:
    """W = L⁻¹ with Ψ = L Lᴴ, scaled so that the mean noise variance is kept (W Ψ Wᴴ = σ̄² I)."""
    try:
        lower = np.linalg.cholesky(covariance)
    except np.linalg.LinAlgError:
        smallest = float(np.linalg.eigvalsh(covariance).min())
        if smallest < -1e-9 * float(np.abs(np.diag(covariance)).max()):  # no noise makes that
            raise InputError(f"the noise covariance is not positive semi-definite (an "
                             f"eigenvalue of {smallest:.3g}): it is no covariance of noise "
                             "scans; cannot prewhiten") from None
        raise InputError("the noise covariance of the noise scans is singular (two coils "
                         "with the same noise, e.g. a duplicated channel?); cannot prewhiten"
                         ) from None
    mean_variance = float(np.mean(np.real(np.diag(covariance))))
    return np.linalg.inv(lower) * np.sqrt(mean_variance)


def coils_as_read(covariance: np.ndarray | None,
                  compression: np.ndarray | None) -> np.ndarray | None:
    """(n_coils read, n_model coils) B with c_read = B c_model: the coils the model estimates
    (prewhitened with :func:`whitening_matrix`, then compressed, virtual = compression @
    whitened) as the coils of the data read, B = W⁻¹ compressionᴴ; None when they are those
    already up to a unitary mix, which keeps every pixel's root-sum-of-squares (no noise
    covariance: the compression's rows are orthonormal).  M0 × the RSS of B c is M0 in the
    input data's units whether or not the file had noise scans (with W's RSS: 1.6–2.4× that)."""
    if covariance is None:
        return None
    back = np.linalg.inv(whitening_matrix(covariance))
    return back if compression is None else back @ np.asarray(compression).conj().T


def prewhiten(raw):
    """(`raw` with prewhitened k-space and no covariance, log message) — or (`raw`, None)
    when there is no noise covariance."""
    if raw.noise_covariance is None:
        return raw, None
    covariance = raw.noise_covariance
    with naming(raw.source or "raw data"):
        matrix = whitening_matrix(covariance)
    kspace = np.einsum("dc,acs->ads", matrix, raw.kspace).astype(np.complex64)
    std = np.sqrt(np.real(np.diag(covariance)))
    correlation = np.abs(covariance / np.outer(std, std))
    off_diagonal = correlation[~np.eye(len(std), dtype=bool)]
    message = (f"prewhitened {raw.n_coils} coils with the noise-scan covariance before coil "
               f"compression (noise std ratio {std.max() / std.min():.1f}, largest coil "
               f"correlation {off_diagonal.max() if off_diagonal.size else 0.0:.2f})")
    return dataclasses.replace(raw, kspace=kspace, noise_covariance=None), message
