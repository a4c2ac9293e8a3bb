"""Dataset scales: RMS positions, velocities and constant-velocity residuals, by hand."""

from __future__ import annotations

import json
import math
from dataclasses import asdict

import pytest
import torch
from helpers_models import SIZES

from scenes.random_examples import random_batch
from scenes.stats import DataStats, compute, constant_velocity, fan_grid, fan_means, rank_greedily


def test_constant_velocity_extrapolates_from_now() -> None:
    out = constant_velocity(torch.tensor([[1.0, 2.0]]), torch.tensor([[3.0, -1.0]]), 0.5, 4)
    t = 0.5 * torch.arange(1, 5)
    assert torch.allclose(out[0], torch.stack([1 + 3 * t, 2 - t], -1))


def _batch(n: int = 3) -> dict[str, torch.Tensor]:
    """Examples whose targets stand still in the future (at the origin), every step observed."""
    b = random_batch(SIZES["full"], n)
    b["fut_xy"] = torch.zeros(n, SIZES["full"].future, 2)
    b["fut_valid"] = torch.ones(n, SIZES["full"].future, dtype=torch.bool)
    return b


def test_position_and_velocity_scales_are_the_rms_of_valid_entries() -> None:
    b = _batch()
    for key in ("hist_valid", "agents_valid", "map_valid", "lights_valid"):
        b[key] = torch.zeros_like(b[key])
    b["hist_valid"][:, -1] = True  # only the current target steps count
    b["hist_xy"][:, -1] = torch.tensor([3.0, 4.0])  # |p| = 5 on every row
    b["hist_vel"][:, -1] = torch.tensor([0.0, 2.0])
    s = compute([b], dt=0.1)
    assert s.position == pytest.approx(5 / math.sqrt(2))  # RMS per axis
    assert s.velocity == pytest.approx(2 / math.sqrt(2))


def test_residual_is_per_step_and_zero_futures_of_still_targets_hit_the_floor() -> None:
    b = _batch()
    b["hist_xy"][:, -1] = 0.0
    b["hist_vel"][:, -1] = torch.tensor([1.0, 0.0])  # CV drifts away from a target that stops
    s = compute([b], dt=0.5)
    t = 0.5 * torch.arange(1, SIZES["full"].future + 1)
    assert s.residual == pytest.approx((t / math.sqrt(2)).tolist(), rel=1e-5)
    b["hist_vel"][:, -1] = 0.0  # still, and the future is too: a perfect prior
    assert set(compute([b], dt=0.5).residual) == {0.01}


def test_steps_no_future_reached_take_the_previous_scale() -> None:
    b = _batch()
    b["hist_xy"][:, -1], b["hist_vel"][:, -1] = 0.0, torch.tensor([1.0, 0.0])
    b["fut_valid"][:, 5:] = False
    r = compute([b], dt=0.5).residual
    assert r[5:] == pytest.approx([r[4]] * (len(r) - 5))


def test_batches_without_any_future_are_refused() -> None:
    b = _batch()
    b["fut_valid"][:] = False
    with pytest.raises(ValueError, match="no valid future"):
        compute([b], dt=0.1)


def test_the_fan_is_ranked_by_what_the_train_futures_do() -> None:
    # 30 targets keep going straight, 10 slow to half speed while turning left by 0.6 rad:
    # constant velocity first, that turn second, and nothing else gains once both are in.
    b = _batch(40)
    b["hist_xy"][:, -1], b["hist_vel"][:, -1] = 0.0, torch.tensor([3.0, 0.0])
    now = b["hist_xy"][:, -1], b["hist_vel"][:, -1]
    steps = b["fut_xy"].shape[1]
    straight = fan_means(*now, torch.tensor([1.0]), torch.tensor([0.0]), 0.1, steps)[:, 0]
    turning = fan_means(*now, torch.tensor([0.5]), torch.tensor([0.6]), 0.1, steps)[:, 0]
    b["fut_xy"] = torch.cat([straight[:30], turning[30:]])
    s = compute([b], dt=0.1)
    assert s.fan[:2] == ((1.0, 0.0), (0.5, 0.6))
    assert sorted(s.fan) == fan_grid()  # every candidate, once
    assert DataStats.from_dict(json.loads(json.dumps(asdict(s)))) == s


def test_greedy_ranking_adds_what_helps_most_given_the_picks_before() -> None:
    # Rows 0-2 want candidate 0 or 1; row 3 wants 2. Candidate 1 is the best alone (mean 1.0),
    # then 2 (covers row 3), then 0 (adds nothing new: ties go to the lower index).
    ade = torch.tensor([[0.0, 0.5, 9.0], [0.0, 0.5, 9.0], [0.0, 0.5, 9.0], [9.0, 2.5, 0.0]])
    assert rank_greedily(ade) == [1, 2, 0]


@pytest.mark.parametrize(
    "kwargs",
    [
        {"dt": 0.0, "position": 1.0, "velocity": 1.0, "residual": (1.0,)},
        {"dt": 0.1, "position": 1.0, "velocity": 1.0, "residual": ()},
        {"dt": 0.1, "position": 1.0, "velocity": 1.0, "residual": (1.0, 0.0)},
        {"dt": 0.1, "position": 1.0, "velocity": 1.0, "residual": (1.0,), "fan": ()},
    ],
)
def test_bad_stats_are_refused(kwargs: dict) -> None:
    with pytest.raises(ValueError, match="stats"):
        DataStats(**{"fan": ((1.0, 0.0),), **kwargs})
