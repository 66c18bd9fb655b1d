"""The registration job: input files -> every output a user takes away (``robotslicer register``, ``batch``, Slicer).

Inputs are two CT volumes (vessel particles are extracted first, cached by content) or two vessel clouds, in any
format of :mod:`RobotSlicer.Logic.io`, with optional lung masks and landmarks. The job writes, in ``out``:

===============================================  ==================================================================
``transform.h5``                                 ITK displacement field, resampling convention (u(y) = phi^-1(y) - y,
                                                 LPS mm) over the fixed CT's extent, else over the clouds' bounding
                                                 box, at ``outputs.field_spacing`` mm
``moving_points_warped.vtk``                     the moving cloud mapped by phi (LPS; splines sampled,
                                                 :func:`~RobotSlicer.Logic.outputs.transfer.dense_view`)
``moving_particles.vtk``, ``fixed_particles.vtk``  the extracted particles (CT inputs only)
``moving_landmarks_warped.{fcsv,mrk.json,csv}``  phi(moving landmarks), LPS
``moving_warped.nrrd``                           the moving CT resampled on the fixed CT grid (moving CT or
                                                 ``warp_image`` given)
``jacobian.nrrd``                                det D phi over the moving CT's extent or cloud's box (spline
                                                 and LDDMM methods), moving space
``config.json``                                  the effective configuration (give it back with ``--config``)
``report.json``                                  method, parameters, timings per stage, point counts, versions,
                                                 TRE before / after (and snapped to voxels), quality
``report.png``                                   vessel trees before / after in three views, landmarks by error
===============================================  ==================================================================

Outputs are first written in a hidden staging folder beside ``out`` and moved in when everything succeeded,
``report.json`` last: a job that fails or is interrupted leaves no output at all, and a folder with a
``report.json`` is a finished job (what :mod:`.batch` resumes on).
"""

from __future__ import annotations

import contextlib
import json
import os
import platform
import shutil
import tempfile
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path

import numpy as np
import torch

from .. import io
from ..arrays import resolve_device
from ..cloud import VesselCloud
from ..errors import InputError
from ..outputs.evaluation import snap_to_voxel, tre_stats
from ..outputs.transfer import (
    bounding_geometry,
    dense_view,
    displacement_field,
    folded_fraction,
    jacobian_volume,
    quality_and_jacobian,
    resampled_geometry,
    warp_volume,
)
from ..particles import check_mask
from ..progress import Reporter
from ..registration.pipeline import SMOOTH_METHODS, register, warp_cloud
from .config import JobConfig, to_dict

WARPED_LANDMARK_SUFFIXES = (".fcsv", ".mrk.json", ".csv")
#: Distributions whose versions every report records.
VERSIONED = ("robotslicer", "numpy", "scipy", "torch", "pykeops", "geomloss", "SimpleITK", "vtk", "scikit-image")


@dataclass(frozen=True)
class JobInputs:
    """Paths of one registration job. ``moving``/``fixed``: two CT volumes or two vessel clouds. Masks: lung masks
    on the CT grids (CT inputs only). ``dirlab_case``, ``moving_image``, ``fixed_image``: the voxel grids that
    DIR-Lab ``.txt`` landmarks index (a CT input is its own grid); ``fixed_image`` also places the displacement field
    when the inputs are clouds. ``warp_image``: a moving CT to resample when the inputs are clouds."""

    moving: Path
    fixed: Path
    moving_landmarks: Path | None = None
    fixed_landmarks: Path | None = None
    moving_mask: Path | None = None
    fixed_mask: Path | None = None
    dirlab_case: str | None = None
    moving_image: Path | None = None
    fixed_image: Path | None = None
    warp_image: Path | None = None


def input_kind(path: Path, name: str) -> str:
    """``"ct"`` (a volume file or a DICOM series folder) or ``"cloud"``; refuses what is neither, naming ``name``."""
    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"{name}: no such file or folder: {p}")
    if p.is_dir():
        return "ct"
    suffix = io.files.full_suffix(p)
    if suffix in io.volumes.VOLUME_SUFFIXES:
        return "ct"
    if suffix in io.CLOUD_SUFFIXES:
        return "cloud"
    raise InputError(f"{name}: {p.name} is neither a CT volume {io.volumes.VOLUME_SUFFIXES} (or DICOM folder) nor a "
                     f"vessel cloud {io.CLOUD_SUFFIXES}")


