"""Process-wide settings of the entry points (swarmloc.entry)."""

from __future__ import annotations

import subprocess
import sys

import pytest

PROBE = """
import resource, sys
import numpy as np
from swarmloc.entry import tune_allocator
if sys.argv[1] == "tuned":
    assert tune_allocator() and tune_allocator()  # applied, and idempotent
rng = np.random.default_rng(0)
jm, basis = rng.normal(size=(600, 600)), rng.normal(size=(600, 6))
(jm / 2.0 + basis @ basis.T).sum()  # the heap grows once
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(50):
    a = jm / 2.0 + basis @ basis.T  # the covariance's line: 2.9 MB temporaries, one kept
print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt: Linux only")
def test_the_tuned_heap_reuses_freed_arrays_instead_of_faulting_in_new_pages() -> None:
    def faults(mode: str) -> int:
        out = subprocess.run([sys.executable, "-c", PROBE, mode], capture_output=True, text=True, timeout=60, check=True)
        return int(out.stdout.strip().splitlines()[-1])

    plain, tuned = faults("plain"), faults("tuned")
    pages = 50 * 600 * 600 * 8 // 4096
    # glibc's default: each fresh mmap (or heap memory given back) faults its ~700 pages
    # in again, ~47 000 here; the tuned heap hands the freed blocks back (~1 200)
    assert plain > 0.5 * pages
    assert tuned < 0.1 * pages
