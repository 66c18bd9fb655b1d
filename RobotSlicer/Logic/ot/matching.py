r"""The RobOT matching layer (paper Sec. 2).

Two weighted shapes ``A = (alpha_i, x_i, p_i)`` (moving, N points) and ``B = (beta_j, y_j, q_j)`` (fixed, M points),
with positions in mm and features ``p_i, q_j`` in R^D (default: the positions), are matched by the robust OT problem of
Eq. ``unbalanced_Sinkhorn``::

    OT_{sigma,tau}(A, B) = min_pi  sum_ij pi_ij |p_i - q_j|^2 / 2  +  sigma^2 KL(pi || alpha x beta)
                                   + tau^2 KL(pi 1 || alpha) + tau^2 KL(pi^T 1 || beta)

with blur ``sigma`` and reach ``tau`` (``None``: balanced OT, tau = +inf). Writing ``eps = sigma^2`` and
``rho = tau^2``, the dual potentials ``f_i, g_j`` encode the plan of Eq. ``trans_plan``::

    pi_ij = alpha_i beta_j exp[(f_i + g_j - |p_i - q_j|^2 / 2) / eps]

and are the fixed point of the unbalanced Sinkhorn updates (lambda = 1 / (1 + eps / rho), 1 when balanced)::

    f_i = -lambda eps LSE_j[log beta_j + (g_j - |p_i - q_j|^2 / 2) / eps]
    g_j = -lambda eps LSE_i[log alpha_i + (f_i - |p_i - q_j|^2 / 2) / eps]

The weighted RobOT matching of Eq. ``robot_matching`` summarises the plan with O(N) numbers::

    v_i = sum_j pi_ij (y_j - x_i) / sum_j pi_ij,      w_i = sum_j pi_ij.

How the potentials are computed: GeomLoss (``debias=False``) runs epsilon-scaling down to ``eps``; GeomLoss has no
convergence test, and the plan rebuilt from its potentials can violate the marginals by tens of percent. This layer
therefore finishes with the log-domain Sinkhorn iterations of :func:`~RobotSlicer.Logic.ot.sinkhorn.sinkhorn_loop`
at the target ``eps`` until the marginal residual (:func:`~RobotSlicer.Logic.ot.sinkhorn.marginal_residual`) is
below ``tol``, and reports the residual reached. Every reduction of a problem -- those iterations, the matching, the
hard matching -- goes through one :class:`~RobotSlicer.Logic.ot.reductions.Reductions` object built for it: the
exact ones of the backend, or the sparse solver's support.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any

import torch

from .. import backends
from ..arrays import as_tensor, check_points, check_positive, check_weights, like_input, reference_tensor
from ..errors import InputError
from .reductions import Reductions, SupportReductions, reductions_for
from .sinkhorn import ReductionsOperator, damping, epsilon_schedule, marginal_residual, sinkhorn_loop

__all__ = ["MATCHING_BACKENDS", "MatchingResult", "Potentials", "RobotMatching", "Shapes", "epsilon_schedule",
           "marginal_residual", "robot_matching"]

log = logging.getLogger(__name__)

#: Backends of the matching layer (the user's names): (reduction backend, GeomLoss warm-start backend); the
#: reductions are :func:`~RobotSlicer.Logic.ot.reductions.reductions_for`'s ``"torch"`` and ``"keops"``, or the
#: sparse solver's support (``"sparse"``).
MATCHING_BACKENDS = {
    "tensorized": ("torch", "tensorized"),
    "online": ("keops", "online"),
    "multiscale": ("keops", "multiscale"),
    "sparse": ("sparse", "sparse"),
}
#: Largest N x M for which the tensorized GeomLoss warm start and "auto" -> "tensorized" are used.
TENSORIZED_MAX_PAIRS = 10_000_000
#: On CPU, "auto" -> "sparse" above this N x M (500 x 500 points): beyond it the truncated multiscale solver, whose
#: cost grows with the kept pairs, beats dense iterations, whose cost grows with N x M per iteration and whose
#: iteration count grows as the blur shrinks (bench/robot_matching.py compares them).
CPU_TENSORIZED_MAX_PAIRS = 250_000
#: Above this N x M, "auto" prefers the multiscale warm start (balanced, D <= 3) over the online one.
MULTISCALE_MIN_PAIRS = 400_000_000
#: Largest N x M for which :meth:`RobotMatching.plan` builds the explicit plan.
PLAN_MAX_PAIRS = 25_000_000
#: The sparse backend's rows that carry less than this fraction of their own mass (``w_i < LIGHT_ROW alpha_i``:
#: outliers of unbalanced OT) get their matching from the exact reduction over all fixed points (see
#: :meth:`RobotMatching._exact_light_rows`).
LIGHT_ROW = 1e-3


@dataclass
class Shapes:
    """Validated inputs of one matching problem, all on one device and dtype.

    ``p`` and ``q`` are centred on the mean of ``q`` (the cost only depends on differences): this keeps float32
    squared distances accurate for coordinates hundreds of mm away from the origin.
    """

    x: torch.Tensor
    y: torch.Tensor
    alpha: torch.Tensor
    beta: torch.Tensor
    p: torch.Tensor
    q: torch.Tensor

    @property
    def pairs(self) -> int:
        return self.x.shape[0] * self.y.shape[0]


@dataclass
class Potentials:
    """Dual potentials of Eq. ``unbalanced_Sinkhorn`` (mm^2) and how they were obtained.

    ``backend`` is a label for reports, ``"<reductions>+<warm start>"`` (e.g. ``"sparse+sparse"``,
    ``"keops+online"``, ``"torch+previous"``); ``reductions`` the reductions of the problem they were solved on,
    which the matching built from them uses.
    """

    f: torch.Tensor
    g: torch.Tensor
    eps: float
    rho: float | None
    residual: float
    iterations: int
    converged: bool
    backend: str
    warm: Any = None  # sparse.WarmStart of the "sparse" backend: what a matching of moved points starts from
    reductions: Reductions | None = None

    @property
    def support(self) -> Any:
        """The ``sparse.Support`` of the sparse backend's reductions (the pairs the plan is kept on); None for the
        exact backends."""
        return self.reductions.support if isinstance(self.reductions, SupportReductions) else None


@dataclass
class MatchingResult:
    """The weighted RobOT matching (Eq. ``robot_matching``) and the potentials it came from.

    ``v`` (N, 3) mm, desired displacements of the moving points; ``w`` (N,) confidence weights (row sums of the
    plan, in the mass units of ``alpha``).
    """

    v: torch.Tensor
    w: torch.Tensor
    potentials: Potentials


class RobotMatching:
    """The RobOT matching layer: potentials, matching ``(v, w)``, hard matching and explicit plan.

    Parameters
    ----------
    blur : float
        Entropic blur sigma (feature units, mm for coordinates); eps = sigma^2. About the sampling distance.
    reach : float or None
        Reach tau; rho = tau^2. ``None`` is balanced OT. About the largest plausible displacement.
    backend : {"auto", "tensorized", "online", "multiscale", "sparse"}
        ``tensorized``: dense torch (small problems, no KeOps needed); ``online``: KeOps, O(N + M) memory;
        ``multiscale``: GeomLoss multiscale warm start, then KeOps (D <= 3); ``sparse``: truncated multiscale
        Sinkhorn on CPU (:mod:`RobotSlicer.Logic.ot.sparse`), falling back to an exact backend when the plan is not
        sparse. ``auto``: on CPU ``tensorized`` up to ``CPU_TENSORIZED_MAX_PAIRS`` pairs and ``sparse`` above; on GPU
        ``tensorized`` up to ``TENSORIZED_MAX_PAIRS`` pairs, then KeOps (``multiscale`` or ``online``).
    normalize : bool
        Balanced OT needs equal total masses. If True, ``alpha`` and ``beta`` are each rescaled to total mass 1;
        if False (default), unequal masses raise ``ValueError``.
    tol : float
        Target of :func:`marginal_residual` for the final Sinkhorn iterations at ``eps``.
    max_iter : int
        Most final Sinkhorn iterations; when reached, a warning states the residual.
    scaling : float
        Epsilon-scaling ratio of the GeomLoss warm start, in (0, 1).
    """

    def __init__(
        self,
        *,
        blur: float,
        reach: float | None = None,
        backend: str = "auto",
        normalize: bool = False,
        tol: float = 1e-4,
        max_iter: int = 1000,
        scaling: float = 0.5,
    ) -> None:
        self.blur = check_positive(blur, "blur")
        self.reach = None if reach is None else check_positive(reach, "reach")
        if backend != "auto" and backend not in MATCHING_BACKENDS:
            raise InputError(f"backend: expected 'auto' or one of {tuple(MATCHING_BACKENDS)}, got {backend!r}")
        self.backend = backend
        self.normalize = bool(normalize)
        self.tol = check_positive(tol, "tol")
        if int(max_iter) < 0:
            raise InputError(f"max_iter: must be >= 0, got {max_iter!r}")
        self.max_iter = int(max_iter)
        if not 0 < float(scaling) < 1:
            raise InputError(f"scaling: must be in (0, 1), got {scaling!r}")
        self.scaling = float(scaling)

    @property
    def eps(self) -> float:
        return self.blur**2

    @property
    def rho(self) -> float | None:
        return None if self.reach is None else self.reach**2

    # ------------------------------------------------------------------ inputs
    def shapes(self, x: Any, y: Any, alpha: Any = None, beta: Any = None, p: Any = None, q: Any = None) -> Shapes:
        """Validate and convert the two weighted shapes (see :func:`robot_matching` for the arguments)."""
        device, dtype = reference_tensor(x)
        xt = check_points(as_tensor(x, "x", device, dtype), "x")
        yt = check_points(as_tensor(y, "y", device, dtype), "y", dim=xt.shape[1])
        n, m = xt.shape[0], yt.shape[0]
        at = torch.full((n,), 1.0 / n, device=device, dtype=dtype) if alpha is None else as_tensor(
            alpha, "alpha", device, dtype
        )
        bt = torch.full((m,), 1.0 / m, device=device, dtype=dtype) if beta is None else as_tensor(
            beta, "beta", device, dtype
        )
        check_weights(at, "alpha", n)
        check_weights(bt, "beta", m)
        if (p is None) != (q is None):
            raise InputError("p, q: give features for both shapes or for neither")
        pt = xt if p is None else check_points(as_tensor(p, "p", device, dtype), "p")
        qt = yt if q is None else check_points(as_tensor(q, "q", device, dtype), "q")
        if pt.shape[0] != n:
            raise InputError(f"p: expected {n} feature vectors (one per moving point), got {pt.shape[0]}")
        if qt.shape[0] != m:
            raise InputError(f"q: expected {m} feature vectors (one per fixed point), got {qt.shape[0]}")
        if pt.shape[1] != qt.shape[1]:
            raise InputError(f"p, q: feature dimensions differ ({pt.shape[1]} vs {qt.shape[1]})")
        if self.reach is None:
            sa, sb = float(at.sum()), float(bt.sum())
            if abs(sa - sb) > 1e-5 * max(sa, sb):
                if not self.normalize:
                    raise InputError(
                        f"alpha, beta: balanced OT (reach=None) needs equal total masses, got {sa:.6g} and {sb:.6g}; "
                        "pass normalize=True to rescale both to 1, or set a finite reach"
                    )
                at, bt = at / at.sum(), bt / bt.sum()
        centre = qt.detach().mean(dim=0)
        return Shapes(x=xt, y=yt, alpha=at, beta=bt, p=pt - centre, q=qt - centre)

    def _backend_for(self, s: Shapes) -> tuple[str, str]:
        """(reduction backend, GeomLoss warm-start backend or "annealing") for this problem."""
        name = self.backend
        if name == "auto":
            if s.p.device.type == "cpu" and s.pairs > CPU_TENSORIZED_MAX_PAIRS:
                name = "sparse"
            elif s.pairs <= TENSORIZED_MAX_PAIRS:
                name = "tensorized"
            elif backends.keops_available():
                big = s.pairs >= MULTISCALE_MIN_PAIRS and s.p.shape[1] <= 3 and self.reach is None
                name = "multiscale" if big else "online"
            else:
                name = "tensorized"
                log.warning("KeOps unavailable: the %d x %d problem runs on the chunked torch backend",
                            s.x.shape[0], s.y.shape[0])
        reduction, warm = MATCHING_BACKENDS[name]
        if reduction == "keops" and not backends.keops_available():
            raise InputError(f"backend: {name!r} needs KeOps, which cannot compile on this machine")
        if name == "multiscale" and s.p.shape[1] > 3:
            raise InputError(f"backend: 'multiscale' needs features of dimension <= 3, got {s.p.shape[1]}")
        if warm == "tensorized" and s.pairs > TENSORIZED_MAX_PAIRS:
            warm = "annealing"
        return reduction, warm

    # -------------------------------------------------------------- potentials
    def _geomloss_potentials(self, s: Shapes, warm: str) -> tuple[torch.Tensor, torch.Tensor]:
        from geomloss import SamplesLoss

        loss = SamplesLoss(
            "sinkhorn", p=2, blur=self.blur, reach=self.reach, debias=False, potentials=True,
            scaling=self.scaling, backend=warm,
        )
        with torch.no_grad():
            f, g = loss(s.alpha.detach(), s.p.detach().contiguous(), s.beta.detach(), s.q.detach().contiguous())
        return f.view(-1), g.view(-1)

    def _geomloss_start(self, s: Shapes, warm: str) -> tuple[torch.Tensor, torch.Tensor, str]:
        """GeomLoss's potentials (``warm``: its backend), restarted online when multiscale is not finite."""
        if warm == "multiscale":
            f, g = self._geomloss_potentials(s, "multiscale")
            if bool(torch.isfinite(f).all() and torch.isfinite(g).all()):
                return f, g, warm
            log.warning("GeomLoss multiscale returned non-finite potentials; restarting from the online warm start")
            warm = "online"
        f, g = self._geomloss_potentials(s, warm)
        return f, g, warm

    def potentials(self, s: Shapes, init: Potentials | None = None) -> Potentials:
        """Dual potentials ``(f, g)`` at ``eps = blur^2``, converged to ``tol`` on :func:`marginal_residual`.

        ``init``: the potentials of a nearby problem (same points, slightly moved) to start from instead of
        the warm start -- what the re-matching rounds of a registration use. The sparse backend starts
        from them only when ``init`` is its own (``warm``: the features and plan it was solved for) at the same
        scales: it moves ``f`` with the points (:func:`sparse.moved_start`) and skips its coarse levels.

        The exact backends start from GeomLoss's potentials, or (``"annealing"``: dense problems too large for
        GeomLoss's tensorized backend, without KeOps) from 0 with the epsilon-scaling of
        :func:`~RobotSlicer.Logic.ot.sinkhorn.epsilon_schedule` in the same loop. The iterations run without
        autograd; if an input requires gradients, one last Sinkhorn update of both potentials is taken with
        autograd on (GeomLoss's "last extrapolation"), so that ``f`` and ``g`` -- and the matching built from
        them -- are differentiable with respect to positions, features and weights.
        """
        reduction, warm = self._backend_for(s)
        if reduction == "sparse":
            pot = self._sparse_potentials(s, init)
            if pot is not None:
                return pot
            reduction, warm = self._exact_backend(s)
        reductions = reductions_for(s.p, s.q, reduction)
        eps, rho = self.eps, self.rho
        with torch.no_grad():
            schedule = [eps]
            if init is not None:
                f, g, warm = init.f.detach().to(s.alpha), init.g.detach().to(s.beta), "previous"
                if f.shape != s.alpha.shape or g.shape != s.beta.shape:
                    raise InputError("init: potentials do not match the sizes of the two clouds")
            elif warm == "annealing":
                f, g = torch.zeros_like(s.alpha), torch.zeros_like(s.beta)
                both = torch.cat([s.p, s.q])
                schedule = epsilon_schedule(float((both.amax(0) - both.amin(0)).norm()), self.blur, self.scaling)
            else:
                f, g, warm = self._geomloss_start(s, warm)
            run = sinkhorn_loop(ReductionsOperator(reductions, s.alpha.log(), s.beta.log()), s.alpha, f, g,
                                schedule, rho, tol=self.tol, max_iter=self.max_iter)
        converged = run.residual <= self.tol
        if not converged:
            log.warning(
                "RobOT Sinkhorn stopped after %d iterations with marginal residual %.3g > tol %.3g",
                run.iterations, run.residual, self.tol,
            )
        f, g = self._extrapolate(s, run.f, run.g, reductions)
        return Potentials(f=f, g=g, eps=eps, rho=rho, residual=run.residual, iterations=run.iterations,
                          converged=converged, backend=f"{reductions.label}+{warm}", reductions=reductions)

    def _extrapolate(self, s: Shapes, f: torch.Tensor, g: torch.Tensor, reductions: Reductions
                     ) -> tuple[torch.Tensor, torch.Tensor]:
        """GeomLoss's "last extrapolation": one Sinkhorn update of both potentials from ``(f, g)`` with autograd on,
        when an input needs gradients."""
        if not _differentiable(s):
            return f, g
        eps, lam = self.eps, damping(self.eps, self.rho)
        op = ReductionsOperator(reductions, s.alpha.log(), s.beta.log())
        return -lam * eps * op.row_lse(f, g, eps), -lam * eps * op.col_lse(f, g, eps)

    def _exact_backend(self, s: Shapes) -> tuple[str, str]:
        """The exact backend the sparse one falls back to: KeOps online when it works, else chunked torch."""
        if backends.keops_available():
            return MATCHING_BACKENDS["online"]
        return "torch", "tensorized" if s.pairs <= TENSORIZED_MAX_PAIRS else "annealing"

    def _sparse_potentials(self, s: Shapes, init: Potentials | None) -> Potentials | None:
        """Potentials from :func:`sparse.sparse_potentials`; None (logged) when the plan is not sparse."""
        from . import sparse

        p, q = s.p.detach().double().cpu().numpy(), s.q.detach().double().cpu().numpy()
        start = None
        if init is not None and init.warm is not None and (init.eps, init.rho) == (self.eps, self.rho):
            start = sparse.moved_start(init.warm, p, q, self.blur, self.rho)
        try:
            sol = sparse.sparse_potentials(
                p, q, s.alpha.detach().double().cpu().numpy(), s.beta.detach().double().cpu().numpy(),
                blur=self.blur, reach=self.reach, tol=self.tol, max_iter=self.max_iter, init=start,
            )
        except sparse.SparseUnavailableError as exc:
            log.info("RobOT sparse backend unavailable for this problem (%s); using an exact backend", exc)
            return None
        converged = sol.residual <= self.tol
        if not converged:
            log.warning("RobOT sparse Sinkhorn stopped after %d iterations with marginal residual %.3g > tol %.3g",
                        sol.iterations, sol.residual, self.tol)
        reductions = SupportReductions(sol.support.to(s.p.device), s.p, s.q)
        f = torch.as_tensor(sol.f, dtype=s.p.dtype, device=s.p.device)
        g = torch.as_tensor(sol.g, dtype=s.p.dtype, device=s.p.device)
        f, g = self._extrapolate(s, f, g, reductions)
        return Potentials(f=f, g=g, eps=self.eps, rho=self.rho, residual=sol.residual, iterations=sol.iterations,
                          converged=converged, backend=f"{reductions.label}+sparse",
                          warm=sparse.warm_record(sol, p, q), reductions=reductions)

    # ---------------------------------------------------------------- outputs
    def match(self, x: Any, y: Any, *, alpha: Any = None, beta: Any = None, p: Any = None, q: Any = None,
              init: Potentials | None = None) -> MatchingResult:
        """The weighted RobOT matching ``(v, w)`` of Eq. ``robot_matching`` (torch tensors).

        ``init``: the potentials of a previous, nearby matching to start the Sinkhorn iterations from.
        """
        s = self.shapes(x, y, alpha, beta, p, q)
        pot = self.potentials(s, init)
        reductions = pot.reductions
        h = s.beta.log() + pot.g / pot.eps
        stored = None if _differentiable(s) else reductions.stored_average(s.y)
        if stored is None:
            lse, y_bar = reductions.row_average(h, pot.eps, s.y)
            w = _row_masses(s, pot, lse)
        else:
            w, y_bar = stored
        if not reductions.exact:
            w, y_bar = self._exact_light_rows(s, pot, h, w, y_bar)
        return MatchingResult(v=y_bar - s.x, w=w, potentials=pot)

    def _exact_light_rows(self, s: Shapes, pot: Potentials, h: torch.Tensor, w: torch.Tensor, y_bar: torch.Tensor
                          ) -> tuple[torch.Tensor, torch.Tensor]:
        """``(w, y_bar)`` of the sparse support's reductions with the rows of ``w_i < LIGHT_ROW alpha_i`` recomputed
        exactly.

        The sparse support keeps the pairs above ``exp(-TRUNCATION)`` times a uniform share of the whole plan, which
        is that fraction of a row that carries its mass; the barycentre of a row that carries almost none of it (an
        outlier of unbalanced OT) then rests on its few heaviest pairs only, and can be off by many mm. Those rows get
        the reductions of Eq. ``robot_matching`` over all fixed points, on the exact backend (KeOps, else chunked
        torch): none in balanced OT, the outliers of unbalanced OT otherwise (a few percent of the rows at small
        reach).
        """
        light = torch.nonzero(w < LIGHT_ROW * s.alpha).view(-1)
        if not light.numel():
            return w, y_bar
        lse, average = reductions_for(s.p[light], s.q, self._exact_backend(s)[0]).row_average(h, pot.eps, s.y)
        log.debug("RobOT sparse matching: %d rows below %.3g of their mass reduced over all %d fixed points",
                  light.numel(), LIGHT_ROW, s.q.shape[0])
        w_light = _row_masses(s, pot, lse, light)
        return (w.index_copy(0, light, w_light.to(w.dtype)), y_bar.index_copy(0, light, average.to(y_bar.dtype)))

    def hard_match(self, x: Any, y: Any, *, alpha: Any = None, beta: Any = None, p: Any = None, q: Any = None
                   ) -> tuple[torch.Tensor, torch.Tensor]:
        """Hard matching: ``j*(i) = argmax_j pi_ij`` and the displacement ``y_{j*(i)} - x_i``; returns (v, j*)."""
        s = self.shapes(x, y, alpha, beta, p, q)
        pot = self.potentials(s)
        idx = pot.reductions.argmax(s.beta.log() + pot.g / pot.eps, pot.eps)
        return s.y[idx] - s.x, idx

    def plan(self, x: Any, y: Any, *, alpha: Any = None, beta: Any = None, p: Any = None, q: Any = None
             ) -> torch.Tensor:
        """The explicit N x M transport plan of Eq. ``trans_plan``, for small problems (N x M <= PLAN_MAX_PAIRS)."""
        s = self.shapes(x, y, alpha, beta, p, q)
        if s.pairs > PLAN_MAX_PAIRS:
            raise InputError(
                f"x, y: the explicit plan of a {s.x.shape[0]} x {s.y.shape[0]} problem is too large "
                f"(limit {PLAN_MAX_PAIRS} entries); use match() for the O(N + M) matching"
            )
        pot = self.potentials(s)
        cost = ((s.p[:, None, :] - s.q[None, :, :]) ** 2).sum(-1) / 2
        logits = s.alpha.log()[:, None] + s.beta.log()[None, :] + (pot.f[:, None] + pot.g[None, :] - cost) / pot.eps
        return logits.exp()


