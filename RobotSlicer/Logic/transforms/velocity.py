r"""Stationary velocity fields on grids: their exponential, and diffeomorphic stand-ins for small corrections.

A velocity ``v`` (3, *grid.shape) mm on a :class:`~.grids.Grid` generates the diffeomorphism ``exp(v)``, the flow
of ``v`` at time 1. :func:`exponential` integrates it by scaling and squaring (``u_0 = v / 2^K``,
``u_{k+1} = u_k + u_k o (id + u_k)``, trilinear interpolation), so ``exp(v) = id + u_K`` is a diffeomorphism
whenever ``v / 2^K`` is small against the grid spacing, and ``exp(-v)`` is its inverse.
:func:`as_velocity` and :func:`sampled_velocity` turn a small correction ``id + u`` (a post-processing spline) into
``exp(u)``, which agrees with it to first order and stays invertible where ``u`` itself would fold.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from .base import Transform
from .grids import Grid, GridTransform, squaring
from .spline import AnisotropicSplineTransform, SplineTransform

#: Margin (mm) of the grid of a sampled post-processing spline beyond its matched points.
SAMPLED_MARGIN = 10.0
#: Spacing (mm) of the velocity grids of :func:`as_velocity` and :func:`sampled_velocity`.
VELOCITY_SPACING = 3.0
#: Most squarings of the exponentials of :func:`as_velocity` and :func:`sampled_velocity` (``v / 64`` integrated).
SQUARINGS = 6
#: Largest first step ``max |v| / 2^K`` of those exponentials, as a fraction of the grid spacing.
STEP_FRACTION = 0.125


def exponential(velocity: torch.Tensor, grid: Grid, squarings: int) -> torch.Tensor:
    """``exp(v) - id`` on ``grid`` by scaling and squaring: ``u <- v / 2^K``, then K times ``u <- u + u o (id + u)``
    (:func:`~.grids.squaring`)."""
    u = velocity / (2.0 ** squarings)
    for _ in range(squarings):
        u = squaring(u, grid)
    return u


def squarings_for(velocity: torch.Tensor, grid: Grid) -> int:
    """The fewest squarings ``K >= 1`` whose first step ``max |v| / 2^K`` is at most :data:`STEP_FRACTION` of the
    grid spacing, at most :data:`SQUARINGS`. The scaling-and-squaring error (against the flow of ``v``) halves with
    each squaring, about ``|v| |Dv| / 2^K``, so a small velocity needs few squarings and a large one keeps all of
    them (``bench/corrections.py`` compares the library's exponentials with the interpolated construction at
    :data:`SQUARINGS` squarings)."""
    largest = float(velocity.detach().square().sum(dim=0).max()) ** 0.5 if velocity.numel() else 0.0
    if largest <= 0.0:
        return 1
    return int(min(SQUARINGS, max(1, math.ceil(math.log2(largest / (STEP_FRACTION * grid.spacing))))))


def as_velocity(transform: Transform, low: np.ndarray, high: np.ndarray, spacing: float = VELOCITY_SPACING,
                squarings: int | None = None) -> GridTransform:
    """A diffeomorphic stand-in for a small correction ``phi = id + u`` (the post-processing spline): ``u``
    sampled on the grid spanning ``low``-``high`` mm at ``spacing`` mm, taken as a stationary velocity and
    exponentiated, ``exp(u) = id + u + O(|u| |Du|)`` (``squarings``, default :func:`squarings_for`). Where ``u``
    varies faster than the grid can fold (nearby vessels matched in different directions), ``exp(u)`` stays
    invertible."""
    grid = Grid(low, high, spacing)
    nodes = grid.nodes(torch.float64, torch.device("cpu")).reshape(-1, 3)
    with torch.no_grad():
        u = (transform._apply(nodes) - nodes).T.reshape(3, *grid.shape).float()
    return velocity_transform(u, grid, squarings)


def velocity_transform(u: torch.Tensor, grid: Grid, squarings: int | None = None) -> GridTransform:
    """``exp(u)`` of a velocity ``u`` (3, *grid.shape) mm as a :class:`~.grids.GridTransform`, with ``exp(-u)`` as
    its stored inverse (:func:`exponential`, ``squarings`` squarings each; default :func:`squarings_for`)."""
    squarings = squarings_for(u, grid) if squarings is None else int(squarings)
    with torch.no_grad():
        return GridTransform(None, exponential(u, grid, squarings), grid, exponential(-u, grid, squarings))


def sampled_velocity(spline: SplineTransform | AnisotropicSplineTransform, x: torch.Tensor,
                     prior: float) -> Transform:
    """A correction spline fitted at the points ``x`` as a diffeomorphism: its sampled displacement (with the
    zero-displacement ``prior``, a fraction of the median kernel mass at its centres) at the nodes of the
    :data:`VELOCITY_SPACING` mm grid over the box of ``x`` plus :data:`SAMPLED_MARGIN` mm
    (:meth:`~.spline.SplineTransform.displacement_on`), taken as a stationary velocity and exponentiated
    (:func:`velocity_transform`)."""
    pts = x.detach().cpu().double().numpy()
    grid = Grid(pts.min(0) - SAMPLED_MARGIN, pts.max(0) + SAMPLED_MARGIN, VELOCITY_SPACING)
    return velocity_transform(spline.displacement_on(grid, prior=prior), grid)
