"""Gaussian and multi-Gaussian kernels (paper Suppl., lung experiments), with KeOps and torch backends.

The lung spline and LDDMM models of the paper use the multi-Gaussian kernel, with ``x, y`` in mm::

    k(x, y) = 0.2 exp(-|x-y|^2 / (2 * 3^2)) + 0.3 exp(-|x-y|^2 / (2 * 6^2)) + 0.5 exp(-|x-y|^2 / (2 * 9^2))
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch

from . import backends
from .arrays import check_positive


@dataclass(frozen=True)
class MultiGaussianKernel:
    """``k(x, y) = sum_s a_s exp(-|x - y|^2 / (2 sigma_s^2))``; ``sigmas`` in mm, ``weights`` a_s > 0."""

    sigmas: tuple[float, ...]
    weights: tuple[float, ...]

    def __init__(self, sigmas: Sequence[float], weights: Sequence[float] | None = None) -> None:
        sig = tuple(check_positive(s, "sigmas") for s in sigmas)
        if not sig:
            raise ValueError("sigmas: at least one kernel scale is needed")
        wts = tuple(1.0 / len(sig) for _ in sig) if weights is None else tuple(
            check_positive(a, "weights") for a in weights
        )
        if len(wts) != len(sig):
            raise ValueError(f"weights: expected {len(sig)} values (one per sigma), got {len(wts)}")
        object.__setattr__(self, "sigmas", sig)
        object.__setattr__(self, "weights", wts)

    def __call__(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """Dense kernel matrix ``k(x_i, y_j)``, shape (N, M): for small problems and tests."""
        d2 = ((x[:, None, :] - y[None, :, :]) ** 2).sum(-1)
        return sum(a * torch.exp(-d2 / (2 * s * s)) for s, a in zip(self.sigmas, self.weights, strict=True))

    def weighted_sum(self, x: torch.Tensor, c: torch.Tensor, values: torch.Tensor, backend: str = "auto"
                     ) -> torch.Tensor:
        """``sum_j k(x_i, c_j) values_j``: (N, 3), (M, 3), (M, K) -> (N, K), O(N + M) memory with KeOps."""
        name = backends.choose(x.shape[0] * c.shape[0], backend)
        return backends.gaussian_sum(x, c, values, self.sigmas, self.weights, name)

    def describe(self) -> dict:
        return {"type": "multi-gaussian", "sigmas_mm": list(self.sigmas), "weights": list(self.weights)}


def GaussianKernel(sigma: float) -> MultiGaussianKernel:  # noqa: N802 - reads as a kernel type
    """The Gaussian (RBF) kernel ``exp(-|x - y|^2 / (2 sigma^2))``."""
    return MultiGaussianKernel((sigma,), (1.0,))


#: The paper's lung spline / LDDMM kernel: sigma = 3, 6, 9 mm with weights 0.2, 0.3, 0.5.
LUNG_KERNEL = MultiGaussianKernel((3.0, 6.0, 9.0), (0.2, 0.3, 0.5))
