"""The Wayformer ground-truth loss (L_gt in the paper's section 4.2), and its bootstrap form.

Hard assignment: the mode closest to the ground truth (average displacement over the valid future
steps) is the only one trained towards it, by the NLL of the ground truth under that mode alone;
a cross-entropy on the mode logits teaches the model which mode that was.

A model with E predictor heads (the paper's bootstrap ensemble of heads) trains each head on its
own bootstrap resample of every batch, drawn as the Poisson bootstrap: example b counts
w_eb ~ Poisson(1) times in head e's loss, which is a resample with replacement of an unbounded
dataset (an example appears 0, 1, 2, ... times with the same odds) without materialising
duplicated rows, so all heads still share one encoder pass.
"""

from __future__ import annotations

import torch

from models.mixture import TrajectoryMixture


def closest_mode(
    pred: TrajectoryMixture, fut_xy: torch.Tensor, fut_valid: torch.Tensor
) -> torch.Tensor:
    """Index `[B]` of the mode with the smallest average displacement over valid steps.

    Examples without a valid step get mode 0 (their loss is masked out anyway).
    """
    with torch.no_grad():
        valid = fut_valid.to(pred.mean.dtype)[:, None]  # [B, 1, T]
        dist = (pred.mean - fut_xy[:, None]).norm(dim=-1)  # [B, N, T]
        ade = (dist * valid).sum(-1) / valid.sum(-1).clamp_min(1)
        return ade.argmin(-1)


def groundtruth_loss(
    pred: TrajectoryMixture,
    fut_xy: torch.Tensor,
    fut_valid: torch.Tensor,
    weights: torch.Tensor | None = None,
) -> torch.Tensor:
    """NLL of the ground truth under its closest mode plus cross-entropy on that mode.

    The NLL sums over the valid steps (the trajectory's log-density, as in the paper's eq. 1);
    invalid steps contribute nothing.

    Args:
        pred: Predicted mixture `[B]`.
        fut_xy: Ground-truth future `[B, T, 2]`.
        fut_valid: Step validity `[B, T]` (bool).
        weights: Per-example counts `[B]` (a bootstrap resample); None: each example once.

    Returns:
        Scalar: the (weighted) mean over examples with at least one valid step (0 if there are
        none).
    """
    if fut_xy.shape != (*pred.batch_shape, pred.num_steps, 2):
        raise ValueError(
            f"fut_xy: shape {list(fut_xy.shape)} does not match the prediction "
            f"{[*pred.batch_shape, pred.num_steps, 2]}"
        )
    if fut_valid.shape != fut_xy.shape[:-1]:
        raise ValueError(
            f"fut_valid: shape {list(fut_valid.shape)}, expected {list(fut_xy.shape[:-1])}"
        )
    best = closest_mode(pred, fut_xy, fut_valid)[:, None]  # [B, 1]
    nll = -pred.mode_log_prob(fut_xy, fut_valid).gather(-1, best)[:, 0]
    ce = -pred.log_probs().gather(-1, best)[:, 0]
    has_future = fut_valid.any(-1).to(nll.dtype)
    if weights is not None:
        if weights.shape != has_future.shape:
            raise ValueError(f"weights: shape {list(weights.shape)}, expected [{len(has_future)}]")
        has_future = has_future * weights.to(nll.dtype)
    return ((nll + ce) * has_future).sum() / has_future.sum().clamp_min(1)


def bootstrap_weights(
    heads: int, batch: int, generator: torch.Generator | None = None
) -> torch.Tensor:
    """Poisson(1) counts `[E, B]`: how often each head sees each example of a batch."""
    return torch.poisson(torch.ones(heads, batch), generator=generator)


def bootstrap_loss(
    heads: list[TrajectoryMixture],
    fut_xy: torch.Tensor,
    fut_valid: torch.Tensor,
    weights: torch.Tensor,
) -> torch.Tensor:
    """The mean over E heads of each head's ground-truth loss on its own resample.

    Args:
        heads: The E heads' mixtures `[B]` (`Wayformer.heads`).
        fut_xy: Ground-truth future `[B, T, 2]`.
        fut_valid: Step validity `[B, T]` (bool).
        weights: Per-head example counts `[E, B]` (`bootstrap_weights`).
    """
    if weights.shape[0] != len(heads):
        raise ValueError(f"weights: {weights.shape[0]} rows for {len(heads)} heads")
    pairs = zip(heads, weights, strict=True)
    losses = [groundtruth_loss(head, fut_xy, fut_valid, w) for head, w in pairs]
    return torch.stack(losses).mean()
