"""Every registration method and its peers on a real lung vessel pair and two synthetic ones: one table, one run.

Datasets (``--datasets``, default all three):

- ``copd1``: the real pair ``$ROBOTSLICER_SHARED/data/copd1_vessels`` (DIR-Lab copd1 as released in PVT1010: 60k
  exhale particles moving, 60k inhale particles fixed, radius in mm; the 300 DIR-Lab expert landmarks, row i <-> row
  i; read its README). Skipped, with a message naming the folder, when it is absent. The landmarks only evaluate:
  nothing here is chosen from them.
- ``shared-pair``: the shared synthetic vessel pair (``data/synthetic_vessel_pair``, 30k points, point i of the
  source <-> point i of the target), evaluated on a seeded subset of ``--landmarks`` source points (``--seed``: seed
  0 and 300 points are the subset of ``bench/job.py``).
- ``synthetic-ct``: a :func:`~RobotSlicer.Logic.synthetic.make_breathing_pair` CT pair (seed ``--seed``, 20 mm mean
  motion, 300 bifurcation landmarks) on a ``--ct-size`` grid with DIR-Lab's field of view (512 x 512 x 121 voxels of
  0.625 x 0.625 x 2.5 mm, scaled to the size), both CTs run through
  :func:`~RobotSlicer.Logic.particles.extract_particles` (lung masks segmented from the CT, as ``robotslicer demo``;
  default particle parameters; the particle cache is used, the extraction time is printed, not tabulated).

Methods (``--methods``, default every name of :data:`RobotSlicer.Logic.registration.pipeline.METHODS`): each is
:func:`RobotSlicer.Logic.registration.register` with the ``lung`` preset's registration options (``--max-points``: the
matchings use a seeded subset of at most that many points of each cloud; default all), as ``robotslicer register``.

Variants (``--variants``, default all; ``none``: none), each a method of the list with some registration options
changed (:data:`VARIANTS`), in the same table:

- ``srobot-spline+features`` / ``density+features``: the geometric features in every RobOT matching (radius and
  local direction at 2 mm-equivalents each, ``features.radius = features.direction = 2``);
- ``srobot-spline+post``: the paper's post-processing, ``smoothing_passes = 2`` (reach 10 mm, vessel-preserving
  anisotropic spline, twice; off in the preset);
- ``density+post``: the density fit followed by RobOT corrections (one post-processing pass, then spline passes at
  reach 10 and 5 mm: ``registration.options.CORRECTIONS``, the default before 2026-12-25 and ``lung-fast``'s);
  ``density+post2``: the same with two post-processing passes.

Peers (``--peers``, default all five), in the same table; ``--max-points`` applies to the ICPs as well:

- ``cpd-affine``, ``cpd-nonrigid``, ``cpd-affine+nonrigid`` (the affine, then the non-rigid from it): Coherent Point
  Drift (pycpd's ``AffineRegistration`` / ``DeformableRegistration``) on seeded subsamples of ``--cpd-points``
  points of each cloud (default 3,000: its EM holds dense M x N matrices and, non-rigid, solves an M x M system per
  iteration; time, not memory, is what bounds it on a CPU), each cloud normalised to zero mean and unit RMS radius
  as the CPD reference code does, with that code's defaults (outlier weight 0.1; non-rigid beta = 2, lambda = 3 in
  normalised units) and pycpd's stopping rule (variance change < 1e-3, at most 100 iterations). The non-rigid
  displacement ``G(z, Y) W`` is extended to any point ``z`` by the same Gaussian kernel (the landmarks, the
  Jacobian grid). The non-rigid M-step is pycpd's with ``diag(P1) G`` as a row scaling (pycpd 2.0.0 multiplies by
  the dense diagonal matrix, M^3 operations per iteration; same result).
- ``icp-rigid``: Open3D ``registration_icp``, point to point, from the centroid alignment, at correspondence
  distances 20, 10 then 5 mm (the reaches of the ``srobot-spline`` passes), at most 50 iterations each.
- ``icp-affine``: Open3D has no affine ICP: the same loop written here with scipy's cKDTree (nearest fixed point of
  each moving point within the distance) and the library's :func:`~RobotSlicer.Logic.transforms.fit_affine`.

Columns: TRE (mm) of phi(moving landmarks) against the fixed landmarks: mean, median, p75, p95, share under 2 and
5 mm (:func:`RobotSlicer.Logic.outputs.evaluation.tre_summary`); ``jac min`` and ``folded`` (share of voxels with det
D phi <= 0) from :func:`RobotSlicer.Logic.outputs.transfer.quality` over the moving cloud's box at the ``lung`` preset's
``quality_spacing`` (8 mm), splines sampled as the register job does (only for transforms with a Jacobian: not for
``nn`` / ``robot-raw``, whose nearest-neighbour extension is piecewise constant); wall time per stage (the
``timings_s`` of the registration result: matching, fit, ...; for the peers their own step) and the total, in s;
``quality s``: the time of the quality summary (not in the total). ``points``: the points each method fitted to
(moving/fixed). ``initial`` is the identity. A method that fails gets a row with its error, and the run goes on.

Run from the repository root (one thread: the machine is shared)::

    ROBOTSLICER_SHARED=../shared .venv/bin/python bench/real_lung.py --threads 1 \
        [--datasets copd1,shared-pair,synthetic-ct] [--methods nn,robot-affine] [--peers cpd-affine,icp-rigid] \
        [--variants srobot-spline+post,density+post] \
        [--max-points 20000] [--cpd-points 3000] [--ct-size 256,256,121] [--seed 0] [--markdown] [--json out.json]

The optional peers come with the ``bench`` extra (``pip install -e ".[bench]"``); a peer whose package is missing
gets a row saying so. Open3D's wheel needs the system's libusb-1.0 (Debian: ``apt-get install libusb-1.0-0``).
"""

