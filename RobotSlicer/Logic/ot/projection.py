"""Nearest-neighbour projection: the closest-point matching that RobOT replaces (paper Sec. 2.2, Suppl. robot_vs_nn).

Same interface as :func:`RobotSlicer.Logic.ot.matching.robot_matching`: ``v_i = y_{j*(i)} - x_i`` with
``j*(i) = argmin_j |p_i - q_j|`` (features default to positions), and confidence ``w_i = alpha_i``.
"""

from __future__ import annotations

from typing import Any

import torch

from ..arrays import as_tensor, check_points, check_weights, like_input, reference_tensor
from ..errors import InputError


def nearest_neighbour_indices(p: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
    """``argmin_j |p_i - q_j|`` for every i (scipy cKDTree, any feature dimension), int64 on ``p``'s device."""
    from scipy.spatial import cKDTree

    _, idx = cKDTree(q.detach().cpu().double().numpy()).query(p.detach().cpu().double().numpy())
    return torch.as_tensor(idx, dtype=torch.int64, device=p.device)


def nearest_neighbour_matching(x: Any, y: Any, *, alpha: Any = None, p: Any = None, q: Any = None):
    """Closest-point matching ``(v, w)`` from moving ``x`` (N, 3) to fixed ``y`` (M, 3), mm.

    Returns numpy for numpy input, torch (differentiable in ``x`` and ``y``) for torch input.
    """
    device, dtype = reference_tensor(x)
    xt = check_points(as_tensor(x, "x", device, dtype), "x", dim=3)
    yt = check_points(as_tensor(y, "y", device, dtype), "y", dim=3)
    if (p is None) != (q is None):
        raise InputError("p, q: give features for both shapes or for neither")
    pt = xt if p is None else check_points(as_tensor(p, "p", device, dtype), "p")
    qt = yt if q is None else check_points(as_tensor(q, "q", device, dtype), "q", dim=pt.shape[1])
    if pt.shape[0] != xt.shape[0] or qt.shape[0] != yt.shape[0]:
        raise InputError("p, q: need one feature vector per point")
    n = xt.shape[0]
    wt = torch.full((n,), 1.0 / n, dtype=dtype, device=device) if alpha is None else check_weights(
        as_tensor(alpha, "alpha", device, dtype), "alpha", n
    )
    idx = nearest_neighbour_indices(pt, qt)
    return like_input(yt[idx] - xt, x), like_input(wt, x)
