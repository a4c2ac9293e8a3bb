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
    out = dict(batch)
    for key in XY_KEYS:
        if key in batch:
            sign = torch.ones(len(flip), 2, dtype=batch[key].dtype, device=batch[key].device)
            sign[flip, 1] = -1.0
            out[key] = batch[key] * sign.view(len(flip), *[1] * (batch[key].dim() - 2), 2)
    for key in HEADING_KEYS:
        if key in batch:
            sign = 1.0 - 2.0 * flip.to(batch[key].dtype)
            out[key] = batch[key] * sign.view(len(flip), *[1] * (batch[key].dim() - 1))
    return out
