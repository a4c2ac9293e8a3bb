"""Shared helpers for the model, ensemble, aggregation and loss tests (and the benchmarks).

`random_batch` makes collated batches that look like real examples (agent-centric, the target at
the origin heading +x, padded entities with masks), so the models can be exercised without any
dataset reader.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import TypeVar

import numpy as np
import torch

from models.mixture import TrajectoryMixture
from scenes.schema import AgentType, LightState, MapType, SceneSizes, empty
from scenes.shards import collate
from scenes.stats import DataStats, fan_grid

R = TypeVar("R")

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


def random_batch(sizes: SceneSizes, n: int, seed: int = 0) -> dict[str, torch.Tensor]:
    """A collated batch of `n` random but plausible examples of `sizes`."""
    rng = np.random.default_rng(seed)
    b = empty(sizes, n)
    h, t = sizes.history, sizes.future
    dt = 0.1
    speed = rng.uniform(0.0, 15.0, (n, 1))
    steps = np.arange(-h + 1, t + 1)[None, :] * dt  # history then future, 0 = now
    xy = np.stack([speed * steps, rng.normal(0, 0.3, (n, 1)) * steps**2], -1)
    xy += rng.normal(0, 0.05, xy.shape)
    b["hist_xy"][:] = xy[:, :h]
    b["fut_xy"][:] = xy[:, h:]
    b["hist_vel"][:, :, 0] = speed
    b["hist_heading"][:] = rng.normal(0, 0.05, (n, h))
    b["hist_valid"][:] = rng.random((n, h)) < 0.9
    b["hist_valid"][:, -1] = 1
    b["fut_valid"][:] = rng.random((n, t)) < 0.9
    b["agent_type"][:] = rng.integers(AgentType.VEHICLE, AgentType.OTHER + 1, n)
    b["agent_size"][:] = [4.5, 2.0]

    a = sizes.max_agents
    b["agents_xy"][:] = rng.normal(0, 15, (n, a, 1, 2)) + rng.normal(0, 1, (n, a, h, 2))
    b["agents_vel"][:] = rng.normal(0, 3, (n, a, h, 2))
    b["agents_heading"][:] = rng.uniform(-np.pi, np.pi, (n, a, h))
    b["agents_valid"][:] = (rng.random((n, a, 1)) < 0.7) & (rng.random((n, a, h)) < 0.9)
    b["agents_type"][:] = rng.integers(AgentType.VEHICLE, AgentType.OTHER + 1, (n, a))
    b["agents_size"][:] = rng.uniform(0.5, 5.0, (n, a, 2))
    b["agents_fut_xy"][:] = rng.normal(0, 15, (n, a, t, 2))
    b["agents_fut_valid"][:] = 1

    p, length = sizes.max_polylines, sizes.points_per_polyline
    start = rng.normal(0, 20, (n, p, 1, 2))
    direction = rng.normal(0, 1, (n, p, 1, 2))
    b["map_xy"][:] = start + direction * np.arange(length)[None, None, :, None]
    b["map_valid"][:] = (rng.random((n, p, 1)) < 0.8) & (rng.random((n, p, length)) < 0.9)
    b["map_type"][:] = rng.integers(MapType.LANE, MapType.DRIVEWAY + 1, (n, p))

    g = sizes.max_lights
    b["lights_xy"][:] = rng.normal(0, 20, (n, g, 2))
    b["lights_state"][:] = rng.integers(0, len(LightState), (n, g, h))
    b["lights_valid"][:] = rng.random((n, g, h)) < 0.8
    # Invalid entries are zero in real shards; keep that invariant here too.
    for key, mask in [("hist", "hist_valid"), ("agents", "agents_valid")]:
        for col in ("xy", "vel"):
            b[f"{key}_{col}"] *= b[mask][..., None]
    b["map_xy"] *= b["map_valid"][..., None]
    return collate(b)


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


def timed(fn: Callable[[], R], repeat: int, warm_up: bool = True) -> tuple[float, float, R]:
    """Best (wall, cpu) seconds of `repeat` calls (after one warm-up call), and the last result.

    CPU time (all threads) is the fairer number on a shared machine: it does not count the
    time the process waited for a core.
    """
    if warm_up:
        fn()
    wall = cpu = math.inf
    for _ in range(repeat):
        w, c = time.perf_counter(), time.process_time()
        out = fn()
        wall, cpu = min(wall, time.perf_counter() - w), min(cpu, time.process_time() - c)
    return wall, cpu, out
