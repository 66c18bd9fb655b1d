"""The written-out optimisers (Logic.optim) against torch.optim's: same iterates from the same start."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
import torch

from RobotSlicer.Logic.optim import Adam, lbfgs


def _rosenbrock(x: torch.Tensor) -> torch.Tensor:
    v = x.reshape(-1)
    return (100.0 * (v[1:] - v[:-1] ** 2) ** 2 + (1.0 - v[:-1]) ** 2).sum()


def _quartic_fit(x: torch.Tensor) -> torch.Tensor:
    """A least-squares fit through a smooth nonlinearity, like a momentum fit's data term plus a quadratic prior."""
    rng = np.random.default_rng(0)
    a = torch.as_tensor(rng.normal(size=(40, x.numel())), dtype=x.dtype)
    b = torch.as_tensor(rng.normal(size=40), dtype=x.dtype)
    return ((torch.tanh(a @ x.reshape(-1)) - 0.5 * b) ** 2).sum() + 0.01 * (x ** 2).sum()


@pytest.mark.parametrize("function, start, iterations", [
    (_rosenbrock, [-1.2, 1.0, -0.5, 0.8], 10), (_rosenbrock, [-1.2, 1.0, -0.5, 0.8], 60),
    (_quartic_fit, np.linspace(-1, 1, 30).tolist(), 10), (_quartic_fit, np.linspace(-1, 1, 30).tolist(), 40)])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_lbfgs_follows_torch_lbfgs_with_strong_wolfe(function, start, iterations, dtype):
    """float64: the same iterates to 1e-9; float32: the same to 1e-4 over 10 iterations (its scalars are float32
    in torch, float64 here), the same loss to 1e-3 over longer runs, where those roundings steer the line searches
    apart on a non-convex fit."""
    tolerance = {torch.float64: 1e-9, torch.float32: 1e-4}[dtype]
    mine = torch.tensor(start, dtype=dtype, requires_grad=True)
    final = lbfgs(function, mine, iterations=iterations, tolerance_grad=1e-9, tolerance_change=1e-12)
    theirs = torch.tensor(start, dtype=dtype, requires_grad=True)
    solver = torch.optim.LBFGS([theirs], lr=1.0, max_iter=iterations, line_search_fn="strong_wolfe",
                               tolerance_grad=1e-9, tolerance_change=1e-12)

    def closure() -> torch.Tensor:
        solver.zero_grad()
        loss = function(theirs)
        loss.backward()
        return loss

    solver.step(closure)
    assert float(function(theirs.detach())) < float(function(torch.tensor(start, dtype=dtype)))
    if dtype == torch.float32 and iterations > 10:
        assert final == pytest.approx(float(function(theirs.detach())), rel=1e-3)
    else:
        torch.testing.assert_close(mine.detach(), theirs.detach(), rtol=tolerance, atol=tolerance)
    assert final == pytest.approx(float(function(mine.detach())), rel=1e-6)
    assert mine.grad is None


def test_lbfgs_stops_at_once_on_a_stationary_start():
    x = torch.zeros(3, requires_grad=True)
    assert lbfgs(lambda v: (v ** 2).sum(), x, iterations=10) == 0.0
    assert x.detach().abs().max() == 0.0


def test_adam_follows_torch_adam_bit_for_bit():
    rng = np.random.default_rng(1)
    start = torch.as_tensor(rng.normal(size=20))
    mine, theirs = start.clone().requires_grad_(True), start.clone().requires_grad_(True)
    ours, reference = Adam(mine, lr=0.05), torch.optim.Adam([theirs], lr=0.05)
    for _ in range(25):
        for x in (mine, theirs):
            x.grad = None
            _quartic_fit(x).backward()
        ours.step()
        reference.step()
    assert torch.equal(mine.detach(), theirs.detach())


def test_the_optimisers_do_not_import_torchs_compiler_stack():
    code = ("import sys, torch; from RobotSlicer.Logic.optim import Adam, lbfgs; "
            "x = torch.ones(3, requires_grad=True); lbfgs(lambda v: (v ** 2).sum(), x, iterations=5); Adam(x, 0.1); "
            "print('torch._dynamo' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    assert out == "False"
