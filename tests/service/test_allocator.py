"""The C allocator's thresholds (service/allocator.py): large temporaries reuse their pages."""
import os
import subprocess
import sys

import pytest

from blochmap.service import allocator

# 20 allocations of a 40 MB array and its double, freed again; prints the minor page faults.
# 40 MB lies above glibc's largest dynamic mmap threshold (32 MB): with glibc's defaults every
# array is mapped afresh (at 20 MB the dynamic threshold and the heap trim made the count
# 56 000 or 204 000 from one environment to the next).
# numpy's transparent huge pages are off, so that a page fault is 4 kB whatever the kernel's
# huge pages at the time (with them, glibc's count varied 5 000–20 000 between runs).
FAULTS = """
import resource, numpy as np
(getattr(np, '_core', None) or np.core).multiarray._set_madvise_hugepage(False)
{setup}
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(20):
    a = np.ones(40 * 2**20 // 16, complex); b = 2 * a; del a, b
print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""


def page_faults(setup: str, **environ) -> int:
    """Minor page faults of the allocation loop in a fresh interpreter."""
    env = {key: value for key, value in os.environ.items()
           if key not in allocator.USER_SETTINGS and key != allocator.ALLOCATOR_ENV}
    done = subprocess.run([sys.executable, "-c", FAULTS.format(setup=setup)], check=True,
                          capture_output=True, text=True, env={**env, **environ})
    return int(done.stdout.split()[-1])


def test_the_users_settings_and_the_switch_are_respected():
    assert not allocator.keep_freed_memory({allocator.ALLOCATOR_ENV: "system"})
    assert not allocator.keep_freed_memory({"MALLOC_TRIM_THRESHOLD_": "1000000"})
    assert not allocator.keep_freed_memory({"GLIBC_TUNABLES": "glibc.malloc.mmap_threshold=1"})


@pytest.mark.skipif(allocator._glibc() is None, reason="the C library is not glibc")
def test_the_command_line_makes_large_temporaries_reuse_their_pages():
    """Importing the CLI (as every blochmap process does) sets the thresholds: the loop's
    1.6 GB of temporaries then fault once (the first arrays) instead of on every array."""
    cli = "import blochmap.service.cli"
    system = page_faults(cli, **{allocator.ALLOCATOR_ENV: "system"})
    ours = page_faults(cli)
    assert system > 300_000  # 40 arrays of 40 MB mapped afresh (≈ 409 600 pages)
    assert ours < system / 5  # the first two arrays only (≈ 20 000 pages)


def test_without_glibc_nothing_is_set(monkeypatch):
    monkeypatch.setattr(allocator, "_glibc", lambda: None)
    assert not allocator.keep_freed_memory({})
