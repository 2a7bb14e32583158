"""The supervisor's heap gives freed memory back (arrowd.heap): a process that frees a large array
and then allocates and frees block-sized ones keeps them resident with glibc's defaults, and not
with the fixed threshold and single arena."""

import platform
import subprocess
import sys

import pytest

from conftest import ROOT

PATTERN = """
import re, sys
import numpy as np
if sys.argv[1] == "fixed":
    from arrowd.heap import give_freed_memory_back
    assert give_freed_memory_back()
def anon_mb():
    return int(re.search(r"RssAnon:\\s+(\\d+)", open("/proc/self/status").read()).group(1)) / 1024
a0 = anon_mb()
big = np.ones(10 << 17); del big          # 10 MB mmapped and freed: glibc's threshold rises to it
keep = []
for _ in range(10):                        # blocks of 2 MB freed with a small array left after them
    blocks = [np.ones(1 << 18) for _ in range(8)]
    keep.append(np.ones(10))
    del blocks
print(anon_mb() - a0)
"""


def _retained_mb(mode: str) -> float:
    p = subprocess.run([sys.executable, "-c", PATTERN, mode], capture_output=True, text=True, timeout=120,
                       cwd=ROOT, env={"PYTHONPATH": str(ROOT), "OPENBLAS_NUM_THREADS": "1", "PATH": "/usr/bin:/bin"})
    assert p.returncode == 0, p.stderr
    return float(p.stdout)


@pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="glibc's mallopt and its thresholds")
def test_blocks_freed_after_a_large_array_go_back_with_the_fixed_threshold():
    assert _retained_mb("defaults") > 8.0          # 14-16 MB of the 16 MB last freed kept (this host)
    assert _retained_mb("fixed") < 2.0
