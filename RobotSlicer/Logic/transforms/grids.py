r"""Fields on regular grids: trilinear sampling and splatting, separable Gaussian smoothing, a grid transform.

A :class:`Grid` is axis-aligned in LPS mm: node ``(i, j, k)`` lies at ``origin + spacing * (i, j, k)``; arrays on it
are indexed ``[i, j, k]`` (L, P, S), torch's ``(D, H, W)``, with channels first. Sampling (:func:`sample`) is
trilinear with border values outside; splatting (:func:`splat`) is its adjoint, ``sum_i m_i delta_{x_i}`` spread on
the 8 nodes around each point with the trilinear weights, so it conserves mass and first moments.
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F  # noqa: N812 (torch's spelling)

from .base import Transform


class Grid:
    """An axis-aligned grid ``origin + spacing * (i, j, k)`` of ``shape`` nodes; arrays are indexed ``[i, j, k]``
    along L, P, S (torch's ``(D, H, W)``)."""

    def __init__(self, low: np.ndarray, high: np.ndarray, spacing: float) -> None:
        self.spacing = float(spacing)
        self.origin = np.asarray(low, dtype=np.float64)
        self.shape = tuple(int(n) for n in np.ceil((np.asarray(high) - self.origin) / self.spacing).astype(int) + 1)

    def normalised(self, points: torch.Tensor) -> torch.Tensor:
        """``grid_sample`` coordinates (align_corners=True) of (N, 3) world points, last axis reversed (W, H, D)."""
        origin = torch.as_tensor(self.origin, dtype=points.dtype, device=points.device)
        size = torch.as_tensor(self.shape, dtype=points.dtype, device=points.device)
        t = (points - origin) / self.spacing
        return (2.0 * t / (size - 1).clamp_min(1) - 1.0).flip(-1)

    def nodes(self, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
        """World positions of the nodes, shape ``(*shape, 3)``."""
        axes = [torch.arange(n, dtype=dtype, device=device) * self.spacing + float(o)
                for n, o in zip(self.shape, self.origin, strict=True)]
        return torch.stack(torch.meshgrid(*axes, indexing="ij"), dim=-1)


#: Fewest points per batch of :func:`sample` on CPU: below it the points are sampled in one batch.
SAMPLE_BATCH_POINTS = 20000


def sample(field: torch.Tensor, grid: Grid, points: torch.Tensor) -> torch.Tensor:
    """Trilinear values (N, C) of ``field`` (C, *grid.shape) at world ``points`` (N, 3); border values outside.

    On CPU the points are split into one batch per torch thread (at least :data:`SAMPLE_BATCH_POINTS` each) over
    copies of the field: torch's 3D ``grid_sample`` runs its batches in parallel, not the points
    of one batch. The values are the same.
    """
    n = points.shape[0]
    batches = 1
    if field.device.type == "cpu":
        batches = max(1, min(torch.get_num_threads(), n // SAMPLE_BATCH_POINTS))
    per = -(-n // batches)
    coords = grid.normalised(points).to(field.dtype)
    if batches > 1 and per * batches != n:
        coords = torch.cat([coords, coords[-1:].expand(per * batches - n, 3)])
    coords = coords.reshape(batches, per, 1, 1, 3)
    source = field[None] if batches == 1 else field[None].expand(batches, *field.shape).contiguous()
    out = F.grid_sample(source, coords, mode="bilinear", padding_mode="border", align_corners=True)
    return out.reshape(batches, field.shape[0], per).permute(0, 2, 1).reshape(batches * per, field.shape[0])[:n]


def splat(points: torch.Tensor, masses: torch.Tensor, grid: Grid) -> torch.Tensor:
    """Trilinear splat ``sum_i m_i delta_{x_i}`` on ``grid`` (differentiable in ``points`` and ``masses``).

    Points outside the grid lose their mass (the grid's margin keeps the clouds inside).
    """
    origin = torch.as_tensor(grid.origin, dtype=points.dtype, device=points.device)
    t = (points - origin) / grid.spacing
    base = torch.floor(t.detach())
    frac = t - base
    base = base.long()
    shape = torch.as_tensor(grid.shape, device=points.device)
    out = torch.zeros(math.prod(grid.shape), dtype=points.dtype, device=points.device)
    for corner in ((0, 0, 0), (0, 0, 1), (0, 1, 0), (0, 1, 1), (1, 0, 0), (1, 0, 1), (1, 1, 0), (1, 1, 1)):
        off = torch.as_tensor(corner, device=points.device)
        idx = base + off
        inside = ((idx >= 0) & (idx < shape)).all(dim=1)
        w = torch.where(off.bool(), frac, 1.0 - frac).prod(dim=1) * masses * inside
        flat = (idx[:, 0].clamp(0, grid.shape[0] - 1) * grid.shape[1] + idx[:, 1].clamp(0, grid.shape[1] - 1)) \
            * grid.shape[2] + idx[:, 2].clamp(0, grid.shape[2] - 1)
        out = out.index_add(0, flat, w)
    return out.reshape(grid.shape)


def gaussian_matrix(n: int, sigma_voxels: float, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """The (n, n) matrix of a 1D Gaussian filter of standard deviation ``sigma_voxels``, truncated at 3 sigma,
    with zero padding: row i holds the normalised kernel centred on i (weights beyond the ends are lost)."""
    radius = max(1, int(math.ceil(3.0 * sigma_voxels)))
    offsets = torch.arange(-radius, radius + 1, dtype=dtype, device=device)
    norm = torch.exp(-0.5 * (offsets / sigma_voxels) ** 2).sum()
    i = torch.arange(n, dtype=dtype, device=device)
    d = i[:, None] - i[None, :]
    return torch.exp(-0.5 * (d / sigma_voxels) ** 2) * (d.abs() <= radius) / norm


def blur(volume: torch.Tensor, sigma_voxels: float) -> torch.Tensor:
    """Separable Gaussian smoothing of (C, D, H, W) channels (zero padding: mass near the border leaks out), one
    matrix product per axis (faster than a grouped convolution on CPU at these kernel widths)."""
    if sigma_voxels <= 0:
        return volume
    out = volume
    for axis in (1, 2, 3):
        m = gaussian_matrix(volume.shape[axis], sigma_voxels, volume.dtype, volume.device)
        out = torch.movedim(torch.tensordot(out, m, dims=([axis], [1])), -1, axis)
    return out


class GridTransform(Transform):
    """``phi(x) = y + u(y)``, ``y = A(x)``: a displacement ``u`` (3, *grid.shape) mm on a fixed-space grid after
    the affine start ``A`` (any :class:`Transform`; None: identity). Trilinear inside the grid, border values
    outside.

    ``inverse``: the displacement ``u'`` of ``(id + u)^{-1} = id + u'`` on the same grid when it is known (the
    exponential of ``-v`` for ``u = exp(v) - id``); then ``phi^{-1}(z) = A^{-1}(z + u'(z))``, else the fixed-point
    iteration of :meth:`Transform._invert`, which diverges where ``|Du| >= 1`` (strong local expansion).
    """

    def __init__(self, start: Transform | None, displacement: torch.Tensor, grid: Grid,
                 inverse: torch.Tensor | None = None) -> None:
        self.start = start
        self.displacement = displacement.detach().to(torch.float32).cpu()
        self.inverse = None if inverse is None else inverse.detach().to(torch.float32).cpu()
        self.grid = grid

    def _apply(self, points: torch.Tensor) -> torch.Tensor:
        y = points if self.start is None else self.start._apply(points)
        u = sample(self.displacement.to(y.device), self.grid, y.to(torch.float32))
        return y + u.to(y.dtype)

    def _approximate_inverse(self, points: torch.Tensor) -> torch.Tensor:
        y = points + sample(self.inverse.to(points.device), self.grid, points.to(torch.float32)).to(points.dtype)
        return y if self.start is None else self.start._invert(y)

    def _invert(self, points: torch.Tensor) -> torch.Tensor:
        """With a stored inverse ``psi``: ``x_0 = psi(z)``, then ``x_{k+1} = x_k + psi(z) - psi(phi(x_k))`` (the
        fixed point ``phi(x) = z`` preconditioned by ``psi``, a contraction wherever ``D psi D phi`` is close to
        the identity, folds of ``u`` or not), keeping each point's iterate of smallest residual, until
        :data:`~RobotSlicer.Logic.transforms.INVERSE_TOL_MM` or 20 rounds."""
        if self.inverse is None:
            return super()._invert(points)
        from .base import INVERSE_TOL_MM

        start = self._approximate_inverse(points)
        x, best = start.clone(), start.clone()
        best_residual = torch.full((points.shape[0],), math.inf, dtype=points.dtype, device=points.device)
        for _ in range(20):
            image = self._apply(x)
            residual = (image - points).norm(dim=1)
            better = residual < best_residual
            best[better], best_residual[better] = x[better], residual[better]
            if float(best_residual.max()) < INVERSE_TOL_MM:
                break
            x = x + start - self._approximate_inverse(image)
        return best

    def parameters(self) -> dict:
        return {"type": "displacement grid (trilinear)",
                "start": None if self.start is None else self.start.parameters(),
                "grid": {"origin_mm": [float(v) for v in self.grid.origin], "spacing_mm": self.grid.spacing,
                         "size": list(self.grid.shape), "coordinate_system": "LPS"},
                "max_displacement_mm": float(self.displacement.norm(dim=0).max())}
