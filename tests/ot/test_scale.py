"""The KeOps path at the paper's resolution: 60k x 60k points in O(N + M) memory.

Run in a fresh process so that its peak resident memory is its own. A dense float32 60k x 60k matrix would take
14.4 GB; the whole matching (marginal residual, ``v`` and ``w``) must stay far below that.
"""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap

SCRIPT = textwrap.dedent(
    """
    import json, resource, sys, time
    import numpy as np, torch
    from RobotSlicer.Logic import RobotMatching
    from RobotSlicer.Logic.ot.matching import Potentials
    from RobotSlicer.Logic.io import read_synthetic_vessel_pair
    from pathlib import Path

    source, target = read_synthetic_vessel_pair(Path(sys.argv[1]))
    rng = np.random.default_rng(0)
    def doubled(points):  # 60k vessel points: each point twice, jittered by 0.5 mm
        return np.concatenate([points, points + rng.normal(scale=0.5, size=points.shape)])
    x = torch.tensor(doubled(source.points), dtype=torch.float32)
    y = torch.tensor(doubled(target.points), dtype=torch.float32)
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


def test_keops_matching_at_60k_points_allocates_nothing_of_size_n_by_m(data):
    folder = data("synthetic_vessel_pair")
    out = subprocess.run([sys.executable, "-c", SCRIPT, str(folder)], capture_output=True, text=True, timeout=900)
    assert out.returncode == 0, out.stderr[-2000:]
    stats = json.loads(out.stdout.strip().splitlines()[-1])
    assert stats["n"] == stats["m"] == 60000
    assert stats["finite"] and stats["backend"] == "keops+previous" and stats["iterations"] == 0
    assert stats["peak_increase_mb"] < 500, stats  # N x M float32 would be 14,400 MB
