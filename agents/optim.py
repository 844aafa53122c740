"""Optimiser steps for small networks without torch's per-call Python, and the guard before
them (agents/td3.py's update)."""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch


def adam_step(optim: torch.optim.Adam) -> None:
    """``optim.step()`` for a fused Adam of one parameter group.

    The same kernel with the same arguments as torch's own fused step, without
    ``Optimizer.step``'s per-call Python (hooks, profiling, regrouping the tensors by device),
    which cost 7% of a CPU gradient step with these small nets; bit for bit the same weights
    (tests/test_td3.py). Written by hand: torch has no lighter entry to its fused Adam. The
    first step, which creates Adam's state, and any other configuration go through
    ``optim.step()``.
    """
    (group,) = optim.param_groups
    params, state = group["params"], optim.state
    plain = (
        not group["fused"]
        or group["amsgrad"]
        or group["maximize"]
        or group["differentiable"]
        or isinstance(group["lr"], torch.Tensor)
        or any(p.grad is None or p not in state for p in params)
    )
    if plain:
        optim.step()
    else:
        steps = [state[p]["step"] for p in params]
        torch._foreach_add_(steps, 1)
        beta1, beta2 = group["betas"]
        torch._fused_adam_(
            params,
            [p.grad for p in params],
            [state[p]["exp_avg"] for p in params],
            [state[p]["exp_avg_sq"] for p in params],
            [],
            steps,
            amsgrad=False,
            lr=group["lr"],
            beta1=beta1,
            beta2=beta2,
            weight_decay=group["weight_decay"],
            eps=group["eps"],
            maximize=False,
            grad_scale=None,
            found_inf=None,
        )


def clear_grads(params: Sequence[torch.Tensor]) -> None:
    """``zero_grad(set_to_none=True)`` for these parameters, without its per-call Python."""
    for p in params:
        p.grad = None


def check_finite(name: str, loss: float, step: int) -> None:
    """FloatingPointError naming TD3's ``name`` loss and gradient ``step`` unless ``loss`` is
    finite; called before that loss's optimiser steps."""
    if not math.isfinite(loss):
        raise FloatingPointError(
            f"TD3 {name} loss is {loss} at gradient step {step}; the optimiser was not "
            f"stepped, so the {name} keeps its last good weights. Look for exploding Q values "
            "(learning rates, reward scale) or non-finite data in the batch."
        )
