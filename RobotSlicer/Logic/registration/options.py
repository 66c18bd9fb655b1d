"""The options of a registration: the settings every method shares and, nested, each method family's own.

:class:`RegistrationOptions` is what :func:`~.pipeline.register` takes and what ``config.json``'s ``registration``
object spells out (:func:`to_plain`; ``report.json`` records the same names): the RobOT matching scales and solver,
the sampling, the spline kernel, the post-processing and the features, shared by every method, then one nested
dataclass per method family -- ``lddmm`` (:class:`LddmmOptions`, ``srobot-lddmm``), ``density``
(:class:`DensityMethodOptions`, ``density``) and ``drobot`` (:class:`DrobotOptions`, ``drobot-*``). Each method
family's options extend the options of the fit it runs (:class:`~RobotSlicer.Logic.transforms.lddmm.LddmmFitOptions`,
:class:`~.density.DensityOptions`), so that they are passed to it as they are. Lengths are mm.
"""

from __future__ import annotations

import dataclasses
import numbers
from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any, ClassVar

from ..arrays import check_non_negative, check_positive, resolve_device
from ..errors import InputError
from ..kernels import LUNG_KERNEL, MultiGaussianKernel
from ..ot.features import FeatureOptions
from ..ot.matching import MATCHING_BACKENDS
from ..transforms.lddmm import LddmmFitOptions
from .density import DensityOptions

BACKENDS = ("auto", *MATCHING_BACKENDS)


def _check_reaches(reaches: object, name: str, non_empty: bool = False) -> None:
    """``reaches`` is a tuple of positive reaches (mm) or None (balanced), non-empty if asked."""
    if not isinstance(reaches, tuple) or (non_empty and not reaches):
        raise InputError(f"{name}: expected a {'non-empty ' if non_empty else ''}tuple of reaches (mm or None), "
                         f"got {reaches!r}")
    for value in reaches:
        if value is not None:
            check_positive(value, name)


def _check_count(value: object, name: str, optional: bool = False, minimum: int = 1) -> None:
    """``value`` is an integer >= ``minimum`` (or None when ``optional``)."""
    if value is None and optional:
        return
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < minimum:
        raise InputError(f"{name}: must be an integer >= {minimum}{' or None' if optional else ''}, got {value!r}")


@dataclass(frozen=True)
class LddmmOptions(LddmmFitOptions):
    """``srobot-lddmm``: the momentum solver of :func:`~RobotSlicer.Logic.transforms.lddmm.fit_lddmm` (the fields
    of :class:`~RobotSlicer.Logic.transforms.lddmm.LddmmFitOptions`) and the method's coarse-to-fine schedule
    (:meth:`~.pipeline.Run.lddmm`): ``control`` control points, ``fit_points`` data points of each fit (None: all),
    one matching and refit per factor of ``blur_schedule`` (times ``blur``, at ``reach``), then one per reach of
    ``reaches`` (at ``blur``; may be empty)."""

    control: int = 1000
    fit_points: int | None = 4000
    blur_schedule: tuple[float, ...] = (1.0,)
    reaches: tuple[float | None, ...] = (20.0, 10.0, 5.0)

    def __post_init__(self) -> None:
        super().__post_init__()
        _check_count(self.control, "control")
        _check_count(self.fit_points, "fit_points", optional=True)
        if not isinstance(self.blur_schedule, tuple) or not self.blur_schedule:
            raise InputError(f"blur_schedule: expected a non-empty tuple of blur factors, "
                             f"got {self.blur_schedule!r}")
        for factor in self.blur_schedule:
            check_positive(factor, "blur_schedule")
        _check_reaches(self.reaches, "reaches")


@dataclass(frozen=True)
class DensityMethodOptions(DensityOptions):
    """``density``: the density fit of :func:`~.density.fit_density` (the fields of :class:`~.density.DensityOptions`)
    and the RobOT corrections after it: ``smoothing_passes`` rounds of sampled post-processing (at
    ``smoothing_reach``, ``s_local``), then one RobOT + lung-kernel spline pass per reach of ``spline_reaches`` (may
    be empty). None by default: on particles extracted independently from two CTs the fit alone is the more accurate
    (``bench/real_lung.py --variants density+post``); :data:`CORRECTIONS` are the ones ``lung-fast`` keeps after
    its coarser fit."""

    smoothing_passes: int = 0
    spline_reaches: tuple[float | None, ...] = ()

    def __post_init__(self) -> None:
        super().__post_init__()
        _check_count(self.smoothing_passes, "smoothing_passes", minimum=0)
        _check_reaches(self.spline_reaches, "spline_reaches")


#: The corrections after a density fit that ends at a coarse blur (``lung-fast``): one post-processing pass, then
#: RobOT + spline passes at reach 10 and 5 mm (:class:`DensityMethodOptions` fields).
CORRECTIONS: Mapping[str, Any] = MappingProxyType({"smoothing_passes": 1, "spline_reaches": (10.0, 5.0)})


