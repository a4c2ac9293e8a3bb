"""Wayformer: shapes for every preset and dataset layout, masks, no GT leak, set invariance."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch
from helpers_models import SIZES, stats

from models.presets import PRESETS, WayformerConfig, get_preset
from models.wayformer import INPUT_KEYS, Wayformer
from scenes.random_examples import random_batch

LARGE = {"paper_teacher", "paper_student"}  # forward on one example only, to stay quick


def _model(preset: str = "tiny", sizes: str = "full", seed: int = 0) -> Wayformer:
    torch.manual_seed(seed)
    return Wayformer(get_preset(preset), SIZES[sizes], stats(SIZES[sizes])).eval()


def _predict(model: Wayformer, batch: dict[str, torch.Tensor]) -> torch.Tensor:
    """All outputs of one forward as one flat tensor, for comparisons."""
    with torch.no_grad():
        out = model(batch)
    return torch.cat([out.logits.flatten(), out.mean.flatten(), out.log_std.flatten()])


@pytest.mark.parametrize("sizes", sorted(SIZES))
@pytest.mark.parametrize("preset", sorted(PRESETS))
def test_forward_shapes_every_preset_and_layout(preset: str, sizes: str) -> None:
    s = SIZES[sizes]
    n = 1 if preset in LARGE else 3
    out = _model(preset, sizes)(random_batch(s, n))
    modes = PRESETS[preset].num_modes
    assert out.logits.shape == (n, modes)
    assert out.mean.shape == out.log_std.shape == (n, modes, s.future, 2)
    assert all(bool(torch.isfinite(x).all()) for x in (out.logits, out.mean, out.log_std))


@pytest.mark.parametrize("sizes", sorted(SIZES))
def test_every_parameter_gets_a_gradient(sizes: str) -> None:
    # DDP fails on parameters that never get a gradient: absent modalities must have no modules.
    model = _model("tiny", sizes).train()
    out = model(random_batch(SIZES[sizes], 4))
    (out.logits.sum() + out.mean.sum() + out.log_std.sum()).backward()
    missing = [n for n, p in model.named_parameters() if p.grad is None or not p.grad.any()]
    assert missing == []


def test_absent_modalities_have_no_modules() -> None:
    names = {n.split(".")[0] for n, _ in _model("tiny", "no_map").named_parameters()}
    assert not any(n.startswith(("map_", "light_")) for n in names)
    assert "agents_proj" in names
    assert "agents_proj" not in {
        n.split(".")[0] for n, _ in _model("tiny", "alone").named_parameters()
    }


def test_log_std_stays_in_its_bound_on_extreme_inputs() -> None:
    model = _model()
    batch = random_batch(SIZES["full"], 3)
    for key in ("hist_xy", "hist_vel", "agents_xy", "map_xy", "lights_xy"):
        batch[key] = batch[key] * 1e4
    out = model(batch)
    bound = model.config.log_std_bound
    assert bool(torch.isfinite(out.log_std).all())
    assert out.log_std.abs().max() <= bound


def test_reads_no_future_columns() -> None:
    assert not [k for k in INPUT_KEYS if "fut" in k]
    model = _model()
    batch = random_batch(SIZES["full"], 3)
    before = _predict(model, batch)
    for key in [k for k in batch if "fut" in k]:
        batch[key] = torch.rand_like(batch[key].float()).to(batch[key].dtype) * 100
    assert torch.equal(before, _predict(model, batch))


def test_masked_entries_do_not_matter() -> None:
    model = _model()
    batch = random_batch(SIZES["full"], 4, seed=1)
    before = _predict(model, batch)
    noisy = dict(batch)
    for xy, valid in [
        ("hist_xy", "hist_valid"),
        ("hist_vel", "hist_valid"),
        ("agents_xy", "agents_valid"),
        ("agents_vel", "agents_valid"),
        ("map_xy", "map_valid"),
    ]:
        junk = torch.randn_like(batch[xy]) * 50
        noisy[xy] = torch.where(batch[valid][..., None], batch[xy], junk)
    noisy["lights_state"] = torch.where(
        batch["lights_valid"], batch["lights_state"], torch.randint_like(batch["lights_state"], 6)
    )
    assert torch.allclose(before, _predict(model, noisy), atol=1e-5)


@pytest.mark.parametrize(
    ("key", "valid"),
    [("hist_xy", "hist_valid"), ("agents_xy", "agents_valid"), ("map_xy", "map_valid")],
)
def test_valid_entries_do_matter(key: str, valid: str) -> None:
    model = _model()
    batch = random_batch(SIZES["full"], 4, seed=2)
    moved = dict(batch, **{key: batch[key] + 5.0 * batch[valid][..., None]})
    assert not torch.allclose(_predict(model, batch), _predict(model, moved), atol=1e-4)


def test_lights_matter() -> None:
    model = _model()
    batch = random_batch(SIZES["full"], 4, seed=3)
    changed = dict(batch, lights_state=(batch["lights_state"] + 1) % 6)
    assert not torch.allclose(_predict(model, batch), _predict(model, changed), atol=1e-4)


def test_other_agents_polylines_and_lights_are_sets() -> None:
    model = _model()
    batch = random_batch(SIZES["full"], 3, seed=4)
    perm = dict(batch)
    for prefix, axis_len in [("agents_", 4), ("map_", 6), ("lights_", 2)]:
        order = torch.randperm(axis_len, generator=torch.Generator().manual_seed(0))
        for key in [k for k in batch if k.startswith(prefix)]:
            perm[key] = batch[key][:, order]
    assert torch.allclose(_predict(model, batch), _predict(model, perm), atol=1e-5)


def test_examples_do_not_see_each_other() -> None:
    model = _model()
    batch = random_batch(SIZES["full"], 5, seed=5)
    one = {k: v[2:3] for k, v in batch.items()}
    full, single = model(batch), model(one)
    assert torch.allclose(full.mean[2:3], single.mean, atol=1e-5)
    assert torch.allclose(full.logits[2:3], single.logits, atol=1e-5)


def test_example_with_nothing_observed_stays_finite() -> None:
    batch = random_batch(SIZES["full"], 2)
    for key in [k for k in batch if k.endswith("_valid") and "fut" not in k]:
        batch[key] = torch.zeros_like(batch[key])
    out = _model()(batch)
    assert bool(torch.isfinite(out.mean).all()) and bool(torch.isfinite(out.logits).all())


def test_wrong_layout_is_rejected_naming_the_column() -> None:
    model = _model()
    batch = random_batch(SIZES["no_map"], 2)  # H = 8, model built for H = 11
    with pytest.raises(ValueError, match="hist_xy"):
        model(batch)
    batch = random_batch(SIZES["full"], 2)
    del batch["map_type"]
    with pytest.raises(ValueError, match="map_type"):
        model(batch)


@pytest.mark.parametrize(("field", "value"), [("num_heads", 3), ("num_modes", 0), ("dropout", 1.0)])
def test_bad_config_is_rejected_naming_the_field(field: str, value: float) -> None:
    with pytest.raises(ValueError, match=field):
        dataclasses.replace(WayformerConfig(), **{field: value})


def test_get_preset_returns_a_copy() -> None:
    cfg = get_preset("tiny")
    cfg.num_modes = 99
    assert PRESETS["tiny"].num_modes != 99
    with pytest.raises(KeyError, match="nope"):
        get_preset("nope")


def _zero_head(model: Wayformer) -> Wayformer:
    """The trajectory heads' last layers zeroed: the model outputs its prior alone."""
    for head in model.decoders:
        torch.nn.init.zeros_(head.traj_head[-1].weight)
        torch.nn.init.zeros_(head.traj_head[-1].bias)
    return model


