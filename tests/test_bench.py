"""make bench's own measuring tools (the numbers themselves are measured by make bench only)."""
import os
import subprocess
import sys

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

CHILD = """import sys
import numpy as np
sys.path.insert(0, sys.argv[1])
from bench_blender import peak_rss_mb
a = np.ones(300 * 2 ** 20 // 8)  # 300 MB, touched
print(peak_rss_mb())
"""


def test_the_bakes_peak_memory_is_its_own_not_the_parents():
    """bench_blender runs in a child of make bench's process, which by then holds gigabytes of
    bandwidth arrays: the child's peak counts what the child itself holds (here 300 MB), not its
    parent's (1.5 GB here), as ru_maxrss on Linux would after vfork and exec."""
    parent = np.ones(1536 * 2 ** 20 // 8)  # 1.5 GB, touched
    out = subprocess.run([sys.executable, "-c", CHILD, os.path.join(ROOT, "scripts")], capture_output=True, text=True,
                         check=True).stdout
    del parent
    peak = float(out.split()[-1])
    assert 300 <= peak < 800, peak