@dataclass
class _Loaded:
    """What the job read, checked before any long computation."""

    kind: str
    moving_ct: io.Volume | None
    fixed_ct: io.Volume | None
    moving_mask: io.Volume | None
    fixed_mask: io.Volume | None
    moving_grid: io.ImageGeometry | None
    fixed_grid: io.ImageGeometry | None
    landmarks_moving: tuple | None
    landmarks_fixed: tuple | None
    warp_image: io.Volume | None


def _load(inputs: JobInputs, config: JobConfig) -> _Loaded:
    """Read and cross-check every input (kinds, grids, landmark counts) so that bad input fails in seconds."""
    kind, fixed_kind = input_kind(inputs.moving, "--moving"), input_kind(inputs.fixed, "--fixed")
    if kind != fixed_kind:
        raise InputError(f"--fixed: is a {'CT volume' if fixed_kind == 'ct' else 'vessel cloud'} but --moving is a "
                         f"{'CT volume' if kind == 'ct' else 'vessel cloud'}; give two CT volumes or two clouds")
    if kind == "cloud" and (inputs.moving_mask or inputs.fixed_mask):
        raise InputError("--moving-mask/--fixed-mask: lung masks go with CT inputs, not vessel clouds")
    if kind == "ct" and inputs.warp_image:
        raise InputError("--warp-image: the moving CT is warped already; give it only with cloud inputs")
    moving_grid, fixed_grid = landmark_grids(inputs.dirlab_case, inputs.moving_image, inputs.fixed_image)
    moving_ct = fixed_ct = moving_mask = fixed_mask = None
    if kind == "ct":
        moving_ct, fixed_ct = io.read_volume(inputs.moving, "--moving"), io.read_volume(inputs.fixed, "--fixed")
        moving_mask = io.read_volume(inputs.moving_mask, "--moving-mask") if inputs.moving_mask else None
        fixed_mask = io.read_volume(inputs.fixed_mask, "--fixed-mask") if inputs.fixed_mask else None
        for mask, ct, name in ((moving_mask, moving_ct, "--moving-mask"), (fixed_mask, fixed_ct, "--fixed-mask")):
            if mask is not None:
                check_mask(mask, ct.geometry, name)
        moving_grid, fixed_grid = moving_ct.geometry, fixed_ct.geometry  # a CT is the grid of its landmarks
    lm_moving, lm_fixed = read_landmark_pair(inputs.moving_landmarks, inputs.fixed_landmarks, moving_grid, fixed_grid)
    if config.outputs.snap_to_voxel and fixed_grid is None:
        raise InputError("--snap-to-voxel: needs the fixed image grid (CT inputs, --fixed-image or --dirlab-case)")
    warp = io.read_volume(inputs.warp_image, "--warp-image") if inputs.warp_image else None
    return _Loaded(kind, moving_ct, fixed_ct, moving_mask, fixed_mask, moving_grid, fixed_grid, lm_moving, lm_fixed,
                   warp)


def landmark_grids(dirlab_case: str | None, moving_image: Path | None, fixed_image: Path | None
                   ) -> tuple[io.ImageGeometry | None, io.ImageGeometry | None]:
    """The voxel grids that DIR-Lab ``.txt`` landmarks index: a DIR-Lab case (both sides), else each image's header
    (``--moving-image`` / ``--fixed-image``); None where neither is given."""
    if dirlab_case and (moving_image or fixed_image):
        raise InputError("--dirlab-case: give either a DIR-Lab case or --moving-image/--fixed-image, not both")
    if dirlab_case:
        grid = io.dirlab_geometry(dirlab_case)
        return grid, grid
    return (io.read_volume_geometry(moving_image, "--moving-image") if moving_image else None,
            io.read_volume_geometry(fixed_image, "--fixed-image") if fixed_image else None)


def read_landmark_pair(moving: Path | None, fixed: Path | None, moving_grid: io.ImageGeometry | None,
                       fixed_grid: io.ImageGeometry | None) -> tuple[tuple | None, tuple | None]:
    """``(labels, LPS points)`` of the moving and fixed landmark files given (None for a missing one); refuses two
    files whose rows cannot correspond, and DIR-Lab voxel indices without the flags that give their grid."""
    def read(path: Path | None, flag: str, grid: io.ImageGeometry | None, image: str) -> tuple | None:
        return None if path is None else io.read_landmarks(path, flag, geometry=grid,
                                                            geometry_hint=f"--dirlab-case copdN or {image}")

    lm_moving = read(moving, "--moving-landmarks", moving_grid, "--moving-image")
    lm_fixed = read(fixed, "--fixed-landmarks", fixed_grid, "--fixed-image")
    if lm_moving is not None and lm_fixed is not None and len(lm_moving[0]) != len(lm_fixed[0]):
        raise InputError(f"--fixed-landmarks: {len(lm_fixed[0])} landmarks, but --moving-landmarks has "
                         f"{len(lm_moving[0])}; rows must correspond")
    return lm_moving, lm_fixed


