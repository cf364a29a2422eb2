"""The whole Gauss–Newton normal operator JᴴJ split by frames over MPI ranks.

JᴴJ = Σ_f D_fᴴ (c_F² F_fᴴF_f) D_f (solver/moba.py, thesis sec. "Derivative Operator and Its
Adjoint"): the pointwise derivative D, the Toeplitz FᴴF and Dᴴ all act frame by frame, only the
final sums over frames (M0 row, coil gradient, the Jᴴ residual per voxel) couple them.  So every
rank takes the contiguous frame block of its Toeplitz block (workers/fourier.py) and computes
its partial D_rᴴ T_r D_r; the coordinator keeps the parts that are not per frame — parameter
scaling, the B1 and coil Sobolev weightings W and their adjoints — and sums the partials in rank
order (deterministic; equal to the serial operator up to the order of the frame sums).

Once per Gauss–Newton step (:meth:`DistributedJacobianNormal.__init__`) every worker receives
its frames of the signals s_f (F_w, V) and sensitivities ∂s_f/∂p (P, F_w, V), the M0 of the
support voxels (V), the coil maps (C, ny, nx), the support and c_F².  The sensitivities come
from the voxel tiles of the distributed Bloch model through the coordinator: 16·P·F·V_w bytes up
and 16·P·F_w·V bytes down per worker.  Per application the coordinator sends the pointwise
direction — ODE directions (P, V), dM0 (V), coil images W dĉ (C, ny, nx) — and receives the
partial gradients of the same shapes: 16·((P+1)·V + C·ny·nx) bytes each way per worker.
"""
from __future__ import annotations

import time

import numpy as np

from blochmap.solver.bloch_model import FrameSensitivities
from blochmap.solver.coils import SobolevWeighting
from blochmap.solver.moba import PointwiseDerivative
from blochmap.solver.operators import LinearOperator
from blochmap.solver.subspace import (SubspaceBlock, SubspaceOperator, box_shape,
                                      projected_derivative, support_box)
from blochmap.workers.partition import contiguous_blocks
from blochmap.workers.protocol import payload_bytes, round_trip, summed
from blochmap.workers.solve import CoilShare, share_rows


class FrameBlock:
    """One rank's frames of JᴴJ at the current Gauss–Newton point (pure numpy, no MPI): the
    serial algebra of solver/moba.py over a block of frames, Dᴴ (c_F² F_rᴴF_r) D with D the
    :class:`~blochmap.solver.moba.PointwiseDerivative` of these frames.

    ``toeplitz``: FᴴF of this block's coil images (complex64 in and out,
    :meth:`blochmap.workers.fourier.ToeplitzBlock.toeplitz`); ``scale`` c_F².
    """

    def __init__(self, toeplitz, pointwise: PointwiseDerivative, scale: float):
        self.toeplitz, self.pointwise, self.scale = toeplitz, pointwise, float(scale)

    @classmethod
    def at(cls, toeplitz, signal, sensitivity, m0, support, coils, scale: float) -> "FrameBlock":
        """The block of frame signals ``signal`` (F_w, V) and sensitivities ``sensitivity``
        (P, F_w, V) of the support voxels, with their ``m0`` (V,), ``support`` (ny, nx) and
        ``coils`` (C, ny, nx)."""
        pointwise = PointwiseDerivative(signal, m0, support, coils, FrameSensitivities(sensitivity))
        return cls(toeplitz, pointwise, scale)

    def apply(self, direction, dm0, dcoils):
        """Partial Dᴴ (c_F² F_rᴴF_r) D of the pointwise direction (solver/moba.py
        ``_Derivative.directions``) → (ODE gradients (P, V), M0 gradient (V), coil gradient
        (C, ny, nx)), the frame sums over this block only, packed in one vector (:func:`unpack`)."""
        images = self.pointwise.images(direction, dm0, dcoils)
        g = np.asarray(self.toeplitz(images), np.complex128) * self.scale
        return pack(*self.pointwise.adjoint(g))


def unpack(values: np.ndarray, n_params: int, n_voxels: int, coil_shape) -> tuple:
    """(ODE gradients (P, V), M0 gradient (V), coil gradient) from :meth:`FrameBlock.apply`."""
    gradients = values[: n_params * n_voxels].reshape(n_params, n_voxels)
    m0_gradient = values[n_params * n_voxels: (n_params + 1) * n_voxels]
    return gradients, m0_gradient, values[(n_params + 1) * n_voxels:].reshape(coil_shape)


