"""The inner CG of a Gauss–Newton step run by all MPI ranks together, each on its share of the
unknowns (issue #12, "MPI as users start it").

With the temporal-subspace JᴴJ split by coils (workers/frames.py
:class:`~blochmap.workers.frames.DistributedSubspaceNormal`) every rank already holds the
projected derivative of all voxels and the coil maps of its own coils.  Here it also owns those
coils' rows of every CG vector; the map rows (R1, R2, M0[, B1]: a few images) are replicated
on every rank.  One CG iteration on rank r:

1. from the replicated map rows of p and its own coil rows, its partial (JᴴJ p): the ODE and
   M0 gradients summed over its coils, its coils' gradient rows (solver/subspace.py
   ``SubspaceBlock.apply_coefficients``), plus its share of the high-frequency penalty rows
   (penalised row i on rank i mod N);
2. one collective sum (workers/pool.py :meth:`~blochmap.workers.pool.Pool.sum`, in rank
   order, the same bits on every rank) of those map-row partials; every rank then forms the
   same map rows of JᴴJ p (scales, the B1 basis' adjoint) and adds α·Q·p;
3. the inner products sum the ranks' coil-row shares and add the replicated map rows' part:
   ⟨p, A p⟩ rides along with the sum of step 2, ⟨r, z⟩ and ⟨r, r⟩ take one more collective
   sum of two numbers; the CG loop itself is
   :func:`blochmap.solver.optimize.conjugate_gradient_counted`, the same on every rank.

So the coordinator's serial work per iteration — the CG vector arithmetic on all unknowns, the
Sobolev weightings, the penalty, sending the direction and summing the answers — is split or
replicated instead: what stays per rank is the map rows' arithmetic (P + 1 or P + 2 images).
The solution's coil rows come back to the coordinator once per step.

Bytes per iteration per worker, each way: 16·((P+1)·V + R·N_x·N_y) (R penalised rows) for the
map-row sum plus 16·2 for the inner products.
"""
from __future__ import annotations

import numpy as np

from blochmap.solver.optimize import conjugate_gradient_counted


class CoilShare:
    """One rank's share of the inner problem (JᴴJ + αQ + P)·dx = b: the replicated map rows
    and the rows of its own coils.

    ``block`` is the rank's :class:`~blochmap.solver.subspace.SubspaceBlock` (its coils),
    ``weighting`` their Sobolev weighting W, ``box`` the support's box, ``map_rows`` the
    :class:`~blochmap.solver.moba.MapRows` of the step, ``penalty`` the
    :class:`~blochmap.solver.moba.HighFrequencyPenalty` or None, ``l2_mask`` this share's
    rows of Q (:func:`share_rows` of the unknown's (n_maps + C, 1, 1)), ``summer`` the
    collective (``sum(values)`` → the total over all ranks) and ``rank``/``size`` this rank's
    place among the ``size`` ranks.
    """

    def __init__(self, block, weighting, box, map_rows, penalty, alpha: float, l2_mask,
                 summer, rank: int, size: int):
        self.block, self.weighting, self.box = block, weighting, box
        self.map_rows, self.penalty, self.alpha = map_rows, penalty, float(alpha)
        self.n_maps = map_rows.layout.size
        self.l2_mask = np.asarray(l2_mask)
        self.summer = summer
        n_penalised = 0 if penalty is None else len(penalty.rows)
        #: indices (into penalty.rows) of the penalised rows this rank applies
        self.penalised = [i for i in range(n_penalised) if i % size == rank]
        self.n_penalised = n_penalised
        self._last = None  # (v, A v, Σ_ranks ⟨v, A v⟩ of the coil rows) of the last apply

    def apply(self, v: np.ndarray) -> np.ndarray:
        """(JᴴJ + αQ + P) v on this rank's share ``v`` (n_maps + C_r, ny, nx)."""
        maps = v[: self.n_maps]
        direction, dm0 = self.map_rows.directions(maps)
        gradients, m0_gradient, coil_rows = self.block.apply_coefficients(
            direction, dm0, v[self.n_maps:], self.weighting, self.box)
        shape = maps.shape[1:]
        penalised = np.zeros((self.n_penalised, *shape), complex)
        if self.penalised:
            penalised[self.penalised] = self.penalty.rows_gradient(maps, self.penalised)
        coil_rows += self.alpha * self.l2_mask[self.n_maps:] * v[self.n_maps:]
        # ⟨v, (A v)⟩ of the coil rows rides along: CG asks for it next (:meth:`dots`)
        total = self.summer.sum(np.concatenate([gradients.ravel(), m0_gradient,
                                                penalised.ravel(),
                                                [np.vdot(v[self.n_maps:], coil_rows)]]))
        n_gradients = gradients.size
        n_voxels = m0_gradient.size
        out = np.empty(v.shape, complex)
        out[: self.n_maps] = self.map_rows.gather(
            total[:n_gradients].reshape(gradients.shape),
            total[n_gradients: n_gradients + n_voxels])
        if self.n_penalised:
            out[list(self.penalty.rows)] += total[n_gradients + n_voxels: -1].reshape(
                self.n_penalised, *shape)
        out[: self.n_maps] += self.alpha * self.l2_mask[: self.n_maps] * maps
        out[self.n_maps:] = coil_rows
        self._last = (v, out, total[-1])
        return out

    def dots(self, pairs) -> list:
        """Re⟨a, b⟩ of whole vectors from this rank's shares: the coil rows summed over the
        ranks, the replicated map rows added on every rank alike."""
        n = self.n_maps
        if len(pairs) == 1 and self._last is not None and pairs[0][0] is self._last[0] \
                and pairs[0][1] is self._last[1]:
            (a, b), = pairs  # ⟨p, A p⟩ right after A p: its coil part came with that sum
            return [np.vdot(a[:n], b[:n]).real + self._last[2].real]
        coil_parts = self.summer.sum(np.array([np.vdot(a[n:], b[n:]) for a, b in pairs]))
        return [np.vdot(a[:n], b[:n]).real + part.real for (a, b), part in zip(pairs, coil_parts)]

    def solve(self, b: np.ndarray, iterations: int, tolerance: float, preconditioner=None):
        """(dx share, CG iterations done) for this rank's share ``b`` of the right-hand side;
        every rank stops at the same iteration (the norms are the same bits everywhere)."""
        return conjugate_gradient_counted(self.apply, b, iterations, tolerance, preconditioner,
                                          self.dots)


def share_rows(values: np.ndarray, n_maps: int, coils: slice) -> np.ndarray:
    """The map rows and the rows of the coils ``coils`` of an unknown-shaped array."""
    return np.concatenate([values[:n_maps], values[n_maps + coils.start: n_maps + coils.stop]])
