"""Left-right mirroring of training batches: an involution that turns left into right and
leaves everything that has no side alone. Rotation about the target: every direction turns
together, so a turned example is the same world in another frame."""

from __future__ import annotations

import math
from dataclasses import asdict

import numpy as np
import pytest
import torch

from metrics.trajectory_type import TrajectoryType, classify_agent_frame
from orchestration.config import ConfigError, load
from orchestration.runtime.train_loop import mirror_stream, rotate_stream, rotated
from orchestration.stages.jobs import gt_job, train_key
from scenes import stats, synthetic
from scenes.augment import HEADING_KEYS, LOG_STD_KEYS, XY_KEYS, mirror, rotate
from scenes.schema import SceneSizes, columns, to_world
from scenes.shards import TEACHER_KEYS, collate

SIZES = SceneSizes(history=11, future=30, max_agents=4, max_polylines=16,
                   points_per_polyline=8, max_lights=2)  # fmt: skip


def _batch() -> dict[str, torch.Tensor]:
    return collate(synthetic.generate(0, 40, seed=5, sizes=SIZES))


def _wrapped(a: torch.Tensor) -> torch.Tensor:
    return torch.remainder(a + math.pi, 2 * math.pi) - math.pi


def _velocity_off_heading(batch: dict[str, torch.Tensor], moving: torch.Tensor) -> torch.Tensor:
    """`[M]`: each moving target's last velocity direction minus its last heading."""
    vel, heading = batch["hist_vel"][:, -1][moving], batch["hist_heading"][:, -1][moving]
    return torch.atan2(vel[:, 1], vel[:, 0]) - heading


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
    moving = batch["hist_vel"][:, -1].norm(dim=-1) > 1.0
    assert moving.sum() > 10
    along, was = _velocity_off_heading(out, moving), _velocity_off_heading(batch, moving)
    assert torch.allclose(_wrapped(along), -_wrapped(was), atol=1e-5)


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


# Columns with a direction in the agent frame, from the schema: what a rotation must turn.
TURNED_XY = {"hist_xy", "hist_vel", "fut_xy", "agents_xy", "agents_vel", "agents_fut_xy",
             "map_xy", "lights_xy", "teacher_mean"}  # fmt: skip
TURNED_HEADINGS = {"hist_heading", "fut_heading", "agents_heading", "agents_fut_heading"}
# Points whose distances a rotation keeps, with their masks (lights: valid at any step).
POINTS = {"hist_xy": "hist_valid", "fut_xy": "fut_valid", "agents_xy": "agents_valid",
          "agents_fut_xy": "agents_fut_valid", "map_xy": "map_valid"}  # fmt: skip


def _distill_batch() -> dict[str, torch.Tensor]:
    """Every schema column of 40 synthetic examples (origins included) and distillation
    targets of 5 modes, with anisotropic stds."""
    batch = _batch()
    g = torch.Generator().manual_seed(0)
    b, t = batch["fut_xy"].shape[:2]
    batch["teacher_logits"] = torch.randn(b, 5, generator=g)
    batch["teacher_mean"] = batch["fut_xy"][:, None] + torch.randn(b, 5, t, 2, generator=g)
    batch["teacher_log_std"] = torch.randn(b, 5, t, 2, generator=g)
    return batch


def _same_angles(a: torch.Tensor, b: torch.Tensor) -> bool:
    return bool((_wrapped(a.double() - b.double()).abs() < 1e-5).all())


def test_every_direction_column_of_the_schema_is_turned_and_nothing_else() -> None:
    names = set(columns(SIZES)) | set(TEACHER_KEYS)
    # the schema's points and velocities, and the teachers' means; the world origin and the
    # sizes (length, width) end in 2 as well but have no direction in the agent frame
    xy = {n for n in names if n.endswith(("_xy", "_vel", "_mean")) and n != "origin_xy"}
    assert xy == TURNED_XY == set(XY_KEYS)
    assert {n for n in names if "heading" in n} == TURNED_HEADINGS == set(HEADING_KEYS)
    assert set(LOG_STD_KEYS) == {"teacher_log_std"}
    batch = _distill_batch()
    assert set(batch) == names - {"scenario_id", "track_id"}  # collate drops the ids
    out = rotate(batch, torch.full((len(batch["fut_xy"]),), math.pi / 2))
    for key in TURNED_XY:  # a quarter turn: (x, y) -> (-y, x)
        want = torch.stack((-batch[key][..., 1], batch[key][..., 0]), -1)
        torch.testing.assert_close(out[key], want, atol=1e-5, rtol=0, msg=key)
    for key in TURNED_HEADINGS:  # valid headings gain the angle; padding stays 0 (schema)
        valid = batch[key.replace("heading", "valid")]
        assert _same_angles(out[key][valid], batch[key][valid] + math.pi / 2), key
        assert not out[key][~valid].any(), key
    assert _same_angles(out["origin_yaw"], batch["origin_yaw"] - math.pi / 2)
    torch.testing.assert_close(out["teacher_log_std"], batch["teacher_log_std"].flip(-1))
    for key in names - TURNED_XY - TURNED_HEADINGS - {"origin_yaw", "teacher_log_std"}:
        if key in batch:
            assert torch.equal(out[key], batch[key]), key


