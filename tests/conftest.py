"""Test-session setup shared by all test folders.

* Makes ``tests/helpers`` importable as ``helpers`` (pytest runs with --import-mode=importlib).
* Runs OpenBLAS single-threaded unless the caller chose otherwise: the tests call LAPACK on
  tiny matrices (scipy.linalg.expm of 4 × 4 Bloch matrices) thousands of times, and on a
  loaded 2-core machine every threaded call waits for a scheduler slice (measured: 8 ms instead
  of 15 µs per expm).  Must be set before scipy is first imported, hence here.
"""
import os
import sys
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

_TESTS = str(Path(__file__).resolve().parent)
if _TESTS not in sys.path:
    sys.path.insert(0, _TESTS)
