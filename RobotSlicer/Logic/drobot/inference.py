r"""A trained D-RobOT network as a transform (step 2 of D-RobOT, between the RobOT pre-alignment and step 3).

:func:`deep_transform` samples ``levels[0]`` points of each (pre-aligned) cloud (:func:`sample_cloud`), runs the
network in eval mode and turns its output into a :class:`~RobotSlicer.Logic.transforms.Transform` of the moving space
(mm, LPS), for one of the deformation models:

- ``raw``: the level-0 flow ``Delta x_i`` at the sampled moving points, extended to any point by its nearest sampled
  point (:class:`~RobotSlicer.Logic.transforms.NearestNeighbourTransform`: exact at the samples, piecewise constant
  elsewhere, no Jacobian);
- ``spline``: ``x + sum_l k(x, c_l) Delta c_l / sum_l k(x, c_l)`` on the ``C`` control points
  (:class:`~RobotSlicer.Logic.transforms.SplineTransform`, the lung multi-Gaussian kernel);
- ``lddmm``: the diffeomorphism of Eq. ``shooting`` on the same control points whose geodesic fits the spline's
  displacements at the sampled moving points (radius weights, regularisation ``lddmm_reg``): the first-order
  momentum :func:`~RobotSlicer.Logic.transforms.lddmm.linearized_momentum` (``lddmm_iterations = 0``, the default: one
  linear solve), or that many L-BFGS evaluations of :func:`~RobotSlicer.Logic.transforms.lddmm.fit_lddmm` from it
  (minutes on a CPU); the geodesic is integrated by RK4 in ``lddmm_steps`` steps (default 3, against 4 in
  :class:`~RobotSlicer.Logic.transforms.lddmm.LddmmFitOptions`: the post-processing flows every point of the cloud).
  The shipped network is trained with the spline model; this is its projection on diffeomorphisms, not a network
  trained through the shooting.
"""

from __future__ import annotations

import functools
import logging
import time
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch

from ..cloud import VesselCloud
from ..errors import InputError
from ..transforms import NearestNeighbourTransform, SplineTransform, Transform, sampled_velocity
from ..transforms.lddmm import Integrator, LddmmFitOptions, LddmmTransform, fit_lddmm, linearized_momentum
from .network import DrobotNet, Prediction
from .weights import DEFAULT_RECORD, load_network

if TYPE_CHECKING:
    from ..registration.pipeline import Run

log = logging.getLogger(__name__)

DEFORMATION_MODELS = ("raw", "spline", "lddmm")


