"""The KeOps path on a whole vessel tree: 30k x 30k points in O(N + M) memory.

Run in a fresh process so that its peak resident memory is its own. A dense float32 30k x 30k matrix would take
3.6 GB; the whole matching (marginal residual, ``v`` and ``w``) must stay far below that. KeOps's memory does not
grow with N x M at any size; 30k (the shared tree, every point once) rather than the paper's 60k keeps the
test's four exact N x M reductions within a minute on a 2-core CPU (at 60k they take about 3.5 minutes).
"""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap

SCRIPT = textwrap.dedent(
    """
    import json, resource, sys, time
    import torch
    from RobotSlicer.Logic import RobotMatching
    from RobotSlicer.Logic.ot.matching import Potentials
    from RobotSlicer.Logic.io import read_synthetic_vessel_pair
    from pathlib import Path

    source, target = read_synthetic_vessel_pair(Path(sys.argv[1]))
    x = torch.tensor(source.points, dtype=torch.float32)
    y = torch.tensor(target.points, dtype=torch.float32)
    layer = RobotMatching(blur=1.0, backend="online", max_iter=0)
    zeros = Potentials(torch.zeros(len(x)), torch.zeros(len(y)), 1.0, None, float("inf"), 0, False, "init")
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    t0 = time.perf_counter()
    result = layer.match(x, y, init=zeros)
    seconds = time.perf_counter() - t0
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    print(json.dumps({"n": len(x), "m": len(y), "seconds": seconds, "peak_increase_mb": (peak - before) / 1024,
                      "finite": bool(torch.isfinite(result.v).all() and torch.isfinite(result.w).all()),
                      "backend": result.potentials.backend, "iterations": result.potentials.iterations}))
    """
)


def test_keops_matching_of_a_whole_tree_allocates_nothing_of_size_n_by_m(data):
    folder = data("synthetic_vessel_pair")
    out = subprocess.run([sys.executable, "-c", SCRIPT, str(folder)], capture_output=True, text=True, timeout=900)
    assert out.returncode == 0, out.stderr[-2000:]
    stats = json.loads(out.stdout.strip().splitlines()[-1])
    assert stats["n"] >= 30000 and stats["m"] >= 30000, stats
    assert stats["finite"] and stats["backend"] == "keops+previous" and stats["iterations"] == 0
    assert stats["peak_increase_mb"] < 500, stats  # N x M float32 would be 3,600 MB