from __future__ import annotations

import os
import sys


def _threads_from_argv(argv: list[str]) -> None:
    """``--threads N`` as the BLAS / OpenMP thread count, set before numpy, torch and Open3D load."""
    for i, arg in enumerate(argv):
        value = arg.split("=", 1)[1] if arg.startswith("--threads=") else argv[i + 1] if (
            arg == "--threads" and i + 1 < len(argv)) else None
        if value is not None:
            for name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
                os.environ[name] = value


if __name__ == "__main__":
    _threads_from_argv(sys.argv[1:])

import argparse  # noqa: E402
import contextlib  # noqa: E402
import datetime  # noqa: E402
import functools  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import time  # noqa: E402
import traceback  # noqa: E402
from collections.abc import Callable  # noqa: E402
from dataclasses import dataclass, field  # noqa: E402
from importlib import metadata  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402

from RobotSlicer.Logic.cloud import VesselCloud  # noqa: E402
from RobotSlicer.Logic.outputs.evaluation import tre_summary  # noqa: E402
from RobotSlicer.Logic.registration.options import CORRECTIONS  # noqa: E402
from RobotSlicer.Logic.transforms import (  # noqa: E402
    AffineTransform,
    ComposedTransform,
    NearestNeighbourTransform,
    Transform,
    fit_affine,
)

DATASETS = ("copd1", "shared-pair", "synthetic-ct")
PEERS = ("cpd-affine", "cpd-nonrigid", "cpd-affine+nonrigid", "icp-rigid", "icp-affine")
#: Correspondence distances of the ICP stages (mm): the reaches of the ``srobot-spline`` passes.
ICP_DISTANCES_MM = (20.0, 10.0, 5.0)
ICP_ITERATIONS = 50
#: CPD reference-code defaults (Myronenko & Song's ``cpd_register``): outlier weight, kernel width, regularisation.
CPD_OUTLIERS = 0.1
CPD_BETA = 2.0
CPD_LAMBDA = 3.0
_FEATURES = {"features": {"radius": 2.0, "direction": 2.0}}
#: Variant name -> (method, changes to the ``lung`` preset's registration options, in config.json's names).
VARIANTS: dict[str, tuple[str, dict]] = {
    "srobot-spline+features": ("srobot-spline", _FEATURES),
    "srobot-spline+post": ("srobot-spline", {"smoothing_passes": 2}),
    "density+features": ("density", _FEATURES),
    "density+post": ("density", {"density": dict(CORRECTIONS)}),
    "density+post2": ("density", {"density": {**CORRECTIONS, "smoothing_passes": 2}}),
}


# ----------------------------------------------------------------------------------------------------------- peers