#: The refinements of ``drobot.refine`` between the D-RobOT network and the end of the method (besides None).
DROBOT_REFINEMENTS = ("density",)
#: ``drobot.refine_start``: where the density refinement of ``drobot-*`` starts (:class:`DrobotOptions`).
DROBOT_REFINE_STARTS = ("best", "network")


@dataclass(frozen=True)
class DrobotOptions:
    """``drobot-*``: ``weights``, the D-RobOT weights record (:mod:`~RobotSlicer.Logic.drobot.weights`; None: the
    shipped one), and step 3, what follows the network's map ``N o A`` (``A`` the affine pre-alignment):

    - ``refine = "density"`` (the default): the ``density`` method's refinement from ``N o A`` instead of from ``A``
      (:meth:`~.pipeline.Run.density`): ``phi = exp(v) o N o A`` with ``v`` fitted by
      :func:`~.density.fit_density` (the options ``registration.density``), then the corrections of
      ``density.smoothing_passes`` and ``density.spline_reaches``; ``smoothing_passes`` is not used;
    - ``refine = None``: the paper's post-processing alone, ``smoothing_passes`` rounds of sampled RobOT +
      anisotropic spline corrections after ``N o A`` (the paper: 2).

    ``refine_start`` (with ``refine = "density"``): ``"best"`` (the default) fits the density velocity from both
    ``N o A`` and ``A`` and goes on with the fit whose map has the lower density mismatch
    (:func:`~.density.density_mismatch`, one grid over the fixed cloud): a label-free choice, so a network map
    that leads the fit astray costs the screening levels of one more fit instead of accuracy;
    ``"network"``: from ``N o A`` alone. ``refine_choose_after``: with ``"best"``, both fits run through this
    many levels of ``density.levels`` and only the chosen one goes on (mismatch at the blur of the last level
    fitted; 0: the starts themselves at the first level's blur; None: after all levels, two whole fits).

    ``network_passes``: the network's map is ``N = N_K o ... o N_1`` for ``K`` passes (default 2), each run on the
    moving cloud moved by the passes before it (:func:`~RobotSlicer.Logic.drobot.inference.drobot_deform`); the
    shipped weights were trained for it with residual pairs (:mod:`~RobotSlicer.Logic.drobot.training`).
    """

    weights: str | None = None
    network_passes: int = 2
    smoothing_passes: int = 2
    refine: str | None = "density"
    refine_start: str = "best"
    refine_choose_after: int | None = 2

    def __post_init__(self) -> None:
        _check_count(self.smoothing_passes, "smoothing_passes", minimum=0)
        _check_count(self.network_passes, "network_passes", minimum=1)
        if self.refine is not None and (not isinstance(self.refine, str) or self.refine not in DROBOT_REFINEMENTS):
            raise InputError(f"refine: expected None (JSON null) or one of {DROBOT_REFINEMENTS}, "
                             f"got {self.refine!r}")
        if not isinstance(self.refine_start, str) or self.refine_start not in DROBOT_REFINE_STARTS:
            raise InputError(f"refine_start: expected one of {DROBOT_REFINE_STARTS}, got {self.refine_start!r}")
        if self.refine_choose_after is not None:
            _check_count(self.refine_choose_after, "refine_choose_after", minimum=0)


