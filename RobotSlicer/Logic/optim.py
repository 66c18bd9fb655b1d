r"""First-order optimisers on one tensor: Adam and L-BFGS, written out.

Constructing a ``torch.optim`` optimiser imports torch's compiler stack (``torch._dynamo``: about 3 s, once per
process), seconds of start-up in a command-line run for fits that take seconds; these are the same algorithms with
``torch.optim``'s defaults and their operations in the same order, so their iterates are those of
``torch.optim.Adam`` and of ``torch.optim.LBFGS(line_search_fn="strong_wolfe")`` (``tests/test_optim.py``).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch


class Adam:
    r"""Adam (Kingma and Ba, ICLR 2015) on one tensor with ``torch.optim.Adam``'s defaults, the same operations in
    the same order (its results bit for bit)::

        m <- b1 m + (1 - b1) g,   s <- b2 s + (1 - b2) g^2,
        theta <- theta - lr / (1 - b1^t) * m / (sqrt(s) / sqrt(1 - b2^t) + eps)

    with ``b1, b2 = 0.9, 0.999``, ``eps = 1e-8`` and ``t`` the step count."""

    def __init__(self, param: torch.Tensor, lr: float, betas: tuple[float, float] = (0.9, 0.999),
                 eps: float = 1e-8) -> None:
        self.param, self.lr, self.betas, self.eps = param, float(lr), betas, float(eps)
        self.mean = torch.zeros_like(param)
        self.square = torch.zeros_like(param)
        self.steps = 0

    @torch.no_grad()
    def step(self) -> None:
        """One update from ``param.grad``."""
        b1, b2 = self.betas
        grad = self.param.grad
        self.steps += 1
        self.mean.lerp_(grad, 1.0 - b1)
        self.square.mul_(b2).addcmul_(grad, grad, value=1.0 - b2)
        denominator = (self.square.sqrt() / math.sqrt(1.0 - b2 ** self.steps)).add_(self.eps)
        self.param.addcdiv_(self.mean, denominator, value=-self.lr / (1.0 - b1 ** self.steps))


def _cubic_minimum(t1: float, f1: float, g1: float, t2: float, f2: float, g2: float,
                   bounds: tuple[float, float] | None = None) -> float:
    """The minimiser of the cubic through ``(t, f, f')`` at two points, clamped to ``bounds`` (default: between the
    points); the middle of the bounds when the cubic has no minimum (Nocedal and Wright, Eq. 3.59)."""
    low, high = bounds if bounds is not None else (min(t1, t2), max(t1, t2))
    d1 = g1 + g2 - 3 * (f1 - f2) / (t1 - t2)
    square = d1 * d1 - g1 * g2
    if square < 0:
        return (low + high) / 2.0
    d2 = math.sqrt(square)
    if t1 <= t2:
        t = t2 - (t2 - t1) * ((g2 + d2 - d1) / (g2 - g1 + 2 * d2))
    else:
        t = t1 - (t1 - t2) * ((g1 + d2 - d1) / (g1 - g2 + 2 * d2))
    return min(max(t, low), high)


def _strong_wolfe(evaluate: Callable[[float], tuple[float, torch.Tensor]], t: float, d: torch.Tensor, f: float,
                  g: torch.Tensor, gtd: float, max_evaluations: int, c1: float = 1e-4, c2: float = 0.9,
                  tolerance_change: float = 1e-9) -> tuple[float, torch.Tensor, float, int]:
    """A step ``t`` along ``d`` that satisfies the strong Wolfe conditions ``f(t) <= f + c1 t g.d`` and
    ``|f'(t)| <= -c2 g.d``: bracketing from ``t`` (growing up to 10x by cubic extrapolation), then zooming by cubic
    interpolation with safeguards (Nocedal and Wright, Alg. 3.5 and 3.6). ``evaluate(t)``: the loss and gradient at
    the current point plus ``t d``, the gradient a new tensor (none is updated in place here, so none is copied).
    Returns ``(f(t), g(t), t, evaluations)``, at most ``max_evaluations``."""
    d_norm = float(d.abs().max())
    f_new, g_new = evaluate(t)
    evaluations, gtd_new = 1, float(g_new.dot(d))
    t_prev, f_prev, g_prev, gtd_prev = 0.0, f, g, gtd
    done = False
    bracket: list[float] = []
    values: list[float] = []
    grads: list[torch.Tensor] = []
    slopes: list[float] = []
    while evaluations - 1 < max_evaluations:
        if f_new > f + c1 * t * gtd or (evaluations > 2 and f_new >= f_prev):  # a minimum lies before t
            bracket, values, grads, slopes = [t_prev, t], [f_prev, f_new], [g_prev, g_new], [gtd_prev, gtd_new]
            break
        if abs(gtd_new) <= -c2 * gtd:  # t satisfies both conditions
            bracket, values, grads, done = [t], [f_new], [g_new], True
            break
        if gtd_new >= 0:  # the slope turned: a minimum lies between the last two steps
            bracket, values, grads, slopes = [t_prev, t], [f_prev, f_new], [g_prev, g_new], [gtd_prev, gtd_new]
            break
        step = _cubic_minimum(t_prev, f_prev, gtd_prev, t, f_new, gtd_new, bounds=(t + 0.01 * (t - t_prev), t * 10))
        t_prev, f_prev, g_prev, gtd_prev = t, f_new, g_new, gtd_new
        t = step
        f_new, g_new = evaluate(t)
        evaluations, gtd_new = evaluations + 1, float(g_new.dot(d))
    if evaluations - 1 == max_evaluations:
        bracket, values, grads = [0.0, t], [f, f_new], [g, g_new]
    low, high = (0, 1) if values[0] <= values[-1] else (1, 0)
    stalled = False
    while not done and evaluations - 1 < max_evaluations:
        if abs(bracket[1] - bracket[0]) * d_norm < tolerance_change:
            break
        t = _cubic_minimum(bracket[0], values[0], slopes[0], bracket[1], values[1], slopes[1])
        top, bottom = max(bracket), min(bracket)
        margin = 0.1 * (top - bottom)
        if min(top - t, t - bottom) < margin:  # too near an end: move inside, unless the last step was fine
            if stalled or t >= top or t <= bottom:
                t = top - margin if abs(t - top) < abs(t - bottom) else bottom + margin
                stalled = False
            else:
                stalled = True
        else:
            stalled = False
        f_new, g_new = evaluate(t)
        evaluations, gtd_new = evaluations + 1, float(g_new.dot(d))
        if f_new > f + c1 * t * gtd or f_new >= values[low]:
            bracket[high], values[high], grads[high], slopes[high] = t, f_new, g_new, gtd_new
            low, high = (0, 1) if values[0] <= values[1] else (1, 0)
            continue
        if abs(gtd_new) <= -c2 * gtd:
            done = True
        elif gtd_new * (bracket[high] - bracket[low]) >= 0:
            bracket[high], values[high], grads[high], slopes[high] = (bracket[low], values[low], grads[low],
                                                                      slopes[low])
        bracket[low], values[low], grads[low], slopes[low] = t, f_new, g_new, gtd_new
    return values[low], grads[low], bracket[low], evaluations


def lbfgs(objective: Callable[[torch.Tensor], torch.Tensor], param: torch.Tensor, *, iterations: int,
          max_evaluations: int | None = None, tolerance_grad: float = 1e-7, tolerance_change: float = 1e-9,
          history: int = 100, lr: float = 1.0) -> float:
    r"""Minimise ``objective(param)`` in place by L-BFGS with a strong-Wolfe line search (Nocedal and Wright,
    Alg. 7.4 and 3.5): at most ``iterations`` iterations and ``max_evaluations`` evaluations of the objective and
    its gradient (default ``iterations * 5 // 4``), the two-loop product of the last ``history`` curvature pairs
    ``(s, y)`` (a pair only when ``y.s > 1e-10``) with ``H_0 = (y.s / y.y) I``, the first step
    ``min(1, 1 / |g|_1) lr`` along ``-g``, then ``lr``; it stops when ``max |g| <= tolerance_grad``, or when the
    step or the change of the loss falls below ``tolerance_change``. The iterates of
    ``torch.optim.LBFGS(..., line_search_fn="strong_wolfe")`` with the same settings, up to the rounding of its
    scalars (float64 here, the parameter's type there). ``param`` ends at the last iterate; returns its loss."""
    max_evaluations = iterations * 5 // 4 if max_evaluations is None else int(max_evaluations)
    flat = param.data.view(-1)

    def evaluate_at(point: torch.Tensor) -> tuple[float, torch.Tensor]:
        with torch.no_grad():
            flat.copy_(point)
        param.grad = None
        with torch.enable_grad():
            loss = objective(param)
            loss.backward()
        return float(loss.detach()), param.grad.reshape(-1).clone()

    x = flat.clone()
    loss, grad = evaluate_at(x)
    evaluations = 1
    if float(grad.abs().max()) <= tolerance_grad:
        param.grad = None
        return loss
    steps: list[torch.Tensor] = []
    changes: list[torch.Tensor] = []
    inverse: list[float] = []
    scale = 1.0
    d = -grad
    t = 0.0
    previous_grad = grad
    for k in range(int(iterations)):
        if k > 0:
            y = grad - previous_grad
            s = d * t
            ys = float(y.dot(s))
            if ys > 1e-10:
                if len(steps) == history:
                    del steps[0], changes[0], inverse[0]
                changes.append(y)
                steps.append(s)
                inverse.append(1.0 / ys)
                scale = ys / float(y.dot(y))
            q = -grad
            alphas = [0.0] * len(steps)
            for i in range(len(steps) - 1, -1, -1):
                alphas[i] = float(steps[i].dot(q)) * inverse[i]
                q = q - alphas[i] * changes[i]
            d = q * scale
            for i in range(len(steps)):
                beta = float(changes[i].dot(d)) * inverse[i]
                d = d + (alphas[i] - beta) * steps[i]
        previous_grad, previous_loss = grad, loss
        t = min(1.0, 1.0 / float(grad.abs().sum())) * lr if k == 0 else lr
        gtd = float(grad.dot(d))
        if gtd > -tolerance_change:
            break

        def along(step: float, start: torch.Tensor = x, direction: torch.Tensor = d) -> tuple[float, torch.Tensor]:
            return evaluate_at(start + step * direction)

        loss, grad, t, used = _strong_wolfe(along, t, d, loss, grad, gtd, max_evaluations - evaluations)
        x = x + t * d
        evaluations += used
        if (k + 1 == iterations or evaluations >= max_evaluations or float(grad.abs().max()) <= tolerance_grad
                or float((d * t).abs().max()) <= tolerance_change or abs(loss - previous_loss) < tolerance_change):
            break
    with torch.no_grad():
        flat.copy_(x)
    param.grad = None
    return loss
