"""Planar helpers shared by the WOMD metrics: heading frames, angle wrapping, speeds."""

from __future__ import annotations

import math

import torch


def to_heading_frame(
    vector: torch.Tensor, heading: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Expresses world-frame vectors in the frame of an object facing ``heading``.

    Args:
        vector: World-frame vectors ``[..., 2]``.
        heading: Heading in radians, broadcastable to ``[...]``.

    Returns:
        ``(longitudinal, lateral)`` components, each ``[...]``: along the heading and to its left.
    """
    cos, sin = torch.cos(heading), torch.sin(heading)
    x, y = vector[..., 0], vector[..., 1]
    return x * cos + y * sin, y * cos - x * sin


def wrap_angle(angle: torch.Tensor) -> torch.Tensor:
    """Wraps angles in radians into ``[-pi, pi)``, elementwise, same shape."""
    return torch.remainder(angle + math.pi, 2 * math.pi) - math.pi


def future_speed(xy: torch.Tensor, dt: float) -> torch.Tensor:
    """Speeds ``[B, T]`` of future positions ``[B, T, 2]`` in an agent frame (the current
    position at the origin), by finite differences: the first step from the origin."""
    prev = torch.cat([torch.zeros_like(xy[:, :1]), xy[:, :-1]], 1)
    return (xy - prev).norm(dim=-1) / dt
