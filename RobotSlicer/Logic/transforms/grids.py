r"""Fields on regular grids: trilinear sampling and splatting, separable Gaussian smoothing, a grid transform.

A :class:`Grid` is axis-aligned in LPS mm: node ``(i, j, k)`` lies at ``origin + spacing * (i, j, k)``; arrays on it
are indexed ``[i, j, k]`` (L, P, S), torch's ``(D, H, W)``, with channels first. Sampling (:func:`sample`) is
trilinear with border values outside; splatting (:func:`splat`) is its adjoint, ``sum_i m_i delta_{x_i}`` spread on
the 8 nodes around each point with the trilinear weights, so it conserves mass and first moments.

On CPU tensors these operations run the compiled loops of :mod:`.grid_kernels` (same definitions, one pass over the
points or the grid; :func:`.grid_kernels.usable` says when); the torch implementations below run on GPU tensors and
wherever the kernels do not (``ROBOTSLICER_NUMBA=0``).
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import torch
import torch.nn.functional as F  # noqa: N812 (torch's spelling)

from . import grid_kernels
from .base import Transform


class Grid:
    """An axis-aligned grid ``origin + spacing * (i, j, k)`` of ``shape`` nodes; arrays are indexed ``[i, j, k]``
    along L, P, S (torch's ``(D, H, W)``)."""

    def __init__(self, low: np.ndarray, high: np.ndarray, spacing: float) -> None:
        self.spacing = float(spacing)
        self.origin = np.asarray(low, dtype=np.float64)
        self.shape = tuple(int(n) for n in np.ceil((np.asarray(high) - self.origin) / self.spacing).astype(int) + 1)

    @classmethod
    def from_shape(cls, origin: np.ndarray, spacing: float, shape: tuple[int, ...] | np.ndarray) -> Grid:
        """The grid of ``shape`` nodes from ``origin`` at ``spacing`` mm."""
        grid = cls.__new__(cls)
        grid.spacing = float(spacing)
        grid.origin = np.asarray(origin, dtype=np.float64)
        grid.shape = tuple(int(n) for n in shape)
        return grid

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
SAMPLE_BATCH_POINTS = 10000


def sample(field: torch.Tensor, grid: Grid, points: torch.Tensor) -> torch.Tensor:
    """Trilinear values (N, C) of ``field`` (C, *grid.shape) at world ``points`` (N, 3); border values outside.

    On CPU the points are split into one batch per torch thread (at least :data:`SAMPLE_BATCH_POINTS` each) over
    copies of the field: torch's 3D ``grid_sample`` runs its batches in parallel, not the points
    of one batch. The values are the same.
    """
    if grid_kernels.usable(grid.shape, field, points):
        return _CompiledSample.apply(field, points, grid)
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


def _frame(grid: Grid) -> tuple[np.ndarray, np.ndarray, float]:
    """The grid as :mod:`.grid_kernels` takes it: node counts, origin (mm) and ``1 / spacing``."""
    return np.asarray(grid.shape, dtype=np.int64), np.asarray(grid.origin, dtype=np.float64), 1.0 / grid.spacing


def _rows(points: torch.Tensor) -> np.ndarray:
    """(N, 3) points as a contiguous array sharing their memory where it can."""
    return points.detach().contiguous().numpy()


def _flat(volume: torch.Tensor) -> np.ndarray:
    """A (C, *shape) tensor as a contiguous (C, nodes) array sharing its memory where it can."""
    return volume.detach().reshape(volume.shape[0], -1).contiguous().numpy()


def _compiled_values(field: torch.Tensor, grid: Grid, rows: np.ndarray) -> torch.Tensor:
    """The trilinear values (N, C) of ``field`` (C, *grid.shape) at the points ``rows`` (:func:`_rows`), border
    values outside, by :func:`.grid_kernels.kernels`' ``sample_forward``."""
    values = _flat(field)
    out = np.empty((rows.shape[0], values.shape[0]), dtype=values.dtype)
    grid_kernels.kernels().sample_forward(values, *_frame(grid), rows, out)
    return torch.from_numpy(out)


def _compiled_field_gradient(grad: torch.Tensor, grid: Grid, rows: np.ndarray, shape: torch.Size,
                             dtype: torch.dtype) -> torch.Tensor:
    """The gradient in the field (``shape``, ``dtype``) of sampling at ``rows``, given the gradient (N, C) of its
    values: the splat of ``grad`` with the sampling weights (``sample_field_gradient``)."""
    g = grad.detach().to(dtype).contiguous().numpy()
    out = np.zeros((shape[0], math.prod(grid.shape)), dtype=g.dtype)
    grid_kernels.kernels().sample_field_gradient(*_frame(grid), rows, g, out)
    return torch.from_numpy(out).reshape(shape)


class _CompiledSample(torch.autograd.Function):
    """:func:`sample` by the compiled kernels of :mod:`.grid_kernels` (the same values; the gradients in the field
    and in the points, with ``grid_sample``'s zero derivative along a clamped coordinate)."""

    @staticmethod
    def forward(ctx, field: torch.Tensor, points: torch.Tensor, grid: Grid) -> torch.Tensor:  # noqa: ANN001
        ctx.save_for_backward(field, points)
        ctx.grid = grid
        return _compiled_values(field, grid, _rows(points))

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> tuple[torch.Tensor | None, torch.Tensor | None, None]:  # noqa: ANN001
        field, points = ctx.saved_tensors
        grid, rows = ctx.grid, _rows(points)
        grad_field = grad_points = None
        if ctx.needs_input_grad[0]:
            grad_field = _compiled_field_gradient(grad, grid, rows, field.shape, field.dtype)
        if ctx.needs_input_grad[1]:
            out = np.empty((rows.shape[0], 3), dtype=np.float64)
            grid_kernels.kernels().sample_points_gradient(_flat(field), *_frame(grid), rows,
                                                          grad.detach().to(field.dtype).contiguous().numpy(), out)
            grad_points = torch.from_numpy(out / grid.spacing).to(points.dtype)
        return grad_field, grad_points, None


def squaring(u: torch.Tensor, grid: Grid) -> torch.Tensor:
    """``u + u o (id + u)`` (3, *grid.shape) mm for a displacement ``u`` (3, *grid.shape) mm on ``grid``: one
    squaring of the exponential (``exp(v) - id`` from ``v / 2^K``), ``u`` sampled (:func:`sample`, border values) at
    every node displaced by it. On CPU by the compiled ``square_forward`` / ``square_backward`` of
    :mod:`.grid_kernels`, which work on the grid's own layout (the same values up to rounding)."""
    if grid_kernels.usable(grid.shape, u):
        return _CompiledSquaring.apply(u, grid)
    nodes = grid.nodes(u.dtype, u.device).reshape(-1, 3)
    return u + sample(u, grid, nodes + u.reshape(3, -1).T).T.reshape(u.shape)


class _CompiledSquaring(torch.autograd.Function):
    """:func:`squaring` by the compiled kernels (its gradient in ``u``: the direct term, the splat of the incoming
    gradient at the displaced nodes and the transposed derivative of the sampled ``u``)."""

    @staticmethod
    def forward(ctx, u: torch.Tensor, grid: Grid) -> torch.Tensor:  # noqa: ANN001
        ctx.save_for_backward(u)
        ctx.grid = grid
        values = _flat(u)
        out = np.empty_like(values)
        grid_kernels.kernels().square_forward(values, _frame(grid)[0], 1.0 / grid.spacing, out)
        return torch.from_numpy(out).reshape(u.shape)

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> tuple[torch.Tensor, None]:  # noqa: ANN001
        (u,) = ctx.saved_tensors
        values = _flat(u)
        out = np.empty_like(values)
        grid_kernels.kernels().square_backward(values, _frame(ctx.grid)[0], 1.0 / ctx.grid.spacing,
                                               _flat(grad.to(u.dtype)), out)
        return torch.from_numpy(out).reshape(u.shape), None


def _corners(points: torch.Tensor, grid: Grid, border: bool = False
             ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """The cell corners of (N, 3) world ``points`` on ``grid``, corner ``(a, b, c)`` (0: lower node, 1: upper, along
    L, P, S) in row ``4 a + 2 b + c``: flat node indices (8, N) (increasing along each row's corners), trilinear
    weights (8, N), and per axis the two factors (3, 2, N) whose products are the weights and their derivatives
    (3, 2, N) per grid unit (:func:`_corner_gradient`). Corner-major layout: every operation runs on contiguous
    rows of N.

    ``border=False`` (splatting): corners outside the grid weigh zero. ``border=True`` (sampling): coordinates are
    first clamped to the grid, so points outside take the value at the nearest border point and the derivative of
    a clamped coordinate is zero (``grid_sample``'s ``padding_mode="border"``)."""
    origin = torch.as_tensor(grid.origin, dtype=points.dtype, device=points.device)
    top = torch.as_tensor(grid.shape, dtype=points.dtype, device=points.device)[:, None] - 1.0  # last node, (3, 1)
    t = ((points - origin) / grid.spacing).T.contiguous()  # (3, N), grid units
    inside = None
    if border:
        inside = ((t >= 0) & (t <= top)).to(points.dtype)
        t = torch.minimum(t.clamp_min(0.0), top)
    # the cell [lower, lower + 1] nearest to t, and the hat weights max(0, 1 - |t - node|) of its two nodes: the
    # trilinear weights inside the grid, zero for nodes beyond its faces (a point within one cell outside keeps the
    # weight of the face node only); slopes are the right derivatives of the hats
    lower = torch.minimum(torch.floor(t), (top - 1.0).clamp_min(0.0)).clamp_min(0.0)
    r = t - lower  # offset from the lower node: in [0, 1) inside the grid
    hats, slopes = [], []
    for offset in (r, r - 1.0):
        hats.append((1.0 - offset.abs()).clamp_min(0.0))
        slopes.append(((offset >= -1.0) & (offset < 0.0)).to(t.dtype) - ((offset >= 0.0) & (offset < 1.0)).to(t.dtype))
    factors = torch.stack(hats, dim=1)  # (3, 2, N)
    slopes = torch.stack(slopes, dim=1)
    if inside is not None:
        slopes = slopes * inside[:, None, :]
    s1, s2 = grid.shape[1], grid.shape[2]
    low = lower.long()
    corner = [a * s1 * s2 + b * s2 + c for a in (0, 1) for b in (0, 1) for c in (0, 1)]
    base = (low[0] * s1 + low[1]) * s2 + low[2]  # (N,): the cell's lower node
    flat = base[None, :] + torch.as_tensor(corner, device=points.device)[:, None]  # (8, N), increasing per point
    weights = (factors[0][:, None, None] * factors[1][None, :, None] * factors[2][None, None, :]).reshape(8, -1)
    return flat, weights, factors, slopes


def _corner_gradient(corner_values: torch.Tensor, factors: torch.Tensor, slopes: torch.Tensor) -> torch.Tensor:
    """``sum_c g_c grad w_c`` (N, 3), per grid unit: the gradient along the grid axes of the trilinear interpolant
    of the values ``g_c`` (8, N) at the 8 corners of :func:`_corners`, with ``w_c`` the products of its per-axis
    ``factors`` and ``slopes`` (3, 2, N). Contracted one axis at a time (S, then P, then L), so that no (3, 8, N)
    array of weight derivatives is formed."""
    g = corner_values.reshape(2, 2, 2, -1)  # [a, b, c, n]: L, P, S corners
    f, d = factors, slopes
    along_s = g[:, :, 0] * f[2, 0] + g[:, :, 1] * f[2, 1]  # (2, 2, N): S contracted with its factors
    slope_s = g[:, :, 0] * d[2, 0] + g[:, :, 1] * d[2, 1]  # ... with its slopes
    both = along_s[:, 0] * f[1, 0] + along_s[:, 1] * f[1, 1]  # (2, N): P and S with factors
    slope_p = along_s[:, 0] * d[1, 0] + along_s[:, 1] * d[1, 1]
    slope_s = slope_s[:, 0] * f[1, 0] + slope_s[:, 1] * f[1, 1]
    return torch.stack([both[0] * d[0, 0] + both[1] * d[0, 1],
                        slope_p[0] * f[0, 0] + slope_p[1] * f[0, 1],
                        slope_s[0] * f[0, 0] + slope_s[1] * f[0, 1]], dim=1)


class TrilinearSampler:
    """Trilinear sampling (border values outside, as :func:`sample`) at fixed world ``points`` (N, 3) on ``grid``,
    for fields that change while the points stay put (the data points of a fit); differentiable in the field only.

    On the CPU the compiled kernels of :mod:`.grid_kernels` sample at the points;
    elsewhere (or for a field they do not take) sampling is the sparse (N, nodes) matrix ``S`` of the 8 corner
    weights of each point: a field ``F`` (C, *shape) gives ``S F^T`` and the gradient ``S^T G``, two sparse-dense
    products (``S`` and ``S^T`` built on first use, then kept).
    """

    def __init__(self, grid: Grid, points: torch.Tensor) -> None:
        self.grid, self.points = grid, points.detach()
        self.rows = _rows(self.points) if grid_kernels.usable(grid.shape, self.points) else None
        self._matrices: tuple[torch.Tensor, torch.Tensor] | None = None

    def compiled(self, field: torch.Tensor) -> bool:
        """Whether ``field`` is sampled by the compiled kernels."""
        return self.rows is not None and grid_kernels.usable(self.grid.shape, field)

    def matrices(self) -> tuple[torch.Tensor, torch.Tensor]:
        """``S`` (N, nodes) and ``S^T`` (nodes, N), sparse CSR."""
        if self._matrices is None:
            flat, weights, _, _ = _corners(self.points, self.grid, border=True)
            n, nodes = self.points.shape[0], math.prod(self.grid.shape)
            rows = torch.arange(0, 8 * n + 1, 8, device=self.points.device)  # 8 corners a row, columns increasing
            with warnings.catch_warnings():  # torch flags its sparse CSR layout as beta; these products are plain
                warnings.simplefilter("ignore", UserWarning)
                matrix = torch.sparse_csr_tensor(rows, flat.T.reshape(-1), weights.T.reshape(-1), (n, nodes),
                                                 check_invariants=False)
                by_column = matrix.to_sparse_csc()  # S in CSC = S^T in CSR
                adjoint = torch.sparse_csr_tensor(by_column.ccol_indices(), by_column.row_indices(),
                                                  by_column.values(), (nodes, n), check_invariants=False)
            self._matrices = matrix, adjoint
        return self._matrices

    def __call__(self, field: torch.Tensor) -> torch.Tensor:
        """The values (N, C) of ``field`` (C, *grid.shape) at the points."""
        return _FixedSample.apply(field, self)


class _FixedSample(torch.autograd.Function):
    """The values of :class:`TrilinearSampler`, with the adjoint (the splat of the incoming gradient with the same
    weights) as their gradient in the field."""

    @staticmethod
    def forward(ctx, field: torch.Tensor, sampler: TrilinearSampler) -> torch.Tensor:  # noqa: ANN001
        ctx.sampler, ctx.shape, ctx.dtype = sampler, field.shape, field.dtype
        ctx.compiled = sampler.compiled(field)
        if ctx.compiled:
            return _compiled_values(field, sampler.grid, sampler.rows)
        return sampler.matrices()[0] @ field.detach().reshape(field.shape[0], -1).T

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> tuple[torch.Tensor, None]:  # noqa: ANN001
        sampler = ctx.sampler
        if ctx.compiled:
            return _compiled_field_gradient(grad, sampler.grid, sampler.rows, ctx.shape, ctx.dtype), None
        return (sampler.matrices()[1] @ grad).T.reshape(ctx.shape), None


class _Splat(torch.autograd.Function):
    """``splat`` with its adjoint written out: the gradient of ``<splat(x, v), G>`` is ``G(x_i)`` (trilinear) for
    the values ``v_i`` and ``v_i . grad G(x_i)`` (the gradient of the trilinear interpolant) for the points, both
    from the same 8 corners: one gather instead of autograd's graph of per-corner products."""

    @staticmethod
    def forward(ctx, points: torch.Tensor, values: torch.Tensor, grid: Grid) -> torch.Tensor:  # noqa: ANN001
        ctx.grid = grid
        ctx.compiled = grid_kernels.usable(grid.shape, points, values)
        if ctx.compiled:  # the same splat, one loop over the points
            v = values.detach().contiguous().numpy()
            out = np.zeros((v.shape[1], math.prod(grid.shape)), dtype=v.dtype)
            grid_kernels.kernels().splat_forward(*_frame(grid), _rows(points), v, out)
            ctx.save_for_backward(points, values)
            return torch.from_numpy(out).reshape(v.shape[1], *grid.shape)
        flat, weights, factors, slopes = _corners(points.detach(), grid)
        v = values.detach().T  # (K, N)
        out = torch.zeros((v.shape[0], math.prod(grid.shape)), dtype=values.dtype, device=values.device)
        index = flat.reshape(-1)
        for k in range(v.shape[0]):  # one flat scatter per channel (torch's fastest CPU scatter)
            out[k].scatter_add_(0, index, (weights * v[k]).reshape(-1))
        ctx.save_for_backward(values, flat, weights, factors, slopes)
        ctx.grid = grid
        return out.reshape(v.shape[0], *grid.shape)

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> tuple[torch.Tensor | None, torch.Tensor | None, None]:  # noqa: ANN001
        if ctx.compiled:
            return _Splat.compiled_backward(ctx, grad)
        values, flat, weights, factors, slopes = ctx.saved_tensors
        g = grad.reshape(grad.shape[0], -1).index_select(1, flat.reshape(-1)).reshape(grad.shape[0], *flat.shape)
        # g: (K, 8, N), the adjoint's values at the 8 corners
        grad_points = grad_values = None
        if ctx.needs_input_grad[0]:
            gv = (g * values.T[:, None, :]).sum(dim=0)  # (8, N)
            grad_points = _corner_gradient(gv, factors, slopes) / ctx.grid.spacing
        if ctx.needs_input_grad[1]:
            grad_values = (g * weights).sum(dim=1).T
        return grad_points, grad_values, None

    @staticmethod
    def compiled_backward(ctx, grad: torch.Tensor) -> tuple[torch.Tensor | None, torch.Tensor | None, None]:  # noqa: ANN001
        """:meth:`backward` by :func:`.grid_kernels.splat_backward`."""
        points, values = ctx.saved_tensors
        v = values.detach().contiguous().numpy()
        wants_points, wants_values = bool(ctx.needs_input_grad[0]), bool(ctx.needs_input_grad[1])
        grad_points = np.zeros((points.shape[0], 3), dtype=np.float64)
        grad_values = np.zeros(v.shape, dtype=v.dtype)
        grid_kernels.kernels().splat_backward(*_frame(ctx.grid), _rows(points), v, _flat(grad.to(values.dtype)),
                                              grad_points, grad_values, wants_points, wants_values)
        return (torch.from_numpy(grad_points / ctx.grid.spacing).to(points.dtype) if wants_points else None,
                torch.from_numpy(grad_values) if wants_values else None, None)


def splat(points: torch.Tensor, masses: torch.Tensor, grid: Grid) -> torch.Tensor:
    """Trilinear splat ``sum_i m_i delta_{x_i}`` on ``grid``, differentiable in ``points`` and ``masses``: (N,)
    masses give a ``grid.shape`` array, (N, K) values a (K, *grid.shape) one.

    Each point's mass goes to the 8 nodes of its cell with the trilinear weights; corners outside the grid lose
    theirs (the grid's margin keeps the clouds inside).
    """
    values = masses[:, None] if masses.ndim == 1 else masses
    out = _Splat.apply(points, values.to(points.dtype), grid)
    return out.reshape(grid.shape) if masses.ndim == 1 else out  # a view: no copy in the backward pass


def gaussian_taps(sigma_voxels: float, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """The normalised 1D Gaussian filter of standard deviation ``sigma_voxels``, truncated at 3 sigma
    (``2 r + 1`` taps, ``r = max(1, ceil(3 sigma))``)."""
    radius = max(1, int(math.ceil(3.0 * sigma_voxels)))
    offsets = torch.arange(-radius, radius + 1, dtype=dtype, device=device)
    taps = torch.exp(-0.5 * (offsets / sigma_voxels) ** 2)
    return taps / taps.sum()


#: Slices (along the first spatial axis) per block of the in-plane passes of :func:`_filter`, and the fewest values
#: of a volume for which they are blocked: a block of a lung density grid (8 x 113 x 150 floats) stays in cache
#: through its 2 (2 r + 1) in-plane passes, where a whole-volume pass streams the volume through memory each time.
FILTER_BLOCK_SLICES = 8
FILTER_BLOCK_MIN_VALUES = 1 << 20


def _filter_axis(volume: torch.Tensor, axis: int, taps: torch.Tensor, out: torch.Tensor | None = None
                 ) -> torch.Tensor:
    """``taps`` (symmetric, ``2 r + 1``) along ``axis`` of ``volume`` with zero padding, into ``out`` if given: per
    tap, the volume shifted by the tap's offset, weighted and added to the overlapping part of the output (one pass
    per tap over contiguous memory, no padded copy)."""
    radius = (taps.shape[0] - 1) // 2
    n = volume.shape[axis]
    acc = torch.mul(volume, float(taps[radius]), out=out) if out is not None else volume * float(taps[radius])
    for offset in range(1, min(radius, n - 1) + 1):
        tap = float(taps[radius + offset])  # symmetric: the same weight at -offset
        acc.narrow(axis, 0, n - offset).add_(volume.narrow(axis, offset, n - offset), alpha=tap)
        acc.narrow(axis, offset, n - offset).add_(volume.narrow(axis, 0, n - offset), alpha=tap)
    return acc


def _filter(volume: torch.Tensor, taps: torch.Tensor) -> torch.Tensor:
    """``taps`` applied along each spatial axis of (C, D, H, W) ``volume`` with zero padding: by
    :func:`.grid_kernels.filter_volume` where it runs (:func:`.grid_kernels.usable`), else by :func:`_filter_axis`,
    first along D over the whole volume, then along H and W one block of :data:`FILTER_BLOCK_SLICES` slices at a
    time (every value is the same sum in the same order as unblocked passes; small volumes are not blocked)."""
    if volume.ndim == 4 and grid_kernels.usable(tuple(volume.shape[1:]), volume, taps):
        v = volume.detach().contiguous().numpy()
        work, out = np.empty_like(v), np.empty_like(v)
        grid_kernels.kernels().filter_volume(v, taps.detach().to(volume.dtype).numpy(), work, out)
        return torch.from_numpy(out)
    across = _filter_axis(volume, 1, taps)
    if across.numel() < FILTER_BLOCK_MIN_VALUES:
        return _filter_axis(_filter_axis(across, 2, taps), 3, taps)
    out = torch.empty_like(across)
    for start in range(0, across.shape[1], FILTER_BLOCK_SLICES):
        size = min(FILTER_BLOCK_SLICES, across.shape[1] - start)
        _filter_axis(_filter_axis(across.narrow(1, start, size), 2, taps), 3, taps, out=out.narrow(1, start, size))
    return out


class _Blur(torch.autograd.Function):
    """:func:`blur` with its adjoint: the zero-padded symmetric filter is self-adjoint, so the gradient is the same
    filter applied to the incoming gradient."""

    @staticmethod
    def forward(ctx, volume: torch.Tensor, taps: torch.Tensor) -> torch.Tensor:  # noqa: ANN001
        ctx.save_for_backward(taps)
        return _filter(volume.detach(), taps)

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> tuple[torch.Tensor, None]:  # noqa: ANN001
        (taps,) = ctx.saved_tensors
        return _filter(grad, taps), None


def blur(volume: torch.Tensor, sigma_voxels: float) -> torch.Tensor:
    """Separable Gaussian smoothing of (C, D, H, W) channels: :func:`gaussian_taps` along each axis, zero padding
    (mass near the border leaks out); differentiable (self-adjoint)."""
    if sigma_voxels <= 0:
        return volume
    return _Blur.apply(volume, gaussian_taps(sigma_voxels, volume.dtype, volume.device))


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
        the identity, folds of ``u`` or not), keeping each point's iterate of smallest residual; a point stops
        once that residual is below :data:`~RobotSlicer.Logic.transforms.INVERSE_TOL_MM`, every point after 20
        rounds (the map acts point by point: the iterates of one point do not depend on the others)."""
        if self.inverse is None:
            return super()._invert(points)
        from .base import INVERSE_TOL_MM

        start = self._approximate_inverse(points)
        x, best = start.clone(), start.clone()
        best_residual = torch.full((points.shape[0],), math.inf, dtype=points.dtype, device=points.device)
        active = torch.arange(points.shape[0], device=points.device)  # the points still iterated, rows of x
        for _ in range(20):
            image = self._apply(x)
            residual = (image - points[active]).norm(dim=1)
            better = residual < best_residual[active]
            best[active[better]], best_residual[active[better]] = x[better], residual[better]
            going = best_residual[active] >= INVERSE_TOL_MM
            if not bool(going.any()):
                break
            x = (x + start[active] - self._approximate_inverse(image))[going]
            active = active[going]
        return best

    def parameters(self) -> dict:
        return {"type": "displacement grid (trilinear)",
                "start": None if self.start is None else self.start.parameters(),
                "grid": {"origin_mm": [float(v) for v in self.grid.origin], "spacing_mm": self.grid.spacing,
                         "size": list(self.grid.shape), "coordinate_system": "LPS"},
                "max_displacement_mm": float(self.displacement.norm(dim=0).max())}
