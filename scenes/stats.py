"""What every model takes from the train split before it trains: scales and a kinematic prior.

Inputs in metres (a scene spans ~5 m for a pedestrian, ~100 m at a junction) and in m/s become
O(1) numbers, and a model predicts each mode's future as a kinematic guess plus a residual in
units of the residual's typical size at each step. The guesses are a *fan* of the current
velocity: each mode keeps a constant fraction of the current speed and turns by a constant
angle spread evenly over the horizon (scale 1, turn 0 is constant velocity). Which (speed
scale, turn) pairs, in which order, comes from the train futures: `compute` ranks a fixed grid
greedily (each pair the one that lowers the train minADE of the pairs before it the most), so
the first N pairs are the N-mode fan for every N at once. The same ranking gives the physics
baseline `models.physics.VelocityFan`.

Everything is computed from the train split only and travels with every checkpoint, so a model
normalises the same way wherever it is loaded.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import torch

# Floors: a scale of 0 (a dataset of parked cars) must not divide by zero.
_MIN_POSITION, _MIN_VELOCITY, _MIN_RESIDUAL = 1.0, 0.1, 0.01
# Rows read by `compute`: the RMS and the ranking settle long before a whole large split.
MAX_ROWS = 20_000
# The columns `compute` reads.
COLUMNS = (
    "hist_xy", "hist_vel", "hist_valid", "agents_xy", "agents_vel", "agents_valid",
    "map_xy", "map_valid", "lights_xy", "lights_valid", "fut_xy", "fut_valid",
)  # fmt: skip
# The fan's candidates: speed scales x turns [rad over the horizon]. Speed 0 is one "stop"
# mode whatever the turn; 3.1 rad is a U-turn.
FAN_SPEEDS = (0.0, 0.25, 0.5, 0.75, 0.9, 1.0, 1.1, 1.25, 1.5, 2.0)
FAN_TURNS = (0.0, 0.15, -0.15, 0.3, -0.3, 0.6, -0.6, 1.0, -1.0, 1.6, -1.6, 3.1, -3.1)


def fan_grid() -> list[tuple[float, float]]:
    """The (speed scale, turn) candidates, each distinct trajectory once (one stop mode)."""
    return sorted({(s, 0.0 if s == 0 else t) for s in FAN_SPEEDS for t in FAN_TURNS})


@dataclass(frozen=True)
class DataStats:
    """Normalisation and kinematic prior of one dataset, from its train split.

    Attributes:
        dt: Seconds per step.
        position: Metres per input unit: the RMS of every valid input position (target and
            agent history, map points, lights), per axis.
        velocity: m/s per input unit: the RMS of every valid history velocity, per axis.
        residual: Metres per output unit, one per future step `[T]`: the RMS per axis over
            valid train futures of their distance from constant velocity (non-decreasing).
        fan: Every (speed scale, turn) pair of `fan_grid`, best first (see the module doc).
    """

    dt: float
    position: float
    velocity: float
    residual: tuple[float, ...]
    fan: tuple[tuple[float, float], ...]

    def __post_init__(self) -> None:
        if not (self.dt > 0 and self.position > 0 and self.velocity > 0):
            raise ValueError(f"stats: dt, position and velocity must be > 0, got {self}")
        if not self.residual or min(self.residual) <= 0:
            raise ValueError(f"stats: residual must be non-empty and > 0, got {self.residual}")
        if not self.fan or any(len(p) != 2 for p in self.fan):
            raise ValueError(f"stats: fan must be (speed scale, turn) pairs, got {self.fan}")

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> DataStats:
        """From its JSON form (lists where the fields hold tuples)."""
        fan = tuple((float(s), float(t)) for s, t in d["fan"])
        return cls(d["dt"], d["position"], d["velocity"], tuple(d["residual"]), fan)


def constant_velocity(
    current_xy: torch.Tensor, current_vel: torch.Tensor, dt: float, steps: int
) -> torch.Tensor:
    """Positions `[..., T, 2]` reached from `current_xy, current_vel [..., 2]` on a straight
    line at constant speed, one per future step (the first is dt after now)."""
    t = dt * torch.arange(1, steps + 1, dtype=current_xy.dtype, device=current_xy.device)
    return current_xy[..., None, :] + current_vel[..., None, :] * t[:, None]


def fan_means(
    current_xy: torch.Tensor,
    current_vel: torch.Tensor,
    speed_scale: torch.Tensor,
    turn: torch.Tensor,
    dt: float,
    steps: int,
) -> torch.Tensor:
    """The fan's trajectories `[B, N, T, 2]` from `current_xy, current_vel [B, 2]`.

    Mode n moves at `speed_scale[n]` times the current speed along a heading that turns by
    `turn[n] * k / T` by step k, integrated step by step. The heading is rotated as a unit
    vector (no atan2, which exported graphs handle badly); a still target stays put whatever its
    turn.
    """
    speed = current_vel.norm(dim=-1, keepdim=True)  # [B, 1]
    unit = torch.where(
        speed > 1e-6, current_vel / speed.clamp_min(1e-6), torch.zeros_like(current_vel)
    )
    frac = torch.arange(1, steps + 1, dtype=turn.dtype, device=turn.device) / steps
    angle = turn[:, None] * frac  # [N, T]
    cos, sin = angle.cos(), angle.sin()
    ux, uy = unit[:, 0, None, None], unit[:, 1, None, None]  # [B, 1, 1]
    direction = torch.stack([ux * cos - uy * sin, ux * sin + uy * cos], -1)  # [B, N, T, 2]
    length = (dt * speed[:, :, None] * speed_scale[None, :, None])[..., None]  # [B, N, 1, 1]
    return current_xy[:, None, None] + (direction * length).cumsum(2)


def displacement(pred: torch.Tensor, fut_xy: torch.Tensor, fut_valid: torch.Tensor) -> torch.Tensor:
    """Average displacement `[B, N]` of trajectories `pred [B, N, T, 2]` over valid steps."""
    w = fut_valid[:, None].to(pred.dtype)
    return ((pred - fut_xy[:, None]).norm(dim=-1) * w).sum(-1) / w.sum(-1).clamp_min(1.0)


def rank_greedily(ade: torch.Tensor) -> list[int]:
    """Candidate indices, best first: each the one that lowers the mean over rows of the min
    ADE of the candidates before it the most (`ade [rows, C]`; ties to the lower index)."""
    order: list[int] = []
    best = torch.full((ade.shape[0],), math.inf, dtype=torch.float64)
    ade = ade.double()
    for _ in range(ade.shape[1]):
        score = torch.minimum(best[:, None], ade).mean(0)
        score[order] = math.inf
        pick = int(score.argmin())
        order.append(pick)
        best = torch.minimum(best, ade[:, pick])
    return order


class _Rms:
    """A running root-mean-square of masked values (summed over `dims`), in float64."""

    def __init__(self, dims: tuple[int, ...] | None = None) -> None:
        self.dims = dims
        self.total = torch.zeros((), dtype=torch.float64)
        self.count = torch.zeros((), dtype=torch.float64)

    def add(self, values: torch.Tensor, valid: torch.Tensor) -> None:
        """`values [..., 2]` where `valid [...]` (bool)."""
        mask = valid[..., None].expand(values.shape).double()
        dims = self.dims if self.dims is not None else tuple(range(values.dim()))
        self.total = self.total + (values.double().square() * mask).sum(dims)
        self.count = self.count + mask.sum(dims)

    def value(self, floor: float) -> torch.Tensor:
        return (self.total / self.count.clamp_min(1.0)).sqrt().clamp_min(floor)


def compute(batches: Iterable[dict[str, torch.Tensor]], dt: float) -> DataStats:
    """The stats of example batches (the train split), reading at most `MAX_ROWS` rows.

    Args:
        batches: Collated example batches (`scenes.shards.collate`: torch, bool masks).
        dt: Seconds per step.

    Raises:
        ValueError: no batch had a valid future step.
    """
    pos, vel, res = _Rms(), _Rms(), _Rms(dims=(0, 2))  # residual: one RMS per future step
    grid = fan_grid()
    speed_scale = torch.tensor([g[0] for g in grid])
    turn = torch.tensor([g[1] for g in grid])
    ades, rows = [], 0
    for b in batches:
        pos.add(b["hist_xy"], b["hist_valid"])
        pos.add(b["agents_xy"], b["agents_valid"])
        pos.add(b["map_xy"], b["map_valid"])
        pos.add(b["lights_xy"], b["lights_valid"].any(-1))
        vel.add(b["hist_vel"], b["hist_valid"])
        vel.add(b["agents_vel"], b["agents_valid"])
        steps = b["fut_xy"].shape[1]
        now = (b["hist_xy"][:, -1], b["hist_vel"][:, -1])
        res.add(b["fut_xy"] - constant_velocity(*now, dt, steps), b["fut_valid"])
        has = b["fut_valid"].any(-1)
        if bool(has.any()):
            fan = fan_means(now[0][has], now[1][has], speed_scale, turn, dt, steps)
            ades.append(displacement(fan, b["fut_xy"][has], b["fut_valid"][has]))
        rows += len(b["fut_xy"])
        if rows >= MAX_ROWS:
            break
    if not ades:
        raise ValueError("stats: no valid future step in the batches")
    # Uncertainty grows with the horizon: a running maximum keeps the per-step scales
    # non-decreasing and gives a step that no future reached its predecessor's value.
    residual = torch.cummax(res.value(_MIN_RESIDUAL), 0).values
    return DataStats(
        dt=float(dt),
        position=float(pos.value(_MIN_POSITION)),
        velocity=float(vel.value(_MIN_VELOCITY)),
        residual=tuple(float(r) for r in residual),
        fan=tuple(grid[i] for i in rank_greedily(torch.cat(ades))),
    )


def fan_of(stats: DataStats, num_modes: int) -> Sequence[tuple[float, float]]:
    """The first `num_modes` pairs of the ranked fan.

    Raises:
        ValueError: more modes than the grid has pairs.
    """
    if num_modes > len(stats.fan):
        raise ValueError(f"num_modes: the fan has {len(stats.fan)} modes, asked for {num_modes}")
    return stats.fan[:num_modes]