def test_a_turned_example_is_the_same_world_in_another_frame() -> None:
    batch = _batch()
    n = len(batch["fut_xy"])
    angle = torch.linspace(-3.0, 3.0, n)
    out = rotate(batch, angle)
    origin, yaw = batch["origin_xy"].double().numpy(), batch["origin_yaw"].double().numpy()
    turned_yaw = out["origin_yaw"].double().numpy()
    for key in ("hist_xy", "fut_xy", "agents_xy", "map_xy", "lights_xy"):
        before = to_world(batch[key].numpy(), origin, yaw)
        after = to_world(out[key].numpy(), origin, turned_yaw)
        np.testing.assert_allclose(after, before, atol=2e-3, err_msg=key)
    # the target no longer heads along +x: it heads along the angle it was turned by
    assert batch["hist_heading"][:, -1].abs().max() < 1e-6
    assert _same_angles(out["hist_heading"][:, -1], angle)


def test_turning_by_0_or_a_full_turn_or_by_a_then_minus_a_gives_the_batch_back() -> None:
    batch = _distill_batch()
    n = len(batch["fut_xy"])
    none = rotate(batch, torch.zeros(n))
    assert all(torch.equal(none[k], v) for k, v in batch.items())  # bit for bit
    angle = torch.rand(n, generator=torch.Generator().manual_seed(1), dtype=torch.float64) * 6
    angle[::4] = 0.0  # a batch's unturned rows stay untouched bit for bit
    for out in (rotate(batch, torch.full((n,), 2 * math.pi)), rotate(rotate(batch, angle), -angle)):
        for key, value in batch.items():
            if key in HEADING_KEYS or key == "origin_yaw":
                assert _same_angles(out[key], value), key
            elif key != "teacher_log_std":
                torch.testing.assert_close(out[key], value, atol=1e-4, rtol=0, msg=key)
    once = rotate(batch, angle)
    for key, value in batch.items():
        assert torch.equal(once[key][::4], value[::4]), key
    assert not torch.equal(once["fut_xy"][1::4], batch["fut_xy"][1::4])


def test_turning_keeps_distances_speeds_and_the_velocity_heading_agreement() -> None:
    batch = _batch()
    n = len(batch["fut_xy"])
    angle = torch.rand(n, generator=torch.Generator().manual_seed(2), dtype=torch.float64) * 7
    out = rotate(batch, angle)

    def points(b: dict[str, torch.Tensor], i: int) -> torch.Tensor:
        valid = [b[k][i].reshape(-1, 2)[b[m][i].reshape(-1)] for k, m in POINTS.items()]
        return torch.cat([*valid, b["lights_xy"][i][b["lights_valid"][i].any(-1)]]).double()

    for i in range(n):
        before, after = points(batch, i), points(out, i)
        assert len(before) > 20
        torch.testing.assert_close(torch.cdist(after, after), torch.cdist(before, before),
                                   atol=1e-3, rtol=0)  # fmt: skip
    for key in ("hist_vel", "agents_vel"):
        torch.testing.assert_close(
            out[key].norm(dim=-1), batch[key].norm(dim=-1), atol=1e-4, rtol=0
        )
    moving = batch["hist_vel"][:, -1].norm(dim=-1) > 1.0  # speeds are kept: the same rows
    assert moving.sum() > 10
    assert _same_angles(_velocity_off_heading(out, moving), _velocity_off_heading(batch, moving))


def test_the_velocity_fan_turns_with_the_example() -> None:
    # The model's prior fans out from the current velocity, so a turned example's prior is
    # the turned prior: what the network adds is learned in a frame that has turned with it.
    batch = _batch()
    n = len(batch["fut_xy"])
    angle = torch.rand(n, generator=torch.Generator().manual_seed(3), dtype=torch.float64) * 7
    s = stats.compute([batch], dt=0.1)
    speed, turn = (torch.tensor([p[i] for p in s.fan[:6]]) for i in (0, 1))

    def fan(b: dict[str, torch.Tensor]) -> torch.Tensor:
        now = b["hist_xy"][:, -1], b["hist_vel"][:, -1]
        return stats.fan_means(*now, speed, turn, 0.1, SIZES.future)  # [B, N, T, 2]

    turned_fan = rotate({"fut_xy": fan(batch)}, angle)["fut_xy"]
    torch.testing.assert_close(fan(rotate(batch, angle)), turned_fan, atol=1e-3, rtol=0)


