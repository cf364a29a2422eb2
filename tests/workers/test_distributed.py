"""The distributed Bloch model of workers/distributed.py without MPI.

Two stand-in pools: ``SingleRankPool`` (no workers, as in tests/workers/mpi_checks.py) and
``InProcessPool``, whose "worker ranks" are TileModels in this process reached through pickled
copies of every payload and answer, so the scatter/gather over ranks runs as under MPI.  The
reference is the serial :class:`~blochmap.solver.bloch_model.BlochSignalModel`: bit for bit on
the same tile (one CVODE system), to the ODE tolerance across tilings (shared step control).
"""
import pickle

import numpy as np
import pytest

from blochmap.solver import protocols
from blochmap.solver.bloch_model import BlochSetup, BlochSignalModel, binning_matrix
from blochmap.solver.parameters import Param
from blochmap.solver.pulses import PulseShape
from blochmap.workers.distributed import DistributedBlochModel, TileModel
from blochmap.workers.partition import partition
from helpers.pools import SingleRankPool

N_VOXELS, N_TR, N_FRAMES = 23, 40, 8
OUTPUTS = ("signal", "jvp", "vjp", "norms", "sensitivities")


class InProcessPool:
    """``size`` ranks in this process: rank r > 0 keeps its TileModels, every payload and
    answer is copied through pickle (as the MPI pool does), answers are kept until received."""

    def __init__(self, size: int):
        self.size = size
        self.models = {rank: {} for rank in range(1, size)}
        self.tasks = []
        self._answers = {}
        self._sequence = 0
        self._ids = 0

    @property
    def workers(self) -> range:
        return range(1, self.size)

    def new_model_id(self) -> int:
        self._ids += 1
        return self._ids

    def send(self, rank, kind, model, payload=()) -> int:
        self._sequence += 1
        self.tasks.append((rank, kind))
        payload = pickle.loads(pickle.dumps(payload))
        models = self.models[rank]
        if kind == "open":
            models[model] = TileModel(*payload)
        elif kind == "close":
            models.pop(model, None)
        else:
            answer = getattr(models[model], kind)(*payload)
            self._answers[rank, self._sequence] = pickle.loads(pickle.dumps(answer))
        return self._sequence

    def deliver(self) -> None:
        pass

    def receive(self, rank, sequence):
        return self._answers.pop((rank, sequence))


def small_setup() -> BlochSetup:
    """IR-bSSFP, 40 TRs binned into 8 frames, R1/R2/B1 estimated."""
    sequence = protocols.ir_bssfp(4.5e-3, 2.25e-3, np.radians(45.0), N_TR,
                                  PulseShape("sinc", 0.9e-3, 3.5, 0.46))
    binning = binning_matrix(np.arange(N_TR) // (N_TR // N_FRAMES), N_FRAMES,
                             sequence.receiver_phases())
    return BlochSetup(sequence, binning, None, (Param.R1, Param.R2, Param.B1), 1e-7, 1e-9)


SETUP = small_setup()
N_PARAMS = len(SETUP.parameters)


def tissue(rng, n=N_VOXELS):
    return 1 / rng.uniform(0.3, 2.0, n), 1 / rng.uniform(0.04, 0.3, n), rng.uniform(0.8, 1.2, n)


def probes(rng, n=N_VOXELS):
    """A direction (P, V), a residual (F, V) and weights (V,)."""
    direction = rng.standard_normal((N_PARAMS, n)) + 1j * rng.standard_normal((N_PARAMS, n))
    residual = rng.standard_normal((N_FRAMES, n)) + 1j * rng.standard_normal((N_FRAMES, n))
    return direction, residual, rng.uniform(0.1, 2.0, n)


def serial_outputs(voxels, direction, residual, weights) -> dict:
    signal, products = BlochSignalModel(SETUP).linearize(*voxels)
    return {"signal": signal, "jvp": products.jvp(direction), "vjp": products.vjp(residual),
            "norms": products.column_norms(weights),
            "sensitivities": products.frame_sensitivities()}


def distributed_outputs(model, voxels, direction, residual, weights) -> dict:
    signal, products = model.linearize(*voxels)
    return {"signal": signal, "jvp": products.jvp(direction), "vjp": products.vjp(residual),
            "norms": products.column_norms(weights),
            "sensitivities": products.frame_sensitivities()}


def relative(a, b) -> float:
    return float(np.max(np.abs(a - b)) / np.max(np.abs(b)))


# --- TileModel ---------------------------------------------------------------------------------

