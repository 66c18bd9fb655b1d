r"""The D-RobOT prediction network ``Pred : (x_i, y_j) -> theta`` (paper Sec. 3.2, Suppl. deep deformation), pure torch.

A small multiscale point network in the spirit of the paper's modified PointPWC-Net, sized for a CPU:

1. **Pyramid.** Each cloud (``N_0`` points, mm, LPS) is decimated by farthest point sampling into nested levels of
   ``levels = (N_0, N_1, N_2, N_3)`` points (:func:`pyramid`); level 0 is the input sample, level 1 the ``C = N_1``
   **control points** of the spline / LDDMM models.
2. **Feature pyramids** (shared weights for both clouds). Input features per point: the position relative to a
   common centre ``(x - o) / s`` (``s = scale_mm``) and the log-radius ``log(r_i / median r)``. Level ``l`` gathers,
   for each of its points ``p``, its ``k_feature`` nearest points ``p_j`` of level ``l - 1`` (level 0: of itself)
   and max-pools a point-wise MLP of ``[f_j, (p_j - p) / h_l]`` (:class:`SetConv`, a PointConv without its weight
   net); ``h_l`` is the mean neighbour distance at that level, so the layers see the same offsets whatever
   ``N_0``.
3. **Coarse-to-fine blocks** from level 3 to level 0 (:class:`FlowBlock`): the coarser flow is upsampled to the
   level's moving points by inverse-distance weighting of their ``k_up`` nearest coarser points; the moving points
   are **warped** by it; a **cost volume** relates each warped point ``x'_i`` to its ``k_cost`` nearest fixed points
   ``y_j`` of the same level: edge features ``e_ij = [f_i, g_j, (y_j - x'_i) / h_l]`` give attention weights
   ``a_ij = softmax_j(MLP_a(e_ij))``, a cost vector ``sum_j a_ij MLP_c(e_ij)`` and a soft correspondence offset
   ``sum_j a_ij (y_j - x'_i)`` (mm); a **flow head** (MLP, a neighbourhood max-pool over the moving level, MLP)
   predicts the residual flow: ``flow_l = flow_up + g_l offset + Delta_l`` (mm) with a learnt gate ``g_l``
   (initially 0.25) and ``Delta_l`` the head's output (initially 0). At level 1 a parallel **parameter head**
   on the same hidden features predicts ``theta = Delta c`` (mm), the displacements of the control points.
4. **Deformation models** (Suppl. ``Morph``), evaluated at the level-0 moving points:

   - ``raw``: the level-0 flow ``x_i + Delta x_i`` itself;
   - ``spline``: the Nadaraya--Watson spline of Eq. ``spline`` on the control points, with the lung multi-Gaussian
     kernel ``k`` (sigma 3, 6, 9 mm; weights 0.2, 0.3, 0.5)::

         Morph(Delta c, x) = x + sum_l k(x, c_l) Delta c_l / sum_l k(x, c_l)

     (the library's :class:`~RobotSlicer.Logic.transforms.SplineTransform` with unit weights; normalised, so that the
     field does not depend on the local density of control points);
   - ``lddmm``: see :mod:`.inference` (the spline's displacements at the level-0 points are projected on a geodesic
     of the same kernel and control points).

The flows at levels 1..3 are raw displacements, used only by the multiscale loss (Eq. ``training_loss``).

Invariants: every length in and out is mm; the network is translation invariant up to its centre input; in eval
mode (``model.eval()``) a forward pass is deterministic (no dropout, no batch statistics; the farthest point sampling
starts at point 0).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np
import torch
from torch import nn

from ..errors import InputError
from ..kernels import LUNG_KERNEL, MultiGaussianKernel

#: Displacements enter and leave the heads in units of this many mm (keeps activations of order 1).
FLOW_UNIT_MM = 10.0
#: Rows of the query block of :func:`knn` (bounds the memory of one distance block to BLOCK x M floats).
KNN_BLOCK = 4096


@dataclass(frozen=True)
class NetworkConfig:
    """Architecture of :class:`DrobotNet`; stored with the weights and checked when they are loaded.

    ``levels``: points per pyramid level, finest first (level 1 holds the control points); ``channels``: feature
    channels per level; ``k_feature``, ``k_cost``, ``k_up``: neighbourhood sizes of the feature layers, the cost
    volume and the flow upsampling; ``hidden``: width of the flow heads; ``scale_mm``: the position unit of the input
    features; ``kernel_sigmas`` / ``kernel_weights``: the spline kernel (mm).
    """

    levels: tuple[int, ...] = (4096, 1024, 256, 64)
    channels: tuple[int, ...] = (16, 32, 48, 64)
    k_feature: int = 16
    k_cost: int = 16
    k_up: int = 3
    hidden: int = 64
    scale_mm: float = 100.0
    kernel_sigmas: tuple[float, ...] = LUNG_KERNEL.sigmas
    kernel_weights: tuple[float, ...] = LUNG_KERNEL.weights

    def __post_init__(self) -> None:
        if len(self.levels) < 2 or len(self.levels) != len(self.channels):
            raise InputError(f"levels, channels: expected as many levels as channel counts, at least 2 (got "
                             f"{self.levels}, {self.channels})")
        if any(int(b) >= int(a) for a, b in zip(self.levels, self.levels[1:], strict=False)) or min(self.levels) < 4:
            raise InputError(f"levels: expected strictly decreasing point counts >= 4, got {self.levels}")
        for name in ("k_feature", "k_cost", "k_up", "hidden"):
            if int(getattr(self, name)) < 1:
                raise InputError(f"{name}: must be >= 1, got {getattr(self, name)}")

    @property
    def n_points(self) -> int:
        """Points per cloud the network reads (``levels[0]``)."""
        return int(self.levels[0])

    @property
    def n_control(self) -> int:
        """Control points of the spline and LDDMM models (``levels[1]``)."""
        return int(self.levels[1])

    @property
    def kernel(self) -> MultiGaussianKernel:
        return MultiGaussianKernel(self.kernel_sigmas, self.kernel_weights)

    def to_dict(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}

    @classmethod
    def from_dict(cls, data: dict) -> NetworkConfig:
        names = {f for f in cls.__dataclass_fields__}
        unknown = set(data) - names
        if unknown:
            raise InputError(f"network config: unknown fields {sorted(unknown)}")
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in data.items()})


#: The configuration trained on this project's 2-core CPU (4,096 points, 1,024 control points).
CPU_CONFIG = NetworkConfig()
#: The paper's lung configuration (60k points, 8,192 control points), for a GPU.
GPU_CONFIG = NetworkConfig(levels=(60_000, 8192, 2048, 512), channels=(32, 64, 96, 128), hidden=128)
CONFIGS = {"cpu": CPU_CONFIG, "gpu": GPU_CONFIG}


# ------------------------------------------------------------------------------------------------ point ops
def knn(query: torch.Tensor, ref: torch.Tensor, k: int) -> torch.Tensor:
    """Indices (Q, k) of the ``k`` nearest ``ref`` points of each ``query`` point (Euclidean), nearest first.

    Not differentiable (indices). On the CPU: scipy's cKDTree; elsewhere: distance blocks of :data:`KNN_BLOCK`
    query rows and ``topk``.
    """
    k = min(int(k), ref.shape[0])
    if query.device.type == "cpu":
        from scipy.spatial import cKDTree

        q = query.detach().double().numpy()
        _, idx = cKDTree(ref.detach().double().numpy()).query(q, k=k)
        idx = idx.reshape(q.shape[0], k)
        return torch.as_tensor(idx, dtype=torch.long)
    out = []
    for s in range(0, query.shape[0], KNN_BLOCK):
        d2 = torch.cdist(query[s:s + KNN_BLOCK].detach(), ref.detach())
        out.append(d2.topk(k, dim=1, largest=False).indices)
    return torch.cat(out)


def farthest_point_sampling(points: torch.Tensor, k: int) -> torch.Tensor:
    """Indices (k,) of ``k`` of the (N, 3) ``points``: point 0 first, then each next the farthest from those
    picked (deterministic). O(N k) time, O(N) memory; numpy on the CPU, torch elsewhere."""
    n = points.shape[0]
    k = min(int(k), n)
    if points.device.type == "cpu":
        pts = points.detach().double().numpy()
        picked_np = np.empty(k, dtype=np.int64)
        picked_np[0] = 0
        d2 = ((pts - pts[0]) ** 2).sum(1)
        for i in range(1, k):
            j = int(d2.argmax())
            picked_np[i] = j
            np.minimum(d2, ((pts - pts[j]) ** 2).sum(1), out=d2)
        return torch.as_tensor(picked_np)
    pts_t = points.detach()
    picked = torch.empty(k, dtype=torch.long, device=points.device)
    picked[0] = 0
    d2t = ((pts_t - pts_t[0]) ** 2).sum(1)
    for i in range(1, k):
        j = torch.argmax(d2t)
        picked[i] = j
        d2t = torch.minimum(d2t, ((pts_t - pts_t[j]) ** 2).sum(1))
    return picked


def pyramid(points: torch.Tensor, levels: tuple[int, ...]) -> list[torch.Tensor]:
    """Indices into ``points`` of each level: level 0 all points (which must number ``levels[0]``), level l + 1 a
    farthest point sampling of level l (nested levels)."""
    if points.shape[0] != levels[0]:
        raise InputError(f"points: the network reads exactly {levels[0]} points per cloud, got {points.shape[0]}")
    index = [torch.arange(points.shape[0], device=points.device)]
    for n in levels[1:]:
        prev = index[-1]
        index.append(prev[farthest_point_sampling(points[prev], n)])
    return index


def gather(values: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """``values[index]`` for (N, C) values and (Q, k) indices: (Q, k, C)."""
    return values[index.reshape(-1)].reshape(*index.shape, values.shape[-1])


def neighbour_scale(query: torch.Tensor, ref: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """Mean distance from the query points to their gathered neighbours (a scalar, mm; not differentiated)."""
    with torch.no_grad():
        d = (gather(ref, index) - query[:, None]).norm(dim=-1)
        return d.mean().clamp_min(1e-6)


def idw_upsample(fine: torch.Tensor, coarse: torch.Tensor, values: torch.Tensor, k: int) -> torch.Tensor:
    """Inverse-distance weighted interpolation of ``values`` (M, C) at the ``coarse`` points onto ``fine``,
    from the ``k`` nearest coarse points: ``sum_j values_j / d_j / sum_j 1 / d_j``."""
    idx = knn(fine, coarse, k)
    d = (gather(coarse, idx) - fine[:, None]).norm(dim=-1).clamp_min(1e-6)
    w = 1.0 / d
    w = w / w.sum(1, keepdim=True)
    return (w[..., None] * gather(values, idx)).sum(1)


def mlp(sizes: list[int]) -> nn.Sequential:
    """Point-wise MLP with LeakyReLU(0.1) after every layer."""
    layers: list[nn.Module] = []
    for a, b in zip(sizes, sizes[1:], strict=False):
        layers += [nn.Linear(a, b), nn.LeakyReLU(0.1)]
    return nn.Sequential(*layers)


# ------------------------------------------------------------------------------------------------- layers
class SetConv(nn.Module):
    """``f'(p) = max_j MLP([f_j, (p_j - p) / h])`` over the ``k`` nearest reference points ``p_j`` of ``p``."""

    def __init__(self, c_in: int, c_out: int, k: int) -> None:
        super().__init__()
        self.k = k
        self.net = mlp([c_in + 3, c_out, c_out])

    def forward(self, query: torch.Tensor, ref: torch.Tensor, feats: torch.Tensor) -> torch.Tensor:
        idx = knn(query, ref, self.k)
        h = neighbour_scale(query, ref, idx)
        edge = torch.cat([gather(feats, idx), (gather(ref, idx) - query[:, None]) / h], dim=-1)
        return self.net(edge).amax(dim=1)


