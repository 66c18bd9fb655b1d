"""Benchmark of the vessel particle extraction on DIR-Lab-sized and COPDGene-sized CT phantoms.

What is measured
----------------
For each volume, a phantom of the default synthetic lungs and tree (:func:`RobotSlicer.Logic.synthetic.render_ct`,
hilum radius 7 mm, terminal 0.5 mm, noise 20 HU) is written as NRRD with its lung mask; then a fresh Python process
reads the CT and runs :func:`RobotSlicer.Logic.particles.extract_particles` (default parameters, 1 mm particle
spacing, no cache), once with the lung mask segmented from the CT (``segmented``) and once with the phantom's mask
(``given``). Per run:

- ``wall s``, ``cpu s``: wall and process CPU time of ``extract_particles`` (s); with one thread the CPU time is
  what the wall time would be on an idle machine (this one is shared). Target for 512 x 512 x 121: <= 30 s.
- ``peak GB``: the peak of the memory numpy and Python allocate during the extraction (``tracemalloc``: every
  array of the extraction, input volume not included). ``RSS GB``: the process's peak resident memory, reading
  the CT included (``resource.getrusage``). Target for 512 x 512 x 121: <= 4 GB.
- ``precision``, ``recall``, ``|dr|``: :func:`RobotSlicer.Logic.particles.scores.centerline_scores` against the
  true centerlines (particles of radius >= 1 mm within 1 mm of a centerline; centerline of radius >= 1 mm farther
  than 2 mm + sqrt(2) r inside the lung with a particle within 1 mm; median radius error of the matched particles).

Volumes: ``121``: 512 x 512 x 121, 0.625 x 0.625 x 2.5 mm (DIR-Lab COPD); ``480``: 512 x 512 x 480, 0.625 x 0.625
x 0.625 mm (high-resolution COPDGene, same field of view).

Threads: ``--threads N`` (default 1) sets ``OMP_NUM_THREADS`` in the child processes; the machine is shared, so
single-thread numbers are the steady ones.

Run from the repository root::

    .venv/bin/python bench/particles.py [--threads 1] [--sizes 121,480]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

SIZES = {"121": ((512, 512, 121), (0.625, 0.625, 2.5)), "480": ((512, 512, 480), (0.625, 0.625, 0.625))}


def child(ct_path: str, mask_path: str | None, out: str) -> None:
    """Read the CT (and mask), extract, write the cloud and print time and memory as JSON."""
    from RobotSlicer.Logic import io
    from RobotSlicer.Logic.particles import extract_particles

    ct = io.read_volume(ct_path, "ct")
    mask = io.read_volume(mask_path, "mask") if mask_path else None
    clock, cpu = time.perf_counter(), time.process_time()
    tracemalloc.start()
    cloud = extract_particles(ct, mask, cache_dir=None)
    traced = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    seconds, cpu = time.perf_counter() - clock, time.process_time() - cpu
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    io.write_cloud(out, cloud)
    print(json.dumps({"time_s": seconds, "cpu_s": cpu, "traced_gb": traced / 2**30, "rss_gb": peak / 2**20,
                      "particles": len(cloud)}))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--sizes", default="121,480", help="comma-separated volumes among " + ", ".join(SIZES))
    parser.add_argument("--child", nargs=3, metavar=("CT", "MASK", "OUT"), help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child:
        child(args.child[0], None if args.child[1] == "-" else args.child[1], args.child[2])
        return 0
    os.environ["OMP_NUM_THREADS"] = str(args.threads)
    import numpy as np

    from RobotSlicer.Logic import io
    from RobotSlicer.Logic.particles.scores import centerline_scores
    from RobotSlicer.Logic.synthetic import LungPair, VolumeGrid, grow_tree, render_ct
    from RobotSlicer.Logic.synthetic.pair import write_nrrd
    from RobotSlicer.Logic.synthetic.phantom import add_noise

    lungs = LungPair.default()
    tree = grow_tree(lungs, seed=0)
    info = Path("/proc/cpuinfo").read_text() if Path("/proc/cpuinfo").is_file() else ""
    model = next((ln.split(":", 1)[1].strip() for ln in info.splitlines() if ln.startswith("model name")),
                 platform.machine())
    print(f"CPU: {model}, {os.cpu_count()} cores visible, "
          f"OMP_NUM_THREADS={args.threads}; python {platform.python_version()}")
    header = f"{'volume':>26} {'mask':>10} {'wall s':>7} {'cpu s':>7} {'peak GB':>8} {'RSS GB':>7} " \
             f"{'particles':>10} {'precision':>10} {'recall':>7} {'|dr| mm':>8}"
    print(header)
    rows = []
    truth, branch = tree.sample(0.2)
    with tempfile.TemporaryDirectory() as tmp:
        for key in args.sizes.split(","):
            size, spacing = SIZES[key.strip()]
            grid = VolumeGrid.centered(size, spacing)
            phantom = render_ct(tree, lungs, grid, seed=1)
            ct_path, mask_path = Path(tmp) / f"ct{key}.nrrd", Path(tmp) / f"mask{key}.nrrd"
            write_nrrd(ct_path, add_noise(phantom.hu, 20.0, np.random.default_rng(2)), grid)
            write_nrrd(mask_path, phantom.mask, grid)
            geometry = io.ImageGeometry.axis_aligned(grid)
            del phantom
            for mode, given in (("segmented", "-"), ("given", str(mask_path))):
                out = Path(tmp) / f"particles{key}{mode}.npz"
                done = subprocess.run([sys.executable, __file__, "--child", str(ct_path), given, str(out)],
                                      check=True, capture_output=True, text=True,
                                      env={**os.environ, "OMP_NUM_THREADS": str(args.threads)})
                stats = json.loads(done.stdout.strip().splitlines()[-1])
                mask = io.read_volume(mask_path).array
                sc = centerline_scores(io.read_cloud(out), truth, tree.radius[branch], mask, geometry)
                name = f"{size[0]}x{size[1]}x{size[2]} ({spacing[2]} mm)"
                rows.append(f"{name:>26} {mode:>10} {stats['time_s']:7.1f} {stats['cpu_s']:7.1f} "
                            f"{stats['traced_gb']:8.2f} {stats['rss_gb']:7.2f} "
                            f"{stats['particles']:10d} {sc.precision:10.3f} {sc.recall:7.3f} {sc.radius_error:8.3f}")
                print(rows[-1], flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