def test_tile_model_tiles_are_the_serial_model_on_their_voxels():
    """Tiles are contiguous column blocks of the rank's voxels; each one is a serial model of
    its voxels (bit for bit); column_norms gives each tile's squared norms, one row per tile."""
    rng = np.random.default_rng(1)
    voxels = tissue(rng)
    direction, residual, weights = probes(rng)
    sizes = (8, 8, 7)
    tiles = TileModel(SETUP)
    signal = tiles.linearize(*voxels, sizes)
    assert signal.shape == (N_FRAMES, N_VOXELS)
    jvp, vjp = tiles.jvp(direction), tiles.vjp(residual)
    norms, sensitivities = tiles.column_norms(weights), tiles.sensitivities()
    assert norms.shape == (3, N_PARAMS)
    bounds = np.concatenate([[0], np.cumsum(sizes)])
    for tile, (a, b) in enumerate(zip(bounds[:-1], bounds[1:])):
        part = [v[a:b] for v in voxels]
        expected = serial_outputs(part, direction[:, a:b], residual[:, a:b], weights[a:b])
        assert np.array_equal(signal[:, a:b], expected["signal"])
        assert np.array_equal(jvp[:, a:b], expected["jvp"])
        assert np.array_equal(vjp[:, a:b], expected["vjp"])
        assert np.array_equal(sensitivities[..., a:b], expected["sensitivities"])
        assert np.array_equal(norms[tile], expected["norms"] ** 2)


def test_tile_model_over_several_tiles_matches_one_serial_system():
    """Across tilings the values differ only through CVODE's step control (≈ rtol)."""
    rng = np.random.default_rng(2)
    voxels = tissue(rng)
    direction, residual, weights = probes(rng)
    serial = serial_outputs(voxels, direction, residual, weights)
    tiles = TileModel(SETUP)
    tiled = {"signal": tiles.linearize(*voxels, (5, 6, 6, 6)), "jvp": tiles.jvp(direction),
             "vjp": tiles.vjp(residual),
             "norms": np.sqrt(tiles.column_norms(weights).sum(axis=0)),
             "sensitivities": tiles.sensitivities()}
    for name in OUTPUTS:
        assert relative(tiled[name], serial[name]) < 1e-5, name


def test_a_tile_model_without_tiles_answers_empty_arrays():
    """A rank gets no tile when there are more ranks than tiles."""
    tiles = TileModel(SETUP)
    empty = np.zeros(0)
    assert tiles.linearize(empty, empty, empty, ()).shape == (N_FRAMES, 0)
    assert tiles.jvp(np.zeros((N_PARAMS, 0))).shape == (N_FRAMES, 0)
    assert tiles.vjp(np.zeros((N_FRAMES, 0))).shape == (N_PARAMS, 0)
    assert tiles.sensitivities().shape == (N_PARAMS, N_FRAMES, 0)
    assert tiles.column_norms(empty).shape == (0, N_PARAMS)


# --- DistributedBlochModel ------------------------------------------------------------------------

def test_on_one_rank_the_distributed_model_is_the_serial_model():
    """One rank, one tile holding every voxel in order: the serial model's values, bit for
    bit, and the documented shapes."""
    rng = np.random.default_rng(3)
    voxels = tissue(rng)
    direction, residual, weights = probes(rng)
    model = DistributedBlochModel(SETUP, SingleRankPool())
    assert model.n_frames == N_FRAMES
    distributed = distributed_outputs(model, voxels, direction, residual, weights)
    serial = serial_outputs(voxels, direction, residual, weights)
    for name in OUTPUTS:
        assert distributed[name].shape == serial[name].shape
        assert np.array_equal(distributed[name], serial[name]), name
    model.close()


@pytest.mark.parametrize("size", [2, 3, 5])
def test_over_several_ranks_the_distributed_model_equals_the_serial_model(size):
    """Scatter/gather put every rank's voxels back in their columns; J and Jᴴ stay adjoint."""
    rng = np.random.default_rng(4)
    voxels = tissue(rng)
    direction, residual, weights = probes(rng)
    pool = InProcessPool(size)
    model = DistributedBlochModel(SETUP, pool)
    distributed = distributed_outputs(model, voxels, direction, residual, weights)
    serial = serial_outputs(voxels, direction, residual, weights)
    for name in OUTPUTS:
        assert relative(distributed[name], serial[name]) < 1e-5, name
    _, products = model.linearize(*voxels)
    lhs = np.vdot(residual, products.jvp(direction))
    rhs = np.vdot(products.vjp(residual), direction)
    assert abs(lhs - rhs) < 1e-12 * abs(lhs)
    assert all(pool.models[rank] for rank in pool.workers)  # every worker holds its share
    model.close()
    assert not any(pool.models[rank] for rank in pool.workers)