class CostVolume(nn.Module):
    """Cost vector and soft correspondence offset (mm) of each warped moving point against its ``k`` nearest fixed
    points (module docstring, step 3). The attention logits are ``MLP_a(e_ij) - tau |y_j - x'_i|^2 / (2 h^2)``
    with a learnt ``tau`` (initially 1): at initialisation the offset is a Gaussian soft nearest-neighbour
    displacement at the level's scale ``h``."""

    def __init__(self, c: int, c_out: int, k: int) -> None:
        super().__init__()
        self.k = k
        self.value = mlp([2 * c + 3, c_out, c_out])
        self.score = nn.Sequential(mlp([2 * c + 3, c_out]), nn.Linear(c_out, 1))
        self.tau = nn.Parameter(torch.ones(()))

    def forward(self, x: torch.Tensor, fx: torch.Tensor, y: torch.Tensor, fy: torch.Tensor
                ) -> tuple[torch.Tensor, torch.Tensor]:
        idx = knn(x, y, self.k)
        offset = gather(y, idx) - x[:, None]
        h = offset.detach().norm(dim=-1).mean().clamp_min(1e-6)
        rel = offset / h
        edge = torch.cat([fx[:, None].expand(-1, idx.shape[1], -1), gather(fy, idx), rel], dim=-1)
        logits = self.score(edge) - self.tau * (rel ** 2).sum(-1, keepdim=True) / 2.0
        a = torch.softmax(logits, dim=1)
        return (a * self.value(edge)).sum(1), (a * offset).sum(1)


