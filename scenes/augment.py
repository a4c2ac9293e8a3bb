"""Mirroring and rotation of agent-centric training batches.

In the agent frame (the target at the origin, heading along +x) a mirrored scene is the same
scene seen in a mirror along the x axis: every y coordinate and every heading change sign.
Pedestrians have no handedness to break, so a mirrored example is as likely as the original
and doubles what a small dataset (ETH/UCY) shows a model. Driving data has one (right-hand
traffic, lane-boundary types with a side), so it stays unmirrored there.

A rotated scene is the same world seen from a frame turned about the target's current position
(the origin): every point, velocity and mean turns by the example's angle, every valid heading
gains it, and `origin_yaw` loses it, so `schema.to_world` still gives the same world points. The
target then no longer heads along +x. A pedestrian's walk has no preferred compass direction,
so a rotated example is as plausible as the original; a road's lanes fix the directions a car
takes relative to its heading, so driving keeps the canonical frame. The model's prior, a fan of
the current velocity, turns with the example; what a turn costs is the frame's alignment with
the motion, along which a mode's per-axis stds lie in the unturned frame.
"""

from __future__ import annotations

import math

import torch

# y is the last axis's second entry: positions, velocities, map points, the teachers' means
XY_KEYS = ("hist_xy", "hist_vel", "agents_xy", "agents_vel", "map_xy", "lights_xy", "fut_xy")
XY_KEYS += ("agents_fut_xy", "teacher_mean")
HEADING_KEYS = ("hist_heading", "agents_heading", "fut_heading", "agents_fut_heading")
# Each heading column's mask: a rotation turns valid headings only, so padding stays 0 (schema).
HEADING_VALID = dict(zip(HEADING_KEYS, ("hist_valid", "agents_valid", "fut_valid",
                                        "agents_fut_valid"), strict=True))  # fmt: skip
# Per-axis log-stds of a diagonal Gaussian in the agent frame (the distillation targets').
LOG_STD_KEYS = ("teacher_log_std",)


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


def rotate(batch: dict[str, torch.Tensor], angle: torch.Tensor) -> dict[str, torch.Tensor]:
    """The batch with each example turned by its `angle` about the frame's origin (the
    target's current position); examples whose angle is 0 are returned bit for bit.

    Points, velocities and the teachers' means turn by the angle (`XY_KEYS`), valid headings
    gain it and stay wrapped to [-pi, pi) (`HEADING_KEYS`, padding stays 0), `origin_yaw`
    loses it (the world points stay where they were), and the teachers' diagonal Gaussians
    keep their per-axis variances' projections (`LOG_STD_KEYS`, see `_rotate_log_std`). Other
    columns (masks, types, sizes, logits, `origin_xy`) have no direction and stay as they are.
    Computed in float64, returned in each column's dtype.

    Args:
        batch: Collated columns, each `[B, ...]`; xy and log-std columns end in `2`.
        angle: `[B]` counter-clockwise angles [rad].
    """
    angle = angle.double()
    turned = angle != 0  # [B]
    cos, sin = angle.cos(), angle.sin()
    out = dict(batch)
    for key in XY_KEYS:
        if key in batch:
            v = batch[key]
            c, s = _shaped(cos, v[..., 0]), _shaped(sin, v[..., 0])
            x, y = v[..., 0].double(), v[..., 1].double()
            new = torch.stack((c * x - s * y, s * x + c * y), -1).to(v.dtype)
            out[key] = torch.where(_shaped(turned, v), new, v)
    for key in HEADING_KEYS:
        if key in batch:
            h = batch[key]
            mask = HEADING_VALID[key]
            valid = batch[mask].bool() if mask in batch else torch.ones_like(h, dtype=torch.bool)
            new = _wrap(h.double() + _shaped(angle, h)).to(h.dtype)
            out[key] = torch.where(_shaped(turned, h) & valid, new, h)
    for key in LOG_STD_KEYS:
        if key in batch:
            v = batch[key]
            new = _rotate_log_std(v, _shaped(cos, v[..., 0]), _shaped(sin, v[..., 0]))
            out[key] = torch.where(_shaped(turned, v), new, v)
    if "origin_yaw" in batch:
        yaw = batch["origin_yaw"]
        out["origin_yaw"] = torch.where(turned, _wrap(yaw.double() - angle).to(yaw.dtype), yaw)
    return out


def _rotate_log_std(log_std: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    """Per-axis log-stds `[..., 2]` of a diagonal Gaussian after a rotation by (cos, sin).

    The turned Gaussian R diag(sx^2, sy^2) R^T has a correlation a diagonal one cannot hold;
    this keeps its two axis variances, c^2 sx^2 + s^2 sy^2 and s^2 sx^2 + c^2 sy^2 (the
    diagonal Gaussian q nearest it in KL(turned || q)). Exact for isotropic targets and at
    multiples of pi/2, and, against a diagonal student, for the expected log-density that the
    `mean` and `one_to_one` distillation losses take under a teacher mode (it reads only the
    covariance's diagonal); the `sampled` form draws without the correlation. Turning back by
    -angle is then the identity only for isotropic targets. In log space (logaddexp), so large
    and small stds stay finite.

    Args:
        log_std: `[B, ..., 2]` per-axis log-stds.
        cos, sin: The angle's cosine and sine, `[B, 1, ...]` (float64), broadcast over it.
    """
    lx, ly = log_std[..., 0].double(), log_std[..., 1].double()
    log_c2, log_s2 = (cos * cos).log(), (sin * sin).log()  # -inf at 0: that term drops
    var_x = torch.logaddexp(2 * lx + log_c2, 2 * ly + log_s2)  # log of the new x variance
    var_y = torch.logaddexp(2 * lx + log_s2, 2 * ly + log_c2)
    return (0.5 * torch.stack((var_x, var_y), -1)).to(log_std.dtype)


def _shaped(values: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    """`values [B]` shaped to broadcast over `like [B, ...]`, dtype kept (float64 stays exact,
    bool stays a mask)."""
    return values.view(len(values), *[1] * (like.dim() - 1))


def _wrap(angle: torch.Tensor) -> torch.Tensor:
    """Angles wrapped to [-pi, pi), as the readers store them."""
    return torch.remainder(angle + math.pi, 2 * math.pi) - math.pi
