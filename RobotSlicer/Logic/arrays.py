"""Array conversion and input validation shared by the whole library.

Every public function of :mod:`RobotSlicer.Logic` accepts numpy arrays or torch tensors. The helpers here turn them
into torch tensors on one device and dtype, and reject bad input with a ``ValueError`` that names the argument.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import Any, TypeVar

import numpy as np
import torch

from .errors import InputError

ArrayLike = np.ndarray | torch.Tensor
T = TypeVar("T")
R = TypeVar("R")


def default_device() -> torch.device:
    """CUDA when present, CPU otherwise: the same code path runs on both."""
    return torch.device("cuda") if torch.cuda.is_available() else torch.device("cpu")


def resolve_device(name: str = "auto") -> torch.device:
    """The torch device of a ``device`` option: ``"auto"`` (:func:`default_device`), ``"cpu"``, ``"cuda"`` or
    ``"cuda:N"`` (refused when torch sees no such GPU)."""
    if name == "auto":
        return default_device()
    try:
        device = torch.device(name)
    except (RuntimeError, TypeError):
        raise InputError(f"device: expected 'auto', 'cpu' or 'cuda[:N]', got {name!r}") from None
    if device.type == "cuda" and not (torch.cuda.is_available() and (device.index or 0) < torch.cuda.device_count()):
        raise InputError(f"device: {name} requested but torch sees no such GPU; use 'cpu' or 'auto'")
    if device.type not in ("cpu", "cuda"):
        raise InputError(f"device: expected 'auto', 'cpu' or 'cuda[:N]', got {name!r}")
    return device


def reference_tensor(x: Any, device: str | torch.device | None = None) -> tuple[torch.device, torch.dtype]:
    """The device and floating dtype that a computation led by ``x`` runs in.

    A torch tensor keeps its device; a numpy array goes to ``device`` (default: :func:`default_device`). float64
    input stays float64 (reference checks); everything else computes in float32 (the hot paths).
    """
    if isinstance(x, torch.Tensor):
        dev = x.device if device is None else torch.device(device)
        dtype = x.dtype if x.dtype in (torch.float32, torch.float64) else torch.float32
    else:
        dev = default_device() if device is None else torch.device(device)
        dtype = torch.float64 if np.asarray(x).dtype == np.float64 else torch.float32
    return dev, dtype


def as_tensor(x: Any, name: str, device: torch.device, dtype: torch.dtype) -> torch.Tensor:
    """Convert ``x`` to a tensor on ``device``/``dtype``, keeping autograd history of torch input."""
    if isinstance(x, torch.Tensor):
        return x.to(device=device, dtype=dtype)
    try:
        arr = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{name}: cannot be read as a numeric array ({exc})") from None
    return torch.as_tensor(arr, device=device, dtype=dtype)


def check_points(x: torch.Tensor, name: str, dim: int | None = None) -> torch.Tensor:
    """Check an (N, D) cloud: two dimensions, at least one point, finite values, optional fixed D."""
    if x.ndim != 2:
        raise InputError(f"{name}: expected an (N, D) array of points, got shape {tuple(x.shape)}")
    if x.shape[0] == 0:
        raise InputError(f"{name}: the point cloud is empty")
    if dim is not None and x.shape[1] != dim:
        raise InputError(f"{name}: expected {dim} columns, got {x.shape[1]}")
    if not bool(torch.isfinite(x).all()):
        bad = int((~torch.isfinite(x)).any(dim=1).sum())
        raise InputError(f"{name}: {bad} point(s) have NaN or infinite coordinates")
    return x


def check_weights(w: torch.Tensor, name: str, n: int) -> torch.Tensor:
    """Check an (N,) vector of non-negative, finite weights with positive total mass."""
    if w.ndim != 1 or w.shape[0] != n:
        raise InputError(f"{name}: expected {n} weights (one per point), got shape {tuple(w.shape)}")
    if not bool(torch.isfinite(w).all()):
        raise InputError(f"{name}: weights must be finite")
    if bool((w < 0).any()):
        raise InputError(f"{name}: weights must be non-negative ({int((w < 0).sum())} negative)")
    if float(w.sum()) <= 0:
        raise InputError(f"{name}: the total mass is zero")
    return w


def check_positive(value: float, name: str) -> float:
    """Check a strictly positive, finite scalar such as ``blur`` or ``reach`` (mm)."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise InputError(f"{name}: expected a positive number, got {value!r}") from None
    if not np.isfinite(v) or v <= 0:
        raise InputError(f"{name}: must be a positive finite number, got {value!r}")
    return v


def check_non_negative(value: float, name: str) -> float:
    """Check a finite scalar >= 0 such as a displacement magnitude (mm) or a noise level."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise InputError(f"{name}: expected a non-negative number, got {value!r}") from None
    if not np.isfinite(v) or v < 0:
        raise InputError(f"{name}: must be a finite, non-negative number, got {value!r}")
    return v


def like_input(t: torch.Tensor, reference: Any) -> ArrayLike:
    """Return ``t`` as a tensor if ``reference`` was one, else as a numpy array."""
    if isinstance(reference, torch.Tensor):
        return t
    return t.detach().cpu().numpy()


def parallel_map(fn: Callable[[T], R], items: Sequence[T]) -> list[R]:
    """``[fn(x) for x in items]``, on ``torch.get_num_threads()`` threads when that is more than one, for independent
    items whose work releases the GIL (scipy's KD-tree builds and queries, numpy's loops over large arrays)."""
    workers = min(torch.get_num_threads(), len(items))
    if workers <= 1:
        return [fn(x) for x in items]
    with ThreadPoolExecutor(workers) as pool:
        return list(pool.map(fn, items))