def test_a_fixed_tile_count_gives_bit_identical_values_for_any_rank_count():
    rng = np.random.default_rng(5)
    voxels = tissue(rng)
    direction, residual, weights = probes(rng)
    alone = distributed_outputs(DistributedBlochModel(SETUP, SingleRankPool(), n_tiles=6),
                                voxels, direction, residual, weights)
    for size in (2, 3, 4):
        spread = distributed_outputs(DistributedBlochModel(SETUP, InProcessPool(size), n_tiles=6),
                                     voxels, direction, residual, weights)
        for name in OUTPUTS:
            assert np.array_equal(spread[name], alone[name]), (size, name)


def test_more_ranks_than_voxels_leave_some_ranks_without_tiles():
    rng = np.random.default_rng(6)
    voxels = tissue(rng, 3)
    direction, residual, weights = probes(rng, 3)
    spread = distributed_outputs(DistributedBlochModel(SETUP, InProcessPool(5)), voxels,
                                 direction, residual, weights)
    serial = serial_outputs(voxels, direction, residual, weights)
    for name in OUTPUTS:
        assert relative(spread[name], serial[name]) < 1e-5, name


def test_scalar_parameters_broadcast_over_the_voxels():
    rng = np.random.default_rng(7)
    r1 = 1 / rng.uniform(0.3, 2.0, 5)
    model = DistributedBlochModel(SETUP, SingleRankPool())
    signal, _ = model.linearize(r1, 10.0, 1.0)
    expected, _ = BlochSignalModel(SETUP).linearize(r1, np.full(5, 10.0), np.ones(5))
    assert np.array_equal(signal, expected)


def test_a_b0_map_reaches_every_rank_s_voxels():
    """Each rank simulates its tiles with its voxels' off-resonance (a measured B0 map)."""
    rng = np.random.default_rng(9)
    r1, r2, b1 = tissue(rng)
    off_resonance = 2 * np.pi * rng.uniform(-60.0, 60.0, r1.size)
    spread, _ = DistributedBlochModel(SETUP, InProcessPool(3)).linearize(r1, r2, b1, off_resonance)
    serial, _ = BlochSignalModel(SETUP).linearize(r1, r2, b1, off_resonance)
    on_resonance, _ = BlochSignalModel(SETUP).linearize(r1, r2, b1)
    assert relative(spread, serial) < 1e-5 < relative(on_resonance, serial)


def test_sensitivities_of_an_earlier_linearize_raise_instead_of_answering_stale():
    rng = np.random.default_rng(8)
    first, second = tissue(rng), tissue(rng)
    direction, residual, weights = probes(rng)
    model = DistributedBlochModel(SETUP, InProcessPool(2))
    _, old = model.linearize(*first)
    _, new = model.linearize(*second)
    for use in (lambda: old.jvp(direction), lambda: old.vjp(residual),
                lambda: old.column_norms(weights), old.frame_sensitivities):
        with pytest.raises(RuntimeError, match="later linearize"):
            use()
    expected = serial_outputs(second, direction, residual, weights)
    assert relative(new.jvp(direction), expected["jvp"]) < 1e-5
    assert relative(new.vjp(residual), expected["vjp"]) < 1e-5


def test_stats_count_the_documented_bytes_per_call():
    """For a worker with V_w voxels (float64 rates: 8 bytes, complex128: 16): linearize sends
    3·8·V_w and receives 16·F·V_w; jvp 16·P·V_w → 16·F·V_w; vjp 16·F·V_w → 16·P·V_w;
    column_norms 8·V_w → 8·P per tile of the worker."""
    rng = np.random.default_rng(9)
    voxels = tissue(rng)
    direction, residual, weights = probes(rng)
    size, n_tiles = 3, 6
    model = DistributedBlochModel(SETUP, InProcessPool(size), n_tiles=n_tiles)
    distributed_outputs(model, voxels, direction, residual, weights)
    part = partition(N_VOXELS, size, n_tiles)
    remote = sum(part.voxels_of(rank).size for rank in range(1, size))
    remote_tiles = sum(len(part.ranks[rank]) for rank in range(1, size))
    expected = {"linearize": (24 * remote, 16 * N_FRAMES * remote),
                "jvp": (16 * N_PARAMS * remote, 16 * N_FRAMES * remote),
                "vjp": (16 * N_FRAMES * remote, 16 * N_PARAMS * remote),
                "column_norms": (8 * remote, 8 * N_PARAMS * remote_tiles)}
    for kind, (sent, received) in expected.items():
        assert model.stats[kind]["calls"] == 1, kind
        assert (model.stats[kind]["bytes_sent"], model.stats[kind]["bytes_received"]) \
            == (sent, received), kind
        assert model.stats[kind]["seconds"] >= model.stats[kind]["local_seconds"] >= 0
