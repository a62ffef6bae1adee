"""A job's process keeps the memory it frees (glibc), so a fit's activations are not re-faulted
at every step (issue 12 item 6: 2-3 M page faults in a 50-s fit)."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

# A step's worth of activations, 1-8 MiB each (72 MiB), freed together: once glibc has seen an
# 8-MiB block freed its dynamic mmap threshold is 8 MiB and its trim threshold 16 MiB, so by
# default each round's free top is handed back to the kernel and faulted in again.
_CHURN = """
import json, resource, sys
import numpy as np
from service.core.processes import keep_freed_memory
took = keep_freed_memory() if sys.argv[1] == "keep" else None
def churn():
    blocks = [np.ones(mib * 2**20 // 8) for mib in (1, 2, 3, 4, 5, 6, 7, 8) * 2]
    del blocks
churn()  # the first round grows the heap either way
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(10):
    churn()
after = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
print(json.dumps({"took": took, "faults": after - before}))
"""


def _faults(mode: str) -> dict[str, object]:
    done = subprocess.run(
        [sys.executable, "-c", _CHURN, mode], capture_output=True, text=True, check=True
    )
    result: dict[str, object] = json.loads(done.stdout)
    return result


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_freed_activations_are_reused_instead_of_faulted_in_again() -> None:
    default, kept = _faults("default"), _faults("keep")
    assert kept["took"] is True
    pages = 10 * 72 * 2**20 // 4096  # what ten rounds fault in when every page comes back
    assert int(default["faults"]) > pages // 5  # glibc's default: a third came back
    assert int(kept["faults"]) < pages // 100  # kept: reused