def sample_cloud(points: np.ndarray, radius: np.ndarray | None, n: int, least: int, seed: int, name: str
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Exactly ``n`` points of a cloud (and their radii, mm) for the network: a seeded random subset, or, for a
    cloud of fewer than ``n`` points, all of them plus seeded repeats (with a warning). A cloud of fewer than
    ``least`` points (the control points of the pyramid) is refused. Without radii every radius is 1 mm (the
    network reads only the log-ratio to the median radius, then 0) and a warning says so."""
    pts = np.asarray(points, dtype=np.float64)
    if len(pts) < least:
        raise InputError(f"{name}: {len(pts)} points, fewer than the {least} the D-RobOT network's pyramid needs "
                         f"(its control points)")
    if radius is None:
        log.warning("%s: the cloud has no radius; D-RobOT uses 1 mm for every point (no radius feature)", name)
        radius = np.ones(len(pts))
    rng = np.random.default_rng(seed)
    if len(pts) >= n:
        idx = np.sort(rng.choice(len(pts), size=n, replace=False))
    else:
        log.warning("%s: %d points, fewer than the network's %d: %d points are repeated", name, len(pts), n,
                    n - len(pts))
        idx = np.concatenate([np.arange(len(pts)), rng.choice(len(pts), size=n - len(pts), replace=True)])
    return pts[idx], np.asarray(radius, dtype=np.float64)[idx]


def predict(model: DrobotNet, moving: np.ndarray, moving_radius: np.ndarray | None, fixed: np.ndarray,
            fixed_radius: np.ndarray | None, seed: int = 0) -> tuple[Prediction, torch.Tensor, torch.Tensor]:
    """Eval-mode forward pass on samples of both clouds (mm). Returns the prediction, the sampled moving points
    (float32) and their radii."""
    cfg = model.config
    x, rx = sample_cloud(moving, moving_radius, cfg.n_points, cfg.n_control, seed, "moving")
    y, ry = sample_cloud(fixed, fixed_radius, cfg.n_points, cfg.n_control, seed + 1, "fixed")
    device = next(model.parameters()).device
    xt, rxt, yt, ryt = (torch.as_tensor(a, dtype=torch.float32, device=device) for a in (x, rx, y, ry))
    model.eval()
    with torch.no_grad():
        pred = model(xt, rxt, yt, ryt)
    return pred, xt, rxt


def deep_transform(model: DrobotNet, moving: np.ndarray, moving_radius: np.ndarray | None, fixed: np.ndarray,
                   fixed_radius: np.ndarray | None, deformation: str = "spline", *, seed: int = 0,
                   lddmm_iterations: int = 0, lddmm_reg: float = 0.1, lddmm_steps: int = 3) -> Transform:
    """The network's deformation of the (pre-aligned) moving cloud as a Transform (module docstring)."""
    if deformation not in DEFORMATION_MODELS:
        raise InputError(f"deformation: expected one of {DEFORMATION_MODELS}, got {deformation!r}")
    pred, x, rx = predict(model, moving, moving_radius, fixed, fixed_radius, seed)
    if deformation == "raw":
        return NearestNeighbourTransform(x.double(), pred.flows[0].double())
    spline = SplineTransform(pred.control.double(), pred.theta.double(), torch.ones_like(pred.theta[:, 0]).double(),
                             model.config.kernel)
    if deformation == "spline":
        return spline
    kernel = model.config.kernel
    integrator = Integrator("rk4", int(lddmm_steps))
    if int(lddmm_iterations) == 0:
        w = rx / rx.sum()
        momentum = linearized_momentum(x, pred.spline, w, pred.control, kernel, float(lddmm_reg))
        return LddmmTransform(pred.control, momentum, kernel=kernel, integrator=integrator)
    options = LddmmFitOptions(regularization=lddmm_reg, iterations=int(lddmm_iterations), integrator=integrator)
    return fit_lddmm(x, pred.spline, rx, control=pred.control, kernel=kernel, options=options)


@functools.lru_cache(maxsize=4)
def _cached_network(record: str, device: str) -> DrobotNet:
    return load_network(record, device=device)[0]


def drobot_deform(run: Run, prealign: Transform | None, moving: VesselCloud, fixed: VesselCloud,
                  deformation: str, post: bool = True) -> Transform:
    """Steps 2 and 3 of D-RobOT after ``prealign`` ``A`` (None: the identity). Step 2: the network
    (``drobot.weights``) with ``deformation`` on the pre-aligned moving cloud and the fixed cloud, its map ``N``
    composed after ``A``; with ``drobot.network_passes = K > 1``, ``N = N_K o ... o N_1``, pass ``k`` run on the
    moving cloud moved by ``N_{k-1} o ... o N_1`` (the same sampled points, moved) and the fixed cloud.
    Step 3 (skipped when ``post`` is False: ``N o A`` itself), by ``drobot.refine``:

    - ``"density"``: the density refinement of ``N o A`` (:meth:`~RobotSlicer.Logic.registration.pipeline.Run.density`:
      ``exp(v) o N o A`` fitted by :func:`~RobotSlicer.Logic.registration.density.fit_density`, then the ``density``
      method's post-processing and spline corrections); with ``drobot.refine_start = "best"`` the velocity is also
      fitted from ``A`` alone (the ``density`` method's fit) through the first ``drobot.refine_choose_after``
      levels, and the fit of lower density mismatch goes on alone to the last level and the corrections, so the
      result follows the network's map only where its fit matches the fixed cloud better;
    - None: ``drobot.smoothing_passes`` rounds of RobOT + anisotropic spline post-processing (``smoothing_reach``,
      ``s_local``; splines on ``post_centres`` matched points), the paper's step 3.

    The ``spline`` model and every post-processing spline are stored as the exponential of their sampled field with
    the zero-displacement prior ``post_prior`` (:func:`~RobotSlicer.Logic.transforms.velocity.sampled_velocity`),
    as ``density`` stores its corrections: a diffeomorphism, where the exact spline of the network's control points
    can fold."""
    opts = run.options
    start = time.perf_counter()
    run.progress(f"D-RobOT network ({deformation})")
    record = str(Path(opts.drobot.weights) if opts.drobot.weights is not None else DEFAULT_RECORD)
    model = _cached_network(record, str(run.x.device))
    aligned = torch.as_tensor(moving.points, dtype=torch.float64)
    if prealign is not None:
        with torch.no_grad():
            aligned = prealign._apply(aligned)
    deep: Transform | None = None
    for _ in range(opts.drobot.network_passes):
        with torch.no_grad():
            current = aligned if deep is None else deep._apply(aligned)
        step = deep_transform(model, current.numpy(), moving.radius, fixed.points, fixed.radius, deformation,
                              seed=opts.seed)
        if deformation == "spline":  # the network's spline as a diffeomorphism, as the corrections after it
            step = sampled_velocity(step, current, opts.post_prior)
        deep = step if deep is None else deep.then(step)
    assert deep is not None
    run.timed("network", start)
    transform = deep if prealign is None else prealign.then(deep)
    if not post:
        return transform
    if opts.drobot.refine == "density":
        alternatives = {"affine": prealign} if opts.drobot.refine_start == "best" and prealign is not None else None
        return run.density(transform, alternatives, opts.drobot.refine_choose_after)
    n = opts.drobot.smoothing_passes
    if not n:
        return transform
    return run.smooth(transform, n, opts.post_centres, sampled=True, prior=opts.post_prior)
