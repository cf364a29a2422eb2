"""MPI tests: each starts its own ``mpiexec -n N`` (the mpich wheel's, beside sys.executable).

* the distributed Bloch model equals the serial one, passes the dot-product and
  finite-difference tests, and a fixed tile count is bit-identical across rank counts;
* the frame-split FᴴF equals the serial Toeplitz normal (bit for bit) and is Hermitian;
* maps from 1 and 2 ranks agree to 1e-4 (shared 24×24 data, skipped when absent);
* the frame-split JᴴJ equals the serial normal of a small MobaProblem;
* a worker raising (in the ODE or in its frames of JᴴJ: sensitivities, load, apply), killed
  or stopped (silent) ends the job within a bounded time, non-zero, with one message naming
  the rank and no maps file; a validation error is reported once.
"""
import os
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

from blochmap.service import io

BIN = Path(sys.executable).parent
MPIEXEC = BIN / "mpiexec"
CHECKS = Path(__file__).resolve().parent / "mpi_checks.py"
SHARED = Path(os.environ.get("BLOCHMAP_SHARED_DATA",
                             Path(__file__).resolve().parents[3] / "shared" / "data"))
TUBES24 = SHARED / "tubes24-singleshot.ismrmrd.h5"
LIMIT = 60  #: seconds any launched job may take before the test fails

pytestmark = pytest.mark.skipif(not MPIEXEC.exists(), reason="mpiexec (mpich wheel) not found")


