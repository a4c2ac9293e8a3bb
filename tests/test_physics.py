"""Physics baselines: hand-computed trajectories on straight, turning and stopped tracks, and
fits that find what the train futures hold."""

from __future__ import annotations

import math

import pytest
import torch

from models.physics import Anchors, ConstantVelocity, VelocityFan

T, DT = 10, 0.5


def _tracks(vel: list[tuple[float, float]], fut: torch.Tensor | None = None) -> dict:
    """Targets at the origin with current velocities `vel`; futures `fut [B, T, 2]` or zeros."""
    b = len(vel)
    v = torch.tensor(vel, dtype=torch.float32)
    hist_vel = v[:, None].expand(b, 3, 2).clone()
    hist_xy = torch.arange(-2, 1, dtype=torch.float32)[None, :, None] * DT * v[:, None]
    fut_xy = torch.zeros(b, T, 2) if fut is None else fut
    return {
        "hist_xy": hist_xy,
        "hist_vel": hist_vel,
        "fut_xy": fut_xy,
        "fut_valid": torch.ones(b, T, dtype=torch.bool),
    }


def _arc(speed: float, turn: float, scale: float = 1.0) -> torch.Tensor:
    """By hand: heading turns by `turn` evenly over T steps, speed `scale * speed`, from +x."""
    xy, pos = [], torch.zeros(2)
    for k in range(1, T + 1):
        angle = turn * k / T
        pos = pos + DT * scale * speed * torch.tensor([math.cos(angle), math.sin(angle)])
        xy.append(pos.clone())
    return torch.stack(xy)


def test_constant_velocity_straight_turning_and_stopped() -> None:
    # Straight along +x at 4 m/s; heading north-east at sqrt(2) m/s; stopped.
    batch = _tracks([(4.0, 0.0), (1.0, 1.0), (0.0, 0.0)])
    out = ConstantVelocity(T, DT)(batch)
    t = DT * torch.arange(1, T + 1)
    assert out.num_modes == 1
    assert torch.allclose(out.mean[0, 0], torch.stack([4.0 * t, 0 * t], -1))
    assert torch.allclose(out.mean[1, 0], torch.stack([t, t], -1))
    assert torch.equal(out.mean[2, 0], torch.zeros(T, 2))


def test_fan_modes_are_arcs_at_scaled_speed() -> None:
    fan = VelocityFan(3, T, DT)
    fan.speed_scale.copy_(torch.tensor([1.0, 0.5, 1.0]))
    fan.turn.copy_(torch.tensor([0.0, 0.0, math.pi / 2]))
    out = fan(_tracks([(2.0, 0.0), (0.0, 0.0)]))  # from +x at 2 m/s; and still
    assert torch.allclose(out.mean[0, 0], _arc(2.0, 0.0), atol=1e-5)
    assert torch.allclose(out.mean[0, 1], _arc(2.0, 0.0, scale=0.5), atol=1e-5)
    assert torch.allclose(out.mean[0, 2], _arc(2.0, math.pi / 2), atol=1e-5)
    # A quarter turn ends heading +y: the last step moves (almost) straight up.
    step = out.mean[0, 2, -1] - out.mean[0, 2, -2]
    assert step[1] > 10 * abs(step[0])
    assert torch.equal(out.mean[1], torch.zeros(3, T, 2))  # stopped: every mode stays put


def test_fan_probabilities_follow_the_train_counts() -> None:
    fut = torch.stack([_arc(2.0, 0.0)] * 30 + [_arc(2.0, 0.0, scale=0.0)] * 10)
    fan = VelocityFan.fit(_tracks([(2.0, 0.0)] * 40, fut), [(1.0, 0.0), (0.0, 0.0)], T, DT)
    assert fan.logits.softmax(0).tolist() == pytest.approx([31 / 42, 11 / 42])  # counts + 1
    assert bool((fan.log_std.exp() <= 0.0101).all())  # perfect fits: the std floor


def test_anchors_are_the_cluster_centres_of_the_train_futures() -> None:
    g = torch.Generator().manual_seed(0)
    left, right = _arc(2.0, 1.0), _arc(2.0, -1.0)
    fut = torch.stack([left] * 25 + [right] * 15) + 0.01 * torch.randn(40, T, 2, generator=g)
    anchors = Anchors.fit(_tracks([(2.0, 0.0)] * 40, fut), 2)
    found = sorted(anchors.anchors, key=lambda a: float(a[-1, 1]))
    assert torch.allclose(found[0], right, atol=0.02) and torch.allclose(found[1], left, atol=0.02)
    out = anchors(_tracks([(9.0, 0.0)]))  # ignores the current speed
    assert torch.equal(out.mean[0], anchors.anchors)
    assert sorted(out.probs()[0].tolist()) == pytest.approx([16 / 42, 26 / 42])


def test_constant_velocity_std_is_the_train_residual_per_step() -> None:
    # Every target slows to a stop: the CV residual grows linearly, the same on every row.
    fut = torch.zeros(5, T, 2)
    cv = ConstantVelocity.fit(_tracks([(1.0, 0.0)] * 5, fut), T, DT)
    residual = DT * torch.arange(1, T + 1)  # |CV - 0| on x, 0 on y: RMS per axis / sqrt(2)
    assert torch.allclose(cv.log_std.exp(), residual / math.sqrt(2), atol=1e-5)
    nll = -cv(_tracks([(1.0, 0.0)], fut[:1])).log_prob(fut[:1], torch.ones(1, T, dtype=bool))
    assert bool(torch.isfinite(nll).all())
