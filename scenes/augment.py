"""Left-right mirroring of agent-centric training batches.

In the agent frame (the target at the origin, heading along +x) a mirrored scene is the same
scene seen in a mirror along the x axis: every y coordinate and every heading change sign.
Pedestrians have no handedness to break, so a mirrored example is as likely as the original
and doubles what a small dataset (ETH/UCY) shows a model. Driving data has one (right-hand
traffic, lane-boundary types with a side), so it stays unmirrored there.
"""

from __future__ import annotations

import torch

# y is the last axis's second entry: positions, velocities, map points, the teachers' means
XY_KEYS = ("hist_xy", "hist_vel", "agents_xy", "agents_vel", "map_xy", "lights_xy", "fut_xy")
XY_KEYS += ("agents_fut_xy", "teacher_mean")
HEADING_KEYS = ("hist_heading", "agents_heading", "fut_heading", "agents_fut_heading")


def mirror(batch: dict[str, torch.Tensor], flip: torch.Tensor) -> dict[str, torch.Tensor]:
    """The batch with the examples where `flip` is true mirrored left-right (y -> -y, heading
    -> -heading); other columns and other examples unchanged.

    Args:
        batch: Collated columns, each `[B, ...]`; xy columns end in `2`.
        flip: `[B]` bool, which examples to mirror.
    """
    sign = 1.0 - 2.0 * flip.double()  # [B]: -1 where mirrored
    out = dict(batch)
    for key in HEADING_KEYS:
        if key in batch:
            out[key] = batch[key] * _per_example(sign, batch[key])
    for key in XY_KEYS:
        if key in batch:
            x, y = batch[key][..., 0], batch[key][..., 1]
            out[key] = torch.stack((x, y * _per_example(sign, y)), -1)
    return out


def _per_example(sign: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    """`sign [B]` shaped to broadcast over `like [B, ...]`, in its dtype."""
    return sign.to(like.dtype).view(len(sign), *[1] * (like.dim() - 1))