class DistributedJacobianNormal(LinearOperator):
    """JᴴJ of ``derivative`` (solver/moba.py ``_Derivative``) with the frames spread over the
    ranks of ``normal`` (a :class:`~blochmap.workers.fourier.DistributedToeplitzNormal`), whose frame
    blocks and Toeplitz blocks it reuses.  ``stats["normal"]`` counts calls, wall seconds, the
    coordinator's own block ("local"), its pointwise direction and gathering ("serial": W,
    Wᴴ, scaling) and the bytes moved; ``stats["load"]`` the per-step set-up."""

    def __init__(self, derivative, normal):
        super().__init__(derivative.ishape, derivative.ishape)
        self.derivative, self.pool, self.blocks = derivative, normal.pool, normal.blocks
        self.model, self.stats = normal.model, normal.stats
        start = time.perf_counter()
        operator, pointwise = derivative.operator, derivative.pointwise
        sensitivities = pointwise.products.frame_sensitivities()
        shared = (pointwise.m0, operator.support, pointwise.coils, operator.fourier_scale ** 2)
        for rank in self.pool.workers:
            block = self.blocks[rank]
            payload = (pointwise.signal[block], sensitivities[:, block], *shared)
            self.stats["load"]["bytes_sent"] += payload_bytes(payload)
            self.pool.send(rank, "load_frames", self.model, payload)
        mine = self.blocks[0]
        self.local = FrameBlock.at(normal.local.toeplitz, pointwise.signal[mine],
                                   sensitivities[:, mine], *shared)
        self.stats["load"]["calls"] += 1
        self.stats["load"]["seconds"] += time.perf_counter() - start

    def _apply(self, dx):
        stats = self.stats["normal"]  # the round trip counts calls and its seconds
        start = time.perf_counter()
        direction = self.derivative.directions(dx)
        serial = time.perf_counter() - start
        answers = round_trip(self.pool, "frame_normal", self.model, lambda rank: direction,
                             lambda: self.local.apply(*direction), stats)
        total = summed(answers)
        gather_start = time.perf_counter()
        out = self.derivative.gather(*unpack(total, len(direction[0]), direction[1].size,
                                             direction[2].shape))
        serial += time.perf_counter() - gather_start
        stats["serial_seconds"] += serial
        stats["seconds"] += serial
        return out

    _adjoint = _apply

    def _build_adjoint(self) -> LinearOperator:
        return self


def coil_block_weighting(block: slice, image_shape, sobolev: tuple):
    """The Sobolev coil weighting W (solver/coils.py) of the coils ``block`` of an image of
    ``image_shape`` with the coordinator's (s, l)."""
    return SobolevWeighting((block.stop - block.start, *image_shape), *sobolev)


def pack(gradients, m0_gradient, coil_gradient) -> np.ndarray:
    """One vector of a block's partial JᴴJ (:func:`unpack` reverses it)."""
    return np.concatenate([gradients.ravel(), m0_gradient, coil_gradient.ravel()])


