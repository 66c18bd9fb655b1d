"""Registration: a moving (exhale) vessel cloud and a fixed (inhale) one in, a transform phi out.

phi maps moving points (mm, LPS) to fixed space. :func:`register` runs one method of the registry
:data:`REGISTRY` (a :class:`Method` per name: ``nn``, ``robot-raw``, ``robot-rigid``, ``robot-affine``,
``srobot-spline``, ``srobot-lddmm``, ``density``, ``drobot-raw``, ``drobot-spline``, ``drobot-lddmm``; each class
docstring states its steps) on a :class:`Run`: the subsampled clouds as tensors, the options, the timer, the log of
every RobOT matching, and the building blocks the methods share -- :meth:`Run.match` (one RobOT matching of the
warped moving points), :meth:`Run.linear` (rigid / affine models re-matched until they settle),
:meth:`Run.passes` (one matching + fit per reach, composed), :meth:`Run.lddmm` (coarse-to-fine momentum fits) and
:meth:`Run.smooth` (the paper's post-processing: a matching at ``smoothing_reach`` = 10 mm smoothed by the
vessel-preserving anisotropic spline, composed with the transform; the paper applies it twice) and
:meth:`Run.density` (density alignment from a start transform and its corrections: ``density``, ``drobot-*``).

**Why unbalanced refinements.** Balanced OT moves all the mass of one cloud onto the other, so any difference in the
clouds' mass *distribution* becomes displacement. Two CT extractions never carry the same mass where the lung
changed volume: at inhale a vessel is longer (more particles) and wider (larger radius), so the inhale cloud is
heavier where the lung expands most, and balanced matchings pull the exhale mass towards the lung base. The
paper's robust answer is a finite reach tau (Eq. ``unbalanced_Sinkhorn``): mass may be created or destroyed at a
cost ``rho = tau^2`` instead of being transported. A small reach cannot follow large residuals, so the reach
shrinks as the registration closes in: the affine model settles balanced (``reach``), then goes on at
``refine_reach``; the spline passes and the LDDMM refits use ``spline_reaches`` / ``lddmm.reaches`` (20, 10, 5 mm).
``bench/job.py`` and ``bench/lddmm.py`` measure these schedules.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch

from ..arrays import resolve_device
from ..cloud import VesselCloud
from ..drobot.inference import drobot_deform
from ..errors import InputError
from ..ot.features import point_features
from ..ot.matching import Potentials, RobotMatching
from ..ot.projection import nearest_neighbour_matching
from ..transforms import (
    AffineTransform,
    NearestNeighbourTransform,
    Transform,
    fit_affine,
    fit_anisotropic_spline,
    fit_rigid,
    fit_spline,
    sampled_velocity,
)
from ..transforms.lddmm import LddmmTransform, fit_lddmm
from .density import DensityFit, density_mismatch
from .options import BACKENDS, RegistrationOptions, to_plain

log = logging.getLogger(__name__)

#: A cloud whose bounding box is smaller than this (diagonal, mm) is reported as probably not in mm: a lung vessel
#: tree spans 150-400 mm, and clouds in cm, m or normalised units otherwise run at scales (blur, reach, kernels in
#: mm) that cover them whole.
PLAUSIBLE_EXTENT_MM = 20.0

__all__ = ["BACKENDS", "METHODS", "REGISTRY", "RegistrationOptions", "RegistrationResult", "register", "to_plain",
           "warp_cloud"]

Progress = Callable[[str], None]


@dataclass
class RegistrationResult:
    """A fitted transform (moving -> fixed) with what it took to get it."""

    method: str
    transform: Transform
    options: RegistrationOptions
    timings_s: dict[str, float] = field(default_factory=dict)
    matchings: list[dict] = field(default_factory=list)


class Run:
    """State of one registration: the clouds (as float32 tensors), the timer and the matching log."""

    def __init__(self, moving: VesselCloud, fixed: VesselCloud, options: RegistrationOptions,
                 progress: Progress | None) -> None:
        self.options = options
        self.progress = progress or (lambda message: None)
        mov = moving.subsample(options.max_points, options.seed)
        fix = fixed.subsample(options.max_points, options.seed + 1)
        device = resolve_device(options.device)
        self.x = torch.as_tensor(mov.points, dtype=torch.float32, device=device)
        self.y = torch.as_tensor(fix.points, dtype=torch.float32, device=device)
        self.alpha = torch.as_tensor(mov.masses(), dtype=torch.float32, device=device)
        self.beta = torch.as_tensor(fix.masses(), dtype=torch.float32, device=device)
        self.timings: dict[str, float] = {}
        self.radius_x, self.radius_y = mov.radius, fix.radius
        self.q: torch.Tensor | None = None
        if options.features.enabled:
            start = time.perf_counter()
            self.q = self.features(fix.points, self.radius_y)
            self.timed("features", start)
        self.matchings: list[dict] = []
        self.previous: Potentials | None = None
        if options.blur is None:
            options.blur = max(1.0, sampling_distance(mov.points))
        self.use(options.blur, options.reach)

    def use(self, blur: float, reach: float | None) -> None:
        """Match at these scales from now on (the potentials of other scales are no warm start)."""
        opts = self.options
        if self.previous is not None and (self.layer.blur, self.layer.reach) == (blur, reach):
            return
        self.layer = RobotMatching(blur=blur, reach=reach, backend=opts.backend, normalize=True, tol=opts.tol,
                                   max_iter=opts.max_iter)
        self.previous = None

    def features(self, points: np.ndarray | torch.Tensor, radius: np.ndarray | None) -> torch.Tensor:
        """The feature vectors of :func:`~RobotSlicer.Logic.ot.features.point_features` as a tensor like ``x``."""
        if isinstance(points, torch.Tensor):
            points = points.detach().double().cpu().numpy()
        feats = point_features(points, radius, self.options.features)
        return torch.as_tensor(feats, dtype=self.x.dtype, device=self.x.device)

    def timed(self, stage: str, start: float) -> None:
        self.timings[stage] = self.timings.get(stage, 0.0) + time.perf_counter() - start

    def match(self, stage: str, x: torch.Tensor, alpha: torch.Tensor | None = None,
              fixed: torch.Tensor | None = None, rows: torch.Tensor | None = None
              ) -> tuple[torch.Tensor, torch.Tensor]:
        """RobOT matching of the (already transformed) moving points ``x`` onto the fixed cloud.

        Each matching starts from the potentials of the previous one: the moving points only moved a little.
        ``alpha``: the masses of ``x`` when it is a subset of the moving points, ``rows`` its indices (for the
        features); ``fixed``: indices of a subset of the fixed points to match onto (default: all).

        With ``features`` on, the features of the moving points are recomputed here from the warped points ``x``
        (their radius is kept): the local direction of a vessel turns with the deformation (the affine alone shears
        and stretches it), and the PCA of the warped points is what the fixed points' PCA is compared with, computed
        the same way on point sets of the same density. A subset of fixed points gets the PCA of that subset.
        """
        p = q = None
        if self.q is not None:
            start = time.perf_counter()
            radius_x = self.radius_x
            if radius_x is not None and rows is not None:
                radius_x = radius_x[np.asarray(rows.cpu())]
            p = self.features(x, radius_x)
            if fixed is None:
                q = self.q
            else:
                index = np.asarray(fixed.cpu())
                q = self.features(self.y[fixed], None if self.radius_y is None else self.radius_y[index])
            self.timed("features", start)
        start = time.perf_counter()
        y, beta = (self.y, self.beta) if fixed is None else (self.y[fixed], self.beta[fixed])
        result = self.layer.match(x, y, alpha=self.alpha if alpha is None else alpha, beta=beta, p=p, q=q,
                                  init=self.previous)
        pot = self.previous = result.potentials
        self.matchings.append({"stage": stage, "backend": pot.backend, "sinkhorn_iterations": pot.iterations,
                               "marginal_residual": pot.residual, "converged": pot.converged})
        self.timed("matching", start)
        return result.v, result.w

    def linear(self, stage: str, fit: Callable[..., AffineTransform]) -> AffineTransform:
        """Alternate RobOT matching and a closed-form fit (from the original points) until the model settles, at
        ``reach``, then likewise at ``refine_reach`` (when set)."""
        opts = self.options
        transform: AffineTransform | None = None
        x_cur = self.x
        rounds = [(stage, opts.reach)] + ([] if opts.refine_reach is None else [(f"{stage} refine", opts.refine_reach)])
        for name, reach in rounds:
            self.use(float(opts.blur), reach)
            for k in range(max(1, opts.iterations)):
                self.progress(f"{name}: matching round {k + 1}")
                v, w = self.match(name, x_cur)
                start = time.perf_counter()
                transform = fit(self.x, x_cur + v - self.x, w)
                x_new = transform._apply(self.x)
                moved = float((x_new - x_cur).norm(dim=1).max())
                x_cur = x_new
                self.timed("fit", start)
                if k > 0 and moved < opts.settle_mm:
                    break
        assert transform is not None
        return transform

    def passes(self, transform: Transform, stage: str, reaches: tuple[float | None, ...],
               fit: Callable[[torch.Tensor, torch.Tensor, torch.Tensor], Transform]) -> Transform:
        """One pass per reach: RobOT matching of the points warped by ``transform`` at that reach (blur ``blur``),
        ``fit(x, v, w)`` of the matching, composed after ``transform``. The warped points are carried from pass to
        pass (each pass evaluates its own fit once, not the whole chain)."""
        if not reaches:
            return transform
        start = time.perf_counter()
        with torch.no_grad():
            x_cur = transform._apply(self.x)
        self.timed("fit", start)
        for k, reach in enumerate(reaches):
            self.use(float(self.options.blur), reach)
            self.progress(f"{stage}: pass {k + 1}")
            v, w = self.match(f"{stage} {k + 1}", x_cur)
            start = time.perf_counter()
            step = fit(x_cur, v, w)
            transform = transform.then(step)
            if k + 1 < len(reaches):
                with torch.no_grad():
                    x_cur = step._apply(x_cur)
            self.timed("fit", start)
        return transform

    def lddmm(self, x: torch.Tensor) -> LddmmTransform:
        """Coarse-to-fine LDDMM S-RobOT from the (pre-aligned) moving points ``x``: for each factor of
        ``lddmm.blur_schedule`` (at ``reach``), then for each reach of ``lddmm.reaches`` (at ``blur``), match
        ``phi(x)`` and refit the momentum
        to ``x -> phi(x) + v`` from the previous fit.

        The data term holds the ``lddmm.fit_points`` first points of a seeded order of the moving points. At blur
        ``factor * blur`` the matching uses the first ``max(fit points, N / factor^3)`` of them and the same share
        of a seeded order of the fixed points: the sampling follows the blur (the paper's blur = sampling
        distance), and a coarse blur does not meet a dense plan on the full clouds.
        """
        opts = self.options
        lddmm = opts.lddmm
        stages = [(float(f), opts.reach) for f in lddmm.blur_schedule] + [(1.0, r) for r in lddmm.reaches]
        n, m = x.shape[0], self.y.shape[0]
        n_fit = n if lddmm.fit_points is None else min(n, int(lddmm.fit_points))
        moving_order = torch.as_tensor(np.random.default_rng(opts.seed).permutation(n), device=x.device)
        fixed_order = torch.as_tensor(np.random.default_rng(opts.seed + 1).permutation(m), device=x.device)
        x_fit = x[moving_order[:n_fit]]
        transform: LddmmTransform | None = None
        for factor, reach in stages:
            blur = factor * float(opts.blur)
            share = max(n_fit, math.ceil(n / factor**3)) / n
            level = moving_order[:math.ceil(share * n)]
            stage = f"lddmm blur {blur:.3g}" + ("" if reach is None else f" reach {reach:g}")
            self.progress(f"{stage}: matching")
            self.use(blur, reach)
            with torch.no_grad():
                x_cur = x[level] if transform is None else transform._apply(x[level])
            v, w = self.match(stage, x_cur, self.alpha[level],
                              fixed_order[:math.ceil(share * m)], rows=level)
            start = time.perf_counter()
            transform = fit_lddmm(x_fit, (x_cur + v)[:n_fit] - x_fit, w[:n_fit], n_control=lddmm.control,
                                  seed=opts.seed, kernel=opts.kernel, options=lddmm, init=transform)
            self.timed("fit", start)
        assert transform is not None
        return transform

    def smooth(self, transform: Transform, passes: int | None = None, centres: int | None = None,
               sampled: bool = False, prior: float = 0.0) -> Transform:
        """``passes`` (default ``smoothing_passes``) rounds of RobOT matching (``smoothing_reach``) +
        vessel-preserving anisotropic spline after ``transform``, on ``centres`` matched points (None: all), each
        spline stored exact or, ``sampled``, as the exponential of its sampled field
        (:func:`~RobotSlicer.Logic.transforms.velocity.sampled_velocity`) over the matched points' box plus
        :data:`~RobotSlicer.Logic.transforms.velocity.SAMPLED_MARGIN`, with the zero-displacement ``prior`` of
        :meth:`~RobotSlicer.Logic.transforms.AnisotropicSplineTransform.sampled`."""
        opts = self.options
        n = int(opts.smoothing_passes if passes is None else passes)

        def fit(x: torch.Tensor, v: torch.Tensor, w: torch.Tensor) -> Transform:
            spline = fit_anisotropic_spline(x, v, w, s_local=opts.s_local, seed=opts.seed, n_centres=centres)
            if not sampled:
                return spline
            return sampled_velocity(spline, x, prior)

        return self.passes(transform, "smoothing", (opts.smoothing_reach,) * n, fit)

    def density(self, start: Transform, alternatives: dict[str, Transform] | None = None,
                choose_after: int | None = None) -> Transform:
        """The density refinement of ``start`` (any transform of the moving space: the affine pre-alignment of
        ``density``, or the network's map of ``drobot-*`` with ``drobot.refine = "density"``): the velocity fit of
        :func:`~.density.fit_density`, ``phi = exp(v) o start`` (options ``density``; its inverse
        ``start^{-1} o exp(-v)``), then ``density.smoothing_passes`` rounds of sampled post-processing, then one
        RobOT + lung-kernel spline pass per reach of ``density.spline_reaches``, every correction stored as the
        exponential of its sampled field (:func:`~RobotSlicer.Logic.transforms.velocity.sampled_velocity`, prior
        ``post_prior``). Timed as ``density`` (the fit), ``matching`` and ``fit``; each level of the fit is logged
        in :attr:`matchings` (``density sigma ...``).

        ``alternatives`` (name -> start): the velocity is fitted from each of them too, through the first
        ``choose_after`` levels (None: all), and the fit of least :func:`~.density.density_mismatch` at the blur
        of the last level fitted (the first level's when ``choose_after`` is 0; ``start`` on a tie) goes on alone
        through the remaining levels to the corrections; the levels of every fit are logged with their ``start``
        (``"given"`` for ``start``) and one ``density start`` entry records each fit's mismatch, the blur and the
        choice."""
        options = self.options
        start_time = time.perf_counter()
        self.progress("density alignment")
        fits: dict[str, tuple[DensityFit, list[dict]]] = {}
        screen = choose_after if alternatives else None  # DensityFit.run stops at the last level by itself
        for name, begin in {"given": start, **(alternatives or {})}.items():
            fit = DensityFit(self.x, self.y, self.alpha, self.beta, start=begin, options=options.density)
            fits[name] = fit, []
            fit.run(screen, log=fits[name][1])
        chosen = "given"
        if len(fits) > 1:
            sigma = options.density.levels[max(fits["given"][0].levels_done, 1) - 1].sigma
            mismatch = {name: density_mismatch(fit.moved(), self.y, self.alpha, self.beta, sigma=sigma,
                                               options=options.density) for name, (fit, _) in fits.items()}
            chosen = min(mismatch, key=lambda name: (mismatch[name], name != "given"))
        fitted, log = fits[chosen]
        fitted.run(log=log)
        self.timed("density", start_time)
        for name, (_, log) in fits.items():
            extra = {"start": name} if len(fits) > 1 else {}
            self.matchings.extend({"stage": f"density sigma {lvl['sigma_mm']:g}", **extra, **lvl} for lvl in log)
        if len(fits) > 1:
            self.matchings.append({"stage": "density start", "chosen": chosen, "mismatch": mismatch,
                                   "sigma_mm": sigma})
        phi = self.smooth(fitted.transform(), options.density.smoothing_passes, options.post_centres, sampled=True,
                          prior=options.post_prior)
        return self.passes(phi, "spline", options.density.spline_reaches,
                           lambda x, v, w: sampled_velocity(fit_spline(x, v, w, kernel=options.kernel), x,
                                                            options.post_prior))


def prealign_affine(run: Run, moving: VesselCloud, fixed: VesselCloud, blur: float | None) -> Transform:
    """The affine RobOT pre-alignment of the ``density`` and ``drobot-*`` methods on ``prealign_points``
    points per cloud (at most ``max_points``), at ``blur`` (None: that subsample's sampling distance); its matchings
    and timings (``prealign ...``) are added to ``run``'s."""
    opts = run.options
    n = opts.prealign_points
    if opts.max_points is not None:
        n = opts.max_points if n is None else min(n, opts.max_points)
    sub = Run(moving, fixed, dataclasses.replace(opts, max_points=n, blur=blur), run.progress)
    prealign = sub.linear("affine", fit_affine)
    run.matchings.extend(sub.matchings)
    for stage, seconds in sub.timings.items():
        run.timings[f"prealign {stage}"] = seconds
    return prealign


def sampling_distance(points: np.ndarray) -> float:
    """Mean distance from each point to its nearest other point (mm), from scipy's cKDTree."""
    from scipy.spatial import cKDTree

    if len(points) < 2:
        raise InputError("points: at least two points are needed to estimate the sampling distance")
    d, _ = cKDTree(points).query(points, k=2)
    return float(d[:, 1].mean())


class Method:
    """A registration method of the registry :data:`REGISTRY`: ``name`` is what ``register(method=...)``, the
    ``--method`` flag and ``config.json`` take; :meth:`transform` builds phi from a prepared :class:`Run`.

    ``smooth``: the method's phi is a smooth deformation (its report carries the Jacobian quality and map);
    False for the linear models and for the raw matchings, which are piecewise constant."""

    name: str = ""
    smooth: bool = False

    def transform(self, run: Run, moving: VesselCloud, fixed: VesselCloud, blur: float | None) -> Transform:
        """phi for the clouds of ``run`` (``moving`` / ``fixed``: the whole clouds, for methods that subsample them
        their own way; ``blur``: the blur the caller gave, None for the sampling distance)."""
        raise NotImplementedError


class NearestNeighbour(Method):
    """``nn``: each moving point moves to its nearest fixed point, the baseline of the paper's ablations."""

    name = "nn"

    def transform(self, run: Run, moving: VesselCloud, fixed: VesselCloud, blur: float | None) -> Transform:
        start = time.perf_counter()
        v, _ = nearest_neighbour_matching(run.x, run.y)
        run.timed("matching", start)
        return NearestNeighbourTransform(run.x, v)


class RobotRaw(Method):
    """``robot-raw``: the RobOT matching ``x_i + v_i`` itself, no regularisation (at ``blur``, ``reach``)."""

    name = "robot-raw"

    def transform(self, run: Run, moving: VesselCloud, fixed: VesselCloud, blur: float | None) -> Transform:
        v, _ = run.match("raw", run.x)
        return NearestNeighbourTransform(run.x, v)


class RobotRigid(Method):
    """``robot-rigid``: S-RobOT rigid (Eq. ``rigid``), re-matched until it settles (:meth:`Run.linear`)."""

    name = "robot-rigid"

    def transform(self, run: Run, moving: VesselCloud, fixed: VesselCloud, blur: float | None) -> Transform:
        return run.linear("rigid", fit_rigid)


class RobotAffine(Method):
    """``robot-affine``: S-RobOT affine (Eq. ``affine``), re-matched until it settles; the paper's pre-alignment."""

    name = "robot-affine"

    def transform(self, run: Run, moving: VesselCloud, fixed: VesselCloud, blur: float | None) -> Transform:
        return run.linear("affine", fit_affine)


class SrobotSpline(Method):
    """``srobot-spline``: affine pre-alignment, one RobOT + Nadaraya--Watson spline pass (Eq. ``spline``, ``kernel``)
    per reach of ``spline_reaches``, then ``smoothing_passes`` rounds of post-processing."""

    name = "srobot-spline"
    smooth = True

    def transform(self, run: Run, moving: VesselCloud, fixed: VesselCloud, blur: float | None) -> Transform:
        opts = run.options
        phi = run.passes(run.linear("affine", fit_affine), "spline", opts.spline_reaches,
                         lambda x, v, w: fit_spline(x, v, w, kernel=opts.kernel))
        return run.smooth(phi)


class SrobotLddmm(Method):
    """``srobot-lddmm``: affine pre-alignment, coarse-to-fine LDDMM (Eq. ``shooting``, :meth:`Run.lddmm`), then
    ``smoothing_passes`` rounds of post-processing."""

    name = "srobot-lddmm"
    smooth = True

    def transform(self, run: Run, moving: VesselCloud, fixed: VesselCloud, blur: float | None) -> Transform:
        prealign = run.linear("affine", fit_affine)
        return run.smooth(prealign.then(run.lddmm(prealign._apply(run.x))))


class Density(Method):
    """``density``: :func:`prealign_affine`, then its density refinement (:meth:`Run.density`): density alignment
    (:func:`~.density.fit_density`), ``density.smoothing_passes`` rounds of sampled post-processing, one RobOT +
    lung-kernel spline pass per reach of ``density.spline_reaches`` (none of either by default:
    :class:`~.options.DensityMethodOptions`); every correction after the density fit is stored as the exponential of
    its sampled field (:func:`~RobotSlicer.Logic.transforms.velocity.sampled_velocity`), so phi stays a
    diffeomorphism."""

    name = "density"
    smooth = True

    def transform(self, run: Run, moving: VesselCloud, fixed: VesselCloud, blur: float | None) -> Transform:
        return run.density(prealign_affine(run, moving, fixed, blur))


class Drobot(Method):
    """``drobot-<model>``: D-RobOT with the deformation model ``raw``, ``spline`` or ``lddmm``:
    :func:`prealign_affine` (step 1), then the network and step 3
    (:func:`~RobotSlicer.Logic.drobot.inference.drobot_deform`): with ``drobot.refine = "density"`` (the default)
    the density refinement of the network's map (:meth:`Run.density`), with ``refine = None`` the paper's
    ``drobot.smoothing_passes`` rounds of post-processing."""

    def __init__(self, model: str) -> None:
        self.model = model
        self.name = f"drobot-{model}"
        self.smooth = model != "raw"

    def transform(self, run: Run, moving: VesselCloud, fixed: VesselCloud, blur: float | None) -> Transform:
        return drobot_deform(run, prealign_affine(run, moving, fixed, blur), moving, fixed, self.model)


#: The registration methods by name, in the order the command line and the Slicer module list them.
REGISTRY: dict[str, Method] = {m.name: m for m in (
    NearestNeighbour(), RobotRaw(), RobotRigid(), RobotAffine(), SrobotSpline(), SrobotLddmm(), Density(),
    Drobot("raw"), Drobot("spline"), Drobot("lddmm"))}
METHODS = tuple(REGISTRY)
#: Methods whose transform is a smooth deformation (their report carries the Jacobian quality).
SMOOTH_METHODS = tuple(name for name, m in REGISTRY.items() if m.smooth)


def register(moving: VesselCloud, fixed: VesselCloud, method: str = "srobot-spline",
             options: RegistrationOptions | None = None, progress: Progress | None = None) -> RegistrationResult:
    """Register the moving (exhale) cloud onto the fixed (inhale) cloud: phi maps moving points to fixed space.

    Parameters
    ----------
    moving, fixed : VesselCloud
        The exhale and inhale vessel clouds, points in mm (LPS), radius-proportional masses when they have a radius.
    method : str
        A name of :data:`REGISTRY` (see :data:`METHODS`); each :class:`Method` subclass documents its steps.
    options : RegistrationOptions, optional
        Scales (mm), schedules and solver settings; default the paper's lung values. A copy is used: ``blur=None``
        is resolved there to the sampling distance.
    progress : callable, optional
        Called with a short message at each step.

    Returns
    -------
    RegistrationResult
        ``transform`` (phi, a :class:`~RobotSlicer.Logic.transforms.Transform`: ``transform_points`` maps (N, 3)
        moving points in mm to fixed space, ``inverse_points`` back), the effective ``options``, ``timings_s`` per
        stage and the diagnostics of every RobOT matching.

    Raises
    ------
    InputError
        An unknown method, or bad options or clouds (the message names the argument).

    References
    ----------
    Shen, Feydy et al., "Accurate Point Cloud Registration with Robust Optimal Transport", NeurIPS 2021.

    Examples
    --------
    A translated copy of a cloud, registered with the affine S-RobOT model:

    >>> import numpy as np
    >>> from RobotSlicer.Logic import VesselCloud, register
    >>> x = np.random.default_rng(0).uniform(0.0, 60.0, (400, 3))
    >>> result = register(VesselCloud(x), VesselCloud(x + [3.0, -2.0, 1.0]), "robot-affine")
    >>> type(result.transform).__name__
    'AffineTransform'
    >>> bool(np.abs(result.transform.transform_points(x) - (x + [3.0, -2.0, 1.0])).max() < 2.5)
    True
    """
    if method not in REGISTRY:
        raise InputError(f"method: expected one of {METHODS}, got {method!r}")
    for name, cloud in (("moving", moving), ("fixed", fixed)):
        extent = float(np.linalg.norm(np.ptp(np.asarray(cloud.points, dtype=np.float64), axis=0)))
        if extent < PLAUSIBLE_EXTENT_MM:
            log.warning("%s: the cloud spans %.3g mm (its box's diagonal) where a lung vessel tree spans 150-400 mm; "
                        "coordinates are read as mm: are they in another unit (cm, m, normalised)?", name, extent)
    options = dataclasses.replace(options) if options is not None else RegistrationOptions()
    t0 = time.perf_counter()
    user_blur = options.blur
    run = Run(moving, fixed, options, progress)
    transform = REGISTRY[method].transform(run, moving, fixed, user_blur)
    run.timings["total"] = time.perf_counter() - t0
    return RegistrationResult(method, transform, options, run.timings, run.matchings)


def warp_cloud(transform: Transform, cloud: VesselCloud) -> VesselCloud:
    """The moving cloud mapped by ``transform`` (per-point arrays kept)."""
    points = transform.transform_points(torch.as_tensor(cloud.points, dtype=torch.float64))
    return VesselCloud(np.asarray(points.cpu()), cloud.radius, cloud.weights, dict(cloud.arrays))
