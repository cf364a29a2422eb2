"""The Fourier normal operator FᴴF split by frames over MPI ranks: a drop-in for ToeplitzNormal.

FᴴF of a radial NUFFT acts on every frame on its own (one point-spread function per frame,
solver/fourier.py :class:`~blochmap.solver.fourier.ToeplitzNormal`), so the frames are cut into
contiguous blocks, one per rank (workers/partition.py ``contiguous_blocks``).  At set-up every
worker receives the trajectory of its block and builds its own Toeplitz embedding (for a
weighted NUFFT it receives the block of the already computed float32 spectrum instead, so the
weights need not be recovered from √w).  Per application the coordinator sends every worker its
frames of the coil images in complex64 (the Toeplitz convolution is single precision anyway),
convolves its own block meanwhile and places the answers in frame order: one round trip per
inner (CG or FISTA) iteration, and the values do not depend on the rank count (every frame goes through the
same single-precision operations, :func:`~blochmap.solver.fourier.toeplitz_convolve`).

Bytes per application for a worker holding F_w frames of C coil images of ny × nx pixels:
8·F_w·C·ny·nx sent and the same received.
"""
from __future__ import annotations

import time
from collections import defaultdict

import numpy as np

from blochmap.solver.bloch_model import FrameSensitivities
from blochmap.solver.fourier import (NUFFT, BoxSpectra, ToeplitzNormal, WeightedNUFFT,
                                     convolution_grid, toeplitz_convolve)
from blochmap.solver.moba import FrameSplitNormal, PointwiseDerivative
from blochmap.solver.subspace import SubspaceBlock, subspace_basis, subspace_kernels
from blochmap.solver.operators import LinearOperator
from blochmap.workers.partition import contiguous_blocks
from blochmap.workers.protocol import round_trip, summed


class ToeplitzBlock:
    """One rank's frames of FᴴF: the float32 Toeplitz spectrum (F_w, 1, 2ny, 2nx) of its block."""

    def __init__(self, trajectory, image_shape, weights=None, spectrum=None, summer=None):
        #: the collective sum of this worker (workers/pool.py ``WorkerSum``) for the shared CG
        self.summer = summer
        ny, nx = image_shape[-2:]
        if spectrum is None and len(trajectory) == 0:
            spectrum = np.zeros((0, 1, 2 * ny, 2 * nx), np.float32)
        if spectrum is None:
            spectrum = ToeplitzNormal(NUFFT(trajectory, image_shape, threads=1),
                                      weights).spectrum32
        self.spectrum = np.asarray(spectrum, np.float32)
        #: this block's spectra re-embedded for the support's box (the subspace kernels)
        self.box_spectra = BoxSpectra(self.spectrum)

    def toeplitz(self, images: np.ndarray) -> np.ndarray:
        """FᴴF of this block's coil images (F_w, C, ny, nx), complex64 in and out."""
        if images.shape[0] == 0:
            return np.asarray(images, np.complex64)
        return toeplitz_convolve(np.asarray(images, np.complex64), self.spectrum)

    def load_frames(self, signal, sensitivity, m0, support, coils, scale) -> None:
        """Keep this block's frames of JᴴJ at the Gauss–Newton point (workers/frames.py)."""
        from blochmap.workers.frames import FrameBlock

        self.frames = FrameBlock.at(self.toeplitz, signal, sensitivity, m0, support, coils, scale)

    def frame_normal(self, direction, dm0, dcoils) -> np.ndarray:
        """This block's partial JᴴJ (workers/frames.py ``FrameBlock.apply``)."""
        return self.frames.apply(direction, dm0, dcoils)

    def subspace_kernels(self, basis, box_shape) -> np.ndarray:
        """This block's share Σ_f conj(U_fk) U_fl S_f of the subspace kernels on the
        convolution grid of a support box of ``box_shape`` (by, bx), (K, K, L_y·L_x);
        ``basis`` holds the rows of U of this block's frames (solver/subspace.py).  From this
        block's spectra cropped once per box (solver/fourier.py ``BoxSpectra``: the crop is
        linear, so the ranks' shares add up to the cropped sum)."""
        if len(basis) == 0:  # no frames here: nothing to add
            grid_y, grid_x = convolution_grid(tuple(box_shape))
            return np.zeros((basis.shape[1], basis.shape[1], grid_y * grid_x), np.complex64)
        return subspace_kernels(basis, self.box_spectra(box_shape))

    def load_subspace(self, signal, sensitivity, m0, support, coils, kernels, scale, box,
                      image_shape, sobolev) -> None:
        """Keep this rank's coils of the subspace JᴴJ at the Gauss–Newton point: projected
        signals σ (K, V), sensitivities δ (P, K, V), M0 (V), the support and its coil maps
        (C_r, by, bx) on the support's ``box`` of an image of ``image_shape``, the box's
        kernels T̃, c_F² and the (s, l) of the coil weighting (workers/frames.py)."""
        from blochmap.workers.frames import coil_block_weighting

        pointwise = PointwiseDerivative(signal, m0, support, coils,
                                        FrameSensitivities(sensitivity))
        self.subspace = SubspaceBlock(pointwise, kernels, scale)
        self.subspace_box = box
        self.subspace_weighting = coil_block_weighting(slice(0, len(coils)), image_shape,
                                                       sobolev)

    def subspace_solve(self, b, alpha, l2_mask, penalty, iterations, tolerance, preconditioner,
                       map_rows, rank: int, size: int) -> np.ndarray:
        """Rank ``rank``'s part (of ``size``) of the shared inner CG (workers/solve.py): its
        share ``b`` of the right-hand side and ``l2_mask`` of Q in, its coils' rows of the
        solution out."""
        from blochmap.workers.solve import CoilShare

        share = CoilShare(self.subspace, self.subspace_weighting, self.subspace_box, map_rows,
                          penalty, alpha, l2_mask, self.summer, rank, size)
        solution, _ = share.solve(b, iterations, tolerance, preconditioner)
        return solution[map_rows.layout.size:]

    def subspace_normal(self, direction, dm0, coefficients) -> np.ndarray:
        """This rank's coils of the subspace JᴴJ from their coefficients ĉ, packed
        (workers/frames.py ``pack``)."""
        from blochmap.workers.frames import pack

        return pack(*self.subspace.apply_coefficients(direction, dm0, coefficients,
                                                      self.subspace_weighting,
                                                      self.subspace_box))