class DistributedSubspaceNormal(SubspaceOperator):
    """JᴴJ ≈ D̃ᴴ (c_F² T̃) D̃ in the temporal subspace ``basis`` (solver/subspace.py) with the
    coils spread over the ranks of ``normal`` (a
    :class:`~blochmap.workers.fourier.DistributedToeplitzNormal`).

    Per Gauss–Newton step every rank sums the K × K kernels of its frames on the support's box
    (task ``subspace_kernels``: it holds their point-spread functions, whose spectra it
    re-embeds for the box once, solver/fourier.py ``BoxSpectra``; 8·K²·L_y·L_x bytes back for
    the box's convolution grid), the coordinator adds them in rank order and sends every
    worker the box's T̃, the projected signals σ (K, V) and sensitivities δ (P, K, V), M0, the
    box's support and its block of the coil maps (``load_subspace``).  Per application every rank gets its coils'
    coefficients ĉ, applies their Sobolev weighting W, convolves their coefficient images
    (2·K·C_r FFTs on the box's convolution grid, ≈ 2by × 2bx) and returns the ODE and M0
    gradients summed over its coils and Wᴴ of its coils' gradient: 16·((P+1)·V + C_r·ny·nx)
    bytes each way per worker.
    ``stats`` as for :class:`DistributedJacobianNormal` (plus "kernels": the kernel round)."""

    def __init__(self, derivative, normal, basis: np.ndarray):
        super().__init__(derivative.ishape, derivative.ishape)
        self.derivative, self.basis, self.pool = derivative, basis, normal.pool
        self.model, self.stats = normal.model, normal.stats
        start = time.perf_counter()
        load = self.stats["load"]
        # every rank forms its own share on the support's box, from its frames' spectra
        # cropped once per box (solver/fourier.py BoxSpectra): the shares sent back and summed
        # here are the box's size (K²·L_y·L_x, not K²·4·ny·nx), and no rank does K² FFTs
        self.box = support_box(derivative.pointwise.support)
        shape = box_shape(self.box)
        partials = round_trip(self.pool, "subspace_kernels", self.model,
                              lambda rank: (basis[normal.blocks[rank]], shape),
                              lambda: normal.local.subspace_kernels(basis[normal.blocks[0]],
                                                                    shape),
                              self.stats["kernels"])
        kernels = summed(partials)
        pointwise = projected_derivative(derivative.pointwise, basis, self.box)
        support = derivative.pointwise.support
        coils = pointwise.coils
        # even: rank 0's serial work lies between the rounds, when the workers wait anyway
        self.coils = contiguous_blocks(len(coils), self.pool.size)
        weighting = derivative.operator.coil_weighting
        shared = (pointwise.signal, pointwise.products.frame_sensitivities(), pointwise.m0,
                  pointwise.support)
        scale = derivative.operator.fourier_scale ** 2
        sobolev = (weighting.s, weighting.l)
        for rank in self.pool.workers:
            payload = (*shared, coils[self.coils[rank]], kernels, scale, self.box,
                       support.shape, sobolev)
            load["bytes_sent"] += payload_bytes(payload)
            self.pool.send(rank, "load_subspace", self.model, payload)
        mine = PointwiseDerivative(pointwise.signal, pointwise.m0, pointwise.support,
                                   coils[self.coils[0]], pointwise.products)
        self.local = SubspaceBlock(mine, kernels, scale)
        self.weighting = coil_block_weighting(self.coils[0], support.shape, sobolev)
        load["calls"] += 1
        load["seconds"] += time.perf_counter() - start

    def _apply(self, dx):
        stats = self.stats["normal"]
        start = time.perf_counter()
        direction, dm0 = self.derivative.map_directions(dx)
        coefficients = self.derivative.coil_rows(dx)
        serial = time.perf_counter() - start
        answers = round_trip(
            self.pool, "subspace_normal", self.model,
            lambda rank: (direction, dm0, coefficients[self.coils[rank]]),
            lambda: pack(*self.local.apply_coefficients(direction, dm0,
                                                        coefficients[self.coils[0]],
                                                        self.weighting, self.box)), stats)
        gather_start = time.perf_counter()
        gradients, m0_gradient = np.zeros(direction.shape, complex), np.zeros(dm0.shape, complex)
        coil_rows = np.empty(coefficients.shape, complex)
        for block, answer in zip(self.coils, answers):
            part = unpack(answer, len(direction), dm0.size, coefficients[block].shape)
            gradients += part[0]
            m0_gradient += part[1]
            coil_rows[block] = part[2]
        out = self.derivative.gather_maps(gradients, m0_gradient, coil_rows)
        serial += time.perf_counter() - gather_start
        stats["serial_seconds"] += serial
        stats["seconds"] += serial
        return out

    _adjoint = _apply

    def solve(self, b, alpha, l2_mask, penalty, iterations, tolerance, preconditioner=None):
        """CG on (JᴴJ + αQ + P)·dx = b run by all ranks, each on its coils' rows of the
        unknowns (workers/solve.py): (dx, iterations done), as
        :func:`blochmap.solver.optimize.conjugate_gradient_counted` gives for the serial
        operator up to the order of the sums."""
        start = time.perf_counter()
        stats = self.stats["solve"]
        map_rows = self.derivative.map_rows
        n_maps = map_rows.layout.size
        sequences = {}
        size = self.pool.size
        for rank in self.pool.workers:
            block = self.coils[rank]
            payload = (share_rows(b, n_maps, block), alpha, share_rows(l2_mask, n_maps, block),
                       penalty, iterations, tolerance, preconditioner, map_rows, rank, size)
            stats["bytes_sent"] += payload_bytes(payload)
            sequences[rank] = self.pool.send(rank, "subspace_solve", self.model, payload)
        mine = CoilShare(self.local, self.weighting, self.box, map_rows, penalty, alpha,
                         share_rows(l2_mask, n_maps, self.coils[0]), self.pool, 0, size)
        share, done = mine.solve(share_rows(b, n_maps, self.coils[0]), iterations, tolerance,
                                 preconditioner)
        dx = np.empty(b.shape, complex)
        dx[:n_maps] = share[:n_maps]
        dx[n_maps + self.coils[0].start: n_maps + self.coils[0].stop] = share[n_maps:]
        for rank in self.pool.workers:
            block = self.coils[rank]
            dx[n_maps + block.start: n_maps + block.stop] = self.pool.receive(rank,
                                                                             sequences[rank])
        stats["calls"] += 1
        stats["iterations"] += done
        stats["seconds"] += time.perf_counter() - start
        return dx, done
