"""Forecasters that need no learning: the floor every learned number is read against.

- `ConstantVelocity`: one mode, the target's current velocity extrapolated.
- `VelocityFan`: N modes, each a constant speed scale and a constant turn (a heading change
  spread evenly over the horizon) applied to the current velocity: the first N pairs of the
  dataset's fan, ranked on the train split (`scenes.stats`), with probabilities fitted there.
- `Anchors`: N fixed trajectories in the agent frame, the k-means centres of the train futures
  (MultiPath's anchors without the learned regression on top); they ignore the current speed.

Each is a module like `Wayformer`: a batch in, a `TrajectoryMixture` `[B]` out, with per-step
standard deviations from the train residuals, so the NLL and brier metrics apply to it too. Their
parameters are buffers filled by `fit` from the train split (torch tensors, no dataset code).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch
from torch import nn

from models.mixture import TrajectoryMixture
from scenes.stats import constant_velocity, displacement, fan_means

_MIN_STD = 0.01  # metres: no mode is a point mass
_KMEANS_ITERATIONS = 25


def _fit_spread(
    pred: torch.Tensor, fut_xy: torch.Tensor, fut_valid: torch.Tensor, num_modes: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """Logits `[N]` and log-stds `[N, T]` of modes `pred [B, N, T, 2]` on train futures.

    Each example counts for its closest mode (by average displacement): the logits are the log
    of those counts (plus one, so no mode gets probability 0), and a mode's per-step std is the
    RMS per axis of its examples' residuals (every example's where a mode has fewer than 10).
    """
    closest = displacement(pred, fut_xy, fut_valid).argmin(-1)  # [B]
    counts = torch.bincount(closest, minlength=num_modes).to(pred.dtype)
    residual = pred[torch.arange(len(closest)), closest] - fut_xy  # [B, T, 2]
    mask = fut_valid.to(pred.dtype)[..., None].expand(residual.shape)
    sq, n = (residual.square() * mask), mask
    overall = (sq.sum((0, 2)) / n.sum((0, 2)).clamp_min(1.0)).sqrt()  # [T]
    log_std = torch.empty(num_modes, pred.shape[2], dtype=pred.dtype)
    for m in range(num_modes):
        mine = closest == m
        std = (sq[mine].sum((0, 2)) / n[mine].sum((0, 2)).clamp_min(1.0)).sqrt()
        log_std[m] = (std if int(mine.sum()) >= 10 else overall).clamp_min(_MIN_STD).log()
    return (counts + 1.0).log(), log_std


class ConstantVelocity(nn.Module):
    """One mode: the current velocity extrapolated; per-step std from the train residuals.

    Args:
        steps: T, future steps.
        dt: Seconds per step.
    """

    def __init__(self, steps: int, dt: float) -> None:
        super().__init__()
        self.steps, self.dt = steps, dt
        self.register_buffer("log_std", torch.zeros(steps))

    def spec(self) -> dict:
        """Constructor arguments (for checkpoints)."""
        return {"steps": self.steps, "dt": self.dt}

    @classmethod
    def fit(cls, batch: Mapping[str, torch.Tensor], steps: int, dt: float) -> ConstantVelocity:
        """Fits the per-step std to the train residuals of `batch` (collated columns)."""
        model = cls(steps, dt)
        pred = model._means(batch)
        _, log_std = _fit_spread(pred, batch["fut_xy"], batch["fut_valid"], 1)
        model.log_std.copy_(log_std[0])
        return model

    def _means(self, batch: Mapping[str, torch.Tensor]) -> torch.Tensor:
        cv = constant_velocity(
            batch["hist_xy"][:, -1], batch["hist_vel"][:, -1], self.dt, self.steps
        )
        return cv[:, None]  # [B, 1, T, 2]

    def forward(self, batch: Mapping[str, torch.Tensor]) -> TrajectoryMixture:
        """A one-mode mixture `[B]`."""
        mean = self._means(batch)
        log_std = self.log_std[None, None, :, None].expand(mean.shape)
        return TrajectoryMixture(mean.new_zeros(mean.shape[:2]), mean, log_std)


class VelocityFan(nn.Module):
    """N modes: constant speed scale x constant turn, from the current velocity.

    Mode n moves at `speed_scale[n]` times the current speed along a heading that turns by
    `turn[n]` radians evenly over the horizon (turn 0, scale 1 is constant velocity).

    Args:
        num_modes: N.
        steps: T, future steps.
        dt: Seconds per step.
    """

    def __init__(self, num_modes: int, steps: int, dt: float) -> None:
        super().__init__()
        self.num_modes, self.steps, self.dt = num_modes, steps, dt
        self.register_buffer("speed_scale", torch.ones(num_modes))
        self.register_buffer("turn", torch.zeros(num_modes))
        self.register_buffer("logits", torch.zeros(num_modes))
        self.register_buffer("log_std", torch.zeros(num_modes, steps))

    def spec(self) -> dict:
        """Constructor arguments (for checkpoints)."""
        return {"num_modes": self.num_modes, "steps": self.steps, "dt": self.dt}

    @classmethod
    def fit(
        cls,
        batch: Mapping[str, torch.Tensor],
        pairs: Sequence[tuple[float, float]],
        steps: int,
        dt: float,
    ) -> VelocityFan:
        """The fan of (speed scale, turn) `pairs` (`scenes.stats.fan_of`), with probabilities
        and stds fitted on `batch` (the train split) as `_fit_spread` says."""
        model = cls(len(pairs), steps, dt)
        model.speed_scale.copy_(torch.tensor([p[0] for p in pairs]))
        model.turn.copy_(torch.tensor([p[1] for p in pairs]))
        logits, log_std = _fit_spread(
            model._means(batch), batch["fut_xy"], batch["fut_valid"], len(pairs)
        )
        model.logits.copy_(logits)
        model.log_std.copy_(log_std)
        return model

    def _means(self, batch: Mapping[str, torch.Tensor]) -> torch.Tensor:
        now = batch["hist_xy"][:, -1], batch["hist_vel"][:, -1]
        return fan_means(*now, self.speed_scale, self.turn, self.dt, self.steps)

    def forward(self, batch: Mapping[str, torch.Tensor]) -> TrajectoryMixture:
        """An N-mode mixture `[B]`."""
        mean = self._means(batch)
        b = mean.shape[0]
        log_std = self.log_std[None, :, :, None].expand(mean.shape)
        return TrajectoryMixture(self.logits.expand(b, -1), mean, log_std)


class Anchors(nn.Module):
    """N fixed trajectories in the agent frame: the k-means centres of the train futures.

    Args:
        num_modes: N.
        steps: T, future steps.
    """

    def __init__(self, num_modes: int, steps: int) -> None:
        super().__init__()
        self.num_modes, self.steps = num_modes, steps
        self.register_buffer("anchors", torch.zeros(num_modes, steps, 2))
        self.register_buffer("logits", torch.zeros(num_modes))
        self.register_buffer("log_std", torch.zeros(num_modes, steps))

    def spec(self) -> dict:
        """Constructor arguments (for checkpoints)."""
        return {"num_modes": self.num_modes, "steps": self.steps}

    @classmethod
    def fit(cls, batch: Mapping[str, torch.Tensor], num_modes: int, seed: int = 0) -> Anchors:
        """k-means (k-means++ start, seeded) of the fully observed train futures in `batch`."""
        full = batch["fut_valid"].all(-1)
        x = batch["fut_xy"][full].double()  # [n, T, 2]
        if len(x) < num_modes:
            raise ValueError(f"anchors: {len(x)} fully observed train futures, need >= {num_modes}")
        flat = x.flatten(1)
        g = torch.Generator().manual_seed(seed)
        centres = flat[torch.randint(len(flat), (1,), generator=g)]
        while len(centres) < num_modes:  # k-means++: the next centre far from the chosen ones
            d2 = torch.cdist(flat, centres).amin(-1).square()
            centres = torch.cat([centres, flat[torch.multinomial(d2, 1, generator=g)]])
        for _ in range(_KMEANS_ITERATIONS):
            label = torch.cdist(flat, centres).argmin(-1)
            for m in range(num_modes):
                if bool((label == m).any()):
                    centres[m] = flat[label == m].mean(0)
        model = cls(num_modes, x.shape[1])
        model.anchors.copy_(centres.view(num_modes, -1, 2).float())
        pred = model.anchors[None].expand(len(batch["fut_xy"]), -1, -1, -1)
        logits, log_std = _fit_spread(pred, batch["fut_xy"], batch["fut_valid"], num_modes)
        model.logits.copy_(logits)
        model.log_std.copy_(log_std)
        return model

    def forward(self, batch: Mapping[str, torch.Tensor]) -> TrajectoryMixture:
        """An N-mode mixture `[B]`, the same for every example."""
        b = batch["hist_xy"].shape[0]
        mean = self.anchors[None].expand(b, -1, -1, -1)
        log_std = self.log_std[None, :, :, None].expand(mean.shape)
        return TrajectoryMixture(self.logits.expand(b, -1), mean, log_std)
