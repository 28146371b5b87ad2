"""make bench's own measuring tools (the numbers themselves are measured by make bench only)."""
import json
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


def test_the_performance_page_is_written_from_the_results_alone(tmp_path):
    """`python -m capenet.bench_report` re-renders docs/performance.md and its pictures from
    bench/results.json without measuring anything; the page's hand-written analysis is kept."""
    from capenet import bench_report

    results = os.path.join(ROOT, "bench", "results.json")
    doc = tmp_path / "docs" / "performance.md"
    doc.parent.mkdir()
    doc.write_text("old table\n<!-- analysis -->\nour analysis\n")
    with open(results) as fh:
        r = json.load(fh)
    r["fit_s"] = 12.5  # a figure the page shows, and a target it misses
    with open(tmp_path / "results.json", "w") as fh:
        json.dump(r, fh)
    assert bench_report.main(["--results", str(tmp_path / "results.json"), "--doc", str(doc)]) == 0
    page = doc.read_text()
    assert "old table" not in page and page.endswith("<!-- analysis -->\nour analysis\n")
    row = next(line for line in page.splitlines() if line.startswith("| fitting a 20,000-vertex body"))
    assert row.startswith("| fitting a 20,000-vertex body of another shape ≤ 10 s | 12.5 s") and row.endswith("| **no** |"), row
    assert f"| Decoder, onnxruntime, batch 1 | {r['decoder_fps_ort_b1']:.1f} frames/s" in page
    for img in ("performance.png", "roofline.png", "playback_timeline.png"):
        assert (tmp_path / "docs" / "images" / img).stat().st_size > 10_000, img