class FlowBlock(nn.Module):
    """One coarse-to-fine block: cost volume on the warped moving points, flow head (and, at the control level, the
    parameter head). Returns the level's flow (mm), the hidden features and the parameter (mm) or None."""

    def __init__(self, c: int, c_up: int, hidden: int, k_cost: int, k_feature: int, parameter_head: bool) -> None:
        super().__init__()
        self.cost = CostVolume(c, hidden, k_cost)
        self.pre = mlp([c + hidden + 3 + 3 + c_up, hidden, hidden])
        self.smooth = SetConv(hidden, hidden, k_feature)
        self.post = mlp([2 * hidden, hidden])
        self.flow = nn.Linear(hidden, 3)
        self.parameter = nn.Linear(hidden, 3) if parameter_head else None
        self.gate = nn.Parameter(torch.full((), 0.25))
        for head in (self.flow, self.parameter):
            if head is not None:
                nn.init.zeros_(head.weight)
                nn.init.zeros_(head.bias)

    def forward(self, x: torch.Tensor, fx: torch.Tensor, y: torch.Tensor, fy: torch.Tensor, flow_up: torch.Tensor,
                feat_up: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        warped = x + flow_up
        cost, offset = self.cost(warped, fx, y, fy)
        h = self.pre(torch.cat([fx, cost, offset / FLOW_UNIT_MM, flow_up / FLOW_UNIT_MM, feat_up], dim=1))
        h = self.post(torch.cat([h, self.smooth(x, x, h)], dim=1))
        base = flow_up + self.gate * offset
        flow = base + FLOW_UNIT_MM * self.flow(h)
        theta = None if self.parameter is None else base + FLOW_UNIT_MM * self.parameter(h)
        return flow, h, theta


@dataclass
class Prediction:
    """Outputs of one forward pass (mm, in the network's input frame).

    ``index``: the moving pyramid (indices into the level-0 moving points, finest first); ``flows``: the raw flow of
    each level's moving points (``flows[0]`` the ``raw`` model's displacements); ``control``: the (C, 3) control
    points; ``theta``: their displacements (the ``spline`` model's parameters); ``spline``: the spline displacement
    at the level-0 moving points.
    """

    index: list[torch.Tensor]
    flows: list[torch.Tensor]
    control: torch.Tensor
    theta: torch.Tensor
    spline: torch.Tensor
    extras: dict = field(default_factory=dict)


class DrobotNet(nn.Module):
    """The prediction network of the module docstring for one :class:`NetworkConfig`."""

    def __init__(self, config: NetworkConfig = CPU_CONFIG) -> None:
        super().__init__()
        self.config = config
        ch = config.channels
        self.encoders = nn.ModuleList(
            [SetConv(4, ch[0], config.k_feature)] + [SetConv(ch[i - 1], ch[i], config.k_feature)
                                                      for i in range(1, len(ch))])
        blocks = []
        for level in range(len(ch)):
            c_up = 0 if level == len(ch) - 1 else config.hidden
            blocks.append(FlowBlock(ch[level], c_up, config.hidden, config.k_cost, config.k_feature,
                                    parameter_head=level == 1))
        self.blocks = nn.ModuleList(blocks)

    def features(self, points: torch.Tensor, radius: torch.Tensor, centre: torch.Tensor, index: list[torch.Tensor]
                 ) -> list[torch.Tensor]:
        """The feature pyramid of one cloud (level-0 ``points`` (N, 3) mm, ``radius`` (N,) mm)."""
        r = radius.clamp_min(1e-3)
        inputs = torch.cat([(points - centre) / self.config.scale_mm, torch.log(r / r.median())[:, None]], dim=1)
        feats = [self.encoders[0](points, points, inputs)]
        for level in range(1, len(index)):
            sub = index[level]
            prev = points[index[level - 1]]
            # level l's points are a subset of level l-1's: gather from there
            feats.append(self.encoders[level](points[sub], prev, feats[-1]))
        return feats

    def forward(self, x: torch.Tensor, rx: torch.Tensor, y: torch.Tensor, ry: torch.Tensor) -> Prediction:
        """Predict from the (pre-aligned) moving points ``x`` (N_0, 3) with radii ``rx`` and the fixed points ``y``
        with ``ry`` (mm). Both clouds must hold exactly ``levels[0]`` points (see :func:`.inference.sample_cloud`)."""
        cfg = self.config
        for name, pts, rad in (("moving", x, rx), ("fixed", y, ry)):
            if pts.ndim != 2 or pts.shape[1] != 3 or rad.shape != (pts.shape[0],):
                raise InputError(f"{name}: expected (N, 3) points and (N,) radii, got {tuple(pts.shape)} and "
                                 f"{tuple(rad.shape)}")
        centre = x.detach().mean(0)
        ix, iy = pyramid(x, cfg.levels), pyramid(y, cfg.levels)
        fx = self.features(x, rx, centre, ix)
        fy = self.features(y, ry, centre, iy)
        n_levels = len(cfg.levels)
        flows: list[torch.Tensor] = [x.new_zeros(0)] * n_levels
        theta: torch.Tensor | None = None
        flow_up = feat_up = None
        for level in reversed(range(n_levels)):
            xl, yl = x[ix[level]], y[iy[level]]
            if level == n_levels - 1:
                flow_up = xl.new_zeros(xl.shape)
                feat_up = xl.new_zeros((xl.shape[0], 0))
            else:
                coarse = x[ix[level + 1]]
                up = idw_upsample(xl, coarse, torch.cat([flows[level + 1], feat_up], dim=1), cfg.k_up)
                flow_up, feat_up = up[:, :3], up[:, 3:]
            flow, feat_up, th = self.blocks[level](xl, fx[level], yl, fy[level], flow_up, feat_up)
            flows[level] = flow
            if th is not None:
                theta = th
        assert theta is not None
        control = x[ix[1]]
        spline = spline_displacement(x, control, theta, cfg.kernel)
        return Prediction(ix, flows, control, theta, spline)


def spline_displacement(points: torch.Tensor, control: torch.Tensor, theta: torch.Tensor,
                        kernel: MultiGaussianKernel) -> torch.Tensor:
    """``sum_l k(x, c_l) theta_l / sum_l k(x, c_l)`` at (N, 3) points (mm); differentiable (torch backend)."""
    values = torch.cat([theta, torch.ones_like(theta[:, :1])], dim=1)
    sums = kernel.weighted_sum(points, control, values, backend="torch")
    return sums[:, :3] / sums[:, 3:].clamp_min(torch.finfo(points.dtype).tiny * 1e3)


def count_parameters(model: nn.Module) -> int:
    return int(sum(p.numel() for p in model.parameters()))
