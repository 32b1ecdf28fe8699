"""Per-case optimiser state of one stage, on the cases' device, and the update after an iteration.

Both loops of :mod:`warpdrr.register.optimize` use :class:`CaseState`: the host loop, which renders
the cases still running, and the device loop, which renders a fixed set of cases (those running, and
some that have stopped) inside a CUDA graph. Everything here is therefore whole-batch tensor
arithmetic on fixed buffers, updated in place, with the cases that take no part in an iteration
masked out: no host synchronisation, no data-dependent shapes, the same result for a case whatever
its batch mates do.

The rules (the module docstring of :mod:`warpdrr.register.optimize` has them in words) are applied in
:meth:`CaseState.advance`, once per iteration, to the loss and gradient of the cases that ran.
"""

from __future__ import annotations

import torch

__all__ = ["CaseState"]

_ADAM_BETA2, _ADAM_EPS = 0.999, 1e-8


class CaseState:
    """The optimiser state of B cases in one stage.

    Args:
        x: (B, 6) optimiser parameters (3 rotation parameters in radians, translation in mm),
            updated in place across stages (the registration's buffer).
        non_finite: (B,) bool, the cases already stopped by a non-finite value (in an earlier stage);
            updated in place. The others start the stage active.
        stage: the :class:`warpdrr.register.Stage` whose settings apply.

    Attributes (all on ``x``'s device, updated in place):
        active: (B,) bool, the cases still iterating in this stage.
        iterations: (B,) int64, a stopped case's iteration count in this stage.
        history: (B, max_iters) float64 losses, NaN where a case did not run.
        k: (1,) int64, the stage's iteration about to run (every active case is at the same one).
        x_prev: (B, 6) the parameters before each case's last update.
        v, s, steps: SGD velocity (Adam's first moment), Adam's second moment, Adam's step count.
    """

    def __init__(self, x: torch.Tensor, non_finite: torch.Tensor, stage) -> None:
        B = x.shape[0]
        device, dtype = x.device, x.dtype
        self.x, self.non_finite = x, non_finite
        self.adam = stage.optimizer == "adam"
        self.momentum = float(stage.momentum)
        self.tol = float(stage.tol)
        self.window = int(stage.window)
        self.threshold = max(int(stage.min_iters), self.window)
        self.max_iters = int(stage.max_iters)
        lr = [stage.lr_rot] * 3 + [stage.lr_trans] * 3
        self.lr = torch.tensor(lr, dtype=dtype, device=device)
        self.active = ~non_finite
        self.iterations = torch.zeros(B, dtype=torch.int64, device=device)
        self.history = torch.full((B, self.max_iters), float("nan"), dtype=torch.float64, device=device)
        self.k = torch.zeros(1, dtype=torch.int64, device=device)
        self.x_prev = x.clone()
        self.v = torch.zeros_like(x)
        self.s = torch.zeros_like(x)
        self.steps = torch.zeros(B, dtype=dtype, device=device)
        self._offsets = torch.arange(1 - self.window, 1, dtype=torch.int64, device=device)  # k-w+1 .. k

    _BUFFERS = ("x", "non_finite", "active", "iterations", "history", "k", "x_prev", "v", "s", "steps")

    def snapshot(self) -> dict:
        """Copies of every buffer (see :meth:`restore`)."""
        return {name: getattr(self, name).clone() for name in self._BUFFERS}

    def restore(self, saved: dict) -> None:
        """Copy a :meth:`snapshot` back into the buffers (in place: captured graphs keep reading them)."""
        for name in self._BUFFERS:
            getattr(self, name).copy_(saved[name])

    def advance(self, loss: torch.Tensor, grad: torch.Tensor, ran: torch.Tensor, pose_ok: torch.Tensor,
                rows: torch.Tensor | None = None) -> None:
        """Apply iteration ``k``'s outcome and move to ``k + 1``.

        Args:
            loss: (b,) the loss of each case that ran (any value elsewhere).
            grad: (b, 6) d loss / d x of each case that ran (any value elsewhere).
            ran: (b,) bool, the active cases whose pose was finite and that were rendered.
            pose_ok: (b,) bool, False for an active case whose pose was not finite (in float32):
                it stops ("non_finite") with the parameters before its last update.
            rows: (b,) int64 indices of the cases these values are of, every active case among
                them (the others did not run); None when they are of all B cases.
        """
        B = self.x.shape[0]
        if rows is not None:
            loss = loss.new_zeros(B).index_copy(0, rows, loss)
            grad = grad.new_zeros((B, 6)).index_copy(0, rows, grad)
            ran = ran.new_zeros(B).index_copy(0, rows, ran)
            pose_ok = torch.ones_like(ran).index_copy(0, rows, pose_ok)
        # The loop never runs iteration max_iters, but a CUDA graph capture runs its step twice ahead
        # (then restores this state) wherever the loop is: the columns stay inside the history then.
        k = self.k.clamp(max=self.max_iters - 1)
        bad_pose = self.active & ~pose_ok
        good = ran & torch.isfinite(loss) & torch.isfinite(grad).all(-1)
        bad = bad_pose | (ran & ~good)
        column = k.view(1, 1).expand(B, 1)
        recorded = torch.where(ran, loss.detach().to(torch.float64), self.history.gather(1, column)[:, 0])
        self.history.scatter_(1, column, recorded[:, None])
        self.iterations.copy_(torch.where(bad, k, self.iterations))
        self.non_finite.copy_(self.non_finite | bad)
        self.x.copy_(torch.where(bad_pose[:, None], self.x_prev, self.x))

        # The update, as torch.optim's SGD (v = m v + g, x -= lr v) and Adam (with a per-case step
        # count for the bias correction), for the cases with a finite loss and gradient.
        rows = good[:, None]
        if self.adam:
            beta1 = self.momentum
            t = self.steps + 1
            m = beta1 * self.v + (1 - beta1) * grad
            s = _ADAM_BETA2 * self.s + (1 - _ADAM_BETA2) * grad * grad
            m_hat = m / (1 - beta1**t)[:, None]
            s_hat = s / (1 - _ADAM_BETA2**t)[:, None]
            x_new = self.x - self.lr * m_hat / (s_hat.sqrt() + _ADAM_EPS)
            self.steps.copy_(torch.where(good, t, self.steps))
            self.s.copy_(torch.where(rows, s, self.s))
            self.v.copy_(torch.where(rows, m, self.v))
        else:
            v = self.momentum * self.v + grad
            x_new = self.x - self.lr * v
            self.v.copy_(torch.where(rows, v, self.v))
        self.x_prev.copy_(torch.where(rows, self.x, self.x_prev))
        self.x.copy_(torch.where(rows, x_new, self.x))

        # The stopping rule over the last `window` losses, k - window + 1 .. k (before iteration
        # `threshold` the columns are clamped and the answer unused).
        done = k + 1
        columns = (k + self._offsets).clamp_min(0).view(1, -1).expand(B, -1)
        spread = self.history.gather(1, columns).std(dim=1, unbiased=False)
        stop = good & (spread < self.tol) & (done >= self.threshold)
        self.iterations.copy_(torch.where(stop, done, self.iterations))
        self.active.copy_(self.active & ~bad & ~stop)
        self.k.add_(1)

    def finish(self) -> torch.Tensor:
        """End the stage: the cases still active stop at ``max_iters``; returns that (B,) bool."""
        capped = self.active.clone()
        self.iterations.copy_(torch.where(capped, self.max_iters, self.iterations))
        self.active.zero_()
        return capped