class NUFFTBlock:
    """One rank's frames of the NUFFT itself (the per-step forward model and Jᴴ of the data
    residual): a :class:`~blochmap.solver.fourier.NUFFT` of its trajectory block, one thread."""

    def __init__(self, trajectory, image_shape, tolerance: float):
        self.nufft = NUFFT(trajectory, image_shape, tolerance, threads=1) if len(trajectory) \
            else None
        self.oshape = (*image_shape[:-2], trajectory.shape[-2])
        self.ishape = tuple(image_shape)

    def nufft_forward(self, images: np.ndarray) -> np.ndarray:
        """F of this block's coil images (F_w, C, ny, nx) → (F_w, C, n) complex128."""
        return self.nufft(images) if self.nufft is not None else np.zeros(self.oshape, complex)

    def nufft_adjoint(self, data: np.ndarray) -> np.ndarray:
        """Fᴴ of this block's data (F_w, C, n) → (F_w, C, ny, nx) complex128."""
        return (self.nufft.adjoint(data) if self.nufft is not None
                else np.zeros(self.ishape, complex))

    def model_forward(self, signal, m0, support, coils) -> np.ndarray:
        """F of this block's coil images M0·s_f·c_j (the forward model of solver/moba.py) from
        its frame signals ``signal`` (F_w, V), ``m0`` (V), ``support`` and ``coils``
        (C, ny, nx) → (F_w, C, n): the images are formed here, not sent."""
        return self.nufft_forward(PointwiseDerivative(signal, m0, support, coils,
                                                      None).coil_images())

    def model_adjoint(self, data, signal, sensitivity, m0, support, coils,
                      scale: float) -> np.ndarray:
        """Dᴴ(scale·Fᴴ data) over this block's frames (solver/moba.py ``PointwiseDerivative``
        of its signals (F_w, V) and sensitivities (P, F_w, V)): the partial Jᴴ of the data
        residual, packed (workers/frames.py ``pack``); the blocks' partials add up."""
        from blochmap.workers.frames import pack

        pointwise = PointwiseDerivative(signal, m0, support, coils,
                                        FrameSensitivities(sensitivity))
        return pack(*pointwise.adjoint(scale * self.nufft_adjoint(data)))


