"""Random but plausible collated batches, to exercise models without any dataset reader (tests
and benchmarks): agent-centric, the target at the origin heading +x, padded entities with masks,
invalid entries zero as in real shards."""

from __future__ import annotations

import numpy as np
import torch

from scenes.schema import AgentType, LightState, MapType, SceneSizes, empty
from scenes.shards import collate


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