def test_teacher_stds_keep_their_variance_along_each_axis() -> None:
    batch = _distill_batch()
    n = len(batch["fut_xy"])
    angle = torch.rand(n, generator=torch.Generator().manual_seed(4), dtype=torch.float64) * 7
    out = rotate(batch, angle)["teacher_log_std"].double()
    # the diagonal of R diag(sx^2, sy^2) R^T, by matrices
    c, s = angle.cos()[:, None, None], angle.sin()[:, None, None]
    rot = torch.stack((torch.stack((c, -s), -1), torch.stack((s, c), -1)), -2)  # [B,1,1,2,2]
    cov = torch.diag_embed(torch.exp(2 * batch["teacher_log_std"].double()))
    want = (rot @ cov @ rot.transpose(-1, -2)).diagonal(dim1=-2, dim2=-1)
    torch.testing.assert_close(torch.exp(2 * out), want, rtol=1e-5, atol=1e-6)
    # isotropic stds do not change, and turning them back is the identity
    iso = dict(batch, teacher_log_std=batch["teacher_log_std"][..., :1].expand(-1, -1, -1, 2))
    for out in (rotate(iso, angle), rotate(rotate(iso, angle), -angle)):
        torch.testing.assert_close(out["teacher_log_std"], iso["teacher_log_std"])


def test_the_loop_turns_the_share_of_examples_it_is_told_and_redraws_each_epoch() -> None:
    batch = _batch()

    def turned(share: float, epoch: int) -> torch.Tensor:
        out = rotated(batch, share, rotate_stream(seed=1, epoch=epoch, rank=0))
        return (out["fut_xy"] != batch["fut_xy"]).any(-1).any(-1)

    moved = batch["fut_xy"].abs().amax((1, 2)) > 0
    assert rotated(batch, 0.0, rotate_stream(1, 0, 0)) is batch  # off: not even a draw
    assert turned(1.0, 0)[moved].all()
    half = turned(0.5, 0)[moved].float().mean()
    assert 0.25 < half < 0.75
    assert torch.equal(turned(0.5, 0), turned(0.5, 0))  # a resumed epoch draws the same
    assert not torch.equal(turned(0.5, 0), turned(0.5, 1))
    # uniform angles: the turned targets head every way, in all four quadrants
    heading = rotated(batch, 1.0, rotate_stream(1, 0, 0))["hist_heading"][:, -1]
    quadrant = torch.floor((heading + math.pi) / (math.pi / 2)).clamp(0, 3)
    assert set(quadrant.int().tolist()) == {0, 1, 2, 3}
    # its stream is its own: not the bootstrap's (seeded (seed * 1000 + epoch) * 1000 + rank)
    # nor the mirror's, which torch, seeding from the low 32 bits only, makes the same stream
    draws = {
        name: torch.rand(8, generator=g)
        for name, g in (
            ("bootstrap", torch.Generator().manual_seed((1 * 1000 + 0) * 1000 + 0)),
            ("mirror", mirror_stream(1, 0, 0)),
            ("rotate", rotate_stream(1, 0, 0)),
            ("rotate, next epoch", rotate_stream(1, 1, 0)),
            ("rotate, rank 1", rotate_stream(1, 0, 1)),
        )
    }
    rot = draws.pop("rotate")
    assert all(not torch.equal(rot, other) for other in draws.values())


# The keys of these models before `train.rotate` existed: a run without rotation keeps them
# (and with them its trained models and MLflow runs). Teachers at 4e-3, their rate then.
KEYS_BEFORE = {
    (): "bdf8043e2ed8",
    ("train.mirror=0.5",): "3ebc9920df61",
    ("train.rotate=0",): "bdf8043e2ed8",
}


@pytest.mark.parametrize("overrides", list(KEYS_BEFORE))
def test_a_run_without_rotation_keeps_its_models_key(overrides: tuple[str, ...]) -> None:
    cfg = load(["train.teacher_lr=4e-3", *overrides])
    assert train_key(cfg, "teacher", "data", cfg.teacher_models()[0], 0) == KEYS_BEFORE[overrides]


def test_rotation_enters_a_models_key_and_job_when_on_and_must_be_a_share() -> None:
    def key(*overrides: str) -> str:
        cfg = load(list(overrides))
        return train_key(cfg, "teacher", "data", cfg.teacher_models()[0], 0)

    on = key("train.rotate=0.5")
    assert on not in (key(), key("train.mirror=0.5"), key("train.rotate=0.25"))
    assert key("train.rotate=0.5", "train.mirror=0.5") not in (on, key("train.mirror=0.5"))
    cfg = load(["train.rotate=0.5", "preset=tiny"])
    manifest = {
        "stats": asdict(stats.compute([_batch()], dt=0.1)),
        "splits": {"train": {"examples": 40, "shards": []}, "val": {"shards": [{"path": "v"}]}},
    }
    assert gt_job(cfg, manifest, cfg.teacher_models()[0], 0, "teacher").rotate == 0.5
    for bad in ("1.5", "-0.1"):
        with pytest.raises(ConfigError, match=rf"^train\.rotate: must be in \[0, 1\], got {bad}$"):
            load([f"train.rotate={bad}"])