def versions() -> dict[str, str]:
    """Python and the versions of the distributions a result depends on."""
    found = {"python": platform.python_version()}
    for name in VERSIONED:
        with contextlib.suppress(metadata.PackageNotFoundError):
            found[name] = metadata.version(name)
    return found


@contextlib.contextmanager
def staged_output(out: Path):
    """Yield a hidden staging folder beside ``out``; on success move its files into ``out`` (``report.json``
    last), on any failure (or interruption) delete it. Stale staging folders of dead jobs are removed first."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise InputError(f"--out: {out} exists and is not a folder")
    out.parent.mkdir(parents=True, exist_ok=True)
    for stale in out.parent.glob(f".{out.name}.partial-*"):
        pid = stale.name.rsplit("-", 2)[-2]
        if not (pid.isdigit() and _alive(int(pid))):
            shutil.rmtree(stale, ignore_errors=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{out.name}.partial-{os.getpid()}-", dir=out.parent))
    try:
        yield staging
        out.mkdir(exist_ok=True)
        files = sorted(staging.iterdir(), key=lambda p: p.name == "report.json")
        for f in files:
            os.replace(f, out / f.name)
    finally:
        shutil.rmtree(staging, ignore_errors=True)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _extract(ct: io.Volume, mask: io.Volume | None, config: JobConfig, reporter: Reporter, side: str) -> VesselCloud:
    from ..particles import DEFAULT_CACHE, extract_particles

    with reporter.stage(f"extract {side}") as stage:
        cloud = extract_particles(ct, mask, config.particles, cache_dir=DEFAULT_CACHE, progress=stage.message)
    if len(cloud) < 2:
        raise InputError(f"--{side}: {len(cloud)} vessel particles found in the CT; is it a chest CT in HU?")
    return cloud


def run_job(inputs: JobInputs, config: JobConfig, out: str | os.PathLike, reporter: Reporter | None = None) -> dict:
    """Run one registration job and write its outputs into ``out`` (module docstring); return the report."""
    reporter = reporter or Reporter(bars=False)
    out = Path(out)
    method = config.resolved_method
    with reporter.stage("read inputs"):
        loaded = _load(inputs, config)
    with staged_output(out) as stage_dir:
        if loaded.kind == "ct":
            moving = _extract(loaded.moving_ct, loaded.moving_mask, config, reporter, "moving")
            fixed = _extract(loaded.fixed_ct, loaded.fixed_mask, config, reporter, "fixed")
            io.write_cloud(stage_dir / "moving_particles.vtk", moving)
            io.write_cloud(stage_dir / "fixed_particles.vtk", fixed)
        else:
            with reporter.stage("read clouds"):
                moving, fixed = io.read_cloud(inputs.moving, "--moving"), io.read_cloud(inputs.fixed, "--fixed")
        with reporter.stage("registration") as stage:
            result = register(moving, fixed, method, config.registration, progress=stage.message)
        report: dict = {
            "method": method, "requested_method": config.method, "preset": config.preset,
            "coordinate_system": "LPS", "units": "mm", "phi": "moving (exhale) -> fixed (inhale)",
            "inputs": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(inputs).items() if v is not None},
            "input_kind": loaded.kind, "n_moving": len(moving), "n_fixed": len(fixed),
            "parameters": result.options.describe(), "transform": result.transform.parameters(),
            "matchings": result.matchings, "registration_timings_s": result.timings_s,
        }
        with reporter.stage("transfer"):
            dense = dense_view(result.transform)  # splines sampled once for the dense outputs
            warped_cloud = warp_cloud(dense, moving)
            io.write_cloud(stage_dir / "moving_points_warped.vtk", warped_cloud)
            entries, landmark_points = _landmarks(result.transform, loaded, config, stage_dir)
            report.update(entries)
            field, entries = _field(dense, loaded, np.concatenate([fixed.points, warped_cloud.points]), config,
                                    stage_dir)
            report.update(entries)
        moving_image = loaded.moving_ct if loaded.moving_ct is not None else loaded.warp_image
        if moving_image is not None:
            with reporter.stage("warp moving CT"):
                warped = warp_volume(moving_image, field, loaded.fixed_grid or field.geometry)
                io.write_volume(stage_dir / "moving_warped.nrrd", warped)
                report["moving_warped"] = {"file": "moving_warped.nrrd", "grid": "fixed image" if loaded.fixed_grid
                                           else "displacement field grid"}
        if method in SMOOTH_METHODS:
            with reporter.stage("quality"):
                report.update(_quality(dense, moving.points, loaded.moving_ct, config, stage_dir))
        if config.outputs.figure:
            with reporter.stage("report figure"):
                from ..outputs.report_figure import write_report_figure

                write_report_figure(stage_dir / "report.png", moving.points, fixed.points, warped_cloud.points,
                                    landmark_points, title=f"{method}: {inputs.moving.name} -> "
                                    f"{inputs.fixed.name}")
                report["figure"] = "report.png"
        report["versions"] = versions()
        report["device"] = describe_device(resolve_device(config.registration.device))
        report["timings_s"] = {**reporter.timings_s, "total": round(sum(reporter.timings_s.values()), 3)}
        config_record = {**to_dict(config), "resolved_method": method}
        with io.atomic_output(stage_dir / "config.json") as tmp:
            tmp.write_text(json.dumps(config_record, indent=2))
        with io.atomic_output(stage_dir / "report.json") as tmp:
            tmp.write_text(json.dumps(report, indent=2))
    return report


def _landmarks(transform, loaded: _Loaded, config: JobConfig, stage_dir: Path) -> tuple[dict, tuple | None]:
    """Write phi(moving landmarks) in three formats; the report entries (TRE when fixed landmarks are given) and
    the ``(moving, warped, fixed)`` landmark points for the figure (None without fixed landmarks)."""
    if loaded.landmarks_moving is None:
        return {}, None
    labels, points = loaded.landmarks_moving
    warped = np.asarray(transform.transform_points(points))
    for suffix in WARPED_LANDMARK_SUFFIXES:
        io.write_landmarks(stage_dir / f"moving_landmarks_warped{suffix}", labels, warped)
    entries: dict = {"n_landmarks": len(labels), "landmarks_warped": [f"moving_landmarks_warped{s}"
                                                                       for s in WARPED_LANDMARK_SUFFIXES]}
    if loaded.landmarks_fixed is not None:
        target = loaded.landmarks_fixed[1]
        entries["initial_tre_mm"] = tre_stats(points, target)
        entries["tre_mm"] = tre_stats(warped, target)
        if config.outputs.snap_to_voxel:
            entries["tre_snapped_to_voxel_mm"] = tre_stats(snap_to_voxel(warped, loaded.fixed_grid), target)
        return entries, (points, warped, target)
    return entries, None


def _field(transform, loaded: _Loaded, fixed_space: np.ndarray, config: JobConfig, stage_dir: Path
           ) -> tuple[io.DisplacementField, dict]:
    """Write ``transform.h5`` over the fixed image extent (or the bounding box of ``fixed_space`` + 10 mm); the field
    and its report entries."""
    spacing = config.outputs.field_spacing
    if loaded.fixed_grid is not None:
        grid, where = resampled_geometry(loaded.fixed_grid, spacing), "fixed image extent"
    else:
        grid, where = bounding_geometry(fixed_space, spacing), "bounding box of the fixed and warped clouds + 10 mm"
    field = displacement_field(transform, grid)
    io.write_transform(stage_dir / "transform.h5", field)
    return field, {"displacement_field": {"file": "transform.h5", "convention": "ITK resampling (fixed -> moving)",
                                          "grid": where, **field.parameters()}}


def _quality(transform, moving_points: np.ndarray, moving_ct: io.Volume | None, config: JobConfig,
             stage_dir: Path) -> dict:
    """The ``quality`` report over the moving cloud's box and ``jacobian.nrrd``: det D phi on the moving CT's
    extent (else the moving cloud's box) at ``outputs.quality_spacing`` mm, moving (exhale) space."""
    spacing = config.outputs.quality_spacing
    summary, jacobian = quality_and_jacobian(transform, moving_points, spacing)  # the cloud's box, margin 0
    if moving_ct is not None:
        jacobian = jacobian_volume(transform, resampled_geometry(moving_ct.geometry, spacing))
    io.write_volume(stage_dir / "jacobian.nrrd", jacobian)
    return {"quality": {"region": "bounding box of the moving cloud", "splines": "sampled (transfer.dense_view)",
                        **summary},
            "jacobian": {"file": "jacobian.nrrd", "space": "moving (exhale)",
                         "grid": "moving CT extent" if moving_ct is not None else "moving cloud's box",
                         "folded_fraction": folded_fraction(jacobian), "spacing_mm": spacing}}


def describe_device(device: torch.device) -> str:
    """``"cpu"`` or ``"cuda (NAME)"``."""
    return f"cuda ({torch.cuda.get_device_name(device)})" if device.type == "cuda" else "cpu"