def _row_masses(s: Shapes, pot: Potentials, lse: torch.Tensor, rows: torch.Tensor | None = None) -> torch.Tensor:
    """``w_i = alpha_i exp(f_i / eps + lse_i)`` (Eq. ``robot_matching``) from the log-sum-exp of the rows ``rows``
    (all when None)."""
    alpha, f = (s.alpha, pot.f) if rows is None else (s.alpha[rows], pot.f[rows])
    return alpha * torch.exp(f / pot.eps + lse)


def _differentiable(s: Shapes) -> bool:
    """Whether an input of the matching needs gradients."""
    return any(t.requires_grad for t in (s.x, s.y, s.p, s.q, s.alpha, s.beta))


def robot_matching(
    x: Any,
    y: Any,
    *,
    alpha: Any = None,
    beta: Any = None,
    p: Any = None,
    q: Any = None,
    blur: float,
    reach: float | None = None,
    backend: str = "auto",
    normalize: bool = False,
    tol: float = 1e-4,
    max_iter: int = 1000,
):
    """The weighted RobOT matching ``(v, w)`` of Eq. ``robot_matching`` from moving ``x`` to fixed ``y``.

    Parameters
    ----------
    x, y : (N, 3), (M, 3) arrays or tensors
        Moving and fixed positions (mm).
    alpha, beta : (N,), (M,) optional
        Non-negative point masses; default uniform ``1/N`` and ``1/M``.
    p, q : (N, D), (M, D) optional
        Features used in the cost ``|p_i - q_j|^2 / 2``; default the positions.
    blur, reach, backend, normalize, tol, max_iter
        See :class:`RobotMatching`.

    Returns
    -------
    v : (N, 3)
        Desired displacements ``sum_j pi_ij (y_j - x_i) / sum_j pi_ij`` (mm).
    w : (N,)
        Confidence weights ``sum_j pi_ij``.

    Numpy input gives numpy output; torch input gives torch output on the same device, differentiable.

    References
    ----------
    Shen, Feydy et al., "Accurate Point Cloud Registration with Robust Optimal Transport", NeurIPS 2021;
    Feydy et al., "Interpolating between Optimal Transport and MMD using Sinkhorn Divergences", AISTATS 2019.

    Examples
    --------
    A cloud and its copy 1 mm to the left (balanced, uniform masses): every point is matched 1 mm to the left,
    to within the blur.

    >>> import numpy as np
    >>> x = np.random.default_rng(0).uniform(0.0, 30.0, (200, 3))
    >>> v, w = robot_matching(x, x + [1.0, 0.0, 0.0], blur=0.5)
    >>> np.round(v.mean(axis=0), 3).tolist(), bool(np.abs(v - [1.0, 0.0, 0.0]).max() < 0.5)
    ([1.0, 0.0, 0.0], True)
    >>> round(float(w.sum()), 6)
    1.0
    """
    layer = RobotMatching(blur=blur, reach=reach, backend=backend, normalize=normalize, tol=tol, max_iter=max_iter)
    result = layer.match(x, y, alpha=alpha, beta=beta, p=p, q=q)
    return like_input(result.v, x), like_input(result.w, x)
