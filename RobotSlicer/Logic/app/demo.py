"""``robotslicer demo`` / ``make demo``: a synthetic exhale / inhale CT pair with landmarks, registered end to end.

The pair (:func:`RobotSlicer.Logic.synthetic.make_breathing_pair`: a vessel tree grown in adult-sized lungs, its CT
phantom at DIR-Lab resolution, a breathing motion of 20 mm mean displacement, 300 bifurcation landmarks) is written to
``OUT/inputs``; the job (:func:`RobotSlicer.Logic.app.job.run_job`) extracts the vessel particles of both CTs, registers
them and writes every output to ``OUT/registration``. The demo prints the landmark error before and after.
"""

from __future__ import annotations

from pathlib import Path

from ..progress import Reporter
from .config import JobConfig
from .job import JobInputs, run_job


def run_demo(out: Path, config: JobConfig, *, size: tuple[int, int, int] | None = None,
             spacing: tuple[float, float, float] | None = None, scale: float = 1.0, seed: int = 0,
             reporter: Reporter | None = None) -> str:
    """Generate the pair into ``out/inputs``, register it into ``out/registration``; return the error table and
    where the files are (text)."""
    from ..synthetic import LungPair, VolumeGrid, make_breathing_pair, write_breathing_pair
    from ..synthetic.grid import DIRLAB_SIZE, DIRLAB_SPACING

    reporter = reporter or Reporter(bars=False)
    grid = VolumeGrid.centered(tuple(size or DIRLAB_SIZE), tuple(spacing or DIRLAB_SPACING))
    with reporter.stage("synthetic CT pair") as stage:
        pair = make_breathing_pair(seed, lungs=LungPair.default(scale), grid=grid, progress=stage.message)
        paths = write_breathing_pair(Path(out) / "inputs", pair)
    inputs = JobInputs(moving=paths["exhale_ct"], fixed=paths["inhale_ct"],
                       moving_landmarks=paths["exhale_landmarks"], fixed_landmarks=paths["inhale_landmarks"])
    report = run_job(inputs, config, Path(out) / "registration", reporter)
    before, after = report["initial_tre_mm"], report["tre_mm"]
    lines = [
        f"Synthetic CT pair: {grid.size[0]} x {grid.size[1]} x {grid.size[2]} voxels of "
        f"{' x '.join(f'{s:g}' for s in grid.spacing)} mm, {report['n_landmarks']} landmarks; "
        f"{report['n_moving']} / {report['n_fixed']} vessel particles (exhale / inhale)",
        f"method {report['method']} (preset {report['preset']}), {report['timings_s']['total']:.0f} s in all",
        f"{'landmark error (mm)':<22}{'mean':>8}{'median':>8}{'p75':>8}{'max':>8}",
        *(f"{name:<22}{s['mean']:>8.2f}{s['median']:>8.2f}{s['p75']:>8.2f}{s['max']:>8.2f}"
          for name, s in (("before", before), ("after", after))),
        f"inputs:  {Path(out) / 'inputs'}",
        f"outputs: {Path(out) / 'registration'} (transform.h5, moving_warped.nrrd, moving_landmarks_warped.*, "
        "report.json, report.png)",
    ]
    return "\n".join(lines)