@dataclass
class RegistrationOptions:
    """Effective parameters of a registration (mm): the settings every method shares, then each method family's.

    ``blur``/``reach``: RobOT scales of the pre-alignment, ``robot-raw`` and the LDDMM matchings (``reach=None``:
    balanced). ``blur=None`` follows the paper's heuristic, blur = average sampling distance: the mean
    nearest-neighbour distance of the moving points used for matching, at least 1 mm (about the particle spacing:
    1 mm for the default particles, the paper's value). ``backend``, ``tol``, ``max_iter``: the matching's solver
    (:class:`~RobotSlicer.Logic.ot.matching.RobotMatching`). ``iterations``: most re-matchings of the rigid and
    affine models; they stop earlier when no moving point moves by more than ``settle_mm`` between two rounds;
    ``refine_reach`` (None: none): once settled, the rigid and affine models go on matching at this reach, as many
    rounds again. ``spline_reaches``: one ``srobot-spline`` pass per entry, each at that reach (None: balanced);
    see the pipeline's module docstring for these schedules.
    ``max_points``: the matching uses a seeded random subset of at most this many points of each cloud (None: all);
    the transform is applied to every point. ``kernel``: the spline and LDDMM kernel.
    ``smoothing_passes``: the paper's post-processing rounds after the S-RobOT models (RobOT matching at
    ``smoothing_reach`` + vessel-preserving anisotropic spline of scale ``s_local``; 0: none).
    ``prealign_points``: points per cloud of the affine pre-alignment of ``density`` and ``drobot-*`` (None: all).
    ``post_centres``, ``post_prior``: their sampled post-processing splines, on ``post_centres`` matched points and
    stored sampled (:meth:`~RobotSlicer.Logic.transforms.AnisotropicSplineTransform.sampled`) with a
    zero-displacement prior of ``post_prior`` times the median kernel mass at its centres (the correction fades to
    zero away from the matched vessels instead of jumping between distant ones; 0: none).
    ``features``: geometric features in the cost of every RobOT matching (:mod:`~RobotSlicer.Logic.ot.features`;
    default off): ``|x - y|^2 / 2 + s_r^2 (log-radius difference)^2 / 2 + s_d^2 sin^2(angle)`` mm^2.
    ``lddmm``, ``density``, ``drobot``: the options of ``srobot-lddmm``, ``density`` and ``drobot-*`` (the fit's
    options alone, an ``LddmmFitOptions`` or a ``DensityOptions``, are taken with the method's defaults for the
    rest).
    ``device``: ``auto``, ``cpu`` or ``cuda[:N]``.
    """

    blur: float | None = None
    reach: float | None = None
    backend: str = "auto"
    tol: float = 1e-3
    max_iter: int = 200
    iterations: int = 5
    settle_mm: float = 0.05
    refine_reach: float | None = 10.0
    spline_reaches: tuple[float | None, ...] = (20.0, 10.0, 5.0)
    max_points: int | None = None
    seed: int = 0
    kernel: MultiGaussianKernel = LUNG_KERNEL
    smoothing_passes: int = 0
    s_local: float = 8.0
    smoothing_reach: float | None = 10.0
    prealign_points: int | None = 5000
    post_centres: int | None = 10000
    post_prior: float = 0.03
    features: FeatureOptions = field(default_factory=FeatureOptions)
    lddmm: LddmmOptions = field(default_factory=LddmmOptions)
    density: DensityMethodOptions = field(default_factory=DensityMethodOptions)
    drobot: DrobotOptions = field(default_factory=DrobotOptions)
    device: str = "auto"

    #: Former names of options, for the error that an old config file meets (``config.merged``).
    RENAMED: ClassVar[dict[str, str]] = {"lddmm_control": "lddmm.control", "lddmm_fit_points": "lddmm.fit_points",
               "blur_schedule": "lddmm.blur_schedule", "lddmm_reaches": "lddmm.reaches",
               "density_prealign_points": "prealign_points", "density_smoothing_centres": "post_centres",
               "density_smoothing_prior": "post_prior", "density_smoothing_passes": "density.smoothing_passes",
               "density_spline_reaches": "density.spline_reaches", "drobot_weights": "drobot.weights",
               "drobot_smoothing_passes": "drobot.smoothing_passes"}

    def __post_init__(self) -> None:
        for name in ("blur", "reach", "refine_reach", "smoothing_reach"):
            value = getattr(self, name)
            if value is not None:
                check_positive(value, name)
        _check_reaches(self.spline_reaches, "spline_reaches", non_empty=True)
        check_positive(self.tol, "tol")
        check_positive(self.s_local, "s_local")
        check_non_negative(self.post_prior, "post_prior")
        for name in ("max_iter", "iterations"):
            _check_count(getattr(self, name), name)
        for name in ("max_points", "prealign_points", "post_centres"):
            _check_count(getattr(self, name), name, optional=True)
        _check_count(self.smoothing_passes, "smoothing_passes", minimum=0)
        for name, kind, fit in (("lddmm", LddmmOptions, LddmmFitOptions), ("density", DensityMethodOptions,
                                 DensityOptions), ("drobot", DrobotOptions, None)):
            value = getattr(self, name)
            if fit is not None and type(value) is fit:  # the fit's options alone: the method's defaults for the rest
                value = kind(**{f.name: getattr(value, f.name) for f in dataclasses.fields(fit)})
                setattr(self, name, value)
            if not isinstance(value, kind):
                raise InputError(f"{name}: expected {kind.__name__}, got {type(value).__name__}")
        if self.backend not in BACKENDS:
            raise InputError(f"backend: expected one of {BACKENDS}, got {self.backend!r}")
        resolve_device(self.device)

    def describe(self) -> dict:
        """The options as ``config.json``'s ``registration`` object names them (:func:`to_plain`: field names,
        nested options as objects), ``blur`` as resolved by the run and ``device`` as the device used: what
        ``report.json`` records as ``parameters``."""
        plain = to_plain(self)
        assert isinstance(plain, dict)
        plain["device"] = str(resolve_device(self.device))
        return plain


def to_plain(value: object) -> object:
    """A dataclass tree as plain JSON-able data (tuples become lists)."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: to_plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, tuple | list):
        return [to_plain(v) for v in value]
    return value
