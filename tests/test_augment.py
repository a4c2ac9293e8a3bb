"""Left-right mirroring of training batches: an involution that turns left into right and
leaves everything that has no side alone."""

from __future__ import annotations

import math

import torch

from metrics.trajectory_type import TrajectoryType, classify_agent_frame
from scenes import synthetic
from scenes.augment import mirror
from scenes.schema import SceneSizes
from scenes.shards import collate

SIZES = SceneSizes(history=11, future=30, max_agents=4, max_polylines=16,
                   points_per_polyline=8, max_lights=2)  # fmt: skip


def _batch() -> dict[str, torch.Tensor]:
    return collate(synthetic.generate(0, 40, seed=5, sizes=SIZES))


def test_mirroring_twice_gives_the_batch_back_and_unflipped_rows_are_untouched() -> None:
    batch = _batch()
    flip = torch.arange(len(batch["fut_xy"])) % 3 == 0
    once = mirror(batch, flip)
    twice = mirror(once, flip)
    for key, value in batch.items():
        assert torch.equal(twice[key], value), key
        assert torch.equal(once[key][~flip], value[~flip]), key
    assert not torch.equal(once["fut_xy"][flip], batch["fut_xy"][flip])


def test_a_mirrored_example_is_the_original_with_y_and_headings_negated() -> None:
    batch = _batch()
    flip = torch.ones(len(batch["fut_xy"]), dtype=torch.bool)
    out = mirror(batch, flip)
    for key in ("hist_xy", "hist_vel", "agents_xy", "map_xy", "lights_xy", "fut_xy"):
        assert torch.equal(out[key][..., 0], batch[key][..., 0]), key
        assert torch.equal(out[key][..., 1], -batch[key][..., 1]), key
    for key in ("hist_heading", "agents_heading", "fut_heading"):
        assert torch.equal(out[key], -batch[key]), key
    for key in ("hist_valid", "agent_size", "agents_type", "map_type", "fut_valid"):
        assert torch.equal(out[key], batch[key]), key
    # velocity and heading stay consistent: a moving agent still faces along its velocity
    vel, heading = out["hist_vel"][:, -1], out["hist_heading"][:, -1]
    moving = vel.norm(dim=-1) > 1.0
    assert moving.sum() > 10
    along = torch.atan2(vel[moving, 1], vel[moving, 0]) - heading[moving]
    before = batch["hist_vel"][:, -1][moving]
    was = torch.atan2(before[:, 1], before[:, 0]) - batch["hist_heading"][:, -1][moving]
    wrap = lambda a: torch.remainder(a + math.pi, 2 * math.pi) - math.pi  # noqa: E731
    assert torch.allclose(wrap(along), -wrap(was), atol=1e-5)


def test_a_mirrored_left_turn_is_a_right_turn() -> None:
    batch = _batch()
    flip = torch.ones(len(batch["fut_xy"]), dtype=torch.bool)
    out = mirror(batch, flip)

    def kinds(b: dict[str, torch.Tensor]) -> torch.Tensor:
        vel = b["hist_vel"][:, -1]
        return classify_agent_frame(b["fut_xy"], b["fut_valid"], b["fut_heading"], vel, dt=0.1)

    before, after = kinds(batch), kinds(out)
    swap = {TrajectoryType.LEFT_TURN: TrajectoryType.RIGHT_TURN,
            TrajectoryType.RIGHT_TURN: TrajectoryType.LEFT_TURN}  # fmt: skip
    turns = [i for i, k in enumerate(before.tolist()) if k in swap]
    assert len(turns) >= 3
    for i in turns:
        assert after[i] == swap[TrajectoryType(int(before[i]))]
    straight = before == TrajectoryType.STRAIGHT
    assert torch.equal(after[straight], before[straight])