class KernelDisplacementTransform(Transform):
    """CPD's non-rigid map in mm: ``phi(z) = s_x (z' + G(z', Y') W) + mu_x`` with ``z' = (z - mu_y) / s_y``, the
    normalised moving points ``Y'`` and pycpd's kernel ``G(a, b) = exp(-|a - b|^2 / (2 beta^2))``. Its inverse is the
    generic fixed-point iteration (:meth:`Transform._invert`)."""

    def __init__(self, control: np.ndarray, coefficients: np.ndarray, beta: float, moving_frame: tuple,
                 fixed_frame: tuple, chunk: int = 4096) -> None:
        self.control = torch.as_tensor(np.asarray(control, dtype=np.float64))
        self.coefficients = torch.as_tensor(np.asarray(coefficients, dtype=np.float64))
        self.beta = float(beta)
        self.mu_y, self.s_y = torch.as_tensor(moving_frame[0], dtype=torch.float64), float(moving_frame[1])
        self.mu_x, self.s_x = torch.as_tensor(fixed_frame[0], dtype=torch.float64), float(fixed_frame[1])
        self.chunk = int(chunk)

    def _apply(self, points: torch.Tensor) -> torch.Tensor:
        z = (points.double() - self.mu_y) / self.s_y
        out = torch.empty_like(z)
        for i in range(0, z.shape[0], self.chunk):
            block = z[i:i + self.chunk]
            g = torch.exp(-torch.cdist(block, self.control).square() / (2.0 * self.beta**2))
            out[i:i + self.chunk] = block + g @ self.coefficients
        return (out * self.s_x + self.mu_x).to(points.dtype)

    def parameters(self) -> dict:
        return {"type": "CPD non-rigid (Gaussian kernel displacement, normalised frames)",
                "n_control": int(self.control.shape[0]), "beta_normalised": self.beta}


def _frame(points: np.ndarray) -> tuple[np.ndarray, float]:
    """Centroid and RMS distance to it: the CPD reference code's normalisation of each cloud."""
    mu = points.mean(0)
    return mu, float(np.sqrt(((points - mu) ** 2).sum(1).mean()))


def cpd_affine(moving: np.ndarray, fixed: np.ndarray) -> AffineTransform:
    """pycpd ``AffineRegistration`` of ``moving`` onto ``fixed`` ((N, 3) mm; both normalised), as a transform of
    moving mm to fixed mm."""
    from pycpd import AffineRegistration

    (mu_y, s_y), (mu_x, s_x) = _frame(moving), _frame(fixed)
    reg = AffineRegistration(X=(fixed - mu_x) / s_x, Y=(moving - mu_y) / s_y, w=CPD_OUTLIERS)
    reg.register()
    b, t = np.asarray(reg.B), np.asarray(reg.t).reshape(3)  # y' -> y' B + t (rows)
    matrix = (s_x / s_y) * b.T
    return AffineTransform(matrix, s_x * t + mu_x - matrix @ mu_y)


def cpd_nonrigid(moving: np.ndarray, fixed: np.ndarray) -> KernelDisplacementTransform:
    """pycpd ``DeformableRegistration`` (Gaussian kernel, beta = 2, lambda = 3 and outlier weight 0.1 in normalised
    units) of ``moving`` onto ``fixed`` ((N, 3) mm), extended to any point by its kernel."""
    from pycpd import DeformableRegistration

    class _RowScaled(DeformableRegistration):
        def update_transform(self) -> None:  # pycpd's Eq. 22 with diag(P1) G as a row scaling
            a = self.P1[:, None] * self.G + self.alpha * self.sigma2 * np.eye(self.M)
            b = self.P @ self.X - self.P1[:, None] * self.Y
            self.W = np.linalg.solve(a, b)

    (mu_y, s_y), (mu_x, s_x) = _frame(moving), _frame(fixed)
    y = (moving - mu_y) / s_y
    reg = _RowScaled(X=(fixed - mu_x) / s_x, Y=y, alpha=CPD_LAMBDA, beta=CPD_BETA, w=CPD_OUTLIERS)
    reg.register()
    return KernelDisplacementTransform(y, reg.W, CPD_BETA, (mu_y, s_y), (mu_x, s_x))


def cpd_affine_nonrigid(moving: np.ndarray, fixed: np.ndarray) -> Transform:
    """:func:`cpd_affine`, then :func:`cpd_nonrigid` of the affinely warped moving points: the usual CPD pipeline
    for large motions (the non-rigid term's regularisation also penalises the global motion)."""
    affine = cpd_affine(moving, fixed)
    return affine.then(cpd_nonrigid(np.asarray(affine.transform_points(moving)), fixed))