def environment(**extra) -> dict:
    """This process's environment without launcher variables (pytest may run under MPI)."""
    env = {k: v for k, v in os.environ.items()
           if not k.startswith(("PMI_", "PMIX_", "OMPI_", "MPI_LOCAL", "BLOCHMAP_TEST_"))}
    env.update(OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1", **extra)
    return env


def launch(ranks: int, arguments, **extra):
    """Run ``python ARGUMENTS`` under ``mpiexec -n ranks`` (ranks 0: no mpiexec)."""
    command = [sys.executable, *map(str, arguments)]
    if ranks:
        command = [str(MPIEXEC), "-n", str(ranks), *command]
    start = time.monotonic()
    done = subprocess.run(command, capture_output=True, text=True, timeout=LIMIT,
                          env=environment(**extra))
    return done, time.monotonic() - start


def reconstruct(ranks: int, raw: Path, output: Path, *options, **extra):
    return launch(ranks, ["-m", "blochmap.service.cli", "reconstruct", raw, "-o", output, *options],
                  **extra)


@pytest.fixture(scope="module")
def tiny_raw(tmp_path_factory) -> Path:
    """16×16 single-shot phantom, 30 TRs, 2 coils (seconds to reconstruct)."""
    base = tmp_path_factory.mktemp("mpi") / "tiny"
    done, _ = launch(0, ["-m", "blochmap.service.cli", "phantom", "-o", base, "--size", "16",
                         "--repetitions", "30", "--coils", "2",
                         "--trajectory", "radial-single-shot"])
    assert done.returncode == 0, done.stderr
    return Path(f"{base}.ismrmrd.h5")


TINY = ("--steps", "1", "--spokes-per-frame", "5")


@pytest.fixture(scope="module")
def two_slices(tmp_path_factory) -> Path:
    """The tiny phantom as two slices (idx.slice 0 and 1, each with its own noise)."""
    base = tmp_path_factory.mktemp("mpi") / "two"
    done, _ = launch(0, ["-m", "blochmap.service.cli", "phantom", "-o", base, "--size", "16",
                         "--repetitions", "30", "--coils", "2", "--slices", "2",
                         "--trajectory", "radial-single-shot"])
    assert done.returncode == 0, done.stderr
    return Path(f"{base}.ismrmrd.h5")


def test_two_slices_on_two_ranks_give_the_serial_maps(two_slices, tmp_path):
    """Whole slices go to the ranks (workers/slices.py): the maps equal the serial ones, and
    every progress line says whose slice it is (the two ranks' lines interleave)."""
    serial, parallel = tmp_path / "serial.h5", tmp_path / "parallel.h5"
    done, _ = reconstruct(0, two_slices, serial, *TINY)
    assert done.returncode == 0, done.stderr
    done, _ = reconstruct(2, two_slices, parallel, *TINY)
    assert done.returncode == 0, done.stderr
    steps = [line for line in done.stderr.splitlines() if "Gauss-Newton step" in line]
    for index in (0, 1):
        assert any(line.startswith(f"{two_slices} (slice {index}): Gauss-Newton step 1/")
                   for line in steps), done.stderr
    assert all("(slice " in line for line in steps), done.stderr
    one, two = io.read_maps(serial), io.read_maps(parallel)
    assert two["T1"].shape == (2, 16, 16) and two["coils"].shape == (2, 2, 16, 16)
    for name in ("T1", "T2", "M0", "coils"):
        np.testing.assert_array_equal(one[name], two[name])


def write_b0(path: Path, maps: np.ndarray) -> Path:
    with h5py.File(path, "w") as file:
        file["B0"] = maps
    return path


def test_a_b0_map_reaches_every_rank_for_slices_and_for_tiles(two_slices, tiny_raw, tmp_path):
    """A measured off-resonance map: a stack of one map per slice goes with its slice to its
    rank (maps equal the serial ones bit for bit); one slice's map reaches every rank's voxel
    tiles (maps agree with the serial ones as without a map, 1e-4)."""
    ramp = np.linspace(-40.0, 40.0, 16)[None, :] * np.ones((16, 1))
    stack = write_b0(tmp_path / "stack.h5", np.stack([ramp, -2 * ramp]))
    outputs = {}
    for ranks in (0, 2):
        outputs[ranks] = tmp_path / f"slices{ranks}.h5"
        done, _ = reconstruct(ranks, two_slices, outputs[ranks], *TINY, "--b0-map", stack)
        assert done.returncode == 0, done.stderr
        assert done.stderr.count("off-resonance fixed to the measured B0 map") == 2, done.stderr
    one, two = io.read_maps(outputs[0]), io.read_maps(outputs[2])
    for name in ("T1", "T2", "M0"):
        np.testing.assert_array_equal(one[name], two[name])
    flat = write_b0(tmp_path / "ramp.h5", ramp)
    for ranks in (0, 2):
        outputs[ranks] = tmp_path / f"tiles{ranks}.h5"
        done, _ = reconstruct(ranks, tiny_raw, outputs[ranks], *TINY, "--b0-map", flat)
        assert done.returncode == 0, done.stderr
    plain = tmp_path / "plain.h5"
    assert reconstruct(0, tiny_raw, plain, *TINY)[0].returncode == 0
    one, two, without = (io.read_maps(path) for path in (outputs[0], outputs[2], plain))
    for name in ("T1", "T2", "M0"):
        a, b = np.asarray(one[name]), np.asarray(two[name])
        assert np.max(np.abs(a - b)) <= 1e-4 * np.max(np.abs(a)), name
    assert np.max(np.abs(one["M0"] - without["M0"])) > 1e-3 * np.max(np.abs(one["M0"]))


def test_worker_error_in_a_slice_ends_the_job(two_slices, tmp_path):
    output = tmp_path / "maps.h5"
    done, seconds = reconstruct(2, two_slices, output, *TINY, BLOCHMAP_TEST_FAIL_RANK="1",
                                BLOCHMAP_TEST_FAIL_TASK="run_slice")
    _assert_failed_cleanly(done, seconds, output, "rank 1", "run_slice", "injected failure")


@pytest.mark.parametrize("ranks", [2, 3])
def test_distributed_model_matches_serial_and_passes_adjoint_and_derivative(ranks):
    done, _ = launch(ranks, [CHECKS])
    assert done.returncode == 0, done.stdout + done.stderr
    assert "MPI-CHECKS OK" in done.stdout
    assert '"normal_nufft_identical": true' in done.stdout
    assert '"normal_weighted_identical": true' in done.stdout
    assert '"jacobian_split_alone": 0.0' in done.stdout


@pytest.mark.skipif(not TUBES24.exists(), reason=f"shared data {TUBES24} absent")
def test_maps_from_one_and_two_ranks_agree(tmp_path):
    serial, parallel = tmp_path / "serial.h5", tmp_path / "parallel.h5"
    done, _ = reconstruct(0, TUBES24, serial, "--steps", "2")
    assert done.returncode == 0, done.stderr
    done, _ = reconstruct(2, TUBES24, parallel, "--steps", "2")
    assert done.returncode == 0, done.stderr
    one, two = io.read_maps(serial), io.read_maps(parallel)
    for name in ("T1", "T2", "M0"):
        a, b = np.asarray(one[name]), np.asarray(two[name])
        assert np.max(np.abs(a - b)) <= 1e-4 * np.max(np.abs(a)), name


def _assert_failed_cleanly(done, seconds, output: Path, *phrases):
    assert done.returncode != 0
    assert seconds < 30, f"took {seconds:.0f} s"
    assert not output.exists()
    assert not [p for p in output.parent.iterdir() if p.name.startswith(output.name)]
    errors = [line for line in done.stderr.splitlines() if line.startswith("blochmap: error")]
    assert len(errors) == 1, done.stderr
    for phrase in phrases:
        assert phrase in errors[0], done.stderr


def test_worker_error_ends_the_job_with_one_message_and_no_maps(tiny_raw, tmp_path):
    output = tmp_path / "maps.h5"
    done, seconds = reconstruct(2, tiny_raw, output, *TINY, BLOCHMAP_TEST_FAIL_RANK="1")
    _assert_failed_cleanly(done, seconds, output, "rank 1", "injected failure")


@pytest.mark.parametrize("task, subspace", [
    ("sensitivities", "0"), ("load_frames", "0"), ("frame_normal", "0"),
    ("subspace_kernels", "0.001"), ("load_subspace", "0.001"), ("subspace_solve", "0.001"),
    ("model_forward", "0"), ("model_adjoint", "0.001")])
def test_worker_error_in_the_split_normal_ends_the_job(tiny_raw, tmp_path, task, subspace):
    """Exact JᴴJ split by frames and temporal-subspace JᴴJ split by coils alike."""
    output = tmp_path / "maps.h5"
    done, seconds = reconstruct(2, tiny_raw, output, *TINY, "--subspace-tolerance", subspace,
                                BLOCHMAP_TEST_FAIL_RANK="1", BLOCHMAP_TEST_FAIL_TASK=task)
    _assert_failed_cleanly(done, seconds, output, "rank 1", task, "injected failure")


def test_stopped_worker_is_detected_by_its_silence(tiny_raw, tmp_path):
    output = tmp_path / "maps.h5"
    done, seconds = reconstruct(2, tiny_raw, output, *TINY, BLOCHMAP_TEST_STOP_RANK="1",
                                BLOCHMAP_MPI_TIMEOUT="3")
    _assert_failed_cleanly(done, seconds, output, "rank 1")


def test_killed_worker_does_not_hang_the_coordinator(tiny_raw, tmp_path):
    output = tmp_path / "maps.h5"
    done, seconds = reconstruct(2, tiny_raw, output, *TINY, BLOCHMAP_TEST_KILL_RANK="1",
                                BLOCHMAP_MPI_TIMEOUT="3")
    assert done.returncode != 0 and seconds < 30
    assert not output.exists()


def test_validation_error_is_reported_once_and_every_rank_exits(tmp_path):
    output = tmp_path / "maps.h5"
    done, seconds = reconstruct(2, tmp_path / "missing.h5", output)
    _assert_failed_cleanly(done, seconds, output, "missing.h5")


def test_frames_shorten_on_two_ranks_as_in_one_process(tmp_path):
    """frame_refinement auto on tubes of T1* down to 86 ms: both runs reconstruct again in
    frames of 4 TRs (the distributed Bloch model and frame blocks of the second run replace
    the first's on the worker) and give the same tube medians."""
    base = tmp_path / "short"
    done, _ = launch(0, ["-m", "blochmap.service.cli", "phantom", "-o", base, "--size", "32",
                         "--repetitions", "600", "--trajectory", "radial-single-shot",
                         "--t1", "1.8,1.3,0.95,0.68,0.48,0.34,0.24,0.18,0.12",
                         "--t2", "0.6,0.42,0.28,0.19,0.13,0.09,0.064,0.046,0.032"])
    assert done.returncode == 0, done.stderr
    raw, truth = Path(f"{base}.ismrmrd.h5"), io.read_truth(Path(f"{base}.truth.h5"))
    medians = []
    for ranks in (0, 2):
        output = tmp_path / f"maps{ranks}.h5"
        done, _ = reconstruct(ranks, raw, output)
        assert done.returncode == 0, done.stderr
        assert "reconstructing again in frames of 4 TRs" in done.stderr, done.stderr
        assert "150 frames × 4 spokes" in done.stderr, done.stderr
        maps = io.read_maps(output)
        medians.append([[np.median(maps[name][(truth.label == tube) & (truth.interior > 0)])
                         for name in ("T1", "T2")] for tube in range(1, 10)])
    np.testing.assert_allclose(medians[1], medians[0], rtol=5e-3)


def test_two_ranks_reconstruct_the_tiny_phantom(tiny_raw, tmp_path):
    output = tmp_path / "maps.h5"
    done, _ = reconstruct(2, tiny_raw, output, *TINY)
    assert done.returncode == 0, done.stderr
    assert io.read_maps(output)["T1"].shape == (16, 16)


def test_without_a_launcher_mpi_is_not_initialised():
    code = ("import sys\nfrom workers import bloch_world\n"
            "with bloch_world() as world:\n"
            "    assert not world.is_worker and world.size == 1\n"
            "    assert world.bloch_factory.__name__ == 'BlochSignalModel'\n"
            "    assert world.normal_factory is None\n"
            "assert 'mpi4py.MPI' not in sys.modules\n")
    done, _ = launch(0, ["-c", code])
    assert done.returncode == 0, done.stderr
