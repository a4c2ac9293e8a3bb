"""Shared helpers for the model, ensemble, aggregation and loss tests: scene sizes, their
normalisation, random mixtures (random examples: `scenes.random_examples`)."""

from __future__ import annotations

import torch

from models.mixture import TrajectoryMixture
from scenes.schema import SceneSizes
from scenes.stats import DataStats, fan_grid

# WOMD-shaped but small; one with every modality, one map-free and light-free like ETH/UCY, and
# one with nothing but the target.
SIZES = {
    "full": SceneSizes(history=11, future=16, max_agents=4, max_polylines=6,
                       points_per_polyline=5, max_lights=2),
    "no_map": SceneSizes(history=8, future=12, max_agents=3, max_polylines=0,
                         points_per_polyline=0, max_lights=0),
    "alone": SceneSizes(history=5, future=6, max_agents=0, max_polylines=0,
                        points_per_polyline=4, max_lights=0),
}  # fmt: skip


def stats(sizes: SceneSizes) -> DataStats:
    """Plausible normalisation for `random_batch` data (10 Hz, scenes of tens of metres); the
    fan in grid order (constant velocity is not first)."""
    grid = tuple(fan_grid())
    return DataStats(dt=0.1, position=20.0, velocity=5.0, residual=(1.0,) * sizes.future, fan=grid)


def random_mixture(
    batch: int, modes: int, steps: int, seed: int = 0, spread: float = 10.0
) -> TrajectoryMixture:
    """A random mixture `[batch]` of `modes` smooth trajectories over `steps` steps."""
    g = torch.Generator().manual_seed(seed)
    t = torch.linspace(0.1, 1.0, steps)[:, None]
    end = torch.randn(batch, modes, 1, 2, generator=g) * spread
    mean = end * t + 0.1 * torch.randn(batch, modes, steps, 2, generator=g)
    log_std = -1.0 + 0.3 * torch.randn(batch, modes, steps, 2, generator=g)
    return TrajectoryMixture(torch.randn(batch, modes, generator=g), mean, log_std)