class FrameSplitNUFFT(LinearOperator):
    """A :class:`~blochmap.solver.fourier.NUFFT` with its frames spread over the ranks of
    ``pool`` in the contiguous blocks ``blocks``: every rank plans and transforms its own
    frames (the same per-frame finufft plans as the serial operator, so the same values),
    the coordinator sends the images or data of each block and places the answers.  Where its
    frames are the Bloch frames the model's forward and Jᴴ of the residual run by frames too
    (:meth:`forward_pointwise`, :meth:`adjoint_pointwise`: the ranks form their own coil
    images and Dᴴ sums).  Its normal is ``normal`` (the distributed Toeplitz FᴴF).  ``stats``
    counts calls, seconds and bytes per task ("nufft_forward", "nufft_adjoint",
    "model_forward", "model_adjoint").

    Bytes per plain call for a worker holding F_w frames of C coils, n samples: 16·F_w·C·ny·nx
    one way and 16·F_w·C·n the other (the model's calls: their docstrings).
    """

    def __init__(self, nufft: NUFFT, pool, blocks, normal, stats):
        super().__init__(nufft.ishape, nufft.oshape)
        self.nufft, self.pool, self.blocks, self._normal = nufft, pool, blocks, normal
        self.stats = stats
        self.model = pool.new_model_id()
        frames = nufft.trajectory.reshape(-1, *nufft.trajectory.shape[-2:])
        tail = (int(np.prod(nufft.batch_shape)), *nufft.n_modes)
        for rank in pool.workers:
            block = self.blocks[rank]
            pool.send(rank, "open_nufft", self.model,
                      (frames[block], (block.stop - block.start, *tail), nufft.tolerance))
        mine = self.blocks[0]
        self.local = NUFFTBlock(frames[mine], (mine.stop - mine.start, *tail), nufft.tolerance)
        self._frames_in = (frames.shape[0], *tail)
        self._frames_out = (frames.shape[0], tail[0], nufft.oshape[-1])

    def _split(self, kind: str, values: np.ndarray, shape, out_shape) -> np.ndarray:
        values = np.reshape(values, shape)
        answers = round_trip(self.pool, kind, self.model,
                             lambda rank: (values[self.blocks[rank]],),
                             lambda: getattr(self.local, kind)(values[self.blocks[0]]),
                             self.stats[kind])
        return self._placed(answers, out_shape)

    def _placed(self, answers, out_shape) -> np.ndarray:
        """The ranks' answers for their frame blocks, in frame order."""
        out = np.empty(out_shape, complex)
        for block, answer in zip(self.blocks, answers):
            out[block] = answer
        return out

    def _apply(self, x):
        return self._split("nufft_forward", x, self._frames_in,
                           self._frames_out).reshape(self.oshape)

    def splits_frames_of(self, pointwise) -> bool:
        """Whether this NUFFT's frames are those of ``pointwise`` (solver/moba.py
        ``PointwiseDerivative``): then the model's forward and Jᴴ run by frames on the ranks
        (:meth:`forward_pointwise`, :meth:`adjoint_pointwise`)."""
        return (self._frames_in[0] == pointwise.signal.shape[0]
                and self._frames_in[1:] == pointwise.coils.shape)

    def forward_pointwise(self, pointwise) -> np.ndarray:
        """F of the coil images M0·s_f·c_j of ``pointwise``: every rank forms and transforms
        its own frames from their signals, M0 and the coil maps (16·(F_w·V + V + C·ny·nx)
        bytes to a worker instead of its 16·F_w·C·ny·nx of images); the same values as F of
        the images (the same operations)."""
        signal, m0, support, coils = (pointwise.signal, pointwise.m0, pointwise.support,
                                      pointwise.coils)
        answers = round_trip(self.pool, "model_forward", self.model,
                             lambda rank: (signal[self.blocks[rank]], m0, support, coils),
                             lambda: self.local.model_forward(signal[self.blocks[0]], m0,
                                                              support, coils),
                             self.stats["model_forward"])
        return self._placed(answers, self._frames_out).reshape(self.oshape)

    def adjoint_pointwise(self, data, pointwise, scale: float) -> tuple:
        """Dᴴ(scale·Fᴴ data) of ``pointwise`` (all frames) → (ODE gradients (P, V), M0
        gradient (V), coil gradient (C, ny, nx)): every rank takes its frames of the data,
        signals and sensitivities and returns its partial sums, added in rank order.  A
        worker gets 16·(F_w·C·n + (P+1)·F_w·V + V + C·ny·nx) bytes (its data, signals,
        sensitivities, M0, the coil maps) and sends 16·((P+1)·V + C·ny·nx) back, instead of
        its 16·F_w·C·ny·nx of Fᴴ images."""
        from blochmap.workers.frames import unpack

        data = np.reshape(data, self._frames_out)
        signal, m0, support, coils = (pointwise.signal, pointwise.m0, pointwise.support,
                                      pointwise.coils)
        sensitivity = pointwise.products.frame_sensitivities()

        def payload(rank):
            block = self.blocks[rank]
            return (data[block], signal[block], sensitivity[:, block], m0, support, coils,
                    scale)
        answers = round_trip(self.pool, "model_adjoint", self.model, payload,
                             lambda: self.local.model_adjoint(*payload(0)),
                             self.stats["model_adjoint"])
        return unpack(summed(answers), len(sensitivity), m0.size, coils.shape)

    def _adjoint(self, y):
        return self._split("nufft_adjoint", y, self._frames_out,
                           self._frames_in).reshape(self.ishape)

    def normal(self) -> LinearOperator:
        return self._normal

    def close(self) -> None:
        """Drop the NUFFT blocks on the workers."""
        for rank in self.pool.workers:
            self.pool.send(rank, "close", self.model)