def test_means_are_a_residual_on_the_fan_in_units_of_the_residual_scale() -> None:
    s = SIZES["full"]
    fan = ((1.0, 0.0), (0.5, 0.0), (1.0, math.pi / 2), (0.0, 0.0), (1.5, -0.3), (1.0, 0.3))
    sc = dataclasses.replace(
        stats(s), residual=tuple(0.5 + 0.1 * i for i in range(s.future)), fan=(*fan, (2.0, 0.0))
    )
    torch.manual_seed(0)
    model = _zero_head(Wayformer(get_preset("tiny"), s, sc)).eval()  # 6 modes: fan[:6]
    batch = random_batch(s, 3)
    out = model(batch)
    now, vel = batch["hist_xy"][:, -1], batch["hist_vel"][:, -1]
    t = sc.dt * torch.arange(1, s.future + 1)[:, None]
    cv = now[:, None] + vel[:, None] * t  # [B, T, 2]
    assert torch.allclose(out.mean[:, 0], cv, atol=1e-5)
    assert torch.allclose(out.mean[:, 1], now[:, None] + 0.5 * vel[:, None] * t, atol=1e-5)
    assert torch.allclose(out.mean[:, 3], now[:, None].expand_as(cv))  # stop
    # The quarter turn, integrated by hand for example 0: heading rotates by pi/2 * k / T.
    pos, hand = now[0].clone(), []
    for k in range(1, s.future + 1):
        a = math.pi / 2 * k / s.future
        rot = torch.tensor([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
        pos = pos + sc.dt * rot @ vel[0]
        hand.append(pos.clone())
    assert torch.allclose(out.mean[0, 2], torch.stack(hand), atol=1e-4)
    expected = torch.tensor(sc.residual).log()[None, None, :, None].expand_as(out.log_std)
    assert torch.allclose(out.log_std, expected, atol=1e-6)


def test_normalisation_makes_the_model_equivariant_to_the_unit_of_length() -> None:
    # The same scene in metres and in decimetres, with stats in the same units: the network
    # sees identical inputs, so its output is the same trajectory in the other unit.
    s = SIZES["full"]
    sc = stats(s)
    model = _model()
    batch = random_batch(s, 3, seed=7)
    c = 10.0
    scaled = dict(batch)
    for key in ("hist_xy", "hist_vel", "agents_xy", "agents_vel", "map_xy", "lights_xy"):
        scaled[key] = batch[key] * c
    big = Wayformer(model.config, s, dataclasses.replace(
        sc, position=sc.position * c, velocity=sc.velocity * c,
        residual=tuple(r * c for r in sc.residual),
    ))  # fmt: skip
    big.load_state_dict(model.state_dict())
    small_out, big_out = model(batch), big.eval()(scaled)
    assert torch.allclose(big_out.mean, c * small_out.mean, rtol=1e-4, atol=1e-3)
    assert torch.allclose(big_out.log_std, small_out.log_std + math.log(c), atol=1e-4)
    assert torch.allclose(big_out.logits, small_out.logits, atol=1e-5)


def test_stats_must_cover_every_future_step_and_mode() -> None:
    s = SIZES["full"]
    with pytest.raises(ValueError, match="residual"):
        Wayformer(get_preset("tiny"), s, dataclasses.replace(stats(s), residual=(1.0,)))
    with pytest.raises(ValueError, match="fan has 2 modes"):
        Wayformer(get_preset("tiny"), s, dataclasses.replace(stats(s), fan=((1.0, 0.0),) * 2))


def _map_tokens_plainly(model: Wayformer, xy, valid, map_type) -> torch.Tensor:
    """The map tokens as the docstring defines them: ReLU(layer(point)) * valid, max, layer."""
    step = torch.cat([xy[:, :, 1:] - xy[:, :, :-1], torch.zeros_like(xy[:, :, :1])], 2)
    step_valid = valid & torch.cat([valid[:, :, 1:], torch.zeros_like(valid[:, :, :1])], 2)
    features = torch.cat([xy, step * step_valid[..., None]], -1)
    points = torch.relu(model.map_point_proj(features))
    pooled = (points * valid[..., None]).max(2).values
    return model.map_poly_proj(pooled) + model.map_type_embedding(map_type)


def test_map_tokens_equal_the_plain_formula_in_value_and_gradient() -> None:
    model = _model("cpu_teacher").train()
    batch = random_batch(SIZES["full"], 6, seed=3)
    valid = batch["map_valid"].clone()
    valid[0] = False  # an example without a map, and empty polylines in the others
    valid[1, :3] = False
    valid[2, :, 5:] = False
    assert valid.any() and not valid.all()
    xy = batch["map_xy"] / model.stats.position
    grads = []
    for tokens in (model._map_tokens, lambda *a: _map_tokens_plainly(model, *a)):
        model.zero_grad(set_to_none=True)
        out = tokens(xy, valid, batch["map_type"])
        (out * torch.linspace(-1, 1, out.numel()).view_as(out)).sum().backward()
        grads.append(
            (out.detach(), [p.grad.clone() for p in model.parameters() if p.grad is not None])
        )
    (fast, fast_grads), (plain, plain_grads) = grads
    assert torch.allclose(fast, plain, atol=1e-6, rtol=1e-6)
    # an empty polyline pools to 0: its token is the pooled layer's bias plus its type's embedding
    empty = model.map_poly_proj.bias + model.map_type_embedding(batch["map_type"][0, 0])
    assert torch.allclose(fast[0, 0], empty, atol=1e-6)
    assert len(fast_grads) == len(plain_grads) == 5  # both map layers and the type embedding
    for a, b in zip(fast_grads, plain_grads, strict=True):
        assert torch.allclose(a, b, atol=1e-5, rtol=1e-5)


def test_means_are_the_prior_plus_the_residual() -> None:
    # A residual head that outputs zero predicts the fan itself (what bench_residual_shrink
    # reads as alpha 0); a still target's prior stays where it stands, in every mode.
    model = _model("tiny")
    batch = random_batch(SIZES["full"], 3)
    batch["hist_vel"][1, -1] = 0.0
    last = model.decoders[0].traj_head[-1]
    with torch.no_grad():
        last.weight.zero_()
        last.bias.zero_()
        out, prior = model(batch), model.prior(batch)
    assert prior.shape == out.mean.shape
    assert torch.equal(out.mean, prior)
    still = batch["hist_xy"][1, -1].expand_as(prior[1])
    assert torch.allclose(prior[1], still)
    assert not torch.allclose(prior[0], batch["hist_xy"][0, -1].expand_as(prior[0]))
