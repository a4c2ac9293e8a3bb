"""Ground-truth trajectory buckets for WOMD mAP (``ClassifyTrack`` in motion_metrics_utils.cc).

The thresholds are those of the current official code (updated for the 2024 challenge): stationary
below 2 m/s and 3 m, straight within pi/6 of heading change and 2.5 m laterally, U-turns when the
end point lies behind the start (longitudinal displacement < 0).
"""

from __future__ import annotations

import math
from enum import IntEnum

import torch

from metrics.geometry import future_speed, to_heading_frame, wrap_angle

MAX_SPEED_FOR_STATIONARY = 2.0  # m/s, over the start and end states
MAX_DISPLACEMENT_FOR_STATIONARY = 3.0  # m
MAX_LATERAL_DISPLACEMENT_FOR_STRAIGHT = 2.5  # m
MIN_LONGITUDINAL_DISPLACEMENT_FOR_U_TURN = 0.0  # m; below it the object ends up behind its start
MAX_ABS_HEADING_DIFF_FOR_STRAIGHT = math.pi / 6  # rad

UNCLASSIFIED = -1  # no valid future state


class TrajectoryType(IntEnum):
    """The eight WOMD trajectory shapes."""

    STATIONARY = 0
    STRAIGHT = 1
    STRAIGHT_LEFT = 2
    STRAIGHT_RIGHT = 3
    LEFT_U_TURN = 4
    LEFT_TURN = 5
    RIGHT_U_TURN = 6
    RIGHT_TURN = 7


def classify_trajectory(
    gt: torch.Tensor,
    valid: torch.Tensor,
    gt_heading: torch.Tensor,
    gt_speed: torch.Tensor,
    current_xy: torch.Tensor,
    current_heading: torch.Tensor,
    current_speed: torch.Tensor,
) -> torch.Tensor:
    """Buckets each ground-truth future by comparing the current state with the last valid one.

    The whole future passed in is used, whatever the measurement horizon, as the official code
    classifies the full track once. The current state is assumed valid (it is the target's).

    Args:
        gt: Future positions ``[B, T, 2]``.
        valid: Future validity ``[B, T]`` (bool).
        gt_heading: Future headings in radians ``[B, T]``.
        gt_speed: Future speeds in m/s ``[B, T]``.
        current_xy: Position at the current time ``[B, 2]``.
        current_heading: Heading at the current time ``[B]``.
        current_speed: Speed at the current time ``[B]``.

    Returns:
        ``TrajectoryType`` values ``[B]`` (int64), ``UNCLASSIFIED`` without a valid future step.
    """
    steps = torch.arange(gt.shape[1], device=gt.device)
    last = torch.where(valid, steps, -1).amax(dim=1)  # [B]
    index = last.clamp(min=0)[:, None]
    end_xy = gt.gather(1, index[..., None].expand(-1, -1, 2))[:, 0]
    end_heading = gt_heading.gather(1, index)[:, 0]
    end_speed = gt_speed.gather(1, index)[:, 0]

    delta = end_xy - current_xy
    dx, dy = to_heading_frame(delta, current_heading)
    heading_change = wrap_angle(end_heading - current_heading)
    stationary = (torch.maximum(current_speed, end_speed) < MAX_SPEED_FOR_STATIONARY) & (
        torch.linalg.vector_norm(delta, dim=-1) < MAX_DISPLACEMENT_FOR_STATIONARY
    )
    behind = dx < MIN_LONGITUDINAL_DISPLACEMENT_FOR_U_TURN

    # Later rules take precedence, mirroring the early returns of the official code.
    left = torch.where(behind, TrajectoryType.LEFT_U_TURN, TrajectoryType.LEFT_TURN)
    right = torch.where(behind, TrajectoryType.RIGHT_U_TURN, TrajectoryType.RIGHT_TURN)
    kind = torch.where(dy < 0, right, left)
    drift = torch.where(dy < 0, TrajectoryType.STRAIGHT_RIGHT, TrajectoryType.STRAIGHT_LEFT)
    straight = torch.where(
        dy.abs() < MAX_LATERAL_DISPLACEMENT_FOR_STRAIGHT, TrajectoryType.STRAIGHT, drift
    )
    kind = torch.where(heading_change.abs() < MAX_ABS_HEADING_DIFF_FOR_STRAIGHT, straight, kind)
    kind = torch.where(stationary, TrajectoryType.STATIONARY, kind)
    return torch.where(last >= 0, kind, UNCLASSIFIED).to(torch.int64)


def classify_agent_frame(
    fut_xy: torch.Tensor,
    fut_valid: torch.Tensor,
    fut_heading: torch.Tensor,
    current_vel: torch.Tensor,
    dt: float,
) -> torch.Tensor:
    """`classify_trajectory` for examples in the target's frame (at the origin, facing +x), as
    the scored examples are; future speeds by finite differences, as the WOMD report takes them.

    Args:
        fut_xy: Future positions ``[B, T, 2]``.
        fut_valid: Future validity ``[B, T]``.
        fut_heading: Future headings ``[B, T]`` (radians, in the same frame).
        current_vel: Velocity at the current time ``[B, 2]``.
        dt: Seconds per step.

    Returns:
        ``TrajectoryType`` values ``[B]`` (int64), ``UNCLASSIFIED`` without a valid future step.
    """
    f64 = torch.float64
    zeros = torch.zeros(len(fut_xy), dtype=f64, device=fut_xy.device)
    return classify_trajectory(
        fut_xy.to(f64),
        fut_valid.bool(),
        fut_heading.to(f64),
        future_speed(fut_xy.to(f64), dt),
        torch.zeros_like(fut_xy[:, 0], dtype=f64),
        zeros,
        current_vel.to(f64).norm(dim=-1),
    )