def distributed_normal(fourier, pool) -> LinearOperator:
    """FᴴF of ``fourier`` with its frames spread over ``pool``'s ranks (Cartesian: serial).

    ``fourier`` is a :class:`~blochmap.solver.fourier.NUFFT` or a
    :class:`~blochmap.solver.fourier.WeightedNUFFT` (its normal a ToeplitzNormal built with the
    weights); anything else (Cartesian) keeps its own normal.
    """
    if isinstance(fourier, NUFFT):
        return DistributedToeplitzNormal(fourier, pool)
    if isinstance(fourier, WeightedNUFFT):
        return DistributedToeplitzNormal(fourier.nufft, pool,
                                         spectrum=fourier.normal().spectrum32)
    return fourier.normal()


class DistributedToeplitzNormal(FrameSplitNormal):
    """:class:`~blochmap.solver.fourier.ToeplitzNormal` values with the frames spread over the ranks.

    ``spectrum`` (F, 1, 2ny, 2nx) float32, if given, replaces the per-rank point-spread
    functions (weighted NUFFT).  ``stats`` counts calls, wall seconds, seconds of the
    coordinator's own block ("local"), of converting, posting and delivering the blocks
    ("send"), of waiting for and placing the answers ("receive") and the array bytes sent and
    received.
    """

    def __init__(self, nufft: NUFFT, pool, spectrum: np.ndarray | None = None):
        super().__init__(nufft.ishape, nufft.ishape)
        self.pool = pool
        self.model = pool.new_model_id()
        self.stats = defaultdict(lambda: defaultdict(float))
        frames = nufft.trajectory.reshape(-1, *nufft.trajectory.shape[-2:])
        self._image_block = (int(np.prod(nufft.batch_shape)), *nufft.n_modes)
        self.blocks = contiguous_blocks(frames.shape[0], pool.size)
        start = time.perf_counter()
        for rank in pool.workers:
            block = self.blocks[rank]
            shape = (block.stop - block.start, *self._image_block)
            part = None if spectrum is None else spectrum[block]
            pool.send(rank, "open_normal", self.model, (frames[block], shape, None, part))
        mine = self.blocks[0]
        self.local = ToeplitzBlock(frames[mine], (mine.stop - mine.start, *self._image_block),
                                   spectrum=None if spectrum is None else spectrum[mine])
        self.stats["open"]["seconds"] += time.perf_counter() - start

    def _apply(self, x):
        images = np.reshape(x, (-1, *self._image_block)).astype(np.complex64)
        answers = round_trip(self.pool, "toeplitz", self.model,
                             lambda rank: (images[self.blocks[rank]],),
                             lambda: self.local.toeplitz(images[self.blocks[0]]),
                             self.stats["toeplitz"])
        out = np.empty(images.shape, np.complex128)
        for block, answer in zip(self.blocks, answers):
            out[block] = answer
        return out.reshape(self.ishape)

    _adjoint = _apply

    def _build_adjoint(self) -> LinearOperator:
        return self

    def normal(self) -> LinearOperator:
        return self @ self

    def jacobian_normal(self, derivative) -> LinearOperator:
        """The whole JᴴJ of ``derivative`` split over the ranks (workers/frames.py): in its
        temporal subspace by coils when the operator's ``subspace_tolerance`` asks for one and
        it is small enough, else exactly over these frame blocks; None when the Toeplitz
        frames are not the Bloch frames (then D stays on rank 0)."""
        from blochmap.workers.frames import DistributedJacobianNormal, DistributedSubspaceNormal

        if self.blocks[-1].stop != derivative.signal.shape[0]:
            return None
        tolerance = derivative.operator.subspace_tolerance
        basis = subspace_basis(derivative, tolerance) if tolerance else None
        if basis is not None:
            return DistributedSubspaceNormal(derivative, self, basis)
        return DistributedJacobianNormal(derivative, self)

    def split_fourier(self, fourier):
        """``fourier`` (the NUFFT this normal was built from) with its frames spread over the
        ranks like this normal's (:class:`FrameSplitNUFFT`); anything else unchanged."""
        if type(fourier) is not NUFFT:
            return fourier
        return FrameSplitNUFFT(fourier, self.pool, self.blocks, self, self.stats)

    def close(self) -> None:
        """Drop the Toeplitz blocks on the workers."""
        for rank in self.pool.workers:
            self.pool.send(rank, "close", self.model)