def _centroid_shift(moving: np.ndarray, fixed: np.ndarray) -> np.ndarray:
    start = np.eye(4)
    start[:3, 3] = fixed.mean(0) - moving.mean(0)
    return start


def icp_rigid(moving: np.ndarray, fixed: np.ndarray, distances: tuple[float, ...] = ICP_DISTANCES_MM,
              iterations: int = ICP_ITERATIONS) -> AffineTransform:
    """Open3D point-to-point ICP (rigid) of ``moving`` onto ``fixed`` ((N, 3) mm) from the centroid alignment, one
    stage per correspondence distance (mm)."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    source, target = o3d.geometry.PointCloud(), o3d.geometry.PointCloud()
    source.points, target.points = o3d.utility.Vector3dVector(moving), o3d.utility.Vector3dVector(fixed)
    matrix = _centroid_shift(moving, fixed)
    for distance in distances:
        result = reg.registration_icp(source, target, float(distance), matrix,
                                      reg.TransformationEstimationPointToPoint(with_scaling=False),
                                      reg.ICPConvergenceCriteria(max_iteration=int(iterations)))
        matrix = np.array(result.transformation)
    return AffineTransform(matrix[:3, :3], matrix[:3, 3])


def icp_affine(moving: np.ndarray, fixed: np.ndarray, distances: tuple[float, ...] = ICP_DISTANCES_MM,
               iterations: int = ICP_ITERATIONS, settle_mm: float = 0.05) -> AffineTransform:
    """Affine ICP of ``moving`` onto ``fixed`` ((N, 3) mm): from the centroid alignment, per correspondence distance,
    nearest fixed point of each warped moving point (cKDTree), pairs closer than the distance fitted by
    :func:`~RobotSlicer.Logic.transforms.fit_affine`, until no point moves by ``settle_mm`` or after ``iterations``."""
    from scipy.spatial import cKDTree

    tree = cKDTree(fixed)
    shift = _centroid_shift(moving, fixed)
    transform = AffineTransform(shift[:3, :3], shift[:3, 3])
    current = transform.transform_points(moving)
    for distance in distances:
        for _ in range(int(iterations)):
            d, j = tree.query(current, distance_upper_bound=float(distance))
            keep = np.isfinite(d)
            if keep.sum() < 4:
                break
            transform = fit_affine(moving[keep], fixed[j[keep]] - moving[keep])
            warped = np.asarray(transform.transform_points(moving))
            moved = float(np.linalg.norm(warped - current, axis=1).max())
            current = warped
            if moved < settle_mm:
                break
    return transform


PEER_FUNCTIONS: dict[str, Callable[[np.ndarray, np.ndarray], Transform]] = {
    "cpd-affine": cpd_affine, "cpd-nonrigid": cpd_nonrigid, "cpd-affine+nonrigid": cpd_affine_nonrigid,
    "icp-rigid": icp_rigid, "icp-affine": icp_affine}
PEER_PACKAGES = {"cpd-affine": "pycpd", "cpd-nonrigid": "pycpd", "cpd-affine+nonrigid": "pycpd", "icp-rigid": "open3d",
                 "icp-affine": "scipy"}


# -------------------------------------------------------------------------------------------------------- datasets


@dataclass
class Case:
    """One pair: moving / fixed clouds, corresponding landmarks (mm, LPS) and a note for the table."""

    name: str
    moving: VesselCloud
    fixed: VesselCloud
    landmarks_moving: np.ndarray
    landmarks_fixed: np.ndarray
    note: str = ""


def load_copd1(shared: Path) -> Case:
    from RobotSlicer.Logic import io

    folder = shared / "data" / "copd1_vessels"
    moving = io.read_cloud(folder / "copd1_exhale_vessels.vtk", "copd1 exhale")
    fixed = io.read_cloud(folder / "copd1_inhale_vessels.vtk", "copd1 inhale")
    _, lm_moving = io.read_landmarks(folder / "copd1_exhale_landmarks.csv", "copd1 exhale landmarks")
    _, lm_fixed = io.read_landmarks(folder / "copd1_inhale_landmarks.csv", "copd1 inhale landmarks")
    return Case("copd1", moving, fixed, lm_moving, lm_fixed,
                f"real DIR-Lab copd1 (PVT1010), {len(moving)} / {len(fixed)} particles, {len(lm_moving)} expert "
                "landmarks")


def load_shared_pair(shared: Path, seed: int, n_landmarks: int) -> Case:
    from RobotSlicer.Logic.io import read_synthetic_vessel_pair

    source, target = read_synthetic_vessel_pair(shared / "data" / "synthetic_vessel_pair")
    idx = np.sort(np.random.default_rng(seed).choice(len(source), size=min(n_landmarks, len(source)),
                                                     replace=False))
    return Case("shared-pair", source, target, source.points[idx], target.points[idx],
                f"shared synthetic vessel pair, {len(source)} / {len(target)} points, {len(idx)} source points "
                f"(seed {seed}) as landmarks")


def make_ct_case(size: tuple[int, int, int], seed: int) -> Case:
    from RobotSlicer.Logic import io
    from RobotSlicer.Logic.particles import DEFAULT_CACHE, extract_particles
    from RobotSlicer.Logic.synthetic import VolumeGrid, make_breathing_pair

    start = time.perf_counter()
    pair = make_breathing_pair(seed, grid=VolumeGrid.dirlab_field_of_view(size))
    made = time.perf_counter() - start
    grid = pair.grid
    geometry = io.ImageGeometry.axis_aligned(grid)
    start = time.perf_counter()
    clouds = [extract_particles(io.Volume(ct, geometry), None, cache_dir=DEFAULT_CACHE)
              for ct in (pair.exhale_ct, pair.inhale_ct)]
    extracted = time.perf_counter() - start
    return Case("synthetic-ct", clouds[0], clouds[1], pair.exhale_landmarks, pair.inhale_landmarks,
                f"synthetic CT pair seed {seed}, {'x'.join(map(str, size))} voxels of "
                f"{' x '.join(f'{s:.3g}' for s in grid.spacing)} mm, {len(clouds[0])} / {len(clouds[1])} extracted "
                f"particles, {len(pair.labels)} bifurcation landmarks (pair {made:.0f} s, extraction "
                f"{extracted:.0f} s with the particle cache)")


# -------------------------------------------------------------------------------------------------------- measuring


@dataclass
class Row:
    dataset: str
    method: str
    tre: dict | None = None
    quality: dict | None = None
    timings_s: dict = field(default_factory=dict)
    points: str = ""
    error: str = ""
    quality_s: float | None = None


def has_jacobian(transform: Transform) -> bool:
    """False for a transform with a nearest-neighbour factor (piecewise constant: no meaningful Jacobian)."""
    parts = transform.transforms if isinstance(transform, ComposedTransform) else [transform]
    return not any(isinstance(t, NearestNeighbourTransform) for t in parts)


def evaluate(case: Case, method: str, transform: Transform, timings: dict, points: str,
             quality_spacing: float) -> Row:
    """TRE of ``transform`` on the case's landmarks and the register job's quality summary."""
    from RobotSlicer.Logic.outputs.transfer import dense_view, quality

    warped = np.asarray(transform.transform_points(np.asarray(case.landmarks_moving, dtype=np.float64)))
    row = Row(case.name, method, tre_summary(warped, case.landmarks_fixed), timings_s=timings, points=points)
    if has_jacobian(transform):
        start = time.perf_counter()
        row.quality = quality(dense_view(transform), case.moving.points, quality_spacing)
        row.quality_s = time.perf_counter() - start
    return row


def run_method(case: Case, method: str, options, quality_spacing: float, label: str | None = None) -> Row:
    """``method`` with ``options`` on the case; the row is named ``label`` (a variant's name) or the method."""
    from RobotSlicer.Logic.registration.pipeline import register

    result = register(case.moving, case.fixed, method, options)
    n = options.max_points
    points = f"{min(len(case.moving), n or len(case.moving))}/{min(len(case.fixed), n or len(case.fixed))}"
    return evaluate(case, label or method, result.transform, dict(result.timings_s), points, quality_spacing)


def run_peer(case: Case, peer: str, max_points: int | None, cpd_points: int, seed: int,
             quality_spacing: float) -> Row:
    n = cpd_points if peer.startswith("cpd") else max_points
    moving, fixed = case.moving.subsample(n, seed), case.fixed.subsample(n, seed + 1)
    start = time.perf_counter()
    transform = PEER_FUNCTIONS[peer](moving.points, fixed.points)
    elapsed = time.perf_counter() - start
    step = "cpd" if peer.startswith("cpd") else "icp"
    return evaluate(case, peer, transform, {step: elapsed, "total": elapsed}, f"{len(moving)}/{len(fixed)}",
                    quality_spacing)


def peer_available(peer: str) -> str | None:
    """None when the peer's package imports, else why not."""
    package = PEER_PACKAGES[peer]
    try:
        __import__(package)
    except Exception as exc:  # ImportError, or OSError for a missing system library (Open3D: libusb)
        return f"{package} not importable ({type(exc).__name__}: {exc}); install the bench extra"
    return None


# ----------------------------------------------------------------------------------------------------------- table

COLUMNS = ("dataset", "method", "points", "mean", "median", "p75", "p95", "<2mm", "<5mm", "jac min", "folded",
           "stages s", "total s", "quality s")


def _cells(row: Row) -> list[str]:
    if row.error:
        return [row.dataset, row.method, row.points, row.error] + [""] * (len(COLUMNS) - 4)
    t, q = row.tre, row.quality
    stages = ", ".join(f"{k} {v:.1f}" for k, v in row.timings_s.items() if k != "total")
    total = row.timings_s.get("total")
    return [row.dataset, row.method, row.points, f"{t['mean']:.2f}", f"{t['median']:.2f}", f"{t['p75']:.2f}",
            f"{t['p95']:.2f}", f"{100 * t['under_2mm']:.0f}%", f"{100 * t['under_5mm']:.0f}%",
            "—" if q is None else f"{q['jacobian_min']:.3f}",
            "—" if q is None else f"{100 * q['folded_fraction']:.2f}%", stages,
            "" if total is None else f"{total:.1f}", "" if row.quality_s is None else f"{row.quality_s:.1f}"]


def render(rows: list[Row], markdown: bool) -> str:
    """The table as Markdown or as aligned text (a failed or skipped row: its message after the method)."""
    table = [list(COLUMNS)] + [_cells(r) for r in rows]
    if markdown:
        lines = ["| " + " | ".join(table[0]) + " |", "|" + "---|" * len(COLUMNS)]
        return "\n".join(lines + ["| " + " | ".join(c) + " |" for c in table[1:]])
    full = [table[0]] + [c for c, r in zip(table[1:], rows, strict=True) if not r.error]
    widths = [max(len(c[i]) for c in full) for i in range(len(COLUMNS))]
    lines = []
    for cells, row in zip(table, [None, *rows], strict=True):
        if row is not None and row.error:
            lines.append("  ".join(c.ljust(widths[i]) for i, c in enumerate(cells[:3])) + "  " + row.error)
        else:
            lines.append("  ".join(c.ljust(widths[i]) if i < 3 or i == 11 else c.rjust(widths[i])
                                   for i, c in enumerate(cells)).rstrip())
    return "\n".join(lines)


def machine_line(threads: int) -> str:
    info = Path("/proc/cpuinfo").read_text() if Path("/proc/cpuinfo").is_file() else ""
    model = next((ln.split(":", 1)[1].strip() for ln in info.splitlines() if ln.startswith("model name")),
                 platform.machine())
    found = []
    for name in ("torch", "pykeops", "numpy", "scipy", "pycpd", "open3d-cpu", "open3d"):
        with contextlib.suppress(metadata.PackageNotFoundError):
            found.append(f"{name} {metadata.version(name)}")
    when = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC")
    return (f"{when}; CPU: {model}, {os.cpu_count()} cores visible, {threads} thread(s); python "
            f"{platform.python_version()}; " + ", ".join(found))


def _names(text: str | None, known: tuple[str, ...], what: str) -> tuple[str, ...]:
    if text is None:
        return known
    names = tuple(n.strip() for n in text.split(",") if n.strip())
    unknown = [n for n in names if n not in known]
    if unknown:
        raise SystemExit(f"--{what}: unknown {', '.join(unknown)}; known: {', '.join(known)}")
    return names


def main(argv: list[str] | None = None) -> int:
    from RobotSlicer.Logic.app.config import AUTO_METHOD, build_config, merged
    from RobotSlicer.Logic.registration.pipeline import METHODS

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--datasets", help=f"comma-separated among {', '.join(DATASETS)} (default all)")
    parser.add_argument("--methods", help=f"comma-separated among {', '.join(METHODS)} (default all; 'none': none)")
    parser.add_argument("--variants", help=f"comma-separated among {', '.join(VARIANTS)} (default all; 'none': none)")
    parser.add_argument("--peers", help=f"comma-separated among {', '.join(PEERS)} (default all; 'none': none)")
    parser.add_argument("--max-points", type=int, default=None,
                        help="matching subset per cloud for the methods and the ICPs (default all points)")
    parser.add_argument("--cpd-points", type=int, default=3000, help="CPD subsample per cloud (default 3000)")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--landmarks", type=int, default=300, help="shared-pair points evaluated (default 300)")
    parser.add_argument("--ct-size", default="256,256,121", help="synthetic CT voxels nx,ny,nz (DIR-Lab field of "
                        "view; 512,512,121 is DIR-Lab's grid; default 256,256,121)")
    parser.add_argument("--shared", type=Path, default=Path(os.environ.get("ROBOTSLICER_SHARED", "../shared")))
    parser.add_argument("--markdown", action="store_true", help="print the table as Markdown")
    parser.add_argument("--json", type=Path, help="also write every row as JSON here")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    datasets = _names(args.datasets, DATASETS, "datasets")
    methods = () if args.methods == "none" else _names(args.methods, tuple(METHODS), "methods")
    peers = () if args.peers == "none" else _names(args.peers, PEERS, "peers")
    variants = () if args.variants == "none" else _names(args.variants, tuple(VARIANTS), "variants")
    ct_size = tuple(int(n) for n in args.ct_size.split(","))
    config = build_config("lung", [{"registration": {"max_points": args.max_points, "seed": args.seed}}])
    spacing = config.outputs.quality_spacing
    machine = machine_line(args.threads)
    print(machine)

    cases: list[Case] = []
    notes: list[str] = [f"methods: preset lung, max_points {args.max_points or 'all'}; the default (auto) is "
                        f"{AUTO_METHOD}; CPD on {args.cpd_points} points per cloud"]
    loaders = {"copd1": (lambda: load_copd1(args.shared), args.shared / "data" / "copd1_vessels"),
               "shared-pair": (lambda: load_shared_pair(args.shared, args.seed, args.landmarks),
                               args.shared / "data" / "synthetic_vessel_pair"),
               "synthetic-ct": (lambda: make_ct_case(ct_size, args.seed), None)}
    for name in datasets:
        load, folder = loaders[name]
        if folder is not None and not folder.is_dir():
            notes.append(f"{name}: skipped, no folder {folder} (set ROBOTSLICER_SHARED)")
            print(notes[-1], file=sys.stderr)
            continue
        print(f"{name}: loading", file=sys.stderr, flush=True)
        cases.append(load())
        notes.append(f"{name}: {cases[-1].note}")

    rows: list[Row] = []
    skipped = {p: why for p in peers if (why := peer_available(p))}
    for case in cases:
        rows.append(Row(case.name, "initial", tre_summary(case.landmarks_moving, case.landmarks_fixed),
                        points=f"{len(case.moving)}/{len(case.fixed)}"))
        jobs = [(m, functools.partial(run_method, case, m, config.registration, spacing)) for m in methods]
        jobs += [(v, functools.partial(run_method, case, VARIANTS[v][0],
                                       merged(config.registration, VARIANTS[v][1], "registration"), spacing, v))
                 for v in variants]
        jobs += [(p, functools.partial(run_peer, case, p, args.max_points, args.cpd_points, args.seed, spacing))
                 for p in peers if p not in skipped]
        for name, job in jobs:
            print(f"{case.name}: {name} ...", file=sys.stderr, flush=True)
            try:
                rows.append(job())
            except Exception as exc:  # one failing method must not lose the others' rows
                traceback.print_exc()
                rows.append(Row(case.name, name, error=f"failed: {type(exc).__name__}: {exc}"[:200]))
            print(render(rows[-1:], False).splitlines()[-1], file=sys.stderr, flush=True)
        rows += [Row(case.name, p, error=f"skipped: {why}") for p, why in skipped.items()]
    print()
    print(render(rows, args.markdown))
    for note in notes:
        print(("- " if args.markdown else "") + note)
    if args.json:
        args.json.write_text(json.dumps({"machine": machine, "notes": notes,
                                         "rows": [vars(r) for r in rows]}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
